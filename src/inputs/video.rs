//! Video files as input: sampled frames decoded to PNG files in a temporary folder, then read like photos.
//!
//! Decoding is done by the `ffmpeg` and `ffprobe` programs (Debian/Ubuntu package `ffmpeg`), spawned as
//! subprocesses rather than linked: FFmpeg is maintained, decodes every codec and container people have, and a
//! subprocess needs no C library or headers at cargo build time (the bindings crates do). PNG files rather than
//! raw RGB through a pipe: each file carries its own size, so rotation and odd sizes need no guessing here.
//! FFmpeg 5.1 or newer (`-fps_mode`; Debian 12, Ubuntu 24.04).
//!
//! Sampling is by frame index: `--max-frames N` takes N frames evenly spaced over the whole video, `--fps F` one
//! frame every 1/F s of video time (index = time x the stream's average frame rate, so a constant frame rate is
//! assumed). Both are the sequence `round(k * step)`, selected in ffmpeg's `select` filter so that only the
//! chosen frames are converted and written.

use anyhow::{bail, ensure, Context, Result};
use serde::Deserialize;
use std::ffi::OsString;
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};

pub const VIDEO_EXTENSIONS: &[&str] = &["mp4", "mov", "webm", "avi", "mkv"];

/// Frames taken when neither `--fps` nor `--max-frames` is given (all frames of a shorter video).
pub const DEFAULT_MAX_FRAMES: usize = 32;

pub fn is_video(p: &Path) -> bool {
    let ext = p.extension().and_then(|e| e.to_str()).map(|e| e.to_ascii_lowercase());
    ext.is_some_and(|e| VIDEO_EXTENSIONS.contains(&e.as_str()))
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Sampling {
    /// frames per second of video time
    Fps(f64),
    /// at most this many frames, evenly spaced over the whole video
    MaxFrames(usize),
}

impl Default for Sampling {
    fn default() -> Self {
        Self::MaxFrames(DEFAULT_MAX_FRAMES)
    }
}

/// What ffprobe says about the first video stream.
#[derive(Debug, Clone, PartialEq)]
pub struct ProbeInfo {
    /// coded size, before rotation
    pub width: usize,
    pub height: usize,
    /// display rotation in degrees (ffmpeg applies it while decoding)
    pub rotation: i64,
    /// average frame rate
    pub fps: f64,
    pub frames: usize,
}

impl ProbeInfo {
    /// The size of the decoded frames: the coded size, turned by a quarter-turn rotation.
    pub fn display_size(&self) -> (usize, usize) {
        if self.rotation.rem_euclid(180) == 90 {
            (self.height, self.width)
        } else {
            (self.width, self.height)
        }
    }
}

#[derive(Deserialize)]
struct ProbeJson {
    #[serde(default)]
    streams: Vec<StreamJson>,
}

#[derive(Deserialize)]
struct StreamJson {
    width: Option<usize>,
    height: Option<usize>,
    avg_frame_rate: Option<String>,
    r_frame_rate: Option<String>,
    nb_frames: Option<String>,
    nb_read_packets: Option<String>,
    #[serde(default)]
    side_data_list: Vec<SideData>,
    #[serde(default)]
    tags: std::collections::HashMap<String, String>,
}

#[derive(Deserialize)]
struct SideData {
    rotation: Option<f64>,
}

/// The arguments that make ffprobe print what [`parse_probe`] reads.
const PROBE_ARGS: &[&str] = &[
    "-v",
    "error",
    "-select_streams",
    "v:0",
    "-count_packets",
    "-show_entries",
    "stream=width,height,avg_frame_rate,r_frame_rate,nb_frames,nb_read_packets:stream_tags=rotate:stream_side_data=rotation",
    "-of",
    "json",
];

/// Parses ffprobe's JSON (see [`PROBE_ARGS`]). The frame count is the demuxed packet count (always there with
/// `-count_packets`), else the container's `nb_frames`.
pub fn parse_probe(text: &str) -> Result<ProbeInfo> {
    let json: ProbeJson = serde_json::from_str(text).context("ffprobe printed no valid JSON")?;
    let s = json.streams.into_iter().next().context("no video stream")?;
    let (width, height) = match (s.width, s.height) {
        (Some(w), Some(h)) if w > 0 && h > 0 => (w, h),
        _ => bail!("the video stream has no frame size"),
    };
    let fps = [&s.avg_frame_rate, &s.r_frame_rate]
        .into_iter()
        .flatten()
        .find_map(|r| rate(r))
        .context("the video stream has no frame rate")?;
    let count = |v: &Option<String>| v.as_deref().and_then(|n| n.parse::<usize>().ok()).filter(|&n| n > 0);
    let frames = count(&s.nb_read_packets).or(count(&s.nb_frames)).context("the video stream has no frames")?;
    let rotation = match s.side_data_list.iter().find_map(|d| d.rotation) {
        Some(r) => r,
        None => s.tags.get("rotate").map(|r| r.parse::<f64>()).transpose().context("bad `rotate` tag")?.unwrap_or(0.0),
    };
    ensure!(rotation.is_finite(), "bad rotation {rotation}");
    Ok(ProbeInfo { width, height, rotation: rotation.round() as i64, fps, frames })
}

/// A positive rate `num/den` (or a plain number); `0/0` (unknown) is `None`.
fn rate(r: &str) -> Option<f64> {
    let v = match r.split_once('/') {
        Some((n, d)) => n.trim().parse::<f64>().ok()? / d.trim().parse::<f64>().ok()?,
        None => r.trim().parse().ok()?,
    };
    (v.is_finite() && v > 0.0).then_some(v)
}

/// More frames than any reconstruction takes (a video claiming more is refused before anything is allocated).
const MAX_SAMPLED_FRAMES: usize = 100_000;

/// The frames to take: indices `round(k * step)` for `k` in `0..count`, `step >= 1`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Plan {
    pub step: f64,
    pub count: usize,
}

impl Plan {
    pub fn new(info: &ProbeInfo, sampling: Sampling) -> Result<Self> {
        ensure!(info.frames > 0, "the video has no frames");
        let last = (info.frames - 1) as f64;
        let plan: Result<Self> = match sampling {
            Sampling::MaxFrames(n) => {
                ensure!(n >= 1, "--max-frames must be at least 1");
                if n >= info.frames {
                    Ok(Self { step: 1.0, count: info.frames })
                } else if n == 1 {
                    Ok(Self { step: 1.0, count: 1 })
                } else {
                    Ok(Self { step: last / (n - 1) as f64, count: n })
                }
            }
            Sampling::Fps(f) => {
                ensure!(f.is_finite() && f > 0.0, "--fps must be a positive number, got {f}");
                let step = (info.fps / f).max(1.0); // faster than the video: every frame
                // the largest count with index(count - 1) < frames, from the closed form and a bounded correction
                let mut count = (last / step).floor() as usize + 1;
                while index(step, count) < info.frames {
                    count += 1;
                }
                while count > 1 && index(step, count - 1) >= info.frames {
                    count -= 1;
                }
                Ok(Self { step, count })
            }
        };
        let plan = plan?;
        // a frame count read from the file is not trusted with an allocation: one index per sampled frame
        ensure!(
            plan.count <= MAX_SAMPLED_FRAMES,
            "the video would give {} frames (it claims {}); choose fewer with --max-frames or --fps",
            plan.count,
            info.frames
        );
        Ok(plan)
    }

    pub fn indices(&self) -> Vec<usize> {
        (0..self.count).map(|k| index(self.step, k)).collect()
    }

    /// ffmpeg `select` expression true exactly for [`Self::indices`]: `n` is taken when it is the index of the
    /// nearest `k` (for `step >= 1` that `k` is `round(n / step)`), evaluated in doubles like [`index`].
    pub fn select_expr(&self) -> String {
        let last = index(self.step, self.count - 1);
        format!("eq(n\\,round(round(n/{s})*{s}))*lte(n\\,{last})", s = self.step)
    }
}

fn index(step: f64, k: usize) -> usize {
    (k as f64 * step).round() as usize
}

/// A temporary folder removed (with its files) when dropped: the decoded frames live as long as the run.
#[derive(Debug)]
pub struct FrameDir(PathBuf);

impl FrameDir {
    fn create() -> Result<Self> {
        use std::sync::atomic::{AtomicUsize, Ordering};
        static NEXT: AtomicUsize = AtomicUsize::new(0);
        let n = NEXT.fetch_add(1, Ordering::Relaxed);
        let dir = std::env::temp_dir().join(format!("nodrift3r-frames-{}-{n}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir); // a leftover of a killed run with the same pid
        std::fs::create_dir_all(&dir).with_context(|| format!("cannot create {}", dir.display()))?;
        Ok(Self(dir))
    }

    pub fn path(&self) -> &Path {
        &self.0
    }
}

impl Drop for FrameDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// The sampled frames of one video, as `<stem>_<index:06>.png` files (index: the frame number in the video).
pub struct Frames {
    pub dir: FrameDir,
    pub paths: Vec<PathBuf>,
    pub indices: Vec<usize>,
    pub info: ProbeInfo,
}

impl Frames {
    /// Seconds of video time of each frame.
    pub fn timestamps(&self) -> Vec<f64> {
        self.indices.iter().map(|&i| i as f64 / self.info.fps).collect()
    }
}

/// Runs `program` on `video`; a missing program is named with the package that has it.
fn run_tool(program: &str, args: &[OsString], video: &Path) -> Result<Output> {
    let out = Command::new(program).args(args).stdin(Stdio::null()).output();
    match out {
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => bail!(
            "{}: reading video needs the `{program}` program, which is not installed or not on PATH \
             (install FFmpeg: `apt-get install ffmpeg` on Debian/Ubuntu, `brew install ffmpeg` on macOS)",
            video.display()
        ),
        Err(e) => Err(e).with_context(|| format!("{}: cannot run `{program}`", video.display())),
        Ok(o) if !o.status.success() => {
            let err = String::from_utf8_lossy(&o.stderr);
            let last = err.lines().rev().find(|l| !l.trim().is_empty()).unwrap_or("no message").trim().to_string();
            bail!("{}: not a readable video ({program} failed: {last})", video.display())
        }
        Ok(o) => Ok(o),
    }
}

pub fn probe(video: &Path) -> Result<ProbeInfo> {
    let mut args: Vec<OsString> = PROBE_ARGS.iter().map(OsString::from).collect();
    args.push(video.into());
    let out = run_tool("ffprobe", &args, video)?;
    parse_probe(&String::from_utf8_lossy(&out.stdout)).with_context(|| format!("{}: not a usable video", video.display()))
}

/// Probes `video`, samples it and decodes the chosen frames.
pub fn extract(video: &Path, sampling: Sampling) -> Result<Frames> {
    let info = probe(video)?;
    let plan = Plan::new(&info, sampling)?;
    let dir = FrameDir::create()?;
    let filter = format!("select={}", plan.select_expr());
    let mut args: Vec<OsString> = ["-v", "error", "-nostdin", "-i"].map(OsString::from).to_vec();
    args.push(video.into());
    args.extend(["-vf", &filter, "-fps_mode", "passthrough", "-f", "image2"].map(OsString::from));
    args.push(dir.path().join("%06d.png").into());
    run_tool("ffmpeg", &args, video)?;
    let mut indices = plan.indices();
    let written = (1..=indices.len()).take_while(|i| dir.path().join(format!("{i:06}.png")).is_file()).count();
    ensure!(written > 0, "{}: ffmpeg decoded no frames", video.display());
    if written < indices.len() {
        // the container's frame count was too high: the last indices lie past the end
        eprintln!("warning: {}: {written} of {} sampled frames exist (the video is shorter than it says)", video.display(), indices.len());
        indices.truncate(written);
    }
    let stem = video.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_else(|| "video".into());
    let paths = indices
        .iter()
        .enumerate()
        .map(|(i, idx)| {
            let (from, to) = (dir.path().join(format!("{:06}.png", i + 1)), dir.path().join(format!("{stem}_{idx:06}.png")));
            std::fs::rename(&from, &to).with_context(|| format!("cannot rename {}", from.display()))?;
            Ok(to)
        })
        .collect::<Result<Vec<_>>>()?;
    Ok(Frames { dir, paths, indices, info })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_absurd_frame_count_is_refused_without_allocating() {
        for sampling in [Sampling::Fps(1e-9), Sampling::Fps(30.0), Sampling::MaxFrames(usize::MAX)] {
            let err = Plan::new(&info(1 << 60, 30.0), sampling).unwrap_err();
            assert!(err.to_string().contains("choose fewer"), "{err}");
        }
        assert_eq!(Plan::new(&info(1 << 60, 30.0), Sampling::MaxFrames(8)).unwrap().count, 8);
    }

    fn info(frames: usize, fps: f64) -> ProbeInfo {
        ProbeInfo { width: 64, height: 48, rotation: 0, fps, frames }
    }

    #[test]
    fn max_frames_spans_the_whole_video() {
        assert_eq!(Plan::new(&info(30, 10.0), Sampling::MaxFrames(7)).unwrap().indices(), [0, 5, 10, 15, 19, 24, 29]);
        assert_eq!(Plan::new(&info(5, 10.0), Sampling::MaxFrames(32)).unwrap().indices(), [0, 1, 2, 3, 4]);
        assert_eq!(Plan::new(&info(5, 10.0), Sampling::MaxFrames(1)).unwrap().indices(), [0]);
        assert_eq!(Plan::new(&info(1, 10.0), Sampling::MaxFrames(3)).unwrap().indices(), [0]);
        let many = Plan::new(&info(100_003, 30.0), Sampling::MaxFrames(64)).unwrap().indices();
        assert_eq!((many.len(), many[0], many[63]), (64, 0, 100_002));
        assert!(Plan::new(&info(5, 10.0), Sampling::MaxFrames(0)).is_err());
    }

    #[test]
    fn fps_counts_video_time() {
        assert_eq!(Plan::new(&info(30, 10.0), Sampling::Fps(2.0)).unwrap().indices(), [0, 5, 10, 15, 20, 25]);
        assert_eq!(Plan::new(&info(31, 10.0), Sampling::Fps(2.0)).unwrap().indices(), [0, 5, 10, 15, 20, 25, 30]);
        assert_eq!(Plan::new(&info(4, 10.0), Sampling::Fps(50.0)).unwrap().indices(), [0, 1, 2, 3]);
        // NTSC: one frame a second is every 29.97th frame, rounded
        let ntsc = Plan::new(&info(300, 30000.0 / 1001.0), Sampling::Fps(1.0)).unwrap().indices();
        assert_eq!(ntsc, [0, 30, 60, 90, 120, 150, 180, 210, 240, 270]);
        // a half-way index rounds up and must still exist
        assert_eq!(Plan::new(&info(15, 10.0), Sampling::Fps(4.0)).unwrap().indices(), [0, 3, 5, 8, 10, 13]);
        assert!(Plan::new(&info(30, 10.0), Sampling::Fps(0.0)).is_err());
        assert!(Plan::new(&info(30, 10.0), Sampling::Fps(f64::NAN)).is_err());
    }

    /// The select expression, evaluated like ffmpeg does (doubles, round half away from zero), picks exactly the
    /// planned indices.
    #[test]
    fn select_expression_matches_the_plan() {
        for (frames, sampling) in [(30, Sampling::MaxFrames(7)), (301, Sampling::Fps(1.3)), (9999, Sampling::MaxFrames(64))] {
            let plan = Plan::new(&info(frames, 29.97), sampling).unwrap();
            let expr = plan.select_expr();
            let s: f64 = expr.split("n/").nth(1).unwrap().split(')').next().unwrap().parse().unwrap();
            assert_eq!(s, plan.step, "the step is printed exactly: {expr}");
            let last = plan.indices()[plan.count - 1];
            let picked: Vec<usize> =
                (0..frames).filter(|&n| n <= last && n as f64 == ((n as f64 / s).round() * s).round()).collect();
            assert_eq!(picked, plan.indices(), "{sampling:?}");
        }
    }

    #[test]
    fn probe_output_is_parsed() {
        let text = r#"{"programs": [], "streams": [{"width": 64, "height": 48, "r_frame_rate": "30/1",
            "avg_frame_rate": "30000/1001", "nb_frames": "31", "nb_read_packets": "30", "tags": {},
            "side_data_list": [{"rotation": -90}]}], "format": {"duration": "1.0"}}"#;
        let p = parse_probe(text).unwrap();
        assert_eq!((p.width, p.height, p.rotation, p.frames), (64, 48, -90, 30));
        assert!((p.fps - 29.97).abs() < 1e-2);
        assert_eq!(p.display_size(), (48, 64));
        // no packet count, unknown average rate, rotate tag only (older files)
        let old = r#"{"streams": [{"width": 8, "height": 6, "avg_frame_rate": "0/0", "r_frame_rate": "25/1",
            "nb_frames": "12", "tags": {"rotate": "180"}}]}"#;
        let p = parse_probe(old).unwrap();
        assert_eq!((p.fps, p.frames, p.rotation, p.display_size()), (25.0, 12, 180, (8, 6)));
    }

    #[test]
    fn bad_probe_output_is_refused() {
        for (text, needle) in [
            ("", "no valid JSON"),
            (r#"{"streams": []}"#, "no video stream"),
            (r#"{"streams": [{"width": 0, "height": 4, "avg_frame_rate": "1/1", "nb_frames": "1"}]}"#, "frame size"),
            (r#"{"streams": [{"width": 4, "height": 4, "avg_frame_rate": "0/0", "nb_frames": "1"}]}"#, "frame rate"),
            (r#"{"streams": [{"width": 4, "height": 4, "avg_frame_rate": "1/1", "nb_read_packets": "0"}]}"#, "no frames"),
        ] {
            let e = format!("{:#}", parse_probe(text).unwrap_err());
            assert!(e.contains(needle), "{text}: {e}");
        }
    }
}
