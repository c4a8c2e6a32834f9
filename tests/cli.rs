//! The built binary's command-line contract: help, usage errors and exit codes.

use std::process::Command;

fn endosfm() -> Command {
    Command::new(env!("CARGO_BIN_EXE_endosfm"))
}

const SUBCOMMANDS: [&str; 12] = [
    "reconstruct",
    "extract",
    "match",
    "refine",
    "map",
    "export",
    "compare",
    "eval",
    "scene",
    "db",
    "ply",
    "model",
];

#[test]
fn help_lists_every_subcommand_with_a_line_each() {
    let out = endosfm().arg("--help").output().unwrap();
    assert!(out.status.success());
    let text = String::from_utf8(out.stdout).unwrap();
    for sub in SUBCOMMANDS {
        assert!(
            text.lines()
                .any(|l| l.trim_start().starts_with(sub) && l.trim().len() > sub.len() + 5),
            "`endosfm --help` does not describe '{sub}':\n{text}"
        );
    }
    for flag in ["--verbose", "--quiet", "--threads", "--seed"] {
        assert!(
            text.contains(flag),
            "global flag {flag} missing from --help"
        );
    }
}

#[test]
fn every_subcommand_has_help_with_examples() {
    for sub in SUBCOMMANDS {
        let out = endosfm().args([sub, "--help"]).output().unwrap();
        assert!(out.status.success(), "endosfm {sub} --help failed");
        let text = String::from_utf8(out.stdout).unwrap();
        assert!(
            text.contains("Examples:"),
            "endosfm {sub} --help has no examples:\n{text}"
        );
        assert!(
            text.contains(&format!("endosfm {sub}")),
            "examples of {sub} do not show the command:\n{text}"
        );
    }
}

#[test]
fn version_names_the_commit_the_binary_was_built_from() {
    let out = endosfm().arg("--version").output().unwrap();
    assert!(out.status.success());
    let text = String::from_utf8_lossy(&out.stdout);
    let head = Command::new("git")
        .args(["rev-parse", "--short=7", "HEAD"])
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .ok()
        .filter(|o| o.status.success())
        .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string());
    let expected = format!("(commit {}", head.as_deref().unwrap_or("unknown"));
    assert!(
        text.starts_with(&format!("endosfm {} ", env!("CARGO_PKG_VERSION")))
            && text.contains(&expected),
        "`endosfm --version` is {text:?}, expected it to name {expected:?}"
    );
}

#[test]
fn unknown_subcommand_is_a_usage_error() {
    let out = endosfm().arg("frobnicate").output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("frobnicate"));
}

#[test]
fn bad_flag_value_is_a_usage_error() {
    let out = endosfm()
        .args(["--threads", "many", "scene", "list"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
}

#[test]
fn missing_input_file_exits_1_and_names_the_file() {
    let missing = "/nonexistent/dir/missing_input.db";
    for args in [
        vec!["db", "info", missing],
        vec!["ply", "inspect", "/nonexistent/dir/missing_input.ply"],
    ] {
        let out = endosfm().args(&args).output().unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(1), "{args:?}: {stderr}");
        assert!(
            stderr.contains("missing_input"),
            "{args:?}: error does not name the file: {stderr}"
        );
        assert!(!stderr.contains("panicked"), "{args:?} panicked: {stderr}");
    }
}
