//! The compute device a command runs on (`--device cpu | cuda | cuda:N`), and the wgpu adapter on the same
//! physical GPU as a CUDA device (the rasterizer of a data-parallel rank runs on its own GPU).

use anyhow::{bail, Context, Result};
use candle_core::Device;
use std::str::FromStr;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ComputeDevice {
    Cpu,
    Cuda(usize),
}

impl FromStr for ComputeDevice {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "cpu" => Ok(Self::Cpu),
            "cuda" => Ok(Self::Cuda(0)),
            _ => match s.strip_prefix("cuda:").map(str::parse) {
                Some(Ok(i)) => Ok(Self::Cuda(i)),
                _ => bail!("unknown device `{s}` (cpu | cuda | cuda:N)"),
            },
        }
    }
}

impl ComputeDevice {
    pub fn candle(&self) -> Result<Device> {
        match self {
            Self::Cpu => Ok(Device::Cpu),
            Self::Cuda(i) => Device::new_cuda(*i).with_context(|| {
                if cfg!(feature = "cuda") {
                    format!("cannot open CUDA device {i}: this needs an NVIDIA GPU and its driver (CUDA 13.0 or newer, >= 580)")
                } else {
                    format!("cannot open CUDA device {i}: this build has no CUDA (build with `--features cuda`, see the README's CUDA build)")
                }
            }),
        }
    }
}

/// The wgpu adapter on the same physical GPU as a CUDA `device`, by PCI bus id (names are shared by identical
/// GPUs; the bus id is not). `None` for the CPU.
pub fn same_gpu_adapter(device: &Device) -> Result<Option<splat_wgpu::AdapterChoice>> {
    if device.is_cpu() {
        return Ok(None);
    }
    cuda_pci_bus_id(device).map(|id| Some(splat_wgpu::AdapterChoice::PciBusId(splat_wgpu::normalise_pci_bus_id(&id))))
}

/// `DOMAIN:BUS:DEVICE.0` of a CUDA device, from the driver's PCI attributes.
#[cfg(feature = "cuda")]
fn cuda_pci_bus_id(device: &Device) -> Result<String> {
    use cudarc::driver::sys::CUdevice_attribute as A;
    let Device::Cuda(d) = device else { bail!("{device:?} is not a CUDA device") };
    let stream = d.cuda_stream();
    let ctx = stream.context();
    let get = |a: A| ctx.attribute(a).map_err(|e| anyhow::anyhow!("reading the CUDA device's PCI location: {e:?}"));
    let (domain, bus, dev) = (get(A::CU_DEVICE_ATTRIBUTE_PCI_DOMAIN_ID)?, get(A::CU_DEVICE_ATTRIBUTE_PCI_BUS_ID)?, get(A::CU_DEVICE_ATTRIBUTE_PCI_DEVICE_ID)?);
    Ok(format!("{domain:04x}:{bus:02x}:{dev:02x}.0"))
}

#[cfg(not(feature = "cuda"))]
fn cuda_pci_bus_id(device: &Device) -> Result<String> {
    bail!("{device:?}: this build has no CUDA")
}
