//! The colon wall: an analytic radius field r(s, θ, t) around the centerline (radius profile,
//! haustral bulges and folds, taeniae, peristalsis), tessellated on the (s, θ) grid into a
//! triangle mesh, with a bounding-volume hierarchy built from the grid itself.
//!
//! The mesh is the ground-truth surface: rendering, depth maps, 3D points and the exported PLY all
//! use the same triangles, so the ground truth is exact for what is rendered.

use nalgebra::Vector3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::f64::consts::{PI, TAU};

use crate::centerline::Centerline;
use crate::noise;
use crate::spec::{DeformationSpec, GeometrySpec};

/// One haustral fold.
#[derive(Debug, Clone, Copy)]
struct Fold {
    s: f64,
    height_frac: f64,
    width: f64,
}

/// The analytic tube: centerline plus radius field.
#[derive(Debug, Clone)]
pub struct Tube {
    /// The tube's axis.
    pub centerline: Centerline,
    /// Reference radius R0 (mm), used for texture coordinates around the tube.
    pub r0: f64,
    /// Vertices around the tube.
    pub segments: usize,
    spec: GeometrySpec,
    folds: Vec<Fold>,
    theta0: f64,
    seed: u32,
    deformation: Option<DeformationSpec>,
    /// Static radius at every grid vertex, ring-major.
    radii: Vec<f64>,
}

impl Tube {
    /// Builds the tube of a scene's geometry.
    pub fn new(spec: &GeometrySpec, deformation: Option<DeformationSpec>, seed: u64) -> Tube {
        let centerline = Centerline::build(&spec.centerline, spec.step_mm, seed);
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0xf01d_5eed);
        let mut folds = Vec::new();
        if let Some(f) = &spec.folds {
            let mut s = f.start_mm;
            let len = centerline.length();
            while s < len {
                folds.push(Fold {
                    s,
                    height_frac: rng.random_range(f.height_frac[0]..=f.height_frac[1]),
                    width: rng.random_range(f.width_mm[0]..=f.width_mm[1]),
                });
                s += rng.random_range(f.spacing_mm[0]..=f.spacing_mm[1]);
            }
        }
        let theta0 = spec
            .taeniae
            .as_ref()
            .map(|t| t.angle0_deg.to_radians())
            .unwrap_or(0.0);
        let mut tube = Tube {
            r0: spec.radius_mm,
            segments: spec.segments_around,
            spec: spec.clone(),
            folds,
            theta0,
            seed: (seed as u32) ^ 0x7b3,
            deformation,
            radii: Vec::new(),
            centerline,
        };
        let rings = tube.centerline.pos.len();
        let n = tube.segments;
        let mut radii = Vec::with_capacity(rings * n);
        for i in 0..rings {
            let s = i as f64 * tube.centerline.step;
            for j in 0..n {
                radii.push(tube.radius_static(s, tube.theta(j)));
            }
        }
        tube.radii = radii;
        tube
    }

    /// θ of grid column `j`.
    #[inline]
    pub fn theta(&self, j: usize) -> f64 {
        j as f64 * TAU / self.segments as f64
    }

    /// Number of rings (samples along the centerline).
    pub fn rings(&self) -> usize {
        self.centerline.pos.len()
    }

    /// The base radius R(s) before folds and taeniae.
    pub fn base_radius(&self, s: f64) -> f64 {
        let p = &self.spec.radius_profile;
        let base = if p.is_empty() {
            self.r0
        } else if s <= p[0][0] {
            p[0][1]
        } else if s >= p[p.len() - 1][0] {
            p[p.len() - 1][1]
        } else {
            let k = p
                .windows(2)
                .position(|w| s >= w[0][0] && s <= w[1][0])
                .unwrap_or(0);
            let (a, b) = (p[k], p[k + 1]);
            let t = if b[0] > a[0] {
                (s - a[0]) / (b[0] - a[0])
            } else {
                0.0
            };
            a[1] + (b[1] - a[1]) * t
        };
        base * (1.0 + self.spec.radius_variation * noise::fbm1(s / 60.0, 3, self.seed))
    }

    /// Fold modulation around the tube: zero at the taeniae, one between them.
    #[inline]
    fn fold_gain(&self, theta: f64) -> f64 {
        if self.spec.taeniae.is_some() {
            let x = (1.5 * (theta - self.theta0)).sin();
            x * x
        } else {
            1.0
        }
    }

    /// The static radius r(s, θ) in mm (no deformation).
    pub fn radius_static(&self, s: f64, theta: f64) -> f64 {
        let rb = self.base_radius(s);
        let mut r = rb;
        if let Some(fs) = &self.spec.folds {
            let g = self.fold_gain(theta);
            let rel = (theta - self.theta0).rem_euclid(TAU);
            let sector = ((rel / (TAU / 3.0)).floor() as i32).clamp(0, 2);
            let offset = (sector - 1) as f64 * fs.interlock_mm * 0.25;
            let sl = s - offset;
            // Folds near sl (they are sorted); their Gaussians are negligible beyond 5 widths.
            let k = self.folds.partition_point(|f| f.s < sl);
            let mut sum = 0.0;
            for f in self.folds[k.saturating_sub(2)..(k + 2).min(self.folds.len())].iter() {
                let z = (sl - f.s) / f.width;
                if z.abs() < 6.0 {
                    sum += f.height_frac * self.base_radius(f.s) * (-z * z).exp();
                }
            }
            // Haustral bulge between consecutive folds.
            let bulge = if k > 0 && k < self.folds.len() {
                let (a, b) = (self.folds[k - 1].s, self.folds[k].s);
                let phi = (sl - a) / (b - a);
                (PI * phi).sin().powi(2)
            } else {
                0.0
            };
            r = rb * (1.0 + fs.bulge * g * bulge) - g * sum;
        }
        if let Some(t) = &self.spec.taeniae {
            for k in 0..3 {
                let c = self.theta0 + k as f64 * TAU / 3.0;
                let d = (theta - c + PI).rem_euclid(TAU) - PI;
                let z = d * self.r0 / (0.5 * t.width_mm);
                r -= t.depth_mm * (-z * z).exp();
            }
        }
        r
    }

    /// Radial displacement δr(s, t) of the deformation (mm, positive outward): see
    /// [`DeformationSpec::displacement`].
    #[inline]
    pub fn deformation(&self, s: f64, t: f64) -> f64 {
        match &self.deformation {
            Some(d) => d.displacement(s, t),
            None => 0.0,
        }
    }

    /// The deformation the tube carries, if any.
    pub fn deformation_spec(&self) -> Option<&DeformationSpec> {
        self.deformation.as_ref()
    }

    /// Whether the wall moves over time.
    pub fn is_deforming(&self) -> bool {
        self.deformation.as_ref().is_some_and(|d| d.is_deforming())
    }

    /// δr(s_i, t) of every ring i at time `t`.
    pub fn ring_displacements(&self, t: f64) -> Vec<f64> {
        (0..self.rings())
            .map(|i| self.deformation(i as f64 * self.centerline.step, t))
            .collect()
    }

    /// An upper bound of |δr| over all times on rings `lo..=hi`.
    fn deformation_bound(&self, lo: usize, hi: usize) -> f64 {
        let Some(d) = &self.deformation else {
            return 0.0;
        };
        if d.contractions.is_empty() {
            return d.amplitude_mm.abs();
        }
        (lo..=hi)
            .map(|i| d.bound_at(i as f64 * self.centerline.step))
            .fold(0.0, f64::max)
    }

    /// The ring whose smallest static radius minus the deformation's bound there is smallest:
    /// (ring, that margin in mm). A margin near zero or below means the moving wall would cross
    /// the centerline.
    pub fn smallest_clearance(&self) -> (usize, f64) {
        let n = self.segments;
        (0..self.rings())
            .map(|i| {
                let r = self.radii[i * n..(i + 1) * n]
                    .iter()
                    .copied()
                    .fold(f64::INFINITY, f64::min);
                (i, r - self.deformation_bound(i, i))
            })
            .fold((0, f64::INFINITY), |a, b| if b.1 < a.1 { b } else { a })
    }

    /// Smallest static radius of a ring (mm), for keeping the camera inside the tube.
    pub fn min_radius_near(&self, s: f64) -> f64 {
        let i = ((s / self.centerline.step).round().max(0.0) as usize).min(self.rings() - 1);
        let n = self.segments;
        let lo = i.saturating_sub(4);
        let hi = (i + 4).min(self.rings() - 1);
        let mut m = f64::INFINITY;
        for ii in lo..=hi {
            for j in 0..n {
                m = m.min(self.radii[ii * n + j]);
            }
        }
        m - self.deformation_bound(lo, hi)
    }

    /// The triangle mesh of the wall at time `t`, with its BVH.
    pub fn mesh(&self, t: f64) -> Mesh {
        let dr: Vec<f64> = match &self.deformation {
            Some(_) => self.ring_displacements(t),
            None => vec![0.0; self.rings()],
        };
        self.mesh_with(&dr)
    }

    /// The rest surface: the wall without deformation (δr = 0).
    pub fn rest_mesh(&self) -> Mesh {
        self.mesh_with(&vec![0.0; self.rings()])
    }

    /// The mesh with radial displacement `dr[i]` on ring i.
    fn mesh_with(&self, dr: &[f64]) -> Mesh {
        let rings = self.rings();
        let n = self.segments;
        let cl = &self.centerline;
        let (cos, sin): (Vec<f64>, Vec<f64>) = (0..n)
            .map(|j| (self.theta(j).cos(), self.theta(j).sin()))
            .unzip();
        let mut verts = Vec::with_capacity(rings * n);
        for (i, &dr) in dr.iter().enumerate().take(rings) {
            for j in 0..n {
                let r = self.radii[i * n + j] + dr;
                verts.push(cl.pos[i] + (cl.normal[i] * cos[j] + cl.binormal[i] * sin[j]) * r);
            }
        }
        // Smooth vertex normals from central differences on the grid, pointing into the lumen.
        let mut normals = Vec::with_capacity(rings * n);
        for i in 0..rings {
            let (ia, ib) = (i.saturating_sub(1), (i + 1).min(rings - 1));
            for j in 0..n {
                let (ja, jb) = ((j + n - 1) % n, (j + 1) % n);
                let ds = verts[ib * n + j] - verts[ia * n + j];
                let dt = verts[i * n + jb] - verts[i * n + ja];
                // T × dθ = −radial for a right-handed (T, N, B) frame: ds × dθ points inward.
                let nrm = ds.cross(&dt);
                normals.push(nrm.normalize());
            }
        }
        Mesh::new(verts, normals, rings, n, cl.step)
    }
}

/// A ray-surface hit.
#[derive(Debug, Clone, Copy)]
pub struct Hit {
    /// Distance along the (unit) ray, mm.
    pub t: f64,
    /// Arc length along the centerline of the hit (mm), interpolated on the grid.
    pub s: f64,
    /// Angle around the tube (radians, [0, 2π)).
    pub theta: f64,
    /// Interpolated smooth normal (unit, into the lumen).
    pub normal: Vector3<f64>,
    /// Geometric (face) normal, unit.
    pub face_normal: Vector3<f64>,
}

#[derive(Debug, Clone, Copy)]
struct Node {
    bmin: [f64; 3],
    bmax: [f64; 3],
    /// Internal: index of the second child (the first follows the node). Leaf: u32::MAX.
    right: u32,
    i0: u32,
    i1: u32,
    j0: u16,
    j1: u16,
}

/// A tessellated wall: vertices on an (s, θ) grid with normals and a grid-built BVH.
#[derive(Debug, Clone)]
pub struct Mesh {
    /// Vertex positions, ring-major (ring i, column j at i·segments + j).
    pub verts: Vec<Vector3<f64>>,
    /// Unit vertex normals into the lumen.
    pub normals: Vec<Vector3<f64>>,
    /// Rings along the centerline.
    pub rings: usize,
    /// Vertices around each ring.
    pub segments: usize,
    step: f64,
    nodes: Vec<Node>,
}

const LEAF_RINGS: u32 = 2;
const LEAF_COLS: u16 = 2;

impl Mesh {
    fn new(
        verts: Vec<Vector3<f64>>,
        normals: Vec<Vector3<f64>>,
        rings: usize,
        segments: usize,
        step: f64,
    ) -> Mesh {
        let mut mesh = Mesh {
            verts,
            normals,
            rings,
            segments,
            step,
            nodes: Vec::new(),
        };
        let arc = TAU * mesh.mean_radius() / segments as f64;
        mesh.build(0, (rings - 1) as u32, 0, segments as u16, arc);
        mesh
    }

    fn mean_radius(&self) -> f64 {
        // Rough cross-section size for balancing splits along s against splits around.
        let n = self.segments;
        let i = self.rings / 2;
        let c: Vector3<f64> =
            (0..n).map(|j| self.verts[i * n + j]).sum::<Vector3<f64>>() / n as f64;
        (0..n)
            .map(|j| (self.verts[i * n + j] - c).norm())
            .sum::<f64>()
            / n as f64
    }

    /// Cells [i0, i1) × [j0, j1): splits the physically longer side first, so that a ray along
    /// the lumen crosses few boxes.
    fn build(&mut self, i0: u32, i1: u32, j0: u16, j1: u16, arc: f64) -> usize {
        let idx = self.nodes.len();
        self.nodes.push(Node {
            bmin: [0.0; 3],
            bmax: [0.0; 3],
            right: u32::MAX,
            i0,
            i1,
            j0,
            j1,
        });
        let ni = i1 - i0;
        let nj = (j1 - j0) as u32;
        if ni <= LEAF_RINGS && nj <= LEAF_COLS as u32 {
            let (bmin, bmax) = self.cell_bounds(i0, i1, j0, j1);
            self.nodes[idx].bmin = bmin;
            self.nodes[idx].bmax = bmax;
            return idx;
        }
        let split_s =
            (ni as f64 * self.step >= nj as f64 * arc && ni > LEAF_RINGS) || nj <= LEAF_COLS as u32;
        let (a, b) = if split_s {
            let m = i0 + ni / 2;
            (
                self.build(i0, m, j0, j1, arc),
                self.build(m, i1, j0, j1, arc),
            )
        } else {
            let m = j0 + (nj / 2) as u16;
            (
                self.build(i0, i1, j0, m, arc),
                self.build(i0, i1, m, j1, arc),
            )
        };
        let (na, nb) = (self.nodes[a], self.nodes[b]);
        let node = &mut self.nodes[idx];
        node.right = b as u32;
        for k in 0..3 {
            node.bmin[k] = na.bmin[k].min(nb.bmin[k]);
            node.bmax[k] = na.bmax[k].max(nb.bmax[k]);
        }
        idx
    }

    fn cell_bounds(&self, i0: u32, i1: u32, j0: u16, j1: u16) -> ([f64; 3], [f64; 3]) {
        let n = self.segments;
        let mut bmin = [f64::INFINITY; 3];
        let mut bmax = [f64::NEG_INFINITY; 3];
        for i in i0..=i1 {
            for j in j0..=j1 {
                let p = self.verts[i as usize * n + (j as usize % n)];
                for k in 0..3 {
                    bmin[k] = bmin[k].min(p[k]);
                    bmax[k] = bmax[k].max(p[k]);
                }
            }
        }
        // Pad by a relative epsilon so that rays grazing a box edge are not lost to round-off.
        for k in 0..3 {
            let pad = 1e-9 * (1.0 + bmin[k].abs().max(bmax[k].abs()));
            bmin[k] -= pad;
            bmax[k] += pad;
        }
        (bmin, bmax)
    }

    #[inline]
    fn vertex(&self, i: usize, j: usize) -> Vector3<f64> {
        self.verts[i * self.segments + (j % self.segments)]
    }

    #[inline]
    fn box_entry(node: &Node, o: &Vector3<f64>, inv: &Vector3<f64>, tmax: f64) -> Option<f64> {
        let mut t0: f64 = 0.0;
        let mut t1 = tmax;
        for k in 0..3 {
            let a = (node.bmin[k] - o[k]) * inv[k];
            let b = (node.bmax[k] - o[k]) * inv[k];
            let (lo, hi) = if a < b { (a, b) } else { (b, a) };
            // NaN (0 * inf) compares false and leaves the interval unchanged, as intended.
            if lo > t0 {
                t0 = lo;
            }
            if hi < t1 {
                t1 = hi;
            }
        }
        (t0 <= t1).then_some(t0)
    }

    /// The nearest hit of the ray `origin + t·dir` (dir unit) with t in (tmin, ∞).
    pub fn intersect(&self, origin: &Vector3<f64>, dir: &Vector3<f64>, tmin: f64) -> Option<Hit> {
        let inv = Vector3::new(1.0 / dir.x, 1.0 / dir.y, 1.0 / dir.z);
        let mut best_t = f64::INFINITY;
        let mut best: Option<(usize, usize, u8, f64, f64)> = None;
        let mut stack = [0u32; 96];
        let mut sp = 0usize;
        Self::box_entry(&self.nodes[0], origin, &inv, best_t)?;
        stack[sp] = 0;
        sp += 1;
        while sp > 0 {
            sp -= 1;
            let idx = stack[sp] as usize;
            let node = &self.nodes[idx];
            if node.right == u32::MAX {
                for i in node.i0..node.i1 {
                    for j in node.j0..node.j1 {
                        let (i, j) = (i as usize, j as usize);
                        let p00 = self.vertex(i, j);
                        let p10 = self.vertex(i + 1, j);
                        let p11 = self.vertex(i + 1, j + 1);
                        let p01 = self.vertex(i, j + 1);
                        if let Some((t, u, v)) = tri_hit(origin, dir, &p00, &p10, &p11) {
                            if t > tmin && t < best_t {
                                best_t = t;
                                best = Some((i, j, 0, u, v));
                            }
                        }
                        if let Some((t, u, v)) = tri_hit(origin, dir, &p00, &p11, &p01) {
                            if t > tmin && t < best_t {
                                best_t = t;
                                best = Some((i, j, 1, u, v));
                            }
                        }
                    }
                }
                continue;
            }
            let a = idx + 1;
            let b = node.right as usize;
            let ta = Self::box_entry(&self.nodes[a], origin, &inv, best_t);
            let tb = Self::box_entry(&self.nodes[b], origin, &inv, best_t);
            match (ta, tb) {
                (Some(x), Some(y)) => {
                    // Push the far child first so the near one is popped next.
                    let (near, far) = if x <= y { (a, b) } else { (b, a) };
                    stack[sp] = far as u32;
                    stack[sp + 1] = near as u32;
                    sp += 2;
                }
                (Some(_), None) => {
                    stack[sp] = a as u32;
                    sp += 1;
                }
                (None, Some(_)) => {
                    stack[sp] = b as u32;
                    sp += 1;
                }
                (None, None) => {}
            }
        }
        let (i, j, tri, u, v) = best?;
        Some(self.make_hit(best_t, i, j, tri, u, v))
    }

    fn make_hit(&self, t: f64, i: usize, j: usize, tri: u8, u: f64, v: f64) -> Hit {
        let n = self.segments;
        let idx = |ii: usize, jj: usize| ii * n + (jj % n);
        let (di, dj, ia, ib, ic) = if tri == 0 {
            (u + v, v, idx(i, j), idx(i + 1, j), idx(i + 1, j + 1))
        } else {
            (u, u + v, idx(i, j), idx(i + 1, j + 1), idx(i, j + 1))
        };
        let w = 1.0 - u - v;
        let normal =
            (self.normals[ia] * w + self.normals[ib] * u + self.normals[ic] * v).normalize();
        let (pa, pb, pc) = (self.verts[ia], self.verts[ib], self.verts[ic]);
        let mut face_normal = (pb - pa).cross(&(pc - pa)).normalize();
        if face_normal.dot(&normal) < 0.0 {
            face_normal = -face_normal;
        }
        let theta = ((j as f64 + dj) * TAU / n as f64).rem_euclid(TAU);
        Hit {
            t,
            s: (i as f64 + di) * self.step,
            theta,
            normal,
            face_normal,
        }
    }

    /// The surface point at grid coordinates (s, θ): the same bilinear-split triangles that
    /// rays hit, so sampled points lie exactly on the rendered surface.
    pub fn point_at(&self, s: f64, theta: f64) -> Option<Vector3<f64>> {
        on_grid(self.step, self.rings, self.segments, s, theta, |i, j| {
            self.vertex(i, j)
        })
    }
}

/// `value` (a vertex quantity of the (s, θ) grid: `rings` rings `step` mm apart, `segments`
/// around) at (s, θ), mixed barycentrically on the bilinear-split triangles that rays hit, so the
/// result lies on the rendered surface. None outside [0, (rings − 1)·step].
pub(crate) fn on_grid(
    step: f64,
    rings: usize,
    segments: usize,
    s: f64,
    theta: f64,
    value: impl Fn(usize, usize) -> Vector3<f64>,
) -> Option<Vector3<f64>> {
    let x = s / step;
    if rings < 2 || !(x >= 0.0 && x <= (rings - 1) as f64) {
        return None;
    }
    let i = (x.floor() as usize).min(rings - 2);
    let di = x - i as f64;
    let y = theta.rem_euclid(TAU) / TAU * segments as f64;
    let j = (y.floor() as usize).min(segments - 1);
    let dj = y - j as f64;
    let p00 = value(i, j);
    let p10 = value(i + 1, j);
    let p11 = value(i + 1, j + 1);
    let p01 = value(i, j + 1);
    // Inverse of the (u, v) -> (di, dj) maps of make_hit.
    Some(if di >= dj {
        let (u, v) = (di - dj, dj);
        p00 + (p10 - p00) * u + (p11 - p00) * v
    } else {
        let (u, v) = (di, dj - di);
        p00 + (p11 - p00) * u + (p01 - p00) * v
    })
}

/// Möller–Trumbore ray/triangle intersection: (t, u, v) with the hit at a + u(b−a) + v(c−a).
#[inline]
fn tri_hit(
    o: &Vector3<f64>,
    d: &Vector3<f64>,
    a: &Vector3<f64>,
    b: &Vector3<f64>,
    c: &Vector3<f64>,
) -> Option<(f64, f64, f64)> {
    let e1 = b - a;
    let e2 = c - a;
    let p = d.cross(&e2);
    let det = e1.dot(&p);
    if det.abs() < 1e-14 {
        return None;
    }
    let inv = 1.0 / det;
    let s = o - a;
    let u = s.dot(&p) * inv;
    if !(-1e-12..=1.0 + 1e-12).contains(&u) {
        return None;
    }
    let q = s.cross(&e1);
    let v = d.dot(&q) * inv;
    if v < -1e-12 || u + v > 1.0 + 1e-12 {
        return None;
    }
    Some((e2.dot(&q) * inv, u, v))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::spec::{CenterlineSpec, FoldSpec, TaeniaeSpec};

    fn geometry(folds: bool) -> GeometrySpec {
        GeometrySpec {
            centerline: CenterlineSpec {
                points: vec![],
                length_mm: 120.0,
                bend_deg_per_100mm: 30.0,
                control_spacing_mm: 40.0,
            },
            radius_mm: 20.0,
            radius_profile: vec![],
            radius_variation: if folds { 0.1 } else { 0.0 },
            step_mm: 0.5,
            segments_around: 120,
            folds: folds.then(|| FoldSpec {
                spacing_mm: [30.0, 40.0],
                height_frac: [0.2, 0.3],
                width_mm: [2.0, 3.0],
                interlock_mm: 8.0,
                bulge: 0.15,
                start_mm: 15.0,
            }),
            taeniae: folds.then(|| TaeniaeSpec {
                width_mm: 10.0,
                depth_mm: 2.0,
                angle0_deg: 30.0,
            }),
        }
    }

    #[test]
    fn bvh_matches_brute_force_intersection() {
        let tube = Tube::new(&geometry(true), None, 5);
        let mesh = tube.mesh(0.0);
        let f = tube.centerline.frame(40.0);
        let origin = f.pos + f.normal * 4.0;
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        for _ in 0..40 {
            let d = Vector3::new(
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
            )
            .normalize();
            let hit = mesh.intersect(&origin, &d, 0.0);
            // Brute force over every triangle.
            let mut best = f64::INFINITY;
            for i in 0..mesh.rings - 1 {
                for j in 0..mesh.segments {
                    for (a, b, c) in [
                        (
                            mesh.vertex(i, j),
                            mesh.vertex(i + 1, j),
                            mesh.vertex(i + 1, j + 1),
                        ),
                        (
                            mesh.vertex(i, j),
                            mesh.vertex(i + 1, j + 1),
                            mesh.vertex(i, j + 1),
                        ),
                    ] {
                        if let Some((t, _, _)) = tri_hit(&origin, &d, &a, &b, &c) {
                            if t > 0.0 && t < best {
                                best = t;
                            }
                        }
                    }
                }
            }
            let Some(hit) = hit else {
                assert!(best.is_infinite(), "bvh missed a hit at {best}");
                continue;
            };
            assert!((hit.t - best).abs() < 1e-9, "bvh {} brute {}", hit.t, best);
            // The grid coordinates of the hit reproduce the hit point.
            let p = mesh.point_at(hit.s, hit.theta).unwrap();
            assert!((p - (origin + d * hit.t)).norm() < 1e-8);
            assert!(hit.normal.dot(&d) < 0.5, "normals point into the lumen");
        }
    }

    #[test]
    fn straight_plain_tube_hits_at_radius() {
        let mut g = geometry(false);
        g.centerline.points = vec![[0.0, 0.0, 0.0], [0.0, 0.0, 100.0]];
        let tube = Tube::new(&g, None, 0);
        let mesh = tube.mesh(0.0);
        let o = Vector3::new(0.0, 0.0, 50.0);
        // A ray toward a vertex column hits at exactly the radius.
        let d = tube.centerline.normal[0];
        let hit = mesh.intersect(&o, &d, 0.0).unwrap();
        assert!((hit.t - 20.0).abs() < 1e-9, "{}", hit.t);
        assert!((hit.normal + d).norm() < 1e-6);
    }

    #[test]
    fn folds_narrow_the_lumen_and_vanish_at_taeniae() {
        let tube = Tube::new(&geometry(true), None, 2);
        let f = tube.folds[1];
        let theta_mid = tube.theta0 + TAU / 6.0 - 0.0; // between taeniae 0 and 1: sector 0
        let offset = -0.25 * 8.0;
        let crest = tube.radius_static(f.s + offset, theta_mid);
        let plain = tube.base_radius(f.s + offset);
        assert!(
            crest < plain * (1.0 - 0.15),
            "fold crest {crest} vs base {plain}"
        );
        let at_band = tube.radius_static(f.s + offset, tube.theta0);
        assert!((at_band - (tube.base_radius(f.s + offset) - 2.0)).abs() < 0.05);
    }

    #[test]
    fn deformation_moves_the_wall() {
        let dspec = DeformationSpec {
            amplitude_mm: 2.0,
            wavelength_mm: 60.0,
            speed_mm_s: 10.0,
            contractions: vec![],
        };
        let tube = Tube::new(&geometry(false), Some(dspec), 1);
        let a = tube.mesh(0.0);
        let b = tube.mesh(1.5);
        let d = (a.verts[40 * 120] - b.verts[40 * 120]).norm();
        assert!(d > 0.1 && d <= 4.0 + 1e-9);
    }

    fn contraction_spec(depth: f64) -> DeformationSpec {
        DeformationSpec {
            amplitude_mm: 0.5,
            wavelength_mm: 50.0,
            speed_mm_s: 10.0,
            contractions: vec![crate::spec::ContractionSpec {
                s_mm: 60.0,
                t_s: 1.0,
                depth_mm: depth,
                width_mm: 10.0,
                duration_s: 0.4,
            }],
        }
    }

    #[test]
    fn vertices_move_radially_by_the_analytic_displacement() {
        let d = contraction_spec(3.0);
        let tube = Tube::new(&geometry(true), Some(d.clone()), 3);
        let rest = tube.rest_mesh();
        let n = tube.segments;
        let cl = &tube.centerline;
        for &t in &[0.0, 0.7, 1.0, 1.9] {
            let m = tube.mesh(t);
            for i in (0..tube.rings()).step_by(7) {
                let s = i as f64 * cl.step;
                let dr = 0.5 * (TAU * (s - 10.0 * t) / 50.0).sin()
                    - 3.0
                        * (-0.5 * ((s - 60.0) / 10.0f64).powi(2)).exp()
                        * (-0.5 * ((t - 1.0) / 0.4f64).powi(2)).exp();
                for j in (0..n).step_by(11) {
                    let th = tube.theta(j);
                    let u = cl.normal[i] * th.cos() + cl.binormal[i] * th.sin();
                    let got = m.verts[i * n + j] - rest.verts[i * n + j];
                    assert!((got - u * dr).norm() < 1e-9, "ring {i} col {j} t {t}");
                }
            }
        }
    }

    #[test]
    fn zero_deformation_is_the_rigid_wall() {
        let off = DeformationSpec {
            amplitude_mm: 0.0,
            wavelength_mm: 70.0,
            speed_mm_s: 25.0,
            contractions: vec![],
        };
        let a = Tube::new(&geometry(true), Some(off), 4);
        let b = Tube::new(&geometry(true), None, 4);
        assert!(!a.is_deforming());
        assert_eq!(a.mesh(2.5).verts, b.mesh(0.0).verts);
        assert_eq!(a.rest_mesh().verts, b.mesh(0.0).verts);
        assert_eq!(a.min_radius_near(50.0), b.min_radius_near(50.0));
    }

    #[test]
    fn contractions_narrow_the_camera_clearance_only_nearby() {
        let plain = Tube::new(&geometry(true), None, 6);
        let c = Tube::new(&geometry(true), Some(contraction_spec(3.0)), 6);
        // Near the contraction: the wave's 0.5 mm plus nearly the full 3 mm.
        let near = plain.min_radius_near(60.0) - c.min_radius_near(60.0);
        assert!(near > 3.45 && near <= 3.5 + 1e-12, "{near}");
        // Far from it only the wave's amplitude counts.
        let far = plain.min_radius_near(110.0) - c.min_radius_near(110.0);
        assert!((far - 0.5).abs() < 1e-4, "{far}");
        let (_, margin) = c.smallest_clearance();
        assert!(margin > 1.0 && margin < plain.smallest_clearance().1);
    }
}
