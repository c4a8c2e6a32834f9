//! The Slurm engine: one job-array script (DIR/slurm/batch.sbatch) whose task i runs
//! `endosfm batch job DIR --index i` (whole videos and chunks), and one script per chunked
//! video's merge (DIR/slurm/merge-<video>.sbatch) submitted with `--dependency=afterok` on its
//! chunks' tasks; `squeue` says which are still queued or running. Slurm schedules; the files in
//! DIR carry everything else.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::process::Command;

use anyhow::{bail, Context};

use crate::commands::UsageError;

/// Per-task resources (`--cpus-per-task`, `--mem`, `--time`, `--partition`).
#[derive(Debug, Clone, PartialEq)]
pub struct Resources {
    pub cpus: u32,
    pub mem: String,
    pub time: String,
    pub partition: Option<String>,
}

/// Checks a Slurm time limit: MM, MM:SS, HH:MM:SS, D-HH, D-HH:MM or D-HH:MM:SS.
pub fn check_time(t: &str) -> Result<(), UsageError> {
    let (days, rest) = match t.split_once('-') {
        Some((d, r)) => (Some(d), r),
        None => (None, t),
    };
    let parts: Vec<&str> = rest.split(':').collect();
    let numeric = |s: &str| !s.is_empty() && s.bytes().all(|b| b.is_ascii_digit());
    let ok = days.is_none_or(numeric)
        && parts.iter().all(|p| numeric(p))
        && (1..=3).contains(&parts.len());
    if ok {
        Ok(())
    } else {
        Err(UsageError(format!(
            "time '{t}': expected a Slurm time limit such as 02:00:00, 90 or 1-12:00:00"
        )))
    }
}

/// Checks a Slurm memory size: a whole number with an optional K, M, G or T suffix.
pub fn check_mem(m: &str) -> Result<(), UsageError> {
    let digits = m.trim_end_matches(['K', 'M', 'G', 'T', 'k', 'm', 'g', 't']);
    if !digits.is_empty()
        && digits.bytes().all(|b| b.is_ascii_digit())
        && m.len() - digits.len() <= 1
    {
        Ok(())
    } else {
        Err(UsageError(format!(
            "mem '{m}': expected a size such as 8G or 16000M"
        )))
    }
}

/// Seconds as a Slurm time limit (D-HH:MM:SS).
pub fn format_time(seconds: u64) -> String {
    let (d, h, m, s) = (
        seconds / 86_400,
        seconds % 86_400 / 3600,
        seconds % 3600 / 60,
        seconds % 60,
    );
    if d > 0 {
        format!("{d}-{h:02}:{m:02}:{s:02}")
    } else {
        format!("{h:02}:{m:02}:{s:02}")
    }
}

/// `--array` of these indices: `0-3` when contiguous, else `2,5,7`.
pub fn array_spec(indices: &[usize]) -> String {
    let contiguous = indices.windows(2).all(|w| w[1] == w[0] + 1);
    match (indices.first(), indices.last()) {
        (Some(a), Some(b)) if contiguous && indices.len() > 1 => format!("{a}-{b}"),
        _ => indices
            .iter()
            .map(usize::to_string)
            .collect::<Vec<_>>()
            .join(","),
    }
}

/// A word safe in `sh` as it is.
fn sh_quote(s: &str) -> String {
    format!("'{}'", s.replace('\'', r"'\''"))
}

fn utf8(p: &Path) -> anyhow::Result<&str> {
    p.to_str().with_context(|| {
        format!(
            "{}: the Slurm engine needs UTF-8 paths (job scripts are text)",
            p.display()
        )
    })
}

/// What a script runs: array task i runs job i of DIR/batch.json, a single job its one index.
#[derive(Debug, Clone, Copy)]
pub enum Target<'a> {
    Array(&'a [usize]),
    Single(usize),
}

impl Target<'_> {
    /// Slurm's `--output` file pattern in DIR/slurm.
    fn output_pattern(self) -> &'static str {
        match self {
            Target::Array(_) => "%A_%a.out",
            Target::Single(_) => "%j.out",
        }
    }
}

/// The job script of `target` with this executable.
pub fn script(
    exe: &Path,
    dir: &Path,
    target: Target,
    res: &Resources,
    verbosity: &[&str],
) -> anyhow::Result<String> {
    let slurm = dir.join("slurm");
    let mut s = String::from("#!/bin/sh\n");
    match target {
        Target::Array(indices) => {
            s += "#SBATCH --job-name=endosfm-batch\n";
            s += &format!("#SBATCH --array={}\n", array_spec(indices));
        }
        Target::Single(_) => s += "#SBATCH --job-name=endosfm-merge\n",
    }
    s += "#SBATCH --ntasks=1\n";
    s += &format!("#SBATCH --cpus-per-task={}\n", res.cpus);
    s += &format!("#SBATCH --mem={}\n", res.mem);
    s += &format!("#SBATCH --time={}\n", res.time);
    if let Some(p) = &res.partition {
        s += &format!("#SBATCH --partition={p}\n");
    }
    s += &format!(
        "#SBATCH --output={}/{}\n",
        utf8(&slurm)?,
        target.output_pattern()
    );
    s += "# Written by `endosfm batch run`: it runs job i of DIR/batch.json (array task i, or\n";
    s += "# the index below) and writes DIR/<name>/job.json. `endosfm batch status DIR` reads them.\n";
    let mut cmd = vec![sh_quote(utf8(exe)?)];
    cmd.extend(verbosity.iter().map(|v| v.to_string()));
    cmd.push("--threads".into());
    cmd.push("\"${SLURM_CPUS_PER_TASK:-1}\"".into());
    cmd.extend(["batch".into(), "job".into(), sh_quote(utf8(dir)?)]);
    cmd.push("--index".into());
    cmd.push(match target {
        Target::Array(_) => "\"$SLURM_ARRAY_TASK_ID\"".into(),
        Target::Single(i) => i.to_string(),
    });
    s += &format!("exec {}\n", cmd.join(" "));
    Ok(s)
}

fn run_tool(cmd: &mut Command) -> anyhow::Result<std::process::Output> {
    let name = cmd.get_program().to_string_lossy().into_owned();
    cmd.output().with_context(|| {
        format!("running {name}: is Slurm installed here (sbatch, squeue, scontrol on PATH)?")
    })
}

fn stderr_line(out: &std::process::Output) -> String {
    String::from_utf8_lossy(&out.stderr)
        .lines()
        .next()
        .unwrap_or("")
        .trim()
        .to_string()
}

/// Submits `script` of `target` held (`sbatch --parsable --hold`), to start only after every job
/// of `after` ended well (`--dependency=afterok`; Slurm cancels it if one failed); returns its
/// job id. `--output` is given on the command line too: `#SBATCH` lines cannot quote a path with
/// spaces.
pub fn submit_held(
    script: &Path,
    dir: &Path,
    target: Target,
    after: &[String],
) -> anyhow::Result<String> {
    let mut output = std::ffi::OsString::from("--output=");
    output.push(dir.join("slurm").join(target.output_pattern()));
    let mut cmd = Command::new("sbatch");
    cmd.args(["--parsable", "--hold"]).arg(output);
    if !after.is_empty() {
        cmd.arg(format!("--dependency=afterok:{}", after.join(":")));
        cmd.arg("--kill-on-invalid-dep=yes");
    }
    let out = run_tool(cmd.arg(script))?;
    if !out.status.success() {
        bail!(
            "sbatch {} failed ({}): {}",
            script.display(),
            out.status,
            stderr_line(&out)
        );
    }
    let text = String::from_utf8_lossy(&out.stdout);
    // `--parsable`: "ID" or "ID;CLUSTER".
    let id = text.trim().split(';').next().unwrap_or("").to_string();
    if id.is_empty() || !id.bytes().all(|b| b.is_ascii_digit()) {
        bail!(
            "sbatch {}: unexpected answer '{}'",
            script.display(),
            text.trim()
        );
    }
    Ok(id)
}

/// Releases a held job (`scontrol release`).
pub fn release(id: &str) -> anyhow::Result<()> {
    let out = run_tool(Command::new("scontrol").args(["release", id]))?;
    if !out.status.success() {
        bail!(
            "scontrol release {id} failed ({}): {}",
            out.status,
            stderr_line(&out)
        );
    }
    Ok(())
}

/// Cancels a job (after a failed release).
pub fn cancel(id: &str) {
    let _ = Command::new("scancel").arg(id).output();
}

/// The tasks of array `id` that Slurm still has queued or running, as "ID_INDEX" (empty once
/// the array has ended, also when Slurm has already forgotten it).
pub fn live_tasks(id: &str) -> anyhow::Result<BTreeSet<String>> {
    let out = run_tool(Command::new("squeue").args(["-h", "-r", "-o", "%i", "-j", id]))?;
    if !out.status.success() {
        let err = String::from_utf8_lossy(&out.stderr);
        if err.contains("Invalid job id") {
            return Ok(BTreeSet::new());
        }
        bail!(
            "squeue -j {id} failed ({}): {}",
            out.status,
            stderr_line(&out)
        );
    }
    Ok(String::from_utf8_lossy(&out.stdout)
        .lines()
        .map(str::trim)
        .filter(|l| !l.is_empty())
        .map(str::to_string)
        .collect())
}

/// Where Slurm writes the output of task `index` of array `id`, or of job `id` (no index).
pub fn task_output(dir: &Path, id: &str, index: Option<usize>) -> PathBuf {
    dir.join("slurm").join(match index {
        Some(i) => format!("{id}_{i}.out"),
        None => format!("{id}.out"),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn arrays_times_and_sizes() {
        assert_eq!(array_spec(&[0, 1, 2]), "0-2");
        assert_eq!(array_spec(&[2, 5]), "2,5");
        assert_eq!(array_spec(&[3]), "3");
        assert_eq!(format_time(3_725), "01:02:05");
        assert_eq!(format_time(90_000), "1-01:00:00");
        for ok in ["02:00:00", "90", "1-12:00:00", "10:00", "2-3"] {
            assert!(check_time(ok).is_ok(), "{ok}");
        }
        for bad in ["", "2h", "1:2:3:4", "-1", "a-02:00"] {
            assert!(check_time(bad).is_err(), "{bad}");
        }
        for ok in ["8G", "16000M", "1024", "2t"] {
            assert!(check_mem(ok).is_ok(), "{ok}");
        }
        for bad in ["", "8GB", "G", "8.5G"] {
            assert!(check_mem(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn the_script_runs_one_job_per_task() {
        let res = Resources {
            cpus: 4,
            mem: "8G".into(),
            time: "01:00:00".into(),
            partition: Some("cpu".into()),
        };
        let s = script(
            Path::new("/opt/endosfm"),
            Path::new("/data/it's"),
            Target::Array(&[2, 5]),
            &res,
            &["-q"],
        )
        .unwrap();
        assert!(s.contains("#SBATCH --array=2,5\n"), "{s}");
        assert!(s.contains("#SBATCH --cpus-per-task=4\n#SBATCH --mem=8G\n#SBATCH --time=01:00:00\n#SBATCH --partition=cpu\n"), "{s}");
        assert!(
            s.contains("#SBATCH --output=/data/it's/slurm/%A_%a.out\n"),
            "{s}"
        );
        assert!(s.ends_with("exec '/opt/endosfm' -q --threads \"${SLURM_CPUS_PER_TASK:-1}\" batch job '/data/it'\\''s' --index \"$SLURM_ARRAY_TASK_ID\"\n"), "{s}");
        let m = script(
            Path::new("/opt/endosfm"),
            Path::new("/data"),
            Target::Single(7),
            &res,
            &[],
        )
        .unwrap();
        assert!(!m.contains("--array"), "{m}");
        assert!(m.contains("#SBATCH --output=/data/slurm/%j.out\n"), "{m}");
        assert!(m.ends_with(" batch job '/data' --index 7\n"), "{m}");
    }
}
