//! Niantic's `.spz`, version 3 (read by the spz library, Spark, SuperSplat / splat-transform): one gzip stream
//! holding a 16-byte little-endian header `{u32 magic "NGSP", u32 version 3, u32 count, u8 SH degree,
//! u8 fractional bits, u8 flags, u8 reserved}` and then each attribute for all Gaussians in turn: positions
//! (3 × 24-bit signed fixed point), alphas (u8), colours (f_dc·0.15·255 + 127.5, u8 × 3), scales
//! ((ln s + 10)·16, u8 × 3), rotations (the normalised xyzw quaternion's smallest three: a 2-bit index of the
//! largest |component|, then per other component a sign bit and 9 bits of |q|/√½, in a u32) and SH bands 1..
//! (x·128 + 128 in u8, coefficient-major with the channel inner, band 1 kept to 5 bits, higher bands to 4: the
//! library's defaults, so no extension record is needed).
//!
//! Axes: the format stores RUB (x right, y up, z back, as three.js / OpenGL), so the OpenCV world (RDF) is
//! turned 180° about x: positions (x, −y, −z), quaternions (w, x, −y, −z), and the SH coefficients of the basis
//! functions that are odd under (y, z) → (−y, −z) change sign. The spz library does the same with `PackOptions.from = RDF`.
//!
//! Quantisation (the bounds the round-trip test holds the decoder to): position 2^−fb/2 (fb = 12 fractional
//! bits, fewer only when the scene reaches past ±2048), alpha 0.5/255, f_dc 0.5/(0.15·255) inside ±3.33 (clamped
//! outside), ln scale 1/32 inside [−10, 5.9], rotation components 0.71/511 before the largest is re-derived,
//! SH 4.5/128 (band 1) and 8.5/128 (bands 2-3: rounding to 1/128, then to a bucket centre) inside [−1, 1).

use std::io::{Read, Write};

use anyhow::{bail, ensure, Context, Result};
use flate2::{read::GzDecoder, write::GzEncoder, Compression};
use splat_wgpu::Gaussians;

use super::gaussians::{to_u8, unit_wxyz};

const MAGIC: u32 = 0x5053_474e;
const VERSION: u32 = 3;
const HEADER_LEN: usize = 16;
/// f_dc is stored as this times 255 around 127.5 (not C0: the format leaves head-room outside [0, 1]).
const COLOUR_SCALE: f32 = 0.15;
const SQRT_1_2: f32 = std::f32::consts::FRAC_1_SQRT_2;
const MAX_FRACTIONAL_BITS: u8 = 12;

/// RDF → RUB flips y and z (its own inverse).
const FLIP_POSITION: [f32; 3] = [1.0, -1.0, -1.0];
/// Sign of each SH basis 1..15 (INRIA order) under y → −y, z → −z: band 1 (y, z, x), band 2 (xy, yz, 3z²−1,
/// xz, x²−y²), band 3 (y(3x²−y²), xyz, y(5z²−1), z(5z²−3), x(5z²−1), z(x²−y²), x(x²−3y²)).
const FLIP_SH: [f32; 15] = [-1., -1., 1., -1., 1., 1., -1., 1., -1., 1., -1., -1., 1., -1., 1.];

/// The spz library's SH quantiser: 8 bits around 128, then rounded to a bucket centre of `bucket` steps.
fn quantize_sh(x: f32, bucket: i32) -> u8 {
    let q = (x * 128.0).round() as i32 + 128;
    ((q + bucket / 2) / bucket * bucket).clamp(0, 255) as u8
}

/// Fractional bits for the positions: 12 (0.24 mm at metre scale) unless the largest coordinate needs fewer.
fn fractional_bits(g: &Gaussians) -> Result<u8> {
    let max = g.means.iter().flatten().fold(0.0f64, |m, &v| m.max((v as f64).abs()));
    let limit = ((1 << 23) - 1) as f64;
    (0..=MAX_FRACTIONAL_BITS)
        .rev()
        .find(|&fb| (max * (1u32 << fb) as f64).round() <= limit)
        .with_context(|| format!("a Gaussian lies {max} from the origin, past the ±{limit} that 24-bit spz positions hold"))
}

/// Smallest-three packing of a unit quaternion in the format's (x, y, z, w) order.
fn pack_rotation(q: [f32; 4]) -> [u8; 4] {
    let largest = (1..4).fold(0, |m, i| if q[i].abs() > q[m].abs() { i } else { m });
    // q and −q are the same rotation: make the largest positive, so only the others' signs are stored
    let negate = q[largest] < 0.0;
    let mut comp = largest as u32;
    for (_, &v) in q.iter().enumerate().filter(|&(i, _)| i != largest) {
        let sign = ((v < 0.0) ^ negate) as u32;
        let mag = ((511.0 * (v.abs() / SQRT_1_2) + 0.5) as u32).min(511);
        comp = (comp << 10) | (sign << 9) | mag;
    }
    comp.to_le_bytes()
}

fn unpack_rotation(b: &[u8]) -> [f32; 4] {
    let mut comp = u32::from_le_bytes([b[0], b[1], b[2], b[3]]);
    let largest = (comp >> 30) as usize;
    let mut q = [0.0f32; 4];
    // the last component packed sits in the lowest bits
    for i in (0..4).rev().filter(|&i| i != largest) {
        let mag = SQRT_1_2 * (comp & 511) as f32 / 511.0;
        q[i] = if (comp >> 9) & 1 == 1 { -mag } else { mag };
        comp >>= 10;
    }
    q[largest] = (1.0 - q.iter().map(|v| v * v).sum::<f32>()).max(0.0).sqrt();
    q
}

/// Encodes Gaussians (activated opacities, linear scales, wxyz quaternions, OpenCV world) as a version-3 `.spz`.
pub fn to_spz_bytes(g: &Gaussians) -> Result<Vec<u8>> {
    g.validate()?;
    ensure!(g.means.iter().flatten().all(|v| v.is_finite()), "spz: a Gaussian has a non-finite position");
    let (n, k) = (g.len(), g.num_sh());
    let count = u32::try_from(n).context("spz holds at most 2^32 - 1 Gaussians")?;
    let fb = fractional_bits(g)?;
    let mut raw = Vec::with_capacity(HEADER_LEN + n * (20 + 3 * (k - 1)));
    raw.extend_from_slice(&MAGIC.to_le_bytes());
    raw.extend_from_slice(&VERSION.to_le_bytes());
    raw.extend_from_slice(&count.to_le_bytes());
    raw.extend_from_slice(&[g.sh_degree as u8, fb, 0, 0]);
    let unit = (1u32 << fb) as f32;
    for p in &g.means {
        for (v, flip) in p.iter().zip(FLIP_POSITION) {
            raw.extend_from_slice(&((flip * v * unit).round() as i32).to_le_bytes()[..3]);
        }
    }
    raw.extend(g.opacities.iter().map(|&o| to_u8(o * 255.0)));
    for i in 0..n {
        raw.extend(g.sh[i * k].map(|dc| to_u8(dc * (COLOUR_SCALE * 255.0) + 127.5)));
    }
    for s in &g.scales {
        raw.extend(s.map(|s| to_u8((s.ln() + 10.0) * 16.0)));
    }
    for &q in &g.quats_wxyz {
        let [w, x, y, z] = unit_wxyz(q);
        raw.extend(pack_rotation([x, -y, -z, w]));
    }
    for i in 0..n {
        for kk in 1..k {
            let bucket = if kk < 4 { 1 << 3 } else { 1 << 4 };
            raw.extend(g.sh[i * k + kk].map(|v| quantize_sh(FLIP_SH[kk - 1] * v, bucket)));
        }
    }
    let mut gz = GzEncoder::new(Vec::with_capacity(raw.len() / 2), Compression::default());
    gz.write_all(&raw)?;
    Ok(gz.finish()?)
}

/// Decodes a version-2 or -3 `.spz` back to Gaussians in the OpenCV world (the inverse of [`to_spz_bytes`]).
/// `name` (the file) is named in every error.
pub fn parse_spz(bytes: &[u8], name: &str) -> Result<Gaussians> {
    let mut raw = Vec::new();
    GzDecoder::new(bytes).read_to_end(&mut raw).with_context(|| format!("{name}: not a gzip stream (spz versions 2-3)"))?;
    ensure!(raw.len() >= HEADER_LEN, "{name}: {} bytes after gunzip, shorter than the spz header", raw.len());
    let u32_at = |o: usize| u32::from_le_bytes([raw[o], raw[o + 1], raw[o + 2], raw[o + 3]]);
    ensure!(u32_at(0) == MAGIC, "{name}: no NGSP magic, not an spz file");
    let version = u32_at(4);
    ensure!(version == 2 || version == 3, "{name}: spz version {version}; this reader takes 2 and 3");
    let n = u32_at(8) as usize;
    let (degree, fb) = (raw[12] as u32, raw[13]);
    ensure!(degree <= 3, "{name}: SH degree {degree}; 0-3 are supported");
    ensure!(fb <= 23, "{name}: {fb} fractional bits do not fit 24-bit positions");
    let k = splat_wgpu::types::sh_coeffs(degree);
    let rot_len = if version == 2 { 3 } else { 4 };
    let sizes = [9, 1, 3, 3, rot_len, 3 * (k - 1)].map(|s| s * n);
    let expected = HEADER_LEN + sizes.iter().sum::<usize>();
    if raw.len() != expected {
        bail!("{name}: {} bytes after gunzip, {n} Gaussians of SH degree {degree} take {expected}", raw.len());
    }
    let mut blocks = Vec::new();
    let mut at = HEADER_LEN;
    for s in sizes {
        blocks.push(&raw[at..at + s]);
        at += s;
    }
    let [pos, alpha, colour, scale, rot, sh] = blocks[..] else { unreachable!() };
    let unit = 1.0 / (1u32 << fb) as f32;
    let fixed = |b: &[u8]| (i32::from_le_bytes([b[0], b[1], b[2], if b[2] & 0x80 != 0 { 0xff } else { 0 }]) as f32) * unit;
    let mut g = Gaussians { sh_degree: degree, ..Default::default() };
    for i in 0..n {
        g.means.push([0, 1, 2].map(|a| FLIP_POSITION[a] * fixed(&pos[9 * i + 3 * a..])));
        g.opacities.push(alpha[i] as f32 / 255.0);
        g.scales.push([0, 1, 2].map(|a| (scale[3 * i + a] as f32 / 16.0 - 10.0).exp()));
        let [x, y, z, w] = if version == 2 {
            let [x, y, z] = [0, 1, 2].map(|a| rot[3 * i + a] as f32 / 127.5 - 1.0);
            [x, y, z, (1.0 - x * x - y * y - z * z).max(0.0).sqrt()]
        } else {
            unpack_rotation(&rot[4 * i..])
        };
        g.quats_wxyz.push([w, x, -y, -z]);
        g.sh.push([0, 1, 2].map(|c| (colour[3 * i + c] as f32 - 127.5) / (COLOUR_SCALE * 255.0)));
        for kk in 1..k {
            let o = 3 * ((k - 1) * i + kk - 1);
            g.sh.push([0, 1, 2].map(|c| FLIP_SH[kk - 1] * (sh[o + c] as f32 - 128.0) / 128.0));
        }
    }
    Ok(g)
}
