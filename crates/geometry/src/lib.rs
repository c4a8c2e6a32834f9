//! Geometry for endosfm: COLMAP camera models (projection, unprojection, analytic Jacobians,
//! validity domains, parameter strings) and rigid and similarity transforms (composition, inverse,
//! Umeyama alignment), and [`stats`], the one percentile and median of the workspace. The minimal
//! solvers and RANSAC live in `endosfm-estimators`.
//!
//! Conventions follow COLMAP: poses are `cam_from_world` (`x_cam = R x_world + t`), quaternions are
//! stored (w, x, y, z), image coordinates put the centre of the top-left pixel at (0.5, 0.5).
//!
//! ```
//! use endosfm_geometry::{Camera, Rigid3};
//! use nalgebra::{Vector2, Vector3};
//! let cam = Camera::from_params_str("OPENCV_FISHEYE", 1440, 1080,
//!     "717.21,717.48,735.36,552.80,-0.13893,-0.0012396,0.00091258,-4.07e-5").unwrap();
//! let uv = cam.project(&Vector3::new(0.3, -0.2, 1.0)).unwrap();
//! let ray = cam.unproject(&uv).unwrap();
//! assert!((ray - Vector3::new(0.3, -0.2, 1.0).normalize()).norm() < 1e-12);
//! assert!(cam.project(&Vector3::new(0.0, 0.0, -1.0)).is_none());
//! let pose = Rigid3::identity();
//! assert_eq!(pose.transform_point(&Vector3::x()), Vector3::x());
//! # let _ = Vector2::<f64>::zeros();
//! ```

#![deny(missing_docs)]
// `!(x > 0.0)` is used on purpose: unlike `x <= 0.0` it also rejects NaN.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

/// The nalgebra version the public API uses, for crates that do not depend on it directly.
pub use nalgebra;

mod camera;
mod camera_model;
pub mod stats;
mod transform;

pub use camera::{format_g17, Camera, CameraError, ProjectionJacobians, MAX_CAMERA_PARAMS};
pub use camera_model::{CameraModelId, UnknownCameraModel};
pub use transform::{rotation_angle_between, Rigid3, Sim3};
