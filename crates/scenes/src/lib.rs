//! endosfm-scenes: procedural synthetic colonoscopy scenes with exact ground truth.
//!
//! A scene ([`SceneSpec`], TOML in `scenes/*.toml`) defines a colon (centerline spline, radius
//! profile, haustral folds, taeniae, optional wall motion: a peristaltic wave and segmental
//! contractions, [`DeformationTruth`]), its tissue (albedo, vessels,
//! micro-relief, specular), co-located spot lights, a camera (any COLMAP model through
//! [`endosfm_geometry::Camera`]) and sensor, and a trajectory. [`Scene`] tessellates the wall
//! into the mesh that is both rendered and exported, [`Renderer`] renders frames with depth and
//! highlight masks, [`GroundTruth`] holds 3D points sampled with their true tracks, and [`render_scene`]
//! writes everything (PNG, MP4, depth, poses, COLMAP model, PLY mesh). [`realism`] measures how
//! close renders come to real endoscopy frames (image statistics per frame and per sequence).
//!
//! Everything is seeded: the same scene and seed give the same bytes.

#![deny(missing_docs)]

mod centerline;
mod deformation;
mod ground_truth;
mod material;
mod noise;
mod output;
pub mod realism;
mod render;
mod spec;
mod trajectory;
mod tube;

use std::path::PathBuf;

pub use centerline::{AxisFrame, Centerline};
pub use deformation::{DeformationSpecJson, DeformationTruth, FrameDeformation, RingFrame};
pub use ground_truth::{GroundTruth, Observation, TrackedPoint};
pub use material::{Material, SurfaceSample};
pub use output::{frame_name, render_scene, RenderOptions, RenderSummary, DEPTH_UNIT_MM};
pub use render::{Frame, Renderer, Scene};
pub use spec::{
    BundledScene, CameraSpec, CenterlineSpec, ContractionSpec, DeformationSpec, ExcursionSpec,
    FoldSpec, GeometrySpec, GroundTruthSpec, LightSpec, MaterialSpec, SceneSpec, SensorSpec,
    ShakeSpec, TaeniaeSpec, TrajectorySpec, VesselSpec, BUNDLED,
};
pub use trajectory::Trajectory;
pub use tube::{Hit, Mesh, Tube};

/// Errors of scene loading, rendering and writing.
#[derive(Debug, thiserror::Error)]
pub enum SceneError {
    /// The TOML does not parse or does not match the schema.
    #[error("{file}:{line}:{column}: {message}")]
    Parse {
        /// The TOML file.
        file: String,
        /// Line of the error (1-based).
        line: usize,
        /// Column of the error (1-based).
        column: usize,
        /// What is wrong.
        message: String,
    },
    /// A field has a value the renderer cannot use.
    #[error("{file}: field '{field}': {message}")]
    Invalid {
        /// The TOML file.
        file: String,
        /// The field.
        field: String,
        /// What is wrong with its value.
        message: String,
    },
    /// Reading or writing a file failed.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// Encoding an image failed.
    #[error("{path}: {source}")]
    Image {
        /// The image file.
        path: PathBuf,
        /// The encoder's error.
        source: image::ImageError,
    },
    /// The ffmpeg CLI failed or is missing.
    #[error("ffmpeg: {0}")]
    Ffmpeg(String),
    /// Writing the ground-truth COLMAP model failed.
    #[error("COLMAP model {path}: {message}")]
    Colmap {
        /// The model folder.
        path: PathBuf,
        /// What failed.
        message: String,
    },
}
