//! `endosfm localise`: poses for the database's images that no model registers (frames between
//! keyframes, or frames the mapper could not register), added to the mapper's models, and the
//! per-frame result in frames.csv and localise.json.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use endosfm_colmap::{Database, Reconstruction};
use endosfm_controllers::mapper_input::mapper_input;
use endosfm_sfm::input::MapperInput;
use endosfm_sfm::localise::{
    apply, localise_all, refine_jointly, registered_images, JointOptions, JointReport,
    LocaliseOptions, Outcome,
};

use crate::commands::UsageError;
use crate::lock::{Access, Lock};
use crate::GlobalArgs;

#[derive(Debug, clap::Args)]
#[command(
    after_help = "Examples:\n  endosfm localise run1/database.db --sparse run1\n  \
endosfm localise run1/database.db --sparse run1/sparse --min-inliers 50 --max-error 3\n  \
endosfm localise run1/database.db --sparse run1 --bundle-adjust\n\n\
Every image of the database that no model under DIR registers is localised against the model it\n\
shares most 2D-3D correspondences with (its verified pairs with registered images), by P3P\n\
LO-RANSAC and a motion-only refinement, and added to that model (points unchanged, tracks grow;\n\
with --bundle-adjust new points are made through the localised frames' matches and the model's\n\
images and points are then refined together and filtered).\n\
The models and their points.ply are rewritten in place (atomically). frames.csv (default: beside\n\
the database, when it exists) gets the columns status (keyframe, localised, dropped-by-selection,\n\
unregistered), segment, inliers, reproj_error_px and status_reason; localise.json beside it has the\n\
counts and the totals per reason."
)]
pub struct Args {
    /// COLMAP database with keypoints and verified two-view geometries (the one `map` read).
    #[arg(value_name = "DB")]
    pub database: PathBuf,
    /// The models: `map`'s output folder (with sparse/0, sparse/1, ...) or that sparse/ folder.
    #[arg(long, value_name = "DIR")]
    pub sparse: PathBuf,
    /// Minimum 2D-3D correspondences, RANSAC inliers and final inliers of an accepted pose.
    #[arg(long, value_name = "N", default_value_t = 30)]
    pub min_inliers: usize,
    /// Final inlier threshold (pixels): correspondences that reproject within it under the
    /// refined pose count as inliers and join their points' tracks.
    #[arg(long, value_name = "PX", default_value_t = 4.0)]
    pub max_error: f64,
    /// RANSAC inlier threshold (pixels), as the mapper's absolute-pose threshold.
    #[arg(long, value_name = "PX", default_value_t = 12.0)]
    pub ransac_max_error: f64,
    /// Pairs with fewer verified matches are not used (as `map`'s default).
    #[arg(long, value_name = "N", default_value_t = 15)]
    pub min_num_matches: usize,
    /// frames.csv to update (default: frames.csv beside the database, if it exists).
    #[arg(long, value_name = "FILE")]
    pub frames_csv: Option<PathBuf>,
    /// Then refine each model that gained frames: the localised frames' free keypoints followed
    /// through their verified matches into new points (or onto a matched point), one bundle
    /// adjustment of keyframes, localised frames and points together (intrinsics constant), the
    /// mapper's filter of observations over 4 px and of narrow points, and a second adjustment
    /// when the filter removed more than 1 %. Without it the points stay as the mapper left them.
    #[arg(long)]
    pub bundle_adjust: bool,
    /// With --bundle-adjust: Levenberg-Marquardt iterations of each adjustment (the mapper's
    /// global maximum).
    #[arg(long, value_name = "N", default_value_t = JointOptions::default().max_iterations)]
    pub ba_max_iterations: usize,
}

/// What [`prepare`] resolved.
#[derive(Debug, Clone)]
pub struct Plan {
    /// The folder holding the numbered models.
    pub sparse: PathBuf,
    /// The folder that is locked (the run folder around sparse/).
    pub out: PathBuf,
    /// frames.csv to update, if any.
    pub frames_csv: Option<PathBuf>,
    /// Where localise.json goes.
    pub json: PathBuf,
    pub options: LocaliseOptions,
}

/// Checks the options alone (no file is read): `reconstruct` calls it before any stage runs,
/// when the database and models do not exist yet.
pub fn check(args: &Args) -> anyhow::Result<()> {
    if args.min_inliers < 4 {
        return Err(UsageError(format!(
            "--min-inliers {} must be at least 4 (P3P needs 3 points and one to check)",
            args.min_inliers
        ))
        .into());
    }
    for (flag, v) in [
        ("--max-error", args.max_error),
        ("--ransac-max-error", args.ransac_max_error),
    ] {
        if !(v.is_finite() && v > 0.0) {
            return Err(UsageError(format!("{flag} {v} must be a positive number")).into());
        }
    }
    if args.ba_max_iterations == 0 {
        return Err(UsageError("--ba-max-iterations 0: at least one iteration".into()).into());
    }
    Ok(())
}

/// Checks the arguments and the files they name before any work.
pub fn prepare(args: &Args, global: &GlobalArgs) -> anyhow::Result<Plan> {
    check(args)?;
    if !args.database.is_file() {
        anyhow::bail!("database {} does not exist", args.database.display());
    }
    if !args.sparse.is_dir() {
        anyhow::bail!("--sparse {}: not a folder", args.sparse.display());
    }
    let sparse = if args.sparse.join("sparse").is_dir() {
        args.sparse.join("sparse")
    } else {
        args.sparse.clone()
    };
    let out = sparse
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .map_or_else(|| PathBuf::from("."), Path::to_path_buf);
    let beside_db = args
        .database
        .parent()
        .map_or_else(|| PathBuf::from("."), Path::to_path_buf);
    let frames_csv = match &args.frames_csv {
        Some(p) if !p.is_file() => anyhow::bail!("--frames-csv {}: no such file", p.display()),
        Some(p) => Some(p.clone()),
        None => Some(beside_db.join("frames.csv")).filter(|p| p.is_file()),
    };
    let json = frames_csv
        .as_ref()
        .and_then(|p| p.parent())
        .map_or(beside_db.clone(), Path::to_path_buf)
        .join("localise.json");
    Ok(Plan {
        sparse,
        out,
        frames_csv,
        json,
        options: LocaliseOptions {
            min_inliers: args.min_inliers,
            max_error_px: args.max_error,
            ransac_max_error_px: args.ransac_max_error,
            seed: global.seed,
            ..Default::default()
        },
    })
}

pub fn run(args: Args, global: &GlobalArgs) -> anyhow::Result<()> {
    let plan = prepare(&args, global)?;
    let _out = Lock::folder(&plan.out)?;
    let _db = Lock::database(&args.database, Access::Shared)?;
    execute(&args, &plan)
}

/// The numbered model folders under `sparse`, in numeric order, read.
fn read_models(sparse: &Path) -> anyhow::Result<Vec<(usize, PathBuf, Reconstruction)>> {
    let mut dirs = Vec::new();
    for entry in
        std::fs::read_dir(sparse).with_context(|| format!("listing {}", sparse.display()))?
    {
        let entry = entry?;
        let Some(n) = entry
            .file_name()
            .to_str()
            .and_then(|s| s.parse::<usize>().ok())
        else {
            continue;
        };
        if entry.path().join("images.bin").is_file() {
            dirs.push((n, entry.path()));
        }
    }
    dirs.sort();
    if dirs.is_empty() {
        anyhow::bail!(
            "{}: no model (no numbered folder with images.bin; run 'endosfm map' first)",
            sparse.display()
        );
    }
    dirs.into_iter()
        .map(|(n, dir)| {
            let rec = Reconstruction::read_binary(&dir)
                .with_context(|| format!("reading model {}", dir.display()))?;
            Ok((n, dir, rec))
        })
        .collect()
}

/// Per-frame result for frames.csv.
#[derive(Debug, Clone, PartialEq)]
struct FrameStatus {
    status: &'static str,
    segment: Option<usize>,
    inliers: Option<usize>,
    error_px: Option<f64>,
    reason: String,
}

/// Summary of a previous run, to recognise the frames it localised when nothing changed since.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
struct ModelFingerprint {
    segment: usize,
    registered: usize,
    points: usize,
    observations: usize,
}

fn fingerprint(models: &[(usize, PathBuf, Reconstruction)]) -> Vec<ModelFingerprint> {
    models
        .iter()
        .map(|(n, _, rec)| ModelFingerprint {
            segment: *n,
            registered: rec.num_registered_images(),
            points: rec.points3d().len(),
            observations: rec.num_observations(),
        })
        .collect()
}

/// The frames an earlier localise run added, when the models are still exactly what it wrote
/// (otherwise `map` ran since, and every registered image is the mapper's).
fn previously_localised(
    json: &Path,
    models: &[(usize, PathBuf, Reconstruction)],
) -> BTreeMap<String, (usize, usize, f64)> {
    let Ok(text) = std::fs::read_to_string(json) else {
        return BTreeMap::new();
    };
    let Ok(v) = serde_json::from_str::<serde_json::Value>(&text) else {
        return BTreeMap::new();
    };
    let written: Option<Vec<ModelFingerprint>> =
        serde_json::from_value(v["models_after"].clone()).ok();
    if written.as_deref() != Some(&fingerprint(models)[..]) {
        return BTreeMap::new();
    }
    let mut map = BTreeMap::new();
    for f in v["localised_frames"].as_array().into_iter().flatten() {
        if let (Some(name), Some(seg), Some(inl), Some(err)) = (
            f["name"].as_str(),
            f["segment"].as_u64(),
            f["inliers"].as_u64(),
            f["reproj_error_px"].as_f64(),
        ) {
            map.insert(name.to_string(), (seg as usize, inl as usize, err));
        }
    }
    map
}

/// Localises with the plan of [`prepare`]; the caller holds the locks.
pub fn execute(args: &Args, plan: &Plan) -> anyhow::Result<()> {
    let t0 = Instant::now();
    crate::commands::map::recover_interrupted_swap(&plan.sparse)?;
    let mut models = read_models(&plan.sparse)?;
    let db = Database::open_read_only(&args.database)
        .with_context(|| format!("opening database {}", args.database.display()))?;
    let input = mapper_input(&db, args.min_num_matches)
        .with_context(|| format!("loading {}", args.database.display()))?;
    // Models and database must belong together: same ids, same names.
    for (_, dir, rec) in &models {
        for (&id, im) in rec.images() {
            match input.images.get(&id) {
                Some(d)
                    if d.name == im.name
                        && d.camera_id == im.camera_id
                        && d.keypoints.len() == im.points2d.len() => {}
                Some(d) if d.name == im.name && d.camera_id == im.camera_id => anyhow::bail!(
                    "model {}: image {id} ('{}') has {} 2D points but {} keypoints in the database {}: the models were not made from this database",
                    dir.display(), im.name, im.points2d.len(), d.keypoints.len(), args.database.display()
                ),
                Some(d) => anyhow::bail!(
                    "model {}: image {id} is '{}' (camera {}) but the database {} has '{}' (camera {}) under that id: the models were not made from this database",
                    dir.display(), im.name, im.camera_id, args.database.display(), d.name, d.camera_id
                ),
                None => anyhow::bail!(
                    "model {}: image {id} ('{}') is not in the database {}: the models were not made from this database",
                    dir.display(), im.name, args.database.display()
                ),
            }
        }
    }
    // frames.csv is read and matched to the images before any work.
    let csv = match &plan.frames_csv {
        Some(p) => Some(FramesCsv::read(p, &input)?),
        None => None,
    };
    let previous = previously_localised(&plan.json, &models);

    let recs: Vec<Reconstruction> = models.iter().map(|m| m.2.clone()).collect();
    let registered = registered_images(&recs);
    let tl = Instant::now();
    let outcomes = localise_all(&input, &recs, &plan.options);
    let localise_s = tl.elapsed().as_secs_f64();
    let mut recs = recs;
    let added = apply(&mut recs, &input, &outcomes).context("adding the localised images")?;
    let num_localised: usize = added.iter().sum();
    let joint = if args.bundle_adjust {
        let joint = JointOptions {
            max_iterations: args.ba_max_iterations,
            ..JointOptions::default()
        };
        refine_models(&mut recs, &added, &input, &outcomes, &joint)?
    } else {
        Vec::new()
    };

    let tw = Instant::now();
    if num_localised > 0 {
        write_models(&plan.sparse, &models, &recs, &added)?;
    }
    for (m, rec) in models.iter_mut().zip(recs) {
        m.2 = rec;
    }
    let write_s = tw.elapsed().as_secs_f64();

    // Per image: its status.
    let seg_of = |m: usize| models[m].0;
    let mut status: BTreeMap<u32, FrameStatus> = BTreeMap::new();
    for (&id, &m) in &registered {
        let im = &input.images[&id];
        let rec = &models[m].2;
        let (inl, err) = image_stats(rec, id);
        let st = match previous.get(&im.name) {
            Some(&(seg, inliers, e)) if seg == seg_of(m) => FrameStatus {
                status: "localised",
                segment: Some(seg),
                inliers: Some(inliers),
                error_px: Some(e),
                reason: String::new(),
            },
            _ => FrameStatus {
                status: "keyframe",
                segment: Some(seg_of(m)),
                inliers: Some(inl),
                error_px: err,
                reason: String::new(),
            },
        };
        status.insert(id, st);
    }
    let mut reasons: BTreeMap<&'static str, usize> = BTreeMap::new();
    for o in &outcomes {
        let st = match &o.result {
            Ok(loc) => FrameStatus {
                status: "localised",
                segment: o.model.map(seg_of),
                inliers: Some(loc.observations.len()),
                error_px: Some(loc.mean_error_px),
                reason: String::new(),
            },
            Err(f) => {
                *reasons.entry(f.kind()).or_default() += 1;
                FrameStatus {
                    status: "unregistered",
                    segment: o.model.map(seg_of),
                    inliers: Some(o.num_inliers()),
                    error_px: None,
                    reason: f.to_string(),
                }
            }
        };
        status.insert(o.image_id, st);
    }
    let earlier = status.values().filter(|s| s.status == "localised").count() - num_localised;
    let keyframes = registered.len() - earlier;

    let mut dropped = None;
    if let (Some(csv), Some(path)) = (&csv, &plan.frames_csv) {
        dropped = Some(csv.write(path, &status)?);
    }
    write_json(
        args,
        plan,
        &input,
        &models,
        &outcomes,
        &status,
        JsonCounts {
            keyframes,
            localised: num_localised,
            earlier,
            dropped,
            reasons: &reasons,
            localise_s,
            joint: &joint,
            write_s,
            total_s: t0.elapsed().as_secs_f64(),
        },
    )?;
    let candidates = outcomes.len();
    println!(
        "localised {num_localised} of {candidates} frames ({keyframes} keyframes mapped), {:.2} s",
        t0.elapsed().as_secs_f64()
    );
    for (kind, n) in &reasons {
        tracing::info!("not localised: {n} x {kind}");
    }
    Ok(())
}

/// The joint refinement of every model that gained localised frames; (model index, report).
fn refine_models(
    recs: &mut [Reconstruction],
    added: &[usize],
    input: &MapperInput,
    outcomes: &[Outcome],
    options: &JointOptions,
) -> anyhow::Result<Vec<(usize, JointReport)>> {
    let mut reports = Vec::new();
    for (m, (rec, &a)) in recs.iter_mut().zip(added).enumerate() {
        if a == 0 {
            continue;
        }
        let localised: Vec<u32> = outcomes
            .iter()
            .filter(|o| o.model == Some(m) && o.result.is_ok())
            .map(|o| o.image_id)
            .collect();
        let report = refine_jointly(rec, input, &localised, options)
            .with_context(|| format!("bundle adjustment of model {m} with its localised frames"))?;
        tracing::info!(
            "model {m}: {} new points ({} observations) and {} observations added through the localised frames; joint bundle adjustment of {} images, {} observations: {:.3} -> {:.3} px, {} observations and {} points filtered, {:.2} s",
            report.extension.new_points,
            report.extension.new_point_observations,
            report.extension.continued_observations,
            report.images,
            report.observations,
            report.initial_rms_px,
            report.final_rms_px,
            report.removed_observations,
            report.removed_points,
            report.seconds
        );
        reports.push((m, report));
    }
    Ok(reports)
}

/// Observations of a registered image and their mean reprojection error.
fn image_stats(rec: &Reconstruction, id: u32) -> (usize, Option<f64>) {
    let Some(im) = rec.image(id) else {
        return (0, None);
    };
    let errs: Vec<f64> = im
        .points2d
        .iter()
        .enumerate()
        .filter_map(|(k, p)| {
            let el = endosfm_colmap::TrackElement {
                image_id: id,
                point2d_idx: k as u32,
            };
            rec.reprojection_error(p.point3d_id?, &el)
        })
        .collect();
    let mean = (!errs.is_empty()).then(|| errs.iter().sum::<f64>() / errs.len() as f64);
    (errs.len(), mean)
}

/// Rewrites the changed models: the whole model set is copied to a staging folder (every file,
/// so that nothing beside the models is lost), the changed models are written over their copies
/// (points.ply only where there was one), and the set is swapped in as `map` does.
fn write_models(
    sparse: &Path,
    models: &[(usize, PathBuf, Reconstruction)],
    recs: &[Reconstruction],
    added: &[usize],
) -> anyhow::Result<()> {
    crate::commands::map::replace_model_set(sparse, |staging| {
        copy_tree(sparse, staging)?;
        for (((n, dir, _), rec), &a) in models.iter().zip(recs).zip(added) {
            if a == 0 {
                continue;
            }
            let target = staging.join(n.to_string());
            if dir.join("points.ply").is_file() {
                crate::commands::map::write_model(&target, rec)?;
            } else {
                rec.write_binary(&target)
                    .with_context(|| format!("writing {}", target.display()))?;
            }
        }
        Ok(())
    })
}

fn copy_tree(from: &Path, to: &Path) -> anyhow::Result<()> {
    std::fs::create_dir_all(to).with_context(|| format!("creating {}", to.display()))?;
    for entry in std::fs::read_dir(from).with_context(|| format!("listing {}", from.display()))? {
        let entry = entry?;
        let (src, dst) = (entry.path(), to.join(entry.file_name()));
        let ty = entry.file_type()?;
        if ty.is_dir() {
            copy_tree(&src, &dst)?;
        } else if ty.is_file() {
            std::fs::copy(&src, &dst)
                .with_context(|| format!("copying {} to {}", src.display(), dst.display()))?;
        }
    }
    Ok(())
}

struct JsonCounts<'a> {
    keyframes: usize,
    localised: usize,
    earlier: usize,
    dropped: Option<usize>,
    reasons: &'a BTreeMap<&'static str, usize>,
    localise_s: f64,
    /// Per refined model: its segment number and what the joint refinement did.
    joint: &'a [(usize, JointReport)],
    write_s: f64,
    total_s: f64,
}

fn write_json(
    args: &Args,
    plan: &Plan,
    input: &MapperInput,
    models: &[(usize, PathBuf, Reconstruction)],
    outcomes: &[Outcome],
    status: &BTreeMap<u32, FrameStatus>,
    c: JsonCounts<'_>,
) -> anyhow::Result<()> {
    let localised_frames: Vec<serde_json::Value> = status
        .iter()
        .filter(|(_, s)| s.status == "localised")
        .map(|(id, s)| {
            serde_json::json!({
                "name": input.images[id].name,
                "segment": s.segment,
                "inliers": s.inliers,
                "reproj_error_px": s.error_px,
            })
        })
        .collect();
    let unregistered: Vec<serde_json::Value> = status
        .iter()
        .filter(|(_, s)| s.status == "unregistered")
        .map(|(id, s)| serde_json::json!({"name": input.images[id].name, "reason": s.reason}))
        .collect();
    let per_segment: Vec<serde_json::Value> = models
        .iter()
        .map(|(n, _, rec)| {
            let localised = outcomes
                .iter()
                .filter(|o| o.result.is_ok() && o.model.map(|m| models[m].0) == Some(*n))
                .count();
            serde_json::json!({
                "segment": n,
                "localised": localised,
                "registered_images": rec.num_registered_images(),
                "mean_track_length": rec.mean_track_length(),
            })
        })
        .collect();
    let json = serde_json::json!({
        "database": args.database.display().to_string(),
        "sparse": plan.sparse.display().to_string(),
        "frames_csv": plan.frames_csv.as_ref().map(|p| p.display().to_string()),
        "num_images": input.images.len(),
        "num_keyframes": c.keyframes,
        "num_candidates": outcomes.len(),
        "num_localised": c.localised,
        "num_localised_earlier": c.earlier,
        "num_unregistered": outcomes.len() - c.localised,
        "num_dropped_by_selection": c.dropped,
        "unregistered_by_reason": c.reasons,
        "segments": per_segment,
        "options": plan.options,
        "time_localise_s": c.localise_s,
        "bundle_adjustment": c.joint.iter().map(|(m, r)| serde_json::json!({"segment": models[*m].0, "report": r})).collect::<Vec<_>>(),
        "time_per_candidate_s": if outcomes.is_empty() { 0.0 } else { c.localise_s / outcomes.len() as f64 },
        "time_write_s": c.write_s,
        "time_total_s": c.total_s,
        "models_after": fingerprint(models),
        "localised_frames": localised_frames,
        "unregistered_frames": unregistered,
    });
    crate::commands::write_atomically(
        &plan.json,
        (serde_json::to_string_pretty(&json)? + "\n").as_bytes(),
    )
}

/// The columns localise writes, in order, after the existing ones.
const COLUMNS: [&str; 5] = [
    "status",
    "segment",
    "inliers",
    "reproj_error_px",
    "status_reason",
];

/// frames.csv as read: header, rows, and which image each row is.
struct FramesCsv {
    header: Vec<String>,
    rows: Vec<Vec<String>>,
    /// Per row: the database image id (kept rows), None for dropped rows.
    images: Vec<Option<u32>>,
    /// Per row: kept by the frame selection.
    kept: Vec<bool>,
}

impl FramesCsv {
    /// Reads the file and matches its kept rows to the database's images: by the video frame
    /// names (`frame_NNNNNN.png` carries the decoded index) or, for image folders, in order (the
    /// extractor inserts kept frames in decode order).
    fn read(path: &Path, input: &MapperInput) -> anyhow::Result<Self> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("reading frames.csv {}", path.display()))?;
        let mut lines = text.lines();
        let header: Vec<String> = lines
            .next()
            .unwrap_or_default()
            .split(',')
            .map(|s| s.trim().to_string())
            .collect();
        let col = |name: &str| header.iter().position(|h| h == name);
        let Some(i_index) = col("index") else {
            anyhow::bail!("{}: the header has no 'index' column", path.display());
        };
        let (i_kept, i_reason) = (col("kept"), col("reason"));
        let mut rows = Vec::new();
        let mut indices = Vec::new();
        let mut kept = Vec::new();
        for (k, line) in lines.enumerate() {
            if line.trim().is_empty() {
                continue;
            }
            let f: Vec<String> = line.split(',').map(str::to_string).collect();
            let index = f
                .get(i_index)
                .and_then(|s| s.trim().parse::<u64>().ok())
                .with_context(|| {
                    format!(
                        "{}: line {}: no frame index in '{line}'",
                        path.display(),
                        k + 2
                    )
                })?;
            let is_kept = match (i_kept, i_reason) {
                (Some(i), _) => f.get(i).is_some_and(|s| s.trim() == "1"),
                (None, Some(i)) => f.get(i).is_some_and(|s| s.trim() == "kept"),
                (None, None) => true,
            };
            rows.push(f);
            indices.push(index);
            kept.push(is_kept);
        }
        let by_name: BTreeMap<&str, u32> = input
            .images
            .iter()
            .map(|(&id, im)| (im.name.as_str(), id))
            .collect();
        let kept_rows: Vec<usize> = (0..rows.len()).filter(|&r| kept[r]).collect();
        let named: Option<Vec<u32>> = kept_rows
            .iter()
            .map(|&r| {
                by_name
                    .get(format!("frame_{:06}.png", indices[r]).as_str())
                    .copied()
            })
            .collect();
        let ids: Vec<u32> = match named {
            Some(ids) => ids,
            None if kept_rows.len() == input.images.len() => {
                input.images.keys().copied().collect()
            }
            None => anyhow::bail!(
                "{}: {} kept frames, the database has {} images and not all kept frames' names (frame_NNNNNN.png) are in it: frames.csv does not belong to this database",
                path.display(),
                kept_rows.len(),
                input.images.len()
            ),
        };
        let mut images = vec![None; rows.len()];
        for (&r, id) in kept_rows.iter().zip(ids) {
            images[r] = Some(id);
        }
        Ok(FramesCsv {
            header,
            rows,
            images,
            kept,
        })
    }

    /// Writes the file with the status columns added or updated (atomically); returns the number
    /// of rows dropped by the selection.
    fn write(&self, path: &Path, status: &BTreeMap<u32, FrameStatus>) -> anyhow::Result<usize> {
        let mut header = self.header.clone();
        let cols: Vec<usize> = COLUMNS
            .iter()
            .map(|&c| match header.iter().position(|h| h == c) {
                Some(i) => i,
                None => {
                    header.push(c.to_string());
                    header.len() - 1
                }
            })
            .collect();
        let mut out = header.join(",");
        out.push('\n');
        let mut dropped = 0;
        let reason_col = self.header.iter().position(|h| h == "reason");
        for (r, row) in self.rows.iter().enumerate() {
            let mut row = row.clone();
            row.resize(header.len(), String::new());
            let st = match self.images[r].and_then(|id| status.get(&id)) {
                Some(s) => s.clone(),
                None if !self.kept[r] => {
                    dropped += 1;
                    FrameStatus {
                        status: "dropped-by-selection",
                        segment: None,
                        inliers: None,
                        error_px: None,
                        reason: reason_col
                            .and_then(|i| row.get(i).cloned())
                            .unwrap_or_default(),
                    }
                }
                None => FrameStatus {
                    status: "unregistered",
                    segment: None,
                    inliers: None,
                    error_px: None,
                    reason: "not in the database".into(),
                },
            };
            let values = [
                st.status.to_string(),
                st.segment.map(|s| s.to_string()).unwrap_or_default(),
                st.inliers.map(|s| s.to_string()).unwrap_or_default(),
                st.error_px.map(|e| format!("{e:.3}")).unwrap_or_default(),
                // The file has no quoting: keep reasons free of separators.
                st.reason.replace(',', ";"),
            ];
            for (&c, v) in cols.iter().zip(values) {
                row[c] = v;
            }
            out.push_str(&row.join(","));
            out.push('\n');
        }
        crate::commands::write_atomically(path, out.as_bytes())?;
        Ok(dropped)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frames_csv_columns_are_found_by_name_and_added_once() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("frames.csv");
        std::fs::write(
            &p,
            "index,kept,reason,extra\n0,1,kept,a\n1,0,blurred,b\n2,1,kept,c\n",
        )
        .unwrap();
        let mut input = MapperInput::new();
        let cam = endosfm_geometry::Camera::new(
            endosfm_geometry::CameraModelId::Pinhole,
            10,
            10,
            vec![5.0, 5.0, 5.0, 5.0],
        )
        .unwrap();
        input.add_camera(1, cam, true);
        for (id, i) in [(1u32, 0u32), (2, 2)] {
            input
                .add_image(id, &format!("frame_{i:06}.png"), 1, vec![])
                .unwrap();
        }
        let status: BTreeMap<u32, FrameStatus> = [
            (
                1,
                FrameStatus {
                    status: "keyframe",
                    segment: Some(0),
                    inliers: Some(100),
                    error_px: Some(0.5),
                    reason: String::new(),
                },
            ),
            (
                2,
                FrameStatus {
                    status: "unregistered",
                    segment: Some(0),
                    inliers: Some(0),
                    error_px: None,
                    reason: "a, b".into(),
                },
            ),
        ]
        .into();
        for _ in 0..2 {
            let csv = FramesCsv::read(&p, &input).unwrap();
            assert_eq!(csv.write(&p, &status).unwrap(), 1);
        }
        let text = std::fs::read_to_string(&p).unwrap();
        assert_eq!(
            text,
            "index,kept,reason,extra,status,segment,inliers,reproj_error_px,status_reason\n\
             0,1,kept,a,keyframe,0,100,0.500,\n\
             1,0,blurred,b,dropped-by-selection,,,,blurred\n\
             2,1,kept,c,unregistered,0,0,,a; b\n"
        );
    }
}
