//! Writing a rendered scene to disk.
//!
//! Layout of `OUT/`:
//! - `images/frame_NNNNNN.png`: 8-bit RGB frames; `video.mp4`: H.264 (yuv420p, even size).
//! - `depth/frame_NNNNNN.png`: 16-bit z-depth in units of [`DEPTH_UNIT_MM`] (0.01 mm); 0 = no
//!   surface (outside the image circle or the ray escaped down the lumen); 65535 = farther.
//! - `specular/frame_NNNNNN.png`: 255 where a specular highlight saturates the sensor.
//! - `gt/poses.csv`: per frame cam_from_world (COLMAP qvec wxyz, tvec) and time;
//!   `gt/camera.json`: model, size, parameters, mask radius, fps, depth unit.
//! - `sparse/0/`: the ground-truth COLMAP model (binary, with rigs/frames as COLMAP 4 writes
//!   them); `sparse/0_text/`: the same model in text format.
//! - `mesh.ply`: the wall mesh at t = 0 (binary little-endian, normals, albedo colours).
//! - With `[deformation]`: `gt/deformation.json` (δr per ring and frame, the model and its
//!   parameters: [`crate::DeformationTruth`]), `gt/points.csv` (ground-truth points' tissue
//!   coordinates and rest positions), `gt/rest_mesh.ply` (the undeformed wall, with the mesh).
//! - `scene.toml`: the scene as rendered; `summary.json`: counts and realism statistics.

use std::fmt::Write as _;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::Command;

use endosfm_colmap::{Image, ModelFormat, Point2D, Point3D, Reconstruction, TrackElement};
use endosfm_geometry::Rigid3;
use image::{ImageBuffer, Luma};
use rayon::prelude::*;

use crate::ground_truth::{GroundTruth, GroundTruthBuilder};
use crate::realism::{self, SequenceStats};
use crate::render::{Frame, Renderer, Scene};
use crate::spec::SceneSpec;
use crate::SceneError;

/// Depth map unit: one count of the 16-bit depth PNGs, in mm.
pub const DEPTH_UNIT_MM: f64 = 0.01;

/// What to render and where.
#[derive(Debug, Clone)]
pub struct RenderOptions {
    /// The output folder.
    pub out: PathBuf,
    /// Render only the first N frames.
    pub frames: Option<usize>,
    /// Resolution scale on top of the scene's own.
    pub scale: f64,
    /// Encode `video.mp4` with the ffmpeg CLI.
    pub video: bool,
    /// Write `mesh.ply`.
    pub mesh: bool,
}

/// What a render produced.
#[derive(Debug, Clone, serde::Serialize)]
pub struct RenderSummary {
    /// The scene's name.
    pub scene: String,
    /// Frames rendered.
    pub frames: usize,
    /// Image width (pixels).
    pub width: u64,
    /// Image height (pixels).
    pub height: u64,
    /// COLMAP camera model name.
    pub camera_model: String,
    /// The camera's COLMAP parameters at render resolution.
    pub camera_params: Vec<f64>,
    /// Ground-truth 3D points written.
    pub points3d: usize,
    /// Their observations.
    pub observations: usize,
    /// Mean observations per point.
    pub mean_track_length: f64,
    /// Millimetres per unit of the 16-bit depth images.
    pub depth_unit_mm: f64,
    /// Realism statistics of the sequence.
    pub stats: SequenceStats,
    /// Render wall time per frame (s).
    pub seconds_per_frame: f64,
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> SceneError + '_ {
    move |source| SceneError::Io {
        path: path.to_path_buf(),
        source,
    }
}

fn mkdir(path: &Path) -> Result<(), SceneError> {
    std::fs::create_dir_all(path).map_err(io_err(path))
}

fn write_file(path: &Path, bytes: &[u8]) -> Result<(), SceneError> {
    std::fs::write(path, bytes).map_err(io_err(path))
}

/// File name of frame `k`'s image (also its COLMAP image name, relative to `images/`).
pub fn frame_name(k: usize) -> String {
    format!("frame_{k:06}.png")
}

/// 16-bit depth image of a frame in [`DEPTH_UNIT_MM`] units.
pub fn depth_png(frame: &Frame, width: u32, height: u32) -> ImageBuffer<Luma<u16>, Vec<u16>> {
    let data = frame
        .depth
        .iter()
        .map(|&d| {
            if d <= 0.0 {
                0
            } else {
                ((d as f64 / DEPTH_UNIT_MM).round() as u64).clamp(1, 65535) as u16
            }
        })
        .collect();
    ImageBuffer::from_raw(width, height, data).expect("depth buffer has width*height entries")
}

/// Renders a scene and writes all outputs; `progress` is called after each frame.
pub fn render_scene(
    spec: SceneSpec,
    opts: &RenderOptions,
    progress: &(dyn Fn(usize) + Sync),
) -> Result<RenderSummary, SceneError> {
    let scene = Scene::new(spec, opts.scale)?;
    let n = opts
        .frames
        .unwrap_or(usize::MAX)
        .min(scene.frame_count())
        .max(1);
    let out = &opts.out;
    for d in ["images", "depth", "specular", "gt"] {
        mkdir(&out.join(d))?;
    }
    let (w, h) = (scene.camera.width as u32, scene.camera.height as u32);
    let mut renderer = Renderer::new(&scene);
    let mut gt = GroundTruthBuilder::new(&scene);
    let mut stats = realism::SequenceAccumulator::new(&scene);
    let mut poses = String::from(
        "# frame,name,time_s,qw,qx,qy,qz,tx,ty,tz (cam_from_world, COLMAP convention)\n",
    );
    let mut pose_list = Vec::with_capacity(n);
    let mut times = Vec::with_capacity(n);
    let t0 = std::time::Instant::now();
    for k in 0..n {
        let frame = renderer.render(k);
        let name = frame_name(k);
        let img_path = out.join("images").join(&name);
        let depth_path = out.join("depth").join(&name);
        let spec_path = out.join("specular").join(&name);
        // Encode the three PNGs in parallel with the ground-truth pass.
        let (r1, (r2, r3)) = rayon::join(
            || {
                frame
                    .image
                    .save(&img_path)
                    .map_err(|source| SceneError::Image {
                        path: img_path.clone(),
                        source,
                    })
            },
            || {
                rayon::join(
                    || {
                        depth_png(&frame, w, h).save(&depth_path).map_err(|source| {
                            SceneError::Image {
                                path: depth_path.clone(),
                                source,
                            }
                        })
                    },
                    || {
                        frame
                            .specular
                            .save(&spec_path)
                            .map_err(|source| SceneError::Image {
                                path: spec_path.clone(),
                                source,
                            })
                    },
                )
            },
        );
        r1?;
        r2?;
        r3?;
        gt.observe(&scene, &frame);
        stats.add(&scene, &frame);
        let q = frame.cam_from_world.qvec_wxyz();
        let t = frame.cam_from_world.tvec();
        let _ = writeln!(
            poses,
            "{k},{name},{},{},{},{},{},{},{},{}",
            frame.time, q[0], q[1], q[2], q[3], t[0], t[1], t[2]
        );
        pose_list.push(frame.cam_from_world);
        times.push(frame.time);
        progress(k);
    }
    let seconds_per_frame = t0.elapsed().as_secs_f64() / n as f64;
    write_file(&out.join("gt/poses.csv"), poses.as_bytes())?;
    let cam_json = serde_json::json!({
        "model": scene.camera.model.name(),
        "width": scene.camera.width,
        "height": scene.camera.height,
        "params": scene.camera.params,
        "mask_radius_px": scene.mask_radius,
        "fps": scene.spec.camera.fps,
        "depth_unit_mm": DEPTH_UNIT_MM,
        "depth_kind": "z (camera-frame depth), 0 = no surface",
        "pose_convention": "cam_from_world, x_cam = R x_world + t, qvec = (w, x, y, z)",
        "units": "mm",
    });
    write_file(
        &out.join("gt/camera.json"),
        serde_json::to_string_pretty(&cam_json)
            .unwrap_or_default()
            .as_bytes(),
    )?;
    let truth = gt.finish(&scene);
    write_colmap_model(out, &scene, &pose_list, &truth)?;
    if opts.mesh {
        write_mesh_ply(&out.join("mesh.ply"), &scene)?;
    }
    if scene.tube.deformation_spec().is_some() {
        write_deformation_truth(out, &scene, &times, &truth, opts.mesh)?;
    }
    // The scene as rendered: a chosen variant is already in `deformation`; the others are dropped.
    let mut as_rendered = scene.spec.clone();
    as_rendered.deformation_variants.clear();
    let toml_text = toml::to_string(&as_rendered).unwrap_or_default();
    write_file(&out.join("scene.toml"), toml_text.as_bytes())?;
    if opts.video {
        encode_video(out, scene.spec.camera.fps)?;
    }
    let observations: usize = truth.points.iter().map(|p| p.track.len()).sum();
    let summary = RenderSummary {
        scene: scene.spec.name.clone(),
        frames: n,
        width: scene.camera.width,
        height: scene.camera.height,
        camera_model: scene.camera.model.name().to_string(),
        camera_params: scene.camera.params.clone(),
        points3d: truth.points.len(),
        observations,
        mean_track_length: if truth.points.is_empty() {
            0.0
        } else {
            observations as f64 / truth.points.len() as f64
        },
        depth_unit_mm: DEPTH_UNIT_MM,
        stats: stats.finish(),
        seconds_per_frame,
    };
    write_file(
        &out.join("summary.json"),
        serde_json::to_string_pretty(&summary)
            .unwrap_or_default()
            .as_bytes(),
    )?;
    Ok(summary)
}

/// The ground truth as a COLMAP reconstruction: camera 1 for every image, image id = frame
/// index + 1 (all registered at their true poses), point ids from 1 with their true tracks.
pub fn ground_truth_reconstruction(
    scene: &Scene,
    poses: &[Rigid3],
    truth: &GroundTruth,
) -> Result<Reconstruction, String> {
    let mut rec = Reconstruction::new();
    rec.add_camera(1, scene.camera.clone());
    let mut per_image: Vec<Vec<Point2D>> = vec![Vec::new(); poses.len()];
    let mut tracks: Vec<Vec<TrackElement>> = Vec::with_capacity(truth.points.len());
    for p in &truth.points {
        let mut tr = Vec::with_capacity(p.track.len());
        for o in &p.track {
            let list = &mut per_image[o.frame];
            tr.push(TrackElement {
                image_id: o.frame as u32 + 1,
                point2d_idx: list.len() as u32,
            });
            list.push(Point2D::new(o.uv[0], o.uv[1]));
        }
        tracks.push(tr);
    }
    for (k, (pose, pts)) in poses.iter().zip(per_image).enumerate() {
        let id = k as u32 + 1;
        rec.add_image(Image::new(id, 1, frame_name(k), pts))
            .map_err(|e| e.to_string())?;
        rec.register_image(id, *pose).map_err(|e| e.to_string())?;
    }
    for (pid, (p, track)) in truth.points.iter().zip(tracks).enumerate() {
        rec.insert_point3d(
            pid as u64 + 1,
            Point3D {
                xyz: p.xyz,
                color: p.color,
                error: 0.0,
                track,
            },
        )
        .map_err(|e| e.to_string())?;
    }
    rec.update_point_errors();
    Ok(rec)
}

/// Writes the ground-truth model to `sparse/0` (binary) and `sparse/0_text` (text).
pub fn write_colmap_model(
    out: &Path,
    scene: &Scene,
    poses: &[Rigid3],
    truth: &GroundTruth,
) -> Result<(), SceneError> {
    let bin = out.join("sparse/0");
    let rec =
        ground_truth_reconstruction(scene, poses, truth).map_err(|message| SceneError::Colmap {
            path: bin.clone(),
            message,
        })?;
    rec.write(&bin, ModelFormat::Binary)
        .map_err(|e| SceneError::Colmap {
            path: bin.clone(),
            message: e.to_string(),
        })?;
    let txt = out.join("sparse/0_text");
    rec.write(&txt, ModelFormat::Text)
        .map_err(|e| SceneError::Colmap {
            path: txt.clone(),
            message: e.to_string(),
        })
}

/// Writes the deformation ground truth of a scene with `[deformation]`: `gt/deformation.json`
/// ([`crate::deformation::DeformationTruth`]: δr per ring for each of the frames at `times`),
/// `gt/points.csv` (each ground-truth point's id in `sparse/0`, tissue coordinates and rest
/// position) and, with `rest_mesh`, `gt/rest_mesh.ply` (the wall with δr = 0).
pub fn write_deformation_truth(
    out: &Path,
    scene: &Scene,
    times: &[f64],
    truth: &GroundTruth,
    rest_mesh: bool,
) -> Result<(), SceneError> {
    use crate::deformation::{
        DeformationTruth, FrameDeformation, RingFrame, MODEL_TEXT, TRUTH_FILE, TRUTH_FORMAT,
    };
    let tube = &scene.tube;
    let Some(spec) = tube.deformation_spec() else {
        return Ok(());
    };
    let cl = &tube.centerline;
    let arr = |v: &nalgebra::Vector3<f64>| [v.x, v.y, v.z];
    let frames = times
        .iter()
        .enumerate()
        .map(|(k, &t)| {
            let dr_mm = tube.ring_displacements(t);
            FrameDeformation {
                frame: k,
                time_s: t,
                max_abs_mm: dr_mm.iter().fold(0.0, |m, d| f64::max(m, d.abs())),
                dr_mm,
            }
        })
        .collect();
    let doc = DeformationTruth {
        format: TRUTH_FORMAT.into(),
        model: MODEL_TEXT.into(),
        spec: spec.into(),
        rings: tube.rings(),
        segments: tube.segments,
        step_mm: cl.step,
        ring_frames: (0..tube.rings())
            .map(|i| RingFrame {
                pos: arr(&cl.pos[i]),
                normal: arr(&cl.normal[i]),
                binormal: arr(&cl.binormal[i]),
            })
            .collect(),
        frames,
    };
    let path = out.join("gt").join(TRUTH_FILE);
    let json = serde_json::to_vec(&doc).map_err(|e| SceneError::Io {
        path: path.clone(),
        source: std::io::Error::other(e),
    })?;
    write_file(&path, &json)?;
    let rest = tube.rest_mesh();
    let mut csv = String::from(
        "# point3d_id,s_mm,theta_rad,x,y,z (rest position, mm; sparse/0 holds the t = 0 position)\n",
    );
    for (k, p) in truth.points.iter().enumerate() {
        if let Some(x) = rest.point_at(p.s, p.theta) {
            let _ = writeln!(csv, "{},{},{},{},{},{}", k + 1, p.s, p.theta, x.x, x.y, x.z);
        }
    }
    write_file(&out.join("gt/points.csv"), csv.as_bytes())?;
    if rest_mesh {
        write_mesh_ply_of(&out.join("gt/rest_mesh.ply"), scene, &rest, "rest surface")?;
    }
    Ok(())
}

/// Writes the wall mesh at t = 0 as a binary little-endian PLY with normals and albedo colours.
pub fn write_mesh_ply(path: &Path, scene: &Scene) -> Result<(), SceneError> {
    write_mesh_ply_of(path, scene, &scene.mesh_at(0.0), "")
}

/// Writes `mesh` (a wall of `scene`'s grid) as [`write_mesh_ply`] does; a non-empty `what`
/// is added to the PLY comment.
fn write_mesh_ply_of(
    path: &Path,
    scene: &Scene,
    mesh: &crate::tube::Mesh,
    what: &str,
) -> Result<(), SceneError> {
    let (rings, n) = (mesh.rings, mesh.segments);
    let step = scene.tube.centerline.step;
    let nv = rings * n;
    let nf = (rings - 1) * n * 2;
    let header = format!(
        "ply\nformat binary_little_endian 1.0\ncomment endosfm synthetic colon '{}'{}, units mm\nelement vertex {nv}\nproperty float x\nproperty float y\nproperty float z\nproperty float nx\nproperty float ny\nproperty float nz\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nelement face {nf}\nproperty list uchar int vertex_indices\nend_header\n",
        scene.spec.name,
        if what.is_empty() {
            String::new()
        } else {
            format!(" {what}")
        }
    );
    let verts: Vec<u8> = (0..nv)
        .into_par_iter()
        .flat_map_iter(|k| {
            let (i, j) = (k / n, k % n);
            let p = mesh.verts[k];
            let nn = mesh.normals[k];
            let a = scene
                .material
                .sample(i as f64 * step, scene.tube.theta(j), 0.5)
                .albedo;
            let enc = |x: f64| (x.clamp(0.0, 1.0).powf(1.0 / 2.2) * 255.0).round() as u8;
            let mut b = Vec::with_capacity(27);
            for v in [p.x, p.y, p.z, nn.x, nn.y, nn.z] {
                b.extend_from_slice(&(v as f32).to_le_bytes());
            }
            b.extend_from_slice(&[enc(a[0]), enc(a[1]), enc(a[2])]);
            b.into_iter()
        })
        .collect();
    let file = std::fs::File::create(path).map_err(io_err(path))?;
    let mut wr = std::io::BufWriter::new(file);
    let mut write = |bytes: &[u8]| wr.write_all(bytes).map_err(io_err(path));
    write(header.as_bytes())?;
    write(&verts)?;
    let mut face = Vec::with_capacity(13 * n * 2);
    for i in 0..rings - 1 {
        face.clear();
        for j in 0..n {
            let j1 = (j + 1) % n;
            let (a, b, c, d) = (i * n + j, (i + 1) * n + j, (i + 1) * n + j1, i * n + j1);
            // Same split as the renderer's triangles; counter-clockwise seen from the lumen.
            for tri in [[a, b, c], [a, c, d]] {
                face.push(3u8);
                for v in tri {
                    face.extend_from_slice(&(v as i32).to_le_bytes());
                }
            }
        }
        write(&face)?;
    }
    wr.flush().map_err(io_err(path))
}

/// Encodes `images/frame_%06d.png` into `video.mp4` (H.264, yuv420p, padded to even size).
pub fn encode_video(out: &Path, fps: f64) -> Result<(), SceneError> {
    let status = Command::new("ffmpeg")
        .args(["-y", "-v", "error", "-nostdin", "-framerate"])
        .arg(format!("{fps}"))
        .arg("-i")
        .arg(out.join("images").join("frame_%06d.png"))
        .args([
            "-vf",
            "pad=ceil(iw/2)*2:ceil(ih/2)*2",
            "-c:v",
            "libx264",
            "-pix_fmt",
            "yuv420p",
            "-crf",
            "18",
        ])
        .arg(out.join("video.mp4"))
        .output()
        .map_err(|e| {
            SceneError::Ffmpeg(format!(
                "cannot run ffmpeg (is it installed and on PATH?): {e}"
            ))
        })?;
    if !status.status.success() {
        return Err(SceneError::Ffmpeg(format!(
            "{}: {}",
            status.status,
            String::from_utf8_lossy(&status.stderr).trim()
        )));
    }
    Ok(())
}
