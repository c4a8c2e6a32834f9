//! Nearest-neighbour distances between point clouds on a uniform hash grid (exact, not approximate).

use std::collections::HashMap;

use nalgebra::Vector3;

/// An exact nearest-neighbour index over a fixed point set.
pub struct NearestIndex<'a> {
    points: &'a [Vector3<f64>],
    cell: f64,
    grid: HashMap<(i64, i64, i64), Vec<u32>>,
}

impl<'a> NearestIndex<'a> {
    /// Indexes `points` (non-finite points are ignored). The cell size is chosen so that a cell
    /// holds a few points on average for a cloud spread over its bounding box's surface.
    pub fn new(points: &'a [Vector3<f64>]) -> Self {
        let finite: Vec<&Vector3<f64>> = points
            .iter()
            .filter(|p| p.iter().all(|v| v.is_finite()))
            .collect();
        let (mut lo, mut hi) = (
            Vector3::repeat(f64::INFINITY),
            Vector3::repeat(f64::NEG_INFINITY),
        );
        for p in &finite {
            lo = lo.inf(p);
            hi = hi.sup(p);
        }
        let extent = if finite.is_empty() {
            1.0
        } else {
            (hi - lo).max().max(1e-12)
        };
        // Surface-like clouds: n points over ~extent^2 area, aim for ~4 points per cell.
        let cell = (extent / (finite.len().max(1) as f64 / 4.0).sqrt().max(1.0)).max(extent * 1e-6);
        let mut grid: HashMap<(i64, i64, i64), Vec<u32>> = HashMap::new();
        for (i, p) in points.iter().enumerate() {
            if p.iter().all(|v| v.is_finite()) {
                grid.entry(key(p, cell)).or_default().push(i as u32);
            }
        }
        Self { points, cell, grid }
    }

    /// Distance from `q` to its nearest indexed point (excluding index `skip`, for self-queries);
    /// `None` when the index is empty.
    pub fn nearest_distance(&self, q: &Vector3<f64>, skip: Option<usize>) -> Option<f64> {
        if self.grid.is_empty() {
            return None;
        }
        let (cx, cy, cz) = key(q, self.cell);
        let mut best = f64::INFINITY;
        // Grow the search shell until no unvisited cell can hold anything closer.
        for ring in 0i64.. {
            if best.is_finite() && (ring - 1) as f64 * self.cell > best {
                break;
            }
            for dx in -ring..=ring {
                for dy in -ring..=ring {
                    for dz in -ring..=ring {
                        if dx.abs().max(dy.abs()).max(dz.abs()) != ring {
                            continue;
                        }
                        if let Some(ids) = self.grid.get(&(cx + dx, cy + dy, cz + dz)) {
                            for &i in ids {
                                if Some(i as usize) == skip {
                                    continue;
                                }
                                best = best.min((self.points[i as usize] - q).norm());
                            }
                        }
                    }
                }
            }
            // A query far outside the cloud: fall back to a scan instead of walking empty shells.
            if !best.is_finite() && ring > 64 {
                return self
                    .points
                    .iter()
                    .enumerate()
                    .filter(|(i, p)| Some(*i) != skip && p.iter().all(|v| v.is_finite()))
                    .map(|(_, p)| (p - q).norm())
                    .reduce(f64::min);
            }
        }
        best.is_finite().then_some(best)
    }
}

fn key(p: &Vector3<f64>, cell: f64) -> (i64, i64, i64) {
    (
        (p.x / cell).floor() as i64,
        (p.y / cell).floor() as i64,
        (p.z / cell).floor() as i64,
    )
}

/// For every point of `from`, the distance to the nearest point of `to`.
pub fn nearest_distances(from: &[Vector3<f64>], to: &[Vector3<f64>]) -> Vec<f64> {
    let index = NearestIndex::new(to);
    from.iter()
        .filter_map(|p| index.nearest_distance(p, None))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    #[test]
    fn grid_search_equals_brute_force() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let cloud: Vec<Vector3<f64>> = (0..2000)
            .map(|_| {
                let a: f64 = rng.random_range(0.0..6.28);
                Vector3::new(a.cos(), a.sin(), rng.random_range(0.0..5.0))
            })
            .collect();
        let queries: Vec<Vector3<f64>> = (0..300)
            .map(|_| {
                Vector3::new(
                    rng.random_range(-3.0..3.0),
                    rng.random_range(-3.0..3.0),
                    rng.random_range(-2.0..8.0),
                )
            })
            .collect();
        let got = nearest_distances(&queries, &cloud);
        for (q, d) in queries.iter().zip(&got) {
            let brute = cloud
                .iter()
                .map(|p| (p - q).norm())
                .fold(f64::INFINITY, f64::min);
            assert!((brute - d).abs() < 1e-12, "{brute} vs {d}");
        }
        // Far outside the cloud.
        let far = nearest_distances(&[Vector3::new(1e4, 0.0, 0.0)], &cloud);
        let brute = cloud
            .iter()
            .map(|p| (p - Vector3::new(1e4, 0.0, 0.0)).norm())
            .fold(f64::INFINITY, f64::min);
        assert!((far[0] - brute).abs() < 1e-9);
        assert!(nearest_distances(&queries, &[]).is_empty());
    }
}
