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
//! - [`VideoCamera::resolve`]: the camera of the delivered frames from user parameters, a COLMAP
//!   cameras.txt or a default guess, following crop and resize.

pub mod camera;
pub mod error;
pub mod folder;
pub mod imgproc;
pub mod mask;
pub mod options;
pub mod output;
pub mod probe;
pub mod select;
pub mod source;
pub mod specular;
pub mod tools;

pub use camera::{camera_for_geometry, read_cameras_txt, CameraOrigin, CameraSpec, VideoCamera};
pub use error::{Result, VideoError};
pub use folder::natural_cmp;
pub use mask::{
    mask_iou, save_gray_png, Circle, EndoscopeMask, MaskAccumulator, MaskOptions, MaskOrigin,
    MaskShape,
};
pub use options::{parse_time, CropRect, DecodeOptions, FrameGeometry};
pub use output::{combined_mask, MaskWriter};
pub use probe::{probe, VideoInfo};
pub use select::{
    csv_line, write_frames_csv, DropReason, FrameDecision, FrameSelector, FramesCsvWriter,
    SelectionOptions, FRAMES_CSV_HEADER,
};
pub use source::{rgb_to_gray, DecodeReport, Frame, FrameSource, SourceKind};
pub use specular::{
    specular_pixels, specular_pixels_with, specularity_weight, specularity_weight_with,
    weight_to_gray, SpecularityParams, WeightMap,
};
pub use tools::FfmpegTools;

/// The `image` crate version this API uses (`GrayImage`, `RgbImage`).
pub use image;
