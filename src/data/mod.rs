//! Posed multi-view datasets for fine-tuning and evaluation.
//!
//! A *scene* is an ordered sequence of frames (temporal order: what the viewpoint scheduler's intervals count),
//! each an image file with its pinhole camera in OpenCV axes. One reader per on-disk format lives in `formats/`;
//! `dataset` finds scenes in folders and list files and checks them before training starts.

use std::path::PathBuf;

use nalgebra::{Matrix3, Matrix4};

pub mod dataset;
pub mod formats;
pub mod synthetic;

/// One posed frame. Intrinsics are in pixels of the image as stored on disk (`width` x `height`).
#[derive(Clone, Debug, PartialEq)]
pub struct Frame {
    /// unique within the scene (file stem or the format's image name)
    pub name: String,
    pub image: PathBuf,
    pub width: usize,
    pub height: usize,
    /// pixel intrinsics [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] at `width` x `height`
    pub k: Matrix3<f64>,
    /// world-to-camera, OpenCV axes (x right, y down, z forward)
    pub w2c: Matrix4<f64>,
}

#[derive(Clone, Debug)]
pub struct Scene {
    /// for messages, logs and cache file names
    pub name: String,
    /// the folder (or camera file) the scene was read from
    pub source: PathBuf,
    /// in temporal order
    pub frames: Vec<Frame>,
}
