//! Column sums of row-major matrices over fixed bands of rows, each band summed in f64 and the bands added in
//! order: the weight, bias and scale gradients of the CPU backward kernels, the same for any thread count.

use rayon::prelude::*;

/// Rows per band.
pub(crate) const BAND_ROWS: usize = 256;

/// `Σ_rows a[r, j] (· b[r, j])` of row-major [rows, cols] matrices (`b`, if given, the shape of `a`).
pub(crate) fn column_sums(a: &[f32], b: Option<&[f32]>, cols: usize) -> Vec<f32> {
    let band = BAND_ROWS * cols;
    let partials: Vec<Vec<f64>> = a
        .par_chunks(band)
        .enumerate()
        .map(|(i, ab)| {
            let mut sums = vec![0f64; cols];
            let bb = b.map(|b| &b[i * band..(i * band + ab.len()).min(b.len())]);
            for (r, row) in ab.chunks_exact(cols).enumerate() {
                match bb {
                    Some(bb) => {
                        for ((s, &x), &y) in sums.iter_mut().zip(row).zip(&bb[r * cols..]) {
                            *s += (x * y) as f64;
                        }
                    }
                    None => {
                        for (s, &x) in sums.iter_mut().zip(row) {
                            *s += x as f64;
                        }
                    }
                }
            }
            sums
        })
        .collect();
    add_bands(&partials, cols)
}

/// The bands' partial sums added in band order.
pub(crate) fn add_bands(partials: &[Vec<f64>], cols: usize) -> Vec<f32> {
    (0..cols).map(|j| partials.iter().map(|p| p[j]).sum::<f64>() as f32).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn column_sums_match_the_plain_sums_across_bands() {
        // 600 rows: two whole bands and a ragged third
        let (rows, cols) = (600, 7);
        let a: Vec<f32> = (0..rows * cols).map(|i| ((i * 37 % 101) as f32 - 50.0) / 8.0).collect();
        let b: Vec<f32> = (0..rows * cols).map(|i| ((i * 13 % 29) as f32 - 14.0) / 4.0).collect();
        for weighted in [false, true] {
            let got = column_sums(&a, weighted.then_some(&b[..]), cols);
            for (j, &g) in got.iter().enumerate() {
                let want: f64 = (0..rows).map(|r| a[r * cols + j] as f64 * if weighted { b[r * cols + j] as f64 } else { 1.0 }).sum();
                assert!((g as f64 - want).abs() <= 1e-6 * want.abs().max(1.0), "column {j}, weighted {weighted}: {g} vs {want}");
            }
        }
    }
}
