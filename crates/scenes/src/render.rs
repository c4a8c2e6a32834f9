//! The renderer: per-pixel rays from the camera model (any COLMAP model: `unproject` gives the
//! ray), nearest hit on the wall mesh, co-located spot lights with inverse-square fall-off,
//! Lambertian + normalised Blinn-Phong reflection, then the sensor: vignetting, auto-exposure,
//! Poisson-Gaussian noise, clipping (highlights saturate), gamma, and black outside the image
//! circle. Motion blur averages sub-frames over the exposure; the ground truth is the
//! mid-exposure pose. Rows are rendered in parallel with rayon; every random draw is seeded by
//! (scene seed, frame, row), so output is identical for any thread count.

use std::borrow::Cow;
use std::f64::consts::PI;

use image::{GrayImage, RgbImage};
use nalgebra::{Vector2, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use endosfm_geometry::{Camera, Rigid3};

use crate::material::Material;
use crate::spec::SceneSpec;
use crate::trajectory::Trajectory;
use crate::tube::{Mesh, Tube};
use crate::SceneError;

/// A scene ready to render: geometry, material, trajectory and the (scaled) camera.
pub struct Scene {
    /// The scene definition.
    pub spec: SceneSpec,
    /// The wall geometry.
    pub tube: Tube,
    /// The tissue material.
    pub material: Material,
    /// The camera path.
    pub trajectory: Trajectory,
    /// The camera at render resolution.
    pub camera: Camera,
    /// Image-circle radius at render resolution (pixels), if masked.
    pub mask_radius: Option<f64>,
    static_mesh: Option<Mesh>,
    /// Unit bearing of every pixel centre (row-major), None where the model cannot unproject.
    rays: Vec<Option<Vector3<f64>>>,
    /// Angle subtended by one pixel at every pixel centre (radians).
    pixel_angle: Vec<f32>,
}

/// Everything rendered for one frame.
#[derive(Debug, Clone)]
pub struct Frame {
    /// Frame index.
    pub index: usize,
    /// Mid-exposure time (s).
    pub time: f64,
    /// Ground-truth pose at mid-exposure.
    pub cam_from_world: Rigid3,
    /// 8-bit sRGB-like image (gamma-encoded).
    pub image: RgbImage,
    /// z-depth (mm) at every pixel centre at mid-exposure; 0 where no surface is seen.
    pub depth: Vec<f32>,
    /// Arc length s (mm) of the surface seen at each pixel centre; NaN where none.
    pub surface_s: Vec<f32>,
    /// 255 where a specular highlight saturates the sensor (the specular term alone reaches half
    /// of full scale and some channel clips).
    pub specular: GrayImage,
    /// Exposure gain applied (after auto-exposure and flicker).
    pub exposure: f64,
}

/// The sequential state of a render (auto-exposure history).
pub struct Renderer<'a> {
    scene: &'a Scene,
    log_exposure: Option<f64>,
}

impl Scene {
    /// Prepares a scene; `scale` multiplies the scene's own `camera.scale`.
    pub fn new(spec: SceneSpec, scale: f64) -> Result<Scene, SceneError> {
        let full = spec.camera_full()?;
        let s = spec.camera.scale * scale;
        if !(s > 0.0 && s.is_finite()) {
            return Err(SceneError::Invalid {
                file: spec.name.clone(),
                field: "scale".into(),
                message: format!("{s} is not positive"),
            });
        }
        let w = ((full.width as f64 * s).round() as u64).max(1);
        let h = ((full.height as f64 * s).round() as u64).max(1);
        let sx = w as f64 / full.width as f64;
        let sy = h as f64 / full.height as f64;
        let camera = if w == full.width && h == full.height {
            full.clone()
        } else {
            full.rescaled(sx, sy, w, h)
        };
        let mask_radius = spec.camera.mask_radius_px.map(|r| r * sx);
        let tube = Tube::new(&spec.geometry, spec.deformation.clone(), spec.seed);
        let (curv, at) = tube.centerline.max_curvature();
        let rmax = tube.r0 * (1.0 + spec.geometry.radius_variation) * 1.3;
        if curv * rmax >= 0.8 {
            return Err(SceneError::Invalid {
                file: spec.name.clone(),
                field: "geometry.centerline".into(),
                message: format!("curvature {curv:.4}/mm at s = {at:.1} mm times radius {rmax:.1} mm is >= 0.8: the wall would fold over itself"),
            });
        }
        if tube.is_deforming() {
            let (ring, margin) = tube.smallest_clearance();
            if !(margin > 1.0) {
                return Err(SceneError::Invalid {
                    file: spec.name.clone(),
                    field: "deformation".into(),
                    message: format!(
                        "at s = {:.1} mm the wall's smallest radius minus the largest displacement there is {margin:.2} mm (need > 1 mm): the moving wall would cross the centerline",
                        ring as f64 * tube.centerline.step
                    ),
                });
            }
        }
        let material = Material::new(&spec.material, tube.r0, spec.seed);
        let trajectory = Trajectory::new(&spec.trajectory, spec.seed);
        let static_mesh = (!tube.is_deforming()).then(|| tube.mesh(0.0));
        let (wu, hu) = (w as usize, h as usize);
        let rays: Vec<Option<Vector3<f64>>> = (0..wu * hu)
            .into_par_iter()
            .map(|k| {
                let uv = Vector2::new((k % wu) as f64 + 0.5, (k / wu) as f64 + 0.5);
                camera.unproject(&uv).filter(|b| b.z > 1e-6)
            })
            .collect();
        let pixel_angle = (0..wu * hu)
            .into_par_iter()
            .map(|k| {
                let uv = Vector2::new((k % wu) as f64 + 1.0, (k / wu) as f64 + 0.5);
                match (rays[k], camera.unproject(&uv)) {
                    (Some(a), Some(b)) => a.dot(&b.normalize()).clamp(-1.0, 1.0).acos() as f32,
                    _ => (1.0 / camera.mean_focal_length()) as f32,
                }
            })
            .collect();
        Ok(Scene {
            spec,
            tube,
            material,
            trajectory,
            camera,
            mask_radius,
            static_mesh,
            rays,
            pixel_angle,
        })
    }

    /// Frames in the whole trajectory.
    pub fn frame_count(&self) -> usize {
        self.spec.frame_count()
    }

    /// Mid-exposure time of frame `k`.
    pub fn frame_time(&self, k: usize) -> f64 {
        k as f64 / self.spec.camera.fps
    }

    /// Ground-truth pose (cam_from_world) at time `t`.
    pub fn pose(&self, t: f64) -> Rigid3 {
        self.trajectory.pose(&self.tube, t)
    }

    /// The wall mesh at time `t` (shared when the scene does not deform).
    pub fn mesh_at(&self, t: f64) -> Cow<'_, Mesh> {
        match &self.static_mesh {
            Some(m) => Cow::Borrowed(m),
            None => Cow::Owned(self.tube.mesh(t)),
        }
    }

    /// Whether pixel centre (x, y) lies inside the image circle.
    pub fn in_mask(&self, u: f64, v: f64) -> bool {
        match self.mask_radius {
            None => true,
            Some(r) => {
                let (cx, cy) = self.camera.principal_point();
                (u - cx).powi(2) + (v - cy).powi(2) <= r * r
            }
        }
    }

    /// Radiance (linear RGB) and its specular part for a world ray; also the hit distance.
    fn shade(
        &self,
        mesh: &Mesh,
        pose_wc: &(nalgebra::UnitQuaternion<f64>, Vector3<f64>),
        dir: &Vector3<f64>,
        footprint_angle: f64,
    ) -> Option<([f64; 3], f64, f64, f64)> {
        let (rot_wc, center) = pose_wc;
        let hit = mesh.intersect(center, dir, 1e-6)?;
        let p = center + dir * hit.t;
        let cos_view = (-hit.normal.dot(dir)).abs().max(0.2);
        let footprint = hit.t * footprint_angle / cos_view;
        let surf = self.material.sample(hit.s, hit.theta, footprint);
        // Bump-mapped shading normal: tangent along the centerline and around.
        let n0 = hit.normal;
        let t_s = self.tube.centerline.frame(hit.s).tangent;
        let tu = (t_s - n0 * t_s.dot(&n0)).normalize();
        let tv = n0.cross(&tu);
        let n = (n0 - tu * surf.bump_du - tv * surf.bump_dv).normalize();
        let axis = rot_wc * Vector3::z();
        let view = -dir;
        let ks = self.material.specular();
        let shin = self.material.shininess();
        let mut diffuse = 0.0;
        let mut spec = 0.0;
        for light in &self.spec.lights {
            let lp = center + rot_wc * Vector3::from(light.offset_mm);
            let lvec = p - lp;
            let d2 = lvec.norm_squared();
            let l = lvec / d2.sqrt();
            let cos_in = -n.dot(&l);
            if cos_in <= 0.0 || hit.face_normal.dot(&l) >= 0.0 {
                continue;
            }
            let e = light.intensity * (-light.mu * (1.0 - axis.dot(&l))).exp() / d2 * cos_in;
            diffuse += e;
            let h = (view - l).normalize();
            let nh = n.dot(&h);
            // nh^N underflows far from the mirror direction; skip the pow there.
            if nh > 0.8 {
                spec += e * ks * (shin + 8.0) / (8.0 * PI) * nh.powf(shin);
            }
        }
        let rgb = [
            diffuse * surf.albedo[0] / PI + spec,
            diffuse * surf.albedo[1] / PI + spec,
            diffuse * surf.albedo[2] / PI + spec,
        ];
        Some((rgb, spec, hit.t, hit.s))
    }
}

fn r2(k: usize) -> (f64, f64) {
    // R2 low-discrepancy sequence for sub-pixel jitter.
    let g = 1.324_717_957_244_746;
    (
        ((k as f64 + 0.5) / g).fract(),
        ((k as f64 + 0.5) / (g * g)).fract(),
    )
}

fn normal_sample(rng: &mut ChaCha8Rng) -> f64 {
    // Box-Muller.
    let u1: f64 = rng.random::<f64>().max(1e-300);
    let u2: f64 = rng.random();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

fn poisson(rng: &mut ChaCha8Rng, lambda: f64) -> f64 {
    if lambda <= 0.0 {
        return 0.0;
    }
    if lambda > 40.0 {
        // Normal approximation; exact enough well above 40 photons.
        return (lambda + lambda.sqrt() * normal_sample(rng))
            .max(0.0)
            .round();
    }
    let l = (-lambda).exp();
    let mut k = 0.0;
    let mut p = 1.0;
    loop {
        p *= rng.random::<f64>();
        if p <= l {
            return k;
        }
        k += 1.0;
    }
}

impl<'a> Renderer<'a> {
    /// A renderer of `scene` with no exposure history yet.
    pub fn new(scene: &'a Scene) -> Renderer<'a> {
        Renderer {
            scene,
            log_exposure: None,
        }
    }

    /// Renders frame `k`. Frames must be rendered in order for the auto-exposure history to match
    /// a full render (rendering a prefix gives the same bytes as the full run's first frames).
    pub fn render(&mut self, k: usize) -> Frame {
        let sc = self.scene;
        let t_mid = sc.frame_time(k);
        let sensor = &sc.spec.sensor;
        let m = sensor.blur_subframes.max(1);
        let times: Vec<f64> = (0..m)
            .map(|i| t_mid + sensor.exposure_s * ((i as f64 + 0.5) / m as f64 - 0.5))
            .collect();
        let pose_mid = sc.pose(t_mid);
        let mid_mesh = sc.mesh_at(t_mid);
        let (w, h) = (sc.camera.width as usize, sc.camera.height as usize);
        let mut depth = vec![0f32; w * h];
        let mut surface_s = vec![f32::NAN; w * h];
        // With one sub-frame the radiance pass traces exactly these rays and fills depth itself.
        if m > 1 {
            ground_truth_pass(sc, &mid_mesh, &pose_mid, &mut depth, &mut surface_s);
        }
        let mut radiance = radiance_pass(sc, &times, t_mid, &mid_mesh, &mut depth, &mut surface_s);
        vignette(sc, &mut radiance);
        let log_e = self.auto_exposure(&radiance, &depth);
        let mut frame_rng = ChaCha8Rng::seed_from_u64(
            sc.spec.seed ^ (k as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15) ^ 0xf11c,
        );
        let flicker = if sensor.flicker > 0.0 {
            (sensor.flicker * normal_sample(&mut frame_rng)).exp()
        } else {
            1.0
        };
        let exposure = log_e.exp() * flicker;
        let (image, specular) = sensor_readout(sc, k, exposure, &radiance);
        Frame {
            index: k,
            time: t_mid,
            cam_from_world: pose_mid,
            image,
            depth,
            surface_s,
            specular,
            exposure,
        }
    }

    /// Auto-exposure on the in-circle percentile of the brightest channel, smoothed in log space
    /// over the frames rendered so far; returns this frame's log exposure.
    fn auto_exposure(&mut self, radiance: &[[f32; 4]], depth: &[f32]) -> f64 {
        let sensor = &self.scene.spec.sensor;
        let mut lum: Vec<f32> = radiance
            .iter()
            .enumerate()
            .filter(|(idx, _)| depth[*idx] > 0.0)
            // The brightest channel, so that the percentile is what clips.
            .map(|(_, p)| p[0].max(p[1]).max(p[2]))
            .collect();
        let log_target = if lum.is_empty() {
            self.log_exposure.unwrap_or(0.0)
        } else {
            let q = ((lum.len() - 1) as f64 * sensor.ae_percentile).round() as usize;
            let (_, v, _) = lum.select_nth_unstable_by(q, |a, b| a.total_cmp(b));
            let v = (*v as f64).max(1e-12);
            (sensor.ae_target / v).ln()
        };
        let log_e = match self.log_exposure {
            None => log_target,
            Some(prev) => prev + sensor.ae_smoothing * (log_target - prev),
        };
        self.log_exposure = Some(log_e);
        log_e
    }
}

/// Ground truth: depth and arc length at the pixel centres at mid-exposure.
fn ground_truth_pass(
    sc: &Scene,
    mid_mesh: &Mesh,
    pose_mid: &Rigid3,
    depth: &mut [f32],
    surface_s: &mut [f32],
) {
    let w = sc.camera.width as usize;
    let gt_wc = (pose_mid.rotation.inverse(), pose_mid.center());
    depth
        .par_chunks_mut(w)
        .zip(surface_s.par_chunks_mut(w))
        .enumerate()
        .for_each(|(y, (drow, srow))| {
            for x in 0..w {
                let idx = y * w + x;
                if !sc.in_mask(x as f64 + 0.5, y as f64 + 0.5) {
                    continue;
                }
                let Some(b) = sc.rays[idx] else { continue };
                let dir = gt_wc.0 * b;
                if let Some(hit) = mid_mesh.intersect(&gt_wc.1, &dir, 1e-6) {
                    drow[x] = (hit.t * b.z) as f32;
                    srow[x] = hit.s as f32;
                }
            }
        });
}

/// Radiance (r, g, b, specular per pixel): the average of the sub-frames at `times`, jittered
/// within the pixel for anti-aliasing. With one sub-frame its rays are the pixel centres and it
/// fills `depth` and `surface_s` too.
fn radiance_pass(
    sc: &Scene,
    times: &[f64],
    t_mid: f64,
    mid_mesh: &Mesh,
    depth: &mut [f32],
    surface_s: &mut [f32],
) -> Vec<[f32; 4]> {
    let cam = &sc.camera;
    let (w, h) = (cam.width as usize, cam.height as usize);
    let m = times.len();
    let mut radiance = vec![[0f32; 4]; w * h];
    for (i, &ti) in times.iter().enumerate() {
        let pose = sc.pose(ti);
        let wc = (pose.rotation.inverse(), pose.center());
        let mesh = if sc.tube.is_deforming() && (ti - t_mid).abs() > 0.0 {
            sc.mesh_at(ti)
        } else {
            Cow::Borrowed(mid_mesh)
        };
        let (jx, jy) = if m == 1 { (0.5, 0.5) } else { r2(i) };
        let weight = 1.0 / m as f32;
        radiance
            .par_chunks_mut(w)
            .zip(depth.par_chunks_mut(w))
            .zip(surface_s.par_chunks_mut(w))
            .enumerate()
            .for_each(|(y, ((row, drow), srow))| {
                for (x, px) in row.iter_mut().enumerate() {
                    let idx = y * w + x;
                    if !sc.in_mask(x as f64 + 0.5, y as f64 + 0.5) {
                        continue;
                    }
                    let b = if m == 1 {
                        sc.rays[idx]
                    } else {
                        cam.unproject(&Vector2::new(x as f64 + jx, y as f64 + jy))
                            .filter(|b| b.z > 1e-6)
                    };
                    let Some(b) = b else { continue };
                    let dir = wc.0 * b;
                    if let Some((rgb, spec, t_hit, s_hit)) =
                        sc.shade(&mesh, &wc, &dir, sc.pixel_angle[idx] as f64)
                    {
                        if m == 1 {
                            drow[x] = (t_hit * b.z) as f32;
                            srow[x] = s_hit as f32;
                        }
                        px[0] += rgb[0] as f32 * weight;
                        px[1] += rgb[1] as f32 * weight;
                        px[2] += rgb[2] as f32 * weight;
                        px[3] += spec as f32 * weight;
                    }
                }
            });
    }
    radiance
}

/// Vignetting: radiance scaled by cos^k of the ray's angle to the optical axis.
fn vignette(sc: &Scene, radiance: &mut [[f32; 4]]) {
    let k_v = sc.spec.sensor.vignetting_k;
    radiance.par_iter_mut().enumerate().for_each(|(idx, px)| {
        if let Some(b) = sc.rays[idx] {
            let v = b.z.max(0.0).powf(k_v) as f32;
            for c in px.iter_mut() {
                *c *= v;
            }
        }
    });
}

/// The sensor: Poisson-Gaussian noise, clip, gamma, 8 bits; and the saturated highlights.
fn sensor_readout(
    sc: &Scene,
    k: usize,
    exposure: f64,
    radiance: &[[f32; 4]],
) -> (RgbImage, GrayImage) {
    let sensor = &sc.spec.sensor;
    let (w, h) = (sc.camera.width as usize, sc.camera.height as usize);
    let mut image = RgbImage::new(w as u32, h as u32);
    let mut specular = GrayImage::new(w as u32, h as u32);
    let gain = sensor.shot_gain;
    let read = sensor.read_noise;
    let inv_gamma = 1.0 / sensor.gamma;
    let seed = sc.spec.seed;
    image
        .par_chunks_mut(3 * w)
        .zip(specular.par_chunks_mut(w))
        .enumerate()
        .for_each(|(y, (irow, srow))| {
            let mut rng = ChaCha8Rng::seed_from_u64(
                seed ^ ((k as u64) << 32) ^ (y as u64).wrapping_mul(0x2545_f491_4f6c_dd1d),
            );
            for x in 0..w {
                let idx = y * w + x;
                if !sc.in_mask(x as f64 + 0.5, y as f64 + 0.5) {
                    continue;
                }
                let px = radiance[idx];
                let mut sat = false;
                for c in 0..3 {
                    let mut v = exposure * px[c] as f64;
                    sat |= v >= 1.0;
                    if gain > 0.0 {
                        v = poisson(&mut rng, v.min(4.0) * gain) / gain;
                    }
                    if read > 0.0 {
                        v += read * normal_sample(&mut rng);
                    }
                    let enc = v.clamp(0.0, 1.0).powf(inv_gamma);
                    irow[3 * x + c] = (enc * 255.0 + 0.5) as u8;
                }
                // A highlight: the specular reflection alone reaches half of full scale and
                // the pixel clips (these are the pixels E-SuperPoint-style masks target).
                if sat && exposure * px[3] as f64 >= 0.5 {
                    srow[x] = 255;
                }
            }
        });
    (image, specular)
}
