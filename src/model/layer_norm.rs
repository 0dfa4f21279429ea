//! LayerNorm over the last dimension for tracked f32 tensors on the CPU: one parallel pass forward and one
//! backward, instead of the composed form's nine candle ops (each a pass and a buffer of its own, several of them
//! single-threaded) and their backward ops. It runs where a checkpointed block or head is recomputed in a
//! training step's backward (every LayerNorm of the backbone and the QK-norms). Other devices and dtypes keep the
//! composed form (`candle_nn::ops::layer_norm_slow`), whose gradient candle derives: the twin CI runs in the
//! generic-path mode.
//!
//! The same formula: `y = (x - μ) / √(σ² + ε) · w + b` with the biased variance, its sums in f64 per row. The
//! backward, with `x̂ = (x - μ)/σ` and `gw = g ∘ w`: `dx = (gw - mean(gw) - x̂ · mean(gw ∘ x̂)) / σ`,
//! `dw = Σ_rows g ∘ x̂`, `db = Σ_rows g`; the row sums run over `band_sums`' fixed bands of rows and are added in
//! band order, so results do not depend on the thread count.

use candle_core::{bail, CpuStorage, CustomOp3, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use super::band_sums::{add_bands, BAND_ROWS};
use super::dispatch::enter_cpu_kernel;
use super::storage_slice::contiguous_slice;


/// `layer_norm(x, weight, bias)` with a fused backward (f32, CPU, contiguous x; `weight`, `bias` [dim]).
pub(crate) fn fused_layer_norm(x: &Tensor, weight: &Tensor, bias: &Tensor, eps: f32) -> Result<Tensor> {
    x.contiguous()?.apply_op3(&weight.contiguous()?, &bias.contiguous()?, FusedLayerNorm { eps })
}

struct FusedLayerNorm {
    eps: f32,
}

/// Mean and 1/σ of one row, in f64.
fn moments(row: &[f32], eps: f32) -> (f32, f32) {
    let n = row.len() as f64;
    let mean = row.iter().map(|&v| v as f64).sum::<f64>() / n;
    let var = row.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / n;
    (mean as f32, (1.0 / (var + eps as f64).sqrt()) as f32)
}

/// The three inputs as slices, checked to fit: x [rows, dim], weight and bias [dim].
fn operands<'a>(
    (sx, lx): (&'a CpuStorage, &Layout),
    (sw, lw): (&'a CpuStorage, &Layout),
    (sb, lb): (&'a CpuStorage, &Layout),
    what: &str,
) -> Result<(&'a [f32], &'a [f32], &'a [f32])> {
    let (x, w, b) = (contiguous_slice::<f32>(sx, lx, what)?, contiguous_slice::<f32>(sw, lw, what)?, contiguous_slice::<f32>(sb, lb, what)?);
    let dim = w.len();
    if dim == 0 || b.len() != dim || lx.shape().dims().last() != Some(&dim) || x.len() % dim != 0 {
        bail!("{what}: input {:?}, weight {:?} and bias {:?} do not fit", lx.shape(), lw.shape(), lb.shape());
    }
    Ok((x, w, b))
}

impl CustomOp3 for FusedLayerNorm {
    fn name(&self) -> &'static str {
        "fused-layer-norm"
    }

    fn cpu_fwd(&self, sx: &CpuStorage, lx: &Layout, sw: &CpuStorage, lw: &Layout, sb: &CpuStorage, lb: &Layout) -> Result<(CpuStorage, Shape)> {
        enter_cpu_kernel("fused-layer-norm")?;
        let (x, w, b) = operands((sx, lx), (sw, lw), (sb, lb), "layer norm")?;
        let dim = w.len();
        let mut y = vec![0f32; x.len()];
        y.par_chunks_mut(dim).zip(x.par_chunks(dim)).for_each(|(yr, xr)| {
            let (mean, inv_std) = moments(xr, self.eps);
            for (((o, &v), &wv), &bv) in yr.iter_mut().zip(xr).zip(w).zip(b) {
                *o = (v - mean) * inv_std * wv + bv;
            }
        });
        Ok((CpuStorage::F32(y), lx.shape().clone()))
    }

    fn bwd(&self, x: &Tensor, weight: &Tensor, _bias: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let dim = weight.elem_count();
        let rows = x.elem_count() / dim.max(1);
        // one op gives all three: dx in the first `rows` rows, then dw, then db
        let all = x.apply_op3_no_bwd(weight, &grad.contiguous()?, &LayerNormBackward { eps: self.eps })?;
        let dx = all.narrow(0, 0, rows)?.reshape(x.shape())?;
        let (dw, db) = (all.get(rows)?.reshape(weight.shape())?, all.get(rows + 1)?.reshape(weight.shape())?);
        Ok((Some(dx), Some(dw), Some(db)))
    }
}

/// (x, weight, grad) -> [rows + 2, dim]: dx, then dw, then db.
struct LayerNormBackward {
    eps: f32,
}

impl CustomOp3 for LayerNormBackward {
    fn name(&self) -> &'static str {
        "fused-layer-norm-backward"
    }

    fn cpu_fwd(&self, sx: &CpuStorage, lx: &Layout, sw: &CpuStorage, lw: &Layout, sg: &CpuStorage, lg: &Layout) -> Result<(CpuStorage, Shape)> {
        enter_cpu_kernel("fused-layer-norm-backward")?;
        // the gradient has x's shape; `operands` checks the weight against x
        let (x, w, _) = operands((sx, lx), (sw, lw), (sw, lw), "layer norm backward")?;
        let g = contiguous_slice::<f32>(sg, lg, "layer norm backward")?;
        let dim = w.len();
        let rows = x.len() / dim;
        if g.len() != x.len() {
            bail!("layer norm backward: gradient {:?} for input {:?}", lg.shape(), lx.shape());
        }
        let mut out = vec![0f32; (rows + 2) * dim];
        let (dx, sums) = out.split_at_mut(rows * dim);
        // per band of rows: dx, and the band's partial dw, db (f64)
        let partials: Vec<(Vec<f64>, Vec<f64>)> = dx
            .par_chunks_mut(BAND_ROWS * dim)
            .zip(x.par_chunks(BAND_ROWS * dim).zip(g.par_chunks(BAND_ROWS * dim)))
            .map(|(dxb, (xb, gb))| {
                let (mut dw, mut db) = (vec![0f64; dim], vec![0f64; dim]);
                for ((dxr, xr), gr) in dxb.chunks_exact_mut(dim).zip(xb.chunks_exact(dim)).zip(gb.chunks_exact(dim)) {
                    let (mean, inv_std) = moments(xr, self.eps);
                    let (mut sum_gw, mut sum_gw_xhat) = (0f64, 0f64);
                    for (((&xv, &gv), &wv), (dw, db)) in xr.iter().zip(gr).zip(w).zip(dw.iter_mut().zip(db.iter_mut())) {
                        let xhat = (xv - mean) * inv_std;
                        let gw = (gv * wv) as f64;
                        sum_gw += gw;
                        sum_gw_xhat += gw * xhat as f64;
                        *dw += (gv * xhat) as f64;
                        *db += gv as f64;
                    }
                    let (mean_gw, mean_gw_xhat) = ((sum_gw / dim as f64) as f32, (sum_gw_xhat / dim as f64) as f32);
                    for (((d, &xv), &gv), &wv) in dxr.iter_mut().zip(xr).zip(gr).zip(w) {
                        let xhat = (xv - mean) * inv_std;
                        *d = (gv * wv - mean_gw - xhat * mean_gw_xhat) * inv_std;
                    }
                }
                (dw, db)
            })
            .collect();
        let (dw, db): (Vec<Vec<f64>>, Vec<Vec<f64>>) = partials.into_iter().unzip();
        sums[..dim].copy_from_slice(&add_bands(&dw, dim));
        sums[dim..].copy_from_slice(&add_bands(&db, dim));
        Ok((CpuStorage::F32(out), Shape::from((rows + 2, dim))))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    fn max_rel_difference(a: &Tensor, b: &Tensor) -> f32 {
        let scale = b.abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap().max(1e-6);
        (a - b).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap() / scale
    }

    #[test]
    fn fused_layer_norm_matches_the_composed_form_and_its_gradients() {
        let dev = Device::Cpu;
        // rows off the 256-row bands (600: three bands, the last ragged), a 1024-wide row like the backbone's, QK-norm's 64
        for (rows, dim) in [(3, 16), (130, 1024), (600, 64)] {
            let x = Var::from_tensor(&(Tensor::randn(0f32, 2.0, (rows, dim), &dev).unwrap() + 0.5).unwrap()).unwrap();
            let w = Var::from_tensor(&Tensor::randn(1f32, 0.2, dim, &dev).unwrap()).unwrap();
            let b = Var::from_tensor(&Tensor::randn(0f32, 0.2, dim, &dev).unwrap()).unwrap();
            let probe = Tensor::randn(0f32, 1.0, (rows, dim), &dev).unwrap();
            let run = |fused: bool| {
                let y = if fused {
                    fused_layer_norm(x.as_tensor(), w.as_tensor(), b.as_tensor(), 1e-6).unwrap()
                } else {
                    candle_nn::ops::layer_norm_slow(x.as_tensor(), w.as_tensor(), b.as_tensor(), 1e-6).unwrap()
                };
                let grads = (&y * &probe).unwrap().sum_all().unwrap().backward().unwrap();
                let grad = |v: &Var| grads.get(v.as_tensor()).expect("every input receives a gradient").clone();
                [y, grad(&x), grad(&w), grad(&b)]
            };
            let (fused, composed) = (run(true), run(false));
            for (name, a, c) in ["y", "dx", "dw", "db"].iter().zip(&fused).zip(&composed).map(|((n, a), c)| (n, a, c)) {
                let e = max_rel_difference(a, c);
                assert!(e < 2e-5, "{rows}x{dim} {name}: relative difference {e:.2e}");
            }
        }
    }
}
