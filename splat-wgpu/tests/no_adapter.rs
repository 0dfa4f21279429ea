//! Without any adapter the renderer must fail with an error that says what to install. wgpu reads
//! WGPU_BACKEND, so restricting it to a backend this platform lacks leaves no adapter (own test binary:
//! the variable is process-wide).
#[test]
fn missing_adapter_error_names_the_driver_to_install() {
    let backend = if cfg!(target_os = "macos") { "dx12" } else { "metal" };
    std::env::set_var("WGPU_BACKEND", backend);
    let err = splat_wgpu::Renderer::new().err().expect("no adapter should be found").to_string();
    assert!(err.contains("mesa-vulkan-drivers") && err.contains("cpu"), "{err}");
}
