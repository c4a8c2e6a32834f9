//! endosfm-sfm: Reconstruction state, bundle adjustment on faer, incremental mapper.

pub mod absolute_pose;
pub mod bundle_adjustment;
pub mod correspondence;
pub mod input;
pub mod localise;
pub mod mapper;
pub mod merge;
pub mod triangulation;
pub mod tube;
