//! Long sequences in chunks: stitching measured against exact truth (the ground truth replayed behind the network's
//! interface), resuming, and the network path end to end.

mod common;

use std::cell::Cell;
use std::path::Path;

use nalgebra::Matrix4;
use nodrift3r::data::dataset::load_dataset;
use nodrift3r::data::synthetic::{generate, CameraPath, SyntheticSpec};
use nodrift3r::data::Frame;
use nodrift3r::model::dinov2::{resolve_dinov2, Dinov2};
use nodrift3r::prediction::Prediction;
use nodrift3r::stream::bench::{bench_stream, trajectory_errors, StreamBenchOptions};
use nodrift3r::stream::descriptors::Dinov2Descriptors;
use nodrift3r::stream::plan::ChunkShape;
use nodrift3r::stream::retrieval::Descriptor;
use nodrift3r::stream::source::{ChunkSource, ReplayChunks, ReplayFaults};
use nodrift3r::stream::stitch::{stream, StreamOptions};

use common::cli::{bin, stderr, temp_dir, tiny_model};

/// A `frames`-frame room scene at 48x36 on `path`.
fn scene(dir: &Path, frames: usize, path: CameraPath) -> Vec<Frame> {
    let spec = SyntheticSpec {
        frames,
        width: 48,
        height: 36,
        path,
        fov_deg: 70.0,
        texture: common::fixture_dir("examples/view_0.jpg"),
        resolution: 40,
        seed: 5,
    };
    let out = dir.join("scene");
    generate(&spec, &out).unwrap();
    load_dataset(&[out]).unwrap().remove(0).frames
}

fn replay(frames: Vec<Frame>, faults: ReplayFaults) -> ReplayChunks {
    ReplayChunks { frames, faults, seed: 7 }
}

/// Counts the source's predictions (to see what a resume recomputes).
struct Counting<'a> {
    inner: &'a ReplayChunks,
    calls: Cell<usize>,
}

impl ChunkSource for Counting<'_> {
    fn id(&self) -> String {
        self.inner.id()
    }
    fn predict(&self, frames: &[usize]) -> anyhow::Result<Prediction> {
        self.calls.set(self.calls.get() + 1);
        self.inner.predict(frames)
    }
    fn frames(&self) -> usize {
        self.inner.frames()
    }
    fn image(&self, frame: usize) -> &Path {
        self.inner.image(frame)
    }
}

fn names(frames: &[Frame]) -> Vec<String> {
    frames.iter().map(|f| f.name.clone()).collect()
}

fn inputs(frames: &[Frame]) -> serde_json::Value {
    serde_json::json!(frames.iter().map(|f| f.image.display().to_string()).collect::<Vec<_>>())
}

fn truth(frames: &[Frame]) -> Vec<Matrix4<f64>> {
    frames.iter().map(|f| f.w2c).collect()
}

fn no_progress() -> impl FnMut(&str, usize, usize) {
    |_: &str, _: usize, _: usize| {}
}

/// Without drift, the stitched trajectory is the truth up to the cameras' noise: every chunk's random similarity
/// frame is undone by the alignments, and neighbouring chunks agree on the frames they share.
#[test]
fn without_drift_the_stitched_trajectory_recovers_the_truth_within_the_noise() {
    let dir = temp_dir("stream-exact");
    let frames = scene(&dir, 90, CameraPath::Forward);
    let opts = StreamOptions { shape: ChunkShape { chunk: 20, overlap: 8 }, loops: None, ..Default::default() };
    let id = serde_json::json!({"test": 1});

    // exact truth: every chunk in its own random Sim(3), nothing else
    let exact = replay(frames.clone(), ReplayFaults::default());
    let r = stream(&exact, &names(&frames), &dir.join("work-exact"), inputs(&frames), id.clone(), &opts, None, &mut no_progress()).unwrap();
    assert_eq!(r.chunks.len(), 7);
    assert!(r.links.iter().all(|l| l.method == "points"), "{:?}", r.links);
    // the chunk frames differ by scales in 0.5..2, so the links are far from the identity...
    assert!(r.links.iter().any(|l| (l.scale - 1.0).abs() > 0.1));
    let e = trajectory_errors(&r.world_w2c(&r.chained), &truth(&frames)).unwrap();
    // ...and yet the trajectory is the truth to float precision
    assert!(e.ate < 1e-6 && e.rpe_rot_deg < 1e-5 && e.auc30 > 0.999, "{e:?}");

    // with noise of 0.2° and 0.005 units per camera the error stays at the noise's level
    let noisy = replay(frames.clone(), ReplayFaults { noise_deg: 0.2, noise_trans: 0.005, drift_deg: 0.0 });
    let r = stream(&noisy, &names(&frames), &dir.join("work-noisy"), inputs(&frames), id, &opts, None, &mut no_progress()).unwrap();
    let e = trajectory_errors(&r.world_w2c(&r.chained), &truth(&frames)).unwrap();
    // the points of a noisy camera are displaced with it, so each link sees the shared frames' mean error:
    // sqrt(overlap) times less than one camera's; 7 links chained stay well under 2x the per-camera error
    assert!(e.ate < 0.03 && e.rpe_rot_deg < 0.6, "{e:?}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// A rerun resumes from the finished chunks (no chunk is predicted again) and a run with other options is refused
/// with the difference.
#[test]
fn a_rerun_resumes_from_the_finished_chunks_and_another_run_is_refused() {
    let dir = temp_dir("stream-resume");
    let frames = scene(&dir, 40, CameraPath::Forward);
    let inner = replay(frames.clone(), ReplayFaults { noise_deg: 0.1, noise_trans: 0.0, drift_deg: 0.1 });
    let source = Counting { inner: &inner, calls: Cell::new(0) };
    let opts = StreamOptions { shape: ChunkShape { chunk: 12, overlap: 4 }, loops: None, ..Default::default() };
    let work = dir.join("work");
    let id = serde_json::json!({"chunk": 12});
    let first = stream(&source, &names(&frames), &work, inputs(&frames), id.clone(), &opts, None, &mut no_progress()).unwrap();
    assert_eq!(source.calls.get(), first.chunks.len());
    // a chunk file lost (as after a kill while it was being written) is the only one recomputed
    std::fs::remove_file(work.join("chunk_0002.safetensors")).unwrap();
    let again = stream(&source, &names(&frames), &work, inputs(&frames), id, &opts, None, &mut no_progress()).unwrap();
    assert_eq!(source.calls.get(), first.chunks.len() + 1);
    assert_eq!(again.world_w2c(&again.chained), first.world_w2c(&first.chained));

    let other = StreamOptions { shape: ChunkShape { chunk: 10, overlap: 4 }, ..opts.clone() };
    let err = stream(&source, &names(&frames), &work, inputs(&frames), serde_json::json!({"chunk": 10}), &other, None, &mut no_progress()).unwrap_err();
    let msg = format!("{err:#}");
    assert!(msg.contains("belongs to another run") && msg.contains("remove"), "{msg}");
    let _ = std::fs::remove_dir_all(&dir);
}

fn dinov2_descriptors(kind: Descriptor) -> Dinov2Descriptors {
    let files = resolve_dinov2(None).expect("DINOv2-S weights: run scripts/fetch_dinov2_weights.sh");
    Dinov2Descriptors { model: Dinov2::from_hf(&files, &candle_core::Device::Cpu).unwrap(), kind }
}

/// With a slow drift inside every chunk, chaining accumulates it; loop closure on a path that returns to its start
/// (retrieval on real DINOv2-S descriptors, loop chunks, the Sim(3) pose graph) cuts the ATE by at least 2x.
#[test]
fn with_drift_loop_closure_cuts_the_trajectory_error() {
    let dir = temp_dir("stream-loops");
    let frames = scene(&dir, 240, CameraPath::Loop);
    let source = replay(frames.clone(), ReplayFaults { noise_deg: 0.05, noise_trans: 0.0, drift_deg: 0.15 });
    let opts = StreamBenchOptions {
        faults: source.faults,
        shape: ChunkShape { chunk: 24, overlap: 8 },
        seed: 7,
        single_pass_max: 1000,
        loop_closure: true,
        plot: dir.join("trajectory.png"),
    };
    let d = dinov2_descriptors(Descriptor::default());
    let b = bench_stream(&source, &dir.join("work"), &opts, Some(&d)).unwrap();
    println!("{}", b.table());
    assert!(b.loops_accepted >= 1, "no loop accepted ({} found)", b.loops_found);
    // retrieval on the real descriptors (GeM, centred): the mid-way revisit and the closure, at most one false match
    let truths = b.loops.iter().filter(|l| is_true_revisit(&frames[l.frames.0], &frames[l.frames.1])).count();
    println!("loops {:?}: {truths} true revisits", b.loops.iter().map(|l| l.frames).collect::<Vec<_>>());
    assert!(truths >= 2 && b.loops.len() <= truths + 1, "{truths} true revisits among {} loops", b.loops.len());
    let closed = b.loop_closed.unwrap();
    assert!(closed.ate * 2.0 < b.chunked.ate, "loop-closed ATE {} against chunked {}", closed.ate, b.chunked.ate);
    assert!(dir.join("trajectory.png").is_file());
    let _ = std::fs::remove_dir_all(&dir);
}

/// The network path itself: a video through `reconstruct --chunk` with the tiny model, end to end, killed and
/// resumed, and the outputs of the resumed run equal to those of a run that was never interrupted.
#[test]
fn a_video_streams_through_the_network_and_a_killed_run_resumes_to_the_same_outputs() {
    let dir = temp_dir("stream-video");
    let frames_dir = dir.join("frames");
    std::fs::create_dir_all(&frames_dir).unwrap();
    let frames = scene(&dir, 600, CameraPath::Loop);
    for (i, f) in frames.iter().enumerate() {
        std::fs::copy(&f.image, frames_dir.join(format!("{i:04}.png"))).unwrap();
    }
    let video = dir.join("walk.mp4");
    let ok = std::process::Command::new("ffmpeg")
        .args(["-loglevel", "error", "-framerate", "30", "-i"])
        .arg(frames_dir.join("%04d.png"))
        .args(["-c:v", "libx264", "-pix_fmt", "yuv420p", "-crf", "12"])
        .arg(&video)
        .status()
        .expect("ffmpeg (scripts/test.sh installs it)");
    assert!(ok.success());
    let run = |out: &Path| {
        let mut c = bin();
        c.arg("reconstruct").arg(&video).arg("--model").arg(tiny_model()).arg("-o").arg(out);
        c.args(["--process-res", "42", "--threads", "2", "--chunk", "120", "--overlap", "40", "--no-loop-closure", "--export", "cameras,points"]);
        c
    };
    let whole = dir.join("whole");
    let o = run(&whole).output().unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let cams: serde_json::Value = serde_json::from_slice(&std::fs::read(whole.join("cameras.json")).unwrap()).unwrap();
    assert_eq!(cams["cameras"].as_array().unwrap().len(), 600);
    let summary: serde_json::Value = serde_json::from_slice(&std::fs::read(whole.join("stream.json")).unwrap()).unwrap();
    assert_eq!(summary["frames"], 600);
    assert_eq!(summary["chunks"].as_array().unwrap().len(), 7);

    // killed twice mid-run (once right after a chunk file appeared, once at a random-ish later moment), then resumed
    let resumed = dir.join("resumed");
    for wait_for in [1usize, 3] {
        let mut child = run(&resumed).stdout(std::process::Stdio::null()).stderr(std::process::Stdio::null()).spawn().unwrap();
        let work = resumed.join("stream");
        let t0 = std::time::Instant::now();
        while count_chunks(&work) < wait_for && t0.elapsed().as_secs() < 300 {
            std::thread::sleep(std::time::Duration::from_millis(20));
        }
        child.kill().unwrap();
        child.wait().unwrap();
    }
    let o = run(&resumed).output().unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stderr(&o).contains("resuming"), "{}", stderr(&o));
    // the killed runs' temporary files were cleared away: only the manifest and whole chunk files remain
    let left: Vec<String> = std::fs::read_dir(resumed.join("stream")).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
    assert!(left.iter().all(|n| n == "manifest.json" || (n.starts_with("chunk_") && n.ends_with(".safetensors"))), "{left:?}");
    for f in ["cameras.json", "points.ply"] {
        assert_eq!(std::fs::read(whole.join(f)).unwrap(), std::fs::read(resumed.join(f)).unwrap(), "{f} differs after the resume");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

fn count_chunks(work: &Path) -> usize {
    std::fs::read_dir(work)
        .map(|d| d.filter(|e| e.as_ref().is_ok_and(|e| e.file_name().to_string_lossy().starts_with("chunk_"))).count())
        .unwrap_or(0)
}

/// Bad chunk options are refused before anything is read, with the reason.
#[test]
fn bad_chunk_options_are_refused_clearly() {
    let dir = temp_dir("stream-bad");
    let cases: [(&[&str], &str); 4] = [
        (&["--chunk", "1"], "at least 2 frames"),
        (&["--chunk", "2", "--overlap", "1", "--export", "cameras,npz"], "drop npz from --export"),
        (&["--chunk", "8", "--overlap", "8"], "must be smaller than --chunk 8"),
        (&["--chunk", "8", "--overlap", "0"], "--overlap 0"),
    ];
    for (args, needle) in cases {
        let out = dir.join("out");
        let mut c = bin();
        c.arg("reconstruct").arg(common::cli::repo("fixtures/examples")).arg("--model").arg(tiny_model()).arg("-o").arg(&out).args(args);
        common::cli::assert_clean_failure(&c.output().unwrap(), &out, &[needle]);
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// True revisit: the two cameras' centres within 0.3 units and their gazes within 30°.
fn is_true_revisit(a: &Frame, b: &Frame) -> bool {
    let centre = |f: &Frame| nodrift3r::eval::pose_metrics::camera_centre(&f.w2c);
    let gaze = |f: &Frame| nalgebra::Vector3::new(f.w2c[(2, 0)], f.w2c[(2, 1)], f.w2c[(2, 2)]);
    (centre(a) - centre(b)).norm() < 0.3 && gaze(a).dot(&gaze(b)) > 30f64.to_radians().cos()
}

/// A model with Gaussians streams them: every frame's from the chunk that owns it, merged into one gaussians.ply
/// (read back by splat-wgpu's reader) and its spz / splat twins; the point cloud keeps to --max-points.
#[test]
fn streamed_gaussians_and_points_cover_the_sequence_within_their_bounds() {
    let dir = temp_dir("stream-gs");
    let frames = scene(&dir, 30, CameraPath::Forward);
    let images = dir.join("images");
    std::fs::create_dir_all(&images).unwrap();
    for f in &frames {
        std::fs::copy(&f.image, images.join(f.image.file_name().unwrap())).unwrap();
    }
    let out = dir.join("out");
    let mut c = bin();
    c.arg("reconstruct").arg(&images).arg("--model").arg(tiny_model()).arg("-o").arg(&out);
    c.args(["--process-res", "42", "--threads", "2", "--chunk", "12", "--overlap", "4", "--no-loop-closure"]);
    c.args(["--export", "cameras,points,gs_ply,spz,splat,depth,transforms,colmap,glb", "--max-points", "300"]);
    let o = c.output().unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let g = splat_wgpu::ply::read_ply(&out.join("gaussians.ply")).unwrap();
    // 42x28 processed frames (48x36 at --process-res 42), 30 of them; each keeps its pixels inside the border trim
    // (int(8/256 · side): one column each side, no row) up to its 0.9 depth quantile: about 0.9 · 40 · 28 = 1008 per
    // frame, at most 1120
    let per_frame = g.len() as f64 / 30.0;
    assert!((900.0..=1120.0).contains(&per_frame), "{per_frame} Gaussians per frame");
    assert!(g.means.iter().flatten().all(|v| v.is_finite()));
    for name in ["gaussians.spz", "gaussians.splat"] {
        assert!(std::fs::metadata(out.join(name)).unwrap().len() > 0, "{name}");
    }
    // one depth map per frame, named like its camera, in the stitched world's units
    let cams: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("cameras.json")).unwrap()).unwrap();
    for cam in cams["cameras"].as_array().unwrap() {
        let d = candle_core::Tensor::read_npy(out.join("depth").join(format!("{}.npy", cam["name"].as_str().unwrap()))).unwrap();
        assert_eq!(d.dims(), [cam["height"].as_u64().unwrap() as usize, cam["width"].as_u64().unwrap() as usize]);
    }
    assert_eq!(std::fs::read_dir(out.join("depth")).unwrap().count(), 30);
    // transforms/ reads back through the dataset readers as the same 30 cameras, with their processed images
    let back = load_dataset(&[out.join("transforms")]).unwrap().remove(0).frames;
    assert_eq!(back.len(), 30);
    for (f, cam) in back.iter().zip(cams["cameras"].as_array().unwrap()) {
        assert_eq!(f.name, cam["name"].as_str().unwrap());
        for r in 0..4 {
            for k in 0..4 {
                assert!((f.w2c[(r, k)] - cam["w2c"][r][k].as_f64().unwrap()).abs() < 1e-9, "{}", f.name);
            }
        }
        assert_eq!((f.width, f.height), (42, 28));
    }
    assert!(out.join("transforms/sparse_pc.ply").is_file());
    // and so does colmap/ (its tracks are checked on exact truth below)
    let back = load_dataset(&[out.join("colmap")]).unwrap().remove(0).frames;
    assert_eq!(back.iter().map(|f| f.name.as_str()).collect::<Vec<_>>(), cams["cameras"].as_array().unwrap().iter().map(|c| c["name"].as_str().unwrap()).collect::<Vec<_>>());
    let ply = std::fs::read(out.join("points.ply")).unwrap();
    let header = String::from_utf8_lossy(&ply[..200]).to_string();
    let count: usize = header.split("element vertex ").nth(1).unwrap().split_whitespace().next().unwrap().parse().unwrap();
    assert!((1..=300).contains(&count), "{count} points");
    // scene.glb: the merged cloud and one frustum (8 segments, 16 vertices) per frame
    let bytes = std::fs::read(out.join("scene.glb")).unwrap();
    let (doc, bin) = common::read_glb(&bytes);
    let prim = |m: usize| doc["meshes"][m]["primitives"][0]["attributes"]["POSITION"].as_u64().unwrap() as usize;
    assert_eq!(common::glb_accessor(&doc, bin, prim(0)).1, count, "the glb's points are points.ply's");
    assert_eq!(common::glb_accessor(&doc, bin, prim(1)).1, 16 * 30);
    let _ = std::fs::remove_dir_all(&dir);
}

/// `--export colmap` of a streamed run, on the exactly replayed truth (every chunk in its own similarity frame):
/// one image and camera per frame (the stitched cameras), points from each chunk's owned frames whose tracks join
/// the frames of that chunk, neighbours' frames included, and COLMAP's bundle adjustment (pycolmap,
/// `scripts/colmap_tracks_ba.py`) uses them: the exported model stays put, perturbed cameras come back.
#[test]
fn a_streamed_colmap_model_joins_frames_across_chunk_owners_and_bundle_adjusts() {
    use nodrift3r::export::ExportOptions;
    use nodrift3r::stream::outputs::{write_outputs, StreamOutputs};
    use nodrift3r::stream::store::ChunkStore;

    let dir = temp_dir("stream-colmap");
    let frames = scene(&dir, 30, CameraPath::Forward);
    let exact = replay(frames.clone(), ReplayFaults::default());
    let opts = StreamOptions { shape: ChunkShape { chunk: 12, overlap: 4 }, loops: None, ..Default::default() };
    let work = dir.join("work");
    let r = stream(&exact, &names(&frames), &work, inputs(&frames), serde_json::json!({"test": "colmap"}), &opts, None, &mut no_progress()).unwrap();
    assert!(r.chunks.len() >= 3);
    let out = dir.join("out");
    let what = StreamOutputs {
        cameras: true,
        points: false,
        gaussians: false,
        spz: false,
        splat: false,
        depth: false,
        transforms: false,
        colmap: true,
        glb: false,
        max_points: 1000,
        export: ExportOptions { seed: 0, colmap_text: true },
    };
    write_outputs(&r, &names(&frames), &ChunkStore { dir: work }, &out, &what).unwrap();

    // the COLMAP model reads back through the dataset readers as cameras.json's cameras, with every frame's image
    let cams = nodrift3r::export::cameras::read_cameras(&out.join("cameras.json")).unwrap().cameras;
    let back = load_dataset(&[out.join("colmap")]).unwrap().remove(0).frames;
    assert_eq!(back.len(), 30);
    for (f, cam) in back.iter().zip(&cams) {
        assert_eq!(f.name, cam.name);
        assert!(f.image.is_file(), "{}", f.image.display());
        assert!((0..4).all(|i| (0..4).all(|k| (f.w2c[(i, k)] - cam.w2c[i][k]).abs() < 1e-9)), "{}", f.name);
    }
    let pts = common::colmap_points_text_equals_binary(&out.join("colmap"), "stream-colmap-text");

    // every track stays inside one chunk (the chunk whose depth confirmed it), has two views or more, and many
    // join frames that different chunks own (the overlaps tie the chunks together)
    let frame_of = |image_id: u32| image_id as usize - 1;
    let mut across = 0;
    for p in &pts {
        assert!(p.track.len() >= 2, "point {} has a single observation", p.id);
        let lo = p.track.iter().map(|t| frame_of(t.0)).min().unwrap();
        let hi = p.track.iter().map(|t| frame_of(t.0)).max().unwrap();
        assert!(r.chunks.iter().any(|c| c.start <= lo && hi < c.end), "point {}: frames {lo}..={hi} span no chunk", p.id);
        let owners: std::collections::HashSet<usize> = p.track.iter().map(|t| r.owners[frame_of(t.0)]).collect();
        across += (owners.len() > 1) as usize;
    }
    let mean = pts.iter().map(|p| p.track.len()).sum::<usize>() as f64 / pts.len() as f64;
    eprintln!("{} points, mean track {mean:.2}, {across} joining frames of different owners", pts.len());
    assert!(pts.len() > 5000 && mean > 3.0, "{} points, mean track {mean}", pts.len());
    assert!(across * 2 > pts.len(), "{across} of {} points join frames of different owners", pts.len());

    common::assert_bundle_adjustment_uses_the_tracks(&out.join("colmap/sparse/0"), &pts, &dir.join("ba.json"));
    let _ = std::fs::remove_dir_all(&dir);
}
