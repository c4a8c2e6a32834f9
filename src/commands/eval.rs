//! `endosfm eval`: `gt` (reconstructions against a synthetic scene's ground truth) and `matches`
//! (the paper's matching metrics on a database; in eval_matches.rs).

use std::path::PathBuf;

use anyhow::Context;
use endosfm_eval::{evaluate_ground_truth, load_ground_truth, load_segments, report, AlignOptions};

use crate::commands::eval_matches;
use crate::GlobalArgs;

#[derive(Debug, clap::Args)]
#[command(after_help = "Examples:
  endosfm eval gt run1 --scene-gt scene_out
  endosfm eval gt run1/sparse --scene-gt scene_out/gt --json gt.json
  endosfm eval matches run1/database.db --reference scene_out/sparse/0")]
pub struct Args {
    #[command(subcommand)]
    pub command: EvalCommand,
}

#[derive(Debug, clap::Subcommand)]
pub enum EvalCommand {
    /// Reconstructed segments against a rendered scene's exact ground truth: % registered, segments, ATE/RTE/ROT.
    Gt(GtArgs),
    /// The paper's matching metrics on a database (features, inliers, grid coverage, pGT inliers, rotation errors).
    Matches(eval_matches::Args),
}

#[derive(Debug, clap::Args)]
#[command(after_help = "Examples:
  endosfm eval gt run1 --scene-gt scene_out
  endosfm eval gt run1/sparse/0 --scene-gt scene_out/sparse/0 --json gt.json")]
pub struct GtArgs {
    /// The reconstruction: a COLMAP model folder or an output folder holding sparse/N/.
    pub model: PathBuf,
    /// The ground truth: a rendered scene's output folder (`endosfm scene render --out`), its gt/ folder,
    /// or a ground-truth COLMAP model folder.
    #[arg(long, value_name = "GT_DIR")]
    pub scene_gt: PathBuf,
    /// Also write the full report (per-frame errors included) as JSON.
    #[arg(long, value_name = "FILE")]
    pub json: Option<PathBuf>,
    /// Inlier threshold of the Sim3 alignment, as a fraction of the trajectory extent.
    #[arg(long, default_value_t = 0.05)]
    pub inlier_fraction: f64,
}

pub fn run(args: Args, global: &GlobalArgs) -> anyhow::Result<()> {
    match args.command {
        EvalCommand::Gt(args) => run_gt(args, global),
        EvalCommand::Matches(args) => eval_matches::run(args, global),
    }
}

fn run_gt(args: GtArgs, global: &GlobalArgs) -> anyhow::Result<()> {
    let segments =
        load_segments(&args.model).with_context(|| format!("reading {}", args.model.display()))?;
    let truth = load_ground_truth(&args.scene_gt)
        .with_context(|| format!("reading the ground truth {}", args.scene_gt.display()))?;
    let options = AlignOptions {
        inlier_fraction_of_extent: args.inlier_fraction,
        seed: global.seed,
        ..Default::default()
    };
    let report = evaluate_ground_truth(&segments, &truth, &options);
    print!("{}", report::ground_truth_table(&report));
    if let Some(path) = &args.json {
        std::fs::write(path, serde_json::to_string_pretty(&report)?)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}
