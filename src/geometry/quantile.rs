//! The one quantile of the project: linear interpolation between order statistics (numpy's default percentile
//! and `torch.quantile`), computed in the caller's precision, plus the index form that lets a tensor quantile
//! keep its gradient (the value is gathered from the tensor, so it stays on the graph).

use anyhow::{ensure, Result};

/// Values a quantile can be taken of: f32 (torch.quantile on f32 tensors) and f64 (numpy).
pub trait QuantileValue: Copy {
    fn total_order(&self, other: &Self) -> std::cmp::Ordering;
    fn is_nan_value(&self) -> bool;
    /// `lo + (hi − lo)·frac` in the value's own precision, as both references compute it.
    fn lerp(lo: Self, hi: Self, frac: f64) -> Self;
}

impl QuantileValue for f32 {
    fn total_order(&self, other: &Self) -> std::cmp::Ordering {
        self.total_cmp(other)
    }
    fn is_nan_value(&self) -> bool {
        self.is_nan()
    }
    fn lerp(lo: Self, hi: Self, frac: f64) -> Self {
        lo + (hi - lo) * frac as f32
    }
}

impl QuantileValue for f64 {
    fn total_order(&self, other: &Self) -> std::cmp::Ordering {
        self.total_cmp(other)
    }
    fn is_nan_value(&self) -> bool {
        self.is_nan()
    }
    fn lerp(lo: Self, hi: Self, frac: f64) -> Self {
        lo + (hi - lo) * frac
    }
}

/// Where the q-quantile of `values` sits: the indices (into `values`) of the lower and upper order statistics and
/// the interpolation weight of the upper one. Rank = q·(n−1).
pub fn quantile_position<T: QuantileValue>(values: &[T], q: f64) -> Result<(usize, usize, f64)> {
    ensure!(!values.is_empty(), "quantile of an empty set");
    ensure!((0.0..=1.0).contains(&q), "quantile level {q} outside [0, 1]");
    ensure!(values.iter().all(|x| !x.is_nan_value()), "quantile input contains NaN");
    let mut order: Vec<usize> = (0..values.len()).collect();
    order.sort_by(|&a, &b| values[a].total_order(&values[b]));
    let rank = q * (values.len() - 1) as f64;
    let (lo, hi) = (rank.floor() as usize, rank.ceil() as usize);
    Ok((order[lo], order[hi], rank - lo as f64))
}

/// The q-quantile (q in [0, 1]) with linear interpolation.
pub fn quantile<T: QuantileValue>(values: &[T], q: f64) -> Result<T> {
    let (lo, hi, frac) = quantile_position(values, q)?;
    Ok(T::lerp(values[lo], values[hi], frac))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn interpolates_like_numpy_and_torch() {
        let v = [4.0f32, 1.0, 3.0, 2.0];
        assert_eq!(quantile(&v, 0.5).unwrap(), 2.5);
        assert_eq!(quantile(&v, 1.0).unwrap(), 4.0);
        assert_eq!(quantile(&v, 0.0).unwrap(), 1.0);
        assert!((quantile(&v, 0.99).unwrap() - 3.97).abs() < 1e-6);
        // numpy.percentile([1, 2, 3, 4, 10], 40) = 2.6
        assert!((quantile(&[10.0f64, 1.0, 3.0, 2.0, 4.0], 0.4).unwrap() - 2.6).abs() < 1e-12);
        assert_eq!(quantile_position(&v, 0.5).unwrap(), (3, 2, 0.5));
        assert!(quantile::<f32>(&[], 0.5).is_err());
        assert!(quantile(&[1.0f32, f32::NAN], 0.5).is_err());
        assert!(quantile(&v, 1.5).is_err());
    }
}
