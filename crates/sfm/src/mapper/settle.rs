//! The global-BA schedule of a segment ([`Settle`]) and the kinds of global BA ([`GlobalBaKind`]):
//! growth ratios while the model is small, frozen global BAs of the unsettled part when large.

use std::collections::BTreeMap;

use endosfm_geometry::Rigid3;

use super::MapperOptions;
use crate::correspondence::Observation;

/// The kind of a global BA during growth.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum GlobalBaKind {
    /// Every image and point variable; with `intrinsics`, the intrinsics of the cameras that are
    /// refined at all ([`MapperOptions::refine_intrinsics`]) too.
    Full { intrinsics: bool },
    /// Settled images and points held constant (or left out when nothing variable sees them),
    /// intrinsics constant: the problem stays about the size of the recent part of the model.
    Frozen,
}

/// Per-segment state of the global BA schedule and of the freezing: registration order, the
/// size of each image's and point's last update, and what happened since the last global BA.
#[derive(Debug, Clone, Default, PartialEq)]
pub(super) struct Settle {
    /// Registration order of the segment's images.
    pub(super) reg_index: BTreeMap<u32, usize>,
    pub(super) num_registered: usize,
    /// How far (pixels of projection) the last BA that refined it moved each image / point;
    /// absent: not refined since it was added, or its track changed since.
    pub(super) image_motion: BTreeMap<u32, f64>,
    pub(super) point_motion: BTreeMap<u64, f64>,
    /// Sum over the local BAs since the last global BA of their largest older-image update.
    pub(super) local_motion: f64,
    /// A registration saw many points that no recent image sees.
    pub(super) loop_pending: bool,
    /// Model size at the last global BA, the last full one, the last one with intrinsics.
    pub(super) last_images: usize,
    pub(super) last_points: usize,
    pub(super) last_full_images: usize,
    pub(super) last_intrinsics_images: usize,
}

impl Settle {
    /// State for a segment that starts with `num_images` images and `num_points` points (the
    /// initial pair, refined once).
    pub(super) fn new(images: &[u32], num_points: usize) -> Self {
        let mut s = Settle::default();
        for &id in images {
            s.register(id);
        }
        s.last_images = images.len();
        s.last_points = num_points;
        s.last_full_images = images.len();
        s.last_intrinsics_images = images.len();
        s
    }

    pub(super) fn register(&mut self, image_id: u32) {
        self.reg_index.insert(image_id, self.num_registered);
        self.num_registered += 1;
    }

    /// Among the `ba_global_recent_images` most recently registered (or not registered here).
    pub(super) fn is_recent(&self, image_id: u32, opts: &MapperOptions) -> bool {
        self.reg_index
            .get(&image_id)
            .is_none_or(|&k| k + opts.ba_global_recent_images >= self.num_registered)
    }

    pub(super) fn image_settled(&self, image_id: u32, opts: &MapperOptions) -> bool {
        !self.is_recent(image_id, opts)
            && self
                .image_motion
                .get(&image_id)
                .is_some_and(|&m| m < opts.ba_global_freeze_tolerance_px)
    }

    pub(super) fn point_settled(
        &self,
        point_id: u64,
        track: &[Observation],
        opts: &MapperOptions,
    ) -> bool {
        self.point_motion
            .get(&point_id)
            .is_some_and(|&m| m < opts.ba_global_freeze_tolerance_px)
            && track.iter().all(|o| !self.is_recent(o.0, opts))
    }

    /// The global BA due now, if any, for a model of `num_images` images and `num_points`
    /// points; `refines_intrinsics`: some camera of the model has its intrinsics refined.
    pub(super) fn due(
        &self,
        opts: &MapperOptions,
        num_images: usize,
        num_points: usize,
        refines_intrinsics: bool,
    ) -> Option<GlobalBaKind> {
        let (ni, np) = (num_images as f64, num_points as f64);
        let grown = ni >= opts.ba_global_images_ratio * self.last_images as f64
            || np >= opts.ba_global_points_ratio * self.last_points as f64;
        if num_images < opts.ba_global_freeze_min_images {
            return grown.then_some(GlobalBaKind::Full { intrinsics: true });
        }
        let intrinsics = refines_intrinsics
            && ni >= opts.ba_global_intrinsics_ratio * self.last_intrinsics_images as f64;
        let full_loop = self.loop_pending
            && ni >= opts.ba_global_full_images_ratio * self.last_full_images as f64;
        if intrinsics || full_loop {
            return Some(GlobalBaKind::Full { intrinsics });
        }
        let frozen = grown
            || num_images >= self.last_images + opts.ba_global_max_interval
            || self.local_motion >= opts.ba_global_max_local_motion_px;
        frozen.then_some(GlobalBaKind::Frozen)
    }

    /// Records a global BA of `kind` at this model size.
    pub(super) fn done(&mut self, kind: GlobalBaKind, num_images: usize, num_points: usize) {
        self.last_images = num_images;
        self.last_points = num_points;
        self.local_motion = 0.0;
        if let GlobalBaKind::Full { intrinsics } = kind {
            self.last_full_images = num_images;
            self.loop_pending = false;
            if intrinsics {
                self.last_intrinsics_images = num_images;
            }
        }
    }
}

/// How far (pixels at focal length `focal`) a pose update moves the projections of points at
/// distance `depth`: rotation angle plus centre shift over depth.
pub(super) fn pose_motion_px(old: &Rigid3, new: &Rigid3, depth: f64, focal: f64) -> f64 {
    let angle = (new.rotation * old.rotation.inverse()).angle();
    let shift = (new.center() - old.center()).norm();
    focal * (angle + shift / depth.max(1e-12))
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{UnitQuaternion, Vector3};

    fn opts() -> MapperOptions {
        MapperOptions {
            ba_global_freeze_min_images: 40,
            ba_global_recent_images: 3,
            ba_global_freeze_tolerance_px: 0.1,
            ba_global_max_interval: 20,
            ba_global_max_local_motion_px: 5.0,
            ba_global_images_ratio: 1.1,
            ba_global_points_ratio: 1.3,
            ba_global_full_images_ratio: 1.1,
            ba_global_intrinsics_ratio: 2.0,
            ..Default::default()
        }
    }

    fn settle_at(images: usize, points: usize) -> Settle {
        let ids: Vec<u32> = (0..images as u32).collect();
        Settle::new(&ids, points)
    }

    #[test]
    fn small_models_use_the_growth_ratios_with_full_global_bas() {
        let o = opts();
        let s = settle_at(20, 1000);
        // 21 < 1.1 * 20 = 22 and 1299 < 1.3 * 1000: nothing due.
        assert_eq!(s.due(&o, 21, 1299, true), None);
        assert_eq!(
            s.due(&o, 22, 1000, false),
            Some(GlobalBaKind::Full { intrinsics: true })
        );
        assert_eq!(
            s.due(&o, 21, 1300, false),
            Some(GlobalBaKind::Full { intrinsics: true })
        );
        // Loops and local motion do not matter below the freezing size.
        let mut s = s;
        s.loop_pending = true;
        s.local_motion = 100.0;
        assert_eq!(s.due(&o, 21, 1000, false), None);
    }

    #[test]
    fn large_models_get_frozen_global_bas_by_ratio_interval_and_local_motion() {
        let o = opts();
        let mut s = settle_at(300, 50_000);
        s.last_intrinsics_images = 200;
        // 319 images: below 1.1 x 300 and under the 20-image interval.
        assert_eq!(s.due(&o, 319, 50_000, false), None);
        assert_eq!(s.due(&o, 320, 50_000, false), Some(GlobalBaKind::Frozen));
        assert_eq!(s.due(&o, 301, 65_000, false), Some(GlobalBaKind::Frozen));
        s.local_motion = 4.99;
        assert_eq!(s.due(&o, 301, 50_000, false), None);
        s.local_motion = 5.0;
        assert_eq!(s.due(&o, 301, 50_000, false), Some(GlobalBaKind::Frozen));
        s.done(GlobalBaKind::Frozen, 301, 50_100);
        assert_eq!(s.local_motion, 0.0);
        assert_eq!(
            (s.last_images, s.last_points, s.last_full_images),
            (301, 50_100, 300)
        );
        assert_eq!(s.due(&o, 320, 50_100, false), None);
        assert_eq!(s.due(&o, 321, 50_100, false), Some(GlobalBaKind::Frozen));
    }

    #[test]
    fn loops_and_intrinsics_make_full_global_bas_at_most_at_their_ratios() {
        let o = opts();
        let mut s = settle_at(300, 50_000);
        s.loop_pending = true;
        // Full only once the model is 1.1x the last full BA's; until then a pending loop
        // changes nothing.
        assert_eq!(s.due(&o, 329, 50_000, false), Some(GlobalBaKind::Frozen));
        assert_eq!(
            s.due(&o, 330, 50_000, false),
            Some(GlobalBaKind::Full { intrinsics: false })
        );
        s.done(GlobalBaKind::Full { intrinsics: false }, 330, 50_000);
        assert!(!s.loop_pending);
        assert_eq!((s.last_full_images, s.last_intrinsics_images), (330, 300));
        // Intrinsics: at 2x the images of their last refinement, and only when refined at all.
        assert_eq!(s.due(&o, 599, 50_000, true), Some(GlobalBaKind::Frozen));
        assert_eq!(s.due(&o, 600, 50_000, false), Some(GlobalBaKind::Frozen));
        assert_eq!(
            s.due(&o, 600, 50_000, true),
            Some(GlobalBaKind::Full { intrinsics: true })
        );
        s.done(GlobalBaKind::Full { intrinsics: true }, 600, 50_000);
        assert_eq!(s.last_intrinsics_images, 600);
    }

    #[test]
    fn recent_images_and_their_points_never_settle() {
        let o = opts(); // 3 recent images
        let mut s = settle_at(10, 0); // images 0..9 registered in order
        assert!(!s.is_recent(6, &o));
        assert!(s.is_recent(7, &o) && s.is_recent(9, &o));
        assert!(s.is_recent(99, &o), "not registered: never frozen");
        // Settled: old and its last update below the tolerance.
        assert!(!s.image_settled(2, &o), "never refined");
        s.image_motion.insert(2, 0.099);
        s.image_motion.insert(3, 0.1);
        s.image_motion.insert(8, 0.0);
        assert!(s.image_settled(2, &o));
        assert!(!s.image_settled(3, &o), "moved by the tolerance");
        assert!(!s.image_settled(8, &o), "recent");
        s.point_motion.insert(5, 0.01);
        assert!(s.point_settled(5, &[(1, 0), (6, 4)], &o));
        assert!(
            !s.point_settled(5, &[(1, 0), (7, 4)], &o),
            "seen by a recent image"
        );
        assert!(!s.point_settled(6, &[(1, 0), (2, 4)], &o), "never refined");
        // Registering moves the recent window.
        s.register(10);
        assert!(!s.is_recent(7, &o) && s.is_recent(8, &o));
    }

    #[test]
    fn pose_motion_is_the_rotation_angle_plus_the_centre_shift_over_depth_in_pixels() {
        let old = Rigid3::identity();
        let rot = Rigid3::new(
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 0.002),
            Vector3::zeros(),
        );
        assert!((pose_motion_px(&old, &rot, 10.0, 100.0) - 0.2).abs() < 1e-12);
        // Identity rotation, centre moved by 0.5 at depth 10 and focal 100: 5 px.
        let moved = Rigid3::new(UnitQuaternion::identity(), Vector3::new(0.0, 0.3, -0.4));
        assert!((pose_motion_px(&old, &moved, 10.0, 100.0) - 5.0).abs() < 1e-12);
        assert_eq!(pose_motion_px(&moved, &moved, 10.0, 100.0), 0.0);
    }
}
