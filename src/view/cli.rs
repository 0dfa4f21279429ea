//! `nodrift3r view`: its arguments and the function that runs them.

use anyhow::Result;
use clap::Args;
use std::path::PathBuf;

use super::http::serve;
use super::scene::SceneFiles;

#[derive(Args)]
pub struct ViewArgs {
    /// The folder `reconstruct -o` wrote: gaussians.ply (else points.ply) and cameras.json.
    out: PathBuf,
    /// Address to listen on (127.0.0.1: this machine only).
    #[arg(long, default_value = "127.0.0.1")]
    host: String,
    /// Port (0: any free port).
    #[arg(long, default_value_t = 8080)]
    port: u16,
}

/// Runs `nodrift3r view`.
pub fn run(a: ViewArgs) -> Result<()> {
    let scene = SceneFiles::discover(&a.out)?;
    let (kind, count, cameras) = (scene.kind.file_name(), scene.count, scene.cameras);
    let server = serve(scene, &a.host, a.port)?;
    let addr = server.local_addr()?;
    match cameras {
        Some(n) => eprintln!("serving {} ({count} vertices) and {n} cameras from {}; Ctrl-C stops", kind, a.out.display()),
        None => eprintln!("serving {} ({count} vertices) from {} (no cameras.json); Ctrl-C stops", kind, a.out.display()),
    }
    println!("http://{addr}/");
    server.run()
}
