//! The colon centerline: a centripetal Catmull-Rom spline through control points (given or
//! generated from the seed), resampled by arc length, with rotation-minimising frames computed
//! by the double-reflection method (Wang et al. 2008), not Frenet frames, so the frame never
//! flips at inflection points.

use nalgebra::{UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::spec::CenterlineSpec;

/// An arc-length-sampled centerline with a rotation-minimising frame at every sample.
#[derive(Debug, Clone)]
pub struct Centerline {
    /// Spacing of the samples (mm).
    pub step: f64,
    /// Sample positions (mm), sample k at arc length k·step.
    pub pos: Vec<Vector3<f64>>,
    /// Unit tangents.
    pub tangent: Vec<Vector3<f64>>,
    /// Unit normals (first frame axis, θ = 0 direction).
    pub normal: Vec<Vector3<f64>>,
    /// Unit binormals (tangent × normal, θ = 90° direction).
    pub binormal: Vec<Vector3<f64>>,
    /// Curvature estimate at every sample (1/mm).
    pub curvature: Vec<f64>,
}

/// A frame on the centerline at some arc length.
#[derive(Debug, Clone, Copy)]
pub struct AxisFrame {
    /// Position on the centerline (mm).
    pub pos: Vector3<f64>,
    /// Unit tangent.
    pub tangent: Vector3<f64>,
    /// Unit normal of the rotation-minimising frame.
    pub normal: Vector3<f64>,
    /// Unit binormal, `tangent × normal`.
    pub binormal: Vector3<f64>,
}

fn catmull_rom(p: &[Vector3<f64>; 4], t: f64) -> Vector3<f64> {
    // Centripetal parameterisation (alpha = 0.5) avoids cusps and self-intersections.
    let knot = |a: &Vector3<f64>, b: &Vector3<f64>| (b - a).norm().sqrt().max(1e-9);
    let t0 = 0.0;
    let t1 = t0 + knot(&p[0], &p[1]);
    let t2 = t1 + knot(&p[1], &p[2]);
    let t3 = t2 + knot(&p[2], &p[3]);
    let u = t1 + (t2 - t1) * t;
    let a1 = p[0] * ((t1 - u) / (t1 - t0)) + p[1] * ((u - t0) / (t1 - t0));
    let a2 = p[1] * ((t2 - u) / (t2 - t1)) + p[2] * ((u - t1) / (t2 - t1));
    let a3 = p[2] * ((t3 - u) / (t3 - t2)) + p[3] * ((u - t2) / (t3 - t2));
    let b1 = a1 * ((t2 - u) / (t2 - t0)) + a2 * ((u - t0) / (t2 - t0));
    let b2 = a2 * ((t3 - u) / (t3 - t1)) + a3 * ((u - t1) / (t3 - t1));
    b1 * ((t2 - u) / (t2 - t1)) + b2 * ((u - t1) / (t2 - t1))
}

/// Control points of a generated centerline: a walk whose heading turns by a smooth random amount.
fn generated_points(spec: &CenterlineSpec, seed: u64) -> Vec<Vector3<f64>> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0xce17_e411);
    let n = ((spec.length_mm / spec.control_spacing_mm).ceil() as usize).max(1) + 1;
    let turn = spec.bend_deg_per_100mm.to_radians() * spec.control_spacing_mm / 100.0;
    let mut pts = Vec::with_capacity(n);
    let mut p = Vector3::zeros();
    let mut dir = Vector3::z();
    let mut bend_axis_angle: f64 = rng.random_range(0.0..std::f64::consts::TAU);
    for _ in 0..n {
        pts.push(p);
        p += dir * spec.control_spacing_mm;
        bend_axis_angle += rng.random_range(-0.8..0.8);
        let perp = if dir.x.abs() < 0.9 {
            Vector3::x()
        } else {
            Vector3::y()
        };
        let e1 = dir.cross(&perp).normalize();
        let e2 = dir.cross(&e1);
        let axis = e1 * bend_axis_angle.cos() + e2 * bend_axis_angle.sin();
        let angle = turn * rng.random_range(0.5..1.5);
        let q = UnitQuaternion::from_axis_angle(&nalgebra::Unit::new_normalize(axis), angle);
        dir = (q * dir).normalize();
    }
    pts
}

impl Centerline {
    /// Builds the centerline of `spec`, sampled every `step` mm.
    pub fn build(spec: &CenterlineSpec, step: f64, seed: u64) -> Centerline {
        let ctrl: Vec<Vector3<f64>> = if spec.points.len() >= 2 {
            spec.points
                .iter()
                .map(|p| Vector3::new(p[0], p[1], p[2]))
                .collect()
        } else {
            generated_points(spec, seed)
        };
        // Dense polyline through the spline; phantom end points extend the end segments straight.
        let n = ctrl.len();
        let first = ctrl[0] * 2.0 - ctrl[1];
        let last = ctrl[n - 1] * 2.0 - ctrl[n - 2];
        let mut ext = Vec::with_capacity(n + 2);
        ext.push(first);
        ext.extend_from_slice(&ctrl);
        ext.push(last);
        let mut dense = vec![ctrl[0]];
        for k in 0..n - 1 {
            let quad = [ext[k], ext[k + 1], ext[k + 2], ext[k + 3]];
            let seg_len = (ctrl[k + 1] - ctrl[k]).norm();
            let m = ((seg_len / (step * 0.1)).ceil() as usize).max(4);
            for i in 1..=m {
                dense.push(catmull_rom(&quad, i as f64 / m as f64));
            }
        }
        // Resample by arc length.
        let mut cum = vec![0.0];
        for w in dense.windows(2) {
            cum.push(cum.last().unwrap() + (w[1] - w[0]).norm());
        }
        let total = *cum.last().unwrap();
        let count = (total / step).floor() as usize + 1;
        let mut pos = Vec::with_capacity(count);
        let mut j = 0;
        for k in 0..count {
            let s = k as f64 * step;
            while j + 2 < cum.len() && cum[j + 1] < s {
                j += 1;
            }
            let seg = (cum[j + 1] - cum[j]).max(1e-12);
            let a = ((s - cum[j]) / seg).clamp(0.0, 1.0);
            pos.push(dense[j] + (dense[j + 1] - dense[j]) * a);
        }
        let count = pos.len();
        let mut tangent = Vec::with_capacity(count);
        for k in 0..count {
            let a = pos[k.saturating_sub(1)];
            let b = pos[(k + 1).min(count - 1)];
            tangent.push((b - a).normalize());
        }
        // Double reflection: transport the normal from sample to sample.
        let t0 = tangent[0];
        let perp = if t0.x.abs() < 0.9 {
            Vector3::x()
        } else {
            Vector3::y()
        };
        let mut r = (perp - t0 * perp.dot(&t0)).normalize();
        let mut normal = Vec::with_capacity(count);
        normal.push(r);
        for k in 0..count - 1 {
            let v1 = pos[k + 1] - pos[k];
            let c1 = v1.dot(&v1);
            let r_l = r - v1 * (2.0 / c1 * v1.dot(&r));
            let t_l = tangent[k] - v1 * (2.0 / c1 * v1.dot(&tangent[k]));
            let v2 = tangent[k + 1] - t_l;
            let c2 = v2.dot(&v2);
            r = if c2 > 1e-24 {
                r_l - v2 * (2.0 / c2 * v2.dot(&r_l))
            } else {
                r_l
            };
            // Re-orthonormalise against round-off drift.
            r = (r - tangent[k + 1] * r.dot(&tangent[k + 1])).normalize();
            normal.push(r);
        }
        let binormal: Vec<_> = (0..count).map(|k| tangent[k].cross(&normal[k])).collect();
        let curvature = (0..count)
            .map(|k| {
                let a = tangent[k.saturating_sub(1)];
                let b = tangent[(k + 1).min(count - 1)];
                let ds = step * ((k + 1).min(count - 1) - k.saturating_sub(1)) as f64;
                if ds > 0.0 {
                    (b - a).norm() / ds
                } else {
                    0.0
                }
            })
            .collect();
        Centerline {
            step,
            pos,
            tangent,
            normal,
            binormal,
            curvature,
        }
    }

    /// Arc length of the last sample (mm).
    pub fn length(&self) -> f64 {
        (self.pos.len() - 1) as f64 * self.step
    }

    /// The frame at arc length `s` (clamped to the curve), interpolated between samples:
    /// cubic Hermite for the position (C1), normalised linear blend for the axes.
    pub fn frame(&self, s: f64) -> AxisFrame {
        let n = self.pos.len();
        let x = (s / self.step).clamp(0.0, (n - 1) as f64);
        let k = (x.floor() as usize).min(n.saturating_sub(2));
        let t = x - k as f64;
        if n < 2 {
            return AxisFrame {
                pos: self.pos[0],
                tangent: self.tangent[0],
                normal: self.normal[0],
                binormal: self.binormal[0],
            };
        }
        let (p0, p1) = (self.pos[k], self.pos[k + 1]);
        let (m0, m1) = (self.tangent[k] * self.step, self.tangent[k + 1] * self.step);
        let t2 = t * t;
        let t3 = t2 * t;
        let pos = p0 * (2.0 * t3 - 3.0 * t2 + 1.0)
            + m0 * (t3 - 2.0 * t2 + t)
            + p1 * (-2.0 * t3 + 3.0 * t2)
            + m1 * (t3 - t2);
        let tangent = (self.tangent[k] * (1.0 - t) + self.tangent[k + 1] * t).normalize();
        let nrm = self.normal[k] * (1.0 - t) + self.normal[k + 1] * t;
        let normal = (nrm - tangent * nrm.dot(&tangent)).normalize();
        let binormal = tangent.cross(&normal);
        AxisFrame {
            pos,
            tangent,
            normal,
            binormal,
        }
    }

    /// Largest curvature (1/mm) over the samples.
    pub fn max_curvature(&self) -> (f64, f64) {
        let mut best = (0.0, 0.0);
        for (k, &c) in self.curvature.iter().enumerate() {
            if c > best.0 {
                best = (c, k as f64 * self.step);
            }
        }
        best
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(points: Vec<[f64; 3]>) -> CenterlineSpec {
        CenterlineSpec {
            points,
            length_mm: 300.0,
            bend_deg_per_100mm: 40.0,
            control_spacing_mm: 40.0,
        }
    }

    #[test]
    fn straight_line_is_exact_and_frames_constant() {
        let c = Centerline::build(&spec(vec![[0.0, 0.0, 0.0], [0.0, 0.0, 100.0]]), 0.5, 0);
        assert_eq!(c.pos.len(), 201);
        for (k, p) in c.pos.iter().enumerate() {
            assert!((p - Vector3::new(0.0, 0.0, k as f64 * 0.5)).norm() < 1e-9);
            assert!((c.normal[k] - c.normal[0]).norm() < 1e-12);
        }
    }

    #[test]
    fn frames_are_orthonormal_and_arc_length_uniform() {
        let c = Centerline::build(&spec(vec![]), 0.5, 3);
        assert!(c.length() > 250.0);
        for k in 0..c.pos.len() {
            let (t, n, b) = (c.tangent[k], c.normal[k], c.binormal[k]);
            assert!((t.norm() - 1.0).abs() < 1e-9 && (n.norm() - 1.0).abs() < 1e-9);
            assert!(t.dot(&n).abs() < 1e-9 && (t.cross(&n) - b).norm() < 1e-9);
            if k > 0 {
                let d = (c.pos[k] - c.pos[k - 1]).norm();
                assert!((d - 0.5).abs() < 1e-3, "spacing {d}");
                // Rotation-minimising: the normal turns only as much as the tangent does.
                let dn = (c.normal[k] - c.normal[k - 1]).norm();
                let dt = (c.tangent[k] - c.tangent[k - 1]).norm();
                assert!(dn <= dt * 1.01 + 1e-9, "normal twists: {dn} vs {dt}");
            }
        }
    }

    #[test]
    fn frame_interpolates_samples() {
        let c = Centerline::build(&spec(vec![]), 0.5, 1);
        let f = c.frame(10.0);
        assert!((f.pos - c.pos[20]).norm() < 1e-9);
        let g = c.frame(10.25);
        assert!((g.pos - (c.pos[20] + c.pos[21]) * 0.5).norm() < 1e-3);
    }
}
