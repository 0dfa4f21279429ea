//! Scaled dot-product attention, softmax(q kᵀ/√d) v over [batch, heads, tokens, head_dim].
//!
//! Queries are processed in chunks, so a global block over many views never holds its full score matrix:
//! memory grows linearly with the number of views. On the CPU (f32, no gradient) pairs of (batch, head) run in
//! parallel, each on one thread: through the blocked kernel of `attention_kernel` where the CPU has AVX-512F or AVX2 + FMA,
//! else as single-threaded gemm calls with the softmax done in place. candle's batched matmul parallelises inside
//! each small product instead, which left local attention (96 products of 257x64x257 for DA3-LARGE at 6 views) far
//! below the gemm's throughput.
//!
//! Tracked inputs get a backward (`recomputed_backward`, candle ops, so every device) that recomputes the scores chunk by chunk instead of
//! keeping them, so a training step's memory grows linearly with the number of views (a global block over S views
//! would otherwise keep S²·Np² scores per head).

use candle_core::{CpuStorage, CustomOp3, Layout, Result, Shape, Tensor};

use super::attention_kernel::{self, Tiling};
use super::custom_grad::with_backward3;
use super::dispatch::{cpu_kernels, enter_cpu_kernel};
use super::blas::{gemm_bf16_into, gemm_into, to_bf16, Threads};
use super::ops::{contiguous_slice, softmax_last};
use super::softmax::softmax_row;
use super::storage_slice::with_cpu_slice;

/// Upper bound on the elements of one score block (generic path, all pairs at once).
const MAX_SCORE_ELEMS: usize = 32 * 1024 * 1024;
/// Query rows per score block of the CPU path (one block of [rows, keys] per worker).
const CPU_QUERY_CHUNK: usize = 256;

pub fn scaled_dot_product_attention(q: &Tensor, k: &Tensor, v: &Tensor) -> Result<Tensor> {
    let tracked = q.track_op() || k.track_op() || v.track_op();
    let (q, k, v) = (q.contiguous()?, k.contiguous()?, v.contiguous()?);
    if tracked {
        // the value without a graph, the backward recomputing the scores (no S²·Np² scores kept per head)
        let value = untracked_attention(&q.detach(), &k.detach(), &v.detach())?;
        return with_backward3("recomputed-attention", &q, &k, &v, value, Box::new(recomputed_backward));
    }
    untracked_attention(&q, &k, &v)
}

/// Attention of contiguous inputs without a graph: the CPU kernels for f32 on the CPU, else the chunked composition.
fn untracked_attention(q: &Tensor, k: &Tensor, v: &Tensor) -> Result<Tensor> {
    if cpu_kernels(q.device()) && q.dtype() == candle_core::DType::F32 {
        let bf16 = crate::model::ops::bf16_product(&[q, k, v]);
        q.apply_op3_no_bwd(k, v, &CpuAttention { bf16, kernel: if bf16 { None } else { kernel_for(q.dim(3)?)? } })
    } else {
        chunked_attention(q, k, v)
    }
}

/// Query rows per chunk of the recomputing backward, sized like the forward's score blocks.
fn query_chunk(b: usize, h: usize, n: usize, nk: usize) -> usize {
    (MAX_SCORE_ELEMS / (b * h * nk).max(1)).clamp(1, n)
}

/// The backward of attention, recomputing softmax(q kᵀ/√d) per query chunk (flash-attention's trade: one more
/// q·kᵀ product instead of keeping every score): a CPU kernel for f32 on the CPU, candle ops everywhere else.
fn recomputed_backward(q: &Tensor, k: &Tensor, v: &Tensor, grad: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
    let (q, k, v, grad) = (q.detach(), k.detach(), v.detach(), grad.contiguous()?.detach());
    if cpu_kernels(q.device()) && q.dtype() == candle_core::DType::F32 {
        return cpu_attention_backward(&q, &k, &v, &grad);
    }
    composed_backward(&q, &k, &v, &grad)
}

/// [`recomputed_backward`] as candle ops, for every device and dtype.
fn composed_backward(q: &Tensor, k: &Tensor, v: &Tensor, grad: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
    let (b, h, n, d) = q.dims4()?;
    let nk = k.dim(2)?;
    let scale = 1.0 / (d as f64).sqrt();
    let kt = k.t()?.contiguous()?;
    let chunk = query_chunk(b, h, n, nk);
    let (mut dq, mut dk, mut dv) = (Vec::new(), k.zeros_like()?, v.zeros_like()?);
    let mut start = 0;
    while start < n {
        let len = chunk.min(n - start);
        let qc = q.narrow(2, start, len)?;
        let go = grad.narrow(2, start, len)?.contiguous()?;
        let p = candle_nn::ops::softmax_last_dim(&(qc.matmul(&kt)? * scale)?)?; // [b, h, len, nk]
        let o = p.matmul(v)?;
        dv = (dv + p.t()?.matmul(&go)?)?;
        let dp = go.matmul(&v.t()?)?;
        let row = (&go * &o)?.sum_keepdim(3)?;
        let ds = (&p * dp.broadcast_sub(&row)?)?;
        dq.push((ds.matmul(k)? * scale)?);
        dk = (dk + (ds.t()?.matmul(&qc)? * scale)?)?;
        start += len;
    }
    let dq = if dq.len() == 1 { dq.pop().unwrap() } else { Tensor::cat(&dq, 2)? };
    Ok((Some(dq), Some(dk), Some(dv)))
}

/// Score elements per query chunk of one (batch, head) pair in the CPU backward: two [rows, keys] blocks (P and
/// dP) of 1 MiB each stay in L2.
const BACKWARD_CHUNK_ELEMS: usize = 256 * 1024;

/// The recomputing backward on the CPU (f32): (batch, head) pairs in parallel, each on one thread, with the six
/// products of a query chunk as single-threaded gemm calls into per-worker buffers and the softmax's backward done
/// in place. The candle composition above (its twin on every other device) ran each batched product as many small
/// parallel gemms and every elementwise step as a pass of its own. The same sums: dV += Pᵀ dO, dP = dO Vᵀ,
/// dS = P ∘ (dP - rowsum(P ∘ dP)) (rowsum(P ∘ dP) = rowsum(dO ∘ O), without recomputing O), dQ = dS K / √d,
/// dK += dSᵀ Q / √d.
fn cpu_attention_backward(q: &Tensor, k: &Tensor, v: &Tensor, grad: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
    use rayon::prelude::*;
    enter_cpu_kernel("cpu-attention-backward")?;
    let (b, h, n, d) = q.dims4()?;
    let nk = k.dim(2)?;
    let scale = 1.0 / (d as f32).sqrt();
    let (mut dq, mut dk, mut dv) = (vec![0f32; b * h * n * d], vec![0f32; b * h * nk * d], vec![0f32; b * h * nk * d]);
    let chunk = (BACKWARD_CHUNK_ELEMS / nk.max(1)).clamp(1, n.max(1));
    let what = "attention backward";
    // the operands in place: q, k, v and the gradient are contiguous (the forward and `recomputed_backward` make them so)
    with_cpu_slice(q, what, |q| with_cpu_slice(k, what, |k| with_cpu_slice(v, what, |v| with_cpu_slice(grad, what, |g| {
        if q.len() != b * h * n * d || g.len() != q.len() || k.len() != b * h * nk * d || v.len() != k.len() {
            candle_core::bail!("{what}: q {q}, k {k}, v {v} and gradient {g} elements do not fit", q = q.len(), k = k.len(), v = v.len(), g = g.len());
        }
        dq.par_chunks_mut(n * d)
            .zip(dk.par_chunks_mut(nk * d).zip(dv.par_chunks_mut(nk * d)))
            .enumerate()
            .for_each_init(
                || (vec![0f32; chunk * nk], vec![0f32; chunk * nk]),
                |(p, dp), (pair, (dq, (dk, dv)))| {
                    let (q, go) = (&q[pair * n * d..(pair + 1) * n * d], &g[pair * n * d..(pair + 1) * n * d]);
                    let (k, v) = (&k[pair * nk * d..(pair + 1) * nk * d], &v[pair * nk * d..(pair + 1) * nk * d]);
                    for start in (0..n).step_by(chunk) {
                        let len = chunk.min(n - start);
                        let (qc, goc, dqc) = (&q[start * d..(start + len) * d], &go[start * d..(start + len) * d], &mut dq[start * d..(start + len) * d]);
                        let (p, dp) = (&mut p[..len * nk], &mut dp[..len * nk]);
                        // SAFETY (all products): every pointer covers the matrix its (column, row) strides describe:
                        // qc, goc, dqc [len, d], k, v, dk, dv [nk, d], p, dp [len, nk]; transposes are strided views.
                        unsafe {
                            // P = softmax(Q Kᵀ / √d)
                            gemm_into((len, nk, d), p.as_mut_ptr(), nk, (false, scale), qc.as_ptr(), (1, d), k.as_ptr(), (d, 1), Threads::One);
                            p.chunks_exact_mut(nk).for_each(|row| softmax_row(row, 1.0));
                            // dV += Pᵀ dO
                            gemm_into((nk, d, len), dv.as_mut_ptr(), d, (start > 0, 1.0), p.as_ptr(), (nk, 1), goc.as_ptr(), (1, d), Threads::One);
                            // dP = dO Vᵀ
                            gemm_into((len, nk, d), dp.as_mut_ptr(), nk, (false, 1.0), goc.as_ptr(), (1, d), v.as_ptr(), (d, 1), Threads::One);
                        }
                        // dS / √d = P ∘ (dP - rowsum(P ∘ dP)) / √d, in place of dP (the row sum in f64)
                        for (ds, p) in dp.chunks_exact_mut(nk).zip(p.chunks_exact(nk)) {
                            let row: f64 = ds.iter().zip(p).map(|(&a, &b)| a as f64 * b as f64).sum();
                            let row = row as f32;
                            for (x, &pv) in ds.iter_mut().zip(p) {
                                *x = pv * (*x - row) * scale;
                            }
                        }
                        unsafe {
                            // dQ = dS K / √d; dK += dSᵀ Q / √d
                            gemm_into((len, d, nk), dqc.as_mut_ptr(), d, (false, 1.0), dp.as_ptr(), (1, nk), k.as_ptr(), (1, d), Threads::One);
                            gemm_into((nk, d, len), dk.as_mut_ptr(), d, (start > 0, 1.0), dp.as_ptr(), (nk, 1), qc.as_ptr(), (1, d), Threads::One);
                        }
                    }
                },
            );
        Ok(())
    }))))?;
    let dev = grad.device();
    let tensor = |data: Vec<f32>, rows: usize| Tensor::from_vec(data, (b, h, rows, d), dev);
    Ok((Some(tensor(dq, n)?), Some(tensor(dk, nk)?), Some(tensor(dv, nk)?)))
}

/// Differentiable reference formulation, chunked over queries.
fn chunked_attention(q: &Tensor, k: &Tensor, v: &Tensor) -> Result<Tensor> {
    let (b, h, n, d) = q.dims4()?;
    let nk = k.dim(2)?;
    let scale = 1.0 / (d as f64).sqrt();
    let kt = k.t()?.contiguous()?;
    let chunk = (MAX_SCORE_ELEMS / (b * h * nk).max(1)).clamp(1, n);
    let mut outs = Vec::with_capacity(n.div_ceil(chunk));
    let mut start = 0;
    while start < n {
        let len = chunk.min(n - start);
        let scores = (q.narrow(2, start, len)?.matmul(&kt)? * scale)?;
        outs.push(softmax_last(&scores)?.matmul(v)?);
        start += len;
    }
    if outs.len() == 1 {
        Ok(outs.pop().unwrap())
    } else {
        Tensor::cat(&outs, 2)
    }
}

/// The kernel's tiling that f32 heads of `head_dim` channels take: the widest the CPU runs, unless
/// `NODRIFT3R_ATTENTION=gemm` keeps the products on `gemm` or `=avx2` asks for the 256-bit tiles (for comparisons).
fn kernel_for(head_dim: usize) -> Result<Option<Tiling>> {
    static FORCED: std::sync::OnceLock<Option<String>> = std::sync::OnceLock::new();
    match FORCED.get_or_init(|| std::env::var("NODRIFT3R_ATTENTION").ok()).as_deref() {
        Some("gemm") => Ok(None),
        Some("avx2") => Ok(Some(Tiling::Avx2).filter(|t| t.runs(head_dim))),
        None => Ok(Tiling::best(head_dim)),
        Some(other) => candle_core::bail!("NODRIFT3R_ATTENTION={other:?}: unknown (use gemm or avx2, or leave it unset)"),
    }
}

/// Pair-parallel attention on the CPU; `bf16`: both products with bf16 operands (f32 scores and softmax);
/// `kernel`: f32 through the blocked kernel on these tiles (`attention_kernel`, which the caller checked the CPU
/// runs), else through `gemm`.
struct CpuAttention {
    bf16: bool,
    kernel: Option<Tiling>,
}

impl CustomOp3 for CpuAttention {
    fn name(&self) -> &'static str {
        "cpu-attention"
    }

    fn cpu_fwd(
        &self,
        q: &CpuStorage,
        lq: &Layout,
        k: &CpuStorage,
        lk: &Layout,
        v: &CpuStorage,
        lv: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        use rayon::prelude::*;
        enter_cpu_kernel("cpu-attention")?;
        let slice = |s, l| contiguous_slice::<f32>(s, l, "cpu attention");
        let (q, k, v) = (slice(q, lq)?, slice(k, lk)?, slice(v, lv)?);
        let (b, h, n, d) = lq.shape().dims4()?;
        let nk = lk.shape().dims()[2];
        let scale = 1.0 / (d as f32).sqrt();
        let mut out = vec![0f32; b * h * n * d];
        if let Some(tiling) = self.kernel {
            out.par_chunks_mut(n * d).enumerate().for_each_init(attention_kernel::Scratch::default, |scratch, (pair, out_pair)| {
                let (qo, ko) = (pair * n * d, pair * nk * d);
                attention_kernel::attend(tiling, &q[qo..qo + n * d], &k[ko..ko + nk * d], &v[ko..ko + nk * d], (n, nk, d), scale, out_pair, scratch);
            });
            return Ok((CpuStorage::F32(out), Shape::from((b, h, n, d))));
        }
        let (qb, kb, vb) = if self.bf16 { (to_bf16(q), to_bf16(k), to_bf16(v)) } else { Default::default() };
        let failed = std::sync::atomic::AtomicBool::new(false);
        out.par_chunks_mut(n * d).enumerate().for_each(|(pair, out_pair)| {
            let (qo, ko) = (pair * n * d, pair * nk * d);
            let mut scores = vec![0f32; CPU_QUERY_CHUNK.min(n) * nk];
            let mut probs = vec![half::bf16::ZERO; if self.bf16 { scores.len() } else { 0 }];
            let mut start = 0;
            while start < n {
                let len = CPU_QUERY_CHUNK.min(n - start);
                let s = &mut scores[..len * nk];
                // SAFETY (all products): every pointer covers the matrix its strides describe: q rows
                // [start, start+len) of [n, d], kᵀ as a strided view of [nk, d], scores [len, nk], v [nk, d],
                // out rows of [n, d].
                let product = unsafe {
                    if self.bf16 {
                        gemm_bf16_into(
                            (len, nk, d), s.as_mut_ptr(), nk, false,
                            qb[qo + start * d..].as_ptr(), (1, d), kb[ko..].as_ptr(), (d, 1), Threads::One,
                        )
                    } else {
                        gemm_into(
                            (len, nk, d), s.as_mut_ptr(), nk, (false, scale),
                            q[qo + start * d..].as_ptr(), (1, d), k[ko..].as_ptr(), (d, 1), Threads::One,
                        );
                        Ok(())
                    }
                };
                if product.is_err() {
                    failed.store(true, std::sync::atomic::Ordering::Relaxed);
                    return;
                }
                let row_scale = if self.bf16 { scale } else { 1.0 };
                s.chunks_exact_mut(nk).for_each(|row| softmax_row(row, row_scale));
                let product = unsafe {
                    if self.bf16 {
                        let p = &mut probs[..len * nk];
                        p.iter_mut().zip(s.iter()).for_each(|(p, &x)| *p = half::bf16::from_f32(x));
                        gemm_bf16_into(
                            (len, d, nk), out_pair[start * d..].as_mut_ptr(), d, false,
                            p.as_ptr(), (1, nk), vb[ko..].as_ptr(), (1, d), Threads::One,
                        )
                    } else {
                        gemm_into(
                            (len, d, nk), out_pair[start * d..].as_mut_ptr(), d, (false, 1.0),
                            s.as_ptr(), (1, nk), v[ko..].as_ptr(), (1, d), Threads::One,
                        );
                        Ok(())
                    }
                };
                if product.is_err() {
                    failed.store(true, std::sync::atomic::Ordering::Relaxed);
                    return;
                }
                start += len;
            }
        });
        if failed.into_inner() {
            candle_core::bail!("cpu attention: bf16 product failed");
        }
        Ok((CpuStorage::F32(out), Shape::from((b, h, n, d))))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    fn max_difference(a: &Tensor, b: &Tensor) -> f32 {
        (a - b).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap()
    }

    #[test]
    fn cpu_attention_matches_the_generic_formulation() {
        let dev = Device::Cpu;
        // odd key counts (partial key tiles and blocks), query counts off the 6-row tiles and 48-row blocks,
        // every head size the kernel takes and one it does not (40: gemm only)
        for (b, h, n, nk, d) in [
            (2, 3, 300, 300, 64), (1, 2, 5, 513, 64), (3, 1, 257, 257, 64), (1, 1, 1, 1, 64), (1, 2, 49, 1000, 32),
            (1, 1, 13, 70, 128), (2, 1, 40, 41, 40),
        ] {
            let q = Tensor::randn(0f32, 1.0, (b, h, n, d), &dev).unwrap();
            let k = Tensor::randn(0f32, 1.0, (b, h, nk, d), &dev).unwrap();
            let v = Tensor::randn(0f32, 1.0, (b, h, nk, d), &dev).unwrap();
            let slow = chunked_attention(&q, &k, &v).unwrap();
            let mut paths = vec![("gemm", None)];
            for tiling in [Tiling::Avx512, Tiling::Avx2] {
                if tiling.runs(d) {
                    paths.push((if tiling == Tiling::Avx512 { "avx512 kernel" } else { "avx2 kernel" }, Some(tiling)));
                } else {
                    eprintln!("{b}x{h}x{n}x{nk}x{d}: no {tiling:?} kernel for this CPU or head size");
                }
            }
            let mut kernel_outputs = Vec::new();
            for (name, kernel) in paths {
                let fast = q.apply_op3_no_bwd(&k, &v, &CpuAttention { bf16: false, kernel }).unwrap();
                let diff = max_difference(&fast, &slow);
                assert!(diff < 1e-5, "{name}: max difference {diff} for {b}x{h}x{n}x{nk}x{d}");
                if kernel.is_some() {
                    kernel_outputs.push(fast.flatten_all().unwrap().to_vec1::<f32>().unwrap());
                }
            }
            // both tilings sum in the same order: the same bits
            if let [wide, narrow] = &kernel_outputs[..] {
                assert!(wide.iter().zip(narrow).all(|(a, b)| a.to_bits() == b.to_bits()), "the tilings differ for {b}x{h}x{n}x{nk}x{d}");
            }
            // the public entry picks one of them
            let diff = max_difference(&scaled_dot_product_attention(&q, &k, &v).unwrap(), &slow);
            assert!(diff < 1e-5, "max difference {diff} for {b}x{h}x{n}x{nk}x{d}");
        }
    }

    #[test]
    fn cpu_attention_backward_matches_the_composed_one() {
        let dev = Device::Cpu;
        // one chunk, several chunks with a ragged last one (nk = 2000 -> 131 rows a chunk), a single query
        for (b, h, n, nk, d) in [(2, 3, 37, 41, 16), (1, 2, 300, 2000, 64), (1, 1, 1, 5, 8)] {
            let t = |rows: usize| Tensor::randn(0f32, 1.0, (b, h, rows, d), &dev).unwrap();
            let (q, k, v, g) = (t(n), t(nk), t(nk), t(n));
            let fast = cpu_attention_backward(&q, &k, &v, &g).unwrap();
            let slow = composed_backward(&q, &k, &v, &g).unwrap();
            for (name, a, b) in [("dq", fast.0, slow.0), ("dk", fast.1, slow.1), ("dv", fast.2, slow.2)] {
                let (a, b) = (a.unwrap(), b.unwrap());
                let scale = b.abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
                let diff = max_difference(&a, &b);
                assert!(diff <= 2e-5 * scale.max(1.0), "{name}: max difference {diff} (largest {scale}) for {b:?}");
            }
        }
    }

    #[test]
    fn cpu_attention_kernel_runs_on_avx2_machines() {
        // on x86-64 machines with AVX2 + FMA (every CI and development machine so far) the kernel must be the one
        // taken for DA3's 64-channel heads, on 512-bit tiles where the CPU has AVX-512F; elsewhere say so
        #[cfg(target_arch = "x86_64")]
        if is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") {
            let widest = if is_x86_feature_detected!("avx512f") { Tiling::Avx512 } else { Tiling::Avx2 };
            assert_eq!(Tiling::best(64), Some(widest));
            assert_eq!(Tiling::best(48), Some(Tiling::Avx2), "48 channels are not whole 32-column tiles");
            assert_eq!(Tiling::best(40), None);
            return;
        }
        eprintln!("this CPU has no AVX2 + FMA: the CPU attention runs on gemm");
    }
}
