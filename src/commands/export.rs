//! `endosfm export`: convert a COLMAP model (binary or text) to COLMAP binary, COLMAP text or PLY.

use std::path::PathBuf;

use endosfm_colmap::ply::{write_ply, PlyEncoding, PlyPrecision, PlyWriteOptions, PointCloud};
use endosfm_colmap::{ModelFormat, Reconstruction};

use crate::GlobalArgs;

/// Output formats.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Format {
    /// cameras.bin, images.bin, points3D.bin, rigs.bin, frames.bin in the --out directory.
    ColmapBin,
    /// cameras.txt, images.txt, points3D.txt, rigs.txt, frames.txt in the --out directory.
    ColmapTxt,
    /// The 3D points with their colours as a PLY file (COLMAP's layout by default).
    Ply,
}

#[derive(Debug, clap::Args)]
#[command(
    after_help = "Examples:\n  endosfm export run1/sparse/0 --format ply --out points.ply\n  endosfm export run1/sparse/0 --format colmap-txt --out run1/sparse_txt/0\n  endosfm export model_txt --format colmap-bin --out model_bin\n  endosfm export run1/sparse/0 --format ply --ply-ascii --ply-double --out points_ascii.ply"
)]
pub struct Args {
    /// The model directory (cameras/images/points3D as .bin or .txt; binary preferred).
    pub model: PathBuf,
    /// Output format.
    #[arg(long, value_enum)]
    pub format: Format,
    /// Output directory (COLMAP formats, created if missing) or file (PLY).
    #[arg(long, value_name = "PATH")]
    pub out: PathBuf,
    /// PLY: ASCII instead of binary little-endian.
    #[arg(long)]
    pub ply_ascii: bool,
    /// PLY: double x, y, z instead of float.
    #[arg(long)]
    pub ply_double: bool,
}

pub fn run(args: Args, _global: &GlobalArgs) -> anyhow::Result<()> {
    let rec = Reconstruction::read(&args.model)?;
    match args.format {
        Format::ColmapBin => rec.write(&args.out, ModelFormat::Binary)?,
        Format::ColmapTxt => rec.write(&args.out, ModelFormat::Text)?,
        Format::Ply => {
            if let Some(parent) = args.out.parent().filter(|p| !p.as_os_str().is_empty()) {
                std::fs::create_dir_all(parent)
                    .map_err(|e| anyhow::anyhow!("{}: {e}", parent.display()))?;
            }
            let options = PlyWriteOptions {
                encoding: if args.ply_ascii {
                    PlyEncoding::Ascii
                } else {
                    PlyEncoding::BinaryLittleEndian
                },
                precision: if args.ply_double {
                    PlyPrecision::Double
                } else {
                    PlyPrecision::Float
                },
            };
            write_ply(&args.out, &PointCloud::from_reconstruction(&rec), options)?;
        }
    }
    println!(
        "wrote {}: {} cameras, {} registered images, {} points, mean track length {:.2}",
        args.out.display(),
        rec.cameras.len(),
        rec.num_registered_images(),
        rec.points3d().len(),
        rec.mean_track_length()
    );
    Ok(())
}
