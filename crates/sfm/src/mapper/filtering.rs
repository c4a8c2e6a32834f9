//! Filtering: observations over the reprojection limit, points under the triangulation-angle
//! limit.

use std::collections::BTreeSet;

use endosfm_geometry::{Camera, Rigid3};
use nalgebra::{Vector2, Vector3};
use rayon::prelude::*;

use super::id_table::IdTable;
use super::{reprojection_error, Run, Segment, SegmentPoint};
use crate::correspondence::Observation;
use crate::triangulation::any_angle_at_least;

/// What filtering does to one point.
enum Verdict {
    /// Fewer than two good observations, or none wide enough: the point goes.
    Delete,
    /// These observations go; the rest keep the point at this mean error.
    Trim(Vec<Observation>, f64),
}

/// A segment image as filtering reads it.
struct View<'a> {
    pose: Rigid3,
    center: Vector3<f64>,
    keypoints: &'a [Vector2<f32>],
    camera: &'a Camera,
}

/// The segment's images by id: filtering reads a pose, a camera and a keypoint for every
/// observation of every point it visits, and two map lookups each cost more than the
/// projection.
fn views<'a>(run: &'a Run<'_>, seg: &Segment) -> IdTable<View<'a>> {
    let views = seg.images.iter().map(|(&id, im)| {
        let input = &run.input.images[&id];
        let view = View {
            pose: im.cam_from_world,
            center: im.cam_from_world.center(),
            keypoints: &input.keypoints,
            camera: &run.cameras[&input.camera_id],
        };
        (id, view)
    });
    IdTable::new(views, run.input.images.len())
}

impl Run<'_> {
    /// Filtering's verdict on `point`.
    fn verdict(&self, views: &IdTable<View>, point: &SegmentPoint) -> Verdict {
        let min_angle = self.opts.filter_min_tri_angle.to_radians();
        let max_error = self.opts.filter_max_reproj_error;
        let mut bad = Vec::new();
        let mut centers = Vec::with_capacity(point.track.len());
        let mut sum = 0.0;
        for &o in &point.track {
            let view = &views[o.0];
            let e = reprojection_error(
                view.camera,
                &view.pose,
                &view.keypoints[o.1 as usize],
                &point.xyz,
            );
            if e > max_error {
                bad.push(o);
            } else {
                sum += e;
                centers.push(view.center);
            }
        }
        let good = point.track.len() - bad.len();
        // Early exit on the first pair of rays that is wide enough (all pairs only for the
        // points that fail).
        let wide = good >= 2 && any_angle_at_least(&centers, &point.xyz, min_angle);
        if good < 2 || !wide {
            Verdict::Delete
        } else {
            Verdict::Trim(bad, sum / good as f64)
        }
    }

    /// The verdicts on the given points or all, in their order (absent points are skipped);
    /// a verdict reads only its point and the poses, so they are computed in parallel before
    /// any is carried out.
    fn verdicts(&self, seg: &Segment, only: Option<&BTreeSet<u64>>) -> Vec<(u64, Verdict)> {
        let views = views(self, seg);
        let ids: Vec<u64> = match only {
            Some(s) => s.iter().copied().collect(),
            None => seg.points.keys().copied().collect(),
        };
        ids.par_iter()
            .filter_map(|pid| {
                let p = seg.points.get(pid)?;
                Some((*pid, self.verdict(&views, p)))
            })
            .collect()
    }

    /// Removes observations over the reprojection limit and points under the angle limit, of
    /// the given points or all. Returns the number of removed observations.
    pub(super) fn filter_points(
        &mut self,
        seg: &mut Segment,
        only: Option<&BTreeSet<u64>>,
    ) -> usize {
        let mut removed = 0;
        for (pid, verdict) in self.verdicts(seg, only) {
            match verdict {
                Verdict::Delete => {
                    removed += seg.points[&pid].track.len();
                    self.delete_point(seg, pid);
                }
                Verdict::Trim(bad, error) => {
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
        self.verdicts(seg, None)
            .iter()
            .map(|(pid, v)| match v {
                Verdict::Delete => seg.points[pid].track.len(),
                Verdict::Trim(bad, _) => bad.len(),
            })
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
