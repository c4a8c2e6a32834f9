//! endosfm-features: learned local features through ONNX Runtime.
//!
//! - [`runtime`]: finding and loading the ONNX Runtime library, one environment per process,
//!   one session per model.
//! - [`extract`]: the [`Extractor`] interface, XFeat (the shipped default) and the SuperPoint
//!   family, with their post-processing in Rust.
//! - [`models`]: named models, where their files are found, identifying user files.
//! - [`onnx`]: a minimal ONNX protobuf writer/reader (model import, test networks).
//!
//! The extraction stage over a video and a database (`endosfm extract`: decode, extract, write,
//! resumable) is `endosfm-controllers`' `extract`; matching and geometric verification are
//! `endosfm-matching`'s.

#![warn(missing_docs)]

pub mod extract;
pub mod import;
pub mod models;
pub mod onnx;
pub mod runtime;

pub use extract::{
    open_extractor, Architecture, Extractor, ExtractorOptions, FeatureError, Features, GrayFrame,
    Interpolation, Keypoint, MaskOptions, SPECULAR_THRESHOLD,
};
pub use models::{resolve_model, ModelInfo, ResolvedModel, DEFAULT_MODEL, KNOWN_MODELS};
pub use runtime::{provider_used, Device, RuntimeError, SessionOptions};
