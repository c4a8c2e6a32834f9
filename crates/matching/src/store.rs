//! What the matching stage reads and writes, as traits: the stage's functions take a
//! [`FeatureSource`] (cameras, images, one image's keypoints or descriptors at a time) and a
//! [`MatchStore`] (a chunk of matched pairs written at a time); `endosfm-controllers` implements
//! them over a COLMAP database. Reading per image and writing per chunk is what bounds the
//! stage's memory on long videos: the run asks for each image's descriptors before its first
//! chunk of pairs and drops them after its last one.

use endosfm_colmap::{DbCamera, DbImage, Descriptors, Keypoints, TwoViewGeometry};

use crate::error::MatchError;

/// The features matching reads.
pub trait FeatureSource {
    /// Every camera.
    fn cameras(&self) -> Result<Vec<DbCamera>, MatchError>;
    /// Every image (in any order; the stage sorts them by name).
    fn images(&self) -> Result<Vec<DbImage>, MatchError>;
    /// The keypoints of one image (None when it has none).
    fn keypoints(&self, image_id: u32) -> Result<Option<Keypoints>, MatchError>;
    /// The descriptors of one image (None when it has none).
    fn descriptors(&self, image_id: u32) -> Result<Option<Descriptors>, MatchError>;
}

/// One matched and verified pair as it is stored.
#[derive(Debug, Clone, Copy)]
pub struct PairRecord<'a> {
    /// The first image of the pair (the matches' first column).
    pub image_id1: u32,
    /// The second image.
    pub image_id2: u32,
    /// The mutual nearest neighbours, (index in `image_id1`, index in `image_id2`).
    pub matches: &'a [[u32; 2]],
    /// The verified geometry and its inliers.
    pub geometry: &'a TwoViewGeometry,
}

/// Where matching writes its results, besides reading its features.
pub trait MatchStore: FeatureSource {
    /// Stores (replaces) the matches and geometries of one chunk of pairs, in order, all or
    /// none of them: an interrupted run leaves complete chunks only.
    fn write_pairs(&mut self, pairs: &[PairRecord<'_>]) -> Result<(), MatchError>;
}
