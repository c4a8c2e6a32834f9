//! `endosfm reconstruct`.

use crate::commands::NotImplemented;
use crate::GlobalArgs;

#[derive(Debug, clap::Args)]
#[command(
    after_help = "Examples:\n  endosfm reconstruct clip.mp4 --out run1 --camera OPENCV_FISHEYE --camera-params 717.2,717.5,735.4,552.8,-0.139,-0.00124,0.00091,-4.1e-5"
)]
pub struct Args {
    /// Arguments (this subcommand is not implemented yet).
    #[arg(trailing_var_arg = true, allow_hyphen_values = true, hide = true)]
    pub rest: Vec<String>,
}

pub fn run(_args: Args, _global: &GlobalArgs) -> anyhow::Result<()> {
    Err(NotImplemented("reconstruct").into())
}
