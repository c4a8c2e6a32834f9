//! `endosfm eval matches` — owned by the matching stage (issue 7): the paper's matching metrics.

use crate::commands::NotImplemented;
use crate::GlobalArgs;

#[derive(Debug, clap::Args)]
#[command(
    after_help = "Examples:\n  endosfm eval matches run1/database.db --reference scene_out/sparse/0"
)]
pub struct Args {
    /// Arguments (not implemented yet).
    #[arg(trailing_var_arg = true, allow_hyphen_values = true, hide = true)]
    pub rest: Vec<String>,
}

pub fn run(_args: Args, _global: &GlobalArgs) -> anyhow::Result<()> {
    Err(NotImplemented("eval matches").into())
}
