//! The in-memory sparse model: cameras, images with their 2D points, 3D points with tracks, and
//! (optionally) rigs and frames. It is the structure the mapper edits; the methods here keep the
//! two directions of every observation consistent (a track element (image, idx) of point P exists
//! exactly when `images[image].points2d[idx].point3d_id == Some(P)`).
//!
//! Poses are `cam_from_world` per image (`None` = not registered). Rigs and frames are carried for
//! COLMAP 4 compatibility; when a model has none, writers emit the trivial set (one rig per
//! camera, one frame per registered image) that COLMAP itself creates for legacy models.

use std::collections::{BTreeMap, BTreeSet};

use nalgebra::{Vector2, Vector3};

use endosfm_geometry::{Camera, Rigid3};

use crate::error::{Error, Result};

/// A 2D feature of an image (COLMAP image coordinates: top-left pixel centre at (0.5, 0.5)).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Point2D {
    /// Position in pixels, COLMAP image coordinates.
    pub xy: Vector2<f64>,
    /// The 3D point this feature observes, if triangulated.
    pub point3d_id: Option<u64>,
}

impl Point2D {
    /// An untriangulated point.
    pub fn new(x: f64, y: f64) -> Self {
        Point2D {
            xy: Vector2::new(x, y),
            point3d_id: None,
        }
    }
}

/// An image of the model.
#[derive(Debug, Clone, PartialEq)]
pub struct Image {
    /// COLMAP's `image_id` (the database's).
    pub image_id: u32,
    /// The camera the image was taken with.
    pub camera_id: u32,
    /// The image name, relative to the image folder.
    pub name: String,
    /// `x_cam = R x_world + t`; `None` while the image is not registered.
    pub cam_from_world: Option<Rigid3>,
    /// Edit the `point3d_id` links only through [`Reconstruction`]'s methods.
    pub points2d: Vec<Point2D>,
}

impl Image {
    /// An unregistered image with untriangulated 2D points.
    pub fn new(
        image_id: u32,
        camera_id: u32,
        name: impl Into<String>,
        points2d: Vec<Point2D>,
    ) -> Self {
        Image {
            image_id,
            camera_id,
            name: name.into(),
            cam_from_world: None,
            points2d,
        }
    }
    /// True when the image has a pose.
    pub fn is_registered(&self) -> bool {
        self.cam_from_world.is_some()
    }
    /// Number of 2D points that observe a 3D point.
    pub fn num_points3d(&self) -> usize {
        self.points2d
            .iter()
            .filter(|p| p.point3d_id.is_some())
            .count()
    }
    /// Camera centre in world coordinates (registered images).
    pub fn projection_center(&self) -> Option<Vector3<f64>> {
        self.cam_from_world.as_ref().map(|p| p.center())
    }
}

/// One observation of a 3D point.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct TrackElement {
    /// The observing image.
    pub image_id: u32,
    /// Index of the observing 2D point in that image's `points2d`.
    pub point2d_idx: u32,
}

/// A triangulated point.
#[derive(Debug, Clone, PartialEq)]
pub struct Point3D {
    /// Position in world coordinates (the model's units).
    pub xyz: Vector3<f64>,
    /// RGB colour, 0-255 (grey until coloured from the images).
    pub color: [u8; 3],
    /// Mean reprojection error in pixels (COLMAP's `error`).
    pub error: f64,
    /// Edit only through [`Reconstruction`]'s methods.
    pub track: Vec<TrackElement>,
}

/// COLMAP's `SensorType`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum SensorType {
    /// -1: COLMAP's invalid sensor.
    Invalid,
    /// 0: a camera.
    Camera,
    /// 1: an inertial measurement unit.
    Imu,
    /// Any other stored integer, kept as read.
    Other(i32),
}

impl SensorType {
    /// The stored integer (-1 invalid, 0 camera, 1 IMU).
    pub fn id(self) -> i32 {
        match self {
            SensorType::Invalid => -1,
            SensorType::Camera => 0,
            SensorType::Imu => 1,
            SensorType::Other(v) => v,
        }
    }
    /// From the stored integer.
    pub fn from_id(id: i32) -> Self {
        match id {
            -1 => SensorType::Invalid,
            0 => SensorType::Camera,
            1 => SensorType::Imu,
            v => SensorType::Other(v),
        }
    }
    /// The name in text models ("CAMERA", "IMU", "INVALID").
    pub fn name(self) -> String {
        match self {
            SensorType::Invalid => "INVALID".into(),
            SensorType::Camera => "CAMERA".into(),
            SensorType::Imu => "IMU".into(),
            SensorType::Other(v) => v.to_string(),
        }
    }
    /// From a text-model name (or a number).
    pub fn from_name(s: &str) -> Option<Self> {
        match s {
            "INVALID" => Some(SensorType::Invalid),
            "CAMERA" => Some(SensorType::Camera),
            "IMU" => Some(SensorType::Imu),
            _ => s.parse().ok().map(SensorType::from_id),
        }
    }
}

/// A sensor: its type and id (a camera id for cameras).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct SensorId {
    /// What kind of sensor.
    pub sensor_type: SensorType,
    /// The sensor's id among sensors of its type (the camera id for cameras).
    pub id: u32,
}

impl SensorId {
    /// The sensor of camera `camera_id`.
    pub fn camera(camera_id: u32) -> Self {
        SensorId {
            sensor_type: SensorType::Camera,
            id: camera_id,
        }
    }
}

/// A rig: a reference sensor and other sensors with (optional) `sensor_from_rig` poses.
#[derive(Debug, Clone, PartialEq)]
pub struct Rig {
    /// COLMAP's `rig_id`.
    pub rig_id: u32,
    /// The sensor the rig frame is attached to (its `sensor_from_rig` is the identity).
    pub ref_sensor: Option<SensorId>,
    /// The other sensors with their `sensor_from_rig` poses, when known.
    pub sensors: Vec<(SensorId, Option<Rigid3>)>,
}

/// A frame: one exposure of a rig, with the data (images) it contains.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    /// COLMAP's `frame_id`.
    pub frame_id: u32,
    /// The rig this frame is an exposure of.
    pub rig_id: u32,
    /// `x_rig = R x_world + t`; `None` while the frame is not registered.
    pub rig_from_world: Option<Rigid3>,
    /// (sensor, data id); for cameras the data id is the image id.
    pub data_ids: Vec<(SensorId, u64)>,
}

/// A sparse model.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Reconstruction {
    /// Cameras by id.
    pub cameras: BTreeMap<u32, Camera>,
    /// Rigs by id (empty for legacy models).
    pub rigs: BTreeMap<u32, Rig>,
    /// Frames by id (empty for legacy models).
    pub frames: BTreeMap<u32, Frame>,
    images: BTreeMap<u32, Image>,
    points3d: BTreeMap<u64, Point3D>,
    next_point3d_id: u64,
}

impl Reconstruction {
    /// An empty model.
    pub fn new() -> Self {
        Self::default()
    }

    /// The starting point of mapping: every camera of `db`, and every image with its keypoints as
    /// untriangulated 2D points (same indices as the keypoint rows; images without keypoints get
    /// none), all unregistered.
    pub fn from_database(db: &crate::Database) -> Result<Self> {
        let mut rec = Reconstruction::new();
        for c in db.cameras()? {
            rec.add_camera(c.camera_id, c.camera);
        }
        for image in db.images()? {
            let points2d = match db.keypoints(image.image_id)? {
                Some(k) => k
                    .iter_xy()
                    .map(|[x, y]| Point2D::new(x as f64, y as f64))
                    .collect(),
                None => Vec::new(),
            };
            rec.add_image(Image::new(
                image.image_id,
                image.camera_id,
                image.name,
                points2d,
            ))?;
        }
        Ok(rec)
    }

    /// Images by id.
    pub fn images(&self) -> &BTreeMap<u32, Image> {
        &self.images
    }
    /// One image.
    pub fn image(&self, image_id: u32) -> Option<&Image> {
        self.images.get(&image_id)
    }
    /// 3D points by id.
    pub fn points3d(&self) -> &BTreeMap<u64, Point3D> {
        &self.points3d
    }
    /// One 3D point.
    pub fn point3d(&self, point3d_id: u64) -> Option<&Point3D> {
        self.points3d.get(&point3d_id)
    }

    /// Mutable positions, colours and errors of all points (what bundle adjustment updates);
    /// tracks are not reachable here, so the observation links stay consistent.
    pub fn points3d_mut(
        &mut self,
    ) -> impl Iterator<Item = (u64, &mut Vector3<f64>, &mut [u8; 3], &mut f64)> {
        self.points3d
            .iter_mut()
            .map(|(&id, p)| (id, &mut p.xyz, &mut p.color, &mut p.error))
    }
    /// Mutable position of one point.
    pub fn point3d_xyz_mut(&mut self, point3d_id: u64) -> Option<&mut Vector3<f64>> {
        self.points3d.get_mut(&point3d_id).map(|p| &mut p.xyz)
    }
    /// Mutable pose of one image (`None` inside = unregistered; use [`Self::deregister_image`] to
    /// unregister, which also removes its observations).
    pub fn image_pose_mut(&mut self, image_id: u32) -> Option<&mut Option<Rigid3>> {
        self.images
            .get_mut(&image_id)
            .map(|i| &mut i.cam_from_world)
    }

    /// Adds or replaces a camera.
    pub fn add_camera(&mut self, camera_id: u32, camera: Camera) {
        self.cameras.insert(camera_id, camera);
    }

    /// Adds an image. Its camera must exist, its id must be new and its 2D points untriangulated.
    pub fn add_image(&mut self, image: Image) -> Result<()> {
        if !self.cameras.contains_key(&image.camera_id) {
            return Err(Error::Invalid(format!(
                "image {}: camera {} does not exist",
                image.image_id, image.camera_id
            )));
        }
        if self.images.contains_key(&image.image_id) {
            return Err(Error::Invalid(format!(
                "image {} already exists",
                image.image_id
            )));
        }
        if image.points2d.iter().any(|p| p.point3d_id.is_some()) {
            return Err(Error::Invalid(format!(
                "image {}: new images must not reference 3D points (add them with add_point3d)",
                image.image_id
            )));
        }
        self.images.insert(image.image_id, image);
        Ok(())
    }

    /// Sets the pose of an image (registers it).
    pub fn register_image(&mut self, image_id: u32, cam_from_world: Rigid3) -> Result<()> {
        let image = self
            .images
            .get_mut(&image_id)
            .ok_or_else(|| Error::Invalid(format!("image {image_id} does not exist")))?;
        image.cam_from_world = Some(cam_from_world);
        Ok(())
    }

    /// Removes the pose of an image and all its observations (points left with fewer than two
    /// observations are deleted, as in COLMAP).
    pub fn deregister_image(&mut self, image_id: u32) -> Result<()> {
        let image = self
            .images
            .get(&image_id)
            .ok_or_else(|| Error::Invalid(format!("image {image_id} does not exist")))?;
        let observed: Vec<u32> = image
            .points2d
            .iter()
            .enumerate()
            .filter(|(_, p)| p.point3d_id.is_some())
            .map(|(i, _)| i as u32)
            .collect();
        for idx in observed {
            self.remove_observation(image_id, idx)?;
        }
        if let Some(image) = self.images.get_mut(&image_id) {
            image.cam_from_world = None;
        }
        Ok(())
    }

    fn check_free(&self, el: &TrackElement) -> Result<()> {
        let image = self.images.get(&el.image_id).ok_or_else(|| {
            Error::Invalid(format!(
                "track element: image {} does not exist",
                el.image_id
            ))
        })?;
        let p = image.points2d.get(el.point2d_idx as usize).ok_or_else(|| {
            Error::Invalid(format!(
                "track element: image {} has {} points, no index {}",
                el.image_id,
                image.points2d.len(),
                el.point2d_idx
            ))
        })?;
        if let Some(other) = p.point3d_id {
            return Err(Error::Invalid(format!(
                "image {} point {} already observes 3D point {other}",
                el.image_id, el.point2d_idx
            )));
        }
        Ok(())
    }

    /// Adds a 3D point observed by `track` and returns its id (ids increase from 1). Every
    /// element must name an existing, not yet triangulated 2D point, each at most once.
    pub fn add_point3d(
        &mut self,
        xyz: Vector3<f64>,
        color: [u8; 3],
        track: Vec<TrackElement>,
    ) -> Result<u64> {
        let id = self
            .next_point3d_id
            .max(self.points3d.keys().next_back().map_or(0, |&k| k))
            + 1;
        self.insert_point3d(
            id,
            Point3D {
                xyz,
                color,
                error: -1.0,
                track,
            },
        )?;
        Ok(id)
    }

    /// Adds a 3D point under a chosen id (e.g. when reading a model), with the checks of
    /// [`Self::add_point3d`].
    pub fn insert_point3d(&mut self, point3d_id: u64, point: Point3D) -> Result<()> {
        if self.points3d.contains_key(&point3d_id) {
            return Err(Error::Invalid(format!(
                "3D point {point3d_id} already exists"
            )));
        }
        let mut seen = BTreeSet::new();
        for el in &point.track {
            self.check_free(el)?;
            if !seen.insert(*el) {
                return Err(Error::Invalid(format!(
                    "3D point {point3d_id}: image {} point {} appears twice in the track",
                    el.image_id, el.point2d_idx
                )));
            }
        }
        for el in &point.track {
            self.images.get_mut(&el.image_id).expect("checked").points2d[el.point2d_idx as usize]
                .point3d_id = Some(point3d_id);
        }
        self.points3d.insert(point3d_id, point);
        self.next_point3d_id = self.next_point3d_id.max(point3d_id);
        Ok(())
    }

    /// Adds an observation to an existing point.
    pub fn add_observation(&mut self, point3d_id: u64, element: TrackElement) -> Result<()> {
        if !self.points3d.contains_key(&point3d_id) {
            return Err(Error::Invalid(format!(
                "3D point {point3d_id} does not exist"
            )));
        }
        self.check_free(&element)?;
        self.images
            .get_mut(&element.image_id)
            .expect("checked")
            .points2d[element.point2d_idx as usize]
            .point3d_id = Some(point3d_id);
        self.points3d
            .get_mut(&point3d_id)
            .expect("checked")
            .track
            .push(element);
        Ok(())
    }

    /// Removes the observation of 2D point `point2d_idx` of `image_id`. A point left with fewer
    /// than two observations is deleted (COLMAP's rule). Returns the point id it observed.
    pub fn remove_observation(&mut self, image_id: u32, point2d_idx: u32) -> Result<u64> {
        let p2 = self
            .images
            .get_mut(&image_id)
            .and_then(|i| i.points2d.get_mut(point2d_idx as usize))
            .ok_or_else(|| {
                Error::Invalid(format!("image {image_id} has no 2D point {point2d_idx}"))
            })?;
        let pid = p2.point3d_id.take().ok_or_else(|| {
            Error::Invalid(format!(
                "image {image_id} point {point2d_idx} is not triangulated"
            ))
        })?;
        let point = self.points3d.get_mut(&pid).expect("consistent links");
        point
            .track
            .retain(|e| !(e.image_id == image_id && e.point2d_idx == point2d_idx));
        if point.track.len() < 2 {
            self.delete_point3d(pid)?;
        }
        Ok(pid)
    }

    /// Deletes a point and unlinks its observations.
    pub fn delete_point3d(&mut self, point3d_id: u64) -> Result<Point3D> {
        let point = self
            .points3d
            .remove(&point3d_id)
            .ok_or_else(|| Error::Invalid(format!("3D point {point3d_id} does not exist")))?;
        for el in &point.track {
            if let Some(p) = self
                .images
                .get_mut(&el.image_id)
                .and_then(|i| i.points2d.get_mut(el.point2d_idx as usize))
            {
                p.point3d_id = None;
            }
        }
        Ok(point)
    }

    /// Merges point `b` into point `a`: the tracks are joined and the position and colour are the
    /// track-length-weighted means. Returns `a`. Fails when both points are seen by the same 2D
    /// point (impossible when links are consistent) or either does not exist.
    pub fn merge_points3d(&mut self, a: u64, b: u64) -> Result<u64> {
        if a == b {
            return Ok(a);
        }
        let pb = self
            .points3d
            .get(&b)
            .ok_or_else(|| Error::Invalid(format!("3D point {b} does not exist")))?
            .clone();
        let pa = self
            .points3d
            .get(&a)
            .ok_or_else(|| Error::Invalid(format!("3D point {a} does not exist")))?;
        let (na, nb) = (pa.track.len() as f64, pb.track.len() as f64);
        let w = if na + nb > 0.0 { nb / (na + nb) } else { 0.5 };
        let xyz = pa.xyz * (1.0 - w) + pb.xyz * w;
        let color = std::array::from_fn(|k| {
            ((pa.color[k] as f64) * (1.0 - w) + (pb.color[k] as f64) * w).round() as u8
        });
        self.delete_point3d(b)?;
        let pa = self.points3d.get_mut(&a).expect("checked");
        pa.xyz = xyz;
        pa.color = color;
        for el in pb.track {
            self.add_observation(a, el)?;
        }
        Ok(a)
    }

    /// Ids of registered images, ascending.
    pub fn registered_image_ids(&self) -> Vec<u32> {
        self.images
            .values()
            .filter(|i| i.is_registered())
            .map(|i| i.image_id)
            .collect()
    }
    /// Number of registered images.
    pub fn num_registered_images(&self) -> usize {
        self.images.values().filter(|i| i.is_registered()).count()
    }
    /// Total number of observations (sum of track lengths).
    pub fn num_observations(&self) -> usize {
        self.points3d.values().map(|p| p.track.len()).sum()
    }
    /// Mean track length (0 without points).
    pub fn mean_track_length(&self) -> f64 {
        if self.points3d.is_empty() {
            0.0
        } else {
            self.num_observations() as f64 / self.points3d.len() as f64
        }
    }
    /// Mean number of observations per registered image (0 without registered images).
    pub fn mean_observations_per_registered_image(&self) -> f64 {
        let n = self.num_registered_images();
        if n == 0 {
            0.0
        } else {
            self.num_observations() as f64 / n as f64
        }
    }

    /// Reprojection error (pixels) of one observation; `None` when the image is not registered,
    /// the point projects outside the camera's domain, or the element is unknown.
    pub fn reprojection_error(&self, point3d_id: u64, element: &TrackElement) -> Option<f64> {
        let p = self.points3d.get(&point3d_id)?;
        let image = self.images.get(&element.image_id)?;
        let pose = image.cam_from_world.as_ref()?;
        let camera = self.cameras.get(&image.camera_id)?;
        let uv = camera.project(&pose.transform_point(&p.xyz))?;
        Some((uv - image.points2d.get(element.point2d_idx as usize)?.xy).norm())
    }

    /// Mean reprojection error over all observations, recomputed from poses and cameras
    /// (observations that cannot be projected are skipped); 0 without observations.
    pub fn mean_reprojection_error(&self) -> f64 {
        let (mut sum, mut n) = (0.0, 0usize);
        for (&id, p) in &self.points3d {
            for el in &p.track {
                if let Some(e) = self.reprojection_error(id, el) {
                    sum += e;
                    n += 1;
                }
            }
        }
        if n == 0 {
            0.0
        } else {
            sum / n as f64
        }
    }

    /// Sets every point's `error` to the mean reprojection error of its track (-1 when none of
    /// its observations projects), as COLMAP stores it.
    pub fn update_point_errors(&mut self) {
        let errors: Vec<(u64, f64)> = self
            .points3d
            .iter()
            .map(|(&id, p)| {
                let e: Vec<f64> = p
                    .track
                    .iter()
                    .filter_map(|el| self.reprojection_error(id, el))
                    .collect();
                (
                    id,
                    if e.is_empty() {
                        -1.0
                    } else {
                        e.iter().sum::<f64>() / e.len() as f64
                    },
                )
            })
            .collect();
        for (id, e) in errors {
            self.points3d.get_mut(&id).expect("exists").error = e;
        }
    }

    /// Checks every invariant: cameras of images exist, track elements and 2D links agree both
    /// ways, no duplicate observation. Models read from files pass this before being returned.
    pub fn validate(&self) -> Result<()> {
        for image in self.images.values() {
            if !self.cameras.contains_key(&image.camera_id) {
                return Err(Error::Invalid(format!(
                    "image {}: camera {} does not exist",
                    image.image_id, image.camera_id
                )));
            }
            for (idx, p) in image.points2d.iter().enumerate() {
                if let Some(pid) = p.point3d_id {
                    let ok = self.points3d.get(&pid).is_some_and(|pt| {
                        pt.track
                            .iter()
                            .any(|e| e.image_id == image.image_id && e.point2d_idx as usize == idx)
                    });
                    if !ok {
                        return Err(Error::Invalid(format!(
                            "image {} point {idx} references 3D point {pid}, whose track does not contain it",
                            image.image_id
                        )));
                    }
                }
            }
        }
        for (&pid, p) in &self.points3d {
            let mut seen = BTreeSet::new();
            for el in &p.track {
                let linked = self
                    .images
                    .get(&el.image_id)
                    .and_then(|i| i.points2d.get(el.point2d_idx as usize))
                    .is_some_and(|p2| p2.point3d_id == Some(pid));
                if !linked || !seen.insert(*el) {
                    return Err(Error::Invalid(format!(
                        "3D point {pid}: track element (image {}, point {}) is missing, duplicated or linked elsewhere",
                        el.image_id, el.point2d_idx
                    )));
                }
            }
        }
        Ok(())
    }

    /// The rigs and frames to write: the stored ones when they cover every registered image
    /// (frame poses re-derived from the image poses, so edits to poses are kept), otherwise the
    /// trivial set COLMAP creates for legacy models (rig id = camera id, frame id = image id).
    pub fn rigs_and_frames_for_writing(&self) -> (BTreeMap<u32, Rig>, BTreeMap<u32, Frame>) {
        if let Some(v) = self.stored_rigs_and_frames() {
            return v;
        }
        let mut rigs = BTreeMap::new();
        let mut frames = BTreeMap::new();
        for image in self.images.values().filter(|i| i.is_registered()) {
            rigs.entry(image.camera_id).or_insert_with(|| Rig {
                rig_id: image.camera_id,
                ref_sensor: Some(SensorId::camera(image.camera_id)),
                sensors: Vec::new(),
            });
            frames.insert(
                image.image_id,
                Frame {
                    frame_id: image.image_id,
                    rig_id: image.camera_id,
                    rig_from_world: image.cam_from_world,
                    data_ids: vec![(SensorId::camera(image.camera_id), image.image_id as u64)],
                },
            );
        }
        (rigs, frames)
    }

    fn stored_rigs_and_frames(&self) -> Option<(BTreeMap<u32, Rig>, BTreeMap<u32, Frame>)> {
        if self.rigs.is_empty() || self.frames.is_empty() {
            return None;
        }
        let mut frames = BTreeMap::new();
        let mut covered = BTreeSet::new();
        for f in self.frames.values() {
            let rig = self.rigs.get(&f.rig_id)?;
            let mut frame = f.clone();
            frame.rig_from_world = None;
            for (sensor, data_id) in &f.data_ids {
                if sensor.sensor_type != SensorType::Camera {
                    continue;
                }
                let Some(image) = u32::try_from(*data_id)
                    .ok()
                    .and_then(|id| self.images.get(&id))
                else {
                    continue;
                };
                if image.camera_id != sensor.id {
                    return None;
                }
                let sensor_from_rig = if rig.ref_sensor == Some(*sensor) {
                    Rigid3::identity()
                } else {
                    rig.sensors
                        .iter()
                        .find(|(s, _)| s == sensor)
                        .and_then(|(_, p)| *p)?
                };
                if let Some(pose) = image.cam_from_world {
                    covered.insert(image.image_id);
                    if frame.rig_from_world.is_none() {
                        frame.rig_from_world = Some(sensor_from_rig.inverse().compose(&pose));
                    }
                }
            }
            if frame.rig_from_world.is_some() {
                frames.insert(frame.frame_id, frame);
            }
        }
        if self
            .images
            .values()
            .any(|i| i.is_registered() && !covered.contains(&i.image_id))
        {
            return None;
        }
        Some((self.rigs.clone(), frames))
    }

    /// Internal: inserts an image read from a file (links to points are set when points load).
    pub(crate) fn insert_image_unchecked(&mut self, image: Image) {
        self.images.insert(image.image_id, image);
    }

    /// Internal: inserts a point read from a file without touching image links.
    pub(crate) fn insert_point3d_unchecked(&mut self, id: u64, point: Point3D) {
        self.next_point3d_id = self.next_point3d_id.max(id);
        self.points3d.insert(id, point);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use endosfm_geometry::CameraModelId;
    use nalgebra::UnitQuaternion;

    pub(crate) fn sample() -> Reconstruction {
        let mut r = Reconstruction::new();
        r.add_camera(
            1,
            Camera::new(
                CameraModelId::SimplePinhole,
                640,
                480,
                vec![500.0, 320.0, 240.0],
            )
            .unwrap(),
        );
        let pts = vec![
            Point2D::new(10.0, 10.0),
            Point2D::new(20.0, 20.0),
            Point2D::new(30.0, 30.0),
        ];
        for id in 1..=3 {
            r.add_image(Image::new(id, 1, format!("img{id}.png"), pts.clone()))
                .unwrap();
            let pose = Rigid3::new(
                UnitQuaternion::from_euler_angles(0.0, 0.05 * id as f64, 0.0),
                Vector3::new(-0.2 * id as f64, 0.0, 0.0),
            );
            r.register_image(id, pose).unwrap();
        }
        r
    }

    fn te(image_id: u32, point2d_idx: u32) -> TrackElement {
        TrackElement {
            image_id,
            point2d_idx,
        }
    }

    #[test]
    fn observations_stay_consistent() {
        let mut r = sample();
        let p = r
            .add_point3d(
                Vector3::new(0.0, 0.0, 5.0),
                [1, 2, 3],
                vec![te(1, 0), te(2, 0), te(3, 0)],
            )
            .unwrap();
        assert_eq!(p, 1);
        assert_eq!(r.image(2).unwrap().points2d[0].point3d_id, Some(1));
        assert!(
            r.add_point3d(Vector3::zeros(), [0; 3], vec![te(1, 0)])
                .is_err(),
            "2D point already used"
        );
        assert!(
            r.add_point3d(Vector3::zeros(), [0; 3], vec![te(1, 9)])
                .is_err(),
            "index out of range"
        );
        assert!(
            r.add_point3d(Vector3::zeros(), [0; 3], vec![te(1, 1), te(1, 1)])
                .is_err(),
            "duplicate"
        );
        let q = r
            .add_point3d(
                Vector3::new(1.0, 0.0, 5.0),
                [9, 9, 9],
                vec![te(1, 1), te(2, 1)],
            )
            .unwrap();
        assert_eq!(q, 2);
        assert_eq!((r.num_observations(), r.mean_track_length()), (5, 2.5));
        r.validate().unwrap();
        r.remove_observation(3, 0).unwrap();
        assert_eq!(r.point3d(p).unwrap().track.len(), 2);
        assert_eq!(r.image(3).unwrap().points2d[0].point3d_id, None);
        // Below two observations the point goes away and its last link is cleared.
        r.remove_observation(1, 1).unwrap();
        assert!(r.point3d(q).is_none());
        assert_eq!(r.image(2).unwrap().points2d[1].point3d_id, None);
        r.validate().unwrap();
        r.add_observation(p, te(3, 2)).unwrap();
        r.deregister_image(1).unwrap();
        assert!(!r.image(1).unwrap().is_registered());
        assert_eq!(r.point3d(p).unwrap().track, vec![te(2, 0), te(3, 2)]);
        assert_eq!(r.num_registered_images(), 2);
        r.validate().unwrap();
    }

    #[test]
    fn merging_joins_tracks() {
        let mut r = sample();
        let a = r
            .add_point3d(
                Vector3::new(0.0, 0.0, 4.0),
                [0, 0, 0],
                vec![te(1, 0), te(2, 0), te(3, 0)],
            )
            .unwrap();
        let b = r
            .add_point3d(Vector3::new(0.0, 0.0, 8.0), [200, 100, 40], vec![te(1, 1)])
            .unwrap();
        assert_eq!(r.merge_points3d(a, b).unwrap(), a);
        let p = r.point3d(a).unwrap();
        assert_eq!(p.track.len(), 4);
        assert!((p.xyz.z - 5.0).abs() < 1e-12);
        assert_eq!(p.color, [50, 25, 10]);
        assert!(r.point3d(b).is_none());
        assert_eq!(r.image(1).unwrap().points2d[1].point3d_id, Some(a));
        r.validate().unwrap();
    }

    #[test]
    fn reprojection_errors_are_exact() {
        let mut r = sample();
        // Place 2D observations exactly at the projections, then offset one by (3, 4) px.
        let x = Vector3::new(0.3, -0.2, 6.0);
        for id in 1..=3u32 {
            let img = r.image(id).unwrap();
            let uv = r.cameras[&1]
                .project(&img.cam_from_world.unwrap().transform_point(&x))
                .unwrap();
            r.images.get_mut(&id).unwrap().points2d[2].xy = uv
                + if id == 2 {
                    Vector2::new(3.0, 4.0)
                } else {
                    Vector2::zeros()
                };
        }
        let p = r
            .add_point3d(x, [0; 3], vec![te(1, 2), te(2, 2), te(3, 2)])
            .unwrap();
        assert!((r.mean_reprojection_error() - 5.0 / 3.0).abs() < 1e-9);
        r.update_point_errors();
        assert!((r.point3d(p).unwrap().error - 5.0 / 3.0).abs() < 1e-9);
    }

    #[test]
    fn starts_from_a_database() {
        let d = tempfile::tempdir().unwrap();
        let mut db = crate::Database::create(d.path().join("db.db")).unwrap();
        db.write(|w| {
            let c = w.add_camera(
                &Camera::default_guess(CameraModelId::Pinhole, 640, 480),
                false,
            )?;
            let a = w.add_image("a.png", c)?;
            w.add_image("b.png", c)?;
            w.write_keypoints(a, &crate::Keypoints::from_xy(&[[1.5, 2.5], [3.25, 4.0]]))
        })
        .unwrap();
        let r = Reconstruction::from_database(&db).unwrap();
        assert_eq!(r.cameras.len(), 1);
        assert_eq!(
            r.image(1).unwrap().points2d,
            vec![Point2D::new(1.5, 2.5), Point2D::new(3.25, 4.0)]
        );
        assert!(r.image(2).unwrap().points2d.is_empty());
        assert_eq!(r.num_registered_images(), 0);
    }

    #[test]
    fn trivial_rigs_and_frames_cover_registered_images() {
        let mut r = sample();
        r.deregister_image(3).unwrap();
        let (rigs, frames) = r.rigs_and_frames_for_writing();
        assert_eq!(rigs.len(), 1);
        assert_eq!(frames.keys().copied().collect::<Vec<_>>(), vec![1, 2]);
        assert_eq!(
            frames[&2].rig_from_world,
            r.image(2).unwrap().cam_from_world
        );
    }
}
