//! `drift.png`: each metric against the number of context views, one line per model (plotters).

use std::path::Path;

use anyhow::{Context, Result};
use image::RgbImage;
use plotters::prelude::*;

use super::results::{summarise, ModelResult, Summary};
use crate::export::write_atomically;

const COLOURS: [RGBColor; 6] =
    [RGBColor(31, 119, 180), RGBColor(214, 39, 40), RGBColor(44, 160, 44), RGBColor(255, 127, 14), RGBColor(148, 103, 189), RGBColor(0, 0, 0)];

type Metric = (&'static str, fn(&Summary) -> Option<f64>);

const METRICS: [Metric; 6] = [
    ("PSNR (dB)", |s| s.psnr),
    ("SSIM", |s| s.ssim),
    ("LPIPS (VGG)", |s| s.lpips),
    ("pose AUC@10, first-view", |s| Some(s.first_view_auc[1])),
    ("pose AUC@30, all pairs", |s| s.all_pairs_auc.iter().find(|x| x.0 == 30).map(|x| x.1)),
    ("ATE (Sim(3)-aligned)", |s| s.ate),
];

pub fn plot(results: &[ModelResult], path: &Path) -> Result<()> {
    crate::train::report::register_fonts();
    let (w, h) = (1200u32, 720u32);
    let mut buf = vec![255u8; (w * h * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        root.fill(&WHITE)?;
        let panels = root.split_evenly((2, 3));
        let views: Vec<usize> = results.iter().flat_map(|m| m.by_views.keys().copied()).collect();
        let (vmin, vmax) = (views.iter().copied().min().unwrap_or(1), views.iter().copied().max().unwrap_or(2).max(2));
        for (panel, (name, f)) in panels.iter().zip(METRICS) {
            let series: Vec<(String, Vec<(f64, f64)>)> = results
                .iter()
                .map(|m| (m.label.clone(), m.by_views.iter().filter_map(|(v, rows)| f(&summarise(rows)).filter(|x| x.is_finite()).map(|y| (*v as f64, y))).collect()))
                .collect();
            let ys: Vec<f64> = series.iter().flat_map(|s| s.1.iter().map(|p| p.1)).collect();
            let (lo, hi) = match (ys.iter().cloned().reduce(f64::min), ys.iter().cloned().reduce(f64::max)) {
                (Some(a), Some(b)) if b > a => (a - 0.1 * (b - a), b + 0.1 * (b - a)),
                (Some(a), _) => (a - 0.5 * a.abs().max(0.1), a + 0.5 * a.abs().max(0.1)),
                _ => (0.0, 1.0),
            };
            let mut chart = ChartBuilder::on(panel)
                .caption(name, ("sans-serif", 18))
                .margin(10)
                .x_label_area_size(30)
                .y_label_area_size(50)
                .build_cartesian_2d(vmin as f64..vmax as f64, lo..hi)?;
            chart.configure_mesh().x_desc("context views").draw()?;
            for (k, (label, pts)) in series.into_iter().enumerate() {
                if pts.is_empty() {
                    continue;
                }
                let colour = COLOURS[k % COLOURS.len()];
                chart.draw_series(pts.iter().map(|p| Circle::new(*p, 4, colour.filled())))?;
                chart
                    .draw_series(LineSeries::new(pts, colour.stroke_width(2)))?
                    .label(label)
                    .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], colour.stroke_width(2)));
            }
            chart.configure_series_labels().background_style(WHITE.mix(0.8)).border_style(BLACK).label_font(("sans-serif", 12)).draw()?;
        }
        root.present()?;
    }
    let img = RgbImage::from_raw(w, h, buf).context("plot buffer size")?;
    write_atomically(path, |tmp| Ok(img.save_with_format(tmp, image::ImageFormat::Png)?))
}
