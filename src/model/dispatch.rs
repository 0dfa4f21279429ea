//! Which implementation an op takes: a CPU kernel (a custom op working on host slices, fast on the CPU and
//! nowhere else) or its device-generic twin (a composition of candle ops, or a [`custom_grad`] pass-through whose
//! forward and backward are candle ops), the one a CUDA tensor takes.
//!
//! `NODRIFT3R_GENERIC_OPS=1` makes the CPU take the generic twins everywhere, so the code a GPU runs is exercised
//! on machines without one. The mode announces itself once on stderr; in it a CPU kernel that is still reached is an
//! error naming that kernel. Every dispatch of either kind is counted per op name, so a test can show which paths a
//! step took.
//!
//! [`custom_grad`]: super::custom_grad

use std::collections::BTreeMap;
use std::sync::{Mutex, OnceLock};

use candle_core::Device;

/// The environment variable that switches the generic-path mode on (`1`).
pub const GENERIC_OPS_ENV: &str = "NODRIFT3R_GENERIC_OPS";

/// The two kinds of implementation an op dispatch can take.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub enum PathKind {
    /// A custom op that reads and writes host slices: CPU only.
    CpuKernel,
    /// A device-generic custom op (forward and backward made of candle ops).
    Generic,
}

static COUNTS: Mutex<BTreeMap<(PathKind, &'static str), u64>> = Mutex::new(BTreeMap::new());

/// Whether the generic-path mode is on (read once from `NODRIFT3R_GENERIC_OPS`; announced on stderr once).
pub fn generic_mode() -> bool {
    static MODE: OnceLock<bool> = OnceLock::new();
    *MODE.get_or_init(|| {
        let on = std::env::var(GENERIC_OPS_ENV).is_ok_and(|v| v == "1");
        if on {
            eprintln!(
                "nodrift3r: generic ops mode ({GENERIC_OPS_ENV}=1): the CPU takes the device-generic code paths a CUDA \
                 device takes; a CPU-only kernel is an error"
            );
        }
        on
    })
}

/// Whether tensors on `device` may take the CPU kernels: on the CPU, outside the generic-path mode.
pub fn cpu_kernels(device: &Device) -> bool {
    device.is_cpu() && !generic_mode()
}

/// Called by every CPU kernel as it runs: counts it, and refuses it in the generic-path mode.
pub fn enter_cpu_kernel(op: &'static str) -> candle_core::Result<()> {
    count(PathKind::CpuKernel, op);
    if generic_mode() {
        candle_core::bail!(
            "CPU-only op `{op}` ran in generic ops mode ({GENERIC_OPS_ENV}=1): a CUDA tensor would fail here"
        );
    }
    Ok(())
}

/// Called by every device-generic custom op as it runs.
pub fn enter_generic(op: &'static str) {
    count(PathKind::Generic, op);
}

fn count(kind: PathKind, op: &'static str) {
    *COUNTS.lock().unwrap_or_else(|e| e.into_inner()).entry((kind, op)).or_default() += 1;
}

/// Dispatches so far in this process, per (kind, op name).
pub fn dispatch_counts() -> BTreeMap<(PathKind, &'static str), u64> {
    COUNTS.lock().unwrap_or_else(|e| e.into_inner()).clone()
}

/// The dispatches of `kind` so far, per op name.
pub fn counts_of(kind: PathKind) -> BTreeMap<&'static str, u64> {
    dispatch_counts().into_iter().filter(|((k, _), _)| *k == kind).map(|((_, op), n)| (op, n)).collect()
}

/// One line per op for logs: `generic recomputed-attention 12; cpu-kernel f32-linear 40`.
pub fn summary() -> String {
    let parts: Vec<String> = dispatch_counts()
        .iter()
        .map(|((k, op), n)| format!("{} {op} {n}", if *k == PathKind::CpuKernel { "cpu-kernel" } else { "generic" }))
        .collect();
    if parts.is_empty() {
        "no custom op dispatched".into()
    } else {
        parts.join("; ")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A CPU kernel is counted, and refused with its name exactly when the generic-path mode is on.
    #[test]
    fn cpu_kernels_are_counted_and_refused_in_generic_mode() {
        let before = counts_of(PathKind::CpuKernel).get("test-kernel").copied().unwrap_or(0);
        let entered = enter_cpu_kernel("test-kernel");
        assert_eq!(counts_of(PathKind::CpuKernel)["test-kernel"], before + 1);
        if generic_mode() {
            let e = entered.unwrap_err().to_string();
            assert!(e.contains("`test-kernel`") && e.contains(GENERIC_OPS_ENV), "{e}");
            assert!(!cpu_kernels(&Device::Cpu));
        } else {
            assert!(entered.is_ok());
            assert!(cpu_kernels(&Device::Cpu));
        }
        assert!(summary().contains("cpu-kernel test-kernel"), "{}", summary());
    }
}
