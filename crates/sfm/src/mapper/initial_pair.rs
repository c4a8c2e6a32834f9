//! Initial pair: candidates by connectivity, scored by triangulated points and angles, with the
//! homography test against rotation and planes; relaxation when none passes.

use std::collections::BTreeSet;
use std::time::Instant;

use endosfm_estimators::{
    relative_pose_from_essential, BearingPair, EssentialEstimator, HomographyEstimator, LoRansac,
    RansacOptions,
};
use endosfm_geometry::Rigid3;
use nalgebra::Vector3;
use rand::Rng;

use super::{GlobalBaKind, Run, Segment, Settle};
use crate::triangulation::{triangulate_checked, triangulation_angle, TriangulationChecks};

struct InitCandidate {
    score: f64,
    pair: (u32, u32),
    pose2: Rigid3,
    points: Vec<(Vector3<f64>, (u32, u32))>,
}

impl Run<'_> {
    pub(super) fn init_min_num_inliers(&self) -> usize {
        self.opts.init_min_num_inliers >> self.init_relaxations
    }

    /// The initial pair's minimum median triangulation angle (degrees), after relaxations.
    pub(super) fn init_min_tri_angle(&self) -> f64 {
        self.opts.init_min_tri_angle / f64::from(1u32 << self.init_relaxations)
    }

    /// Starts a segment. When no pair passes, the minimum inliers and angle are halved, at most
    /// twice, as COLMAP's incremental pipeline does for its first model: a slowly moving scope
    /// matched over a short sequential window gives only small angles, and a model from them
    /// beats no model. Unlike COLMAP this holds for every segment (each starts strict again): the
    /// stretch between two segments is often the fast, blurred one whose pairs only pass relaxed,
    /// and COLMAP's mapper still models it from its wide-baseline pairs.
    pub(super) fn initialize(
        &mut self,
        tried: &mut BTreeSet<(u32, u32)>,
    ) -> Option<((u32, u32), Segment)> {
        let t = Instant::now();
        self.init_relaxations = 0;
        let mut result = self.initialize_inner(tried);
        while result.is_none() && self.init_relaxations < 2 {
            self.init_relaxations += 1;
            // Said once per run: later segments relax again, usually on their last few images.
            let message = format!(
                "no initial pair passes; relaxing the initialisation to {} points and a median angle of {}° (init_min_num_inliers, init_min_tri_angle halved, as COLMAP does)",
                self.init_min_num_inliers(),
                self.init_min_tri_angle()
            );
            if self.stats.num_init_relaxations == 0 {
                tracing::warn!("{message}");
            } else {
                tracing::debug!("{message}");
            }
            self.stats.num_init_relaxations += 1;
            // Pairs rejected under the stricter thresholds are candidates again.
            tried.clear();
            result = self.initialize_inner(tried);
        }
        self.stats.time_init_s += t.elapsed().as_secs_f64();
        result
    }

    fn initialize_inner(
        &mut self,
        tried: &mut BTreeSet<(u32, u32)>,
    ) -> Option<((u32, u32), Segment)> {
        // Candidates: the pairs of the best-connected free images (COLMAP also starts from the
        // images with the most correspondences). In a video the pairs of one image span several
        // frame gaps, so wide-baseline pairs compete with the adjacent ones on score.
        let min_matches = self.init_min_num_inliers().max(8);
        // Batches of candidates until one is acceptable: every rejected candidate joins
        // `tried`, so each batch is new, and the loop ends when the pairs run out (a first batch
        // of only degenerate pairs, e.g. near-pure rotation of a fisheye, must not end the run).
        let best = loop {
            let mut images: Vec<(usize, u32)> = self
                .input
                .graph
                .image_ids()
                .filter(|id| !self.used.contains(id))
                .map(|id| (self.input.graph.num_correspondences(id), id))
                .collect();
            images.sort_by(|a, b| b.0.cmp(&a.0).then(a.1.cmp(&b.1)));
            let mut candidates: Vec<(u32, u32)> = Vec::new();
            for &(_, id) in &images {
                if candidates.len() >= self.opts.init_num_candidates {
                    break;
                }
                let mut nb = self.input.graph.neighbors(id);
                nb.sort_by(|a, b| b.1.cmp(&a.1).then(a.0.cmp(&b.0)));
                for (other, n) in nb {
                    let pair = (id.min(other), id.max(other));
                    if n >= min_matches
                        && !self.used.contains(&other)
                        && !tried.contains(&pair)
                        && !self.started.contains(&pair)
                        && !candidates.contains(&pair)
                        && candidates.len() < self.opts.init_num_candidates
                    {
                        candidates.push(pair);
                    }
                }
            }
            let candidates_empty = candidates.is_empty();
            let mut best: Option<InitCandidate> = None;
            let mut num_valid = 0;
            for pair in candidates {
                // A handful of valid pairs is enough to choose from; evaluating is the expensive part.
                if num_valid >= self.opts.init_num_valid {
                    break;
                }
                match self.evaluate_init_pair(pair) {
                    Some(c) => {
                        num_valid += 1;
                        if best.as_ref().is_none_or(|b| c.score > b.score) {
                            best = Some(c);
                        }
                    }
                    None => {
                        tried.insert(pair);
                    }
                }
            }
            if best.is_some() || candidates_empty {
                break best;
            }
        };
        let best = best?;
        tried.insert(best.pair);
        self.started.insert(best.pair);
        // Build the segment.
        self.visible.clear();
        self.reg_trials.clear();
        self.retriangulated.clear();
        let mut seg = Segment {
            cameras: self.cameras.clone(),
            ..Default::default()
        };
        let (a, b) = best.pair;
        self.add_image(&mut seg, a, Rigid3::identity());
        self.add_image(&mut seg, b, best.pose2);
        self.settle = Settle::new(&[a, b], 0);
        for (x, (pa, pb)) in &best.points {
            // Matches that are not mutual (COLMAP databases allow them) can give a keypoint two
            // matches in the pair: it keeps its first point, one 3D point per keypoint.
            if seg.images[&a].point3d_ids[*pa as usize].is_some()
                || seg.images[&b].point3d_ids[*pb as usize].is_some()
            {
                continue;
            }
            self.create_point(&mut seg, *x, vec![(a, *pa), (b, *pb)]);
        }
        self.global_ba(&mut seg, GlobalBaKind::Full { intrinsics: true });
        self.filter_points(&mut seg, None);
        if seg.points.len() < self.init_min_num_inliers() / 2 {
            return self.initialize_inner(tried);
        }
        Some((best.pair, seg))
    }

    fn evaluate_init_pair(&mut self, pair: (u32, u32)) -> Option<InitCandidate> {
        let (a, b) = pair;
        let matches = self.input.graph.matches_between(a, b);
        let mut data = Vec::new();
        let mut idx = Vec::new();
        for &(pa, pb) in &matches {
            if let (Some(x1), Some(x2)) = (self.bearing((a, pa)), self.bearing((b, pb))) {
                data.push(BearingPair { x1, x2 });
                idx.push((pa, pb));
            }
        }
        if data.len() < self.init_min_num_inliers().max(8) {
            return None;
        }
        let f = 0.5 * (self.focal(a) + self.focal(b));
        let ransac_opts = RansacOptions {
            max_error: self.opts.init_max_error / f,
            seed: self.rng.random(),
            max_iterations: 2000,
            ..Default::default()
        };
        let e = LoRansac::new(EssentialEstimator, ransac_opts.clone())
            .run(&data)
            .ok()?;
        let inl: Vec<BearingPair> = data
            .iter()
            .zip(&e.inliers)
            .filter(|(_, &f)| f)
            .map(|(d, _)| *d)
            .collect();
        let (rel, _) = relative_pose_from_essential(&e.model, &inl)?;
        let pose2 = Rigid3::new(rel.rotation, rel.translation);
        let poses = [Rigid3::identity(), pose2];
        let checks = TriangulationChecks {
            min_angle: 0.0,
            max_angular_error: self.opts.init_max_error / f,
        };
        let c1 = Vector3::zeros();
        let c2 = pose2.center();
        let mut points = Vec::new();
        let mut angles = Vec::new();
        for (k, d) in data.iter().enumerate() {
            if !e.inliers[k] {
                continue;
            }
            if let Some(x) = triangulate_checked(&poses, &[d.x1, d.x2], &checks) {
                let ang = triangulation_angle(&c1, &c2, &x);
                angles.push(ang);
                if ang >= self.opts.tri_min_angle.to_radians() {
                    points.push((x, idx[k]));
                }
            }
        }
        angles.sort_by(f64::total_cmp);
        let median = angles.get(angles.len() / 2).copied().unwrap_or(0.0);
        tracing::debug!(
            "initial pair {pair:?}: {} matches, {} E inliers, {} points, median angle {:.2} deg",
            data.len(),
            e.num_inliers,
            points.len(),
            median.to_degrees()
        );
        if points.len() < self.init_min_num_inliers() {
            return None;
        }
        let min_angle = self.init_min_tri_angle().to_radians();
        if median < min_angle {
            return None;
        }
        // Homography evidence: a pair the homography explains as well is rotation or a plane.
        let h = LoRansac::new(HomographyEstimator, ransac_opts)
            .run(&data)
            .ok();
        let h_ratio = h.map_or(0.0, |h| h.num_inliers as f64 / e.num_inliers.max(1) as f64);
        if h_ratio > self.opts.init_max_homography_ratio && median < 2.0 * min_angle {
            return None;
        }
        // Many points, well triangulated: the score saturates the angle at 4x the minimum.
        let score = points.len() as f64 * (median / min_angle).min(4.0) * (1.0 - 0.5 * h_ratio);
        Some(InitCandidate {
            score,
            pair,
            pose2,
            points,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mapper::test_scene::{box_points, camera_at, rot, Scene};
    use crate::mapper::MapperOptions;

    /// Image 2 is image 1 turned by 4° about its centre (no baseline: every angle is zero);
    /// image 3 is one unit to the side at depths 6 to 10 (angles of about 6° to 10°).
    fn scene() -> Scene {
        let poses = [
            (1, camera_at(Vector3::zeros(), rot(0.0, 1.0, 0.0, 0.0))),
            (2, camera_at(Vector3::zeros(), rot(0.0, 1.0, 0.2, 4.0))),
            (
                3,
                camera_at(Vector3::new(1.0, 0.0, 0.0), rot(0.1, 1.0, 0.0, -3.0)),
            ),
        ];
        let points = box_points(400, [-3.0, -2.5, 6.0], [4.0, 2.5, 10.0], 7);
        let mut s = Scene::new(&poses, points);
        s.add_pair(1, 2, |_| true);
        // Fewer matches on the wide pairs (every fourth point left out).
        s.add_pair(1, 3, |k| k % 4 != 0);
        s.add_pair(2, 3, |k| k % 4 != 0);
        s
    }

    #[test]
    fn the_initial_pair_is_the_well_conditioned_one_with_its_true_relative_pose() {
        let s = scene();
        let g = &s.input.graph;
        // The rotation pair has the most matches: chosen on matches alone, it would win.
        assert!(g.num_matches_between(1, 2) > g.num_matches_between(1, 3));
        assert!(g.num_matches_between(1, 2) > g.num_matches_between(2, 3));
        let opts = MapperOptions::default();
        let mut run = Run::new(&s.input, &opts);
        assert!(run.evaluate_init_pair((1, 2)).is_none(), "pure rotation");
        let c = run.evaluate_init_pair((1, 3)).expect("wide pair");
        assert!(c.points.len() >= opts.init_min_num_inliers);
        let (pair, seg) = run.initialize(&mut BTreeSet::new()).expect("a pair");
        assert!(pair == (1, 3) || pair == (2, 3), "{pair:?}");
        // Relative pose: rotation exact, translation exact up to the model's scale.
        let (a, b) = pair;
        let truth = s.poses[&b].compose(&s.poses[&a].inverse());
        let est = seg.images[&b]
            .cam_from_world
            .compose(&seg.images[&a].cam_from_world.inverse());
        assert!(truth.rotation.angle_to(&est.rotation) < 1e-6);
        let dir = |v: Vector3<f64>| v.normalize();
        assert!((dir(truth.translation) - dir(est.translation)).norm() < 1e-6);
        // Its points are the true ones in the model's frame (first camera, scale of |t|).
        let scale = truth.translation.norm() / est.translation.norm();
        assert!(seg.points.len() >= opts.init_min_num_inliers);
        for p in seg.points.values() {
            let x = s.truth_of(p.track[0]);
            let local = s.poses[&a].transform_point(&x);
            let mapped = seg.images[&a].cam_from_world.transform_point(&p.xyz) * scale;
            assert!((local - mapped).norm() < 1e-5, "{local} vs {mapped}");
        }
    }

    #[test]
    fn a_pair_below_the_minimum_angle_is_rejected_and_relaxation_is_counted() {
        let s = scene();
        // 20°: no pair of the scene reaches it, even halved twice (5°) the median angle of
        // pair (1, 3) is about 7°, which passes.
        let opts = MapperOptions {
            init_min_tri_angle: 20.0,
            ..Default::default()
        };
        let mut run = Run::new(&s.input, &opts);
        assert!(run.evaluate_init_pair((1, 3)).is_none());
        let (pair, _) = run.initialize(&mut BTreeSet::new()).expect("relaxed");
        assert_ne!(pair, (1, 2));
        assert_eq!(run.stats.num_init_relaxations, 2);
        assert_eq!(run.init_min_tri_angle(), 5.0);
    }
}
