//! Reference-view selection (`model/reference_view_selector.py`): which view anchors the world frame.

use anyhow::bail;
use candle_core::{DType, Result, Tensor};
use std::str::FromStr;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum RefViewStrategy {
    First,
    Middle,
    /// view whose similarity, norm and variance are closest to the middle of their ranges
    #[default]
    SaddleBalanced,
    /// view with the widest range of similarities to the others
    SaddleSimRange,
}

impl FromStr for RefViewStrategy {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> anyhow::Result<Self> {
        Ok(match s {
            "first" => Self::First,
            "middle" => Self::Middle,
            "saddle_balanced" => Self::SaddleBalanced,
            "saddle_sim_range" => Self::SaddleSimRange,
            other => bail!("unknown reference-view strategy `{other}` (first | middle | saddle_balanced | saddle_sim_range)"),
        })
    }
}

/// cls: [S, D] class tokens after the block before `alt_start - 1`.
pub fn select_reference_view(cls: &Tensor, strategy: RefViewStrategy) -> Result<usize> {
    let rows = cls.to_dtype(DType::F64)?.to_vec2::<f64>()?;
    Ok(select_from_rows(&rows, strategy))
}

pub fn select_from_rows(rows: &[Vec<f64>], strategy: RefViewStrategy) -> usize {
    let s = rows.len();
    if s <= 1 {
        return 0;
    }
    match strategy {
        RefViewStrategy::First => return 0,
        RefViewStrategy::Middle => return s / 2,
        _ => {}
    }
    let norms: Vec<f64> = rows.iter().map(|r| r.iter().map(|v| v * v).sum::<f64>().sqrt()).collect();
    let unit: Vec<Vec<f64>> = rows.iter().zip(&norms).map(|(r, n)| r.iter().map(|v| v / n).collect()).collect();
    // similarity with the identity subtracted, as the reference does (the diagonal is ~0, not exactly 0)
    let sim: Vec<Vec<f64>> = (0..s)
        .map(|a| {
            (0..s)
                .map(|b| unit[a].iter().zip(&unit[b]).map(|(x, y)| x * y).sum::<f64>() - if a == b { 1.0 } else { 0.0 })
                .collect()
        })
        .collect();
    match strategy {
        RefViewStrategy::SaddleSimRange => argmax(
            &sim.iter()
                .map(|row| row.iter().cloned().fold(f64::MIN, f64::max) - row.iter().cloned().fold(f64::MAX, f64::min))
                .collect::<Vec<_>>(),
        ),
        _ => {
            let sim_score: Vec<f64> = sim.iter().map(|row| row.iter().sum::<f64>() / (s - 1) as f64).collect();
            let var: Vec<f64> = unit
                .iter()
                .map(|u| {
                    let mean = u.iter().sum::<f64>() / u.len() as f64;
                    u.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (u.len() - 1) as f64
                })
                .collect();
            let (a, b, c) = (min_max(&sim_score), min_max(&norms), min_max(&var));
            let balance: Vec<f64> =
                (0..s).map(|i| (a[i] - 0.5).abs() + (b[i] - 0.5).abs() + (c[i] - 0.5).abs()).collect();
            argmin(&balance)
        }
    }
}

fn min_max(v: &[f64]) -> Vec<f64> {
    let lo = v.iter().cloned().fold(f64::MAX, f64::min);
    let hi = v.iter().cloned().fold(f64::MIN, f64::max);
    v.iter().map(|x| (x - lo) / (hi - lo + 1e-8)).collect()
}

/// First index of the maximum, like torch.argmax.
fn argmax(v: &[f64]) -> usize {
    v.iter().enumerate().fold(0, |best, (i, x)| if *x > v[best] { i } else { best })
}

fn argmin(v: &[f64]) -> usize {
    v.iter().enumerate().fold(0, |best, (i, x)| if *x < v[best] { i } else { best })
}
