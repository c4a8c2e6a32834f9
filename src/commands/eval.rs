//! `endosfm eval`: `gt` (reconstructions against a synthetic scene's ground truth) and `matches`
//! (the paper's matching metrics on a database; in eval_matches.rs).

use std::cell::RefCell;
use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyhow::Context;
use endosfm_eval::{
    add_surface_errors, evaluate_ground_truth, load_ground_truth, load_segments, report,
    AlignOptions, WallTruth,
};
use endosfm_geometry::nalgebra::Vector3;
use endosfm_scenes::{frame_name, Mesh, Scene, SceneSpec};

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
    /// Reconstructed segments against a rendered scene's exact ground truth: % registered, segments, ATE/RTE/ROT, and the points' distance to the true (deformed) wall.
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
    let mut report = evaluate_ground_truth(&segments, &truth, &options);
    if let Some(root) = scene_root(&args.scene_gt) {
        // The surface error is an extra: a scene.toml this build cannot rebuild (an older
        // schema, an edited file) costs it, not the pose evaluation.
        match SceneWall::load(&root) {
            Ok(wall) => add_surface_errors(&mut report, &segments, &truth, &wall),
            Err(e) => tracing::warn!("no surface error: {e:#}"),
        }
    }
    print!("{}", report::ground_truth_table(&report));
    if let Some(path) = &args.json {
        std::fs::write(path, serde_json::to_string_pretty(&report)?)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}

/// The rendered scene folder holding `scene.toml` for `--scene-gt` (the folder itself, its `gt/`
/// or its `sparse/0`); None for a bare ground-truth model, which has no wall to compare with.
fn scene_root(scene_gt: &Path) -> Option<PathBuf> {
    scene_gt
        .ancestors()
        .take(3)
        .find(|d| d.join("scene.toml").is_file() && d.join("gt").is_dir())
        .map(Path::to_path_buf)
}

/// The true wall of a rendered scene, rebuilt from its `scene.toml` (the geometry is seeded, so
/// it is the rendered wall): rays meet the mesh of their frame's time, one mesh kept at a time.
struct SceneWall {
    scene: Scene,
    frames: HashMap<String, usize>,
    mesh: RefCell<Option<(usize, Mesh)>>,
}

impl SceneWall {
    fn load(root: &Path) -> anyhow::Result<SceneWall> {
        let path = root.join("scene.toml");
        let text = std::fs::read_to_string(&path)
            .with_context(|| format!("reading {}", path.display()))?;
        let spec = SceneSpec::from_toml_str(&text, &path.display().to_string())?;
        let scene =
            Scene::new(spec, 1.0).with_context(|| format!("rebuilding {}", path.display()))?;
        let frames = (0..scene.frame_count())
            .map(|k| (frame_name(k), k))
            .collect();
        Ok(SceneWall {
            scene,
            frames,
            mesh: RefCell::new(None),
        })
    }
}

impl WallTruth for SceneWall {
    fn ray_hit(
        &self,
        image: &str,
        origin: &Vector3<f64>,
        dir: &Vector3<f64>,
    ) -> Option<(f64, Vector3<f64>)> {
        let k = *self.frames.get(image)?;
        if !self.scene.tube.is_deforming() {
            // One shared wall: borrowed, not rebuilt.
            let hit = self.scene.mesh_at(0.0).intersect(origin, dir, 1e-9)?;
            return Some((hit.t, hit.face_normal));
        }
        let mut cached = self.mesh.borrow_mut();
        if cached.as_ref().is_none_or(|(f, _)| *f != k) {
            let mesh = self.scene.mesh_at(self.scene.frame_time(k)).into_owned();
            *cached = Some((k, mesh));
        }
        let (_, mesh) = cached.as_ref()?;
        mesh.intersect(origin, dir, 1e-9)
            .map(|hit| (hit.t, hit.face_normal))
    }
}
