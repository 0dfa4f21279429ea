//! A minimal HTTP/1.1 file server on std's TcpListener (GET/HEAD, one thread per connection, `Connection:
//! close`): the page is a handful of static files and two data files, so a dependency would buy nothing.

use anyhow::{bail, Result};
use std::io::{BufRead, BufReader, Write};
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::sync::Arc;

use super::assets;
use super::scene::SceneFiles;

pub struct Server {
    listener: TcpListener,
    scene: Arc<SceneFiles>,
}

/// Binds `host:port` (port 0: a free one); a port in use is an error naming it.
pub fn serve(scene: SceneFiles, host: &str, port: u16) -> Result<Server> {
    let listener = match TcpListener::bind((host, port)) {
        Ok(l) => l,
        Err(e) if e.kind() == std::io::ErrorKind::AddrInUse => {
            bail!("port {port} on {host} is already in use; pick another with --port (--port 0 takes a free one)")
        }
        Err(e) => bail!("cannot listen on {host}:{port}: {e}"),
    };
    Ok(Server { listener, scene: Arc::new(scene) })
}

impl Server {
    pub fn local_addr(&self) -> Result<SocketAddr> {
        Ok(self.listener.local_addr()?)
    }

    /// Serves until the process ends (Ctrl-C).
    pub fn run(self) -> ! {
        for stream in self.listener.incoming() {
            match stream {
                Ok(s) => {
                    let scene = Arc::clone(&self.scene);
                    std::thread::spawn(move || {
                        if let Err(e) = handle(s, &scene) {
                            eprintln!("view: {e}");
                        }
                    });
                }
                Err(e) => eprintln!("view: accept failed: {e}"),
            }
        }
        unreachable!("TcpListener::incoming never ends")
    }
}

struct Response {
    status: &'static str,
    content_type: &'static str,
    body: Vec<u8>,
}

impl Response {
    fn ok(content_type: &'static str, body: Vec<u8>) -> Self {
        Self { status: "200 OK", content_type, body }
    }
    fn error(status: &'static str) -> Self {
        Self { status, content_type: "text/plain; charset=utf-8", body: format!("{status}\n").into_bytes() }
    }
}

/// The whole routing table: page assets, the manifest, and the allow-listed files of OUT.
fn route(path: &str, scene: &SceneFiles) -> Response {
    let path = path.split(['?', '#']).next().unwrap_or("");
    if path == "/scene.json" {
        return Response::ok("application/json", scene.manifest().to_string().into_bytes());
    }
    if let Some(name) = path.strip_prefix("/scene/") {
        // exact names only: no decoding, no joining of user text onto a path
        let Some(&name) = scene.served_names().iter().find(|n| **n == name) else { return Response::error("404 Not Found") };
        let kind = if name.ends_with(".json") { "application/json" } else { "application/octet-stream" };
        return match std::fs::read(scene.dir.join(name)) {
            Ok(bytes) => Response::ok(kind, bytes),
            Err(_) => Response::error("404 Not Found"),
        };
    }
    match assets::find(path) {
        Some(a) => Response::ok(a.content_type, a.bytes.to_vec()),
        None => Response::error("404 Not Found"),
    }
}

fn handle(stream: TcpStream, scene: &SceneFiles) -> Result<()> {
    stream.set_read_timeout(Some(std::time::Duration::from_secs(30)))?;
    let mut reader = BufReader::new(stream.try_clone()?);
    let mut request_line = String::new();
    reader.read_line(&mut request_line)?;
    // drain the headers (bounded), nothing in them changes the answer
    let mut line = String::new();
    for _ in 0..100 {
        line.clear();
        if reader.read_line(&mut line)? == 0 || line == "\r\n" || line == "\n" {
            break;
        }
    }
    let mut parts = request_line.split_whitespace();
    let (method, target) = (parts.next().unwrap_or(""), parts.next().unwrap_or(""));
    let resp = match method {
        "GET" | "HEAD" => route(target, scene),
        _ => Response::error("405 Method Not Allowed"),
    };
    let mut out = stream;
    write!(
        out,
        "HTTP/1.1 {}\r\nContent-Type: {}\r\nContent-Length: {}\r\nCache-Control: no-store\r\nConnection: close\r\n\r\n",
        resp.status,
        resp.content_type,
        resp.body.len()
    )?;
    if method != "HEAD" {
        out.write_all(&resp.body)?;
    }
    out.flush()?;
    Ok(())
}
