//! Mutual nearest neighbours searched where a keypoint is predicted to land, for frames of one
//! video that see the same surface a few frames apart.
//!
//! Exhaustive matching compares every keypoint of one frame with every keypoint of the other
//! (4,096 x 4,096 similarities per pair), although between neighbouring frames a keypoint moves by
//! a few percent of the image. Here the motion is measured first, then used:
//! 1. **Coarse**: the strongest keypoints of each frame (the detectors keep them best first) are
//!    matched exhaustively, mutual nearest neighbours passing a ratio test: a few hundred
//!    similarities per keypoint instead of thousands.
//! 2. **Flow**: on a grid over the first frame, each cell predicts the displacement as the median
//!    of the coarse matches around it (the surface of a colon is smooth, and the median ignores
//!    the coarse stage's wrong matches); cells without enough matches take the global median.
//! 3. **Fine**: every keypoint is compared only with the other frame's keypoints within a radius
//!    of its predicted position (a bucket grid), and a match must be mutual among those
//!    candidates, with the same ratio and similarity tests as the exhaustive matcher.
//!
//! When the coarse stage finds too few matches to trust the flow (little overlap, a blurred
//! frame), the caller falls back to exhaustive matching. Everything is sequential per pair and
//! deterministic: pairs already run in parallel.

use crate::matcher::{similarity_block, DescriptorSet, MatchOptions};

/// Settings of predicted matching.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct PredictedOptions {
    /// Keypoints of the first frame that take part in the coarse stage (the strongest).
    pub coarse_a: usize,
    /// Keypoints of the second frame they are compared with (the strongest).
    pub coarse_b: usize,
    /// Ratio test of the coarse matches (best / second-best descriptor distance).
    pub coarse_ratio: f32,
    /// Fewest coarse matches that make a flow; below it the pair is matched exhaustively.
    pub min_coarse_matches: usize,
    /// Cells per side of the flow grid.
    pub flow_grid: usize,
    /// Search radius around the predicted position, as a fraction of the larger image side.
    pub radius: f32,
}

impl Default for PredictedOptions {
    fn default() -> Self {
        Self {
            coarse_a: 512,
            coarse_b: 1024,
            coarse_ratio: 0.9,
            min_coarse_matches: 24,
            flow_grid: 8,
            radius: 0.06,
        }
    }
}

/// Keypoint positions of one frame and the frame's size.
#[derive(Debug, Clone, Copy)]
pub struct Frame<'a> {
    /// (x, y) of each keypoint, in the order of the descriptor rows.
    pub xy: &'a [[f32; 2]],
    /// Width and height in pixels.
    pub size: (u32, u32),
}

/// The predicted displacement over a grid of the first frame.
struct Flow {
    cells: usize,
    cell_w: f32,
    cell_h: f32,
    shift: Vec<[f32; 2]>,
}

impl Flow {
    fn at(&self, p: [f32; 2]) -> [f32; 2] {
        let cx = ((p[0] / self.cell_w) as usize).min(self.cells - 1);
        let cy = ((p[1] / self.cell_h) as usize).min(self.cells - 1);
        self.shift[cy * self.cells + cx]
    }
}

fn median(v: &mut [f32]) -> f32 {
    let mid = v.len() / 2;
    *v.select_nth_unstable_by(mid, f32::total_cmp).1
}

/// Coarse matches of the strongest keypoints: mutual nearest neighbours among them that pass
/// the ratio test, as (index in a, index in b).
fn coarse_matches(a: &DescriptorSet, b: &DescriptorSet, opts: &PredictedOptions) -> Vec<[u32; 2]> {
    let (m, n, d) = (
        a.len().min(opts.coarse_a),
        b.len().min(opts.coarse_b),
        a.dim(),
    );
    if m == 0 || n == 0 {
        return Vec::new();
    }
    let mut s = vec![0f32; m * n];
    similarity_block(&a.data()[..m * d], &b.data()[..n * d], m, n, d, &mut s);
    let mut col_best = vec![(f32::NEG_INFINITY, u32::MAX); n];
    let mut rows = Vec::with_capacity(m);
    for (i, row) in s.chunks_exact(n).enumerate() {
        let (mut j1, mut s1, mut s2) = (0usize, f32::NEG_INFINITY, f32::NEG_INFINITY);
        for (j, &v) in row.iter().enumerate() {
            if v > s1 {
                (s2, s1, j1) = (s1, v, j);
            } else if v > s2 {
                s2 = v;
            }
            if v > col_best[j].0 {
                col_best[j] = (v, i as u32);
            }
        }
        rows.push((j1, s1, s2));
    }
    rows.into_iter()
        .enumerate()
        .filter(|&(i, (j, s1, s2))| {
            col_best[j].1 == i as u32 && passes_ratio(s1, s2, opts.coarse_ratio)
        })
        .map(|(i, (j, _, _))| [i as u32, j as u32])
        .collect()
}

/// Lowe's ratio test on the distances of unit vectors (‖a − b‖² = 2 − 2 s).
fn passes_ratio(s1: f32, s2: f32, ratio: f32) -> bool {
    if s2 == f32::NEG_INFINITY {
        return true;
    }
    let d1 = (2.0 - 2.0 * s1).max(0.0).sqrt();
    let d2 = (2.0 - 2.0 * s2).max(0.0).sqrt();
    d1 < ratio * d2
}

/// The flow grid from coarse matches: per cell the median displacement of the matches in the
/// cell and its eight neighbours when there are at least four, else the global median.
fn flow(coarse: &[[u32; 2]], fa: &Frame, fb: &Frame, cells: usize) -> Flow {
    let cell_w = fa.size.0 as f32 / cells as f32;
    let cell_h = fa.size.1 as f32 / cells as f32;
    let mut by_cell: Vec<Vec<[f32; 2]>> = vec![Vec::new(); cells * cells];
    for &[i, j] in coarse {
        let (pa, pb) = (fa.xy[i as usize], fb.xy[j as usize]);
        let cx = ((pa[0] / cell_w).max(0.0) as usize).min(cells - 1);
        let cy = ((pa[1] / cell_h).max(0.0) as usize).min(cells - 1);
        by_cell[cy * cells + cx].push([pb[0] - pa[0], pb[1] - pa[1]]);
    }
    let all: Vec<[f32; 2]> = by_cell.iter().flatten().copied().collect();
    let global = {
        let mut dx: Vec<f32> = all.iter().map(|d| d[0]).collect();
        let mut dy: Vec<f32> = all.iter().map(|d| d[1]).collect();
        [median(&mut dx), median(&mut dy)]
    };
    let mut shift = vec![global; cells * cells];
    let (mut dx, mut dy) = (Vec::new(), Vec::new());
    for cy in 0..cells {
        for cx in 0..cells {
            dx.clear();
            dy.clear();
            for ny in cy.saturating_sub(1)..(cy + 2).min(cells) {
                for nx in cx.saturating_sub(1)..(cx + 2).min(cells) {
                    for d in &by_cell[ny * cells + nx] {
                        dx.push(d[0]);
                        dy.push(d[1]);
                    }
                }
            }
            if dx.len() >= 4 {
                shift[cy * cells + cx] = [median(&mut dx), median(&mut dy)];
            }
        }
    }
    Flow {
        cells,
        cell_w,
        cell_h,
        shift,
    }
}

/// The keypoints of a frame bucketed on a square grid (indices per cell, cells row-major).
struct Buckets {
    cell: f32,
    nx: usize,
    ny: usize,
    start: Vec<u32>,
    index: Vec<u32>,
}

impl Buckets {
    fn new(frame: &Frame, cell: f32) -> Buckets {
        let nx = ((frame.size.0 as f32 / cell).ceil() as usize).max(1);
        let ny = ((frame.size.1 as f32 / cell).ceil() as usize).max(1);
        let cell_of = |p: [f32; 2]| {
            let x = ((p[0] / cell).max(0.0) as usize).min(nx - 1);
            let y = ((p[1] / cell).max(0.0) as usize).min(ny - 1);
            y * nx + x
        };
        let mut count = vec![0u32; nx * ny + 1];
        for &p in frame.xy {
            count[cell_of(p) + 1] += 1;
        }
        for k in 1..count.len() {
            count[k] += count[k - 1];
        }
        let mut fill = count.clone();
        let mut index = vec![0u32; frame.xy.len()];
        for (j, &p) in frame.xy.iter().enumerate() {
            let c = cell_of(p);
            index[fill[c] as usize] = j as u32;
            fill[c] += 1;
        }
        Buckets {
            cell,
            nx,
            ny,
            start: count,
            index,
        }
    }

    /// Calls `f` with every keypoint index whose cell meets the square [p - r, p + r].
    fn around(&self, p: [f32; 2], r: f32, mut f: impl FnMut(u32)) {
        let lo = |v: f32| ((v - r) / self.cell).floor().max(0.0) as usize;
        let hi = |v: f32, n: usize| (((v + r) / self.cell).floor().max(0.0) as usize).min(n - 1);
        let (x0, x1) = (lo(p[0]), hi(p[0], self.nx));
        let (y0, y1) = (lo(p[1]), hi(p[1], self.ny));
        if x0 > x1 || y0 > y1 {
            return;
        }
        for y in y0..=y1 {
            let row = y * self.nx;
            let (s, e) = (self.start[row + x0], self.start[row + x1 + 1]);
            for &j in &self.index[s as usize..e as usize] {
                f(j);
            }
        }
    }
}

fn dot(a: &[f32], b: &[f32]) -> f32 {
    // Eight partial sums: the compiler keeps them in vector registers.
    let mut acc = [0f32; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for k in 0..8 {
            acc[k] += x[k] * y[k];
        }
    }
    let tail: f32 = ra.iter().zip(rb).map(|(x, y)| x * y).sum();
    acc.iter().sum::<f32>() + tail
}

/// Matches of `a` (in frame `fa`) and `b` (in `fb`) searched around predicted positions, as
/// (index in a, index in b) sorted by the index in a; `None` when the coarse stage found too
/// few matches to predict motion (match exhaustively then). `options` are the exhaustive
/// matcher's tests (mutual, ratio, minimum similarity), applied among the candidates.
pub fn match_predicted(
    a: &DescriptorSet,
    b: &DescriptorSet,
    fa: &Frame,
    fb: &Frame,
    options: &MatchOptions,
    predicted: &PredictedOptions,
) -> Option<Vec<[u32; 2]>> {
    if a.is_empty() || b.is_empty() || a.dim() != b.dim() {
        return None;
    }
    debug_assert!(fa.xy.len() == a.len() && fb.xy.len() == b.len());
    let coarse = coarse_matches(a, b, predicted);
    if coarse.len() < predicted.min_coarse_matches {
        return None;
    }
    let flow = flow(&coarse, fa, fb, predicted.flow_grid.max(1));
    let r = predicted.radius * fa.size.0.max(fa.size.1) as f32;
    let r2 = r * r;
    let buckets = Buckets::new(fb, r);
    let mut col_best = vec![(f32::NEG_INFINITY, u32::MAX); b.len()];
    let mut rows: Vec<(u32, f32, f32)> = Vec::with_capacity(a.len());
    for (i, &pa) in fa.xy.iter().enumerate() {
        let d = flow.at(pa);
        let p = [pa[0] + d[0], pa[1] + d[1]];
        let ai = a.row(i);
        let (mut j1, mut s1, mut s2) = (u32::MAX, f32::NEG_INFINITY, f32::NEG_INFINITY);
        buckets.around(p, r, |j| {
            let pb = fb.xy[j as usize];
            let (ex, ey) = (pb[0] - p[0], pb[1] - p[1]);
            if ex * ex + ey * ey > r2 {
                return;
            }
            let s = dot(ai, b.row(j as usize));
            // Ties keep the smaller index, as the exhaustive matcher does.
            if s > s1 || (s == s1 && j < j1) {
                if j1 != u32::MAX {
                    s2 = s2.max(s1);
                }
                (s1, j1) = (s, j);
            } else if s > s2 {
                s2 = s;
            }
            let c = &mut col_best[j as usize];
            if s > c.0 {
                *c = (s, i as u32);
            }
        });
        rows.push((j1, s1, s2));
    }
    let mut out = Vec::new();
    for (i, &(j, s1, s2)) in rows.iter().enumerate() {
        if j == u32::MAX || (options.mutual && col_best[j as usize].1 != i as u32) {
            continue;
        }
        if options.min_similarity.is_some_and(|t| s1 < t) {
            continue;
        }
        if options
            .max_ratio
            .is_some_and(|ratio| !passes_ratio(s1, s2, ratio))
        {
            continue;
        }
        out.push([i as u32, j]);
    }
    Some(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// Two frames of `n` keypoints with random unit descriptors: frame b sees frame a's
    /// keypoints moved by a smooth flow (a zoom about the centre plus a shift) and re-ordered,
    /// with small descriptor noise. Returns the sets, the positions and b's index of each a.
    #[allow(clippy::type_complexity)]
    fn scene(
        n: usize,
        seed: u64,
    ) -> (
        DescriptorSet,
        DescriptorSet,
        Vec<[f32; 2]>,
        Vec<[f32; 2]>,
        Vec<usize>,
    ) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let d = 64;
        let xa: Vec<[f32; 2]> = (0..n)
            .map(|_| [rng.random_range(0.0..480.0), rng.random_range(0.0..480.0)])
            .collect();
        let da: Vec<f32> = (0..n * d).map(|_| rng.random_range(-1.0..1.0)).collect();
        let mut perm: Vec<usize> = (0..n).collect();
        for k in (1..n).rev() {
            perm.swap(k, rng.random_range(0..=k));
        }
        let mut xb = vec![[0f32; 2]; n];
        let mut db = vec![0f32; n * d];
        for i in 0..n {
            let j = perm[i];
            let p = xa[i];
            xb[j] = [
                240.0 + 1.05 * (p[0] - 240.0) + 12.0,
                240.0 + 1.05 * (p[1] - 240.0) - 7.0,
            ];
            for k in 0..d {
                db[j * d + k] = da[i * d + k] + rng.random_range(-0.05..0.05);
            }
        }
        (
            DescriptorSet::from_f32(d, da).unwrap(),
            DescriptorSet::from_f32(d, db).unwrap(),
            xa,
            xb,
            perm,
        )
    }

    #[test]
    fn finds_the_true_correspondences_of_a_smooth_motion() {
        let (a, b, xa, xb, truth) = scene(3000, 1);
        let (fa, fb) = (
            Frame {
                xy: &xa,
                size: (480, 480),
            },
            Frame {
                xy: &xb,
                size: (480, 480),
            },
        );
        let m = match_predicted(
            &a,
            &b,
            &fa,
            &fb,
            &MatchOptions::default(),
            &Default::default(),
        )
        .expect("enough coarse matches");
        let right = m
            .iter()
            .filter(|&&[i, j]| truth[i as usize] == j as usize)
            .count();
        assert!(right >= 2900, "{right} of 3000 found");
        assert_eq!(right, m.len(), "every match is a true one");
        // The same as exhaustive mutual nearest neighbours on this easy case.
        let exact = crate::match_descriptors_f32(&a, &b, &MatchOptions::default()).unwrap();
        assert_eq!(m, exact);
    }

    #[test]
    fn too_little_overlap_falls_back_to_exhaustive_matching() {
        let (a, _, xa, _, _) = scene(600, 2);
        let (c, _, xc, _, _) = scene(600, 3);
        let (fa, fc) = (
            Frame {
                xy: &xa,
                size: (480, 480),
            },
            Frame {
                xy: &xc,
                size: (480, 480),
            },
        );
        assert!(match_predicted(
            &a,
            &c,
            &fa,
            &fc,
            &MatchOptions::default(),
            &Default::default()
        )
        .is_none());
    }
}
