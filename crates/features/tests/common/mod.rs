//! Shared helpers for the features integration tests: finding ONNX Runtime and the shipped models.
#![allow(dead_code)]

use std::path::PathBuf;

/// The workspace root.
pub fn workspace() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// True when ONNX Runtime can be found. When it cannot: fails if ENDOSFM_REQUIRE_ORACLES=1 (CI),
/// else prints "skipped: ..." and the caller returns.
pub fn runtime_available(test: &str) -> bool {
    match endosfm_features::find_library(None) {
        Ok(_) => true,
        Err(e) => {
            if std::env::var("ENDOSFM_REQUIRE_ORACLES").as_deref() == Ok("1") {
                panic!("{test}: ONNX Runtime required (ENDOSFM_REQUIRE_ORACLES=1): {e}");
            }
            eprintln!("skipped: {test}: {e}");
            false
        }
    }
}

/// The shipped XFeat model.
pub fn xfeat_model() -> PathBuf {
    workspace().join("models/xfeat.onnx")
}
