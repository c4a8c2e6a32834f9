//! Wall deformation: the radial displacement field δr(s, t) of [`DeformationSpec`] (a travelling
//! peristaltic wave plus segmental contractions), its bounds and validation, and the per-frame
//! ground truth of the deformed surface written to `gt/deformation.json`.
//!
//! The wall vertex at ring i (arc length s_i = i·step), column j (θ_j = 2πj/segments) sits at
//! `x(i, j, t) = c_i + u_ij·(r_ij + δr(s_i, t))` with `u_ij = N_i cos θ_j + B_i sin θ_j` (the
//! centerline's rotation-minimising frame) and `r_ij` the static radius, so its displacement from
//! the rest surface is exactly `u_ij·δr(s_i, t)`. Between vertices the surface is the same pair of
//! triangles per grid cell as the rendered mesh, so a rest-surface point with grid coordinates
//! (s, θ) moves by the same barycentric mix of its cell's vertex displacements
//! ([`DeformationTruth::displacement`]).

// `!(x > a)` is used on purpose: it also rejects NaN.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

use std::f64::consts::TAU;
use std::path::Path;

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

use crate::spec::{ContractionSpec, DeformationSpec};
use crate::SceneError;

/// File name of the deformation ground truth inside a scene output's `gt/` folder.
pub const TRUTH_FILE: &str = "deformation.json";

/// Format tag of [`TRUTH_FILE`].
pub const TRUTH_FORMAT: &str = "endosfm-deformation-v1";

impl ContractionSpec {
    /// The contraction's radial displacement (mm, negative inward for a positive depth) at (s, t).
    #[inline]
    pub fn displacement(&self, s: f64, t: f64) -> f64 {
        let zs = (s - self.s_mm) / self.width_mm;
        let zt = (t - self.t_s) / self.duration_s;
        -self.depth_mm * (-0.5 * (zs * zs + zt * zt)).exp()
    }

    /// max over t of |δr| at arc length s.
    #[inline]
    fn bound_at(&self, s: f64) -> f64 {
        let zs = (s - self.s_mm) / self.width_mm;
        self.depth_mm.abs() * (-0.5 * zs * zs).exp()
    }
}

impl DeformationSpec {
    /// The wave's radial displacement A·sin(2π(s − c·t)/λ) (mm).
    #[inline]
    pub fn wave(&self, s: f64, t: f64) -> f64 {
        if self.amplitude_mm == 0.0 {
            return 0.0;
        }
        self.amplitude_mm * (TAU * (s - self.speed_mm_s * t) / self.wavelength_mm).sin()
    }

    /// The radial displacement δr(s, t) (mm, positive outward): the wave plus every contraction.
    #[inline]
    pub fn displacement(&self, s: f64, t: f64) -> f64 {
        let mut d = self.wave(s, t);
        for c in &self.contractions {
            d += c.displacement(s, t);
        }
        d
    }

    /// Whether the wall moves at all.
    pub fn is_deforming(&self) -> bool {
        self.amplitude_mm != 0.0 || self.contractions.iter().any(|c| c.depth_mm != 0.0)
    }

    /// An upper bound of |δr(s, t)| over all times at arc length s.
    pub fn bound_at(&self, s: f64) -> f64 {
        self.amplitude_mm.abs() + self.contractions.iter().map(|c| c.bound_at(s)).sum::<f64>()
    }

    /// Checks every field; the error is (field path under `prefix`, message).
    pub(crate) fn validate(&self, prefix: &str) -> Result<(), (String, String)> {
        let field = |f: &str| format!("{prefix}.{f}");
        if !self.amplitude_mm.is_finite() {
            return Err((field("amplitude_mm"), "must be finite".into()));
        }
        if self.amplitude_mm != 0.0 && !(self.wavelength_mm > 1.0 && self.wavelength_mm.is_finite())
        {
            return Err((
                field("wavelength_mm"),
                format!("{} is not a finite wavelength > 1 mm", self.wavelength_mm),
            ));
        }
        if !self.speed_mm_s.is_finite() {
            return Err((field("speed_mm_s"), "must be finite".into()));
        }
        for (k, c) in self.contractions.iter().enumerate() {
            let f = |name: &str| format!("{prefix}.contractions[{k}].{name}");
            for (name, v) in [("s_mm", c.s_mm), ("t_s", c.t_s), ("depth_mm", c.depth_mm)] {
                if !v.is_finite() {
                    return Err((f(name), format!("{v} is not finite")));
                }
            }
            if !(c.width_mm > 0.1 && c.width_mm.is_finite()) {
                return Err((
                    f("width_mm"),
                    format!("{} is not in (0.1, ∞) mm", c.width_mm),
                ));
            }
            if !(c.duration_s > 1e-3 && c.duration_s.is_finite()) {
                return Err((
                    f("duration_s"),
                    format!("{} is not in (0.001, ∞) s", c.duration_s),
                ));
            }
        }
        Ok(())
    }
}

/// One frame of the deformation ground truth.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct FrameDeformation {
    /// Frame index (as in `gt/poses.csv`).
    pub frame: usize,
    /// Mid-exposure time (s), the time of the ground-truth pose.
    pub time_s: f64,
    /// max over rings of |δr| (mm).
    pub max_abs_mm: f64,
    /// δr(s_i, t) per ring i (mm, positive outward).
    pub dr_mm: Vec<f64>,
}

/// The rotation-minimising frame of one centerline ring.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct RingFrame {
    /// Centerline point c_i (mm).
    pub pos: [f64; 3],
    /// Normal N_i (θ = 0 direction).
    pub normal: [f64; 3],
    /// Binormal B_i (θ = 90° direction).
    pub binormal: [f64; 3],
}

/// The contents of `gt/deformation.json`: the deformation's parameters, the grid, the radial
/// directions, and δr per ring for every rendered frame.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct DeformationTruth {
    /// The file format tag, `endosfm-deformation-v1`.
    pub format: String,
    /// The displacement model in words (the same as this module's documentation).
    pub model: String,
    /// The deformation rendered (the scene's `[deformation]`, or the chosen variant).
    pub spec: DeformationSpecJson,
    /// Rings along the centerline (vertex rows of `mesh.ply` and `gt/rest_mesh.ply`).
    pub rings: usize,
    /// Vertices around the tube (vertex columns).
    pub segments: usize,
    /// Ring spacing along s (mm): ring i is at s_i = i·step_mm.
    pub step_mm: f64,
    /// Per ring, the centerline point and the frame that gives u_ij = N_i cos θ_j + B_i sin θ_j.
    pub ring_frames: Vec<RingFrame>,
    /// Per rendered frame, in order.
    pub frames: Vec<FrameDeformation>,
}

/// [`DeformationSpec`] as written into the JSON file (plain numbers, no defaults).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct DeformationSpecJson {
    /// Travelling-wave amplitude (mm).
    pub amplitude_mm: f64,
    /// Its wavelength (mm).
    pub wavelength_mm: f64,
    /// Its speed along the centerline (mm/s).
    pub speed_mm_s: f64,
    /// Each as `{s_mm, t_s, depth_mm, width_mm, duration_s}`.
    pub contractions: Vec<[f64; 5]>,
}

impl From<&DeformationSpec> for DeformationSpecJson {
    fn from(d: &DeformationSpec) -> Self {
        DeformationSpecJson {
            amplitude_mm: d.amplitude_mm,
            wavelength_mm: d.wavelength_mm,
            speed_mm_s: d.speed_mm_s,
            contractions: d
                .contractions
                .iter()
                .map(|c| [c.s_mm, c.t_s, c.depth_mm, c.width_mm, c.duration_s])
                .collect(),
        }
    }
}

/// The model sentence stored in the file.
pub const MODEL_TEXT: &str = "vertex (i, j) of the wall at time t is c_i + u_ij * (r_ij + dr_i(t)) with \
u_ij = N_i cos(theta_j) + B_i sin(theta_j), theta_j = 2 pi j / segments, s_i = i * step_mm; its \
displacement from the rest surface (gt/rest_mesh.ply, dr = 0) is u_ij * dr_i(t). Each grid cell \
is split into the triangles (i,j)-(i+1,j)-(i+1,j+1) and (i,j)-(i+1,j+1)-(i,j+1), as in mesh.ply; \
a surface point moves by the barycentric mix of its triangle's vertex displacements. dr(s, t) = \
A sin(2 pi (s - c t) / lambda) - sum_k depth_k exp(-((s - s_k)/w_k)^2 / 2) exp(-((t - t_k)/tau_k)^2 / 2); \
contractions are [s_k mm, t_k s, depth_k mm, w_k mm, tau_k s]. Units mm and s.";

impl DeformationTruth {
    /// The radial direction u_ij of vertex (i, j); i < `rings` (indexing panics otherwise, as a
    /// slice does), j any column (taken modulo `segments`).
    pub fn radial(&self, i: usize, j: usize) -> Vector3<f64> {
        let f = &self.ring_frames[i];
        let th = (j % self.segments) as f64 * TAU / self.segments as f64;
        Vector3::from(f.normal) * th.cos() + Vector3::from(f.binormal) * th.sin()
    }

    /// Displacement of vertex (i, j) from the rest surface at `frame` (an index into `frames`;
    /// i and frame must be in range, see [`Self::displacement`] for the checked form).
    pub fn vertex_displacement(&self, frame: usize, i: usize, j: usize) -> Vector3<f64> {
        self.radial(i, j) * self.frames[frame].dr_mm[i]
    }

    /// Displacement (mm) of the rest-surface point with grid coordinates (s, θ) at `frame`: the
    /// barycentric mix of its triangle's vertex displacements, so `rest + displacement` is the
    /// point of the deformed mesh. None outside [0, (rings − 1)·step] or for an unknown frame.
    pub fn displacement(&self, frame: usize, s: f64, theta: f64) -> Option<Vector3<f64>> {
        if frame >= self.frames.len() {
            return None;
        }
        crate::tube::on_grid(self.step_mm, self.rings, self.segments, s, theta, |a, b| {
            self.vertex_displacement(frame, a, b)
        })
    }

    /// Reads `gt/deformation.json` of a scene output folder (or the file itself).
    pub fn read(path: &Path) -> Result<DeformationTruth, SceneError> {
        let file = if path.is_dir() {
            path.join("gt").join(TRUTH_FILE)
        } else {
            path.to_path_buf()
        };
        let text = std::fs::read_to_string(&file).map_err(|source| SceneError::Io {
            path: file.clone(),
            source,
        })?;
        let bad = |message: String| SceneError::Invalid {
            file: file.display().to_string(),
            field: "deformation".into(),
            message,
        };
        let truth: DeformationTruth =
            serde_json::from_str(&text).map_err(|e| bad(format!("not a deformation file: {e}")))?;
        if truth.format != TRUTH_FORMAT {
            return Err(bad(format!(
                "format '{}' is not '{TRUTH_FORMAT}'",
                truth.format
            )));
        }
        if truth.ring_frames.len() != truth.rings || truth.segments == 0 {
            return Err(bad(format!(
                "{} ring frames for {} rings, {} segments",
                truth.ring_frames.len(),
                truth.rings,
                truth.segments
            )));
        }
        if let Some(f) = truth.frames.iter().find(|f| f.dr_mm.len() != truth.rings) {
            return Err(bad(format!(
                "frame {} has {} values for {} rings",
                f.frame,
                f.dr_mm.len(),
                truth.rings
            )));
        }
        Ok(truth)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn contraction(s: f64, t: f64, depth: f64) -> ContractionSpec {
        ContractionSpec {
            s_mm: s,
            t_s: t,
            depth_mm: depth,
            width_mm: 12.0,
            duration_s: 0.5,
        }
    }

    fn wave(a: f64, lambda: f64, c: f64) -> DeformationSpec {
        DeformationSpec {
            amplitude_mm: a,
            wavelength_mm: lambda,
            speed_mm_s: c,
            contractions: vec![],
        }
    }

    #[test]
    fn wave_equals_the_formula_at_known_points() {
        let d = wave(1.5, 70.0, 25.0);
        // A quarter wavelength ahead of the crest's start: sin(π/2) = 1.
        assert!((d.displacement(17.5, 0.0) - 1.5).abs() < 1e-12);
        // The crest travels at c: at t = 1 s it is 25 mm further along.
        assert!((d.displacement(42.5, 1.0) - 1.5).abs() < 1e-12);
        // Three quarters: the trough.
        assert!((d.displacement(52.5, 0.0) + 1.5).abs() < 1e-12);
        // Nodes at s = c·t + kλ/2.
        for k in 0..4 {
            let s = 25.0 * 2.0 + k as f64 * 35.0;
            assert!(d.displacement(s, 2.0).abs() < 1e-12, "node {k}");
        }
        assert!(d.is_deforming());
        assert_eq!(d.bound_at(10.0), 1.5);
    }

    #[test]
    fn contraction_equals_the_formula_at_known_points() {
        let d = DeformationSpec {
            contractions: vec![contraction(100.0, 2.0, 2.5)],
            ..wave(0.0, 70.0, 0.0)
        };
        // At the centre and peak time: exactly −depth.
        assert_eq!(d.displacement(100.0, 2.0), -2.5);
        // One width away along s, or one duration away in time: −depth·e^(−1/2).
        let e = (-0.5f64).exp();
        assert!((d.displacement(112.0, 2.0) + 2.5 * e).abs() < 1e-12);
        assert!((d.displacement(88.0, 2.5) + 2.5 * e * e).abs() < 1e-12);
        assert!((d.displacement(100.0, 1.5) + 2.5 * e).abs() < 1e-12);
        // Symmetric in s and t around the centre.
        assert!((d.displacement(93.0, 1.7) - d.displacement(107.0, 2.3)).abs() < 1e-15);
        // Six widths away it has vanished.
        assert!(d.displacement(172.0, 2.0).abs() < 1e-7);
        assert!(d.displacement(100.0, 5.0).abs() < 1e-7);
        // A negative depth widens the lumen.
        let w = DeformationSpec {
            contractions: vec![contraction(100.0, 2.0, -1.0)],
            ..wave(0.0, 70.0, 0.0)
        };
        assert_eq!(w.displacement(100.0, 2.0), 1.0);
    }

    #[test]
    fn wave_and_contractions_add() {
        let c = vec![contraction(60.0, 1.0, 2.0), contraction(140.0, 3.0, 1.0)];
        let d = DeformationSpec {
            contractions: c.clone(),
            ..wave(0.75, 70.0, 12.5)
        };
        for &(s, t) in &[(10.0, 0.0), (60.0, 1.0), (100.0, 2.0), (150.0, 3.3)] {
            let want = 0.75 * (TAU * (s - 12.5 * t) / 70.0).sin()
                + c.iter().map(|c| c.displacement(s, t)).sum::<f64>();
            assert!((d.displacement(s, t) - want).abs() < 1e-12);
        }
    }

    #[test]
    fn off_is_zero_everywhere() {
        for d in [
            wave(0.0, 70.0, 25.0),
            wave(0.0, 0.0, 0.0),
            DeformationSpec {
                contractions: vec![contraction(50.0, 1.0, 0.0)],
                ..wave(0.0, 70.0, 0.0)
            },
        ] {
            assert!(!d.is_deforming());
            for k in 0..200 {
                let (s, t) = (k as f64 * 1.7, k as f64 * 0.05);
                assert_eq!(d.displacement(s, t), 0.0);
            }
        }
    }

    /// The contractions are bounded by their depth, smooth (first and second differences match
    /// the analytic derivative bounds), and not a travelling wave (the peak stays at s0).
    #[test]
    fn contractions_are_smooth_bounded_and_standing() {
        let d = DeformationSpec {
            contractions: vec![contraction(75.0, 1.0, 2.5), contraction(115.0, 2.2, 2.5)],
            ..wave(0.0, 70.0, 0.0)
        };
        let (hs, ht) = (0.05, 0.005);
        // |∂δr/∂s| ≤ depth·e^(−1/2)/w per contraction; |∂²δr/∂s²| ≤ depth/w².
        let ds_max = 2.0 * 2.5 * (-0.5f64).exp() / 12.0;
        let dt_max = 2.0 * 2.5 * (-0.5f64).exp() / 0.5;
        let d2s_max = 2.0 * 2.5 / 144.0;
        let d2t_max = 2.0 * 2.5 / 0.25;
        for a in 0..200 {
            for b in 0..80 {
                let (s, t) = (a as f64, b as f64 * 0.05);
                let v = d.displacement(s, t);
                // Bounded by the sum of the depths' spatial profiles, and by the deepest one
                // plus the other's tail (under 1e-3 mm at 40 mm and 1.2 s apart).
                assert!(v.abs() <= d.bound_at(s) + 1e-12 && v.abs() <= 2.501);
                let gs = (d.displacement(s + hs, t) - d.displacement(s - hs, t)) / (2.0 * hs);
                let gt = (d.displacement(s, t + ht) - d.displacement(s, t - ht)) / (2.0 * ht);
                assert!(gs.abs() <= ds_max * 1.001 && gt.abs() <= dt_max * 1.001);
                let g2s =
                    (d.displacement(s + hs, t) - 2.0 * v + d.displacement(s - hs, t)) / (hs * hs);
                let g2t =
                    (d.displacement(s, t + ht) - 2.0 * v + d.displacement(s, t - ht)) / (ht * ht);
                assert!(g2s.abs() <= d2s_max * 1.01 && g2t.abs() <= d2t_max * 1.01);
            }
        }
        // The deepest point of a contraction stays at its centre while it deepens and relaxes
        // (a travelling wave's would move at its speed).
        let d = DeformationSpec {
            contractions: vec![contraction(75.0, 1.0, 2.5)],
            ..wave(0.0, 70.0, 0.0)
        };
        for b in 0..20 {
            let t = 0.2 + b as f64 * 0.08;
            let argmin = (0..1000)
                .map(|k| 50.0 + k as f64 * 0.05)
                .min_by(|x, y| d.displacement(*x, t).total_cmp(&d.displacement(*y, t)))
                .unwrap();
            assert!((argmin - 75.0).abs() < 1e-9, "t {t}: deepest at {argmin}");
        }
    }

    #[test]
    fn validation_names_the_field() {
        let mut d = wave(1.0, 0.0, 10.0);
        assert_eq!(
            d.validate("deformation").unwrap_err().0,
            "deformation.wavelength_mm"
        );
        d.wavelength_mm = 50.0;
        d.speed_mm_s = f64::NAN;
        assert_eq!(
            d.validate("deformation").unwrap_err().0,
            "deformation.speed_mm_s"
        );
        d.speed_mm_s = 1.0;
        d.contractions = vec![contraction(1.0, 1.0, 1.0), contraction(1.0, 1.0, 1.0)];
        d.contractions[1].duration_s = 0.0;
        assert_eq!(
            d.validate("v").unwrap_err().0,
            "v.contractions[1].duration_s"
        );
        d.contractions[1].duration_s = 1.0;
        d.contractions[0].width_mm = -2.0;
        assert_eq!(d.validate("v").unwrap_err().0, "v.contractions[0].width_mm");
        d.contractions[0].width_mm = 2.0;
        assert!(d.validate("v").is_ok());
        // A zero-amplitude wave needs no wavelength.
        assert!(wave(0.0, 0.0, 0.0).validate("deformation").is_ok());
    }
}
