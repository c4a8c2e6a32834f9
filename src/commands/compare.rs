//! `endosfm compare`: two reconstructions of the same video, metric for metric.

use std::path::PathBuf;

use anyhow::Context;
use endosfm_eval::{compare, load_segments, report, AlignOptions};

use crate::GlobalArgs;

#[derive(Debug, clap::Args)]
#[command(after_help = "Examples:
  endosfm compare run1 colmap_run
  endosfm compare run1/sparse/0 colmap_run/sparse/0 --json cmp.json
  endosfm compare run1 scene_out --name-a endosfm --name-b truth")]
pub struct Args {
    /// Model A: a COLMAP model folder, or an output folder holding sparse/N/ (one model per segment).
    pub model_a: PathBuf,
    /// Model B (the reference A is aligned onto), same forms as A.
    pub model_b: PathBuf,
    /// Also write the full comparison (per-frame errors included) as JSON.
    #[arg(long, value_name = "FILE")]
    pub json: Option<PathBuf>,
    /// Inlier threshold of the Sim3 alignment, as a fraction of B's trajectory extent.
    #[arg(long, default_value_t = 0.05)]
    pub inlier_fraction: f64,
    /// Names of the two sides in the table.
    #[arg(long, default_value = "A")]
    pub name_a: String,
    #[arg(long, default_value = "B")]
    pub name_b: String,
}

pub fn run(args: Args, global: &GlobalArgs) -> anyhow::Result<()> {
    let a = load_segments(&args.model_a)
        .with_context(|| format!("reading model A {}", args.model_a.display()))?;
    let b = load_segments(&args.model_b)
        .with_context(|| format!("reading model B {}", args.model_b.display()))?;
    let options = AlignOptions {
        inlier_fraction_of_extent: args.inlier_fraction,
        seed: global.seed,
        ..Default::default()
    };
    let comparison = compare(&a, &b, &options);
    print!(
        "{}",
        report::comparison_table(&comparison, &args.name_a, &args.name_b)
    );
    if let Some(path) = &args.json {
        let text = serde_json::to_string_pretty(&comparison)?;
        std::fs::write(path, text).with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}
