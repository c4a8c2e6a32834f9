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
