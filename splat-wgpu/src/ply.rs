//! 3D Gaussian splatting `.ply` files (the INRIA layout).
//!
//! Reading accepts any property order, `binary_little_endian`, `binary_big_endian` and `ascii`, any scalar
//! property type, other elements before or after `vertex` (skipped, list properties included), SH degree 0-3
//! (`f_rest_*` absent or 9, 24 or 45 of them, channel-major) and `red/green/blue` colours instead of
//! `f_dc_*` (integers are normalised by their type's maximum). Stored values follow INRIA: log scales,
//! logit opacities, unnormalised wxyz quaternions; [`read_ply`] converts them to [`Gaussians`]' activated
//! convention (linear scales, opacities in [0, 1]). Errors name the file and the missing property, or the
//! byte offset / line where the data runs out or does not parse.
//!
//! Writing emits the INRIA order `x y z nx ny nz f_dc_0..2 f_rest_* opacity scale_0..2 rot_0..3`, all
//! `float`, binary little-endian, with normalised quaternions.
use crate::types::{sh_coeffs, Gaussians, SH_C0};
use anyhow::{anyhow, bail, Context, Result};
use std::path::Path;

#[derive(Clone, Copy, Debug, PartialEq)]
enum Scalar {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    F32,
    F64,
}

impl Scalar {
    fn parse(s: &str) -> Option<Self> {
        Some(match s {
            "char" | "int8" => Self::I8,
            "uchar" | "uint8" => Self::U8,
            "short" | "int16" => Self::I16,
            "ushort" | "uint16" => Self::U16,
            "int" | "int32" => Self::I32,
            "uint" | "uint32" => Self::U32,
            "float" | "float32" => Self::F32,
            "double" | "float64" => Self::F64,
            _ => return None,
        })
    }
    fn size(self) -> usize {
        match self {
            Self::I8 | Self::U8 => 1,
            Self::I16 | Self::U16 => 2,
            Self::I32 | Self::U32 | Self::F32 => 4,
            Self::F64 => 8,
        }
    }
    /// Largest value of an integer type (colour normalisation); 1 for floats.
    fn colour_max(self) -> f64 {
        match self {
            Self::U8 | Self::I8 => 255.0,
            Self::U16 | Self::I16 => 65535.0,
            Self::U32 | Self::I32 => u32::MAX as f64,
            Self::F32 | Self::F64 => 1.0,
        }
    }
    fn decode(self, b: &[u8], big: bool) -> f64 {
        macro_rules! num {
            ($t:ty, $n:expr) => {{
                let a: [u8; $n] = b[..$n].try_into().unwrap();
                (if big { <$t>::from_be_bytes(a) } else { <$t>::from_le_bytes(a) }) as f64
            }};
        }
        match self {
            Self::I8 => b[0] as i8 as f64,
            Self::U8 => b[0] as f64,
            Self::I16 => num!(i16, 2),
            Self::U16 => num!(u16, 2),
            Self::I32 => num!(i32, 4),
            Self::U32 => num!(u32, 4),
            Self::F32 => num!(f32, 4),
            Self::F64 => num!(f64, 8),
        }
    }
}

#[derive(Clone, Debug)]
struct Property {
    name: String,
    ty: Scalar,
    /// Some(count type) for list properties.
    list: Option<Scalar>,
}

#[derive(Clone, Debug)]
struct Element {
    name: String,
    count: usize,
    props: Vec<Property>,
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum Format {
    Ascii,
    Le,
    Be,
}

struct Header {
    format: Format,
    elements: Vec<Element>,
    body_offset: usize,
}

fn parse_header(bytes: &[u8], name: &str) -> Result<Header> {
    let end = bytes
        .windows(10)
        .position(|w| w == b"end_header")
        .ok_or_else(|| anyhow!("{name}: no `end_header` line: not a PLY file"))?;
    let mut body = end + 10;
    // The header ends with "end_header\n" (or "\r\n").
    while body < bytes.len() && (bytes[body] == b'\r' || bytes[body] == b' ') {
        body += 1;
    }
    if body < bytes.len() && bytes[body] == b'\n' {
        body += 1;
    }
    let text = std::str::from_utf8(&bytes[..end]).map_err(|_| anyhow!("{name}: PLY header is not text"))?;
    let mut lines = text.lines().map(str::trim);
    if lines.next() != Some("ply") {
        bail!("{name}: does not start with `ply`");
    }
    let (mut format, mut elements) = (None, Vec::<Element>::new());
    for (ln, line) in lines.enumerate() {
        let t: Vec<&str> = line.split_whitespace().collect();
        match t.as_slice() {
            [] => {}
            ["format", f, _v] => {
                format = Some(match *f {
                    "ascii" => Format::Ascii,
                    "binary_little_endian" => Format::Le,
                    "binary_big_endian" => Format::Be,
                    other => bail!("{name}: unknown PLY format `{other}`"),
                })
            }
            ["comment", ..] | ["obj_info", ..] => {}
            ["element", n, c] => {
                let count = c.parse().map_err(|_| anyhow!("{name}: header line {}: bad element count `{c}`", ln + 2))?;
                elements.push(Element { name: n.to_string(), count, props: Vec::new() });
            }
            ["property", "list", ct, ty, pname] => {
                let el = elements.last_mut().ok_or_else(|| anyhow!("{name}: property before any element"))?;
                let (ct, ty) = (Scalar::parse(ct), Scalar::parse(ty));
                let (Some(ct), Some(ty)) = (ct, ty) else { bail!("{name}: header line {}: unknown list type in `{line}`", ln + 2) };
                el.props.push(Property { name: pname.to_string(), ty, list: Some(ct) });
            }
            ["property", ty, pname] => {
                let el = elements.last_mut().ok_or_else(|| anyhow!("{name}: property before any element"))?;
                let ty = Scalar::parse(ty).ok_or_else(|| anyhow!("{name}: header line {}: unknown property type `{ty}`", ln + 2))?;
                el.props.push(Property { name: pname.to_string(), ty, list: None });
            }
            _ => bail!("{name}: header line {}: cannot parse `{line}`", ln + 2),
        }
    }
    let format = format.ok_or_else(|| anyhow!("{name}: PLY header has no `format` line"))?;
    Ok(Header { format, elements, body_offset: body })
}

/// Reads the rows of one element as f64 (list properties are skipped; only the vertex element is kept).
struct BodyReader<'a> {
    bytes: &'a [u8],
    pos: usize,
    format: Format,
    name: &'a str,
    tokens: Option<std::iter::Peekable<std::str::SplitAsciiWhitespace<'a>>>,
    token_index: usize,
}

impl<'a> BodyReader<'a> {
    fn scalar(&mut self, ty: Scalar, what: &dyn Fn() -> String) -> Result<f64> {
        if self.format == Format::Ascii {
            let tok = self.tokens.as_mut().unwrap().next().ok_or_else(|| anyhow!("{}: ASCII data ends before {}", self.name, what()))?;
            self.token_index += 1;
            return tok.parse::<f64>().map_err(|_| anyhow!("{}: ASCII token {} `{tok}` ({}) is not a number", self.name, self.token_index, what()));
        }
        let n = ty.size();
        if self.pos + n > self.bytes.len() {
            bail!("{}: {} at byte offset {} runs past the end of the file ({} bytes)", self.name, what(), self.pos, self.bytes.len());
        }
        let v = ty.decode(&self.bytes[self.pos..], self.format == Format::Be);
        self.pos += n;
        Ok(v)
    }
}

/// Every element count (up to the vertex element, the last one read) against the body's size: a row needs at
/// least its scalars' bytes (one byte per value in ASCII), so a header that claims more rows than the file can
/// hold is an error before any row is read or stored.
fn check_counts(elements: &[Element], format: Format, body_len: usize, name: &str) -> Result<()> {
    let mut need = 0u64;
    for el in elements {
        let row: u64 = el
            .props
            .iter()
            .map(|p| match format {
                Format::Ascii => 1,
                _ => p.list.unwrap_or(p.ty).size() as u64,
            })
            .sum();
        need = (el.count as u64).checked_mul(row).and_then(|b| b.checked_add(need)).unwrap_or(u64::MAX);
        if need > body_len as u64 {
            bail!("{name}: element `{}` claims {} rows, more than the {body_len} bytes of data can hold", el.name, el.count);
        }
    }
    Ok(())
}

fn sigmoid(x: f64) -> f64 {
    1.0 / (1.0 + (-x).exp())
}

/// Parses a 3DGS `.ply` from memory; `name` labels errors.
pub fn parse_ply(bytes: &[u8], name: &str) -> Result<Gaussians> {
    let h = parse_header(bytes, name)?;
    let vi = h.elements.iter().position(|e| e.name == "vertex").ok_or_else(|| anyhow!("{name}: no `vertex` element"))?;
    let vertex = &h.elements[vi];
    let find = |p: &str| vertex.props.iter().position(|q| q.name == p && q.list.is_none());
    let need = |p: &str| find(p).ok_or_else(|| anyhow!("{name}: vertex property `{p}` is missing"));
    let pos = [need("x")?, need("y")?, need("z")?];
    let opacity = need("opacity")?;
    let scale = [need("scale_0")?, need("scale_1")?, need("scale_2")?];
    let rot = [need("rot_0")?, need("rot_1")?, need("rot_2")?, need("rot_3")?];
    enum Colour {
        Dc([usize; 3]),
        Rgb([usize; 3], [f64; 3]),
    }
    let colour = match (find("f_dc_0"), find("f_dc_1"), find("f_dc_2")) {
        (Some(a), Some(b), Some(c)) => Colour::Dc([a, b, c]),
        _ => match (find("red"), find("green"), find("blue")) {
            (Some(r), Some(g), Some(b)) => Colour::Rgb([r, g, b], [r, g, b].map(|i| vertex.props[i].ty.colour_max())),
            _ => bail!("{name}: vertex colour is missing: need `f_dc_0..2` or `red/green/blue`"),
        },
    };
    let n_rest = vertex.props.iter().filter(|p| p.name.starts_with("f_rest_")).count();
    let degree = match n_rest {
        0 => 0,
        9 => 1,
        24 => 2,
        45 => 3,
        n => bail!("{name}: {n} `f_rest_*` properties; SH degrees 0-3 need 0, 9, 24 or 45"),
    };
    let k = sh_coeffs(degree);
    let rest: Vec<usize> = (0..n_rest).map(|j| need(&format!("f_rest_{j}"))).collect::<Result<_>>()?;

    let body = &bytes[h.body_offset.min(bytes.len())..];
    check_counts(&h.elements[..=vi], h.format, body.len(), name)?;
    let text;
    let mut rd = BodyReader { bytes, pos: h.body_offset, format: h.format, name, tokens: None, token_index: 0 };
    if h.format == Format::Ascii {
        text = std::str::from_utf8(body).map_err(|_| anyhow!("{name}: ASCII body is not text"))?;
        rd.tokens = Some(text.split_ascii_whitespace().peekable());
    }
    let mut g = Gaussians { sh_degree: degree, ..Default::default() };
    let mut row = vec![0f64; vertex.props.len()];
    for (ei, el) in h.elements.iter().enumerate() {
        if ei > vi {
            break; // nothing after the vertices is needed
        }
        if el.props.is_empty() {
            continue; // rows without properties hold no bytes
        }
        for r in 0..el.count {
            for (pi, p) in el.props.iter().enumerate() {
                let what = || format!("element `{}` row {r} property `{}`", el.name, p.name);
                if let Some(ct) = p.list {
                    let len = rd.scalar(ct, &what)?;
                    if !(0.0..=1e9).contains(&len) {
                        bail!("{name}: bad list length {len} in {}", what());
                    }
                    for _ in 0..len as usize {
                        rd.scalar(p.ty, &what)?;
                    }
                    continue;
                }
                let v = rd.scalar(p.ty, &what)?;
                if ei == vi {
                    row[pi] = v;
                }
            }
            if ei != vi {
                continue;
            }
            let f = |i: usize| row[i] as f32;
            g.means.push(pos.map(f));
            g.scales.push(scale.map(|i| row[i].exp() as f32));
            g.quats_wxyz.push(rot.map(f));
            g.opacities.push(sigmoid(row[opacity]) as f32);
            let dc = match &colour {
                Colour::Dc(i) => i.map(f),
                Colour::Rgb(i, max) => [0, 1, 2].map(|c| ((row[i[c]] / max[c] - 0.5) / SH_C0) as f32),
            };
            g.sh.push(dc);
            for kk in 1..k {
                g.sh.push([0, 1, 2].map(|c| f(rest[c * (k - 1) + kk - 1])));
            }
        }
    }
    g.validate().with_context(|| format!("{name}: inconsistent splat data"))?;
    Ok(g)
}

/// Reads a 3DGS `.ply` file.
pub fn read_ply(path: &Path) -> Result<Gaussians> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    parse_ply(&bytes, &path.display().to_string())
}

/// The header of an INRIA-layout `.ply` of `count` Gaussians of SH degree `sh_degree` ([`to_ply_bytes`]'s;
/// writers that stream their records use it too).
pub fn ply_header(count: usize, sh_degree: u32, comment: &str) -> String {
    let k = crate::types::sh_coeffs(sh_degree);
    let mut head = String::from("ply\nformat binary_little_endian 1.0\n");
    head += &format!("comment {comment}\ncomment SH degree: {sh_degree}\nelement vertex {count}\n");
    let mut names: Vec<String> = ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"].iter().map(|s| s.to_string()).collect();
    names.extend((0..3 * (k - 1)).map(|j| format!("f_rest_{j}")));
    names.extend(["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"].iter().map(|s| s.to_string()));
    for n in &names {
        head += &format!("property float {n}\n");
    }
    head + "end_header\n"
}

/// Appends one Gaussian's record (linear scales, opacity in (0, 1), wxyz rotation, SH coefficient-major [k][rgb])
/// in the INRIA encoding: log scales, logit opacity, normalised quaternion, `f_rest` channel-major.
pub fn encode_record(out: &mut Vec<u8>, mean: [f32; 3], scales: [f32; 3], quat_wxyz: [f32; 4], opacity: f32, sh: &[[f32; 3]]) {
    let mut v: Vec<f32> = Vec::with_capacity(14 + 3 * sh.len());
    v.extend_from_slice(&mean);
    v.extend_from_slice(&[0.0; 3]);
    v.extend_from_slice(&sh[0]);
    for c in 0..3 {
        v.extend(sh[1..].iter().map(|coef| coef[c]));
    }
    let o = (opacity as f64).clamp(1e-7, 1.0 - 1e-7);
    v.push((o / (1.0 - o)).ln() as f32);
    v.extend(scales.map(|s| s.max(1e-30).ln()));
    let n = (quat_wxyz.iter().map(|x| x * x).sum::<f32>()).sqrt();
    v.extend(if n > 0.0 { quat_wxyz.map(|x| x / n) } else { [1.0, 0.0, 0.0, 0.0] });
    for x in v {
        out.extend_from_slice(&x.to_le_bytes());
    }
}

/// Encodes Gaussians in the INRIA layout (binary little-endian floats, log scales, logit opacities,
/// normalised wxyz quaternions, channel-major `f_rest`).
pub fn to_ply_bytes(g: &Gaussians) -> Result<Vec<u8>> {
    g.validate()?;
    let k = g.num_sh();
    let mut out = ply_header(g.len(), g.sh_degree, "Exported by splat-wgpu").into_bytes();
    out.reserve(g.len() * (14 + 3 * k) * 4);
    for i in 0..g.len() {
        encode_record(&mut out, g.means[i], g.scales[i], g.quats_wxyz[i], g.opacities[i], &g.sh[i * k..(i + 1) * k]);
    }
    Ok(out)
}

/// Writes Gaussians to `path` (through a temporary file renamed into place).
pub fn write_ply(path: &Path, g: &Gaussians) -> Result<()> {
    let bytes = to_ply_bytes(g)?;
    let tmp = path.with_extension("ply.tmp");
    std::fs::write(&tmp, bytes).with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("renaming {} to {}", tmp.display(), path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(degree: u32) -> Gaussians {
        let k = sh_coeffs(degree);
        let n = 3;
        Gaussians {
            means: (0..n).map(|i| [i as f32, 2.0 * i as f32 - 1.0, 3.5]).collect(),
            quats_wxyz: vec![[1.0, 0.0, 0.0, 0.0], [0.5, 0.5, -0.5, 0.5], [0.0, 0.0, 0.6, 0.8]],
            scales: vec![[0.1, 0.2, 0.3], [1.0, 0.5, 0.25], [0.01, 0.02, 0.03]],
            opacities: vec![0.5, 0.9, 0.05],
            sh: (0..n * k).map(|j| [j as f32 * 0.01, -(j as f32) * 0.02, 0.3]).collect(),
            sh_degree: degree,
        }
    }

    fn close(a: &Gaussians, b: &Gaussians) {
        assert_eq!(a.len(), b.len());
        assert_eq!(a.sh_degree, b.sh_degree);
        let d = |x: &[f32], y: &[f32]| x.iter().zip(y).all(|(p, q)| (p - q).abs() <= 1e-5 * (1.0 + q.abs()));
        for i in 0..a.len() {
            assert!(d(&a.means[i], &b.means[i]) && d(&a.scales[i], &b.scales[i]) && d(&a.quats_wxyz[i], &b.quats_wxyz[i]));
            assert!((a.opacities[i] - b.opacities[i]).abs() < 1e-5);
        }
        for (x, y) in a.sh.iter().zip(&b.sh) {
            assert!(d(x, y), "{x:?} vs {y:?}");
        }
    }

    #[test]
    fn round_trip_all_degrees() {
        for deg in 0..=3 {
            let g = sample(deg);
            let back = parse_ply(&to_ply_bytes(&g).unwrap(), "mem").unwrap();
            close(&back, &g);
        }
    }

    /// An ASCII file in a shuffled property order with uchar colours, a face element and CRLF line ends.
    #[test]
    fn ascii_any_order_rgb_and_other_elements() {
        let txt = "ply\r\nformat ascii 1.0\r\ncomment test\r\nelement vertex 2\r\nproperty float rot_1\r\nproperty uchar red\r\n\
                   property float z\r\nproperty float opacity\r\nproperty float scale_2\r\nproperty uchar green\r\nproperty float x\r\n\
                   property float rot_0\r\nproperty float scale_0\r\nproperty float y\r\nproperty uchar blue\r\nproperty float scale_1\r\n\
                   property float rot_3\r\nproperty float rot_2\r\nelement face 1\r\nproperty list uchar int vertex_indices\r\nend_header\r\n\
                   0 255 3 0 0 0 1 1 0 2 0 0 0 0\r\n0.5 0 -1 2.1972246 -1 128 -2 0.5 -1 -3 64 -1 0.5 0.5\r\n3 0 1 1\r\n";
        let g = parse_ply(txt.as_bytes(), "a.ply").unwrap();
        assert_eq!(g.len(), 2);
        assert_eq!(g.means[1], [-2.0, -3.0, -1.0]);
        assert!((g.opacities[0] - 0.5).abs() < 1e-6 && (g.opacities[1] - 0.9).abs() < 1e-6);
        assert!((g.scales[1][0] - (-1f32).exp()).abs() < 1e-6);
        assert_eq!(g.quats_wxyz[1], [0.5, 0.5, 0.5, 0.5]);
        // red 255 -> rgb 1.0 -> dc (1 - 0.5) / C0
        assert!((g.sh[0][0] as f64 - 0.5 / SH_C0).abs() < 1e-5 && (g.sh[0][1] as f64 + 0.5 / SH_C0).abs() < 1e-5);
        assert!((g.sh[1][2] as f64 - (64.0 / 255.0 - 0.5) / SH_C0).abs() < 1e-5);
    }

    #[test]
    fn errors_name_the_problem() {
        let mut bytes = to_ply_bytes(&sample(1)).unwrap();
        let e = parse_ply(&bytes[..bytes.len() - 7], "cut.ply").unwrap_err().to_string();
        // a cut file is refused before any row is read: its rows cannot fit the bytes left
        assert!(e.contains("cut.ply") && e.contains("claims 3 rows") && e.contains("305 bytes"), "{e}");
        let text = String::from_utf8_lossy(&bytes).replacen("property float opacity", "property float opacityX", 1);
        let e = parse_ply(text.as_bytes(), "o.ply").unwrap_err().to_string();
        assert!(e.contains("`opacity` is missing"), "{e}");
        let head_end = bytes.windows(10).position(|w| w == b"end_header").unwrap();
        let h = String::from_utf8(bytes[..head_end].to_vec()).unwrap().replacen("property float f_rest_8\n", "", 1);
        let mut b2 = h.into_bytes();
        b2.extend_from_slice(&bytes[head_end..]);
        let e = parse_ply(&b2, "r.ply").unwrap_err().to_string();
        assert!(e.contains("f_rest"), "{e}");
        bytes.truncate(20);
        assert!(parse_ply(&bytes, "short.ply").unwrap_err().to_string().contains("end_header"));
        let e = parse_ply(b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nend_header\n1\n", "x.ply").unwrap_err().to_string();
        assert!(e.contains("`y` is missing"), "{e}");
    }

    #[test]
    fn big_endian_and_doubles() {
        let names = ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"];
        let mut h = String::from("ply\nformat binary_big_endian 1.0\nelement vertex 1\n");
        for n in names {
            h += &format!("property double {n}\n");
        }
        h += "end_header\n";
        let mut b = h.into_bytes();
        for v in [1.0f64, 2.0, 3.0, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0] {
            b.extend_from_slice(&v.to_be_bytes());
        }
        let g = parse_ply(&b, "be.ply").unwrap();
        assert_eq!(g.means[0], [1.0, 2.0, 3.0]);
        assert_eq!(g.scales[0], [1.0, 1.0, 1.0]);
        assert!((g.opacities[0] - 0.5).abs() < 1e-7 && (g.sh[0][2] - 0.3).abs() < 1e-7);
    }
}
