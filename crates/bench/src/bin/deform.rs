//! Deformation-aware refinement of a finished model, for tuning and benchmarks (issue #23).
//!
//! `deform MODEL_DIR FRAMES_CSV OUT_DIR [--mode auto|on|off] [--set KEY=VALUE ...]` reads a COLMAP
//! model, takes every image's time from a `frames.csv` of `endosfm reconstruct` (its `index` and
//! `timestamp_s` columns; image names carry the frame index), refines it with
//! `endosfm_sfm::deformation::refine_with_deformation`, writes the model to OUT_DIR and prints
//! the fit as JSON. KEY: knot (s), nodes (spacing in median depths), max-nodes, rigidity,
//! temporal, spatial, huber (px), iters, gain.

use endosfm_colmap::Reconstruction;
use endosfm_sfm::deformation::{refine_with_deformation, DeformationOptions};
use std::collections::BTreeMap;
use std::time::Instant;

fn frame_index(name: &str) -> Option<u64> {
    let digits: String = name
        .rsplit(|c: char| !c.is_ascii_digit())
        .find(|s| !s.is_empty())?
        .to_string();
    digits.parse().ok()
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    if args.len() < 3 {
        eprintln!("usage: deform MODEL_DIR FRAMES_CSV OUT_DIR [--mode M] [--set KEY=VALUE ...]");
        std::process::exit(2);
    }
    let mut opts = DeformationOptions::default();
    let mut init_gt: Option<String> = None;
    let mut i = 3;
    while i < args.len() {
        match args[i].as_str() {
            "--mode" => opts.mode = args[i + 1].parse()?,
            // Start from the true poses (gt/poses.csv of a rendered scene, Sim3-aligned to the
            // model): tells a poor basin from an unidentifiable model.
            "--init-gt" => init_gt = Some(args[i + 1].clone()),
            "--set" => {
                let (k, v) = args[i + 1].split_once('=').ok_or("--set KEY=VALUE")?;
                let x: f64 = v.parse()?;
                match k {
                    "knot" => opts.knot_spacing_s = x,
                    "nodes" => opts.node_spacing_depths = x,
                    "max-nodes" => opts.max_nodes = x as usize,
                    "rigidity" => opts.rigidity_weight = x,
                    "temporal" => opts.temporal_weight = x,
                    "spatial" => opts.spatial_weight = x,
                    "camera" => opts.camera_smoothness_weight = x,
                    "huber" => opts.huber_px = x,
                    "iters" => opts.max_iterations = x as usize,
                    "gain" => opts.min_held_out_gain = x,
                    _ => return Err(format!("unknown key {k}").into()),
                }
            }
            a => return Err(format!("unknown argument {a}").into()),
        }
        i += 2;
    }
    let mut rec = Reconstruction::read(&args[0])?;
    let csv = std::fs::read_to_string(&args[1])?;
    let mut by_index = BTreeMap::new();
    for line in csv.lines().skip(1) {
        let mut f = line.split(',');
        if let (Some(a), Some(b)) = (f.next(), f.next()) {
            by_index.insert(a.parse::<u64>()?, b.parse::<f64>()?);
        }
    }
    let mut times = BTreeMap::new();
    for (id, im) in rec.images() {
        if let Some(t) = frame_index(&im.name).and_then(|k| by_index.get(&k)) {
            times.insert(*id, *t);
        }
    }
    if let Some(path) = &init_gt {
        init_from_truth(&mut rec, path)?;
    }
    let t0 = Instant::now();
    let mut fit = refine_with_deformation(&mut rec, &times, &opts)?;
    let secs = t0.elapsed().as_secs_f64();
    let field = fit.field.take();
    rec.write_binary(&args[2])?;
    if let Some(f) = field {
        std::fs::write(
            std::path::Path::new(&args[2]).join("deformation.json"),
            serde_json::to_string(&f)?,
        )?;
    }
    fit.times.clear();
    println!(
        "{}",
        serde_json::json!({"seconds": secs, "fit": fit, "options": opts})
    );
    Ok(())
}

fn init_from_truth(rec: &mut Reconstruction, path: &str) -> Result<(), Box<dyn std::error::Error>> {
    use endosfm_geometry::{Rigid3, Sim3};
    use nalgebra::{Quaternion, UnitQuaternion, Vector3};
    let mut truth = BTreeMap::new();
    for line in std::fs::read_to_string(path)?.lines() {
        if line.starts_with('#') {
            continue;
        }
        let f: Vec<&str> = line.split(',').collect();
        let v: Vec<f64> = f[3..10]
            .iter()
            .map(|x| x.parse())
            .collect::<Result<_, _>>()?;
        let q = UnitQuaternion::from_quaternion(Quaternion::new(v[0], v[1], v[2], v[3]));
        truth.insert(
            f[1].to_string(),
            Rigid3::new(q, Vector3::new(v[4], v[5], v[6])),
        );
    }
    let ids = rec.registered_image_ids();
    let (mut src, mut dst) = (Vec::new(), Vec::new());
    for id in &ids {
        let im = &rec.images()[id];
        let t = truth.get(&im.name).ok_or("image without truth")?;
        src.push(t.center());
        dst.push(im.cam_from_world.expect("registered").center());
    }
    let s = Sim3::umeyama(&src, &dst, true).ok_or("no alignment")?;
    for id in ids {
        let name = rec.images()[&id].name.clone();
        *rec.image_pose_mut(id).expect("image") = Some(s.transform_pose(&truth[&name]));
    }
    Ok(())
}
