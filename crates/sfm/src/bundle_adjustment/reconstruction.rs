//! Adapter between the colmap crate's [`Reconstruction`] and the solver's [`BaProblem`].
//!
//! Registered images, their cameras and every 3D point with at least one observation in a
//! registered image become the problem; after solving, poses, points and intrinsics are written
//! back and the points' mean reprojection errors refreshed.

use std::collections::HashMap;

use endosfm_colmap::Reconstruction;

use super::problem::{
    BaError, BaImage, BaObservation, BaOptions, BaProblem, BaSelection, BaSummary,
};
use super::solver::solve;

/// A [`BaProblem`] built from a reconstruction, with the ids of its cameras, images and points.
#[derive(Debug, Clone)]
pub struct ReconstructionProblem {
    /// The plain problem.
    pub problem: BaProblem,
    /// COLMAP camera id of each problem camera.
    pub camera_ids: Vec<u32>,
    /// COLMAP image id of each problem image.
    pub image_ids: Vec<u32>,
    /// COLMAP point id of each problem point.
    pub point_ids: Vec<u64>,
}

impl ReconstructionProblem {
    /// Builds the problem from the registered part of `rec`.
    pub fn new(rec: &Reconstruction) -> Self {
        let mut problem = BaProblem::default();
        let mut camera_ids = Vec::new();
        let mut camera_index = HashMap::new();
        let mut image_ids = Vec::new();
        let mut image_index = HashMap::new();
        for (&id, img) in rec.images() {
            let Some(pose) = img.cam_from_world else {
                continue;
            };
            let Some(cam) = rec.cameras.get(&img.camera_id) else {
                continue;
            };
            let c = *camera_index.entry(img.camera_id).or_insert_with(|| {
                camera_ids.push(img.camera_id);
                problem.cameras.push(cam.clone());
                problem.cameras.len() - 1
            });
            image_index.insert(id, problem.images.len());
            image_ids.push(id);
            problem.images.push(BaImage {
                camera: c,
                cam_from_world: pose,
            });
        }
        let mut point_ids = Vec::new();
        // One allocation at (an upper bound of) the final size, no growth slack.
        problem
            .observations
            .reserve_exact(rec.points3d().values().map(|p| p.track.len()).sum());
        for (&pid, p) in rec.points3d() {
            let j = problem.points.len();
            let mut any = false;
            for el in &p.track {
                let Some(&i) = image_index.get(&el.image_id) else {
                    continue;
                };
                let Some(pt) = rec
                    .image(el.image_id)
                    .and_then(|im| im.points2d.get(el.point2d_idx as usize))
                else {
                    continue;
                };
                problem.observations.push(BaObservation {
                    image: i,
                    point: j,
                    uv: pt.xy,
                });
                any = true;
            }
            if any {
                problem.points.push(p.xyz);
                point_ids.push(pid);
            }
        }
        Self {
            problem,
            camera_ids,
            image_ids,
            point_ids,
        }
    }

    /// Problem index of a COLMAP image id.
    pub fn image_index(&self, image_id: u32) -> Option<usize> {
        self.image_ids.iter().position(|&i| i == image_id)
    }

    /// Writes poses, points and intrinsics back into `rec` and refreshes point errors.
    pub fn write_back(&self, rec: &mut Reconstruction) {
        for (c, &id) in self.camera_ids.iter().enumerate() {
            if let Some(cam) = rec.cameras.get_mut(&id) {
                cam.params = self.problem.cameras[c].params.clone();
            }
        }
        for (i, &id) in self.image_ids.iter().enumerate() {
            if let Some(pose) = rec.image_pose_mut(id) {
                *pose = Some(self.problem.images[i].cam_from_world);
            }
        }
        for (j, &id) in self.point_ids.iter().enumerate() {
            if let Some(x) = rec.point3d_xyz_mut(id) {
                *x = self.problem.points[j];
            }
        }
        rec.update_point_errors();
    }
}

/// Global BA of every registered image and point of `rec`, in place.
pub fn global_bundle_adjustment_reconstruction(
    rec: &mut Reconstruction,
    options: &BaOptions,
) -> Result<BaSummary, BaError> {
    let mut rp = ReconstructionProblem::new(rec);
    let selection = BaSelection::global(&rp.problem);
    let summary = solve(&mut rp.problem, &selection, options)?;
    rp.write_back(rec);
    Ok(summary)
}

/// Local BA of `variable_image_ids` (and the points they see; other images observing those points
/// held constant) in place. Ids that are not registered are ignored.
pub fn local_bundle_adjustment_reconstruction(
    rec: &mut Reconstruction,
    variable_image_ids: &[u32],
    options: &BaOptions,
) -> Result<BaSummary, BaError> {
    let mut rp = ReconstructionProblem::new(rec);
    let variable: Vec<usize> = variable_image_ids
        .iter()
        .filter_map(|&id| rp.image_index(id))
        .collect();
    let selection = BaSelection::local(&rp.problem, &variable);
    let summary = solve(&mut rp.problem, &selection, options)?;
    rp.write_back(rec);
    Ok(summary)
}
