//! Next-image choice: the pool's candidates ordered by COLMAP's visibility-pyramid score.

use super::{Run, Segment};

impl Run<'_> {
    pub(super) fn register_next(&mut self, seg: &mut Segment) -> Option<u32> {
        let mut cands: Vec<(u64, u32)> = self
            .visible
            .iter()
            .filter(|(id, &(_, n))| {
                n >= self.opts.abs_pose_min_num_inliers
                    && !seg.images.contains_key(id)
                    && !self.used.contains(id)
                    && self.reg_trials.get(id).copied().unwrap_or(0) < self.opts.max_reg_trials
            })
            .map(|(&id, _)| (self.pyramid_score(id), id))
            .collect();
        cands.sort_by(|a, b| b.0.cmp(&a.0).then(a.1.cmp(&b.1)));
        for (_, id) in cands {
            if self.try_register(seg, id) {
                return Some(id);
            }
            *self.reg_trials.entry(id).or_insert(0) += 1;
            self.stats.num_registration_failures += 1;
        }
        None
    }

    /// COLMAP's visibility pyramid: occupied cells of the visible points on 6 levels, finer
    /// levels weighted more, so that points spread over the image score higher.
    pub(super) fn pyramid_score(&self, image_id: u32) -> u64 {
        let im = &self.input.images[&image_id];
        let cam = &self.cameras[&im.camera_id];
        let (w, h) = (cam.width.max(1) as f64, cam.height.max(1) as f64);
        let Some((vis, _)) = self.visible.get(&image_id) else {
            return 0;
        };
        const LEVELS: usize = 6;
        // Occupancy grids (n x n cells on level l, n = 2^(l+1)) and their occupied counts; this
        // runs for every candidate before every registration, so no sets.
        let mut grids: Vec<Vec<bool>> = (0..LEVELS)
            .map(|l| vec![false; (2usize << l) * (2usize << l)])
            .collect();
        let mut occupied = [0u64; LEVELS];
        for (p, &c) in vis.iter().enumerate() {
            if c == 0 {
                continue;
            }
            let uv = im.keypoints[p].cast::<f64>();
            for (l, grid) in grids.iter_mut().enumerate() {
                let n = 2usize << l;
                let cx = ((uv.x / w * n as f64).floor().max(0.0) as usize).min(n - 1);
                let cy = ((uv.y / h * n as f64).floor().max(0.0) as usize).min(n - 1);
                let cell = &mut grid[cy * n + cx];
                if !*cell {
                    *cell = true;
                    occupied[l] += 1;
                }
            }
        }
        occupied
            .iter()
            .enumerate()
            .map(|(l, &k)| k * (2u64 << l))
            .sum()
    }
}

#[cfg(test)]
mod tests {
    use endosfm_geometry::Sim3;
    use nalgebra::Vector3;

    use super::*;
    use crate::mapper::test_scene::{box_points, camera_at, rot, Scene};
    use crate::mapper::MapperOptions;

    /// Images 1 and 2 (registered) see 300 points; 3 and 4 are candidates at the same distance,
    /// 3 matched to 1 on every point, 4 on every third only.
    fn scene() -> Scene {
        let poses = [
            (1, camera_at(Vector3::zeros(), rot(0.0, 1.0, 0.0, 0.0))),
            (
                2,
                camera_at(Vector3::new(0.6, 0.0, 0.0), rot(0.0, 1.0, 0.0, -2.0)),
            ),
            (
                3,
                camera_at(Vector3::new(1.2, 0.0, 0.0), rot(0.0, 1.0, 0.0, -4.0)),
            ),
            (
                4,
                camera_at(Vector3::new(1.2, 0.1, 0.0), rot(0.0, 1.0, 0.0, -4.0)),
            ),
        ];
        let points = box_points(300, [-2.0, -2.0, 6.0], [3.0, 2.0, 9.0], 3);
        let mut s = Scene::new(&poses, points);
        s.add_pair(1, 2, |_| true);
        s.add_pair(1, 3, |_| true);
        s.add_pair(1, 4, |k| k % 3 == 0);
        s
    }

    #[test]
    fn the_next_image_is_the_one_seeing_most_triangulated_points() {
        let s = scene();
        let opts = MapperOptions::default();
        let mut run = Run::new(&s.input, &opts);
        let mut seg = s.segment(&mut run, &[1, 2], &Sim3::identity());
        assert!(run.pyramid_score(3) > run.pyramid_score(4));
        assert_eq!(run.register_next(&mut seg), Some(3));
        assert!(seg.images.contains_key(&3) && !seg.images.contains_key(&4));
        // Then the other one (no failures on the way).
        assert_eq!(run.register_next(&mut seg), Some(4));
        assert_eq!(run.stats.num_registration_failures, 0);
        assert_eq!(run.register_next(&mut seg), None);
    }

    #[test]
    fn the_pyramid_score_counts_occupied_cells_finer_levels_more() {
        let s = scene();
        let opts = MapperOptions::default();
        let mut run = Run::new(&s.input, &opts);
        assert_eq!(run.pyramid_score(3), 0, "nothing visible yet");
        // One visible keypoint: one cell on each of the 6 levels, weights 2, 4, ..., 64.
        run.visible.insert(3, (vec![0; s.kp_point[&3].len()], 1));
        run.visible.get_mut(&3).unwrap().0[0] = 1;
        assert_eq!(run.pyramid_score(3), 126);
        // Spread beats clustered: points over the whole image against as many in one quadrant.
        let kps = &s.input.images[&3].keypoints;
        let n = kps.len();
        let left_top: Vec<usize> = (0..n)
            .filter(|&k| kps[k].x < 320.0 && kps[k].y < 240.0)
            .collect();
        let counts = |ks: &[usize]| {
            let mut c = vec![0u32; n];
            for &k in ks {
                c[k] = 1;
            }
            c
        };
        run.visible.insert(3, (counts(&left_top), left_top.len()));
        let clustered = run.pyramid_score(3);
        let spread: Vec<usize> = (0..n).step_by(n / left_top.len()).collect();
        assert!(spread.len() >= left_top.len());
        let spread = &spread[..left_top.len()];
        run.visible.insert(3, (counts(spread), spread.len()));
        assert!(run.pyramid_score(3) > clustered);
    }
}
