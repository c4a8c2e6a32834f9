//! endosfm-video: video ingestion for endoscopy structure from motion.
//!
//! - [`FrameSource`]: decoding of any video ffmpeg reads (through the ffmpeg CLI, stored
//!   orientation, audio ignored) or of an image folder, streamed through a bounded queue, with
//!   start/end time, frame step, target fps, crop and resize ([`DecodeOptions`]).
//! - [`FrameSelector`]: drops blurred, badly exposed and static frames, with a reason per frame
//!   ([`write_frames_csv`]).
//! - [`EndoscopeMask`]: the valid image region (black border, image circle or octagon, static
//!   overlays), detected or read from a PNG.
//! - [`specularity_weight`] / [`specular_pixels`]: the E-SuperPoint specularity mask.
//! - [`resolve_camera`]: the camera of the delivered frames from user parameters, a COLMAP
//!   cameras.txt or a default guess, following crop and resize.

pub mod error;
pub mod folder;
pub mod options;
pub mod probe;
pub mod source;
pub mod tools;

pub use error::{Result, VideoError};
pub use folder::natural_cmp;
pub use options::{parse_time, CropRect, DecodeOptions, FrameGeometry};
pub use probe::{probe, VideoInfo};
pub use source::{rgb_to_gray, DecodeReport, Frame, FrameSource, SourceKind};
pub use tools::FfmpegTools;
