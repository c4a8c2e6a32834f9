//! Segment merge: segments linked by correspondences between their 3D points, aligned by a
//! robust Sim3 and absorbed into the larger one.

use std::collections::{BTreeMap, BTreeSet};

use endosfm_geometry::Sim3;
use nalgebra::Vector3;
use rand::Rng;

use super::{iso, GlobalBaKind, Run, Segment, SegmentPoint};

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
            return None;
        }
        // RANSAC over 3-point Umeyama; inliers within 5 % of the scene extent of `a`.
        let centroid = dst.iter().sum::<Vector3<f64>>() / dst.len() as f64;
        let extent = (dst
            .iter()
            .map(|d| (d - centroid).norm_squared())
            .sum::<f64>()
            / dst.len() as f64)
            .sqrt();
        let thr = 0.05 * extent.max(1e-9);
        let mut best: Option<(usize, Sim3)> = None;
        for _ in 0..200 {
            let idx: Vec<usize> = (0..3)
                .map(|_| self.rng.random_range(0..src.len()))
                .collect();
            if idx[0] == idx[1] || idx[1] == idx[2] || idx[0] == idx[2] {
                continue;
            }
            let s: Vec<_> = idx.iter().map(|&k| src[k]).collect();
            let d: Vec<_> = idx.iter().map(|&k| dst[k]).collect();
            let Some(sim) = Sim3::umeyama(&s, &d, true) else {
                continue;
            };
            let n = src
                .iter()
                .zip(&dst)
                .filter(|(s, d)| (sim.transform_point(s) - **d).norm() < thr)
                .count();
            if best.as_ref().is_none_or(|b| n > b.0) {
                best = Some((n, sim));
            }
        }
        let (n, sim) = best?;
        if n < self.opts.merge_min_common_points || (n as f64) < 0.5 * src.len() as f64 {
            return None;
        }
        let (s, d): (Vec<_>, Vec<_>) = src
            .iter()
            .zip(&dst)
            .filter(|(s, d)| (sim.transform_point(s) - **d).norm() < thr)
            .map(|(s, d)| (*s, *d))
            .unzip();
        Sim3::umeyama(&s, &d, true)
    }

    pub(super) fn absorb(&mut self, a: &mut Segment, b: Segment, sim: &Sim3) {
        let mut pid_map = BTreeMap::new();
        for (&img, si) in &b.images {
            self.add_image(a, img, iso(&sim.transform_pose(&si.cam_from_world)));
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
