//! The outputs of a streamed run that span the whole sequence, built chunk by chunk so that memory stays bounded by
//! the chunk: a voxel-downsampled point cloud of at most `max_points` points, and the merged Gaussians, appended to
//! their `.ply` as each chunk is placed (only the header waits for the count).

use std::collections::HashMap;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use anyhow::{bail, ensure, Context, Result};
use nalgebra::{Matrix3, Vector3};

use super::align::Sim3;
use crate::atomic_file::temp_path;
use crate::geometry::rotation::{mat_to_quat, quat_to_mat};
use crate::geometry::sh_rotation::{rotate_sh9, sh_rotation_matrices};

/// Points averaged per voxel. When the voxels outnumber `max_points` the voxel edge doubles and the voxels merge,
/// so the cloud never holds more than `max_points` points, whatever the sequence's length.
pub struct VoxelCloud {
    pub voxel: f64,
    pub max_points: usize,
    cells: HashMap<[i64; 3], Cell>,
}

#[derive(Clone, Copy, Default)]
struct Cell {
    xyz: [f64; 3],
    rgb: [u64; 3],
    count: u64,
}

impl Cell {
    fn absorb(&mut self, other: &Cell) {
        for i in 0..3 {
            self.xyz[i] += other.xyz[i];
            self.rgb[i] += other.rgb[i];
        }
        self.count += other.count;
    }
}

impl VoxelCloud {
    pub fn new(voxel: f64, max_points: usize) -> Result<Self> {
        ensure!(voxel > 0.0 && voxel.is_finite(), "the voxel size must be positive (got {voxel})");
        ensure!(max_points >= 1, "--max-points must be at least 1");
        Ok(Self { voxel, max_points, cells: HashMap::new() })
    }

    fn key(&self, p: &[f64; 3]) -> [i64; 3] {
        p.map(|v| (v / self.voxel).floor() as i64)
    }

    pub fn add(&mut self, p: [f64; 3], rgb: [u8; 3]) {
        if !p.iter().all(|v| v.is_finite()) {
            return;
        }
        let key = self.key(&p);
        self.cells.entry(key).or_default().absorb(&Cell { xyz: p, rgb: rgb.map(u64::from), count: 1 });
        if self.cells.len() > self.max_points {
            self.coarsen();
        }
    }

    /// Doubles the voxel edge until the cloud fits.
    fn coarsen(&mut self) {
        while self.cells.len() > self.max_points {
            self.voxel *= 2.0;
            let old = std::mem::take(&mut self.cells);
            for cell in old.into_values() {
                let centre = cell.xyz.map(|v| v / cell.count as f64);
                let key = self.key(&centre);
                self.cells.entry(key).or_default().absorb(&cell);
            }
        }
    }

    pub fn len(&self) -> usize {
        self.cells.len()
    }

    pub fn is_empty(&self) -> bool {
        self.cells.is_empty()
    }

    /// The points (voxel means) in a fixed order (by voxel), with their mean colours.
    pub fn points(&self) -> (Vec<[f32; 3]>, Vec<[u8; 3]>) {
        let mut keys: Vec<&[i64; 3]> = self.cells.keys().collect();
        keys.sort_unstable();
        keys.iter()
            .map(|k| {
                let c = &self.cells[*k];
                let n = c.count as f64;
                (c.xyz.map(|v| (v / n) as f32), c.rgb.map(|v| ((v as f64 / n).round()) as u8))
            })
            .unzip()
    }
}

/// Gaussians written to a `.ply` as they come: records go to a temporary file, and `finish` writes the header with
/// the final count, appends the records and renames the result into place.
pub struct GaussianPlyWriter {
    dest: PathBuf,
    records_path: PathBuf,
    records: BufWriter<std::fs::File>,
    count: usize,
    sh_degree: Option<u32>,
}

/// One Gaussian as splat-wgpu's `Gaussians` holds it: linear scales, opacity in (0, 1), wxyz rotation, SH as
/// coefficient-major [k][rgb].
pub struct Splat<'a> {
    pub mean: [f32; 3],
    pub scales: [f32; 3],
    pub quat_wxyz: [f32; 4],
    pub opacity: f32,
    pub sh: &'a [[f32; 3]],
}

impl GaussianPlyWriter {
    pub fn create(dest: &Path) -> Result<Self> {
        let records_path = temp_path(&dest.with_extension("records"));
        let file = std::fs::File::create(&records_path).with_context(|| format!("cannot create {}", records_path.display()))?;
        Ok(Self { dest: dest.to_path_buf(), records_path, records: BufWriter::new(file), count: 0, sh_degree: None })
    }

    /// Appends one Gaussian (splat-wgpu's INRIA encoding, [`splat_wgpu::ply::encode_record`]).
    pub fn push(&mut self, s: &Splat<'_>) -> Result<()> {
        let k = s.sh.len();
        let degree = ((k as f64).sqrt() as u32).saturating_sub(1);
        ensure!(((degree + 1) * (degree + 1)) as usize == k, "a Gaussian with {k} SH coefficients per channel");
        match self.sh_degree {
            None => self.sh_degree = Some(degree),
            Some(d) if d != degree => bail!("Gaussians of SH degree {d} and {degree} in one file"),
            Some(_) => {}
        }
        let mut record = Vec::with_capacity((14 + 3 * k) * 4);
        splat_wgpu::ply::encode_record(&mut record, s.mean, s.scales, s.quat_wxyz, s.opacity, s.sh);
        self.records.write_all(&record)?;
        self.count += 1;
        Ok(())
    }

    pub fn count(&self) -> usize {
        self.count
    }

    /// Writes the file (header + records) atomically and removes the records file.
    pub fn finish(mut self) -> Result<PathBuf> {
        self.records.flush()?;
        let degree = self.sh_degree.context("no Gaussians to write")?;
        let head = splat_wgpu::ply::ply_header(self.count, degree, "Exported by nodrift3r (streamed)");
        let records_path = self.records_path.clone();
        let result = crate::atomic_file::write_atomically(&self.dest, |tmp| {
            let mut out = BufWriter::new(std::fs::File::create(tmp)?);
            out.write_all(head.as_bytes())?;
            std::io::copy(&mut std::fs::File::open(&records_path)?, &mut out)?;
            out.flush()?;
            Ok(())
        });
        let _ = std::fs::remove_file(&records_path);
        result.map(|_| self.dest.clone())
    }
}

impl Drop for GaussianPlyWriter {
    fn drop(&mut self) {
        // a writer dropped before `finish` (an error upstream) leaves nothing behind
        let _ = std::fs::remove_file(&self.records_path);
    }
}

/// Moves Gaussians of a chunk's frame into the world frame by `t` (x -> s·R·x + t): means like points, rotations
/// turned by R, scales times s, SH rotated by R (degrees up to 2, the heads' maximum).
pub struct SplatTransform {
    sim: Sim3,
    quat: [f64; 4],
    sh_blocks: Option<[nalgebra::DMatrix<f64>; 3]>,
}

impl SplatTransform {
    pub fn new(sim: &Sim3, sh_degree: u32) -> Result<Self> {
        ensure!(sh_degree <= 2, "streamed Gaussians of SH degree {sh_degree}: the SH rotation covers degrees up to 2");
        let [x, y, z, w] = mat_to_quat(&sim.rotation);
        let sh_blocks = (sh_degree > 0).then(|| sh_rotation_matrices(&sim.rotation));
        Ok(Self { sim: sim.clone(), quat: [w, x, y, z], sh_blocks })
    }

    pub fn mean(&self, m: [f32; 3]) -> [f32; 3] {
        let p = self.sim.apply(&Vector3::new(m[0] as f64, m[1] as f64, m[2] as f64));
        [p.x as f32, p.y as f32, p.z as f32]
    }

    pub fn scales(&self, s: [f32; 3]) -> [f32; 3] {
        s.map(|v| (v as f64 * self.sim.scale) as f32)
    }

    /// q' = q_R ⊗ q (wxyz).
    pub fn quat(&self, q: [f32; 4]) -> [f32; 4] {
        let [aw, ax, ay, az] = self.quat;
        let [bw, bx, by, bz] = q.map(|v| v as f64);
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ]
        .map(|v| v as f32)
    }

    /// Rotates one Gaussian's SH (coefficient-major [k][rgb]) in place.
    pub fn sh(&self, sh: &mut [[f32; 3]]) {
        let Some(d) = &self.sh_blocks else { return };
        for c in 0..3 {
            let mut coeffs = [0f64; 9];
            for (j, v) in sh.iter().enumerate() {
                coeffs[j] = v[c] as f64;
            }
            rotate_sh9(&mut coeffs, d);
            for (j, v) in sh.iter_mut().enumerate() {
                v[c] = coeffs[j] as f32;
            }
        }
    }
}

/// The rotation of a wxyz quaternion (for tests and checks).
pub fn quat_matrix(q: [f32; 4]) -> Matrix3<f64> {
    quat_to_mat([q[1] as f64, q[2] as f64, q[3] as f64, q[0] as f64])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_voxel_cloud_never_holds_more_than_its_bound_and_keeps_means() {
        let mut cloud = VoxelCloud::new(0.01, 100).unwrap();
        for i in 0..10_000 {
            let t = i as f64 / 10_000.0;
            cloud.add([t, 2.0 * t, 0.5], [10, 20, 30]);
            assert!(cloud.len() <= 100);
        }
        assert!(cloud.voxel > 0.01);
        let (xyz, rgb) = cloud.points();
        assert_eq!(xyz.len(), cloud.len());
        assert!(rgb.iter().all(|c| *c == [10, 20, 30]));
        // every point stays on the line y = 2x
        assert!(xyz.iter().all(|p| (p[1] - 2.0 * p[0]).abs() < 1e-4 && (p[2] - 0.5).abs() < 1e-6));
        // two points in one voxel average
        let mut two = VoxelCloud::new(1.0, 10).unwrap();
        two.add([0.2, 0.2, 0.2], [0, 0, 0]);
        two.add([0.4, 0.6, 0.8], [100, 200, 50]);
        let (xyz, rgb) = two.points();
        assert_eq!(xyz, vec![[0.3, 0.4, 0.5]]);
        assert_eq!(rgb, vec![[50, 100, 25]]);
    }

    #[test]
    fn streamed_gaussians_read_back_as_splat_wgpus_writer_writes_them() {
        let dir = std::env::temp_dir().join(format!("nodrift3r-gsply-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let sh = vec![[0.1f32, 0.2, 0.3], [0.01, 0.02, 0.03], [0.04, 0.05, 0.06], [0.07, 0.08, 0.09]];
        let g = splat_wgpu::Gaussians {
            means: vec![[1.0, 2.0, 3.0], [-1.0, 0.5, 4.0]],
            quats_wxyz: vec![[1.0, 0.0, 0.0, 0.0], [0.5, 0.5, 0.5, 0.5]],
            scales: vec![[0.1, 0.2, 0.3], [0.01, 0.02, 0.03]],
            opacities: vec![0.5, 0.9],
            sh: [sh.clone(), sh.clone()].concat(),
            sh_degree: 1,
        };
        let mut w = GaussianPlyWriter::create(&dir.join("g.ply")).unwrap();
        for i in 0..2 {
            w.push(&Splat { mean: g.means[i], scales: g.scales[i], quat_wxyz: g.quats_wxyz[i], opacity: g.opacities[i], sh: &g.sh[i * 4..i * 4 + 4] }).unwrap();
        }
        let path = w.finish().unwrap();
        // the records are byte for byte splat-wgpu's own encoding
        let body = |bytes: Vec<u8>| {
            let at = bytes.windows(11).position(|w| w == b"end_header\n").unwrap() + 11;
            bytes[at..].to_vec()
        };
        assert_eq!(body(std::fs::read(&path).unwrap()), body(splat_wgpu::ply::to_ply_bytes(&g).unwrap()));
        let back = splat_wgpu::ply::read_ply(&path).unwrap();
        assert_eq!(back.len(), 2);
        assert_eq!(back.sh_degree, 1);
        for i in 0..2 {
            for a in 0..3 {
                assert!((back.means[i][a] - g.means[i][a]).abs() < 1e-6);
                assert!((back.scales[i][a] - g.scales[i][a]).abs() < 1e-6);
            }
            assert!((back.opacities[i] - g.opacities[i]).abs() < 1e-6);
        }
        // nothing else is left in the folder
        assert_eq!(std::fs::read_dir(&dir).unwrap().count(), 1);
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_splat_transform_moves_means_rotations_and_scales_with_the_similarity() {
        let sim = Sim3 { rotation: *nalgebra::Rotation3::from_euler_angles(0.3, -0.2, 0.9).matrix(), translation: Vector3::new(1.0, -2.0, 0.5), scale: 1.7 };
        let t = SplatTransform::new(&sim, 0).unwrap();
        let m = t.mean([0.5, 1.0, -1.0]);
        let expected = sim.rotation * Vector3::new(0.5, 1.0, -1.0) * 1.7 + sim.translation;
        assert!((Vector3::new(m[0] as f64, m[1] as f64, m[2] as f64) - expected).norm() < 1e-5);
        let q = [0.9f32, 0.1, -0.3, 0.2];
        let n = q.iter().map(|v| v * v).sum::<f32>().sqrt();
        let q = q.map(|v| v / n);
        assert!((quat_matrix(t.quat(q)) - sim.rotation * quat_matrix(q)).abs().max() < 1e-5);
        assert_eq!(t.scales([1.0, 2.0, 3.0]), [1.7, 3.4, 5.1].map(|v: f64| v as f32));
        assert!(SplatTransform::new(&sim, 3).is_err());
    }
}
