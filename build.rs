//! Records the git commit the `endosfm` binary is built from, so that `endosfm --version`, and
//! the benchmark reports that quote it, name the code that produced a result. "-dirty" marks a
//! build whose tracked files differed from that commit when this script last ran (it reruns
//! when HEAD, the branch or the index change). Outside a git checkout the commit is "unknown".
use std::process::Command;

fn git(args: &[&str]) -> Option<String> {
    let out = Command::new("git").args(args).output().ok()?;
    out.status
        .success()
        .then(|| String::from_utf8_lossy(&out.stdout).trim().to_string())
}

fn main() {
    let commit = git(&["rev-parse", "--short=7", "HEAD"]).unwrap_or_else(|| "unknown".into());
    let dirty =
        git(&["status", "--porcelain", "--untracked-files=no"]).is_some_and(|s| !s.is_empty());
    let suffix = if dirty { "-dirty" } else { "" };
    println!("cargo:rustc-env=ENDOSFM_COMMIT={commit}{suffix}");
    if let Some(dir) = git(&["rev-parse", "--git-dir"]) {
        let mut watched = vec!["HEAD".to_string(), "index".into(), "packed-refs".into()];
        watched.extend(git(&["symbolic-ref", "-q", "HEAD"]));
        // Only files that exist: cargo would rerun this script on every build for a missing one.
        for f in watched {
            let path = format!("{dir}/{f}");
            if std::path::Path::new(&path).exists() {
                println!("cargo:rerun-if-changed={path}");
            }
        }
    }
    println!("cargo:rerun-if-changed=build.rs");
}
