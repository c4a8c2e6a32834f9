//! The crate's error type: every failure names the file and, for corrupt data, the record and the
//! byte offset (binary files, database blobs) or the line (text files).

use std::path::{Path, PathBuf};

/// Result alias used throughout the crate.
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// Everything that can go wrong reading or writing COLMAP databases, models and PLY files.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The file could not be opened, read or written.
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// Binary data (a model file, a PLY payload or a database blob) does not parse.
    #[error("{}: {record}, byte offset {offset}: {message}", path.display())]
    Corrupt {
        path: PathBuf,
        /// Which record, e.g. "image 3 of 10 (image_id 7)" or "keypoints of image_id 5".
        record: String,
        /// Byte offset in the file (or in the blob, for database records) where the problem starts.
        offset: u64,
        message: String,
    },
    /// A text model file (or an ASCII PLY) does not parse.
    #[error("{}:{line}: {record}: {message}", path.display())]
    Text {
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        record: String,
        message: String,
    },
    /// The SQLite file opened but its tables are not a COLMAP database.
    #[error("{}: not a COLMAP database: {reason}", path.display())]
    NotColmapDatabase { path: PathBuf, reason: String },
    /// SQLite reported an error.
    #[error("{}: SQLite: {source}", path.display())]
    Sqlite {
        path: PathBuf,
        #[source]
        source: rusqlite::Error,
    },
    /// The caller asked for something the data cannot represent (e.g. a camera whose parameter
    /// count does not match its model, an image id out of COLMAP's range, a dangling reference).
    #[error("{0}")]
    Invalid(String),
}

impl Error {
    pub(crate) fn io(path: &Path, source: std::io::Error) -> Self {
        Error::Io {
            path: path.to_path_buf(),
            source,
        }
    }
    pub(crate) fn corrupt(
        path: &Path,
        record: impl Into<String>,
        offset: u64,
        message: impl Into<String>,
    ) -> Self {
        Error::Corrupt {
            path: path.to_path_buf(),
            record: record.into(),
            offset,
            message: message.into(),
        }
    }
    pub(crate) fn text(
        path: &Path,
        line: usize,
        record: impl Into<String>,
        message: impl Into<String>,
    ) -> Self {
        Error::Text {
            path: path.to_path_buf(),
            line,
            record: record.into(),
            message: message.into(),
        }
    }
    pub(crate) fn sqlite(path: &Path, source: rusqlite::Error) -> Self {
        Error::Sqlite {
            path: path.to_path_buf(),
            source,
        }
    }
}
