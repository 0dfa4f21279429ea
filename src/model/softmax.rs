//! The softmax of one row of attention scores, the CPU attention's inner loop (a quarter of the backbone's time
//! with a scalar `expf`).
//!
//! `exp` is evaluated in f64 (range reduction by ln 2, degree-11 Taylor polynomial, relative error < 2e-14) and
//! rounded once to f32: the correctly rounded result unless the exact one lies within 2e-14 (relative) of a
//! rounding midpoint, so it agrees with a good libm `expf` to the last bit almost always. Branch-free, it
//! vectorises (AVX-512 or AVX2 picked at run time, SSE2 otherwise; no contraction into FMAs, so every path gives
//! the same bits). The row sum accumulates in f64.

const LOG2E: f64 = std::f64::consts::LOG2_E;
const LN2: f64 = std::f64::consts::LN_2;
/// 1.5 * 2^52: adding and subtracting it rounds an f64 of magnitude < 2^51 to the nearest integer
const ROUND: f64 = 6_755_399_441_055_744.0;
/// e^x is 0 in f32 below -104 (e^-104 < half the smallest subnormal) and infinite above 89
const LO: f64 = -104.0;
const HI: f64 = 89.0;

/// 1/n! for n = 11 down to 0
const TAYLOR: [f64; 12] = [
    1.0 / 39_916_800.0, 1.0 / 3_628_800.0, 1.0 / 362_880.0, 1.0 / 40_320.0, 1.0 / 5_040.0, 1.0 / 720.0,
    1.0 / 120.0, 1.0 / 24.0, 1.0 / 6.0, 0.5, 1.0, 1.0,
];

/// e^x in f64 for x in [LO, HI] (NaN stays NaN).
#[inline(always)]
pub(crate) fn exp_f64(x: f64) -> f64 {
    let x = if x < LO { LO } else if x > HI { HI } else { x };
    let shifted = x * LOG2E + ROUND;
    let k = shifted - ROUND; // round(x / ln 2)
    let r = x - k * LN2; // |r| <= ln2 / 2; k * LN2 is exact to ~1e-16 relative for |k| < 2^8
    // Taylor series to r^11 (the remainder r^12/12! < 1e-14 on |r| <= 0.347), in Estrin's form: a dependency
    // chain of 5 steps instead of Horner's 11, which left the vector units waiting
    let c = |n: usize| TAYLOR[11 - n];
    let (r2, r4) = (r * r, r * r * (r * r));
    let q0 = (c(0) + c(1) * r) + (c(2) + c(3) * r) * r2;
    let q1 = (c(4) + c(5) * r) + (c(6) + c(7) * r) * r2;
    let q2 = (c(8) + c(9) * r) + (c(10) + c(11) * r) * r2;
    let p = (q0 + q1 * r4) + q2 * (r4 * r4);
    // 2^k from the low bits of `shifted` (which hold k as a two's-complement integer)
    let k_int = shifted.to_bits().wrapping_sub(ROUND.to_bits()) as i64;
    p * f64::from_bits(((k_int + 1023) as u64) << 52)
}

/// Lanes processed together: two AVX-512 (four AVX2) vectors of f64.
const LANES: usize = 16;

#[inline(always)]
fn softmax_row_body(row: &mut [f32], scale: f32) {
    // the same f32 max and shift as the composed softmax; exp and the sum in f64
    // `for` loops throughout: `fold` / `for_each` would be separate functions, compiled without the caller's
    // target features
    let mut max = f32::NEG_INFINITY;
    for &x in row.iter() {
        max = max.max(x);
    }
    let max = max * scale;
    let mut acc = [0f64; LANES];
    let mut chunks = row.chunks_exact_mut(LANES);
    for chunk in &mut chunks {
        for (x, a) in chunk.iter_mut().zip(acc.iter_mut()) {
            let e = exp_f64((*x * scale - max) as f64);
            *x = e as f32;
            *a += e;
        }
    }
    let mut sum: f64 = acc.iter().sum();
    for x in chunks.into_remainder() {
        let e = exp_f64((*x * scale - max) as f64);
        *x = e as f32;
        sum += e;
    }
    let inv = (1.0 / sum) as f32;
    for x in row.iter_mut() {
        *x *= inv;
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn softmax_row_avx512(row: &mut [f32], scale: f32) {
    softmax_row_body(row, scale)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn softmax_row_avx2(row: &mut [f32], scale: f32) {
    softmax_row_body(row, scale)
}

/// The widest vector unit this CPU has, looked up once.
#[cfg(target_arch = "x86_64")]
pub(crate) fn vector_unit() -> Simd {
    static DETECTED: std::sync::OnceLock<Simd> = std::sync::OnceLock::new();
    *DETECTED.get_or_init(|| {
        if is_x86_feature_detected!("avx512f") {
            Simd::Avx512
        } else if is_x86_feature_detected!("avx2") {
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

/// `row <- softmax(row * scale)` in place (the same bits on every vector unit: the arithmetic is not contracted).
/// Measured here (one row of 1542, Xeon @ 2.0 GHz): 3.3 ns per element with AVX-512, 5.6 with AVX2, 7.1 for the
/// scalar `expf` loop it replaced.
pub fn softmax_row(row: &mut [f32], scale: f32) {
    #[cfg(target_arch = "x86_64")]
    match vector_unit() {
        // SAFETY: the CPU has the feature (detected at run time)
        Simd::Avx512 => return unsafe { softmax_row_avx512(row, scale) },
        Simd::Avx2 => return unsafe { softmax_row_avx2(row, scale) },
        Simd::Baseline => {}
    }
    softmax_row_body(row, scale)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// ulp distance between two finite f32 of the same sign
    fn ulps(a: f32, b: f32) -> u32 {
        (a.to_bits() as i64 - b.to_bits() as i64).unsigned_abs() as u32
    }

    #[test]
    fn exp_is_correctly_rounded_against_f64_libm() {
        // every 997th f32 in [-104, 89] (by bit pattern: all magnitudes alike), plus the edges
        let mut worst = 0;
        let mut off = 0usize;
        let mut n = 0usize;
        let mut libm_off = 0usize;
        let negatives = (0x8000_0000u32..=(-104f32).to_bits()).step_by(997).map(f32::from_bits);
        let positives = (0..=89f32.to_bits()).step_by(997).map(f32::from_bits);
        for x in negatives.chain(positives).chain([0.0, -0.0, -104.0, 88.7, -87.3, -103.2]) {
            let ours = exp_f64(x as f64) as f32;
            let exact = (x as f64).exp() as f32;
            let d = ulps(ours, exact);
            worst = worst.max(d);
            off += (d != 0) as usize;
            libm_off += (ours != x.exp()) as usize;
            n += 1;
        }
        eprintln!("exp: {n} arguments, {off} differ from the rounded f64 exp, {libm_off} from f32::exp (max {worst} ulp)");
        assert!(worst <= 1, "exp: {worst} ulps from the rounded f64 exp");
        assert!(off * 100_000 < n, "exp: {off} of {n} differ from the rounded f64 exp");
        assert_eq!(exp_f64(-1000.0) as f32, 0.0);
        assert_eq!(exp_f64(1000.0) as f32, f32::INFINITY);
        assert!(exp_f64(f64::NAN).is_nan());
    }

    #[test]
    fn softmax_row_matches_the_f64_formula_on_every_path() {
        let mut state = 7u64;
        let mut next = || {
            state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((state >> 40) as f32 / (1u64 << 24) as f32 - 0.5) * 40.0
        };
        for len in [1, 7, 8, 9, 257, 1542] {
            let row: Vec<f32> = (0..len).map(|_| next()).collect();
            let scale = 0.125f32;
            let max = row.iter().fold(f32::NEG_INFINITY, |m, &x| m.max(x)) * scale;
            let e: Vec<f64> = row.iter().map(|&x| ((x * scale - max) as f64).exp()).collect();
            let sum: f64 = e.iter().sum();
            let mut paths = vec![row.clone(); 2];
            softmax_row(&mut paths[0], scale);
            softmax_row_body(&mut paths[1], scale);
            #[cfg(target_arch = "x86_64")]
            if is_x86_feature_detected!("avx2") {
                paths.push(row.clone());
                unsafe { softmax_row_avx2(paths.last_mut().unwrap(), scale) };
            }
            let bits = |v: &Vec<f32>| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert!(paths.iter().all(|p| bits(p) == bits(&paths[0])), "len {len}: the vector paths disagree");
            for got in &paths {
                for (g, e) in got.iter().zip(&e) {
                    let want = (e / sum) as f32;
                    assert!((g - want).abs() <= 2.0 * f32::EPSILON * want.max(f32::MIN_POSITIVE), "len {len}: {g} vs {want}");
                }
            }
        }
    }
}
