//! Image loading with the pixel semantics of the reference's `PIL.Image.open(path).convert("RGB")`.
//!
//! What PIL 13 does, and so what this does (checked in scripts/make_preprocess_fixtures.py):
//! - gray / gray+alpha: the gray value is copied to R, G and B; alpha is dropped (no compositing);
//! - RGBA: alpha is dropped;
//! - 16-bit grayscale (PIL mode "I;16"): values are clipped to 255, not scaled (`min(v, 255)`);
//! - 16-bit RGB, RGBA and gray+alpha: PIL decodes these to 8 bits by keeping the high byte (`v >> 8`);
//! - EXIF orientation is ignored: the reference never calls `ImageOps.exif_transpose`;
//! - JPEG (gray or YCbCr) is decoded by libjpeg-turbo's code (mozjpeg, default islow IDCT and fancy upsampling),
//!   giving the same pixels as PIL's libjpeg-turbo; CMYK JPEGs go through the `image` crate (not PIL-exact).
//! The file format is sniffed from the content, as PIL does, not from the extension.

use anyhow::{bail, Context, Result};
use image::{DynamicImage, ImageBuffer, ImageFormat, ImageReader, Rgb, RgbImage};
use std::io::Cursor;
use std::path::Path;

/// File extensions (lower case) of the image files a folder of views or a scene's image folder is searched for;
/// `load_rgb8` itself sniffs the format from the content.
pub const IMAGE_EXTENSIONS: &[&str] = &["png", "jpg", "jpeg", "bmp", "tif", "tiff", "webp"];

pub fn load_rgb8(path: &Path) -> Result<RgbImage> {
    let shown = path.display();
    let bytes = std::fs::read(path).with_context(|| format!("cannot open image file {shown}"))?;
    if bytes.is_empty() {
        bail!("image file {shown} is empty");
    }
    // Like PIL, trust the content, not the extension.
    let format = image::guess_format(&bytes)
        .map_err(|_| anyhow::anyhow!("{shown} is not an image in a supported format (png, jpeg, tiff, webp, bmp)"))?;
    if format == ImageFormat::Jpeg && !jpeg_has_end_after_scan(&bytes) {
        // The Rust decoder fills a cut-off scan silently; PIL (libjpeg) refuses it ("image file is truncated").
        bail!("cannot decode image {shown}: JPEG data is truncated (no end-of-image marker after the scan)");
    }
    if format == ImageFormat::Jpeg {
        match decode_jpeg_libjpeg(&bytes) {
            Ok(Some(img)) => return Ok(img),
            Ok(None) => {} // CMYK / YCCK: not convertible by libjpeg; the image crate decodes those (not PIL-exact)
            Err(msg) => bail!("cannot decode image {shown} as JPEG: {msg}"),
        }
    }
    let img = ImageReader::with_format(Cursor::new(&bytes), format)
        .decode()
        .with_context(|| format!("cannot decode image {shown} as {format:?} (corrupt or truncated?)"))?;
    if img.width() == 0 || img.height() == 0 {
        bail!("image {shown} has zero size ({}x{})", img.width(), img.height());
    }
    to_rgb8_like_pil(img).with_context(|| format!("cannot convert image {shown} to RGB"))
}

/// Converts any decoded image to RGB8 the way PIL's `.convert("RGB")` would after PIL's own decoding.
pub fn to_rgb8_like_pil(img: DynamicImage) -> Result<RgbImage> {
    let (w, h) = (img.width(), img.height());
    let from = |f: &dyn Fn(u32, u32) -> [u8; 3]| -> RgbImage { ImageBuffer::from_fn(w, h, |x, y| Rgb(f(x, y))) };
    Ok(match img {
        DynamicImage::ImageRgb8(b) => b,
        DynamicImage::ImageRgba8(b) => from(&|x, y| {
            let p = b.get_pixel(x, y).0;
            [p[0], p[1], p[2]]
        }),
        DynamicImage::ImageLuma8(b) => from(&|x, y| [b.get_pixel(x, y).0[0]; 3]),
        DynamicImage::ImageLumaA8(b) => from(&|x, y| [b.get_pixel(x, y).0[0]; 3]),
        DynamicImage::ImageLuma16(b) => from(&|x, y| [b.get_pixel(x, y).0[0].min(255) as u8; 3]),
        DynamicImage::ImageLumaA16(b) => from(&|x, y| [(b.get_pixel(x, y).0[0] >> 8) as u8; 3]),
        DynamicImage::ImageRgb16(b) => from(&|x, y| b.get_pixel(x, y).0.map(|v| (v >> 8) as u8)),
        DynamicImage::ImageRgba16(b) => from(&|x, y| {
            let p = b.get_pixel(x, y).0;
            [p[0], p[1], p[2]].map(|v| (v >> 8) as u8)
        }),
        other => bail!("unsupported pixel format {:?} (floating-point images are not handled)", other.color()),
    })
}

/// True when an end-of-image marker (FF D9) follows the last start-of-scan (FF DA). Inside entropy-coded
/// data 0xFF is always stuffed or a restart marker, so FF D9 there means the image really ends.
fn jpeg_has_end_after_scan(bytes: &[u8]) -> bool {
    let last_sos = bytes.windows(2).rposition(|w| w == [0xFF, 0xDA]);
    let last_eoi = bytes.windows(2).rposition(|w| w == [0xFF, 0xD9]);
    matches!((last_sos, last_eoi), (Some(s), Some(e)) if e > s)
}

/// Decodes a gray or YCbCr JPEG to RGB8 with libjpeg (mozjpeg). `Ok(None)` for colour spaces libjpeg cannot
/// turn into RGB. libjpeg errors unwind out of the C code (without the panic hook) and become `Err`.
fn decode_jpeg_libjpeg(bytes: &[u8]) -> std::result::Result<Option<RgbImage>, String> {
    use mozjpeg::{ColorSpace, Decompress};
    let run = || -> std::io::Result<Option<RgbImage>> {
        let d = Decompress::new_mem(bytes)?;
        if !matches!(d.color_space(), ColorSpace::JCS_GRAYSCALE | ColorSpace::JCS_YCbCr | ColorSpace::JCS_RGB) {
            return Ok(None);
        }
        let mut started = d.rgb()?;
        let (w, h) = (started.width() as u32, started.height() as u32);
        let flat: Vec<u8> = started.read_scanlines::<u8>()?;
        started.finish()?;
        let img = RgbImage::from_raw(w, h, flat)
            .ok_or_else(|| std::io::Error::other(format!("libjpeg returned a short buffer for {w}x{h}")))?;
        Ok(Some(img))
    };
    match std::panic::catch_unwind(std::panic::AssertUnwindSafe(run)) {
        Ok(Ok(Some(img))) => Ok(Some(img)),
        Ok(Ok(None)) => Ok(None),
        Ok(Err(e)) => Err(e.to_string()),
        Err(payload) => Err(payload
            .downcast_ref::<String>()
            .cloned()
            .or_else(|| payload.downcast_ref::<&str>().map(|s| s.to_string()))
            .unwrap_or_else(|| "libjpeg error".into())),
    }
}
