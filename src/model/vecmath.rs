//! Branch-free elementwise math that vectorises (the compiler widens the loops that call it inside the
//! `#[target_feature]` copies of softmax and GELU), and the CPU's widest vector unit. No operation is contracted
//! into an FMA behind our back (fused steps are explicit `mul_add`s), so scalar and vector paths give the same bits.

/// e^x in f32: Cephes' two-constant reduction by ln 2 (k·C1 exact), a degree-7 Taylor polynomial on |r| <= ln2/2
/// (remainder < 1e-8 relative), 2^k from the exponent bits. Within one ulp of the correctly rounded value (off by
/// one on 0.8 % of arguments, unbiased: tested); 0 below -87.3, where e^x is subnormal. Its steps are explicit
/// fused multiply-adds (exact by definition, so every path still gives the same bits): one instruction each on
/// FMA vector units, a libm call on x86-64 CPUs older than AVX2 (correct, slower).
#[inline(always)]
pub(crate) fn exp_f32(x: f32) -> f32 {
    const C1: f32 = 0.693_359_375;
    const C2: f32 = -2.121_944_4e-4;
    const ROUND_F: f32 = 12_582_912.0;
    let xc = if x < -87.3 { -87.3 } else if x > 88.7 { 88.7 } else { x };
    let shifted = xc.mul_add(std::f32::consts::LOG2_E, ROUND_F);
    let k = shifted - ROUND_F;
    let r = (-k).mul_add(C2, (-k).mul_add(C1, xc));
    let r2 = r * r;
    let q = r.mul_add(1.0 / 5040.0, 1.0 / 720.0);
    let q = r.mul_add(q, 1.0 / 120.0);
    let q = r.mul_add(q, 1.0 / 24.0);
    let q = r.mul_add(q, 1.0 / 6.0);
    let q = r.mul_add(q, 0.5);
    let p = 1.0 + r2.mul_add(q, r);
    let k_int = shifted.to_bits() as i32 - ROUND_F.to_bits() as i32;
    let e = p * f32::from_bits(((k_int + 127) as u32) << 23);
    if x < -87.3 { 0.0 } else { e }
}

/// The widest vector unit this CPU has, looked up once.
#[cfg(target_arch = "x86_64")]
pub(crate) fn vector_unit() -> Simd {
    static DETECTED: std::sync::OnceLock<Simd> = std::sync::OnceLock::new();
    *DETECTED.get_or_init(|| {
        if is_x86_feature_detected!("avx512f") && is_x86_feature_detected!("fma") {
            Simd::Avx512
        } else if is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") {
            Simd::Avx2
        } else {
            Simd::Baseline
        }
    })
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) enum Simd {
    Avx512,
    Avx2,
    Baseline,
}

/// `$vis fn $name(args)` running `$body(args)` compiled for the widest vector unit the CPU has (AVX-512, AVX2, both with FMA,
/// else the baseline): `$body` is `#[inline(always)]` plain loops that the compiler widens in each copy.
macro_rules! widest_vector_unit {
    ($(#[$meta:meta])* $vis:vis fn $name:ident($($arg:ident: $ty:ty),*) => $body:ident) => {
        $(#[$meta])*
        $vis fn $name($($arg: $ty),*) {
            #[cfg(target_arch = "x86_64")]
            {
                use $crate::model::vecmath::{vector_unit, Simd};
                #[target_feature(enable = "avx512f,fma")]
                unsafe fn avx512($($arg: $ty),*) {
                    $body($($arg),*)
                }
                #[target_feature(enable = "avx2,fma")]
                unsafe fn avx2($($arg: $ty),*) {
                    $body($($arg),*)
                }
                match vector_unit() {
                    // SAFETY: the CPU has the feature (detected at run time)
                    Simd::Avx512 => return unsafe { avx512($($arg),*) },
                    Simd::Avx2 => return unsafe { avx2($($arg),*) },
                    Simd::Baseline => {}
                }
            }
            $body($($arg),*)
        }
    };
}
pub(crate) use widest_vector_unit;

#[cfg(test)]
mod tests {
    use super::*;

    /// ulp distance between two finite f32 of the same sign
    fn ulps(a: f32, b: f32) -> u32 {
        (a.to_bits() as i64 - b.to_bits() as i64).unsigned_abs() as u32
    }

    /// Every `step`-th f32 of [lo, 0] and [0, hi] by bit pattern (all magnitudes alike).
    fn sweep(lo: f32, hi: f32, step: usize) -> impl Iterator<Item = f32> {
        let negatives = (0x8000_0000u32..=lo.to_bits()).step_by(step).map(f32::from_bits);
        negatives.chain((0..=hi.to_bits()).step_by(step).map(f32::from_bits))
    }

    #[test]
    fn exp_f32_is_within_one_ulp_and_unbiased() {
        let (mut n, mut off, mut worst, mut bias) = (0usize, 0usize, 0u32, 0i64);
        for x in sweep(-87.0, 88.0, 97) {
            let (ours, exact) = (exp_f32(x), (x as f64).exp() as f32);
            let d = ulps(ours, exact);
            worst = worst.max(d);
            off += (d != 0) as usize;
            bias += ours.to_bits() as i64 - exact.to_bits() as i64;
            n += 1;
        }
        eprintln!("exp_f32: {n} arguments, {off} differ from the rounded f64 exp (max {worst} ulp, net {bias} ulp)");
        assert!(worst <= 1, "exp_f32: {worst} ulps from the rounded f64 exp");
        assert!(off * 100 < n, "exp_f32: {off} of {n} off by one");
        assert!(bias.unsigned_abs() as usize * 10 < off, "exp_f32: biased ({bias} ulp net over {off})");
        assert_eq!(exp_f32(-1000.0), 0.0);
        assert_eq!(exp_f32(0.0), 1.0);
        assert!(exp_f32(f32::NAN).is_nan());
    }
}
