//! `nodrift3r view`: the page in a real headless Chromium against `nodrift3r render` of the same camera, the
//! HTTP allow-list, and clear errors for bad folders and busy ports.
//!
//! Needs Chromium (`apt-get install chromium-headless-shell`, or `chromium`; `NODRIFT3R_CHROMIUM` names another
//! binary). Without it the browser tests fail with that message: they never skip.

use std::io::{BufRead, BufReader, Read, Write};
use std::net::{TcpListener, TcpStream};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

use image::RgbImage;
use splat_wgpu::Gaussians;

mod common;
use common::cli::{bin, repo, stderr, temp_dir};

/// A running `nodrift3r view`, stopped when dropped.
struct Viewer {
    child: Child,
    url: String,
}

impl Viewer {
    fn start(out: &Path) -> Self {
        let mut child = bin().arg("view").arg(out).args(["--port", "0"]).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap();
        let mut line = String::new();
        BufReader::new(child.stdout.take().unwrap()).read_line(&mut line).unwrap();
        if !line.starts_with("http://127.0.0.1:") {
            let mut err = String::new();
            child.stderr.take().unwrap().read_to_string(&mut err).unwrap();
            panic!("view printed `{line}` instead of its URL; stderr: {err}");
        }
        Self { child, url: line.trim().to_string() }
    }

    fn port(&self) -> u16 {
        self.url.trim_end_matches('/').rsplit(':').next().unwrap().parse().unwrap()
    }

    /// Raw GET (no client-side normalisation of `..` or `%2e`): status code and body.
    fn get(&self, target: &str) -> (u16, Vec<u8>) {
        let mut s = TcpStream::connect(("127.0.0.1", self.port())).unwrap();
        write!(s, "GET {target} HTTP/1.1\r\nHost: localhost\r\n\r\n").unwrap();
        let mut resp = Vec::new();
        s.read_to_end(&mut resp).unwrap();
        let split = resp.windows(4).position(|w| w == b"\r\n\r\n").expect("no header end");
        let head = String::from_utf8_lossy(&resp[..split]).into_owned();
        let status = head.split_whitespace().nth(1).unwrap().parse().unwrap();
        (status, resp[split + 4..].to_vec())
    }
}

impl Drop for Viewer {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

const CHROMIUMS: [&str; 4] = ["chromium-headless-shell", "chromium", "chromium-browser", "google-chrome"];

fn chromium() -> PathBuf {
    if let Some(p) = std::env::var_os("NODRIFT3R_CHROMIUM") {
        return PathBuf::from(p);
    }
    let path = std::env::var_os("PATH").unwrap_or_default();
    for dir in std::env::split_paths(&path) {
        for name in CHROMIUMS {
            if dir.join(name).is_file() {
                return dir.join(name);
            }
        }
    }
    panic!(
        "no Chromium found (looked for {CHROMIUMS:?} on PATH): install the package `chromium-headless-shell` \
         (`apt-get install chromium-headless-shell`, or `chromium`), or set NODRIFT3R_CHROMIUM"
    );
}

/// Runs headless Chromium on `url` with extra `args`, killed after 120 s. Software WebGL (SwiftShader);
/// the virtual-time budget lets the page fetch, parse, sort and draw before the capture.
fn browse(url: &str, width: u32, height: u32, args: &[String], tag: &str) -> Output {
    let profile = temp_dir(&format!("chromium-{tag}"));
    let mut cmd = Command::new(chromium());
    cmd.args([
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--use-angle=swiftshader",
        "--enable-unsafe-swiftshader",
        "--disable-quic",
        "--no-first-run",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        "--hide-scrollbars",
        "--force-color-profile=srgb",
        "--force-device-scale-factor=1",
        "--virtual-time-budget=30000",
    ])
    .arg(format!("--user-data-dir={}", profile.display()))
    .arg(format!("--window-size={width},{height}"))
    .args(args)
    .arg(url)
    .stdout(Stdio::piped())
    .stderr(Stdio::piped());
    let child = cmd.spawn().unwrap_or_else(|e| panic!("cannot start {}: {e}", chromium().display()));
    let pid = child.id();
    let deadline = Instant::now() + Duration::from_secs(120);
    let waiter = std::thread::spawn(move || child.wait_with_output().unwrap());
    while !waiter.is_finished() {
        if Instant::now() > deadline {
            let _ = Command::new("kill").arg(pid.to_string()).status();
            panic!("chromium did not finish within 120 s on {url}");
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    waiter.join().unwrap()
}

/// The page looking through `camera` (no panel, no frusta unless `ui`), as a screenshot of the camera's size.
fn screenshot(viewer: &Viewer, camera: &str, (w, h): (u32, u32), bg: &str, ui: bool, dir: &Path) -> RgbImage {
    let png = dir.join(format!("{camera}-{w}x{h}-ui{}.png", ui as u8));
    let url = format!("{}?camera={camera}&bg={bg}{}", viewer.url, if ui { "" } else { "&ui=0" });
    let o = browse(&url, w, h, &[format!("--screenshot={}", png.display())], camera);
    assert!(png.is_file(), "chromium wrote no screenshot of {url}: {}", stderr(&o));
    let img = image::open(&png).unwrap().to_rgb8();
    assert_eq!(img.dimensions(), (w, h), "screenshot size (--window-size) differs from the camera's");
    img
}

/// The page's title once the virtual-time budget is spent ("... (ready)" after the first frame).
fn page_title(viewer: &Viewer, query: &str) -> String {
    page_title_at(viewer, query, (320, 240))
}

fn page_title_at(viewer: &Viewer, query: &str, (w, h): (u32, u32)) -> String {
    let o = browse(&format!("{}?{query}", viewer.url), w, h, &["--dump-dom".into()], "dom");
    let dom = String::from_utf8_lossy(&o.stdout).into_owned();
    let start = dom.find("<title>").map(|i| i + 7).unwrap_or_else(|| panic!("no <title> in the dumped DOM: {dom}"));
    dom[start..start + dom[start..].find("</title>").unwrap()].to_string()
}

fn psnr(a: &RgbImage, b: &RgbImage) -> f64 {
    let n = a.as_raw().len() as f64;
    let mse = a.as_raw().iter().zip(b.as_raw()).map(|(x, y)| (*x as f64 - *y as f64).powi(2)).sum::<f64>() / n;
    10.0 * (255.0f64 * 255.0 / mse.max(1e-12)).log10()
}

fn render(scene: &Path, cameras: &Path, bg: &str, out: &Path) {
    let o = bin()
        .arg("render")
        .arg(scene)
        .arg("--cameras")
        .arg(cameras)
        .args(["--renderer", "cpu", "--background", bg, "-o"])
        .arg(out)
        .output()
        .unwrap();
    assert!(o.status.success(), "render failed: {}", stderr(&o));
}

/// Deterministic pseudo-random numbers in [0, 1) (a 64-bit LCG), so the scene needs no rand seed plumbing.
struct Lcg(u64);
impl Lcg {
    fn next(&mut self) -> f32 {
        self.0 = self.0.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        (self.0 >> 40) as f32 / (1u64 << 24) as f32
    }
}

/// Anisotropic, rotated, semi-transparent Gaussians with SH degree 3 in a box around (0, 0, 4).
fn synthetic_gaussians(n: usize) -> Gaussians {
    let mut r = Lcg(7);
    let mut g = Gaussians { sh_degree: 3, ..Default::default() };
    for _ in 0..n {
        g.means.push([(r.next() - 0.5) * 2.4, (r.next() - 0.5) * 1.8, 3.2 + r.next() * 1.6]);
        g.quats_wxyz.push([r.next() - 0.5, r.next() - 0.5, r.next() - 0.5, r.next() - 0.5]);
        g.scales.push([0.02 + 0.08 * r.next(), 0.02 + 0.05 * r.next(), 0.01 + 0.03 * r.next()]);
        g.opacities.push(0.3 + 0.65 * r.next());
        // colours within [0, 1] from every direction (the 8-bit page clamps each blend step, render only the sum)
        g.sh.push([(r.next() - 0.5) * 1.2, (r.next() - 0.5) * 1.2, (r.next() - 0.5) * 1.2]);
        for _ in 1..16 {
            g.sh.push([(r.next() - 0.5) * 0.12, (r.next() - 0.5) * 0.12, (r.next() - 0.5) * 0.12]);
        }
    }
    g
}

/// "front" at the origin (fx != fy, off-centre principal point) and "side" at SIDE_EYE, looking at (0, 0, 4).
const SIDE_EYE: [f32; 3] = [0.3, -0.2, 1.2];
const SYNTHETIC_CAMERAS: &str = r#"{"cameras": [
  {"name": "front", "width": 256, "height": 192, "fx": 230, "fy": 215, "cx": 121.5, "cy": 99.0,
   "w2c": [[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]},
  {"name": "side", "width": 200, "height": 160, "fx": 190, "fy": 190, "cx": 100, "cy": 80,
   "w2c": [[0.9943091539, 0, 0.1065331236, -0.4261324945], [0.0075471937, 0.9974874332, -0.0704404745, 0.2817618979],
           [-0.106265452, 0.0708436347, 0.9918108858, -1.1441247004], [0,0,0,1]]}
]}"#;

/// A temporary folder holding OUT/ = `n` synthetic Gaussians and the two cameras: (folder, OUT).
fn synthetic_out(tag: &str, n: usize) -> (PathBuf, PathBuf) {
    let dir = temp_dir(tag);
    let out = dir.join("out");
    std::fs::create_dir_all(&out).unwrap();
    splat_wgpu::ply::write_ply(&out.join("gaussians.ply"), &synthetic_gaussians(n)).unwrap();
    std::fs::write(out.join("cameras.json"), SYNTHETIC_CAMERAS).unwrap();
    (dir, out)
}

/// PSNR bounds of the page against `render` (CPU reference) through the same camera. Both follow gsplat's rules;
/// the page composites back to front in an 8-bit framebuffer (rounding at every blend) and does not stop at
/// T <= 1e-4. Measured (Chromium 156, SwiftShader): synthetic 55.1 / 51.7 dB (front / side, max 3 levels),
/// the tiny model's reconstruction 46.1-47.3 dB (max 11 levels: thousands of overlapping splats).
const PSNR_SYNTHETIC: f64 = 45.0;
const PSNR_RECONSTRUCTION: f64 = 40.0;

fn assert_matches(viewer: &Viewer, camera: &str, size: (u32, u32), bg: &str, reference: &Path, bound: f64, dir: &Path) {
    let page = screenshot(viewer, camera, size, bg, false, dir);
    let reference = image::open(reference.join(format!("{camera}.png"))).unwrap().to_rgb8();
    let p = psnr(&page, &reference);
    eprintln!("{camera}: PSNR {p:.2} dB (page vs render)");
    assert!(p >= bound, "{camera}: page vs render PSNR {p:.2} dB < {bound} (screenshots in {})", dir.display());
}

#[test]
fn page_matches_render_through_each_camera() {
    let (dir, out) = synthetic_out("synthetic", 1500);
    let bg = "0.1,0.2,0.3";
    render(&out.join("gaussians.ply"), &out.join("cameras.json"), bg, &dir.join("render"));
    let viewer = Viewer::start(&out);
    assert_eq!(page_title(&viewer, "camera=side&ui=0"), "nodrift3r view: side (ready)");
    let unknown = page_title(&viewer, "camera=nope");
    assert!(unknown.starts_with("error: no camera named \"nope\""), "an unknown camera gives `{unknown}`");
    for (camera, size) in [("front", (256, 192)), ("side", (200, 160))] {
        assert_matches(&viewer, camera, size, bg, &dir.join("render"), PSNR_SYNTHETIC, &dir);
    }
    // With the UI on, the "side" frustum is drawn where its apex (the side camera's centre) projects in "front",
    // here fitted into a window 2.5 times its size (the panel covers the left 220 pixels).
    let big = (640, 480);
    let plain = screenshot(&viewer, "front", big, bg, false, &dir);
    let ui = screenshot(&viewer, "front", big, bg, true, &dir);
    let [x, y, z] = SIDE_EYE;
    let (u, v) = ((2.5 * (230.0 * x / z + 121.5)) as u32, (2.5 * (215.0 * y / z + 99.0)) as u32);
    let frustum = |img: &RgbImage| {
        (u - 2..=u + 2).flat_map(|x| (v - 2..=v + 2).map(move |y| (x, y))).any(|(x, y)| {
            let p = img.get_pixel(x, y).0;
            p[0] > 240 && (190..=220).contains(&p[1]) && p[2] < 15 // the frustum colour (1, 0.8, 0)
        })
    };
    assert!(frustum(&ui), "no frustum of `side` near ({u}, {v}) in the UI view");
    assert!(!frustum(&plain), "ui=0 still draws frusta near ({u}, {v})");
}

/// Picking: looking through "front" in a 640x480 window (the camera fitted 2.5 times), a click on the apex of the
/// "side" frustum (the side camera's centre) snaps the view to "side", and so does one 4 pixels off it; a click on
/// empty canvas, and one on the apex with the UI off, leave the view where it was. The clicks are the pointer
/// events a click sends, dispatched by the page (`click=X,Y`) to the element at that pixel.
#[test]
fn a_click_on_a_frustum_snaps_to_its_camera() {
    let (_dir, out) = synthetic_out("picking", 300);
    let viewer = Viewer::start(&out);
    let [x, y, z] = SIDE_EYE;
    let (u, v) = (2.5 * (230.0 * x / z + 121.5), 2.5 * (215.0 * y / z + 99.0));
    let title = |query: String| page_title_at(&viewer, &query, (640, 480));
    assert_eq!(title(format!("camera=front&click={u},{v}")), "nodrift3r view: side (ready)", "click at ({u}, {v})");
    // 4 pixels off the apex along the image's diagonal is still within the 6-pixel pick tolerance
    assert_eq!(title(format!("camera=front&click={},{}", u + 4.0, v - 4.0)), "nodrift3r view: side (ready)");
    for (what, query) in [
        ("empty canvas", format!("camera=front&click={},{}", u + 120.0, v + 150.0)),
        ("the frustum's apex with ui=0", format!("camera=front&ui=0&click={u},{v}")),
    ] {
        assert_eq!(title(query), "nodrift3r view: front (ready)", "a click on {what} moved the view");
    }
}

/// A reconstruction of the bundled photos by the tiny Gaussian-head model, in the page and in `render`; then the
/// same folder without gaussians.ply, where the page falls back to points.ply.
#[test]
fn reconstruction_and_its_points_in_the_page() {
    let dir = temp_dir("recon");
    let out = dir.join("out");
    let o = common::cli::reconstruct(&[&repo("fixtures/examples")], &common::cli::tiny_model(), &out, &["--export", "gs_ply,cameras,points"]);
    assert!(o.status.success(), "reconstruct failed: {}", stderr(&o));
    render(&out.join("gaussians.ply"), &out.join("cameras.json"), "0,0,0", &dir.join("render"));
    {
        let viewer = Viewer::start(&out);
        for camera in ["view_0", "view_2"] {
            assert_matches(&viewer, camera, (98, 70), "0,0,0", &dir.join("render"), PSNR_RECONSTRUCTION, &dir);
        }
    }
    std::fs::remove_file(out.join("gaussians.ply")).unwrap();
    let viewer = Viewer::start(&out);
    let (status, manifest) = viewer.get("/scene.json");
    assert_eq!(status, 200);
    assert!(String::from_utf8_lossy(&manifest).contains("scene/points.ply"), "{}", String::from_utf8_lossy(&manifest));
    let points = screenshot(&viewer, "view_1", (98, 70), "0,0,0", false, &dir);
    let lit = points.pixels().filter(|p| p.0.iter().any(|&c| c > 8)).count();
    assert!(lit > 98 * 70 / 4, "points.ply from its own camera lights only {lit} of {} pixels", 98 * 70);
}

#[test]
fn serves_the_page_and_only_the_scene_files() {
    let (dir, out) = synthetic_out("http", 10);
    std::fs::write(out.join("results.npz"), b"not for the browser").unwrap();
    std::fs::write(dir.join("secret.txt"), b"outside OUT").unwrap();
    let viewer = Viewer::start(&out);
    assert_eq!(viewer.get("/scene/gaussians.ply"), (200, std::fs::read(out.join("gaussians.ply")).unwrap()));
    assert_eq!(viewer.get("/scene/cameras.json"), (200, SYNTHETIC_CAMERAS.as_bytes().to_vec()));
    let (status, page) = viewer.get("/?camera=front");
    assert!(status == 200 && String::from_utf8_lossy(&page).contains("main.js"), "the page: {status}");
    for js in ["/main.js", "/ply.js", "/splats.js", "/frusta.js", "/controls.js", "/math.js"] {
        assert_eq!(viewer.get(js).0, 200, "{js}");
    }
    for bad in [
        "/scene/results.npz",
        "/scene/../secret.txt",
        "/scene/%2e%2e/secret.txt",
        "/scene/..%2Fsecret.txt",
        "/../secret.txt",
        "/scene//etc/passwd",
        "/scene/gaussians.ply/../results.npz",
        "/etc/passwd",
        "/scene/",
        "/main.js/../scene/results.npz",
    ] {
        let (status, body) = viewer.get(bad);
        assert_eq!(status, 404, "{bad} answered {status}: {}", String::from_utf8_lossy(&body));
    }
}

#[test]
fn bad_folders_and_busy_ports_are_clear_errors() {
    let dir = temp_dir("errors");
    let empty = dir.join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    std::fs::write(empty.join("cameras.json"), SYNTHETIC_CAMERAS).unwrap();
    let file = dir.join("file.txt");
    std::fs::write(&file, b"x").unwrap();
    let broken = dir.join("broken");
    std::fs::create_dir_all(&broken).unwrap();
    std::fs::write(broken.join("gaussians.ply"), b"ply\nformat binary_little_endian 1.0\nelement vertex 1\nproperty float x\nend_header\n").unwrap();
    for (folder, needle) in [
        (dir.join("missing"), "does not exist"),
        (empty.clone(), "neither gaussians.ply nor points.ply"),
        (file, "is not a folder"),
        (broken, "gaussians.ply"),
    ] {
        let o = bin().arg("view").arg(&folder).args(["--port", "0"]).output().unwrap();
        assert!(!o.status.success(), "view {} succeeded", folder.display());
        assert!(stderr(&o).contains(needle), "view {}: expected `{needle}` in: {}", folder.display(), stderr(&o));
    }
    let (_, ok) = synthetic_out("port", 3);
    let busy = TcpListener::bind("127.0.0.1:0").unwrap();
    let port = busy.local_addr().unwrap().port();
    let o = bin().arg("view").arg(&ok).args(["--port", &port.to_string()]).output().unwrap();
    assert!(!o.status.success(), "view on a busy port succeeded");
    assert!(stderr(&o).contains(&format!("port {port}")) && stderr(&o).contains("in use"), "{}", stderr(&o));
}
