//! `endosfm reconstruct`: the whole pipeline on a video or a folder of frames — decode, select,
//! mask, extract (`endosfm extract`), match and verify (`endosfm match`), refine the matched
//! keypoints (`endosfm refine`), map (`endosfm map`), pose the frames the models lack
//! (`endosfm localise`) — into one output folder that COLMAP users can open (database.db,
//! sparse/N/).
//!
//! Every stage is the corresponding subcommand, run with arguments assembled from, in increasing
//! priority: the stage defaults, the `--preset`'s, a TOML config file (`[extract]`, `[match]`,
//! `[refine]`, `[map]`, `[localise]` tables whose keys are the stage's long flag names), this
//! command's own flags, and `--set STAGE.FLAG=VALUE`.
//! Resumable, and never stale: `OUT/stages.json` records for each stage a fingerprint of what it
//! read (the source's size, modification time and sampled content, every option and every file an
//! option names, the seed, the stage before it) and the identity of the database it left. A rerun
//! reuses a stage only when its fingerprint is unchanged and the database is still the one it
//! left; otherwise that stage and every one after it run again, and a one-line message says why.
//! A changed extraction starts from a new database; extraction itself resumes at the first frame
//! without features when the same extraction was interrupted. OUT and its database are locked for
//! the whole run (`crate::lock`), and the models are replaced atomically by `map`. Keypoint
//! refinement and point colours each decode the input again, streamed, with extraction's decode
//! options (point colours from `map.image-path` instead when given).

use std::collections::BTreeMap;
use std::ffi::{OsStr, OsString};
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context};
use sha2::{Digest, Sha256};

use crate::commands::{extract, localise, map, matching, refine, UsageError};
use crate::fingerprint::{fingerprint, hex, FileIdentity, SourceFingerprint};
use crate::lock::{Access, Lock};
use crate::GlobalArgs;

#[derive(Debug, clap::Args)]
#[command(after_help = "Examples:
  endosfm reconstruct clip.mp4 --out run1
  endosfm reconstruct clip.mp4 --out run1 --camera OPENCV_FISHEYE \\
      --camera-params 717.2,717.5,735.4,552.8,-0.139,-0.00124,0.00091,-4.1e-5
  endosfm reconstruct frames/ --out run2 --camera PINHOLE --camera-params 240,240,240,240 --overlap 15
  endosfm reconstruct clip.mp4 --out run3 --config endosfm.toml --set extract.max-keypoints=2000

Output: OUT/database.db (COLMAP database), OUT/sparse/N/ (one COLMAP binary model and points.ply per
segment), OUT/summary.json (segments, time per stage), OUT/stages.json (what ran, for resuming).
Config file: TOML with [extract], [match], [refine], [map] and [localise] tables; keys are the stages' long flags, e.g.
  [extract]
  max-side = 960
  drop-specular = true
  [match]
  pairs = \"retrieval\"
  overlap = 12")]
pub struct Args {
    /// A video file (anything ffmpeg reads) or a folder of frames (PNG/JPEG).
    pub input: PathBuf,
    /// Output folder (created; a rerun resumes).
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// Camera model (COLMAP name, e.g. OPENCV_FISHEYE). Without parameters the camera is guessed and
    /// its intrinsics are refined during mapping.
    #[arg(long, value_name = "MODEL")]
    pub camera: Option<String>,
    /// Calibrated camera parameters in COLMAP order, comma-separated (fixed during mapping).
    #[arg(long, value_name = "P", allow_hyphen_values = true)]
    pub camera_params: Option<String>,
    /// Feature model: a name (`endosfm model list`) or an .onnx file.
    #[arg(long, value_name = "NAME|FILE")]
    pub model: Option<String>,
    /// Sequential matching window: each frame is matched with the next N.
    #[arg(long, value_name = "N")]
    pub overlap: Option<usize>,
    /// Pair selection: sequential, retrieval, exhaustive or a match-list file.
    #[arg(long, value_name = "MODE|FILE")]
    pub pairs: Option<String>,
    /// Downscale frames so that the longer side is at most this many pixels.
    #[arg(long, value_name = "PX")]
    pub max_side: Option<u32>,
    /// Keep every N-th decoded frame.
    #[arg(long, value_name = "N")]
    pub step: Option<u32>,
    /// The ONNX Runtime library.
    #[arg(long, value_name = "PATH")]
    pub ort_lib: Option<PathBuf>,
    /// Stage options from a TOML file ([extract], [match], [refine], [map], [localise] tables of long flag names).
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// One stage option, e.g. `extract.max-keypoints=2000` or `map.min-model-size=5` (repeatable).
    #[arg(long = "set", value_name = "STAGE.FLAG=VALUE")]
    pub set: Vec<String>,
    /// Rerun every stage even when stages.json says it is finished.
    #[arg(long)]
    pub force: bool,
    /// The stage defaults to start from (a config file, the flags above and `--set` override
    /// them): `fast` picks keyframes by measured motion, maps them at a 640-px working resolution,
    /// localises every other frame against the map and refines all together; `exhaustive` maps every kept frame at full
    /// resolution, matched with the next 10, with refined keypoints (the last hundredth of a
    /// degree, at many times the cost).
    #[arg(long, value_enum, default_value_t = Preset::Exhaustive)]
    pub preset: Preset,
    /// Reconstruct in chunks of N decoded frames, merged at the end (OUT/chunks/NNN/; default
    /// and 0: whole; docs/SCALING.md suggests 300). Inputs of at most N frames run whole.
    #[arg(long, value_name = "N")]
    pub chunk_frames: Option<u64>,
    /// Decoded frames that neighbouring chunks share (default: 60, at most a quarter of a chunk).
    #[arg(long, value_name = "N")]
    pub chunk_overlap: Option<u64>,
}

/// Named sets of stage defaults (`--preset`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Preset {
    /// Keyframes by measured motion, the frames between them localised; 640-px working side.
    Fast,
    /// Every kept frame mapped at full resolution with refined keypoints.
    Exhaustive,
}

impl Preset {
    /// The name stages.json and messages use.
    fn name(self) -> &'static str {
        match self {
            Preset::Fast => "fast",
            Preset::Exhaustive => "exhaustive",
        }
    }
}

/// Where the match stage of the `fast` preset writes its keyframe list, read by map.
fn keyframe_list(out: &Path) -> PathBuf {
    out.join("keyframes.txt")
}

/// The stage flags a preset sets, below everything the user gives.
fn preset_flags(preset: Preset, out: &Path, stages: &mut BTreeMap<&'static str, StageFlags>) {
    match preset {
        Preset::Exhaustive => {}
        Preset::Fast => {
            let extract = stages.get_mut("extract").expect("stage exists");
            // XFeat and SuperPoint were trained near VGA: more pixels cost time, not accuracy.
            extract.set("max-side", Some("640"));
            // Keyframes are chosen from keypoint motion in the match stage; a frame that barely
            // moves is localised there, not dropped here by its gray levels.
            extract.set("min-motion", Some("0"));
            let matching = stages.get_mut("match").expect("stage exists");
            matching.set("pairs", Some("keyframes"));
            matching.set("keyframe-list", Some(keyframe_list(out).into_os_string()));
            // The keyframe pairs reach far (a keyframe and its 10th successor), where inliers
            // are few and uniform sampling needs thousands of iterations; sampling the most
            // similar descriptors first cuts verification to a third and the preset's time by
            // 0.82x on `long`, accuracy within the seeds' spread (docs/BENCHMARKS.md,
            // "Progressive sampling").
            matching.set("sampler", Some("progressive"));
            // Refinement removes the detector's scale bias that forward motion turns into drift
            // (without it `long` drifts to 3.2 % ATE against 0.24 %), and it stays on every
            // written pair: on the keyframe pairs alone (`refine.image-list`) it costs half as
            // much, but the localised frames keep the detector's keypoints (1.4 px against
            // 0.3 px) and `long` ends at 0.265 % / 0.167° instead of 0.227 % / 0.123°.
            // The mapper sees the keyframes' pairs only: a keyframe whose confirmed matches are
            // with the frames around it would lose its keyframe pairs to the filter and not
            // register (`long`'s turn at frame 172: 43 of 635 inliers kept to the previous
            // keyframe, and the model split there). The pairs kept whole are verified again at
            // 1 px (docs/BENCHMARKS.md, "Pairs kept whole").
            let refine = stages.get_mut("refine").expect("stage exists");
            refine.set("mapped-list", Some(keyframe_list(out).into_os_string()));
            // The match stage's chain check removes the far window pairs whose wrong inliers
            // verified as F only; the F-only pairs left are true pairs with a pixel of keypoint
            // noise (E/F 0.74-0.94 at 1 px on memory_2000's wall-facing stretch and `long`'s
            // last frames), which COLMAP's 0.95 cut to their few confirmed matches, splitting
            // the model (docs/BENCHMARKS.md, "A blur window centred on the frame").
            refine.set("whole-pair-min-e-f-ratio", Some("0.7"));
            let map = stages.get_mut("map").expect("stage exists");
            map.set("image-list", Some(keyframe_list(out).into_os_string()));
            // Keyframes are sparse (easy_pinhole: 7 of 120 frames, all posed in the end), so the
            // mapper's minimum model size of 10 images would drop a good model.
            map.set("min-model-size", Some("3"));
            // The localised frames then join the keyframes in one bundle adjustment, so that
            // their observations refine the structure they were posed against.
            let localise = stages.get_mut("localise").expect("stage exists");
            localise.set_switch("bundle-adjust", true);
        }
    }
}

/// The stages in order, each named as the subcommand it is.
const STAGES: [&str; 5] = ["extract", "match", "refine", "map", "localise"];

/// The stages that write the database (the others write the models and summary.json).
const DATABASE_STAGES: [&str; 3] = ["extract", "match", "refine"];

/// The stages whose output is the models under OUT/sparse, recognised by summary.json.
fn writes_models(stage: &str) -> bool {
    matches!(stage, "map" | "localise")
}

/// Parses `argv` as the arguments of a subcommand whose clap `Args` type is `T`.
fn parse_stage<T: clap::Args>(stage: &'static str, argv: &[OsString]) -> anyhow::Result<T> {
    let command = T::augment_args(clap::Command::new(stage).no_binary_name(true));
    let matches = command
        .try_get_matches_from(argv)
        .map_err(|e| UsageError(format!("options of stage '{stage}': {}", e.render())))?;
    T::from_arg_matches(&matches)
        .map_err(|e| UsageError(format!("options of stage '{stage}': {e}")).into())
}

/// Flag/value pairs of one stage, later insertions overriding earlier ones. Values are OS strings:
/// paths reach the stages byte for byte, UTF-8 or not.
#[derive(Debug, Default, Clone, PartialEq)]
struct StageFlags(BTreeMap<String, Vec<OsString>>);

impl StageFlags {
    fn set(&mut self, flag: &str, value: Option<impl Into<OsString>>) {
        self.0.insert(
            flag.to_string(),
            value.into_iter().map(Into::into).collect(),
        );
    }
    fn set_switch(&mut self, flag: &str, on: bool) {
        if on {
            self.0.insert(flag.to_string(), vec![]);
        } else {
            self.0.remove(flag);
        }
    }
    fn argv(&self, positional: &[&OsStr]) -> Vec<OsString> {
        let mut v: Vec<OsString> = positional.iter().map(|p| p.to_os_string()).collect();
        for (flag, values) in &self.0 {
            if values.is_empty() {
                v.push(format!("--{flag}").into());
            }
            for value in values {
                v.push(format!("--{flag}").into());
                v.push(value.clone());
            }
        }
        v
    }
    /// The flags as people read them (stages.json, messages).
    fn readable(&self) -> BTreeMap<String, Vec<String>> {
        self.0
            .iter()
            .map(|(k, v)| {
                (
                    k.clone(),
                    v.iter().map(|x| x.to_string_lossy().into_owned()).collect(),
                )
            })
            .collect()
    }
}

fn toml_value_to_flag(
    flags: &mut StageFlags,
    key: &str,
    value: &toml::Value,
    file: &Path,
) -> anyhow::Result<()> {
    match value {
        toml::Value::Boolean(b) => flags.set_switch(key, *b),
        toml::Value::String(s) => flags.set(key, Some(s.clone())),
        toml::Value::Integer(i) => flags.set(key, Some(i.to_string())),
        toml::Value::Float(f) => flags.set(key, Some(f.to_string())),
        toml::Value::Array(items) => {
            let values: Vec<String> = items
                .iter()
                .map(|x| match x {
                    toml::Value::String(s) => s.clone(),
                    other => other.to_string(),
                })
                .collect();
            flags.0.insert(
                key.to_string(),
                values.into_iter().map(Into::into).collect(),
            );
        }
        _ => bail!(
            "{}: '{key}' must be a boolean, number, string or array",
            file.display()
        ),
    }
    Ok(())
}

/// The assembled arguments of every stage.
fn stage_flags(args: &Args) -> anyhow::Result<BTreeMap<&'static str, StageFlags>> {
    let mut stages: BTreeMap<&'static str, StageFlags> =
        STAGES.iter().map(|s| (*s, StageFlags::default())).collect();
    preset_flags(args.preset, &args.out, &mut stages);
    if let Some(path) = &args.config {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("reading config {}", path.display()))?;
        let table: toml::Table = text
            .parse()
            .with_context(|| format!("parsing config {}", path.display()))?;
        for (section, value) in &table {
            let Some(flags) = stages.get_mut(section.as_str()) else {
                bail!(
                    "{}: unknown section [{section}] (expected [extract], [match], [refine], [map] or [localise])",
                    path.display()
                );
            };
            let Some(inner) = value.as_table() else {
                bail!(
                    "{}: '{section}' must be a table ([{section}])",
                    path.display()
                );
            };
            for (k, v) in inner {
                toml_value_to_flag(flags, k, v, path)?;
            }
        }
    }
    let extract = stages.get_mut("extract").expect("stage exists");
    if let Some(c) = &args.camera {
        extract.set("camera", Some(c.clone()));
    }
    if let Some(p) = &args.camera_params {
        extract.set("camera-params", Some(p.clone()));
    }
    if let Some(m) = &args.model {
        extract.set("model", Some(m.clone()));
    }
    if let Some(s) = args.max_side {
        extract.set("max-side", Some(s.to_string()));
    }
    if let Some(s) = args.step {
        extract.set("step", Some(s.to_string()));
    }
    if let Some(p) = &args.ort_lib {
        extract.set("ort-lib", Some(p.as_os_str()));
    }
    let matching = stages.get_mut("match").expect("stage exists");
    if let Some(n) = args.overlap {
        matching.set("overlap", Some(n.to_string()));
    }
    if let Some(p) = &args.pairs {
        matching.set("pairs", Some(p.clone()));
    }
    for item in &args.set {
        let (key, value) = item
            .split_once('=')
            .map_or((item.as_str(), None), |(k, v)| (k, Some(v.to_string())));
        let Some((stage, flag)) = key.split_once('.') else {
            return Err(UsageError(format!(
                "--set {item}: expected STAGE.FLAG=VALUE, e.g. extract.max-keypoints=2000"
            ))
            .into());
        };
        let Some(flags) = stages.get_mut(stage) else {
            return Err(UsageError(format!(
                "--set {item}: unknown stage '{stage}' (extract, match, refine, map or localise)"
            ))
            .into());
        };
        match value.as_deref() {
            None | Some("true") => flags.set_switch(flag, true),
            Some("false") => flags.set_switch(flag, false),
            Some(_) => flags.set(flag, value),
        }
    }
    Ok(stages)
}

/// Flags whose value is a path the stage writes, not an input: they take no part in fingerprints,
/// and neither does a later stage's flag naming the same file (what it reads there is covered by
/// the chain of upstream fingerprints).
const OUTPUT_FLAGS: [&str; 3] = ["save-masks", "frames-csv", "keyframe-list"];

/// What has run in OUT: OUT/stages.json.
#[derive(Debug, Default, serde::Serialize, serde::Deserialize)]
struct StageLog {
    /// Layout of this file (2: fingerprints).
    version: u32,
    /// The endosfm that wrote it (version and commit).
    endosfm: String,
    /// The input as given (for `endosfm view`'s thumbnails; lossy where the path is not UTF-8).
    #[serde(default)]
    input: Option<String>,
    /// The source as the extraction read it.
    source: Option<SourceFingerprint>,
    /// By stage name.
    stages: BTreeMap<String, StageRecord>,
}

const LOG_VERSION: u32 = 2;

/// One stage's entry in stages.json.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
struct StageRecord {
    /// SHA-256 over everything the stage's result depends on.
    fingerprint: String,
    /// The fingerprint of the stage before it (extract: of the source).
    upstream: String,
    /// Its flags, as people read them.
    options: BTreeMap<String, Vec<String>>,
    /// SHA-256 of each file an option names.
    files: BTreeMap<String, String>,
    seed: u64,
    /// "started" while it runs (or after it was interrupted or failed), then "finished".
    state: String,
    seconds: Option<f64>,
    /// The database as the stage left it (the stages that write it).
    database: Option<FileIdentity>,
    /// summary.json as the stage left it (map).
    #[serde(default)]
    summary: Option<FileIdentity>,
}

/// How stages.json was found.
enum Loaded {
    Missing,
    /// Unreadable, or an older layout without fingerprints.
    Unusable(String),
    Log(StageLog),
}

fn load_log(path: &Path) -> Loaded {
    let text = match std::fs::read_to_string(path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Loaded::Missing,
        Err(e) => return Loaded::Unusable(format!("cannot be read ({e})")),
    };
    match serde_json::from_str::<StageLog>(&text) {
        Ok(log) if log.version == LOG_VERSION => Loaded::Log(log),
        Ok(log) => Loaded::Unusable(format!("has layout {}, not {LOG_VERSION}", log.version)),
        Err(_) => Loaded::Unusable("is from an older endosfm (no fingerprints) or damaged".into()),
    }
}

fn save_log(log: &StageLog, path: &Path) -> anyhow::Result<()> {
    crate::commands::write_atomically(path, serde_json::to_string_pretty(log)?.as_bytes())
}

/// The fingerprint of one stage: its name, endosfm's version, the seed, the upstream
/// fingerprint, every flag (byte for byte) and the content of every input file a flag names.
fn stage_record(
    stage: &str,
    flags: &StageFlags,
    upstream: &str,
    seed: u64,
    produced: &[OsString],
) -> anyhow::Result<StageRecord> {
    let mut files = BTreeMap::new();
    let mut h = Sha256::new();
    let mut put = |bytes: &[u8]| {
        h.update((bytes.len() as u64).to_le_bytes());
        h.update(bytes);
    };
    put(stage.as_bytes());
    put(env!("CARGO_PKG_VERSION").as_bytes());
    put(&seed.to_le_bytes());
    put(upstream.as_bytes());
    for (flag, values) in &flags.0 {
        put(flag.as_bytes());
        put(&(values.len() as u64).to_le_bytes());
        for value in values {
            put(value.as_encoded_bytes());
            let path = Path::new(value);
            if OUTPUT_FLAGS.contains(&flag.as_str()) || produced.contains(value) || !path.exists() {
                continue;
            }
            let fp = fingerprint(path).with_context(|| format!("--{flag} {}", path.display()))?;
            let digest = serde_json::to_string(&fp)?;
            put(digest.as_bytes());
            files.insert(format!("{flag}={}", path.display()), fp.sha256.clone());
        }
    }
    Ok(StageRecord {
        fingerprint: hex(&h.finalize()),
        upstream: upstream.to_string(),
        options: flags.readable(),
        files,
        seed,
        state: "started".into(),
        seconds: None,
        database: None,
        summary: None,
    })
}

/// The source's fingerprint and every stage's record, in stage order, each chained to the one
/// before it.
fn stage_records(
    input: &Path,
    flags: &BTreeMap<&'static str, StageFlags>,
    seed: u64,
) -> anyhow::Result<(SourceFingerprint, Vec<StageRecord>)> {
    let source = fingerprint(input)?;
    let mut records: Vec<StageRecord> = Vec::with_capacity(STAGES.len());
    let mut upstream = serde_json::to_string(&source)?;
    let mut produced: Vec<OsString> = Vec::new();
    for stage in STAGES {
        let r = stage_record(stage, &flags[stage], &upstream, seed, &produced)?;
        upstream = r.fingerprint.clone();
        records.push(r);
        for flag in OUTPUT_FLAGS {
            produced.extend(flags[stage].0.get(flag).into_iter().flatten().cloned());
        }
    }
    Ok((source, records))
}

/// Why a recorded stage differs from the one about to run, in a few words.
fn what_changed(old: &StageRecord, new: &StageRecord, upstream_name: &str) -> String {
    if old.upstream != new.upstream {
        return if upstream_name == "source" {
            "the input video or frame folder changed".into()
        } else {
            format!("'{upstream_name}' ran again")
        };
    }
    let mut changed = Vec::new();
    let keys: std::collections::BTreeSet<&String> =
        old.options.keys().chain(new.options.keys()).collect();
    let show = |v: Option<&Vec<String>>| match v {
        None => "unset".to_string(),
        Some(v) if v.is_empty() => "on".to_string(),
        Some(v) => v.join(" "),
    };
    for k in keys {
        let (a, b) = (old.options.get(k), new.options.get(k));
        if a != b {
            changed.push(format!("--{k} {} (was {})", show(b), show(a)));
        }
    }
    if !changed.is_empty() {
        return format!("options changed: {}", changed.join(", "));
    }
    if old.seed != new.seed {
        return format!("--seed {} (was {})", new.seed, old.seed);
    }
    if old.files != new.files {
        return "a file named by an option changed".into();
    }
    "endosfm's version changed".into()
}

/// Removes what a rerun from the first stage recomputes: the database and everything after it.
fn remove_outputs(out: &Path, database: &Path, with_database: bool) -> anyhow::Result<()> {
    let mut files = vec![out.join("summary.json")];
    if with_database {
        for suffix in ["", "-wal", "-shm", "-journal"] {
            let mut p = database.as_os_str().to_owned();
            p.push(suffix);
            files.push(PathBuf::from(p));
        }
        files.push(out.join("frames.csv"));
    }
    for f in files {
        match std::fs::remove_file(&f) {
            Ok(()) => {}
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => return Err(e).with_context(|| format!("removing {}", f.display())),
        }
    }
    let sparse = out.join("sparse");
    if sparse.exists() {
        std::fs::remove_dir_all(&sparse)
            .with_context(|| format!("removing {}", sparse.display()))?;
    }
    Ok(())
}

/// Every stage's arguments, parsed and checked (those a stage consumes are taken when it runs).
struct Checked {
    extract_args: Option<extract::Args>,
    match_args: matching::Args,
    match_opts: Option<endosfm_matching::MatchingOptions>,
    refine_args: refine::Args,
    refine_opts: endosfm_matching::RefineOptions,
    map_args: map::Args,
    map_opts: Option<endosfm_sfm::mapper::MapperOptions>,
    localise_args: localise::Args,
}

fn check_stages(
    args: &Args,
    argv: &BTreeMap<&str, Vec<OsString>>,
    global: &GlobalArgs,
) -> anyhow::Result<Checked> {
    let extract_args: extract::Args = parse_stage("extract", &argv["extract"])?;
    let match_args: matching::Args = parse_stage("match", &argv["match"])?;
    let mut refine_args: refine::Args = parse_stage("refine", &argv["refine"])?;
    let mut map_args: map::Args = parse_stage("map", &argv["map"])?;
    let localise_args: localise::Args = parse_stage("localise", &argv["localise"])?;
    localise::check(&localise_args)?;
    let match_opts = matching::options(&match_args, global)?;
    // Refinement decodes the input again: with extraction's decode options and mask it sees
    // exactly the frames the keypoints came from.
    refine_args.decode = Some(extract::decode_options(&extract_args)?);
    refine_args.mask = extract_args.mask.clone();
    let refine_opts = refine::check(&refine_args, global)?;
    if map_args.image_path.is_none() {
        // Point colours from a second decode of the input: extraction keeps no frames on disk,
        // and decoding again (streamed, only up to the last registered frame) costs far less
        // than storing every frame, while giving exactly the frames the keypoints came from.
        map_args.decode_colors =
            Some((args.input.clone(), extract::decode_options(&extract_args)?));
    }
    // The keyframe list is the match stage's output: it exists once that stage has run.
    let produced = (match_opts.pairs.mode == endosfm_matching::PairMode::Keyframes)
        .then(|| matching::keyframe_outputs(&match_args).0);
    let image_list = map_args
        .image_list
        .take_if(|list| Some(&*list) == produced.as_ref());
    let map_opts = map::prepare(&map_args, global)?;
    map_args.image_list = map_args.image_list.take().or(image_list);
    // Last, as it probes the input.
    extract::check(&extract_args)?;
    Ok(Checked {
        extract_args: Some(extract_args),
        match_args,
        match_opts: Some(match_opts),
        refine_args,
        refine_opts,
        map_args,
        map_opts: Some(map_opts),
        localise_args,
    })
}

pub fn run(args: Args, global: &GlobalArgs) -> anyhow::Result<()> {
    if let Some(ranges) = crate::commands::chunked::plan(&args)? {
        return crate::commands::chunked::run(args, ranges, global);
    }
    check_input(&args)?;
    let flags = stage_flags(&args)?;
    tracing::info!("preset {}", args.preset.name());
    let database = args.out.join("database.db");
    let checked = check_stages_in_out(&args, &stage_argv(&args, &flags, &database), global)?;

    let _out_lock = Lock::folder(&args.out)?;
    let _db_lock = Lock::database(&database, Access::Exclusive)?;

    let (source, records) = stage_records(&args.input, &flags, global.seed)?;
    let log_path = args.out.join("stages.json");
    let (mut log, mut restart) = previous_log(&args, &database, &log_path, &records)?;
    let summary_path = args.out.join("summary.json");
    let mut first = first_stage_to_run(&args, &log, &records, &summary_path);
    if restart.is_none() && first > 0 {
        check_database_unchanged(&log, first, &database)?;
    }
    if let Some(why) = restart.take() {
        tracing::info!("{why}: starting over from extraction with a new database");
        remove_outputs(&args.out, &database, true)?;
        log = StageLog::default();
        first = 0;
    } else if first < STAGES.len() {
        rerun_from(&args, &log, &records, first, &database)?;
    }
    log.version = LOG_VERSION;
    log.endosfm = crate::VERSION.to_string();
    log.input = Some(args.input.to_string_lossy().into_owned());
    log.source = Some(source);

    let run = StageRun {
        database: &database,
        log_path: &log_path,
        summary_path: &summary_path,
        localise_json: args.out.join("localise.json"),
        records: &records,
        global,
    };
    run.stages(checked, first, &mut log)?;
    let page = crate::commands::view::write_page(
        &args.out,
        &args.out.join("report.html"),
        Some(&args.input),
    )
    .context("writing the run's page")?;
    tracing::info!(
        "done: {} (COLMAP database), {} (models), {} (the run's page: open it in a browser)",
        database.display(),
        args.out.join("sparse").display(),
        page.display()
    );
    println!("report: {}", page.display());
    Ok(())
}

/// The input exists and the camera flags go together.
fn check_input(args: &Args) -> anyhow::Result<()> {
    if !args.input.exists() {
        bail!(
            "{}: no such video file or frame folder",
            args.input.display()
        );
    }
    if args.camera_params.is_some() && args.camera.is_none() {
        return Err(UsageError(
            "--camera-params needs --camera (the COLMAP model the parameters belong to)".into(),
        )
        .into());
    }
    Ok(())
}

/// Each stage's command line: its flags plus the input, database and output it works on.
fn stage_argv(
    args: &Args,
    flags: &BTreeMap<&'static str, StageFlags>,
    database: &Path,
) -> BTreeMap<&'static str, Vec<OsString>> {
    let (input, db, out) = (
        args.input.as_os_str(),
        database.as_os_str(),
        args.out.as_os_str(),
    );
    let dash_db = OsStr::new("--database");
    [
        ("extract", flags["extract"].argv(&[input, dash_db, db])),
        ("match", flags["match"].argv(&[dash_db, db])),
        ("refine", flags["refine"].argv(&[input, dash_db, db])),
        (
            "map",
            flags["map"].argv(&[dash_db, db, OsStr::new("--out"), out]),
        ),
        (
            "localise",
            flags["localise"].argv(&[db, OsStr::new("--sparse"), out]),
        ),
    ]
    .into_iter()
    .collect()
}

/// Every stage's arguments are parsed and checked before anything runs, so that a typo or an
/// impossible value fails at once, not after an hour of extraction. The checks see OUT as the
/// stages will (some name files in it); a folder made only for them goes again if they fail.
fn check_stages_in_out(
    args: &Args,
    argv: &BTreeMap<&'static str, Vec<OsString>>,
    global: &GlobalArgs,
) -> anyhow::Result<Checked> {
    let made_out = !args.out.exists();
    if made_out {
        std::fs::create_dir_all(&args.out)
            .with_context(|| format!("creating {}", args.out.display()))?;
    }
    let checked = check_stages(args, argv, global);
    if checked.is_err() && made_out {
        let _ = std::fs::remove_dir(&args.out);
    }
    checked
}

/// The stage log of the last run in OUT, and why everything must be recomputed if it must (the
/// reason, for the log line).
fn previous_log(
    args: &Args,
    database: &Path,
    log_path: &Path,
    records: &[StageRecord],
) -> anyhow::Result<(StageLog, Option<String>)> {
    let db_exists = database.is_file();
    let mut restart: Option<String> = None;
    let log = match load_log(log_path) {
        _ if args.force => {
            restart = Some("--force".into());
            StageLog::default()
        }
        Loaded::Missing => {
            if db_exists {
                bail!(
                    "{} exists but {} does not, so what made it is unknown: move it away, use \
                     another --out, or pass --force to recompute it from the input",
                    database.display(),
                    log_path.display()
                );
            }
            StageLog::default()
        }
        Loaded::Unusable(why) => {
            if db_exists {
                restart = Some(format!("{} {why}", log_path.display()));
            }
            StageLog::default()
        }
        Loaded::Log(log) => log,
    };
    if restart.is_none() && !log.stages.is_empty() && !db_exists {
        restart = Some(format!("{} is missing", database.display()));
    }
    if restart.is_none() {
        if let Some(old) = log.stages.get("extract") {
            if old.fingerprint != records[0].fingerprint {
                restart = Some(format!(
                    "extract: {}",
                    what_changed(old, &records[0], "source")
                ));
            }
        }
    }
    Ok((log, restart))
}

/// The first stage that must run: unrecorded, unfinished or changed. The models are the mapper's
/// as long as summary.json, written last, is (a `map` run by hand into OUT replaces both).
fn first_stage_to_run(
    args: &Args,
    log: &StageLog,
    records: &[StageRecord],
    summary_path: &Path,
) -> usize {
    let models_unchanged = |r: &StageRecord| {
        args.out.join("sparse").is_dir()
            && r.summary.is_some()
            && r.summary == FileIdentity::of(summary_path)
    };
    let first = STAGES
        .iter()
        .zip(records)
        .position(|(stage, new)| {
            !log.stages.get(*stage).is_some_and(|old| {
                old.state == "finished"
                    && old.fingerprint == new.fingerprint
                    && (!writes_models(stage) || models_unchanged(old))
            })
        })
        .unwrap_or(STAGES.len());
    if STAGES.get(first) == Some(&"localise") && log.stages.contains_key("localise") {
        // Localisation added its frames to the mapper's models in place: with other options it
        // must start from the mapper's models again, not from its own earlier result.
        return first - 1;
    }
    first
}

/// The database must still be the one the last reused stage left: a stage interrupted in the
/// last run changed it itself (and runs again), anything else means another program wrote it,
/// and what depends on it can no longer be trusted.
fn check_database_unchanged(log: &StageLog, first: usize, database: &Path) -> anyhow::Result<()> {
    let interrupted = DATABASE_STAGES
        .get(first)
        .and_then(|s| log.stages.get(*s))
        .is_some_and(|r| r.state == "started");
    let left = STAGES[..first]
        .iter()
        .rev()
        .find_map(|s| log.stages.get(*s).and_then(|r| r.database));
    if !interrupted && left.is_some() && left != FileIdentity::of(database) {
        bail!(
            "{} changed after endosfm's stage '{}' wrote it (by another program?): rerun with \
             --force to recompute everything from the input, or use another --out",
            database.display(),
            STAGES[..first]
                .iter()
                .rev()
                .find(|s| log.stages.get(**s).is_some_and(|r| r.database.is_some()))
                .unwrap_or(&"extract")
        );
    }
    Ok(())
}

/// Says why stage `first` runs again, and removes the models of the old inputs when it changes
/// the database.
fn rerun_from(
    args: &Args,
    log: &StageLog,
    records: &[StageRecord],
    first: usize,
    database: &Path,
) -> anyhow::Result<()> {
    let stage = STAGES[first];
    let why = match log.stages.get(stage) {
        None => None,
        Some(old) if old.state != "finished" => Some(format!(
            "{stage}: interrupted or failed in the last run, running it again"
        )),
        Some(old) if old.fingerprint == records[first].fingerprint => Some(format!(
            "{stage}: its outputs are missing or were replaced, running it again"
        )),
        Some(old) => Some(format!(
            "{stage}: {}; running it and the stages after it again",
            what_changed(old, &records[first], STAGES[first.saturating_sub(1)])
        )),
    };
    if let Some(why) = why {
        tracing::info!("{why}");
    }
    if DATABASE_STAGES.contains(&STAGES[first]) {
        // Models of the old inputs must not outlive this run's changes, even if it fails.
        remove_outputs(&args.out, database, false)?;
    }
    Ok(())
}

/// What running the stages in order needs besides their checked arguments.
struct StageRun<'a> {
    database: &'a Path,
    log_path: &'a Path,
    summary_path: &'a Path,
    localise_json: PathBuf,
    records: &'a [StageRecord],
    global: &'a GlobalArgs,
}

impl StageRun<'_> {
    /// Runs the stages from `first` on in order (extract, match, refine, map, localise),
    /// recording each in the log as it starts and finishes; a mapper that found no model still
    /// leaves the stage times in summary.json.
    fn stages(&self, mut checked: Checked, first: usize, log: &mut StageLog) -> anyhow::Result<()> {
        let mut times = BTreeMap::new();
        for stage in STAGES.iter().take(first) {
            tracing::info!("{stage}: finished earlier with the same inputs, skipped");
            times.insert(
                format!("{stage}_s"),
                log.stages[*stage].seconds.unwrap_or(0.0),
            );
        }
        let mut mapped = Ok(());
        for k in first..STAGES.len() {
            let stage = STAGES[k];
            for later in &STAGES[k..] {
                log.stages.remove(*later);
            }
            log.stages
                .insert(stage.to_string(), self.records[k].clone());
            save_log(log, self.log_path)?;
            let t = Instant::now();
            let result = self
                .stage(stage, &mut checked)
                .with_context(|| format!("stage '{stage}'"));
            let seconds = t.elapsed().as_secs_f64();
            times.insert(format!("{stage}_s"), seconds);
            if let Err(e) = result {
                if stage == "map" {
                    // The time per stage goes into summary.json also when mapping found no model.
                    mapped = Err(e);
                    break;
                }
                return Err(e);
            }
            self.finished(stage, seconds, &times, log)?;
        }
        if mapped.is_err() {
            add_stage_times(self.summary_path, &times, &self.localise_json)?;
        }
        mapped
    }

    /// Runs one stage with its checked arguments (each stage runs once: what it consumes is
    /// taken from `checked`).
    fn stage(&self, stage: &str, c: &mut Checked) -> anyhow::Result<()> {
        match stage {
            "extract" => extract::execute(c.extract_args.take().expect("runs once"), self.global),
            "match" => clear_matches(self.database).and_then(|()| {
                matching::execute(&c.match_args, c.match_opts.take().expect("runs once"))
            }),
            "refine" => refine::execute(&c.refine_args, &c.refine_opts),
            "map" => map::execute(&c.map_args, c.map_opts.take().expect("runs once"))
                .map_err(|e| with_frames_note(e, self.database, c.map_args.image_list.as_deref())),
            _ => localise::prepare(&c.localise_args, self.global)
                .and_then(|plan| localise::execute(&c.localise_args, &plan)),
        }
    }

    /// Records a finished stage: its time, and what it left (the database, or summary.json for
    /// the stages that write models).
    fn finished(
        &self,
        stage: &str,
        seconds: f64,
        times: &BTreeMap<String, f64>,
        log: &mut StageLog,
    ) -> anyhow::Result<()> {
        let record = log.stages.get_mut(stage).expect("inserted above");
        record.state = "finished".into();
        record.seconds = Some(seconds);
        if writes_models(stage) {
            add_stage_times(self.summary_path, times, &self.localise_json)?;
            // summary.json changed: every stage that is recognised by it is recorded anew.
            let summary = FileIdentity::of(self.summary_path);
            for (name, r) in log.stages.iter_mut() {
                if writes_models(name) {
                    r.summary = summary;
                }
            }
        } else {
            record.database = FileIdentity::of(self.database);
        }
        save_log(log, self.log_path)
    }
}

/// Before matching again: no pair of an earlier matching survives (the new options may select
/// other pairs), so the verified pairs are exactly this run's.
fn clear_matches(database: &Path) -> anyhow::Result<()> {
    let mut db = endosfm_colmap::Database::open(database)
        .with_context(|| format!("opening database {}", database.display()))?;
    db.write(|w| w.clear_matches())?;
    Ok(())
}

/// Adds the time of every stage, and localisation's counts when it ran, to the mapper's
/// summary.json.
fn add_stage_times(
    summary: &Path,
    times: &BTreeMap<String, f64>,
    localise_json: &Path,
) -> anyhow::Result<()> {
    let mut value: serde_json::Value = match std::fs::read_to_string(summary) {
        Ok(text) => serde_json::from_str(&text).unwrap_or_else(|_| serde_json::json!({})),
        Err(_) => serde_json::json!({}),
    };
    if let Some(obj) = value.as_object_mut() {
        obj.insert("stages".into(), serde_json::to_value(times)?);
        if let Some(device) = summary
            .parent()
            .and_then(|d| extract::device_record(&d.join("database.db")))
        {
            obj.insert("extract".into(), device);
        }
        if times.contains_key("localise_s") {
            let counts = std::fs::read_to_string(localise_json)
                .ok()
                .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok());
            if let Some(mut counts) = counts {
                if let Some(c) = counts.as_object_mut() {
                    // Per frame it is in frames.csv; the summary keeps the counts.
                    c.remove("localised_frames");
                }
                obj.insert("localise".into(), counts);
            }
        }
    }
    crate::commands::write_atomically(
        summary,
        (serde_json::to_string_pretty(&value)? + "\n").as_bytes(),
    )
}

/// Checks `args`' stage options the way `run` parses them (stage names, flags, value types),
/// without touching the input or OUT: `endosfm batch` validates a whole manifest with it before
/// any job runs.
pub fn check_options(args: &Args) -> anyhow::Result<()> {
    let flags = stage_flags(args)?;
    let (input, db, out) = (
        args.input.as_os_str(),
        OsStr::new("database.db"),
        args.out.as_os_str(),
    );
    let dash_db = OsStr::new("--database");
    parse_stage::<extract::Args>("extract", &flags["extract"].argv(&[input, dash_db, db]))?;
    parse_stage::<matching::Args>("match", &flags["match"].argv(&[dash_db, db]))?;
    parse_stage::<refine::Args>("refine", &flags["refine"].argv(&[input, dash_db, db]))?;
    parse_stage::<map::Args>(
        "map",
        &flags["map"].argv(&[dash_db, db, OsStr::new("--out"), out]),
    )?;
    let localise_args: localise::Args = parse_stage(
        "localise",
        &flags["localise"].argv(&[db, OsStr::new("--sparse"), out]),
    )?;
    localise::check(&localise_args)?;
    Ok(())
}

/// Whether `args.out` holds a finished run of exactly this input, these options and this seed,
/// with the database and models it left still in place: a run that `run` would skip entirely.
/// Reads stages.json and fingerprints the source (a few MiB), nothing more; takes no lock.
pub fn is_up_to_date(args: &Args, global: &GlobalArgs) -> anyhow::Result<bool> {
    if let Some(ranges) = crate::commands::chunked::plan(args)? {
        return crate::commands::chunked::is_up_to_date(args, &ranges, global);
    }
    let Loaded::Log(log) = load_log(&args.out.join("stages.json")) else {
        return Ok(false);
    };
    let (_, records) = stage_records(&args.input, &stage_flags(args)?, global.seed)?;
    for (stage, new) in STAGES.iter().zip(&records) {
        let Some(old) = log.stages.get(*stage) else {
            return Ok(false);
        };
        if old.state != "finished" || old.fingerprint != new.fingerprint {
            return Ok(false);
        }
    }
    let database = args.out.join("database.db");
    let left = STAGES
        .iter()
        .rev()
        .find_map(|s| log.stages.get(*s).and_then(|r| r.database));
    let summary = log.stages.get("localise").and_then(|r| r.summary);
    Ok(left.is_some()
        && left == FileIdentity::of(&database)
        && args.out.join("sparse").is_dir()
        && summary.is_some()
        && summary == FileIdentity::of(&args.out.join("summary.json")))
}

/// A mapper that found no model, explained by the run's frame files: how many frames frame
/// selection kept and why it dropped the others (and, when the mapper was given an image list,
/// the keyframes, how many it named), so that a black, static or featureless video ends with its
/// reason, not just "no model".
fn with_frames_note(e: anyhow::Error, database: &Path, image_list: Option<&Path>) -> anyhow::Error {
    let out = database.parent().unwrap_or(Path::new("."));
    match frames_note(out, image_list) {
        Some(note) if e.chain().any(|c| c.is::<map::NoModel>()) => e.context(note),
        _ => e,
    }
}

fn frames_note(out: &Path, image_list: Option<&Path>) -> Option<String> {
    let counts = endosfm_eval::report_page::selection_counts(out).ok()??;
    let mut note = format!(
        "frame selection kept {} of {} decoded frames",
        counts.kept, counts.decoded
    );
    if !counts.dropped.is_empty() {
        let why: Vec<String> = counts
            .dropped
            .iter()
            .map(|(r, n)| format!("{n} {r}"))
            .collect();
        note += &format!(" (dropped: {})", why.join(", "));
    }
    let keyframes = image_list.filter(|l| *l == keyframe_list(out));
    let files = match keyframes.map(std::fs::read_to_string) {
        Some(Ok(list)) => {
            let n = list.lines().filter(|l| !l.trim().is_empty()).count();
            note += &format!("; {n} keyframes");
            if n == 0 {
                note += " (matching verified no pair of frames)";
            }
            "frames.csv and keyframes.csv give each frame's reason and role"
        }
        _ => "frames.csv gives each frame's reason",
    };
    Some(format!("{note}; {files} in {}", out.display()))
}
