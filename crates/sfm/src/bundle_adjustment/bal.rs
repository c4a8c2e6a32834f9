//! Bundle Adjustment in the Large (BAL) text files.
//!
//! Layout: `num_cameras num_points num_observations`, then `camera point x y` per observation,
//! then 9 numbers per camera (Rodrigues rotation, translation, f, k1, k2) and 3 per point.
//! BAL's camera looks down −z and projects p = −P.xy/P.z, u = f (1 + k1|p|² + k2|p|⁴) p, with the
//! image origin at the principal point and y up. That is exactly COLMAP's `RADIAL` model with
//! cx = cy = 0 after flipping the camera frame by F = diag(1, −1, −1) (R' = F R, t' = F t) and
//! negating observed y, so the residual norms — and therefore costs — are identical.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use endosfm_geometry::{Camera, CameraModelId, Rigid3};
use nalgebra::{UnitQuaternion, Vector2, Vector3};

use super::problem::{BaImage, BaObservation, BaProblem};

/// Errors reading or writing BAL files.
#[derive(Debug, thiserror::Error)]
pub enum BalError {
    /// The file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The BAL file.
        path: PathBuf,
        /// The operating system's error.
        source: std::io::Error,
    },
    /// Malformed content.
    #[error("{path}: token {token} (byte {offset}): {message}")]
    Parse {
        /// The BAL file (or the name given to [`parse_bal`]).
        path: PathBuf,
        /// 0-based index of the whitespace-separated token.
        token: usize,
        /// Byte offset of the token in the file.
        offset: usize,
        /// What was expected.
        message: String,
    },
    /// The problem cannot be expressed in BAL form.
    #[error("problem not in BAL form: {0}")]
    NotBal(String),
}

const FLIP: [f64; 3] = [1.0, -1.0, -1.0];

fn flip(v: &Vector3<f64>) -> Vector3<f64> {
    Vector3::new(v.x * FLIP[0], v.y * FLIP[1], v.z * FLIP[2])
}

fn flip_rot(q: &UnitQuaternion<f64>) -> UnitQuaternion<f64> {
    // F·R with F = diag(1,−1,−1) = rotation by π about x.
    UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI) * q
}

/// Parses a BAL file into a problem with one `RADIAL` camera (cx = cy = 0) per image.
pub fn read_bal(path: &Path) -> Result<BaProblem, BalError> {
    let text = std::fs::read_to_string(path).map_err(|source| BalError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    parse_bal(&text, path)
}

/// Parses BAL text; `path` only names the source in errors.
pub fn parse_bal(text: &str, path: &Path) -> Result<BaProblem, BalError> {
    let base = text.as_ptr() as usize;
    let mut tokens = text.split_ascii_whitespace().enumerate();
    let mut last = (0usize, 0usize);
    let err = |token: usize, offset: usize, message: String| BalError::Parse {
        path: path.to_path_buf(),
        token,
        offset,
        message,
    };
    let mut next = |what: &str| -> Result<(usize, usize, &str), BalError> {
        match tokens.next() {
            Some((i, t)) => {
                last = (i, t.as_ptr() as usize - base);
                Ok((i, last.1, t))
            }
            None => Err(err(
                last.0 + 1,
                text.len(),
                format!("unexpected end of file, expected {what}"),
            )),
        }
    };
    let mut int = |what: &str| -> Result<usize, BalError> {
        let (i, o, t) = next(what)?;
        t.parse::<usize>().map_err(|_| {
            err(
                i,
                o,
                format!("expected {what} (non-negative integer), got '{t}'"),
            )
        })
    };
    let nc = int("number of cameras")?;
    let np = int("number of points")?;
    let no = int("number of observations")?;
    let mut raw_obs = Vec::with_capacity(no.min(1 << 24));
    for _ in 0..no {
        let (ci, co, ct) = next("camera index")?;
        let c: usize = ct
            .parse()
            .map_err(|_| err(ci, co, format!("expected camera index, got '{ct}'")))?;
        if c >= nc {
            return Err(err(
                ci,
                co,
                format!("camera index {c} out of range ({nc} cameras)"),
            ));
        }
        let (pi, po, pt) = next("point index")?;
        let p: usize = pt
            .parse()
            .map_err(|_| err(pi, po, format!("expected point index, got '{pt}'")))?;
        if p >= np {
            return Err(err(
                pi,
                po,
                format!("point index {p} out of range ({np} points)"),
            ));
        }
        let mut xy = [0.0; 2];
        for v in xy.iter_mut() {
            let (i, o, t) = next("observation coordinate")?;
            *v = t
                .parse::<f64>()
                .ok()
                .filter(|x| x.is_finite())
                .ok_or_else(|| err(i, o, format!("expected finite number, got '{t}'")))?;
        }
        raw_obs.push((c, p, xy));
    }
    let mut float = |what: &str| -> Result<f64, BalError> {
        let (i, o, t) = next(what)?;
        t.parse::<f64>()
            .ok()
            .filter(|x| x.is_finite())
            .ok_or_else(|| err(i, o, format!("expected finite {what}, got '{t}'")))
    };
    let mut cameras = Vec::with_capacity(nc.min(1 << 20));
    let mut images = Vec::with_capacity(nc.min(1 << 20));
    for i in 0..nc {
        let mut v = [0.0; 9];
        for x in v.iter_mut() {
            *x = float("camera parameter")?;
        }
        let r = UnitQuaternion::from_scaled_axis(Vector3::new(v[0], v[1], v[2]));
        let t = Vector3::new(v[3], v[4], v[5]);
        cameras.push(Camera {
            model: CameraModelId::Radial,
            width: 0,
            height: 0,
            params: vec![v[6], 0.0, 0.0, v[7], v[8]],
        });
        images.push(BaImage {
            camera: i,
            cam_from_world: Rigid3::new(flip_rot(&r), flip(&t)),
        });
    }
    let mut points = Vec::with_capacity(np.min(1 << 24));
    for _ in 0..np {
        points.push(Vector3::new(
            float("point coordinate")?,
            float("point coordinate")?,
            float("point coordinate")?,
        ));
    }
    let observations = raw_obs
        .into_iter()
        .map(|(c, p, xy)| BaObservation {
            image: c,
            point: p,
            uv: Vector2::new(xy[0], -xy[1]),
        })
        .collect();
    Ok(BaProblem {
        cameras,
        images,
        points,
        observations,
    })
}

/// Formats a problem as BAL text. Every image needs its own `RADIAL` camera with cx = cy = 0
/// (see [`to_bal_form`]).
pub fn format_bal(problem: &BaProblem) -> Result<String, BalError> {
    if problem.cameras.len() != problem.images.len() {
        return Err(BalError::NotBal(format!(
            "{} cameras for {} images",
            problem.cameras.len(),
            problem.images.len()
        )));
    }
    for (i, img) in problem.images.iter().enumerate() {
        let c = &problem.cameras[img.camera];
        if img.camera != i
            || c.model != CameraModelId::Radial
            || c.params[1] != 0.0
            || c.params[2] != 0.0
        {
            return Err(BalError::NotBal(format!(
                "image {i} does not have its own RADIAL camera with cx = cy = 0"
            )));
        }
    }
    let mut s = String::with_capacity(64 * problem.observations.len() + 256);
    let _ = writeln!(
        s,
        "{} {} {}",
        problem.images.len(),
        problem.points.len(),
        problem.observations.len()
    );
    for o in &problem.observations {
        let _ = writeln!(s, "{} {} {:e} {:e}", o.image, o.point, o.uv.x, -o.uv.y);
    }
    for img in &problem.images {
        let c = &problem.cameras[img.camera];
        let r = flip_rot(&img.cam_from_world.rotation).scaled_axis();
        let t = flip(&img.cam_from_world.translation);
        for v in [
            r.x,
            r.y,
            r.z,
            t.x,
            t.y,
            t.z,
            c.params[0],
            c.params[3],
            c.params[4],
        ] {
            let _ = writeln!(s, "{v:e}");
        }
    }
    for p in &problem.points {
        let _ = writeln!(s, "{:e}\n{:e}\n{:e}", p.x, p.y, p.z);
    }
    Ok(s)
}

/// Writes a problem as a BAL file (see [`format_bal`]).
pub fn write_bal(path: &Path, problem: &BaProblem) -> Result<(), BalError> {
    let s = format_bal(problem)?;
    std::fs::write(path, s).map_err(|source| BalError::Io {
        path: path.to_path_buf(),
        source,
    })
}

/// Moves the principal point of every (per-image, `RADIAL`) camera to the origin by shifting the
/// observations, which leaves every residual unchanged.
pub fn to_bal_form(problem: &mut BaProblem) -> Result<(), BalError> {
    let mut shift = vec![Vector2::zeros(); problem.cameras.len()];
    for (i, c) in problem.cameras.iter_mut().enumerate() {
        if c.model != CameraModelId::Radial {
            return Err(BalError::NotBal(format!(
                "camera {i} is {}, BAL needs RADIAL",
                c.model.name()
            )));
        }
        shift[i] = Vector2::new(c.params[1], c.params[2]);
        c.params[1] = 0.0;
        c.params[2] = 0.0;
    }
    for o in problem.observations.iter_mut() {
        o.uv -= shift[problem.images[o.image].camera];
    }
    Ok(())
}
