//! Matrix products on the CPU: the one place that picks the kernel.
//!
//! Default builds use the pure-Rust `gemm` crate. With `--features mkl` f32 products go to Intel MKL's
//! `cblas_sgemm` (the kernels torch uses; about 1.6x gemm's throughput on this machine's AVX-512), and the
//! bf16 precision (`--dtype bf16`) runs every large product of the network as `cblas_gemm_bf16bf16f32`: bf16
//! operands, f32 accumulation and f32 results (AMX tiles where the CPU has them), with everything else
//! (norms, softmax, activations, the heads' epilogues) in f32 — torch's CPU autocast rule.

use std::sync::atomic::{AtomicU8, Ordering};

use candle_core::WithDType;

/// Precision of the network's matrix products (inference only: tracked tensors always run in f32).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Precision {
    #[default]
    F32 = 0,
    Bf16 = 1,
    /// the linears as int8 products (`model::int8`): weights int8 per output channel, activations int8 per token
    /// quantised on the fly, int32 sums (AVX512-VNNI, else AVX2, else scalar); everything else f32
    Int8 = 2,
}

impl std::str::FromStr for Precision {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> anyhow::Result<Self> {
        match s {
            "f32" | "fp32" => Ok(Self::F32),
            "bf16" => Ok(Self::Bf16),
            "int8" => Ok(Self::Int8),
            other => anyhow::bail!("unknown dtype `{other}` (f32 | bf16 | int8)"),
        }
    }
}

static PRECISION: AtomicU8 = AtomicU8::new(0);

/// Selects the precision of the matrix products for the whole process. bf16 needs an MKL build and a CPU
/// with native bf16 products (AMX-BF16 or AVX512-BF16); without them this is an error that says which.
pub fn set_precision(p: Precision) -> anyhow::Result<()> {
    if p == Precision::Bf16 {
        anyhow::ensure!(
            cfg!(feature = "mkl"),
            "--dtype bf16 needs a build with Intel MKL: run scripts/fetch_mkl.sh, then build with `--features mkl` (see README)"
        );
        let emulated = std::env::var_os("NODRIFT3R_BF16_EMULATED").is_some_and(|v| v == "1");
        if emulated && !cpu_has_native_bf16() {
            eprintln!("warning: NODRIFT3R_BF16_EMULATED=1: bf16 products emulated by MKL (for accuracy checks, not speed)");
        }
        anyhow::ensure!(
            emulated || cpu_has_native_bf16(),
            "--dtype bf16: this CPU has neither AMX-BF16 nor AVX512-BF16, so bf16 products would be emulated and slower \
             than f32; run with the default --dtype f32 (NODRIFT3R_BF16_EMULATED=1 forces it, for accuracy checks)"
        );
    }
    PRECISION.store(p as u8, Ordering::Relaxed);
    Ok(())
}

pub fn precision() -> Precision {
    match PRECISION.load(Ordering::Relaxed) {
        1 => Precision::Bf16,
        2 => Precision::Int8,
        _ => Precision::F32,
    }
}

/// Whether the CPU multiplies bf16 natively (Linux: the kernel's flags; elsewhere: no).
pub fn cpu_has_native_bf16() -> bool {
    std::fs::read_to_string("/proc/cpuinfo")
        .map(|s| {
            s.lines()
                .find(|l| l.starts_with("flags"))
                .is_some_and(|l| l.split_whitespace().any(|f| f == "amx_bf16" || f == "avx512_bf16"))
        })
        .unwrap_or(false)
}

/// Sizes the BLAS thread pool like rayon's, and keeps OpenMP's idle workers from spinning for 200 ms after
/// each product (they would take the cores from the rayon kernels that run between products).
pub fn init_threads(n: usize) {
    #[cfg(feature = "mkl")]
    {
        if std::env::var_os("KMP_BLOCKTIME").is_none() {
            std::env::set_var("KMP_BLOCKTIME", "0");
        }
        // SAFETY: plain MKL service call.
        unsafe { mkl::MKL_Set_Num_Threads(n as i32) };
    }
    let _ = n;
}

/// `dst[m, n] = (accumulate ? dst : 0) + alpha · lhs[m, k] · rhs[k, n]`; `dst` has unit column stride
/// and row stride `dst_rs`, each operand is given by its (column stride, row stride).
///
/// # Safety
/// Every element addressed through a pointer and its strides lies inside that pointer's buffer, and the
/// rows of `dst` neither overlap each other nor the operands.
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn gemm_into<T: WithDType>(
    (m, n, k): (usize, usize, usize),
    dst: *mut T,
    dst_rs: usize,
    (accumulate, alpha): (bool, T),
    lhs: *const T,
    (lhs_cs, lhs_rs): (usize, usize),
    rhs: *const T,
    (rhs_cs, rhs_rs): (usize, usize),
    threads: Threads,
) {
    #[cfg(feature = "mkl")]
    if T::DTYPE == candle_core::DType::F32 {
        if let (Some(a), Some(b)) = (mkl::operand(m, k, lhs_cs, lhs_rs), mkl::operand(k, n, rhs_cs, rhs_rs)) {
            if dst_rs >= n.max(1) {
                let _local = mkl::LocalThreads::new(threads);
                mkl::sgemm((m, n, k), dst as *mut f32, dst_rs, (accumulate, alpha.to_f64() as f32), (lhs as *const f32, a), (rhs as *const f32, b));
                return;
            }
        }
    }
    let workers = rayon::current_num_threads();
    if threads == Threads::All && workers > 1 && m >= workers * MIN_ROWS_PER_WORKER {
        // one single-threaded product per band of rows: each worker packs the rhs once for its band, and the bands
        // never wait on each other (gemm's own split of one product scaled 1.4x on two cores, this 1.9x)
        let band = m.div_ceil(workers);
        let (dst, lhs, rhs) = (SendPtr(dst), SendPtr(lhs as *mut T), SendPtr(rhs as *mut T));
        rayon::scope(|s| {
            for start in (0..m).step_by(band) {
                let rows = band.min(m - start);
                s.spawn(move |_| {
                    let (dst, lhs, rhs) = (dst, lhs, rhs);
                    // SAFETY: the bands' dst rows are disjoint and inside the caller's buffers
                    unsafe {
                        gemm_into(
                            (rows, n, k), dst.0.add(start * dst_rs), dst_rs, (accumulate, alpha),
                            lhs.0.add(start * lhs_rs), (lhs_cs, lhs_rs), rhs.0, (rhs_cs, rhs_rs), Threads::One,
                        )
                    }
                });
            }
        });
        return;
    }
    let parallelism = match threads {
        Threads::All => gemm::Parallelism::Rayon(workers),
        Threads::One => gemm::Parallelism::None,
    };
    gemm::gemm(
        m, n, k,
        dst, 1, dst_rs as isize, accumulate,
        lhs, lhs_cs as isize, lhs_rs as isize,
        rhs, rhs_cs as isize, rhs_rs as isize,
        T::from_f64(1.0), alpha, false, false, false,
        parallelism,
    )
}

/// The dtype-generic 0 (fills, accumulators) and 1 (the `alpha` of a plain product), for the CPU kernels built on
/// [`gemm_into`] (`ops`, `winograd`, the LPIPS convolutions).
pub(crate) fn zero<T: WithDType>() -> T {
    T::from_f64(0.0)
}

pub(crate) fn one<T: WithDType>() -> T {
    T::from_f64(1.0)
}

/// Fewest rows of a band worth its own rhs packing (below it gemm splits the product itself).
const MIN_ROWS_PER_WORKER: usize = 64;

/// A raw pointer handed to the workers of one product (each touches only its own rows).
#[derive(Clone, Copy)]
struct SendPtr<T>(*mut T);
// SAFETY: only used for disjoint row bands of buffers that outlive the rayon scope
unsafe impl<T> Send for SendPtr<T> {}
unsafe impl<T> Sync for SendPtr<T> {}

/// Threads for one product: all of them, or only the caller (products already running in parallel).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Threads {
    All,
    One,
}

/// bf16 copy of f32 values (round to nearest even), in parallel.
pub(crate) fn to_bf16(src: &[f32]) -> Vec<half::bf16> {
    use rayon::prelude::*;
    let mut out = vec![half::bf16::ZERO; src.len()];
    out.par_chunks_mut(1 << 16).zip(src.par_chunks(1 << 16)).for_each(|(d, s)| {
        d.iter_mut().zip(s).for_each(|(d, &s)| *d = half::bf16::from_f32(s));
    });
    out
}

/// The bf16 form of [`gemm_into`]: bf16 operands, f32 accumulation into an f32 `dst`. Only MKL builds have it
/// (callers check [`precision`], which [`set_precision`] refuses to set to bf16 otherwise).
///
/// # Safety
/// As [`gemm_into`].
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn gemm_bf16_into(
    (m, n, k): (usize, usize, usize),
    dst: *mut f32,
    dst_rs: usize,
    accumulate: bool,
    lhs: *const half::bf16,
    (lhs_cs, lhs_rs): (usize, usize),
    rhs: *const half::bf16,
    (rhs_cs, rhs_rs): (usize, usize),
    threads: Threads,
) -> candle_core::Result<()> {
    #[cfg(feature = "mkl")]
    if let (Some(a), Some(b)) = (mkl::operand(m, k, lhs_cs, lhs_rs), mkl::operand(k, n, rhs_cs, rhs_rs)) {
        if dst_rs >= n.max(1) {
            let _local = mkl::LocalThreads::new(threads);
            mkl::gemm_bf16((m, n, k), dst, dst_rs, accumulate, (lhs, a), (rhs, b));
            return Ok(());
        }
    }
    let _ = (m, n, k, dst, dst_rs, accumulate, lhs, lhs_cs, lhs_rs, rhs, rhs_cs, rhs_rs, threads);
    candle_core::bail!("bf16 product of a layout MKL cannot take (or a build without MKL)")
}

#[cfg(feature = "mkl")]
mod mkl {
    use super::Threads;

    const ROW_MAJOR: i32 = 101;
    const NO_TRANS: i32 = 111;
    const TRANS: i32 = 112;

    extern "C" {
        fn cblas_sgemm(
            layout: i32, ta: i32, tb: i32, m: i32, n: i32, k: i32, alpha: f32,
            a: *const f32, lda: i32, b: *const f32, ldb: i32, beta: f32, c: *mut f32, ldc: i32,
        );
        fn cblas_gemm_bf16bf16f32(
            layout: i32, ta: i32, tb: i32, m: i32, n: i32, k: i32, alpha: f32,
            a: *const u16, lda: i32, b: *const u16, ldb: i32, beta: f32, c: *mut f32, ldc: i32,
        );
        pub fn MKL_Set_Num_Threads(n: i32);
        fn MKL_Set_Num_Threads_Local(n: i32) -> i32;
    }

    /// (transpose flag, leading dimension) of a row-major [rows, cols] operand with the given strides, when
    /// one of them is 1 (cblas takes no other layout).
    pub(super) fn operand(rows: usize, cols: usize, cs: usize, rs: usize) -> Option<(i32, i32)> {
        if cs == 1 && rs >= cols.max(1) {
            Some((NO_TRANS, rs as i32))
        } else if rs == 1 && cs >= rows.max(1) {
            Some((TRANS, cs as i32))
        } else {
            None
        }
    }

    /// One product on the calling thread only (inside a rayon worker), restored on drop.
    pub(super) struct LocalThreads(Option<i32>);

    impl LocalThreads {
        pub(super) fn new(threads: Threads) -> Self {
            // SAFETY: plain MKL service call; 0 restores the global setting.
            Self((threads == Threads::One).then(|| unsafe { MKL_Set_Num_Threads_Local(1) }))
        }
    }

    impl Drop for LocalThreads {
        fn drop(&mut self) {
            if let Some(previous) = self.0 {
                // SAFETY: as above
                unsafe { MKL_Set_Num_Threads_Local(previous) };
            }
        }
    }

    pub(super) unsafe fn sgemm(
        (m, n, k): (usize, usize, usize),
        dst: *mut f32,
        dst_rs: usize,
        (accumulate, alpha): (bool, f32),
        (a, (ta, lda)): (*const f32, (i32, i32)),
        (b, (tb, ldb)): (*const f32, (i32, i32)),
    ) {
        let beta = if accumulate { 1.0 } else { 0.0 };
        cblas_sgemm(ROW_MAJOR, ta, tb, m as i32, n as i32, k as i32, alpha, a, lda, b, ldb, beta, dst, dst_rs as i32);
    }

    pub(super) unsafe fn gemm_bf16(
        (m, n, k): (usize, usize, usize),
        dst: *mut f32,
        dst_rs: usize,
        accumulate: bool,
        (a, (ta, lda)): (*const half::bf16, (i32, i32)),
        (b, (tb, ldb)): (*const half::bf16, (i32, i32)),
    ) {
        let beta = if accumulate { 1.0 } else { 0.0 };
        cblas_gemm_bf16bf16f32(
            ROW_MAJOR, ta, tb, m as i32, n as i32, k as i32, 1.0,
            a as *const u16, lda, b as *const u16, ldb, beta, dst, dst_rs as i32,
        );
    }
}
