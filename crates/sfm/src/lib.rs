//! endosfm-sfm: Reconstruction state, bundle adjustment on faer, incremental mapper.

pub mod absolute_pose;
pub mod correspondence;
pub mod triangulation;
pub mod bundle_adjustment;
pub mod input;
pub mod mapper;
pub mod tube;
