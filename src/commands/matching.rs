//! `endosfm match`: select image pairs, match descriptors (mutual nearest neighbour), verify
//! them geometrically and write `matches` and `two_view_geometries` into the database.

use std::path::PathBuf;

use anyhow::Context;
use endosfm_colmap::Database;
use endosfm_controllers::matching::{match_database, match_keyframes, select_pairs};
use endosfm_matching::{
    DescriptorFormat, KeyframeOptions, KeyframeRun, MatchOptions, MatchingOptions, PairMode,
    PairOptions, Role, VerifyOptions,
};

use crate::commands::UsageError;
use crate::lock::{Access, Lock};
use crate::progress::StageBar;
use crate::GlobalArgs;

#[derive(Debug, clap::Args)]
#[command(after_help = "Examples:\n  \
endosfm match --database run1/database.db\n  \
endosfm match --database db.db --pairs retrieval --overlap 10 --retrieval-top-k 5\n  \
endosfm match --database db.db --pairs exhaustive --max-ratio 0.9 --guided\n  \
endosfm match --database db.db --pairs match_list.txt --max-error 3\n  \
endosfm match --database db.db --pairs keyframes --keyframe-motion 0.05 --overlap 5\n\n\
Pairs: sequential (each frame with the next N by name), exhaustive, retrieval (sequential plus\n\
the most similar frames beyond the window, by VLAD of the local descriptors), keyframes (frames\n\
walked in name order, each matched with the current keyframe; a new keyframe when the median\n\
inlier motion, rotation removed, or the inlier count leaves the bounds; writes keyframe pairs\n\
within --overlap keyframes and every other frame with its previous and next keyframe, the\n\
keyframe list for `map --image-list` and a CSV of the decisions), or a COLMAP match-list file\n\
(\"NAME1 NAME2\" per line).")]
pub struct Args {
    /// The COLMAP database with keypoints and descriptors.
    #[arg(long, value_name = "DB")]
    pub database: PathBuf,
    /// Pair selection: sequential, exhaustive, retrieval, keyframes, or a match-list FILE.
    #[arg(long, value_name = "MODE|FILE", default_value = "sequential")]
    pub pairs: String,
    /// Sequential window: each frame is matched with the next N (10: tuned on the rendered
    /// scenes, see docs/BENCHMARKS.md "Matching and verification"); with `--pairs keyframes`,
    /// each keyframe with the next N keyframes.
    #[arg(long, value_name = "N", default_value_t = 10)]
    pub overlap: usize,
    /// Also match frames at offsets 2^k (COLMAP's quadratic overlap).
    #[arg(long)]
    pub quadratic_overlap: bool,
    /// Retrieval: most similar frames per frame beyond the sequential window.
    #[arg(long, value_name = "K", default_value_t = 5)]
    pub retrieval_top_k: usize,
    /// Retrieval: VLAD vocabulary size.
    #[arg(long, value_name = "K", default_value_t = 32)]
    pub vocabulary_size: usize,
    /// Ratio test on descriptor distances (e.g. 0.9); off by default (plain mutual NN).
    #[arg(long, value_name = "R")]
    pub max_ratio: Option<f32>,
    /// Minimum cosine similarity of a match (e.g. 0.7); off by default.
    #[arg(long, value_name = "S", allow_hyphen_values = true)]
    pub min_similarity: Option<f32>,
    /// Inlier threshold in pixels (angular error times focal length, valid for fisheye).
    #[arg(long, value_name = "PX", default_value_t = 3.0)]
    pub max_error: f64,
    /// RANSAC confidence.
    #[arg(long, value_name = "P", default_value_t = 0.9999)]
    pub confidence: f64,
    /// Fewest inliers for a verified pair.
    #[arg(long, value_name = "N", default_value_t = 15)]
    pub min_inliers: usize,
    /// Re-match with the epipolar constraint after verification.
    #[arg(long)]
    pub guided: bool,
    /// How verification's RANSAC draws its minimal samples: `uniform` (from all matches), or
    /// `progressive` (PROSAC: the matches of highest descriptor similarity first, stopping as soon
    /// as they prove the model; see docs/BENCHMARKS.md "Progressive sampling").
    #[arg(long, value_name = "MODE", default_value = "uniform")]
    pub sampler: String,
    /// How pairs within the sequential window are searched: `exhaustive` (every keypoint against
    /// every keypoint) or `predicted` (each keypoint only around where the pair's measured motion
    /// puts it, falling back to exhaustive when the motion cannot be measured; experimental, see
    /// docs/BENCHMARKS.md "Predicted search"). Other pairs (retrieval, quadratic, exhaustive mode,
    /// match lists) are always exhaustive.
    #[arg(long, value_name = "MODE", default_value = "exhaustive")]
    pub search: String,
    /// Predicted search: radius around the predicted position, as a fraction of the larger
    /// image side.
    #[arg(long, value_name = "F", default_value_t = endosfm_matching::PredictedOptions::default().radius)]
    pub search_radius: f32,
    /// Descriptor bytes: auto, float32 or uint8.
    #[arg(long, value_name = "FMT", default_value = "auto")]
    pub descriptor_format: String,
    /// Only print the selected pairs (image names), do not match.
    #[arg(long)]
    pub list_pairs: bool,
    /// Keyframes: a frame is no longer tracked by the keyframe when the median motion of its
    /// inliers (the rotation removed) exceeds this fraction of the longer image side (see
    /// docs/BENCHMARKS.md "Keyframe selection").
    #[arg(long, value_name = "F", default_value_t = KeyframeOptions::default().max_motion)]
    pub keyframe_motion: f64,
    /// Keyframes: ... or when it has fewer verified inliers against the keyframe than this.
    #[arg(long, value_name = "N", default_value_t = KeyframeOptions::default().min_inliers)]
    pub keyframe_min_inliers: usize,
    /// Keyframes: ... or when it keeps fewer than this fraction of the inliers of the keyframe's
    /// first successor (0 turns the bound off).
    #[arg(long, value_name = "F", default_value_t = KeyframeOptions::default().min_overlap)]
    pub keyframe_min_overlap: f64,
    /// Keyframes: a keyframe's window of pairs ends at the first pair of which fewer than this
    /// fraction of the inliers compose through the window's last kept pair and that keyframe's
    /// pair with the later one (0 turns the check off).
    #[arg(long, value_name = "F", default_value_t = KeyframeOptions::default().min_chain_confirmed)]
    pub keyframe_min_chain_confirmed: f64,
    /// Keyframes: the keyframe list (image names, one per line: COLMAP's image_list, for
    /// `map --image-list`); default keyframes.txt beside the database. The per-frame decisions go
    /// beside it, with the extension .csv.
    #[arg(long, value_name = "FILE")]
    pub keyframe_list: Option<PathBuf>,
}

/// Where `--pairs keyframes` writes the keyframe list and the decisions CSV.
pub fn keyframe_outputs(args: &Args) -> (PathBuf, PathBuf) {
    let list = args.keyframe_list.clone().unwrap_or_else(|| {
        args.database
            .parent()
            .unwrap_or(std::path::Path::new(""))
            .join("keyframes.txt")
    });
    let csv = list.with_extension("csv");
    (list, csv)
}

/// The keyframe options' checks (`--pairs keyframes`), before any work.
fn check_keyframe_args(args: &Args) -> anyhow::Result<()> {
    if !(args.keyframe_motion > 0.0 && args.keyframe_motion <= 1.0) {
        return Err(UsageError(format!(
            "--keyframe-motion {} must be in (0, 1] (a fraction of the longer image side)",
            args.keyframe_motion
        ))
        .into());
    }
    if !(0.0..=1.0).contains(&args.keyframe_min_chain_confirmed) {
        return Err(UsageError(format!(
            "--keyframe-min-chain-confirmed {} must be in [0, 1] (a fraction of a pair's inliers)",
            args.keyframe_min_chain_confirmed
        ))
        .into());
    }
    if !(0.0..1.0).contains(&args.keyframe_min_overlap) {
        return Err(UsageError(format!(
            "--keyframe-min-overlap {} must be in [0, 1) (a fraction of the first successor's inliers)",
            args.keyframe_min_overlap
        ))
        .into());
    }
    if args.keyframe_min_inliers == 0 {
        return Err(UsageError("--keyframe-min-inliers must be at least 1".into()).into());
    }
    if args.list_pairs {
        return Err(UsageError(
            "--list-pairs cannot list keyframe pairs: they depend on the matches".into(),
        )
        .into());
    }
    let (list, csv) = keyframe_outputs(args);
    for p in [&list, &csv] {
        if p.is_dir() {
            return Err(UsageError(format!("{} is a folder", p.display())).into());
        }
        let dir = p.parent().filter(|d| !d.as_os_str().is_empty());
        if let Some(d) = dir.filter(|d| !d.is_dir()) {
            return Err(UsageError(format!(
                "{}: folder {} does not exist",
                p.display(),
                d.display()
            ))
            .into());
        }
    }
    Ok(())
}

/// Checks every argument and builds the matching options (before any work).
pub fn options(args: &Args, global: &GlobalArgs) -> anyhow::Result<MatchingOptions> {
    let mode = match args.pairs.as_str() {
        "sequential" => PairMode::Sequential,
        "exhaustive" => PairMode::Exhaustive,
        "retrieval" => PairMode::Retrieval,
        "keyframes" => PairMode::Keyframes,
        file => {
            let p = PathBuf::from(file);
            if !p.is_file() {
                return Err(UsageError(format!(
                    "--pairs {file:?} is neither sequential, exhaustive, retrieval, keyframes nor an existing file"
                ))
                .into());
            }
            PairMode::File(p)
        }
    };
    let descriptor_format = match args.descriptor_format.as_str() {
        "auto" => DescriptorFormat::Auto,
        "float32" | "f32" => DescriptorFormat::Float32,
        "uint8" | "u8" => DescriptorFormat::Uint8,
        other => {
            return Err(UsageError(format!(
                "--descriptor-format {other:?}: expected auto, float32 or uint8"
            ))
            .into())
        }
    };
    if !(args.max_error > 0.0 && args.max_error.is_finite()) {
        return Err(UsageError(format!("--max-error {} must be positive", args.max_error)).into());
    }
    if !(args.confidence > 0.0 && args.confidence < 1.0) {
        return Err(UsageError(format!(
            "--confidence {} must be in (0, 1)",
            args.confidence
        ))
        .into());
    }
    if let Some(r) = args.max_ratio {
        if !(r > 0.0 && r <= 1.0) {
            return Err(UsageError(format!("--max-ratio {r} must be in (0, 1]")).into());
        }
    }
    let predicted = match args.search.as_str() {
        "predicted" => {
            if !(args.search_radius > 0.0 && args.search_radius <= 1.0) {
                return Err(UsageError(format!(
                    "--search-radius {} must be in (0, 1] (a fraction of the image side)",
                    args.search_radius
                ))
                .into());
            }
            Some(endosfm_matching::PredictedOptions {
                radius: args.search_radius,
                ..Default::default()
            })
        }
        "exhaustive" => None,
        other => {
            return Err(UsageError(format!(
                "--search {other:?}: expected predicted or exhaustive"
            ))
            .into())
        }
    };
    let progressive_sampling = match args.sampler.as_str() {
        "progressive" => true,
        "uniform" => false,
        other => {
            return Err(UsageError(format!(
                "--sampler {other:?}: expected uniform or progressive"
            ))
            .into())
        }
    };
    if matches!(
        mode,
        PairMode::Sequential | PairMode::Retrieval | PairMode::Keyframes
    ) && args.overlap == 0
    {
        return Err(UsageError("--overlap must be at least 1".into()).into());
    }
    if mode == PairMode::Keyframes {
        check_keyframe_args(args)?;
    }
    Ok(MatchingOptions {
        pairs: PairOptions {
            mode,
            overlap: args.overlap,
            quadratic: args.quadratic_overlap,
            retrieval_top_k: args.retrieval_top_k,
            vocabulary_size: args.vocabulary_size.max(1),
        },
        matcher: MatchOptions {
            max_ratio: args.max_ratio,
            min_similarity: args.min_similarity,
            mutual: true,
        },
        verify: VerifyOptions {
            max_error_px: args.max_error,
            confidence: args.confidence,
            min_num_inliers: args.min_inliers,
            progressive_sampling,
            ..Default::default()
        },
        descriptor_format,
        guided: args.guided,
        seed: global.seed,
        chunk_size: 64,
        predicted,
    })
}

pub fn run(args: Args, global: &GlobalArgs) -> anyhow::Result<()> {
    let opts = options(&args, global)?;
    let _lock = (!args.list_pairs && args.database.is_file())
        .then(|| Lock::database(&args.database, Access::Exclusive))
        .transpose()?;
    execute(&args, opts)
}

/// Matches with options from [`options`]; the caller holds the database's lock.
pub fn execute(args: &Args, opts: MatchingOptions) -> anyhow::Result<()> {
    let mut db = Database::open(&args.database)
        .with_context(|| format!("opening database {}", args.database.display()))?;
    if args.list_pairs {
        let names: std::collections::HashMap<u32, String> = db
            .images()?
            .into_iter()
            .map(|i| (i.image_id, i.name))
            .collect();
        for (a, b) in select_pairs(&db, &opts)? {
            println!("{} {}", names[&a], names[&b]);
        }
        return Ok(());
    }
    if opts.pairs.mode == PairMode::Keyframes {
        return execute_keyframes(args, &mut db, &opts);
    }
    let bar = StageBar::bar("match");
    let summary = match_database(&mut db, &opts, &bar)
        .with_context(|| format!("matching {}", args.database.display()))?;
    bar.finish();
    let configs: Vec<String> = summary
        .configs
        .iter()
        .map(|(k, v)| format!("{k} {v}"))
        .collect();
    tracing::info!(
        "{} images, {} pairs ({} searched around predicted positions): {} verified ({}); {:.1} matches and {:.1} inliers per pair; {:.1} s",
        summary.num_images,
        summary.num_pairs,
        summary.num_predicted_pairs,
        summary.num_verified_pairs,
        configs.join(", "),
        summary.num_matches as f64 / summary.num_pairs.max(1) as f64,
        summary.num_inliers as f64 / summary.num_pairs.max(1) as f64,
        summary.seconds
    );
    Ok(())
}

/// `--pairs keyframes`: selection and pairs in the database, then the keyframe list and the
/// decisions CSV (each written atomically, after the database).
fn execute_keyframes(args: &Args, db: &mut Database, opts: &MatchingOptions) -> anyhow::Result<()> {
    let kf = KeyframeOptions {
        max_motion: args.keyframe_motion,
        min_inliers: args.keyframe_min_inliers,
        overlap: args.overlap,
        min_overlap: args.keyframe_min_overlap,
        min_chain_confirmed: args.keyframe_min_chain_confirmed,
    };
    let bar = StageBar::bar("match");
    let run = match_keyframes(db, opts, &kf, &bar)
        .with_context(|| format!("matching keyframes in {}", args.database.display()))?;
    bar.finish();
    let (list, csv) = keyframe_outputs(args);
    let mut text = String::new();
    for name in run.keyframe_names() {
        text.push_str(name);
        text.push('\n');
    }
    crate::commands::write_atomically(&list, text.as_bytes())?;
    crate::commands::write_atomically(&csv, keyframe_csv(&run).as_bytes())?;
    let s = &run.summary;
    tracing::info!(
        "{} images: {} keyframes ({}), {} tracked, {} unusable; {} pairs measured in selection ({:.1} s); {} pairs written ({} from the selection, {} window pairs cut by the chain check), {} verified; {:.1} inliers per pair; {:.1} s",
        s.num_images,
        run.keyframe_names().len(),
        list.display(),
        run.frames.iter().filter(|f| f.decision.role == Role::Tracked).count(),
        run.frames.iter().filter(|f| f.decision.role == Role::Unusable).count(),
        run.selection_pairs,
        run.selection_seconds,
        s.num_pairs,
        run.reused_pairs,
        run.window_pairs_cut,
        s.num_verified_pairs,
        s.num_inliers as f64 / s.num_pairs.max(1) as f64,
        s.seconds
    );
    Ok(())
}

/// One row per frame: name, keyframe (0/1), reference keyframe, inliers against it, median
/// motion (fraction of the longer side), reason. Fields with a comma or quote are quoted.
fn keyframe_csv(run: &KeyframeRun) -> String {
    let quote = |s: &str| {
        if s.contains([',', '"', '\n']) {
            format!("\"{}\"", s.replace('"', "\"\""))
        } else {
            s.to_string()
        }
    };
    let mut out = String::from("name,keyframe,reference,inliers,motion,reason\n");
    for f in &run.frames {
        let d = &f.decision;
        let m = d.measurement.as_ref();
        out.push_str(&format!(
            "{},{},{},{},{},{}\n",
            quote(&f.name),
            (d.role == Role::Keyframe) as u8,
            quote(f.reference_name.as_deref().unwrap_or("")),
            m.map(|m| m.inliers.to_string()).unwrap_or_default(),
            m.and_then(|m| m.motion)
                .map(|v| format!("{v:.4}"))
                .unwrap_or_default(),
            quote(&d.reason)
        ));
    }
    out
}
