//! endosfm-sfm: the incremental mapper, bundle adjustment on faer, localisation and chunk merging.
//!
//! - [`input`]: [`input::MapperInput`], what the mapper reads (cameras, images with keypoints, the
//!   [`correspondence`] graph of verified pairs) from a COLMAP database or built in memory.
//! - [`mapper`]: [`mapper::IncrementalMapper`] grows [`mapper::Segment`]s, its own sparse models
//!   (poses, points with tracks, refined intrinsics); a finished segment becomes an
//!   `endosfm_colmap::Reconstruction` through [`mapper::Segment::to_reconstruction`], which is
//!   what is written as `sparse/N/`. The mapper never edits a `Reconstruction`.
//! - [`localise`]: frames the mapper did not take, posed against finished `Reconstruction`s and
//!   added to them (structure unchanged).
//! - [`merge`]: models of overlapping chunks aligned by a robust Sim3 and fused into one
//!   `Reconstruction`, refined by one global bundle adjustment.
//! - [`bundle_adjustment`]: Levenberg-Marquardt with a Schur complement on a plain
//!   [`bundle_adjustment::BaProblem`], with an adapter for `Reconstruction`s; BAL I/O.
//! - [`deformation`]: a finished model refined with a wall that moves over time (a smooth,
//!   low-dimensional displacement field), kept when it predicts held-out observations better.
//! - [`triangulation`]: multi-view triangulation on bearing vectors. Absolute pose (P3P in
//!   LO-RANSAC) is `endosfm_estimators::p3p`.
//! - [`tube`]: synthetic tube-shaped mapping problems with exact ground truth (tests, benchmarks).
//!
//! Conventions are COLMAP's: poses are `cam_from_world`, pixel centres at (0.5, 0.5).

#![deny(missing_docs)]

pub mod bundle_adjustment;
pub mod correspondence;
pub mod deformation;
pub mod input;
pub mod localise;
pub mod mapper;
pub mod merge;
pub mod triangulation;
pub mod tube;
