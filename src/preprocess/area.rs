//! `cv2.resize(..., interpolation=INTER_AREA)` for interleaved uint8 images, bit-exact with OpenCV 4.x
//! (IPP does not take INTER_AREA: its "super sampling" is not OpenCV-exact, so the wheel never uses it).
//!
//! Three paths, chosen as `cv::hal::resize` does:
//! - both scales integer: block average ("area fast"), with a `(sum + 2) >> 2` special case for 2x2;
//! - both scales >= 1: exact area weights (`computeResizeAreaTab`) accumulated in f32;
//! - otherwise (any axis enlarged): fixed-point bilinear with OpenCV's "area mode" coordinates.

use super::cubic::saturate_u8_f32;

pub fn resize_area(src: &[u8], sw: usize, sh: usize, cn: usize, dw: usize, dh: usize) -> Vec<u8> {
    let inv_x = dw as f64 / sw as f64;
    let inv_y = dh as f64 / sh as f64;
    let scale_x = 1.0 / inv_x;
    let scale_y = 1.0 / inv_y;
    // saturate_cast<int>(double) rounds half to even.
    let iscale_x = scale_x.round_ties_even();
    let iscale_y = scale_y.round_ties_even();
    let is_area_fast = (scale_x - iscale_x).abs() < f64::EPSILON && (scale_y - iscale_y).abs() < f64::EPSILON;
    if scale_x >= 1.0 && scale_y >= 1.0 {
        if is_area_fast {
            return area_fast(src, sw, cn, dw, dh, iscale_x as usize, iscale_y as usize);
        }
        return area_general(src, sw, sh, cn, dw, dh, scale_x, scale_y);
    }
    linear_area_mode(src, sw, sh, cn, dw, dh, inv_x, inv_y)
}

/// Integer block averaging. With exact integer scales every block lies inside the source.
fn area_fast(src: &[u8], sw: usize, cn: usize, dw: usize, dh: usize, kx: usize, ky: usize) -> Vec<u8> {
    let row = dw * cn;
    let area = kx * ky;
    let scale = 1.0f32 / area as f32;
    let mut out = vec![0u8; dh * row];
    for dy in 0..dh {
        for dx in 0..dw {
            for c in 0..cn {
                let mut sum = 0i32;
                for sy in 0..ky {
                    for sx in 0..kx {
                        sum += src[((dy * ky + sy) * sw + dx * kx + sx) * cn + c] as i32;
                    }
                }
                out[dy * row + dx * cn + c] = if kx == 2 && ky == 2 {
                    ((sum + 2) >> 2) as u8
                } else {
                    saturate_u8_f32(sum as f32 * scale)
                };
            }
        }
    }
    out
}

/// One entry of OpenCV's `DecimateAlpha` table: source index, destination index, weight.
struct Decimate {
    si: usize,
    di: usize,
    alpha: f32,
}

/// `computeResizeAreaTab`: the fraction of each source cell covered by each destination cell.
fn area_tab(ssize: usize, dsize: usize, scale: f64) -> Vec<Decimate> {
    let mut tab = Vec::with_capacity(ssize * 2);
    for dx in 0..dsize {
        let fsx1 = dx as f64 * scale;
        let fsx2 = fsx1 + scale;
        let cell = scale.min(ssize as f64 - fsx1);
        let mut sx1 = fsx1.ceil() as i64;
        let mut sx2 = fsx2.floor() as i64;
        sx2 = sx2.min(ssize as i64 - 1);
        sx1 = sx1.min(sx2);
        if sx1 as f64 - fsx1 > 1e-3 {
            tab.push(Decimate { si: (sx1 - 1) as usize, di: dx, alpha: ((sx1 as f64 - fsx1) / cell) as f32 });
        }
        for sx in sx1..sx2 {
            tab.push(Decimate { si: sx as usize, di: dx, alpha: (1.0 / cell) as f32 });
        }
        if fsx2 - sx2 as f64 > 1e-3 {
            let w = (fsx2 - sx2 as f64).min(1.0).min(cell) / cell;
            tab.push(Decimate { si: sx2 as usize, di: dx, alpha: w as f32 });
        }
    }
    tab
}

/// `ResizeArea_Invoker<uchar, float>`: per source row a weighted f32 row sum, then a weighted f32 column sum.
#[allow(clippy::too_many_arguments)]
fn area_general(src: &[u8], sw: usize, sh: usize, cn: usize, dw: usize, dh: usize, scale_x: f64, scale_y: f64) -> Vec<u8> {
    let xtab = area_tab(sw, dw, scale_x);
    let ytab = area_tab(sh, dh, scale_y);
    let row = dw * cn;
    let mut out = vec![0u8; dh * row];
    let mut buf = vec![0f32; row];
    let mut sum = vec![0f32; row];
    let mut j = 0;
    while j < ytab.len() {
        let dy = ytab[j].di;
        let mut first = true;
        while j < ytab.len() && ytab[j].di == dy {
            let beta = ytab[j].alpha;
            let s = &src[ytab[j].si * sw * cn..(ytab[j].si + 1) * sw * cn];
            buf.iter_mut().for_each(|b| *b = 0.0);
            for e in &xtab {
                for c in 0..cn {
                    buf[e.di * cn + c] += s[e.si * cn + c] as f32 * e.alpha;
                }
            }
            if first {
                sum.iter_mut().zip(&buf).for_each(|(s, b)| *s = beta * b);
                first = false;
            } else {
                sum.iter_mut().zip(&buf).for_each(|(s, b)| *s += beta * b);
            }
            j += 1;
        }
        for (o, s) in out[dy * row..(dy + 1) * row].iter_mut().zip(&sum) {
            *o = saturate_u8_f32(*s);
        }
    }
    out
}

/// `saturate_cast<short>(float)`.
fn round_i16(v: f32) -> i32 {
    v.round_ties_even().clamp(i16::MIN as f32, i16::MAX as f32) as i32
}

/// Area-mode source position: integer cell and the f32 fraction OpenCV derives from it.
fn area_mode_coord(d: usize, scale: f64, inv_scale: f64) -> (i64, f32) {
    let s = (d as f64 * scale).floor() as i64;
    let f = ((d + 1) as f64 - (s + 1) as f64 * inv_scale) as f32;
    let f = if f <= 0.0 { 0.0 } else { f - f.floor() };
    (s, f)
}

/// OpenCV's generic fixed-point bilinear (`HResizeLinear` + `VResizeLinear<uchar,int,short>`) with INTER_AREA
/// coordinates: what INTER_AREA does when an axis is enlarged.
#[allow(clippy::too_many_arguments)]
fn linear_area_mode(src: &[u8], sw: usize, sh: usize, cn: usize, dw: usize, dh: usize, inv_x: f64, inv_y: f64) -> Vec<u8> {
    const ONE: i32 = 1 << 11;
    let (scale_x, scale_y) = (1.0 / inv_x, 1.0 / inv_y);
    // Horizontal taps: past the right edge the source is read once with weight ONE.
    let xt: Vec<(usize, Option<[i32; 2]>)> = (0..dw)
        .map(|dx| {
            let (sx, f) = area_mode_coord(dx, scale_x, inv_x);
            if sx + 1 >= sw as i64 {
                ((sx.min(sw as i64 - 1)) as usize, None)
            } else {
                (sx as usize, Some([round_i16((1.0 - f) * ONE as f32), round_i16(f * ONE as f32)]))
            }
        })
        .collect();
    let row = dw * cn;
    let mut tmp = vec![0i32; sh * row];
    for y in 0..sh {
        let s = &src[y * sw * cn..(y + 1) * sw * cn];
        for (dx, (sx, w)) in xt.iter().enumerate() {
            for c in 0..cn {
                tmp[y * row + dx * cn + c] = match w {
                    Some([a0, a1]) => s[sx * cn + c] as i32 * a0 + s[(sx + 1) * cn + c] as i32 * a1,
                    None => s[sx * cn + c] as i32 * ONE,
                };
            }
        }
    }
    let mut out = vec![0u8; dh * row];
    for dy in 0..dh {
        let (sy, f) = area_mode_coord(dy, scale_y, inv_y);
        let b0 = round_i16((1.0 - f) * ONE as f32);
        let b1 = round_i16(f * ONE as f32);
        let r0 = sy.clamp(0, sh as i64 - 1) as usize;
        let r1 = (sy + 1).clamp(0, sh as i64 - 1) as usize;
        for i in 0..row {
            // VResizeLinear<uchar, int, short>: pre-shift by 4, take the high 16 bits, round by 2 bits.
            let a = (b0 * (tmp[r0 * row + i] >> 4)) >> 16;
            let b = (b1 * (tmp[r1 * row + i] >> 4)) >> 16;
            out[dy * row + i] = ((a + b + 2) >> 2).clamp(0, 255) as u8;
        }
    }
    out
}
