//! `endosfm extract`: decode a video (or image folder), extract learned features, write them
//! into a COLMAP database. Resumable: rerunning on the same database extracts only the frames
//! whose images have no keypoints yet.

use std::path::PathBuf;

use anyhow::Context;
use endosfm_controllers::extract::{extract_to_database, ExtractJob, MaskSource};
use endosfm_features::{
    resolve_model, Architecture, ExtractorOptions, Interpolation, SessionOptions, DEFAULT_MODEL,
};
use endosfm_geometry::{Camera, CameraError, CameraModelId};
use endosfm_video::{
    parse_time, CameraSpec, CropRect, DecodeOptions, FrameGeometry, FrameSource, VideoCamera,
    VideoError,
};

use crate::commands::UsageError;
use crate::progress::StageBar;
use crate::GlobalArgs;

#[derive(Debug, clap::Args)]
#[command(after_help = "Examples:\n  \
endosfm extract clip.mp4 --database run1/database.db\n  \
endosfm extract clip.mp4 --database db.db --camera OPENCV_FISHEYE --camera-params 717.2,717.5,735.4,552.8,-0.139,-0.0012,0.0009,-4e-5\n  \
endosfm extract frames/ --database db.db --model superpoint.onnx --max-keypoints 4000 --drop-specular\n\n\
ONNX Runtime is loaded from --ort-lib, $ORT_DYLIB_PATH, .endosfm/lib/ next to (or above) the executable,\n\
or ~/.local/share/endosfm/lib; scripts/setup.sh installs it.")]
pub struct Args {
    /// A video file (anything ffmpeg reads) or a folder of images.
    pub input: PathBuf,
    /// The COLMAP database to write (created when missing; an existing one is resumed).
    #[arg(long, value_name = "DB")]
    pub database: PathBuf,
    /// Camera model (COLMAP name, e.g. SIMPLE_RADIAL, PINHOLE, OPENCV, OPENCV_FISHEYE; default
    /// SIMPLE_RADIAL, guessed, with a warning).
    #[arg(long, value_name = "MODEL")]
    pub camera: Option<String>,
    /// Camera parameters in COLMAP order, comma-separated, for the source resolution (scaled with
    /// --crop/--max-side; default: f = 1.2 max(w, h), centred).
    #[arg(long, value_name = "P", allow_hyphen_values = true)]
    pub camera_params: Option<String>,
    /// The calibration as a COLMAP cameras.txt (one camera) instead of --camera/--camera-params.
    #[arg(long, value_name = "FILE", conflicts_with_all = ["camera", "camera_params"])]
    pub camera_file: Option<PathBuf>,
    /// Keep every decoded frame (frame selection off: no blur, exposure or motion checks). An
    /// image folder is a curated set and keeps every image by default; a selection option
    /// (--blur-ratio, --min-motion above 0, --max-static-run) turns selection on for it.
    #[arg(long)]
    pub keep_all_frames: bool,
    /// Frame selection: a frame is blurred when its sharpness (variance of the Laplacian) is
    /// below this fraction of the median over the 31 frames centred on it (a dip below the
    /// frames on both sides; a slow fall, as when the scope nears the wall, is kept)
    /// [default: 0.5].
    #[arg(long, value_name = "R")]
    pub blur_ratio: Option<f64>,
    /// Frame selection: a frame is dropped for too little motion when its mean absolute
    /// difference to the last kept frame (block-averaged, gray levels 0..255) is below this
    /// (0 disables) [default: 1.0].
    #[arg(long, value_name = "D")]
    pub min_motion: Option<f64>,
    /// Frame selection: keep a frame anyway after this many consecutive "too little motion"
    /// drops (0 = never) [default: 25].
    #[arg(long, value_name = "N")]
    pub max_static_run: Option<usize>,
    /// Where the per-frame kept/dropped decisions are written (default: frames.csv beside the database).
    #[arg(long, value_name = "CSV")]
    pub frames_csv: Option<PathBuf>,
    /// Write the masks for inspection into DIR: endoscope_mask.png, specular/<image>.png (the
    /// paper's specularity weight, 255 = 1) and colmap/<image>.png (valid and not specular, the
    /// layout of COLMAP's ImageReader.mask_path).
    #[arg(long, value_name = "DIR")]
    pub save_masks: Option<PathBuf>,
    /// Feature model: a name (`endosfm model list`) or an .onnx file.
    #[arg(long, value_name = "NAME|FILE", default_value = DEFAULT_MODEL)]
    pub model: String,
    /// Architecture of an .onnx file given to --model (default: detected from its outputs).
    #[arg(long, value_name = "ARCH")]
    pub arch: Option<Architecture>,
    /// The ONNX Runtime library (libonnxruntime.so.1.31.1).
    #[arg(long, value_name = "PATH")]
    pub ort_lib: Option<PathBuf>,
    /// Where the network runs: `auto` (CUDA when ONNX Runtime has it, else the CPU with a
    /// warning), `cpu`, or `cuda` (an error without it). summary.json says which provider ran.
    #[arg(long, value_name = "auto|cpu|cuda", default_value = "auto")]
    pub device: endosfm_features::Device,
    /// Keypoints kept per frame, best first (default: 4096 XFeat, 10000 SuperPoint).
    #[arg(long, value_name = "N")]
    pub max_keypoints: Option<usize>,
    /// Detection threshold (default: 0.05 XFeat, 0.015 SuperPoint).
    #[arg(long, value_name = "T")]
    pub threshold: Option<f32>,
    /// Run the network on frames upsampled by N (1-4): keypoints localised N times finer, at
    /// about N² the inference time. Learned detectors' localisation error does not follow scale
    /// changes, which forward motion turns into scale drift; 2 halves it (COLMAP's SIFT also
    /// starts at twice the resolution). Worth it for frames under ~500 px.
    #[arg(long, value_name = "N", default_value_t = 1, value_parser = clap::value_parser!(u8).range(1..=4))]
    pub upscale: u8,
    /// Descriptor interpolation: bicubic (default) or bilinear.
    #[arg(long, value_name = "MODE")]
    pub interpolation: Option<Interpolation>,
    /// Valid-region mask: `auto` (detect the endoscope's image circle and overlays), `none`, or a
    /// PNG (non-zero = valid) of the source or delivered frame size.
    #[arg(long, value_name = "auto|none|PNG", default_value = "auto")]
    pub mask: String,
    /// Drop keypoints on specular pixels (gray > 0.7).
    #[arg(long, conflicts_with = "max_gray")]
    pub drop_specular: bool,
    /// Drop keypoints on pixels brighter than this (0..1).
    #[arg(long, value_name = "G")]
    pub max_gray: Option<f32>,
    /// Start time (seconds or HH:MM:SS.sss).
    #[arg(long, value_name = "TIME")]
    pub start: Option<String>,
    /// End time (seconds or HH:MM:SS.sss).
    #[arg(long, value_name = "TIME")]
    pub end: Option<String>,
    /// First frame to extract: its index among all frames of the source (frame_NNNNNN.png's
    /// number), so that names and --step stay those of the whole video (chunked runs).
    #[arg(long, value_name = "N")]
    pub start_frame: Option<u64>,
    /// Frame index at which extraction stops (exclusive).
    #[arg(long, value_name = "N")]
    pub end_frame: Option<u64>,
    /// Keep every N-th frame.
    #[arg(long, value_name = "N", default_value_t = 1)]
    pub step: u32,
    /// Resample to this many frames per second.
    #[arg(long, value_name = "FPS")]
    pub fps: Option<f64>,
    /// Crop every frame first: X,Y,W,H in source pixels.
    #[arg(long, value_name = "X,Y,W,H")]
    pub crop: Option<CropRect>,
    /// Downscale so that the longer side is at most this many pixels.
    #[arg(long, value_name = "PX")]
    pub max_side: Option<u32>,
}

/// The decoding options of these flags; `reconstruct` decodes its input again with the same ones
/// to colour the points, so both read them here.
pub fn decode_options(args: &Args) -> anyhow::Result<DecodeOptions> {
    let time = |flag: &str, t: &Option<String>| -> anyhow::Result<Option<f64>> {
        t.as_deref()
            .map(parse_time)
            .transpose()
            .map_err(|e| usage(flag, e).into())
    };
    let opts = DecodeOptions {
        start_s: time("--start", &args.start)?,
        end_s: time("--end", &args.end)?,
        start_frame: args.start_frame,
        end_frame: args.end_frame,
        step: args.step,
        target_fps: args.fps,
        crop: args.crop,
        max_side: args.max_side,
        ..Default::default()
    };
    if let (Some(a), Some(b)) = (args.start_frame, args.end_frame) {
        if b <= a {
            return Err(
                UsageError(format!("--end-frame {b} is not after --start-frame {a}")).into(),
            );
        }
    }
    Ok(opts)
}

/// The frame-selection policy of a run. Keeping every frame still measures each one, so
/// frames.csv shows what a policy would have dropped. An image folder is a curated set (issue
/// #19: none of its images silently left out), so it keeps every image unless the user asks for
/// selection with one of its options.
fn selection_policy(args: &Args) -> anyhow::Result<endosfm_video::SelectionOptions> {
    let asked =
        args.blur_ratio.is_some() || args.min_motion.is_some() || args.max_static_run.is_some();
    if args.keep_all_frames || (args.input.is_dir() && !asked) {
        if !args.keep_all_frames {
            tracing::info!(
                "{}: an image folder keeps every image (give --min-motion or --blur-ratio to select)",
                args.input.display()
            );
        }
        return Ok(endosfm_video::SelectionOptions::keep_all());
    }
    selection_options(args)
}

/// The frame-selection policy: the tuned defaults (docs/BENCHMARKS.md, "Frame selection") with
/// the user's overrides.
fn selection_options(args: &Args) -> anyhow::Result<endosfm_video::SelectionOptions> {
    let mut opts = endosfm_video::SelectionOptions::default();
    if let Some(r) = args.blur_ratio {
        if !(0.0..=1.0).contains(&r) {
            return Err(UsageError(format!("--blur-ratio {r} is outside 0..1")).into());
        }
        opts.blur_ratio = r;
    }
    if let Some(d) = args.min_motion {
        if !(d >= 0.0 && d.is_finite()) {
            return Err(
                UsageError(format!("--min-motion {d} must be a finite number >= 0")).into(),
            );
        }
        opts.min_motion = d;
    }
    if let Some(n) = args.max_static_run {
        opts.max_static_run = n;
    }
    Ok(opts)
}

/// A usage error (exit code 2) naming the option, from the video crate's message.
fn usage(flag: &str, e: VideoError) -> UsageError {
    match e {
        VideoError::InvalidOption(m) | VideoError::Camera(m) => UsageError(format!("{flag}: {m}")),
        e => UsageError(format!("{flag}: {e}")),
    }
}

fn check_max_gray(args: &Args) -> anyhow::Result<()> {
    if let Some(g) = args.max_gray {
        if !(0.0..=1.0).contains(&g) {
            return Err(UsageError(format!("--max-gray {g} is outside 0..1")).into());
        }
    }
    Ok(())
}

/// Every check of these arguments that needs no decoding and no extraction, so that a bad option
/// fails before any work (and before `reconstruct` starts its first stage): the model, the decoding
/// options (times, step, fps, crop and resize against the input's frame size, probed without
/// decoding), `--max-gray`, the selection thresholds, a mask PNG, and the camera: its model, its
/// parameters range-checked at the input's source resolution (focal lengths positive, principal
/// point inside the image), or the cameras.txt. Option errors exit with code 2; a missing or
/// unreadable input or file with 1. `run` calls it first.
pub fn check(args: &Args) -> anyhow::Result<()> {
    resolve_model(&args.model, args.arch)?;
    let decode = decode_options(args)?;
    check_max_gray(args)?;
    selection_options(args)?;
    let geometry = FrameSource::probe_geometry(&args.input, &decode).map_err(|e| match e {
        VideoError::InvalidOption(m) => UsageError(format!("invalid option: {m}")).into(),
        e => anyhow::Error::from(e),
    })?;
    check_camera(args, &geometry)?;
    if !matches!(args.mask.as_str(), "auto" | "none") {
        endosfm_video::EndoscopeMask::from_png(std::path::Path::new(&args.mask), &geometry)
            .context("--mask")?;
    }
    Ok(())
}

/// The camera options against the input's geometry: `--camera` and `--camera-params` are usage
/// errors (exit 2) naming the option; a bad `--camera-file` is bad input (exit 1) naming the file
/// and line.
fn check_camera(args: &Args, geometry: &FrameGeometry) -> anyhow::Result<()> {
    let spec = CameraSpec::from_args(
        args.camera.as_deref(),
        args.camera_params.as_deref(),
        args.camera_file.as_deref(),
        None,
    )
    .map_err(|e| match e {
        VideoError::InvalidOption(m) => UsageError(m),
        e => UsageError(e.to_string()),
    })?;
    let (sw, sh) = (geometry.source_width as u64, geometry.source_height as u64);
    match &spec {
        CameraSpec::Given { model, params } => {
            let cam = Camera::from_params_str(model, sw, sh, params).map_err(|e| match e {
                CameraError::UnknownModel(_) => UsageError(format!("--camera: {e}")),
                e => UsageError(format!("--camera-params: {e}")),
            })?;
            cam.validate().map_err(|e| {
                UsageError(format!(
                    "--camera-params: {e} (parameters for the input's {sw}x{sh} frames, before --crop/--max-side)"
                ))
            })?;
        }
        CameraSpec::ModelGuess { model } => {
            model
                .parse::<CameraModelId>()
                .map_err(|e| UsageError(format!("--camera: {e}")))?;
        }
        CameraSpec::CamerasTxt { .. } => {
            // The error names the file and line.
            VideoCamera::resolve_quietly(&spec, geometry)?;
        }
        CameraSpec::Guess => {}
    }
    Ok(())
}

pub fn run(args: Args, global: &GlobalArgs) -> anyhow::Result<()> {
    check(&args)?;
    if let Some(dir) = args.database.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir)
            .with_context(|| format!("creating the database's folder {}", dir.display()))?;
    }
    let _lock = crate::lock::Lock::database(&args.database, crate::lock::Access::Exclusive)?;
    execute(args, global)
}

/// Extracts with arguments that passed [`check`]; the caller holds the database's lock.
pub fn execute(args: Args, global: &GlobalArgs) -> anyhow::Result<()> {
    let model = resolve_model(&args.model, args.arch)?;
    let decode = decode_options(&args)?;
    let job = ExtractJob {
        input: args.input.clone(),
        database: args.database.clone(),
        decode,
        camera_model: args.camera.clone(),
        camera_params: args.camera_params.clone(),
        camera_file: args.camera_file.clone(),
        selection: Some(selection_policy(&args)?),
        frames_csv: Some(args.frames_csv.clone().unwrap_or_else(|| {
            args.database
                .parent()
                .unwrap_or(std::path::Path::new("."))
                .join("frames.csv")
        })),
        mask: match args.mask.as_str() {
            "auto" => MaskSource::Detect,
            "none" => MaskSource::None,
            p => MaskSource::File(PathBuf::from(p)),
        },
        save_masks: args.save_masks.clone(),
        max_gray: if args.drop_specular {
            Some(endosfm_features::SPECULAR_THRESHOLD)
        } else {
            args.max_gray
        },
        model,
        extractor: ExtractorOptions {
            session: SessionOptions {
                intra_threads: global.threads(),
                ort_lib: args.ort_lib.clone(),
                device: args.device,
            },
            max_keypoints: args.max_keypoints,
            threshold: args.threshold,
            interpolation: args.interpolation,
            upscale: args.upscale as usize,
        },
    };
    tracing::info!(
        "extracting {} with {} ({}) into {}",
        args.input.display(),
        args.model,
        job.model.path.display(),
        args.database.display()
    );
    let bar = StageBar::spinner("extract");
    let summary = extract_to_database(&job, &bar)
        .with_context(|| format!("extracting features from {}", args.input.display()))?;
    bar.finish();
    write_device_record(&args)?;
    let per_frame = if summary.extracted > 0 {
        summary.keypoints as f64 / summary.extracted as f64
    } else {
        0.0
    };
    let unusable = if summary.unusable_files > 0 {
        format!(
            " ({} images of the folder not used: file names not UTF-8)",
            summary.unusable_files
        )
    } else {
        String::new()
    };
    tracing::info!(
        "{} frames{unusable} ({} dropped by selection, see frames.csv): {} extracted, {} already in the database; {:.0} keypoints per frame, {:.1}% on specular pixels (gray > 0.7); {:.1} s ({:.1} frames/s)",
        summary.frames,
        summary.dropped,
        summary.extracted,
        summary.resumed,
        per_frame,
        100.0 * summary.specular_fraction(),
        summary.seconds,
        if summary.seconds > 0.0 { summary.extracted as f64 / summary.seconds } else { 0.0 }
    );
    Ok(())
}

/// `extract.json` beside the database: the device asked for and the execution provider that
/// ran, which `reconstruct` copies into summary.json.
fn write_device_record(args: &Args) -> anyhow::Result<()> {
    let provider = endosfm_features::provider_used().unwrap_or("none");
    tracing::info!("feature network ran on ONNX Runtime's {provider}");
    let json = serde_json::json!({
        "device": format!("{:?}", args.device).to_lowercase(),
        "provider": provider,
    });
    crate::commands::write_atomically(
        &device_record_path(&args.database),
        (serde_json::to_string_pretty(&json)? + "\n").as_bytes(),
    )
}

/// Where [`write_device_record`] writes for `database`.
pub fn device_record_path(database: &std::path::Path) -> PathBuf {
    database
        .parent()
        .unwrap_or(std::path::Path::new("."))
        .join("extract.json")
}

/// What extraction recorded for `database`, if it did.
pub fn device_record(database: &std::path::Path) -> Option<serde_json::Value> {
    serde_json::from_str(&std::fs::read_to_string(device_record_path(database)).ok()?).ok()
}
