//! Triangulation and tracks: new points and continued tracks of a registered image, COLMAP's
//! pairwise retriangulation, track completion and merging of points linked by correspondences.

use std::collections::BTreeSet;

use endosfm_geometry::Rigid3;
use nalgebra::Vector3;

use super::id_table::IdTable;
use super::{Run, Segment};
use crate::correspondence::Observation;
use crate::triangulation::{triangulate_checked, TriangulationChecks};

/// Pairs with a smaller fraction of triangulated correspondences are retriangulated (COLMAP's
/// `re_min_ratio`).
const RETRI_MIN_RATIO: f64 = 0.2;

/// Sets the flags (by image slot) of the images of `track` to `value`.
fn mark(flags: &mut [bool], slots: &IdTable<usize>, track: &[Observation], value: bool) {
    for o in track {
        flags[slots[o.0]] = value;
    }
}

impl Run<'_> {
    pub(super) fn tri_checks(&self, image_id: u32) -> TriangulationChecks {
        TriangulationChecks {
            min_angle: self.opts.tri_min_angle.to_radians(),
            // Pixel errors are checked exactly afterwards; this only rejects gross failures.
            max_angular_error: 4.0 * self.opts.tri_max_error / self.focal(image_id),
        }
    }

    /// Continues tracks into `image_id` and triangulates its untriangulated correspondences.
    /// Returns the number of observations added.
    pub(super) fn triangulate_image(&mut self, seg: &mut Segment, image_id: u32) -> usize {
        let n = self.input.images[&image_id].keypoints.len() as u32;
        self.triangulate_keypoints(seg, image_id, 0..n)
    }

    /// [`Self::triangulate_image`] for some keypoints of the image only.
    pub(super) fn triangulate_keypoints(
        &mut self,
        seg: &mut Segment,
        image_id: u32,
        keypoints: impl IntoIterator<Item = u32>,
    ) -> usize {
        let mut added = 0;
        let pose = seg.images[&image_id].cam_from_world;
        let checks = self.tri_checks(image_id);
        for p in keypoints {
            if seg.images[&image_id].point3d_ids[p as usize].is_some() {
                continue;
            }
            if self.bearing((image_id, p)).is_none() {
                continue;
            }
            let corrs = self.input.graph.correspondences(image_id, p);
            if corrs.is_empty() {
                continue;
            }
            // Continuation: join an existing point that reprojects well.
            let mut joined = false;
            for &(img, q) in corrs {
                let Some(si) = seg.images.get(&img) else {
                    continue;
                };
                let Some(pid) = si.point3d_ids[q as usize] else {
                    continue;
                };
                let pt = &seg.points[&pid];
                if pt.track.iter().any(|o| o.0 == image_id) {
                    continue;
                }
                if self.reproj_error(&pose, (image_id, p), &pt.xyz) <= self.opts.tri_max_error {
                    self.add_observation(seg, pid, (image_id, p));
                    added += 1;
                    joined = true;
                    break;
                }
            }
            if joined {
                continue;
            }
            // New point from all untriangulated correspondences in registered images.
            let mut track = vec![(image_id, p)];
            for &(img, q) in corrs {
                if let Some(si) = seg.images.get(&img) {
                    if si.point3d_ids[q as usize].is_none()
                        && !track.iter().any(|o| o.0 == img)
                        && self.bearing((img, q)).is_some()
                    {
                        track.push((img, q));
                    }
                }
            }
            if track.len() < 2 {
                continue;
            }
            if let Some(x) = self.triangulate_track(seg, &track, &checks) {
                let good: Vec<Observation> = track
                    .iter()
                    .copied()
                    .filter(|&o| {
                        self.reproj_error(&seg.images[&o.0].cam_from_world, o, &x)
                            <= self.opts.tri_max_error
                    })
                    .collect();
                if good.len() >= 2 && good[0] == (image_id, p) {
                    added += good.len();
                    self.create_point(seg, x, good);
                }
            }
        }
        added
    }

    /// COLMAP's retriangulation after global BA: only pairs of registered images whose
    /// correspondences are mostly not triangulated (ratio below [`RETRI_MIN_RATIO`]), each pair
    /// once per segment. Retriangulating every keypoint of every image instead made each global
    /// refinement O(all keypoints x correspondences), mostly retrying the same failures.
    /// With `only`, just the pairs with at least one image of it.
    pub(super) fn retriangulate(
        &mut self,
        seg: &mut Segment,
        only: Option<&BTreeSet<u32>>,
    ) -> usize {
        let pairs: Vec<(u32, u32)> = self
            .input
            .graph
            .pairs()
            .map(|(k, _)| k)
            .filter(|(a, b)| {
                seg.images.contains_key(a)
                    && seg.images.contains_key(b)
                    && only.is_none_or(|s| s.contains(a) || s.contains(b))
                    && !self.retriangulated.contains(&(*a, *b))
            })
            .collect();
        let input = self.input;
        let mut changed = 0;
        for (a, b) in pairs {
            let m = input.graph.pair_matches(a, b);
            let (ia, ib) = (&seg.images[&a].point3d_ids, &seg.images[&b].point3d_ids);
            let tri = m
                .iter()
                .filter(|&&(pa, pb)| {
                    matches!((ia[pa as usize], ib[pb as usize]), (Some(x), Some(y)) if x == y)
                })
                .count();
            if tri as f64 >= RETRI_MIN_RATIO * m.len() as f64 {
                continue;
            }
            self.retriangulated.insert((a, b));
            let ka: Vec<u32> = m
                .iter()
                .filter(|&&(pa, _)| ia[pa as usize].is_none())
                .map(|&(pa, _)| pa)
                .collect();
            let kb: Vec<u32> = m
                .iter()
                .filter(|&&(_, pb)| ib[pb as usize].is_none())
                .map(|&(_, pb)| pb)
                .collect();
            changed += self.triangulate_keypoints(seg, a, ka);
            changed += self.triangulate_keypoints(seg, b, kb);
        }
        changed
    }

    pub(super) fn triangulate_track(
        &self,
        seg: &Segment,
        track: &[Observation],
        checks: &TriangulationChecks,
    ) -> Option<Vector3<f64>> {
        let poses: Vec<Rigid3> = track
            .iter()
            .map(|o| seg.images[&o.0].cam_from_world)
            .collect();
        let bearings: Vec<Vector3<f64>> = track.iter().map(|&o| self.bearing(o).unwrap()).collect();
        triangulate_checked(&poses, &bearings, checks)
    }

    /// Track completion (add untriangulated correspondences that reproject well) and merging of
    /// points linked by correspondences. Returns the number of changes.
    pub(super) fn complete_and_merge(
        &mut self,
        seg: &mut Segment,
        only: Option<&BTreeSet<u64>>,
    ) -> usize {
        let ids: Vec<u64> = match only {
            Some(s) => s.iter().copied().collect(),
            None => seg.points.keys().copied().collect(),
        };
        let input = self.input;
        let mut changes = 0;
        let mut track = Vec::new();
        // Which images the point's track holds. A correspondence into one of them changes
        // nothing: it is the point's own observation, or a free keypoint of an image the point
        // is already seen in (one observation per image), or another point's, which cannot be
        // merged because the two share that image (`try_merge`'s first test). On long tracks
        // nearly every correspondence is such, and this flag answers without visiting the
        // image's keypoint slots (a cache miss each; the scan is quadratic in the track length).
        // Both by image slot. Which images are registered (the set does not change here):
        // correspondences into the frames ahead of a sequential model's frontier are answered
        // without a map lookup.
        let slots = std::sync::Arc::clone(&self.slots);
        let mut in_track = vec![false; input.images.len()];
        let mut registered = vec![false; input.images.len()];
        for &id in seg.images.keys() {
            registered[slots[id]] = true;
        }
        for pid in ids {
            let Some(pt) = seg.points.get(&pid) else {
                continue;
            };
            // Seen in every registered image: no correspondence can add or merge anything.
            if pt.track.len() >= seg.images.len() {
                continue;
            }
            track.clear();
            track.extend_from_slice(&pt.track);
            mark(&mut in_track, &slots, &track, true);
            for &o in &track {
                for &(img, q) in input.graph.correspondences(o.0, o.1) {
                    let image_slot = slots[img];
                    if in_track[image_slot] || !registered[image_slot] {
                        continue;
                    }
                    let Some(si) = seg.images.get(&img) else {
                        continue;
                    };
                    // Most correspondences already observe this point: decide on the image's
                    // entry before looking the point up.
                    let slot = si.point3d_ids[q as usize];
                    if slot == Some(pid) {
                        continue;
                    }
                    let Some(pt) = seg.points.get(&pid) else {
                        break;
                    };
                    match slot {
                        None => {
                            if pt.track.iter().any(|t| t.0 == img)
                                || self.bearing((img, q)).is_none()
                            {
                                continue;
                            }
                            let pose = si.cam_from_world;
                            if self.reproj_error(&pose, (img, q), &pt.xyz)
                                <= self.opts.tri_max_error
                            {
                                self.add_observation(seg, pid, (img, q));
                                changes += 1;
                                in_track[image_slot] = true;
                            }
                        }
                        Some(other) if other != pid => {
                            if self.try_merge(seg, pid, other) {
                                changes += 1;
                                if let Some(p) = seg.points.get(&pid) {
                                    mark(&mut in_track, &slots, &p.track, true);
                                }
                            }
                        }
                        _ => {}
                    }
                }
            }
            mark(&mut in_track, &slots, &track, false);
            if let Some(p) = seg.points.get(&pid) {
                mark(&mut in_track, &slots, &p.track, false);
            }
        }
        changes
    }

    pub(super) fn try_merge(&mut self, seg: &mut Segment, a: u64, b: u64) -> bool {
        let (Some(pa), Some(pb)) = (seg.points.get(&a), seg.points.get(&b)) else {
            return false;
        };
        if pb.track.iter().any(|o| pa.track.iter().any(|t| t.0 == o.0)) {
            return false;
        }
        let (na, nb) = (pa.track.len() as f64, pb.track.len() as f64);
        let x = (pa.xyz * na + pb.xyz * nb) / (na + nb);
        let ok = pa.track.iter().chain(&pb.track).all(|&o| {
            self.reproj_error(&seg.images[&o.0].cam_from_world, o, &x) <= self.opts.tri_max_error
        });
        if !ok {
            return false;
        }
        let pb = seg.points.remove(&b).expect("exists");
        for &o in &pb.track {
            seg.images.get_mut(&o.0).expect("registered").point3d_ids[o.1 as usize] = Some(a);
        }
        self.settle.point_motion.remove(&a);
        self.settle.point_motion.remove(&b);
        let pa = seg.points.get_mut(&a).expect("exists");
        pa.xyz = x;
        pa.track.extend(pb.track);
        let p = pa.clone();
        seg.points.get_mut(&a).expect("exists").error = self.point_error(seg, &p);
        true
    }
}

#[cfg(test)]
mod tests {
    use std::collections::BTreeMap;

    use endosfm_geometry::Sim3;

    use super::*;
    use crate::mapper::test_scene::{box_points, camera_at, rot, Scene};
    use crate::mapper::MapperOptions;

    /// Four images 0.5 apart; points 0..300 near (depths 6 to 9, angles of several degrees),
    /// 300..400 far (depths 300 to 400: under 0.3°, below the 1.5° minimum).
    fn scene() -> Scene {
        let poses: Vec<(u32, _)> = (1..=4)
            .map(|i| {
                let c = Vector3::new(0.5 * (i - 1) as f64, 0.0, 0.0);
                (i, camera_at(c, rot(0.0, 1.0, 0.0, -(i as f64))))
            })
            .collect();
        let mut points = box_points(300, [-2.0, -2.0, 6.0], [3.0, 2.0, 9.0], 9);
        points.extend(box_points(
            100,
            [-100.0, -80.0, 300.0],
            [100.0, 80.0, 400.0],
            10,
        ));
        let mut s = Scene::new(&poses, points);
        for (a, b) in [(1, 2), (2, 3), (3, 4)] {
            s.add_pair(a, b, |_| true);
        }
        s
    }

    /// A segment with `images` at their true poses and no points.
    fn bare(s: &Scene, run: &mut Run<'_>, images: &[u32]) -> Segment {
        let mut seg = s.segment(run, &[], &Sim3::identity());
        for id in images {
            run.add_image(&mut seg, *id, s.poses[id]);
        }
        seg
    }

    #[test]
    fn triangulation_recovers_known_points_and_rejects_low_angle_ones() {
        let s = scene();
        let opts = MapperOptions::default();
        let mut run = Run::new(&s.input, &opts);
        let mut seg = bare(&s, &mut run, &[1, 2]);
        let added = run.triangulate_image(&mut seg, 2);
        let near_in_both = (0..300)
            .filter(|&k| s.keypoint(1, k).is_some() && s.keypoint(2, k).is_some())
            .count();
        let far_in_both = (300..400)
            .filter(|&k| s.keypoint(1, k).is_some() && s.keypoint(2, k).is_some())
            .count();
        assert!(
            near_in_both > 150 && far_in_both > 30,
            "{near_in_both} {far_in_both}"
        );
        assert_eq!(
            seg.points.len(),
            near_in_both,
            "one point per near point, none far"
        );
        assert_eq!(added, 2 * near_in_both);
        for p in seg.points.values() {
            assert_eq!(p.track.len(), 2);
            let truth = s.truth_of(p.track[0]);
            assert_eq!(truth, s.truth_of(p.track[1]));
            assert!(
                (p.xyz - truth).norm() < 1e-4 * truth.norm(),
                "{} {truth}",
                p.xyz
            );
            assert!(p.error < 0.01);
        }
        // Image 3: points seen by 1 and 2 continue into it; the rest of its matches with 2 are
        // new points. Never two points of one true point.
        run.add_image(&mut seg, 3, s.poses[&3]);
        run.triangulate_image(&mut seg, 3);
        let mut per_truth: BTreeMap<usize, usize> = BTreeMap::new();
        let mut continued = 0;
        for p in seg.points.values() {
            let k = s.kp_point[&p.track[0].0][p.track[0].1 as usize];
            *per_truth.entry(k).or_insert(0) += 1;
            assert!(k < 300, "far point {k}");
            for o in &p.track {
                assert_eq!(s.kp_point[&o.0][o.1 as usize], k);
            }
            // Seen by 2 and 3: continued (or new) into 3.
            if s.keypoint(2, k).is_some() && s.keypoint(3, k).is_some() {
                assert!(p.track.iter().any(|o| o.0 == 3), "point {k} not in image 3");
                if p.track.len() == 3 {
                    continued += 1;
                }
            }
        }
        assert!(
            per_truth.values().all(|&n| n == 1),
            "one point per true point"
        );
        let in_all = (0..300)
            .filter(|&k| (1..=3).all(|i| s.keypoint(i, k).is_some()))
            .count();
        assert_eq!(continued, in_all);
    }

    #[test]
    fn track_completion_merges_two_points_of_one_true_point() {
        let s = scene();
        let opts = MapperOptions::default();
        let mut run = Run::new(&s.input, &opts);
        let mut seg = bare(&s, &mut run, &[1, 2, 3, 4]);
        // A near point seen by all four images, as two points of two observations each.
        let k = (0..300)
            .find(|&k| (1..=4).all(|i| s.keypoint(i, k).is_some()))
            .expect("a point seen by all");
        let obs = |i: u32| (i, s.keypoint(i, k).unwrap());
        let x = s.points[k];
        let a = run.create_point(&mut seg, x, vec![obs(1), obs(2)]);
        let b = run.create_point(
            &mut seg,
            x + Vector3::new(1e-4, 0.0, 0.0),
            vec![obs(3), obs(4)],
        );
        let changes = run.complete_and_merge(&mut seg, None);
        assert_eq!(changes, 1);
        assert!(!seg.points.contains_key(&b));
        let p = &seg.points[&a];
        let mut track = p.track.clone();
        track.sort_unstable();
        assert_eq!(track, vec![obs(1), obs(2), obs(3), obs(4)]);
        assert!((p.xyz - (x + Vector3::new(0.5e-4, 0.0, 0.0))).norm() < 1e-12);
        for i in 1..=4 {
            assert_eq!(seg.images[&i].point3d_ids[obs(i).1 as usize], Some(a));
        }
    }
}
