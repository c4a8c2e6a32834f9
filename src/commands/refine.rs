//! `endosfm refine`: sub-pixel refinement of the matched keypoints by patch alignment over all
//! verified pairs (endosfm_matching::refine), run between `match` and `map`. The input is decoded
//! again, streamed; the keypoints are rewritten in the database, nothing else changes.

use std::path::{Path, PathBuf};

use anyhow::Context;
use endosfm_colmap::Database;
use endosfm_controllers::refine::{decoded_frames, refine_keypoints};
use endosfm_matching::RefineOptions;
use endosfm_video::{CropRect, DecodeOptions, EndoscopeMask, FrameSource};

use crate::commands::UsageError;
use crate::lock::{Access, Lock};
use crate::progress::StageBar;
use crate::GlobalArgs;

#[derive(Debug, clap::Args)]
#[command(after_help = "Examples:\n  \
endosfm refine clip.mp4 --database run1/database.db\n  \
endosfm refine frames/ --database db.db --mask none --patch-radius 8\n\n\
Why: a learned detector's keypoints shift with the scale at which the surface is seen, which\n\
forward motion turns into scale drift; aligning the image patches of every verified match under an\n\
affine warp removes that bias (docs/BENCHMARKS.md, \"Keypoint refinement\"). The input must be the\n\
one the database was extracted from, with the same --crop and --max-side; frames are found by\n\
their database names.")]
pub struct Args {
    /// The video file or image folder the database's features were extracted from.
    pub input: PathBuf,
    /// The COLMAP database with keypoints and verified two-view geometries.
    #[arg(long, value_name = "DB")]
    pub database: PathBuf,
    /// Valid-region mask: `auto` (detect the endoscope's image circle), `none`, or a PNG
    /// (non-zero = valid); patches that touch the invalid region are not aligned.
    #[arg(long, value_name = "auto|none|PNG", default_value = "auto")]
    pub mask: String,
    /// Crop every frame first: X,Y,W,H in source pixels (as given to extract).
    #[arg(long, value_name = "X,Y,W,H")]
    pub crop: Option<CropRect>,
    /// Downscale so that the longer side is at most this many pixels (as given to extract).
    #[arg(long, value_name = "PX")]
    pub max_side: Option<u32>,
    /// Half-size of the aligned patches (pixels).
    #[arg(long, value_name = "R", default_value_t = RefineOptions::default().patch_radius)]
    pub patch_radius: usize,
    /// Largest accepted move of a keypoint (pixels).
    #[arg(long, value_name = "PX", default_value_t = RefineOptions::default().max_shift)]
    pub max_shift: f32,
    /// Smallest normalised cross-correlation of an aligned patch.
    #[arg(long, value_name = "C", default_value_t = RefineOptions::default().min_ncc, allow_hyphen_values = true)]
    pub min_ncc: f32,
    /// Pairs further apart than this many frames of the stream are not aligned (memory bound).
    #[arg(long, value_name = "N", default_value_t = RefineOptions::default().max_frame_gap)]
    pub max_frame_gap: usize,
    /// Keep the inlier matches that patch alignment could not confirm (by default they are removed
    /// from their pair, unless fewer than --min-confirmed-matches would remain).
    #[arg(long)]
    pub keep_unconfirmed: bool,
    /// A pair with fewer confirmed matches keeps all its inliers when the pairs with at least this
    /// many do not connect its two images otherwise (weak texture, fast motion, dropped frames).
    #[arg(long, value_name = "N", default_value_t = RefineOptions::default().min_confirmed_matches)]
    pub min_confirmed_matches: usize,
    /// An image with fewer confirmed matches over all its pairs keeps all its pairs whole.
    #[arg(long, value_name = "N", default_value_t = RefineOptions::default().min_image_confirmed)]
    pub min_image_confirmed: usize,
    /// Align only the pairs whose two images are both listed (one image name per line, COLMAP's
    /// image-list format: the keyframes of `match --pairs keyframes`); other pairs keep their
    /// detections. Read when the stage runs, so an earlier stage may write it.
    #[arg(long, value_name = "FILE")]
    pub image_list: Option<PathBuf>,
    /// The images the mapper will map, in the same format (the keyframes, when `map
    /// --image-list` gets them): a pair of two listed images keeps its inliers whole by
    /// --min-confirmed-matches and --min-image-confirmed counted over the listed images' pairs
    /// alone, since the mapper sees no other. Read when the stage runs.
    #[arg(long, value_name = "FILE")]
    pub mapped_list: Option<PathBuf>,
    /// A pair left whole (by the two rules above) keeps only the inliers of a new verification
    /// at this threshold on the refined keypoints, when at least --min-confirmed-matches remain;
    /// its confirmed matches alone when, for calibrated cameras, only a fundamental matrix
    /// explains them. 0: keep its inliers as the match stage verified them.
    #[arg(long, value_name = "PX", default_value_t = RefineOptions::default().whole_pair_max_error_px)]
    pub whole_pair_max_error: f64,
    /// That new verification counts a pair of calibrated cameras explained by an essential
    /// matrix when E's inliers reach this fraction of F's (COLMAP's 0.95; the fast preset,
    /// whose match stage checks its keyframe pairs' chains, sets 0.7).
    #[arg(long, value_name = "R", default_value_t = RefineOptions::default().whole_pair_min_e_f_ratio)]
    pub whole_pair_min_e_f_ratio: f64,
    /// Leave the keypoints as detected (in `reconstruct`: `--set refine.off`).
    #[arg(long)]
    pub off: bool,
    /// Decode options of the extraction (set by `reconstruct`, which knows them all).
    #[arg(skip)]
    pub decode: Option<DecodeOptions>,
}

fn options(args: &Args) -> anyhow::Result<RefineOptions> {
    let opts = RefineOptions {
        patch_radius: args.patch_radius,
        max_shift: args.max_shift,
        min_ncc: args.min_ncc,
        max_frame_gap: args.max_frame_gap.max(1),
        drop_unconfirmed: !args.keep_unconfirmed,
        min_confirmed_matches: args.min_confirmed_matches,
        min_image_confirmed: args.min_image_confirmed,
        whole_pair_max_error_px: args.whole_pair_max_error,
        whole_pair_min_e_f_ratio: args.whole_pair_min_e_f_ratio,
        ..Default::default()
    };
    opts.validate()
        .map_err(|e| UsageError(e.to_string().replace("refine options: ", "")))?;
    Ok(opts)
}

/// The names of an image list: one per line, surrounding blanks and empty lines ignored; an
/// error when it names none, unless `allow_empty`.
fn read_image_list(
    flag: &str,
    path: &Path,
    allow_empty: bool,
) -> anyhow::Result<std::collections::BTreeSet<String>> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("{flag} {}: cannot be read", path.display()))?;
    let names: std::collections::BTreeSet<String> = text
        .lines()
        .map(str::trim)
        .filter(|l| !l.is_empty())
        .map(String::from)
        .collect();
    if names.is_empty() && !allow_empty {
        anyhow::bail!("{flag} {}: names no image", path.display());
    }
    Ok(names)
}

fn load_mask(
    args: &Args,
    decode: &DecodeOptions,
) -> anyhow::Result<Option<endosfm_video::image::GrayImage>> {
    let input = &args.input;
    Ok(match args.mask.as_str() {
        "none" => None,
        "auto" => EndoscopeMask::detect_in_source_if_lit(
            input,
            decode,
            &endosfm_video::MaskOptions::default(),
            32,
        )
        .with_context(|| format!("detecting the endoscope mask of {}", input.display()))?
        .map(|m| m.mask),
        file => {
            let geometry = *FrameSource::open(input, decode)
                .with_context(|| format!("opening {}", input.display()))?
                .geometry();
            Some(
                EndoscopeMask::from_png(Path::new(file), &geometry)
                    .with_context(|| format!("reading the mask {file}"))?
                    .mask,
            )
        }
    })
}

/// Checks every argument and builds the refinement options (before any work).
pub fn check(args: &Args, global: &GlobalArgs) -> anyhow::Result<RefineOptions> {
    let mut opts = options(args)?;
    opts.seed = global.seed;
    if !args.off && !args.input.exists() {
        anyhow::bail!(
            "{}: no such video file or frame folder",
            args.input.display()
        );
    }
    if let Some(file) = Some(args.mask.as_str()).filter(|m| !matches!(*m, "auto" | "none")) {
        if !Path::new(file).is_file() {
            anyhow::bail!("--mask {file}: no such file (auto, none or a PNG)");
        }
    }
    Ok(opts)
}

pub fn run(args: Args, global: &GlobalArgs) -> anyhow::Result<()> {
    let opts = check(&args, global)?;
    let _lock = args
        .database
        .is_file()
        .then(|| Lock::database(&args.database, Access::Exclusive))
        .transpose()?;
    execute(&args, &opts)
}

/// Refines with options from [`check`]; the caller holds the database's lock.
pub fn execute(args: &Args, opts: &RefineOptions) -> anyhow::Result<()> {
    if args.off {
        // Off means the detections: an earlier refinement of this database is undone.
        if args.database.is_file() {
            let mut db = Database::open(&args.database)
                .with_context(|| format!("opening database {}", args.database.display()))?;
            let (images, pairs) = db.write(|w| w.undo_refinement())?;
            if images + pairs > 0 {
                tracing::info!(
                    "refine: off; an earlier refinement undone ({images} images' detections and {pairs} pairs' verified inliers restored)"
                );
                return Ok(());
            }
        }
        tracing::info!("refine: off, keypoints left as detected");
        return Ok(());
    }
    let decode = args.decode.clone().unwrap_or_else(|| DecodeOptions {
        crop: args.crop,
        max_side: args.max_side,
        ..Default::default()
    });
    let mut db = Database::open(&args.database)
        .with_context(|| format!("opening database {}", args.database.display()))?;
    let mask = load_mask(args, &decode)?;
    let frames = decoded_frames(&args.input, &decode)
        .with_context(|| format!("decoding {}", args.input.display()))?;
    let mut opts = opts.clone();
    if let Some(list) = &args.image_list {
        opts.only_images = Some(read_image_list("--image-list", list, false)?);
    }
    if let Some(list) = &args.mapped_list {
        // Empty where the match stage chose no keyframe: then nothing is mapped, and the map
        // stage says why.
        opts.mapped_images = Some(read_image_list("--mapped-list", list, true)?);
    }
    let opts = &opts;
    let bar = StageBar::bar("refine");
    let summary = refine_keypoints(&mut db, frames, mask.as_ref(), opts, &bar)
        .with_context(|| format!("refining the keypoints of {}", args.database.display()))?;
    bar.finish();
    let rejected: Vec<String> = summary
        .rejections
        .iter()
        .map(|(why, n)| {
            format!(
                "{} {n}",
                serde_json::to_value(why)
                    .ok()
                    .and_then(|v| v.as_str().map(String::from))
                    .unwrap_or_default()
            )
        })
        .collect();
    tracing::info!(
        "refine: {} of {} pairs aligned ({} beyond the {}-frame window), {} of {} matches aligned; \
         not aligned: {}; {} keypoints moved (median {:.3} px, p95 {:.3} px, {} rejected); constraint residual \
         {:.3} -> {:.3} px RMS; {} unconfirmed matches removed from {} pairs ({} weak pairs kept whole to connect their images, {} for {} weakly confirmed images; {} of them verified again at {} px, {} matches out, {} cut to their confirmed matches); align {:.1} s, \
         solve {:.1} s ({} tracks, the largest {} keypoints)",
        summary.pairs_aligned,
        summary.pairs,
        summary.pairs_out_of_window,
        opts.max_frame_gap,
        summary.alignments,
        summary.matches,
        rejected.join(", "),
        summary.keypoints_moved,
        summary.shift_median_px,
        summary.shift_p95_px,
        summary.keypoints_rejected,
        summary.residual_rms_before_px,
        summary.residual_rms_after_px,
        summary.matches_dropped,
        summary.pairs_filtered,
        summary.pairs_bridging,
        summary.pairs_weak_image,
        summary.images_weak,
        summary.pairs_reverified,
        opts.whole_pair_max_error_px,
        summary.matches_reverified_out,
        summary.pairs_whole_unverified,
        summary.align_s,
        summary.solve_s,
        summary.components,
        summary.largest_component
    );
    if !summary.images_missing.is_empty() && summary.images_decoded > 0 {
        let n = summary.images_missing.len();
        let shown: Vec<&str> = summary
            .images_missing
            .iter()
            .take(5)
            .map(String::as_str)
            .collect();
        tracing::warn!(
            "refine: {n} of the database's paired images are not in {}: {}{}; their keypoints stay as detected",
            args.input.display(),
            shown.join(", "),
            if n > shown.len() { format!(" and {} more", n - shown.len()) } else { String::new() }
        );
    }
    if summary.pairs > 0 && summary.images_decoded == 0 {
        tracing::warn!(
            "refine: no verified pair could be aligned: none of the database's images was found \
             in {} under its name",
            args.input.display()
        );
    }
    Ok(())
}
