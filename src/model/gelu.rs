//! The exact (erf) GELU of the ViT blocks' MLPs, `x Φ(x)`, evaluated in f64 and rounded once to f32.
//!
//! `Φ(x) = ½ erfc(-x/√2)` with `erfc(a) = t · exp(-a² + P(t))`, `t = 1 / (1 + a/2)` for `a = |x|/√2 ≤ 10`
//! (Numerical Recipes' form; P of degree 14 fitted here to `ln(erfc(a) e^{a²} / t)` by least squares against
//! 40-digit mpmath values: relative error of erfc < 2e-11 on the whole range) and `vecmath::exp_f64`
//! (relative error < 2e-14). Working from erfc on both sides avoids the cancellation of `1 + erf(x/√2)`
//! for negative x, so the result is the correctly rounded GELU except within ~1e-10 of a rounding midpoint.
//! Branch-free, it vectorises (AVX-512 or AVX2 picked at run time, the same bits on every path): 5.0 ns per
//! element on one AVX2 core here (AMD EPYC, Zen 3) against 23 ns for the scalar libm `erff` formula it replaced.

use super::vecmath::{exp_f64, widest_vector_unit};

/// P(t), lowest degree first.
#[rustfmt::skip]
const P: [f64; 15] = [
    -1.265510464180159, 0.9999462590040487, 0.37575206116104676, 0.07748234220367811, -0.05965163802364959,
    -0.19791683258136844, -0.18565354841582668, 1.1009184308474396, -3.714263926205615, 8.336295692208957,
    -11.269327291365547, 9.353892402803293, -4.742986855322634, 1.3620343176322216, -0.17101094978445222,
];

/// Beyond this `a` (the end of the fit), x Φ(x) is x (x > 0) or 0 (x < 0: the exact value is at most a few of
/// f32's smallest subnormals, flushed).
const A_MAX: f64 = 10.0;

#[inline(always)]
fn gelu_f64(x: f32) -> f32 {
    let x = x as f64;
    let a = x.abs() * std::f64::consts::FRAC_1_SQRT_2;
    let t = 1.0 / a.mul_add(0.5, 1.0);
    // Estrin's scheme: a dependency chain of 5 steps instead of Horner's 14; explicit FMAs (exact, so every
    // path gives the same bits)
    let (t2, t4) = (t * t, t * t * (t * t));
    let e = |i: usize| P[2 * i + 1].mul_add(t, P[2 * i]);
    let (q0, q1, q2, q3) = (e(1).mul_add(t2, e(0)), e(3).mul_add(t2, e(2)), e(5).mul_add(t2, e(4)), P[14].mul_add(t2, e(6)));
    let p = q3.mul_add(t4, q2).mul_add(t4 * t4, q1.mul_add(t4, q0));
    let erfc = if a > A_MAX { 0.0 } else { t * exp_f64((-a).mul_add(a, p)) };
    let half_tail = 0.5 * erfc; // Φ(-|x|)
    let cdf = if x >= 0.0 { 1.0 - half_tail } else { half_tail };
    (x * cdf) as f32
}

#[inline(always)]
fn gelu_body(out: &mut [f32], src: &[f32]) {
    // a `for` loop, not `for_each`: the latter's fold is a separate function, compiled without the caller's
    // target features
    for (o, &x) in out.iter_mut().zip(src) {
        *o = gelu_f64(x);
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

    #[test]
    fn gelu_is_correctly_rounded_on_a_dense_sweep_and_the_edges() {
        let mut xs: Vec<f32> = (-2_000_000..=2_000_000).map(|i| i as f32 * 8e-6).collect(); // [-16, 16]
        xs.extend([0.0, -0.0, 1e-30, -1e-30, 20.0, -20.0, 1e30, -1e30, f32::INFINITY, f32::MIN_POSITIVE]);
        let mut out = vec![0f32; xs.len()];
        gelu_into(&mut out, &xs);
        let mut scalar = vec![0f32; xs.len()];
        gelu_body(&mut scalar, &xs);
        let mut mismatches = 0;
        for ((&x, &got), &s) in xs.iter().zip(&out).zip(&scalar) {
            assert_eq!(got.to_bits(), s.to_bits(), "vector and scalar paths differ at {x}");
            let want = reference(x);
            if want.abs() < 1e-43 {
                // x < -14.1: the last few subnormals are flushed to zero
                assert!((got - want).abs() < 1e-43, "gelu({x}) = {got}, want {want}");
            } else if got != want {
                // otherwise at most a neighbouring float, rarely
                let ulps = (got.to_bits() as i64 - want.to_bits() as i64).abs();
                assert!(ulps <= 1, "gelu({x}) = {got}, want {want}");
                mismatches += 1;
            }
        }
        // an error below 2e-11 relative can only flip roundings that close to a midpoint (208 of the 4M here)
        assert!(mismatches < xs.len() / 10_000, "{mismatches} results one ulp off");
        assert!(gelu_f64(f32::NAN).is_nan());
    }
}
