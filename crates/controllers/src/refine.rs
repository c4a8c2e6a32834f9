//! The refinement stage over a database: reads the verified pairs, their keypoints and cameras,
//! streams the frames through [`endosfm_matching::refine_pairs`] and writes the refined keypoints
//! and filtered geometries in one transaction.

use std::collections::{HashMap, HashSet};
use std::path::Path;

use endosfm_colmap::Database;
use endosfm_matching::FrameError;
use endosfm_matching::{
    pairs_to_refine, refine_pairs, MatchError, RefineInput, RefineOptions, RefineSummary,
};
use endosfm_progress::Progress;
use endosfm_video::{DecodeOptions, FrameSource};
use image::GrayImage;

/// Refines the keypoints of every image of `db` that takes part in a verified pair, using the
/// frames delivered by `frames` as (database image name, gray image) in stream order (e.g.
/// [`decoded_frames`]); frames the database does not name are skipped. `mask` (non-zero = valid,
/// the frames' size) excludes the endoscope's border. The keypoints are rewritten in one
/// transaction, with the pairs' unconfirmed inliers removed when
/// [`RefineOptions::drop_unconfirmed`]; the detections and the verified geometries they replace
/// are kept aside by the database (`Writer::write_refined_keypoints`), and an earlier refinement
/// is undone first (`Writer::undo_refinement`), so that every run refines from the detections.
/// `progress` counts the paired frames decoded, out of the database's images.
pub fn refine_keypoints<I>(
    db: &mut Database,
    frames: I,
    mask: Option<&GrayImage>,
    opts: &RefineOptions,
    progress: &dyn Progress,
) -> Result<RefineSummary, MatchError>
where
    I: IntoIterator<Item = Result<(String, GrayImage), FrameError>>,
{
    opts.validate()?;
    // From the detections and the verified inliers, never from an earlier refinement's output.
    db.write(|w| w.undo_refinement())?;
    let input = read_input(db, opts)?;
    let refinement = refine_pairs(input, frames, mask, opts, progress)?;
    if !refinement.keypoints.is_empty() || !refinement.geometries.is_empty() {
        db.write(|w| {
            for (id, keypoints) in &refinement.keypoints {
                w.write_refined_keypoints(*id, keypoints)?;
            }
            for (i, j, g) in &refinement.geometries {
                w.write_filtered_two_view_geometry(*i, *j, g)?;
            }
            Ok(())
        })?;
    }
    Ok(refinement.summary)
}

/// The frames of a video or image folder as [`refine_keypoints`] takes them: (database image
/// name, gray image), decode errors naming `input`.
pub fn decoded_frames(
    input: &Path,
    decode: &DecodeOptions,
) -> Result<impl Iterator<Item = Result<(String, GrayImage), FrameError>>, endosfm_video::VideoError>
{
    let source = FrameSource::open(input, decode)?;
    let input = input.to_path_buf();
    Ok(source.map(move |f| {
        f.map(|f| (f.image_name(), f.gray)).map_err(|e| {
            Box::new(std::io::Error::other(format!("{}: {e}", input.display()))) as FrameError
        })
    }))
}

/// The images, the pairs to refine with their geometries, and the keypoints and cameras of
/// the paired images.
fn read_input(db: &Database, opts: &RefineOptions) -> Result<RefineInput, MatchError> {
    let images = db.images()?;
    let pairs = pairs_to_refine(db.verified_pairs()?, &images, opts);
    let paired: HashSet<u32> = pairs.iter().flat_map(|&(i, j)| [i, j]).collect();
    let mut keypoints = HashMap::new();
    let mut cameras = HashMap::new();
    for im in images.iter().filter(|im| paired.contains(&im.image_id)) {
        let kp = db.keypoints(im.image_id)?.ok_or_else(|| {
            MatchError::Invalid(format!(
                "image '{}' (id {}) is in a verified pair but has no keypoints",
                im.name, im.image_id
            ))
        })?;
        let cam = db.camera(im.camera_id)?.ok_or_else(|| {
            MatchError::Invalid(format!(
                "image '{}' refers to missing camera {}",
                im.name, im.camera_id
            ))
        })?;
        cameras.insert(im.image_id, cam);
        keypoints.insert(im.image_id, kp);
    }
    let mut with_geometry = Vec::with_capacity(pairs.len());
    for (i, j) in pairs {
        let g = db.two_view_geometry(i, j)?.ok_or_else(|| {
            MatchError::Invalid(format!("pair ({i}, {j}) has no two-view geometry"))
        })?;
        with_geometry.push(((i, j), g));
    }
    Ok(RefineInput {
        images,
        pairs: with_geometry,
        keypoints,
        cameras,
    })
}
