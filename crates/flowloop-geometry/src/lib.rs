//! The shared geometry vocabulary: rigid and similarity transforms, cameras, trajectories.
//!
//! # Conventions (stated once, used everywhere)
//!
//! - **Frames** are named `a_from_b`: `world_from_cam` maps a point expressed in the camera frame
//!   into the world frame, `p_world = world_from_cam * p_cam`. Composition reads right to left:
//!   `world_from_b = world_from_a * a_from_b`.
//! - **Camera frame**: x right, y down, z forward (OpenCV / KITTI / Rerun `RDF`).
//! - **Quaternions** are stored as nalgebra [`UnitQuaternion`](na::UnitQuaternion). In every text format this crate
//!   reads or writes, the order is **`qx qy qz qw`** (scalar last), as TUM and TartanAir use.
//! - **Tangent vectors** of [`Se3`] are `[rho; omega]` (translation part first, then rotation,
//!   as Sophus and kornia do); those of [`Sim3`] are `[rho; omega; sigma]` with `sigma = ln(scale)`.
//! - **Perturbations** are on the right: `x ⊕ δ = x · exp(δ)`, `y ⊖ x = log(x⁻¹ · y)`.
//!
//! The math crate is re-exported as [`na`] so downstream code uses the same nalgebra version.

pub use nalgebra as na;

mod camera;
mod lie;
mod trajectory;
mod umeyama;

pub use camera::{CameraError, Distortion, PinholeIntrinsics, intrinsics_layer};
pub use lie::{Se3, Sim3, skew, so3_exp, so3_log, so3_right_jacobian, so3_right_jacobian_inv};
pub use trajectory::Trajectory;
pub use umeyama::{Umeyama, UmeyamaError, umeyama};

/// 3-vector of `f64`.
pub type Vec3 = na::Vector3<f64>;
/// 3x3 matrix of `f64`.
pub type Mat3 = na::Matrix3<f64>;
/// 6-vector of `f64` (an [`Se3`] tangent vector `[rho; omega]`).
pub type Vec6 = na::Vector6<f64>;
/// 6x6 matrix of `f64`.
pub type Mat6 = na::Matrix6<f64>;
/// 7-vector of `f64` (a [`Sim3`] tangent vector `[rho; omega; sigma]`).
pub type Vec7 = na::SVector<f64, 7>;
/// 7x7 matrix of `f64`.
pub type Mat7 = na::SMatrix<f64, 7, 7>;
/// Unit quaternion of `f64`.
pub type Quat = na::UnitQuaternion<f64>;
