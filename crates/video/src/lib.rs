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
//! - [`MaskWriter`]: `--save-masks` output (endoscope mask, specularity pictures, COLMAP masks).
//!
//! One ingestion pass, as `endosfm extract` runs it:
//!
//! ```no_run
//! use endosfm_video::*;
//! # fn main() -> Result<()> {
//! let decode = DecodeOptions { max_side: Some(640), ..Default::default() };
//! let mut src = FrameSource::open("clip.mp4".as_ref(), &decode)?;
//! let camera = VideoCamera::resolve(&CameraSpec::Guess, src.geometry())?; // warns: a guess
//! // The mask from the first 30 frames, which come back for processing.
//! let (mask, first) = EndoscopeMask::detect_from_first(&mut src, 30, &MaskOptions::default())?;
//! let mut selector = FrameSelector::new(SelectionOptions::default()).with_mask(mask.mask.clone());
//! let mut log = FramesCsvWriter::create("out/frames.csv".as_ref())?;
//! let masks = MaskWriter::new("out/masks".as_ref())?;
//! masks.write_endoscope(&mask)?;
//! let mut process = |(frame, decision): (Frame, FrameDecision)| -> Result<()> {
//!     log.write(&decision)?;
//!     if !decision.kept() {
//!         return Ok(());
//!     }
//!     let weights = specularity_weight(&frame.gray); // drop keypoints where weight is high
//!     masks.write_frame(&frame.image_name(), &mask, &specular_pixels(&frame.gray), &weights)?;
//!     // ... extract features on frame.gray where mask.contains(x, y), with `camera.camera` ...
//!     Ok(())
//! };
//! // A frame is decided once the frames after it in its blur window are in; the last ones
//! // when the stream ends.
//! for frame in first.into_iter().map(Ok).chain(&mut src) {
//!     selector.push(frame?).into_iter().try_for_each(&mut process)?;
//! }
//! selector.finish().into_iter().try_for_each(&mut process)?;
//! log.finish()?;
//! if src.report().truncated {
//!     eprintln!("the video broke off; kept what was decoded");
//! }
//! # let _ = camera; Ok(()) }
//! ```

#![deny(missing_docs)]

mod camera;
mod error;
mod folder;
mod imgproc;
mod mask;
mod options;
mod output;
mod probe;
mod seek;
mod select;
mod source;
mod specular;
mod tools;

pub use camera::{camera_for_geometry, read_cameras_txt, CameraOrigin, CameraSpec, VideoCamera};
pub use error::{Result, VideoError};
pub use folder::{list_images, natural_cmp};
pub use mask::{
    mask_iou, save_gray_png, Circle, EndoscopeMask, MaskAccumulator, MaskOptions, MaskOrigin,
    MaskShape,
};
pub use options::{parse_time, CropRect, DecodeOptions, FrameGeometry};
pub use output::{combined_mask, MaskWriter};
pub use probe::{probe, VideoInfo};
pub use seek::NO_SEEK_ENV;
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
