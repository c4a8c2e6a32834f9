//! Absolute camera pose from 2D-3D correspondences on unit bearing vectors: Lambda Twist P3P,
//! LO-RANSAC with an MSAC score on angular errors and robust Gauss-Newton refinement. The
//! implementation lives in [`endosfm_estimators::p3p`]; this module re-exports it for the mapper.

pub use endosfm_estimators::p3p::*;
