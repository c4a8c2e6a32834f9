//! The mapper's input read from a COLMAP database (ours or COLMAP's own): cameras, images with
//! keypoints and the verified pairs' inlier matches, into `endosfm-sfm`'s [`MapperInput`].

use std::collections::BTreeSet;

use endosfm_colmap::{Database, TwoViewConfig};
use endosfm_sfm::input::{InputError, MapperInput};
use nalgebra::Vector2;

/// Loads cameras, images, keypoints and the verified two-view geometries with at least
/// `min_num_matches` inliers (degenerate and watermark pairs are left out, as in COLMAP).
pub fn mapper_input(db: &Database, min_num_matches: usize) -> Result<MapperInput, InputError> {
    mapper_input_subset(db, min_num_matches, None)
}

/// [`mapper_input`] restricted to the images in `only` (all when None): the others and their
/// pairs are left out, as COLMAP's mapper does with an image list.
pub fn mapper_input_subset(
    db: &Database,
    min_num_matches: usize,
    only: Option<&BTreeSet<u32>>,
) -> Result<MapperInput, InputError> {
    let mut input = MapperInput::new();
    for c in db.cameras()? {
        if let Err(e) = c.camera.check_projection() {
            return Err(InputError::UnsupportedCamera {
                camera_id: c.camera_id,
                model: c.camera.model.name().to_string(),
                reason: e.to_string(),
            });
        }
        input.add_camera(c.camera_id, c.camera, c.has_prior_focal_length);
    }
    for im in db.images()? {
        if only.is_some_and(|o| !o.contains(&im.image_id)) {
            continue;
        }
        let keypoints = db
            .keypoints(im.image_id)?
            .map(|k| k.iter_xy().map(|[x, y]| Vector2::new(x, y)).collect())
            .unwrap_or_default();
        input.add_image_f32(im.image_id, &im.name, im.camera_id, keypoints)?;
    }
    for ((id1, id2), tvg) in db.all_two_view_geometries()? {
        let usable = !matches!(
            tvg.config,
            TwoViewConfig::Undefined | TwoViewConfig::Degenerate | TwoViewConfig::Watermark
        ) && tvg.inlier_matches.len() >= min_num_matches
            && input.images.contains_key(&id1)
            && input.images.contains_key(&id2);
        if !usable {
            input.num_skipped_pairs += 1;
            continue;
        }
        let m: Vec<(u32, u32)> = tvg.inlier_matches.iter().map(|&[a, b]| (a, b)).collect();
        input.add_pair(id1, id2, &m)?;
    }
    Ok(input)
}
