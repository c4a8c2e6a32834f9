//! Bundle adjustment of a segment: local BA after each registration, full and frozen global BAs.

use std::collections::{BTreeMap, BTreeSet};
use std::time::Instant;

use super::id_table::IdTable;
use super::settle::pose_motion_px;
use super::{GlobalBaKind, Run, Segment};
use crate::bundle_adjustment::{
    solve, BaImage, BaObservation, BaOptions, BaProblem, BaSelection, BlockState, Gauge,
    LossFunction, SolverOptions,
};

/// The blocks of one BA problem, in the problem's order.
struct BaPlan {
    /// The refined images.
    var_set: BTreeSet<u32>,
    /// Problem image `i` is segment image `image_list[i]` (variable ones and constant ones).
    image_list: Vec<u32>,
    /// Problem camera `i` is camera `camera_list[i]`.
    camera_list: Vec<u32>,
    /// Problem point `k`: (point id, refined).
    point_list: Vec<(u64, bool)>,
    /// Per problem camera: its intrinsics are refined.
    refine_cams: Vec<bool>,
}

impl BaPlan {
    /// Which blocks the solver varies.
    fn selection(&self) -> BaSelection {
        BaSelection {
            images: self
                .image_list
                .iter()
                .map(|id| {
                    if self.var_set.contains(id) {
                        BlockState::Variable
                    } else {
                        BlockState::Constant
                    }
                })
                .collect(),
            points: self
                .point_list
                .iter()
                .map(|&(_, var)| {
                    if var {
                        BlockState::Variable
                    } else {
                        BlockState::Constant
                    }
                })
                .collect(),
            constant_cameras: self.refine_cams.iter().map(|r| !r).collect(),
        }
    }
}

impl Run<'_> {
    /// A global BA that undoes a divergence of the intrinsics. Focal length and distortion are
    /// poorly conditioned under small or forward motion (a short clip, an unknown endoscope):
    /// when after a BA that refines them filtering would remove more than a quarter of the
    /// observations, and more than twice as many as before it (over the error limit, or points
    /// whose rays became too narrow as the focal length grew), the model before it is restored,
    /// the cameras' intrinsics stay as they were for the rest of the run, and the BA is repeated
    /// without them. Filtering after the diverged BA would otherwise delete most of the model.
    pub(super) fn guarded_global_ba(
        &mut self,
        seg: &mut Segment,
        kind: GlobalBaKind,
    ) -> Option<(BTreeSet<u32>, BTreeSet<u64>)> {
        let refined: BTreeSet<u32> = match kind {
            GlobalBaKind::Full { intrinsics: true } if seg.images.len() >= 3 => seg
                .images
                .keys()
                .map(|id| self.input.images[id].camera_id)
                .filter(|&c| self.refine_intrinsics_of(c))
                .collect(),
            _ => BTreeSet::new(),
        };
        if refined.is_empty() {
            return self.global_ba(seg, kind);
        }
        let before = self.observations_filtering_removes(seg);
        let backup = (seg.clone(), self.cameras.clone());
        let scope = self.global_ba(seg, kind);
        let after = self.observations_filtering_removes(seg);
        tracing::debug!(
            "global BA with intrinsics: filtering would remove {before} -> {after} of {} observations",
            seg.num_observations()
        );
        if after * 4 <= seg.num_observations() || after <= 2 * before {
            return scope;
        }
        let (old_seg, old_cameras) = backup;
        for &c in &refined {
            tracing::warn!(
                "refining the intrinsics of camera {c} diverged (mean focal length {:.1} -> {:.1} \
                 px; filtering would remove {after} of {} observations, {before} before): kept \
                 {:.1} px and the camera's other intrinsics constant from here on",
                old_cameras[&c].mean_focal_length(),
                self.cameras[&c].mean_focal_length(),
                seg.num_observations(),
                old_cameras[&c].mean_focal_length(),
            );
            self.diverged_intrinsics.insert(c);
        }
        *seg = old_seg;
        self.cameras = old_cameras;
        let ids: Vec<u32> = self
            .input
            .images
            .iter()
            .filter(|(_, im)| refined.contains(&im.camera_id))
            .map(|(&id, _)| id)
            .collect();
        for id in ids {
            self.update_bearings(id);
        }
        self.stats.num_intrinsics_diverged += refined.len();
        self.global_ba(seg, GlobalBaKind::Full { intrinsics: false })
    }

    pub(super) fn refine_intrinsics_of(&self, camera_id: u32) -> bool {
        if self.diverged_intrinsics.contains(&camera_id) {
            return false;
        }
        match self.opts.refine_intrinsics {
            Some(v) => v,
            None => !self.input.cameras[&camera_id].calibrated,
        }
    }

    /// Builds a BA problem over `variable` images plus the other images that see its points
    /// (constant), and writes the result back. `points`: the points of the problem and whether
    /// each is refined (None: every point of the variable images, refined); constant points
    /// contribute only their observations in variable images. `intrinsics`: refine the cameras
    /// that are refined at all (never in local BA). Records each refined image's and point's
    /// update in `settle`; returns the largest update (pixels) of a refined image other than
    /// `variable[0]`.
    pub(super) fn run_ba(
        &mut self,
        seg: &mut Segment,
        variable: &[u32],
        points: Option<&BTreeMap<u64, bool>>,
        local: bool,
        intrinsics: bool,
    ) -> f64 {
        let (plan, mut problem) = self.plan_ba(seg, variable, points, local, intrinsics);
        let selection = plan.selection();
        let frozen = points.is_some() && !local;
        let options = self.ba_options(local, frozen);
        match solve(&mut problem, &selection, &options) {
            Ok(summary) => {
                if local {
                    self.stats.num_local_ba_iterations += summary.iterations;
                } else {
                    self.stats.num_global_ba_iterations += summary.iterations;
                }
                tracing::debug!(
                    "{} BA: {} images ({} variable), {} points, {} observations, {} iterations, {:.3} s ({:?})",
                    if local { "local" } else if frozen { "frozen global" } else { "global" },
                    problem.images.len(),
                    plan.var_set.len(),
                    problem.points.len(),
                    problem.observations.len(),
                    summary.iterations,
                    summary.total_time_s,
                    summary.termination
                )
            }
            Err(e) => {
                tracing::warn!("bundle adjustment failed: {e}");
                return 0.0;
            }
        }
        // Measured before the write-back (old poses, old points).
        let older_motion = self.record_motion(seg, &plan, &problem, variable[0]);
        self.write_back(seg, &plan, &problem);
        older_motion
    }

    /// The problem of [`Self::run_ba`] (same arguments) and the block lists it is indexed by.
    fn plan_ba(
        &self,
        seg: &Segment,
        variable: &[u32],
        points: Option<&BTreeMap<u64, bool>>,
        local: bool,
        intrinsics: bool,
    ) -> (BaPlan, BaProblem) {
        let var_set: BTreeSet<u32> = variable.iter().copied().collect();
        let mut point_ids: BTreeMap<u64, bool> = BTreeMap::new();
        match points {
            Some(p) => point_ids.clone_from(p),
            None => {
                for id in variable {
                    for pid in seg.images[id].point3d_ids.iter().flatten() {
                        point_ids.insert(*pid, true);
                    }
                }
            }
        }
        // One rule for which observations take part: local BA gives long tracks a few constant
        // views, enough to hold the point (the rest only slows the solve); a constant point
        // counts only where a variable image sees it; global BA uses every other observation.
        let keep = |constant_obs: &mut usize, image: u32, variable_point: bool| -> bool {
            if var_set.contains(&image) {
                return true;
            }
            if local {
                if *constant_obs >= self.opts.ba_local_max_constant_views {
                    return false;
                }
                *constant_obs += 1;
                return true;
            }
            variable_point
        };
        let mut image_ids: BTreeSet<u32> = var_set.clone();
        // Observations the problem will hold (same selection as below), so that its list is
        // allocated once at its final size: the global BA's largest allocation.
        let mut num_obs = 0usize;
        for (pid, &var) in &point_ids {
            let mut constant_obs = 0;
            for o in &seg.points[pid].track {
                if keep(&mut constant_obs, o.0, var) {
                    image_ids.insert(o.0);
                    num_obs += 1;
                }
            }
        }
        let image_list: Vec<u32> = image_ids.iter().copied().collect();
        // Problem index and keypoints of each image, read for every observation below.
        let image_index = IdTable::new(
            image_list
                .iter()
                .enumerate()
                .map(|(i, &id)| (id, (i, self.input.images[&id].keypoints.as_slice()))),
            self.input.images.len(),
        );
        let camera_list: Vec<u32> = image_list
            .iter()
            .map(|id| self.input.images[id].camera_id)
            .collect::<BTreeSet<u32>>()
            .into_iter()
            .collect();
        let camera_index: BTreeMap<u32, usize> = camera_list
            .iter()
            .enumerate()
            .map(|(i, &id)| (id, i))
            .collect();
        let point_list: Vec<(u64, bool)> = point_ids.iter().map(|(&k, &v)| (k, v)).collect();
        let mut problem = BaProblem {
            cameras: camera_list
                .iter()
                .map(|id| self.cameras[id].clone())
                .collect(),
            images: image_list
                .iter()
                .map(|id| BaImage {
                    camera: camera_index[&self.input.images[id].camera_id],
                    cam_from_world: seg.images[id].cam_from_world,
                })
                .collect(),
            points: point_list
                .iter()
                .map(|(pid, _)| seg.points[pid].xyz)
                .collect(),
            observations: Vec::with_capacity(num_obs),
        };
        for (k, (pid, var)) in point_list.iter().enumerate() {
            let mut constant_obs = 0;
            for &o in &seg.points[pid].track {
                if keep(&mut constant_obs, o.0, *var) {
                    let (image, keypoints) = image_index[o.0];
                    problem.observations.push(BaObservation {
                        image,
                        point: k,
                        uv: keypoints[o.1 as usize].cast::<f64>(),
                    });
                }
            }
        }
        let refine_cams: Vec<bool> = camera_list
            .iter()
            .map(|&id| {
                !local && intrinsics && self.refine_intrinsics_of(id) && seg.images.len() >= 3
            })
            .collect();
        let plan = BaPlan {
            var_set,
            image_list,
            camera_list,
            point_list,
            refine_cams,
        };
        (plan, problem)
    }

    /// Solver settings: local BA and each segment's last refinement use the solver's tight
    /// tolerance, global BAs during growth the looser one.
    fn ba_options(&self, local: bool, frozen: bool) -> BaOptions {
        BaOptions {
            refine_focal_length: true,
            refine_principal_point: false,
            refine_extra_params: true,
            refine_poses: true,
            refine_points: true,
            loss: LossFunction::SoftL1 { scale: 1.0 },
            gauge: Gauge::TwoImages,
            solver: SolverOptions {
                max_num_iterations: if local {
                    self.opts.ba_local_max_iterations
                } else if frozen {
                    self.opts.ba_global_frozen_max_iterations
                } else {
                    self.opts.ba_global_max_iterations
                },
                function_tolerance: if local || self.final_ba {
                    SolverOptions::default().function_tolerance
                } else {
                    self.opts.ba_global_function_tolerance
                },
                ..Default::default()
            },
        }
    }

    /// How far each refined block moved, in pixels (what the freezing decides on), into
    /// `settle`; returns the largest move of a refined image other than `first`. Reads the old
    /// poses and points, changes nothing in the result.
    fn record_motion(
        &mut self,
        seg: &Segment,
        plan: &BaPlan,
        problem: &BaProblem,
        first: u32,
    ) -> f64 {
        let mut older_motion = 0.0f64;
        for (i, id) in plan.image_list.iter().enumerate() {
            if !plan.var_set.contains(id) {
                continue;
            }
            let old = &seg.images[id].cam_from_world;
            let (mut sum, mut n) = (0.0, 0usize);
            for pid in seg.images[id].point3d_ids.iter().flatten() {
                let z = old.transform_point(&seg.points[pid].xyz).z;
                if z > 0.0 {
                    sum += z;
                    n += 1;
                }
            }
            let m = if n == 0 {
                f64::INFINITY
            } else {
                pose_motion_px(
                    old,
                    &problem.images[i].cam_from_world,
                    sum / n as f64,
                    self.focal(*id),
                )
            };
            self.settle.image_motion.insert(*id, m);
            if *id != first {
                older_motion = older_motion.max(m);
            }
        }
        for (k, &(pid, var)) in plan.point_list.iter().enumerate() {
            if !var {
                continue;
            }
            let p = &seg.points[&pid];
            let first = p.track[0];
            let depth = (p.xyz - seg.images[&first.0].cam_from_world.center()).norm();
            let m = self.focal(first.0) * (problem.points[k] - p.xyz).norm() / depth.max(1e-12);
            self.settle.point_motion.insert(pid, m);
        }
        older_motion
    }

    /// Copies the solved poses, points and refined cameras into the segment (and the run's
    /// cameras, whose images' bearings are then recomputed).
    fn write_back(&mut self, seg: &mut Segment, plan: &BaPlan, problem: &BaProblem) {
        for (i, id) in plan.image_list.iter().enumerate() {
            if plan.var_set.contains(id) {
                seg.images.get_mut(id).expect("registered").cam_from_world =
                    problem.images[i].cam_from_world;
            }
        }
        for (k, &(pid, var)) in plan.point_list.iter().enumerate() {
            if var {
                seg.points.get_mut(&pid).expect("exists").xyz = problem.points[k];
            }
        }
        let mut changed_cams = Vec::new();
        for (i, id) in plan.camera_list.iter().enumerate() {
            if plan.refine_cams[i] && self.cameras[id] != problem.cameras[i] {
                self.cameras.insert(*id, problem.cameras[i].clone());
                seg.cameras.insert(*id, problem.cameras[i].clone());
                changed_cams.push(*id);
            }
        }
        if !changed_cams.is_empty() {
            let ids: Vec<u32> = self
                .input
                .images
                .iter()
                .filter(|(_, im)| changed_cams.contains(&im.camera_id))
                .map(|(&id, _)| id)
                .collect();
            for id in ids {
                self.update_bearings(id);
            }
        }
    }

    /// A global BA of `kind`. Frozen: returns the refined images and points (what the rest of
    /// the refinement then revisits); full: None.
    pub(super) fn global_ba(
        &mut self,
        seg: &mut Segment,
        kind: GlobalBaKind,
    ) -> Option<(BTreeSet<u32>, BTreeSet<u64>)> {
        let t = Instant::now();
        let scope = match kind {
            GlobalBaKind::Full { intrinsics } => {
                let ids: Vec<u32> = seg.images.keys().copied().collect();
                self.run_ba(seg, &ids, None, false, intrinsics);
                None
            }
            GlobalBaKind::Frozen => {
                let (images, points) = self.frozen_plan(seg);
                let ids: Vec<u32> = images.iter().copied().collect();
                self.stats.num_global_ba_frozen += 1;
                self.stats.num_frozen_images += seg.images.len() - images.len();
                let variable: BTreeSet<u64> =
                    points.iter().filter(|p| *p.1).map(|p| *p.0).collect();
                self.stats.num_frozen_points += seg.points.len() - variable.len();
                self.run_ba(seg, &ids, Some(&points), false, false);
                Some((images, variable))
            }
        };
        self.stats.num_global_ba += 1;
        self.stats.time_global_ba_s += t.elapsed().as_secs_f64();
        scope
    }

    /// The problem of a frozen global BA: the images that have not settled (refined), and the
    /// points that have not (refined) plus the settled points those images see (constant).
    pub(super) fn frozen_plan(&self, seg: &Segment) -> (BTreeSet<u32>, BTreeMap<u64, bool>) {
        let images: BTreeSet<u32> = seg
            .images
            .keys()
            .copied()
            .filter(|&id| !self.settle.image_settled(id, self.opts))
            .collect();
        let mut points: BTreeMap<u64, bool> = BTreeMap::new();
        for (&pid, p) in &seg.points {
            if !self.settle.point_settled(pid, &p.track, self.opts) {
                points.insert(pid, true);
            }
        }
        for id in &images {
            for pid in seg.images[id].point3d_ids.iter().flatten() {
                points.entry(*pid).or_insert(false);
            }
        }
        (images, points)
    }

    pub(super) fn local_ba(&mut self, seg: &mut Segment, image_id: u32) {
        let t = Instant::now();
        // The new image and the images sharing the most points with it.
        // Counted in a vector by image slot (slots follow the ids): the new image's points'
        // tracks hold tens of observations each on video, and a map entry per observation cost
        // more than the rest of the BA's set-up.
        let mut shared = vec![0usize; self.input.images.len()];
        for pid in seg.images[&image_id].point3d_ids.iter().flatten() {
            for o in &seg.points[pid].track {
                if o.0 != image_id {
                    shared[self.slots[o.0]] += 1;
                }
            }
        }
        let mut order: Vec<(usize, u32)> = self
            .input
            .images
            .keys()
            .zip(shared)
            .filter(|&(_, n)| n > 0)
            .map(|(&id, n)| (n, id))
            .collect();
        order.sort_by(|a, b| b.0.cmp(&a.0).then(a.1.cmp(&b.1)));
        let mut variable = vec![image_id];
        variable.extend(
            order
                .iter()
                .take(self.opts.ba_local_num_images.saturating_sub(1))
                .map(|x| x.1),
        );
        let moved = self.run_ba(seg, &variable, None, true, false);
        if moved.is_finite() {
            self.settle.local_motion += moved;
        }
        self.stats.num_local_ba += 1;
        self.stats.time_local_ba_s += t.elapsed().as_secs_f64();
        // Complete and merge the tracks that the registration touched (the new image's points:
        // the other refined images' points were completed when they were registered, and global
        // refinements complete everything), then filter all refined points. Completing every
        // refined image's points made this step several times the local BA itself.
        let t = Instant::now();
        let touched: BTreeSet<u64> = seg.images[&image_id]
            .point3d_ids
            .iter()
            .flatten()
            .copied()
            .collect();
        self.complete_and_merge(seg, Some(&touched));
        let complete_s = t.elapsed().as_secs_f64();
        let mut pids: BTreeSet<u64> = BTreeSet::new();
        for id in &variable {
            pids.extend(seg.images[id].point3d_ids.iter().flatten().copied());
        }
        self.filter_points(seg, Some(&pids));
        self.stats.time_filter_s += t.elapsed().as_secs_f64();
        tracing::debug!(
            "after local BA: complete {complete_s:.3} s over {} points, filter {:.3} s over {} points",
            touched.len(),
            t.elapsed().as_secs_f64() - complete_s,
            pids.len()
        );
    }
}

#[cfg(test)]
mod tests {
    use endosfm_geometry::{Rigid3, Sim3};
    use nalgebra::Vector3;

    use super::*;
    use crate::mapper::test_scene::{box_points, camera_at, rot, Scene};
    use crate::mapper::{MapperOptions, Settle};

    /// `n` images `spacing` apart along x, points over x in -2..`x_max`.
    fn scene(n: u32, spacing: f64, x_max: f64) -> Scene {
        let poses: Vec<(u32, _)> = (1..=n)
            .map(|i| {
                let c = Vector3::new(spacing * (i - 1) as f64, 0.05 * (i % 2) as f64, 0.0);
                (i, camera_at(c, rot(0.0, 1.0, 0.1, -(i as f64))))
            })
            .collect();
        let points = box_points(300, [-2.0, -2.0, 6.0], [x_max, 2.0, 9.0], 21);
        let mut s = Scene::new(&poses, points);
        for a in 1..n {
            for b in a + 1..=n {
                s.add_pair(a, b, |_| true);
            }
        }
        s
    }

    #[test]
    fn local_ba_pulls_a_perturbed_image_back_to_its_true_pose() {
        let s = scene(4, 0.4, 4.0);
        let opts = MapperOptions::default();
        let mut run = Run::new(&s.input, &opts);
        let mut seg = s.segment(&mut run, &[1, 2, 3, 4], &Sim3::identity());
        run.settle = Settle::new(&[1, 2, 3, 4], seg.points.len());
        // 0.3° and 2 cm off (several pixels at these depths).
        let truth = s.poses[&4];
        let off = Rigid3::new(rot(1.0, 0.2, 0.0, 0.3), Vector3::new(0.02, -0.01, 0.0));
        seg.images.get_mut(&4).unwrap().cam_from_world = off.compose(&truth);
        let num_points = seg.points.len();
        run.local_ba(&mut seg, 4);
        let est = seg.images[&4].cam_from_world;
        assert!(est.rotation.angle_to(&truth.rotation) < 1e-5);
        assert!((est.center() - truth.center()).norm() < 1e-4);
        for id in 1..=3 {
            let p = seg.images[&id].cam_from_world;
            assert!(
                p.rotation.angle_to(&s.poses[&id].rotation) < 1e-5,
                "image {id}"
            );
            assert!(
                (p.center() - s.poses[&id].center()).norm() < 1e-4,
                "image {id}"
            );
        }
        // Nothing lost on exact data; the update of image 4 recorded for the freezing.
        assert_eq!(seg.points.len(), num_points);
        assert_eq!(run.stats.num_local_ba, 1);
        assert!(run.settle.image_motion[&4] > 1.0);
    }

    #[test]
    fn a_frozen_global_ba_refines_the_unsettled_images_and_points_only() {
        // Far apart: the first images' points are not all seen by the recent ones.
        let s = scene(6, 1.5, 10.0);
        let opts = MapperOptions {
            ba_global_recent_images: 2,
            ..Default::default()
        };
        let mut run = Run::new(&s.input, &opts);
        let seg = s.segment(&mut run, &[1, 2, 3, 4, 5, 6], &Sim3::identity());
        run.settle = Settle::new(&[1, 2, 3, 4, 5, 6], seg.points.len());
        // 1, 2, 4 settled; 3 moved too much; 5, 6 recent.
        for (id, m) in [(1, 0.0), (2, 0.05), (3, 1.0), (4, 0.0), (5, 0.0), (6, 0.0)] {
            run.settle.image_motion.insert(id, m);
        }
        // Every point settled except those with an even id.
        for &pid in seg.points.keys() {
            if pid % 2 == 1 {
                run.settle.point_motion.insert(pid, 0.0);
            }
        }
        let (images, points) = run.frozen_plan(&seg);
        assert_eq!(images.into_iter().collect::<Vec<_>>(), vec![3, 5, 6]);
        let mut kinds = [0usize; 3];
        for (pid, p) in &seg.points {
            let in_recent = p.track.iter().any(|o| o.0 >= 5);
            let settled = pid % 2 == 1 && !in_recent;
            let seen_by_variable = p.track.iter().any(|o| [3, 5, 6].contains(&o.0));
            let want = if !settled {
                Some(true)
            } else if seen_by_variable {
                Some(false)
            } else {
                None
            };
            assert_eq!(points.get(pid).copied(), want, "point {pid}");
            kinds[match want {
                Some(true) => 0,
                Some(false) => 1,
                None => 2,
            }] += 1;
        }
        // Each kind occurs: refined, constant, left out.
        assert!(kinds.iter().all(|&k| k >= 5), "{kinds:?}");
    }
}
