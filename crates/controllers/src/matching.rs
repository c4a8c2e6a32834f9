//! The matching stage over a database: [`DatabaseStore`] gives `endosfm-matching` one image's
//! keypoints or descriptors at a time and writes each chunk of matched pairs in one
//! transaction; [`match_database`] and [`match_keyframes`] undo an earlier refinement first.
//! [`metrics_input`] and [`specular_flags`] read what `endosfm eval matches` evaluates.

use std::collections::HashMap;
use std::ops::{Deref, DerefMut};
use std::path::Path;

use endosfm_colmap::{Database, DbCamera, DbImage, Descriptors, Keypoints};
use endosfm_matching::{
    FeatureSource, KeyframeOptions, KeyframeRun, MatchError, MatchStore, MatchingOptions,
    MatchingSummary, MetricsInput, PairRecord,
};
use endosfm_progress::Progress;

/// A database as the matching stage's [`FeatureSource`] (over `&Database`) and [`MatchStore`]
/// (over `&mut Database`).
pub struct DatabaseStore<D>(pub D);

impl<D: Deref<Target = Database>> FeatureSource for DatabaseStore<D> {
    fn cameras(&self) -> Result<Vec<DbCamera>, MatchError> {
        Ok(self.0.cameras()?)
    }

    fn images(&self) -> Result<Vec<DbImage>, MatchError> {
        Ok(self.0.images()?)
    }

    fn keypoints(&self, image_id: u32) -> Result<Option<Keypoints>, MatchError> {
        Ok(self.0.keypoints(image_id)?)
    }

    fn descriptors(&self, image_id: u32) -> Result<Option<Descriptors>, MatchError> {
        Ok(self.0.descriptors(image_id)?)
    }
}

impl<D: DerefMut<Target = Database>> MatchStore for DatabaseStore<D> {
    /// One transaction: each pair's `matches` row, then its `two_view_geometries` row.
    fn write_pairs(&mut self, pairs: &[PairRecord<'_>]) -> Result<(), MatchError> {
        Ok(self.0.write(|w| {
            for p in pairs {
                w.write_matches(p.image_id1, p.image_id2, p.matches)?;
                w.write_two_view_geometry(p.image_id1, p.image_id2, p.geometry)?;
            }
            Ok(())
        })?)
    }
}

/// The image-id pairs that `options` selects on `db` (`endosfm match --list-pairs`).
pub fn select_pairs(
    db: &Database,
    options: &MatchingOptions,
) -> Result<Vec<(u32, u32)>, MatchError> {
    endosfm_matching::select_pairs(&DatabaseStore(db), options)
}

/// Runs [`endosfm_matching::match_images`] on `db`: `matches` and `two_view_geometries` of the
/// selected pairs replaced, a chunk of pairs per transaction. An earlier keypoint refinement is
/// undone first: pairs are verified on the detector's keypoints (which the refinement, run
/// after matching, starts from).
pub fn match_database(
    db: &mut Database,
    options: &MatchingOptions,
    progress: &dyn Progress,
) -> Result<MatchingSummary, MatchError> {
    db.write(|w| w.undo_refinement())?;
    endosfm_matching::match_images(&mut DatabaseStore(db), options, progress)
}

/// Runs [`endosfm_matching::match_keyframes`] on `db`, after undoing an earlier refinement as
/// [`match_database`] does.
pub fn match_keyframes(
    db: &mut Database,
    options: &MatchingOptions,
    kf: &KeyframeOptions,
    progress: &dyn Progress,
) -> Result<KeyframeRun, MatchError> {
    db.write(|w| w.undo_refinement())?;
    endosfm_matching::match_keyframes(&mut DatabaseStore(db), options, kf, progress)
}

/// What `endosfm eval matches` evaluates: every image, camera and keypoint set of `db`, its
/// `matches` rows (by pair id) and its `two_view_geometries`.
pub fn metrics_input(db: &Database) -> Result<MetricsInput, MatchError> {
    let images = db.images()?;
    let mut keypoints = HashMap::new();
    for im in &images {
        if let Some(k) = db.keypoints(im.image_id)? {
            keypoints.insert(im.image_id, k);
        }
    }
    Ok(MetricsInput {
        cameras: db.cameras()?,
        images,
        keypoints,
        matches: db.all_matches()?,
        geometries: db.all_two_view_geometries()?.into_iter().collect(),
    })
}

/// Per-keypoint specular flags ([`endosfm_matching::specular_flags`]) of every image
/// of `input`, its file found under `dir` by name.
pub fn specular_flags(
    input: &MetricsInput,
    dir: &Path,
    threshold: f32,
) -> Result<HashMap<u32, Vec<bool>>, MatchError> {
    let none = Keypoints::from_xy(&[]);
    let mut out = HashMap::new();
    for im in &input.images {
        let path = dir.join(&im.name);
        let gray = image::open(&path)
            .map_err(|e| MatchError::Invalid(format!("{}: {e}", path.display())))?
            .to_luma32f();
        let keypoints = input.keypoints.get(&im.image_id).unwrap_or(&none);
        let flags = endosfm_matching::specular_flags(keypoints, &gray, threshold);
        out.insert(im.image_id, flags);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use endosfm_colmap::{TwoViewConfig, TwoViewGeometry};
    use endosfm_geometry::{Camera, CameraModelId};

    fn geometry(inliers: Vec<[u32; 2]>) -> TwoViewGeometry {
        TwoViewGeometry::new(TwoViewConfig::Uncalibrated, inliers)
    }

    /// A chunk is written in one transaction, matches and geometries oriented as given; a chunk
    /// that fails part-way leaves nothing of itself behind.
    #[test]
    fn database_store_writes_a_chunk_atomically() {
        let dir = tempfile::tempdir().unwrap();
        let mut db = Database::create(dir.path().join("database.db")).unwrap();
        let camera =
            Camera::new(CameraModelId::Pinhole, 64, 48, vec![50.0, 50.0, 32.0, 24.0]).unwrap();
        let ids = db
            .write(|w| {
                let cam = w.add_camera(&camera, true)?;
                let ids: Vec<u32> = (0..3)
                    .map(|k| w.add_image(&format!("f{k}.png"), cam))
                    .collect::<Result<_, _>>()?;
                for &id in &ids {
                    w.write_keypoints(id, &Keypoints::from_xy(&[[1.0, 2.0], [3.0, 4.0]]))?;
                }
                Ok(ids)
            })
            .unwrap();
        let (m12, g12) = (vec![[0, 1], [1, 0]], geometry(vec![[0, 1]]));
        let (m32, g32) = (vec![[1, 1]], geometry(vec![[1, 1]]));
        let mut store = DatabaseStore(&mut db);
        store
            .write_pairs(&[
                PairRecord {
                    image_id1: ids[0],
                    image_id2: ids[1],
                    matches: &m12,
                    geometry: &g12,
                },
                PairRecord {
                    image_id1: ids[2],
                    image_id2: ids[1],
                    matches: &m32,
                    geometry: &g32,
                },
            ])
            .unwrap();
        assert_eq!(store.images().unwrap().len(), 3);
        assert_eq!(store.keypoints(ids[2]).unwrap().unwrap().len(), 2);
        assert_eq!(store.descriptors(ids[0]).unwrap(), None);
        // An image paired with itself is refused: the whole chunk is rolled back.
        let g13 = geometry(vec![[0, 0]]);
        let bad = store.write_pairs(&[
            PairRecord {
                image_id1: ids[0],
                image_id2: ids[2],
                matches: &m12,
                geometry: &g13,
            },
            PairRecord {
                image_id1: ids[1],
                image_id2: ids[1],
                matches: &m12,
                geometry: &g13,
            },
        ]);
        assert!(bad.is_err());
        assert_eq!(db.matches(ids[0], ids[1]).unwrap(), Some(m12.clone()));
        assert_eq!(db.matches(ids[2], ids[1]).unwrap(), Some(m32.clone()));
        assert_eq!(
            db.two_view_geometry(ids[2], ids[1])
                .unwrap()
                .unwrap()
                .inlier_matches,
            g32.inlier_matches
        );
        assert_eq!(db.matches(ids[0], ids[2]).unwrap(), None);
        let input = metrics_input(&db).unwrap();
        assert_eq!(input.matches.len(), 2);
        assert_eq!(input.geometries.len(), 2);
        assert_eq!(input.keypoints.len(), 3);
    }
}
