//! The data of a custom op's CPU storage argument, or of a CPU tensor, in place: the accessors every CPU kernel of
//! the model uses.

use candle_core::{bail, CpuStorage, Layout, Result, Storage, Tensor, WithDType};

/// The contiguous data of a CPU storage argument of a custom op.
pub(crate) fn contiguous_slice<'a, T: WithDType>(s: &'a CpuStorage, l: &Layout, what: &str) -> Result<&'a [T]> {
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&T::cpu_storage_as_slice(s)?[a..b]),
        None => bail!("{what}: input is not contiguous"),
    }
}

/// Runs `f` on the elements of a contiguous f32 CPU tensor, in place (no copy).
pub(crate) fn with_cpu_slice<R>(t: &Tensor, what: &str, f: impl FnOnce(&[f32]) -> Result<R>) -> Result<R> {
    let (storage, layout) = t.storage_and_layout();
    match &*storage {
        Storage::Cpu(s) => f(contiguous_slice::<f32>(s, layout, what)?),
        _ => bail!("{what}: the tensor is not on the CPU"),
    }
}
