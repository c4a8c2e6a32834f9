//! Filtering: observations over the reprojection limit, points under the triangulation-angle
//! limit.

use std::collections::BTreeSet;

use nalgebra::Vector3;

use super::{Run, Segment};
use crate::correspondence::Observation;
use crate::triangulation::any_angle_at_least;

/// What filtering does to one point.
enum Verdict {
    /// Fewer than two good observations, or none wide enough: the point goes.
    Delete,
    /// These observations go; the rest keep the point at this mean error.
    Trim(f64),
}

impl Run<'_> {
    /// Filtering's verdict on point `pid`; `bad` receives the observations over the error limit.
    fn verdict(
        &self,
        seg: &Segment,
        pid: u64,
        bad: &mut Vec<Observation>,
        centers: &mut Vec<Vector3<f64>>,
    ) -> Option<Verdict> {
        let pt = seg.points.get(&pid)?;
        let min_angle = self.opts.filter_min_tri_angle.to_radians();
        let max_error = self.opts.filter_max_reproj_error;
        bad.clear();
        centers.clear();
        let mut sum = 0.0;
        for &o in &pt.track {
            let pose = &seg.images[&o.0].cam_from_world;
            let e = self.reproj_error(pose, o, &pt.xyz);
            if e > max_error {
                bad.push(o);
            } else {
                sum += e;
                centers.push(pose.center());
            }
        }
        let good = pt.track.len() - bad.len();
        // Early exit on the first pair of rays that is wide enough (all pairs only for the
        // points that fail).
        let wide = good >= 2 && any_angle_at_least(centers, &pt.xyz, min_angle);
        Some(if good < 2 || !wide {
            Verdict::Delete
        } else {
            Verdict::Trim(sum / good as f64)
        })
    }

    /// Removes observations over the reprojection limit and points under the angle limit, of
    /// the given points or all. Returns the number of removed observations.
    pub(super) fn filter_points(
        &mut self,
        seg: &mut Segment,
        only: Option<&BTreeSet<u64>>,
    ) -> usize {
        let ids: Vec<u64> = match only {
            Some(s) => s.iter().copied().collect(),
            None => seg.points.keys().copied().collect(),
        };
        let mut removed = 0;
        let mut bad = Vec::new();
        let mut centers = Vec::new();
        for pid in ids {
            match self.verdict(seg, pid, &mut bad, &mut centers) {
                None => {}
                Some(Verdict::Delete) => {
                    removed += seg.points[&pid].track.len();
                    self.delete_point(seg, pid);
                }
                Some(Verdict::Trim(error)) => {
                    for &o in &bad {
                        removed += 1;
                        self.delete_observation(seg, pid, o);
                    }
                    if let Some(p) = seg.points.get_mut(&pid) {
                        p.error = error;
                    }
                }
            }
        }
        removed
    }

    /// Observations [`Self::filter_points`] would remove from the whole segment now.
    pub(super) fn observations_filtering_removes(&self, seg: &Segment) -> usize {
        let mut bad = Vec::new();
        let mut centers = Vec::new();
        seg.points
            .iter()
            .map(
                |(&pid, p)| match self.verdict(seg, pid, &mut bad, &mut centers) {
                    Some(Verdict::Delete) => p.track.len(),
                    Some(Verdict::Trim(_)) => bad.len(),
                    None => 0,
                },
            )
            .sum()
    }
}

#[cfg(test)]
mod tests {
    use endosfm_geometry::Sim3;

    use super::*;
    use crate::mapper::test_scene::{box_points, camera_at, rot, Scene};
    use crate::mapper::MapperOptions;

    #[test]
    fn filtering_removes_points_with_large_reprojection_error_or_small_angles() {
        let poses: Vec<(u32, _)> = (1..=3)
            .map(|i| {
                let c = Vector3::new(0.5 * (i - 1) as f64, 0.0, 0.0);
                (i, camera_at(c, rot(0.0, 1.0, 0.0, -(i as f64))))
            })
            .collect();
        let mut points = box_points(200, [-2.0, -2.0, 6.0], [3.0, 2.0, 9.0], 4);
        points.extend(box_points(
            40,
            [-100.0, -80.0, 300.0],
            [100.0, 80.0, 400.0],
            6,
        ));
        let s = Scene::new(&poses, points);
        let opts = MapperOptions::default();
        let mut run = Run::new(&s.input, &opts);
        let mut seg = s.segment(&mut run, &[1, 2, 3], &Sim3::identity());
        let far: BTreeSet<u64> = seg
            .points
            .iter()
            .filter(|(_, p)| p.xyz.z > 100.0)
            .map(|(&id, _)| id)
            .collect();
        // Moved by 0.2 at depths 6 to 9: 10 px and more in every image (limit 4 px).
        let moved: BTreeSet<u64> = seg
            .points
            .keys()
            .copied()
            .filter(|id| !far.contains(id) && id % 10 == 0)
            .collect();
        assert!(far.len() > 10 && moved.len() > 10);
        for id in &moved {
            seg.points.get_mut(id).unwrap().xyz.x += 0.2;
        }
        let before = seg.clone();
        let expected: usize = far
            .iter()
            .chain(&moved)
            .map(|id| before.points[id].track.len())
            .sum();
        // The dry run (the intrinsics guard's measure) counts what filtering then removes.
        assert_eq!(run.observations_filtering_removes(&seg), expected);
        assert_eq!(seg, before);
        assert_eq!(run.filter_points(&mut seg, None), expected);
        assert_eq!(run.observations_filtering_removes(&seg), 0);
        let kept: BTreeSet<u64> = seg.points.keys().copied().collect();
        let want: BTreeSet<u64> = before
            .points
            .keys()
            .copied()
            .filter(|id| !far.contains(id) && !moved.contains(id))
            .collect();
        assert_eq!(kept, want);
        for (id, p) in &seg.points {
            assert_eq!(p.track, before.points[id].track);
            assert!(p.error < 0.01);
        }
        // Their keypoints are free again.
        for id in far.iter().chain(&moved) {
            for o in &before.points[id].track {
                assert_eq!(seg.images[&o.0].point3d_ids[o.1 as usize], None);
            }
        }
        // Filtering again changes nothing.
        assert_eq!(run.filter_points(&mut seg, None), 0);
    }
}
