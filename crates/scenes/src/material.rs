//! Tissue appearance on the unrolled tube: fBm albedo, two layers of meandering vessels (Worley
//! cell borders on a domain-warped coordinate) and a micro-relief bump for sparkling highlights.
//!
//! Every term is band-limited by the pixel footprint on the surface (octaves finer than two
//! footprints fade out, vessels thinner than a footprint widen and fade), so texture does not
//! alias into corners that flicker from frame to frame.

use std::f64::consts::TAU;

use crate::noise::{self, TubeCoords};
use crate::spec::{MaterialSpec, VesselSpec};

/// The tissue material of a scene.
#[derive(Debug, Clone)]
pub struct Material {
    spec: MaterialSpec,
    circ: f64,
    r0: f64,
    seed: u32,
}

/// The material at a surface point.
#[derive(Debug, Clone, Copy)]
pub struct SurfaceSample {
    /// Linear RGB albedo.
    pub albedo: [f64; 3],
    /// Gradient of the micro-relief height (mm per mm) along s and around (at radius R0).
    pub bump_du: f64,
    /// See `bump_du`.
    pub bump_dv: f64,
}

impl Material {
    /// The material of `spec` on a tube of reference radius `r0` (mm), its noise seeded by `seed`.
    pub fn new(spec: &MaterialSpec, r0: f64, seed: u64) -> Material {
        Material {
            spec: spec.clone(),
            circ: TAU * r0,
            r0,
            seed: (seed as u32).wrapping_mul(2_654_435_761) ^ 0x51,
        }
    }

    /// Specular reflectance k_s.
    pub fn specular(&self) -> f64 {
        self.spec.specular
    }

    /// Blinn-Phong exponent.
    pub fn shininess(&self) -> f64 {
        self.spec.shininess
    }

    fn vessels(&self, c: TubeCoords, layer: &VesselSpec, footprint: f64, seed: u32) -> f64 {
        if layer.strength <= 0.0 {
            return 0.0;
        }
        // Domain warp: vessels meander instead of following straight cell borders.
        let (wx, _, _) = noise::fbm2(c, layer.cell_mm * 1.3, 2, footprint, seed.wrapping_add(1));
        let (wy, _, _) = noise::fbm2(c, layer.cell_mm * 1.3, 2, footprint, seed.wrapping_add(2));
        let warped = TubeCoords {
            u: c.u + layer.warp_mm * wx,
            v: c.v + layer.warp_mm * wy,
            circ: c.circ,
        };
        let (_, _, border) = noise::worley(warped, layer.cell_mm, seed.wrapping_add(3));
        // Thin vessels below the footprint get wider and fainter (same integrated darkening).
        let w = layer.width_mm.max(footprint);
        let fade = layer.width_mm / w;
        let z = border / w;
        let profile = (-z * z).exp();
        // Vessels come and go: a slow mask keeps the network from looking like a tiling.
        let (m, _, _) = noise::fbm2(c, layer.cell_mm * 3.0, 1, footprint, seed.wrapping_add(4));
        let presence = (0.35 + 1.6 * m).clamp(0.0, 1.0);
        layer.strength * fade * profile * presence
    }

    /// Samples the material at grid coordinates (s mm, θ rad) for a pixel footprint (mm).
    pub fn sample(&self, s: f64, theta: f64, footprint: f64) -> SurfaceSample {
        let c = TubeCoords {
            u: s,
            v: theta * self.r0,
            circ: self.circ,
        };
        let sp = &self.spec;
        let (a, _, _) = noise::fbm2(c, sp.albedo_scale_mm, 6, footprint, self.seed);
        let gain = 1.0 + sp.albedo_variation * a;
        let mut albedo = [
            sp.albedo[0] * gain,
            sp.albedo[1] * gain,
            sp.albedo[2] * gain,
        ];
        let v1 = self.vessels(c, &sp.vessels_large, footprint, self.seed.wrapping_add(100));
        let v2 = self.vessels(c, &sp.vessels_small, footprint, self.seed.wrapping_add(200));
        let v = (v1 + v2).min(0.95);
        for (ch, k) in albedo.iter_mut().zip([0.3, 0.8, 0.9]) {
            *ch = (*ch * (1.0 - v * k)).clamp(0.0, 1.0);
        }
        let (mut bump_du, mut bump_dv) = (0.0, 0.0);
        if sp.relief_mm > 0.0 {
            let (_, du, dv) = noise::fbm2(
                c,
                sp.relief_wavelength_mm * 2.0,
                3,
                footprint,
                self.seed.wrapping_add(300),
            );
            bump_du = sp.relief_mm * du;
            bump_dv = sp.relief_mm * dv;
        }
        SurfaceSample {
            albedo,
            bump_du,
            bump_dv,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn texture_has_detail_and_is_deterministic() {
        let m = Material::new(&MaterialSpec::default(), 20.0, 3);
        let mut vals = Vec::new();
        for k in 0..400 {
            let s = 10.0 + 0.25 * k as f64;
            let a = m.sample(s, 1.0, 0.05);
            let b = m.sample(s, 1.0, 0.05);
            assert_eq!(a.albedo, b.albedo);
            vals.push(a.albedo[1]);
        }
        let mean = vals.iter().sum::<f64>() / vals.len() as f64;
        let var = vals.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / vals.len() as f64;
        assert!(var.sqrt() > 0.01, "texture too flat: std {}", var.sqrt());
        // Seamless around the tube.
        let a = m.sample(30.0, 1e-9, 0.05).albedo;
        let b = m.sample(30.0, TAU - 1e-9, 0.05).albedo;
        assert!((a[0] - b[0]).abs() < 1e-4);
    }

    #[test]
    fn coarse_footprint_smooths_texture() {
        let m = Material::new(&MaterialSpec::default(), 20.0, 3);
        let std = |fp: f64| {
            let v: Vec<f64> = (0..300)
                .map(|k| m.sample(5.0 + 0.07 * k as f64, 0.5, fp).albedo[2])
                .collect();
            let mean = v.iter().sum::<f64>() / v.len() as f64;
            (v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / v.len() as f64).sqrt()
        };
        let fine = m.sample(7.0, 0.5, 0.02);
        let coarse = m.sample(7.0, 0.5, 5.0);
        assert!(fine.bump_du.abs() + fine.bump_dv.abs() > 0.0);
        assert_eq!(coarse.bump_du, 0.0);
        assert!(std(3.0) < std(0.02));
    }
}
