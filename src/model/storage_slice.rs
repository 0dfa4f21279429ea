//! The data of a custom op's CPU storage argument, in place: the one accessor every CPU kernel of the model uses.

use candle_core::{bail, CpuStorage, Layout, Result, WithDType};

/// The contiguous data of a CPU storage argument of a custom op.
pub(crate) fn contiguous_slice<'a, T: WithDType>(s: &'a CpuStorage, l: &Layout, what: &str) -> Result<&'a [T]> {
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&T::cpu_storage_as_slice(s)?[a..b]),
        None => bail!("{what}: input is not contiguous"),
    }
}
