//! Segment merge: segments linked by correspondences between their 3D points, aligned by a
//! robust Sim3 and absorbed into the larger one.

use std::collections::{BTreeMap, BTreeSet};

use endosfm_estimators::{LoRansac, PointPair, RansacOptions, Sim3Estimator};
use endosfm_geometry::Sim3;
use nalgebra::Vector3;
use rand::Rng;

use super::{GlobalBaKind, Run, Segment, SegmentPoint};

/// Inlier threshold of the segment Sim3: distance over the extent of the absorbing segment.
const MERGE_MAX_RELATIVE_ERROR: f64 = 0.05;

impl Run<'_> {
    pub(super) fn merge_segments(
        &mut self,
        mut segs: Vec<(Segment, (u32, u32))>,
    ) -> Vec<(Segment, (u32, u32))> {
        if segs.len() < 2 {
            return segs;
        }
        segs.sort_by(|a, b| b.0.images.len().cmp(&a.0.images.len()));
        let mut i = 0;
        while i < segs.len() {
            let mut j = i + 1;
            while j < segs.len() {
                if let Some(sim) = self.segment_sim3(&segs[i].0, &segs[j].0) {
                    let (b, _) = segs.remove(j);
                    let mut a = std::mem::take(&mut segs[i].0);
                    self.absorb(&mut a, b, &sim);
                    segs[i].0 = a;
                    self.stats.num_merged_segments += 1;
                    continue;
                }
                j += 1;
            }
            i += 1;
        }
        segs
    }

    /// Sim3 mapping `b`'s world into `a`'s, from points linked by correspondences.
    pub(super) fn segment_sim3(&mut self, a: &Segment, b: &Segment) -> Option<Sim3> {
        let mut src = Vec::new();
        let mut dst = Vec::new();
        let mut seen = BTreeSet::new();
        for (&img, si) in &b.images {
            for (p, pid) in si.point3d_ids.iter().enumerate() {
                let Some(pid) = pid else { continue };
                for &(img2, q) in self.input.graph.correspondences(img, p as u32) {
                    if let Some(sa) = a.images.get(&img2) {
                        if let Some(pa) = sa.point3d_ids[q as usize] {
                            if seen.insert((pa, *pid)) {
                                src.push(b.points[pid].xyz);
                                dst.push(a.points[&pa].xyz);
                            }
                        }
                    }
                }
            }
        }
        if src.len() < self.opts.merge_min_common_points {
            tracing::debug!(
                "segments of {} and {} images: {} corresponding points, too few to merge",
                a.images.len(),
                b.images.len(),
                src.len()
            );
            return None;
        }
        // The generic LO-RANSAC with the Sim3 estimator; inliers within 5 % of the scene extent
        // of `a` (every pair's residual is relative to that one length).
        let centroid = dst.iter().sum::<Vector3<f64>>() / dst.len() as f64;
        let extent = (dst
            .iter()
            .map(|d| (d - centroid).norm_squared())
            .sum::<f64>()
            / dst.len() as f64)
            .sqrt()
            .max(1e-9);
        let data: Vec<PointPair> = src
            .iter()
            .zip(&dst)
            .map(|(s, d)| PointPair {
                source: *s,
                target: *d,
                scale: extent,
            })
            .collect();
        let ransac = LoRansac::new(
            Sim3Estimator,
            RansacOptions {
                max_error: MERGE_MAX_RELATIVE_ERROR,
                seed: self.rng.random(),
                ..Default::default()
            },
        );
        let report = ransac.run(&data).ok()?;
        let n = report.num_inliers;
        if n < self.opts.merge_min_common_points || (n as f64) < 0.5 * src.len() as f64 {
            tracing::debug!(
                "segments of {} and {} images: {n} of {} corresponding points fit one Sim3, too few to merge",
                a.images.len(),
                b.images.len(),
                src.len()
            );
            return None;
        }
        // The least-squares fit on all inliers, as the result.
        let (s, d): (Vec<_>, Vec<_>) = data
            .iter()
            .zip(&report.inliers)
            .filter(|(_, &inlier)| inlier)
            .map(|(p, _)| (p.source, p.target))
            .unzip();
        Sim3::umeyama(&s, &d, true)
    }

    pub(super) fn absorb(&mut self, a: &mut Segment, b: Segment, sim: &Sim3) {
        let mut pid_map = BTreeMap::new();
        for (&img, si) in &b.images {
            self.add_image(a, img, sim.transform_pose(&si.cam_from_world));
        }
        for (pid, pt) in b.points {
            let new_id = a.next_point_id;
            a.next_point_id += 1;
            for &o in &pt.track {
                a.images.get_mut(&o.0).expect("added").point3d_ids[o.1 as usize] = Some(new_id);
            }
            a.points.insert(
                new_id,
                SegmentPoint {
                    xyz: sim.transform_point(&pt.xyz),
                    track: pt.track,
                    error: pt.error,
                },
            );
            pid_map.insert(pid, new_id);
        }
        // Join tracks across the seam, refine, clean.
        self.visible.clear();
        self.complete_and_merge(a, None);
        self.final_ba = true;
        self.global_ba(a, GlobalBaKind::Full { intrinsics: true });
        self.final_ba = false;
        self.filter_points(a, None);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mapper::test_scene::{box_points, camera_at, rot, Scene};
    use crate::mapper::MapperOptions;

    /// Eight images 0.4 apart; a = 1..4 in the true world, b = 5..8 in the world of `world`.
    fn setup() -> (Scene, Sim3) {
        let poses: Vec<(u32, _)> = (1..=8)
            .map(|i| {
                let c = Vector3::new(0.4 * (i - 1) as f64, 0.0, 0.0);
                (i, camera_at(c, rot(0.0, 1.0, 0.0, -(i as f64) * 0.5)))
            })
            .collect();
        let points = box_points(400, [-2.0, -2.0, 6.0], [5.0, 2.0, 9.0], 12);
        let mut s = Scene::new(&poses, points);
        for i in 1..8 {
            s.add_pair(i, i + 1, |_| true);
        }
        s.add_pair(3, 5, |_| true);
        s.add_pair(4, 6, |_| true);
        let world = Sim3::new(
            0.37,
            rot(0.2, -0.5, 1.0, 70.0),
            Vector3::new(3.0, -1.0, 12.0),
        );
        (s, world)
    }

    fn assert_sim3_eq(a: &Sim3, b: &Sim3, tol: f64) {
        assert!((a.scale - b.scale).abs() < tol * b.scale, "{a:?} vs {b:?}");
        assert!(a.rotation.angle_to(&b.rotation) < tol, "{a:?} vs {b:?}");
        assert!(
            (a.translation - b.translation).norm() < tol * 10.0,
            "{a:?} vs {b:?}"
        );
    }

    #[test]
    fn segment_merge_recovers_a_known_sim3_despite_wrong_points() {
        let (s, world) = setup();
        let opts = MapperOptions::default();
        let mut run = Run::new(&s.input, &opts);
        let a = s.segment(&mut run, &[1, 2, 3, 4], &Sim3::identity());
        let mut b = s.segment(&mut run, &[5, 6, 7, 8], &world);
        let truth = world.inverse();
        assert_sim3_eq(&run.segment_sim3(&a, &b).expect("linked"), &truth, 1e-9);
        // A fifth of b's points far off: RANSAC leaves them out, the fit is still exact.
        for (id, p) in b.points.iter_mut() {
            if id % 5 == 0 {
                p.xyz += Vector3::new(0.5, -0.3, 0.2);
            }
        }
        assert_sim3_eq(&run.segment_sim3(&a, &b).expect("linked"), &truth, 1e-9);
        // Too few links: not merged.
        let strict = MapperOptions {
            merge_min_common_points: 10_000,
            ..Default::default()
        };
        let mut run = Run::new(&s.input, &strict);
        let a = s.segment(&mut run, &[1, 2, 3, 4], &Sim3::identity());
        assert!(run.segment_sim3(&a, &b).is_none());
    }

    #[test]
    fn merged_segments_hold_every_image_at_its_true_pose() {
        let (s, world) = setup();
        let opts = MapperOptions::default();
        let mut run = Run::new(&s.input, &opts);
        let a = s.segment(&mut run, &[1, 2, 3, 4], &Sim3::identity());
        let b = s.segment(&mut run, &[5, 6, 7, 8], &world);
        let merged = run.merge_segments(vec![(b, (5, 6)), (a, (1, 2))]);
        assert_eq!(merged.len(), 1);
        assert_eq!(run.stats.num_merged_segments, 1);
        let seg = &merged[0].0;
        assert_eq!(seg.images.len(), 8);
        // The larger (here: first) segment absorbs the other, in its own world: b's, so the
        // result is the true model mapped by `world`.
        for (id, im) in &seg.images {
            let truth = world.transform_pose(&s.poses[id]);
            assert!(im.cam_from_world.rotation.angle_to(&truth.rotation) < 1e-6);
            assert!((im.cam_from_world.center() - truth.center()).norm() < 1e-5 * world.scale);
        }
        for p in seg.points.values() {
            let x = world.transform_point(&s.truth_of(p.track[0]));
            assert!((p.xyz - x).norm() < 1e-4 * world.scale);
        }
    }
}
