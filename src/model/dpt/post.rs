//! Post-processing the reference applies inside `forward`: mono sky filling (spec b.4 step 4) and the nested metric
//! combination (spec f.3).
//!
//! Both stay on the graph: masks and thresholds are decided on the host (they are discrete), every value the output
//! carries (depths, the fill depth, the least-squares scale) is computed with tensor ops from the inputs, so a loss
//! on the filled depth reaches the head.

use anyhow::{ensure, Context};
use candle_core::{DType, Tensor};

use crate::geometry::quantile::quantile_position;

/// Threshold below which a sky score counts as non-sky.
pub const NON_SKY_THRESHOLD: f32 = 0.3;
/// Above this many values the reference quantiles run on a random subsample of this size.
pub const QUANTILE_MAX_SAMPLES: usize = 100_000;
/// Upper bound of the nested model's sky depth.
pub const NESTED_SKY_DEPTH: f32 = 200.0;

fn host_vec(t: &Tensor) -> anyhow::Result<Vec<f32>> {
    Ok(t.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?)
}

/// `torch.quantile` of `flat[candidates]` as a scalar tensor gathered from `flat` (so it keeps its gradient). Above
/// `QUANTILE_MAX_SAMPLES` candidates the reference draws a subsample (torch RNG); here it comes from `rng` (uniform
/// indices with replacement, as `torch.randint` does), so only small inputs reproduce the reference exactly.
fn tensor_quantile<R: rand::Rng>(flat: &Tensor, host: &[f32], candidates: &[usize], q: f64, rng: &mut R) -> anyhow::Result<Tensor> {
    let picked: Vec<usize> = if candidates.len() > QUANTILE_MAX_SAMPLES {
        (0..QUANTILE_MAX_SAMPLES).map(|_| candidates[rng.random_range(0..candidates.len())]).collect()
    } else {
        candidates.to_vec()
    };
    let values: Vec<f32> = picked.iter().map(|&i| host[i]).collect();
    let (lo, hi, frac) = quantile_position(&values, q)?;
    let idx = Tensor::new(&[picked[lo] as u32, picked[hi] as u32], flat.device())?;
    let pair = flat.index_select(&idx, 0)?;
    let (v_lo, v_hi) = (pair.narrow(0, 0, 1)?, pair.narrow(0, 1, 1)?);
    Ok((&v_lo + ((v_hi - &v_lo)? * frac)?)?.squeeze(0)?)
}

fn mask_tensor(mask: &[bool], like: &Tensor) -> anyhow::Result<Tensor> {
    let m: Vec<u8> = mask.iter().map(|&b| b as u8).collect();
    Ok(Tensor::from_vec(m, like.dims(), like.device())?)
}

/// Mono sky filling: with ns = sky < 0.3, if there are more than 10 non-sky and more than 10 sky pixels, every sky
/// pixel's depth becomes the 0.99 quantile of the non-sky depths (over all views together). `depth` and `sky` have the
/// same shape; returns the filled depth (unchanged when either count is ≤ 10).
pub fn mono_sky_fill<R: rand::Rng>(depth: &Tensor, sky: &Tensor, rng: &mut R) -> anyhow::Result<Tensor> {
    ensure!(depth.dims() == sky.dims(), "sky fill: depth {:?} and sky {:?} differ in shape", depth.dims(), sky.dims());
    let d = host_vec(depth)?;
    let non_sky: Vec<bool> = host_vec(sky)?.iter().map(|&s| s < NON_SKY_THRESHOLD).collect();
    let candidates: Vec<usize> = (0..d.len()).filter(|&i| non_sky[i]).collect();
    if candidates.len() <= 10 || d.len() - candidates.len() <= 10 {
        return Ok(depth.clone());
    }
    let max_depth = tensor_quantile(&depth.flatten_all()?, &d, &candidates, 0.99, rng)?;
    Ok(mask_tensor(&non_sky, depth)?.where_cond(depth, &max_depth.broadcast_as(depth.dims())?)?)
}

/// Result of `nested_combine`.
#[derive(Clone, Debug)]
pub struct NestedCombined {
    /// Metric depth [N, H, W]: the any-view depth × scale, sky filled.
    pub depth: Tensor,
    /// [N, H, W], sky pixels set to 1.
    pub depth_conf: Tensor,
    /// The least-squares scale applied to the any-view depth and to the translations (a scalar tensor on the graph).
    pub scale: Tensor,
    /// The same scale on the host.
    pub scale_factor: f32,
}

/// The nested combination of spec f.3 (steps 3-6) for N views. `depth`, `depth_conf`: the any-view outputs [N,H,W];
/// `metric_depth`, `metric_sky`: the metric head outputs [N,H,W] *after* its own mono sky filling; `focals`: the
/// any-view predicted (fx, fy) per view in pixels. The caller multiplies the extrinsic translations by the scale.
pub fn nested_combine<R: rand::Rng>(
    depth: &Tensor,
    depth_conf: &Tensor,
    metric_depth: &Tensor,
    metric_sky: &Tensor,
    focals: &[(f32, f32)],
    rng: &mut R,
) -> anyhow::Result<NestedCombined> {
    let (n, _, _) = depth.dims3().context("nested: depth must be [N, H, W]")?;
    for (name, t) in [("depth_conf", depth_conf), ("metric depth", metric_depth), ("metric sky", metric_sky)] {
        ensure!(t.dims() == depth.dims(), "nested: {name} has shape {:?}, depth has {:?}", t.dims(), depth.dims());
    }
    ensure!(focals.len() == n, "nested: {} focal pairs for {n} views", focals.len());
    let dev = depth.device();
    // Step 3: metric depth in metres, using the any-view focal length (f32 as in the reference).
    let focal_factor: Vec<f32> = focals.iter().map(|&(fx, fy)| (fx + fy) / 2.0 / 300.0).collect();
    let metric = metric_depth.broadcast_mul(&Tensor::from_vec(focal_factor, (n, 1, 1), dev)?.to_dtype(metric_depth.dtype())?)?;
    let (d, conf, m) = (host_vec(depth)?, host_vec(depth_conf)?, host_vec(&metric)?);
    let non_sky: Vec<bool> = host_vec(metric_sky)?.iter().map(|&s| s < NON_SKY_THRESHOLD).collect();
    let candidates: Vec<usize> = (0..d.len()).filter(|&i| non_sky[i]).collect();
    ensure!(candidates.len() > 10, "nested: only {} non-sky pixels, need more than 10 for the scale alignment", candidates.len());
    // Step 4: median confidence over non-sky pixels (a threshold: host), then the least-squares scale over the
    // alignment mask, accumulated in f64 as the reference's float64 sums.
    let c_med = host_vec(&tensor_quantile(&depth_conf.flatten_all()?, &conf, &candidates, 0.5, rng)?.unsqueeze(0)?)?[0];
    let align: Vec<bool> = (0..d.len()).map(|i| conf[i] >= c_med && non_sky[i] && m[i] > 1e-2 && d[i] > 1e-3).collect();
    let align = mask_tensor(&align, depth)?.to_dtype(DType::F64)?;
    let (d64, m64) = (depth.to_dtype(DType::F64)?, metric.to_dtype(DType::F64)?);
    let num = (&align * &m64)?.mul(&d64)?.sum_all()?;
    let den = (&align * &d64)?.mul(&d64)?.sum_all()?.maximum(1e-12)?;
    let scale = (num / den)?.to_dtype(depth.dtype())?;
    let scale_factor = scale.to_dtype(DType::F32)?.to_scalar::<f32>()?;
    // Steps 5-6: scale, then fill the sky with min(q99(non-sky depth), 200) and confidence 1.
    let scaled = depth.broadcast_mul(&scale)?;
    let host_scaled: Vec<f32> = d.iter().map(|&x| x * scale_factor).collect();
    let q99 = tensor_quantile(&scaled.flatten_all()?, &host_scaled, &candidates, 0.99, rng)?;
    let sky_depth = q99.minimum(NESTED_SKY_DEPTH as f64)?;
    let ns = mask_tensor(&non_sky, depth)?;
    Ok(NestedCombined {
        depth: ns.where_cond(&scaled, &sky_depth.broadcast_as(depth.dims())?)?,
        depth_conf: ns.where_cond(depth_conf, &depth_conf.ones_like()?)?,
        scale,
        scale_factor,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};
    use rand::SeedableRng;

    fn grad_of(loss: &Tensor, v: &Var) -> Vec<f64> {
        loss.backward().unwrap().get(v.as_tensor()).expect("the gradient was lost").flatten_all().unwrap().to_vec1::<f64>().unwrap()
    }

    /// The filled depth keeps the gradient of every non-sky pixel and routes the sky pixels' gradient to the
    /// order statistics their fill value interpolates.
    #[test]
    fn sky_fill_keeps_its_gradient() {
        let dev = Device::Cpu;
        let n = 40;
        let depth: Vec<f64> = (0..n).map(|i| 1.0 + i as f64 * 0.1).collect();
        let sky: Vec<f64> = (0..n).map(|i| if i % 2 == 0 { 0.9 } else { 0.1 }).collect();
        let d = Var::from_tensor(&Tensor::from_vec(depth, (1, 4, 10), &dev).unwrap()).unwrap();
        let s = Tensor::from_vec(sky, (1, 4, 10), &dev).unwrap();
        let mut rng = rand::rngs::StdRng::seed_from_u64(0);
        let filled = mono_sky_fill(d.as_tensor(), &s, &mut rng).unwrap();
        let g = grad_of(&filled.sum_all().unwrap(), &d);
        // non-sky (odd) pixels pass their own gradient 1; the 20 sky pixels share the q99 of the 20 non-sky depths:
        // rank 0.99·19 = 18.81 between the 19th (index 37) and 20th (index 39) non-sky values
        assert!((1..n).step_by(2).filter(|&i| i < 37).all(|i| g[i] == 1.0));
        assert!((g[37] - (1.0 + 20.0 * 0.19)).abs() < 1e-9 && (g[39] - (1.0 + 20.0 * 0.81)).abs() < 1e-9, "{:?}", &g[36..]);
        assert!((0..n).step_by(2).all(|i| g[i] == 0.0), "sky depths are replaced");
    }

    #[test]
    fn nested_combination_keeps_its_gradient() {
        let dev = Device::Cpu;
        let (h, w) = (4, 8);
        let depth: Vec<f64> = (0..h * w).map(|i| 1.0 + (i % 7) as f64 * 0.2).collect();
        let metric: Vec<f64> = depth.iter().map(|d| 3.0 * d + 0.05).collect();
        let sky: Vec<f64> = (0..h * w).map(|i| if i < 6 { 0.8 } else { 0.0 }).collect();
        let t = |v: Vec<f64>| Tensor::from_vec(v, (1, h, w), &dev).unwrap();
        let d = Var::from_tensor(&t(depth)).unwrap();
        let m = Var::from_tensor(&t(metric)).unwrap();
        let conf = t(vec![2.0; h * w]);
        let mut rng = rand::rngs::StdRng::seed_from_u64(0);
        let c = nested_combine(d.as_tensor(), &conf, m.as_tensor(), &t(sky), &[(300.0, 300.0)], &mut rng).unwrap();
        assert!((c.scale_factor - 3.0).abs() < 0.1);
        let loss = c.depth.sum_all().unwrap();
        assert!(grad_of(&loss, &d).iter().any(|&g| g != 0.0), "any-view depth");
        assert!(grad_of(&loss, &m).iter().any(|&g| g != 0.0), "metric depth reaches the output through the scale");
    }
}
