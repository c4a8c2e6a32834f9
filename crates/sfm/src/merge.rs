//! Merging models of overlapping video chunks into one model per connected chain.
//!
//! Chunks of one video share frames, and their databases share those frames' keypoint indices
//! (extraction is deterministic), so a 2D point `(image name, keypoint index)` means the same
//! thing in every chunk. [`align`] pairs the 3D points that two models attach to the same 2D
//! points of their shared images and fits `target_from_source` with the Sim3 estimator under
//! the generic LO-RANSAC. [`merge_models`] moves every model of a group into one frame, takes
//! each image's pose from its owner (the chunk that holds it farther from its ends), fuses
//! points that share a 2D point (the same track seen by two chunks) and [`refine`] runs a global
//! bundle adjustment with the observations that no longer fit removed.

use std::collections::{BTreeMap, HashMap};

use endosfm_colmap::{Image, Point2D, Reconstruction, TrackElement};
use endosfm_estimators::{LoRansac, PointPair, RansacOptions, Sim3Estimator};
use endosfm_geometry::{Camera, Sim3};
use nalgebra::{Vector2, Vector3};
use serde::Serialize;

use crate::bundle_adjustment::{
    global_bundle_adjustment_reconstruction, local_bundle_adjustment_reconstruction, BaOptions,
    BaSummary, Gauge, LossFunction, SolverOptions,
};

/// Settings of alignment and refinement.
#[derive(Debug, Clone, PartialEq)]
pub struct MergeOptions {
    /// Inlier threshold of the Sim3 fit, relative to the point's distance from a camera that
    /// sees it in the target model (0.05: 5 % of the depth).
    pub max_relative_error: f64,
    /// Point correspondences an alignment needs among its inliers.
    pub min_inliers: usize,
    /// Inlier ratio an alignment needs (a lower one means the two models disagree).
    pub min_inlier_ratio: f64,
    /// Registered images two models must share before an alignment is tried.
    pub min_shared_images: usize,
    /// Observations with a larger reprojection error after the first refinement are removed
    /// (pixels; the mapper's filter uses 4).
    pub max_reprojection_error: f64,
    /// Iterations of each of the two global bundle adjustments.
    pub ba_max_iterations: usize,
    /// Refine focal length and distortion (false for calibrated cameras).
    pub refine_intrinsics: bool,
    /// Seed of the RANSAC sampler.
    pub seed: u64,
}

impl Default for MergeOptions {
    fn default() -> Self {
        Self {
            max_relative_error: 0.05,
            min_inliers: 12,
            min_inlier_ratio: 0.3,
            min_shared_images: 2,
            max_reprojection_error: 4.0,
            ba_max_iterations: 50,
            refine_intrinsics: true,
            seed: 0,
        }
    }
}

/// Why a merge failed (bad input, not a failed alignment: that is `Ok(None)`).
#[derive(Debug, thiserror::Error)]
pub enum MergeError {
    /// Building the merged `Reconstruction` failed (an edit its invariants reject).
    #[error("merging models: {0}")]
    Model(#[from] endosfm_colmap::Error),
    /// The models contradict each other (e.g. one image with different keypoint counts).
    #[error("merging models: {0}")]
    Invalid(String),
    /// The merged model's bundle adjustment rejected its problem.
    #[error("bundle adjustment of the merged model: {0}")]
    Ba(#[from] crate::bundle_adjustment::BaError),
}

/// An accepted alignment of two models.
#[derive(Debug, Clone, Serialize)]
pub struct Alignment {
    /// Maps the source model's world into the target's.
    #[serde(skip)]
    pub target_from_source: Sim3,
    /// `target_from_source.scale`, for reports.
    pub scale: f64,
    /// Images registered in both models.
    pub shared_images: usize,
    /// Point correspondences found on them.
    pub correspondences: usize,
    /// RANSAC inliers among them.
    pub inliers: usize,
    /// RMS distance between the aligned camera centres of the shared images, relative to the
    /// median distance of the target's points from those cameras (how well the poses agree).
    pub center_rms_relative: f64,
}

/// Registered images by name.
fn registered_by_name(rec: &Reconstruction) -> HashMap<&str, &Image> {
    rec.images()
        .values()
        .filter(|i| i.is_registered())
        .map(|i| (i.name.as_str(), i))
        .collect()
}

/// Fits `target_from_source` on the points the two models attach to the same 2D points of
/// their shared registered images. `Ok(None)` when they share too little or disagree.
pub fn align(
    target: &Reconstruction,
    source: &Reconstruction,
    options: &MergeOptions,
) -> Result<Option<Alignment>, MergeError> {
    let (t_images, s_images) = (registered_by_name(target), registered_by_name(source));
    let mut shared: Vec<(&Image, &Image)> = t_images
        .iter()
        .filter_map(|(name, ti)| s_images.get(name).map(|si| (*ti, *si)))
        .collect();
    shared.sort_by(|a, b| a.0.name.cmp(&b.0.name));
    if shared.len() < options.min_shared_images.max(1) {
        return Ok(None);
    }
    // One pair per (target point, source point): a track seen in many shared images counts once,
    // with its smallest depth (the strictest threshold).
    let mut pairs: BTreeMap<(u64, u64), PointPair> = BTreeMap::new();
    let mut depths = Vec::new();
    for (ti, si) in &shared {
        if ti.points2d.len() != si.points2d.len() {
            return Err(MergeError::Invalid(format!(
                "image {}: {} keypoints in one model, {} in the other",
                ti.name,
                ti.points2d.len(),
                si.points2d.len()
            )));
        }
        let centre = ti.projection_center().expect("registered");
        for (tp, sp) in ti.points2d.iter().zip(&si.points2d) {
            let (Some(tid), Some(sid)) = (tp.point3d_id, sp.point3d_id) else {
                continue;
            };
            let (Some(tx), Some(sx)) = (target.point3d(tid), source.point3d(sid)) else {
                continue;
            };
            let depth = (tx.xyz - centre).norm();
            // NaN (a broken point) and zero depths give no usable threshold.
            if depth.is_nan() || depth <= 0.0 {
                continue;
            }
            depths.push(depth);
            pairs
                .entry((tid, sid))
                .and_modify(|p| p.scale = p.scale.min(depth))
                .or_insert(PointPair {
                    source: sx.xyz,
                    target: tx.xyz,
                    scale: depth,
                });
        }
    }
    let data: Vec<PointPair> = pairs.into_values().collect();
    if data.len() < options.min_inliers.max(3) {
        return Ok(None);
    }
    let ransac = LoRansac::new(
        Sim3Estimator,
        RansacOptions {
            max_error: options.max_relative_error,
            seed: options.seed,
            ..Default::default()
        },
    );
    let report = match ransac.run(&data) {
        Ok(r) => r,
        Err(_) => return Ok(None),
    };
    if report.num_inliers < options.min_inliers
        || (report.num_inliers as f64) < options.min_inlier_ratio * data.len() as f64
    {
        return Ok(None);
    }
    let sim = report.model;
    depths.sort_by(f64::total_cmp);
    let median_depth = depths[depths.len() / 2];
    let sq: f64 = shared
        .iter()
        .map(|(ti, si)| {
            let c = sim.transform_point(&si.projection_center().expect("registered"));
            (c - ti.projection_center().expect("registered")).norm_squared()
        })
        .sum();
    Ok(Some(Alignment {
        target_from_source: sim,
        scale: sim.scale,
        shared_images: shared.len(),
        correspondences: data.len(),
        inliers: report.num_inliers,
        center_rms_relative: (sq / shared.len() as f64).sqrt() / median_depth,
    }))
}

/// An image of the merged model: its id in the merged database, its keypoints there and the
/// model (index into `merge_models`' list) whose pose it takes when that model has it.
#[derive(Debug, Clone)]
pub struct MergedImage {
    /// The image's id in the merged database.
    pub image_id: u32,
    /// Its keypoints in that database (COLMAP pixel coordinates), the merged model's 2D points.
    pub keypoints: Vec<Vector2<f64>>,
    /// Index (into `merge_models`' list) of the model whose pose the image takes when that model
    /// has it (the caller picks the chunk that holds it farthest from its ends).
    pub owner: usize,
}

/// One model of the merged model's group with the similarity into the group's frame.
pub struct GroupMember<'a> {
    /// The chunk's model.
    pub model: &'a Reconstruction,
    /// `x_group = s R x_model + t`: the model's points and poses into the group's frame.
    pub group_from_model: Sim3,
}

/// The models of one group in one frame: every registered image once (pose from its owner when
/// the owner has it, else from the first model that does), every point moved, and points that
/// share a 2D point fused (their tracks joined; an observation of an image the track already
/// sees elsewhere is dropped). 2D positions are the merged database's keypoints.
pub fn merge_models(
    members: &[GroupMember<'_>],
    images: &BTreeMap<String, MergedImage>,
    camera: (u32, Camera),
) -> Result<Reconstruction, MergeError> {
    let mut rec = Reconstruction::new();
    rec.add_camera(camera.0, camera.1);
    // Poses: owner first, then the members in order.
    let mut poses: BTreeMap<&str, (u32, endosfm_geometry::Rigid3)> = BTreeMap::new();
    for (m, member) in members.iter().enumerate() {
        for img in member.model.images().values() {
            let Some(pose) = img.cam_from_world else {
                continue;
            };
            let Some(merged) = images.get(&img.name) else {
                return Err(MergeError::Invalid(format!(
                    "image {} of a chunk model is not in the merged database",
                    img.name
                )));
            };
            let moved = member.group_from_model.transform_pose(&pose);
            let better = merged.owner == m;
            match poses.get(img.name.as_str()) {
                Some(_) if !better => {}
                _ => {
                    poses.insert(img.name.as_str(), (merged.image_id, moved));
                }
            }
        }
    }
    for (name, (id, pose)) in &poses {
        let merged = &images[*name];
        let points2d = merged
            .keypoints
            .iter()
            .map(|p| Point2D::new(p.x, p.y))
            .collect();
        rec.add_image(Image::new(*id, camera.0, *name, points2d))?;
        rec.register_image(*id, *pose)?;
    }
    // Tracks in the merged ids; `owner_of[(image, idx)]` is the fused track holding it.
    struct Track {
        xyz: Vector3<f64>,
        color: [u8; 3],
        elements: Vec<TrackElement>,
    }
    let mut tracks: Vec<Option<Track>> = Vec::new();
    let mut owner_of: HashMap<(u32, u32), usize> = HashMap::new();
    for member in members {
        let model = member.model;
        for point in model.points3d().values() {
            let mut elements = Vec::with_capacity(point.track.len());
            for el in &point.track {
                let Some(img) = model.image(el.image_id) else {
                    continue;
                };
                let Some(merged) = images.get(&img.name) else {
                    continue;
                };
                if (el.point2d_idx as usize) >= merged.keypoints.len() {
                    return Err(MergeError::Invalid(format!(
                        "image {}: observation of keypoint {} of {}",
                        img.name,
                        el.point2d_idx,
                        merged.keypoints.len()
                    )));
                }
                elements.push(TrackElement {
                    image_id: merged.image_id,
                    point2d_idx: el.point2d_idx,
                });
            }
            // The tracks already holding one of these 2D points: this point is the same track.
            let mut hits: Vec<usize> = elements
                .iter()
                .filter_map(|e| owner_of.get(&(e.image_id, e.point2d_idx)).copied())
                .collect();
            hits.sort_unstable();
            hits.dedup();
            let target = match hits.first() {
                Some(&t) => t,
                None => {
                    tracks.push(Some(Track {
                        xyz: member.group_from_model.transform_point(&point.xyz),
                        color: point.color,
                        elements: Vec::new(),
                    }));
                    tracks.len() - 1
                }
            };
            // Other tracks this one bridges are folded into the first.
            for &other in hits.iter().skip(1) {
                let moved = tracks[other].take().expect("live track");
                for e in moved.elements {
                    owner_of.remove(&(e.image_id, e.point2d_idx));
                    add_element(&mut tracks, &mut owner_of, target, e);
                }
            }
            for e in elements {
                if owner_of.contains_key(&(e.image_id, e.point2d_idx)) {
                    continue;
                }
                add_element(&mut tracks, &mut owner_of, target, e);
            }
        }
    }
    fn add_element(
        tracks: &mut [Option<Track>],
        owner_of: &mut HashMap<(u32, u32), usize>,
        t: usize,
        e: TrackElement,
    ) {
        let track = tracks[t].as_mut().expect("live track");
        // One observation per image and track: a second keypoint of the same image would be
        // another surface point.
        if track.elements.iter().any(|x| x.image_id == e.image_id) {
            return;
        }
        track.elements.push(e);
        owner_of.insert((e.image_id, e.point2d_idx), t);
    }
    for track in tracks.into_iter().flatten() {
        let elements: Vec<TrackElement> = track
            .elements
            .into_iter()
            .filter(|e| poses.values().any(|(id, _)| *id == e.image_id))
            .collect();
        if elements.len() >= 2 {
            rec.add_point3d(track.xyz, track.color, elements)?;
        }
    }
    rec.update_point_errors();
    Ok(rec)
}

/// What [`refine`] did.
#[derive(Debug, Clone, Serialize)]
pub struct RefineReport {
    /// LM iterations of the two bundle adjustments together.
    pub iterations: usize,
    /// RMS reprojection error before the first adjustment (pixels).
    pub initial_rms_px: f64,
    /// RMS reprojection error after the second adjustment (pixels).
    pub final_rms_px: f64,
    /// Observations removed between the two adjustments.
    pub removed_observations: usize,
    /// Points left with fewer than two observations and deleted.
    pub removed_points: usize,
    /// Images adjusted (the seam's, or all of them in a global adjustment).
    pub adjusted_images: usize,
    /// Seconds of the two adjustments and the filter between them.
    pub seconds: f64,
}

/// The images a merge joined: those that observe a point whose track holds images of more than
/// one owner (a track fused across chunks, or one chunk's track into frames another chunk
/// owns), in id order. Away from them every pose and point is as its chunk's own bundle
/// adjustment left it, moved by one similarity.
pub fn seam_images(rec: &Reconstruction, images: &BTreeMap<String, MergedImage>) -> Vec<u32> {
    let owner_of: HashMap<u32, usize> = rec
        .images()
        .values()
        .filter_map(|img| images.get(&img.name).map(|m| (img.image_id, m.owner)))
        .collect();
    let mut seam = std::collections::BTreeSet::new();
    for p in rec.points3d().values() {
        let mut owners = p.track.iter().filter_map(|e| owner_of.get(&e.image_id));
        let Some(first) = owners.next() else {
            continue;
        };
        if owners.any(|o| o != first) {
            seam.extend(p.track.iter().map(|e| e.image_id));
        }
    }
    seam.into_iter().collect()
}

/// Bundle adjustment of a merged model (soft-L1 loss, as the mapper's), removal of the
/// observations whose reprojection error exceeds the limit, and a second adjustment.
///
/// With `seams` (see [`seam_images`]) and intrinsics held, only those images and the points they
/// observe are adjusted, the other images that see those points held constant: each chunk's
/// interior was adjusted by its own mapper and the alignment moved it as a whole, so a global
/// adjustment spent its iterations re-settling it (memory_2000, five chunks: 261 s, 17 % of the
/// run). Refined intrinsics are shared by every image, so they keep the global adjustment.
pub fn refine(
    rec: &mut Reconstruction,
    options: &MergeOptions,
    seams: Option<&[u32]>,
) -> Result<RefineReport, MergeError> {
    let ba = BaOptions {
        refine_focal_length: options.refine_intrinsics,
        refine_principal_point: false,
        refine_extra_params: options.refine_intrinsics,
        refine_poses: true,
        refine_points: true,
        loss: LossFunction::SoftL1 { scale: 1.0 },
        gauge: Gauge::TwoImages,
        solver: SolverOptions {
            max_num_iterations: options.ba_max_iterations,
            ..Default::default()
        },
    };
    let t0 = std::time::Instant::now();
    let seams = seams.filter(|_| !options.refine_intrinsics);
    let adjusted_images = seams.map_or(rec.num_registered_images(), <[u32]>::len);
    let adjust = |rec: &mut Reconstruction| match seams {
        Some(images) => local_bundle_adjustment_reconstruction(rec, images, &ba),
        None => global_bundle_adjustment_reconstruction(rec, &ba),
    };
    let first: BaSummary = adjust(rec)?;
    let points_before = rec.points3d().len();
    let mut bad = Vec::new();
    for (&id, p) in rec.points3d() {
        for el in &p.track {
            let e = rec.reprojection_error(id, el);
            if e.is_none_or(|e| e.is_nan() || e > options.max_reprojection_error) {
                bad.push(*el);
            }
        }
    }
    let mut removed_observations = 0;
    for el in &bad {
        // A point may be gone already (it fell below two observations).
        if rec
            .image(el.image_id)
            .and_then(|i| i.points2d.get(el.point2d_idx as usize))
            .is_some_and(|p| p.point3d_id.is_some())
        {
            rec.remove_observation(el.image_id, el.point2d_idx)?;
            removed_observations += 1;
        }
    }
    let removed_points = points_before - rec.points3d().len();
    let second = adjust(rec)?;
    Ok(RefineReport {
        iterations: first.iterations + second.iterations,
        initial_rms_px: BaSummary::rms(first.initial_cost, first.num_observations),
        final_rms_px: BaSummary::rms(second.final_cost, second.num_observations),
        removed_observations,
        removed_points,
        adjusted_images,
        seconds: t0.elapsed().as_secs_f64(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use endosfm_geometry::{CameraModelId, Rigid3};
    use nalgebra::UnitQuaternion;

    fn camera() -> Camera {
        Camera::from_params_str("PINHOLE", 200, 200, "150,150,100,100").unwrap()
    }

    /// A model of images `range` of a camera moving along z through a cloud of points, in a
    /// world mapped by `world`; keypoint k of every image is the projection of point k (or
    /// untriangulated when outside the image).
    fn model(range: std::ops::Range<u32>, world: &Sim3, points: &[Vector3<f64>]) -> Reconstruction {
        let cam = camera();
        let mut rec = Reconstruction::new();
        rec.add_camera(1, cam.clone());
        for i in range.clone() {
            let pose = Rigid3 {
                rotation: UnitQuaternion::from_euler_angles(0.0, 0.0, 0.02 * i as f64),
                translation: Vector3::new(0.1 * (i as f64).sin(), 0.0, -(i as f64) * 0.2),
            };
            let kps = points
                .iter()
                .map(|p| {
                    let uv = cam
                        .project(&pose.transform_point(p))
                        .unwrap_or(Vector2::new(-1.0, -1.0));
                    Point2D::new(uv.x, uv.y)
                })
                .collect();
            rec.add_image(Image::new(i, 1, format!("frame_{i:06}.png"), kps))
                .unwrap();
            rec.register_image(i, world.transform_pose(&pose)).unwrap();
        }
        for (k, p) in points.iter().enumerate() {
            let track: Vec<TrackElement> = range
                .clone()
                .filter(|&i| {
                    let uv = rec.image(i).unwrap().points2d[k].xy;
                    (0.0..200.0).contains(&uv.x) && (0.0..200.0).contains(&uv.y)
                })
                .map(|i| TrackElement {
                    image_id: i,
                    point2d_idx: k as u32,
                })
                .collect();
            if track.len() >= 2 {
                rec.add_point3d(world.transform_point(p), [1, 2, 3], track)
                    .unwrap();
            }
        }
        rec
    }

    fn cloud() -> Vec<Vector3<f64>> {
        (0..400)
            .map(|k| {
                let a = k as f64 * 2.399;
                Vector3::new(1.5 * a.cos(), 1.5 * a.sin(), 1.0 + (k as f64) * 0.02)
            })
            .collect()
    }

    #[test]
    fn aligns_and_merges_two_overlapping_models_exactly() {
        let points = cloud();
        let truth = Sim3::new(
            0.4,
            UnitQuaternion::from_euler_angles(0.5, 0.2, -1.0),
            Vector3::new(3.0, 1.0, -2.0),
        );
        let a = model(0..20, &Sim3::identity(), &points);
        let mut b = model(14..34, &truth, &points);
        // Outliers: a fifth of b's points moved far away.
        let ids: Vec<u64> = b.points3d().keys().copied().collect();
        for id in ids.iter().step_by(5) {
            *b.point3d_xyz_mut(*id).unwrap() += Vector3::new(5.0, -3.0, 2.0);
        }
        let al = align(&a, &b, &MergeOptions::default())
            .unwrap()
            .expect("aligned");
        let inv = truth.inverse();
        assert_eq!(al.shared_images, 6);
        assert!((al.target_from_source.scale - inv.scale).abs() < 1e-9);
        assert!(al.target_from_source.rotation.angle_to(&inv.rotation) < 1e-9);
        assert!(al.center_rms_relative < 1e-9);
        // Merge: 34 images, the shared tracks fused (each 2D point in one track).
        let mut images = BTreeMap::new();
        for i in 0..34u32 {
            let src = if i < 20 { &a } else { &b };
            let kps = src
                .image(i)
                .unwrap()
                .points2d
                .iter()
                .map(|p| p.xy)
                .collect();
            images.insert(
                format!("frame_{i:06}.png"),
                MergedImage {
                    image_id: i + 1,
                    keypoints: kps,
                    owner: usize::from(i >= 17),
                },
            );
        }
        let members = [
            GroupMember {
                model: &a,
                group_from_model: Sim3::identity(),
            },
            GroupMember {
                model: &b,
                group_from_model: al.target_from_source,
            },
        ];
        let mut merged = merge_models(&members, &images, (1, camera())).unwrap();
        merged.validate().unwrap();
        assert_eq!(merged.num_registered_images(), 34);
        // Every point observed in both halves is one track.
        let spanning = merged
            .points3d()
            .values()
            .filter(|p| {
                p.track.iter().any(|e| e.image_id <= 14) && p.track.iter().any(|e| e.image_id > 20)
            })
            .count();
        assert!(spanning > 20, "{spanning} tracks span the overlap");
        // Every track here runs through all frames, so every image is at the seam.
        let seams = seam_images(&merged, &images);
        assert_eq!(seams.len(), 34);
        let report = refine(
            &mut merged,
            &MergeOptions {
                refine_intrinsics: false,
                ..Default::default()
            },
            Some(&seams),
        )
        .unwrap();
        assert!(report.final_rms_px < 1e-3, "{report:?}");
        // The moved points of b were dropped or repaired; poses of a's frame unchanged up to
        // the gauge.
        let c0 = merged.image(1).unwrap().projection_center().unwrap();
        assert!(c0.norm() < 1e-6, "{c0}");
        let _ = CameraModelId::Pinhole;
    }

    #[test]
    fn the_seam_is_the_images_that_see_tracks_of_two_owners() {
        // Six frames, 0-2 owned by one chunk and 3-5 by the next, two keypoints each; tracks
        // {0,1}, {1,2} and {4,5} stay within one owner, {2,3} crosses, and so does {3,4} once
        // frame 3 is owned by the first chunk.
        let build = |owner_of_3: usize| {
            let mut rec = Reconstruction::new();
            rec.add_camera(1, camera());
            let mut images = BTreeMap::new();
            for i in 0..6u32 {
                let kps = vec![Point2D::new(10.0, 10.0), Point2D::new(50.0, 50.0)];
                rec.add_image(Image::new(i, 1, format!("frame_{i:06}.png"), kps))
                    .unwrap();
                let pose = Rigid3 {
                    rotation: UnitQuaternion::identity(),
                    translation: Vector3::new(0.0, 0.0, -(i as f64)),
                };
                rec.register_image(i, pose).unwrap();
                let owner = match i {
                    0..=2 => 0,
                    3 => owner_of_3,
                    _ => 1,
                };
                images.insert(
                    format!("frame_{i:06}.png"),
                    MergedImage {
                        image_id: i,
                        keypoints: Vec::new(),
                        owner,
                    },
                );
            }
            let el = |image_id, point2d_idx| TrackElement {
                image_id,
                point2d_idx,
            };
            for track in [
                [el(0, 0), el(1, 0)],
                [el(1, 1), el(2, 0)],
                [el(2, 1), el(3, 0)],
                [el(3, 1), el(4, 0)],
                [el(4, 1), el(5, 0)],
            ] {
                rec.add_point3d(Vector3::new(0.0, 0.0, 10.0), [0; 3], track.to_vec())
                    .unwrap();
            }
            seam_images(&rec, &images)
        };
        assert_eq!(build(1), vec![2, 3]);
        assert_eq!(build(0), vec![3, 4]);
    }

    #[test]
    fn models_without_shared_frames_are_not_aligned() {
        let points = cloud();
        let a = model(0..10, &Sim3::identity(), &points);
        let b = model(10..20, &Sim3::identity(), &points);
        assert!(align(&a, &b, &MergeOptions::default()).unwrap().is_none());
    }
}
