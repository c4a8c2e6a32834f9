//! `endosfm map`: sparse models (one per trackable segment) from a COLMAP database.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use endosfm_colmap::{ColorAccumulator, Database, Reconstruction};
use endosfm_controllers::mapper_input::mapper_input_subset;
use endosfm_sfm::input::MapperInput;
use endosfm_sfm::mapper::{EmptyReason, IncrementalMapper, MapperOptions, MapperOutput};

use crate::commands::UsageError;
use crate::lock::{Access, Lock};
use crate::progress::StageBar;
use crate::GlobalArgs;

#[derive(Debug, clap::Args)]
#[command(
    after_help = "Examples:\n  endosfm map --database run1/database.db --out run1\n  \
endosfm map --database colmap.db --out out --refine-intrinsics yes --min-model-size 5\n  \
endosfm map --database run1/database.db --out run1 --image-path run1/images\n  \
endosfm map --database run1/database.db --out run1 --image-list run1/keyframes.txt\n\n\
Writes OUT/sparse/N/ (COLMAP binary model) and OUT/sparse/N/points.ply per segment, largest first,\n\
and OUT/summary.json (frames per segment, first/last frame, points, track length, reprojection error,\n\
time per stage)."
)]
pub struct Args {
    /// COLMAP database with keypoints and verified two-view geometries.
    #[arg(long, value_name = "DB")]
    pub database: PathBuf,
    /// Output folder (created).
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// Segments with fewer registered frames are dropped.
    #[arg(long, value_name = "N", default_value_t = 10)]
    pub min_model_size: usize,
    /// Refine focal length and distortion: auto = only cameras without a prior focal length.
    #[arg(long, value_enum, default_value_t = Refine::Auto)]
    pub refine_intrinsics: Refine,
    /// Minimum median triangulation angle of the initial pair (degrees).
    #[arg(long, value_name = "DEG", default_value_t = 2.0)]
    pub init_min_tri_angle: f64,
    /// Minimum triangulated points of the initial pair.
    #[arg(long, value_name = "N", default_value_t = 100)]
    pub init_min_num_inliers: usize,
    /// Global BA when the model grew by this ratio.
    #[arg(long, value_name = "R", default_value_t = 1.1)]
    pub ba_global_ratio: f64,
    /// Mapper options as JSON (a MapperOptions object; given fields override the flags).
    #[arg(long, value_name = "FILE")]
    pub options: Option<PathBuf>,
    /// Folder with the images under their database names (COLMAP's --image_path): each point gets
    /// the mean colour of its observations. Without it (and outside `reconstruct`) points are grey.
    #[arg(long, value_name = "DIR")]
    pub image_path: Option<PathBuf>,
    /// Map only the images named in FILE (one database image name per line, like COLMAP's
    /// image_list_path); the others stay in the database, unregistered (`endosfm localise` can
    /// pose them afterwards).
    #[arg(long, value_name = "FILE")]
    pub image_list: Option<PathBuf>,
    /// Set by `reconstruct`: colours from a second decode of the input extraction read, with the
    /// same decode options, so that names and pixel geometry match the database.
    #[arg(skip)]
    pub decode_colors: Option<(PathBuf, endosfm_video::DecodeOptions)>,
}

/// Whether intrinsics are refined.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Refine {
    Auto,
    Yes,
    No,
}

/// No model could be built; summary.json was still written.
#[derive(Debug, thiserror::Error)]
#[error("no model: {0}")]
pub struct NoModel(pub String);

/// Checks every argument and builds the mapper options, before any work: a run that cannot
/// write its output or read its images fails here, not after mapping.
pub fn prepare(args: &Args, global: &GlobalArgs) -> anyhow::Result<MapperOptions> {
    let mut options = MapperOptions {
        min_model_size: args.min_model_size.max(2),
        refine_intrinsics: match args.refine_intrinsics {
            Refine::Auto => None,
            Refine::Yes => Some(true),
            Refine::No => Some(false),
        },
        init_min_tri_angle: args.init_min_tri_angle,
        init_min_num_inliers: args.init_min_num_inliers,
        ba_global_images_ratio: args.ba_global_ratio,
        ba_global_points_ratio: args.ba_global_ratio,
        seed: global.seed,
        ..Default::default()
    };
    if let Some(path) = &args.options {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("reading mapper options {}", path.display()))?;
        let mut value = serde_json::to_value(&options)?;
        let over: serde_json::Value = serde_json::from_str(&text)
            .with_context(|| format!("parsing mapper options {}", path.display()))?;
        if let (Some(base), Some(over)) = (value.as_object_mut(), over.as_object()) {
            for (k, v) in over {
                base.insert(k.clone(), v.clone());
            }
        }
        options = serde_json::from_value(value)
            .with_context(|| format!("mapper options {}", path.display()))?;
    }
    if !(args.ba_global_ratio.is_finite() && args.ba_global_ratio > 0.0) {
        return Err(UsageError(format!(
            "--ba-global-ratio {} must be a positive number",
            args.ba_global_ratio
        ))
        .into());
    }
    if !(args.init_min_tri_angle.is_finite() && args.init_min_tri_angle >= 0.0) {
        return Err(UsageError(format!(
            "--init-min-tri-angle {} must be a finite number >= 0",
            args.init_min_tri_angle
        ))
        .into());
    }
    // Paths are bad input (exit 1), not usage errors.
    if let Some(dir) = &args.image_path {
        if !dir.is_dir() {
            anyhow::bail!("--image-path {}: not a folder", dir.display());
        }
    }
    if let Some(list) = &args.image_list {
        if !list.is_file() {
            anyhow::bail!("--image-list {}: no such file", list.display());
        }
    }
    if args.out.exists() && !args.out.is_dir() {
        anyhow::bail!("--out {}: exists and is not a folder", args.out.display());
    }
    Ok(options)
}

pub fn run(args: Args, global: &GlobalArgs) -> anyhow::Result<()> {
    let options = prepare(&args, global)?;
    if !args.database.is_file() {
        anyhow::bail!("database {} does not exist", args.database.display());
    }
    let _out = Lock::folder(&args.out)?;
    let _db = Lock::database(&args.database, Access::Shared)?;
    execute(&args, options)
}

/// Maps with options from [`prepare`]; the caller holds the locks on OUT and the database.
pub fn execute(args: &Args, options: MapperOptions) -> anyhow::Result<()> {
    let t0 = Instant::now();
    if !args.database.is_file() {
        anyhow::bail!("database {} does not exist", args.database.display());
    }
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let sparse = args.out.join("sparse");
    recover_interrupted_swap(&sparse)?;
    let db = Database::open_read_only(&args.database)
        .with_context(|| format!("opening database {}", args.database.display()))?;
    let only = match &args.image_list {
        Some(list) => Some(read_image_list(list, &db)?),
        None => None,
    };
    let input = mapper_input_subset(&db, options.min_num_matches, only.as_ref())
        .with_context(|| format!("loading {}", args.database.display()))?;
    let load_s = t0.elapsed().as_secs_f64();
    tracing::info!(
        "{}: {} images, {} cameras, {} verified pairs ({} skipped)",
        args.database.display(),
        input.images.len(),
        input.cameras.len(),
        input.num_pairs(),
        input.num_skipped_pairs
    );
    // No segment can reach the minimum size when no connected set of images does: say so now
    // rather than after mapping everything.
    let largest = input
        .graph
        .connected_components()
        .first()
        .map_or(0, Vec::len);
    let mut output =
        if input.images.len() >= 2 && input.num_pairs() > 0 && largest < options.min_model_size {
            MapperOutput {
                empty_reason: Some(EmptyReason::TooFewConnected {
                    largest,
                    images: input.images.len(),
                    min_model_size: options.min_model_size,
                }),
                ..Default::default()
            }
        } else {
            let bar = StageBar::bar("map");
            let output = IncrementalMapper::new(options.clone()).run(&input, &bar);
            bar.finish();
            output
        };
    output.stats.time_load_s += load_s;

    let mut recs = Vec::with_capacity(output.segments.len());
    for (i, seg) in output.segments.iter().enumerate() {
        recs.push(
            seg.to_reconstruction(&input)
                .with_context(|| format!("segment {i}"))?,
        );
    }
    let tc = Instant::now();
    let colors = color_models(args, &mut recs)?;
    let color_s = tc.elapsed().as_secs_f64();
    let tw = Instant::now();
    // No model of an earlier run survives (a run with no model leaves sparse/ empty).
    replace_model_set(&sparse, |staging| {
        for (i, rec) in recs.iter().enumerate() {
            write_model(&staging.join(i.to_string()), rec)?;
        }
        Ok(())
    })?;
    let write_s = tw.elapsed().as_secs_f64();
    write_summary(
        args,
        &input,
        &output,
        &options,
        &colors,
        (color_s, write_s),
        t0.elapsed().as_secs_f64(),
    )?;
    print_summary(&output, &args.out);
    if let Some(reason) = &output.empty_reason {
        return Err(NoModel(reason.to_string()).into());
    }
    Ok(())
}

/// Reads `--image-list` against the database's image names.
fn read_image_list(list: &Path, db: &Database) -> anyhow::Result<std::collections::BTreeSet<u32>> {
    let text = std::fs::read_to_string(list)
        .with_context(|| format!("reading --image-list {}", list.display()))?;
    let images: Vec<(u32, String)> = db
        .images()
        .context("reading the database's images")?
        .into_iter()
        .map(|i| (i.image_id, i.name))
        .collect();
    let ids = endosfm_sfm::input::parse_image_list(&text, &list.display().to_string(), &images)?;
    if ids.is_empty() {
        return Err(NoModel(format!("--image-list {}: lists no image", list.display())).into());
    }
    tracing::info!(
        "--image-list {}: {} of {} images",
        list.display(),
        ids.len(),
        images.len()
    );
    Ok(ids)
}

/// Writes one model folder as `map` does: the COLMAP binary files and points.ply.
pub(crate) fn write_model(dir: &Path, rec: &Reconstruction) -> anyhow::Result<()> {
    rec.write_binary(dir)
        .with_context(|| format!("writing {}", dir.display()))?;
    let cloud = endosfm_colmap::ply::PointCloud::from_reconstruction(rec);
    endosfm_colmap::ply::write_ply(dir.join("points.ply"), &cloud, Default::default())
        .with_context(|| format!("writing {}", dir.join("points.ply").display()))
}

/// Replaces the model set `sparse` whole: `fill` writes the new set into a staging folder
/// beside it, which is then swapped in, so that a reader never sees half of it and a failure
/// before the swap leaves the old set untouched (the staging folder is removed).
pub(crate) fn replace_model_set(
    sparse: &Path,
    fill: impl FnOnce(&Path) -> anyhow::Result<()>,
) -> anyhow::Result<()> {
    recover_interrupted_swap(sparse)?;
    let staging = staging_name(sparse, std::process::id());
    if staging.exists() {
        std::fs::remove_dir_all(&staging)
            .with_context(|| format!("removing {}", staging.display()))?;
    }
    std::fs::create_dir_all(&staging).with_context(|| format!("creating {}", staging.display()))?;
    if let Err(e) = fill(&staging) {
        let _ = std::fs::remove_dir_all(&staging);
        return Err(e);
    }
    swap_into_place(&staging, sparse)
}

fn folder_name(sparse: &Path) -> String {
    sparse
        .file_name()
        .map_or_else(|| "sparse".into(), |n| n.to_string_lossy().into_owned())
}

/// Where a new model set is written before the swap (sparse.tmp-PID for sparse/).
fn staging_name(sparse: &Path, pid: u32) -> PathBuf {
    sparse.with_file_name(format!("{}.tmp-{pid}", folder_name(sparse)))
}

/// The name the model set has while it is being replaced (sparse.old for sparse/).
fn retired(sparse: &Path) -> PathBuf {
    sparse.with_file_name(format!("{}.old", folder_name(sparse)))
}

/// Replaces `target` by `staging` (both folders on one file system): two renames, with the old
/// set under sparse.old for the instant between them; [`recover_interrupted_swap`] completes a
/// swap a kill cut short.
fn swap_into_place(staging: &Path, target: &Path) -> anyhow::Result<()> {
    let old = retired(target);
    if old.exists() {
        std::fs::remove_dir_all(&old).with_context(|| format!("removing {}", old.display()))?;
    }
    if target.exists() {
        std::fs::rename(target, &old)
            .with_context(|| format!("moving {} aside", target.display()))?;
    }
    std::fs::rename(staging, target)
        .with_context(|| format!("moving the new models into {}", target.display()))?;
    if old.exists() {
        std::fs::remove_dir_all(&old).with_context(|| format!("removing {}", old.display()))?;
    }
    Ok(())
}

/// After a kill during [`swap_into_place`]: the models of the last finished run are put back
/// under sparse/ when only sparse.old has them, and abandoned staging folders are removed.
pub(crate) fn recover_interrupted_swap(sparse: &Path) -> anyhow::Result<()> {
    let old = retired(sparse);
    if old.is_dir() && !sparse.exists() {
        std::fs::rename(&old, sparse)
            .with_context(|| format!("restoring {} from {}", sparse.display(), old.display()))?;
    }
    let Some(parent) = sparse.parent() else {
        return Ok(());
    };
    let prefix = format!("{}.tmp-", folder_name(sparse));
    // `parent` is "" for a relative path without folders: the current directory.
    let listed = if parent.as_os_str().is_empty() {
        Path::new(".")
    } else {
        parent
    };
    for entry in
        std::fs::read_dir(listed).with_context(|| format!("listing {}", listed.display()))?
    {
        let entry = entry?;
        let name = entry.file_name();
        if name.as_encoded_bytes().starts_with(prefix.as_bytes()) && entry.path().is_dir() {
            std::fs::remove_dir_all(entry.path())
                .with_context(|| format!("removing {}", entry.path().display()))?;
        }
    }
    Ok(())
}

fn write_summary(
    args: &Args,
    input: &MapperInput,
    output: &MapperOutput,
    options: &MapperOptions,
    colors: &ColorReport,
    (color_s, write_s): (f64, f64),
    total_s: f64,
) -> anyhow::Result<()> {
    let registered: usize = output.segments.iter().map(|s| s.images.len()).sum();
    let json = serde_json::json!({
        "database": args.database.display().to_string(),
        "num_images": input.images.len(),
        "image_list": args.image_list.as_ref().map(|p| p.display().to_string()),
        "num_verified_pairs": input.num_pairs(),
        "num_registered_images": registered,
        "segments": output.summaries,
        "empty_reason": output.empty_reason.as_ref().map(|r| r.to_string()),
        "stats": output.stats,
        "colors": colors,
        "time_colors_s": color_s,
        "time_write_s": write_s,
        "time_total_s": total_s,
        "options": options,
    });
    crate::commands::write_atomically(
        &args.out.join("summary.json"),
        (serde_json::to_string_pretty(&json)? + "\n").as_bytes(),
    )
}

/// What the colour pass did (summary.json's "colors").
#[derive(Debug, Default, serde::Serialize)]
struct ColorReport {
    /// "none", "image-path" or "decode".
    source: &'static str,
    /// Registered images whose pixels were sampled.
    images_read: usize,
    /// Registered images that were not found (their observations give no colour).
    images_missing: usize,
    /// Points that got a colour (the others stay grey).
    points_colored: usize,
}

/// Colours every model's points from the images: COLMAP's mean of bilinear samples over each
/// point's observations. Images are read one at a time (a folder by name, or a streamed decode).
fn color_models(args: &Args, recs: &mut [Reconstruction]) -> anyhow::Result<ColorReport> {
    let mut report = ColorReport {
        source: "none",
        ..Default::default()
    };
    if args.image_path.is_none() && args.decode_colors.is_none() {
        return Ok(report);
    }
    // Image name -> (model, image id); segments are disjoint in images.
    let mut wanted: std::collections::BTreeMap<String, (usize, u32)> = Default::default();
    for (m, rec) in recs.iter().enumerate() {
        for (&id, image) in rec.images() {
            if image.is_registered() {
                wanted.insert(image.name.clone(), (m, id));
            }
        }
    }
    if wanted.is_empty() {
        return Ok(report);
    }
    let mut accs = vec![ColorAccumulator::new(); recs.len()];
    let total = wanted.len();
    if let Some(dir) = &args.image_path {
        report.source = "image-path";
        for (name, &(m, id)) in &wanted {
            let path = dir.join(name);
            if !path.is_file() {
                report.images_missing += 1;
                continue;
            }
            let rgb = endosfm_video::image::open(&path)
                .with_context(|| format!("reading {} for point colours", path.display()))?
                .to_rgb8();
            accs[m]
                .add_image(&recs[m], id, &rgb)
                .with_context(|| format!("colours from {}", path.display()))?;
            report.images_read += 1;
        }
        if report.images_read == 0 {
            let example = wanted.keys().next().expect("non-empty");
            anyhow::bail!(
                "--image-path {}: none of the {total} registered images is there (e.g. {})",
                dir.display(),
                dir.join(example).display()
            );
        }
    } else if let Some((input, decode)) = &args.decode_colors {
        report.source = "decode";
        let opts = endosfm_video::DecodeOptions {
            rgb: true,
            ..decode.clone()
        };
        let frames = endosfm_video::FrameSource::open(input, &opts)
            .with_context(|| format!("decoding {} for point colours", input.display()))?;
        for frame in frames {
            let frame =
                frame.with_context(|| format!("decoding {} for point colours", input.display()))?;
            let Some(&(m, id)) = wanted.get(&frame.image_name()) else {
                continue;
            };
            let rgb = frame
                .rgb
                .as_ref()
                .context("the decoder delivered no colour frame")?;
            accs[m].add_image(&recs[m], id, rgb).with_context(|| {
                format!("colours from {} of {}", frame.image_name(), input.display())
            })?;
            report.images_read += 1;
            // Every model image is coloured: the rest of the video is not needed.
            if report.images_read == total {
                break;
            }
        }
        report.images_missing = total - report.images_read;
    }
    if report.images_missing > 0 {
        tracing::warn!(
            "point colours: {} of {total} registered images not found; points seen only there stay grey",
            report.images_missing
        );
    }
    for (acc, rec) in accs.iter().zip(recs.iter_mut()) {
        report.points_colored += acc.apply(rec);
    }
    Ok(report)
}

fn print_summary(output: &MapperOutput, out: &Path) {
    let s = &output.stats;
    if output.segments.is_empty() {
        println!(
            "No model: {}",
            output
                .empty_reason
                .as_ref()
                .map_or("nothing registered".to_string(), |r| r.to_string())
        );
    }
    for seg in &output.summaries {
        println!(
            "segment {}: {} frames ({} .. {}), {} points, mean track length {:.2}, mean reprojection error {:.3} px -> {}",
            seg.index,
            seg.num_images,
            seg.first_image,
            seg.last_image,
            seg.num_points,
            seg.mean_track_length,
            seg.mean_reprojection_error,
            out.join("sparse").join(seg.index.to_string()).display()
        );
    }
    println!(
        "time: total {:.2}s (load {:.2}, init {:.2}, register {:.2}, triangulate {:.2}, local BA {:.2}, global BA {:.2}, filter {:.2}, merge {:.2}); {} segments dropped, {} merged",
        s.time_total_s + s.time_load_s,
        s.time_load_s,
        s.time_init_s,
        s.time_register_s,
        s.time_triangulate_s,
        s.time_local_ba_s,
        s.time_global_ba_s,
        s.time_filter_s,
        s.time_merge_s,
        s.num_dropped_segments,
        s.num_merged_segments
    );
}
