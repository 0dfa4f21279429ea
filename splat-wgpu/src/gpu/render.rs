//! The GPU pipeline: project -> depth sort -> per band of tile rows: count, scan, one readback, map,
//! tile sort, tile ranges, rasterize (and its backward: per-intersection gradients, sorted by Gaussian and
//! summed in a fixed order) -> projection backward.
use super::context::Context;
use crate::cpu::project::CamConsts;
use crate::types::{sh_coeffs, Camera, Gaussians, Gradients, OutputGrads, RenderOptions, RenderOutput, TILE};
use anyhow::{bail, Result};
use bytemuck::{Pod, Zeroable};

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct FrameU {
    w0: [f32; 4],
    w1: [f32; 4],
    w2: [f32; 4],
    campos: [f32; 4],
    intr: [f32; 4],
    lim: [f32; 4],
    img: [f32; 4],
    opt: [f32; 4],
    opt2: [f32; 4],
    bg: [f32; 4],
    dims: [u32; 4],
    counts: [u32; 4],
    band: [u32; 4],
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct SortU {
    n: u32,
    shift: u32,
    nblocks: u32,
    pad: u32,
}

const PARAM_STRIDE: usize = 12;
const PROJ_STRIDE: u64 = 12;
const GRAD2D_STRIDE: u64 = 10;

struct Chunk {
    base: usize,
    len: usize,
    params: wgpu::Buffer,
    sh: wgpu::Buffer,
}

fn to_u32s(b: &[u8]) -> Vec<u32> {
    bytemuck::cast_slice::<u8, u32>(b).to_vec()
}
fn to_f32s(b: &[u8]) -> Vec<f32> {
    bytemuck::cast_slice::<u8, f32>(b).to_vec()
}

impl Context {
    /// With SPLAT_WGPU_PROFILE=1, waits for the GPU and prints the time since `t` for a stage.
    fn stage(&self, t: &mut std::time::Instant, name: &str) {
        if std::env::var("SPLAT_WGPU_PROFILE").map(|v| v == "1").unwrap_or(false) {
            let _ = self.device.poll(wgpu::PollType::wait_indefinitely());
            eprintln!("  [splat-wgpu] {name}: {:.1} ms", t.elapsed().as_secs_f64() * 1e3);
            *t = std::time::Instant::now();
        }
    }

    fn frame(&self, cam: &Camera, o: &RenderOptions, k: usize, degree: u32) -> FrameU {
        let c = CamConsts::<f32>::new(cam, o);
        let w = &cam.w2c;
        FrameU {
            w0: w[0],
            w1: w[1],
            w2: w[2],
            campos: [c.campos[0], c.campos[1], c.campos[2], 0.0],
            intr: [cam.fx, cam.fy, cam.cx, cam.cy],
            lim: c.lim,
            img: [cam.width as f32, cam.height as f32, o.near, o.far],
            opt: [o.eps2d, o.alpha_min, o.alpha_max, o.transmittance_min],
            opt2: [o.extent_sigma, o.radius_clip, o.antialiased as u32 as f32, o.opacity_aware_extent as u32 as f32],
            bg: [o.background[0], o.background[1], o.background[2], 0.0],
            dims: [cam.width, cam.height, c.tiles_x, c.tiles_y],
            counts: [0, 0, k as u32, degree],
            band: [0, 0, 0, 0],
        }
    }

    /// Exclusive prefix sum of `n` u32 in place (hierarchical; allocates the level buffers).
    fn scan(&self, enc: &mut wgpu::CommandEncoder, data: &wgpu::Buffer, n: u32) {
        let blocks = n.div_ceil(256);
        let sums = self.storage("scan sums", blocks as u64 * 4);
        let u = self.uniform(&SortU { n, shift: 0, nblocks: blocks, pad: 0 });
        let bg = self.bind(&self.pipes.scan_block, &[(0, &u), (1, data), (2, &sums)]);
        self.dispatch(enc, &self.pipes.scan_block, &bg, blocks);
        if blocks > 1 {
            self.scan(enc, &sums, blocks);
            let bg = self.bind(&self.pipes.scan_add, &[(0, &u), (1, data), (2, &sums)]);
            self.dispatch(enc, &self.pipes.scan_add, &bg, blocks);
        }
    }

    /// Stable LSD radix sort of `n` (key, value) pairs by the low `bits` bits of the key; the result is
    /// back in `keys`/`vals` (an even number of 4-bit passes ping-pongs through `tk`/`tv`).
    #[allow(clippy::too_many_arguments)]
    fn radix_sort(&self, enc: &mut wgpu::CommandEncoder, keys: &wgpu::Buffer, vals: &wgpu::Buffer, tk: &wgpu::Buffer, tv: &wgpu::Buffer, n: u32, bits: u32) {
        if n <= 1 {
            return;
        }
        let passes = bits.div_ceil(4).div_ceil(2) * 2;
        let nblocks = n.div_ceil(256);
        let hist = self.storage("sort hist", nblocks as u64 * 16 * 4);
        for p in 0..passes {
            let (ki, vi, ko, vo) = if p % 2 == 0 { (keys, vals, tk, tv) } else { (tk, tv, keys, vals) };
            let u = self.uniform(&SortU { n, shift: 4 * p, nblocks, pad: 0 });
            let bg = self.bind(&self.pipes.sort_count, &[(0, &u), (1, ki), (2, &hist)]);
            self.dispatch(enc, &self.pipes.sort_count, &bg, nblocks);
            self.scan(enc, &hist, nblocks * 16);
            let bg = self.bind(&self.pipes.sort_scatter, &[(0, &u), (1, ki), (2, &hist), (3, vi), (4, ko), (5, vo)]);
            self.dispatch(enc, &self.pipes.sort_scatter, &bg, nblocks);
        }
    }

    /// Runs only the projection and reads its per-Gaussian outputs back (for parity tests and debugging).
    pub fn project_only(&self, g: &Gaussians, cam: &Camera, o: &RenderOptions) -> Result<Vec<crate::cpu::project::Projected<f32>>> {
        let _run = self.begin_run();
        g.validate()?;
        cam.validate()?;
        o.validate()?;
        let n = g.len();
        if n == 0 {
            return Ok(Vec::new());
        }
        let k = sh_coeffs(g.sh_degree);
        let mut f = self.frame(cam, o, k, g.sh_degree);
        let mut p = vec![0f32; n * PARAM_STRIDE];
        for j in 0..n {
            let d = &mut p[j * PARAM_STRIDE..(j + 1) * PARAM_STRIDE];
            d[..3].copy_from_slice(&g.means[j]);
            d[3..7].copy_from_slice(&g.quats_wxyz[j]);
            d[7..10].copy_from_slice(&g.scales[j]);
            d[10] = g.opacities[j];
        }
        let shv: Vec<f32> = g.sh.iter().flatten().copied().collect();
        let params = self.storage_init("params", bytemuck::cast_slice(&p));
        let sh = self.storage_init("sh", bytemuck::cast_slice(&shv));
        let proj = self.storage("proj", n as u64 * PROJ_STRIDE * 4);
        let keys = self.storage("depth keys", n as u64 * 4);
        let vals = self.storage("depth ids", n as u64 * 4);
        f.counts[0] = n as u32;
        let u = self.uniform(&f);
        let mut enc = self.encoder();
        let bg = self.bind(&self.pipes.project_fwd, &[(0, &u), (1, &params), (2, &sh), (3, &proj), (4, &keys), (5, &vals)]);
        self.dispatch(&mut enc, &self.pipes.project_fwd, &bg, (n as u32).div_ceil(256));
        self.queue.submit([enc.finish()]);
        let pv = to_f32s(&self.read(&proj, 0, n as u64 * PROJ_STRIDE * 4)?);
        let tiles = [cam.width.div_ceil(TILE), cam.height.div_ceil(TILE)];
        Ok((0..n)
            .map(|i| {
                let d = &pv[i * PROJ_STRIDE as usize..(i + 1) * PROJ_STRIDE as usize];
                let valid = d[10] >= 0.0;
                let t = TILE as f32;
                let ct = |v: f32, hi: u32| if v <= 0.0 { 0 } else if v >= hi as f32 { hi } else { v as u32 };
                crate::cpu::project::Projected {
                    valid,
                    xy: [d[0], d[1]],
                    conic: [d[2], d[3], d[4]],
                    opacity: d[5],
                    color: [d[6], d[7], d[8]],
                    depth: d[9],
                    radius: [d[10], d[11]],
                    tile_rect: if valid {
                        [
                            ct((d[0] / t - d[10] / t).floor(), tiles[0]),
                            ct((d[0] / t + d[10] / t).ceil(), tiles[0]),
                            ct((d[1] / t - d[11] / t).floor(), tiles[1]),
                            ct((d[1] / t + d[11] / t).ceil(), tiles[1]),
                        ]
                    } else {
                        [0; 4]
                    },
                }
            })
            .collect())
    }

    /// Forward (and, with `grad_out`, backward) in one call.
    pub fn run(
        &self,
        g: &Gaussians,
        cam: &Camera,
        o: &RenderOptions,
        grad_out: Option<&OutputGrads>,
    ) -> Result<(RenderOutput, Option<Gradients>)> {
        if let Some(go) = grad_out {
            go.validate((cam.width * cam.height) as usize)?;
        }
        let (out, kept) = self.forward(g, cam, o, grad_out.is_some())?;
        match (grad_out, kept) {
            (Some(go), Some(kept)) => Ok((out, Some(self.backward(&kept, go)?))),
            _ => Ok((out, None)),
        }
    }

    /// The backward of a kept forward: the rasterizer's backward over the kept tile lists and pixel state, then
    /// the projection backward. The forward is not run again.
    pub fn backward(&self, kept: &GpuForward, grad_out: &OutputGrads) -> Result<Gradients> {
        let _run = self.begin_run();
        let (n, k) = (kept.n, kept.k);
        let npix = (kept.width * kept.height) as usize;
        grad_out.validate(npix)?;
        if n == 0 {
            return Ok(Gradients::zeros(0, k));
        }
        let mut v = Vec::with_capacity(npix * 5);
        for i in 0..npix {
            v.extend_from_slice(&grad_out.rgb[i]);
            v.push(grad_out.alpha[i]);
            v.push(grad_out.depth[i]);
        }
        let gout = self.storage_init("grad out", bytemuck::cast_slice(&v));
        let g2d = self.storage("grad2d", n as u64 * GRAD2D_STRIDE * 4);
        // Deterministic accumulation, no float atomics. Per band: the raster backward writes each intersection's
        // gradient (its tile's pixels summed in a fixed order) to `isect grad` at the intersection's position in the
        // tile-sorted list; the positions are stably sorted by Gaussian id, `tile_ranges` finds each id's run, and
        // `grad_reduce` adds a Gaussian's runs in list order to grad2d. Bands are added in their kept order.
        let m_max = kept.bands.iter().map(|b| b.frame.band[3]).max().unwrap_or(0) as u64;
        if m_max > 0 {
            let part = self.storage("isect grad", m_max * GRAD2D_STRIDE * 4);
            let keys = self.storage("isect gid keys", m_max * 4);
            let order = self.storage("isect order", m_max * 4);
            let tk = self.storage("sort tmp keys", m_max * 4);
            let tv = self.storage("sort tmp vals", m_max * 4);
            let granges = self.storage("gid ranges", n as u64 * 8);
            let gid_bits = 32 - (n as u32).leading_zeros();
            for band in &kept.bands {
                let m = band.frame.band[3];
                if m == 0 {
                    continue;
                }
                let u = self.uniform(&band.frame);
                let mut enc = self.encoder();
                // Positions a tile never reaches must read as zero; ids without intersections get an empty range.
                enc.clear_buffer(&part, 0, Some(m as u64 * GRAD2D_STRIDE * 4));
                enc.clear_buffer(&granges, 0, None);
                let bg = self.bind(
                    &self.pipes.raster_bwd,
                    &[(0, &u), (1, &kept.proj), (2, &band.gids), (3, &band.ranges), (4, &kept.pixel_state), (5, &gout), (6, &part)],
                );
                self.dispatch_xy(&mut enc, &self.pipes.raster_bwd, &bg, kept.tiles_x, band.rows.1 - band.rows.0);
                enc.copy_buffer_to_buffer(&band.gids, 0, &keys, 0, m as u64 * 4);
                let bg = self.bind(&self.pipes.grad_iota, &[(0, &u), (2, &order)]);
                self.dispatch(&mut enc, &self.pipes.grad_iota, &bg, m.div_ceil(256));
                self.radix_sort(&mut enc, &keys, &order, &tk, &tv, m, gid_bits);
                let bg = self.bind(&self.pipes.tile_ranges, &[(0, &u), (3, &granges), (4, &keys)]);
                self.dispatch(&mut enc, &self.pipes.tile_ranges, &bg, m.div_ceil(256));
                let bg = self.bind(&self.pipes.grad_reduce, &[(0, &u), (1, &granges), (2, &order), (3, &part), (4, &g2d)]);
                self.dispatch(&mut enc, &self.pipes.grad_reduce, &bg, (n as u32).div_ceil(256));
                self.queue.submit([enc.finish()]);
            }
        }
        self.projection_backward(kept, &g2d)
    }

    /// The forward pass; with `keep`, also the state `backward` needs (held outside the buffer pool).
    pub fn forward(&self, g: &Gaussians, cam: &Camera, o: &RenderOptions, keep: bool) -> Result<(RenderOutput, Option<GpuForward>)> {
        let _run = self.begin_run();
        g.validate()?;
        cam.validate()?;
        o.validate()?;
        let (w, h) = (cam.width, cam.height);
        let npix = (w * h) as usize;
        let n = g.len();
        let k = sh_coeffs(g.sh_degree);
        let base = self.frame(cam, o, k, g.sh_degree);
        let tiles_x = w.div_ceil(TILE);
        let tiles_y = h.div_ceil(TILE);
        if n == 0 {
            let out = RenderOutput { width: w, height: h, rgb: vec![o.background; npix], alpha: vec![0.0; npix], depth: vec![0.0; npix] };
            let kept = keep.then(|| GpuForward::empty(k, w, h, tiles_x, base, self));
            return Ok((out, kept));
        }
        // Per-Gaussian buffers must fit one binding; params and SH are uploaded in chunks that do.
        let max_b = self.max_binding;
        if (n as u64) * PROJ_STRIDE * 4 > max_b {
            bail!("{} Gaussians exceed this device's storage-buffer binding limit ({} bytes allow {})", n, max_b, max_b / (PROJ_STRIDE * 4));
        }
        let per_g = (PARAM_STRIDE.max(3 * k) * 4) as u64;
        let chunk_len = ((max_b / per_g) as usize).max(1);
        if npix as u64 * 16 > max_b {
            bail!("a {w}x{h} image exceeds this device's storage-buffer binding limit ({max_b} bytes for 16 bytes per pixel)");
        }
        let mut chunks = Vec::new();
        let mut start = 0;
        while start < n {
            let len = chunk_len.min(n - start);
            let mut p = vec![0f32; len * PARAM_STRIDE];
            for i in 0..len {
                let j = start + i;
                let d = &mut p[i * PARAM_STRIDE..(i + 1) * PARAM_STRIDE];
                d[..3].copy_from_slice(&g.means[j]);
                d[3..7].copy_from_slice(&g.quats_wxyz[j]);
                d[7..10].copy_from_slice(&g.scales[j]);
                d[10] = g.opacities[j];
            }
            let shv: Vec<f32> = g.sh[start * k..(start + len) * k].iter().flatten().copied().collect();
            chunks.push(Chunk {
                base: start,
                len,
                params: self.storage_init("params", bytemuck::cast_slice(&p)),
                sh: self.storage_init("sh", bytemuck::cast_slice(&shv)),
            });
            start += len;
        }

        let mut tp = std::time::Instant::now();
        let proj = self.storage("proj", n as u64 * PROJ_STRIDE * 4);
        let keys = self.storage("depth keys", n as u64 * 4);
        let vals = self.storage("depth ids", n as u64 * 4);
        let tk = self.storage("sort tmp keys", n as u64 * 4);
        let tv = self.storage("sort tmp vals", n as u64 * 4);
        let mut enc = self.encoder();
        for c in &chunks {
            let mut f = base;
            f.counts[0] = c.len as u32;
            f.counts[1] = c.base as u32;
            let u = self.uniform(&f);
            let bg = self.bind(&self.pipes.project_fwd, &[(0, &u), (1, &c.params), (2, &c.sh), (3, &proj), (4, &keys), (5, &vals)]);
            self.dispatch(&mut enc, &self.pipes.project_fwd, &bg, (c.len as u32).div_ceil(256));
        }
        self.queue.submit([enc.finish()]);
        self.stage(&mut tp, "upload+project");
        let mut enc = self.encoder();
        self.radix_sort(&mut enc, &keys, &vals, &tk, &tv, n as u32, 32);
        self.queue.submit([enc.finish()]);
        self.stage(&mut tp, "depth sort");

        let out_rgba = self.storage("out rgba", npix as u64 * 16);
        let out_depth = self.storage("out depth", npix as u64 * 4);
        let state = self.storage("pixel state", npix as u64 * 8);
        let mut kept_bands = Vec::new();

        // Bands of tile rows, split in halves while a band's intersections exceed the cap. A kept forward's backward
        // binds GRAD2D_STRIDE floats per intersection of a band (`isect grad`), so its cap is 10 times lower.
        let per_isect = if keep { GRAD2D_STRIDE * 4 } else { 4 };
        let cap = (max_b / per_isect).min(o.max_intersections_per_pass.map(|c| c as u64).unwrap_or(u64::MAX)).min(u32::MAX as u64 / 2);
        let counts = self.storage("isect counts", (n as u64 + 1) * 4);
        let mut bands = vec![(0u32, tiles_y)];
        let (mut passes, mut total_isect) = (0u32, 0u64);
        while let Some((ty0, ty1)) = bands.pop() {
            let mut f = base;
            f.band = [ty0, ty1, n as u32, 0];
            let u = self.uniform(&f);
            let mut enc = self.encoder();
            let bg = self.bind(&self.pipes.band_count, &[(0, &u), (1, &proj), (2, &vals), (3, &counts)]);
            self.dispatch(&mut enc, &self.pipes.band_count, &bg, (n as u32 + 1).div_ceil(256));
            self.scan(&mut enc, &counts, n as u32 + 1);
            self.queue.submit([enc.finish()]);
            let m = to_u32s(&self.read(&counts, n as u64 * 4, 4)?)[0] as u64;
            self.stage(&mut tp, "band count+scan+readback");
            if m > cap {
                if ty1 - ty0 > 1 {
                    let mid = (ty0 + ty1) / 2;
                    bands.push((mid, ty1));
                    bands.push((ty0, mid));
                    continue;
                }
                bail!("one row of tiles has {m} Gaussian-tile intersections, over the per-pass cap {cap}");
            }
            let m = m as u32;
            passes += 1;
            total_isect += m as u64;
            f.band[3] = m;
            let u = self.uniform(&f);
            let band_tiles = (ty1 - ty0) * tiles_x;
            let it = self.storage("isect tiles", m as u64 * 4);
            let ig = self.storage("isect gids", m as u64 * 4);
            let itk = self.storage("isect tmp keys", m as u64 * 4);
            let itv = self.storage("isect tmp vals", m as u64 * 4);
            let ranges = self.storage("tile ranges", band_tiles as u64 * 8);
            let mut enc = self.encoder();
            let bg = self.bind(&self.pipes.map_isect, &[(0, &u), (1, &proj), (2, &vals), (3, &counts), (4, &it), (5, &ig)]);
            self.dispatch(&mut enc, &self.pipes.map_isect, &bg, (n as u32).div_ceil(256));
            let bits = 32 - band_tiles.leading_zeros();
            self.radix_sort(&mut enc, &it, &ig, &itk, &itv, m, bits);
            self.queue.submit([enc.finish()]);
            self.stage(&mut tp, "map+tile sort");
            let mut enc = self.encoder();
            enc.clear_buffer(&ranges, 0, None);
            let bg = self.bind(&self.pipes.tile_ranges, &[(0, &u), (3, &ranges), (4, &it)]);
            self.dispatch(&mut enc, &self.pipes.tile_ranges, &bg, m.div_ceil(256));
            let bg = self.bind(&self.pipes.raster, &[(0, &u), (1, &proj), (2, &ig), (3, &ranges), (4, &out_rgba), (5, &out_depth), (6, &state)]);
            self.dispatch_xy(&mut enc, &self.pipes.raster, &bg, tiles_x, ty1 - ty0);
            self.queue.submit([enc.finish()]);
            self.stage(&mut tp, "ranges+raster");
            if keep {
                kept_bands.push(KeptBand { frame: f, rows: (ty0, ty1), gids: ig, ranges });
            }
        }

        *self.last_stats.lock().unwrap() = (passes, chunks.len() as u32, total_isect);
        let rgba = to_f32s(&self.read(&out_rgba, 0, npix as u64 * 16)?);
        let depth = to_f32s(&self.read(&out_depth, 0, npix as u64 * 4)?);
        let out = RenderOutput {
            width: w,
            height: h,
            rgb: (0..npix).map(|i| [rgba[4 * i], rgba[4 * i + 1], rgba[4 * i + 2]]).collect(),
            alpha: (0..npix).map(|i| rgba[4 * i + 3]).collect(),
            depth,
        };
        if !keep {
            return Ok((out, None));
        }
        let kept = GpuForward { pool: self.pool.clone(), n, k, width: w, height: h, tiles_x, base, chunks, proj, pixel_state: state, bands: kept_bands };
        self.keep_out_of_pool(&kept.buffers());
        Ok((out, Some(kept)))
    }

    /// Projection backward (2D gradients -> Gaussian parameters and camera) over the kept upload chunks.
    fn projection_backward(&self, kept: &GpuForward, g2d: &wgpu::Buffer) -> Result<Gradients> {
        let (n, k, base) = (kept.n, kept.k, kept.base);
        let chunks = &kept.chunks;

        let mut grads = Gradients::zeros(n, k);
        let mut cam_sum = [0f64; 12];
        for c in chunks {
            let mut f = base;
            f.counts[0] = c.len as u32;
            f.counts[1] = c.base as u32;
            let u = self.uniform(&f);
            let groups = (c.len as u32).div_ceil(256);
            let gp = self.storage("grad params", (c.len * PARAM_STRIDE * 4) as u64);
            let gs = self.storage("grad sh", (c.len * k * 3 * 4) as u64);
            let cp = self.storage("cam partial", groups as u64 * 12 * 4);
            let mut enc = self.encoder();
            let bg = self.bind(&self.pipes.project_bwd, &[(0, &u), (1, &c.params), (2, &c.sh), (3, g2d), (4, &gp), (5, &gs), (6, &cp)]);
            self.dispatch(&mut enc, &self.pipes.project_bwd, &bg, groups);
            self.queue.submit([enc.finish()]);
            let gpv = to_f32s(&self.read(&gp, 0, (c.len * PARAM_STRIDE * 4) as u64)?);
            let gsv = to_f32s(&self.read(&gs, 0, (c.len * k * 3 * 4) as u64)?);
            let cpv = to_f32s(&self.read(&cp, 0, groups as u64 * 48)?);
            for i in 0..c.len {
                let j = c.base + i;
                let d = &gpv[i * PARAM_STRIDE..(i + 1) * PARAM_STRIDE];
                grads.means[j] = [d[0], d[1], d[2]];
                grads.quats_wxyz[j] = [d[3], d[4], d[5], d[6]];
                grads.scales[j] = [d[7], d[8], d[9]];
                grads.opacities[j] = d[10];
                for kk in 0..k {
                    let s = (i * k + kk) * 3;
                    grads.sh[j * k + kk] = [gsv[s], gsv[s + 1], gsv[s + 2]];
                }
            }
            for gi in 0..groups as usize {
                for a in 0..12 {
                    cam_sum[a] += cpv[gi * 12 + a] as f64;
                }
            }
        }
        for r in 0..3 {
            for cidx in 0..3 {
                grads.w2c[r][cidx] = cam_sum[3 * r + cidx] as f32;
            }
            grads.w2c[r][3] = cam_sum[9 + r] as f32;
        }
        Ok(grads)
    }
}

/// One band of tile rows of a kept forward: its uniforms, sorted Gaussian ids and tile ranges.
struct KeptBand {
    frame: FrameU,
    rows: (u32, u32),
    gids: wgpu::Buffer,
    ranges: wgpu::Buffer,
}

/// What a GPU forward keeps for its backward: the uploaded parameters, projections, per-band tile lists and the
/// per-pixel state (final transmittance, last contributor). It lives on the device until dropped.
pub struct GpuForward {
    /// where the buffers go back when this state is dropped
    pool: std::sync::Arc<std::sync::Mutex<super::context::BufferPool>>,
    n: usize,
    k: usize,
    width: u32,
    height: u32,
    tiles_x: u32,
    base: FrameU,
    chunks: Vec<Chunk>,
    proj: wgpu::Buffer,
    pixel_state: wgpu::Buffer,
    bands: Vec<KeptBand>,
}

impl GpuForward {
    fn empty(k: usize, width: u32, height: u32, tiles_x: u32, base: FrameU, ctx: &Context) -> Self {
        let proj = ctx.storage("proj", 16);
        let pixel_state = ctx.storage("pixel state", 16);
        let kept = Self { pool: ctx.pool.clone(), n: 0, k, width, height, tiles_x, base, chunks: Vec::new(), proj, pixel_state, bands: Vec::new() };
        ctx.keep_out_of_pool(&kept.buffers());
        kept
    }

    fn buffers(&self) -> Vec<wgpu::Buffer> {
        self.sized_buffers().into_iter().map(|(_, b)| b).collect()
    }

    fn sized_buffers(&self) -> Vec<(u64, wgpu::Buffer)> {
        let sized = |b: &wgpu::Buffer| (b.size(), b.clone());
        let mut v = vec![sized(&self.proj), sized(&self.pixel_state)];
        for c in &self.chunks {
            v.extend([sized(&c.params), sized(&c.sh)]);
        }
        for b in &self.bands {
            v.extend([sized(&b.gids), sized(&b.ranges)]);
        }
        v
    }
}

impl Drop for GpuForward {
    fn drop(&mut self) {
        let bufs = self.sized_buffers();
        if let Ok(mut pool) = self.pool.lock() {
            pool.give_back(bufs);
        }
    }
}

