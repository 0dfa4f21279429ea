//! Preprocessing parity with the reference (fixtures from scripts/make_preprocess_fixtures.py, made with
//! depth-anything-3 0.1.1, opencv-python 4.11.0.86 with IPP 2021.12, Pillow 13, torch 2.15).

use candle_core::Device;
use image::RgbImage;
use nodrift3r::preprocess::{
    boundary_size, cv_resize, load_rgb8, nearest_multiple, normalize_value, preprocess, to_normalized_tensor, Interp,
    ResizeMethod,
};
use serde_json::Value;
use std::path::{Path, PathBuf};

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/preprocess")
}

fn manifest() -> Value {
    let text = std::fs::read_to_string(root().join("manifest.json")).expect("fixtures/preprocess/manifest.json");
    serde_json::from_str(&text).expect("manifest parses")
}

fn fixture_image(rel: &str) -> RgbImage {
    load_rgb8(&root().join(rel)).unwrap_or_else(|e| panic!("{e:#}"))
}

fn usizes(v: &Value) -> Vec<usize> {
    v.as_array().unwrap().iter().map(|x| x.as_u64().unwrap() as usize).collect()
}

fn mat3(v: &Value) -> [[f64; 3]; 3] {
    let rows = v.as_array().unwrap();
    std::array::from_fn(|r| std::array::from_fn(|c| rows[r][c].as_f64().unwrap()))
}

/// Number of differing channel values and the largest difference.
fn diff(a: &RgbImage, b: &RgbImage) -> (usize, u8) {
    assert_eq!(a.dimensions(), b.dimensions(), "image sizes differ");
    a.as_raw().iter().zip(b.as_raw()).fold((0, 0), |(n, m), (x, y)| {
        let d = x.abs_diff(*y);
        (n + (d > 0) as usize, m.max(d))
    })
}

#[test]
fn resize_kernels_match_cv2_exactly() {
    let m = manifest();
    let cases = m["kernels"].as_array().unwrap();
    assert!(cases.len() >= 30, "expected the full kernel table");
    let mut failures = Vec::new();
    let mut values = 0usize;
    for case in cases {
        let src = fixture_image(case["input"].as_str().unwrap());
        let c = usizes(&case["crop"]);
        let crop = image::imageops::crop_imm(&src, c[0] as u32, c[1] as u32, c[2] as u32, c[3] as u32).to_image();
        let d = usizes(&case["dst"]);
        let interp = match case["interp"].as_str().unwrap() {
            "cubic" => Interp::Cubic,
            "area" => Interp::Area,
            other => panic!("unknown interp {other}"),
        };
        let ours = cv_resize(&crop, d[0], d[1], interp);
        let reference = fixture_image(case["out"].as_str().unwrap());
        let (n, max) = diff(&ours, &reference);
        values += reference.as_raw().len();
        if n > 0 {
            failures.push(format!("{}x{} -> {}x{} {:?}: {n} values differ (max {max})", c[2], c[3], d[0], d[1], interp));
        }
    }
    assert!(failures.is_empty(), "cv2.resize mismatches:\n{}", failures.join("\n"));
    println!("{} resize cases, {values} values, all identical to cv2", cases.len());
}

/// Mirror of `content_hash` in the fixture script: sum_i (v_i + 1) * splitmix64(i) mod 2^64.
fn content_hash(bytes: &[u8]) -> String {
    let mut h = 0u64;
    for (i, &v) in bytes.iter().enumerate() {
        let mut z = (i as u64 + 1).wrapping_mul(0x9E37_79B9_7F4A_7C15);
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^= z >> 31;
        h = h.wrapping_add((v as u64 + 1).wrapping_mul(z));
    }
    format!("{h:016x}")
}

#[test]
fn resize_sweep_matches_cv2_hashes() {
    let m = manifest();
    let cases = m["kernel_sweep"].as_array().unwrap();
    assert!(cases.len() >= 300);
    let mut failures = Vec::new();
    let mut cache = std::collections::HashMap::new();
    for case in cases {
        let rel = case["input"].as_str().unwrap();
        let src = cache.entry(rel.to_string()).or_insert_with(|| fixture_image(rel));
        let d = usizes(&case["dst"]);
        let interp = if case["interp"] == "cubic" { Interp::Cubic } else { Interp::Area };
        let ours = cv_resize(src, d[0], d[1], interp);
        if content_hash(ours.as_raw()) != case["hash"].as_str().unwrap() {
            failures.push(format!("{rel} {}x{} -> {}x{} {interp:?}", src.width(), src.height(), d[0], d[1]));
        }
    }
    assert!(failures.is_empty(), "{} of {} sweep cases differ from cv2:\n{}", failures.len(), cases.len(), failures.join("\n"));
}

#[test]
fn content_hash_sees_a_one_level_change() {
    let a = vec![7u8; 1000];
    let mut b = a.clone();
    b[517] = 8;
    assert_ne!(content_hash(&a), content_hash(&b));
}

#[test]
fn resize_to_same_size_is_a_copy() {
    let img = fixture_image("inputs/chelsea.png");
    for interp in [Interp::Cubic, Interp::Area] {
        assert_eq!(cv_resize(&img, 223, 167, interp), img);
    }
}

#[test]
fn pipeline_matches_reference_input_processor() {
    let m = manifest();
    let cases = m["pipeline"].as_array().unwrap();
    let methods_seen: std::collections::HashSet<&str> = cases.iter().map(|c| c["method"].as_str().unwrap()).collect();
    assert_eq!(methods_seen.len(), 4, "every process_res_method is covered");
    let mut tensors = 0;
    for (ci, case) in cases.iter().enumerate() {
        let images: Vec<RgbImage> = case["inputs"].as_array().unwrap().iter().map(|p| fixture_image(p.as_str().unwrap())).collect();
        let method: ResizeMethod = case["method"].as_str().unwrap().parse().unwrap();
        let res = case["process_res"].as_u64().unwrap() as usize;
        let k_in: Option<Vec<[[f64; 3]; 3]>> = case.get("intrinsics_in").map(|v| v.as_array().unwrap().iter().map(mat3).collect());
        let p = preprocess(&images, k_in.as_deref(), res, method).unwrap();
        let shape = usizes(&case["shape"]);
        assert_eq!([1, p.images_u8.len(), 3, p.height, p.width], shape[..], "case {ci}: shape");
        for (v, rel) in case["views"].as_array().unwrap().iter().enumerate() {
            let reference = fixture_image(rel.as_str().unwrap());
            let (n, max) = diff(&p.images_u8[v], &reference);
            assert_eq!(n, 0, "case {ci} ({method} {res}) view {v}: {n} values differ (max {max})");
        }
        match (case.get("intrinsics_out_f32"), &p.intrinsics) {
            (Some(k_ref), Some(ks)) => {
                for (v, (k_ref, k)) in k_ref.as_array().unwrap().iter().zip(ks).enumerate() {
                    let k_ref = mat3(k_ref);
                    for r in 0..3 {
                        for c in 0..3 {
                            // The reference computes in f64 (the dtype given) and returns float32.
                            assert_eq!(k[r][c] as f32, k_ref[r][c] as f32, "case {ci} view {v} K[{r}][{c}]");
                        }
                    }
                }
            }
            (None, None) => {}
            (a, b) => panic!("case {ci}: intrinsics presence differs (reference {:?}, ours {:?})", a.is_some(), b.is_some()),
        }
        if let Some(rel) = case.get("tensor") {
            let st = candle_core::safetensors::load(root().join(rel.as_str().unwrap()), &Device::Cpu).unwrap();
            let reference = st["x"].flatten_all().unwrap().to_vec1::<f32>().unwrap();
            let ours = to_normalized_tensor(&p, &Device::Cpu).unwrap();
            assert_eq!(ours.dims(), &shape[..]);
            let ours = ours.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            let max = ours.iter().zip(&reference).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
            assert!(max <= 1e-6, "case {ci}: normalised tensor max abs diff {max}");
            let identical = ours.iter().zip(&reference).filter(|(a, b)| a.to_bits() == b.to_bits()).count();
            assert_eq!(identical, reference.len(), "case {ci}: tensor not bit-identical");
            tensors += 1;
        }
    }
    assert!(tensors >= 4, "normalised tensors were compared");
}

#[test]
fn pipeline_at_default_resolution_matches_reference_hashes() {
    let m = manifest();
    let cases = m["pipeline_hashed"].as_array().unwrap();
    assert!(cases.len() >= 24);
    for (ci, case) in cases.iter().enumerate() {
        let images: Vec<RgbImage> = case["inputs"].as_array().unwrap().iter().map(|p| fixture_image(p.as_str().unwrap())).collect();
        let method: ResizeMethod = case["method"].as_str().unwrap().parse().unwrap();
        let res = case["process_res"].as_u64().unwrap() as usize;
        let k_in: Vec<[[f64; 3]; 3]> = case["intrinsics_in"].as_array().unwrap().iter().map(mat3).collect();
        let p = preprocess(&images, Some(&k_in), res, method).unwrap();
        let shape = usizes(&case["shape"]);
        assert_eq!([1, p.images_u8.len(), 3, p.height, p.width], shape[..], "case {ci} ({method} {res}): shape");
        for (v, h) in case["view_hashes"].as_array().unwrap().iter().enumerate() {
            assert_eq!(content_hash(p.images_u8[v].as_raw()), h.as_str().unwrap(), "case {ci} ({method} {res}) view {v}");
        }
        let ks = p.intrinsics.unwrap();
        for (k_ref, k) in case["intrinsics_out_f32"].as_array().unwrap().iter().zip(&ks) {
            let k_ref = mat3(k_ref);
            for r in 0..3 {
                for c in 0..3 {
                    assert_eq!(k[r][c] as f32, k_ref[r][c] as f32, "case {ci} K[{r}][{c}]");
                }
            }
        }
    }
}

#[test]
fn normalisation_is_torchvision_op_order() {
    // ToTensor divides by 255 (not a multiply by 1/255), Normalize subtracts then divides, all in f32.
    let v = normalize_value(200, 1);
    assert_eq!(v.to_bits(), ((200f32 / 255f32 - 0.456f32) / 0.224f32).to_bits());
    let mul_form = (200f32 * (1.0 / 255.0) - 0.456f32) * (1.0 / 0.224f32);
    assert_ne!(v.to_bits(), mul_form.to_bits(), "the op order is observable, so it is tested");
}

#[test]
fn loading_matches_pil_convert_rgb() {
    let m = manifest();
    let mut exact = 0;
    for case in m["load"].as_array().unwrap() {
        let input = case["input"].as_str().unwrap();
        let ours = fixture_image(input);
        let pil = fixture_image(case["rgb"].as_str().unwrap());
        let (n, max) = diff(&ours, &pil);
        assert_eq!(n, 0, "{input} (PIL mode {}): {n} values differ from PIL, max {max}", case["pil_mode"]);
        exact += 1;
    }
    assert!(exact >= 11, "16-bit, gray, alpha, palette PNGs and six JPEG flavours were compared");
    // EXIF orientation 6 is ignored, as in the reference (no exif_transpose): stored size 90x60 stays.
    assert_eq!(fixture_image("inputs/jpeg_exif_rotated.jpg").dimensions(), (90, 60));
    // The 16-bit files: gray clips (PIL "I;16"), RGB keeps the high byte.
    let g16 = fixture_image("inputs/gray16.png");
    assert!(g16.pixels().any(|p| p.0[0] == 255) && g16.pixels().any(|p| p.0[0] < 255));
}

#[test]
fn boundary_resize_uses_python_rounding() {
    // 196x133 at 98: scale 0.5, 133*0.5 = 66.5 rounds half to even -> 66.
    assert_eq!(boundary_size(196, 133, 98, ResizeMethod::UpperBoundResize), Some((98, 66, 0.5)));
    // 196x131: 65.5 -> 66 (even); lower bound uses the short side.
    assert_eq!(boundary_size(196, 131, 98, ResizeMethod::UpperBoundCrop), Some((98, 66, 0.5)));
    assert_eq!(boundary_size(131, 196, 262, ResizeMethod::LowerBoundResize), Some((262, 392, 2.0)));
    // No resize when the bound side already matches.
    assert_eq!(boundary_size(504, 300, 504, ResizeMethod::UpperBoundResize), None);
    assert_eq!(boundary_size(900, 504, 504, ResizeMethod::LowerBoundCrop), None);
    // Never below one pixel.
    assert_eq!(boundary_size(1000, 1, 98, ResizeMethod::UpperBoundResize).unwrap().1, 1);
}

#[test]
fn multiple_of_14_rounding_ties_go_up() {
    assert_eq!(nearest_multiple(20, 14), 14);
    assert_eq!(nearest_multiple(21, 14), 28); // tie
    assert_eq!(nearest_multiple(7, 14), 14); // tie
    assert_eq!(nearest_multiple(6, 14), 1); // max(1, 0)
    assert_eq!(nearest_multiple(123, 14), 126);
    assert_eq!(nearest_multiple(98, 14), 98);
    // The spec's example: 201x123 at 98 -> 98x60 -> 98x56.
    let img = RgbImage::from_pixel(201, 123, image::Rgb([10, 20, 30]));
    let p = preprocess(&[img], None, 98, ResizeMethod::UpperBoundResize).unwrap();
    assert_eq!((p.width, p.height), (98, 56));
}

#[test]
fn intrinsics_follow_resize_and_crop() {
    let img = fixture_image("inputs/moto.png"); // 401x269
    let k = [[500.0, 0.0, 200.5], [0.0, 480.0, 134.5], [0.0, 0.0, 1.0]];
    // upper_bound_crop at 140: 401x269 -> 140x94 (scale 140/401), then crop to 140x84, top offset 5.
    let p = preprocess(&[img.clone()], Some(&[k]), 140, ResizeMethod::UpperBoundCrop).unwrap();
    let out = p.intrinsics.unwrap()[0];
    let (sx, sy) = (140.0 / 401.0, 94.0 / 269.0);
    assert_eq!((p.width, p.height), (140, 84));
    assert!((out[0][0] - 500.0 * sx).abs() < 1e-12 && (out[1][1] - 480.0 * sy).abs() < 1e-12);
    assert!((out[0][2] - 200.5 * sx).abs() < 1e-12, "no horizontal crop");
    assert!((out[1][2] - (134.5 * sy - 5.0)).abs() < 1e-12, "cy shifted by the crop offset");
    assert_eq!(out[2], [0.0, 0.0, 1.0]);
    // upper_bound_resize at 140: 140x94 -> 140x98, so row 1 is scaled twice, without half-pixel terms.
    let p = preprocess(&[img], Some(&[k]), 140, ResizeMethod::UpperBoundResize).unwrap();
    let out = p.intrinsics.unwrap()[0];
    assert!((out[1][2] - 134.5 * sy * (98.0 / 94.0)).abs() < 1e-12);
    assert!((out[0][2] - 200.5 * sx).abs() < 1e-12);
}

#[test]
fn mixed_sizes_are_centre_cropped_to_the_smallest() {
    let a = fixture_image("inputs/moto.png"); // -> 140x98
    let b = fixture_image("inputs/astronaut.png"); // -> 140x112
    let k = [[100.0, 0.0, 50.0], [0.0, 100.0, 40.0], [0.0, 0.0, 1.0]];
    let solo = preprocess(&[b.clone()], Some(&[k]), 140, ResizeMethod::UpperBoundResize).unwrap();
    assert_eq!((solo.width, solo.height), (140, 112));
    let p = preprocess(&[a, b], Some(&[k, k]), 140, ResizeMethod::UpperBoundResize).unwrap();
    assert_eq!((p.width, p.height), (140, 98));
    assert!(p.images_u8.iter().all(|im| im.dimensions() == (140, 98)));
    let cropped = image::imageops::crop_imm(&solo.images_u8[0], 0, 7, 140, 98).to_image();
    assert_eq!(p.images_u8[1], cropped, "crop offset (112-98)/2 = 7 rows");
    let (k0, k1) = (solo.intrinsics.unwrap()[0], p.intrinsics.unwrap()[1]);
    assert_eq!(k1[1][2], k0[1][2] - 7.0);
    assert_eq!(k1[0][2], k0[0][2]);
}

#[test]
fn resize_method_names() {
    for m in ResizeMethod::ALL {
        assert_eq!(m.to_string().parse::<ResizeMethod>().unwrap(), m);
    }
    assert_eq!("lower_bound_crop".parse::<ResizeMethod>().unwrap(), ResizeMethod::LowerBoundCrop);
    let err = "bicubic".parse::<ResizeMethod>().unwrap_err().to_string();
    assert!(err.contains("bicubic") && err.contains("upper_bound_resize"), "{err}");
}

#[test]
fn preprocess_rejects_bad_arguments() {
    let img = RgbImage::from_pixel(30, 20, image::Rgb([1, 2, 3]));
    let k = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    let e = preprocess(&[], None, 98, ResizeMethod::UpperBoundResize).unwrap_err().to_string();
    assert!(e.contains("no images"), "{e}");
    let e = preprocess(&[img.clone(), img.clone()], Some(&[k]), 98, ResizeMethod::UpperBoundResize).unwrap_err();
    assert!(e.to_string().contains("1 intrinsics given for 2 images"), "{e}");
    // 30x20 at 10 (upper bound) -> 10x7, which floors to 0x0 in multiples of 14.
    let e = preprocess(&[img], None, 10, ResizeMethod::UpperBoundCrop).unwrap_err();
    let msg = format!("{e:#}");
    assert!(msg.contains("too small") && msg.contains("image 0"), "{msg}");
}

/// A temporary folder removed on drop.
struct TempDir(PathBuf);
impl TempDir {
    fn new(tag: &str) -> Self {
        let p = std::env::temp_dir().join(format!("nodrift3r-preprocess-{tag}-{}", std::process::id()));
        std::fs::create_dir_all(&p).unwrap();
        TempDir(p)
    }
}
impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn load_err(path: &Path) -> String {
    match load_rgb8(path) {
        Ok(img) => panic!("{} loaded as {:?}", path.display(), img.dimensions()),
        Err(e) => {
            let msg = format!("{e:#}");
            println!("{msg}");
            msg
        }
    }
}

#[test]
fn bad_image_files_give_errors_naming_the_file() {
    let dir = TempDir::new("bad");
    let good = std::fs::read(root().join("inputs/chelsea.png")).unwrap();

    let missing = dir.0.join("missing.png");
    let e = load_err(&missing);
    assert!(e.contains("missing.png") && e.contains("cannot open"), "{e}");

    let text = dir.0.join("notes.png");
    std::fs::write(&text, b"this is not an image at all\n").unwrap();
    let e = load_err(&text);
    assert!(e.contains("notes.png") && e.contains("not an image"), "{e}");

    let empty = dir.0.join("empty.jpg");
    std::fs::write(&empty, b"").unwrap();
    let e = load_err(&empty);
    assert!(e.contains("empty.jpg") && e.contains("empty"), "{e}");

    let truncated = dir.0.join("truncated.png");
    std::fs::write(&truncated, &good[..good.len() / 2]).unwrap();
    let e = load_err(&truncated);
    assert!(e.contains("truncated.png") && e.contains("decode"), "{e}");

    let jpeg = std::fs::read(root().join("inputs/photo.jpg")).unwrap();
    let truncated_jpg = dir.0.join("truncated.jpg");
    std::fs::write(&truncated_jpg, &jpeg[..jpeg.len() / 3]).unwrap();
    let e = load_err(&truncated_jpg);
    assert!(e.contains("truncated.jpg"), "{e}");

    // A JPEG whose frame header says height 0: libjpeg's fatal error must come back as an error.
    let mut zero_jpg = jpeg.clone();
    let sof = zero_jpg.windows(2).position(|w| w == [0xFF, 0xC0]).expect("baseline SOF0 marker");
    zero_jpg[sof + 5] = 0;
    zero_jpg[sof + 6] = 0;
    let zero_jpg_path = dir.0.join("zero_height.jpg");
    std::fs::write(&zero_jpg_path, &zero_jpg).unwrap();
    let e = load_err(&zero_jpg_path);
    assert!(e.contains("zero_height.jpg") && e.contains("JPEG"), "{e}");

    // A PNG whose header says 0x0 (valid signature and chunk CRCs).
    let zero = dir.0.join("zero.png");
    std::fs::write(&zero, png_with_size(0, 0)).unwrap();
    let e = load_err(&zero);
    assert!(e.contains("zero.png"), "{e}");

    let folder = dir.0.join("a_folder.png");
    std::fs::create_dir_all(&folder).unwrap();
    let e = load_err(&folder);
    assert!(e.contains("a_folder.png"), "{e}");
}

fn crc32(bytes: &[u8]) -> u32 {
    let mut c = 0xffff_ffffu32;
    for &b in bytes {
        c ^= b as u32;
        for _ in 0..8 {
            c = if c & 1 != 0 { 0xedb8_8320 ^ (c >> 1) } else { c >> 1 };
        }
    }
    !c
}

fn png_with_size(w: u32, h: u32) -> Vec<u8> {
    let mut out = b"\x89PNG\r\n\x1a\n".to_vec();
    let mut chunk = |kind: &[u8], data: &[u8]| {
        out.extend((data.len() as u32).to_be_bytes());
        let mut body = kind.to_vec();
        body.extend(data);
        out.extend(&body);
        out.extend(crc32(&body).to_be_bytes());
    };
    let mut ihdr = Vec::new();
    ihdr.extend(w.to_be_bytes());
    ihdr.extend(h.to_be_bytes());
    ihdr.extend([8, 2, 0, 0, 0]);
    chunk(b"IHDR", &ihdr);
    chunk(b"IDAT", &[0x78, 0x9c, 0x03, 0x00, 0x00, 0x00, 0x00, 0x01]);
    chunk(b"IEND", &[]);
    out
}
