use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use crate::error::{Result, VideoError};

/// Paths of the two ffmpeg executables this crate runs.
///
/// Search order: the environment variables `ENDOSFM_FFMPEG` / `ENDOSFM_FFPROBE`; then `.endosfm/bin/`
/// in the current executable's directory or any directory above it (where `scripts/setup.sh`
/// installs a static build); then `PATH`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FfmpegTools {
    /// The `ffmpeg` binary.
    pub ffmpeg: PathBuf,
    /// The `ffprobe` binary.
    pub ffprobe: PathBuf,
}

impl FfmpegTools {
    /// Locates both tools (see the module docs for the search order) and checks that they start.
    pub fn locate() -> Result<FfmpegTools> {
        Ok(FfmpegTools {
            ffmpeg: locate_tool("ffmpeg", "FFMPEG")?,
            ffprobe: locate_tool("ffprobe", "FFPROBE")?,
        })
    }
}

fn locate_tool(name: &'static str, env: &'static str) -> Result<PathBuf> {
    locate_tool_in(
        name,
        env,
        std::env::var_os(format!("ENDOSFM_{env}")),
        std::env::current_exe().ok(),
        std::env::var_os("PATH"),
    )
}

/// The search itself, on explicit inputs so that tests need not change the process environment.
fn locate_tool_in(
    name: &'static str,
    env: &'static str,
    env_value: Option<std::ffi::OsString>,
    exe: Option<PathBuf>,
    path_var: Option<std::ffi::OsString>,
) -> Result<PathBuf> {
    let mut tried = Vec::new();
    let var = format!("ENDOSFM_{env}");
    if let Some(p) = env_value.filter(|v| !v.is_empty()) {
        let p = PathBuf::from(p);
        // A set variable is an explicit choice: do not silently fall back to something else.
        if runs(&p) {
            return Ok(p);
        }
        return Err(VideoError::ToolMissing {
            tool: name,
            env,
            tried: format!("{var}={} (does not run)", p.display()),
        });
    }
    if let Some(exe) = exe {
        let mut dir = exe.parent().map(Path::to_path_buf);
        while let Some(d) = dir {
            let candidate = d.join(".endosfm").join("bin").join(name);
            if candidate.is_file() {
                if runs(&candidate) {
                    return Ok(candidate);
                }
                tried.push(format!("{} (does not run)", candidate.display()));
            }
            dir = d.parent().map(Path::to_path_buf);
        }
        tried.push(format!(".endosfm/bin/{name} above {}", exe.display()));
    }
    if let Some(path) = path_var {
        for d in std::env::split_paths(&path) {
            let candidate = d.join(name);
            if candidate.is_file() && runs(&candidate) {
                return Ok(candidate);
            }
        }
    }
    tried.push("PATH".to_string());
    Err(VideoError::ToolMissing {
        tool: name,
        env,
        tried: tried.join(", "),
    })
}

fn runs(p: &Path) -> bool {
    Command::new(p)
        .arg("-version")
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .map(|s| s.success())
        .unwrap_or(false)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn explicit_variable_that_does_not_run_is_an_error_naming_it() {
        let err = locate_tool_in(
            "ffmpeg",
            "FFMPEG",
            Some("/nonexistent/ffmpeg".into()),
            None,
            std::env::var_os("PATH"),
        )
        .unwrap_err();
        let msg = err.to_string();
        assert!(msg.contains("ENDOSFM_FFMPEG=/nonexistent/ffmpeg"), "{msg}");
        assert!(msg.contains("apt-get install ffmpeg"), "{msg}");
    }

    #[test]
    fn missing_everywhere_lists_what_was_tried() {
        let dir = tempfile::tempdir().unwrap();
        let exe = dir.path().join("a").join("b").join("endosfm");
        let err = locate_tool_in(
            "ffprobe",
            "FFPROBE",
            None,
            Some(exe),
            Some(dir.path().as_os_str().to_owned()),
        )
        .unwrap_err();
        assert!(matches!(
            err,
            VideoError::ToolMissing {
                tool: "ffprobe",
                ..
            }
        ));
        assert!(err.to_string().contains("PATH"));
    }

    #[test]
    fn finds_workspace_local_bin_above_the_executable() {
        // A shell script standing in for ffmpeg: it only has to answer `-version` with success.
        let dir = tempfile::tempdir().unwrap();
        let bin = dir.path().join(".endosfm").join("bin");
        std::fs::create_dir_all(&bin).unwrap();
        let fake = bin.join("ffmpeg");
        std::fs::write(&fake, "#!/bin/sh\nexit 0\n").unwrap();
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            std::fs::set_permissions(&fake, std::fs::Permissions::from_mode(0o755)).unwrap();
        }
        let exe = dir.path().join("target").join("debug").join("endosfm");
        let found = locate_tool_in("ffmpeg", "FFMPEG", None, Some(exe), None).unwrap();
        assert_eq!(found, fake);
    }
}
