//! [`Writer`]: the writes of one [`Database::write`] transaction (cameras, images with their
//! trivial rigs and frames, keypoints, descriptors, matches, two-view geometries, and keeping or
//! restoring the originals that keypoint refinement replaces).

use rusqlite::{params, ToSql};

use super::*;
use crate::features::{mat3_blob, u32_pairs_blob};

/// Writes within one transaction of [`Database::write`].
pub struct Writer<'a> {
    pub(super) tx: rusqlite::Transaction<'a>,
    pub(super) path: &'a Path,
    pub(super) schema: &'a SchemaInfo,
}

impl Writer<'_> {
    fn sql<T>(&self, r: rusqlite::Result<T>) -> Result<T> {
        r.map_err(|e| Error::sqlite(self.path, e))
    }

    /// Adds a camera and returns its new id.
    pub fn add_camera(&mut self, camera: &Camera, has_prior_focal_length: bool) -> Result<u32> {
        check_camera(camera)?;
        let mut st = self.sql(self.tx.prepare_cached(
            "INSERT INTO cameras (camera_id, model, width, height, params, prior_focal_length) VALUES (NULL, ?1, ?2, ?3, ?4, ?5)",
        ))?;
        self.sql(st.execute(params![
            camera.model.id(),
            camera.width as i64,
            camera.height as i64,
            f64_blob(&camera.params),
            has_prior_focal_length as i64
        ]))?;
        Ok(self.tx.last_insert_rowid() as u32)
    }

    /// Inserts or replaces the camera with `camera.camera_id`.
    pub fn write_camera(&mut self, camera: &DbCamera) -> Result<()> {
        check_camera(&camera.camera)?;
        let c = &camera.camera;
        let mut st = self.sql(self.tx.prepare_cached(
            "INSERT OR REPLACE INTO cameras (camera_id, model, width, height, params, prior_focal_length) VALUES (?1, ?2, ?3, ?4, ?5, ?6)",
        ))?;
        self.sql(st.execute(params![
            camera.camera_id,
            c.model.id(),
            c.width as i64,
            c.height as i64,
            f64_blob(&c.params),
            camera.has_prior_focal_length as i64
        ]))?;
        Ok(())
    }

    /// Adds an image and returns its new id. When the database keeps rigs and frames (or has no
    /// images yet) the image also gets its trivial frame, so the rig/frame set stays complete.
    pub fn add_image(&mut self, name: &str, camera_id: u32) -> Result<u32> {
        self.insert_image(None, name, camera_id)
    }

    /// Adds an image with a chosen id (0 <= id < 2^31 - 1), with its trivial frame as in
    /// [`Writer::add_image`].
    pub fn add_image_with_id(&mut self, image_id: u32, name: &str, camera_id: u32) -> Result<u32> {
        self.insert_image(Some(image_id), name, camera_id)
    }

    fn insert_image(&mut self, image_id: Option<u32>, name: &str, camera_id: u32) -> Result<u32> {
        let with_frame = self.schema.has_rigs_and_frames && {
            let has_frames: bool = self.sql(self.tx.query_row(
                "SELECT EXISTS(SELECT 1 FROM frames)",
                [],
                |r| r.get(0),
            ))?;
            let has_images: bool = self.sql(self.tx.query_row(
                "SELECT EXISTS(SELECT 1 FROM images)",
                [],
                |r| r.get(0),
            ))?;
            has_frames || !has_images
        };
        let camera_exists: bool = self.sql(self.tx.query_row(
            "SELECT EXISTS(SELECT 1 FROM cameras WHERE camera_id = ?1)",
            [camera_id],
            |r| r.get(0),
        ))?;
        if !camera_exists {
            return Err(Error::Invalid(format!(
                "image '{name}': camera_id {camera_id} is not in the database"
            )));
        }
        {
            let mut st = self.sql(self.tx.prepare_cached(
                "INSERT INTO images (image_id, name, camera_id) VALUES (?1, ?2, ?3)",
            ))?;
            self.sql(st.execute(params![image_id, name, camera_id]))?;
        }
        let id = self.tx.last_insert_rowid() as u32;
        if with_frame {
            self.add_trivial_frame(id, camera_id)?;
        }
        Ok(id)
    }

    fn add_trivial_frame(&mut self, image_id: u32, camera_id: u32) -> Result<()> {
        let rig: Option<i64> = self.sql(
            self.tx
                .query_row(
                    "SELECT rig_id FROM rigs WHERE ref_sensor_id = ?1 AND ref_sensor_type = 0",
                    [camera_id],
                    |r| r.get(0),
                )
                .optional(),
        )?;
        let rig_id = match rig {
            Some(r) => r,
            None => {
                self.sql(self.tx.execute("INSERT INTO rigs (rig_id, ref_sensor_id, ref_sensor_type) VALUES (NULL, ?1, 0)", [camera_id]))?;
                self.tx.last_insert_rowid()
            }
        };
        let mut st = self.sql(
            self.tx
                .prepare_cached("INSERT INTO frames (frame_id, rig_id) VALUES (NULL, ?1)"),
        )?;
        self.sql(st.execute([rig_id]))?;
        let frame_id = self.tx.last_insert_rowid();
        let mut st = self.sql(
            self.tx
                .prepare_cached("INSERT INTO frame_data (frame_id, data_id, sensor_id, sensor_type) VALUES (?1, ?2, ?3, 0)"),
        )?;
        self.sql(st.execute(params![frame_id, image_id, camera_id]))?;
        Ok(())
    }

    /// Replaces all rigs and frames by the complete trivial set: one rig per camera (the camera as
    /// reference sensor, type CAMERA = 0), one frame per image.
    pub fn write_trivial_rigs_and_frames(&mut self) -> Result<()> {
        if !self.schema.has_rigs_and_frames {
            return Err(Error::Invalid(format!(
                "{}: no rig/frame tables",
                self.path.display()
            )));
        }
        self.sql(self.tx.execute_batch(
            "DELETE FROM frame_data; DELETE FROM frames; DELETE FROM rig_sensors; DELETE FROM rigs",
        ))?;
        let images: Vec<(u32, u32)> = {
            let mut st = self.sql(
                self.tx
                    .prepare("SELECT image_id, camera_id FROM images ORDER BY image_id"),
            )?;
            let rows = self.sql(st.query_map([], |r| {
                Ok((r.get::<_, i64>(0)? as u32, r.get::<_, i64>(1)? as u32))
            }))?;
            rows.collect::<rusqlite::Result<_>>()
                .map_err(|e| Error::sqlite(self.path, e))?
        };
        for (image_id, camera_id) in images {
            self.add_trivial_frame(image_id, camera_id)?;
        }
        Ok(())
    }

    /// Stores (replaces) the keypoints of an image, as detected: a detection kept aside by
    /// [`Writer::write_refined_keypoints`] for this image is dropped with the keypoints it refined.
    pub fn write_keypoints(&mut self, image_id: u32, keypoints: &Keypoints) -> Result<()> {
        self.drop_original(DETECTED_KEYPOINTS_TABLE, "image_id", image_id as i64)?;
        self.store_keypoints(image_id, keypoints)
    }

    /// Replaces the keypoints of an image by refined positions. The detector's keypoints are kept
    /// once, in `endosfm_detected_keypoints` (COLMAP ignores the table), so that a second
    /// refinement starts from the detections, not from refined positions, and
    /// [`Writer::undo_refinement`] can restore them.
    pub fn write_refined_keypoints(&mut self, image_id: u32, keypoints: &Keypoints) -> Result<()> {
        self.keep_original(
            DETECTED_KEYPOINTS_TABLE,
            "keypoints",
            "image_id",
            image_id as i64,
        )?;
        self.store_keypoints(image_id, keypoints)
    }

    /// Replaces the verified geometry of a pair by a filtered one (refinement removing
    /// unconfirmed inliers), keeping the verified original once in
    /// `endosfm_verified_two_view_geometries` as [`Writer::write_refined_keypoints`] does.
    pub fn write_filtered_two_view_geometry(
        &mut self,
        image_id1: u32,
        image_id2: u32,
        geometry: &TwoViewGeometry,
    ) -> Result<()> {
        check_pair(image_id1, image_id2)?;
        let pair = pair_id(image_id1, image_id2);
        self.keep_original(
            VERIFIED_GEOMETRIES_TABLE,
            "two_view_geometries",
            "pair_id",
            pair,
        )?;
        self.store_two_view_geometry(image_id1, image_id2, geometry)
    }

    /// Puts back the detector's keypoints and the verified geometries that refinement replaced,
    /// and drops the tables that kept them. Returns (images, pairs) restored; (0, 0) on a
    /// database that was never refined.
    pub fn undo_refinement(&mut self) -> Result<(usize, usize)> {
        Ok((
            self.restore_originals(DETECTED_KEYPOINTS_TABLE, "keypoints")?,
            self.restore_originals(VERIFIED_GEOMETRIES_TABLE, "two_view_geometries")?,
        ))
    }

    /// Copies the row of `table` whose `key` column is `value` into `kept` (a table of the same
    /// columns, created on first use), unless `kept` has that row already: the first original
    /// stays, whatever replaces it later.
    fn keep_original(&self, kept: &str, table: &str, key: &str, value: i64) -> Result<()> {
        self.sql(self.tx.execute(
            &format!("CREATE TABLE IF NOT EXISTS {kept} AS SELECT * FROM {table} WHERE 0"),
            [],
        ))?;
        self.sql(self.tx.execute(
            &format!(
                "INSERT INTO {kept} SELECT * FROM {table} WHERE {key} = ?1 AND NOT EXISTS (SELECT 1 FROM {kept} WHERE {key} = ?1)"
            ),
            [value],
        ))?;
        Ok(())
    }

    /// Forgets the original kept for one row (a new original replaces it).
    fn drop_original(&self, kept: &str, key: &str, value: i64) -> Result<()> {
        if self.table_exists(kept)? {
            self.sql(
                self.tx
                    .execute(&format!("DELETE FROM {kept} WHERE {key} = ?1"), [value]),
            )?;
        }
        Ok(())
    }

    /// Writes every kept original back into `table` and drops `kept`; returns the rows restored.
    fn restore_originals(&self, kept: &str, table: &str) -> Result<usize> {
        if !self.table_exists(kept)? {
            return Ok(0);
        }
        let n = self.sql(self.tx.execute(
            &format!("INSERT OR REPLACE INTO {table} SELECT * FROM {kept}"),
            [],
        ))?;
        self.sql(self.tx.execute(&format!("DROP TABLE {kept}"), []))?;
        Ok(n)
    }

    fn table_exists(&self, name: &str) -> Result<bool> {
        table_exists(&self.tx, self.path, name)
    }

    fn store_keypoints(&mut self, image_id: u32, keypoints: &Keypoints) -> Result<()> {
        let mut st = self.sql(self.tx.prepare_cached(
            "INSERT OR REPLACE INTO keypoints (image_id, rows, cols, data) VALUES (?1, ?2, ?3, ?4)",
        ))?;
        self.sql(st.execute(params![
            image_id,
            keypoints.len() as i64,
            keypoints.cols() as i64,
            keypoints.to_blob()
        ]))?;
        Ok(())
    }

    /// Stores (replaces) the descriptors of an image with their `type`.
    pub fn write_descriptors(&mut self, image_id: u32, descriptors: &Descriptors) -> Result<()> {
        let mut st = self.sql(self.tx.prepare_cached(
            "INSERT OR REPLACE INTO descriptors (image_id, type, rows, cols, data) VALUES (?1, ?2, ?3, ?4, ?5)",
        ))?;
        self.sql(st.execute(params![
            image_id,
            descriptors.kind.id(),
            descriptors.rows() as i64,
            descriptors.cols() as i64,
            descriptors.bytes()
        ]))?;
        Ok(())
    }

    /// Stores (replaces) the raw matches of a pair, given as (index in `image_id1`, index in `image_id2`).
    pub fn write_matches(
        &mut self,
        image_id1: u32,
        image_id2: u32,
        matches: &[[u32; 2]],
    ) -> Result<()> {
        check_pair(image_id1, image_id2)?;
        let blob = if image_id1 > image_id2 {
            u32_pairs_blob(&swap(matches.to_vec()))
        } else {
            u32_pairs_blob(matches)
        };
        let mut st = self.sql(self.tx.prepare_cached(
            "INSERT OR REPLACE INTO matches (pair_id, rows, cols, data) VALUES (?1, ?2, 2, ?3)",
        ))?;
        self.sql(st.execute(params![
            pair_id(image_id1, image_id2),
            matches.len() as i64,
            blob
        ]))?;
        Ok(())
    }

    /// Stores (replaces) the verified geometry of a pair, oriented from `image_id1` to `image_id2`.
    /// An original kept aside by [`Writer::write_filtered_two_view_geometry`] is dropped.
    pub fn write_two_view_geometry(
        &mut self,
        image_id1: u32,
        image_id2: u32,
        geometry: &TwoViewGeometry,
    ) -> Result<()> {
        check_pair(image_id1, image_id2)?;
        self.drop_original(
            VERIFIED_GEOMETRIES_TABLE,
            "pair_id",
            pair_id(image_id1, image_id2),
        )?;
        self.store_two_view_geometry(image_id1, image_id2, geometry)
    }

    fn store_two_view_geometry(
        &mut self,
        image_id1: u32,
        image_id2: u32,
        geometry: &TwoViewGeometry,
    ) -> Result<()> {
        let inverted;
        let g = if image_id1 > image_id2 {
            inverted = geometry.inverted();
            &inverted
        } else {
            geometry
        };
        let (qvec, tvec) = match &g.cam2_from_cam1 {
            Some(p) => (Some(f64_blob(&p.qvec_wxyz())), Some(f64_blob(&p.tvec()))),
            None => (None, None),
        };
        let cam = |c: &Option<DbCamera>| c.as_ref().map(camera_blob);
        let m3 = |m: &Option<Matrix3<f64>>| m.as_ref().map(mat3_blob);
        let pid = pair_id(image_id1, image_id2);
        let data = u32_pairs_blob(&g.inlier_matches);
        let (num_inliers, config) = (g.inlier_matches.len() as i64, g.config.id());
        let (f, e, h) = (m3(&g.f), m3(&g.e), m3(&g.h));
        let (camera1, camera2) = (cam(&g.camera1), cam(&g.camera2));
        let mut values: Vec<&dyn ToSql> =
            vec![&pid, &num_inliers, &data, &config, &f, &e, &h, &qvec, &tvec];
        // COLMAP 4.2 added the pair's cameras; databases of earlier 4.x releases lack the columns.
        let sql = if self.schema.has_two_view_cameras {
            values.extend([&camera1 as &dyn ToSql, &camera2]);
            "INSERT OR REPLACE INTO two_view_geometries (pair_id, rows, cols, data, config, F, E, H, qvec, tvec, camera1, camera2) VALUES (?1, ?2, 2, ?3, ?4, ?5, ?6, ?7, ?8, ?9, ?10, ?11)"
        } else {
            "INSERT OR REPLACE INTO two_view_geometries (pair_id, rows, cols, data, config, F, E, H, qvec, tvec) VALUES (?1, ?2, 2, ?3, ?4, ?5, ?6, ?7, ?8, ?9)"
        };
        let mut st = self.sql(self.tx.prepare_cached(sql))?;
        self.sql(st.execute(values.as_slice()))?;
        Ok(())
    }

    /// Deletes all matches and two-view geometries (e.g. before re-matching), with the verified
    /// originals that refinement kept aside.
    pub fn clear_matches(&mut self) -> Result<()> {
        self.sql(self.tx.execute_batch(&format!(
            "DELETE FROM matches; DELETE FROM two_view_geometries; DROP TABLE IF EXISTS {VERIFIED_GEOMETRIES_TABLE}"
        )))
    }
}
