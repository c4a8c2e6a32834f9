//! Geometry for endosfm: COLMAP camera models (projection, unprojection, analytic Jacobians),
//! rigid and similarity transforms, and (later) minimal solvers and RANSAC.
//!
//! Conventions follow COLMAP: poses are `cam_from_world`, quaternions are stored (w, x, y, z),
//! image coordinates put the centre of the top-left pixel at (0.5, 0.5).

pub mod camera_model;

pub use camera_model::{CameraModelId, UnknownCameraModel};
