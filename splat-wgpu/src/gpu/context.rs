//! Adapter selection, device, pipelines and small buffer/dispatch helpers.
use anyhow::{anyhow, bail, Context as _, Result};
use wgpu::util::DeviceExt;

/// Environment variable that picks an adapter: `#N` (its index), `pci:DOMAIN:BUS:DEVICE.FUNCTION`, or a
/// case-insensitive substring of the adapter's name or of its backend ("vulkan", "gl", "metal", "dx12").
pub const ADAPTER_ENV: &str = "SPLAT_WGPU_ADAPTER";
/// Set to 1 to report (and request) no native float atomics. The backward uses no float atomics any more (it is
/// deterministic), so this only changes [`crate::Renderer::native_float_atomics`] and the device's features.
pub const NO_FLOAT_ATOMICS_ENV: &str = "SPLAT_WGPU_NO_FLOAT_ATOMICS";

pub struct Pipelines {
    pub project_fwd: wgpu::ComputePipeline,
    pub sort_count: wgpu::ComputePipeline,
    pub sort_scatter: wgpu::ComputePipeline,
    pub scan_block: wgpu::ComputePipeline,
    pub scan_add: wgpu::ComputePipeline,
    pub band_count: wgpu::ComputePipeline,
    pub map_isect: wgpu::ComputePipeline,
    pub tile_ranges: wgpu::ComputePipeline,
    pub raster: wgpu::ComputePipeline,
    pub raster_bwd: wgpu::ComputePipeline,
    pub grad_iota: wgpu::ComputePipeline,
    pub grad_reduce: wgpu::ComputePipeline,
    pub project_bwd: wgpu::ComputePipeline,
}

pub struct Context {
    pub device: wgpu::Device,
    pub queue: wgpu::Queue,
    pub info: wgpu::AdapterInfo,
    pub native_float_atomics: bool,
    pub max_binding: u64,
    pub pipes: Pipelines,
    /// (band passes, upload chunks, intersections) of the latest render, for tests and benchmarks.
    pub last_stats: std::sync::Mutex<(u32, u32, u64)>,
    pub(crate) pool: std::sync::Arc<std::sync::Mutex<BufferPool>>,
    /// One render at a time: the pool recycles a render's buffers when it ends.
    run_lock: std::sync::Mutex<()>,
}

/// Storage buffers kept from one render to the next, by exact size. A training loop renders same-sized scenes at
/// every step, so after its first step the fixed-size buffers (parameters, projections, images, gradients) are
/// reused instead of allocated. A reused buffer is cleared to zero first (what a new buffer holds) or overwritten.
/// Buffers no render asked for in the last `POOL_GENERATIONS` renders are released.
#[derive(Default)]
pub(crate) struct BufferPool {
    free: std::collections::HashMap<u64, Vec<(wgpu::Buffer, u64)>>,
    lent: Vec<(u64, wgpu::Buffer)>,
    allocations: u64,
    generation: u64,
}

const POOL_GENERATIONS: u64 = 4;

impl BufferPool {
    /// Hands buffers back (from a finished render, or from a dropped kept forward).
    pub(crate) fn give_back(&mut self, bufs: impl IntoIterator<Item = (u64, wgpu::Buffer)>) {
        let gen = self.generation;
        for (size, b) in bufs {
            self.free.entry(size).or_default().push((b, gen));
        }
    }
}

/// Held for the duration of one render; returns the render's buffers to the pool when dropped.
pub struct RunGuard<'a> {
    ctx: &'a Context,
    _lock: std::sync::MutexGuard<'a, ()>,
}

impl Drop for RunGuard<'_> {
    fn drop(&mut self) {
        let mut pool = self.ctx.pool.lock().unwrap();
        pool.generation += 1;
        let lent = std::mem::take(&mut pool.lent);
        pool.give_back(lent);
        let oldest = pool.generation.saturating_sub(POOL_GENERATIONS);
        for list in pool.free.values_mut() {
            list.retain(|(_, g)| *g >= oldest);
        }
        pool.free.retain(|_, l| !l.is_empty());
    }
}

fn padded_size(bytes: u64) -> u64 {
    bytes.max(16).div_ceil(4) * 4
}

fn describe(a: &wgpu::Adapter) -> String {
    let i = a.get_info();
    let pci = if i.device_pci_bus_id.is_empty() { String::new() } else { format!(", pci {}", i.device_pci_bus_id) };
    format!("{} ({:?}, {:?}{pci})", i.name, i.backend, i.device_type)
}

/// Which adapter to use, as `SPLAT_WGPU_ADAPTER` or [`RendererConfig::adapter`] spell it.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum AdapterChoice {
    /// `#N` or `N`: the N-th adapter in wgpu's enumeration order (the order the error messages list).
    Index(usize),
    /// `pci:DOMAIN:BUS:DEVICE.FUNCTION` (hexadecimal, e.g. `pci:0000:3b:00.0`): the adapter on that PCI bus id, which
    /// is how a CUDA device and its Vulkan adapter are matched (names are shared by identical GPUs; ids are not).
    PciBusId(String),
    /// Anything else: a case-insensitive substring of the adapter's name or backend.
    Name(String),
}

impl AdapterChoice {
    pub fn parse(s: &str) -> Self {
        let t = s.trim();
        if let Ok(i) = t.trim_start_matches('#').parse::<usize>() {
            return Self::Index(i);
        }
        match t.strip_prefix("pci:") {
            Some(id) => Self::PciBusId(normalise_pci_bus_id(id)),
            None => Self::Name(t.to_string()),
        }
    }

    fn matches(&self, index: usize, info: &wgpu::AdapterInfo) -> bool {
        match self {
            Self::Index(i) => *i == index,
            Self::PciBusId(id) => !info.device_pci_bus_id.is_empty() && normalise_pci_bus_id(&info.device_pci_bus_id) == *id,
            Self::Name(n) => {
                let w = n.to_lowercase();
                info.name.to_lowercase().contains(&w) || format!("{:?}", info.backend).to_lowercase().contains(&w)
            }
        }
    }
}

/// `DOMAIN:BUS:DEVICE.FUNCTION` in lower case with the domain at 4 digits (CUDA and Vulkan differ in both).
pub fn normalise_pci_bus_id(id: &str) -> String {
    let id = id.trim().to_lowercase();
    match id.split(':').collect::<Vec<_>>()[..] {
        [domain, bus, devfn] => {
            let domain = u32::from_str_radix(domain, 16).map(|d| format!("{d:04x}")).unwrap_or_else(|_| domain.to_string());
            format!("{domain}:{bus}:{devfn}")
        }
        [bus, devfn] => format!("0000:{bus}:{devfn}"),
        _ => id,
    }
}

fn pick_adapter(instance: &wgpu::Instance, want: Option<&AdapterChoice>) -> Result<wgpu::Adapter> {
    let adapters = pollster::block_on(instance.enumerate_adapters(wgpu::Backends::all()));
    let install_hint = "no usable GPU adapter was found. On a machine without a GPU install Mesa's software Vulkan \
                        driver (Debian/Ubuntu: `apt-get install libvulkan1 mesa-vulkan-drivers`), or use the CPU \
                        reference in splat_wgpu::cpu";
    if adapters.is_empty() {
        bail!("{install_hint}");
    }
    if let Some(want) = want {
        let names: Vec<String> = adapters.iter().enumerate().map(|(i, a)| format!("#{i} {}", describe(a))).collect();
        return adapters
            .into_iter()
            .enumerate()
            .find(|(i, a)| want.matches(*i, &a.get_info()))
            .map(|(_, a)| a)
            .ok_or_else(|| anyhow!("adapter {want:?} (from {ADAPTER_ENV} or RendererConfig) matches no adapter; available: {}", names.join("; ")));
    }
    // Prefer real GPUs, then anything that is not the GL fallback (no float atomics, slower), in that order.
    let rank = |a: &wgpu::Adapter| {
        let i = a.get_info();
        let dev = match i.device_type {
            wgpu::DeviceType::DiscreteGpu => 0,
            wgpu::DeviceType::IntegratedGpu => 1,
            wgpu::DeviceType::VirtualGpu => 2,
            wgpu::DeviceType::Cpu => 3,
            wgpu::DeviceType::Other => 4,
        };
        (i.backend == wgpu::Backend::Gl, dev)
    };
    let mut adapters = adapters;
    adapters.sort_by_key(rank);
    adapters.into_iter().next().ok_or_else(|| anyhow!("{install_hint}"))
}

/// Every adapter wgpu finds, as `#N name (backend, type, pci id)`: the indices `AdapterChoice::Index` takes.
pub fn list_adapters() -> Vec<String> {
    let instance = wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle_from_env());
    let adapters = pollster::block_on(instance.enumerate_adapters(wgpu::Backends::all()));
    adapters.iter().enumerate().map(|(i, a)| format!("#{i} {}", describe(a))).collect()
}

/// How to set up a [`crate::Renderer`].
#[derive(Clone, Debug, Default)]
pub struct RendererConfig {
    /// Which adapter: None reads `SPLAT_WGPU_ADAPTER` (parsed by [`AdapterChoice::parse`]), else picks the best.
    pub adapter: Option<AdapterChoice>,
    /// Do not request native float atomics (nothing uses them since the backward became deterministic).
    pub disable_float_atomics: bool,
    /// Pretend the device's storage-buffer binding limit is this many bytes (testing the splitting paths).
    pub max_binding_bytes: Option<u64>,
}

impl Context {
    pub fn new(cfg: &RendererConfig) -> Result<Self> {
        let instance = wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle_from_env());
        let want = cfg.adapter.clone().or_else(|| std::env::var(ADAPTER_ENV).ok().filter(|s| !s.is_empty()).map(|s| AdapterChoice::parse(&s)));
        let adapter = pick_adapter(&instance, want.as_ref())?;
        let info = adapter.get_info();
        let no_atomics = cfg.disable_float_atomics || std::env::var(NO_FLOAT_ATOMICS_ENV).map(|v| v == "1").unwrap_or(false);
        let native = !no_atomics && adapter.features().contains(wgpu::Features::SHADER_FLOAT32_ATOMIC);
        let alim = adapter.limits();
        // WebGPU defaults, except that bigger buffers are taken when the adapter offers them.
        let limits = wgpu::Limits {
            max_storage_buffer_binding_size: alim.max_storage_buffer_binding_size,
            max_buffer_size: alim.max_buffer_size,
            ..wgpu::Limits::default()
        };
        let features = if native { wgpu::Features::SHADER_FLOAT32_ATOMIC } else { wgpu::Features::empty() };
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("splat-wgpu"),
            required_features: features,
            required_limits: limits.clone(),
            ..Default::default()
        }))
        .with_context(|| format!("requesting a device from adapter {}", info.name))?;
        let mut max_binding = (limits.max_storage_buffer_binding_size as u64).min(limits.max_buffer_size);
        if let Some(b) = cfg.max_binding_bytes {
            max_binding = max_binding.min(b.max(4096));
        }
        let pipes = build_pipelines(&device);
        Ok(Self {
            device,
            queue,
            info,
            native_float_atomics: native,
            max_binding,
            pipes,
            last_stats: Default::default(),
            pool: Default::default(),
            run_lock: Default::default(),
        })
    }

    /// Starts a render: serialises renders and recycles this one's buffers when the guard drops.
    pub fn begin_run(&self) -> RunGuard<'_> {
        RunGuard { ctx: self, _lock: self.run_lock.lock().unwrap_or_else(|e| e.into_inner()) }
    }

    /// Takes buffers out of the current render's hand-back: a kept forward state owns them until it is dropped.
    pub fn keep_out_of_pool(&self, bufs: &[wgpu::Buffer]) {
        self.pool.lock().unwrap().lent.retain(|(_, b)| !bufs.contains(b));
    }

    /// Storage buffers created so far (reused ones are not counted again).
    pub fn buffer_allocations(&self) -> u64 {
        self.pool.lock().unwrap().allocations
    }

    fn reuse(&self, size: u64) -> Option<wgpu::Buffer> {
        let mut pool = self.pool.lock().unwrap();
        let (b, _) = pool.free.get_mut(&size).and_then(Vec::pop)?;
        pool.lent.push((size, b.clone()));
        Some(b)
    }

    fn fresh(&self, label: &str, size: u64) -> wgpu::Buffer {
        let b = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some(label),
            size,
            usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let mut pool = self.pool.lock().unwrap();
        pool.allocations += 1;
        pool.lent.push((size, b.clone()));
        b
    }

    /// A zero-filled storage buffer of at least `bytes` bytes.
    pub fn storage(&self, label: &str, bytes: u64) -> wgpu::Buffer {
        let size = padded_size(bytes);
        match self.reuse(size) {
            Some(b) => {
                let mut enc = self.encoder();
                enc.clear_buffer(&b, 0, None);
                self.queue.submit([enc.finish()]);
                b
            }
            None => self.fresh(label, size),
        }
    }

    /// A storage buffer holding `data` (zero-padded to the buffer size).
    pub fn storage_init(&self, label: &str, data: &[u8]) -> wgpu::Buffer {
        let size = padded_size(data.len() as u64);
        let b = self.reuse(size).unwrap_or_else(|| self.fresh(label, size));
        if data.len() as u64 == size {
            self.queue.write_buffer(&b, 0, data);
        } else {
            let mut v = data.to_vec();
            v.resize(size as usize, 0);
            self.queue.write_buffer(&b, 0, &v);
        }
        b
    }

    pub fn uniform<T: bytemuck::Pod>(&self, v: &T) -> wgpu::Buffer {
        self.device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some("uniform"),
            contents: bytemuck::bytes_of(v),
            usage: wgpu::BufferUsages::UNIFORM,
        })
    }

    pub fn bind(&self, pipe: &wgpu::ComputePipeline, entries: &[(u32, &wgpu::Buffer)]) -> wgpu::BindGroup {
        let layout = pipe.get_bind_group_layout(0);
        let e: Vec<wgpu::BindGroupEntry> =
            entries.iter().map(|(b, buf)| wgpu::BindGroupEntry { binding: *b, resource: buf.as_entire_binding() }).collect();
        self.device.create_bind_group(&wgpu::BindGroupDescriptor { label: None, layout: &layout, entries: &e })
    }

    /// Dispatches `groups` workgroups, folded into 2D when over the per-dimension limit.
    pub fn dispatch(&self, enc: &mut wgpu::CommandEncoder, pipe: &wgpu::ComputePipeline, bg: &wgpu::BindGroup, groups: u32) {
        if groups == 0 {
            return;
        }
        let x = groups.min(65535);
        let y = groups.div_ceil(x);
        self.dispatch_xy(enc, pipe, bg, x, y);
    }

    pub fn dispatch_xy(&self, enc: &mut wgpu::CommandEncoder, pipe: &wgpu::ComputePipeline, bg: &wgpu::BindGroup, x: u32, y: u32) {
        let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor { label: None, timestamp_writes: None });
        pass.set_pipeline(pipe);
        pass.set_bind_group(0, bg, &[]);
        pass.dispatch_workgroups(x, y, 1);
    }

    pub fn encoder(&self) -> wgpu::CommandEncoder {
        self.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: None })
    }

    /// Copies `bytes` bytes from `src` at `offset` back to the host (waits for the GPU).
    pub fn read(&self, src: &wgpu::Buffer, offset: u64, bytes: u64) -> Result<Vec<u8>> {
        let size = bytes.div_ceil(4) * 4;
        if size == 0 {
            return Ok(Vec::new());
        }
        let staging = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("readback"),
            size,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let mut enc = self.encoder();
        enc.copy_buffer_to_buffer(src, offset, &staging, 0, size);
        self.queue.submit([enc.finish()]);
        let (tx, rx) = std::sync::mpsc::channel();
        staging.map_async(wgpu::MapMode::Read, .., move |r| {
            let _ = tx.send(r);
        });
        self.device.poll(wgpu::PollType::wait_indefinitely()).map_err(|e| anyhow!("waiting for the GPU: {e}"))?;
        rx.recv().map_err(|_| anyhow!("GPU readback never completed"))?.map_err(|e| anyhow!("mapping a readback buffer: {e}"))?;
        let data = staging.get_mapped_range(..).map_err(|e| anyhow!("reading a mapped buffer: {e:?}"))?.to_vec();
        staging.unmap();
        Ok(data[..bytes as usize].to_vec())
    }
}

fn build_pipelines(device: &wgpu::Device) -> Pipelines {
    let common = include_str!("shaders/common.wgsl");
    let module = |label: &str, src: &str| {
        device.create_shader_module(wgpu::ShaderModuleDescriptor { label: Some(label), source: wgpu::ShaderSource::Wgsl(src.into()) })
    };
    let pipe = |m: &wgpu::ShaderModule, entry: &str| {
        device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
            label: Some(entry),
            layout: None,
            module: m,
            entry_point: Some(entry),
            compilation_options: Default::default(),
            cache: None,
        })
    };
    let with_common = |s: &str| format!("{common}\n{s}");
    let project = include_str!("shaders/project.wgsl");
    let pf = module("project_fwd", &format!("{common}\n{project}\n{}", include_str!("shaders/project_fwd.wgsl")));
    let sort = module("sort", include_str!("shaders/sort.wgsl"));
    let scan = module("scan", include_str!("shaders/scan.wgsl"));
    let bin = module("bin", &with_common(include_str!("shaders/bin.wgsl")));
    let raster = module("raster", &with_common(include_str!("shaders/raster.wgsl")));
    let rb = module("raster_bwd", &with_common(include_str!("shaders/raster_bwd.wgsl")));
    let gr = module("grad_reduce", &with_common(include_str!("shaders/grad_reduce.wgsl")));
    let pb = module("project_bwd", &format!("{common}\n{project}\n{}", include_str!("shaders/project_bwd.wgsl")));
    Pipelines {
        project_fwd: pipe(&pf, "main"),
        sort_count: pipe(&sort, "sort_count"),
        sort_scatter: pipe(&sort, "sort_scatter"),
        scan_block: pipe(&scan, "scan_block"),
        scan_add: pipe(&scan, "scan_add"),
        band_count: pipe(&bin, "band_count"),
        map_isect: pipe(&bin, "map_isect"),
        tile_ranges: pipe(&bin, "tile_ranges"),
        raster: pipe(&raster, "main"),
        raster_bwd: pipe(&rb, "main"),
        grad_iota: pipe(&gr, "grad_iota"),
        grad_reduce: pipe(&gr, "grad_reduce"),
        project_bwd: pipe(&pb, "main"),
    }
}
