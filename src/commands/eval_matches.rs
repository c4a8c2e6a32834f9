//! `endosfm eval matches` — owned by the matching stage (issue 7): the paper's matching metrics
//! (features per image, inliers per pair, 16x16 grid coverage, pGT inliers and rotation errors
//! against a reference model, and all again without features on specular pixels).

use std::path::PathBuf;

use anyhow::Context;
use endosfm_colmap::{Database, Reconstruction};
use endosfm_controllers::matching::{metrics_input, specular_flags};
use endosfm_matching::VerifyOptions;
use endosfm_matching::{evaluate_matches, reference_poses};

use crate::commands::UsageError;
use crate::GlobalArgs;

#[derive(Debug, clap::Args)]
#[command(after_help = "Examples:\n  \
endosfm eval matches run1/database.db --reference scene_out/sparse/0\n  \
endosfm eval matches db.db --reference colmap_run/sparse/0 --images frames/ --format csv\n\n\
Pairs are the database's `matches` rows; pairs that failed verification count 0 inliers and a\n\
180 degree rotation error. --images enables the \"w/o S\" column (keypoints on pixels with gray >\n\
--specular-threshold dropped, remaining matches re-verified with the same seed).")]
pub struct Args {
    /// A database verified by `endosfm match`.
    pub database: PathBuf,
    /// Reference model (COLMAP binary or text folder, e.g. a synthetic scene's ground truth).
    #[arg(long, value_name = "MODEL")]
    pub reference: Option<PathBuf>,
    /// Folder with the images (by database name), to flag keypoints on specular pixels ("w/o S").
    #[arg(long, value_name = "DIR")]
    pub images: Option<PathBuf>,
    /// Gray level (0..1) above which a pixel is specular.
    #[arg(long, value_name = "G", default_value_t = 0.7)]
    pub specular_threshold: f32,
    /// Epipolar threshold in pixels for pGT inliers and re-verification.
    #[arg(long, value_name = "PX", default_value_t = 3.0)]
    pub max_error: f64,
    /// Output: text, csv or json.
    #[arg(long, value_name = "FMT", default_value = "text")]
    pub format: String,
    /// Write the table to this file instead of stdout.
    #[arg(long, value_name = "FILE")]
    pub output: Option<PathBuf>,
}

pub fn run(args: Args, global: &GlobalArgs) -> anyhow::Result<()> {
    if !matches!(args.format.as_str(), "text" | "csv" | "json") {
        return Err(UsageError(format!(
            "--format {:?}: expected text, csv or json",
            args.format
        ))
        .into());
    }
    if !(args.max_error > 0.0 && args.max_error.is_finite()) {
        return Err(UsageError(format!("--max-error {} must be positive", args.max_error)).into());
    }
    if !(0.0..=1.0).contains(&args.specular_threshold) {
        return Err(UsageError(format!(
            "--specular-threshold {} is outside 0..1",
            args.specular_threshold
        ))
        .into());
    }
    let db = Database::open_read_only(&args.database)
        .with_context(|| format!("opening database {}", args.database.display()))?;
    let reference = match &args.reference {
        Some(dir) => Some(reference_poses(
            &Reconstruction::read(dir)
                .with_context(|| format!("reading reference model {}", dir.display()))?,
        )),
        None => None,
    };
    let input =
        metrics_input(&db).with_context(|| format!("reading {}", args.database.display()))?;
    let specular = match &args.images {
        Some(dir) => Some(specular_flags(&input, dir, args.specular_threshold)?),
        None => None,
    };
    let verify = VerifyOptions {
        max_error_px: args.max_error,
        ..Default::default()
    };
    let report = evaluate_matches(
        input,
        reference.as_ref(),
        specular.as_ref(),
        &verify,
        global.seed,
    )
    .with_context(|| format!("evaluating {}", args.database.display()))?;
    let text = match args.format.as_str() {
        "csv" => report.to_csv(),
        "json" => serde_json::to_string_pretty(&report)? + "\n",
        _ => report.to_text(),
    };
    match &args.output {
        Some(p) => std::fs::write(p, text).with_context(|| format!("writing {}", p.display()))?,
        None => print!("{text}"),
    }
    Ok(())
}
