//! endosfm-features: learned local features through ONNX Runtime.
//!
//! - The runtime ([`find_library`], [`environment`], [`create_session`]): finding and loading
//!   the ONNX Runtime library, one environment per process, one session per model.
//! - Extraction: the [`Extractor`] interface, XFeat ([`XFeatExtractor`], the shipped default) and
//!   the SuperPoint family ([`SuperPointExtractor`]), with their post-processing in Rust
//!   ([`post`]: heatmaps, non-maximum suppression, map sampling).
//! - Models ([`KNOWN_MODELS`], [`resolve_model`]): named models, where their files are found,
//!   identifying user files; [`import_superpoint`] converts a user's PyTorch checkpoint.
//! - [`onnx`]: a minimal ONNX protobuf writer/reader (model import, test networks).
//!
//! The extraction stage over a video and a database (`endosfm extract`: decode, extract, write,
//! resumable) is `endosfm-controllers`' `extract`; matching and geometric verification are
//! `endosfm-matching`'s.

#![deny(missing_docs)]

mod extract;
mod import;
mod models;
pub mod onnx;
mod runtime;

pub use extract::{
    check_mask, open_extractor, post, superpoint_graph, superpoint_postprocess, upsample_gray,
    upsample_mask, xfeat_postprocess, Architecture, ConvParams, Extractor, ExtractorOptions,
    FeatureError, Features, GrayFrame, Interpolation, Keypoint, MaskOptions, Postprocessor,
    RawOutputs, SuperPointConfig, SuperPointExtractor, Upscaled, XFeatConfig, XFeatExtractor,
    XFeatRaw, SPECULAR_THRESHOLD, SUPERPOINT_DIM, SUPERPOINT_LAYERS, SUPERPOINT_STRIDE, XFEAT_DIM,
    XFEAT_STRIDE,
};
pub use import::{
    import_superpoint, read_state_dict, superpoint_convs, ImportError, SuperPointLayout,
    TorchTensor,
};
pub use models::{
    detect_architecture, find_model_file, known_model, model_dirs, resolve_model, ModelInfo,
    ResolvedModel, DEFAULT_MODEL, KNOWN_MODELS,
};
pub use runtime::{
    create_session, create_session_from_memory, environment, find_library, provider_used,
    search_locations, Device, RuntimeError, SessionOptions, RUNTIME_HINT,
};
