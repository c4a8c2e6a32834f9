//! Camera motion through the tube: arc length from a piecewise-linear speed profile (pauses,
//! reversals, bursts), a smooth random lateral drift, the view aimed down the lumen, turns toward
//! the wall (excursions), roll and fast shakes. Poses are `cam_from_world` (COLMAP convention:
//! x right, y down, z forward).

use nalgebra::{Matrix3, Rotation3, Unit, UnitQuaternion, Vector3};

use endosfm_geometry::Rigid3;

use crate::noise;
use crate::spec::TrajectorySpec;
use crate::tube::Tube;

/// A scene's camera trajectory.
#[derive(Debug, Clone)]
pub struct Trajectory {
    spec: TrajectorySpec,
    seed: u32,
    /// s at every speed keyframe.
    s_at_key: Vec<f64>,
}

fn lerp_keys(keys: &[[f64; 2]], t: f64) -> f64 {
    if keys.is_empty() {
        return 0.0;
    }
    if t <= keys[0][0] {
        return keys[0][1];
    }
    for w in keys.windows(2) {
        if t <= w[1][0] {
            let span = w[1][0] - w[0][0];
            let a = if span > 0.0 {
                (t - w[0][0]) / span
            } else {
                1.0
            };
            return w[0][1] + (w[1][1] - w[0][1]) * a;
        }
    }
    keys[keys.len() - 1][1]
}

/// Raised-cosine bump on [0, 1], zero outside.
fn bump(x: f64) -> f64 {
    if (0.0..=1.0).contains(&x) {
        0.5 * (1.0 - (std::f64::consts::TAU * x).cos())
    } else {
        0.0
    }
}

/// Image x and y axes (world) for a view direction z, x aligned with the centerline normal.
fn base_axes(f: &crate::centerline::AxisFrame, z: &Vector3<f64>) -> (Vector3<f64>, Vector3<f64>) {
    let mut xa = f.normal - z * f.normal.dot(z);
    if xa.norm() < 1e-6 {
        xa = f.binormal - z * f.binormal.dot(z);
    }
    let xa = xa.normalize();
    (xa, z.cross(&xa))
}

impl Trajectory {
    /// The camera path of `spec`, its random parts seeded by `seed`.
    pub fn new(spec: &TrajectorySpec, seed: u64) -> Trajectory {
        let mut s_at_key = vec![spec.start_mm];
        for w in spec.speed.windows(2) {
            let ds = 0.5 * (w[0][1] + w[1][1]) * (w[1][0] - w[0][0]);
            s_at_key.push(s_at_key.last().unwrap() + ds);
        }
        Trajectory {
            spec: spec.clone(),
            seed: (seed as u32) ^ 0x7a11,
            s_at_key,
        }
    }

    /// Arc length of the camera along the centerline at time t (exact integral of the speed).
    pub fn arc_length(&self, t: f64) -> f64 {
        let k = &self.spec.speed;
        if t <= k[0][0] {
            return self.spec.start_mm + k[0][1] * (t - k[0][0]);
        }
        for (i, w) in k.windows(2).enumerate() {
            if t <= w[1][0] {
                let dt = t - w[0][0];
                let span = w[1][0] - w[0][0];
                let v_t = if span > 0.0 {
                    w[0][1] + (w[1][1] - w[0][1]) * dt / span
                } else {
                    w[0][1]
                };
                return self.s_at_key[i] + 0.5 * (w[0][1] + v_t) * dt;
            }
        }
        let last = k.len() - 1;
        self.s_at_key[last] + k[last][1] * (t - k[last][0])
    }

    /// Intended speed along the centerline (mm/s) at time t.
    pub fn speed(&self, t: f64) -> f64 {
        lerp_keys(&self.spec.speed, t)
    }

    /// The camera pose (cam_from_world) at time t.
    pub fn pose(&self, tube: &Tube, t: f64) -> Rigid3 {
        let sp = &self.spec;
        let cl = &tube.centerline;
        let margin = sp.look_ahead_mm.max(5.0) + 5.0;
        let s = self
            .arc_length(t)
            .clamp(0.0, (cl.length() - margin).max(0.0));
        let f = cl.frame(s);
        // Lateral drift, kept well inside the wall.
        let x = t / sp.drift_time_s;
        let r = tube.base_radius(s);
        let mut off = [
            sp.offset_frac * r * noise::fbm1(x, 3, self.seed.wrapping_add(1)),
            sp.offset_frac * r * noise::fbm1(x, 3, self.seed.wrapping_add(2)),
        ];
        let roll = (lerp_keys(&sp.roll_deg, t)
            + sp.roll_wobble_deg * noise::fbm1(t / 3.0, 2, self.seed.wrapping_add(3)))
        .to_radians();
        // Excursions that approach the wall push the camera toward the side it turns to (the
        // turn direction is in the rolled image, hence + roll).
        let (xb, yb) = base_axes(
            &f,
            &(cl.frame(s + sp.look_ahead_mm).pos - f.pos).normalize(),
        );
        for e in &sp.excursions {
            let w = e.approach_frac * r * bump((t - e.t_s) / e.duration_s);
            if w != 0.0 {
                let phi = e.direction_deg.to_radians() + roll;
                let d = xb * phi.cos() + yb * phi.sin();
                off[0] += w * d.dot(&f.normal);
                off[1] += w * d.dot(&f.binormal);
            }
        }
        let lim = (tube.min_radius_near(s) - 4.0).max(0.0);
        let mag = (off[0] * off[0] + off[1] * off[1]).sqrt();
        if mag > lim {
            off = [off[0] * lim / mag, off[1] * lim / mag];
        }
        let center = f.pos + f.normal * off[0] + f.binormal * off[1];
        let target = cl.frame(s + sp.look_ahead_mm).pos;
        let z = (target - center).normalize();
        let (xa, ya) = base_axes(&f, &z);
        let base = Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[xa, ya, z]));
        // Rotations in the camera frame: roll about z, then excursion, then shake.
        let q_roll = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), roll);
        let mut q_local = q_roll;
        for e in &sp.excursions {
            let a = e.angle_deg.to_radians() * bump((t - e.t_s) / e.duration_s);
            if a != 0.0 {
                let phi = e.direction_deg.to_radians();
                let axis = Unit::new_normalize(Vector3::new(-phi.sin(), phi.cos(), 0.0));
                q_local *= UnitQuaternion::from_axis_angle(&axis, a);
            }
        }
        for k in &sp.shakes {
            let w = bump((t - k.t_s) / k.duration_s).sqrt();
            if w > 0.0 {
                let ph = std::f64::consts::TAU * k.frequency_hz * (t - k.t_s);
                let ax = k.amplitude_deg.to_radians() * w * ph.sin();
                let ay = k.amplitude_deg.to_radians() * w * (1.37 * ph + 0.5).sin();
                q_local *= UnitQuaternion::from_axis_angle(&Vector3::x_axis(), ax)
                    * UnitQuaternion::from_axis_angle(&Vector3::y_axis(), ay);
            }
        }
        let world_from_cam = UnitQuaternion::from_rotation_matrix(&base) * q_local;
        let rot = world_from_cam.inverse();
        Rigid3::new(rot, -(rot * center))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::spec::{CenterlineSpec, ExcursionSpec, GeometrySpec};

    fn tube() -> Tube {
        let g = GeometrySpec {
            centerline: CenterlineSpec {
                points: vec![[0.0, 0.0, 0.0], [0.0, 0.0, 300.0]],
                length_mm: 0.0,
                bend_deg_per_100mm: 0.0,
                control_spacing_mm: 40.0,
            },
            radius_mm: 20.0,
            radius_profile: vec![],
            radius_variation: 0.0,
            step_mm: 0.5,
            segments_around: 90,
            folds: None,
            taeniae: None,
        };
        Tube::new(&g, None, 0)
    }

    fn spec() -> TrajectorySpec {
        TrajectorySpec {
            duration_s: 10.0,
            start_mm: 20.0,
            speed: vec![
                [0.0, 10.0],
                [2.0, 10.0],
                [3.0, 0.0],
                [4.0, 0.0],
                [5.0, -10.0],
            ],
            look_ahead_mm: 40.0,
            offset_frac: 0.0,
            drift_time_s: 2.0,
            roll_deg: vec![],
            roll_wobble_deg: 0.0,
            excursions: vec![],
            shakes: vec![],
        }
    }

    #[test]
    fn arc_length_integrates_speed_profile() {
        let tr = Trajectory::new(&spec(), 0);
        assert!((tr.arc_length(2.0) - 40.0).abs() < 1e-12);
        assert!((tr.arc_length(3.0) - 45.0).abs() < 1e-12);
        assert!((tr.arc_length(4.0) - 45.0).abs() < 1e-12, "pause");
        assert!((tr.arc_length(5.0) - 40.0).abs() < 1e-12, "reversal");
        assert!((tr.arc_length(6.0) - 30.0).abs() < 1e-12);
        // Derivative matches the speed.
        let h = 1e-6;
        let v = (tr.arc_length(2.5 + h) - tr.arc_length(2.5 - h)) / (2.0 * h);
        assert!((v - tr.speed(2.5)).abs() < 1e-5);
    }

    #[test]
    fn centered_camera_looks_down_the_axis() {
        let tube = tube();
        let tr = Trajectory::new(&spec(), 0);
        let pose = tr.pose(&tube, 1.0);
        let c = pose.center();
        assert!((c - Vector3::new(0.0, 0.0, 30.0)).norm() < 1e-6, "{c:?}");
        // The optical axis (camera z) in world is +z.
        let z_world = pose.rotation.inverse() * Vector3::z();
        assert!((z_world - Vector3::z()).norm() < 1e-9);
    }

    #[test]
    fn excursion_turns_the_view_by_its_angle() {
        let tube = tube();
        let mut s = spec();
        s.excursions = vec![ExcursionSpec {
            t_s: 0.0,
            duration_s: 2.0,
            angle_deg: 60.0,
            direction_deg: 0.0,
            approach_frac: 0.0,
        }];
        let tr = Trajectory::new(&s, 0);
        let pose = tr.pose(&tube, 1.0); // bump peak
        let z_world = pose.rotation.inverse() * Vector3::z();
        assert!((z_world.dot(&Vector3::z()).acos().to_degrees() - 60.0).abs() < 1e-6);
        // Turned toward image +x, which is the centerline normal (world +x here).
        assert!(z_world.x > 0.8);
    }

    #[test]
    fn approaching_excursion_moves_camera_to_that_wall_but_stays_inside() {
        let tube = tube();
        let mut s = spec();
        s.excursions = vec![ExcursionSpec {
            t_s: 0.0,
            duration_s: 2.0,
            angle_deg: 80.0,
            direction_deg: 0.0,
            approach_frac: 0.9,
        }];
        let tr = Trajectory::new(&s, 0);
        let c = tr.pose(&tube, 1.0).center();
        let lateral = (c.x * c.x + c.y * c.y).sqrt();
        assert!(
            (lateral - 16.0).abs() < 1e-6,
            "clamped 4 mm inside the 20 mm wall: {lateral}"
        );
        assert!(c.x > 15.9, "toward image +x = world +x: {c:?}");
    }
}
