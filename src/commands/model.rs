//! `endosfm model`: list the known feature models, inspect a model, import user checkpoints.

use std::path::PathBuf;

use endosfm_features::onnx::read_graph_io;
use endosfm_features::{find_model_file, known_model, model_dirs, KNOWN_MODELS};
use endosfm_features::{resolve_model, Architecture};

use crate::GlobalArgs;

#[derive(Debug, clap::Args)]
#[command(
    after_help = "Examples:\n  endosfm model list\n  endosfm model info xfeat\n  endosfm model import superpoint_v1.pth --arch superpoint --out ~/.local/share/endosfm/models/superpoint.onnx\n  endosfm model import superPointNet_170000_checkpoint.pth.tar --arch superpoint --out e-superpoint.onnx"
)]
pub struct Args {
    #[command(subcommand)]
    pub command: ModelCommand,
}

#[derive(Debug, clap::Subcommand)]
pub enum ModelCommand {
    /// The models endosfm knows, whether their files were found, licence and origin.
    List,
    /// A model's architecture, file, licence, origin, inputs, outputs and metadata.
    Info {
        /// A model name or an .onnx file.
        model: String,
    },
    /// Convert a PyTorch checkpoint to ONNX (no PyTorch needed): Magic Leap's superpoint_v1.pth
    /// or a pytorch-superpoint / E-SuperPoint *.pth.tar (batch norm folded).
    Import {
        /// The checkpoint (.pth / .pth.tar, zip or legacy torch.save format).
        checkpoint: PathBuf,
        /// The network architecture.
        #[arg(long, value_name = "ARCH")]
        arch: Architecture,
        /// The ONNX file to write (e.g. ~/.local/share/endosfm/models/e-superpoint.onnx to use it by name).
        #[arg(long, value_name = "MODEL.onnx")]
        out: PathBuf,
    },
}

pub fn run(args: Args, _global: &GlobalArgs) -> anyhow::Result<()> {
    match args.command {
        ModelCommand::List => {
            for m in KNOWN_MODELS {
                let file = find_model_file(m.file_name)
                    .map(|p| p.display().to_string())
                    .unwrap_or_else(|| {
                        if m.shipped {
                            "not found (copy the repository's models/ to ~/.local/share/endosfm/models or set ENDOSFM_MODEL_DIR)".into()
                        } else {
                            "not installed (bring your own weights: endosfm model import)".into()
                        }
                    });
                println!(
                    "{:<14} {:<11} {}",
                    m.name,
                    m.architecture.name(),
                    m.description
                );
                println!("{:<14} file:    {file}", "");
                println!("{:<14} licence: {}", "", m.licence);
            }
            println!(
                "\nsearched: {}",
                model_dirs()
                    .iter()
                    .map(|d| d.display().to_string())
                    .collect::<Vec<_>>()
                    .join(", ")
            );
            Ok(())
        }
        ModelCommand::Info { model } => {
            let resolved = resolve_model(&model, None)?;
            let info = resolved.info.or_else(|| known_model(&model));
            let io = read_graph_io(&resolved.path)?;
            println!("model:        {model}");
            println!("file:         {}", PathBuf::from(&resolved.path).display());
            println!("architecture: {}", resolved.architecture.name());
            if let Some(i) = info {
                println!("licence:      {}", i.licence);
                println!("origin:       {}", i.origin);
            }
            println!(
                "opset:        {}",
                io.opset
                    .map(|o| o.to_string())
                    .unwrap_or_else(|| "?".into())
            );
            println!("inputs:       {}", io.inputs.join(", "));
            println!("outputs:      {}", io.outputs.join(", "));
            for (k, v) in &io.metadata {
                println!("meta {k}: {v}");
            }
            Ok(())
        }
        ModelCommand::Import {
            checkpoint,
            arch,
            out,
        } => {
            match arch {
                Architecture::SuperPoint => {
                    let layout = endosfm_features::import_superpoint(&checkpoint, &out)?;
                    println!(
                        "wrote {} from {} ({layout:?} layout); use it with --model {}",
                        out.display(),
                        checkpoint.display(),
                        out.display()
                    );
                }
                Architecture::XFeat => {
                    return Err(crate::commands::UsageError(
                        "XFeat ships as models/xfeat.onnx (scripts/models/export_xfeat.sh rebuilds it); import supports --arch superpoint".into(),
                    )
                    .into())
                }
            }
            Ok(())
        }
    }
}
