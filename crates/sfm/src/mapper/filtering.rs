//! Filtering: observations over the reprojection limit, points under the triangulation-angle
//! limit.

use std::collections::BTreeSet;

use nalgebra::Vector3;

use super::{iso, Run, Segment};
use crate::triangulation::triangulation_angle;

/// Whether some pair of camera centres sees `point` under at least `min_angle`.
fn any_angle_at_least(centers: &[Vector3<f64>], point: &Vector3<f64>, min_angle: f64) -> bool {
    for i in 0..centers.len() {
        for j in i + 1..centers.len() {
            if triangulation_angle(&centers[i], &centers[j], point) >= min_angle {
                return true;
            }
        }
    }
    false
}

impl Run<'_> {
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
        let min_angle = self.opts.filter_min_tri_angle.to_radians();
        let max_error = self.opts.filter_max_reproj_error;
        let mut removed = 0;
        let mut bad = Vec::new();
        let mut centers = Vec::new();
        for pid in ids {
            let Some(pt) = seg.points.get(&pid) else {
                continue;
            };
            bad.clear();
            centers.clear();
            let mut sum = 0.0;
            for &o in &pt.track {
                let pose = &seg.images[&o.0].cam_from_world;
                let e = self.reproj_error(&iso(pose), o, &pt.xyz);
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
            let wide = good >= 2 && any_angle_at_least(&centers, &pt.xyz, min_angle);
            if good < 2 || !wide {
                removed += pt.track.len();
                self.delete_point(seg, pid);
                continue;
            }
            for &o in &bad {
                removed += 1;
                self.delete_observation(seg, pid, o);
            }
            if let Some(p) = seg.points.get_mut(&pid) {
                p.error = sum / good as f64;
            }
        }
        removed
    }
}
