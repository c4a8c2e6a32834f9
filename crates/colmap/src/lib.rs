//! endosfm-colmap: COLMAP database, model files (binary and text) and PLY point clouds.
//!
//! - [`Database`]: the COLMAP 4.x SQLite schema, typed reads, transactional batched writes;
//!   reads COLMAP 3.x databases too.
//! - [`Reconstruction`]: the in-memory sparse model as COLMAP files hold it (cameras, images with
//!   2D points, 3D points with tracks, rigs and frames), with COLMAP binary/text reading and
//!   writing. The incremental mapper works on its own `endosfm_sfm::mapper::Segment` and converts
//!   each finished segment into a `Reconstruction` for writing; localisation, chunk merging and
//!   the model commands read, edit and write `Reconstruction`s.
//! - [`Keypoints`], [`Descriptors`], [`Matches`], [`TwoViewGeometry`]: the feature containers
//!   stored in the database, with their COLMAP blob layouts.
//! - [`ColorAccumulator`]: point colours from the images (COLMAP's bilinear mean over observations).
//! - [`ply`]: point clouds as COLMAP writes them (binary little-endian or ASCII), with
//!   inspection statistics and a rendered preview.
//! - [`fuzzing`]: the fuzz targets' bodies (cargo-fuzz in `fuzz/`, the stable harness in
//!   `tests/fuzz_stable.rs`).
//!
//! Conventions are COLMAP's: poses are `cam_from_world`, quaternions (w, x, y, z), image
//! coordinates put the centre of the top-left pixel at (0.5, 0.5).

#![deny(missing_docs)]

mod bytes;
mod colors;
mod database;
mod error;
mod features;
pub mod fuzzing;
mod model;
pub mod ply;
mod reconstruction;

pub use colors::{sample_bilinear, ColorAccumulator};
pub use database::{
    image_ids_from_pair_id, pair_id, CountStats, Database, DbImage, DbStats, RigFrameState,
    SchemaInfo, SchemaLayout, Writer, COLMAP_USER_VERSION, DETECTED_KEYPOINTS_TABLE,
    MAX_NUM_IMAGES, VERIFIED_GEOMETRIES_TABLE,
};
pub use error::{Error, IoError, Result, SqliteError};
pub use features::{
    DbCamera, DescriptorType, Descriptors, Keypoints, Matches, TwoViewConfig, TwoViewGeometry,
    PIXEL_CENTER_OFFSET,
};
pub use model::{detect_format, BinaryModelBytes, ModelFormat};
pub use reconstruction::{
    Frame, Image, Point2D, Point3D, Reconstruction, Rig, SensorId, SensorType, TrackElement,
};
