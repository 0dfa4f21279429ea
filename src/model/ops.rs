//! Small building blocks shared by every box of the network.

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

/// LayerNorm over the last dimension with an explicit epsilon (DA3 mixes 1e-6 and 1e-5).
#[derive(Debug, Clone)]
pub struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
    eps: f32,
}

impl LayerNorm {
    pub fn new(vb: VarBuilder, dim: usize, eps: f64) -> Result<Self> {
        Ok(Self { weight: vb.get(dim, "weight")?, bias: vb.get(dim, "bias")?, eps: eps as f32 })
    }
}

impl Module for LayerNorm {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let x = x.contiguous()?;
        candle_nn::ops::layer_norm(&x, &self.weight, &self.bias, self.eps)
    }
}

/// Linear layer [out, in] with bias, as PyTorch stores it.
pub fn linear(vb: VarBuilder, in_dim: usize, out_dim: usize) -> Result<candle_nn::Linear> {
    candle_nn::linear(in_dim, out_dim, vb)
}

/// Softmax over the last dimension.
pub fn softmax_last(x: &Tensor) -> Result<Tensor> {
    candle_nn::ops::softmax_last_dim(x)
}


/// Exact (erf) GELU, parallel over CPU threads; candle's own unary kernel is single-threaded and was
/// 9-12 % of a ViT block here. Other devices and dtypes use candle's kernel. Differentiable.
pub fn gelu_erf(x: &Tensor) -> Result<Tensor> {
    if x.device().is_cpu() && x.dtype() == candle_core::DType::F32 {
        x.contiguous()?.apply_op1(ParallelGeluErf)
    } else {
        x.gelu_erf()
    }
}

struct ParallelGeluErf;

/// Elements per rayon task: big enough to amortise scheduling.
const GELU_CHUNK: usize = 1 << 14;

fn gelu_f32(v: f32) -> f32 {
    (candle_core::cpu::erf::erf_f32(v * std::f32::consts::FRAC_1_SQRT_2) + 1.0) * 0.5 * v
}

/// d/dx [x Φ(x)] = Φ(x) + x φ(x)
fn gelu_grad_f32(v: f32) -> f32 {
    let cdf = 0.5 * (1.0 + candle_core::cpu::erf::erf_f32(v * std::f32::consts::FRAC_1_SQRT_2));
    let pdf = (-0.5 * v * v).exp() * 0.398_942_3;
    cdf + v * pdf
}

impl candle_core::CustomOp1 for ParallelGeluErf {
    fn name(&self) -> &'static str {
        "parallel-gelu-erf"
    }

    fn cpu_fwd(&self, storage: &candle_core::CpuStorage, layout: &candle_core::Layout) -> Result<(candle_core::CpuStorage, candle_core::Shape)> {
        use rayon::prelude::*;
        let candle_core::CpuStorage::F32(data) = storage else { candle_core::bail!("parallel gelu: f32 only") };
        let Some((start, end)) = layout.contiguous_offsets() else { candle_core::bail!("parallel gelu: contiguous input only") };
        let src = &data[start..end];
        let mut out = vec![0f32; src.len()];
        out.par_chunks_mut(GELU_CHUNK).zip(src.par_chunks(GELU_CHUNK)).for_each(|(o, s)| {
            o.iter_mut().zip(s).for_each(|(o, &v)| *o = gelu_f32(v));
        });
        Ok((candle_core::CpuStorage::F32(out), layout.shape().clone()))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad_res: &Tensor) -> Result<Option<Tensor>> {
        let x = arg.flatten_all()?.to_vec1::<f32>()?;
        let d: Vec<f32> = x.iter().map(|&v| gelu_grad_f32(v)).collect();
        let d = Tensor::from_vec(d, arg.shape(), arg.device())?;
        Ok(Some(grad_res.mul(&d)?))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    #[test]
    fn parallel_gelu_matches_candle_and_has_the_right_gradient() {
        let x = Tensor::randn(0f32, 2.0, (3, 40_000), &Device::Cpu).unwrap();
        let ours = gelu_erf(&x).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let theirs = x.gelu_erf().unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(ours, theirs);

        let v = Var::from_tensor(&Tensor::new(&[-2.5f32, -0.7, 0.0, 0.3, 1.9], &Device::Cpu).unwrap()).unwrap();
        let grads = gelu_erf(v.as_tensor()).unwrap().sum_all().unwrap().backward().unwrap();
        let g = grads.get(v.as_tensor()).unwrap().to_vec1::<f32>().unwrap();
        for (i, &x0) in [-2.5f64, -0.7, 0.0, 0.3, 1.9].iter().enumerate() {
            let f = |x: f64| x * 0.5 * (1.0 + libm_erf(x / std::f64::consts::SQRT_2));
            let fd = (f(x0 + 1e-4) - f(x0 - 1e-4)) / 2e-4;
            assert!((g[i] as f64 - fd).abs() < 1e-4, "d gelu at {x0}: {} vs {fd}", g[i]);
        }
    }

    fn libm_erf(x: f64) -> f64 {
        candle_core::cpu::erf::erf_f64(x)
    }
}
