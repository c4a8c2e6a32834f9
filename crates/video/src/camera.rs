use std::path::{Path, PathBuf};

use endosfm_geometry::{Camera, CameraModelId};

use crate::error::{Result, VideoError};
use crate::options::FrameGeometry;

/// Where the camera comes from.
#[derive(Debug, Clone, PartialEq)]
pub enum CameraSpec {
    /// A COLMAP model name and its comma-separated parameters, at the source resolution.
    Given {
        /// COLMAP model name, e.g. `OPENCV_FISHEYE`.
        model: String,
        /// Parameters in COLMAP's order, e.g. `fx,fy,cx,cy,k1,k2,k3,k4`.
        params: String,
    },
    /// A model without parameters: COLMAP's default guess for that model.
    ModelGuess {
        /// COLMAP model name.
        model: String,
    },
    /// A camera from a COLMAP cameras.txt (`None`: the file must hold exactly one camera).
    CamerasTxt {
        /// The file.
        path: PathBuf,
        /// The CAMERA_ID to take.
        camera_id: Option<u32>,
    },
    /// The default guess (SIMPLE_RADIAL, see the module docs).
    Guess,
}

impl CameraSpec {
    /// Builds the spec from command-line values: `--camera`, `--camera-params`, `--camera-file`
    /// (with an optional `--camera-id`). Contradictions are errors.
    pub fn from_args(
        model: Option<&str>,
        params: Option<&str>,
        cameras_txt: Option<&Path>,
        camera_id: Option<u32>,
    ) -> Result<CameraSpec> {
        match (model, params, cameras_txt) {
            (Some(_), _, Some(p)) | (_, Some(_), Some(p)) => {
                Err(VideoError::InvalidOption(format!(
                    "give either --camera/--camera-params or a cameras.txt ({}), not both",
                    p.display()
                )))
            }
            (None, None, Some(p)) => Ok(CameraSpec::CamerasTxt {
                path: p.to_path_buf(),
                camera_id,
            }),
            (None, Some(_), None) => Err(VideoError::InvalidOption(
                "--camera-params needs --camera MODEL (e.g. OPENCV_FISHEYE)".into(),
            )),
            (Some(m), Some(p), None) => Ok(CameraSpec::Given {
                model: m.to_string(),
                params: p.to_string(),
            }),
            (Some(m), None, None) => Ok(CameraSpec::ModelGuess {
                model: m.to_string(),
            }),
            (None, None, None) => Ok(CameraSpec::Guess),
        }
    }
}

/// Where a resolved camera came from.
#[derive(Debug, Clone, PartialEq)]
pub enum CameraOrigin {
    /// Model and parameters from the user.
    User,
    /// A camera from a cameras.txt.
    File {
        /// The file.
        path: PathBuf,
        /// Its CAMERA_ID.
        camera_id: u32,
    },
    /// A default guess.
    Guess,
}

/// The camera of the delivered frames and of the source.
///
/// A camera is given for the **source** resolution (the video as stored, before crop and
/// resize): by the user (`--camera MODEL --camera-params P`), by a COLMAP `cameras.txt`, or
/// guessed. It is then cropped (principal point shift) and rescaled to the delivered frames with
/// the geometry crate's `Camera::cropped` / `Camera::rescaled`.
///
/// The default guess is COLMAP's: SIMPLE_RADIAL with `f = 1.2 * max(width, height)` of the source,
/// principal point at the centre, no distortion. Endoscopes are much wider than that (about
/// `f = 0.57 * width` for a 127° colonoscope), so the guess only seeds self-calibration; a warning
/// says so.
#[derive(Debug, Clone, PartialEq)]
pub struct VideoCamera {
    /// Intrinsics of the delivered (cropped, resized) frames.
    pub camera: Camera,
    /// Intrinsics at the source resolution.
    pub source_camera: Camera,
    /// Where it came from.
    pub origin: CameraOrigin,
    /// Warnings (also logged): guesses, rescaled calibration files.
    pub warnings: Vec<String>,
}

impl VideoCamera {
    /// Resolves `spec` for frames of `geometry`; the warnings are logged.
    pub fn resolve(spec: &CameraSpec, geometry: &FrameGeometry) -> Result<VideoCamera> {
        let vc = Self::resolve_quietly(spec, geometry)?;
        for w in &vc.warnings {
            tracing::warn!("{w}");
        }
        Ok(vc)
    }

    /// [`VideoCamera::resolve`] without logging the warnings (they are in
    /// [`VideoCamera::warnings`]): for checking a camera before the run that resolves it again.
    pub fn resolve_quietly(spec: &CameraSpec, geometry: &FrameGeometry) -> Result<VideoCamera> {
        let (sw, sh) = (geometry.source_width as u64, geometry.source_height as u64);
        let mut warnings = Vec::new();
        let cam_err = |e: endosfm_geometry::CameraError| VideoError::Camera(e.to_string());
        let (source_camera, origin) = match spec {
            CameraSpec::Given { model, params } => {
                let c = Camera::from_params_str(model, sw, sh, params).map_err(cam_err)?;
                // Range-checked at the source resolution the parameters are given for.
                c.validate().map_err(|e| {
                    VideoError::Camera(format!("{e} (parameters {params} for {sw}x{sh} frames)"))
                })?;
                (c, CameraOrigin::User)
            }
            CameraSpec::ModelGuess { model } => {
                let m: CameraModelId =
                    model
                        .parse()
                        .map_err(|e: endosfm_geometry::UnknownCameraModel| {
                            VideoError::Camera(e.to_string())
                        })?;
                let c = Camera::default_guess(m, sw, sh);
                warnings.push(format!(
                    "no camera parameters given: guessing {} with f = {:.1} px (1.2 x the longest side) \
                     and no distortion; give --camera-params for a calibrated endoscope",
                    m.name(),
                    c.mean_focal_length()
                ));
                (c, CameraOrigin::Guess)
            }
            CameraSpec::Guess => {
                let c = Camera::default_guess(CameraModelId::SimpleRadial, sw, sh);
                warnings.push(format!(
                    "no camera given: guessing SIMPLE_RADIAL with f = {:.1} px (1.2 x the longest side); \
                     endoscopes are much wider, give --camera OPENCV_FISHEYE --camera-params ... \
                     or a cameras.txt for a calibrated endoscope",
                    c.mean_focal_length()
                ));
                (c, CameraOrigin::Guess)
            }
            CameraSpec::CamerasTxt { path, camera_id } => {
                let cams = read_cameras_txt(path)?;
                let (id, cam) = match camera_id {
                    Some(id) => cams.iter().find(|(i, _)| i == id).cloned().ok_or_else(|| {
                        VideoError::Camera(format!("{}: no camera with id {id}", path.display()))
                    })?,
                    None if cams.len() == 1 => cams[0].clone(),
                    None => {
                        return Err(VideoError::Camera(format!(
                            "{}: {} cameras; choose one with its CAMERA_ID",
                            path.display(),
                            cams.len()
                        )))
                    }
                };
                let origin = CameraOrigin::File {
                    path: path.clone(),
                    camera_id: id,
                };
                if (cam.width, cam.height) == (sw, sh) {
                    (cam, origin)
                } else if (cam.width, cam.height) == (geometry.width as u64, geometry.height as u64)
                    && !geometry.is_identity()
                {
                    // Calibrated on the delivered frames already: use as is, and undo crop and
                    // resize for the source camera.
                    let (sx, sy) = geometry.scale();
                    let c = geometry.crop;
                    let source = cam
                        .rescaled(1.0 / sx, 1.0 / sy, c.width as u64, c.height as u64)
                        .cropped(-(c.x as f64), -(c.y as f64), sw, sh);
                    return Ok(VideoCamera {
                        source_camera: source,
                        camera: cam,
                        origin,
                        warnings,
                    });
                } else if (cam.width * sh).abs_diff(cam.height * sw) <= cam.width.max(cam.height) {
                    // Same aspect ratio (to a pixel): a calibration of a scaled copy of the video.
                    let (fx, fy) = (sw as f64 / cam.width as f64, sh as f64 / cam.height as f64);
                    warnings.push(format!(
                        "{}: camera {id} is {}x{}, the video {sw}x{sh}: rescaling it by {fx:.4}",
                        path.display(),
                        cam.width,
                        cam.height
                    ));
                    (cam.rescaled(fx, fy, sw, sh), origin)
                } else {
                    return Err(VideoError::Camera(format!(
                        "{}: camera {id} is {}x{}, which matches neither the video ({sw}x{sh}) nor the \
                         delivered frames ({}x{})",
                        path.display(),
                        cam.width,
                        cam.height,
                        geometry.width,
                        geometry.height
                    )));
                }
            }
        };
        Ok(VideoCamera {
            camera: camera_for_geometry(&source_camera, geometry),
            source_camera,
            origin,
            warnings,
        })
    }
}

/// The camera of the delivered frames for a source-resolution camera: crop, then rescale.
pub fn camera_for_geometry(source: &Camera, g: &FrameGeometry) -> Camera {
    let c = g.crop;
    let cropped = source.cropped(c.x as f64, c.y as f64, c.width as u64, c.height as u64);
    let (sx, sy) = g.scale();
    cropped.rescaled(sx, sy, g.width as u64, g.height as u64)
}

/// Reads a COLMAP cameras.txt: `CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]` per line, `#` comments.
pub fn read_cameras_txt(path: &Path) -> Result<Vec<(u32, Camera)>> {
    let text = std::fs::read_to_string(path).map_err(|e| match e.kind() {
        std::io::ErrorKind::NotFound => VideoError::NotFound {
            path: path.to_path_buf(),
        },
        _ => VideoError::io(path, e),
    })?;
    let mut out: Vec<(u32, Camera)> = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let bad = |message: String| VideoError::Parse {
            path: path.to_path_buf(),
            line: i + 1,
            message,
        };
        let f: Vec<&str> = line.split_whitespace().collect();
        if f.len() < 4 {
            return Err(bad(format!(
                "expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS..., got {} fields",
                f.len()
            )));
        }
        let id: u32 = f[0]
            .parse()
            .map_err(|_| bad(format!("camera id '{}' is not an integer", f[0])))?;
        let w: u64 = f[2]
            .parse()
            .map_err(|_| bad(format!("width '{}' is not an integer", f[2])))?;
        let h: u64 = f[3]
            .parse()
            .map_err(|_| bad(format!("height '{}' is not an integer", f[3])))?;
        if w == 0 || h == 0 {
            return Err(bad(format!(
                "camera {id}: image size {w}x{h} is empty (width and height must be positive)"
            )));
        }
        let cam = Camera::from_params_str(f[1], w, h, &f[4..].join(","))
            .map_err(|e| bad(format!("camera {id}: {e}")))?;
        cam.validate()
            .map_err(|e| bad(format!("camera {id} ({w}x{h}): {e}")))?;
        if out.iter().any(|(j, _)| *j == id) {
            return Err(bad(format!("camera id {id} appears twice")));
        }
        out.push((id, cam));
    }
    if out.is_empty() {
        return Err(VideoError::Parse {
            path: path.to_path_buf(),
            line: 0,
            message: "no camera in the file".into(),
        });
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn geometry() -> FrameGeometry {
        // C3VD-sized video, cropped to 1000x800 at (100, 50), resized to 640 px.
        FrameGeometry::new(
            1350,
            1080,
            Some("1000:800:100:50".parse().unwrap()),
            Some(640),
        )
        .unwrap()
    }

    const FISHEYE: &str = "767.8,767.8,678.54,542.98,-0.1878,-0.0101,0.0323,-0.0077";

    #[test]
    fn given_camera_follows_crop_and_resize() {
        let spec =
            CameraSpec::from_args(Some("OPENCV_FISHEYE"), Some(FISHEYE), None, None).unwrap();
        let vc = VideoCamera::resolve(&spec, &geometry()).unwrap();
        assert_eq!(vc.origin, CameraOrigin::User);
        assert!(vc.warnings.is_empty());
        let c = &vc.camera;
        assert_eq!((c.width, c.height), (640, 512));
        let s = 0.64;
        let expected = [
            767.8 * s,
            767.8 * s,
            (678.54 - 100.0) * s,
            (542.98 - 50.0) * s,
            -0.1878,
            -0.0101,
            0.0323,
            -0.0077,
        ];
        for (a, b) in c.params.iter().zip(expected) {
            assert!((a - b).abs() < 1e-9, "{a} vs {b}");
        }
        // A ray projects to the same place in both images, mapped through crop and scale.
        let p = nalgebra::Vector3::new(0.3, -0.2, 1.0);
        let a = vc.source_camera.project(&p).unwrap();
        let b = c.project(&p).unwrap();
        let (u, v) = geometry().source_to_output(a.x, a.y);
        assert!((u - b.x).abs() < 1e-9 && (v - b.y).abs() < 1e-9);
    }

    #[test]
    fn guesses_warn() {
        let vc = VideoCamera::resolve(&CameraSpec::Guess, &geometry()).unwrap();
        assert_eq!(vc.camera.model, CameraModelId::SimpleRadial);
        assert_eq!(
            vc.source_camera.params,
            vec![1.2 * 1350.0, 675.0, 540.0, 0.0]
        );
        assert!((vc.camera.params[0] - 1620.0 * 0.64).abs() < 1e-9);
        assert_eq!(vc.warnings.len(), 1);
        let spec = CameraSpec::from_args(Some("PINHOLE"), None, None, None).unwrap();
        let vc = VideoCamera::resolve(&spec, &geometry()).unwrap();
        assert_eq!(vc.camera.model, CameraModelId::Pinhole);
        assert_eq!(vc.origin, CameraOrigin::Guess);
        assert!(CameraSpec::from_args(None, Some("1,2"), None, None).is_err());
        assert!(
            CameraSpec::from_args(Some("PINHOLE"), None, Some(Path::new("c.txt")), None).is_err()
        );
        let bad = CameraSpec::from_args(Some("OPENCV_FISHEYE"), Some("1,2,3"), None, None).unwrap();
        assert!(matches!(
            VideoCamera::resolve(&bad, &geometry()),
            Err(VideoError::Camera(_))
        ));
        // Parameters out of range, at the source resolution (1350x1080).
        for (params, what) in [
            (
                "-240,240,240,240",
                "focal length fx = -240 must be positive",
            ),
            ("240,0,240,240", "focal length fy = 0 must be positive"),
            (
                "240,240,-5000,240",
                "principal point cx = -5000 is outside the image (0..1350)",
            ),
            (
                "240,240,675,1081",
                "principal point cy = 1081 is outside the image (0..1080)",
            ),
        ] {
            let spec = CameraSpec::from_args(Some("PINHOLE"), Some(params), None, None).unwrap();
            let e = VideoCamera::resolve(&spec, &geometry()).unwrap_err();
            assert!(matches!(e, VideoError::Camera(_)), "{e}");
            assert!(e.to_string().contains(what), "{e}");
        }
        // The principal point is checked before the crop, which may move it outside.
        let off =
            CameraSpec::from_args(Some("PINHOLE"), Some("500,500,60,40"), None, None).unwrap();
        let vc = VideoCamera::resolve(&off, &geometry()).unwrap();
        assert!(vc.camera.params[2] < 0.0);
        let unknown = CameraSpec::from_args(Some("NOPE"), None, None, None).unwrap();
        assert!(matches!(
            VideoCamera::resolve(&unknown, &geometry()),
            Err(VideoError::Camera(_))
        ));
    }

    #[test]
    fn cameras_txt_at_source_half_or_output_size() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("cameras.txt");
        std::fs::write(
            &p,
            format!(
                "# Camera list with one line of data per camera:\n#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n\
                 1 OPENCV_FISHEYE 1350 1080 {}\n2 PINHOLE 675 540 380 380 337.5 270\n3 PINHOLE 640 512 500 500 320 256\n",
                FISHEYE.replace(',', " ")
            ),
        )
        .unwrap();
        let g = geometry();
        let spec = |id| CameraSpec::from_args(None, None, Some(&p), Some(id)).unwrap();
        let a = VideoCamera::resolve(&spec(1), &g).unwrap();
        assert!(a.warnings.is_empty());
        assert!((a.camera.params[2] - (678.54 - 100.0) * 0.64).abs() < 1e-9);
        // Half-size calibration: rescaled to the source first (with a warning).
        let b = VideoCamera::resolve(&spec(2), &g).unwrap();
        assert_eq!(b.source_camera.params, vec![760.0, 760.0, 675.0, 540.0]);
        assert_eq!(b.warnings.len(), 1);
        // Calibrated on the delivered frames: taken as is.
        let c = VideoCamera::resolve(&spec(3), &g).unwrap();
        assert_eq!(c.camera.params, vec![500.0, 500.0, 320.0, 256.0]);
        let back = camera_for_geometry(&c.source_camera, &g);
        for (x, y) in back.params.iter().zip(&c.camera.params) {
            assert!((x - y).abs() < 1e-9);
        }
        // Several cameras and no id: an error; an unknown id too.
        assert!(VideoCamera::resolve(
            &CameraSpec::CamerasTxt {
                path: p.clone(),
                camera_id: None
            },
            &g
        )
        .is_err());
        assert!(VideoCamera::resolve(&spec(9), &g).is_err());
    }

    #[test]
    fn cameras_txt_errors_name_the_line() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("cameras.txt");
        std::fs::write(&p, "# header\n1 PINHOLE 640 480 500 500 320\n").unwrap();
        let e = read_cameras_txt(&p).unwrap_err();
        assert!(matches!(e, VideoError::Parse { line: 2, .. }), "{e}");
        std::fs::write(&p, "1 PINHOLE 640 x 500 500 320 240\n").unwrap();
        assert!(read_cameras_txt(&p)
            .unwrap_err()
            .to_string()
            .contains(":1: height 'x'"));
        std::fs::write(&p, "1 PINHOLE 640 480 -500 500 320 240\n").unwrap();
        assert_eq!(
            read_cameras_txt(&p).unwrap_err().to_string(),
            format!(
                "{}:1: camera 1 (640x480): focal length fx = -500 must be positive",
                p.display()
            )
        );
        std::fs::write(&p, "\n7 SIMPLE_PINHOLE 640 480 500 320 9000\n").unwrap();
        let e = read_cameras_txt(&p).unwrap_err().to_string();
        assert!(
            e.ends_with(
                ":2: camera 7 (640x480): principal point cy = 9000 is outside the image (0..480)"
            ),
            "{e}"
        );
        std::fs::write(&p, "3 PINHOLE 0 480 500 500 0 240\n").unwrap();
        let e = read_cameras_txt(&p).unwrap_err().to_string();
        assert!(e.contains(":1: camera 3: image size 0x480 is empty"), "{e}");
        std::fs::write(&p, "# nothing\n").unwrap();
        assert!(read_cameras_txt(&p).is_err());
        assert!(matches!(
            read_cameras_txt(&d.path().join("none.txt")),
            Err(VideoError::NotFound { .. })
        ));
    }
}
