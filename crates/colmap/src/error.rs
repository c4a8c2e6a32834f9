use std::path::{Path, PathBuf};

/// Result alias used throughout the crate.
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// Everything that can go wrong reading or writing COLMAP databases, models and PLY files.
///
/// Every failure names the file and, for corrupt data, the record and the
/// byte offset (binary files, database blobs) or the line (text files).
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The file could not be opened, read or written. (The I/O error is part of the message, not
    /// a separate `source`, so the CLI prints it once.)
    #[error("{}: {error}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The operating system's error.
        error: IoError,
    },
    /// Binary data (a model file, a PLY payload or a database blob) does not parse.
    #[error("{}: {record}, byte offset {offset}: {message}", path.display())]
    Corrupt {
        /// The file read or written (a database's path for blob records).
        path: PathBuf,
        /// Which record, e.g. "image 3 of 10 (image_id 7)" or "keypoints of image_id 5".
        record: String,
        /// Byte offset in the file (or in the blob, for database records) where the problem starts.
        offset: u64,
        /// What is wrong.
        message: String,
    },
    /// A text model file (or an ASCII PLY) does not parse.
    #[error("{}:{line}: {record}: {message}", path.display())]
    Text {
        /// The file.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// The record (e.g. "image 3").
        record: String,
        /// What is wrong.
        message: String,
    },
    /// The SQLite file opened but its tables are not a COLMAP database.
    #[error("{}: not a COLMAP database: {reason}", path.display())]
    NotColmapDatabase {
        /// The SQLite file.
        path: PathBuf,
        /// What is missing or wrong (e.g. a table without a required column).
        reason: String,
    },
    /// SQLite reported an error.
    #[error("{}: SQLite: {error}", path.display())]
    Sqlite {
        /// The database file.
        path: PathBuf,
        /// SQLite's error.
        error: SqliteError,
    },
    /// The caller asked for something the data cannot represent (e.g. a camera whose parameter
    /// count does not match its model, an image id out of COLMAP's range, a dangling reference).
    #[error("{0}")]
    Invalid(String),
}

/// An I/O error carried in [`Error::Io`] (a wrapper so thiserror does not chain it as a source).
#[derive(Debug)]
pub struct IoError(pub std::io::Error);

impl std::fmt::Display for IoError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        self.0.fmt(f)
    }
}

/// An SQLite error carried in [`Error::Sqlite`].
#[derive(Debug)]
pub struct SqliteError(pub rusqlite::Error);

impl std::fmt::Display for SqliteError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        self.0.fmt(f)
    }
}

impl Error {
    pub(crate) fn io(path: &Path, source: std::io::Error) -> Self {
        Error::Io {
            path: path.to_path_buf(),
            error: IoError(source),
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
            error: SqliteError(source),
        }
    }
}
