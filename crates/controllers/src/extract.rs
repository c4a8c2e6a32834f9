//! `endosfm extract`: frames from the video crate's [`FrameSource`] (decoded on its own thread)
//! go through one [`Extractor`] (`endosfm-features`) on this thread, and the features are written
//! to the COLMAP database by a third thread as they are produced, one transaction per frame. A
//! killed run resumes: frames whose image already has keypoints are decoded but not extracted again.
//!
//! Besides COLMAP's tables the database gets `endosfm_feature_stats` (one row per image name:
//! model, keypoint count, specular keypoints, scores) and `endosfm_extract_runs` (one row per run).
//! COLMAP ignores tables it does not know.

use std::collections::HashSet;
use std::path::{Path, PathBuf};
use std::sync::mpsc;
use std::time::Instant;

use endosfm_colmap::{Database, DescriptorType, Descriptors, Keypoints};
use endosfm_progress::Progress;
use endosfm_video::{DecodeOptions, Frame, FrameDecision, FrameSource};
use rusqlite::{params, Connection, OptionalExtension};

use endosfm_features::ResolvedModel;
use endosfm_features::{
    check_mask, open_extractor, Extractor, ExtractorOptions, FeatureError, GrayFrame, MaskOptions,
    Postprocessor, RawOutputs,
};

/// The statistics table (keyed by image name, written before the COLMAP rows of the same frame).
pub const STATS_TABLE: &str = "endosfm_feature_stats";
/// The per-run table.
pub const RUNS_TABLE: &str = "endosfm_extract_runs";

/// Errors of an extraction run.
#[derive(Debug, thiserror::Error)]
pub enum PipelineError {
    /// Decoding failed.
    #[error(transparent)]
    Video(#[from] endosfm_video::VideoError),
    /// The database could not be read or written.
    #[error(transparent)]
    Colmap(#[from] endosfm_colmap::Error),
    /// The statistics tables could not be read or written.
    #[error("{path}: {what}: {source}")]
    Sqlite {
        /// The database.
        path: PathBuf,
        /// What was being done.
        what: String,
        /// SQLite's error.
        source: rusqlite::Error,
    },
    /// Feature extraction failed.
    #[error(transparent)]
    Feature(#[from] FeatureError),
    /// Feature extraction failed on one frame.
    #[error("frame '{frame}': {error}")]
    AtFrame {
        /// The frame's image name.
        frame: String,
        /// What went wrong (part of the message, not a separate `source`, so the CLI prints it
        /// once).
        error: FeatureError,
    },
    /// A camera specification that does not parse or fit.
    #[error("camera: {0}")]
    Camera(String),
    /// The mask does not fit the frames.
    #[error("mask '{path}': {detail}")]
    Mask {
        /// The mask file.
        path: PathBuf,
        /// What is wrong.
        detail: String,
    },
    /// The database already holds features that this run cannot extend.
    #[error("{path}: {detail}")]
    Incompatible {
        /// The database.
        path: PathBuf,
        /// What is wrong and how to proceed.
        detail: String,
    },
    /// The writer thread stopped.
    #[error("database writer stopped unexpectedly")]
    WriterGone,
}

/// What to extract, from where, into where.
#[derive(Debug, Clone)]
pub struct ExtractJob {
    /// A video file or a folder of images.
    pub input: PathBuf,
    /// The COLMAP database (created when missing).
    pub database: PathBuf,
    /// Decoding options (time range, step, fps, crop, resize).
    pub decode: DecodeOptions,
    /// Camera model name (COLMAP's, e.g. SIMPLE_RADIAL, OPENCV_FISHEYE); default SIMPLE_RADIAL.
    pub camera_model: Option<String>,
    /// Camera parameters as "p1,p2,..." at the source resolution (scaled with crop and resize);
    /// default: COLMAP-like guess from the frame size.
    pub camera_params: Option<String>,
    /// A COLMAP cameras.txt holding the calibration (instead of model and parameters).
    pub camera_file: Option<PathBuf>,
    /// Frame selection (blur, exposure, too little motion); `None` keeps every frame.
    pub selection: Option<endosfm_video::SelectionOptions>,
    /// Where the per-frame kept/dropped decisions go (frames.csv).
    pub frames_csv: Option<PathBuf>,
    /// Where the valid-region mask (the endoscope's image circle) comes from.
    pub mask: MaskSource,
    /// Drop keypoints on pixels brighter than this (0..1; e.g. 0.7 for specularities).
    pub max_gray: Option<f32>,
    /// Write the masks for inspection into this folder (`endosfm_video::MaskWriter`'s layout:
    /// the endoscope mask, each extracted frame's specularity weight and its COLMAP mask).
    pub save_masks: Option<PathBuf>,
    /// The model to run.
    pub model: ResolvedModel,
    /// Extractor settings.
    pub extractor: ExtractorOptions,
}

/// The valid-region mask of a run.
#[derive(Debug, Clone, PartialEq, Default)]
pub enum MaskSource {
    /// Every pixel is valid.
    #[default]
    None,
    /// A PNG (non-zero = valid), of the source or the delivered frame size (the video crate's
    /// `EndoscopeMask::from_png`).
    File(PathBuf),
    /// Detected from up to 32 frames spread over the input (`EndoscopeMask::detect_in_source`).
    Detect,
}

/// What a run did.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct ExtractSummary {
    /// Frames delivered by the decoder.
    pub frames: u64,
    /// Frames extracted in this run.
    pub extracted: u64,
    /// Frames dropped by frame selection (blurred, badly exposed, too little motion).
    pub dropped: u64,
    /// Frames skipped because the database already had their keypoints.
    pub resumed: u64,
    /// Keypoints written in this run.
    pub keypoints: u64,
    /// Of those, on specular pixels (gray > 0.7).
    pub specular_keypoints: u64,
    /// Wall time of the run in seconds.
    pub seconds: f64,
    /// Time spent in inference plus post-processing (on two threads, so it can exceed `seconds`).
    pub extract_seconds: f64,
    /// The camera id used.
    pub camera_id: u32,
    /// Images of an input folder not used because their file names are not UTF-8 (database
    /// image names are UTF-8 text); each is named in a warning.
    pub unusable_files: u64,
}

impl ExtractSummary {
    /// Fraction of this run's keypoints on specular pixels.
    pub fn specular_fraction(&self) -> f64 {
        if self.keypoints == 0 {
            0.0
        } else {
            self.specular_keypoints as f64 / self.keypoints as f64
        }
    }
}

fn sql_err<'a>(path: &'a Path, what: &str) -> impl FnOnce(rusqlite::Error) -> PipelineError + 'a {
    let what = what.to_string();
    move |source| PipelineError::Sqlite {
        path: path.to_path_buf(),
        what,
        source,
    }
}

fn open_stats(path: &Path) -> Result<Connection, PipelineError> {
    let conn = Connection::open(path).map_err(sql_err(path, "opening the statistics tables"))?;
    conn.busy_timeout(std::time::Duration::from_secs(30))
        .map_err(sql_err(path, "setting busy timeout"))?;
    conn.execute_batch(&format!(
        "CREATE TABLE IF NOT EXISTS {STATS_TABLE} (
            name TEXT PRIMARY KEY NOT NULL,
            model TEXT NOT NULL,
            frame_index INTEGER NOT NULL,
            timestamp_s REAL NOT NULL,
            num_keypoints INTEGER NOT NULL,
            num_specular INTEGER NOT NULL,
            specular_fraction REAL NOT NULL,
            scores BLOB NOT NULL);
         CREATE TABLE IF NOT EXISTS {RUNS_TABLE} (
            run_id INTEGER PRIMARY KEY,
            model TEXT NOT NULL,
            input TEXT NOT NULL,
            frames INTEGER NOT NULL,
            extracted INTEGER NOT NULL,
            resumed INTEGER NOT NULL,
            keypoints INTEGER NOT NULL,
            specular_keypoints INTEGER NOT NULL,
            specular_fraction REAL NOT NULL,
            seconds REAL NOT NULL);"
    ))
    .map_err(sql_err(path, "creating the statistics tables"))?;
    Ok(conn)
}

/// Image names whose keypoints are already stored.
fn done_images(conn: &Connection, path: &Path) -> Result<HashSet<String>, PipelineError> {
    let mut st = conn
        .prepare(
            "SELECT images.name FROM images JOIN keypoints ON keypoints.image_id = images.image_id",
        )
        .map_err(sql_err(path, "listing extracted images"))?;
    let rows = st
        .query_map([], |r| r.get::<_, String>(0))
        .map_err(sql_err(path, "listing extracted images"))?;
    rows.collect::<rusqlite::Result<_>>()
        .map_err(sql_err(path, "listing extracted images"))
}

fn stored_models(conn: &Connection, path: &Path) -> Result<Vec<String>, PipelineError> {
    let mut st = conn
        .prepare(&format!("SELECT DISTINCT model FROM {STATS_TABLE}"))
        .map_err(sql_err(path, "reading stored models"))?;
    let rows = st
        .query_map([], |r| r.get::<_, String>(0))
        .map_err(sql_err(path, "reading stored models"))?;
    rows.collect::<rusqlite::Result<_>>()
        .map_err(sql_err(path, "reading stored models"))
}

fn load_mask(path: &Path, geom: &endosfm_video::FrameGeometry) -> Result<Vec<u8>, PipelineError> {
    let m =
        endosfm_video::EndoscopeMask::from_png(path, geom).map_err(|e| PipelineError::Mask {
            path: path.to_path_buf(),
            detail: e.to_string(),
        })?;
    Ok(m.mask.into_raw())
}

/// The camera for a run: the one the database's images use when it has images (it must have the
/// frames' size), else a new one from the job's model and parameters.
fn choose_camera(
    db: &mut Database,
    job: &ExtractJob,
    geom: &endosfm_video::FrameGeometry,
) -> Result<u32, PipelineError> {
    let (w, h) = (geom.width, geom.height);
    let images = db.images()?;
    if let Some(first) = images.first() {
        let cam = db
            .camera(first.camera_id)?
            .ok_or_else(|| PipelineError::Incompatible {
                path: job.database.clone(),
                detail: format!(
                    "image '{}' refers to missing camera {}",
                    first.name, first.camera_id
                ),
            })?;
        if (cam.camera.width, cam.camera.height) != (w as u64, h as u64) {
            return Err(PipelineError::Incompatible {
                path: job.database.clone(),
                detail: format!(
                    "its camera {} is {}x{}, the delivered frames are {w}x{h}; use a new database or the same crop/resize",
                    cam.camera_id, cam.camera.width, cam.camera.height
                ),
            });
        }
        return Ok(cam.camera_id);
    }
    let spec = endosfm_video::CameraSpec::from_args(
        job.camera_model.as_deref(),
        job.camera_params.as_deref(),
        job.camera_file.as_deref(),
        None,
    )?;
    // Calibrations refer to the source frames; the camera is cropped and rescaled with them.
    let resolved = endosfm_video::VideoCamera::resolve(&spec, geom)?;
    debug_assert_eq!(
        (resolved.camera.width, resolved.camera.height),
        (w as u64, h as u64)
    );
    let camera = resolved.camera;
    let prior = !matches!(resolved.origin, endosfm_video::CameraOrigin::Guess);
    Ok(db.write(|wr| wr.add_camera(&camera, prior))?)
}

/// One inferred frame on its way to post-processing and storage.
struct Produced {
    name: String,
    frame_index: u64,
    timestamp_s: f64,
    width: usize,
    height: usize,
    gray: Vec<u8>,
    raw: RawOutputs,
}

/// What the writer thread needs besides the frames: the database, the statistics connection and
/// the post-processing of the job's extractor.
struct WriterContext {
    db: Database,
    stats: Connection,
    db_path: PathBuf,
    label: String,
    post: Postprocessor,
    mask: Option<Vec<u8>>,
    max_gray: Option<f32>,
    camera_id: u32,
    kind: DescriptorType,
    dim: usize,
}

/// Keypoints, specular keypoints and post-processing seconds the writer thread stored.
type WriterTotals = (u64, u64, f64);

/// Runs an extraction job; progress counts the frames delivered, its note the frames extracted.
pub fn extract_to_database(
    job: &ExtractJob,
    progress: &dyn Progress,
) -> Result<ExtractSummary, PipelineError> {
    let start = Instant::now();
    let source = FrameSource::open(&job.input, &job.decode)?;
    let geom = *source.geometry();
    for f in source.unusable_files() {
        tracing::warn!(
            "{}: not used: its file name is not UTF-8, and database image names must be UTF-8 text (rename the file)",
            f.display()
        );
    }
    let unusable_files = source.unusable_files().len() as u64;
    // The runtime and model are checked before the database is touched.
    let mut extractor = open_extractor(&job.model.path, job.model.architecture, &job.extractor)?;
    let mut db = Database::create(&job.database)?;
    let stats = open_stats(&job.database)?;
    let model_label = job
        .model
        .info
        .map(|i| i.name.to_string())
        .unwrap_or_else(|| job.model.path.display().to_string());
    let existing = stored_models(&stats, &job.database)?;
    if let Some(other) = existing.iter().find(|m| **m != model_label) {
        return Err(PipelineError::Incompatible {
            path: job.database.clone(),
            detail: format!("holds features of model '{other}', this run uses '{model_label}'; use a new database"),
        });
    }
    let done = done_images(&stats, &job.database)?;
    let camera_id = choose_camera(&mut db, job, &geom)?;
    let mask = job_mask(job, &geom)?;

    // The writer thread post-processes each inferred frame (overlapping the next inference) and
    // writes one stats row, then one COLMAP transaction (image, keypoints, descriptors), in order.
    let (tx, rx) = mpsc::sync_channel::<Produced>(4);
    let ctx = WriterContext {
        db,
        stats,
        db_path: job.database.clone(),
        label: model_label.clone(),
        post: extractor.postprocessor(),
        mask: mask.clone(),
        max_gray: job.max_gray,
        camera_id,
        kind: DescriptorType::from_id(extractor.colmap_descriptor_type()),
        dim: extractor.descriptor_dim(),
    };
    let writer = std::thread::Builder::new()
        .name("endosfm-db-writer".into())
        .spawn(move || -> Result<WriterTotals, PipelineError> {
            let mut ctx = ctx;
            let mut totals = (0u64, 0u64, 0f64);
            for p in rx {
                write_frame(&mut ctx, p, &mut totals)?;
            }
            Ok(totals)
        })
        .map_err(|e| PipelineError::Camera(format!("cannot start the writer thread: {e}")))?;

    let mut summary = ExtractSummary {
        camera_id,
        unusable_files,
        ..Default::default()
    };
    let failure = extract_frames(
        job,
        source,
        extractor.as_mut(),
        mask.as_deref(),
        &done,
        &tx,
        progress,
        &mut summary,
    )?;
    drop(tx);
    let (nk, ns, post_secs) = writer.join().map_err(|_| PipelineError::WriterGone)??;
    summary.keypoints = nk;
    summary.specular_keypoints = ns;
    summary.extract_seconds += post_secs;
    if let Some(e) = failure {
        return Err(e);
    }
    summary.seconds = start.elapsed().as_secs_f64();
    record_run(job, &model_label, &summary)?;
    Ok(summary)
}

/// The job's endoscope mask (row-major, the frames' size), if any: from a file, or detected from
/// the whole source.
fn job_mask(
    job: &ExtractJob,
    geom: &endosfm_video::FrameGeometry,
) -> Result<Option<Vec<u8>>, PipelineError> {
    let (w, h) = (geom.width, geom.height);
    let mask = match &job.mask {
        MaskSource::None => None,
        MaskSource::File(p) => Some(load_mask(p, geom)?),
        MaskSource::Detect => {
            // From the whole source, not the frame range: chunks of one video then share one
            // mask, and so the keypoints of the frames they share.
            let whole = endosfm_video::DecodeOptions {
                start_frame: None,
                end_frame: None,
                ..job.decode.clone()
            };
            let detected = endosfm_video::EndoscopeMask::detect_in_source_if_lit(
                &job.input,
                &whole,
                &endosfm_video::MaskOptions::default(),
                32,
            )?;
            detected.map(|m| {
                tracing::info!(
                    "endoscope mask detected from {} frames: {:.1}% of the image valid",
                    m.frames_used,
                    100.0 * m.valid_fraction()
                );
                m.mask.into_raw()
            })
        }
    };
    if let Some(m) = &mask {
        if m.len() != (w * h) as usize {
            return Err(PipelineError::Mask {
                path: job.input.clone(),
                detail: format!(
                    "mask has {} pixels, the {w}x{h} frames need {}",
                    m.len(),
                    w * h
                ),
            });
        }
    }
    Ok(mask)
}

/// Post-processes one inferred frame and stores it: its statistics row, then its image,
/// keypoints and descriptors in one COLMAP transaction; adds to `totals`.
fn write_frame(
    ctx: &mut WriterContext,
    mut p: Produced,
    totals: &mut WriterTotals,
) -> Result<(), PipelineError> {
    let t = Instant::now();
    let frame = GrayFrame::new(p.width, p.height, &p.gray)?;
    let opts = MaskOptions {
        valid: ctx.mask.as_deref(),
        max_gray: ctx.max_gray,
    };
    let features = (ctx.post)(&mut p.raw, &frame, &opts);
    totals.2 += t.elapsed().as_secs_f64();
    totals.0 += features.len() as u64;
    totals.1 += features.specular_keypoints as u64;
    tracing::debug!(
        "{}: {} keypoints, {:.1}% specular",
        p.name,
        features.len(),
        100.0 * features.specular_fraction()
    );
    let scores: Vec<u8> = features
        .keypoints
        .iter()
        .flat_map(|k| k.score.to_le_bytes())
        .collect();
    ctx.stats
        .execute(
            &format!("INSERT OR REPLACE INTO {STATS_TABLE} (name, model, frame_index, timestamp_s, num_keypoints, num_specular, specular_fraction, scores) VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8)"),
            params![
                p.name,
                ctx.label,
                p.frame_index as i64,
                p.timestamp_s,
                features.len() as i64,
                features.specular_keypoints as i64,
                features.specular_fraction(),
                scores
            ],
        )
        .map_err(sql_err(&ctx.db_path, "writing feature statistics"))?;
    let kps = Keypoints::from_xy(&features.colmap_keypoints());
    let desc = Descriptors::from_f32(ctx.kind, ctx.dim, &features.descriptors)?;
    // An image row without keypoints (added by another tool) is reused.
    let existing = ctx.db.image_by_name(&p.name)?.map(|i| i.image_id);
    let camera_id = ctx.camera_id;
    ctx.db.write(|wr| {
        let id = match existing {
            Some(id) => id,
            None => wr.add_image(&p.name, camera_id)?,
        };
        wr.write_keypoints(id, &kps)?;
        wr.write_descriptors(id, &desc)
    })?;
    Ok(())
}

/// The job's frame selector, if any, restricted to the mask.
fn job_selector(
    job: &ExtractJob,
    mask: Option<&[u8]>,
    (w, h): (u32, u32),
) -> Option<endosfm_video::FrameSelector> {
    job.selection.clone().map(|opts| {
        let selector = endosfm_video::FrameSelector::new(opts);
        match mask {
            Some(m) => match image::GrayImage::from_raw(w, h, m.to_vec()) {
                Some(img) => selector.with_mask(img),
                None => selector,
            },
            None => selector,
        }
    })
}

/// The writer of [`ExtractJob::save_masks`], if set, with the endoscope mask already written.
fn job_mask_writer(
    job: &ExtractJob,
    mask: Option<&[u8]>,
    (w, h): (u32, u32),
) -> Result<Option<(endosfm_video::MaskWriter, endosfm_video::EndoscopeMask)>, PipelineError> {
    let Some(dir) = &job.save_masks else {
        return Ok(None);
    };
    let writer = endosfm_video::MaskWriter::new(dir)?;
    let mut endoscope = endosfm_video::EndoscopeMask::full(w, h);
    if let Some(img) = mask.and_then(|m| image::GrayImage::from_raw(w, h, m.to_vec())) {
        endoscope.mask = img;
    }
    writer.write_endoscope(&endoscope)?;
    Ok(Some((writer, endoscope)))
}

/// Decodes, selects and infers the frames of `source` and sends them to the writer. Returns the
/// error that stopped the stream early (decoding, mask or network), if any; errors of the
/// side outputs (frames CSV, masks) are returned directly.
#[allow(clippy::too_many_arguments)]
fn extract_frames(
    job: &ExtractJob,
    source: FrameSource,
    extractor: &mut dyn Extractor,
    mask: Option<&[u8]>,
    done: &HashSet<String>,
    tx: &mpsc::SyncSender<Produced>,
    progress: &dyn Progress,
    summary: &mut ExtractSummary,
) -> Result<Option<PipelineError>, PipelineError> {
    let geom = *source.geometry();
    let size = (geom.width, geom.height);
    // Selection runs on every frame, resumed ones too, so that a rerun decides exactly as before.
    let mut selector = job_selector(job, mask, size);
    let mut sink = FrameSink {
        job,
        extractor,
        mask,
        done,
        tx,
        progress,
        summary,
        mask_writer: job_mask_writer(job, mask, size)?,
        frames_csv: match &job.frames_csv {
            Some(path) => Some(endosfm_video::FramesCsvWriter::create(path)?),
            None => None,
        },
    };
    let mut failure = None;
    let mut stopped = false;
    for frame in source {
        let frame = match frame {
            Ok(f) => f,
            Err(e) => {
                failure = Some(PipelineError::from(e));
                break;
            }
        };
        sink.summary.frames += 1;
        let decided = match selector.as_mut() {
            Some(selector) => selector.push(frame).into_iter().map(selected).collect(),
            None => vec![(frame, None)],
        };
        if let Flow::Stop(error) = sink.take_all(decided)? {
            failure = error;
            stopped = true;
            break;
        }
    }
    // The frames still in the selector's window decoded well: they are processed after a
    // decoding error too.
    if let (false, Some(selector)) = (stopped, selector.as_mut()) {
        let decided = selector.finish().into_iter().map(selected).collect();
        if let Flow::Stop(error) = sink.take_all(decided)? {
            failure = failure.or(error);
        }
    }
    if let Some(csv) = sink.frames_csv {
        csv.finish()?;
    }
    Ok(failure)
}

/// A frame with its selection decision, as [`FrameSink::take`] takes it.
fn selected((frame, decision): (Frame, FrameDecision)) -> (Frame, Option<FrameDecision>) {
    (frame, Some(decision))
}

/// Whether the stream goes on after a frame.
enum Flow {
    Continue,
    /// Stop: with the error that ended it (decoding, mask or network), or none when the writer
    /// failed (its error is reported by the writer).
    Stop(Option<PipelineError>),
}

/// Where the selected frames go: frames.csv, the mask files, the network and the writer.
struct FrameSink<'a> {
    job: &'a ExtractJob,
    extractor: &'a mut dyn Extractor,
    mask: Option<&'a [u8]>,
    done: &'a HashSet<String>,
    tx: &'a mpsc::SyncSender<Produced>,
    progress: &'a dyn Progress,
    summary: &'a mut ExtractSummary,
    mask_writer: Option<(endosfm_video::MaskWriter, endosfm_video::EndoscopeMask)>,
    frames_csv: Option<endosfm_video::FramesCsvWriter>,
}

impl FrameSink<'_> {
    /// Takes frames in order until one stops the stream.
    fn take_all(
        &mut self,
        decided: Vec<(Frame, Option<FrameDecision>)>,
    ) -> Result<Flow, PipelineError> {
        for (frame, decision) in decided {
            if let Flow::Stop(error) = self.take(frame, decision)? {
                return Ok(Flow::Stop(error));
            }
        }
        Ok(Flow::Continue)
    }

    /// Takes one frame with its selection decision (none: every frame is kept).
    fn take(
        &mut self,
        frame: Frame,
        decision: Option<FrameDecision>,
    ) -> Result<Flow, PipelineError> {
        if let Some(decision) = decision {
            if let Some(csv) = self.frames_csv.as_mut() {
                csv.write(&decision)?;
            }
            if !decision.kept() {
                self.summary.dropped += 1;
                return Ok(Flow::Continue);
            }
        }
        let name = frame.image_name();
        if self.done.contains(&name) {
            self.summary.resumed += 1;
            return Ok(Flow::Continue);
        }
        if let Some((writer, endoscope)) = &self.mask_writer {
            let specular = endosfm_video::specular_pixels(&frame.gray);
            let weights = endosfm_video::specularity_weight(&frame.gray);
            writer.write_frame(&name, endoscope, &specular, &weights)?;
        }
        let t = Instant::now();
        let (fw, fh) = (frame.gray.width() as usize, frame.gray.height() as usize);
        let gray = frame.gray.into_raw();
        let gf = GrayFrame::new(fw, fh, &gray)?;
        let opts = MaskOptions {
            valid: self.mask,
            max_gray: self.job.max_gray,
        };
        if let Err(e) = check_mask(&gf, &opts) {
            return Ok(Flow::Stop(Some(e.into())));
        }
        let raw = match self.extractor.run_network(&gf) {
            Ok(r) => r,
            Err(source) => {
                return Ok(Flow::Stop(Some(PipelineError::AtFrame {
                    frame: name,
                    error: source,
                })))
            }
        };
        self.summary.extract_seconds += t.elapsed().as_secs_f64();
        self.summary.extracted += 1;
        let produced = Produced {
            name,
            frame_index: frame.index,
            timestamp_s: frame.timestamp_s,
            width: fw,
            height: fh,
            gray,
            raw,
        };
        if self.tx.send(produced).is_err() {
            return Ok(Flow::Stop(None)); // the writer failed; its error is reported below
        }
        self.progress.set_done(self.summary.frames);
        self.progress
            .set_note(&format!("{} extracted", self.summary.extracted));
        Ok(Flow::Continue)
    }
}

/// Appends the run's row to [`RUNS_TABLE`].
fn record_run(
    job: &ExtractJob,
    model_label: &str,
    summary: &ExtractSummary,
) -> Result<(), PipelineError> {
    let stats = open_stats(&job.database)?;
    stats
        .execute(
            &format!("INSERT INTO {RUNS_TABLE} (model, input, frames, extracted, resumed, keypoints, specular_keypoints, specular_fraction, seconds) VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9)"),
            params![
                model_label,
                job.input.display().to_string(),
                summary.frames as i64,
                summary.extracted as i64,
                summary.resumed as i64,
                summary.keypoints as i64,
                summary.specular_keypoints as i64,
                summary.specular_fraction(),
                summary.seconds
            ],
        )
        .map_err(sql_err(&job.database, "writing the run statistics"))?;
    Ok(())
}

/// Per-image statistics as stored: (name, model, keypoints, specular keypoints).
pub fn read_stats(database: &Path) -> Result<Vec<(String, String, u64, u64)>, PipelineError> {
    let conn = Connection::open(database).map_err(sql_err(database, "opening"))?;
    let exists: Option<String> = conn
        .query_row(
            "SELECT name FROM sqlite_master WHERE type = 'table' AND name = ?1",
            [STATS_TABLE],
            |r| r.get(0),
        )
        .optional()
        .map_err(sql_err(database, "reading the schema"))?;
    if exists.is_none() {
        return Ok(Vec::new());
    }
    let mut st = conn
        .prepare(&format!("SELECT name, model, num_keypoints, num_specular FROM {STATS_TABLE} ORDER BY frame_index, name"))
        .map_err(sql_err(database, "reading feature statistics"))?;
    let rows = st
        .query_map([], |r| {
            Ok((
                r.get(0)?,
                r.get(1)?,
                r.get::<_, i64>(2)? as u64,
                r.get::<_, i64>(3)? as u64,
            ))
        })
        .map_err(sql_err(database, "reading feature statistics"))?;
    rows.collect::<rusqlite::Result<_>>()
        .map_err(sql_err(database, "reading feature statistics"))
}
