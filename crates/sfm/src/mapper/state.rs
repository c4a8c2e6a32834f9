//! Edits of a segment that keep its point ids, keypoint slots and visibility counts consistent.

use endosfm_geometry::Rigid3;
use nalgebra::Vector3;

use super::{Run, Segment, SegmentImage, SegmentPoint};
use crate::correspondence::Observation;

impl Run<'_> {
    pub(super) fn add_image(&mut self, seg: &mut Segment, image_id: u32, pose: Rigid3) {
        let n = self.input.images[&image_id].keypoints.len();
        seg.images.insert(
            image_id,
            SegmentImage {
                cam_from_world: pose,
                point3d_ids: vec![None; n],
            },
        );
    }

    pub(super) fn bump_visible(&mut self, obs: Observation, delta: i64) {
        let input = self.input;
        // One map lookup per correspondence: this runs for every correspondence of every new
        // observation (a long track's observation has one per other frame of the track).
        for &(img, p) in input.graph.correspondences(obs.0, obs.1) {
            let (counts, nv) = self
                .visible
                .entry(img)
                .or_insert_with(|| (vec![0; input.images[&img].keypoints.len()], 0));
            let c = &mut counts[p as usize];
            let before = *c;
            *c = (*c as i64 + delta).max(0) as u32;
            if before == 0 && *c > 0 {
                *nv += 1;
            } else if before > 0 && *c == 0 {
                *nv = nv.saturating_sub(1);
            }
        }
    }

    pub(super) fn create_point(
        &mut self,
        seg: &mut Segment,
        xyz: Vector3<f64>,
        track: Vec<Observation>,
    ) -> u64 {
        let id = seg.next_point_id;
        seg.next_point_id += 1;
        for &o in &track {
            let slot = &mut seg.images.get_mut(&o.0).expect("registered").point3d_ids[o.1 as usize];
            debug_assert!(slot.is_none(), "{o:?} already observes a point");
            *slot = Some(id);
            self.bump_visible(o, 1);
        }
        let mut p = SegmentPoint {
            xyz,
            track,
            error: 0.0,
        };
        p.error = self.point_error(seg, &p);
        seg.points.insert(id, p);
        id
    }

    pub(super) fn point_error(&self, seg: &Segment, p: &SegmentPoint) -> f64 {
        if p.track.is_empty() {
            return 0.0;
        }
        p.track
            .iter()
            .map(|&o| self.reproj_error(&seg.images[&o.0].cam_from_world, o, &p.xyz))
            .sum::<f64>()
            / p.track.len() as f64
    }

    pub(super) fn add_observation(&mut self, seg: &mut Segment, point_id: u64, obs: Observation) {
        let img = seg.images.get_mut(&obs.0).expect("registered");
        if img.point3d_ids[obs.1 as usize].is_some() {
            return;
        }
        img.point3d_ids[obs.1 as usize] = Some(point_id);
        seg.points
            .get_mut(&point_id)
            .expect("point")
            .track
            .push(obs);
        self.settle.point_motion.remove(&point_id);
        self.bump_visible(obs, 1);
    }

    pub(super) fn delete_point(&mut self, seg: &mut Segment, point_id: u64) {
        self.settle.point_motion.remove(&point_id);
        if let Some(p) = seg.points.remove(&point_id) {
            for o in p.track {
                if let Some(img) = seg.images.get_mut(&o.0) {
                    img.point3d_ids[o.1 as usize] = None;
                }
                self.bump_visible(o, -1);
            }
        }
    }

    pub(super) fn delete_observation(
        &mut self,
        seg: &mut Segment,
        point_id: u64,
        obs: Observation,
    ) {
        let Some(p) = seg.points.get_mut(&point_id) else {
            return;
        };
        if p.track.len() <= 2 {
            self.delete_point(seg, point_id);
            return;
        }
        p.track.retain(|&o| o != obs);
        seg.images.get_mut(&obs.0).expect("registered").point3d_ids[obs.1 as usize] = None;
        self.bump_visible(obs, -1);
    }
}
