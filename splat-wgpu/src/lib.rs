//! splat-wgpu: tile-based Gaussian rasterizer (filled by issue 3).
