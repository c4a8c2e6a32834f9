//! `endosfm db`: inspect COLMAP databases.

use std::path::PathBuf;

use endosfm_colmap::{Database, RigFrameState};

use crate::GlobalArgs;

#[derive(Debug, clap::Args)]
#[command(
    after_help = "Examples:\n  endosfm db info run1/database.db\n  endosfm db info run1/database.db --cameras 50\n  endosfm db info colmap_38_project/database.db"
)]
pub struct Args {
    #[command(subcommand)]
    pub command: DbCommand,
}

#[derive(Debug, clap::Subcommand)]
pub enum DbCommand {
    /// Schema version, counts, cameras, keypoint/descriptor formats, match and inlier statistics.
    Info(InfoArgs),
}

#[derive(Debug, clap::Args)]
pub struct InfoArgs {
    /// A COLMAP database (COLMAP 3.x or 4.x); opened read-only.
    pub database: PathBuf,
    /// List at most this many cameras.
    #[arg(long, value_name = "N", default_value_t = 10)]
    pub cameras: usize,
}

pub fn run(args: Args, _global: &GlobalArgs) -> anyhow::Result<()> {
    match args.command {
        DbCommand::Info(a) => info(a),
    }
}

fn info(args: InfoArgs) -> anyhow::Result<()> {
    let db = Database::open_read_only(&args.database)?;
    let s = db.stats()?;
    println!("database: {}", args.database.display());
    println!("schema: {}", db.schema());
    let models: Vec<String> = s
        .camera_models
        .iter()
        .map(|(m, n)| format!("{m}: {n}"))
        .collect();
    println!("cameras: {} ({})", s.num_cameras, models.join(", "));
    for c in db.cameras()?.iter().take(args.cameras) {
        println!(
            "  camera {}: {} {}x{} params [{}]{}",
            c.camera_id,
            c.camera.model.name(),
            c.camera.width,
            c.camera.height,
            c.camera.params_string(),
            if c.has_prior_focal_length {
                " (prior focal length)"
            } else {
                ""
            }
        );
    }
    if s.num_cameras as usize > args.cameras {
        println!("  ... {} more", s.num_cameras as usize - args.cameras);
    }
    println!("images: {}", s.num_images);
    match (s.num_rigs, s.num_frames) {
        (Some(r), Some(f)) => {
            let state = match s.rig_frame_state {
                RigFrameState::Empty => {
                    "none (COLMAP creates one rig per camera, one frame per image)"
                }
                RigFrameState::CompleteTrivial => {
                    "complete, one rig per camera and one frame per image"
                }
                RigFrameState::Complete => "complete, multi-sensor rigs",
                RigFrameState::Partial => {
                    "PARTIAL: some images have no frame (COLMAP's mapper will fail)"
                }
                RigFrameState::Absent => "absent",
            };
            println!("rigs: {r}, frames: {f} ({state})");
        }
        _ => println!("rigs/frames: no tables (COLMAP 3.x layout)"),
    }
    if let Some(p) = s.num_pose_priors {
        println!("pose priors: {p}");
    }
    let k = &s.keypoints;
    let widths: Vec<String> = s
        .keypoint_widths
        .iter()
        .map(|(w, n)| format!("{w} cols: {n} images"))
        .collect();
    println!(
        "keypoints: {} in {} images (per image min {}, mean {:.1}, max {}); {}",
        k.total,
        k.count,
        k.min,
        k.mean(),
        k.max,
        if widths.is_empty() {
            "none".into()
        } else {
            widths.join(", ")
        }
    );
    if s.refined_images > 0 {
        println!(
            "keypoints refined (endosfm refine): {} images; their detections are kept in {}",
            s.refined_images,
            endosfm_colmap::DETECTED_KEYPOINTS_TABLE
        );
    }
    let d = &s.descriptors;
    let formats: Vec<String> = s
        .descriptor_formats
        .iter()
        .map(|((t, cols), n)| {
            let float = matches!(
                t,
                endosfm_colmap::DescriptorType::AlikedN16Rot
                    | endosfm_colmap::DescriptorType::AlikedN32
            );
            let width = if float && cols % 4 == 0 {
                format!("{} x float32", cols / 4)
            } else {
                format!("{cols} bytes")
            };
            format!("{} {width}: {n} images", t.name())
        })
        .collect();
    println!(
        "descriptors: {} in {} images; {}",
        d.total,
        d.count,
        if formats.is_empty() {
            "none".into()
        } else {
            formats.join(", ")
        }
    );
    let m = &s.matches;
    println!(
        "matches: {} pairs, {} matches (per pair min {}, mean {:.1}, max {})",
        m.count,
        m.total,
        m.min,
        m.mean(),
        m.max
    );
    let g = &s.inliers;
    let configs: Vec<String> = s
        .two_view_configs
        .iter()
        .map(|(c, n)| format!("{}: {n}", c.name()))
        .collect();
    println!(
        "two-view geometries: {} pairs, {} inliers (per pair min {}, mean {:.1}, max {}); {}",
        g.count,
        g.total,
        g.min,
        g.mean(),
        g.max,
        if configs.is_empty() {
            "none".into()
        } else {
            configs.join(", ")
        }
    );
    if m.total > 0 {
        println!(
            "inlier ratio: {:.3} (inliers / raw matches over all pairs)",
            g.total as f64 / m.total as f64
        );
    }
    Ok(())
}
