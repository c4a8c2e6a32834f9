//! Scene definitions: the TOML schema (geometry, material, lights, camera, trajectory,
//! deformation), validation with typed errors, and the scenes bundled into the binary.
//!
//! Units: millimetres, seconds, degrees (where a field name says `_deg`). See docs/SCENES.md.

// `!(x > a)` is used on purpose: it also rejects NaN.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::SceneError;

/// A complete scene: everything needed to render a sequence and its ground truth.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SceneSpec {
    /// Short identifier, used for output names.
    pub name: String,
    /// One line for `endosfm scene list`.
    #[serde(default)]
    pub description: String,
    /// Seed of every random choice (geometry, texture, trajectory drift, sensor noise).
    #[serde(default)]
    pub seed: u64,
    /// The colon's shape.
    pub geometry: GeometrySpec,
    #[serde(default)]
    /// The tissue.
    pub material: MaterialSpec,
    #[serde(default = "default_lights")]
    /// Spot lights at the camera.
    pub lights: Vec<LightSpec>,
    /// The camera model and frame rate.
    pub camera: CameraSpec,
    #[serde(default)]
    /// Noise, exposure and blur.
    pub sensor: SensorSpec,
    /// The camera path.
    pub trajectory: TrajectorySpec,
    #[serde(default)]
    /// Wall motion; None: a rigid colon.
    pub deformation: Option<DeformationSpec>,
    /// Named alternatives to `[deformation]` (e.g. `off`, `mild`, `severe`), chosen with
    /// [`SceneSpec::with_deformation_variant`] (`endosfm scene render NAME --deformation VARIANT`).
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub deformation_variants: BTreeMap<String, DeformationSpec>,
    #[serde(default)]
    /// How ground-truth points are sampled.
    pub ground_truth: GroundTruthSpec,
}

/// Colon geometry: centerline, radius profile, haustral folds and taeniae.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GeometrySpec {
    /// The colon's axis.
    pub centerline: CenterlineSpec,
    /// Reference radius R0 (mm); texture coordinates around the tube use it.
    pub radius_mm: f64,
    /// Optional radius keyframes `[[s_mm, radius_mm], ...]` (linear between them), multiplying
    /// nothing: they replace R0 as the base profile where given.
    #[serde(default)]
    pub radius_profile: Vec<[f64; 2]>,
    /// Relative amplitude of the slow fBm radius variation R(s) = base(s)·(1 + a·fbm(s/60 mm)).
    #[serde(default = "d_0_1")]
    pub radius_variation: f64,
    /// Mesh spacing along the centerline (mm).
    #[serde(default = "d_0_5")]
    pub step_mm: f64,
    /// Mesh vertices around the tube.
    #[serde(default = "d_360")]
    pub segments_around: usize,
    #[serde(default)]
    /// Haustral folds.
    pub folds: Option<FoldSpec>,
    #[serde(default)]
    /// Taeniae coli (longitudinal bands).
    pub taeniae: Option<TaeniaeSpec>,
}

/// The centerline: explicit control points (Catmull-Rom spline) or a seeded random bend.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CenterlineSpec {
    /// Control points (mm). With fewer than 2, a curve is generated from `length_mm`/`bend_*`.
    #[serde(default)]
    pub points: Vec<[f64; 3]>,
    /// Length of a generated centerline (mm).
    #[serde(default = "d_300")]
    pub length_mm: f64,
    /// Typical turning of a generated centerline, degrees per 100 mm.
    #[serde(default)]
    pub bend_deg_per_100mm: f64,
    /// Distance between control points of a generated centerline (mm).
    #[serde(default = "d_40")]
    pub control_spacing_mm: f64,
}

/// Haustral folds: inward ridges across the tube, interrupted at the taeniae.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FoldSpec {
    /// Fold spacing range (mm); each gap is drawn uniformly in it.
    #[serde(default = "d_spacing")]
    pub spacing_mm: [f64; 2],
    /// Fold height as a fraction of the local radius, range.
    #[serde(default = "d_height")]
    pub height_frac: [f64; 2],
    /// Crest width (Gaussian sigma-like width, mm), range.
    #[serde(default = "d_width")]
    pub width_mm: [f64; 2],
    /// Offset between the three sectors' folds (mm) so that they interlock.
    #[serde(default = "d_8")]
    pub interlock_mm: f64,
    /// Haustral bulge b_h between folds (relative radius increase).
    #[serde(default = "d_0_15")]
    pub bulge: f64,
    /// First fold position (mm along the centerline).
    #[serde(default = "d_20")]
    pub start_mm: f64,
}

/// Three longitudinal muscle bands 120° apart.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TaeniaeSpec {
    #[serde(default = "d_10")]
    /// Band width (mm).
    pub width_mm: f64,
    #[serde(default = "d_2")]
    /// Band depth (mm).
    pub depth_mm: f64,
    /// Angle of the first band around the tube.
    #[serde(default = "d_30")]
    pub angle0_deg: f64,
}

/// Tissue appearance, parameterised on the unrolled tube (fixed to the tissue).
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MaterialSpec {
    /// Base albedo, linear RGB.
    #[serde(default = "d_albedo")]
    pub albedo: [f64; 3],
    /// Relative fBm variation of the albedo.
    #[serde(default = "d_0_15")]
    pub albedo_variation: f64,
    /// Largest fBm wavelength (mm); 6 octaves below it.
    #[serde(default = "d_8")]
    pub albedo_scale_mm: f64,
    #[serde(default = "d_vessels_large")]
    /// Large vessels.
    pub vessels_large: VesselSpec,
    #[serde(default = "d_vessels_small")]
    /// Small vessels.
    pub vessels_small: VesselSpec,
    /// Micro-relief bump height (mm), on normals only.
    #[serde(default = "d_0_1")]
    pub relief_mm: f64,
    /// Micro-relief wavelength (mm).
    #[serde(default = "d_1")]
    pub relief_wavelength_mm: f64,
    /// Specular reflectance k_s (Fresnel F0 of wet tissue ~0.02).
    #[serde(default = "d_0_02")]
    pub specular: f64,
    /// Blinn-Phong exponent N (300-2000: sharp highlights).
    #[serde(default = "d_800")]
    pub shininess: f64,
}

/// One vessel layer: Worley-cell borders on a domain-warped coordinate.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VesselSpec {
    /// Worley cell size (mm).
    pub cell_mm: f64,
    /// Vessel width (mm).
    pub width_mm: f64,
    /// Darkening strength k in albedo *= 1 − k·v·(0.3, 0.8, 0.9).
    pub strength: f64,
    /// Domain-warp amplitude (mm) that makes borders meander.
    #[serde(default = "d_warp")]
    pub warp_mm: f64,
}

/// A spot light near the lens (EndoMapper model).
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LightSpec {
    /// Position in camera coordinates (mm).
    #[serde(default = "d_light_offset")]
    pub offset_mm: [f64; 3],
    /// Intensity σ0 (arbitrary; auto-exposure normalises).
    #[serde(default = "d_1")]
    pub intensity: f64,
    /// Spot fall-off μ in exp(−μ(1 − D·l)).
    #[serde(default = "d_mu")]
    pub mu: f64,
}

/// Camera model (any COLMAP model with projection; PINHOLE and OPENCV_FISHEYE are bundled).
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraSpec {
    /// COLMAP model name, e.g. "PINHOLE", "OPENCV_FISHEYE".
    pub model: String,
    /// Full-resolution width and height (pixels) that `params` refer to.
    pub width: u64,
    /// See `width`.
    pub height: u64,
    /// COLMAP parameter vector at full resolution.
    pub params: Vec<f64>,
    /// Render scale (multiplied by the CLI's `--scale`): 0.5 renders a 1350x1080 scope at 675x540.
    #[serde(default = "d_1")]
    pub scale: f64,
    /// Frames per second.
    #[serde(default = "d_30")]
    pub fps: f64,
    /// Radius of the image circle (pixels at full resolution) around the principal point;
    /// everything outside is black. None: no mask.
    #[serde(default)]
    pub mask_radius_px: Option<f64>,
}

/// Sensor and exposure.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SensorSpec {
    /// Exposure time (s) for motion blur.
    #[serde(default = "d_exposure")]
    pub exposure_s: f64,
    /// Sub-frames averaged over the exposure (1: no motion blur). Odd keeps a sample at mid-exposure.
    #[serde(default = "d_1u")]
    pub blur_subframes: usize,
    /// Vignetting cos^k of the angle to the optical axis.
    #[serde(default = "d_2")]
    pub vignetting_k: f64,
    /// Auto-exposure: linear value the chosen percentile (of the brightest channel) is driven to.
    #[serde(default = "d_ae_target")]
    pub ae_target: f64,
    /// Auto-exposure percentile (0-1) of the in-circle luminance.
    #[serde(default = "d_ae_pct")]
    pub ae_percentile: f64,
    /// Log-space smoothing β of the auto-exposure per frame (1: instant).
    #[serde(default = "d_ae_beta")]
    pub ae_smoothing: f64,
    /// Per-frame log-normal exposure flicker (standard deviation of log gain).
    #[serde(default)]
    pub flicker: f64,
    /// Photon gain g of the Poisson shot noise (0: none).
    #[serde(default = "d_gain")]
    pub shot_gain: f64,
    /// Gaussian read noise σ (linear units).
    #[serde(default = "d_read")]
    pub read_noise: f64,
    /// Display gamma (encoding uses 1/gamma).
    #[serde(default = "d_gamma")]
    pub gamma: f64,
}

/// Camera motion: arc length s(t) from a speed profile, drift, excursions, roll and shake.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrajectorySpec {
    /// Length of the path in time (s).
    pub duration_s: f64,
    /// Arc length at t = 0 (mm).
    pub start_mm: f64,
    /// Speed keyframes `[[t_s, mm_per_s], ...]`, linear between; negative = reversal, 0 = pause.
    pub speed: Vec<[f64; 2]>,
    /// The camera looks at the centerline this far ahead (mm).
    #[serde(default = "d_40")]
    pub look_ahead_mm: f64,
    /// Lateral offset amplitude as a fraction of the local radius.
    #[serde(default = "d_0_3")]
    pub offset_frac: f64,
    /// Time scale of the lateral drift (s).
    #[serde(default = "d_2")]
    pub drift_time_s: f64,
    /// Roll keyframes `[[t_s, deg], ...]`.
    #[serde(default)]
    pub roll_deg: Vec<[f64; 2]>,
    /// Slow random roll wobble amplitude (deg).
    #[serde(default)]
    pub roll_wobble_deg: f64,
    /// Turns toward the wall.
    #[serde(default)]
    pub excursions: Vec<ExcursionSpec>,
    /// Fast angular shakes (blur bursts).
    #[serde(default)]
    pub shakes: Vec<ShakeSpec>,
}

/// A smooth turn of the view toward the wall (raised-cosine in time).
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExcursionSpec {
    /// Start (s).
    pub t_s: f64,
    /// Length (s).
    pub duration_s: f64,
    /// Turn angle (degrees).
    pub angle_deg: f64,
    /// Direction of the turn in the image plane (0 = +x, 90 = +y).
    #[serde(default)]
    pub direction_deg: f64,
    /// The camera also moves toward that wall by this fraction of the radius (clamped 4 mm
    /// inside the wall), e.g. to film the wall at close range.
    #[serde(default)]
    pub approach_frac: f64,
}

/// A burst of fast angular oscillation (motion blur, tracking loss).
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ShakeSpec {
    /// Start (s).
    pub t_s: f64,
    /// Length (s).
    pub duration_s: f64,
    /// Oscillation amplitude (degrees).
    pub amplitude_deg: f64,
    /// Oscillation frequency (Hz).
    pub frequency_hz: f64,
}

/// Wall motion: a radial displacement δr(s, t) of the tissue along the rest surface's radial
/// direction, the sum of a travelling peristaltic wave A·sin(2π(s − c·t)/λ) and any number of
/// segmental contractions (see [`ContractionSpec`]). Every field has a default, so
/// `[deformation]` with no fields is a rigid wall. Evaluation: `crate::deformation`.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DeformationSpec {
    /// Wave amplitude A (mm); 0: no wave.
    #[serde(default)]
    pub amplitude_mm: f64,
    /// Wavelength λ (mm) of the wave.
    #[serde(default = "d_70")]
    pub wavelength_mm: f64,
    /// Phase speed c (mm/s) of the wave along +s (0: a standing ripple that does not move).
    #[serde(default)]
    pub speed_mm_s: f64,
    /// Segmental contractions, each a Gaussian bump in s and in time (not a travelling wave).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub contractions: Vec<ContractionSpec>,
}

/// One segmental contraction: a ring of circular muscle that narrows the lumen around `s_mm`
/// and relaxes again, δr = −depth·exp(−½((s − s0)/w)²)·exp(−½((t − t0)/τ)²).
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ContractionSpec {
    /// Centre s0 along the centerline (mm).
    pub s_mm: f64,
    /// Time t0 of the deepest contraction (s).
    pub t_s: f64,
    /// Inward displacement at the peak (mm): positive narrows the lumen, negative widens it.
    pub depth_mm: f64,
    /// Gaussian width w along s (mm, > 0).
    pub width_mm: f64,
    /// Gaussian width τ in time (s, > 0).
    pub duration_s: f64,
}

/// Ground-truth point sampling.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GroundTruthSpec {
    /// Spacing of candidate 3D points on the tissue (mm, along and around).
    #[serde(default = "d_2")]
    pub point_spacing_mm: f64,
    /// Minimum observations for a point to enter the model.
    #[serde(default = "d_2u")]
    pub min_track_length: usize,
    /// Points farther than this z-depth (mm) are not observed: too dark to detect.
    #[serde(default = "d_100")]
    pub max_depth_mm: f64,
}

impl Default for GroundTruthSpec {
    fn default() -> Self {
        GroundTruthSpec {
            point_spacing_mm: 2.0,
            min_track_length: 2,
            max_depth_mm: 100.0,
        }
    }
}

impl Default for MaterialSpec {
    fn default() -> Self {
        toml::from_str("").expect("all material fields have defaults")
    }
}

impl Default for SensorSpec {
    fn default() -> Self {
        toml::from_str("").expect("all sensor fields have defaults")
    }
}

fn default_lights() -> Vec<LightSpec> {
    vec![LightSpec {
        offset_mm: d_light_offset(),
        intensity: 1.0,
        mu: d_mu(),
    }]
}
fn d_0_1() -> f64 {
    0.1
}
fn d_0_15() -> f64 {
    0.15
}
fn d_0_02() -> f64 {
    0.02
}
fn d_0_3() -> f64 {
    0.3
}
fn d_0_5() -> f64 {
    0.5
}
fn d_1() -> f64 {
    1.0
}
fn d_2() -> f64 {
    2.0
}
fn d_8() -> f64 {
    8.0
}
fn d_10() -> f64 {
    10.0
}
fn d_20() -> f64 {
    20.0
}
fn d_30() -> f64 {
    30.0
}
fn d_40() -> f64 {
    40.0
}
fn d_300() -> f64 {
    300.0
}
fn d_70() -> f64 {
    70.0
}
fn d_100() -> f64 {
    100.0
}
fn d_360() -> usize {
    360
}
fn d_800() -> f64 {
    800.0
}
fn d_1u() -> usize {
    1
}
fn d_2u() -> usize {
    2
}
fn d_spacing() -> [f64; 2] {
    [30.0, 50.0]
}
fn d_height() -> [f64; 2] {
    [0.2, 0.35]
}
fn d_width() -> [f64; 2] {
    [1.5, 3.0]
}
fn d_albedo() -> [f64; 3] {
    [0.75, 0.35, 0.30]
}
fn d_warp() -> f64 {
    2.0
}
fn d_vessels_large() -> VesselSpec {
    VesselSpec {
        cell_mm: 8.0,
        width_mm: 0.35,
        strength: 0.6,
        warp_mm: 4.0,
    }
}
fn d_vessels_small() -> VesselSpec {
    VesselSpec {
        cell_mm: 2.5,
        width_mm: 0.1,
        strength: 0.35,
        warp_mm: 1.2,
    }
}
fn d_light_offset() -> [f64; 3] {
    [-0.06, -1.14, -3.61]
}
fn d_mu() -> f64 {
    2.77
}
fn d_exposure() -> f64 {
    1.0 / 60.0
}
fn d_ae_target() -> f64 {
    0.8
}
fn d_ae_pct() -> f64 {
    0.95
}
fn d_ae_beta() -> f64 {
    0.2
}
fn d_gain() -> f64 {
    2000.0
}
fn d_read() -> f64 {
    0.004
}
fn d_gamma() -> f64 {
    2.2
}

/// A scene bundled into the binary.
#[derive(Debug, Clone, Copy)]
pub struct BundledScene {
    /// File stem, e.g. "easy_pinhole"; `endosfm scene render easy_pinhole` finds it.
    pub name: &'static str,
    /// The TOML text.
    pub toml: &'static str,
}

/// The scenes shipped in `scenes/*.toml`, embedded so the binary works from any directory.
pub const BUNDLED: &[BundledScene] = &[
    BundledScene {
        name: "easy_pinhole",
        toml: include_str!("../../../scenes/easy_pinhole.toml"),
    },
    BundledScene {
        name: "c3vd_fisheye",
        toml: include_str!("../../../scenes/c3vd_fisheye.toml"),
    },
    BundledScene {
        name: "hard",
        toml: include_str!("../../../scenes/hard.toml"),
    },
    BundledScene {
        name: "long",
        toml: include_str!("../../../scenes/long.toml"),
    },
];

impl SceneSpec {
    /// Parses and validates a scene; `origin` names the file in errors.
    pub fn from_toml_str(text: &str, origin: &str) -> Result<SceneSpec, SceneError> {
        let spec: SceneSpec = toml::from_str(text).map_err(|e| {
            let (line, column) = e
                .span()
                .map(|sp| line_col(text, sp.start))
                .unwrap_or((0, 0));
            SceneError::Parse {
                file: origin.to_string(),
                line,
                column,
                message: e.message().to_string(),
            }
        })?;
        spec.validate(origin)?;
        Ok(spec)
    }

    /// Loads a bundled scene by name, or else a TOML file by path.
    pub fn load(name_or_path: &str) -> Result<SceneSpec, SceneError> {
        if let Some(b) = BUNDLED.iter().find(|b| b.name == name_or_path) {
            return SceneSpec::from_toml_str(b.toml, &format!("bundled:{}", b.name));
        }
        let text = std::fs::read_to_string(name_or_path).map_err(|source| SceneError::Io {
            path: name_or_path.into(),
            source,
        })?;
        SceneSpec::from_toml_str(&text, name_or_path)
    }

    /// The scene with `[deformation]` replaced by the variant `name` of `[deformation_variants]`;
    /// the name becomes `NAME_VARIANT` and the variants table is dropped (the result is the scene
    /// as rendered). An unknown variant is an error that lists the known ones.
    pub fn with_deformation_variant(&self, name: &str) -> Result<SceneSpec, SceneError> {
        let Some(d) = self.deformation_variants.get(name) else {
            let known: Vec<&str> = self
                .deformation_variants
                .keys()
                .map(|k| k.as_str())
                .collect();
            return Err(SceneError::Invalid {
                file: self.name.clone(),
                field: "deformation_variants".into(),
                message: if known.is_empty() {
                    format!("no deformation variant '{name}': the scene defines none")
                } else {
                    format!(
                        "no deformation variant '{name}'; the scene defines: {}",
                        known.join(", ")
                    )
                },
            });
        };
        let mut spec = self.clone();
        spec.deformation = Some(d.clone());
        spec.deformation_variants.clear();
        spec.name = format!("{}_{name}", self.name);
        spec.description = format!("{} [deformation variant '{name}']", self.description);
        Ok(spec)
    }

    /// Number of frames of the whole trajectory.
    pub fn frame_count(&self) -> usize {
        (self.trajectory.duration_s * self.camera.fps)
            .floor()
            .max(1.0) as usize
    }

    fn validate(&self, file: &str) -> Result<(), SceneError> {
        let bad = |field: &str, why: String| SceneError::Invalid {
            file: file.to_string(),
            field: field.to_string(),
            message: why,
        };
        self.validate_geometry(file)?;
        if self.lights.is_empty() {
            return Err(bad("lights", "at least one light is needed".into()));
        }
        let c = &self.camera;
        if c.width == 0 || c.height == 0 || c.width > 8192 || c.height > 8192 {
            return Err(bad(
                "camera.width/height",
                format!("{}x{} is not in 1..=8192", c.width, c.height),
            ));
        }
        if !(c.scale > 0.0 && c.scale <= 4.0) {
            return Err(bad("camera.scale", format!("{} is not in (0, 4]", c.scale)));
        }
        if !(c.fps > 0.0 && c.fps <= 1000.0) {
            return Err(bad("camera.fps", format!("{} is not in (0, 1000]", c.fps)));
        }
        self.camera_full()
            .map_err(|e| bad("camera", e.to_string()))?;
        let s = &self.sensor;
        if !(1..=64).contains(&s.blur_subframes) {
            return Err(bad(
                "sensor.blur_subframes",
                format!("{} is not in 1..=64", s.blur_subframes),
            ));
        }
        if !(s.ae_percentile > 0.0 && s.ae_percentile <= 1.0) {
            return Err(bad("sensor.ae_percentile", "must be in (0, 1]".into()));
        }
        if !(s.gamma > 0.0) {
            return Err(bad("sensor.gamma", "must be > 0".into()));
        }
        let t = &self.trajectory;
        if !(t.duration_s > 0.0 && t.duration_s < 36_000.0) {
            return Err(bad(
                "trajectory.duration_s",
                "must be in (0, 36000) s".into(),
            ));
        }
        if t.speed.is_empty() {
            return Err(bad(
                "trajectory.speed",
                "needs at least one [t_s, mm_per_s] keyframe".into(),
            ));
        }
        if t.speed.windows(2).any(|w| w[1][0] < w[0][0]) {
            return Err(bad(
                "trajectory.speed",
                "keyframe times must not decrease".into(),
            ));
        }
        if t.roll_deg.windows(2).any(|w| w[1][0] < w[0][0]) {
            return Err(bad(
                "trajectory.roll_deg",
                "keyframe times must not decrease".into(),
            ));
        }
        if !(t.offset_frac >= 0.0 && t.offset_frac <= 0.6) {
            return Err(bad("trajectory.offset_frac", "must be in [0, 0.6]".into()));
        }
        if !(t.drift_time_s > 0.0) {
            return Err(bad("trajectory.drift_time_s", "must be > 0".into()));
        }
        self.validate_deformation(file)?;
        if !(self.ground_truth.point_spacing_mm > 0.05) {
            return Err(bad(
                "ground_truth.point_spacing_mm",
                "must be > 0.05 mm".into(),
            ));
        }
        Ok(())
    }

    /// `[geometry]`: radius, mesh resolution, centre line, radius profile, folds.
    fn validate_geometry(&self, file: &str) -> Result<(), SceneError> {
        let bad = |field: &str, why: String| SceneError::Invalid {
            file: file.to_string(),
            field: field.to_string(),
            message: why,
        };
        let g = &self.geometry;
        if !(g.radius_mm > 1.0 && g.radius_mm < 200.0) {
            return Err(bad(
                "geometry.radius_mm",
                format!("{} is not in (1, 200) mm", g.radius_mm),
            ));
        }
        if !(g.step_mm > 0.01 && g.step_mm <= 5.0) {
            return Err(bad(
                "geometry.step_mm",
                format!("{} is not in (0.01, 5] mm", g.step_mm),
            ));
        }
        if !(8..=4096).contains(&g.segments_around) {
            return Err(bad(
                "geometry.segments_around",
                format!("{} is not in 8..=4096", g.segments_around),
            ));
        }
        if g.centerline.points.len() < 2
            && !(g.centerline.length_mm > 10.0 && g.centerline.length_mm < 100_000.0)
        {
            return Err(bad(
                "geometry.centerline.length_mm",
                "must be in (10, 100000) mm".into(),
            ));
        }
        if g.centerline.points.len() >= 2 {
            let pts = &g.centerline.points;
            if pts.iter().flatten().any(|v| !v.is_finite()) {
                return Err(bad(
                    "geometry.centerline.points",
                    "coordinates must be finite".into(),
                ));
            }
            for (k, w) in pts.windows(2).enumerate() {
                let d = ((w[1][0] - w[0][0]).powi(2)
                    + (w[1][1] - w[0][1]).powi(2)
                    + (w[1][2] - w[0][2]).powi(2))
                .sqrt();
                if !(d > 1.0) {
                    return Err(bad(
                        &format!("geometry.centerline.points[{}]", k + 1),
                        format!("only {d} mm from the previous point (need > 1 mm)"),
                    ));
                }
            }
        }
        for (k, p) in g.radius_profile.iter().enumerate() {
            if !(p[1] > 1.0) {
                return Err(bad(
                    &format!("geometry.radius_profile[{k}]"),
                    format!("radius {} <= 1 mm", p[1]),
                ));
            }
        }
        if let Some(f) = &g.folds {
            if !(f.spacing_mm[0] > 1.0 && f.spacing_mm[1] >= f.spacing_mm[0]) {
                return Err(bad(
                    "geometry.folds.spacing_mm",
                    "need 1 < min <= max".into(),
                ));
            }
            if !(f.height_frac[0] >= 0.0
                && f.height_frac[1] >= f.height_frac[0]
                && f.height_frac[1] < 0.8)
            {
                return Err(bad(
                    "geometry.folds.height_frac",
                    "need 0 <= min <= max < 0.8".into(),
                ));
            }
            if !(f.width_mm[0] > 0.0 && f.width_mm[1] >= f.width_mm[0]) {
                return Err(bad("geometry.folds.width_mm", "need 0 < min <= max".into()));
            }
        }
        Ok(())
    }

    /// `[deformation]` and every `[deformation_variants.NAME]`.
    fn validate_deformation(&self, file: &str) -> Result<(), SceneError> {
        let bad = |field: String, message: String| SceneError::Invalid {
            file: file.to_string(),
            field,
            message,
        };
        if let Some(d) = &self.deformation {
            d.validate("deformation").map_err(|(f, m)| bad(f, m))?;
        }
        for (name, d) in &self.deformation_variants {
            if !name
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-')
            {
                return Err(bad(
                    format!("deformation_variants.{name}"),
                    "variant names may hold only letters, digits, '_' and '-'".into(),
                ));
            }
            d.validate(&format!("deformation_variants.{name}"))
                .map_err(|(f, m)| bad(f, m))?;
        }
        Ok(())
    }

    /// The camera at the full resolution the parameters are given for.
    pub fn camera_full(&self) -> Result<endosfm_geometry::Camera, SceneError> {
        let bad = |field: &str, message: String| SceneError::Invalid {
            file: self.name.clone(),
            field: field.to_string(),
            message,
        };
        let model: endosfm_geometry::CameraModelId = self
            .camera
            .model
            .parse()
            .map_err(|e| bad("camera.model", format!("{e}")))?;
        endosfm_geometry::Camera::new(
            model,
            self.camera.width,
            self.camera.height,
            self.camera.params.clone(),
        )
        .map_err(|e| bad("camera.params", e.to_string()))
    }
}

fn line_col(text: &str, byte: usize) -> (usize, usize) {
    let before = &text[..byte.min(text.len())];
    let line = before.matches('\n').count() + 1;
    let column = before.len() - before.rfind('\n').map(|i| i + 1).unwrap_or(0) + 1;
    (line, column)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bundled_scenes_parse_and_validate() {
        for b in BUNDLED {
            let s = SceneSpec::from_toml_str(b.toml, b.name).unwrap();
            assert_eq!(s.name, b.name);
            assert!(s.frame_count() > 10);
        }
    }

    #[test]
    fn parse_error_names_file_and_line() {
        let text = "name = \"x\"\n[geometry]\nradius_mm = \"big\"\n";
        match SceneSpec::from_toml_str(text, "bad.toml") {
            Err(SceneError::Parse { file, line, .. }) => {
                assert_eq!(file, "bad.toml");
                assert_eq!(line, 3);
            }
            other => panic!("unexpected {other:?}"),
        }
    }

    #[test]
    fn degenerate_centerline_is_rejected() {
        let text = BUNDLED[0]
            .toml
            .replace("[0.0, 0.0, 260.0]", "[0.0, 0.0, 0.5]");
        match SceneSpec::from_toml_str(&text, "x.toml") {
            Err(SceneError::Invalid { field, .. }) => {
                assert_eq!(field, "geometry.centerline.points[1]")
            }
            other => panic!("unexpected {other:?}"),
        }
    }

    #[test]
    fn invalid_field_is_named() {
        let good = BUNDLED[0].toml;
        let text = good.replace("fps = 30", "fps = -3");
        match SceneSpec::from_toml_str(&text, "x.toml") {
            Err(SceneError::Invalid { field, .. }) => assert_eq!(field, "camera.fps"),
            other => panic!("unexpected {other:?}"),
        }
    }

    fn hard() -> SceneSpec {
        let b = BUNDLED.iter().find(|b| b.name == "hard").unwrap();
        SceneSpec::from_toml_str(b.toml, "hard.toml").unwrap()
    }

    #[test]
    fn hard_has_graded_and_contraction_variants() {
        let h = hard();
        let names: Vec<&str> = h.deformation_variants.keys().map(|k| k.as_str()).collect();
        assert_eq!(names, ["contractions", "mild", "off", "severe"]);
        let amp = |v: &str| {
            let s = h.with_deformation_variant(v).unwrap();
            assert_eq!(s.name, format!("hard_{v}"));
            assert!(s.deformation_variants.is_empty());
            let d = s.deformation.unwrap();
            (d.amplitude_mm, d.speed_mm_s, d.contractions.len())
        };
        let base = h.deformation.as_ref().unwrap();
        assert_eq!(amp("off"), (0.0, 0.0, 0));
        let (a_mild, c_mild, _) = amp("mild");
        let (a_sev, c_sev, _) = amp("severe");
        assert!(a_mild < base.amplitude_mm && base.amplitude_mm < a_sev);
        assert!(c_mild < base.speed_mm_s && base.speed_mm_s < c_sev);
        assert_eq!(amp("contractions"), (0.0, 0.0, 5));
        // Everything but the deformation and the name is the bundled scene.
        let sev = h.with_deformation_variant("severe").unwrap();
        assert_eq!(sev.seed, h.seed);
        assert_eq!(
            toml::to_string(&sev.trajectory).unwrap(),
            toml::to_string(&h.trajectory).unwrap()
        );
    }

    #[test]
    fn unknown_variant_lists_the_known_ones() {
        match hard().with_deformation_variant("wild") {
            Err(SceneError::Invalid { field, message, .. }) => {
                assert_eq!(field, "deformation_variants");
                assert!(message.contains("'wild'") && message.contains("mild, off, severe"));
            }
            other => panic!("unexpected {other:?}"),
        }
        let easy = SceneSpec::from_toml_str(BUNDLED[0].toml, "e").unwrap();
        let e = easy
            .with_deformation_variant("off")
            .unwrap_err()
            .to_string();
        assert!(e.contains("defines none"), "{e}");
    }

    #[test]
    fn bad_deformation_fields_are_named() {
        let b = BUNDLED.iter().find(|b| b.name == "hard").unwrap().toml;
        let cases = [
            (
                b.replace(
                    "speed_mm_s = 12.5",
                    "speed_mm_s = 12.5\nwavelength_mm = 0.0",
                ),
                "",
            ),
            (
                b.replace(
                    "wavelength_mm = 70.0\nspeed_mm_s = 25.0",
                    "wavelength_mm = -1.0\nspeed_mm_s = 25.0",
                ),
                "deformation.wavelength_mm",
            ),
            (
                b.replacen(
                    "width_mm = 12.0, duration_s = 0.5",
                    "width_mm = 12.0, duration_s = -0.5",
                    1,
                ),
                "deformation_variants.contractions.contractions[0].duration_s",
            ),
            (
                b.replace(
                    "[deformation_variants.mild]",
                    "[deformation_variants.\"m ild\"]",
                ),
                "deformation_variants.m ild",
            ),
        ];
        for (text, want) in cases.iter().skip(1) {
            match SceneSpec::from_toml_str(text, "x.toml") {
                Err(SceneError::Invalid { field, file, .. }) => {
                    assert_eq!(&field, want);
                    assert_eq!(file, "x.toml");
                }
                other => panic!("{want}: unexpected {other:?}"),
            }
        }
        // A duplicate key is a parse error with its line.
        assert!(matches!(
            SceneSpec::from_toml_str(&cases[0].0, "x.toml"),
            Err(SceneError::Parse { .. })
        ));
    }
}
