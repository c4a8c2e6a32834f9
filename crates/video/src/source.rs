use std::collections::VecDeque;
use std::io::{BufRead, BufReader, Read};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdout, Command, ExitStatus, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;

use crossbeam_channel::{bounded, unbounded, Receiver, Sender};
use image::{GrayImage, RgbImage};

use crate::error::{Result, VideoError};
use crate::folder::list_images_split;
use crate::options::{DecodeOptions, FrameGeometry};
use crate::probe::{last_lines, probe, VideoInfo};
use crate::seek::{plan_seek, SeekPlan};
use crate::tools::FfmpegTools;

/// One delivered frame.
#[derive(Debug, Clone)]
pub struct Frame {
    /// Position among all frames of the source (before step / target-fps thinning).
    pub index: u64,
    /// Presentation time in seconds.
    pub timestamp_s: f64,
    /// 8-bit gray image (for videos: ffmpeg's full-range luma; for RGB input BT.601 luma).
    pub gray: GrayImage,
    /// The colour image when [`DecodeOptions::rgb`] is set.
    pub rgb: Option<RgbImage>,
    /// The source file name for image folders.
    pub file_name: Option<String>,
}

impl Frame {
    /// Width in pixels.
    pub fn width(&self) -> u32 {
        self.gray.width()
    }

    /// Height in pixels.
    pub fn height(&self) -> u32 {
        self.gray.height()
    }

    /// A stable image name for databases and mask files: the file name for image folders,
    /// `frame_NNNNNN.png` (the index, zero-padded to 6) for videos.
    pub fn image_name(&self) -> String {
        self.file_name
            .clone()
            .unwrap_or_else(|| format!("frame_{:06}.png", self.index))
    }
}

/// What a [`FrameSource`] reads.
#[derive(Debug, Clone, PartialEq)]
pub enum SourceKind {
    /// A video file and its probed stream.
    Video(VideoInfo),
    /// A folder of images and its naturally sorted file list.
    Folder {
        /// The folder.
        path: PathBuf,
        /// The images, in delivery order.
        files: Vec<PathBuf>,
    },
}

/// What happened while decoding, complete once the iterator has ended.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct DecodeReport {
    /// Frames decoded from the stream (in the requested time range, before thinning).
    pub decoded: u64,
    /// Frames delivered by the iterator.
    pub delivered: u64,
    /// The stream broke before its end (truncated or corrupt file); frames so far were kept.
    pub truncated: bool,
    /// The iterator has reached the end of the stream (or the end time).
    pub finished: bool,
    /// Human-readable warnings (also logged with `tracing::warn!`).
    pub warnings: Vec<String>,
    /// The frame the decoder sought to for [`DecodeOptions::start_frame`] (its index), or None
    /// when it decoded from the start.
    pub sought_to: Option<u64>,
}

/// A stream of frames from a video or an image folder; iterate it to get the frames.
///
/// ```no_run
/// use endosfm_video::{DecodeOptions, FrameSource};
/// let opts = DecodeOptions { max_side: Some(640), step: 2, ..Default::default() };
/// let mut src = FrameSource::open("clip.mp4".as_ref(), &opts)?;
/// for frame in &mut src {
///     let frame = frame?;
///     println!("{} at {:.3} s: {}x{}", frame.index, frame.timestamp_s, frame.width(), frame.height());
/// }
/// assert!(!src.report().truncated);
/// # Ok::<(), endosfm_video::VideoError>(())
/// ```
///
/// Frame sources: a video decoded by an ffmpeg child process, or an image folder, streamed
/// frame by frame from a decoding thread through a bounded queue.
///
/// Video frames come in their stored orientation (`-noautorotate`; the sizes are ffprobe's),
/// audio and subtitle streams are ignored. Time stamps are the decoder's presentation time
/// stamps, in seconds on the file's time line (0 = start of the container). The frame index is
/// the frame's position among all decoded frames of the stream, before `step` and `target_fps`
/// thin them out; with a start time the index of the first frame is derived from its time stamp
/// and the average frame rate (exact for constant-rate video). A start frame is reached by a
/// checked seek where the stream allows it, else by decoding from frame 0, with the same frames
/// either way ([`DecodeOptions::seek`]).
///
/// A stream that breaks in the middle (truncated file, corrupt packets) keeps the frames decoded so
/// far: the iterator ends normally, a warning is logged and [`DecodeReport::truncated`] is set. A
/// stream without a single decodable frame yields one [`VideoError::NoFrames`].
pub struct FrameSource {
    kind: SourceKind,
    unusable: Vec<PathBuf>,
    folder_fps: f64,
    geometry: FrameGeometry,
    rx: Option<Receiver<Result<Frame>>>,
    report: Arc<Mutex<DecodeReport>>,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
}

impl std::fmt::Debug for FrameSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FrameSource")
            .field("kind", &self.kind)
            .field("geometry", &self.geometry)
            .finish_non_exhaustive()
    }
}

impl FrameSource {
    /// Opens a video file (anything ffmpeg reads) or a folder of PNG/JPEG images and starts the
    /// decoding thread. Fails early on a missing path, a file that is not a video, a video
    /// without a video stream, missing ffmpeg, and options that do not fit the source.
    pub fn open(path: &Path, opts: &DecodeOptions) -> Result<FrameSource> {
        opts.validate()?;
        if !path.exists() {
            return Err(VideoError::NotFound {
                path: path.to_path_buf(),
            });
        }
        if path.is_dir() {
            Self::open_folder(path, opts)
        } else {
            let tools = FfmpegTools::locate()?;
            Self::open_video(&tools, path, opts)
        }
    }

    /// The geometry (source size, crop, delivered size) that [`FrameSource::open`] would give,
    /// without starting a decoder: ffprobe for a video, the first image's header for a folder.
    /// Fails as `open` does on a missing path, a file that is not a video, missing ffmpeg and
    /// options that do not fit the source; for checking options before any work.
    pub fn probe_geometry(path: &Path, opts: &DecodeOptions) -> Result<FrameGeometry> {
        opts.validate()?;
        if !path.exists() {
            return Err(VideoError::NotFound {
                path: path.to_path_buf(),
            });
        }
        let (w, h) = if path.is_dir() {
            let (files, _) = list_images_split(path)?;
            first_image_size(&files[0])?
        } else {
            let info = probe(&FfmpegTools::locate()?, path)?;
            (info.width, info.height)
        };
        opts.geometry(w, h)
    }

    /// Like [`FrameSource::open`] for a video, with explicit ffmpeg tools.
    pub fn open_video(
        tools: &FfmpegTools,
        path: &Path,
        opts: &DecodeOptions,
    ) -> Result<FrameSource> {
        opts.validate()?;
        let info = probe(tools, path)?;
        let geometry = opts.geometry(info.width, info.height)?;
        let (tx, rx) = bounded(opts.queue_len);
        let report = Arc::new(Mutex::new(DecodeReport::default()));
        let stop = Arc::new(AtomicBool::new(false));
        let seek = plan_seek(tools, &info, opts).unwrap_or_else(|why| {
            tracing::warn!(
                "{}: decoding from frame 0 to reach start frame {}, no seeking: {why}",
                path.display(),
                opts.start_frame.unwrap_or(0)
            );
            Vec::new()
        });
        let child = spawn_ffmpeg(tools, &info, &geometry, opts, seek.first())?;
        let job = VideoJob {
            tools: tools.clone(),
            info: info.clone(),
            geometry,
            opts: opts.clone(),
            seek,
            tx,
            report: report.clone(),
            stop: stop.clone(),
        };
        let thread = std::thread::Builder::new()
            .name("endosfm-decode".into())
            .spawn(move || job.run(child))
            .map_err(|e| VideoError::io(path, e))?;
        Ok(FrameSource {
            kind: SourceKind::Video(info),
            unusable: Vec::new(),
            folder_fps: opts.folder_fps,
            geometry,
            rx: Some(rx),
            report,
            stop,
            thread: Some(thread),
        })
    }

    fn open_folder(dir: &Path, opts: &DecodeOptions) -> Result<FrameSource> {
        let (files, unusable) = list_images_split(dir)?;
        let (w, h) = first_image_size(&files[0])?;
        let geometry = opts.geometry(w, h)?;
        let (tx, rx) = bounded(opts.queue_len);
        let report = Arc::new(Mutex::new(DecodeReport::default()));
        let stop = Arc::new(AtomicBool::new(false));
        let job = FolderJob {
            files: files.clone(),
            geometry,
            opts: opts.clone(),
            tx,
            report: report.clone(),
            stop: stop.clone(),
        };
        let thread = std::thread::Builder::new()
            .name("endosfm-decode".into())
            .spawn(move || job.run())
            .map_err(|e| VideoError::io(dir, e))?;
        Ok(FrameSource {
            folder_fps: opts.folder_fps,
            kind: SourceKind::Folder {
                path: dir.to_path_buf(),
                files,
            },
            unusable,
            geometry,
            rx: Some(rx),
            report,
            stop,
            thread: Some(thread),
        })
    }

    /// The source and its probed parameters.
    pub fn kind(&self) -> &SourceKind {
        &self.kind
    }

    /// Images of a folder that are not delivered because their file names are not UTF-8 (frames
    /// are named by their files; database image names are UTF-8 text), in byte order. Not logged
    /// here, since a source is opened more than once per run: the caller says so, once.
    pub fn unusable_files(&self) -> &[PathBuf] {
        &self.unusable
    }

    /// Source size, crop and delivered size.
    pub fn geometry(&self) -> &FrameGeometry {
        &self.geometry
    }

    /// Frame rate of the source (average, else nominal; image folders: [`DecodeOptions::folder_fps`]).
    pub fn fps(&self) -> Option<f64> {
        match &self.kind {
            SourceKind::Video(i) => i.fps(),
            SourceKind::Folder { .. } => Some(self.folder_fps),
        }
    }

    /// A snapshot of the decoding report (complete once iteration has ended).
    pub fn report(&self) -> DecodeReport {
        self.report.lock().map(|r| r.clone()).unwrap_or_default()
    }
}

impl Iterator for FrameSource {
    type Item = Result<Frame>;

    fn next(&mut self) -> Option<Result<Frame>> {
        let rx = self.rx.as_ref()?;
        match rx.recv() {
            Ok(item) => Some(item),
            Err(_) => {
                // The decoding thread has finished: join it so the report is final.
                self.rx = None;
                if let Some(t) = self.thread.take() {
                    let _ = t.join();
                }
                None
            }
        }
    }
}

impl Drop for FrameSource {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        // Dropping the receiver makes a blocked `send` fail, so the thread wakes up and exits.
        self.rx = None;
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

fn first_image_size(path: &Path) -> Result<(u32, u32)> {
    image::image_dimensions(path).map_err(|e| VideoError::Image {
        path: path.to_path_buf(),
        source: e,
    })
}

/// Keeps the first frame of each `1/fps` bin of the time line: drops, never duplicates.
#[derive(Debug, Clone)]
pub(crate) struct FpsThinner {
    fps: Option<f64>,
    last_bin: Option<i64>,
}

impl FpsThinner {
    pub(crate) fn new(fps: Option<f64>) -> Self {
        FpsThinner {
            fps,
            last_bin: None,
        }
    }

    pub(crate) fn keep(&mut self, t: f64) -> bool {
        let Some(fps) = self.fps else { return true };
        // The epsilon absorbs time-base rounding for frames that sit exactly on a bin edge.
        let bin = (t * fps + 1e-6).floor() as i64;
        if self.last_bin.is_some_and(|b| bin <= b) {
            return false;
        }
        self.last_bin = Some(bin);
        true
    }
}

/// The filter chain; `first_index` is the source index of the chain's first frame (non-zero
/// after a seek), so that `step` keeps the whole source's multiples.
fn filter_graph(geometry: &FrameGeometry, step: u32, first_index: u64) -> String {
    let mut f = vec!["showinfo=checksum=0".to_string()];
    if step > 1 && first_index > 0 {
        f.push(format!("select=not(mod(n+{first_index}\\,{step}))"));
    } else if step > 1 {
        f.push(format!("select=not(mod(n\\,{step}))"));
    }
    let c = geometry.crop;
    if c.x != 0
        || c.y != 0
        || c.width != geometry.source_width
        || c.height != geometry.source_height
    {
        f.push(format!(
            "crop={}:{}:{}:{}:exact=1",
            c.width, c.height, c.x, c.y
        ));
    }
    if geometry.is_resized() {
        // Area averaging for downscaling: no aliasing of fine mucosal texture.
        f.push(format!(
            "scale={}:{}:flags=area",
            geometry.width, geometry.height
        ));
    }
    f.push("showinfo=checksum=0".to_string());
    f.join(",")
}

fn spawn_ffmpeg(
    tools: &FfmpegTools,
    info: &VideoInfo,
    geometry: &FrameGeometry,
    opts: &DecodeOptions,
    seek: Option<&SeekPlan>,
) -> Result<Child> {
    let mut cmd = Command::new(&tools.ffmpeg);
    cmd.args([
        "-hide_banner",
        "-nostdin",
        "-nostats",
        "-loglevel",
        "level+info",
        "-noautorotate",
    ]);
    if let Some(plan) = seek {
        // Raw time stamps: the frames' identity is checked against the demuxed packets'.
        cmd.arg("-copyts").arg("-ss").arg(plan.ss_arg());
    } else if let Some(s) = opts.start_s.filter(|&s| s > 0.0) {
        cmd.arg("-ss").arg(format!("{s:.6}"));
    }
    if opts.keyframes_only {
        cmd.args(["-skip_frame", "nokey"]);
    }
    cmd.arg("-i").arg(&info.path);
    cmd.args([
        "-map",
        "0:V:0",
        "-an",
        "-sn",
        "-dn",
        "-fps_mode",
        "passthrough",
    ]);
    let first_index = seek.map_or(0, |p| p.first_index);
    cmd.arg("-vf")
        .arg(filter_graph(geometry, opts.step, first_index));
    cmd.args([
        "-f",
        "rawvideo",
        "-pix_fmt",
        if opts.rgb { "rgb24" } else { "gray" },
        "pipe:1",
    ]);
    cmd.stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    cmd.spawn().map_err(|e| VideoError::ToolMissing {
        tool: "ffmpeg",
        env: "FFMPEG",
        tried: format!("{} ({e})", tools.ffmpeg.display()),
    })
}

/// Time stamp of one delivered frame, read from ffmpeg's showinfo lines.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Stamp {
    /// Index among decoded frames (first showinfo, before `select`).
    n: u64,
    /// Seconds relative to the decoding start, if the frame has a pts.
    t: Option<f64>,
    /// The frame's time stamp as ffmpeg reported it (before `pts_offset`).
    pts: Option<i64>,
    /// The time stamp of the chain's first frame (decoded frame 0).
    first_pts: Option<i64>,
    /// The time base of `pts`.
    time_base: Option<(i64, i64)>,
}

#[derive(Debug, Default)]
struct StderrSummary {
    /// Error and warning lines that are not showinfo output, in order (at most 50 kept).
    problems: Vec<String>,
    /// Count of error-level lines.
    errors: usize,
}

/// Parses ffmpeg's stderr: showinfo frame lines become stamps, errors are collected. Time stamps
/// count from `pts_offset` (in the output time base; 0 but for seeking with raw time stamps).
/// `seeking`: errors before the first frame enters the filter chain are not collected: they
/// come from the frames between the seek's landing point and its target, which reference
/// frames before the seek and are dropped.
fn read_stderr(
    stderr: impl Read,
    tx: Sender<Stamp>,
    pts_offset: i64,
    seeking: bool,
) -> StderrSummary {
    let mut summary = StderrSummary::default();
    let mut pre: VecDeque<(i64, u64)> = VecDeque::new();
    let mut post_tb: Option<(i64, i64)> = None;
    let mut first_pts: Option<i64> = None;
    let mut seen_frame = false;
    let reader = BufReader::new(stderr);
    for line in reader.split(b'\n') {
        let Ok(line) = line else { break };
        let line = String::from_utf8_lossy(&line);
        let line = line.trim_end();
        if let Some(rest) = line.strip_prefix("[Parsed_showinfo_") {
            let is_pre = rest.starts_with("0 ");
            let Some(msg) = rest.split("] [info] ").nth(1) else {
                continue;
            };
            if let Some(tb) = msg.strip_prefix("config in time_base: ") {
                if !is_pre {
                    post_tb = parse_tb(tb);
                }
                continue;
            }
            let Some((n, pts)) = parse_frame_line(msg) else {
                continue;
            };
            if is_pre {
                if !seen_frame {
                    first_pts = pts;
                    seen_frame = true;
                }
                pre.push_back((pts.unwrap_or(i64::MIN), n));
            } else {
                // Frames leave the chain in order; skip those `select` dropped.
                let mut orig = None;
                while let Some((p, n0)) = pre.pop_front() {
                    if pts.is_none() || Some(p) == pts {
                        orig = Some(n0);
                        break;
                    }
                }
                let t = match (pts, post_tb) {
                    (Some(p), Some((num, den))) => {
                        Some((p - pts_offset) as f64 * num as f64 / den as f64)
                    }
                    _ => None,
                };
                if tx
                    .send(Stamp {
                        n: orig.unwrap_or(n),
                        t,
                        pts,
                        first_pts,
                        time_base: post_tb,
                    })
                    .is_err()
                {
                    // Consumer gone; keep draining so ffmpeg never blocks on a full stderr pipe.
                }
            }
            continue;
        }
        let is_error =
            line.contains("[error]") || line.contains("[fatal]") || line.contains("[panic]");
        if seeking && !seen_frame {
            if is_error {
                tracing::debug!("before the seek target: {line}");
            }
        } else if is_error || line.contains("[warning]") {
            if is_error {
                summary.errors += 1;
            }
            if summary.problems.len() < 50 {
                summary.problems.push(strip_level_prefix(line));
            }
        }
    }
    summary
}

fn strip_level_prefix(line: &str) -> String {
    line.replace("[error] ", "")
        .replace("[fatal] ", "")
        .replace("[warning] ", "")
        .replace("[panic] ", "")
}

fn parse_tb(s: &str) -> Option<(i64, i64)> {
    let s = s.split(',').next()?.trim();
    let (n, d) = s.split_once('/')?;
    let (n, d): (i64, i64) = (n.parse().ok()?, d.parse().ok()?);
    (n > 0 && d > 0).then_some((n, d))
}

/// `n:  12 pts:   6144 pts_time:0.48 ...` -> (12, Some(6144)); `pts:NOPTS` -> None.
fn parse_frame_line(msg: &str) -> Option<(u64, Option<i64>)> {
    let after = |key: &str| -> Option<&str> {
        let i = msg.find(key)?;
        let rest = msg[i + key.len()..].trim_start();
        Some(rest.split_whitespace().next().unwrap_or(""))
    };
    if !msg.starts_with("n:") {
        return None;
    }
    let n: u64 = after("n:")?.parse().ok()?;
    let pts = after(" pts:")?;
    Some((n, pts.parse::<i64>().ok()))
}

struct VideoJob {
    tools: FfmpegTools,
    info: VideoInfo,
    geometry: FrameGeometry,
    opts: DecodeOptions,
    /// The seeks to try in order (the first one is running); after the last failed check the
    /// decoder restarts from frame 0.
    seek: Vec<SeekPlan>,
    tx: Sender<Result<Frame>>,
    report: Arc<Mutex<DecodeReport>>,
    stop: Arc<AtomicBool>,
}

/// Why a seeking decode gave up (before delivering a frame), and the index of the frame the
/// decoder started at when that is a later frame than planned.
struct SeekMismatch(String, Option<u64>);

impl VideoJob {
    fn run(self, mut child: Child) {
        let mut plans: VecDeque<SeekPlan> = self.seek.iter().cloned().collect();
        let mut retargeted = false;
        while let Some(plan) = plans.pop_front() {
            tracing::debug!(
                "{}: seeking to {} s (frame {}) for start frame {}",
                self.info.path.display(),
                plan.ss_arg(),
                plan.first_index,
                self.opts.start_frame.unwrap_or(0)
            );
            let Err(SeekMismatch(why, landed)) = self.decode(&mut child, Some(&plan)) else {
                return;
            };
            if self.stop.load(Ordering::SeqCst) {
                return; // the consumer is gone
            }
            // A seek that landed on a later key frame (MPEG-TS seeks forward) is retried
            // just before that frame, once.
            if let Some(p) = landed
                .filter(|_| !retargeted)
                .and_then(|k| plan.starting_at(k))
            {
                retargeted = true;
                plans.push_front(p);
            }
            let next = plans.front();
            let then = next.map_or("decoding from frame 0".to_string(), |p| {
                format!("seeking to frame {} instead", p.first_index)
            });
            let msg = format!(
                "{}: seeking to frame {} did not give the frames of decoding from 0 ({why}); {then}",
                self.info.path.display(),
                plan.first_index
            );
            if next.is_some() {
                tracing::debug!("{msg}");
            } else {
                tracing::warn!("{msg}");
            }
            child = match spawn_ffmpeg(&self.tools, &self.info, &self.geometry, &self.opts, next) {
                Ok(c) => c,
                Err(e) => {
                    let _ = self.tx.send(Err(e));
                    if let Ok(mut r) = self.report.lock() {
                        r.finished = true;
                    }
                    return;
                }
            };
        }
        let _ = self.decode(&mut child, None);
    }

    /// Decodes and delivers the frames. With a seek plan, the frames up to the start frame are
    /// checked first (none is delivered before): a mismatch kills ffmpeg and returns the reason.
    fn decode(
        &self,
        child: &mut Child,
        seek: Option<&SeekPlan>,
    ) -> std::result::Result<(), SeekMismatch> {
        let (stamp_tx, stamp_rx) = unbounded();
        let stderr = child.stderr.take();
        let pts_offset = seek.map_or(0, |p| p.pts_offset);
        let stderr_thread = stderr.map(|s| {
            let seeking = seek.is_some();
            std::thread::spawn(move || read_stderr(s, stamp_tx, pts_offset, seeking))
        });
        let mut stdout = child.stdout.take();
        let pass = match self.deliver_frames(stdout.as_mut(), &stamp_rx, seek) {
            Ok(pass) => pass,
            Err(mismatch) => {
                let _ = child.kill();
                drop(stdout);
                let _ = child.wait();
                let _ = stderr_thread.map(|t| t.join());
                return Err(mismatch);
            }
        };
        if seek.is_some() && pass.delivered == 0 && !self.stop.load(Ordering::SeqCst) {
            // Whatever went wrong (nothing after the seek, a broken stream), decoding from 0
            // gives the reference answer, error or not.
            let _ = child.kill();
            drop(stdout);
            let _ = child.wait();
            let _ = stderr_thread.map(|t| t.join());
            return Err(SeekMismatch(
                "no frame delivered after the seek".into(),
                None,
            ));
        }
        if pass.stopped_early {
            let _ = child.kill();
        }
        drop(stdout);
        let status = child.wait().ok();
        let summary = stderr_thread
            .and_then(|t| t.join().ok())
            .unwrap_or_default();
        self.finish(seek, &pass, status, &summary);
        Ok(())
    }

    /// The frame loop: reads each raw frame from ffmpeg's stdout with its time stamp, numbers it,
    /// thins it and sends it, until the stream ends, a limit is reached or the consumer is gone.
    /// With a seek plan, a frame whose stamp disagrees with the plan ends it with the mismatch.
    fn deliver_frames(
        &self,
        mut stdout: Option<&mut ChildStdout>,
        stamp_rx: &Receiver<Stamp>,
        seek: Option<&SeekPlan>,
    ) -> std::result::Result<DecodePass, SeekMismatch> {
        let (w, h) = (self.geometry.width as usize, self.geometry.height as usize);
        let channels = if self.opts.rgb { 3 } else { 1 };
        let frame_bytes = w * h * channels;
        let start = self.opts.start_s.filter(|&s| s > 0.0).unwrap_or(0.0);
        let fps = self.info.fps();
        let mut thinner = FpsThinner::new(self.opts.target_fps);
        let mut index_offset: Option<i64> = None;
        let mut pass = DecodePass {
            frame_bytes,
            ..DecodePass::default()
        };
        while let Some(out) = stdout.as_mut() {
            let mut buf = vec![0u8; frame_bytes];
            match read_full(out, &mut buf) {
                Ok(n) if n == frame_bytes => {}
                Ok(n) => {
                    pass.partial_tail = n;
                    break;
                }
                Err(_) => break,
            }
            let Ok(stamp) = stamp_rx.recv() else {
                pass.missing_stamp = true;
                break;
            };
            if let Some(plan) = seek {
                if let Err(why) = check_seek(plan, &stamp) {
                    let landed = stamp
                        .first_pts
                        .and_then(|p| plan.expected_pts.iter().position(|&q| q == p))
                        .map(|j| plan.first_index + j as u64);
                    return Err(SeekMismatch(why, landed));
                }
            }
            // Time stamps on the file's time line; without a pts, fall back to the frame rate.
            let t = match (stamp.t, fps) {
                (Some(t), _) => start + t,
                (None, Some(f)) => start + stamp.n as f64 / f,
                (None, None) => start,
            };
            let offset = *index_offset.get_or_insert_with(|| {
                if start > 0.0 && !self.opts.keyframes_only {
                    fps.map(|f| (t * f).round() as i64 - stamp.n as i64)
                        .unwrap_or(0)
                } else {
                    0
                }
            });
            if self.opts.end_s.is_some_and(|e| t >= e - 1e-9) {
                pass.stopped_early = true;
                break;
            }
            let index = match (self.opts.keyframes_only, fps, seek) {
                // Key frames are counted alone: the time stamp says where they are.
                (true, Some(fps), _) => (t * fps).round().max(0.0) as u64,
                (_, _, Some(plan)) => plan.first_index + stamp.n,
                _ => (stamp.n as i64 + offset).max(0) as u64,
            };
            if self.opts.end_frame.is_some_and(|e| index >= e) {
                pass.stopped_early = true;
                break;
            }
            // After a seek, as many as decoding from 0 would have decoded.
            pass.decoded = if seek.is_some() {
                index + 1
            } else {
                stamp.n + 1
            };
            if self.opts.start_frame.is_some_and(|s| index < s) || !thinner.keep(t) {
                continue;
            }
            let frame = match make_frame(buf, w as u32, h as u32, self.opts.rgb) {
                Some(mut f) => {
                    f.index = index;
                    f.timestamp_s = t;
                    f
                }
                None => break,
            };
            if self.stop.load(Ordering::SeqCst) || self.tx.send(Ok(frame)).is_err() {
                pass.stopped_early = true;
                break;
            }
            pass.delivered += 1;
        }
        Ok(pass)
    }

    /// After ffmpeg has exited: the warnings (a broken stream, a clear shortfall against the
    /// container's frame count), the no-frames error when nothing was delivered, and the report.
    fn finish(
        &self,
        seek: Option<&SeekPlan>,
        pass: &DecodePass,
        status: Option<ExitStatus>,
        summary: &StderrSummary,
    ) {
        let DecodePass {
            decoded,
            delivered,
            partial_tail,
            frame_bytes,
            ..
        } = *pass;
        let path = self.info.path.display().to_string();
        let mut warnings = Vec::new();
        let mut truncated = false;
        if !pass.stopped_early {
            let failed = status.is_some_and(|s| !s.success());
            if summary.errors > 0 || failed || partial_tail > 0 || pass.missing_stamp {
                truncated = true;
                let mut why = last_lines(&summary.problems.join("\n"), 2);
                if partial_tail > 0 {
                    why = format!(
                        "last frame incomplete ({partial_tail} of {frame_bytes} bytes); {why}"
                    );
                }
                if why.is_empty() {
                    why = format!("ffmpeg exit status {status:?}");
                }
                warnings.push(format!(
                    "{path}: the stream broke after {decoded} decoded frames; keeping them ({why})"
                ));
            } else if self.opts.start_s.is_none()
                && self.opts.end_s.is_none()
                && !self.opts.keyframes_only
            {
                if let Some(exp) = self.info.expected_frames() {
                    // Containers round durations; only a clear shortfall is worth a warning.
                    if decoded + 2 < exp * 95 / 100 {
                        warnings.push(format!(
                            "{path}: decoded {decoded} frames, the container announces {exp}"
                        ));
                    }
                }
            }
        }
        for w in &warnings {
            tracing::warn!("{w}");
        }
        if delivered == 0 && !self.stop.load(Ordering::SeqCst) {
            let detail = if decoded == 0 {
                let mut d = last_lines(&summary.problems.join("\n"), 3);
                if let Some(s) = self.opts.start_s {
                    let range = format!("none at or after the start time {s} s");
                    d = if d.is_empty() {
                        range
                    } else {
                        format!("{range}; {d}")
                    };
                }
                d
            } else {
                format!("{decoded} frames decoded but none left after step/fps/end-time/frame-range thinning")
            };
            let _ = self.tx.send(Err(VideoError::NoFrames {
                path: self.info.path.clone(),
                detail,
            }));
        }
        if let Ok(mut r) = self.report.lock() {
            r.decoded = decoded;
            r.delivered = delivered;
            r.truncated = truncated;
            r.finished = true;
            r.warnings = warnings;
            r.sought_to = seek.map(|p| p.first_index);
        }
    }
}

/// What one pass of [`VideoJob::deliver_frames`] saw.
#[derive(Debug, Default)]
struct DecodePass {
    /// Bytes of one raw frame.
    frame_bytes: usize,
    /// Frames decoded (after a seek, as many as decoding from 0 would have decoded).
    decoded: u64,
    /// Frames sent to the consumer.
    delivered: u64,
    /// Bytes of an incomplete last frame (0 when the stream ended on a frame boundary).
    partial_tail: usize,
    /// Stopped before the stream ended (end time or frame reached, consumer gone).
    stopped_early: bool,
    /// A frame came without its time stamp.
    missing_stamp: bool,
}

/// The seeking decoder's frame `stamp` against the plan: the time base, the chain's first frame
/// and every frame up to the start frame as the demuxed packets said.
fn check_seek(plan: &SeekPlan, stamp: &Stamp) -> std::result::Result<(), String> {
    if stamp.time_base != Some(plan.time_base) {
        return Err(format!(
            "output time base {:?}, stream time base {:?}",
            stamp.time_base, plan.time_base
        ));
    }
    let first = plan.expected_pts[0];
    if stamp.first_pts != Some(first) {
        return Err(format!(
            "the first decoded frame has time stamp {:?}, expected {first}",
            stamp.first_pts
        ));
    }
    if let Some(&want) = plan.expected_pts.get(stamp.n as usize) {
        if stamp.pts != Some(want) {
            return Err(format!(
                "decoded frame {} has time stamp {:?}, expected {want}",
                plan.first_index + stamp.n,
                stamp.pts
            ));
        }
    }
    Ok(())
}

/// Reads until `buf` is full or the stream ends; returns the bytes read.
fn read_full(r: &mut impl Read, buf: &mut [u8]) -> std::io::Result<usize> {
    let mut filled = 0;
    while filled < buf.len() {
        match r.read(&mut buf[filled..]) {
            Ok(0) => break,
            Ok(n) => filled += n,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(filled)
}

fn make_frame(buf: Vec<u8>, w: u32, h: u32, rgb: bool) -> Option<Frame> {
    let (gray, rgb) = if rgb {
        let rgb = RgbImage::from_raw(w, h, buf)?;
        (rgb_to_gray(&rgb), Some(rgb))
    } else {
        (GrayImage::from_raw(w, h, buf)?, None)
    };
    Some(Frame {
        index: 0,
        timestamp_s: 0.0,
        gray,
        rgb,
        file_name: None,
    })
}

/// BT.601 luma in integer arithmetic (weights 77/150/29 of 256, rounded).
pub fn rgb_to_gray(rgb: &RgbImage) -> GrayImage {
    let (w, h) = rgb.dimensions();
    let data: Vec<u8> = rgb
        .as_raw()
        .chunks_exact(3)
        .map(|p| ((77 * p[0] as u32 + 150 * p[1] as u32 + 29 * p[2] as u32 + 128) >> 8) as u8)
        .collect();
    GrayImage::from_raw(w, h, data).expect("size matches")
}

struct FolderJob {
    files: Vec<PathBuf>,
    geometry: FrameGeometry,
    opts: DecodeOptions,
    tx: Sender<Result<Frame>>,
    report: Arc<Mutex<DecodeReport>>,
    stop: Arc<AtomicBool>,
}

impl FolderJob {
    fn run(self) {
        let mut thinner = FpsThinner::new(self.opts.target_fps);
        let (mut decoded, mut delivered) = (0u64, 0u64);
        for (i, path) in self.files.iter().enumerate() {
            let t = i as f64 / self.opts.folder_fps;
            if self.opts.start_s.is_some_and(|s| t < s - 1e-9) {
                continue;
            }
            if self.opts.end_s.is_some_and(|e| t >= e - 1e-9)
                || self.opts.end_frame.is_some_and(|e| i as u64 >= e)
            {
                break;
            }
            if self.opts.start_frame.is_some_and(|s| (i as u64) < s) {
                continue;
            }
            decoded += 1;
            if !(i as u64).is_multiple_of(self.opts.step as u64) || !thinner.keep(t) {
                continue;
            }
            let item = self.load(path).map(|(gray, rgb)| Frame {
                index: i as u64,
                timestamp_s: t,
                gray,
                rgb,
                file_name: path.file_name().map(|n| n.to_string_lossy().into_owned()),
            });
            let fatal = item.is_err();
            if self.stop.load(Ordering::SeqCst) || self.tx.send(item).is_err() {
                break;
            }
            if fatal {
                break;
            }
            delivered += 1;
        }
        if delivered == 0 && decoded == 0 && !self.stop.load(Ordering::SeqCst) {
            let _ = self.tx.send(Err(VideoError::NoFrames {
                path: self
                    .files
                    .first()
                    .and_then(|f| f.parent())
                    .map(Path::to_path_buf)
                    .unwrap_or_default(),
                detail: "no image in the requested time range".into(),
            }));
        }
        if let Ok(mut r) = self.report.lock() {
            r.decoded = decoded;
            r.delivered = delivered;
            r.finished = true;
        }
    }

    fn load(&self, path: &Path) -> Result<(GrayImage, Option<RgbImage>)> {
        let img = image::open(path).map_err(|e| VideoError::Image {
            path: path.to_path_buf(),
            source: e,
        })?;
        let g = &self.geometry;
        if img.width() != g.source_width || img.height() != g.source_height {
            return Err(VideoError::size_mismatch(
                path,
                (img.width(), img.height()),
                (g.source_width, g.source_height),
            ));
        }
        let c = g.crop;
        let img = if g.crop.width != g.source_width || g.crop.height != g.source_height {
            img.crop_imm(c.x, c.y, c.width, c.height)
        } else {
            img
        };
        let img = if g.is_resized() {
            img.resize_exact(g.width, g.height, image::imageops::FilterType::Triangle)
        } else {
            img
        };
        if self.opts.rgb {
            let rgb = img.to_rgb8();
            Ok((rgb_to_gray(&rgb), Some(rgb)))
        } else {
            Ok((img.to_luma8(), None))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn showinfo_lines_parse() {
        assert_eq!(
            parse_frame_line("n:   3 pts:   1536 pts_time:0.12    pos:  48 fmt:gray"),
            Some((3, Some(1536)))
        );
        assert_eq!(
            parse_frame_line("n:1234 pts:NOPTS pts_time:NOPTS"),
            Some((1234, None))
        );
        assert_eq!(parse_frame_line("  side data - display matrix"), None);
        assert_eq!(parse_tb("1/12800, frame_rate: 25/1"), Some((1, 12800)));
    }

    #[test]
    fn stderr_stamps_map_selected_frames_to_original_indices() {
        let log = "\
[Parsed_showinfo_0 @ 0x1] [info] config in time_base: 1/100, frame_rate: 25/1
[Parsed_showinfo_3 @ 0x2] [info] config in time_base: 1/100, frame_rate: 25/1
[Parsed_showinfo_0 @ 0x1] [info] n:   0 pts:      0 pts_time:0
[Parsed_showinfo_3 @ 0x2] [info] n:   0 pts:      0 pts_time:0
[Parsed_showinfo_0 @ 0x1] [info] n:   1 pts:      4 pts_time:0.04
[Parsed_showinfo_0 @ 0x1] [info] n:   2 pts:      8 pts_time:0.08
[Parsed_showinfo_0 @ 0x1] [info] n:   3 pts:     12 pts_time:0.12
[h264 @ 0x9] [error] Invalid NAL unit size (892 > 94).
[Parsed_showinfo_3 @ 0x2] [info] n:   1 pts:     12 pts_time:0.12
";
        let (tx, rx) = unbounded();
        let s = read_stderr(log.as_bytes(), tx, 0, false);
        let stamps: Vec<Stamp> = rx.try_iter().collect();
        let stamp = |n, t, pts| Stamp {
            n,
            t: Some(t),
            pts: Some(pts),
            first_pts: Some(0),
            time_base: Some((1, 100)),
        };
        assert_eq!(stamps, vec![stamp(0, 0.0, 0), stamp(3, 0.12, 12)]);
        // Raw time stamps after a seek count from the container start's offset.
        let (tx, rx) = unbounded();
        read_stderr(log.as_bytes(), tx, 4, false);
        let t: Vec<Option<f64>> = rx.try_iter().map(|s| s.t).collect();
        assert_eq!(t, vec![Some(-0.04), Some(0.08)]);
        assert_eq!(s.errors, 1);
        assert_eq!(
            s.problems,
            vec!["[h264 @ 0x9] Invalid NAL unit size (892 > 94).".to_string()]
        );
    }

    #[test]
    fn fps_thinner_keeps_first_frame_per_bin() {
        let mut th = FpsThinner::new(Some(10.0));
        let kept: Vec<usize> = (0..25).filter(|&i| th.keep(i as f64 / 25.0)).collect();
        // Bins of 0.1 s over 25 fps: frames 0, 3 (0.12), 5 (0.20), 8 (0.32), 10 (0.40), ...
        assert_eq!(kept, vec![0, 3, 5, 8, 10, 13, 15, 18, 20, 23]);
        let mut all = FpsThinner::new(None);
        assert!((0..5).all(|i| all.keep(i as f64)));
    }

    #[test]
    fn filter_graph_orders_select_crop_scale() {
        let g = FrameGeometry::new(
            1350,
            1080,
            Some("1000:800:100:50".parse().unwrap()),
            Some(640),
        )
        .unwrap();
        assert_eq!(
            filter_graph(&g, 3, 0),
            "showinfo=checksum=0,select=not(mod(n\\,3)),crop=1000:800:100:50:exact=1,\
             scale=640:512:flags=area,showinfo=checksum=0"
        );
        let id = FrameGeometry::new(64, 48, None, None).unwrap();
        assert_eq!(
            filter_graph(&id, 1, 0),
            "showinfo=checksum=0,showinfo=checksum=0"
        );
        // After a seek to frame 70, n counts from there.
        assert_eq!(
            filter_graph(&id, 4, 70),
            "showinfo=checksum=0,select=not(mod(n+70\\,4)),showinfo=checksum=0"
        );
    }

    #[test]
    fn bt601_gray() {
        let rgb = RgbImage::from_raw(3, 1, vec![255, 0, 0, 0, 255, 0, 255, 255, 255]).unwrap();
        assert_eq!(rgb_to_gray(&rgb).as_raw(), &vec![77, 149, 255]);
    }
}
