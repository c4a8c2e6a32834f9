use std::path::PathBuf;

/// Everything that can go wrong while reading a video, an image folder, a mask or a camera file.
///
/// Every failure names the file (and where it helps, the record or byte
/// offset) and says what to do about it.
#[derive(Debug, thiserror::Error)]
pub enum VideoError {
    /// The input path does not exist.
    #[error("{path}: no such file or directory")]
    NotFound {
        /// The path given.
        path: PathBuf,
    },

    /// ffmpeg or ffprobe could not be found or started.
    #[error(
        "{tool} not found (tried: {tried}). Install it with `apt-get install ffmpeg` (or run \
         scripts/setup.sh, which puts a static build into .endosfm/bin/), or point ENDOSFM_{env} \
         at the binary"
    )]
    ToolMissing {
        /// `ffmpeg` or `ffprobe`.
        tool: &'static str,
        /// The suffix of the environment variable that names the binary (`ENDOSFM_FFMPEG`, ...).
        env: &'static str,
        /// The places searched, comma-separated, with why each failed.
        tried: String,
    },

    /// ffprobe could not read the file as a media file at all.
    #[error("{path}: not a video ffmpeg can read: {detail}")]
    NotAVideo {
        /// The file.
        path: PathBuf,
        /// ffprobe's message.
        detail: String,
    },

    /// The file is a media file but has no video stream (e.g. audio only).
    #[error("{path}: the file has no video stream")]
    NoVideoStream {
        /// The file.
        path: PathBuf,
    },

    /// The stream opened but not a single frame could be decoded.
    #[error("{path}: no decodable frames{}", fmt_detail(.detail))]
    NoFrames {
        /// The file.
        path: PathBuf,
        /// Why: ffmpeg's message, or what the time range and thinning left (may be empty).
        detail: String,
    },

    /// An image folder without PNG or JPEG files.
    #[error("{path}: the folder contains no PNG or JPEG images")]
    EmptyFolder {
        /// The folder.
        path: PathBuf,
    },

    /// An image folder whose PNG/JPEG files all have names that are not UTF-8: frames are named
    /// by their files, and database image names are UTF-8 text.
    #[error(
        "{path}: none of its {count} PNG/JPEG images has a UTF-8 file name (e.g. '{}'); frames are \
         named by their files and database image names must be UTF-8 text: rename them",
        .example.file_name().unwrap_or_default().to_string_lossy()
    )]
    NoUsableImages {
        /// The folder.
        path: PathBuf,
        /// PNG/JPEG files found.
        count: usize,
        /// One of them, for the message.
        example: PathBuf,
    },

    /// An image in a folder could not be decoded.
    #[error("{path}: cannot decode image: {source}")]
    Image {
        /// The image file.
        path: PathBuf,
        #[source]
        /// The decoder's error.
        source: image::ImageError,
    },

    /// Images of one folder (or a mask and its frames) must share one size.
    #[error("{path}: image is {found_w}x{found_h}, expected {expected_w}x{expected_h}")]
    SizeMismatch {
        /// The image (or mask) of the wrong size.
        path: PathBuf,
        /// Its width in pixels.
        found_w: u32,
        /// Its height in pixels.
        found_h: u32,
        /// The expected width in pixels.
        expected_w: u32,
        /// The expected height in pixels.
        expected_h: u32,
    },

    /// Endoscope-mask detection found no lit pixel: every pixel of the sampled frames is dark (a
    /// black video, or a scope not yet lit).
    #[error("mask detection: every pixel of the {frames} sampled frames is darker than gray level {level}")]
    NoLitPixels {
        /// Frames sampled.
        frames: usize,
        /// The dark level (gray 0..255).
        level: u8,
    },

    /// Options that contradict each other or the input (crop outside the frame, end before start...).
    #[error("invalid option: {0}")]
    InvalidOption(String),

    /// A malformed record in a text file (cameras.txt, a crop string...).
    #[error("{path}:{line}: {message}")]
    Parse {
        /// The text file (a COLMAP cameras.txt).
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// What is wrong.
        message: String,
    },

    /// A camera given by the user or a file that the geometry crate rejects.
    #[error("camera: {0}")]
    Camera(String),

    /// Output of ffmpeg/ffprobe that this crate does not understand (a bug or an unusual build).
    #[error("{path}: unexpected output from {tool}: {detail}")]
    ToolOutput {
        /// The input being read.
        path: PathBuf,
        /// `ffmpeg` or `ffprobe`.
        tool: &'static str,
        /// What was unexpected.
        detail: String,
    },

    /// Reading or writing a file failed.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        #[source]
        /// The operating system's error.
        source: std::io::Error,
    },
}

fn fmt_detail(detail: &str) -> String {
    if detail.is_empty() {
        String::new()
    } else {
        format!(" (ffmpeg said: {detail})")
    }
}

impl VideoError {
    /// `path` is `found` (width, height) where the source's frames are `expected`.
    pub(crate) fn size_mismatch(
        path: &std::path::Path,
        found: (u32, u32),
        expected: (u32, u32),
    ) -> Self {
        VideoError::SizeMismatch {
            path: path.to_path_buf(),
            found_w: found.0,
            found_h: found.1,
            expected_w: expected.0,
            expected_h: expected.1,
        }
    }

    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        VideoError::Io {
            path: path.into(),
            source,
        }
    }
}

/// Result alias of this crate.
pub type Result<T, E = VideoError> = std::result::Result<T, E>;
