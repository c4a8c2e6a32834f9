//! The displacement field D(x, t): nodes on the reconstructed surface, each moving along its
//! normal by a cubic B-spline in time; a point follows its nearest nodes with Gaussian weights.

use nalgebra::{Matrix3, SymmetricEigen, Vector3};
use serde::{Deserialize, Serialize};

/// Nodes a point follows (its nearest ones).
pub(crate) const NODES_PER_POINT: usize = 4;

/// A node of the deformation graph.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Node {
    /// Position at rest (world coordinates of the model).
    pub position: [f64; 3],
    /// Unit direction the node moves along (the local surface normal, facing the cameras).
    pub normal: [f64; 3],
    /// B-spline control values of its displacement along `normal` (model units), one per knot.
    pub control: Vec<f64>,
}

/// The displacement field of one model: `D(x, t) = Σ_n w_n(x) · d_n(t) · normal_n`, where
/// `d_n` is a uniform cubic B-spline over time and `w_n` Gaussian weights of the
/// `NODES_PER_POINT` nearest nodes, normalised to sum to one.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DisplacementField {
    /// The nodes.
    pub nodes: Vec<Node>,
    /// Width of the Gaussian weights (model units).
    pub sigma: f64,
    /// Time of the first knot (seconds).
    pub t0: f64,
    /// Knot spacing (seconds).
    pub knot_spacing: f64,
}

/// The nodes and weights one point follows.
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct Binding {
    pub nodes: [u32; NODES_PER_POINT],
    pub weights: [f64; NODES_PER_POINT],
    pub len: usize,
}

/// Uniform cubic B-spline: the first control index and the four basis values at `t`.
pub(crate) fn spline_basis(t0: f64, spacing: f64, num_control: usize, t: f64) -> (usize, [f64; 4]) {
    let u = ((t - t0) / spacing).max(0.0);
    let last = num_control.saturating_sub(4);
    let seg = (u.floor() as usize).min(last);
    let f = (u - seg as f64).clamp(0.0, 1.0);
    let g = 1.0 - f;
    let b = [
        g * g * g / 6.0,
        (3.0 * f * f * f - 6.0 * f * f + 4.0) / 6.0,
        (-3.0 * f * f * f + 3.0 * f * f + 3.0 * f + 1.0) / 6.0,
        f * f * f / 6.0,
    ];
    (seg, b)
}

/// Control points a spline over `[t_min, t_max]` with this spacing needs.
pub(crate) fn num_control(t_min: f64, t_max: f64, spacing: f64) -> usize {
    ((t_max - t_min) / spacing).floor() as usize + 4
}

impl DisplacementField {
    /// Knots per node.
    pub fn num_control(&self) -> usize {
        self.nodes.first().map_or(0, |n| n.control.len())
    }

    /// The displacement of a point at rest position `x` at time `t`.
    pub fn displacement(&self, x: &Vector3<f64>, t: f64) -> Vector3<f64> {
        let b = bind(x, &self.positions(), self.sigma);
        self.displacement_bound(&b, t)
    }

    pub(crate) fn positions(&self) -> Vec<Vector3<f64>> {
        self.nodes
            .iter()
            .map(|n| Vector3::from(n.position))
            .collect()
    }

    pub(crate) fn displacement_bound(&self, b: &Binding, t: f64) -> Vector3<f64> {
        let (k0, basis) = spline_basis(self.t0, self.knot_spacing, self.num_control(), t);
        let mut d = Vector3::zeros();
        for j in 0..b.len {
            let node = &self.nodes[b.nodes[j] as usize];
            let value: f64 = (0..4).map(|i| basis[i] * node.control[k0 + i]).sum();
            d += Vector3::from(node.normal) * (b.weights[j] * value);
        }
        d
    }

    /// Largest |d_n(t)| over the nodes and the given times (model units).
    pub fn max_displacement(&self, times: &[f64]) -> f64 {
        let mut m: f64 = 0.0;
        for &t in times {
            let (k0, basis) = spline_basis(self.t0, self.knot_spacing, self.num_control(), t);
            for n in &self.nodes {
                let v: f64 = (0..4).map(|i| basis[i] * n.control[k0 + i]).sum();
                m = m.max(v.abs());
            }
        }
        m
    }
}

/// The nearest nodes of `x` and their normalised Gaussian weights.
pub(crate) fn bind(x: &Vector3<f64>, nodes: &[Vector3<f64>], sigma: f64) -> Binding {
    let mut best: [(f64, u32); NODES_PER_POINT] = [(f64::INFINITY, 0); NODES_PER_POINT];
    for (i, n) in nodes.iter().enumerate() {
        let d2 = (n - x).norm_squared();
        if d2 < best[NODES_PER_POINT - 1].0 {
            let mut j = NODES_PER_POINT - 1;
            while j > 0 && best[j - 1].0 > d2 {
                best[j] = best[j - 1];
                j -= 1;
            }
            best[j] = (d2, i as u32);
        }
    }
    let mut b = Binding::default();
    let mut sum = 0.0;
    for &(d2, i) in best.iter().filter(|(d2, _)| d2.is_finite()) {
        let w = (-d2 / (2.0 * sigma * sigma)).exp().max(1e-12);
        b.nodes[b.len] = i;
        b.weights[b.len] = w;
        sum += w;
        b.len += 1;
    }
    for w in &mut b.weights[..b.len] {
        *w /= sum;
    }
    b
}

/// Nodes by farthest-point sampling of `points` until no point is farther than `spacing` from
/// a node (at most `max_nodes`), starting from the point nearest the centroid. Deterministic.
pub(crate) fn sample_nodes(points: &[Vector3<f64>], spacing: f64, max_nodes: usize) -> Vec<usize> {
    if points.is_empty() {
        return Vec::new();
    }
    let centroid = points.iter().sum::<Vector3<f64>>() / points.len() as f64;
    let first = (0..points.len())
        .min_by(|&a, &b| {
            (points[a] - centroid)
                .norm_squared()
                .total_cmp(&(points[b] - centroid).norm_squared())
        })
        .unwrap_or(0);
    let mut chosen = vec![first];
    let mut dist: Vec<f64> = points.iter().map(|p| (p - points[first]).norm()).collect();
    while chosen.len() < max_nodes {
        let (far, &d) = dist
            .iter()
            .enumerate()
            .max_by(|a, b| a.1.total_cmp(b.1).then(b.0.cmp(&a.0)))
            .expect("points is not empty");
        if d <= spacing {
            break;
        }
        chosen.push(far);
        for (i, p) in points.iter().enumerate() {
            dist[i] = dist[i].min((p - points[far]).norm());
        }
    }
    chosen
}

/// The surface normal at `centre` from the points within `radius` (least-variance direction),
/// facing `viewer` (a mean camera centre). `None` with fewer than 5 points.
pub(crate) fn normal_at(
    centre: &Vector3<f64>,
    points: &[Vector3<f64>],
    radius: f64,
    viewer: &Vector3<f64>,
) -> Option<Vector3<f64>> {
    let near: Vec<&Vector3<f64>> = points
        .iter()
        .filter(|p| (*p - centre).norm() <= radius)
        .collect();
    if near.len() < 5 {
        return None;
    }
    let mean = near.iter().copied().sum::<Vector3<f64>>() / near.len() as f64;
    let mut cov = Matrix3::zeros();
    for p in &near {
        let d = *p - mean;
        cov += d * d.transpose();
    }
    let eig = SymmetricEigen::new(cov);
    let i = eig.eigenvalues.imin();
    let mut n: Vector3<f64> = eig.eigenvectors.column(i).into_owned();
    if n.dot(&(viewer - centre)) < 0.0 {
        n = -n;
    }
    Some(n.normalize())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spline_basis_is_a_partition_of_unity_and_reproduces_lines() {
        let n = num_control(0.0, 2.0, 0.25);
        for i in 0..=40 {
            let t = i as f64 * 0.05;
            let (k0, b) = spline_basis(0.0, 0.25, n, t);
            assert!(k0 + 4 <= n);
            assert!((b.iter().sum::<f64>() - 1.0).abs() < 1e-12, "t {t}");
            assert!(b.iter().all(|&v| v >= 0.0));
            // Control values on a line c_k = (k - 1) * spacing reproduce the line t.
            let v: f64 = (0..4).map(|j| b[j] * ((k0 + j) as f64 - 1.0) * 0.25).sum();
            assert!((v - t).abs() < 1e-12, "t {t}: {v}");
        }
    }

    #[test]
    fn farthest_point_sampling_covers_the_points_within_the_spacing() {
        let pts: Vec<Vector3<f64>> = (0..200)
            .map(|i| Vector3::new((i % 20) as f64, (i / 20) as f64, 0.0))
            .collect();
        let nodes = sample_nodes(&pts, 3.0, 1000);
        for p in &pts {
            let d = nodes
                .iter()
                .map(|&n| (pts[n] - p).norm())
                .fold(f64::INFINITY, f64::min);
            assert!(d <= 3.0 + 1e-12);
        }
        assert!(nodes.len() < 60, "{} nodes", nodes.len());
        assert_eq!(nodes, sample_nodes(&pts, 3.0, 1000));
    }

    #[test]
    fn normal_of_a_plane_faces_the_viewer() {
        let pts: Vec<Vector3<f64>> = (0..100)
            .map(|i| {
                Vector3::new(
                    (i % 10) as f64,
                    (i / 10) as f64,
                    0.01 * ((i * 7) % 3) as f64,
                )
            })
            .collect();
        let n = normal_at(
            &Vector3::new(5.0, 5.0, 0.0),
            &pts,
            4.0,
            &Vector3::new(5.0, 5.0, -9.0),
        )
        .unwrap();
        assert!((n - Vector3::new(0.0, 0.0, -1.0)).norm() < 1e-2, "{n}");
    }

    #[test]
    fn weights_sum_to_one_and_favour_the_nearest_node() {
        let nodes = vec![
            Vector3::new(0.0, 0.0, 0.0),
            Vector3::new(1.0, 0.0, 0.0),
            Vector3::new(5.0, 0.0, 0.0),
        ];
        let b = bind(&Vector3::new(0.2, 0.0, 0.0), &nodes, 1.0);
        assert_eq!(b.len, 3);
        assert_eq!(b.nodes[0], 0);
        assert!((b.weights[..3].iter().sum::<f64>() - 1.0).abs() < 1e-12);
        assert!(b.weights[0] > b.weights[1] && b.weights[1] > b.weights[2]);
    }
}
