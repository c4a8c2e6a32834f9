//! One module per subcommand: its clap arguments (with examples in `--help`) and its `run`.

pub mod batch;
pub mod chunked;
pub mod compare;
pub mod db;
pub mod eval;
pub mod eval_matches;
pub mod export;
pub mod extract;
pub mod localise;
pub mod map;
pub mod matching;
pub mod merge;
pub mod model;
pub mod ply;
pub mod reconstruct;
pub mod refine;
pub mod scene;
pub mod view;

use crate::{Command, GlobalArgs};

/// A usage error found after parsing (e.g. two options that contradict each other). Exit code 2.
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct UsageError(pub String);

pub fn run(command: Command, global: &GlobalArgs) -> anyhow::Result<()> {
    match command {
        Command::Reconstruct(args) => reconstruct::run(args, global),
        Command::Extract(args) => extract::run(args, global),
        Command::Match(args) => matching::run(args, global),
        Command::Refine(args) => refine::run(args, global),
        Command::Map(args) => map::run(args, global),
        Command::Localise(args) => localise::run(args, global),
        Command::Export(args) => export::run(args, global),
        Command::Compare(args) => compare::run(args, global),
        Command::Eval(args) => eval::run(args, global),
        Command::Scene(args) => scene::run(args, global),
        Command::Db(args) => db::run(args, global),
        Command::Ply(args) => ply::run(args, global),
        Command::Model(args) => model::run(args, global),
        Command::View(args) => view::run(args, global),
        Command::Batch(args) => batch::run(args, global),
    }
}

/// Writes `bytes` to `path` through a temporary file in the same folder and a rename, so that a
/// reader (or a run after a kill) sees the old file or the new one, never half of one.
pub fn write_atomically(path: &std::path::Path, bytes: &[u8]) -> anyhow::Result<()> {
    use anyhow::Context;
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(format!(".tmp-{}", std::process::id()));
    let tmp = std::path::PathBuf::from(tmp);
    std::fs::write(&tmp, bytes).with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("writing {}", path.display()))
}

/// 2 for usage errors, 1 for everything else (bad input, I/O).
pub fn exit_code(error: &anyhow::Error) -> u8 {
    // Anywhere in the chain: a stage of `reconstruct` wraps its usage errors in context.
    if error.chain().any(|e| e.is::<UsageError>()) {
        2
    } else {
        1
    }
}
