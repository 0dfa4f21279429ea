//! A minimal float trait so the CPU reference runs in f32 (to mirror the GPU's decisions) and in f64
//! (for finite-difference checks) from one source.
use std::ops::{Add, AddAssign, Div, Mul, MulAssign, Neg, Sub, SubAssign};

pub trait Real:
    Copy
    + PartialOrd
    + std::fmt::Debug
    + Default
    + Add<Output = Self>
    + Sub<Output = Self>
    + Mul<Output = Self>
    + Div<Output = Self>
    + Neg<Output = Self>
    + AddAssign
    + SubAssign
    + MulAssign
    + Send
    + Sync
    + 'static
{
    fn from_f64(v: f64) -> Self;
    fn to_f64(self) -> f64;
    fn exp(self) -> Self;
    fn ln(self) -> Self;
    fn sqrt(self) -> Self;
    fn ceil(self) -> Self;
    fn floor(self) -> Self;
    fn abs(self) -> Self;
    fn is_finite(self) -> bool;
    fn min(self, o: Self) -> Self {
        if o < self { o } else { self }
    }
    fn max(self, o: Self) -> Self {
        if o > self { o } else { self }
    }
    fn zero() -> Self {
        Self::from_f64(0.0)
    }
    fn one() -> Self {
        Self::from_f64(1.0)
    }
    /// Bits used as a depth sort key: the f32 bit pattern, which sorts like the value for positive floats.
    fn sort_key(self) -> u32 {
        (self.to_f64() as f32).to_bits()
    }
}

macro_rules! impl_real {
    ($t:ty) => {
        impl Real for $t {
            fn from_f64(v: f64) -> Self { v as $t }
            fn to_f64(self) -> f64 { self as f64 }
            fn exp(self) -> Self { <$t>::exp(self) }
            fn ln(self) -> Self { <$t>::ln(self) }
            fn sqrt(self) -> Self { <$t>::sqrt(self) }
            fn ceil(self) -> Self { <$t>::ceil(self) }
            fn floor(self) -> Self { <$t>::floor(self) }
            fn abs(self) -> Self { <$t>::abs(self) }
            fn is_finite(self) -> bool { <$t>::is_finite(self) }
        }
    };
}
impl_real!(f32);
impl_real!(f64);
