//! `endosfm reconstruct`: the whole pipeline on a video or a folder of frames — decode, select,
//! mask, extract (`endosfm extract`), match and verify (`endosfm match`), refine the matched
//! keypoints (`endosfm refine`), map (`endosfm map`) — into
//! one output folder that COLMAP users can open (database.db, sparse/N/).
//!
//! Every stage is the corresponding subcommand, run with arguments assembled from, in increasing
//! priority: the stage defaults, a TOML config file (`[extract]`, `[match]`, `[refine]`, `[map]` tables whose keys
//! are the stage's long flag names), this command's own flags, and `--set STAGE.FLAG=VALUE`.
//! Resumable: `OUT/stages.json` records each finished stage with the arguments it ran with, and a
//! rerun skips every stage whose arguments (and those of the stages before it) are unchanged;
//! extraction itself resumes at the first frame without features. Keypoint refinement and point
//! colours each decode the input again, streamed, with extraction's decode options (point colours
//! from `map.image-path` instead when given).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context};

use crate::commands::{extract, map, matching, refine, UsageError};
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
Config file: TOML with [extract], [match], [refine] and [map] tables; keys are the stages' long flags, e.g.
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
    /// Stage options from a TOML file ([extract], [match], [refine], [map] tables of long flag names).
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// One stage option, e.g. `extract.max-keypoints=2000` or `map.min-model-size=5` (repeatable).
    #[arg(long = "set", value_name = "STAGE.FLAG=VALUE")]
    pub set: Vec<String>,
    /// Rerun every stage even when stages.json says it is finished.
    #[arg(long)]
    pub force: bool,
}

/// The three stages in order, with the subcommand name each one is.
const STAGES: [&str; 4] = ["extract", "match", "refine", "map"];

/// Parses `argv` as the arguments of a subcommand whose clap `Args` type is `T`.
fn parse_stage<T: clap::Args>(stage: &'static str, argv: &[String]) -> anyhow::Result<T> {
    let command = T::augment_args(clap::Command::new(stage).no_binary_name(true));
    let matches = command
        .try_get_matches_from(argv)
        .map_err(|e| UsageError(format!("options of stage '{stage}': {}", e.render())))?;
    T::from_arg_matches(&matches)
        .map_err(|e| UsageError(format!("options of stage '{stage}': {e}")).into())
}

/// Flag/value pairs of one stage, later insertions overriding earlier ones.
#[derive(Debug, Default, Clone)]
struct StageFlags(BTreeMap<String, Vec<String>>);

impl StageFlags {
    fn set(&mut self, flag: &str, value: Option<String>) {
        self.0.insert(flag.to_string(), value.into_iter().collect());
    }
    fn set_switch(&mut self, flag: &str, on: bool) {
        if on {
            self.0.insert(flag.to_string(), vec![]);
        } else {
            self.0.remove(flag);
        }
    }
    fn argv(&self, positional: &[String]) -> Vec<String> {
        let mut v: Vec<String> = positional.to_vec();
        for (flag, values) in &self.0 {
            if values.is_empty() {
                v.push(format!("--{flag}"));
            }
            for value in values {
                v.push(format!("--{flag}"));
                v.push(value.clone());
            }
        }
        v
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
            flags.0.insert(key.to_string(), values);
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
    if let Some(path) = &args.config {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("reading config {}", path.display()))?;
        let table: toml::Table = text
            .parse()
            .with_context(|| format!("parsing config {}", path.display()))?;
        for (section, value) in &table {
            let Some(flags) = stages.get_mut(section.as_str()) else {
                bail!(
                    "{}: unknown section [{section}] (expected [extract], [match], [refine] or [map])",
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
        extract.set("ort-lib", Some(p.display().to_string()));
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
                "--set {item}: unknown stage '{stage}' (extract, match, refine or map)"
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

/// What has run in OUT, read from and written to OUT/stages.json.
#[derive(Debug, Default, serde::Serialize, serde::Deserialize)]
struct StageLog {
    /// Per stage: the argument vector it finished with, and its wall time.
    finished: BTreeMap<String, FinishedStage>,
}

#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
struct FinishedStage {
    argv: Vec<String>,
    seconds: f64,
}

impl StageLog {
    fn load(path: &Path) -> Self {
        std::fs::read_to_string(path)
            .ok()
            .and_then(|t| serde_json::from_str(&t).ok())
            .unwrap_or_default()
    }
    fn save(&self, path: &Path) -> anyhow::Result<()> {
        let tmp = path.with_extension("json.tmp");
        std::fs::write(&tmp, serde_json::to_string_pretty(self)?)
            .with_context(|| format!("writing {}", tmp.display()))?;
        std::fs::rename(&tmp, path).with_context(|| format!("writing {}", path.display()))
    }
}

pub fn run(args: Args, global: &GlobalArgs) -> anyhow::Result<()> {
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
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let flags = stage_flags(&args)?;
    let database = args.out.join("database.db");
    let input = args.input.display().to_string();
    let db = database.display().to_string();
    let out = args.out.display().to_string();
    let argv: BTreeMap<&str, Vec<String>> = [
        (
            "extract",
            flags["extract"].argv(&[input, "--database".into(), db.clone()]),
        ),
        (
            "match",
            flags["match"].argv(&["--database".into(), db.clone()]),
        ),
        (
            "refine",
            flags["refine"].argv(&[
                args.input.display().to_string(),
                "--database".into(),
                db.clone(),
            ]),
        ),
        (
            "map",
            flags["map"].argv(&["--database".into(), db, "--out".into(), out]),
        ),
    ]
    .into_iter()
    .collect();
    // Parse every stage's arguments before running anything, so a typo fails at once.
    let extract_args: extract::Args = parse_stage("extract", &argv["extract"])?;
    let match_args: matching::Args = parse_stage("match", &argv["match"])?;
    let mut refine_args: refine::Args = parse_stage("refine", &argv["refine"])?;
    let mut map_args: map::Args = parse_stage("map", &argv["map"])?;
    // Refinement decodes the input again: with extraction's decode options and mask it sees
    // exactly the frames the keypoints came from.
    refine_args.decode = Some(extract::decode_options(&extract_args)?);
    refine_args.mask = extract_args.mask.clone();
    if map_args.image_path.is_none() {
        // Point colours from a second decode of the input: extraction keeps no frames on disk,
        // and decoding again (streamed, only up to the last registered frame) costs far less
        // than storing every frame, while giving exactly the frames the keypoints came from.
        map_args.decode_colors =
            Some((args.input.clone(), extract::decode_options(&extract_args)?));
    }

    let log_path = args.out.join("stages.json");
    let mut log = if args.force {
        StageLog::default()
    } else {
        StageLog::load(&log_path)
    };
    let mut rerun_rest = !database.is_file();
    let mut times = BTreeMap::new();
    let mut run_stage =
        |name: &str, f: &mut dyn FnMut() -> anyhow::Result<()>| -> anyhow::Result<()> {
            let unchanged = log.finished.get(name).is_some_and(|s| s.argv == argv[name]);
            if unchanged && !rerun_rest {
                tracing::info!("{name}: finished earlier with the same options, skipped");
                times.insert(format!("{name}_s"), log.finished[name].seconds);
                return Ok(());
            }
            rerun_rest = true;
            log.finished.remove(name);
            let t = Instant::now();
            f().with_context(|| format!("stage '{name}'"))?;
            let seconds = t.elapsed().as_secs_f64();
            times.insert(format!("{name}_s"), seconds);
            log.finished.insert(
                name.to_string(),
                FinishedStage {
                    argv: argv[name].clone(),
                    seconds,
                },
            );
            log.save(&log_path)
        };
    let mut extract_args = Some(extract_args);
    run_stage("extract", &mut || {
        extract::run(extract_args.take().expect("runs once"), global)
    })?;
    let mut match_args = Some(match_args);
    run_stage("match", &mut || {
        matching::run(match_args.take().expect("runs once"), global)
    })?;
    let mut refine_args = Some(refine_args);
    run_stage("refine", &mut || {
        refine::run(refine_args.take().expect("runs once"), global)
    })?;
    let mut map_args = Some(map_args);
    let mapped = run_stage("map", &mut || {
        map::run(map_args.take().expect("runs once"), global)
    });
    // The time per stage goes into the mapper's summary.json, also when mapping found no model.
    add_stage_times(&args.out.join("summary.json"), &times)?;
    mapped?;
    tracing::info!(
        "done: {} (COLMAP database), {} (models)",
        args.out.join("database.db").display(),
        args.out.join("sparse").display()
    );
    Ok(())
}

/// The decode options `extract` uses for these arguments (the same frames, names and geometry).
fn add_stage_times(summary: &Path, times: &BTreeMap<String, f64>) -> anyhow::Result<()> {
    let mut value: serde_json::Value = match std::fs::read_to_string(summary) {
        Ok(text) => serde_json::from_str(&text).unwrap_or_else(|_| serde_json::json!({})),
        Err(_) => serde_json::json!({}),
    };
    if let Some(obj) = value.as_object_mut() {
        obj.insert("stages".into(), serde_json::to_value(times)?);
    }
    std::fs::write(summary, serde_json::to_string_pretty(&value)? + "\n")
        .with_context(|| format!("writing {}", summary.display()))
}
