//! endosfm-controllers: the pipeline's stages over a COLMAP database.
//!
//! The stage crates (`endosfm-features`, `endosfm-matching`, `endosfm-sfm`) hold algorithms on
//! in-memory data; a controller here reads what its stage needs from the database, decodes the
//! frames, runs the algorithm with the caller's [`endosfm_progress::Progress`] and writes the
//! results back.
//!
//! * [`extract`]: feature extraction (frames decoded, the extractor run on each, the features,
//!   masks, frames.csv and the run record written; resumable).
//! * [`mapper_input`]: the mapper's input (cameras, images, keypoints, verified inliers).
//! * [`matching`]: matching (a database as the stage's feature source and match store: one
//!   image's descriptors read at a time, a chunk of pairs written per transaction) and what its
//!   metrics evaluate.
//! * [`refine`]: sub-pixel keypoint refinement (pairs and keypoints read, frames streamed, the
//!   solve, one write).

#![deny(missing_docs)]

pub mod extract;
pub mod mapper_input;
pub mod matching;
pub mod refine;
