//! `--dtype int8`: a linear `y = x · wᵀ + b` as an integer product.
//!
//! - weights int8 per output channel (symmetric, scale `max|w[n, :]| / 127`), packed once;
//! - activations int8 per token (row), quantised on the fly the same way, stored `+ 128` as u8;
//! - int32 accumulation: AVX512-VNNI `vpdpbusd` (u8 · i8, 64 products per instruction) where the CPU has it, else
//!   AVX-VNNI (the same on 256-bit registers), else AVX2 `vpmaddubsw`, portable scalar off x86-64;
//! - f32 epilogue: `acc · (sx[m] · sw[n]) + b[n]`, one fused multiply-add.
//!
//! Every kernel computes the same integer sums, and the same epilogue, so their outputs are bit-identical (tested).
//!
//! Packed weight layout: output channels in blocks of 16 (one 512-bit register of i32 lanes), blocks in panels of
//! [`PANEL_BLOCKS`]; inside a panel `[k/4][block][16 channels][4 inputs]`, so the kernel reads one contiguous stream
//! per panel. candle's q8_0 (`QMatMul`) was measured first as the library option: its AVX2 dot products, even on
//! AVX512-VNNI CPUs, were 2.8-3.2x slower than these kernels and gained little over our f32 network (README,
//! `bench --ops`).
//!
//! Only the linears: the DPT heads' 3x3 convolutions were tried through the same kernels (activations per image,
//! channels last, im2col patches in L2-sized tiles) and were no faster than the f32 Winograd F(2x2, 3x3), which
//! does 2.25x fewer products (DA3-LARGE, 12 views: head 8.9-10.0 s against 8.5-9.9 s), so they stay f32.

#[cfg(target_arch = "x86_64")]
mod avx2;
#[cfg(target_arch = "x86_64")]
mod vnni;

use rayon::prelude::*;

/// Output channels per block: 16 i32 lanes of a 512-bit register (two 256-bit ones on AVX2).
pub(crate) const BLOCK: usize = 16;
/// Blocks per panel: a 64-channel panel is 4 accumulators per row in the VNNI kernel.
pub(crate) const PANEL_BLOCKS: usize = 4;
/// Activation rows per work item (a multiple of every kernel's row tile).
const ROWS_PER_ITEM: usize = 96;

/// Names the kernel to use instead of the fastest (see [`Kernel::chosen`]).
pub const KERNEL_ENV: &str = "NODRIFT3R_INT8_KERNEL";

/// The integer dot-product kernel.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kernel {
    /// AVX512-F/BW + AVX512-VNNI: `vpdpbusd` on 512-bit registers
    Avx512Vnni,
    /// AVX-VNNI: `vpdpbusd` on 256-bit registers (CPUs with VNNI but not AVX-512)
    AvxVnni,
    /// AVX2 + FMA: `vpmaddubsw` + `vpmaddwd` on 256-bit registers
    Avx2,
    /// portable Rust (slower than the f32 products: for CPUs without AVX2)
    Scalar,
}

impl Kernel {
    /// The fastest kernel this CPU runs.
    pub fn best() -> Self {
        Self::available().into_iter().next().unwrap_or(Self::Scalar)
    }

    /// The kernel `--dtype int8` runs: [`Kernel::best`], or the one named by `NODRIFT3R_INT8_KERNEL`
    /// (`avx512vnni` | `avxvnni` | `avx2` | `scalar`; to measure a slower kernel on a CPU that has a faster one).
    pub fn chosen() -> Result<Self, String> {
        // read once: every int8 product asks
        static CHOSEN: std::sync::OnceLock<Result<Kernel, String>> = std::sync::OnceLock::new();
        CHOSEN.get_or_init(Self::from_env).clone()
    }

    fn from_env() -> Result<Self, String> {
        let Some(name) = std::env::var_os(KERNEL_ENV) else { return Ok(Self::best()) };
        let kernel = match name.to_str() {
            Some("avx512vnni") => Self::Avx512Vnni,
            Some("avxvnni") => Self::AvxVnni,
            Some("avx2") => Self::Avx2,
            Some("scalar") => Self::Scalar,
            _ => return Err(format!("{KERNEL_ENV}={name:?}: not a kernel (avx512vnni | avxvnni | avx2 | scalar)")),
        };
        if Self::available().contains(&kernel) {
            Ok(kernel)
        } else {
            Err(format!("{KERNEL_ENV}: this CPU cannot run the {} kernel (it has {:?})", kernel.name(), Self::available()))
        }
    }

    /// Every kernel this CPU runs, fastest first (always ends with [`Kernel::Scalar`]).
    pub fn available() -> Vec<Self> {
        let mut out = Vec::new();
        #[cfg(target_arch = "x86_64")]
        {
            if vnni::supported() {
                out.push(Self::Avx512Vnni);
            }
            if avx2::vnni_supported() {
                out.push(Self::AvxVnni);
            }
            if avx2::supported() {
                out.push(Self::Avx2);
            }
        }
        out.push(Self::Scalar);
        out
    }

    pub fn name(self) -> &'static str {
        match self {
            Self::Avx512Vnni => "AVX512-VNNI",
            Self::AvxVnni => "AVX-VNNI",
            Self::Avx2 => "AVX2",
            Self::Scalar => "scalar (no AVX2: slower than f32)",
        }
    }

    /// The dispatch counter of this kernel (`model::dispatch`), so tests can tell which one ran.
    pub fn counter(self) -> &'static str {
        match self {
            Self::Avx512Vnni => "int8-avx512vnni",
            Self::AvxVnni => "int8-avxvnni",
            Self::Avx2 => "int8-avx2",
            Self::Scalar => "int8-scalar",
        }
    }
}

/// A [n, k] f32 weight as int8 per output channel, packed for the kernels, with its bias.
#[derive(Debug)]
pub struct PackedWeight {
    n: usize,
    k: usize,
    /// `[panel][k/4][block][16][4]` int8 (channels and inputs past n and k are 0)
    data: Vec<i8>,
    /// per channel (padded to whole blocks with 0): the dequantisation scale, `128 · Σ_k w_q` (what the u8 storage
    /// of the activations adds to each sum), the bias
    scales: Vec<f32>,
    offsets: Vec<i32>,
    bias: Vec<f32>,
}

impl PackedWeight {
    /// Quantises `weight` ([n, k] row-major) per output channel; `bias` has n values (or none: zero).
    pub fn new(weight: &[f32], (n, k): (usize, usize), bias: Option<&[f32]>) -> Self {
        assert_eq!(weight.len(), n * k, "int8 weight: {} values for {n}x{k}", weight.len());
        let (blocks, k4) = (n.div_ceil(BLOCK), k.div_ceil(4));
        let padded = blocks * BLOCK;
        let (mut scales, mut offsets, mut bias_padded) = (vec![0f32; padded], vec![0i32; padded], vec![0f32; padded]);
        let mut quantised = vec![0i8; n * k];
        quantised.par_chunks_mut(k.max(1)).zip(weight.par_chunks(k.max(1))).zip(scales.par_iter_mut().zip(offsets.par_iter_mut())).for_each(
            |((q, w), (scale, offset))| {
                *scale = quantise(w, q, |v| v as i8);
                *offset = 128 * q.iter().map(|&v| v as i32).sum::<i32>();
            },
        );
        if let Some(b) = bias {
            assert_eq!(b.len(), n, "int8 weight: bias of {} for {n} channels", b.len());
            bias_padded[..n].copy_from_slice(b);
        }
        // one panel per task, written in the kernels' reading order: [k/4][block][16][4]
        let mut data = vec![0i8; blocks * BLOCK * k4 * 4];
        data.par_chunks_mut((PANEL_BLOCKS * BLOCK * k4 * 4).max(1)).enumerate().for_each(|(panel, out)| {
            let c0 = panel * PANEL_BLOCKS * BLOCK;
            let channels = out.len() / (k4 * 4);
            for (g, group) in out.chunks_exact_mut(channels * 4).enumerate() {
                for (c, w4) in (c0..).zip(group.chunks_exact_mut(4)) {
                    if c < n {
                        for (j, w) in w4.iter_mut().enumerate().filter(|(j, _)| g * 4 + j < k) {
                            *w = quantised[c * k + g * 4 + j];
                        }
                    }
                }
            }
        });
        Self { n, k, data, scales, offsets, bias: bias_padded }
    }

    pub fn out_features(&self) -> usize {
        self.n
    }

    pub fn in_features(&self) -> usize {
        self.k
    }

    fn blocks(&self) -> usize {
        self.n.div_ceil(BLOCK)
    }

    /// Groups of 4 inputs (the packed, padded input width over 4).
    fn k4(&self) -> usize {
        self.k.div_ceil(4)
    }

    /// The int8 value of weight (channel, input), from the packed layout (the tests' reference).
    #[cfg(test)]
    fn weight_at(&self, channel: usize, input: usize) -> i8 {
        let (block, lane) = (channel / BLOCK, channel % BLOCK);
        let (panel, in_panel) = (block / PANEL_BLOCKS, block % PANEL_BLOCKS);
        let panel_blocks = PANEL_BLOCKS.min(self.blocks() - panel * PANEL_BLOCKS);
        let panel_base = panel * PANEL_BLOCKS * BLOCK * self.k4() * 4;
        self.data[panel_base + (((input / 4) * panel_blocks + in_panel) * BLOCK + lane) * 4 + input % 4]
    }
}

/// Activations quantised per row: u8 = round(x / scale) + 128, rows padded to a multiple of 4 with 128 (zero).
pub struct QuantisedRows {
    /// padded row length (a multiple of 4)
    stride: usize,
    data: Vec<u8>,
    scales: Vec<f32>,
}

impl QuantisedRows {
    pub fn new(x: &[f32], (m, k): (usize, usize)) -> Self {
        assert_eq!(x.len(), m * k, "int8 activations: {} values for {m}x{k}", x.len());
        let stride = k.div_ceil(4) * 4;
        let mut data = vec![128u8; m * stride];
        let mut scales = vec![0f32; m];
        if k > 0 {
            data.par_chunks_mut(stride).zip(x.par_chunks(k)).zip(scales.par_iter_mut()).for_each(|((row, x), scale)| {
                *scale = quantise_row(x, &mut row[..k]);
            });
        }
        Self { stride, data, scales }
    }
}

/// One row of activations to u8 (`round(x / s) + 128`), vectorised for the widest unit of the CPU (the build's
/// baseline, SSE2, has no rounding instruction: `f32::round` was a library call per value, as slow as the product).
fn quantise_row(x: &[f32], out: &mut [u8]) -> f32 {
    #[cfg(target_arch = "x86_64")]
    {
        #[target_feature(enable = "avx512f,avx512bw")]
        unsafe fn avx512(x: &[f32], out: &mut [u8]) -> f32 {
            quantise(x, out, to_u8)
        }
        #[target_feature(enable = "avx2")]
        unsafe fn avx2(x: &[f32], out: &mut [u8]) -> f32 {
            quantise(x, out, to_u8)
        }
        if is_x86_feature_detected!("avx512f") && is_x86_feature_detected!("avx512bw") {
            // SAFETY: the CPU has the features
            return unsafe { avx512(x, out) };
        }
        if is_x86_feature_detected!("avx2") {
            // SAFETY: as above
            return unsafe { avx2(x, out) };
        }
    }
    quantise(x, out, to_u8)
}

/// The u8 storage of a quantised activation.
#[inline(always)]
fn to_u8(q: i32) -> u8 {
    (q + 128) as u8
}

/// `q = round(x / s)` in [-127, 127] with `s = max|x| / 127`, stored through `store`; returns s. An all-zero row
/// has s = 0; a row with a NaN or infinite value quantises to 0 with s = NaN, so its outputs are NaN as in f32.
#[inline(always)]
fn quantise<T>(x: &[f32], out: &mut [T], store: impl Fn(i32) -> T) -> f32 {
    // branch-free passes, so they vectorise: the largest magnitude, and whether any value is NaN
    let max = x.iter().fold(0f32, |m, &v| m.max(v.abs()));
    let nan = x.iter().fold(false, |f, &v| f | v.is_nan());
    if nan || !(max > 0.0 && max.is_finite()) {
        out.iter_mut().for_each(|o| *o = store(0));
        return if max == 0.0 && !nan { 0.0 } else { f32::NAN };
    }
    let inv = 127.0 / max;
    // adding and taking off 1.5 * 2^23 rounds to the nearest integer (ties to even) with plain adds
    const ROUND: f32 = 12_582_912.0;
    for (o, &v) in out.iter_mut().zip(x) {
        *o = store((((v * inv + ROUND) - ROUND) as i32).clamp(-127, 127));
    }
    max / 127.0
}

/// `y[m, n] = x[m, k] · wᵀ + b` through `kernel` (which the CPU must run: see [`Kernel::available`]).
pub fn linear(x: &[f32], (m, k): (usize, usize), w: &PackedWeight, kernel: Kernel) -> Vec<f32> {
    assert_eq!(k, w.k, "int8 linear: input has {k} features, the weight {}", w.k);
    product(&QuantisedRows::new(x, (m, k)), m, w, kernel)
}

/// `y[m, n] = a · wᵀ + b` for quantised activations `a` of m rows.
fn product(a: &QuantisedRows, m: usize, w: &PackedWeight, kernel: Kernel) -> Vec<f32> {
    assert!(Kernel::available().contains(&kernel), "int8 product: this CPU cannot run the {} kernel", kernel.name());
    let n = w.n;
    // every value is written by exactly one tile: no zeroing pass over the output
    let mut y = Vec::with_capacity(m * n);
    if m == 0 || n == 0 {
        return y;
    }
    let panels = w.blocks().div_ceil(PANEL_BLOCKS);
    let row_items = m.div_ceil(ROWS_PER_ITEM);
    let out = SendPtr(y.as_mut_ptr());
    // panel-major items: a worker's consecutive items share one panel of weights (cache-resident across its rows)
    (0..panels * row_items).into_par_iter().for_each(|item| {
        let (panel, rows) = (item / row_items, item % row_items);
        let row0 = rows * ROWS_PER_ITEM;
        let tile = Tile { a, w, panel, rows: row0..(row0 + ROWS_PER_ITEM).min(m), out };
        // SAFETY: each item writes only its own rows x its panel's channels of y, which is [m, n]
        unsafe { tile.run(kernel) }
    });
    // SAFETY: the tiles cover every row and channel, and each wrote its values
    unsafe { y.set_len(m * n) };
    y
}

/// One work item: rows `rows` of the activations against one panel of the weight.
pub(crate) struct Tile<'a> {
    pub(crate) a: &'a QuantisedRows,
    pub(crate) w: &'a PackedWeight,
    pub(crate) panel: usize,
    pub(crate) rows: std::ops::Range<usize>,
    pub(crate) out: SendPtr,
}

impl Tile<'_> {
    /// # Safety
    /// The kernel runs on this CPU, and no other thread writes this tile's part of the output at the same time.
    unsafe fn run(&self, kernel: Kernel) {
        match kernel {
            #[cfg(target_arch = "x86_64")]
            Kernel::Avx512Vnni => vnni::tile(self),
            #[cfg(target_arch = "x86_64")]
            Kernel::AvxVnni => avx2::tile(self, true),
            #[cfg(target_arch = "x86_64")]
            Kernel::Avx2 => avx2::tile(self, false),
            _ => self.scalar(),
        }
    }

    /// First channel of the panel, and its channel blocks.
    pub(crate) fn panel_channels(&self) -> (usize, usize) {
        let c0 = self.panel * PANEL_BLOCKS * BLOCK;
        (c0, PANEL_BLOCKS.min(self.w.blocks() - self.panel * PANEL_BLOCKS))
    }

    /// The packed weights of the panel.
    pub(crate) fn panel_data(&self) -> *const i8 {
        // SAFETY: the panel's offset lies inside data (panel < panels)
        unsafe { self.w.data.as_ptr().add(self.panel * PANEL_BLOCKS * BLOCK * self.w.k4() * 4) }
    }

    pub(crate) fn row_data(&self, row: usize) -> *const u8 {
        // SAFETY: row < m
        unsafe { self.a.data.as_ptr().add(row * self.a.stride) }
    }

    pub(crate) fn k4(&self) -> usize {
        self.w.k4()
    }

    /// Output value of (row, channel) from the exact sum over `u8 · i8` (which includes the +128 of the u8 storage).
    #[inline(always)]
    pub(crate) fn epilogue(&self, row: usize, channel: usize, biased_sum: i32) -> f32 {
        let sum = biased_sum - self.w.offsets[channel];
        (sum as f32).mul_add(self.w.scales[channel] * self.a.scales[row], self.w.bias[channel])
    }

    pub(crate) fn scales(&self) -> (&[f32], &[f32], &[i32], &[f32]) {
        (&self.a.scales, &self.w.scales, &self.w.offsets, &self.w.bias)
    }

    pub(crate) fn out_row(&self, row: usize) -> *mut f32 {
        // SAFETY: row < m, y is [m, n]
        unsafe { self.out.0.add(row * self.w.n) }
    }

    pub(crate) fn n(&self) -> usize {
        self.w.n
    }

    /// The portable kernel: the same sums and epilogue as the SIMD ones, over the same packed layout.
    unsafe fn scalar(&self) {
        let (c0, blocks) = self.panel_channels();
        let (k4, panel) = (self.k4(), self.panel_data());
        for row in self.rows.clone() {
            let a = std::slice::from_raw_parts(self.row_data(row), k4 * 4);
            let mut sums = [[0i32; BLOCK]; PANEL_BLOCKS];
            for (g, a4) in a.chunks_exact(4).enumerate() {
                let group = std::slice::from_raw_parts(panel.add(g * blocks * BLOCK * 4), blocks * BLOCK * 4);
                for (block_sums, w) in sums.iter_mut().zip(group.chunks_exact(BLOCK * 4)) {
                    for (sum, w4) in block_sums.iter_mut().zip(w.chunks_exact(4)) {
                        *sum += (0..4).map(|j| a4[j] as i32 * w4[j] as i32).sum::<i32>();
                    }
                }
            }
            let out = self.out_row(row);
            for (b, block_sums) in sums.iter().enumerate().take(blocks) {
                for (lane, &sum) in block_sums.iter().enumerate() {
                    let c = c0 + b * BLOCK + lane;
                    if c < self.w.n {
                        out.add(c).write(self.epilogue(row, c, sum));
                    }
                }
            }
        }
    }
}

/// The output pointer handed to the workers (each writes only its own tile).
#[derive(Clone, Copy)]
pub(crate) struct SendPtr(pub(crate) *mut f32);
// SAFETY: workers write disjoint tiles of a buffer that outlives the parallel loop
unsafe impl Send for SendPtr {}
unsafe impl Sync for SendPtr {}

#[cfg(test)]
mod tests {
    use super::*;

    fn values(len: usize, seed: u32) -> Vec<f32> {
        (0..len).map(|i| (((i as u32).wrapping_mul(2654435761).wrapping_add(seed) >> 8) as f32 / (1 << 24) as f32 - 0.5) * 2.0).collect()
    }

    /// The integer product in plain arithmetic on the quantised values.
    fn integer_reference(x: &[f32], (m, k): (usize, usize), w: &PackedWeight) -> Vec<f32> {
        let a = QuantisedRows::new(x, (m, k));
        let mut y = vec![0f32; m * w.n];
        for r in 0..m {
            for c in 0..w.n {
                let sum: i32 = (0..k).map(|i| (a.data[r * a.stride + i] as i32 - 128) * w.weight_at(c, i) as i32).sum();
                y[r * w.n + c] = (sum as f32).mul_add(w.scales[c] * a.scales[r], w.bias[c]);
            }
        }
        y
    }

    #[test]
    fn every_kernel_gives_the_exact_integer_product_on_ragged_shapes() {
        let kernels = Kernel::available();
        eprintln!("kernels on this CPU: {:?}", kernels);
        // rows, channels and inputs off every tile, block, panel and group-of-4 boundary
        for &(m, n, k) in &[(1, 1, 1), (7, 17, 5), (13, 64, 64), (97, 70, 130), (6, 130, 1024), (200, 48, 3)] {
            let (x, weight, bias) = (values(m * k, 1), values(n * k, 2), values(n, 3));
            let w = PackedWeight::new(&weight, (n, k), Some(&bias));
            let expected = integer_reference(&x, (m, k), &w);
            for &kernel in &kernels {
                let y = linear(&x, (m, k), &w, kernel);
                assert!(y == expected, "{} kernel differs from the integer product at {m}x{n}x{k}", kernel.name());
            }
        }
    }

    #[test]
    fn the_integer_product_is_close_to_f32() {
        let (m, n, k) = (33, 40, 256);
        let (x, weight, bias) = (values(m * k, 4), values(n * k, 5), values(n, 6));
        let y = linear(&x, (m, k), &PackedWeight::new(&weight, (n, k), Some(&bias)), Kernel::best());
        let mut worst = 0f32;
        for r in 0..m {
            for c in 0..n {
                let exact: f32 = (0..k).map(|i| x[r * k + i] * weight[c * k + i]).sum::<f32>() + bias[c];
                worst = worst.max((y[r * n + c] - exact).abs());
            }
        }
        // each product carries at most (|x|max + |w|max) / 254 of error: about sqrt(k) / 127 for uniform values in
        // [-1, 1] after cancellation; a broken packing or scale gives errors of order sqrt(k) / 3
        assert!(worst < 0.1, "largest error {worst}");
        assert!(worst > 0.0, "suspiciously exact: not quantised?");
    }

    #[test]
    fn rows_quantise_to_nearest_and_zero_or_non_finite_rows_to_zero() {
        let mut q = vec![1u8; 3];
        assert_eq!(quantise_row(&[0.0, 0.0, 0.0], &mut q), 0.0);
        assert_eq!(q, [128, 128, 128]);
        assert!(quantise_row(&[1.0, f32::NAN, 0.0], &mut q).is_nan());
        assert_eq!(q, [128, 128, 128]);
        assert!(quantise_row(&[1.0, f32::NEG_INFINITY, 0.0], &mut q).is_nan());
        assert_eq!(q, [128, 128, 128]);
        // 127 / 2 = 63.5 and 127 / 4 = 31.75
        assert_eq!(quantise_row(&[-2.0, 1.0, 0.5], &mut q), 2.0 / 127.0);
        assert_eq!(q, [1, 128 + 64, 128 + 32]);
        // ties to even: 62.5 -> 62
        assert_eq!(quantise_row(&[-2.0, -1.0, 125.0 / 127.0], &mut q), 2.0 / 127.0);
        assert_eq!(q, [1, 128 - 64, 128 + 62]);
        // the vectorised path over a long row agrees with the portable one
        let long: Vec<f32> = (0..1000).map(|i| ((i * 37 % 101) as f32 - 50.0) * 0.013).collect();
        let (mut fast, mut portable) = (vec![0u8; 1000], vec![0u8; 1000]);
        assert_eq!(quantise_row(&long, &mut fast), quantise(&long, &mut portable, to_u8));
        assert_eq!(fast, portable);
    }
}
