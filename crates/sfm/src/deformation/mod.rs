//! Deformation-aware refinement of a finished rigid model (issue #23, docs/DEFORMATION.md).
//!
//! A colon's wall moves (peristalsis, contractions); a rigid bundle adjustment reads that motion
//! as camera motion and drifts. Here the points of a model may move over time under a generic,
//! low-dimensional field that is smooth in space and time ([`DisplacementField`]): nodes sampled
//! on the reconstructed surface, each displaced along its normal by a cubic B-spline in time, a
//! point following its nearest nodes. Poses, rest points and the field are refined together with
//! priors that keep the wall still unless the data disagree (the field's size, its second
//! differences in time and its differences between neighbouring nodes). Nothing of a renderer's
//! wave form is in the model.
//!
//! [`refine_with_deformation`] chooses by held-out error: every fifth observation of the points
//! seen at least three times is left out, the rigid and the deforming model are fitted to the
//! rest, and the deforming one is kept only when it predicts the left-out observations better by
//! a margin ([`DeformationOptions::min_held_out_gain`]). The kept model is refitted on every
//! observation. A rigid scene keeps its input model unchanged.

mod field;
mod solve;

pub use field::{DisplacementField, Node};

use endosfm_colmap::Reconstruction;
use endosfm_geometry::{Camera, Rigid3};
use field::{bind, normal_at, num_control, sample_nodes, Binding};
use nalgebra::Vector3;
use serde::Serialize;
use solve::{Obs, Problem};
use std::collections::{BTreeMap, HashMap};

/// Whether the refinement runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum DeformationMode {
    /// Fit both models, keep the deforming one when it predicts held-out observations better.
    #[default]
    Auto,
    /// Never: the rigid model is returned unchanged.
    Off,
    /// Always keep the deforming model.
    On,
}

impl std::str::FromStr for DeformationMode {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "auto" => Ok(Self::Auto),
            "off" => Ok(Self::Off),
            "on" => Ok(Self::On),
            _ => Err(format!("unknown deformation mode {s:?} (auto, off or on)")),
        }
    }
}

/// Options of [`refine_with_deformation`].
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct DeformationOptions {
    /// Whether to run and how to choose.
    pub mode: DeformationMode,
    /// Spacing of the spline knots in seconds.
    pub knot_spacing_s: f64,
    /// Node spacing as a multiple of the median depth of the observations.
    pub node_spacing_depths: f64,
    /// Most nodes.
    pub max_nodes: usize,
    /// Weight of the prior on the displacement's size (per knot, in pixels of image motion).
    pub rigidity_weight: f64,
    /// Weight of the prior on second differences in time.
    pub temporal_weight: f64,
    /// Weight of the prior on differences between neighbouring nodes.
    pub spatial_weight: f64,
    /// Weight of the prior on the camera path's second differences (pixels of image motion at
    /// the median depth), in the deforming fit: an endoscope moves smoothly at video rate, a
    /// wall's oscillation should not become the camera's.
    pub camera_smoothness_weight: f64,
    /// Huber threshold on reprojection errors (pixels).
    pub huber_px: f64,
    /// Most Levenberg-Marquardt iterations per fit.
    pub max_iterations: usize,
    /// Every n-th observation is held out for the choice (`auto`).
    pub held_out_every: usize,
    /// Relative drop of the held-out cost the deforming model must reach to be kept (`auto`).
    pub min_held_out_gain: f64,
    /// Largest reduced system (free pose parameters plus controls) solved densely.
    pub max_unknowns: usize,
}

impl Default for DeformationOptions {
    fn default() -> Self {
        DeformationOptions {
            mode: DeformationMode::Auto,
            knot_spacing_s: 0.25,
            node_spacing_depths: 1.0,
            max_nodes: 200,
            rigidity_weight: 0.01,
            temporal_weight: 0.1,
            spatial_weight: 0.1,
            camera_smoothness_weight: 0.0,
            huber_px: 1.5,
            max_iterations: 60,
            held_out_every: 5,
            min_held_out_gain: 0.03,
            max_unknowns: 4000,
        }
    }
}

/// What [`refine_with_deformation`] did.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct DeformationFit {
    /// Whether the deforming model was kept (and written into the model).
    pub deforming: bool,
    /// Why, in words.
    pub reason: String,
    /// Nodes of the field.
    pub num_nodes: usize,
    /// Spline knots per node.
    pub num_knots: usize,
    /// Held-out robust cost per observation of the rigid fit (pixels²).
    pub held_out_rigid: f64,
    /// Held-out robust cost per observation of the deforming fit (pixels²).
    pub held_out_deforming: f64,
    /// Held-out observations.
    pub num_held_out: usize,
    /// Mean reprojection error of the returned model (pixels).
    pub mean_reprojection_error_px: f64,
    /// Largest node displacement over the model's images (model units).
    pub max_displacement: f64,
    /// Median depth of the observations (model units): the field's length scale.
    pub median_depth: f64,
    /// The field (kept or not, for inspection); `None` when no fit ran.
    pub field: Option<DisplacementField>,
    /// Time of every registered image (seconds), by image id.
    pub times: BTreeMap<u32, f64>,
}

/// Why a refinement could not run.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum DeformationError {
    /// An image of the model has no time.
    #[error("image {0} of the model has no time stamp")]
    MissingTime(u32),
    /// A camera of the model is missing or unsupported.
    #[error("camera {0} of the model is missing")]
    MissingCamera(u32),
}

struct Collected {
    image_ids: Vec<u32>,
    point_ids: Vec<u64>,
    points: Vec<Vector3<f64>>,
    tracks: Vec<Vec<Obs>>,
    median_depth: f64,
    mean_focal: f64,
    centers: Vec<Vector3<f64>>,
}

/// The registered images in time order and the points seen by at least two of them.
fn collect(
    rec: &Reconstruction,
    times: &BTreeMap<u32, f64>,
) -> Result<Collected, DeformationError> {
    let mut image_ids = rec.registered_image_ids();
    for id in &image_ids {
        if !times.contains_key(id) {
            return Err(DeformationError::MissingTime(*id));
        }
        let cam = rec.images()[id].camera_id;
        if !rec.cameras.contains_key(&cam) {
            return Err(DeformationError::MissingCamera(cam));
        }
    }
    image_ids.sort_by(|a, b| times[a].total_cmp(&times[b]).then(a.cmp(b)));
    let slot: HashMap<u32, u32> = image_ids
        .iter()
        .enumerate()
        .map(|(i, &id)| (id, i as u32))
        .collect();
    let mut out = Collected {
        image_ids,
        point_ids: Vec::new(),
        points: Vec::new(),
        tracks: Vec::new(),
        median_depth: 1.0,
        mean_focal: 1.0,
        centers: Vec::new(),
    };
    let mut depths = Vec::new();
    for (&pid, p) in rec.points3d() {
        let track: Vec<Obs> = p
            .track
            .iter()
            .filter_map(|e| {
                let image = *slot.get(&e.image_id)?;
                let im = &rec.images()[&e.image_id];
                let uv = im.points2d.get(e.point2d_idx as usize)?.xy;
                Some(Obs { image, uv })
            })
            .collect();
        if track.len() < 2 {
            continue;
        }
        for o in &track {
            let pose = rec.images()[&out.image_ids[o.image as usize]]
                .cam_from_world
                .expect("registered");
            depths.push(pose.transform_point(&p.xyz).z);
        }
        out.point_ids.push(pid);
        out.points.push(p.xyz);
        out.tracks.push(track);
    }
    if !depths.is_empty() {
        depths.sort_by(f64::total_cmp);
        out.median_depth = depths[depths.len() / 2].abs().max(1e-9);
    }
    let focals: Vec<f64> = out
        .image_ids
        .iter()
        .map(|id| rec.cameras[&rec.images()[id].camera_id].mean_focal_length())
        .collect();
    out.mean_focal = focals.iter().sum::<f64>() / focals.len().max(1) as f64;
    out.centers = out
        .image_ids
        .iter()
        .map(|id| {
            rec.images()[id]
                .cam_from_world
                .expect("registered")
                .center()
        })
        .collect();
    Ok(out)
}

struct FieldSetup {
    normals: Vec<Vector3<f64>>,
    positions: Vec<Vector3<f64>>,
    bindings: Vec<Binding>,
    sigma: f64,
    prior_rows: Vec<Vec<(usize, f64)>>,
}

/// Nodes, normals, the points' bindings and the priors' rows.
fn setup_field(c: &Collected, opts: &DeformationOptions, num_knots: usize) -> FieldSetup {
    let spacing = opts.node_spacing_depths * c.median_depth;
    let chosen = sample_nodes(&c.points, spacing, opts.max_nodes);
    let mut positions = Vec::new();
    let mut normals = Vec::new();
    for &i in &chosen {
        let viewer = c.tracks[i]
            .iter()
            .map(|o| c.centers[o.image as usize])
            .sum::<Vector3<f64>>()
            / c.tracks[i].len() as f64;
        if let Some(n) = normal_at(&c.points[i], &c.points, spacing, &viewer) {
            positions.push(c.points[i]);
            normals.push(n);
        }
    }
    let sigma = 0.6 * spacing;
    let bindings = c
        .points
        .iter()
        .map(|x| bind(x, &positions, sigma))
        .collect();
    // Priors in pixels of image motion: a displacement of one model unit at the median depth
    // moves a point by about focal / depth pixels.
    let px = c.mean_focal / c.median_depth;
    let mut rows = Vec::new();
    let m = num_knots;
    for n in 0..positions.len() {
        for k in 0..m {
            rows.push(vec![(n * m + k, opts.rigidity_weight * px)]);
        }
        for k in 1..m.saturating_sub(1) {
            let a = opts.temporal_weight * px;
            rows.push(vec![
                (n * m + k - 1, a),
                (n * m + k, -2.0 * a),
                (n * m + k + 1, a),
            ]);
        }
    }
    for n in 0..positions.len() {
        for o in (n + 1)..positions.len() {
            let d = (positions[n] - positions[o]).norm();
            let align = normals[n].dot(&normals[o]);
            if d <= 2.0 * spacing && align > 0.0 {
                let a = opts.spatial_weight * px * align;
                for k in 0..m {
                    rows.push(vec![(n * m + k, a), (o * m + k, -a)]);
                }
            }
        }
    }
    FieldSetup {
        normals,
        positions,
        bindings,
        sigma,
        prior_rows: rows,
    }
}

/// Splits the tracks into training and held-out observations: every `every`-th observation
/// (counted over all tracks) of a point seen at least three times, keeping two per point.
fn split_tracks(tracks: &[Vec<Obs>], every: usize) -> (Vec<Vec<Obs>>, Vec<Vec<Obs>>) {
    let mut count = 0usize;
    let mut train = Vec::with_capacity(tracks.len());
    let mut held = Vec::with_capacity(tracks.len());
    for t in tracks {
        let mut tr = Vec::new();
        let mut ho = Vec::new();
        for (j, o) in t.iter().enumerate() {
            count += 1;
            let left = t.len() - j - 1;
            if every > 0 && count % every == 0 && tr.len() + left >= 2 {
                ho.push(*o);
            } else {
                tr.push(*o);
            }
        }
        train.push(tr);
        held.push(ho);
    }
    (train, held)
}

/// Refines `rec` with a deforming wall when that predicts the data better (or as `opts.mode`
/// forces). `times` gives every registered image's time in seconds. On return `rec` holds the
/// refined poses and the points at rest (the field's zero); the field itself is in the result.
pub fn refine_with_deformation(
    rec: &mut Reconstruction,
    times: &BTreeMap<u32, f64>,
    opts: &DeformationOptions,
) -> Result<DeformationFit, DeformationError> {
    let c = collect(rec, times)?;
    let image_times: Vec<f64> = c.image_ids.iter().map(|id| times[id]).collect();
    let mut fit = DeformationFit {
        deforming: false,
        reason: String::new(),
        num_nodes: 0,
        num_knots: 0,
        held_out_rigid: 0.0,
        held_out_deforming: 0.0,
        num_held_out: 0,
        mean_reprojection_error_px: rec.mean_reprojection_error(),
        max_displacement: 0.0,
        median_depth: c.median_depth,
        field: None,
        times: c.image_ids.iter().map(|&id| (id, times[&id])).collect(),
    };
    if opts.mode == DeformationMode::Off {
        fit.reason = "off".into();
        return Ok(fit);
    }
    if c.image_ids.len() < 3 || c.points.is_empty() {
        fit.reason = format!("{} images: too few to fit a deformation", c.image_ids.len());
        return Ok(fit);
    }
    let t_min = image_times[0];
    let t_max = *image_times.last().expect("images");
    let m = num_control(t_min, t_max, opts.knot_spacing_s);
    let f = setup_field(&c, opts, m);
    fit.num_nodes = f.positions.len();
    fit.num_knots = m;
    let unknowns = 6 * (c.image_ids.len() - 1) + f.positions.len() * m;
    if unknowns > opts.max_unknowns {
        fit.reason = format!(
            "{unknowns} unknowns ({} images, {} nodes x {m} knots) exceed the dense limit {}: kept rigid",
            c.image_ids.len(),
            f.positions.len(),
            opts.max_unknowns
        );
        return Ok(fit);
    }
    let owned: Vec<_> = c
        .image_ids
        .iter()
        .map(|id| rec.cameras[&rec.images()[id].camera_id].clone())
        .collect();
    let setup = ProblemSetup {
        c: &c,
        f: &f,
        cameras: owned.iter().collect(),
        poses: c
            .image_ids
            .iter()
            .map(|id| rec.images()[id].cam_from_world.expect("registered"))
            .collect(),
        image_times,
        num_knots: m,
        t_min,
        opts,
    };
    let (deform, keep) = compare_on_held_out(&setup, &mut fit);
    if !keep {
        fit.field = Some(setup.field(&deform));
        return Ok(fit);
    }
    let full = solve_deforming(&setup, &deform);
    for (i, id) in c.image_ids.iter().enumerate() {
        *rec.image_pose_mut(*id).expect("registered image") = Some(full.poses[i]);
    }
    for (p, pid) in c.point_ids.iter().enumerate() {
        *rec.point3d_xyz_mut(*pid).expect("point") = full.points[p];
    }
    let field = setup.field(&full);
    fit.max_displacement = field.max_displacement(&setup.image_times);
    fit.deforming = true;
    fit.mean_reprojection_error_px = mean_error(&full);
    fit.field = Some(field);
    Ok(fit)
}

/// What the rigid and the deforming problems of one model are built from.
struct ProblemSetup<'a> {
    c: &'a Collected,
    f: &'a FieldSetup,
    cameras: Vec<&'a Camera>,
    /// The input model's poses, where every fit starts.
    poses: Vec<Rigid3>,
    image_times: Vec<f64>,
    num_knots: usize,
    t_min: f64,
    opts: &'a DeformationOptions,
}

impl<'a> ProblemSetup<'a> {
    /// The problem on `tracks` from the input model, with the field (at zero) when `deforming`.
    fn problem(&self, tracks: Vec<Vec<Obs>>, deforming: bool) -> Problem<'a> {
        let (c, f, opts, m) = (self.c, self.f, self.opts, self.num_knots);
        Problem {
            cameras: self.cameras.clone(),
            poses: self.poses.clone(),
            times: self.image_times.clone(),
            points: c.points.clone(),
            tracks,
            bindings: if deforming {
                f.bindings.clone()
            } else {
                Vec::new()
            },
            normals: if deforming {
                f.normals.clone()
            } else {
                Vec::new()
            },
            control: if deforming {
                vec![0.0; f.positions.len() * m]
            } else {
                Vec::new()
            },
            num_control: m,
            t0: self.t_min,
            knot_spacing: opts.knot_spacing_s,
            prior_rows: if deforming {
                f.prior_rows.clone()
            } else {
                Vec::new()
            },
            camera_smoothness: if deforming {
                opts.camera_smoothness_weight * c.mean_focal / c.median_depth
            } else {
                0.0
            },
            huber_px: opts.huber_px,
            fixed_image: 0,
        }
    }

    /// The displacement field of a solved deforming problem.
    fn field(&self, p: &Problem) -> DisplacementField {
        let (f, m) = (self.f, self.num_knots);
        DisplacementField {
            nodes: (0..f.positions.len())
                .map(|i| Node {
                    position: f.positions[i].into(),
                    normal: f.normals[i].into(),
                    control: p.control[i * m..(i + 1) * m].to_vec(),
                })
                .collect(),
            sigma: f.sigma,
            t0: self.t_min,
            knot_spacing: self.opts.knot_spacing_s,
        }
    }
}

/// Fits the rigid and the deforming problem on the training observations, both from the input
/// model, and compares their costs on the held-out ones (into `fit`). Returns the deforming fit
/// and whether it is kept.
fn compare_on_held_out<'a>(
    setup: &ProblemSetup<'a>,
    fit: &mut DeformationFit,
) -> (Problem<'a>, bool) {
    let opts = setup.opts;
    let (train, held) = split_tracks(&setup.c.tracks, opts.held_out_every);
    let mut rigid = setup.problem(train.clone(), false);
    let rr = rigid.solve(opts.max_iterations);
    let mut deform = setup.problem(train, true);
    let dr = deform.solve(opts.max_iterations);
    let (hr, n) = rigid.held_out_cost(&held);
    let (hd, _) = deform.held_out_cost(&held);
    fit.num_held_out = n;
    fit.held_out_rigid = hr / n.max(1) as f64;
    fit.held_out_deforming = hd / n.max(1) as f64;
    tracing::info!(
        initial_cost = rr.initial_cost,
        rigid_cost = rr.final_cost,
        deforming_cost = dr.final_cost,
        held_out_rigid = fit.held_out_rigid,
        held_out_deforming = fit.held_out_deforming,
        nodes = fit.num_nodes,
        knots = setup.num_knots,
        "deformation: fitted"
    );
    let gain = 1.0 - fit.held_out_deforming / fit.held_out_rigid.max(1e-300);
    let keep = match opts.mode {
        DeformationMode::On => true,
        _ => n > 0 && gain >= opts.min_held_out_gain,
    };
    fit.reason = format!(
        "held-out cost {:.4} rigid, {:.4} deforming ({:+.1} %), {n} observations: {}",
        fit.held_out_rigid,
        fit.held_out_deforming,
        -100.0 * gain,
        if keep { "deforming kept" } else { "rigid kept" }
    );
    (deform, keep)
}

/// The deforming problem on every observation, started from the training fit `deform`.
fn solve_deforming<'a>(setup: &ProblemSetup<'a>, deform: &Problem) -> Problem<'a> {
    let mut full = setup.problem(setup.c.tracks.clone(), true);
    full.poses = deform.poses.clone();
    full.points = deform.points.clone();
    full.control = deform.control.clone();
    full.solve(setup.opts.max_iterations);
    full
}

fn mean_error(p: &Problem) -> f64 {
    let errors: Vec<f64> = (0..p.tracks.len())
        .flat_map(|i| {
            p.tracks[i]
                .iter()
                .filter_map(move |o| p.reprojection_error(i, o))
        })
        .collect();
    errors.iter().sum::<f64>() / errors.len().max(1) as f64
}

#[cfg(test)]
mod tests {
    use super::*;
    use endosfm_colmap::{Image, Point2D, TrackElement};
    use endosfm_geometry::{Camera, CameraModelId, Rigid3};
    use nalgebra::UnitQuaternion;

    /// A wall (plane z = 10 seen from z = 0) filmed by 24 frames at 30 fps moving sideways;
    /// with `amplitude` > 0 a bump of the wall breathes along z (a Gaussian in space, a sine in
    /// time: not the field's own basis). Observations are exact plus a fixed ±`noise` px pattern.
    fn wall(amplitude: f64, noise: f64) -> (Reconstruction, BTreeMap<u32, f64>) {
        let cam = Camera::new(
            CameraModelId::Pinhole,
            200,
            200,
            vec![200.0, 200.0, 100.0, 100.0],
        )
        .unwrap();
        let mut rec = Reconstruction::new();
        rec.add_camera(1, cam.clone());
        let points: Vec<Vector3<f64>> = (0..26 * 26)
            .map(|i| {
                Vector3::new(
                    -6.5 + 0.5 * (i % 26) as f64,
                    -6.5 + 0.5 * (i / 26) as f64,
                    10.0,
                )
            })
            .collect();
        let moved = |x: &Vector3<f64>, t: f64| {
            let bump = (-((x.x - 1.0).powi(2) + x.y.powi(2)) / 8.0).exp();
            x + Vector3::new(
                0.0,
                0.0,
                amplitude * bump * (2.0 * std::f64::consts::PI * t / 1.6).sin(),
            )
        };
        let mut times = BTreeMap::new();
        let mut obs: Vec<Vec<TrackElement>> = vec![Vec::new(); points.len()];
        for f in 0..24u32 {
            let t = f as f64 / 30.0;
            let centre = Vector3::new(-1.5 + 0.125 * f as f64, 0.1 * (f as f64 * 0.3).sin(), 0.0);
            let rot = UnitQuaternion::from_euler_angles(0.01 * f as f64, -0.02, 0.005 * f as f64);
            let pose = Rigid3::new(rot, -(rot * centre));
            let mut pts2d = Vec::new();
            for (p, x) in points.iter().enumerate() {
                if let Some(uv) = cam.project(&pose.transform_point(&moved(x, t))) {
                    if uv.x > 0.0 && uv.x < 200.0 && uv.y > 0.0 && uv.y < 200.0 {
                        let k = (p + f as usize) % 4;
                        let e = noise * [1.0, -1.0, 0.5, -0.5][k];
                        obs[p].push(TrackElement {
                            image_id: f + 1,
                            point2d_idx: pts2d.len() as u32,
                        });
                        pts2d.push(Point2D::new(uv.x + e, uv.y - e));
                    }
                }
            }
            rec.add_image(Image::new(f + 1, 1, format!("frame_{f:06}.png"), pts2d))
                .unwrap();
            rec.register_image(f + 1, pose).unwrap();
            times.insert(f + 1, t);
        }
        for (p, track) in obs.into_iter().enumerate() {
            if track.len() >= 2 {
                rec.add_point3d(points[p], [128; 3], track).unwrap();
            }
        }
        rec.update_point_errors();
        (rec, times)
    }

    #[test]
    fn a_breathing_wall_is_explained_by_the_field_and_kept() {
        let (mut rec, times) = wall(1.0, 0.0);
        let before = rec.clone();
        let opts = DeformationOptions {
            node_spacing_depths: 0.3,
            ..DeformationOptions::default()
        };
        let fit = refine_with_deformation(&mut rec, &times, &opts).unwrap();
        assert!(fit.deforming, "{}", fit.reason);
        assert!(fit.num_nodes >= 10, "{} nodes", fit.num_nodes);
        assert!(
            fit.held_out_deforming < 0.25 * fit.held_out_rigid,
            "held-out rigid {} deforming {}",
            fit.held_out_rigid,
            fit.held_out_deforming
        );
        assert!(
            fit.mean_reprojection_error_px < 0.25 * before.mean_reprojection_error(),
            "{} px after, {} px before",
            fit.mean_reprojection_error_px,
            before.mean_reprojection_error()
        );
        // Not asserted: the field's amplitude. The bump's centre moves by 1.0 along the normal
        // over the clip, the fitted field's by about 0.17; the poses take the rest (the
        // camera-deformation ambiguity of docs/DEFORMATION.md, measured there on `hard`).
        let field = fit.field.unwrap();
        assert!(
            field.nodes.iter().all(|n| (n.normal[2] + 1.0).abs() < 0.05),
            "normals face the cameras"
        );
    }

    #[test]
    fn a_still_wall_keeps_its_rigid_model_unchanged() {
        let (mut rec, times) = wall(0.0, 0.3);
        let before = rec.clone();
        let fit =
            refine_with_deformation(&mut rec, &times, &DeformationOptions::default()).unwrap();
        assert!(!fit.deforming, "{}", fit.reason);
        assert_eq!(rec, before);
        let off = DeformationOptions {
            mode: DeformationMode::Off,
            ..DeformationOptions::default()
        };
        assert!(
            !refine_with_deformation(&mut rec, &times, &off)
                .unwrap()
                .deforming
        );
        assert_eq!(rec, before);
    }

    #[test]
    fn an_image_without_time_is_an_error() {
        let (mut rec, mut times) = wall(0.0, 0.0);
        times.remove(&3);
        assert_eq!(
            refine_with_deformation(&mut rec, &times, &DeformationOptions::default()),
            Err(DeformationError::MissingTime(3))
        );
    }
}
