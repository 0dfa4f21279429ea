//! What a fine-tuning run writes for people: `log.jsonl` (one record per step), `curves.png` (the loss terms
//! against steps, drawn with plotters) and `val/step-N.png` (inputs, renders and targets side by side).

use std::io::Write;
use std::path::Path;

use anyhow::{Context, Result};
use candle_core::{DType, Tensor};
use image::RgbImage;
use plotters::prelude::*;
use serde::{Deserialize, Serialize};

use crate::export::write_atomically;

/// One line of `log.jsonl`. Absent terms (weight 0, or no LPIPS) are `null`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StepRecord {
    pub step: usize,
    pub loss: f64,
    /// λ_mse·MSE + λ_lpips·LPIPS
    pub rgb: f64,
    pub mse: f64,
    pub lpips: Option<f64>,
    pub cam: Option<f64>,
    pub ray: Option<f64>,
    /// PSNR of the rendered context views against their images
    pub psnr: f64,
    /// learning rate of the heads' group
    pub lr: f64,
    pub interval: usize,
    /// curriculum, replay or fixed
    pub interval_source: String,
    pub threshold: f64,
    pub views: usize,
    pub targets: usize,
    pub scene: String,
    pub grad_norm: f64,
    /// wall-clock seconds of this step
    pub seconds: f64,
}

/// Appends records to `log.jsonl`, one flushed line each (a killed run loses at most the line being written).
pub struct StepLog {
    file: std::fs::File,
}

impl StepLog {
    /// Opens `path` for appending after dropping the records past `keep_through` (a resumed run rewrites the steps
    /// after its checkpoint) and any torn last line.
    pub fn open(path: &Path, keep_through: Option<usize>) -> Result<(Self, Vec<StepRecord>)> {
        let mut kept = Vec::new();
        if let (Ok(text), Some(last)) = (std::fs::read_to_string(path), keep_through) {
            kept = text.lines().filter_map(|l| serde_json::from_str::<StepRecord>(l).ok()).filter(|r| r.step <= last).collect();
        }
        write_atomically(path, |tmp| {
            let mut f = std::fs::File::create(tmp)?;
            for r in &kept {
                writeln!(f, "{}", serde_json::to_string(r)?)?;
            }
            Ok(())
        })?;
        let file = std::fs::OpenOptions::new().append(true).open(path).with_context(|| format!("cannot open {}", path.display()))?;
        Ok((Self { file }, kept))
    }

    pub fn append(&mut self, r: &StepRecord) -> Result<()> {
        writeln!(self.file, "{}", serde_json::to_string(r)?)?;
        self.file.flush()?;
        Ok(())
    }
}

/// `curves.png`: every loss term (and the total) against the step, log-scaled.
pub fn plot_curves(records: &[StepRecord], path: &Path) -> Result<()> {
    let (w, h) = (960u32, 540u32);
    let mut buf = vec![255u8; (w * h * 3) as usize];
    let series: [(&str, fn(&StepRecord) -> Option<f64>, RGBColor); 6] = [
        ("loss", |r| Some(r.loss), BLACK),
        ("mse", |r| Some(r.mse), RGBColor(31, 119, 180)),
        ("lpips", |r| r.lpips, RGBColor(255, 127, 14)),
        ("cam", |r| r.cam, RGBColor(44, 160, 44)),
        ("ray", |r| r.ray, RGBColor(214, 39, 40)),
        ("rgb", |r| Some(r.rgb), RGBColor(148, 103, 189)),
    ];
    let values: Vec<f64> = records.iter().flat_map(|r| series.iter().filter_map(|(_, f, _)| f(r))).filter(|v| *v > 0.0 && v.is_finite()).collect();
    let lo = values.iter().cloned().fold(f64::INFINITY, f64::min);
    let hi = values.iter().cloned().fold(0.0, f64::max);
    let (lo, hi) = if lo.is_finite() && hi > lo { (lo * 0.8, hi * 1.25) } else { (1e-4, 1.0) };
    let last = records.last().map(|r| r.step).unwrap_or(1).max(1);
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        root.fill(&WHITE)?;
        let mut chart = ChartBuilder::on(&root)
            .caption("nodrift3r finetune: loss terms", ("sans-serif", 22))
            .margin(12)
            .x_label_area_size(36)
            .y_label_area_size(64)
            .build_cartesian_2d(0usize..last, (lo..hi).log_scale())?;
        chart.configure_mesh().x_desc("step").y_desc("loss (log)").draw()?;
        for (name, f, colour) in series {
            let pts: Vec<(usize, f64)> = records.iter().filter_map(|r| f(r).filter(|v| *v > 0.0 && v.is_finite()).map(|v| (r.step, v))).collect();
            if pts.is_empty() {
                continue;
            }
            chart.draw_series(LineSeries::new(pts, colour.stroke_width(2)))?.label(name).legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 18, y)], colour.stroke_width(2))
            });
        }
        chart.configure_series_labels().background_style(WHITE.mix(0.8)).border_style(BLACK).draw()?;
        root.present()?;
    }
    let img = RgbImage::from_raw(w, h, buf).context("plot buffer size")?;
    save_png(&img, path)
}

/// Registers the bundled DejaVu Sans as plotters' "sans-serif" (no system fonts needed).
pub fn register_fonts() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        let _ = plotters::style::register_font("sans-serif", FontStyle::Normal, dejavu::sans::regular());
    });
}

/// `val/step-N.png`: row 1 the context views the model saw, row 2 every rendered view (context views from predicted
/// cameras, then targets from their true cameras), row 3 the images those renders should match.
pub fn save_validation(inputs: &Tensor, rendered: &Tensor, targets: &Tensor, path: &Path) -> Result<()> {
    let to_images = |t: &Tensor| -> Result<Vec<RgbImage>> {
        let (v, h, w, _) = t.dims4()?;
        let data = t.to_dtype(DType::F32)?.clamp(0.0, 1.0)?.flatten_all()?.to_vec1::<f32>()?;
        Ok((0..v)
            .map(|i| {
                let px = data[i * h * w * 3..(i + 1) * h * w * 3].iter().map(|&x| (x * 255.0).round() as u8).collect();
                RgbImage::from_raw(w as u32, h as u32, px).unwrap()
            })
            .collect())
    };
    let rows = [to_images(inputs)?, to_images(rendered)?, to_images(targets)?];
    let (w, h) = (rows[1][0].width(), rows[1][0].height());
    let cols = rows.iter().map(|r| r.len()).max().unwrap_or(1) as u32;
    let gap = 4;
    let mut grid = RgbImage::from_pixel(cols * (w + gap) + gap, 3 * (h + gap) + gap, image::Rgb([255, 255, 255]));
    for (r, row) in rows.iter().enumerate() {
        for (c, img) in row.iter().enumerate() {
            image::imageops::overlay(&mut grid, img, (gap + c as u32 * (w + gap)) as i64, (gap + r as u32 * (h + gap)) as i64);
        }
    }
    save_png(&grid, path)
}

fn save_png(img: &RgbImage, path: &Path) -> Result<()> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    }
    write_atomically(path, |tmp| Ok(img.save_with_format(tmp, image::ImageFormat::Png)?))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn record(step: usize) -> StepRecord {
        StepRecord {
            step,
            loss: 1.0 / (step + 1) as f64,
            rgb: 0.5,
            mse: 0.4 / (step + 1) as f64,
            lpips: Some(0.3),
            cam: None,
            ray: Some(0.01),
            psnr: 20.0,
            lr: 1e-4,
            interval: 3,
            interval_source: "curriculum".into(),
            threshold: 0.9,
            views: 2,
            targets: 1,
            scene: "s".into(),
            grad_norm: 1.0,
            seconds: 0.1,
        }
    }

    #[test]
    fn log_resumes_after_the_checkpoint_and_curves_are_drawn() {
        register_fonts();
        let dir = std::env::temp_dir().join(format!("nodrift3r-report-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let log = dir.join("log.jsonl");
        let (mut l, kept) = StepLog::open(&log, None).unwrap();
        assert!(kept.is_empty());
        for s in 0..5 {
            l.append(&record(s)).unwrap();
        }
        drop(l);
        // a torn last line, as a kill mid-write leaves it
        std::fs::OpenOptions::new().append(true).open(&log).unwrap().write_all(b"{\"step\": 5, \"lo").unwrap();
        let (_, kept) = StepLog::open(&log, Some(2)).unwrap();
        assert_eq!(kept.iter().map(|r| r.step).collect::<Vec<_>>(), vec![0, 1, 2]);
        assert_eq!(std::fs::read_to_string(&log).unwrap().lines().count(), 3);
        let png = dir.join("curves.png");
        plot_curves(&(0..50).map(record).collect::<Vec<_>>(), &png).unwrap();
        let img = image::open(&png).unwrap().to_rgb8();
        assert_eq!(img.dimensions(), (960, 540));
        let non_white = img.pixels().filter(|p| p.0 != [255, 255, 255]).count();
        assert!(non_white > 5000, "the plot has axes, labels and lines ({non_white} ink pixels)");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
