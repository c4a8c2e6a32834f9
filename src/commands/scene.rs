//! `endosfm scene`: list the bundled synthetic scenes and render one with its ground truth.

use std::path::PathBuf;

use anyhow::Context;
use endosfm_scenes::{render_scene, RenderOptions, SceneSpec, BUNDLED};

use crate::commands::UsageError;
use crate::GlobalArgs;

#[derive(Debug, clap::Args)]
#[command(
    after_help = "Examples:\n  endosfm scene list\n  endosfm scene render easy_pinhole --out scene_out --frames 30\n  endosfm scene render scenes/c3vd_fisheye.toml --out c3vd --scale 0.5\n  endosfm scene render hard --deformation severe --out hard_severe --frames 120"
)]
pub struct Args {
    #[command(subcommand)]
    pub command: SceneCommand,
}

#[derive(Debug, clap::Subcommand)]
pub enum SceneCommand {
    /// Show the bundled scenes (name, frames, camera, description).
    List,
    /// Render a scene (bundled name or TOML path): frames, MP4, depth, masks, poses, COLMAP model, mesh.
    Render(RenderArgs),
}

#[derive(Debug, clap::Args)]
pub struct RenderArgs {
    /// Bundled scene name (see `endosfm scene list`) or path to a scene TOML file.
    pub scene: String,
    /// Output directory (created if missing).
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// Render only the first N frames.
    #[arg(long, value_name = "N")]
    pub frames: Option<usize>,
    /// Resolution scale on top of the scene's own (intrinsics are rescaled to match).
    #[arg(long, value_name = "S", default_value_t = 1.0)]
    pub scale: f64,
    /// Override the scene's seed (default: the scene's own; the global --seed is ignored here).
    #[arg(long = "scene-seed", value_name = "SEED")]
    pub scene_seed: Option<u64>,
    /// Render the scene's `[deformation_variants.NAME]` instead of its `[deformation]`
    /// (bundled `hard`: off, mild, severe, contractions; `endosfm scene list` shows them).
    #[arg(long, value_name = "VARIANT")]
    pub deformation: Option<String>,
    /// Skip the MP4 (no ffmpeg needed).
    #[arg(long)]
    pub no_video: bool,
    /// Skip the PLY mesh.
    #[arg(long)]
    pub no_mesh: bool,
}

pub fn run(args: Args, _global: &GlobalArgs) -> anyhow::Result<()> {
    match args.command {
        SceneCommand::List => {
            println!(
                "{:<14} {:>6} {:>5}  {:<16} {:>9}  description",
                "name", "frames", "fps", "camera", "size"
            );
            for b in BUNDLED {
                let s = SceneSpec::from_toml_str(b.toml, b.name)?;
                let w = (s.camera.width as f64 * s.camera.scale).round();
                let h = (s.camera.height as f64 * s.camera.scale).round();
                println!(
                    "{:<14} {:>6} {:>5}  {:<16} {:>9}  {}",
                    b.name,
                    s.frame_count(),
                    s.camera.fps,
                    s.camera.model,
                    format!("{w}x{h}"),
                    s.description
                );
                if !s.deformation_variants.is_empty() {
                    let names: Vec<&str> =
                        s.deformation_variants.keys().map(|k| k.as_str()).collect();
                    println!(
                        "{:<14} deformation variants (--deformation): {}",
                        "",
                        names.join(", ")
                    );
                }
            }
            Ok(())
        }
        SceneCommand::Render(a) => {
            if !(a.scale > 0.0 && a.scale <= 4.0) {
                return Err(UsageError(format!("--scale {} must be in (0, 4]", a.scale)).into());
            }
            if a.frames == Some(0) {
                return Err(UsageError("--frames must be at least 1".into()).into());
            }
            let mut spec = SceneSpec::load(&a.scene)?;
            if let Some(seed) = a.scene_seed {
                spec.seed = seed;
            }
            if let Some(v) = &a.deformation {
                spec = spec
                    .with_deformation_variant(v)
                    .with_context(|| format!("--deformation {v} of {}", a.scene))?;
            }
            let total = a.frames.unwrap_or(usize::MAX).min(spec.frame_count());
            let bar = crate::progress::bar(total as u64, "render");
            let opts = RenderOptions {
                out: a.out.clone(),
                frames: a.frames,
                scale: a.scale,
                video: !a.no_video,
                mesh: !a.no_mesh,
            };
            let summary = render_scene(spec, &opts, &|_| bar.inc(1))
                .with_context(|| format!("rendering {}", a.scene))?;
            bar.finish_and_clear();
            tracing::info!(
                "{}: {} frames {}x{} ({:.3} s/frame), {} GT points, {} observations, saturated {:.2}%, textured frames {:.0}%, flow GT {:.2} px / measured {:.2} px",
                summary.scene,
                summary.frames,
                summary.width,
                summary.height,
                summary.seconds_per_frame,
                summary.points3d,
                summary.observations,
                100.0 * summary.stats.saturated_fraction,
                100.0 * summary.stats.textured_frame_fraction,
                summary.stats.gt_flow_px,
                summary.stats.measured_flow_px
            );
            println!("{}", a.out.display());
            Ok(())
        }
    }
}
