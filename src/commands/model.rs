//! `endosfm model`.

use crate::commands::NotImplemented;
use crate::GlobalArgs;

#[derive(Debug, clap::Args)]
#[command(after_help = "Examples:\n  endosfm model list")]
pub struct Args {
    /// Arguments (this subcommand is not implemented yet).
    #[arg(trailing_var_arg = true, allow_hyphen_values = true, hide = true)]
    pub rest: Vec<String>,
}

pub fn run(_args: Args, _global: &GlobalArgs) -> anyhow::Result<()> {
    Err(NotImplemented("model").into())
}
