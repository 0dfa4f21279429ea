@group(0) @binding(6) var<storage, read_write> grad2d: array<atomic<f32>>;
fn add_grad(i: u32, v: f32) { atomicAdd(&grad2d[i], v); }
