//! The whole network (`DepthAnything3Net` and `NestedDepthAnything3Net`): backbone, main head, camera
//! decoder / ray-pose solver, camera encoder for conditioning, Gaussian head, and the post-processing
//! that the reference applies inside `forward` (mono sky filling, nested metric scaling).

use anyhow::{bail, Context, Result};
use candle_core::{DType, Tensor};
use candle_nn::VarBuilder;
use rand::{rngs::StdRng, SeedableRng};

use super::backbone::Backbone;
use super::camera::{decode_pose_encoding, encode_cameras, CameraDec, CameraEnc};
use super::dpt::{mono_sky_fill, nested_combine, DptConfig, DualDpt, Dpt, GsDpt, GsDptOutput};
use super::gs_adapter::{GaussianAdapter, GaussianAdapterConfig, Gaussians};
use super::ref_view::RefViewStrategy;
use super::rgc::{kept_head_gaussians, rgc_gaussians, ViewFrames};
use super::{Recorder, Trace};
use crate::config::{HeadConfig, HeadKind, ModelConfig, NetConfig};
use crate::geometry::ray_pose::ray_pose_cameras;
use crate::geometry::sampler::SeededSampler;
use crate::geometry::umeyama::gs_pose_scale;

/// The camera encoder of every release: 16 heads, 4 trunk blocks.
const CAM_ENC_HEADS: usize = 16;
const CAM_ENC_DEPTH: usize = 4;

pub use super::camera::Camera;

#[derive(Debug, Clone)]
pub struct NetOptions {
    pub strategy: RefViewStrategy,
    pub use_ray_pose: bool,
    pub infer_gs: bool,
    /// seeds the RANSAC sampler and the quantile subsampling
    pub seed: u64,
}

impl Default for NetOptions {
    fn default() -> Self {
        Self { strategy: RefViewStrategy::SaddleBalanced, use_ray_pose: false, infer_gs: false, seed: 0 }
    }
}

#[derive(Debug, Clone)]
pub struct NetOutput {
    /// [S, H, W]
    pub depth: Tensor,
    /// [S, H, W] (ones for DPT models, which predict no confidence)
    pub depth_conf: Tensor,
    /// [S, h, w, 6] and [S, h, w] (DualDPT models)
    pub ray: Option<Tensor>,
    pub ray_conf: Option<Tensor>,
    /// [S, H, W] (DPT models)
    pub sky: Option<Tensor>,
    /// [S, 9] camera-decoder output
    pub pose_enc: Option<Tensor>,
    /// w2c and pixel K per view
    pub cameras: Option<Vec<Camera>>,
    pub reference_view: usize,
    pub gaussians_raw: Option<GsDptOutput>,
    /// world-space Gaussians lifted from the depth and the predicted cameras (`infer_gs`)
    pub gaussians: Option<Gaussians>,
    /// metric scale applied by the nested model
    pub scale_factor: Option<f64>,
    /// wall time per stage, in execution order
    pub timings: Vec<(&'static str, std::time::Duration)>,
}

enum MainHead {
    Dual(DualDpt),
    Single(Dpt),
}

pub struct Da3Net {
    cfg: NetConfig,
    backbone: Backbone,
    head: MainHead,
    cam_dec: Option<CameraDec>,
    cam_enc: Option<CameraEnc>,
    gs_head: Option<GsDpt>,
    gs_adapter: Option<GaussianAdapter>,
}

pub(crate) fn dpt_config(h: &HeadConfig, patch_size: usize) -> DptConfig {
    DptConfig { patch_size, ..DptConfig::new(h.dim_in, h.features, h.out_channels, h.output_dim) }
}

impl Da3Net {
    /// `vb` at the net's prefix (`model` or `model.da3` / `model.da3_metric`).
    pub fn new(vb: VarBuilder, cfg: &NetConfig) -> Result<Self> {
        let p = cfg.backbone.patch_size;
        let backbone = Backbone::new(vb.pp("backbone.pretrained"), &cfg.backbone).context("building the backbone")?;
        let head = match cfg.head.kind {
            HeadKind::DualDpt => MainHead::Dual(DualDpt::new(vb.pp("head"), &dpt_config(&cfg.head, p))?),
            HeadKind::Dpt => MainHead::Single(Dpt::new(vb.pp("head"), &dpt_config(&cfg.head, p))?),
            HeadKind::GsDpt => bail!("a GSDPT cannot be the main head"),
        };
        let cam_dec = cfg.cam_dec.map(|d| CameraDec::new(vb.pp("cam_dec"), d)).transpose()?;
        let cam_enc =
            cfg.cam_enc.map(|d| CameraEnc::new(vb.pp("cam_enc"), d, CAM_ENC_HEADS, CAM_ENC_DEPTH)).transpose()?;
        let gs_head = cfg.gs_head.as_ref().map(|h| GsDpt::new(vb.pp("gs_head"), &dpt_config(h, p))).transpose()?;
        if cfg.rgc.is_some() && !matches!(head, MainHead::Dual(_)) {
            bail!("an RGC model needs a DualDPT main head (depth + ray map)");
        }
        let gs_adapter = match &cfg.gs_adapter {
            Some(a) if a.pred_color => bail!("gs_adapter.pred_color = true is not supported (no release uses it)"),
            Some(a) => Some(GaussianAdapter::new(GaussianAdapterConfig {
                sh_degree: a.sh_degree,
                pred_offset_xy: a.pred_offset_xy,
                pred_offset_depth: a.pred_offset_depth,
                scale_min: a.scale_min,
                scale_max: a.scale_max,
            })?),
            None => None,
        };
        Ok(Self { cfg: cfg.clone(), backbone, head, cam_dec, cam_enc, gs_head, gs_adapter })
    }

    pub fn config(&self) -> &NetConfig {
        &self.cfg
    }

    pub fn has_cameras(&self) -> bool {
        self.cam_dec.is_some()
    }

    /// images: [S, 3, H, W] ImageNet-normalised. `condition`: normalised w2c + K per view.
    pub fn forward(
        &self,
        images: &Tensor,
        condition: Option<&[Camera]>,
        opts: &NetOptions,
        mut trace: Option<&mut Trace>,
    ) -> Result<NetOutput> {
        let (s, _, h, w) = images.dims4()?;
        let p = self.cfg.backbone.patch_size;
        if h % p != 0 || w % p != 0 || h == 0 || w == 0 {
            bail!("network input {h}x{w} is not a multiple of the patch size {p}");
        }
        let (ph, pw) = (h / p, w / p);
        let cam_token = match (condition, &self.cam_enc) {
            (Some(cams), Some(enc)) => {
                if cams.len() != s {
                    bail!("{} conditioning cameras for {s} views", cams.len());
                }
                let enc_in = encode_cameras(cams, h, w, images.device())?.to_dtype(images.dtype())?;
                let tok = enc.forward(&enc_in)?;
                trace.record("cond.cam_enc", &tok);
                Some(tok.squeeze(0)?)
            }
            (Some(_), None) => bail!("this model has no camera encoder, so it cannot be conditioned on cameras"),
            (None, _) => None,
        };
        let mut timings = Vec::new();
        let mut clock = std::time::Instant::now();
        let device = images.device().clone();
        let mut lap = |name: &'static str, timings: &mut Vec<_>| -> Result<()> {
            // CUDA kernels run asynchronously: wait for a stage's work so that its time is its own (no-op on the CPU)
            device.synchronize()?;
            timings.push((name, clock.elapsed()));
            clock = std::time::Instant::now();
            Ok(())
        };
        let bb = self.backbone.forward(images, cam_token.as_ref(), opts.strategy, trace.as_deref_mut())?;
        lap("backbone", &mut timings)?;
        let feats: Vec<Tensor> = bb.layers.iter().map(|l| l.patches.clone()).collect();

        let mut rng = StdRng::seed_from_u64(opts.seed);
        let mut out = match &self.head {
            MainHead::Dual(head) => {
                let o = head.forward(&feats, ph, pw, h, w)?;
                NetOutput {
                    depth: o.depth,
                    depth_conf: o.depth_conf,
                    ray: Some(o.ray),
                    ray_conf: Some(o.ray_conf),
                    sky: None,
                    pose_enc: None,
                    cameras: None,
                    reference_view: bb.reference_view,
                    gaussians_raw: None,
                    gaussians: None,
                    scale_factor: None,
                    timings: Vec::new(),
                }
            }
            MainHead::Single(head) => {
                let o = head.forward(&feats, ph, pw, h, w)?;
                trace.record("depth_before_sky_fill", &o.depth);
                let depth = mono_sky_fill(&o.depth, &o.sky, &mut rng)?;
                NetOutput {
                    depth_conf: depth.ones_like()?,
                    depth,
                    ray: None,
                    ray_conf: None,
                    sky: Some(o.sky),
                    pose_enc: None,
                    cameras: None,
                    reference_view: bb.reference_view,
                    gaussians_raw: None,
                    gaussians: None,
                    scale_factor: None,
                    timings: Vec::new(),
                }
            }
        };
        lap("head", &mut timings)?;

        if opts.use_ray_pose {
            let (Some(ray), Some(rc)) = (&out.ray, &out.ray_conf) else {
                bail!("--use-ray-pose needs a model with a ray head (any-view DA3 models)");
            };
            let (_, rh, rw, _) = ray.dims4()?;
            let ray_v = ray.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
            let rc_v = rc.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
            let mut sampler = SeededSampler::new(opts.seed);
            out.cameras = Some(ray_pose_cameras(&ray_v, &rc_v, s, rh, rw, h, w, &mut sampler)?);
        } else if let Some(dec) = &self.cam_dec {
            let last = bb.layers.last().expect("four output layers");
            let pose_enc = dec.forward(&last.camera_token.unsqueeze(0)?)?.squeeze(0)?;
            out.cameras = Some(decode_pose_encoding(&pose_enc, h, w)?);
            out.pose_enc = Some(pose_enc);
        }
        lap("pose", &mut timings)?;

        if opts.infer_gs {
            let gs = self.gs_head.as_ref().context("this model has no Gaussian head (DA3-GIANT and RGC models have one)")?;
            let raw = gs.forward(&feats, images, ph, pw, h, w)?;
            out.gaussians = Some(match (&self.cfg.rgc, &self.gs_adapter) {
                (Some(rgc), adapter) => {
                    let ray = out.ray.as_ref().context("RGC Gaussians need a ray head (DualDPT)")?;
                    if rgc.kept_head {
                        let adapter = adapter.as_ref().context("an RGC model with a kept Gaussian head needs its gs_adapter")?;
                        // the camera decoder's encodings when it ran (differentiable), else the ray-pose cameras
                        let frames = match &out.pose_enc {
                            Some(p) => ViewFrames::from_pose_encoding(p, h, w)?,
                            None => ViewFrames::from_cameras(
                                out.cameras.as_ref().context("a kept Gaussian head needs predicted cameras")?,
                                out.depth.dtype(),
                                out.depth.device(),
                            )?,
                        };
                        kept_head_gaussians(rgc, adapter.config(), &raw, ray, &out.depth, &frames)?
                    } else {
                        rgc_gaussians(rgc, &raw, ray, &out.depth, images)?
                    }
                }
                (None, Some(adapter)) => {
                    let cams = out.cameras.as_ref().context("the Gaussian head needs predicted cameras")?;
                    // With known cameras, the reference rescales the lifted Gaussians by the Sim(3) scale between
                    // the given and the predicted poses.
                    let pose_scale = condition.and_then(|c| {
                        let given: Vec<_> = c.iter().map(|(e, _)| *e).collect();
                        let predicted: Vec<_> = cams.iter().map(|(e, _)| *e).collect();
                        gs_pose_scale(&given, &predicted)
                    });
                    let scales = pose_scale.map(|s| vec![s]);
                    adapter.forward(cams, &out.depth, &raw.raw_gs, &raw.raw_gs_conf, 1, scales.as_deref())?
                }
                (None, None) => bail!("this model's Gaussian head has no adapter"),
            });
            out.gaussians_raw = Some(raw);
            lap("gaussian head", &mut timings)?;
        }
        out.timings = timings;
        Ok(out)
    }
}

/// A loaded DA3 model: one net, or the nested any-view + metric pair.
pub enum Da3Model {
    Single(Da3Net),
    Nested { anyview: Da3Net, metric: Da3Net },
}

impl Da3Model {
    /// `vb` at the file root (keys start with `model.`).
    pub fn new(vb: VarBuilder, cfg: &ModelConfig) -> Result<Self> {
        Ok(match cfg {
            ModelConfig::Single(n) => Da3Model::Single(Da3Net::new(vb.pp("model"), n)?),
            ModelConfig::Nested { anyview, metric } => Da3Model::Nested {
                anyview: Da3Net::new(vb.pp("model.da3"), anyview)?,
                metric: Da3Net::new(vb.pp("model.da3_metric"), metric)?,
            },
        })
    }

    /// Loads a model folder or HF repo id strictly: every tensor present, shaped as the architecture
    /// of its config.json needs, and used.
    pub fn load(spec: &str, device: &candle_core::Device) -> Result<Self> {
        let files = crate::weights::resolve_model(spec)?;
        let cfg = files.model_config()?;
        let loader = crate::weights::StrictLoader::new(&files.weights, DType::F32, device)?;
        let model = Self::new(loader.vb.clone(), &cfg).with_context(|| {
            format!("{} does not match the architecture in {}", files.weights.display(), files.config.display())
        })?;
        loader.finish()?;
        Ok(model)
    }

    pub fn main_net(&self) -> &Da3Net {
        match self {
            Da3Model::Single(n) => n,
            Da3Model::Nested { anyview, .. } => anyview,
        }
    }

    pub fn is_metric(&self) -> bool {
        matches!(self, Da3Model::Nested { .. })
    }

    pub fn forward(
        &self,
        images: &Tensor,
        condition: Option<&[Camera]>,
        opts: &NetOptions,
        mut trace: Option<&mut Trace>,
    ) -> Result<NetOutput> {
        match self {
            Da3Model::Single(n) => n.forward(images, condition, opts, trace),
            Da3Model::Nested { anyview, metric } => {
                let mut out = anyview.forward(images, condition, opts, trace.as_deref_mut())?;
                let metric_opts = NetOptions { use_ray_pose: false, infer_gs: false, ..opts.clone() };
                let m = metric.forward(images, None, &metric_opts, None)?;
                let sky = m.sky.as_ref().context("the metric branch of a nested model must predict sky")?;
                trace.record("metric.depth", &m.depth);
                trace.record("metric.sky", sky);
                let cams = out.cameras.as_mut().context("the any-view branch of a nested model must predict cameras")?;
                let focals: Vec<(f32, f32)> = cams.iter().map(|(_, k)| (k[(0, 0)] as f32, k[(1, 1)] as f32)).collect();
                let mut rng = StdRng::seed_from_u64(opts.seed.wrapping_add(1));
                let c = nested_combine(&out.depth, &out.depth_conf, &m.depth, sky, &focals, &mut rng)?;
                for (e, _) in cams.iter_mut() {
                    for r in 0..3 {
                        e[(r, 3)] *= c.scale_factor as f64;
                    }
                }
                out.depth = c.depth;
                out.depth_conf = c.depth_conf;
                out.sky = m.sky;
                out.scale_factor = Some(c.scale_factor as f64);
                out.timings.extend(m.timings.iter().map(|(n, d)| (metric_stage_name(n), *d)));
                Ok(out)
            }
        }
    }
}

fn metric_stage_name(stage: &str) -> &'static str {
    match stage {
        "backbone" => "metric backbone",
        "head" => "metric head",
        _ => "metric other",
    }
}
