//! Camera geometry of the DA3 reference, ported faithfully and computed in f64.
//!
//! Conventions (spec f.1): OpenCV cameras (x right, y down, z forward); `extrinsics` are
//! **world-to-camera**; intrinsics are in pixels of the network input; quaternions are
//! (x, y, z, w), scalar last.
//!
//! - [`rotation`]: `quat_to_mat`, `mat_to_quat`, COLMAP's `qvec`, the OpenCV <-> OpenGL camera flip, the GS adapter's
//!   quaternion quirk, `affine_inverse`.
//! - [`pose_encoding`]: the 9-value camera encoding (CameraDec decode, CameraEnc input).
//! - [`extrinsics`]: `_normalize_extrinsics` and depth → world points.
//! - [`ray_pose`] + [`sampler`]: the ray-map → camera RANSAC solver and its random sources.
//! - [`sim3`]: the similarity group (compose, inverse, a 7-vector chart) that alignment and stitching use.
//! - [`umeyama`] (+ [`numpy_rng`]): Sim(3) pose alignment and the API's input-pose post-processing.
//! - [`sh_rotation`]: SH rotation matrices for degree <= 2 (e3nn conventions).
//! - [`quantile`]: the linear-interpolation quantile (numpy / torch), also as indices for tensor gathers.
//! - [`torch_sort`]: torch's CPU `argsort(descending=True)`, tie order included.

pub mod extrinsics;
pub mod numpy_rng;
pub mod pose_encoding;
pub mod quantile;
pub mod ray_pose;
pub mod rotation;
pub mod sampler;
pub mod sh_rotation;
pub mod sim3;
pub mod torch_sort;
pub mod umeyama;

pub use extrinsics::{depth_to_world_points, normalize_extrinsics};
pub use pose_encoding::{extri_intri_to_pose_encoding, pose_encoding_to_extri_intri};
pub use ray_pose::{ray_pose_cameras, solve_ray_pose, solve_ray_poses, RayPose};
pub use rotation::{affine_inverse, colmap_qvec, cv_gl_flip, gs_world_quaternion, mat_to_quat, quat_to_mat};
pub use sampler::{RansacSampler, RecordedPermutations, SeededSampler, DEFAULT_RANSAC_SEED};
pub use sh_rotation::{rotate_sh9, sh_rotation_matrices};
pub use umeyama::{align_poses_umeyama, align_to_input_extrinsics, gs_pose_scale, InputAlignment, Sim3, SimRansac};
