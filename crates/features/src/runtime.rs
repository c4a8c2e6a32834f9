//! ONNX Runtime: finding the shared library, creating the process-wide environment once, and
//! creating one session per model with a fixed number of intra-op threads.
//!
//! `ort` is built with `load-dynamic`, so no ONNX Runtime is linked at build time; the library is
//! loaded on first use. Search order (first hit wins):
//! 1. an explicit path (the `--ort-lib PATH` flag);
//! 2. the environment variable `ORT_DYLIB_PATH`;
//! 3. `.endosfm/lib/libonnxruntime.so*`, looked for in the executable's directory and each of its
//!    parents (where `scripts/setup.sh` puts it);
//! 4. `~/.local/share/endosfm/lib/libonnxruntime.so*`.

use std::path::{Path, PathBuf};
use std::sync::{Mutex, OnceLock};

use ort::session::builder::GraphOptimizationLevel;
use ort::session::Session;

/// The library file name prefix that ONNX Runtime's Linux builds use.
const LIB_PREFIX: &str = "libonnxruntime.so";

/// How to fix a missing runtime; appended to every "not found" error.
pub const RUNTIME_HINT: &str = "run scripts/setup.sh (it installs ONNX Runtime 1.31.1 into .endosfm/lib/), \
or set ORT_DYLIB_PATH=/path/to/libonnxruntime.so.1.31.1 (e.g. from the onnxruntime==1.31.1 PyPI wheel, \
onnxruntime/capi/), or pass --ort-lib PATH";

/// Errors from loading ONNX Runtime or creating a session.
#[derive(Debug, Clone, thiserror::Error)]
pub enum RuntimeError {
    /// No library was found in any searched place.
    #[error("ONNX Runtime library not found (searched: {searched}); {hint}", hint = RUNTIME_HINT)]
    NotFound {
        /// The places searched, in order.
        searched: String,
    },
    /// An explicitly named library (flag or ORT_DYLIB_PATH) does not exist.
    #[error("ONNX Runtime library '{path}' (from {source_name}) does not exist; {hint}", hint = RUNTIME_HINT)]
    MissingExplicit {
        /// The path given.
        path: PathBuf,
        /// Where it was given ("--ort-lib" or "ORT_DYLIB_PATH").
        source_name: &'static str,
    },
    /// The library exists but could not be loaded (wrong file, too old a version...).
    #[error("cannot load ONNX Runtime from '{path}': {message}; {hint}", hint = RUNTIME_HINT)]
    Load {
        /// The library path.
        path: PathBuf,
        /// ONNX Runtime's or the loader's message.
        message: String,
    },
    /// A second call asked for a different library than the one already loaded.
    #[error("ONNX Runtime is already loaded from '{loaded}'; cannot switch to '{requested}' in the same process")]
    AlreadyLoaded {
        /// The library in use.
        loaded: PathBuf,
        /// The one asked for.
        requested: PathBuf,
    },
    /// `--device cuda` and the CUDA execution provider could not be used.
    #[error("--device cuda: {message} (use --device auto to fall back to the CPU)")]
    Device {
        /// Why: the library has no CUDA provider, or registering it failed.
        message: String,
    },
    /// Creating a session from a model file failed.
    #[error("cannot create an ONNX Runtime session for '{model}': {message}")]
    Session {
        /// The model file (or a description of in-memory bytes).
        model: String,
        /// ONNX Runtime's message.
        message: String,
    },
}

/// Where the ONNX Runtime library would be looked for, in order, given an optional explicit path.
/// Entries that are directories are globbed for `libonnxruntime.so*`.
pub fn search_locations(explicit: Option<&Path>) -> Vec<(String, PathBuf)> {
    let mut out = Vec::new();
    if let Some(p) = explicit {
        out.push(("--ort-lib".to_string(), p.to_path_buf()));
    }
    if let Some(p) = std::env::var_os("ORT_DYLIB_PATH").filter(|p| !p.is_empty()) {
        out.push(("ORT_DYLIB_PATH".to_string(), PathBuf::from(p)));
    }
    if let Some(dir) = std::env::current_exe()
        .ok()
        .and_then(|e| e.parent().map(Path::to_path_buf))
    {
        for anc in dir.ancestors() {
            out.push((
                "executable's ancestors".to_string(),
                anc.join(".endosfm").join("lib"),
            ));
        }
    }
    if let Some(home) = std::env::var_os("HOME").filter(|h| !h.is_empty()) {
        out.push((
            "user data dir".to_string(),
            PathBuf::from(home).join(".local/share/endosfm/lib"),
        ));
    }
    out
}

/// The newest-named `libonnxruntime.so*` regular file in `dir` (e.g. `libonnxruntime.so.1.31.1`).
fn lib_in_dir(dir: &Path) -> Option<PathBuf> {
    let mut hits: Vec<PathBuf> = std::fs::read_dir(dir)
        .ok()?
        .filter_map(|e| e.ok())
        .map(|e| e.path())
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with(LIB_PREFIX))
                && p.is_file()
        })
        .collect();
    hits.sort();
    hits.pop()
}

/// Finds the ONNX Runtime shared library (see the module docs for the order).
pub fn find_library(explicit: Option<&Path>) -> Result<PathBuf, RuntimeError> {
    let locations = search_locations(explicit);
    let mut searched = Vec::new();
    for (source, path) in locations {
        let explicit_source = match source.as_str() {
            "--ort-lib" => Some("--ort-lib"),
            "ORT_DYLIB_PATH" => Some("ORT_DYLIB_PATH"),
            _ => None,
        };
        if let Some(source_name) = explicit_source {
            // An explicit choice that is wrong is an error, not a reason to silently use another library.
            if path.is_file() {
                return Ok(path);
            }
            if path.is_dir() {
                if let Some(p) = lib_in_dir(&path) {
                    return Ok(p);
                }
            }
            return Err(RuntimeError::MissingExplicit { path, source_name });
        }
        if let Some(p) = lib_in_dir(&path) {
            return Ok(p);
        }
        searched.push(path.display().to_string());
    }
    Err(RuntimeError::NotFound {
        searched: searched.join(", "),
    })
}

struct Loaded {
    path: PathBuf,
    env: ort::environment::Environment,
}

static RUNTIME: OnceLock<Mutex<Option<Loaded>>> = OnceLock::new();

/// The process-wide ONNX Runtime environment, loading the library on first call.
/// Later calls return the same environment; asking for a different explicit library then fails.
pub fn environment(
    explicit: Option<&Path>,
) -> Result<(ort::environment::Environment, PathBuf), RuntimeError> {
    let cell = RUNTIME.get_or_init(|| Mutex::new(None));
    let mut guard = cell.lock().unwrap_or_else(|p| p.into_inner());
    if let Some(loaded) = guard.as_ref() {
        if let Some(req) = explicit {
            let same = std::fs::canonicalize(req).ok() == std::fs::canonicalize(&loaded.path).ok();
            if !same {
                return Err(RuntimeError::AlreadyLoaded {
                    loaded: loaded.path.clone(),
                    requested: req.to_path_buf(),
                });
            }
        }
        return Ok((loaded.env.clone(), loaded.path.clone()));
    }
    let path = find_library(explicit)?;
    let builder = ort::init_from(&path).map_err(|e| RuntimeError::Load {
        path: path.clone(),
        message: e.to_string(),
    })?;
    let env = builder
        .with_name("endosfm")
        .with_telemetry(false)
        .build()
        .map_err(|e| RuntimeError::Load {
            path: path.clone(),
            message: e.to_string(),
        })?;
    tracing::debug!("ONNX Runtime loaded from {}", path.display());
    *guard = Some(Loaded {
        path: path.clone(),
        env: env.clone(),
    });
    Ok((env, path))
}

/// Where the network runs (`--device`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Device {
    /// CUDA when the library has its execution provider and it registers, else the CPU with a
    /// warning.
    Auto,
    /// The CPU provider only.
    #[default]
    Cpu,
    /// CUDA or an error.
    Cuda,
}

impl std::str::FromStr for Device {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "auto" => Ok(Device::Auto),
            "cpu" => Ok(Device::Cpu),
            "cuda" => Ok(Device::Cuda),
            _ => Err(format!("unknown device '{s}' (auto, cpu or cuda)")),
        }
    }
}

/// The execution provider of the last session created in this process ("CUDAExecutionProvider"
/// or "CPUExecutionProvider"): what `summary.json` reports.
pub fn provider_used() -> Option<&'static str> {
    *PROVIDER.lock().unwrap_or_else(|p| p.into_inner())
}

static PROVIDER: Mutex<Option<&'static str>> = Mutex::new(None);

/// Session settings.
#[derive(Debug, Clone)]
pub struct SessionOptions {
    /// Intra-op threads (the `--threads` flag); 0 means ONNX Runtime's default (all cores).
    pub intra_threads: usize,
    /// An explicit ONNX Runtime library (the `--ort-lib` flag).
    pub ort_lib: Option<PathBuf>,
    /// The execution provider asked for.
    pub device: Device,
}

impl Default for SessionOptions {
    fn default() -> Self {
        SessionOptions {
            intra_threads: 1,
            ort_lib: None,
            device: Device::Cpu,
        }
    }
}

/// Registers the CUDA execution provider on `builder` as `device` asks: `Ok(true)` when it is
/// registered, `Ok(false)` when the CPU is to be used (asked for, or `auto` without CUDA, with
/// a warning), an error for `cuda` without it.
fn register_device(
    builder: &mut ort::session::builder::SessionBuilder,
    device: Device,
) -> Result<bool, RuntimeError> {
    use ort::ep::ExecutionProvider;
    if device == Device::Cpu {
        return Ok(false);
    }
    let why = match ort::ep::CUDA::is_available() {
        Ok(false) => "this ONNX Runtime library has no CUDA execution provider (a CPU-only build; \
             the onnxruntime-gpu wheel's library has it)"
            .to_string(),
        Err(e) => format!("cannot list ONNX Runtime's execution providers: {e}"),
        Ok(true) => match ort::ep::CUDA::default().register(builder) {
            Ok(()) => return Ok(true),
            Err(e) => format!("the CUDA execution provider did not register: {e}"),
        },
    };
    if device == Device::Cuda {
        return Err(RuntimeError::Device { message: why });
    }
    // Once per process: every chunk and model would repeat it.
    static WARNED: std::sync::Once = std::sync::Once::new();
    WARNED.call_once(|| tracing::warn!("--device auto: {why}; running on the CPU"));
    Ok(false)
}

/// Creates a session for an ONNX model file (sequential execution, full graph optimisation).
pub fn create_session(model: &Path, options: &SessionOptions) -> Result<Session, RuntimeError> {
    let bytes = std::fs::read(model).map_err(|e| RuntimeError::Session {
        model: model.display().to_string(),
        message: format!("cannot read the file: {e}"),
    })?;
    create_session_from_memory(&bytes, &model.display().to_string(), options)
}

/// Creates a session from ONNX bytes held in memory; `label` names them in errors.
pub fn create_session_from_memory(
    bytes: &[u8],
    label: &str,
    options: &SessionOptions,
) -> Result<Session, RuntimeError> {
    let (env, _) = environment(options.ort_lib.as_deref())?;
    let err = |message: String| RuntimeError::Session {
        model: label.to_string(),
        message,
    };
    let mut builder = Session::builder(&env)
        .map_err(|e| err(e.to_string()))?
        .with_optimization_level(GraphOptimizationLevel::All)
        .map_err(|e| err(e.to_string()))?
        .with_inter_threads(1)
        .map_err(|e| err(e.to_string()))?;
    if options.intra_threads > 0 {
        builder = builder
            .with_intra_threads(options.intra_threads)
            .map_err(|e| err(e.to_string()))?;
    }
    let cuda = register_device(&mut builder, options.device)?;
    let session = builder
        .commit_from_memory(bytes)
        .map_err(|e| err(e.to_string()))?;
    *PROVIDER.lock().unwrap_or_else(|p| p.into_inner()) = Some(if cuda {
        "CUDAExecutionProvider"
    } else {
        "CPUExecutionProvider"
    });
    Ok(session)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn explicit_missing_library_is_a_clear_error() {
        let e = find_library(Some(Path::new("/nonexistent/libonnxruntime.so.9"))).unwrap_err();
        let msg = e.to_string();
        assert!(matches!(e, RuntimeError::MissingExplicit { .. }));
        assert!(msg.contains("/nonexistent/libonnxruntime.so.9"), "{msg}");
        assert!(
            msg.contains("scripts/setup.sh") && msg.contains("ORT_DYLIB_PATH"),
            "{msg}"
        );
    }

    #[test]
    fn finds_library_in_directory() {
        let dir = tempfile::tempdir().unwrap();
        assert_eq!(lib_in_dir(dir.path()), None);
        std::fs::write(dir.path().join("libonnxruntime.so.1.31.1"), b"x").unwrap();
        std::fs::write(dir.path().join("other.so"), b"x").unwrap();
        assert_eq!(
            lib_in_dir(dir.path()),
            Some(dir.path().join("libonnxruntime.so.1.31.1"))
        );
        // An explicit directory is globbed too.
        assert_eq!(
            find_library(Some(dir.path())).unwrap(),
            dir.path().join("libonnxruntime.so.1.31.1")
        );
    }

    #[test]
    fn search_order_starts_with_explicit_then_ancestors() {
        let locs = search_locations(Some(Path::new("/x/lib.so")));
        assert_eq!(locs[0].1, PathBuf::from("/x/lib.so"));
        assert!(locs.iter().any(|(_, p)| p.ends_with(".endosfm/lib")));
    }
}
