//! The COLMAP SQLite database: the exact COLMAP 4.x schema (column order included), typed reads
//! and transactional, batched writes. Also reads COLMAP 3.x databases (no descriptor `type`, image
//! prior columns, no rigs/frames).
//!
//! Writes go through [`Database::write`]: one transaction per call, committed when the closure
//! returns `Ok`, rolled back otherwise (and by SQLite itself after a crash), so the file is always
//! in the last committed state. Statements are prepared once and cached, which keeps bulk inserts
//! fast. The journal is WAL while endosfm holds the file open and is switched back to a
//! rollback journal on close, so a closed database is a single self-contained file.
//!
//! Pairs: COLMAP stores one row per unordered pair under `pair_id = 2147483647 * min + max`, with
//! data oriented from the smaller to the larger image id. Writing or reading the pair in the other
//! order swaps match columns and inverts the geometry, so callers always see their own order.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use nalgebra::Matrix3;
use rusqlite::{Connection, OpenFlags, OptionalExtension};

use endosfm_geometry::{Camera, CameraModelId, Rigid3};

use crate::bytes::{ByteReader, PutLe};
use crate::error::{Error, Result};
use crate::features::{
    DbCamera, DescriptorType, Descriptors, Keypoints, Matches, TwoViewConfig, TwoViewGeometry,
};

/// COLMAP's maximum number of images, the multiplier in `pair_id`.
pub const MAX_NUM_IMAGES: u64 = 2_147_483_647;

/// `PRAGMA user_version` written by COLMAP 4.2.1 (what pycolmap 4.2.1 sets).
pub const COLMAP_USER_VERSION: i64 = 4_020_100;

/// Where [`Writer::write_refined_keypoints`] keeps the detector's keypoints of refined images
/// (the `keypoints` columns; COLMAP ignores the table).
pub const DETECTED_KEYPOINTS_TABLE: &str = "endosfm_detected_keypoints";

/// Where [`Writer::write_filtered_two_view_geometry`] keeps the verified geometries of pairs that
/// refinement filtered (the `two_view_geometries` columns).
pub const VERIFIED_GEOMETRIES_TABLE: &str = "endosfm_verified_two_view_geometries";

/// The pair id COLMAP stores for images `a` and `b` (order independent).
pub fn pair_id(a: u32, b: u32) -> i64 {
    let (lo, hi) = if a <= b { (a, b) } else { (b, a) };
    (MAX_NUM_IMAGES * lo as u64 + hi as u64) as i64
}

/// The (smaller, larger) image ids of a pair id.
pub fn image_ids_from_pair_id(pair_id: i64) -> (u32, u32) {
    let p = pair_id as u64;
    let id2 = p % MAX_NUM_IMAGES;
    let id1 = (p - id2) / MAX_NUM_IMAGES;
    (id1 as u32, id2 as u32)
}

// The COLMAP 4.2 schema, statement for statement (as COLMAP/pycolmap 4.2.1 create it).
const SCHEMA: &[&str] = &[
    "CREATE TABLE IF NOT EXISTS rigs (rig_id INTEGER PRIMARY KEY AUTOINCREMENT NOT NULL, ref_sensor_id INTEGER NOT NULL, ref_sensor_type INTEGER NOT NULL)",
    "CREATE UNIQUE INDEX IF NOT EXISTS rig_ref_sensor_assignment ON rigs(ref_sensor_id, ref_sensor_type)",
    "CREATE TABLE IF NOT EXISTS rig_sensors (rig_id INTEGER NOT NULL, sensor_id INTEGER NOT NULL, sensor_type INTEGER NOT NULL, sensor_from_rig BLOB, FOREIGN KEY(rig_id) REFERENCES rigs(rig_id) ON DELETE CASCADE)",
    "CREATE UNIQUE INDEX IF NOT EXISTS rig_sensor_assignment ON rig_sensors(sensor_id, sensor_type)",
    "CREATE TABLE IF NOT EXISTS cameras (camera_id INTEGER PRIMARY KEY AUTOINCREMENT NOT NULL, model INTEGER NOT NULL, width INTEGER NOT NULL, height INTEGER NOT NULL, params BLOB, prior_focal_length INTEGER NOT NULL)",
    "CREATE TABLE IF NOT EXISTS frames (frame_id INTEGER PRIMARY KEY AUTOINCREMENT NOT NULL, rig_id INTEGER NOT NULL, FOREIGN KEY(rig_id) REFERENCES rigs(rig_id) ON DELETE CASCADE)",
    "CREATE TABLE IF NOT EXISTS frame_data (frame_id INTEGER NOT NULL, data_id INTEGER NOT NULL, sensor_id INTEGER NOT NULL, sensor_type INTEGER NOT NULL, FOREIGN KEY(frame_id) REFERENCES frames(frame_id) ON DELETE CASCADE)",
    "CREATE UNIQUE INDEX IF NOT EXISTS frame_sensor_assignment ON frame_data(data_id, sensor_type)",
    "CREATE TABLE IF NOT EXISTS images (image_id INTEGER PRIMARY KEY AUTOINCREMENT NOT NULL, name TEXT NOT NULL UNIQUE, camera_id INTEGER NOT NULL, CONSTRAINT image_id_check CHECK(image_id >= 0 and image_id < 2147483647), FOREIGN KEY(camera_id) REFERENCES cameras(camera_id))",
    "CREATE UNIQUE INDEX IF NOT EXISTS index_name ON images(name)",
    "CREATE TABLE IF NOT EXISTS pose_priors (pose_prior_id INTEGER PRIMARY KEY NOT NULL, corr_data_id INTEGER NOT NULL, corr_sensor_id INTEGER NOT NULL, corr_sensor_type INTEGER NOT NULL, position BLOB, position_covariance BLOB, gravity BLOB, coordinate_system INTEGER NOT NULL)",
    "CREATE UNIQUE INDEX IF NOT EXISTS pose_prior_data_assignment ON pose_priors(corr_data_id, corr_sensor_id, corr_sensor_type)",
    "CREATE TABLE IF NOT EXISTS keypoints (image_id INTEGER PRIMARY KEY NOT NULL, rows INTEGER NOT NULL, cols INTEGER NOT NULL, data BLOB, FOREIGN KEY(image_id) REFERENCES images(image_id) ON DELETE CASCADE)",
    "CREATE TABLE IF NOT EXISTS descriptors (image_id INTEGER PRIMARY KEY NOT NULL, type INTEGER NOT NULL, rows INTEGER NOT NULL, cols INTEGER NOT NULL, data BLOB, FOREIGN KEY(image_id) REFERENCES images(image_id) ON DELETE CASCADE)",
    "CREATE TABLE IF NOT EXISTS matches (pair_id INTEGER PRIMARY KEY NOT NULL, rows INTEGER NOT NULL, cols INTEGER NOT NULL, data BLOB)",
    "CREATE TABLE IF NOT EXISTS two_view_geometries (pair_id INTEGER PRIMARY KEY NOT NULL, rows INTEGER NOT NULL, cols INTEGER NOT NULL, data BLOB, config INTEGER NOT NULL, F BLOB, E BLOB, H BLOB, qvec BLOB, tvec BLOB, camera1 BLOB, camera2 BLOB)",
];

/// Which generation of COLMAP's schema a database has.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SchemaLayout {
    /// COLMAP 3.12+ / 4.x: rigs and frames, descriptor `type`.
    Colmap4,
    /// COLMAP 3.x up to 3.11 (e.g. 3.8): no rigs/frames, no descriptor `type`; read only.
    Colmap3,
}

/// What [`Database`] found when it opened a file.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SchemaInfo {
    /// Which COLMAP generation the tables are.
    pub layout: SchemaLayout,
    /// `PRAGMA user_version` (COLMAP 4 encodes its version, e.g. 4020100 for 4.2.1; 0 before).
    pub user_version: i64,
    /// The `rigs`, `frames` and `frame_data` tables exist (COLMAP 3.12+).
    pub has_rigs_and_frames: bool,
    /// `descriptors.type` exists (COLMAP 4).
    pub has_descriptor_type: bool,
    /// `two_view_geometries.camera1/camera2` (COLMAP 4.2).
    pub has_two_view_cameras: bool,
    /// `images.prior_qw..prior_tz` (COLMAP 3.x).
    pub has_image_priors: bool,
    /// The `pose_priors` table exists (COLMAP 3.12+).
    pub has_pose_priors: bool,
}

impl std::fmt::Display for SchemaInfo {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let v = self.user_version;
        match self.layout {
            SchemaLayout::Colmap4 if v > 0 => {
                write!(
                    f,
                    "COLMAP {}.{}.{} schema (user_version {v})",
                    v / 1_000_000,
                    v / 10_000 % 100,
                    v / 100 % 100
                )
            }
            SchemaLayout::Colmap4 => write!(f, "COLMAP 3.12+/4.x schema (user_version 0)"),
            SchemaLayout::Colmap3 => {
                write!(f, "COLMAP 3.x schema (3.11 or older, e.g. 3.8; read only)")
            }
        }?;
        if self.layout == SchemaLayout::Colmap4 && !self.has_two_view_cameras {
            write!(f, ", two-view geometries without camera blobs (before 4.2)")?;
        }
        Ok(())
    }
}

/// An `images` row.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DbImage {
    /// `image_id` (1-based, COLMAP's).
    pub image_id: u32,
    /// The image name, relative to the image folder (e.g. `frame_000012.png`).
    pub name: String,
    /// The `cameras` row the image uses.
    pub camera_id: u32,
}

/// The state of the rig/frame tables. COLMAP accepts none at all (it then makes one rig per camera
/// and one frame per image) or a complete set; a partial set breaks its mapper.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RigFrameState {
    /// The tables do not exist (COLMAP 3.x database).
    Absent,
    /// The tables exist and are empty.
    Empty,
    /// One rig per camera (the camera as reference sensor) and one frame per image.
    CompleteTrivial,
    /// Every image is in exactly one frame but rigs have several sensors.
    Complete,
    /// Some images have no frame, or frames reference missing rigs/images: COLMAP's mapper fails.
    Partial,
}

/// Count, sum, min, max of a per-row quantity (e.g. keypoints per image).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct CountStats {
    /// Rows counted.
    pub count: u64,
    /// Sum of the quantity over the rows.
    pub total: u64,
    /// Smallest per-row value (0 when empty).
    pub min: u64,
    /// Largest per-row value (0 when empty).
    pub max: u64,
}

impl CountStats {
    /// Mean per row (0 when empty).
    pub fn mean(&self) -> f64 {
        if self.count == 0 {
            0.0
        } else {
            self.total as f64 / self.count as f64
        }
    }
}

/// Summary of a database, computed with SQL aggregates (no blob is read).
#[derive(Debug, Clone, PartialEq)]
pub struct DbStats {
    /// Rows of `cameras`.
    pub num_cameras: u64,
    /// Rows of `images`.
    pub num_images: u64,
    /// Rows of `rigs` (`None`: no such table, COLMAP 3.x).
    pub num_rigs: Option<u64>,
    /// Rows of `frames` (`None`: no such table).
    pub num_frames: Option<u64>,
    /// Rows of `pose_priors` (`None`: no such table).
    pub num_pose_priors: Option<u64>,
    /// Cameras by model name.
    pub camera_models: BTreeMap<String, u64>,
    /// Keypoints per image, over images with a keypoints row.
    pub keypoints: CountStats,
    /// Number of images per keypoint width (cols).
    pub keypoint_widths: BTreeMap<i64, u64>,
    /// Descriptors per image.
    pub descriptors: CountStats,
    /// Number of images per (descriptor type, bytes per descriptor).
    pub descriptor_formats: BTreeMap<(DescriptorType, i64), u64>,
    /// Raw matches per pair, over pairs with a matches row.
    pub matches: CountStats,
    /// Inliers per pair, over two_view_geometries rows.
    pub inliers: CountStats,
    /// Verified pairs by configuration.
    pub two_view_configs: BTreeMap<TwoViewConfig, u64>,
    /// Whether the rig/frame tables are complete enough for COLMAP's mapper.
    pub rig_frame_state: RigFrameState,
    /// Images whose keypoints are refined positions, their detections kept aside
    /// ([`DETECTED_KEYPOINTS_TABLE`]).
    pub refined_images: u64,
}

/// A blob table's row: its `rows`, `cols` and `data` columns.
type BlobRow = (i64, i64, Option<Vec<u8>>);

/// An open COLMAP database.
pub struct Database {
    conn: Connection,
    path: PathBuf,
    schema: SchemaInfo,
    writable: bool,
}

impl std::fmt::Debug for Database {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Database")
            .field("path", &self.path)
            .field("schema", &self.schema)
            .finish()
    }
}

impl Database {
    /// Opens `path` for writing, creating a new database with the COLMAP 4.2 schema if the file
    /// does not exist. An existing file must be a COLMAP 4.x database.
    pub fn create(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        if path.exists() {
            return Self::open(path);
        }
        let conn = Connection::open(path).map_err(|e| Error::sqlite(path, e))?;
        Self::set_write_pragmas(&conn, path)?;
        conn.execute_batch("BEGIN IMMEDIATE")
            .map_err(|e| Error::sqlite(path, e))?;
        for sql in SCHEMA {
            conn.execute(sql, []).map_err(|e| Error::sqlite(path, e))?;
        }
        conn.execute_batch(&format!(
            "PRAGMA user_version = {COLMAP_USER_VERSION}; COMMIT"
        ))
        .map_err(|e| Error::sqlite(path, e))?;
        let schema = detect_schema(&conn, path)?;
        Ok(Database {
            conn,
            path: path.to_path_buf(),
            schema,
            writable: true,
        })
    }

    /// Opens an existing database for reading and writing.
    pub fn open(path: impl AsRef<Path>) -> Result<Self> {
        Self::open_existing(path.as_ref(), true)
    }

    /// Opens an existing database read-only (COLMAP 3.x and 4.x).
    pub fn open_read_only(path: impl AsRef<Path>) -> Result<Self> {
        Self::open_existing(path.as_ref(), false)
    }

    fn open_existing(path: &Path, writable: bool) -> Result<Self> {
        require_file(path)?;
        let mode = if writable {
            OpenFlags::SQLITE_OPEN_READ_WRITE
        } else {
            OpenFlags::SQLITE_OPEN_READ_ONLY
        };
        let conn = Connection::open_with_flags(path, mode | OpenFlags::SQLITE_OPEN_NO_MUTEX)
            .map_err(|e| Error::sqlite(path, e))?;
        let schema = detect_schema(&conn, path)?;
        if writable {
            Self::set_write_pragmas(&conn, path)?;
        }
        Ok(Database {
            conn,
            path: path.to_path_buf(),
            schema,
            writable,
        })
    }

    fn set_write_pragmas(conn: &Connection, path: &Path) -> Result<()> {
        // WAL + NORMAL: durable at each commit boundary in WAL mode, and much faster bulk writes.
        conn.query_row("PRAGMA journal_mode = WAL", [], |r| r.get::<_, String>(0))
            .map_err(|e| Error::sqlite(path, e))?;
        conn.execute_batch("PRAGMA synchronous = NORMAL")
            .map_err(|e| Error::sqlite(path, e))
    }

    /// The file this database was opened from.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The detected schema.
    pub fn schema(&self) -> &SchemaInfo {
        &self.schema
    }

    /// Runs `f` in one transaction: committed when it returns `Ok`, rolled back on `Err` (or a
    /// crash), so the database never holds half of a batch.
    pub fn write<T>(&mut self, f: impl FnOnce(&mut Writer<'_>) -> Result<T>) -> Result<T> {
        if !self.writable {
            return Err(Error::Invalid(format!(
                "{}: opened read-only",
                self.path.display()
            )));
        }
        if self.schema.layout != SchemaLayout::Colmap4 {
            return Err(Error::Invalid(format!(
                "{}: {}; endosfm writes only the COLMAP 4 schema (open it once with COLMAP 4 or pycolmap to migrate it)",
                self.path.display(),
                self.schema
            )));
        }
        let Database {
            conn, path, schema, ..
        } = self;
        let tx = conn
            .transaction_with_behavior(rusqlite::TransactionBehavior::Immediate)
            .map_err(|e| Error::sqlite(path, e))?;
        let mut w = Writer { tx, path, schema };
        let out = f(&mut w)?;
        w.tx.commit().map_err(|e| Error::sqlite(path, e))?;
        Ok(out)
    }

    fn sql<T>(&self, r: rusqlite::Result<T>) -> Result<T> {
        r.map_err(|e| Error::sqlite(&self.path, e))
    }

    /// The (rows, cols, data) of the one blob row that `sql` (with `?1` for `key`) selects, if any.
    fn blob_row(&self, sql: &str, key: impl rusqlite::ToSql) -> Result<Option<BlobRow>> {
        let mut st = self.sql(self.conn.prepare_cached(sql))?;
        self.sql(
            st.query_row([key], |r| Ok((r.get(0)?, r.get(1)?, r.get(2)?)))
                .optional(),
        )
    }

    /// All cameras, by id.
    pub fn cameras(&self) -> Result<Vec<DbCamera>> {
        let mut st = self.sql(self.conn.prepare_cached(
            "SELECT camera_id, model, width, height, params, prior_focal_length FROM cameras ORDER BY camera_id",
        ))?;
        let rows = self.sql(st.query_map([], camera_row))?;
        let mut out = Vec::new();
        for r in rows {
            let raw = self.sql(r)?;
            out.push(raw.into_camera(&self.path)?);
        }
        Ok(out)
    }

    /// One camera.
    pub fn camera(&self, camera_id: u32) -> Result<Option<DbCamera>> {
        let mut st = self.sql(self.conn.prepare_cached(
            "SELECT camera_id, model, width, height, params, prior_focal_length FROM cameras WHERE camera_id = ?1",
        ))?;
        let raw = self.sql(st.query_row([camera_id], camera_row).optional())?;
        raw.map(|r| r.into_camera(&self.path)).transpose()
    }

    /// All images, by id.
    pub fn images(&self) -> Result<Vec<DbImage>> {
        let mut st = self
            .sql(self.conn.prepare_cached(
                "SELECT image_id, name, camera_id FROM images ORDER BY image_id",
            ))?;
        let rows = self.sql(st.query_map([], |r| {
            Ok(DbImage {
                image_id: r.get::<_, i64>(0)? as u32,
                name: r.get(1)?,
                camera_id: r.get::<_, i64>(2)? as u32,
            })
        }))?;
        rows.map(|r| self.sql(r)).collect()
    }

    /// The image with this name.
    pub fn image_by_name(&self, name: &str) -> Result<Option<DbImage>> {
        let mut st = self.sql(
            self.conn
                .prepare_cached("SELECT image_id, name, camera_id FROM images WHERE name = ?1"),
        )?;
        self.sql(
            st.query_row([name], |r| {
                Ok(DbImage {
                    image_id: r.get::<_, i64>(0)? as u32,
                    name: r.get(1)?,
                    camera_id: r.get::<_, i64>(2)? as u32,
                })
            })
            .optional(),
        )
    }

    /// The keypoints of an image (None when it has no keypoints row).
    pub fn keypoints(&self, image_id: u32) -> Result<Option<Keypoints>> {
        let row = self.blob_row(
            "SELECT rows, cols, data FROM keypoints WHERE image_id = ?1",
            image_id,
        )?;
        let Some((rows, cols, data)) = row else {
            return Ok(None);
        };
        let record = format!("table keypoints, image_id {image_id} (rows {rows}, cols {cols})");
        // An empty row set may carry any width; otherwise COLMAP accepts only 2, 4 or 6 columns.
        if !(matches!(cols, 2 | 4 | 6) || rows == 0 && cols >= 0) {
            return Err(Error::corrupt(
                &self.path,
                record,
                0,
                format!("keypoints must have 2, 4 or 6 columns, not {cols}"),
            ));
        }
        let values = blob_f32(&self.path, &record, data.as_deref(), rows, cols)?;
        let cols = if rows == 0 && !matches!(cols, 2 | 4 | 6) {
            2
        } else {
            cols as usize
        };
        Keypoints::new(cols, values).map(Some)
    }

    /// The descriptors of an image (None when it has no descriptors row). COLMAP 3.x databases
    /// have no `type`: reported as [`DescriptorType::Undefined`].
    pub fn descriptors(&self, image_id: u32) -> Result<Option<Descriptors>> {
        let sql = if self.schema.has_descriptor_type {
            "SELECT rows, cols, data, type FROM descriptors WHERE image_id = ?1"
        } else {
            "SELECT rows, cols, data, -1 FROM descriptors WHERE image_id = ?1"
        };
        let mut st = self.sql(self.conn.prepare_cached(sql))?;
        let row = self.sql(
            st.query_row([image_id], |r| {
                Ok((
                    r.get::<_, i64>(0)?,
                    r.get::<_, i64>(1)?,
                    r.get::<_, Option<Vec<u8>>>(2)?,
                    r.get::<_, i64>(3)?,
                ))
            })
            .optional(),
        )?;
        let Some((rows, cols, data, kind)) = row else {
            return Ok(None);
        };
        let record = format!("table descriptors, image_id {image_id} (rows {rows}, cols {cols})");
        let data = data.unwrap_or_default();
        check_blob_len(&self.path, &record, data.len(), rows, cols, 1)?;
        Ok(Some(Descriptors::from_raw(
            DescriptorType::from_id(kind),
            rows as usize,
            cols as usize,
            data,
        )))
    }

    /// Raw matches of a pair, oriented (index in `image_id1`, index in `image_id2`).
    pub fn matches(&self, image_id1: u32, image_id2: u32) -> Result<Option<Matches>> {
        let pid = pair_id(image_id1, image_id2);
        let row = self.blob_row(
            "SELECT rows, cols, data FROM matches WHERE pair_id = ?1",
            pid,
        )?;
        let Some((rows, cols, data)) = row else {
            return Ok(None);
        };
        let m = parse_pairs(&self.path, "matches", pid, rows, cols, data.as_deref())?;
        Ok(Some(if image_id1 > image_id2 { swap(m) } else { m }))
    }

    /// Every matches row, as ((smaller id, larger id), matches), by pair id.
    pub fn all_matches(&self) -> Result<Vec<((u32, u32), Matches)>> {
        let mut st = self
            .sql(self.conn.prepare_cached(
                "SELECT pair_id, rows, cols, data FROM matches ORDER BY pair_id",
            ))?;
        let rows = self.sql(st.query_map([], |r| {
            Ok((
                r.get::<_, i64>(0)?,
                r.get::<_, i64>(1)?,
                r.get::<_, i64>(2)?,
                r.get::<_, Option<Vec<u8>>>(3)?,
            ))
        }))?;
        let mut out = Vec::new();
        for r in rows {
            let (pid, rows, cols, data) = self.sql(r)?;
            out.push((
                image_ids_from_pair_id(pid),
                parse_pairs(&self.path, "matches", pid, rows, cols, data.as_deref())?,
            ));
        }
        Ok(out)
    }

    /// The verified geometry of a pair, oriented from `image_id1` to `image_id2`.
    pub fn two_view_geometry(
        &self,
        image_id1: u32,
        image_id2: u32,
    ) -> Result<Option<TwoViewGeometry>> {
        let pid = pair_id(image_id1, image_id2);
        let sql = format!(
            "SELECT {} FROM two_view_geometries WHERE pair_id = ?1",
            self.tvg_columns()
        );
        let mut st = self.sql(self.conn.prepare_cached(&sql))?;
        let raw = self.sql(st.query_row([pid], RawTvg::from_row).optional())?;
        let Some(raw) = raw else { return Ok(None) };
        let g = raw.parse(&self.path)?;
        Ok(Some(if image_id1 > image_id2 {
            g.inverted()
        } else {
            g
        }))
    }

    /// Every two_view_geometries row, as ((smaller id, larger id), geometry), by pair id.
    pub fn all_two_view_geometries(&self) -> Result<Vec<((u32, u32), TwoViewGeometry)>> {
        let sql = format!(
            "SELECT {} FROM two_view_geometries ORDER BY pair_id",
            self.tvg_columns()
        );
        let mut st = self.sql(self.conn.prepare_cached(&sql))?;
        let rows = self.sql(st.query_map([], RawTvg::from_row))?;
        let mut out = Vec::new();
        for r in rows {
            let raw = self.sql(r)?;
            out.push((image_ids_from_pair_id(raw.pair_id), raw.parse(&self.path)?));
        }
        Ok(out)
    }

    /// The pairs with at least one verified inlier match, as (smaller id, larger id), by pair id
    /// (no blob is read).
    pub fn verified_pairs(&self) -> Result<Vec<(u32, u32)>> {
        let mut st = self.sql(self.conn.prepare_cached(
            "SELECT pair_id FROM two_view_geometries WHERE rows > 0 ORDER BY pair_id",
        ))?;
        let rows = self.sql(st.query_map([], |r| r.get::<_, i64>(0)))?;
        let mut out = Vec::new();
        for r in rows {
            out.push(image_ids_from_pair_id(self.sql(r)?));
        }
        Ok(out)
    }

    fn tvg_columns(&self) -> &'static str {
        if self.schema.has_two_view_cameras {
            "pair_id, rows, cols, data, config, F, E, H, qvec, tvec, camera1, camera2"
        } else {
            "pair_id, rows, cols, data, config, F, E, H, qvec, tvec, NULL, NULL"
        }
    }

    /// Whether rigs/frames are absent, empty, complete or partial.
    pub fn rig_frame_state(&self) -> Result<RigFrameState> {
        rig_frame_state(&self.conn, &self.path, &self.schema)
    }

    /// Counts and statistics for `endosfm db info`.
    pub fn stats(&self) -> Result<DbStats> {
        let c = &self.conn;
        let count = |sql: &str| -> Result<u64> {
            self.sql(c.query_row(sql, [], |r| r.get::<_, i64>(0)))
                .map(|v| v as u64)
        };
        let num_cameras = count("SELECT count(*) FROM cameras")?;
        let num_images = count("SELECT count(*) FROM images")?;
        let (num_rigs, num_frames) = if self.schema.has_rigs_and_frames {
            (
                Some(count("SELECT count(*) FROM rigs")?),
                Some(count("SELECT count(*) FROM frames")?),
            )
        } else {
            (None, None)
        };
        let num_pose_priors = if self.schema.has_pose_priors {
            Some(count("SELECT count(*) FROM pose_priors")?)
        } else {
            None
        };
        // (key, count) rows of a `SELECT key, count(*) ... GROUP BY key` query.
        let grouped = |sql: &str| -> Result<Vec<(i64, u64)>> {
            let mut st = self.sql(c.prepare(sql))?;
            let rows =
                self.sql(st.query_map([], |r| Ok((r.get::<_, i64>(0)?, r.get::<_, i64>(1)?))))?;
            rows.map(|r| self.sql(r).map(|(k, n)| (k, n as u64)))
                .collect()
        };
        let camera_models = grouped("SELECT model, count(*) FROM cameras GROUP BY model")?
            .into_iter()
            .map(|(m, n)| {
                let name = i32::try_from(m)
                    .ok()
                    .and_then(CameraModelId::from_id)
                    .map(|m| m.name().to_string())
                    .unwrap_or_else(|| format!("unknown model {m}"));
                (name, n)
            })
            .collect::<BTreeMap<_, _>>();
        let agg = |sql: &str| -> Result<CountStats> {
            self.sql(c.query_row(sql, [], |r| {
                Ok(CountStats {
                    count: r.get::<_, i64>(0)? as u64,
                    total: r.get::<_, Option<i64>>(1)?.unwrap_or(0) as u64,
                    min: r.get::<_, Option<i64>>(2)?.unwrap_or(0) as u64,
                    max: r.get::<_, Option<i64>>(3)?.unwrap_or(0) as u64,
                })
            }))
        };
        let keypoints = agg("SELECT count(*), sum(rows), min(rows), max(rows) FROM keypoints")?;
        let descriptors = agg("SELECT count(*), sum(rows), min(rows), max(rows) FROM descriptors")?;
        let matches = agg("SELECT count(*), sum(rows), min(rows), max(rows) FROM matches")?;
        let inliers =
            agg("SELECT count(*), sum(rows), min(rows), max(rows) FROM two_view_geometries")?;
        let keypoint_widths: BTreeMap<i64, u64> =
            grouped("SELECT cols, count(*) FROM keypoints GROUP BY cols")?
                .into_iter()
                .collect();
        let mut descriptor_formats = BTreeMap::new();
        {
            let sql = if self.schema.has_descriptor_type {
                "SELECT type, cols, count(*) FROM descriptors GROUP BY type, cols"
            } else {
                "SELECT -1, cols, count(*) FROM descriptors GROUP BY cols"
            };
            let mut st = self.sql(c.prepare(sql))?;
            let rows = self.sql(st.query_map([], |r| {
                Ok((
                    r.get::<_, i64>(0)?,
                    r.get::<_, i64>(1)?,
                    r.get::<_, i64>(2)?,
                ))
            }))?;
            for r in rows {
                let (t, k, n) = self.sql(r)?;
                descriptor_formats.insert((DescriptorType::from_id(t), k), n as u64);
            }
        }
        let two_view_configs =
            grouped("SELECT config, count(*) FROM two_view_geometries GROUP BY config")?
                .into_iter()
                .map(|(k, n)| (TwoViewConfig::from_id(k), n))
                .collect::<BTreeMap<_, _>>();
        Ok(DbStats {
            num_cameras,
            num_images,
            num_rigs,
            num_frames,
            num_pose_priors,
            camera_models,
            keypoints,
            keypoint_widths,
            descriptors,
            descriptor_formats,
            matches,
            inliers,
            two_view_configs,
            rig_frame_state: self.rig_frame_state()?,
            refined_images: self.refined_images()?,
        })
    }

    /// Images whose keypoints were replaced by refined positions (0 when never refined).
    pub fn refined_images(&self) -> Result<u64> {
        if !table_exists(&self.conn, &self.path, DETECTED_KEYPOINTS_TABLE)? {
            return Ok(0);
        }
        let n: i64 = self.sql(self.conn.query_row(
            &format!("SELECT count(*) FROM {DETECTED_KEYPOINTS_TABLE}"),
            [],
            |r| r.get(0),
        ))?;
        Ok(n as u64)
    }
}

impl Drop for Database {
    fn drop(&mut self) {
        if self.writable {
            // Checkpoint the WAL and return to a rollback journal: the closed file is then complete
            // on its own (safe to copy, as tests and users do). Failure only leaves WAL mode on.
            let _ = self
                .conn
                .query_row("PRAGMA journal_mode = DELETE", [], |r| {
                    r.get::<_, String>(0)
                });
        }
    }
}

/// Fuzzing entry point (used by `fuzzing::db_blobs`, which the cargo-fuzz target and the stable harness call, and a unit test): stores rows
/// with rows/cols/type/config and blobs taken from `data` in an in-memory database with the
/// COLMAP schema, then reads them through every typed reader. Returns the first error; must
/// never panic.
pub(crate) fn fuzz_read_raw_rows(data: &[u8]) -> Result<()> {
    let path = Path::new(":memory:");
    let conn = Connection::open_in_memory().map_err(|e| Error::sqlite(path, e))?;
    for sql in SCHEMA {
        conn.execute(sql, []).map_err(|e| Error::sqlite(path, e))?;
    }
    let schema = detect_schema(&conn, path)?;
    // Small signed values (rows, cols, model, type, config) from the first bytes.
    let v = |i: usize| data.get(i).copied().unwrap_or(0) as i64 - 8;
    let blob = data.get(8..).unwrap_or(&[]);
    let head = |n: usize| blob[..n.min(blob.len())].to_vec();
    let ins = |sql: &str, p: &[&dyn rusqlite::ToSql]| {
        conn.execute(sql, p).map_err(|e| Error::sqlite(path, e))
    };
    ins(
        "INSERT INTO cameras VALUES (1, ?1, 640, 480, ?2, 0)",
        &[&v(0), &head(64)],
    )?;
    ins("INSERT INTO images VALUES (1, 'a', 1)", &[])?;
    ins("INSERT INTO images VALUES (2, 'b', 1)", &[])?;
    ins(
        "INSERT INTO keypoints VALUES (1, ?1, ?2, ?3)",
        &[&v(1), &v(2), &blob],
    )?;
    ins(
        "INSERT INTO descriptors VALUES (1, ?1, ?2, ?3, ?4)",
        &[&v(3), &v(1), &v(4), &blob],
    )?;
    ins(
        "INSERT INTO matches VALUES (?1, ?2, ?3, ?4)",
        &[&pair_id(1, 2), &v(5), &v(6), &blob],
    )?;
    ins(
        "INSERT INTO two_view_geometries VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?6, ?6, ?7, ?8, ?9, ?10)",
        &[
            &pair_id(1, 2),
            &v(5),
            &v(6),
            &blob,
            &v(7),
            &head(72),
            &head(32),
            &head(24),
            &blob,
            &blob.get(1..).unwrap_or(&[]),
        ],
    )?;
    let db = Database {
        conn,
        path: path.to_path_buf(),
        schema,
        writable: false,
    };
    let results = [
        db.cameras().map(|_| ()),
        db.keypoints(1).map(|_| ()),
        db.descriptors(1).map(|d| {
            if let Some(d) = d {
                let _ = d.to_f32();
            }
        }),
        db.matches(2, 1).map(|_| ()),
        db.all_matches().map(|_| ()),
        db.two_view_geometry(2, 1).map(|_| ()),
        db.all_two_view_geometries().map(|_| ()),
        db.stats().map(|_| ()),
    ];
    results.into_iter().collect()
}

fn require_file(path: &Path) -> Result<()> {
    match std::fs::metadata(path) {
        Ok(m) if m.is_file() => Ok(()),
        Ok(_) => Err(Error::io(path, std::io::Error::other("not a regular file"))),
        Err(e) => Err(Error::io(path, e)),
    }
}

fn check_camera(c: &Camera) -> Result<()> {
    if c.params.len() != c.model.num_params() {
        return Err(Error::Invalid(format!(
            "camera model {} takes {} parameters, got {}",
            c.model.name(),
            c.model.num_params(),
            c.params.len()
        )));
    }
    Ok(())
}

fn check_pair(a: u32, b: u32) -> Result<()> {
    if a == b {
        return Err(Error::Invalid(format!(
            "a pair needs two different images, got {a} twice"
        )));
    }
    if a as u64 >= MAX_NUM_IMAGES || b as u64 >= MAX_NUM_IMAGES {
        return Err(Error::Invalid(format!(
            "image ids must be below {MAX_NUM_IMAGES}"
        )));
    }
    Ok(())
}

fn swap(m: Matches) -> Matches {
    m.into_iter().map(|p| [p[1], p[0]]).collect()
}

fn f64_blob(v: &[f64]) -> Vec<u8> {
    let mut out = Vec::with_capacity(v.len() * 8);
    for x in v {
        out.put_f64(*x);
    }
    out
}

/// The COLMAP 4.2 camera blob: u32 id, i32 model, u64 width, u64 height, u8 prior, u64 n, f64[n].
pub(crate) fn camera_blob(c: &DbCamera) -> Vec<u8> {
    let mut out = Vec::with_capacity(33 + 8 * c.camera.params.len());
    out.put_u32(c.camera_id);
    out.put_i32(c.camera.model.id());
    out.put_u64(c.camera.width);
    out.put_u64(c.camera.height);
    out.put_u8(c.has_prior_focal_length as u8);
    out.put_u64(c.camera.params.len() as u64);
    for p in &c.camera.params {
        out.put_f64(*p);
    }
    out
}

pub(crate) fn parse_camera_blob(path: &Path, record: &str, blob: &[u8]) -> Result<DbCamera> {
    let mut r = ByteReader::new(blob, path);
    let ctx = |e: Error| match e {
        Error::Corrupt {
            path,
            record: rec,
            offset,
            message,
        } => Error::Corrupt {
            path,
            record: format!("{record}, {rec}"),
            offset,
            message,
        },
        e => e,
    };
    let camera_id = r.u32("camera_id").map_err(ctx)?;
    let model_at = r.offset();
    let model_id = r.i32("model").map_err(ctx)?;
    let width = r.u64("width").map_err(ctx)?;
    let height = r.u64("height").map_err(ctx)?;
    let prior = r.u8("has_prior_focal_length").map_err(ctx)?;
    let n = r.count("number of params", 8).map_err(ctx)?;
    let mut params = Vec::with_capacity(n as usize);
    for _ in 0..n {
        params.push(r.f64("param").map_err(ctx)?);
    }
    let model = CameraModelId::from_id(model_id).ok_or_else(|| {
        Error::corrupt(
            path,
            format!("{record}, camera blob"),
            model_at,
            format!("unknown camera model {model_id}"),
        )
    })?;
    let camera = Camera::new(model, width, height, params).map_err(|e| {
        Error::corrupt(
            path,
            format!("{record}, camera blob"),
            model_at,
            e.to_string(),
        )
    })?;
    if !r.is_empty() {
        return Err(Error::corrupt(
            path,
            format!("{record}, camera blob"),
            r.offset(),
            "trailing bytes",
        ));
    }
    Ok(DbCamera {
        camera_id,
        camera,
        has_prior_focal_length: prior != 0,
    })
}

struct RawCamera {
    camera_id: i64,
    model: i64,
    width: i64,
    height: i64,
    params: Option<Vec<u8>>,
    prior: i64,
}

fn camera_row(r: &rusqlite::Row<'_>) -> rusqlite::Result<RawCamera> {
    Ok(RawCamera {
        camera_id: r.get(0)?,
        model: r.get(1)?,
        width: r.get(2)?,
        height: r.get(3)?,
        params: r.get(4)?,
        prior: r.get(5)?,
    })
}

impl RawCamera {
    fn into_camera(self, path: &Path) -> Result<DbCamera> {
        let record = format!("table cameras, camera_id {}", self.camera_id);
        let model = i32::try_from(self.model)
            .ok()
            .and_then(CameraModelId::from_id)
            .ok_or_else(|| {
                Error::corrupt(
                    path,
                    &record,
                    0,
                    format!("unknown camera model {}", self.model),
                )
            })?;
        if self.width < 0 || self.height < 0 {
            return Err(Error::corrupt(
                path,
                &record,
                0,
                format!("negative size {}x{}", self.width, self.height),
            ));
        }
        let blob = self.params.unwrap_or_default();
        let n = model.num_params();
        if blob.len() != 8 * n {
            return Err(Error::corrupt(
                path,
                &record,
                blob.len().min(8 * n) as u64,
                format!(
                    "params blob has {} bytes, model {} needs {} ({} doubles)",
                    blob.len(),
                    model.name(),
                    8 * n,
                    n
                ),
            ));
        }
        let params = blob
            .chunks_exact(8)
            .map(|b| f64::from_le_bytes(b.try_into().expect("8 bytes")))
            .collect();
        let camera = Camera::new(model, self.width as u64, self.height as u64, params)
            .map_err(|e| Error::corrupt(path, &record, 0, e.to_string()))?;
        Ok(DbCamera {
            camera_id: self.camera_id as u32,
            camera,
            has_prior_focal_length: self.prior != 0,
        })
    }
}

fn check_blob_len(
    path: &Path,
    record: &str,
    len: usize,
    rows: i64,
    cols: i64,
    elem: usize,
) -> Result<()> {
    if rows < 0 || cols < 0 {
        return Err(Error::corrupt(path, record, 0, "negative rows or cols"));
    }
    let expected = (rows as u128) * (cols as u128) * elem as u128;
    if len as u128 != expected {
        return Err(Error::corrupt(
            path,
            record,
            (len as u128).min(expected) as u64,
            format!("blob has {len} bytes but rows x cols x {elem} = {expected}"),
        ));
    }
    Ok(())
}

fn blob_f32(
    path: &Path,
    record: &str,
    data: Option<&[u8]>,
    rows: i64,
    cols: i64,
) -> Result<Vec<f32>> {
    let data = data.unwrap_or(&[]);
    check_blob_len(path, record, data.len(), rows, cols, 4)?;
    Ok(data
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect())
}

fn parse_pairs(
    path: &Path,
    table: &str,
    pid: i64,
    rows: i64,
    cols: i64,
    data: Option<&[u8]>,
) -> Result<Matches> {
    let (a, b) = image_ids_from_pair_id(pid);
    let record =
        format!("table {table}, pair_id {pid} (images {a}, {b}; rows {rows}, cols {cols})");
    if cols != 2 && rows != 0 {
        return Err(Error::corrupt(
            path,
            record,
            0,
            format!("matches must have 2 columns, not {cols}"),
        ));
    }
    let data = data.unwrap_or(&[]);
    check_blob_len(
        path,
        &record,
        data.len(),
        rows,
        if rows == 0 { 0 } else { cols },
        4,
    )?;
    Ok(data
        .chunks_exact(8)
        .map(|b| {
            [
                u32::from_le_bytes([b[0], b[1], b[2], b[3]]),
                u32::from_le_bytes([b[4], b[5], b[6], b[7]]),
            ]
        })
        .collect())
}

struct RawTvg {
    pair_id: i64,
    rows: i64,
    cols: i64,
    data: Option<Vec<u8>>,
    config: i64,
    f: Option<Vec<u8>>,
    e: Option<Vec<u8>>,
    h: Option<Vec<u8>>,
    qvec: Option<Vec<u8>>,
    tvec: Option<Vec<u8>>,
    camera1: Option<Vec<u8>>,
    camera2: Option<Vec<u8>>,
}

impl RawTvg {
    fn from_row(r: &rusqlite::Row<'_>) -> rusqlite::Result<Self> {
        Ok(RawTvg {
            pair_id: r.get(0)?,
            rows: r.get(1)?,
            cols: r.get(2)?,
            data: r.get(3)?,
            config: r.get(4)?,
            f: r.get(5)?,
            e: r.get(6)?,
            h: r.get(7)?,
            qvec: r.get(8)?,
            tvec: r.get(9)?,
            camera1: r.get(10)?,
            camera2: r.get(11)?,
        })
    }

    fn parse(self, path: &Path) -> Result<TwoViewGeometry> {
        let inlier_matches = parse_pairs(
            path,
            "two_view_geometries",
            self.pair_id,
            self.rows,
            self.cols,
            self.data.as_deref(),
        )?;
        let record = |col: &str| {
            format!(
                "table two_view_geometries, pair_id {}, column {col}",
                self.pair_id
            )
        };
        let doubles = |col: &str, blob: &Option<Vec<u8>>, n: usize| -> Result<Option<Vec<f64>>> {
            match blob {
                // COLMAP writes NULL, older versions an empty blob, for "not estimated".
                None => Ok(None),
                Some(b) if b.is_empty() => Ok(None),
                Some(b) if b.len() == 8 * n => Ok(Some(
                    b.chunks_exact(8)
                        .map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes")))
                        .collect(),
                )),
                Some(b) => Err(Error::corrupt(
                    path,
                    record(col),
                    b.len().min(8 * n) as u64,
                    format!(
                        "blob has {} bytes, expected {} ({n} doubles)",
                        b.len(),
                        8 * n
                    ),
                )),
            }
        };
        let mat = |col: &str, blob: &Option<Vec<u8>>| -> Result<Option<Matrix3<f64>>> {
            Ok(doubles(col, blob, 9)?.map(|v| Matrix3::from_row_slice(&v)))
        };
        let f = mat("F", &self.f)?;
        let e = mat("E", &self.e)?;
        let h = mat("H", &self.h)?;
        let q = doubles("qvec", &self.qvec, 4)?;
        let t = doubles("tvec", &self.tvec, 3)?;
        let cam2_from_cam1 = match (q, t) {
            (Some(q), Some(t)) => Some(Rigid3::from_colmap(
                [q[0], q[1], q[2], q[3]],
                [t[0], t[1], t[2]],
            )),
            _ => None,
        };
        let cam = |col: &str, blob: &Option<Vec<u8>>| -> Result<Option<DbCamera>> {
            match blob {
                None => Ok(None),
                Some(b) if b.is_empty() => Ok(None),
                Some(b) => parse_camera_blob(path, &record(col), b).map(Some),
            }
        };
        Ok(TwoViewGeometry {
            config: TwoViewConfig::from_id(self.config),
            inlier_matches,
            f,
            e,
            h,
            cam2_from_cam1,
            camera1: cam("camera1", &self.camera1)?,
            camera2: cam("camera2", &self.camera2)?,
        })
    }
}

/// Whether the file has a table of this name.
fn table_exists(conn: &Connection, path: &Path, name: &str) -> Result<bool> {
    conn.query_row(
        "SELECT EXISTS(SELECT 1 FROM sqlite_master WHERE type = 'table' AND name = ?1)",
        [name],
        |r| r.get(0),
    )
    .map_err(|e| Error::sqlite(path, e))
}

fn table_columns(conn: &Connection, path: &Path, table: &str) -> Result<Vec<String>> {
    let mut st = conn
        .prepare(&format!("PRAGMA table_info({table})"))
        .map_err(|e| Error::sqlite(path, e))?;
    let rows = st
        .query_map([], |r| r.get::<_, String>(1))
        .map_err(|e| Error::sqlite(path, e))?;
    rows.collect::<rusqlite::Result<_>>()
        .map_err(|e| Error::sqlite(path, e))
}

fn detect_schema(conn: &Connection, path: &Path) -> Result<SchemaInfo> {
    let not_colmap = |reason: String| Error::NotColmapDatabase {
        path: path.to_path_buf(),
        reason,
    };
    let tables: Vec<String> = {
        let mut st = match conn.prepare("SELECT name FROM sqlite_master WHERE type = 'table'") {
            Ok(st) => st,
            Err(e) => return Err(not_colmap(format!("not an SQLite database ({e})"))),
        };
        let rows = st
            .query_map([], |r| r.get::<_, String>(0))
            .map_err(|e| not_colmap(format!("not an SQLite database ({e})")))?;
        rows.collect::<rusqlite::Result<_>>()
            .map_err(|e| not_colmap(format!("not an SQLite database ({e})")))?
    };
    let has = |t: &str| tables.iter().any(|x| x == t);
    let required = [
        "cameras",
        "images",
        "keypoints",
        "descriptors",
        "matches",
        "two_view_geometries",
    ];
    let missing: Vec<&str> = required.iter().copied().filter(|t| !has(t)).collect();
    if !missing.is_empty() {
        return Err(not_colmap(format!(
            "missing table(s) {}",
            missing.join(", ")
        )));
    }
    let need = |table: &str, cols: &[&str]| -> Result<Vec<String>> {
        let have = table_columns(conn, path, table)?;
        let missing: Vec<&str> = cols
            .iter()
            .copied()
            .filter(|c| !have.iter().any(|h| h == c))
            .collect();
        if !missing.is_empty() {
            return Err(not_colmap(format!(
                "table {table} lacks column(s) {}",
                missing.join(", ")
            )));
        }
        Ok(have)
    };
    need(
        "cameras",
        &[
            "camera_id",
            "model",
            "width",
            "height",
            "params",
            "prior_focal_length",
        ],
    )?;
    let image_cols = need("images", &["image_id", "name", "camera_id"])?;
    need("keypoints", &["image_id", "rows", "cols", "data"])?;
    let desc_cols = need("descriptors", &["image_id", "rows", "cols", "data"])?;
    need("matches", &["pair_id", "rows", "cols", "data"])?;
    let tvg_cols = need(
        "two_view_geometries",
        &["pair_id", "rows", "cols", "data", "config", "F", "E", "H"],
    )?;
    let has_qt = tvg_cols.iter().any(|c| c == "qvec") && tvg_cols.iter().any(|c| c == "tvec");
    if !has_qt {
        return Err(not_colmap(
            "table two_view_geometries lacks qvec/tvec (older than COLMAP 3.5)".into(),
        ));
    }
    let has_rigs_and_frames = has("rigs") && has("frames") && has("frame_data");
    let has_descriptor_type = desc_cols.iter().any(|c| c == "type");
    let user_version: i64 = conn
        .query_row("PRAGMA user_version", [], |r| r.get(0))
        .map_err(|e| Error::sqlite(path, e))?;
    Ok(SchemaInfo {
        layout: if has_rigs_and_frames && has_descriptor_type {
            SchemaLayout::Colmap4
        } else {
            SchemaLayout::Colmap3
        },
        user_version,
        has_rigs_and_frames,
        has_descriptor_type,
        has_two_view_cameras: tvg_cols.iter().any(|c| c == "camera1")
            && tvg_cols.iter().any(|c| c == "camera2"),
        has_image_priors: image_cols.iter().any(|c| c == "prior_qw"),
        has_pose_priors: has("pose_priors"),
    })
}

fn rig_frame_state(conn: &Connection, path: &Path, schema: &SchemaInfo) -> Result<RigFrameState> {
    if !schema.has_rigs_and_frames {
        return Ok(RigFrameState::Absent);
    }
    let q = |sql: &str| -> Result<i64> {
        conn.query_row(sql, [], |r| r.get(0))
            .map_err(|e| Error::sqlite(path, e))
    };
    let rigs = q("SELECT count(*) FROM rigs")?;
    let frames = q("SELECT count(*) FROM frames")?;
    if rigs == 0 && frames == 0 && q("SELECT count(*) FROM frame_data")? == 0 {
        return Ok(RigFrameState::Empty);
    }
    // Every image in exactly one frame, every frame of an existing rig, every camera data id an image.
    let images_without_frame =
        q("SELECT count(*) FROM images i WHERE NOT EXISTS (SELECT 1 FROM frame_data d WHERE d.sensor_type = 0 AND d.data_id = i.image_id)")?;
    let dangling_data = q("SELECT count(*) FROM frame_data d WHERE d.sensor_type = 0 AND (NOT EXISTS (SELECT 1 FROM images i WHERE i.image_id = d.data_id AND i.camera_id = d.sensor_id) OR NOT EXISTS (SELECT 1 FROM frames f WHERE f.frame_id = d.frame_id))")?;
    let dangling_frames = q("SELECT count(*) FROM frames f WHERE NOT EXISTS (SELECT 1 FROM rigs r WHERE r.rig_id = f.rig_id)")?;
    if images_without_frame > 0 || dangling_data > 0 || dangling_frames > 0 {
        return Ok(RigFrameState::Partial);
    }
    let sensors = q("SELECT count(*) FROM rig_sensors")?;
    let multi_data_frames = q("SELECT count(*) FROM (SELECT frame_id FROM frame_data GROUP BY frame_id HAVING count(*) > 1)")?;
    let non_camera_refs = q("SELECT count(*) FROM rigs WHERE ref_sensor_type != 0")?;
    if sensors == 0 && multi_data_frames == 0 && non_camera_refs == 0 {
        Ok(RigFrameState::CompleteTrivial)
    } else {
        Ok(RigFrameState::Complete)
    }
}

mod writer;
pub use writer::Writer;

#[cfg(test)]
mod tests;
