//! The page, built into the binary (it works offline and needs nothing next to the executable).

pub struct Asset {
    pub path: &'static str,
    pub content_type: &'static str,
    pub bytes: &'static [u8],
}

const JS: &str = "text/javascript; charset=utf-8";

macro_rules! asset {
    ($path:literal, $file:literal, $ty:expr) => {
        Asset { path: $path, content_type: $ty, bytes: include_bytes!(concat!("assets/", $file)) }
    };
}

pub static ASSETS: &[Asset] = &[
    asset!("/", "index.html", "text/html; charset=utf-8"),
    asset!("/main.js", "main.js", JS),
    asset!("/ply.js", "ply.js", JS),
    asset!("/math.js", "math.js", JS),
    asset!("/splats.js", "splats.js", JS),
    asset!("/frusta.js", "frusta.js", JS),
    asset!("/controls.js", "controls.js", JS),
];

pub fn find(path: &str) -> Option<&'static Asset> {
    let path = if path == "/index.html" { "/" } else { path };
    ASSETS.iter().find(|a| a.path == path)
}
