//! `nodrift3r view OUT/`: a local web page that shows a reconstruction's Gaussians (or points) with its cameras.
//!
//! The server (`http`) hands out the page (`assets`, built into the binary) and, from OUT, only the scene file and
//! `cameras.json` (`scene`); everything else, including any path that is not one of those names, is a 404.
//! The page draws the splats with its own WebGL2 renderer (`assets/splats.js`).

pub mod assets;
pub mod cli;
pub mod http;
pub mod scene;

pub use http::{serve, Server};
pub use scene::{SceneFiles, SceneKind};
