//! `cv2.resize(..., interpolation=INTER_CUBIC)` for interleaved uint8 images, bit-exact.
//!
//! The opencv-python wheels route 8-bit bicubic resizes through Intel IPP (`ippiResizeCubic`, B=0, C=0.75,
//! replicated border) whenever both source sides are at least 4 pixels; smaller sources fall back to OpenCV's
//! own fixed-point kernel. Both are re-implemented here. The IPP arithmetic was established empirically
//! against the wheel (see scripts/make_preprocess_fixtures.py and fixtures/preprocess/README.md):
//! per-tap f32 distances, kernel in f64, a horizontal f32 FMA chain (another pairing at the border
//! columns), a pairwise vertical f32 sum, round-half-even.

/// Below this source side length IPP declines and OpenCV uses its own fixed-point path.
const IPP_MIN_SIDE: usize = 4;

/// OpenCV's `INTER_RESIZE_COEF_BITS`: fixed-point weights are scaled by 2^11.
const COEF_BITS: i32 = 11;
const COEF_SCALE: f32 = (1 << COEF_BITS) as f32;

/// Lanes of the SSE `v_int16` OpenCV uses for the vectorised (float) part of its vertical cubic pass.
const CV_VLANES_I16: usize = 8;

pub fn resize_cubic(src: &[u8], sw: usize, sh: usize, cn: usize, dw: usize, dh: usize) -> Vec<u8> {
    if sw < IPP_MIN_SIDE || sh < IPP_MIN_SIDE {
        opencv_cubic(src, sw, sh, cn, dw, dh)
    } else {
        ipp_cubic(src, sw, sh, cn, dw, dh)
    }
}

/// The Keys kernel (a = -0.75) on |t| < 1, evaluated in f64 as IPP does.
fn inner(t: f64) -> f64 {
    (1.25 * t - 2.25) * t * t + 1.0
}

/// The Keys kernel on 1 <= |t| < 2.
fn outer(t: f64) -> f64 {
    ((-0.75 * t + 3.75) * t - 6.0) * t + 3.0
}

/// Source taps (clamped = replicated border), f32 weights, and whether a tap was clamped, IPP style.
fn ipp_taps(src: usize, dst: usize) -> Vec<([usize; 4], [f32; 4], bool)> {
    let scale = src as f64 / dst as f64;
    (0..dst)
        .map(|x| {
            let fx = (x as f64 + 0.5) * scale - 0.5;
            let sx = fx.floor();
            let f = (fx - sx) as f32;
            // IPP measures all four distances on the f32 grid of t0 = 1 + f.
            let t0 = 1.0f32 + f;
            let t1 = t0 - 1.0;
            let t2 = 2.0f32 - t0;
            let t3 = 2.0f32 - f;
            let w = [outer(t0 as f64) as f32, inner(t1 as f64) as f32, inner(t2 as f64) as f32, outer(t3 as f64) as f32];
            let idx = std::array::from_fn(|k| clamp_index(sx as i64 - 1 + k as i64, src));
            let border = sx < 1.0 || sx as i64 + 2 > src as i64 - 1;
            (idx, w, border)
        })
        .collect()
}

fn clamp_index(i: i64, n: usize) -> usize {
    i.clamp(0, n as i64 - 1) as usize
}

fn ipp_cubic(src: &[u8], sw: usize, sh: usize, cn: usize, dw: usize, dh: usize) -> Vec<u8> {
    let xt = ipp_taps(sw, dw);
    let yt = ipp_taps(sh, dh);
    // Horizontal pass into an f32 buffer. Inside: p = s0*w0, then three fused multiply-adds. Columns with a
    // replicated tap take IPP 2021's border path, which pairs the taps as fma(s0,w0,s2*w2) + fma(s3,w3,s1*w1)
    // (fitted: it removes all border mismatches but about one near-tie in 10^6 values, see the README).
    let row = dw * cn;
    let mut tmp = vec![0f32; sh * row];
    for y in 0..sh {
        let s = &src[y * sw * cn..(y + 1) * sw * cn];
        let d = &mut tmp[y * row..(y + 1) * row];
        for (x, (idx, w, border)) in xt.iter().enumerate() {
            for c in 0..cn {
                let v = |k: usize| s[idx[k] * cn + c] as f32;
                d[x * cn + c] = if *border {
                    v(0).mul_add(w[0], v(2) * w[2]) + v(3).mul_add(w[3], v(1) * w[1])
                } else {
                    let mut acc = v(0) * w[0];
                    acc = v(1).mul_add(w[1], acc);
                    acc = v(2).mul_add(w[2], acc);
                    v(3).mul_add(w[3], acc)
                };
            }
        }
    }
    // Vertical pass: fma(v0, w0, v1*w1) + fma(v2, w2, v3*w3).
    let mut out = vec![0u8; dh * row];
    for (y, (idx, w, _)) in yt.iter().enumerate() {
        let r: [&[f32]; 4] = std::array::from_fn(|k| &tmp[idx[k] * row..(idx[k] + 1) * row]);
        let o = &mut out[y * row..(y + 1) * row];
        for i in 0..row {
            let a = r[0][i].mul_add(w[0], r[1][i] * w[1]);
            let b = r[2][i].mul_add(w[2], r[3][i] * w[3]);
            o[i] = saturate_u8_f32(a + b);
        }
    }
    out
}

/// Round half to even (the SIMD `cvtps2dq` OpenCV and IPP use) and saturate to u8.
pub(crate) fn saturate_u8_f32(v: f32) -> u8 {
    let r = v.round_ties_even();
    if r.is_nan() {
        0
    } else {
        r.clamp(0.0, 255.0) as u8
    }
}

/// OpenCV `interpolateCubic` in f32, operation by operation.
fn cv_cubic_coeffs(x: f32) -> [f32; 4] {
    const A: f32 = -0.75;
    let c0 = ((A * (x + 1.0) - 5.0 * A) * (x + 1.0) + 8.0 * A) * (x + 1.0) - 4.0 * A;
    let c1 = ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0;
    let c2 = ((A + 2.0) * (1.0 - x) - (A + 3.0)) * (1.0 - x) * (1.0 - x) + 1.0;
    let c3 = 1.0 - c0 - c1 - c2;
    [c0, c1, c2, c3]
}

/// `saturate_cast<short>(float)`: round half to even, then clamp.
fn cv_round_i16(v: f32) -> i16 {
    v.round_ties_even().clamp(i16::MIN as f32, i16::MAX as f32) as i16
}

/// Fixed-point taps of OpenCV's generic cubic path: (first tap index, 11-bit weights).
fn cv_taps(src: usize, dst: usize) -> Vec<(i64, [i16; 4])> {
    let scale = 1.0 / (dst as f64 / src as f64);
    (0..dst)
        .map(|d| {
            let mut f = ((d as f64 + 0.5) * scale - 0.5) as f32;
            let s = f.floor();
            f -= s;
            let c = cv_cubic_coeffs(f);
            (s as i64 - 1, c.map(|v| cv_round_i16(v * COEF_SCALE)))
        })
        .collect()
}

/// OpenCV's own INTER_CUBIC for CV_8U (HResizeCubic + VResizeCubic with its SSE float part).
fn opencv_cubic(src: &[u8], sw: usize, sh: usize, cn: usize, dw: usize, dh: usize) -> Vec<u8> {
    let xt = cv_taps(sw, dw);
    let yt = cv_taps(sh, dh);
    let row = dw * cn;
    let mut tmp = vec![0i32; sh * row];
    for y in 0..sh {
        let s = &src[y * sw * cn..(y + 1) * sw * cn];
        for (x, (s0, w)) in xt.iter().enumerate() {
            for c in 0..cn {
                let mut acc = 0i32;
                for k in 0..4 {
                    let sx = clamp_index(s0 + k as i64, sw);
                    acc = acc.wrapping_add((s[sx * cn + c] as i32).wrapping_mul(w[k] as i32));
                }
                tmp[y * row + x * cn + c] = acc;
            }
        }
    }
    let vec_end = if row >= CV_VLANES_I16 { row - row % CV_VLANES_I16 } else { 0 };
    let scale = 1.0f32 / (COEF_SCALE * COEF_SCALE);
    let mut out = vec![0u8; dh * row];
    for (y, (s0, b)) in yt.iter().enumerate() {
        let r: [&[i32]; 4] = std::array::from_fn(|k| {
            let sy = clamp_index(s0 + k as i64, sh);
            &tmp[sy * row..(sy + 1) * row]
        });
        let bf = b.map(|v| v as f32 * scale);
        let o = &mut out[y * row..(y + 1) * row];
        for i in 0..row {
            o[i] = if i < vec_end {
                // v_muladd nests right to left: s0*b0 + (s1*b1 + (s2*b2 + s3*b3)), no FMA on the SSE baseline.
                let t = r[2][i] as f32 * bf[2] + r[3][i] as f32 * bf[3];
                let t = r[1][i] as f32 * bf[1] + t;
                saturate_u8_f32(r[0][i] as f32 * bf[0] + t)
            } else {
                let acc = (0..4).fold(0i32, |a, k| a.wrapping_add(r[k][i].wrapping_mul(b[k] as i32)));
                (acc.wrapping_add(1 << (2 * COEF_BITS - 1)) >> (2 * COEF_BITS)).clamp(0, 255) as u8
            };
        }
    }
    out
}
