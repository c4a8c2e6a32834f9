//! `endosfm ply`: inspect PLY point clouds.

use std::path::PathBuf;

use endosfm_colmap::ply::{cloud_stats, read_ply, render_preview, PlyEncoding};

use crate::GlobalArgs;

#[derive(Debug, clap::Args)]
#[command(
    after_help = "Examples:\n  endosfm ply inspect run1/sparse/0/points.ply --png preview.png\n  endosfm ply inspect mesh.ply --png preview.png --panel 800"
)]
pub struct Args {
    #[command(subcommand)]
    pub command: PlyCommand,
}

#[derive(Debug, clap::Subcommand)]
pub enum PlyCommand {
    /// Vertex count, properties, bounding box, centroid, extent, colours, nearest-neighbour spacing.
    Inspect(InspectArgs),
}

#[derive(Debug, clap::Args)]
pub struct InspectArgs {
    /// The PLY file (binary or ASCII).
    pub file: PathBuf,
    /// Also render three orthographic views (top, front, side) coloured by the points' colours.
    #[arg(long, value_name = "OUT.png")]
    pub png: Option<PathBuf>,
    /// Size in pixels of each of the three preview panels.
    #[arg(long, value_name = "PX", default_value_t = 512)]
    pub panel: u32,
}

pub fn run(args: Args, _global: &GlobalArgs) -> anyhow::Result<()> {
    match args.command {
        PlyCommand::Inspect(a) => inspect(a),
    }
}

fn inspect(args: InspectArgs) -> anyhow::Result<()> {
    let (cloud, info) = read_ply(&args.file)?;
    let s = cloud_stats(&cloud);
    let enc = match info.encoding {
        PlyEncoding::Ascii => "ascii",
        PlyEncoding::BinaryLittleEndian => "binary_little_endian",
        PlyEncoding::BinaryBigEndian => "binary_big_endian",
    };
    println!(
        "file: {} ({enc}, header {} bytes)",
        args.file.display(),
        info.header_len
    );
    for e in &info.elements {
        let (name, count, props) = (&e.name, e.count, &e.properties);
        let p: Vec<String> = props.iter().map(|(n, t)| format!("{t} {n}")).collect();
        println!("element {name}: {count} ({})", p.join(", "));
    }
    for c in &info.comments {
        println!("comment: {c}");
    }
    println!("vertices: {}", s.count);
    let v3 = |v: [f64; 3]| format!("({:.6}, {:.6}, {:.6})", v[0], v[1], v[2]);
    println!(
        "bounding box: min {} max {}",
        v3(s.bbox_min),
        v3(s.bbox_max)
    );
    println!("centroid: {}", v3(s.centroid));
    println!("extent: {}", v3(s.extent));
    match &s.colors {
        Some(c) => println!(
            "colour: mean ({:.1}, {:.1}, {:.1}), std ({:.1}, {:.1}, {:.1}), min ({}, {}, {}), max ({}, {}, {})",
            c.mean[0], c.mean[1], c.mean[2], c.std[0], c.std[1], c.std[2], c.min[0], c.min[1], c.min[2], c.max[0], c.max[1], c.max[2]
        ),
        None => println!("colour: none"),
    }
    println!(
        "normals: {}",
        if cloud.normals.is_some() { "yes" } else { "no" }
    );
    match &s.spacing {
        Some(sp) => println!(
            "nearest-neighbour spacing ({} points): mean {:.6}, median {:.6}, min {:.6}, max {:.6}",
            sp.samples, sp.mean, sp.median, sp.min, sp.max
        ),
        None => println!("nearest-neighbour spacing: fewer than two points"),
    }
    if let Some(png) = &args.png {
        let img = render_preview(&cloud, args.panel);
        img.save(png)
            .map_err(|e| anyhow::anyhow!("{}: {e}", png.display()))?;
        println!(
            "preview: {} ({}x{}: top X-Y, front X-Z, side Y-Z)",
            png.display(),
            img.width(),
            img.height()
        );
    }
    Ok(())
}
