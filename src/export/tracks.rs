//! Multi-view tracks for points lifted from per-view depth: which other views see each point, and where.
//!
//! A point lifted from pixel `p` of view `o` is observed by `o` at `p` and by every other view `v` where
//! - it lies in front of `v` (camera z > 0),
//! - it projects inside `v`'s depth grid: `0 <= x <= width - 1`, `0 <= y <= height - 1` (pixel `(col, row)` sits at
//!   image coordinates `(col, row)`, the convention DA3's lifting and [`crate::geometry::extrinsics`] use), and
//! - `v`'s own depth confirms it: `|z - D_v(x, y)| <= rel_tol * D_v(x, y)`, `D_v` interpolated bilinearly from the
//!   four surrounding pixels, all of which must hold a finite depth > 0 (a caller masks pixels it does not trust,
//!   e.g. low confidence, with NaN).
//!
//! Bilinear rather than nearest: the projection lands between pixel centres, and on a slanted surface the depth
//! changes by `|dD/dx|` per pixel, so the nearest pixel's depth is off by up to half of that (on a wall seen at 70°
//! with a 100 px focal length that is already ~1.4 % of the depth, past a 1 % tolerance), while the bilinear value
//! is exact to second order. On the synthetic room with exact depth (tests/exports_scene.rs), nearest-pixel lookup
//! keeps 84.8 % of the true observations, bilinear 99.8 %. Across a depth edge the four taps mix foreground and background and the interpolated
//! depth agrees with neither, so the observation is dropped there: the conservative side (an occluded point never
//! joins a view through an edge pixel).
//!
//! Each observation's pixel is the point's exact projection into that view (for the view it was lifted from, the
//! pixel it was lifted from, which is its projection too), so a model built from these tracks has zero reprojection
//! error as written. Cost: one 3x4 transform, one division and four depth reads per (point, view) pair, split
//! over points with rayon.

use anyhow::{ensure, Result};
use nalgebra::{Matrix3, Matrix3x4, Vector4};
use rayon::prelude::*;

/// The relative depth tolerance the exports use: 1 %. Occluders are typically well over 1 % of the depth in front of
/// what they hide, while two views of the same surface agree to well under it when depth and cameras are consistent
/// (exact geometry and bilinear lookup agree to ~1e-4 except at grazing angles); a looser tolerance would admit
/// points that sit just in front of a surface (a thin object on a table).
pub const TRACK_REL_TOL: f64 = 0.01;

/// A view as the track check sees it.
#[derive(Debug, Clone, Copy)]
pub struct ViewGeometry<'a> {
    /// world-to-camera `[R | t]` (OpenCV axes)
    pub w2c: Matrix3x4<f64>,
    /// pixel intrinsics at `width` x `height`
    pub k: Matrix3<f64>,
    pub width: usize,
    pub height: usize,
    /// z-depth per pixel, row-major; anything not finite and > 0 never confirms an observation
    pub depth: &'a [f32],
}

/// One observation: (view index, pixel `[x, y]` in that view's image coordinates).
pub type Observation = (usize, [f64; 2]);

/// The bilinear depth of `depth` (row-major `width` x `height`) at `(x, y)` inside the grid, `None` unless all four
/// taps hold a finite depth > 0.
fn bilinear(depth: &[f32], width: usize, height: usize, x: f64, y: f64) -> Option<f64> {
    let (x0, y0) = ((x.floor() as usize).min(width.saturating_sub(2)), (y.floor() as usize).min(height.saturating_sub(2)));
    let (x1, y1) = ((x0 + 1).min(width - 1), (y0 + 1).min(height - 1));
    let (ax, ay) = (x - x0 as f64, y - y0 as f64);
    let tap = |c: usize, r: usize| {
        let d = depth[r * width + c];
        (d.is_finite() && d > 0.0).then_some(d as f64)
    };
    let (d00, d10, d01, d11) = (tap(x0, y0)?, tap(x1, y0)?, tap(x0, y1)?, tap(x1, y1)?);
    Some((1.0 - ay) * ((1.0 - ax) * d00 + ax * d10) + ay * ((1.0 - ax) * d01 + ax * d11))
}

/// Per point, its track: the view it was lifted from first (`origin[j] = (view, row * width + column)`, at
/// `[column, row]`), then every other view that confirms it (see the module docs), in view order.
pub fn multiview_tracks(
    points: &[[f32; 3]],
    origin: &[(usize, usize)],
    views: &[ViewGeometry],
    rel_tol: f64,
) -> Result<Vec<Vec<Observation>>> {
    ensure!(points.len() == origin.len(), "{} points but {} origins", points.len(), origin.len());
    ensure!(rel_tol.is_finite() && rel_tol >= 0.0, "the relative depth tolerance {rel_tol} is not a finite value >= 0");
    for (i, v) in views.iter().enumerate() {
        ensure!(v.width > 0 && v.height > 0, "view {i} has an empty image");
        ensure!(v.depth.len() == v.width * v.height, "view {i}: {} depth values for {}x{}", v.depth.len(), v.width, v.height);
    }
    if let Some((j, &(o, p))) = origin.iter().enumerate().find(|(_, &(o, p))| o >= views.len() || p >= views[o].depth.len()) {
        anyhow::bail!("point {j} is lifted from pixel {p} of view {o}, which does not exist");
    }
    // K [R | t]: its last row is the camera z when K's is (0, 0, 1), but the division below does not rely on that
    let cams: Vec<(Matrix3x4<f64>, Matrix3x4<f64>)> = views.iter().map(|v| (v.w2c, v.k * v.w2c)).collect();
    Ok(points
        .par_iter()
        .zip(origin)
        .map(|(xyz, &(o, p))| {
            let w = views[o].width;
            let mut track = vec![(o, [(p % w) as f64, (p / w) as f64])];
            let x = Vector4::new(xyz[0] as f64, xyz[1] as f64, xyz[2] as f64, 1.0);
            for (i, (v, (w2c, proj))) in views.iter().zip(&cams).enumerate() {
                if i == o {
                    continue;
                }
                let z = w2c.row(2).dot(&x.transpose());
                if !(z > 0.0 && z.is_finite()) {
                    continue;
                }
                let h = proj * x;
                let (u, vv) = (h[0] / h[2], h[1] / h[2]);
                if !(u >= 0.0 && u <= (v.width - 1) as f64 && vv >= 0.0 && vv <= (v.height - 1) as f64) {
                    continue;
                }
                if let Some(d) = bilinear(v.depth, v.width, v.height, u, vv) {
                    if (z - d).abs() <= rel_tol * d {
                        track.push((i, [u, vv]));
                    }
                }
            }
            track
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    const W: usize = 64;
    const H: usize = 48;

    fn k() -> Matrix3<f64> {
        Matrix3::new(50.0, 0.0, 32.0, 0.0, 50.0, 24.0, 0.0, 0.0, 1.0)
    }

    /// A camera at `centre` looking down +z (identity rotation).
    fn w2c_at(centre: [f64; 3]) -> Matrix3x4<f64> {
        let mut m = Matrix3x4::identity();
        m.set_column(3, &-Vector3::from(centre));
        m
    }

    fn view(w2c: Matrix3x4<f64>, depth: &[f32]) -> ViewGeometry<'_> {
        ViewGeometry { w2c, k: k(), width: W, height: H, depth }
    }

    /// The pixel index of `xyz` in view `w2c`, rounded (where a point "was lifted from").
    fn pixel_of(w2c: &Matrix3x4<f64>, xyz: [f32; 3]) -> usize {
        let h = k() * w2c * Vector4::new(xyz[0] as f64, xyz[1] as f64, xyz[2] as f64, 1.0);
        (h[1] / h[2]).round() as usize * W + (h[0] / h[2]).round() as usize
    }

    /// Cameras A (origin) and B (1 m to the right), both facing the wall z = 5, whose depth both see everywhere.
    fn two_cameras(wall: &[f32]) -> Vec<ViewGeometry<'_>> {
        vec![view(w2c_at([0.0; 3]), wall), view(w2c_at([1.0, 0.0, 0.0]), wall)]
    }

    fn tracks_of(points: &[[f32; 3]], views: &[ViewGeometry]) -> Vec<Vec<Observation>> {
        let origin: Vec<_> = points.iter().map(|&p| (0, pixel_of(&views[0].w2c, p))).collect();
        multiview_tracks(points, &origin, views, TRACK_REL_TOL).unwrap()
    }

    #[test]
    fn a_point_on_the_wall_is_seen_by_both_at_its_projection() {
        let wall = vec![5.0f32; W * H];
        let views = two_cameras(&wall);
        let xyz = [0.5f32, 0.2, 5.0];
        let t = &tracks_of(&[xyz], &views)[0];
        assert_eq!(t.len(), 2, "{t:?}");
        // A: the pixel it was lifted from (32 + 50 * 0.1 = 37, 24 + 50 * 0.04 = 26); B: its exact projection
        assert_eq!(t[0], (0, [37.0, 26.0]));
        assert_eq!(t[1].0, 1);
        let want = [32.0 + 50.0 * (0.5 - 1.0) / 5.0, 24.0 + 50.0 * 0.2f32 as f64 / 5.0];
        assert!((0..2).all(|i| (t[1].1[i] - want[i]).abs() < 1e-5), "{:?} vs {want:?}", t[1].1);
    }

    #[test]
    fn an_occluded_point_keeps_only_its_own_view() {
        let wall = vec![5.0f32; W * H];
        let views = two_cameras(&wall);
        // behind B's wall (8 m against B's 5 m): its depth disagrees
        assert_eq!(tracks_of(&[[0.5, 0.2, 8.0]], &views)[0].len(), 1);
        // within 1 %: 5.04 against 5 is confirmed, 5.06 is not
        let t = tracks_of(&[[0.5, 0.2, 5.04], [0.5, 0.2, 5.06], [0.5, 0.2, 4.96], [0.5, 0.2, 4.94]], &views);
        assert_eq!(t.iter().map(Vec::len).collect::<Vec<_>>(), [2, 1, 2, 1]);
    }

    #[test]
    fn a_point_outside_the_image_keeps_only_its_own_view() {
        let wall = vec![5.0f32; W * H];
        let views = two_cameras(&wall);
        // x = -2.5: A sees it at column 7, B at 32 + 50 * (-3.5 / 5) = -3
        let t = &tracks_of(&[[-2.5, 0.0, 5.0]], &views)[0];
        assert_eq!(t.len(), 1, "{t:?}");
        assert_eq!(t[0], (0, [7.0, 24.0]));
    }

    #[test]
    fn a_point_behind_a_camera_is_not_seen_by_it() {
        let wall = vec![5.0f32; W * H];
        // C at z = 10 facing +z: the point is 5 m behind it, where the mirrored projection lands inside the image
        // and |z| equals C's depth, so only the sign rules it out
        let mut views = two_cameras(&wall);
        views.push(view(w2c_at([0.0, 0.0, 10.0]), &wall));
        let t = &tracks_of(&[[0.5, 0.2, 5.0]], &views)[0];
        assert_eq!(t.iter().map(|o| o.0).collect::<Vec<_>>(), [0, 1], "{t:?}");
    }

    #[test]
    fn untrusted_or_missing_depth_never_confirms() {
        let mut wall = vec![5.0f32; W * H];
        let xyz = [0.5f32, 0.2, 5.0];
        // B sees it at (27, 26) exactly: a NaN tap among the four around it drops the observation
        wall[26 * W + 28] = f32::NAN;
        let views = two_cameras(&wall);
        assert_eq!(tracks_of(&[xyz], &views)[0].len(), 1);
        let zeros = vec![0.0f32; W * H];
        let views = vec![view(w2c_at([0.0; 3]), &wall), view(w2c_at([1.0, 0.0, 0.0]), &zeros)];
        assert_eq!(tracks_of(&[xyz], &views)[0].len(), 1);
    }

    #[test]
    fn a_slanted_wall_is_confirmed_between_pixel_centres() {
        // B sees the plane z = 5 + x (45°): depth at pixel (c, r) of a camera at the origin is 5 / (1 - (c - 32) / 50)
        let slant: Vec<f32> = (0..W * H).map(|p| (5.0 / (1.0 - ((p % W) as f64 - 32.0) / 50.0)) as f32).collect();
        let flat = vec![5.0f32; W * H];
        let views = vec![view(w2c_at([0.0, 0.0, -0.3]), &flat), view(w2c_at([0.0; 3]), &slant)];
        // a point on the slanted plane, projecting into B at column 32 + 50 * 0.3 / 5.3 = 34.83: between centres
        let xyz = [0.3f32, 0.0, 5.3];
        let origin = [(0, 24 * W + 34)];
        let t = &multiview_tracks(&[xyz], &origin, &views, TRACK_REL_TOL).unwrap()[0];
        assert_eq!(t.len(), 2, "{t:?}");
        assert!((t[1].1[0] - (32.0 + 50.0 * 0.3 / 5.3)).abs() < 1e-5);
    }

    #[test]
    fn inconsistent_inputs_are_errors() {
        let wall = vec![5.0f32; W * H];
        let views = two_cameras(&wall);
        assert!(multiview_tracks(&[[0.0; 3]], &[], &views, 0.01).is_err());
        assert!(multiview_tracks(&[[0.0; 3]], &[(2, 0)], &views, 0.01).is_err());
        assert!(multiview_tracks(&[[0.0; 3]], &[(0, W * H)], &views, 0.01).is_err());
        assert!(multiview_tracks(&[[0.0; 3]], &[(0, 0)], &views, f64::NAN).is_err());
        let short = vec![5.0f32; 3];
        assert!(multiview_tracks(&[[0.0; 3]], &[(0, 0)], &[view(w2c_at([0.0; 3]), &short)], 0.01).is_err());
    }
}
