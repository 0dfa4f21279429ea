//! `--dtype bf16` against f32 on the parity fixtures (issue 9): every fixture network run with bf16 products (MKL's
//! `cblas_gemm_bf16bf16f32`; emulated where the CPU lacks AMX-BF16 / AVX512-BF16) and with f32 products, on the
//! reference trace's input. Only in MKL builds (`cargo test --release --features mkl --test bf16`): without MKL
//! there is no bf16 path to test. Its own test binary, since the precision is process-wide.
#![cfg(feature = "mkl")]

mod common;

use nodrift3r::bench::PrecisionGap;
use nodrift3r::model::blas::{set_precision, Precision};
use nodrift3r::model::net::{Da3Model, NetOptions};

#[test]
fn bf16_products_stay_close_to_f32_on_the_fixtures() {
    // before any other thread exists: lets MKL emulate bf16 on CPUs without it (accuracy, not speed)
    std::env::set_var("NODRIFT3R_BF16_EMULATED", "1");
    for variant in ["anyview", "swiglu", "metric", "nested"] {
        let dir = common::fixture_dir(&format!("da3/{variant}"));
        let model = Da3Model::load(dir.to_str().unwrap(), &candle_core::Device::Cpu).unwrap_or_else(|e| panic!("{variant}: {e:#}"));
        let trace = common::Trace::load(&format!("da3/{variant}/trace.safetensors")).unwrap();
        let images = trace.get("input.images").unwrap().squeeze(0).unwrap();
        set_precision(Precision::F32).unwrap();
        let full = model.forward(&images, None, &NetOptions::default(), None).unwrap();
        set_precision(Precision::Bf16).unwrap();
        let low = model.forward(&images, None, &NetOptions::default(), None);
        set_precision(Precision::F32).unwrap();
        let gap = PrecisionGap::between(&low.unwrap(), &full).unwrap();
        eprintln!("{variant}: bf16 vs f32: {gap}");
        // bf16 keeps 8 bits of mantissa (relative rounding 2^-9 = 2e-3 per operand), accumulation stays f32. Measured
        // (emulated, December 2026): depth median 2.3-3.4e-3, p99 1.1-1.5e-2, rays <= 0.034 deg, cameras <= 1.28 deg
        // and 6.3e-3 in translation; the bounds leave about 2x
        assert!(gap.depth_median < 6e-3 && gap.depth_p99 < 4e-2, "{variant}: depth {gap}");
        assert!(gap.ray_max_deg.is_none_or(|d| d < 0.5), "{variant}: rays {gap}");
        assert!(gap.rotation_max_deg.is_none_or(|d| d < 3.0), "{variant}: cameras {gap}");
        assert!(gap.translation_max.is_none_or(|t| t < 2e-2), "{variant}: cameras {gap}");
        assert_ne!(gap.depth_median, 0.0, "{variant}: the bf16 run is the f32 run");
    }
}
