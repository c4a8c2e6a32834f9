use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use nalgebra::{Vector2, Vector3};

use endosfm_geometry::{format_g17, Camera, CameraModelId, Rigid3};

use crate::bytes::{push_g17, ByteReader, PutLe};
use crate::error::{Error, Result};
use crate::reconstruction::{
    Frame, Image, Point2D, Point3D, Reconstruction, Rig, SensorId, SensorType, TrackElement,
};

/// The on-disk flavour of a model.
///
/// COLMAP model files: `cameras`, `images`, `points3D` (and `rigs`, `frames` when present) in the
/// binary (`.bin`, little-endian) and text (`.txt`) formats, as COLMAP 4 reads and writes them.
///
/// Readers check every count against the bytes that remain, every id reference and both
/// directions of every observation; errors name the file, the record and the byte offset (binary)
/// or line (text). Writers emit only registered images (like COLMAP) and always write
/// `rigs`/`frames` too: COLMAP 3.x ignores those files and COLMAP 4 needs them to match the
/// images, which [`Reconstruction::rigs_and_frames_for_writing`] guarantees. Text numbers use 17
/// significant digits, so text models round-trip exactly. Each file is written to a temporary
/// name and renamed, so an interrupted write never leaves a truncated model file.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ModelFormat {
    /// `cameras.bin`, `images.bin`, `points3D.bin` (and `rigs.bin`, `frames.bin`).
    Binary,
    /// `cameras.txt`, `images.txt`, `points3D.txt` (and `rigs.txt`, `frames.txt`).
    Text,
}

/// The raw bytes of a binary model (what [`Reconstruction::from_binary_bytes`] parses; used by
/// the fuzz targets). `rigs` and `frames` are optional, as on disk.
#[derive(Debug, Clone, Default)]
pub struct BinaryModelBytes<'a> {
    /// Contents of `cameras.bin`.
    pub cameras: &'a [u8],
    /// Contents of `images.bin`.
    pub images: &'a [u8],
    /// Contents of `points3D.bin`.
    pub points3d: &'a [u8],
    /// Contents of `rigs.bin`, if the model has one.
    pub rigs: Option<&'a [u8]>,
    /// Contents of `frames.bin`, if the model has one.
    pub frames: Option<&'a [u8]>,
}

/// Which format the model in `dir` has: binary when `cameras.bin` exists, text when
/// `cameras.txt` does; `None` otherwise.
pub fn detect_format(dir: &Path) -> Option<ModelFormat> {
    if dir.join("cameras.bin").is_file() {
        Some(ModelFormat::Binary)
    } else if dir.join("cameras.txt").is_file() {
        Some(ModelFormat::Text)
    } else {
        None
    }
}

fn read_file(path: &Path) -> Result<Vec<u8>> {
    std::fs::read(path).map_err(|e| Error::io(path, e))
}

fn read_optional(path: &Path) -> Result<Option<Vec<u8>>> {
    match std::fs::read(path) {
        Ok(b) => Ok(Some(b)),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(Error::io(path, e)),
    }
}

fn write_atomic(path: &Path, data: &[u8]) -> Result<()> {
    let tmp = path.with_extension(format!(
        "{}.tmp",
        path.extension().and_then(|e| e.to_str()).unwrap_or("")
    ));
    std::fs::write(&tmp, data).map_err(|e| Error::io(&tmp, e))?;
    std::fs::rename(&tmp, path).map_err(|e| Error::io(path, e))
}

impl Reconstruction {
    /// Reads the model in `dir`, binary if `cameras.bin` exists, else text.
    pub fn read(dir: impl AsRef<Path>) -> Result<Self> {
        let dir = dir.as_ref();
        match detect_format(dir) {
            Some(ModelFormat::Binary) => Self::read_binary(dir),
            Some(ModelFormat::Text) => Self::read_text(dir),
            None => Err(Error::io(
                dir,
                std::io::Error::new(
                    std::io::ErrorKind::NotFound,
                    "no COLMAP model here (neither cameras.bin nor cameras.txt)",
                ),
            )),
        }
    }

    /// Writes the model to `dir` (created if missing) in `format`.
    pub fn write(&self, dir: impl AsRef<Path>, format: ModelFormat) -> Result<()> {
        match format {
            ModelFormat::Binary => self.write_binary(dir),
            ModelFormat::Text => self.write_text(dir),
        }
    }

    /// Reads `cameras.bin`, `images.bin`, `points3D.bin` (and `rigs.bin`, `frames.bin` if present).
    pub fn read_binary(dir: impl AsRef<Path>) -> Result<Self> {
        let dir = dir.as_ref();
        let cameras = read_file(&dir.join("cameras.bin"))?;
        let images = read_file(&dir.join("images.bin"))?;
        let points3d = read_file(&dir.join("points3D.bin"))?;
        let rigs = read_optional(&dir.join("rigs.bin"))?;
        let frames = read_optional(&dir.join("frames.bin"))?;
        let bytes = BinaryModelBytes {
            cameras: &cameras,
            images: &images,
            points3d: &points3d,
            rigs: rigs.as_deref(),
            frames: frames.as_deref(),
        };
        parse_binary(dir, &bytes)
    }

    /// Parses a binary model from memory; errors name files as if the model were in `dir`.
    pub fn from_binary_bytes(dir: impl AsRef<Path>, bytes: &BinaryModelBytes<'_>) -> Result<Self> {
        parse_binary(dir.as_ref(), bytes)
    }

    /// Writes `cameras.bin`, `images.bin`, `points3D.bin`, `rigs.bin`, `frames.bin` to `dir`.
    pub fn write_binary(&self, dir: impl AsRef<Path>) -> Result<()> {
        let dir = dir.as_ref();
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
        let files = self.to_binary_files();
        for (name, data) in files {
            write_atomic(&dir.join(name), &data)?;
        }
        Ok(())
    }

    /// The five binary files, in memory.
    pub fn to_binary_files(&self) -> Vec<(&'static str, Vec<u8>)> {
        let (rigs, frames) = self.rigs_and_frames_for_writing();
        let mut out = Vec::new();

        let mut b = Vec::new();
        b.put_u64(rigs.len() as u64);
        for rig in rigs.values() {
            b.put_u32(rig.rig_id);
            let n = rig.ref_sensor.is_some() as u32 + rig.sensors.len() as u32;
            b.put_u32(n);
            if let Some(r) = rig.ref_sensor {
                b.put_i32(r.sensor_type.id());
                b.put_u32(r.id);
            }
            for (s, pose) in &rig.sensors {
                b.put_i32(s.sensor_type.id());
                b.put_u32(s.id);
                b.put_u8(pose.is_some() as u8);
                if let Some(p) = pose {
                    put_pose(&mut b, p);
                }
            }
        }
        out.push(("rigs.bin", b));

        let mut b = Vec::new();
        b.put_u64(self.cameras.len() as u64);
        for (&id, c) in &self.cameras {
            b.put_u32(id);
            b.put_i32(c.model.id());
            b.put_u64(c.width);
            b.put_u64(c.height);
            for &p in &c.params {
                b.put_f64(p);
            }
        }
        out.push(("cameras.bin", b));

        let mut b = Vec::new();
        b.put_u64(frames.len() as u64);
        for f in frames.values() {
            b.put_u32(f.frame_id);
            b.put_u32(f.rig_id);
            put_pose(&mut b, &f.rig_from_world.unwrap_or_else(Rigid3::identity));
            b.put_u32(f.data_ids.len() as u32);
            for (s, id) in &f.data_ids {
                b.put_i32(s.sensor_type.id());
                b.put_u32(s.id);
                b.put_u64(*id);
            }
        }
        out.push(("frames.bin", b));

        let mut b = Vec::new();
        let registered: Vec<&Image> = self
            .images()
            .values()
            .filter(|i| i.is_registered())
            .collect();
        b.put_u64(registered.len() as u64);
        for image in registered {
            b.put_u32(image.image_id);
            put_pose(&mut b, image.cam_from_world.as_ref().expect("registered"));
            b.put_u32(image.camera_id);
            b.extend_from_slice(image.name.as_bytes());
            b.put_u8(0);
            b.put_u64(image.points2d.len() as u64);
            for p in &image.points2d {
                b.put_f64(p.xy.x);
                b.put_f64(p.xy.y);
                b.put_u64(p.point3d_id.unwrap_or(u64::MAX));
            }
        }
        out.push(("images.bin", b));

        let mut b = Vec::new();
        b.put_u64(self.points3d().len() as u64);
        for (&id, p) in self.points3d() {
            b.put_u64(id);
            for k in 0..3 {
                b.put_f64(p.xyz[k]);
            }
            for k in 0..3 {
                b.put_u8(p.color[k]);
            }
            b.put_f64(p.error);
            b.put_u64(p.track.len() as u64);
            for el in &p.track {
                b.put_u32(el.image_id);
                b.put_u32(el.point2d_idx);
            }
        }
        out.push(("points3D.bin", b));
        out
    }

    /// Reads `cameras.txt`, `images.txt`, `points3D.txt` (and `rigs.txt`, `frames.txt` if present).
    pub fn read_text(dir: impl AsRef<Path>) -> Result<Self> {
        let dir = dir.as_ref();
        let text = |name: &str| -> Result<(PathBuf, String)> {
            let p = dir.join(name);
            let bytes = read_file(&p)?;
            let s = String::from_utf8(bytes).map_err(|e| {
                Error::corrupt(
                    &p,
                    "file",
                    e.utf8_error().valid_up_to() as u64,
                    "not UTF-8 text",
                )
            })?;
            Ok((p, s))
        };
        let optional = |name: &str| -> Result<Option<(PathBuf, String)>> {
            if dir.join(name).is_file() {
                text(name).map(Some)
            } else {
                Ok(None)
            }
        };
        let cameras = text("cameras.txt")?;
        let images = text("images.txt")?;
        let points = text("points3D.txt")?;
        let rigs = optional("rigs.txt")?;
        let frames = optional("frames.txt")?;
        parse_text(cameras, images, points, rigs, frames)
    }

    /// Writes `cameras.txt`, `images.txt`, `points3D.txt`, `rigs.txt`, `frames.txt` to `dir`.
    pub fn write_text(&self, dir: impl AsRef<Path>) -> Result<()> {
        let dir = dir.as_ref();
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
        for (name, data) in self.to_text_files()? {
            write_atomic(&dir.join(name), data.as_bytes())?;
        }
        Ok(())
    }

    /// The five text files, in memory.
    /// Fails when an image name contains whitespace: COLMAP's text reader stops at the first
    /// space, so such a model would not load back (the binary format has no such limit).
    pub fn to_text_files(&self) -> Result<Vec<(&'static str, String)>> {
        if let Some(i) = self
            .images()
            .values()
            .find(|i| i.is_registered() && i.name.contains(char::is_whitespace))
        {
            return Err(Error::Invalid(format!(
                "image {} is named '{}': COLMAP text models cannot hold names with whitespace (use the binary format)",
                i.image_id, i.name
            )));
        }
        let g = format_g17;
        let pose = push_pose_text;
        let (rigs, frames) = self.rigs_and_frames_for_writing();
        let mut out = Vec::new();

        let mut s = String::new();
        s.push_str("# Rig calib list with one line of data per calib:\n");
        s.push_str("#   RIG_ID, NUM_SENSORS, REF_SENSOR_TYPE, REF_SENSOR_ID, SENSORS[] as (SENSOR_TYPE, SENSOR_ID, HAS_POSE, [QW, QX, QY, QZ, TX, TY, TZ])\n");
        let _ = writeln!(s, "# Number of rigs: {}", rigs.len());
        for rig in rigs.values() {
            let n = rig.ref_sensor.is_some() as usize + rig.sensors.len();
            let _ = write!(s, "{} {}", rig.rig_id, n);
            if let Some(r) = rig.ref_sensor {
                let _ = write!(s, " {} {}", r.sensor_type.name(), r.id);
            }
            for (sensor, p) in &rig.sensors {
                let _ = write!(
                    s,
                    " {} {} {}",
                    sensor.sensor_type.name(),
                    sensor.id,
                    p.is_some() as u8
                );
                if let Some(p) = p {
                    s.push(' ');
                    pose(&mut s, p);
                }
            }
            s.push('\n');
        }
        out.push(("rigs.txt", s));

        let mut s = String::new();
        s.push_str("# Camera list with one line of data per camera:\n");
        s.push_str("#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n");
        let _ = writeln!(s, "# Number of cameras: {}", self.cameras.len());
        for (id, c) in &self.cameras {
            let _ = write!(s, "{id} {} {} {}", c.model.name(), c.width, c.height);
            for &p in &c.params {
                let _ = write!(s, " {}", g(p));
            }
            s.push('\n');
        }
        out.push(("cameras.txt", s));

        let mut s = String::new();
        s.push_str("# Frame list with one line of data per frame:\n");
        s.push_str("#   FRAME_ID, RIG_ID, RIG_FROM_WORLD[QW, QX, QY, QZ, TX, TY, TZ], NUM_DATA_IDS, DATA_IDS[] as (SENSOR_TYPE, SENSOR_ID, DATA_ID)\n");
        let _ = writeln!(s, "# Number of frames: {}", frames.len());
        for f in frames.values() {
            let _ = write!(s, "{} {} ", f.frame_id, f.rig_id);
            pose(&mut s, &f.rig_from_world.unwrap_or_else(Rigid3::identity));
            let _ = write!(s, " {}", f.data_ids.len());
            for (sensor, id) in &f.data_ids {
                let _ = write!(s, " {} {} {}", sensor.sensor_type.name(), sensor.id, id);
            }
            s.push('\n');
        }
        out.push(("frames.txt", s));

        out.push(("images.txt", self.images_text()));
        out.push(("points3D.txt", self.points_text()));
        Ok(out)
    }

    /// images.txt: the registered images, two lines each.
    fn images_text(&self) -> String {
        let g = format_g17;
        let pose = push_pose_text;
        let mut scratch = String::new();
        let mut s = String::new();
        s.push_str("# Image list with two lines of data per image:\n");
        s.push_str("#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n");
        s.push_str("#   POINTS2D[] as (X, Y, POINT3D_ID)\n");
        let registered: Vec<&Image> = self
            .images()
            .values()
            .filter(|i| i.is_registered())
            .collect();
        let mean_obs = if registered.is_empty() {
            0.0
        } else {
            registered.iter().map(|i| i.num_points3d()).sum::<usize>() as f64
                / registered.len() as f64
        };
        let _ = writeln!(
            s,
            "# Number of images: {}, mean observations per image: {}",
            registered.len(),
            g(mean_obs)
        );
        for image in registered {
            let _ = write!(s, "{} ", image.image_id);
            pose(&mut s, image.cam_from_world.as_ref().expect("registered"));
            let _ = writeln!(s, " {} {}", image.camera_id, image.name);
            // COLMAP ends every (X, Y, POINT3D_ID) triple with a space.
            for p in &image.points2d {
                push_g17(&mut s, p.xy.x, &mut scratch);
                s.push(' ');
                push_g17(&mut s, p.xy.y, &mut scratch);
                match p.point3d_id {
                    Some(id) => {
                        let _ = write!(s, " {id} ");
                    }
                    None => s.push_str(" -1 "),
                }
            }
            s.push('\n');
        }
        s
    }

    /// points3D.txt: one line per point with its track.
    fn points_text(&self) -> String {
        let g = format_g17;
        let mut scratch = String::new();
        let mut s = String::new();
        s.push_str("# 3D point list with one line of data per point:\n");
        s.push_str("#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n");
        let _ = writeln!(
            s,
            "# Number of points: {}, mean track length: {}",
            self.points3d().len(),
            g(self.mean_track_length())
        );
        for (id, p) in self.points3d() {
            let _ = write!(s, "{id}");
            for v in [p.xyz.x, p.xyz.y, p.xyz.z] {
                s.push(' ');
                push_g17(&mut s, v, &mut scratch);
            }
            let _ = write!(s, " {} {} {} ", p.color[0], p.color[1], p.color[2]);
            push_g17(&mut s, p.error, &mut scratch);
            for el in &p.track {
                let _ = write!(s, " {} {}", el.image_id, el.point2d_idx);
            }
            s.push('\n');
        }
        s
    }
}

/// `QW QX QY QZ TX TY TZ` of a pose as the text files write it (17 significant digits).
fn push_pose_text(s: &mut String, p: &Rigid3) {
    let g = format_g17;
    let q = p.qvec_wxyz();
    let t = p.tvec();
    let _ = write!(
        s,
        "{} {} {} {} {} {} {}",
        g(q[0]),
        g(q[1]),
        g(q[2]),
        g(q[3]),
        g(t[0]),
        g(t[1]),
        g(t[2])
    );
}

fn put_pose(b: &mut Vec<u8>, p: &Rigid3) {
    for v in p.qvec_wxyz() {
        b.put_f64(v);
    }
    for v in p.tvec() {
        b.put_f64(v);
    }
}

fn read_pose(r: &mut ByteReader<'_>, what: &str) -> Result<Rigid3> {
    let at = r.offset();
    let mut q = [0.0; 4];
    for v in &mut q {
        *v = r.f64(what)?;
    }
    let mut t = [0.0; 3];
    for v in &mut t {
        *v = r.f64(what)?;
    }
    pose_from(q, t).map_err(|m| r.error_at(at, format!("{what}: {m}")))
}

fn pose_from(q: [f64; 4], t: [f64; 3]) -> std::result::Result<Rigid3, String> {
    let norm = q.iter().map(|v| v * v).sum::<f64>().sqrt();
    if !norm.is_finite() || norm < 1e-12 || t.iter().any(|v| !v.is_finite()) {
        return Err(format!(
            "invalid pose (quaternion {q:?}, translation {t:?})"
        ));
    }
    Ok(rigid_from_colmap_exact(q, t))
}

/// Like [`Rigid3::from_colmap`] but keeps an already unit quaternion bit for bit (COLMAP stores
/// what it reads without renormalising, so read-write cycles must not change the last digit).
pub(crate) fn rigid_from_colmap_exact(q: [f64; 4], t: [f64; 3]) -> Rigid3 {
    let quat = nalgebra::Quaternion::new(q[0], q[1], q[2], q[3]);
    if (quat.norm() - 1.0).abs() < 1e-12 {
        Rigid3::new(
            nalgebra::UnitQuaternion::new_unchecked(quat),
            Vector3::new(t[0], t[1], t[2]),
        )
    } else {
        Rigid3::from_colmap(q, t)
    }
}

fn check_end(r: &ByteReader<'_>) -> Result<()> {
    if r.is_empty() {
        Ok(())
    } else {
        Err(r.error(format!(
            "{} trailing bytes after the last record",
            r.remaining()
        )))
    }
}

/// A binary model: each file in the order its records reference the others (rigs before
/// cameras and frames, cameras before images, images before points3D).
fn parse_binary(dir: &Path, bytes: &BinaryModelBytes<'_>) -> Result<Reconstruction> {
    let mut rec = Reconstruction::new();
    if let Some(data) = bytes.rigs {
        read_rigs_bin(&mut rec, &dir.join("rigs.bin"), data)?;
    }
    read_cameras_bin(&mut rec, &dir.join("cameras.bin"), bytes.cameras)?;
    if let Some(data) = bytes.frames {
        read_frames_bin(&mut rec, &dir.join("frames.bin"), data)?;
    }
    let images_path = dir.join("images.bin");
    let image_offsets = read_images_bin(&mut rec, &images_path, bytes.images)?;
    let links_seen = read_points3d_bin(&mut rec, &dir.join("points3D.bin"), bytes.points3d)?;
    if let Some((id, idx, pid)) = observation_missing_from_track(&rec, links_seen) {
        let (i, off) = image_offsets[&id];
        return Err(Error::corrupt(
            &images_path,
            format!("image {} of {} (image_id {id})", i + 1, image_offsets.len()),
            off,
            format!(
                "2D point {idx} references 3D point {pid}, which points3D.bin does not list it in"
            ),
        ));
    }
    Ok(rec)
}

/// One binary model file: a u64 record count, the records, nothing after them. `record` reads
/// record `i`; the reader names it in errors as `kind` i + 1 of the count.
fn for_each_record(
    path: &Path,
    data: &[u8],
    count_what: &str,
    min_record_bytes: usize,
    kind: &'static str,
    mut record: impl FnMut(&mut ByteReader<'_>, u64) -> Result<()>,
) -> Result<()> {
    let mut r = ByteReader::new(data, path);
    let n = r.count(count_what, min_record_bytes)?;
    for i in 0..n {
        r.set_record(kind, i, n);
        record(&mut r, i)?;
    }
    check_end(&r)
}

/// rigs.bin: u64 count, then per rig: u32 rig_id, u32 num_sensors, the reference sensor
/// (i32 type, u32 id) when num_sensors > 0, and per further sensor: i32 type, u32 id,
/// u8 has_pose, [sensor_from_rig pose].
fn read_rigs_bin(rec: &mut Reconstruction, path: &Path, data: &[u8]) -> Result<()> {
    for_each_record(path, data, "number of rigs", 8, "rig", |r, _| {
        let rig = read_rig_bin(r)?;
        let rig_id = rig.rig_id;
        if rec.rigs.insert(rig_id, rig).is_some() {
            return Err(r.error(format!("duplicate rig_id {rig_id}")));
        }
        Ok(())
    })
}

fn read_rig_bin(r: &mut ByteReader<'_>) -> Result<Rig> {
    let rig_id = r.u32("rig_id")?;
    let at = r.offset();
    let num_sensors = r.u32("number of sensors")?;
    if num_sensors as usize > r.remaining() / 8 {
        return Err(r.error_at(
            at,
            format!("number of sensors {num_sensors} exceeds the remaining data"),
        ));
    }
    let mut rig = Rig {
        rig_id,
        ref_sensor: None,
        sensors: Vec::new(),
    };
    if num_sensors > 0 {
        let t = r.i32("reference sensor type")?;
        let id = r.u32("reference sensor id")?;
        rig.ref_sensor = Some(SensorId {
            sensor_type: SensorType::from_id(t),
            id,
        });
    }
    for _ in 1..num_sensors.max(1) {
        let t = r.i32("sensor type")?;
        let id = r.u32("sensor id")?;
        let has_pose = r.u8("has_pose")?;
        let pose = if has_pose != 0 {
            Some(read_pose(r, "sensor_from_rig")?)
        } else {
            None
        };
        rig.sensors.push((
            SensorId {
                sensor_type: SensorType::from_id(t),
                id,
            },
            pose,
        ));
    }
    Ok(rig)
}

/// cameras.bin: u64 count, then per camera: u32 camera_id, i32 model, u64 width, u64 height,
/// f64 params (as many as the model takes).
fn read_cameras_bin(rec: &mut Reconstruction, path: &Path, data: &[u8]) -> Result<()> {
    for_each_record(path, data, "number of cameras", 24, "camera", |r, _| {
        let start = r.offset();
        let (id, camera) = read_camera_bin(r)?;
        if rec.cameras.insert(id, camera).is_some() {
            return Err(r.error_at(start, format!("duplicate camera_id {id}")));
        }
        Ok(())
    })
}

fn read_camera_bin(r: &mut ByteReader<'_>) -> Result<(u32, Camera)> {
    let start = r.offset();
    let id = r.u32("camera_id")?;
    let model_at = r.offset();
    let model_id = r.i32("model")?;
    let model = CameraModelId::from_id(model_id)
        .ok_or_else(|| r.error_at(model_at, format!("unknown camera model id {model_id}")))?;
    let size_at = r.offset();
    let width = r.u64("width")?;
    let height = r.u64("height")?;
    if width == 0 || height == 0 {
        return Err(r.error_at(
            size_at,
            format!(
                "camera_id {id}: image size {width}x{height} is empty (width and height must be positive)"
            ),
        ));
    }
    let mut params = Vec::with_capacity(model.num_params());
    for _ in 0..model.num_params() {
        params.push(r.f64("params")?);
    }
    let camera =
        Camera::new(model, width, height, params).map_err(|e| r.error_at(start, e.to_string()))?;
    Ok((id, camera))
}

/// frames.bin: u64 count, then per frame: u32 frame_id, u32 rig_id, rig_from_world pose,
/// u32 num_data_ids, and per data id: i32 sensor type, u32 sensor id, u64 data id.
fn read_frames_bin(rec: &mut Reconstruction, path: &Path, data: &[u8]) -> Result<()> {
    for_each_record(path, data, "number of frames", 68, "frame", |r, _| {
        let start = r.offset();
        let frame = read_frame_bin(r)?;
        let (frame_id, rig_id) = (frame.frame_id, frame.rig_id);
        if !rec.rigs.contains_key(&rig_id) {
            return Err(r.error_at(
                start,
                format!("frame {frame_id} references rig {rig_id}, not in rigs.bin"),
            ));
        }
        if rec.frames.insert(frame_id, frame).is_some() {
            return Err(r.error_at(start, format!("duplicate frame_id {frame_id}")));
        }
        Ok(())
    })
}

fn read_frame_bin(r: &mut ByteReader<'_>) -> Result<Frame> {
    let frame_id = r.u32("frame_id")?;
    let rig_id = r.u32("rig_id")?;
    let pose = read_pose(r, "rig_from_world")?;
    let at = r.offset();
    let nd = r.u32("number of data ids")?;
    if nd as usize > r.remaining() / 16 {
        return Err(r.error_at(
            at,
            format!("number of data ids {nd} exceeds the remaining data"),
        ));
    }
    let mut data_ids = Vec::with_capacity(nd as usize);
    for _ in 0..nd {
        let t = r.i32("sensor type")?;
        let id = r.u32("sensor id")?;
        let data_id = r.u64("data id")?;
        data_ids.push((
            SensorId {
                sensor_type: SensorType::from_id(t),
                id,
            },
            data_id,
        ));
    }
    Ok(Frame {
        frame_id,
        rig_id,
        rig_from_world: Some(pose),
        data_ids,
    })
}

/// images.bin: u64 count, then per image: u32 image_id, cam_from_world pose, u32 camera_id,
/// NUL-terminated name, u64 num_points2D, and per 2D point: f64 x, f64 y, u64 point3D_id
/// (u64::MAX for none). Returns each image's (record index, byte offset), for later errors.
fn read_images_bin(
    rec: &mut Reconstruction,
    path: &Path,
    data: &[u8],
) -> Result<BTreeMap<u32, (u64, u64)>> {
    let mut image_offsets = BTreeMap::new();
    for_each_record(path, data, "number of images", 73, "image", |r, i| {
        let start = r.offset();
        let image = read_image_bin(r, &rec.cameras)?;
        let id = image.image_id;
        if image_offsets.insert(id, (i, start)).is_some() {
            return Err(r.error_at(start, format!("duplicate image_id {id}")));
        }
        rec.insert_image_unchecked(image);
        Ok(())
    })?;
    Ok(image_offsets)
}

fn read_image_bin(r: &mut ByteReader<'_>, cameras: &BTreeMap<u32, Camera>) -> Result<Image> {
    let id = r.u32("image_id")?;
    let pose = read_pose(r, "cam_from_world")?;
    let cam_at = r.offset();
    let camera_id = r.u32("camera_id")?;
    if !cameras.contains_key(&camera_id) {
        return Err(r.error_at(
            cam_at,
            format!("image {id} references camera {camera_id}, not in cameras.bin"),
        ));
    }
    let name = r.cstring("name")?;
    let np = r.count("number of 2D points", 24)?;
    let mut points2d = Vec::with_capacity(np as usize);
    for _ in 0..np {
        let x = r.f64("x")?;
        let y = r.f64("y")?;
        let pid = r.u64("point3D_id")?;
        points2d.push(Point2D {
            xy: Vector2::new(x, y),
            point3d_id: (pid != u64::MAX).then_some(pid),
        });
    }
    Ok(Image {
        image_id: id,
        camera_id,
        name,
        cam_from_world: Some(pose),
        points2d,
    })
}

/// points3D.bin: u64 count, then per point: u64 point3D_id, f64 xyz[3], u8 rgb[3], f64 error,
/// u64 track length, and per track element: u32 image_id, u32 point2D_idx. Returns the number
/// of track elements read (each checked to link back to its 2D point).
fn read_points3d_bin(rec: &mut Reconstruction, path: &Path, data: &[u8]) -> Result<u64> {
    let mut links_seen: u64 = 0;
    for_each_record(path, data, "number of 3D points", 51, "3D point", |r, _| {
        let start = r.offset();
        let (id, point) = read_point3d_bin(r, rec)?;
        let mut sorted = point.track.clone();
        sorted.sort_unstable();
        if sorted.windows(2).any(|w| w[0] == w[1]) {
            return Err(r.error_at(start, format!("3D point {id}: duplicate track element")));
        }
        links_seen += point.track.len() as u64;
        if rec.point3d(id).is_some() {
            return Err(r.error_at(start, format!("duplicate point3D_id {id}")));
        }
        rec.insert_point3d_unchecked(id, point);
        Ok(())
    })?;
    Ok(links_seen)
}

fn read_point3d_bin(r: &mut ByteReader<'_>, rec: &Reconstruction) -> Result<(u64, Point3D)> {
    let id = r.u64("point3D_id")?;
    let mut xyz = Vector3::zeros();
    for k in 0..3 {
        xyz[k] = r.f64("xyz")?;
    }
    let mut color = [0u8; 3];
    for c in &mut color {
        *c = r.u8("rgb")?;
    }
    let error = r.f64("error")?;
    let nt = r.count("track length", 8)?;
    let mut track = Vec::with_capacity(nt as usize);
    for _ in 0..nt {
        let at = r.offset();
        let image_id = r.u32("track image_id")?;
        let point2d_idx = r.u32("track point2D_idx")?;
        if !links_back(rec, id, image_id, point2d_idx) {
            return Err(r.error_at(
                at,
                format!("3D point {id}: track element (image {image_id}, point2D {point2d_idx}) is not a 2D point of images.bin that references this point"),
            ));
        }
        track.push(TrackElement {
            image_id,
            point2d_idx,
        });
    }
    Ok((
        id,
        Point3D {
            xyz,
            color,
            error,
            track,
        },
    ))
}

/// Whether 2D point `point2d_idx` of image `image_id` exists and references 3D point `id`.
fn links_back(rec: &Reconstruction, id: u64, image_id: u32, point2d_idx: u32) -> bool {
    rec.image(image_id)
        .and_then(|im| im.points2d.get(point2d_idx as usize))
        .is_some_and(|p| p.point3d_id == Some(id))
}

/// The first 2D point (image id, index, 3D point id) whose 3D point does not list it in its
/// track. Every track element was checked to link back while reading, so there is one exactly
/// when the images hold more links than the `links_seen` track elements.
fn observation_missing_from_track(
    rec: &Reconstruction,
    links_seen: u64,
) -> Option<(u32, usize, u64)> {
    let total_links: u64 = rec.images().values().map(|i| i.num_points3d() as u64).sum();
    if total_links == links_seen {
        return None;
    }
    for (&id, image) in rec.images() {
        for (idx, p) in image.points2d.iter().enumerate() {
            let Some(pid) = p.point3d_id else { continue };
            let in_track = rec.point3d(pid).is_some_and(|pt| {
                pt.track
                    .iter()
                    .any(|e| e.image_id == id && e.point2d_idx as usize == idx)
            });
            if !in_track {
                return Some((id, idx, pid));
            }
        }
    }
    None
}

struct Lines<'a> {
    path: &'a Path,
    iter: std::iter::Enumerate<std::str::Lines<'a>>,
}

impl<'a> Lines<'a> {
    fn new(path: &'a Path, text: &'a str) -> Self {
        Lines {
            path,
            iter: text.lines().enumerate(),
        }
    }
    /// Next non-empty, non-comment line with its 1-based number.
    fn next_data(&mut self) -> Option<(usize, &'a str)> {
        for (i, l) in self.iter.by_ref() {
            let t = l.trim();
            if !t.is_empty() && !t.starts_with('#') {
                return Some((i + 1, t));
            }
        }
        None
    }
    /// The very next line (images.txt's 2D-point line may be empty).
    fn next_raw(&mut self) -> Option<(usize, &'a str)> {
        self.iter.next().map(|(i, l)| (i + 1, l.trim()))
    }
}

struct Tokens<'a> {
    path: &'a Path,
    line: usize,
    record: String,
    it: std::str::SplitWhitespace<'a>,
}

impl<'a> Tokens<'a> {
    fn err(&self, m: impl Into<String>) -> Error {
        Error::text(self.path, self.line, self.record.clone(), m)
    }
    fn next_str(&mut self, what: &str) -> Result<&'a str> {
        self.it
            .next()
            .ok_or_else(|| self.err(format!("missing {what}")))
    }
    fn parse<T: std::str::FromStr>(&mut self, what: &str) -> Result<T> {
        let s = self.next_str(what)?;
        s.parse().map_err(|_| self.err(format!("bad {what} '{s}'")))
    }
    /// Parses the record's id and adds it to the record's name (`rig` becomes `rig 3`).
    fn record_id<T: std::str::FromStr + std::fmt::Display>(&mut self, what: &str) -> Result<T> {
        let id: T = self.parse(what)?;
        self.record = format!("{} {id}", self.record);
        Ok(id)
    }
    fn pose(&mut self, what: &str) -> Result<Rigid3> {
        let mut q = [0.0; 4];
        for v in &mut q {
            *v = self.parse(what)?;
        }
        let mut t = [0.0; 3];
        for v in &mut t {
            *v = self.parse(what)?;
        }
        pose_from(q, t).map_err(|m| self.err(format!("{what}: {m}")))
    }
    fn sensor(&mut self) -> Result<SensorId> {
        let t = self.next_str("sensor type")?;
        let sensor_type =
            SensorType::from_name(t).ok_or_else(|| self.err(format!("bad sensor type '{t}'")))?;
        Ok(SensorId {
            sensor_type,
            id: self.parse("sensor id")?,
        })
    }
    fn end(&mut self) -> Result<()> {
        match self.it.next() {
            None => Ok(()),
            Some(t) => Err(self.err(format!("unexpected extra value '{t}'"))),
        }
    }
}

fn tokens<'a>(path: &'a Path, line: usize, record: String, text: &'a str) -> Tokens<'a> {
    Tokens {
        path,
        line,
        record,
        it: text.split_whitespace(),
    }
}

type TextFile = (PathBuf, String);

/// A text model, in the same order as [`parse_binary`]. Lines that are empty or start with `#`
/// are comments.
fn parse_text(
    cameras: TextFile,
    images: TextFile,
    points: TextFile,
    rigs: Option<TextFile>,
    frames: Option<TextFile>,
) -> Result<Reconstruction> {
    let mut rec = Reconstruction::new();
    if let Some((path, text)) = &rigs {
        read_rigs_txt(&mut rec, path, text)?;
    }
    read_cameras_txt(&mut rec, &cameras.0, &cameras.1)?;
    if let Some((path, text)) = &frames {
        read_frames_txt(&mut rec, path, text)?;
    }
    let (images_path, text) = &images;
    let image_lines = read_images_txt(&mut rec, images_path, text)?;
    let links_seen = read_points3d_txt(&mut rec, &points.0, &points.1)?;
    if let Some((id, idx, pid)) = observation_missing_from_track(&rec, links_seen) {
        return Err(Error::text(
            images_path,
            image_lines[&id] + 1,
            format!("2D points of image {id}"),
            format!(
                "2D point {idx} references 3D point {pid}, which points3D.txt does not list it in"
            ),
        ));
    }
    Ok(rec)
}

/// A text model file of one record per data line (all but images.txt): `record` parses the
/// tokens of each, which name the record `kind` until it has read the record's id.
fn for_each_line(
    path: &Path,
    text: &str,
    kind: &str,
    mut record: impl FnMut(&mut Tokens<'_>) -> Result<()>,
) -> Result<()> {
    let mut lines = Lines::new(path, text);
    while let Some((ln, l)) = lines.next_data() {
        record(&mut tokens(path, ln, kind.into(), l))?;
    }
    Ok(())
}

/// rigs.txt, one line per rig: RIG_ID NUM_SENSORS [REF_SENSOR_TYPE REF_SENSOR_ID] then per
/// further sensor SENSOR_TYPE SENSOR_ID HAS_POSE [QW QX QY QZ TX TY TZ].
fn read_rigs_txt(rec: &mut Reconstruction, path: &Path, text: &str) -> Result<()> {
    for_each_line(path, text, "rig", |t| {
        let rig = rig_txt(t)?;
        let rig_id = rig.rig_id;
        if rec.rigs.insert(rig_id, rig).is_some() {
            return Err(t.err(format!("duplicate rig id {rig_id}")));
        }
        Ok(())
    })
}

fn rig_txt(t: &mut Tokens<'_>) -> Result<Rig> {
    let rig_id: u32 = t.record_id("RIG_ID")?;
    let n: u32 = t.parse("NUM_SENSORS")?;
    let mut rig = Rig {
        rig_id,
        ref_sensor: None,
        sensors: Vec::new(),
    };
    if n > 0 {
        rig.ref_sensor = Some(t.sensor()?);
    }
    for _ in 1..n.max(1) {
        let s = t.sensor()?;
        let has: u8 = t.parse("HAS_POSE")?;
        let pose = if has != 0 {
            Some(t.pose("sensor_from_rig")?)
        } else {
            None
        };
        rig.sensors.push((s, pose));
    }
    t.end()?;
    Ok(rig)
}

/// cameras.txt, one line per camera: CAMERA_ID MODEL WIDTH HEIGHT PARAMS[].
fn read_cameras_txt(rec: &mut Reconstruction, path: &Path, text: &str) -> Result<()> {
    for_each_line(path, text, "camera", |t| {
        let (id, camera) = camera_txt(t)?;
        if rec.cameras.insert(id, camera).is_some() {
            return Err(t.err(format!("duplicate camera id {id}")));
        }
        Ok(())
    })
}

fn camera_txt(t: &mut Tokens<'_>) -> Result<(u32, Camera)> {
    let id: u32 = t.record_id("CAMERA_ID")?;
    let model_name = t.next_str("MODEL")?;
    let model: CameraModelId = model_name
        .parse()
        .map_err(|_| t.err(format!("unknown camera model '{model_name}'")))?;
    let width: u64 = t.parse("WIDTH")?;
    let height: u64 = t.parse("HEIGHT")?;
    if width == 0 || height == 0 {
        return Err(t.err(format!(
            "image size {width}x{height} is empty (width and height must be positive)"
        )));
    }
    let mut params = Vec::new();
    for _ in 0..model.num_params() {
        params.push(t.parse::<f64>("PARAMS")?);
    }
    t.end()?;
    let camera = Camera::new(model, width, height, params).map_err(|e| t.err(e.to_string()))?;
    Ok((id, camera))
}

/// frames.txt, one line per frame: FRAME_ID RIG_ID QW QX QY QZ TX TY TZ NUM_DATA_IDS then per
/// data id SENSOR_TYPE SENSOR_ID DATA_ID.
fn read_frames_txt(rec: &mut Reconstruction, path: &Path, text: &str) -> Result<()> {
    for_each_line(path, text, "frame", |t| {
        let frame = frame_txt(t)?;
        let (frame_id, rig_id) = (frame.frame_id, frame.rig_id);
        if !rec.rigs.contains_key(&rig_id) {
            return Err(t.err(format!("rig {rig_id} is not in rigs.txt")));
        }
        if rec.frames.insert(frame_id, frame).is_some() {
            return Err(t.err(format!("duplicate frame id {frame_id}")));
        }
        Ok(())
    })
}

fn frame_txt(t: &mut Tokens<'_>) -> Result<Frame> {
    let frame_id: u32 = t.record_id("FRAME_ID")?;
    let rig_id: u32 = t.parse("RIG_ID")?;
    let pose = t.pose("RIG_FROM_WORLD")?;
    let n: u32 = t.parse("NUM_DATA_IDS")?;
    let mut data_ids = Vec::new();
    for _ in 0..n {
        let s = t.sensor()?;
        data_ids.push((s, t.parse::<u64>("DATA_ID")?));
    }
    t.end()?;
    Ok(Frame {
        frame_id,
        rig_id,
        rig_from_world: Some(pose),
        data_ids,
    })
}

/// images.txt, two lines per image: IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME, then the
/// 2D points as (X Y POINT3D_ID) triples (POINT3D_ID -1 for none; the line may be empty).
/// Returns each image's line number, for later errors.
fn read_images_txt(
    rec: &mut Reconstruction,
    path: &Path,
    text: &str,
) -> Result<BTreeMap<u32, usize>> {
    let mut lines = Lines::new(path, text);
    let mut image_lines = BTreeMap::new();
    while let Some((ln, l)) = lines.next_data() {
        let image = image_txt(&mut lines, ln, l, &rec.cameras)?;
        let id = image.image_id;
        if image_lines.insert(id, ln).is_some() {
            return Err(Error::text(
                path,
                ln,
                format!("image {id}"),
                "duplicate image id",
            ));
        }
        rec.insert_image_unchecked(image);
    }
    Ok(image_lines)
}

/// One image from its first line `l` (line `ln`) and the 2D-point line that follows it.
fn image_txt(
    lines: &mut Lines<'_>,
    ln: usize,
    l: &str,
    cameras: &BTreeMap<u32, Camera>,
) -> Result<Image> {
    let path = lines.path;
    let mut t = tokens(path, ln, "image".into(), l);
    let id: u32 = t.record_id("IMAGE_ID")?;
    let pose = t.pose("QW QX QY QZ TX TY TZ")?;
    let camera_id: u32 = t.parse("CAMERA_ID")?;
    // COLMAP reads the name up to the first whitespace.
    let name = t.next_str("NAME")?.to_string();
    if !cameras.contains_key(&camera_id) {
        return Err(t.err(format!("camera {camera_id} is not in cameras.txt")));
    }
    let (pln, pl) = lines.next_raw().unwrap_or((ln + 1, ""));
    let mut t = tokens(path, pln, format!("2D points of image {id}"), pl);
    let mut points2d = Vec::new();
    while let Some(xs) = t.it.next() {
        let x: f64 = xs.parse().map_err(|_| t.err(format!("bad X '{xs}'")))?;
        let y: f64 = t.parse("Y")?;
        let pid: i64 = t.parse("POINT3D_ID")?;
        let point3d_id = match pid {
            -1 => None,
            p if p >= 0 => Some(p as u64),
            p => return Err(t.err(format!("bad POINT3D_ID {p}"))),
        };
        points2d.push(Point2D {
            xy: Vector2::new(x, y),
            point3d_id,
        });
    }
    Ok(Image {
        image_id: id,
        camera_id,
        name,
        cam_from_world: Some(pose),
        points2d,
    })
}

/// points3D.txt, one line per point: POINT3D_ID X Y Z R G B ERROR then the track as
/// (IMAGE_ID POINT2D_IDX) pairs. Returns the number of track elements read (each checked to
/// link back to its 2D point).
fn read_points3d_txt(rec: &mut Reconstruction, path: &Path, text: &str) -> Result<u64> {
    let mut links_seen = 0u64;
    for_each_line(path, text, "3D point", |t| {
        let (id, point) = point3d_txt(t, rec)?;
        if rec.point3d(id).is_some() {
            return Err(t.err("duplicate 3D point id"));
        }
        links_seen += point.track.len() as u64;
        rec.insert_point3d_unchecked(id, point);
        Ok(())
    })?;
    Ok(links_seen)
}

fn point3d_txt(t: &mut Tokens<'_>, rec: &Reconstruction) -> Result<(u64, Point3D)> {
    let id: u64 = t.record_id("POINT3D_ID")?;
    let xyz = Vector3::new(t.parse("X")?, t.parse("Y")?, t.parse("Z")?);
    let color = [t.parse("R")?, t.parse("G")?, t.parse("B")?];
    let error: f64 = t.parse("ERROR")?;
    let mut track = Vec::new();
    while let Some(s) = t.it.next() {
        let image_id: u32 = s
            .parse()
            .map_err(|_| t.err(format!("bad IMAGE_ID '{s}'")))?;
        let point2d_idx: u32 = t.parse("POINT2D_IDX")?;
        let element = TrackElement {
            image_id,
            point2d_idx,
        };
        if !links_back(rec, id, image_id, point2d_idx) || track.contains(&element) {
            return Err(t.err(format!(
                "track element (image {image_id}, point2D {point2d_idx}) is duplicated or not a 2D point of images.txt that references this point"
            )));
        }
        track.push(element);
    }
    Ok((
        id,
        Point3D {
            xyz,
            color,
            error,
            track,
        },
    ))
}

#[cfg(test)]
mod tests;
