//! Registration: P3P LO-RANSAC on the 2D-3D correspondences of one image, loop detection, and
//! its inliers joining their tracks.

use std::collections::BTreeSet;

use super::{Run, Segment};
use endosfm_estimators::{estimate_absolute_pose, AbsolutePoseOptions};

impl Run<'_> {
    pub(super) fn try_register(&mut self, seg: &mut Segment, image_id: u32) -> bool {
        // 2D-3D correspondences: one per keypoint (its first correspondence with a 3D point).
        let n = self.input.images[&image_id].keypoints.len();
        let mut bearings = Vec::new();
        let mut points = Vec::new();
        let mut refs: Vec<(u32, u64)> = Vec::new();
        for p in 0..n as u32 {
            let Some(b) = self.bearing((image_id, p)) else {
                continue;
            };
            let mut seen = BTreeSet::new();
            for &(img, q) in self.input.graph.correspondences(image_id, p) {
                let Some(si) = seg.images.get(&img) else {
                    continue;
                };
                if let Some(pid) = si.point3d_ids[q as usize] {
                    if seen.insert(pid) {
                        bearings.push(b);
                        points.push(seg.points[&pid].xyz);
                        refs.push((p, pid));
                    }
                }
            }
        }
        if bearings.len() < self.opts.abs_pose_min_num_inliers {
            tracing::debug!(
                "image {image_id}: {} 2D-3D correspondences, too few to register",
                bearings.len()
            );
            return false;
        }
        let f = self.focal(image_id);
        let opts = AbsolutePoseOptions {
            max_angular_error: self.opts.abs_pose_max_error / f,
            ..Default::default()
        };
        let Some(res) = estimate_absolute_pose(&bearings, &points, &opts, &mut self.rng) else {
            tracing::debug!(
                "image {image_id}: no pose from {} 2D-3D correspondences",
                bearings.len()
            );
            return false;
        };
        if res.num_inliers < self.opts.abs_pose_min_num_inliers
            || (res.num_inliers as f64)
                < self.opts.abs_pose_min_inlier_ratio * bearings.len() as f64
        {
            tracing::debug!(
                "image {image_id}: {} of {} 2D-3D correspondences are pose inliers, too few to register",
                res.num_inliers,
                bearings.len()
            );
            return false;
        }
        // Loop closure: many inliers on points that no recent image sees.
        let old: BTreeSet<u64> = refs
            .iter()
            .zip(&res.inliers)
            .filter(|&(&(_, pid), &inl)| {
                inl && seg.points[&pid]
                    .track
                    .iter()
                    .all(|o| !self.settle.is_recent(o.0, self.opts))
            })
            .map(|(&(_, pid), _)| pid)
            .collect();
        if old.len() >= self.opts.ba_global_loop_min_points {
            tracing::debug!(
                "image {image_id}: {} inliers on points no recent image sees (loop)",
                old.len()
            );
            self.settle.loop_pending = true;
        }
        tracing::debug!(
            "image {image_id}: registered on {} of {} 2D-3D correspondences",
            res.num_inliers,
            bearings.len()
        );
        self.settle.register(image_id);
        let pose = res.pose;
        self.add_image(seg, image_id, pose);
        // Inliers within the triangulation threshold join their tracks (one per keypoint).
        for (k, &(p, pid)) in refs.iter().enumerate() {
            if !res.inliers[k] || seg.images[&image_id].point3d_ids[p as usize].is_some() {
                continue;
            }
            let Some(pt) = seg.points.get(&pid) else {
                continue;
            };
            if pt.track.iter().any(|o| o.0 == image_id) {
                continue;
            }
            if self.reproj_error(&pose, (image_id, p), &pt.xyz) <= self.opts.tri_max_error {
                self.add_observation(seg, pid, (image_id, p));
            }
        }
        true
    }
}

#[cfg(test)]
mod tests {
    use endosfm_geometry::Sim3;
    use nalgebra::Vector3;

    use super::*;
    use crate::mapper::test_scene::{box_points, camera_at, rot, Scene};
    use crate::mapper::MapperOptions;

    #[test]
    fn registration_recovers_a_known_pose_and_extends_the_tracks() {
        let poses = [
            (1, camera_at(Vector3::zeros(), rot(0.0, 1.0, 0.0, 0.0))),
            (
                2,
                camera_at(Vector3::new(0.7, 0.0, 0.0), rot(0.0, 1.0, 0.0, -2.0)),
            ),
            (
                3,
                camera_at(Vector3::new(1.1, -0.3, 0.4), rot(0.3, 1.0, 0.2, -5.0)),
            ),
            (
                4,
                camera_at(Vector3::new(1.1, 0.3, 0.4), rot(0.3, 1.0, 0.2, -5.0)),
            ),
        ];
        let points = box_points(300, [-2.0, -2.0, 6.0], [3.0, 2.0, 9.0], 5);
        let mut s = Scene::new(&poses, points);
        s.add_pair(1, 2, |_| true);
        s.add_pair(2, 3, |_| true);
        // Image 4: 20 correspondences, fewer than a registration needs (30).
        s.add_pair(2, 4, |k| k % 12 == 0);
        let opts = MapperOptions::default();
        let mut run = Run::new(&s.input, &opts);
        // The segment's world is the true one: the recovered pose must be the true pose.
        let mut seg = s.segment(&mut run, &[1, 2], &Sim3::identity());
        assert!(run.try_register(&mut seg, 3));
        let est = seg.images[&3].cam_from_world;
        let truth = s.poses[&3];
        assert!(est.rotation.angle_to(&truth.rotation) < 1e-6);
        assert!((est.center() - truth.center()).norm() < 1e-5);
        // Every point that image 3 sees joined through its keypoint.
        let mut joined = 0;
        for p in seg.points.values() {
            if let Some(&(_, kp)) = p.track.iter().find(|o| o.0 == 3) {
                assert_eq!(s.truth_of((3, kp)), s.truth_of(p.track[0]));
                joined += 1;
            }
        }
        let expected = seg
            .points
            .values()
            .filter(|p| {
                s.keypoint(3, s.kp_point[&p.track[0].0][p.track[0].1 as usize])
                    .is_some()
            })
            .count();
        assert!(joined > 100);
        assert_eq!(joined, expected);
        assert!(!run.try_register(&mut seg, 4), "too few correspondences");
        assert!(!seg.images.contains_key(&4));
    }
}
