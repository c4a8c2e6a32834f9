use std::path::PathBuf;

/// Everything that can go wrong while selecting pairs, matching, verifying or evaluating.
#[derive(Debug, thiserror::Error)]
pub enum MatchError {
    /// Reading or writing a COLMAP database failed (the stores of `endosfm-controllers`).
    #[error(transparent)]
    Database(#[from] endosfm_colmap::Error),
    /// Unusable descriptors (wrong size, non-finite values, dimension mismatch).
    #[error("descriptors: {0}")]
    Descriptors(String),
    /// A pair-list file could not be read or parsed.
    #[error("{path}:{line}: {message}")]
    PairList {
        /// The file.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// What is wrong.
        message: String,
    },
    /// An I/O error on a named file.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// The frame source of keypoint refinement failed (decoding, reading an image).
    #[error("frames: {0}")]
    Frames(#[source] Box<dyn std::error::Error + Send + Sync>),
    /// Inconsistent input (e.g. a match index beyond the keypoints, a missing camera).
    #[error("{0}")]
    Invalid(String),
}
