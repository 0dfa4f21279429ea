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

    /// LayerNorm over the channel axis of an NCHW map (the reference permutes to NHWC and back).
    pub fn forward_channels(&self, x: &Tensor) -> Result<Tensor> {
        self.forward(&x.permute((0, 2, 3, 1))?)?.permute((0, 3, 1, 2))
    }
}

impl Module for LayerNorm {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let x = x.contiguous()?;
        // candle's fused kernel records no gradient (and has no f64); those cases take the composed form
        if x.track_op() || self.weight.track_op() || self.bias.track_op() || x.dtype() == candle_core::DType::F64 {
            candle_nn::ops::layer_norm_slow(&x, &self.weight, &self.bias, self.eps)
        } else {
            candle_nn::ops::layer_norm(&x, &self.weight, &self.bias, self.eps)
        }
    }
}

/// Linear layer with PyTorch's [out, in] weight and a bias. Leading dimensions are folded into one
/// matrix product (candle_nn::Linear runs one small product per leading index, which left the per-view
/// blocks of the backbone well below the gemm's throughput).
#[derive(Debug, Clone)]
pub struct Linear {
    weight: Tensor,
    bias: Tensor,
}

impl Module for Linear {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let dims = x.dims().to_vec();
        let (lead, inner) = dims.split_at(dims.len() - 1);
        let rows: usize = lead.iter().product();
        let y = x.reshape((rows, inner[0]))?.matmul(&self.weight.t()?)?.broadcast_add(&self.bias)?;
        let mut out_dims = lead.to_vec();
        out_dims.push(self.weight.dim(0)?);
        y.reshape(out_dims)
    }
}

pub fn linear(vb: VarBuilder, in_dim: usize, out_dim: usize) -> Result<Linear> {
    Ok(Linear { weight: vb.get((out_dim, in_dim), "weight")?, bias: vb.get(out_dim, "bias")? })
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

    #[test]
    fn fast_convolutions_match_candle() {
        let dev = Device::Cpu;
        for (c_in, c_out, k, stride, pad, h, w) in
            [(5, 7, 3, 1, 1, 11, 13), (4, 6, 1, 1, 0, 9, 8), (3, 8, 3, 2, 1, 10, 15), (3, 4, 14, 14, 0, 28, 42)]
        {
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

    fn libm_erf(x: f64) -> f64 {
        candle_core::cpu::erf::erf_f64(x)
    }
}

/// Elements of one im2col tile (f32): bounds the scratch memory of a convolution.
const IM2COL_TILE_ELEMS: usize = 8 * 1024 * 1024;

/// 2D convolution with PyTorch's weight layout [out, in, k, k]. On the CPU it runs as im2col + one
/// matrix product per tile of output rows (candle's direct CPU convolution reached ~12 GFLOP/s here,
/// a third of its matmul); elsewhere it is candle's conv2d.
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

    pub fn weight(&self) -> &Tensor {
        &self.weight
    }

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

    fn forward_im2col(&self, x: &Tensor) -> Result<Tensor> {
        let (n, c, h, w) = x.dims4()?;
        let (k, s, p) = (self.kernel, self.stride, self.padding);
        let ho = (h + 2 * p - k) / s + 1;
        let wo = (w + 2 * p - k) / s + 1;
        let c_out = self.weight.dim(0)?;
        let w2 = self.weight.reshape((c_out, c * k * k))?;
        let x = x.contiguous()?;
        let data = x.flatten_all()?.to_vec1::<f32>()?;
        let rows_per_tile = (IM2COL_TILE_ELEMS / (c * k * k * wo).max(1)).clamp(1, ho);
        let mut images = Vec::with_capacity(n);
        for img in data.chunks_exact(c * h * w) {
            let mut tiles = Vec::new();
            let mut r0 = 0;
            while r0 < ho {
                let rows = rows_per_tile.min(ho - r0);
                let cols = im2col(img, c, h, w, k, s, p, wo, r0, rows);
                let cols = Tensor::from_vec(cols, (c * k * k, rows * wo), x.device())?;
                tiles.push(w2.matmul(&cols)?.reshape((c_out, rows, wo))?);
                r0 += rows;
            }
            images.push(if tiles.len() == 1 { tiles.pop().unwrap() } else { Tensor::cat(&tiles, 1)? });
        }
        let y = Tensor::stack(&images, 0)?;
        match &self.bias {
            Some(b) => y.broadcast_add(&b.reshape((1, (), 1, 1))?),
            None => Ok(y),
        }
    }
}

impl Conv2d {
    /// Stride-1 convolution as k*k accumulated products over shifted views of the zero-padded input:
    /// no unfolded copy at all. Outputs are computed on the padded row width and the extra columns
    /// dropped at the end.
    fn forward_shifted(&self, x: &Tensor) -> Result<Tensor> {
        let (n, c, h, w) = x.dims4()?;
        let (k, p) = (self.kernel, self.padding);
        let (hp, wp) = (h + 2 * p, w + 2 * p);
        let (ho, wo) = (hp - k + 1, wp - k + 1);
        let c_out = self.weight.dim(0)?;
        use rayon::prelude::*;
        let weight = self.weight.contiguous()?.flatten_all()?.to_vec1::<f32>()?;
        let bias = self.bias.as_ref().map(|b| b.to_vec1::<f32>()).transpose()?;
        let data = x.contiguous()?.flatten_all()?.to_vec1::<f32>()?;
        let threads = rayon::current_num_threads();
        let mut out = Vec::with_capacity(n * c_out * ho * wo);
        // slack after the last plane: the shifted views of the final row read up to k-1 values past it
        let mut padded = vec![0f32; c * hp * wp + k];
        let mut wide = vec![0f32; c_out * ho * wp];
        for img in data.chunks_exact(c * h * w) {
            for ci in 0..c {
                for y in 0..h {
                    let dst = (ci * hp + y + p) * wp + p;
                    padded[dst..dst + w].copy_from_slice(&img[(ci * h + y) * w..(ci * h + y + 1) * w]);
                }
            }
            for ky in 0..k {
                for kx in 0..k {
                    let first = ky == 0 && kx == 0;
                    // SAFETY: lhs is the [c_out, c] slice of tap (ky, kx) of the contiguous
                    // [c_out, c, k, k] weight; rhs is [c, ho*wp] inside `padded` (plus slack);
                    // dst is the [c_out, ho*wp] buffer `wide`.
                    unsafe {
                        gemm::gemm(
                            c_out, ho * wp, c,
                            wide.as_mut_ptr(), 1, (ho * wp) as isize, !first,
                            weight.as_ptr().add(ky * k + kx), (k * k) as isize, (c * k * k) as isize,
                            padded.as_ptr().add(ky * wp + kx), 1, (hp * wp) as isize,
                            1.0, 1.0, false, false, false,
                            gemm::Parallelism::Rayon(threads),
                        );
                    }
                }
            }
            // drop the padding columns, adding the bias on the way (one pass instead of a broadcast add)
            let start = out.len();
            out.resize(start + c_out * ho * wo, 0.0);
            out[start..].par_chunks_mut(ho * wo).zip(wide.par_chunks(ho * wp)).enumerate().for_each(|(co, (dst, src))| {
                let b = bias.as_ref().map_or(0.0, |b| b[co]);
                for (d, s) in dst.chunks_exact_mut(wo).zip(src.chunks_exact(wp)) {
                    d.iter_mut().zip(&s[..wo]).for_each(|(d, s)| *d = s + b);
                }
            });
        }
        Tensor::from_vec(out, (n, c_out, ho, wo), x.device())
    }
}

impl Module for Conv2d {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        // The fast paths record no gradient; training keeps candle's differentiable op.
        let tracked = x.track_op() || self.weight.track_op() || self.bias.as_ref().is_some_and(|b| b.track_op());
        let fast = x.device().is_cpu() && x.dtype() == candle_core::DType::F32 && !tracked;
        match (fast, self.stride) {
            (true, 1) => self.forward_shifted(x),
            (true, _) => self.forward_im2col(x),
            (false, _) => self.forward_candle(x),
        }
    }
}

/// Unfolds output rows `r0 .. r0 + rows` of one [c, h, w] image into [c*k*k, rows*wo] (zero padding).
#[allow(clippy::too_many_arguments)]
fn im2col(img: &[f32], c: usize, h: usize, w: usize, k: usize, s: usize, p: usize, wo: usize, r0: usize, rows: usize) -> Vec<f32> {
    use rayon::prelude::*;
    let n_cols = rows * wo;
    let mut out = vec![0f32; c * k * k * n_cols];
    out.par_chunks_mut(k * k * n_cols).enumerate().for_each(|(ci, block)| {
        let plane = &img[ci * h * w..(ci + 1) * h * w];
        for ky in 0..k {
            for kx in 0..k {
                let dst = &mut block[(ky * k + kx) * n_cols..(ky * k + kx + 1) * n_cols];
                for r in 0..rows {
                    let iy = ((r0 + r) * s + ky) as isize - p as isize;
                    if iy < 0 || iy >= h as isize {
                        continue;
                    }
                    let src_row = &plane[iy as usize * w..(iy as usize + 1) * w];
                    let d = &mut dst[r * wo..(r + 1) * wo];
                    if s == 1 {
                        // contiguous run: output columns whose input column lies inside the image
                        let lo = p.saturating_sub(kx);
                        let hi = (w + p).saturating_sub(kx).min(wo);
                        if lo < hi {
                            d[lo..hi].copy_from_slice(&src_row[lo + kx - p..hi + kx - p]);
                        }
                    } else {
                        for (xo, v) in d.iter_mut().enumerate() {
                            let ix = (xo * s + kx) as isize - p as isize;
                            if ix >= 0 && ix < w as isize {
                                *v = src_row[ix as usize];
                            }
                        }
                    }
                }
            }
        }
    });
    out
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
        let y = pixels.matmul(&self.weight.reshape((c, c_out * k * k))?)?; // [n*h*w, c_out*k*k]
        let y = y.reshape((n, h, w, c_out, k, k))?.permute((0, 3, 1, 4, 2, 5))?; // [n, c_out, h, k, w, k]
        y.reshape((n, c_out, h * k, w * k))?.broadcast_add(&self.bias.reshape((1, c_out, 1, 1))?)
    }
}

