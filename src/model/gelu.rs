//! The exact (erf) GELU of the ViT blocks' MLPs, `x Φ(x)`, in f32 within five ulp of the correctly rounded value.
//!
//! `Φ(-|x|) = ½ erfc(a)`, `a = |x|/√2`, with `erfc(a) = e^{-a²} (1 + p(q)) / (1 + 2a)`: `p` approximates
//! `(1 + 2a) e^{a²} erfc(a) - 1`, a flat function (0 at a = 0, 2/√π - 1 as a → ∞), as a degree-10 polynomial in
//! `q = (a - 2)/(a + 2)` on `a ∈ [0, 10]` (fitted by `scripts/fit_gelu.py` against 40-digit mpmath, the
//! coefficients rounded to f32 one at a time with the others refitted: relative error of `1 + p` 1.8e-8, a third
//! of an ulp, mean 1e-9). `e^{-a²}` comes from `x²` split exactly into `hi + lo` (a fused multiply-add), so the
//! exponent carries no rounding of `a`, and the tail keeps its relative accuracy down to the subnormals. Working
//! from the tail on both sides avoids the cancellation of `1 + erf(x/√2)` for negative x. Tested on 4.4M
//! arguments: 77 % correctly rounded, at most 5 ulp off, no bias on any stretch of x.
//!
//! Branch-free f32 arithmetic with explicit FMAs: it vectorises 8 or 16 lanes wide (AVX2 / AVX-512, picked at run
//! time) and every path gives the same bits. It replaced an f64 evaluation (correctly rounded, but 4 lanes and an
//! f64 division per element: ~5x torch's f32 GELU), the largest elementwise piece of a backbone block.

use super::vecmath::{exp_f32, widest_vector_unit};

/// p(q), lowest degree first.
#[rustfmt::skip]
const P: [f32; 11] = [
    0.276_978_4, -0.092_763_826, -0.166_032_22, 0.164_050_95, -0.054_196_14, -0.008_025_015, 0.008_612_352,
    0.001_208_781_1, -0.001_244_913_9, -0.000_294_376_37, 5.902_819_2e-5,
];

/// 1/√2 = HI + LO (HI its f32 rounding)
const FRAC_1_SQRT_2_HI: f32 = std::f32::consts::FRAC_1_SQRT_2;
const FRAC_1_SQRT_2_LO: f32 = (std::f64::consts::FRAC_1_SQRT_2 - FRAC_1_SQRT_2_HI as f64) as f32;

/// Beyond this |x| (a = 9.9, inside the fit) the tail is below f32's subnormals: x Φ(x) is x (x > 0) or 0 (x < 0).
const X_MAX: f32 = 14.0;

/// The clamped argument, `Φ(-|x|)` and `e^{-x²/2}`, shared by the GELU and its derivative.
#[inline(always)]
fn gaussian_tail(x: f32) -> (f32, f32, f32) {
    let xc = if x < -X_MAX { -X_MAX } else if x > X_MAX { X_MAX } else { x }; // NaN stays NaN
    // a = |x|/√2 to within half an ulp: 1/√2 as the sum of two f32 (its f32 rounding alone biased the tail by ~0.2 ulp)
    let a = xc.abs().mul_add(FRAC_1_SQRT_2_HI, xc.abs() * FRAC_1_SQRT_2_LO);
    let q = (a - 2.0) / (a + 2.0);
    // Estrin's scheme: a dependency chain of 4 steps instead of Horner's 10
    let (q2, q4) = (q * q, q * q * (q * q));
    let e = |i: usize| P[2 * i + 1].mul_add(q, P[2 * i]);
    let lo4 = e(1).mul_add(q2, e(0));
    let hi4 = e(3).mul_add(q2, e(2));
    let top = P[10].mul_add(q2, e(4));
    let p = top.mul_add(q4 * q4, hi4.mul_add(q4, lo4));
    let scaled = (1.0 + p) / 2.0f32.mul_add(a, 1.0); // e^{a²} erfc(a)
    // e^{-a²} = e^{-hi/2} e^{-lo/2} with x² = hi + lo exactly; |lo/2| < 2^-24 hi/2, so e^{-lo/2} = 1 - lo/2
    let hi = xc * xc;
    let lo = xc.mul_add(xc, -hi);
    let ex = exp_f32(-0.5 * hi);
    let gauss = (-0.5 * lo).mul_add(ex, ex); // e^{-x²/2}
    (xc, 0.5 * gauss * scaled, gauss) // Φ(-|x|)
}

#[inline(always)]
fn gelu_f32(x: f32) -> f32 {
    let (xc, half_tail, _) = gaussian_tail(x);
    // x ≥ 0: x - x Φ(-x); x < 0: x Φ(x); one rounding each
    // (the clamped x multiplies the tail, so that ±∞ give ∞ and -0 rather than ∞ · 0)
    if x >= 0.0 { (-xc).mul_add(half_tail, x) } else { xc * half_tail }
}

/// 1/√(2π)
const FRAC_1_SQRT_2PI: f32 = 0.398_942_3;

/// d/dx [x Φ(x)] = Φ(x) + x φ(x), φ(x) = e^{-x²/2}/√(2π); the same tail, so no cancellation for negative x.
#[inline(always)]
fn gelu_grad_f32(x: f32) -> f32 {
    let (xc, half_tail, gauss) = gaussian_tail(x);
    let x_pdf = xc * (gauss * FRAC_1_SQRT_2PI);
    if x >= 0.0 { (1.0 - half_tail) + x_pdf } else { half_tail + x_pdf }
}

#[inline(always)]
fn gelu_grad_body(out: &mut [f32], src: &[f32], grad: &[f32]) {
    for ((o, &x), &g) in out.iter_mut().zip(src).zip(grad) {
        *o = g * gelu_grad_f32(x);
    }
}

widest_vector_unit! {
    /// `out[i] = grad[i] · gelu'(src[i])` (equal lengths): the GELU's backward.
    pub fn gelu_backward_into(out: &mut [f32], src: &[f32], grad: &[f32]) => gelu_grad_body
}

#[inline(always)]
fn gelu_body(out: &mut [f32], src: &[f32]) {
    // a `for` loop, not `for_each`: the latter's fold is a separate function, compiled without the caller's
    // target features
    for (o, &x) in out.iter_mut().zip(src) {
        *o = gelu_f32(x);
    }
}

widest_vector_unit! {
    /// `out[i] = gelu(src[i])` (equal lengths).
    pub fn gelu_into(out: &mut [f32], src: &[f32]) => gelu_body
}

#[cfg(test)]
mod tests {
    use super::*;

    /// x Φ(x) in f64 from libm's double erfc, rounded once.
    fn reference(x: f32) -> f32 {
        let x = x as f64;
        (x * 0.5 * candle_core::cpu::erf::erfc_f64(-x * std::f64::consts::FRAC_1_SQRT_2)) as f32
    }

    /// Signed distance in representable floats from `want` to `got`, positive when |got| > |want| (both finite).
    fn ulps_away(got: f32, want: f32) -> i64 {
        let key = |v: f32| (v.to_bits() & 0x7fff_ffff) as i64;
        key(got) - key(want)
    }

    #[test]
    fn gelu_is_within_five_ulp_of_the_correctly_rounded_value_and_unbiased() {
        let mut xs: Vec<f32> = (-2_000_000..=2_000_000).map(|i| i as f32 * 8e-6).collect(); // [-16, 16]
        xs.extend((0..200_000).map(|i| f32::from_bits(0x3000_0000 + i * 4_000))); // 5e-10 .. 0.86, every exponent
        xs.extend((0..200_000).map(|i| -f32::from_bits(0x3000_0000 + i * 4_000)));
        xs.extend([0.0, -0.0, 1e-30, -1e-30, 20.0, -20.0, 1e30, -1e30, f32::MIN_POSITIVE, -f32::MIN_POSITIVE]);
        let mut out = vec![0f32; xs.len()];
        gelu_into(&mut out, &xs);
        let mut scalar = vec![0f32; xs.len()];
        gelu_body(&mut scalar, &xs);
        // per unit interval of x: (count, net signed ulp)
        let mut bins = [(0i64, 0i64); 32];
        let (mut worst, mut off) = (0, 0usize);
        for ((&x, &got), &s) in xs.iter().zip(&out).zip(&scalar) {
            assert_eq!(got.to_bits(), s.to_bits(), "vector and scalar paths differ at {x}");
            let want = reference(x);
            if want.abs() < 1e-35 {
                // x < -12.6: the tail is in (or near) the subnormals, computed to an absolute 1e-37 or flushed
                assert!((got - want).abs() < 1e-37, "gelu({x}) = {got:e}, want {want:e}");
                continue;
            }
            assert_eq!(got.is_sign_negative(), want.is_sign_negative(), "gelu({x}) = {got:e}, want {want:e}");
            let d = ulps_away(got, want);
            assert!(d.abs() <= 5, "gelu({x}) = {got:e}, want {want:e} ({d} ulp)");
            worst = worst.max(d.abs());
            off += (d != 0) as usize;
            let bin = &mut bins[(x.clamp(-15.9, 15.9) + 16.0) as usize];
            bin.0 += 1;
            bin.1 += d;
        }
        eprintln!("gelu: {off} of {} off the correctly rounded value, at most {worst} ulp", xs.len());
        assert!(off < xs.len() / 3, "{off} of {} results off", xs.len());
        // no systematic error on any stretch of x (the f32 rounding of 1/√2 alone had put +0.2 ulp on every
        // negative x): errors do not pile up in the MLP's sums
        for (i, &(n, net)) in bins.iter().enumerate().filter(|(_, b)| b.0 > 0) {
            let mean = net as f64 / n as f64;
            assert!(mean.abs() < 0.3, "x in [{}, {}): mean error {mean:.3} ulp", i as i32 - 16, i as i32 - 15);
        }
        assert_eq!(gelu_f32(f32::INFINITY), f32::INFINITY);
        assert_eq!(gelu_grad_f32(f32::INFINITY), 1.0);
        assert_eq!(gelu_grad_f32(f32::NEG_INFINITY), 0.0);
        assert_eq!(gelu_f32(f32::NEG_INFINITY), 0.0);
        assert!(gelu_f32(f32::NAN).is_nan());
    }

    #[test]
    fn gelu_gradient_is_within_a_few_ulp_and_the_vector_path_matches() {
        // Φ(x) + x φ(x) in f64, from libm's double erfc, and the size of its two terms
        let want = |x: f32| {
            let x = x as f64;
            let cdf = 0.5 * candle_core::cpu::erf::erfc_f64(-x * std::f64::consts::FRAC_1_SQRT_2);
            let x_pdf = x * (-0.5 * x * x).exp() / (2.0 * std::f64::consts::PI).sqrt();
            (cdf + x_pdf, cdf + x_pdf.abs())
        };
        let xs: Vec<f32> = (-400_000..=400_000).map(|i| i as f32 * 4e-5).chain([0.0, -0.0, 30.0, -30.0]).collect();
        let grad: Vec<f32> = (0..xs.len()).map(|i| 1.0 + (i % 7) as f32 * 0.25).collect();
        let mut vector = vec![0f32; xs.len()];
        gelu_backward_into(&mut vector, &xs, &grad);
        let mut scalar = vec![0f32; xs.len()];
        gelu_grad_body(&mut scalar, &xs, &grad);
        for ((&x, (&v, &s)), &g) in xs.iter().zip(vector.iter().zip(&scalar)).zip(&grad) {
            assert_eq!(v.to_bits(), s.to_bits(), "vector and scalar paths differ at {x}");
            let (w, terms) = want(x);
            let (w, terms) = (w * g as f64, terms * g as f64);
            // a few ulp of the larger term: the two cancel where the derivative crosses zero (x near -0.75)
            // (past the clamp at |x| = 14 the tails are below f32: an absolute 1e-36)
            assert!((v as f64 - w).abs() <= (3e-7 * terms).max(1e-36 * g as f64), "gelu'({x}) * {g} = {v:e}, want {w:e}");
        }
    }
}
