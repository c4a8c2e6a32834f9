//! Chunked `reconstruct` of one long video: overlapping frame ranges, each reconstructed by
//! `reconstruct` itself into OUT/chunks/NNN/ (its own resumable stage set), then merged
//! (`commands::merge`) into OUT/database.db, OUT/sparse/N/ and OUT/summary.json, as an unchunked
//! run leaves them.
//!
//! Why chunks: the mapper's global bundle adjustments grow faster than linearly with the frame
//! count, and a chunk is a unit that a cluster can run on its own node (`endosfm batch`). Chunk
//! ranges are in decoded frames ([`crate::commands::extract::Args::start_frame`]), so shared
//! frames have the same names and, extraction being deterministic, the same keypoints in both
//! chunks; the merge aligns on them.

use std::path::{Path, PathBuf};

use anyhow::Context;
use endosfm_sfm::merge::MergeOptions;

use crate::commands::merge::{merge_chunks, Chunk};
use crate::commands::reconstruct::Args;
use crate::commands::{map, reconstruct, UsageError};
use crate::fingerprint::FileIdentity;
use crate::lock::Lock;
use crate::GlobalArgs;

/// Decoded frames two neighbouring chunks share by default: enough registered frames (with
/// `extract.step=2` and frame selection, 20 to 30) and their points for a robust alignment.
pub const DEFAULT_CHUNK_OVERLAP: u64 = 60;

/// Options of the stages that chunking replaces with its own frame ranges.
const RANGE_OPTIONS: [&str; 4] = [
    "extract.start",
    "extract.end",
    "extract.start-frame",
    "extract.end-frame",
];

/// The frame ranges [a, b) of the chunks of `total` frames: `n` chunks of (nearly) equal length
/// with `overlap` frames shared by neighbours, none longer than `chunk`.
pub fn ranges(total: u64, chunk: u64, overlap: u64) -> Vec<(u64, u64)> {
    if total <= chunk {
        return vec![(0, total)];
    }
    let stride = chunk - overlap;
    let n = (total - overlap).div_ceil(stride);
    // Equal lengths: the n chunks cover total + (n - 1) overlap frames.
    let len = (total + (n - 1) * overlap).div_ceil(n);
    (0..n)
        .map(|i| {
            let a = i * (len - overlap);
            (a, (a + len).min(total))
        })
        .collect()
}

/// Decoded frames of the input: an image folder's images, a video's frame count from ffprobe.
fn frame_count(input: &Path) -> anyhow::Result<Option<u64>> {
    if input.is_dir() {
        return Ok(Some(endosfm_video::list_images(input)?.len() as u64));
    }
    let tools = endosfm_video::FfmpegTools::locate()?;
    Ok(endosfm_video::probe(&tools, input)
        .with_context(|| format!("probing {}", input.display()))?
        .expected_frames())
}

/// The overlap of chunks of `chunk` frames: `overlap`, or the default (60 frames, at most a
/// quarter of a chunk); an error when chunks could not be aligned with it.
pub fn overlap_of(chunk: u64, overlap: Option<u64>) -> Result<u64, UsageError> {
    let overlap = overlap.unwrap_or(DEFAULT_CHUNK_OVERLAP.min(chunk / 4));
    if overlap >= chunk {
        return Err(UsageError(format!(
            "--chunk-overlap {overlap} must be smaller than --chunk-frames {chunk}"
        )));
    }
    if overlap < 2 {
        return Err(UsageError(format!(
            "--chunk-overlap {overlap}: chunks must share at least 2 frames to be aligned"
        )));
    }
    Ok(overlap)
}

/// The chunks of this run, or `None` when it runs whole: `--chunk-frames 0`, a video not longer
/// than 1.5 chunks (short clips stay unchanged) unless `--chunk-frames` is given, an unknown
/// frame count, or a frame range of the user's own (`extract.start`/`end`...).
pub fn plan(args: &Args) -> anyhow::Result<Option<Vec<(u64, u64)>>> {
    // Whole unless asked: chunked runs were measured at 1.21x the whole run's ATE on `long`
    // (docs/BENCHMARKS.md, "Chunked reconstruction"), so chunking is not yet a default.
    let explicit = args.chunk_frames.is_some();
    let chunk = match args.chunk_frames {
        None | Some(0) => return Ok(None),
        Some(n) => n,
    };
    let overlap = overlap_of(chunk, args.chunk_overlap)?;
    if let Some(s) = args.set.iter().find(|s| {
        RANGE_OPTIONS
            .iter()
            .any(|o| s.starts_with(&format!("{o}=")))
    }) {
        if explicit {
            return Err(UsageError(format!(
                "--set {s} with --chunk-frames: chunking chooses the frame ranges itself"
            ))
            .into());
        }
        return Ok(None);
    }
    if !args.input.exists() {
        return Ok(None); // reconstruct's own check names the missing input
    }
    let Some(total) = frame_count(&args.input)? else {
        if explicit {
            tracing::warn!(
                "{}: the frame count is unknown, reconstructing it whole",
                args.input.display()
            );
        }
        return Ok(None);
    };
    if total <= chunk || (!explicit && total * 2 <= chunk * 3) {
        return Ok(None);
    }
    Ok(Some(ranges(total, chunk, overlap)))
}

/// The arguments of chunk `range`: the run's, with the range as extraction's frame range and
/// chunking off.
pub fn chunk_args(args: &Args, index: usize, range: (u64, u64)) -> Args {
    let mut set = args.set.clone();
    set.push(format!("extract.start-frame={}", range.0));
    set.push(format!("extract.end-frame={}", range.1));
    Args {
        input: args.input.clone(),
        out: chunk_dir(&args.out, index),
        camera: args.camera.clone(),
        camera_params: args.camera_params.clone(),
        model: args.model.clone(),
        overlap: args.overlap,
        pairs: args.pairs.clone(),
        max_side: args.max_side,
        step: args.step,
        ort_lib: args.ort_lib.clone(),
        config: args.config.clone(),
        set,
        force: args.force,
        preset: args.preset,
        chunk_frames: Some(0),
        chunk_overlap: None,
    }
}

/// OUT/chunks/NNN.
pub fn chunk_dir(out: &Path, index: usize) -> PathBuf {
    out.join("chunks").join(format!("{index:03}"))
}

/// What the last merge read and wrote: OUT/chunks/merge.json. The merge is redone unless every
/// chunk's outputs and the merged outputs are still these.
#[derive(Debug, PartialEq, serde::Serialize, serde::Deserialize)]
struct MergeRecord {
    ranges: Vec<(u64, u64)>,
    seed: u64,
    /// Each chunk's database and summary.json.
    chunks: Vec<(Option<FileIdentity>, Option<FileIdentity>)>,
    database: Option<FileIdentity>,
    summary: Option<FileIdentity>,
}

fn merge_record(out: &Path, ranges: &[(u64, u64)], seed: u64) -> MergeRecord {
    MergeRecord {
        ranges: ranges.to_vec(),
        seed,
        chunks: (0..ranges.len())
            .map(|i| {
                let d = chunk_dir(out, i);
                (
                    FileIdentity::of(&d.join("database.db")),
                    FileIdentity::of(&d.join("summary.json")),
                )
            })
            .collect(),
        database: FileIdentity::of(&out.join("database.db")),
        summary: FileIdentity::of(&out.join("summary.json")),
    }
}

fn read_record(out: &Path) -> Option<MergeRecord> {
    let text = std::fs::read_to_string(out.join("chunks").join("merge.json")).ok()?;
    serde_json::from_str(&text).ok()
}

/// Whether OUT holds a finished chunked run of exactly these arguments: every chunk up to date
/// (`reconstruct::is_up_to_date`) and the merge done on their present outputs.
pub fn is_up_to_date(
    args: &Args,
    ranges: &[(u64, u64)],
    global: &GlobalArgs,
) -> anyhow::Result<bool> {
    for (i, r) in ranges.iter().enumerate() {
        if !reconstruct::is_up_to_date(&chunk_args(args, i, *r), global)? {
            return Ok(false);
        }
    }
    Ok(read_record(&args.out) == Some(merge_record(&args.out, ranges, global.seed)))
}

/// Runs one chunk; `Ok(false)` when it finished without a model (its frames then stay out of
/// the merged models, and the merge goes on with the others).
pub fn run_chunk(
    args: &Args,
    index: usize,
    range: (u64, u64),
    global: &GlobalArgs,
) -> anyhow::Result<bool> {
    let dir = chunk_dir(&args.out, index);
    match reconstruct::run(chunk_args(args, index, range), global) {
        Ok(()) => Ok(true),
        Err(e) if e.chain().any(|c| c.is::<map::NoModel>()) => {
            tracing::warn!("chunk {index} (frames {}..{}): {e:#}", range.0, range.1);
            Ok(false)
        }
        Err(e) => Err(e.context(format!(
            "chunk {index} (frames {}..{}) in {}; finished chunks are kept and a rerun resumes",
            range.0,
            range.1,
            dir.display()
        ))),
    }
}

/// Merges the finished chunks of this run into OUT (skipped when the last merge is current).
pub fn run_merge(args: &Args, ranges: &[(u64, u64)], global: &GlobalArgs) -> anyhow::Result<()> {
    let _lock = Lock::folder(&args.out)?;
    if !args.force && read_record(&args.out) == Some(merge_record(&args.out, ranges, global.seed)) {
        tracing::info!("merge: finished earlier with the same chunks, skipped");
        return Ok(());
    }
    // An unchunked run's record would describe a database this merge replaces.
    let stages = args.out.join("stages.json");
    if stages.exists() {
        tracing::warn!(
            "{}: replacing the unchunked run in this folder by the merged chunks",
            args.out.display()
        );
        std::fs::remove_file(&stages).with_context(|| format!("removing {}", stages.display()))?;
    }
    let mut chunks = Vec::new();
    for (i, r) in ranges.iter().enumerate() {
        let dir = chunk_dir(&args.out, i);
        if !dir.join("database.db").is_file() {
            anyhow::bail!(
                "chunk {i} (frames {}..{}) has no database in {}: run it first",
                r.0,
                r.1,
                dir.display()
            );
        }
        chunks.push(Chunk {
            index: i,
            dir,
            frames: *r,
        });
    }
    let options = MergeOptions {
        refine_intrinsics: args.camera_params.is_none()
            && !args
                .set
                .iter()
                .any(|s| s.starts_with("extract.camera-file=")),
        seed: global.seed,
        ..Default::default()
    };
    let report = merge_chunks(&args.out, &chunks, &options)?;
    add_stage_times(&args.out, ranges.len(), report.seconds)?;
    crate::commands::write_atomically(
        &args.out.join("chunks").join("merge.json"),
        serde_json::to_string_pretty(&merge_record(&args.out, ranges, global.seed))?.as_bytes(),
    )?;
    tracing::info!(
        "merged {} chunks: {} registered frames in {} segment(s), {:.1} s",
        ranges.len(),
        report.num_registered_images,
        report.num_segments,
        report.seconds
    );
    Ok(())
}

/// summary.json's "stages": each stage's time summed over the chunks, and the merge.
fn add_stage_times(out: &Path, n: usize, merge_s: f64) -> anyhow::Result<()> {
    let path = out.join("summary.json");
    let mut value: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&path)?)?;
    let mut times = serde_json::Map::new();
    for i in 0..n {
        let s: serde_json::Value = std::fs::read_to_string(chunk_dir(out, i).join("summary.json"))
            .ok()
            .and_then(|t| serde_json::from_str(&t).ok())
            .unwrap_or_default();
        if let Some(stages) = s.get("stages").and_then(|v| v.as_object()) {
            for (k, v) in stages {
                let sum = times.get(k).and_then(|x| x.as_f64()).unwrap_or(0.0);
                times.insert(k.clone(), (sum + v.as_f64().unwrap_or(0.0)).into());
            }
        }
    }
    times.insert("merge_s".into(), merge_s.into());
    value
        .as_object_mut()
        .context("summary.json is not an object")?
        .insert("stages".into(), times.into());
    crate::commands::write_atomically(
        &path,
        (serde_json::to_string_pretty(&value)? + "\n").as_bytes(),
    )
}

/// The whole chunked run here: the chunks one after another, then the merge.
pub fn run(args: Args, ranges: Vec<(u64, u64)>, global: &GlobalArgs) -> anyhow::Result<()> {
    tracing::info!(
        "{}: {} chunks ({})",
        args.input.display(),
        ranges.len(),
        ranges
            .iter()
            .map(|(a, b)| format!("{a}..{b}"))
            .collect::<Vec<_>>()
            .join(", ")
    );
    for (i, r) in ranges.iter().enumerate() {
        tracing::info!("chunk {i} of {}: frames {}..{}", ranges.len(), r.0, r.1);
        run_chunk(&args, i, *r, global)?;
    }
    finish(&args, &ranges, global)
}

/// After the chunks: the merge, then the run's page (what `batch` runs as a video's merge job).
pub fn finish(args: &Args, ranges: &[(u64, u64)], global: &GlobalArgs) -> anyhow::Result<()> {
    run_merge(args, ranges, global)?;
    let page = crate::commands::view::write_page(
        &args.out,
        &args.out.join("report.html"),
        Some(&args.input),
    )
    .context("writing the run's page")?;
    println!("report: {}", page.display());
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ranges_cover_the_video_with_the_overlap() {
        assert_eq!(ranges(100, 300, 60), vec![(0, 100)]);
        for (total, chunk, overlap) in [
            (600, 300, 60),
            (601, 300, 60),
            (1000, 250, 50),
            (90, 40, 10),
        ] {
            let r = ranges(total, chunk, overlap);
            assert_eq!(r[0].0, 0);
            assert_eq!(r.last().unwrap().1, total);
            for w in r.windows(2) {
                assert!(w[0].1 - w[1].0 >= overlap, "{r:?}");
                assert!(w[1].0 > w[0].0);
            }
            assert!(r.iter().all(|(a, b)| b - a <= chunk), "{r:?}");
        }
        assert_eq!(ranges(600, 300, 60).len(), 3);
    }
}
