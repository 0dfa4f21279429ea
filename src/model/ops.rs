//! Small building blocks shared by every box of the network.

use candle_core::backend::BackendStorage as _;
use candle_core::{bail, CpuStorage, CustomOp2, CustomOp3, DType, Layout, Module, Result, Shape, Tensor, WithDType};
use candle_nn::VarBuilder;
use rayon::prelude::*;
use std::sync::{Arc, OnceLock};

use super::blas::{self, gemm_into, one, zero, Precision, Threads};
use super::dispatch::{cpu_kernels, enter_cpu_kernel};
use super::checkpoint::param;
use super::int8;
pub(crate) use super::storage_slice::contiguous_slice;
use super::band_sums::column_sums;
use super::storage_slice::with_cpu_slice;
use super::winograd::{self, Conv3x3, Tiling};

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

    /// LayerNorm over the channel axis of an NCHW map (the reference permutes to NHWC and back).
    pub fn forward_channels(&self, x: &Tensor) -> Result<Tensor> {
        self.forward(&x.permute((0, 2, 3, 1))?)?.permute((0, 3, 1, 2))
    }
}

impl Module for LayerNorm {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let x = x.contiguous()?;
        let (weight, bias) = (param(&self.weight), param(&self.bias));
        // candle's fused kernel records no gradient (and has no f64): tracked f32 on the CPU takes ours (with a
        // fused backward), the other cases the composed form
        let tracked = x.track_op() || weight.track_op() || bias.track_op();
        if tracked && cpu_kernels(x.device()) && x.dtype() == DType::F32 {
            super::layer_norm::fused_layer_norm(&x, &weight, &bias, self.eps)
        } else if tracked || x.dtype() == DType::F64 {
            candle_nn::ops::layer_norm_slow(&x, &weight, &bias, self.eps)
        } else {
            candle_nn::ops::layer_norm(&x, &weight, &bias, self.eps)
        }
    }
}

/// The residual step `x + y·scale` (LayerScale), `scale` over the last dimension: one parallel pass on the CPU for
/// untracked f32 (the composed form is two serial passes), the composed form otherwise.
pub fn add_scaled(x: &Tensor, y: &Tensor, scale: &Tensor) -> Result<Tensor> {
    if untracked_cpu_f32(&[x, y, scale]) && x.dims() == y.dims() {
        x.contiguous()?.apply_op3_no_bwd(&y.contiguous()?, &scale.contiguous()?, &AddScaled)
    } else if cpu_f32(&[x, y, scale]) && x.dims() == y.dims() {
        // tracked: one node with its own backward instead of a broadcast multiply and an add
        x.contiguous()?.apply_op3(&y.contiguous()?, &scale.contiguous()?, AddScaled)
    } else {
        x + y.broadcast_mul(scale)?
    }
}

struct AddScaled;

impl CustomOp3 for AddScaled {
    fn name(&self) -> &'static str {
        "add-scaled"
    }

    fn cpu_fwd(&self, sx: &CpuStorage, lx: &Layout, sy: &CpuStorage, ly: &Layout, ss: &CpuStorage, ls: &Layout) -> Result<(CpuStorage, Shape)> {
        enter_cpu_kernel("add-scaled")?;
        let (x, y, s) = (contiguous_slice::<f32>(sx, lx, "add_scaled")?, contiguous_slice::<f32>(sy, ly, "add_scaled")?, contiguous_slice::<f32>(ss, ls, "add_scaled")?);
        let dim = s.len();
        if dim == 0 || x.len() != y.len() || lx.shape().dims().last() != Some(&dim) {
            bail!("add_scaled: {:?} + {:?} * {:?} do not fit", lx.shape(), ly.shape(), ls.shape());
        }
        let mut out = vec![0f32; x.len()];
        out.par_chunks_mut(dim).zip(x.par_chunks(dim).zip(y.par_chunks(dim))).for_each(|(o, (xr, yr))| {
            for (((o, &xv), &yv), &sv) in o.iter_mut().zip(xr).zip(yr).zip(s) {
                *o = xv + yv * sv;
            }
        });
        Ok((CpuStorage::F32(out), lx.shape().clone()))
    }

    /// dx = g, dy = g ∘ scale, dscale = the column sums of g ∘ y.
    fn bwd(&self, _x: &Tensor, y: &Tensor, scale: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        enter_cpu_kernel("add-scaled-backward")?;
        let grad = grad.contiguous()?;
        let dim = scale.elem_count();
        let (dy, dscale) = with_cpu_slice(&grad, "add_scaled backward", |g| {
            with_cpu_slice(y, "add_scaled backward", |ys| {
                with_cpu_slice(scale, "add_scaled backward", |s| {
                    if g.len() != ys.len() || dim == 0 || g.len() % dim != 0 {
                        bail!("add_scaled backward: gradient {:?}, y {:?}, scale {:?} do not fit", grad.shape(), y.shape(), scale.shape());
                    }
                    let mut dy = vec![0f32; g.len()];
                    dy.par_chunks_mut(dim).zip(g.par_chunks(dim)).for_each(|(dyr, gr)| {
                        for ((d, &gv), &sv) in dyr.iter_mut().zip(gr).zip(s) {
                            *d = gv * sv;
                        }
                    });
                    Ok((dy, column_sums(g, Some(ys), dim)))
                })
            })
        })?;
        let dev = y.device();
        Ok((Some(grad.clone()), Some(Tensor::from_vec(dy, y.shape(), dev)?), Some(Tensor::from_vec(dscale, scale.shape(), dev)?)))
    }
}

/// Linear layer with PyTorch's [out, in] weight and a bias. Leading dimensions are folded into one
/// matrix product (candle_nn::Linear runs one small product per leading index, which left the per-view
/// blocks of the backbone well below the gemm's throughput).
#[derive(Debug, Clone)]
pub struct Linear {
    weight: Tensor,
    bias: Tensor,
    /// the weight in bf16, made on first use under `--dtype bf16`
    weight_bf16: Arc<OnceLock<Vec<half::bf16>>>,
    /// the weight (and bias) as int8 per output channel, made on first use under `--dtype int8`
    weight_i8: Arc<OnceLock<Option<int8::PackedWeight>>>,
    /// whether `--dtype int8` may quantise it ([`linear_f32`] keeps it f32)
    int8: bool,
}

impl Module for Linear {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let dims = x.dims().to_vec();
        let (lead, inner) = dims.split_at(dims.len() - 1);
        let rows: usize = lead.iter().product();
        let x2 = x.reshape((rows, inner[0]))?;
        let y = if self.int8 && int8_product(&[&x2, &self.weight]) {
            let weight = self.weight_i8.get_or_init(|| {
                let (n, k) = self.weight.dims2().unwrap_or_default();
                let (w, b) = (host_vec::<f32>(&self.weight).unwrap_or_default(), host_vec::<f32>(&self.bias).unwrap_or_default());
                (w.len() == n * k && b.len() == n).then(|| int8::PackedWeight::new(&w, (n, k), Some(&b)))
            });
            let weight = weight.as_ref().ok_or_else(|| candle_core::Error::Msg("linear: cannot read the weight and bias for int8".into()))?;
            x2.contiguous()?.apply_op1_no_bwd(&Int8Linear(weight))?
        } else if bf16_product(&[&x2, &self.weight]) {
            let weight = self.weight_bf16.get_or_init(|| blas::to_bf16(&host_vec::<f32>(&self.weight).unwrap_or_default()));
            let (n, k) = self.weight.dims2()?;
            if weight.len() != n * k {
                bail!("linear: cannot read the {n}x{k} weight for bf16");
            }
            x2.contiguous()?.apply_op1_no_bwd(&Bf16Linear { weight: weight.as_slice(), n, k })?.broadcast_add(&self.bias)?
        } else {
            let (weight, bias) = (param(&self.weight), param(&self.bias));
            if untracked_cpu_f32(&[&x2, &weight, &bias]) {
                x2.contiguous()?.apply_op3_no_bwd(&weight.contiguous()?, &bias.contiguous()?, &F32Linear)?
            } else if cpu_f32(&[&x2, &weight, &bias]) {
                // tracked: one node whose backward is three products of our own, not candle's matmul, transpose
                // and broadcast add (each a node whose gradient candle accumulates into a zeroed buffer)
                x2.contiguous()?.apply_op3(&weight.contiguous()?, &bias.contiguous()?, F32Linear)?
            } else {
                x2.matmul(&weight.t()?)?.broadcast_add(&bias)?
            }
        };
        let mut out_dims = lead.to_vec();
        out_dims.push(self.weight.dim(0)?);
        y.reshape(out_dims)
    }
}

pub fn linear(vb: VarBuilder, in_dim: usize, out_dim: usize) -> Result<Linear> {
    let (weight, bias) = (vb.get((out_dim, in_dim), "weight")?, vb.get(out_dim, "bias")?);
    Ok(Linear { weight, bias, weight_bf16: Default::default(), weight_i8: Default::default(), int8: true })
}

/// A [`linear`] that `--dtype int8` leaves in f32: the camera decoder's, whose products have one row per view (int8
/// would save nothing) and whose short raw quaternion turns quantisation error into degrees of rotation (4.4° on
/// the tiny parity model with these quantised).
pub fn linear_f32(vb: VarBuilder, in_dim: usize, out_dim: usize) -> Result<Linear> {
    Ok(Linear { int8: false, ..linear(vb, in_dim, out_dim)? })
}

/// Whether a linear of these f32 CPU tensors runs as an int8 product: only under `--dtype int8` and never for
/// tracked tensors.
fn int8_product(ts: &[&Tensor]) -> bool {
    blas::precision() == Precision::Int8 && untracked_cpu_f32(ts)
}

/// Whether a product of these f32 CPU tensors runs in bf16: only under `--dtype bf16` and never for tracked
/// tensors (training keeps f32 and its gradients).
pub(crate) fn bf16_product(ts: &[&Tensor]) -> bool {
    blas::precision() == Precision::Bf16 && untracked_cpu_f32(ts)
}

fn untracked_cpu_f32(ts: &[&Tensor]) -> bool {
    cpu_f32(ts) && ts.iter().all(|t| !t.track_op())
}

/// Whether these tensors are f32 on the CPU, where our CPU kernels run.
fn cpu_f32(ts: &[&Tensor]) -> bool {
    ts.iter().all(|t| cpu_kernels(t.device()) && t.dtype() == DType::F32)
}


/// `x[m, k] · weightᵀ + bias` in f32 through [`blas::gemm_into`]: its bands of rows keep both cores busy (candle's
/// matmul splits one product and reached 1.4x one core's speed on two), and the product accumulates onto the bias
/// rows (torch's addmm), which saves a pass and a fresh buffer the size of the output.
struct F32Linear;

impl CustomOp3 for F32Linear {
    fn name(&self) -> &'static str {
        "f32-linear"
    }

    fn cpu_fwd(&self, sx: &CpuStorage, lx: &Layout, sw: &CpuStorage, lw: &Layout, sb: &CpuStorage, lb: &Layout) -> Result<(CpuStorage, Shape)> {
        enter_cpu_kernel("f32-linear")?;
        let x = contiguous_slice::<f32>(sx, lx, "linear")?;
        let (w, bias) = (contiguous_slice::<f32>(sw, lw, "linear")?, contiguous_slice::<f32>(sb, lb, "linear")?);
        let ((m, k), (n, kw)) = (lx.shape().dims2()?, lw.shape().dims2()?);
        if k != kw || bias.len() != n {
            bail!("linear: input has {k} features, the weight {kw}x{n}, the bias {}", bias.len());
        }
        let mut y = vec![0f32; m * n];
        y.par_chunks_mut(n).for_each(|row| row.copy_from_slice(bias));
        // SAFETY: x is [m, k] row-major, the weight [n, k] row-major read transposed, y is [m, n].
        unsafe {
            gemm_into((m, n, k), y.as_mut_ptr(), n, (true, 1.0), x.as_ptr(), (1, k), w.as_ptr(), (k, 1), Threads::All);
        }
        Ok((CpuStorage::F32(y), Shape::from((m, n))))
    }

    /// dx = g · w, dw = gᵀ · x (both in bands of rows on every core), db = the column sums of g.
    fn bwd(&self, x: &Tensor, w: &Tensor, _b: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        enter_cpu_kernel("f32-linear-backward")?;
        let ((m, k), n) = (x.dims2()?, w.dim(0)?);
        let grad = grad.contiguous()?;
        let (mut dx, mut dw) = (vec![0f32; m * k], vec![0f32; n * k]);
        let db = with_cpu_slice(&grad, "linear backward", |g| {
            with_cpu_slice(x, "linear backward", |xs| {
                with_cpu_slice(w, "linear backward", |ws| {
                    if g.len() != m * n || xs.len() != m * k || ws.len() != n * k {
                        bail!("linear backward: gradient {:?}, input {:?}, weight {:?} do not fit", grad.shape(), x.shape(), w.shape());
                    }
                    // SAFETY: g is [m, n], w [n, k], x [m, k] row-major; gᵀ is g read with swapped strides; dx is
                    // [m, k], dw [n, k].
                    unsafe {
                        gemm_into((m, k, n), dx.as_mut_ptr(), k, (false, 1.0), g.as_ptr(), (1, n), ws.as_ptr(), (1, k), Threads::All);
                        gemm_into((n, k, m), dw.as_mut_ptr(), k, (false, 1.0), g.as_ptr(), (n, 1), xs.as_ptr(), (1, k), Threads::All);
                    }
                    Ok(column_sums(g, None, n))
                })
            })
        })?;
        let dev = x.device();
        Ok((
            Some(Tensor::from_vec(dx, (m, k), dev)?),
            Some(Tensor::from_vec(dw, (n, k), dev)?),
            Some(Tensor::from_vec(db, n, dev)?),
        ))
    }
}

/// `x[m, k] · weightᵀ + bias` as an int8 product (`model::int8`), through the fastest kernel the CPU runs.
struct Int8Linear<'a>(&'a int8::PackedWeight);

impl candle_core::CustomOp1 for Int8Linear<'_> {
    fn name(&self) -> &'static str {
        "int8-linear"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        enter_cpu_kernel("int8-linear")?;
        let kernel = int8::Kernel::chosen().map_err(candle_core::Error::Msg)?;
        enter_cpu_kernel(kernel.counter())?;
        let x = contiguous_slice::<f32>(s, l, "int8 linear")?;
        let (m, k) = l.shape().dims2()?;
        if k != self.0.in_features() {
            bail!("int8 linear: input has {k} features, the weight {}", self.0.in_features());
        }
        Ok((CpuStorage::F32(int8::linear(x, (m, k), self.0, kernel)), Shape::from((m, self.0.out_features()))))
    }
}

/// `x[m, k] · weightᵀ` with a bf16 copy of the [n, k] weight (x rounded to bf16, f32 accumulation).
struct Bf16Linear<'a> {
    weight: &'a [half::bf16],
    n: usize,
    k: usize,
}

impl candle_core::CustomOp1 for Bf16Linear<'_> {
    fn name(&self) -> &'static str {
        "bf16-linear"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        enter_cpu_kernel("bf16-linear")?;
        let x = contiguous_slice::<f32>(s, l, "bf16 linear")?;
        let (m, k) = l.shape().dims2()?;
        if k != self.k {
            bail!("bf16 linear: input has {k} features, the weight {}", self.k);
        }
        let xb = blas::to_bf16(x);
        let mut y = vec![0f32; m * self.n];
        // SAFETY: x is [m, k] row-major, the weight [n, k] row-major read transposed, y is [m, n].
        unsafe {
            blas::gemm_bf16_into(
                (m, self.n, k),
                y.as_mut_ptr(), self.n, false,
                xb.as_ptr(), (1, k),
                self.weight.as_ptr(), (k, 1),
                Threads::All,
            )?;
        }
        Ok((CpuStorage::F32(y), Shape::from((m, self.n))))
    }
}

/// Softmax over the last dimension (the fused kernel records no gradient, so tracked tensors take the
/// composed one).
pub fn softmax_last(x: &Tensor) -> Result<Tensor> {
    if x.track_op() {
        candle_nn::ops::softmax(x, candle_core::D::Minus1)
    } else {
        candle_nn::ops::softmax_last_dim(x)
    }
}


/// Exact (erf) GELU, parallel over CPU threads and vectorised (`gelu.rs`: f32, within 5 ulp of the correctly
/// rounded value); candle's own unary kernel is single-threaded scalar libm and was 9-12 % of a ViT block here.
/// Other devices and dtypes use candle's kernel. Differentiable.
pub fn gelu_erf(x: &Tensor) -> Result<Tensor> {
    if cpu_kernels(x.device()) && x.dtype() == candle_core::DType::F32 {
        x.contiguous()?.apply_op1(ParallelGeluErf)
    } else {
        x.gelu_erf()
    }
}

struct ParallelGeluErf;

/// Elements per rayon task: big enough to amortise scheduling.
const GELU_CHUNK: usize = 1 << 14;

impl candle_core::CustomOp1 for ParallelGeluErf {
    fn name(&self) -> &'static str {
        "parallel-gelu-erf"
    }

    fn cpu_fwd(&self, storage: &candle_core::CpuStorage, layout: &candle_core::Layout) -> Result<(candle_core::CpuStorage, candle_core::Shape)> {
        enter_cpu_kernel("parallel-gelu-erf")?;
        let candle_core::CpuStorage::F32(data) = storage else { candle_core::bail!("parallel gelu: f32 only") };
        let Some((start, end)) = layout.contiguous_offsets() else { candle_core::bail!("parallel gelu: contiguous input only") };
        let src = &data[start..end];
        let mut out = vec![0f32; src.len()];
        out.par_chunks_mut(GELU_CHUNK).zip(src.par_chunks(GELU_CHUNK)).for_each(|(o, s)| {
            super::gelu::gelu_into(o, s);
        });
        Ok((candle_core::CpuStorage::F32(out), layout.shape().clone()))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad_res: &Tensor) -> Result<Option<Tensor>> {
        // this op only runs where the CPU kernels do (see `gelu_erf`), so its backward is a CPU kernel too
        Ok(Some(arg.contiguous()?.apply_op2_no_bwd(&grad_res.contiguous()?, &GeluErfBackward)?))
    }
}

/// `grad · gelu'(x)` over (x, grad), parallel and vectorised (was one serial scalar pass through libm's erf).
struct GeluErfBackward;

impl candle_core::CustomOp2 for GeluErfBackward {
    fn name(&self) -> &'static str {
        "parallel-gelu-erf-backward"
    }

    fn cpu_fwd(
        &self,
        x: &candle_core::CpuStorage,
        lx: &candle_core::Layout,
        g: &candle_core::CpuStorage,
        lg: &candle_core::Layout,
    ) -> Result<(candle_core::CpuStorage, candle_core::Shape)> {
        enter_cpu_kernel("parallel-gelu-erf-backward")?;
        let (x, g) = (contiguous_slice::<f32>(x, lx, "gelu backward")?, contiguous_slice::<f32>(g, lg, "gelu backward")?);
        if x.len() != g.len() {
            candle_core::bail!("gelu backward: {} inputs, {} gradients", x.len(), g.len());
        }
        let mut out = vec![0f32; x.len()];
        out.par_chunks_mut(GELU_CHUNK).zip(x.par_chunks(GELU_CHUNK).zip(g.par_chunks(GELU_CHUNK))).for_each(|(o, (x, g))| {
            super::gelu::gelu_backward_into(o, x, g);
        });
        Ok((candle_core::CpuStorage::F32(out), lx.shape().clone()))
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
        // candle computes (1 + erf(x/√2)) in f32, which cancels for negative x: absolute agreement only
        for (a, b) in ours.iter().zip(&theirs) {
            assert!((a - b).abs() <= 4e-7 * b.abs().max(1.0), "gelu: ours {a}, candle {b}");
        }

        let v = Var::from_tensor(&Tensor::new(&[-2.5f32, -0.7, 0.0, 0.3, 1.9], &Device::Cpu).unwrap()).unwrap();
        let grads = gelu_erf(v.as_tensor()).unwrap().sum_all().unwrap().backward().unwrap();
        let g = grads.get(v.as_tensor()).unwrap().to_vec1::<f32>().unwrap();
        for (i, &x0) in [-2.5f64, -0.7, 0.0, 0.3, 1.9].iter().enumerate() {
            let f = |x: f64| x * 0.5 * (1.0 + libm_erf(x / std::f64::consts::SQRT_2));
            let fd = (f(x0 + 1e-4) - f(x0 - 1e-4)) / 2e-4;
            assert!((g[i] as f64 - fd).abs() < 1e-4, "d gelu at {x0}: {} vs {fd}", g[i]);
        }
    }

    #[test]
    fn tracked_linear_and_layer_scale_have_the_composed_gradients() {
        let dev = Device::Cpu;
        // rows off the 256-row bands of the bias sums
        let (m, k, n) = (300, 48, 40);
        let var = |shape: &[usize], std: f32| Var::from_tensor(&Tensor::randn(0f32, std, shape, &dev).unwrap()).unwrap();
        let (x, w, b, y, scale) = (var(&[m, k], 1.0), var(&[n, k], 0.3), var(&[n], 0.3), var(&[m, n], 1.0), var(&[n], 0.5));
        let probe = Tensor::randn(0f32, 1.0, (m, n), &dev).unwrap();
        let lin = Linear { weight: w.as_tensor().clone(), bias: b.as_tensor().clone(), weight_bf16: Default::default(), weight_i8: Default::default(), int8: true };
        let run = |fused: bool| {
            let out = if fused {
                add_scaled(&lin.forward(x.as_tensor()).unwrap(), y.as_tensor(), scale.as_tensor()).unwrap()
            } else {
                let l = x.as_tensor().matmul(&w.as_tensor().t().unwrap()).unwrap().broadcast_add(b.as_tensor()).unwrap();
                (l + y.as_tensor().broadcast_mul(scale.as_tensor()).unwrap()).unwrap()
            };
            let grads = (&out * &probe).unwrap().sum_all().unwrap().backward().unwrap();
            let mut all = vec![out];
            all.extend([&x, &w, &b, &y, &scale].map(|v| grads.get(v.as_tensor()).expect("every input receives a gradient").clone()));
            all
        };
        let (fused, composed) = (run(true), run(false));
        for (name, (a, c)) in ["out", "dx", "dw", "db", "dy", "dscale"].iter().zip(fused.iter().zip(&composed)) {
            let scale = c.abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
            let diff = (a - c).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
            assert!(diff <= 1e-5 * scale.max(1.0), "{name}: difference {diff} (largest {scale})");
        }
        assert!(crate::model::dispatch::counts_of(crate::model::dispatch::PathKind::CpuKernel)
            .get("f32-linear-backward")
            .is_some_and(|&c| c > 0) || crate::model::dispatch::generic_mode());
    }

    #[test]
    fn fast_convolutions_match_candle() {
        let dev = Device::Cpu;
        for (c_in, c_out, k, stride, pad, h, w) in
            [(5, 7, 3, 1, 1, 11, 13), (16, 7, 3, 1, 1, 11, 13), (16, 7, 3, 1, 2, 11, 13), (4, 6, 1, 1, 0, 9, 8), (20, 6, 1, 1, 0, 9, 8), (3, 8, 3, 2, 1, 10, 15), (3, 4, 14, 14, 0, 28, 42)]
        {
            // (the first of each stride-1 group runs im2col; then 3x3 padding 1 takes Winograd, padding 2 and 1x1
            // the shifted products)
            let x = Tensor::randn(0f32, 1.0, (2, c_in, h, w), &dev).unwrap();
            let conv = Conv2d {
                weight: Tensor::randn(0f32, 1.0, (c_out, c_in, k, k), &dev).unwrap(),
                bias: Some(Tensor::randn(0f32, 1.0, c_out, &dev).unwrap()),
                kernel: k,
                stride,
                padding: pad,
            };
            let fast = conv.forward(&x).unwrap();
            let reference = conv.forward_candle(&x).unwrap();
            let direct = x.conv2d(&conv.weight, pad, stride, 1, 1).unwrap().broadcast_add(&conv.bias.as_ref().unwrap().reshape((1, (), 1, 1)).unwrap()).unwrap();
            assert_eq!(reference.dims(), direct.dims());
            let d = (&reference - direct).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
            assert!(d < 1e-4, "strided conv as a read-out of the stride-1 conv differs by {d}");
            assert_eq!(fast.dims(), reference.dims());
            let diff = (fast - reference).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
            assert!(diff < 1e-4, "conv k{k} s{stride} p{pad}: max difference {diff}");
        }
        // the shifted products over groups of images (3x3 with padding 2: Winograd takes padding 1): 4 images of
        // 16x256x256 make groups of 3 and 1 (the short last group lays its planes out anew over the first one's),
        // 5 images of 16x6x9 one group of 5
        for (n, h, w) in [(4, 256, 256), (5, 6, 9)] {
            let c = SHIFTED_MIN_CHANNELS;
            assert_eq!(SHIFTED_GROUP_BYTES / (4 * c * (h + 4) * (w + 4)) >= n, h < 100, "group sizes as described");
            let x = Tensor::randn(0f32, 1.0, (n, c, h, w), &dev).unwrap();
            let conv = Conv2d::from_tensors(
                Tensor::randn(0f32, 0.3, (3, c, 3, 3), &dev).unwrap(),
                Some(Tensor::randn(0f32, 1.0, 3, &dev).unwrap()),
                1,
                2,
            )
            .unwrap();
            let diff = (conv.forward(&x).unwrap() - conv.forward_candle(&x).unwrap()).unwrap().abs().unwrap().max_all().unwrap();
            assert!(diff.to_scalar::<f32>().unwrap() < 1e-4, "{n} images of {h}x{w}: max difference {diff}");
        }
        let up = PatchConvTranspose2d {
            weight: Tensor::randn(0f32, 1.0, (6, 5, 4, 4), &dev).unwrap(),
            bias: Tensor::randn(0f32, 1.0, 5, &dev).unwrap(),
            kernel: 4,
        };
        let x = Tensor::randn(0f32, 1.0, (2, 6, 3, 5), &dev).unwrap();
        let reference = x.conv_transpose2d(&up.weight, 0, 0, 4, 1).unwrap().broadcast_add(&up.bias.reshape((1, 5, 1, 1)).unwrap()).unwrap();
        let diff = (up.forward(&x).unwrap() - reference).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        assert!(diff < 1e-4, "transposed conv: max difference {diff}");
    }

    /// Central differences of sum(f(x) * probe) w.r.t. x, against candle's backward.
    fn check_gradient(name: &str, x0: &Tensor, f: impl Fn(&Tensor) -> Tensor) {
        let probe = Tensor::randn(0f64, 1.0, f(x0).dims(), &Device::Cpu).unwrap();
        let v = Var::from_tensor(x0).unwrap();
        let loss = |t: &Tensor| (f(t) * &probe).unwrap().sum_all().unwrap();
        let g = loss(v.as_tensor()).backward().unwrap().get(v.as_tensor()).unwrap().flatten_all().unwrap().to_vec1::<f64>().unwrap();
        let flat = x0.flatten_all().unwrap().to_vec1::<f64>().unwrap();
        for i in [0, flat.len() / 3, flat.len() - 1] {
            let mut plus = flat.clone();
            let mut minus = flat.clone();
            plus[i] += 1e-5;
            minus[i] -= 1e-5;
            let at = |d: Vec<f64>| loss(&Tensor::from_vec(d, x0.dims(), &Device::Cpu).unwrap()).to_scalar::<f64>().unwrap();
            let fd = (at(plus) - at(minus)) / 2e-5;
            assert!((g[i] - fd).abs() <= 1e-5 * (1.0 + fd.abs()), "{name}: d/dx[{i}] {} vs {fd}", g[i]);
        }
    }

    #[test]
    fn tracked_tensors_get_gradients_through_norm_softmax_and_attention() {
        let dev = Device::Cpu;
        let ln = LayerNorm {
            weight: Tensor::randn(1f64, 0.1, 16, &dev).unwrap(),
            bias: Tensor::randn(0f64, 0.1, 16, &dev).unwrap(),
            eps: 1e-5,
        };
        check_gradient("layer norm", &Tensor::randn(0f64, 1.0, (3, 16), &dev).unwrap(), |x| ln.forward(x).unwrap());
        check_gradient("softmax", &Tensor::randn(0f64, 1.0, (4, 9), &dev).unwrap(), |x| softmax_last(x).unwrap());
        // a stride-2 conv on an input whose height and width differ in parity (candle's own backward mis-shapes it)
        let conv = Conv2d {
            weight: Tensor::randn(0f64, 1.0, (3, 2, 3, 3), &dev).unwrap(),
            bias: Some(Tensor::randn(0f64, 1.0, 3, &dev).unwrap()),
            kernel: 3,
            stride: 2,
            padding: 1,
        };
        check_gradient("strided conv", &Tensor::randn(0f64, 1.0, (1, 2, 4, 5), &dev).unwrap(), |x| conv.forward(x).unwrap());
        let k = Tensor::randn(0f64, 1.0, (1, 2, 7, 8), &dev).unwrap();
        let v = Tensor::randn(0f64, 1.0, (1, 2, 7, 8), &dev).unwrap();
        check_gradient("attention", &Tensor::randn(0f64, 1.0, (1, 2, 5, 8), &dev).unwrap(), |q| {
            crate::model::attention::scaled_dot_product_attention(q, &k, &v).unwrap()
        });
    }

    /// Central differences of `sum(conv(x) * probe)` w.r.t. every element of the input, the weight and the bias
    /// (f64), against one backward through the tracked op with all three as `Var`s. Returns the max abs error of
    /// each gradient relative to its largest analytic element.
    fn conv_fd_errors(c_in: usize, c_out: usize, k: usize, s: usize, p: usize, h: usize, w: usize) -> [f64; 3] {
        let dev = Device::Cpu;
        let args = [
            Tensor::randn(0f64, 1.0, (2, c_in, h, w), &dev).unwrap(),
            Tensor::randn(0f64, 0.5, (c_out, c_in, k, k), &dev).unwrap(),
            Tensor::randn(0f64, 0.5, c_out, &dev).unwrap(),
        ];
        let conv = |a: &[Tensor]| Conv2d::from_tensors(a[1].clone(), Some(a[2].clone()), s, p).unwrap().forward(&a[0]).unwrap();
        let probe = Tensor::randn(0f64, 1.0, conv(&args).dims(), &dev).unwrap();
        let loss = |a: &[Tensor]| (conv(a) * &probe).unwrap().sum_all().unwrap();
        let vars: Vec<Var> = args.iter().map(|t| Var::from_tensor(t).unwrap()).collect();
        let tracked: Vec<Tensor> = vars.iter().map(|v| v.as_tensor().clone()).collect();
        let grads = loss(&tracked).backward().unwrap();
        let mut errors = [0f64; 3];
        for (j, err) in errors.iter_mut().enumerate() {
            let g = grads.get(&tracked[j]).expect("no gradient reached a tracked argument");
            assert_eq!(g.dims(), args[j].dims());
            let an = g.flatten_all().unwrap().to_vec1::<f64>().unwrap();
            let flat = args[j].flatten_all().unwrap().to_vec1::<f64>().unwrap();
            let scale = an.iter().fold(0f64, |a, g| a.max(g.abs()));
            let at = |i: usize, d: f64| {
                let mut v = flat.clone();
                v[i] += d;
                let mut a = args.clone();
                a[j] = Tensor::from_vec(v, args[j].dims(), &dev).unwrap();
                loss(&a).to_scalar::<f64>().unwrap()
            };
            for (i, &g) in an.iter().enumerate() {
                let fd = (at(i, 1e-4) - at(i, -1e-4)) / 2e-4;
                *err = err.max((fd - g).abs() / scale);
            }
        }
        errors
    }

    #[test]
    fn tracked_conv_gradients_finite_differences() {
        // stride 1 (k3 p1, k1; im2col below SHIFTED_MIN_CHANNELS input channels, shifted products from
        // there), stride 2 on an input whose height and width differ in parity (where candle's own backward
        // mis-shapes the input gradient), and the k = s = 14 patch embedding (with one unused column)
        for (c_in, c_out, k, s, p, h, w) in [
            (3, 4, 3, 1, 1, 7, 6),
            (SHIFTED_MIN_CHANNELS, 4, 3, 1, 1, 7, 6),
            // the input gradient is a convolution with c_out input channels: Winograd / shifted products from there
            (4, SHIFTED_MIN_CHANNELS, 3, 1, 1, 7, 6),
            (5, SHIFTED_MIN_CHANNELS, 1, 1, 0, 5, 6),
            (3, 5, 1, 1, 0, 5, 6),
            (SHIFTED_MIN_CHANNELS, 5, 1, 1, 0, 5, 6),
            (2, 3, 3, 2, 1, 9, 8),
            (3, 4, 14, 14, 0, 28, 43),
        ] {
            let [dx, dw, db] = conv_fd_errors(c_in, c_out, k, s, p, h, w);
            eprintln!("conv c{c_in} k{k} s{s} p{p} {h}x{w}: FD error dx {dx:.1e}, dw {dw:.1e}, db {db:.1e}");
            for (what, e) in [("dx", dx), ("dw", dw), ("db", db)] {
                assert!(e < 1e-9, "conv k{k} s{s} p{p} {h}x{w}: {what} FD error {e:e}");
            }
        }
    }

    #[test]
    fn conv_backward_computes_what_is_tracked() {
        let dev = Device::Cpu;
        let c = SHIFTED_MIN_CHANNELS;
        let x = Tensor::randn(0f32, 1.0, (2, c, 9, 8), &dev).unwrap();
        let w = Var::from_tensor(&Tensor::randn(0f32, 1.0, (4, c, 3, 3), &dev).unwrap()).unwrap();
        let b = Var::from_tensor(&Tensor::randn(0f32, 1.0, 4, &dev).unwrap()).unwrap();
        for s in [1, 2] {
            let conv = Conv2d::from_tensors(w.as_tensor().clone(), Some(b.as_tensor().clone()), s, 1).unwrap();
            let y = conv.forward(&x).unwrap();
            // the tracked op computes the same forward as the untracked one
            let untracked = Conv2d::from_tensors(w.as_tensor().detach(), Some(b.as_tensor().detach()), s, 1).unwrap();
            assert_eq!(y.flatten_all().unwrap().to_vec1::<f32>().unwrap(), untracked.forward(&x).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap());
            let g = y.sum_all().unwrap().backward().unwrap();
            assert!(g.get(&x).is_none(), "s{s}: an untracked input got a gradient");
            assert_eq!(g.get(w.as_tensor()).expect("weight gradient").dims(), w.as_tensor().dims());
            // d sum / d b_o = number of output pixels
            let db = g.get(b.as_tensor()).expect("bias gradient").to_vec1::<f32>().unwrap();
            let pixels = (y.dim(2).unwrap() * y.dim(3).unwrap() * 2) as f32;
            assert!(db.iter().all(|&d| d == pixels), "s{s}: {db:?}");
        }
        // no bias, untracked weight: only the input's gradient
        let xv = Var::from_tensor(&x).unwrap();
        let conv = Conv2d::from_tensors(w.as_tensor().detach(), None, 2, 1).unwrap();
        let g = conv.forward(xv.as_tensor()).unwrap().sum_all().unwrap().backward().unwrap();
        assert_eq!(g.get(xv.as_tensor()).expect("input gradient").dims(), x.dims());
        assert!(g.get(w.as_tensor()).is_none());
    }

    /// Tracked f32 conv forward + backward, 256 -> 256 channels, 3x3, 56x56, batch 6 (and candle's conv2d):
    /// `cargo test --workspace --lib conv_timing -- --ignored --nocapture`.
    #[test]
    #[ignore]
    fn conv_timing() {
        let dev = Device::Cpu;
        let x = Var::from_tensor(&Tensor::randn(0f32, 1.0, (6, 256, 56, 56), &dev).unwrap()).unwrap();
        let w = Var::from_tensor(&Tensor::randn(0f32, 0.02, (256, 256, 3, 3), &dev).unwrap()).unwrap();
        let b = Var::from_tensor(&Tensor::randn(0f32, 0.1, 256, &dev).unwrap()).unwrap();
        let conv = Conv2d::from_tensors(w.as_tensor().clone(), Some(b.as_tensor().clone()), 1, 1).unwrap();
        let untracked = Conv2d::from_tensors(w.as_tensor().detach(), Some(b.as_tensor().detach()), 1, 1).unwrap();
        let plain = x.as_tensor().detach();
        let seconds = |t: std::time::Instant| t.elapsed().as_secs_f64();
        for _ in 0..2 {
            let t = std::time::Instant::now();
            untracked.forward(&plain).unwrap();
            let untracked_s = seconds(t);
            let t = std::time::Instant::now();
            let y = conv.forward(x.as_tensor()).unwrap();
            let forward_s = seconds(t);
            let t = std::time::Instant::now();
            let g = y.sum_all().unwrap().backward().unwrap();
            assert!([x.as_tensor(), w.as_tensor(), b.as_tensor()].iter().all(|v| g.get(v).is_some()));
            let backward_s = seconds(t);
            // candle's conv2d, the tracked path before this op
            let t = std::time::Instant::now();
            let y = conv.forward_candle(x.as_tensor()).unwrap();
            let candle_forward_s = seconds(t);
            let t = std::time::Instant::now();
            y.sum_all().unwrap().backward().unwrap();
            println!(
                "f32 conv 6x256x56x56 -> 256, k3: forward untracked {untracked_s:.2}s, tracked {forward_s:.2}s, backward \
                 {backward_s:.2}s; candle's conv2d: forward {candle_forward_s:.2}s, backward {:.2}s",
                seconds(t)
            );
        }
    }

    fn libm_erf(x: f64) -> f64 {
        candle_core::cpu::erf::erf_f64(x)
    }
}

// ---------------------------------------------------------------------------------------------------------------
// 2D convolution

/// Bytes of one im2col tile: bounds the scratch memory of a convolution.
const IM2COL_TILE_BYTES: usize = 32 << 20;

/// Fewest input channels for the shifted-product stride-1 forward: below that its k*k products with an
/// inner dimension of `c` are memory-bound and im2col's single product is faster (3 -> 64 channels at
/// 256x256, batch 2: 113 ms im2col vs 198 ms shifted; about even at 16; shifted ahead from 32).
const SHIFTED_MIN_CHANNELS: usize = 16;

/// Bytes of padded input that the shifted-product forward gathers into one set of products (several images of a
/// small map, one image of a large one): bounds its scratch memory.
const SHIFTED_GROUP_BYTES: usize = 16 << 20;

/// The Winograd tiling of 3x3 stride-1 convolutions (F(2x2, 3x3)); `NODRIFT3R_CONV3X3=direct` keeps the shifted
/// products instead (for A/B timings and accuracy comparisons).
fn winograd() -> Option<Tiling<2>> {
    static CHOICE: OnceLock<Option<Tiling<2>>> = OnceLock::new();
    *CHOICE.get_or_init(|| (std::env::var("NODRIFT3R_CONV3X3").as_deref() != Ok("direct")).then_some(winograd::F2))
}

/// 2D convolution with PyTorch's weight layout [out, in, k, k] and an optional bias.
///
/// On the CPU (f32 / f64) it is one custom op (`ConvOp`) whether or not the tensors record gradients:
/// with at least [`SHIFTED_MIN_CHANNELS`] input channels, 3x3 stride-1 padding-1 runs as Winograd's F(2x2, 3x3)
/// (`winograd.rs`; the DPT heads' convolutions), other stride-1 ones as k*k accumulated products over
/// shifted views of the zero-padded input (no unfolded copy), everything else as im2col + one matrix
/// product per tile of output rows (candle's direct CPU convolution reached ~12 GFLOP/s here, a third of
/// its matmul). Its backward is hand-written and computes only what is tracked: dX = the convolution of dY with
/// the flipped, transposed kernel for stride-1 'same' convolutions (the forward's kernels), col2im(Wᵀ·dY) for the
/// others; dW in Winograd's domain where the forward is Winograd's, im2col(X)·dYᵀ otherwise; db = Σ dY. (candle 0.11's conv2d backward takes one output padding for both axes,
/// so a strided conv on an input whose height and width differ in parity gets a mis-shaped input gradient;
/// it is also slow on the CPU.) Other devices and dtypes use candle's conv2d (`forward_candle`).
#[derive(Debug, Clone)]
pub struct Conv2d {
    weight: Tensor,
    bias: Option<Tensor>,
    kernel: usize,
    stride: usize,
    padding: usize,
}

impl Conv2d {
    pub fn new(vb: VarBuilder, c_in: usize, c_out: usize, kernel: usize, stride: usize, padding: usize, bias: bool) -> Result<Self> {
        let weight = vb.get((c_out, c_in, kernel, kernel), "weight")?;
        let bias = if bias { Some(vb.get(c_out, "bias")?) } else { None };
        Ok(Self { weight, bias, kernel, stride, padding })
    }

    /// From a [out, in, k, k] weight and an optional [out] bias.
    pub fn from_tensors(weight: Tensor, bias: Option<Tensor>, stride: usize, padding: usize) -> Result<Self> {
        let (_, _, kh, kw) = weight.dims4()?;
        if kh != kw {
            bail!("conv2d: square kernels only, got {kh}x{kw}");
        }
        Ok(Self { weight, bias, kernel: kh, stride, padding })
    }

    pub fn weight(&self) -> &Tensor {
        &self.weight
    }

    /// `relu(conv(x) + b)`; on the CPU the ReLU is the convolution's epilogue and its mask (`y > 0`, as
    /// torch's threshold_backward) part of the convolution's backward.
    pub fn forward_relu(&self, x: &Tensor) -> Result<Tensor> {
        self.forward_with(x, true)
    }

    fn forward_with(&self, x: &Tensor, relu: bool) -> Result<Tensor> {
        if !(cpu_kernels(x.device()) && matches!(x.dtype(), DType::F32 | DType::F64)) {
            let y = self.forward_candle(x)?;
            return if relu { y.relu() } else { Ok(y) };
        }
        let bf16 = bf16_product(&[x, &self.weight]);
        let op = ConvOp { stride: self.stride, padding: self.padding, relu, bf16 };
        let (x, w) = (x.contiguous()?, param(&self.weight).contiguous()?);
        match &self.bias {
            Some(b) => x.apply_op3(&w, &param(b).contiguous()?, op),
            None => x.apply_op2(&w, op),
        }
    }

    /// candle's conv2d (devices other than the CPU, dtypes other than f32 / f64), with workarounds for its
    /// backward.
    fn forward_candle(&self, x: &Tensor) -> Result<Tensor> {
        let y = if self.stride == self.kernel && self.padding == 0 && self.kernel > 1 {
            // non-overlapping patches (the ViT patch embedding): one product of the unfolded patches with the
            // flattened kernel, exact and cheap with a plain matmul backward
            let (n, c, h, w) = x.dims4()?;
            let k = self.kernel;
            let (ho, wo) = (h / k, w / k);
            let x = x.narrow(2, 0, ho * k)?.narrow(3, 0, wo * k)?;
            let patches = x.reshape((n, c, ho, k, wo, k))?.permute((0, 2, 4, 1, 3, 5))?.reshape((n * ho * wo, c * k * k))?;
            let c_out = self.weight.dim(0)?;
            let y = patches.matmul(&self.weight.reshape((c_out, c * k * k))?.t()?)?;
            y.reshape((n, ho, wo, c_out))?.permute((0, 3, 1, 2))?
        } else if self.stride > 1 {
            // candle 0.11's conv2d backward uses one output padding for both axes, so the input gradient of a
            // strided conv is mis-shaped when the height and width differ in parity; a stride-1 conv read at every
            // stride-th row and column is the same function with a correct backward.
            let full = x.conv2d(&self.weight, self.padding, 1, 1, 1)?;
            let (_, _, h, w) = full.dims4()?;
            let every = |n: usize| Tensor::arange_step(0u32, n as u32, self.stride as u32, x.device());
            full.index_select(&every(h)?, 2)?.index_select(&every(w)?, 3)?
        } else {
            x.conv2d(&self.weight, self.padding, self.stride, 1, 1)?
        };
        match &self.bias {
            Some(b) => y.broadcast_add(&b.reshape((1, (), 1, 1))?),
            None => Ok(y),
        }
    }
}

impl Module for Conv2d {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.forward_with(x, false)
    }
}


/// A tensor's elements in row-major order.
pub(crate) fn host_vec<T: WithDType>(t: &Tensor) -> Result<Vec<T>> {
    t.flatten_all()?.to_vec1::<T>()
}

/// The f32 view of a `T` slice, for the bf16 paths (only taken for f32: empty otherwise).
fn f32_slice<T: WithDType>(v: &[T]) -> &[f32] {
    if T::DTYPE == DType::F32 {
        // SAFETY: T is f32
        unsafe { std::slice::from_raw_parts(v.as_ptr() as *const f32, v.len()) }
    } else {
        &[]
    }
}

/// The convolution as a candle custom op over (x, weight[, bias]), f32 / f64 on the CPU (see [`Conv2d`]).
struct ConvOp {
    stride: usize,
    padding: usize,
    /// fused ReLU epilogue
    relu: bool,
    /// stride-1 products in bf16 (`--dtype bf16`, f32 inputs, nothing tracked)
    bf16: bool,
}

/// The arguments (x, weight, bias) of a [`ConvOp`].
type ConvArgs<'a> = (&'a Tensor, &'a Tensor, Option<&'a Tensor>);
/// Their gradients, each `None` where that argument is not tracked.
type ConvGrads = (Option<Tensor>, Option<Tensor>, Option<Tensor>);

/// Geometry of one convolution: input [n, c, h, w], weight [co, c, k, k], output [n, co, ho, wo].
#[derive(Clone, Copy, Debug)]
struct Geom {
    n: usize,
    c: usize,
    h: usize,
    w: usize,
    co: usize,
    k: usize,
    s: usize,
    p: usize,
    ho: usize,
    wo: usize,
}

impl Geom {
    fn new(x: &Shape, wt: &Shape, b: Option<&Shape>, s: usize, p: usize) -> Result<Self> {
        let (n, c, h, w) = x.dims4()?;
        let (co, ci, kh, kw) = wt.dims4()?;
        if ci != c || kh != kw || b.is_some_and(|b| b.dims() != [co]) || s == 0 {
            bail!("conv2d: input {x:?}, weight {wt:?}, bias {b:?}, stride {s} do not fit");
        }
        if h + 2 * p < kh || w + 2 * p < kw {
            bail!("conv2d: {h}x{w} input (padding {p}) is smaller than the {kh}x{kw} kernel");
        }
        Ok(Self { n, c, h, w, co, k: kh, s, p, ho: (h + 2 * p - kh) / s + 1, wo: (w + 2 * p - kw) / s + 1 })
    }

    /// The Winograd tiling when this convolution runs as one (3x3, stride 1, padding 1, enough input channels for
    /// wide products): its forward, and its weight gradient in Winograd's domain.
    fn winograd(&self) -> Option<Tiling<2>> {
        winograd().filter(|_| self.s == 1 && self.k == 3 && self.p == 1 && self.c >= SHIFTED_MIN_CHANNELS)
    }

    fn conv3x3(&self) -> Conv3x3 {
        Conv3x3 { n: self.n, c: self.c, h: self.h, w: self.w, co: self.co }
    }

    fn ckk(&self) -> usize {
        self.c * self.k * self.k
    }

    fn in_len(&self) -> usize {
        self.c * self.h * self.w
    }

    fn out_len(&self) -> usize {
        self.co * self.ho * self.wo
    }

    /// Output rows per im2col tile of `T`.
    fn tile_rows<T>(&self) -> usize {
        (IM2COL_TILE_BYTES / std::mem::size_of::<T>() / (self.ckk() * self.wo).max(1)).clamp(1, self.ho)
    }

    /// The tiles `(r0, rows)` of output rows, `tile_rows` at a time.
    fn tiles(&self, tile_rows: usize) -> impl Iterator<Item = (usize, usize)> {
        let ho = self.ho;
        (0..ho).step_by(tile_rows).map(move |r0| (r0, tile_rows.min(ho - r0)))
    }

    /// The runs of input pixels read by output rows `r0 .. r0 + rows`: `f(col, pix, len)` for every tap
    /// (ky, kx) and output row whose window meets the image, meaning that column `col + j` of one channel's
    /// [k*k, rows*wo] unfolded block reads pixel `pix + j*s` of that channel's [h, w] plane, for j < len
    /// (the other columns read the zero padding).
    fn runs(&self, r0: usize, rows: usize, mut f: impl FnMut(usize, usize, usize)) {
        let Geom { h, w, k, s, p, wo, .. } = *self;
        for ky in 0..k {
            for kx in 0..k {
                // output columns xo with 0 <= xo*s + kx - p < w
                let lo = p.saturating_sub(kx).div_ceil(s);
                let hi = (w + p).saturating_sub(kx).div_ceil(s).min(wo);
                if lo >= hi {
                    continue;
                }
                for r in 0..rows {
                    let iy = ((r0 + r) * s + ky) as isize - p as isize;
                    if iy < 0 || iy >= h as isize {
                        continue;
                    }
                    let col = (ky * k + kx) * rows * wo + r * wo + lo;
                    f(col, iy as usize * w + lo * s + kx - p, hi - lo);
                }
            }
        }
    }

    /// Unfolds output rows `r0 .. r0 + rows` of one [c, h, w] image into `out` = [c*k*k, rows*wo].
    fn im2col<T: WithDType>(&self, img: &[T], r0: usize, rows: usize, out: &mut [T]) {
        let (hw, s) = (self.h * self.w, self.s);
        out.par_chunks_mut(self.k * self.k * rows * self.wo).zip(img.par_chunks(hw)).for_each(|(block, plane)| {
            block.fill(zero::<T>());
            self.runs(r0, rows, |col, pix, len| {
                let dst = &mut block[col..col + len];
                if s == 1 {
                    dst.copy_from_slice(&plane[pix..pix + len]);
                } else {
                    dst.iter_mut().zip(plane[pix..].iter().step_by(s)).for_each(|(d, &v)| *d = v);
                }
            });
        });
    }

    /// The adjoint of [`Geom::im2col`]: adds `cols` = [c*k*k, rows*wo] into the [c, h, w] image `dx`.
    fn col2im_add<T: WithDType>(&self, cols: &[T], r0: usize, rows: usize, dx: &mut [T]) {
        let s = self.s;
        dx.par_chunks_mut(self.h * self.w).zip(cols.par_chunks(self.k * self.k * rows * self.wo)).for_each(|(plane, block)| {
            self.runs(r0, rows, |col, pix, len| {
                plane[pix..].iter_mut().step_by(s).zip(&block[col..col + len]).for_each(|(d, &v)| *d += v);
            });
        });
    }

    /// Calls `f(image, r0, rows, cols)` for every tile of output rows of every image of `x`, with `cols`
    /// the tile unfolded by [`Geom::im2col`].
    fn for_each_unfolded_tile<T: WithDType>(&self, x: &[T], mut f: impl FnMut(usize, usize, usize, &[T])) {
        let tile_rows = self.tile_rows::<T>();
        let mut cols = vec![zero::<T>(); self.ckk() * tile_rows * self.wo];
        for (i, img) in x.chunks_exact(self.in_len()).enumerate() {
            for (r0, rows) in self.tiles(tile_rows) {
                let cols = &mut cols[..self.ckk() * rows * self.wo];
                self.im2col(img, r0, rows, cols);
                f(i, r0, rows, cols);
            }
        }
    }
}

/// [co, c, k, k] -> [c, co, k, k] with each kernel rotated by 180°: the kernel of a stride-1 convolution's adjoint.
fn flipped_transposed_kernel<T: WithDType>(w: &[T], co: usize, c: usize, k: usize) -> Vec<T> {
    let kk = k * k;
    let mut out = vec![zero::<T>(); w.len()];
    if !out.is_empty() {
        out.par_chunks_mut(co * kk).enumerate().for_each(|(ci, dst)| {
            for (o, kernel) in dst.chunks_exact_mut(kk).enumerate() {
                let src = &w[(o * c + ci) * kk..(o * c + ci + 1) * kk];
                kernel.iter_mut().zip(src.iter().rev()).for_each(|(d, &v)| *d = v);
            }
        });
    }
    out
}

impl ConvOp {
    fn forward<T: WithDType>(&self, g: &Geom, x: &[T], wt: &[T], b: Option<&[T]>) -> Vec<T> {
        let Geom { c, co, k, ho, wo, .. } = *g;
        let hw_o = ho * wo;
        let relu = self.relu;
        let bias = |ch: usize| b.map_or(zero::<T>(), |b| b[ch]);
        let finish = move |v: T, bb: T| {
            let t = v + bb;
            if !relu || t > zero::<T>() {
                t
            } else {
                zero::<T>()
            }
        };
        let bf16 = self.bf16 && T::DTYPE == DType::F32;
        if let Some(tiling) = g.winograd().filter(|_| !bf16) {
            return tiling.forward(&g.conv3x3(), x, wt, b, relu);
        }
        let mut y = vec![zero::<T>(); g.n * g.out_len()];
        if g.s == 1 && c >= SHIFTED_MIN_CHANNELS {
            // k*k accumulated products over shifted views of the zero-padded images, computed on the padded
            // row width; the extra columns are dropped by the epilogue. Images of a small map go into the same
            // products (their padded planes side by side per channel): one product per tap over the group instead
            // of one per image, which left the 16x16 and 32x32 levels of the DPT head far below the gemm's speed.
            let (h, w, p) = (g.h, g.w, g.p);
            let (hp, wp) = (h + 2 * p, w + 2 * p);
            let plane = hp * wp;
            let group = (SHIFTED_GROUP_BYTES / (std::mem::size_of::<T>() * c * plane).max(1)).clamp(1, g.n.max(1));
            // slack after the last plane: the shifted views of the final row read up to k-1 values past it
            let mut padded = vec![zero::<T>(); c * group * plane + k];
            let mut wide = vec![zero::<T>(); co * group * plane];
            // the weight as k*k contiguous [co, c] taps (BLAS takes no other layout)
            let mut taps = vec![zero::<T>(); k * k * co * c];
            for (o, row) in wt.chunks_exact(c * k * k).enumerate() {
                for (ci, kernel) in row.chunks_exact(k * k).enumerate() {
                    for (tap, &v) in kernel.iter().enumerate() {
                        taps[(tap * co + o) * c + ci] = v;
                    }
                }
            }
            let taps_bf16 = bf16.then(|| blas::to_bf16(f32_slice(&taps)));
            for (imgs, ys) in x.chunks(group * g.in_len()).zip(y.chunks_mut(group * g.out_len())) {
                let n = imgs.len() / g.in_len();
                // channel ci of image i at plane (ci * n + i); the last image needs only its ho output rows. Only
                // plane interiors are ever written, so the borders stay zero whatever n a group has (and what a
                // shorter last group leaves past its planes is read only into dropped columns)
                let span = n * plane;
                let cols = (n - 1) * plane + ho * wp;
                for (i, img) in imgs.chunks_exact(g.in_len()).enumerate() {
                    for ci in 0..c {
                        for r in 0..h {
                            let dst = (ci * n + i) * plane + (r + p) * wp + p;
                            padded[dst..dst + w].copy_from_slice(&img[(ci * h + r) * w..(ci * h + r + 1) * w]);
                        }
                    }
                }
                let padded_bf16 = bf16.then(|| blas::to_bf16(f32_slice(&padded[..c * span + k])));
                for tap in 0..k * k {
                    let (shift, accumulate) = ((tap / k) * wp + tap % k, tap > 0);
                    // SAFETY: lhs is the [co, c] tap, rhs is [c, cols] inside `padded` (row stride n*plane, plus
                    // slack) shifted by the tap's offset, dst is the [co, cols] `wide` (row stride `span`).
                    unsafe {
                        match (&taps_bf16, &padded_bf16) {
                            (Some(tb), Some(pb)) => blas::gemm_bf16_into(
                                (co, cols, c),
                                wide.as_mut_ptr() as *mut f32, span, accumulate,
                                tb.as_ptr().add(tap * co * c), (1, c),
                                pb.as_ptr().add(shift), (1, span),
                                Threads::All,
                            )
                            .expect("bf16 products are only selected where MKL takes them"),
                            _ => gemm_into(
                                (co, cols, c),
                                wide.as_mut_ptr(), span, (accumulate, one::<T>()),
                                taps.as_ptr().add(tap * co * c), (1, c),
                                padded.as_ptr().add(shift), (1, span),
                                Threads::All,
                            ),
                        }
                    }
                }
                // output plane (i, ch) from row ch of `wide`, at image i's plane
                ys.par_chunks_mut(hw_o).enumerate().for_each(|(j, dst)| {
                    let (i, ch) = (j / co, j % co);
                    let src = &wide[ch * span + i * plane..];
                    let bb = bias(ch);
                    for (d, s) in dst.chunks_exact_mut(wo).zip(src.chunks(wp)) {
                        d.iter_mut().zip(&s[..wo]).for_each(|(d, &s)| *d = finish(s, bb));
                    }
                });
            }
        } else {
            let ckk = g.ckk();
            g.for_each_unfolded_tile(x, |i, r0, rows, cols| {
                let yo = &mut y[i * g.out_len()..(i + 1) * g.out_len()];
                // SAFETY: dst = rows r0.. of the [co, ho*wo] output (row stride ho*wo), lhs = the [co, ckk]
                // weight, rhs = the [ckk, rows*wo] unfolded tile.
                unsafe {
                    gemm_into(
                        (co, rows * wo, ckk),
                        yo.as_mut_ptr().add(r0 * wo), hw_o, (false, one::<T>()),
                        wt.as_ptr(), (1, ckk),
                        cols.as_ptr(), (1, rows * wo),
                        Threads::All,
                    );
                }
            });
            y.par_chunks_mut(hw_o).enumerate().for_each(|(i, plane)| {
                let bb = bias(i % co);
                plane.iter_mut().for_each(|v| *v = finish(*v, bb));
            });
        }
        y
    }

    fn cpu_fwd_t<T: WithDType>(
        &self,
        (s1, l1): (&CpuStorage, &Layout),
        (s2, l2): (&CpuStorage, &Layout),
        b: Option<(&CpuStorage, &Layout)>,
    ) -> Result<(CpuStorage, Shape)> {
        let g = Geom::new(l1.shape(), l2.shape(), b.map(|(_, l)| l.shape()), self.stride, self.padding)?;
        let x = contiguous_slice::<T>(s1, l1, "conv2d")?;
        let wt = contiguous_slice::<T>(s2, l2, "conv2d")?;
        let b = b.map(|(s, l)| contiguous_slice::<T>(s, l, "conv2d")).transpose()?;
        let y = self.forward(&g, x, wt, b);
        Ok((T::to_cpu_storage_owned(y), Shape::from((g.n, g.co, g.ho, g.wo))))
    }

    fn cpu_fwd_any(
        &self,
        x: (&CpuStorage, &Layout),
        w: (&CpuStorage, &Layout),
        b: Option<(&CpuStorage, &Layout)>,
    ) -> Result<(CpuStorage, Shape)> {
        let dt = x.0.dtype();
        if w.0.dtype() != dt || b.is_some_and(|(s, _)| s.dtype() != dt) {
            bail!("conv2d: dtypes differ ({dt:?}, {:?}, {:?})", w.0.dtype(), b.map(|(s, _)| s.dtype()));
        }
        match dt {
            DType::F32 => self.cpu_fwd_t::<f32>(x, w, b),
            DType::F64 => self.cpu_fwd_t::<f64>(x, w, b),
            dt => bail!("conv2d: unsupported dtype {dt:?}"),
        }
    }

    fn bwd_t<T: WithDType>(&self, (x_t, w_t, b_t): ConvArgs, res: &Tensor, grad: &Tensor) -> Result<ConvGrads> {
        let g = Geom::new(x_t.shape(), w_t.shape(), b_t.map(|b| b.shape()), self.stride, self.padding)?;
        let (ckk, hw_o, wo) = (g.ckk(), g.ho * g.wo, g.wo);
        let dev = x_t.device();
        // dL/d(pre-activation): the ReLU passes where its output is > 0 (torch's threshold_backward)
        let mut gm = host_vec::<T>(grad)?;
        if self.relu {
            let y = host_vec::<T>(res)?;
            gm.par_iter_mut().zip(y.par_iter()).for_each(|(gv, &yv)| {
                if yv.partial_cmp(&zero::<T>()) != Some(std::cmp::Ordering::Greater) {
                    *gv = zero::<T>();
                }
            });
        }

        let db = match b_t {
            Some(b) if b.track_op() => {
                let db: Vec<T> = (0..g.co)
                    .into_par_iter()
                    .map(|ch| {
                        gm.chunks_exact(g.out_len())
                            .flat_map(|img| &img[ch * hw_o..(ch + 1) * hw_o])
                            .fold(zero::<T>(), |a, &v| a + v)
                    })
                    .collect();
                Some(Tensor::from_vec(db, g.co, dev)?)
            }
            _ => None,
        };

        let dx = if x_t.track_op() && self.stride == 1 && 2 * self.padding + 1 == g.k {
            // a stride-1 'same' convolution's input gradient is the same kind of convolution of the gradient with
            // the flipped, transposed kernel: the forward's kernels (Winograd for 3x3), not Wᵀ·dY products and col2im
            let flipped = flipped_transposed_kernel(&host_vec::<T>(w_t)?, g.co, g.c, g.k);
            let adjoint = Geom { c: g.co, co: g.c, ..g };
            let op = ConvOp { stride: 1, padding: self.padding, relu: false, bf16: false };
            Some(Tensor::from_vec(op.forward(&adjoint, &gm, &flipped, None), x_t.shape(), dev)?)
        } else if x_t.track_op() {
            let wt = host_vec::<T>(w_t)?;
            let tile_rows = g.tile_rows::<T>();
            let mut dx = vec![zero::<T>(); g.n * g.in_len()];
            let mut dcols = vec![zero::<T>(); ckk * tile_rows * wo];
            for (gi, dxi) in gm.chunks_exact(g.out_len()).zip(dx.chunks_exact_mut(g.in_len())) {
                for (r0, rows) in g.tiles(tile_rows) {
                    let nc = rows * wo;
                    // SAFETY: dst = the [ckk, nc] tile buffer, lhs = Wᵀ read from the [co, ckk] weight with
                    // swapped strides, rhs = columns r0*wo.. of the [co, ho*wo] gradient (row stride ho*wo).
                    unsafe {
                        gemm_into(
                            (ckk, nc, g.co),
                            dcols.as_mut_ptr(), nc, (false, one::<T>()),
                            wt.as_ptr(), (ckk, 1),
                            gi.as_ptr().add(r0 * wo), (1, hw_o),
                            Threads::All,
                        );
                    }
                    g.col2im_add(&dcols[..ckk * nc], r0, rows, dxi);
                }
            }
            Some(Tensor::from_vec(dx, x_t.shape(), dev)?)
        } else {
            None
        };

        let dw = if let (true, Some(tiling)) = (w_t.track_op(), g.winograd()) {
            let x = host_vec::<T>(x_t)?;
            Some(Tensor::from_vec(tiling.weight_gradient(&g.conv3x3(), &x, &gm), w_t.shape(), dev)?)
        } else if w_t.track_op() {
            let x = host_vec::<T>(x_t)?;
            // dWᵀ = Σ im2col(X)·dYᵀ over the tiles: the large unfolded tile is the left operand, read along its rows
            // and split between the workers, and each packs only the small gradient tile (as dW = dY·im2col(X)ᵀ,
            // every worker packed the whole unfolded tile, transposed: more time in packing than in products)
            let mut dw_t = vec![zero::<T>(); ckk * g.co];
            g.for_each_unfolded_tile(&x, |i, r0, rows, cols| {
                // SAFETY: dst = the [ckk, co] transposed weight gradient (accumulated), lhs = the [ckk, rows*wo]
                // tile, rhs = columns r0*wo.. of image i's [co, ho*wo] gradient, transposed.
                unsafe {
                    gemm_into(
                        (ckk, g.co, rows * wo),
                        dw_t.as_mut_ptr(), g.co, (true, one::<T>()),
                        cols.as_ptr(), (1, rows * wo),
                        gm.as_ptr().add(i * g.out_len() + r0 * wo), (hw_o, 1),
                        Threads::All,
                    );
                }
            });
            let mut dw = vec![zero::<T>(); g.co * ckk];
            dw.par_chunks_mut(ckk).enumerate().for_each(|(o, row)| row.iter_mut().enumerate().for_each(|(j, d)| *d = dw_t[j * g.co + o]));
            Some(Tensor::from_vec(dw, w_t.shape(), dev)?)
        } else {
            None
        };
        Ok((dx, dw, db))
    }

    fn bwd_any(&self, args: ConvArgs, res: &Tensor, grad: &Tensor) -> Result<ConvGrads> {
        match args.0.dtype() {
            DType::F32 => self.bwd_t::<f32>(args, res, grad),
            DType::F64 => self.bwd_t::<f64>(args, res, grad),
            dt => bail!("conv2d: unsupported dtype {dt:?}"),
        }
    }

    fn op_name(&self) -> &'static str {
        if self.relu {
            "conv2d-relu"
        } else {
            "conv2d"
        }
    }
}

impl CustomOp2 for ConvOp {
    fn name(&self) -> &'static str {
        self.op_name()
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        enter_cpu_kernel(self.op_name())?;
        self.cpu_fwd_any((s1, l1), (s2, l2), None)
    }

    fn bwd(&self, x: &Tensor, w: &Tensor, res: &Tensor, grad: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (dx, dw, _) = self.bwd_any((x, w, None), res, grad)?;
        Ok((dx, dw))
    }
}

impl CustomOp3 for ConvOp {
    fn name(&self) -> &'static str {
        self.op_name()
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        enter_cpu_kernel(self.op_name())?;
        self.cpu_fwd_any((s1, l1), (s2, l2), Some((s3, l3)))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<ConvGrads> {
        self.bwd_any((x, w, Some(b)), res, grad)
    }
}

/// Transposed convolution with stride == kernel and no padding (the DPT x4 / x2 resize layers), weight
/// layout [in, out, k, k]. Each input pixel paints its own k x k block, so it is one matrix product and
/// a pixel shuffle; every op is differentiable. (candle's direct CPU kernel is far slower.)
#[derive(Debug, Clone)]
pub struct PatchConvTranspose2d {
    weight: Tensor,
    bias: Tensor,
    kernel: usize,
}

impl PatchConvTranspose2d {
    pub fn new(vb: VarBuilder, c_in: usize, c_out: usize, kernel: usize) -> Result<Self> {
        Ok(Self { weight: vb.get((c_in, c_out, kernel, kernel), "weight")?, bias: vb.get(c_out, "bias")?, kernel })
    }
}

impl Module for PatchConvTranspose2d {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (n, c, h, w) = x.dims4()?;
        let (_, c_out, k, _) = self.weight.dims4()?;
        debug_assert_eq!(k, self.kernel);
        let pixels = x.permute((0, 2, 3, 1))?.reshape((n * h * w, c))?;
        let y = pixels.matmul(&param(&self.weight).reshape((c, c_out * k * k))?)?; // [n*h*w, c_out*k*k]
        let y = y.reshape((n, h, w, c_out, k, k))?.permute((0, 3, 1, 4, 2, 5))?; // [n, c_out, h, k, w, k]
        y.reshape((n, c_out, h * k, w * k))?.broadcast_add(&param(&self.bias).reshape((1, c_out, 1, 1))?)
    }
}

