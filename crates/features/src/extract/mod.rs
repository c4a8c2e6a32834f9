//! Keypoint detection and description with ONNX networks: the extractor interface, the frame and
//! feature types, and the XFeat and SuperPoint-family extractors.
//!
//! Coordinates: keypoints are reported in pixel-index coordinates (the centre of the top-left
//! pixel is (0, 0)), as the networks produce them. COLMAP's convention puts that centre at
//! (0.5, 0.5); [`Features::colmap_keypoints`] adds the half pixel when writing.

mod net;
pub mod post;
mod superpoint;
mod upscale;
mod xfeat;

use std::path::PathBuf;

pub use superpoint::{
    superpoint_graph, superpoint_postprocess, ConvParams, SuperPointConfig, SuperPointExtractor,
    SUPERPOINT_DIM, SUPERPOINT_LAYERS, SUPERPOINT_STRIDE,
};
pub use upscale::{upsample_gray, upsample_mask, Upscaled};
pub use xfeat::{
    xfeat_postprocess, XFeatConfig, XFeatExtractor, XFeatRaw, XFEAT_DIM, XFEAT_STRIDE,
};

/// Interpolation used to sample a coarse map at sparse positions.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
pub enum Interpolation {
    /// Bilinear (4 taps).
    Bilinear,
    /// Bicubic cubic convolution, a = -0.75 (16 taps), as PyTorch's `grid_sample(mode='bicubic')`.
    #[default]
    Bicubic,
}

impl std::str::FromStr for Interpolation {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s.to_ascii_lowercase().as_str() {
            "bilinear" => Ok(Interpolation::Bilinear),
            "bicubic" => Ok(Interpolation::Bicubic),
            _ => Err(format!(
                "unknown interpolation '{s}' (expected bilinear or bicubic)"
            )),
        }
    }
}

/// Gray pixels above this (on a 0..1 scale) count as specular, as in the E-SuperPoint paper's "w/o S".
pub const SPECULAR_THRESHOLD: f32 = 0.7;

/// A borrowed 8-bit gray frame, row-major, `width * height` bytes.
#[derive(Debug, Clone, Copy)]
pub struct GrayFrame<'a> {
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
    /// Pixels, row-major.
    pub data: &'a [u8],
}

impl<'a> GrayFrame<'a> {
    /// Wraps `data`; fails when its length is not `width * height`.
    pub fn new(width: usize, height: usize, data: &'a [u8]) -> Result<Self, FeatureError> {
        if width == 0 || height == 0 || data.len() != width * height {
            return Err(FeatureError::BadFrame {
                width,
                height,
                len: data.len(),
            });
        }
        Ok(GrayFrame {
            width,
            height,
            data,
        })
    }

    /// The pixel at (x, y).
    pub fn at(&self, x: usize, y: usize) -> u8 {
        self.data[y * self.width + x]
    }
}

/// One detected keypoint.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Keypoint {
    /// Column, pixel-index coordinates (top-left pixel centre at 0).
    pub x: f32,
    /// Row, pixel-index coordinates.
    pub y: f32,
    /// Detection score (higher is better); what top-k ranks by.
    pub score: f32,
}

/// The features of one frame: keypoints sorted by decreasing score and their L2-normalised
/// descriptors, `keypoints.len() * descriptor_dim` floats row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct Features {
    /// Keypoints, best first.
    pub keypoints: Vec<Keypoint>,
    /// Descriptors, one row of `descriptor_dim` per keypoint.
    pub descriptors: Vec<f32>,
    /// Descriptor length (64 for XFeat, 256 for SuperPoint).
    pub descriptor_dim: usize,
    /// Keypoints that lie on specular pixels (gray > [`SPECULAR_THRESHOLD`]) among those kept.
    pub specular_keypoints: usize,
}

impl Features {
    /// Number of keypoints.
    pub fn len(&self) -> usize {
        self.keypoints.len()
    }

    /// True when no keypoint was found.
    pub fn is_empty(&self) -> bool {
        self.keypoints.is_empty()
    }

    /// The descriptor of keypoint `i`.
    pub fn descriptor(&self, i: usize) -> &[f32] {
        &self.descriptors[i * self.descriptor_dim..(i + 1) * self.descriptor_dim]
    }

    /// Fraction of keypoints on specular pixels (0 when there are none).
    pub fn specular_fraction(&self) -> f64 {
        if self.keypoints.is_empty() {
            0.0
        } else {
            self.specular_keypoints as f64 / self.keypoints.len() as f64
        }
    }

    /// Keypoints as COLMAP stores them: (x + 0.5, y + 0.5) per row.
    pub fn colmap_keypoints(&self) -> Vec<[f32; 2]> {
        self.keypoints
            .iter()
            .map(|k| [k.x + 0.5, k.y + 0.5])
            .collect()
    }
}

/// Which keypoints survive masking.
#[derive(Debug, Clone, Copy, Default)]
pub struct MaskOptions<'a> {
    /// Valid-region mask (non-zero = valid), same size as the frame: the endoscope's image circle.
    pub valid: Option<&'a [u8]>,
    /// Drop keypoints on pixels whose gray value (0..1) is above this (e.g. 0.7 to drop specularities).
    pub max_gray: Option<f32>,
}

/// Errors from feature extraction.
#[derive(Debug, thiserror::Error)]
pub enum FeatureError {
    /// ONNX Runtime could not be loaded, or a session not created.
    #[error(transparent)]
    Runtime(#[from] crate::runtime::RuntimeError),
    /// The model's inputs or outputs are not what the extractor expects.
    #[error("model '{model}' does not have the I/O of a {arch} network: {detail}")]
    ModelIo {
        /// The model file.
        model: String,
        /// The expected architecture.
        arch: &'static str,
        /// What was wrong (names the input or output).
        detail: String,
    },
    /// Running the network failed.
    #[error("inference with '{model}' failed on a {width}x{height} frame: {message}")]
    Inference {
        /// The model file.
        model: String,
        /// Network input width.
        width: usize,
        /// Network input height.
        height: usize,
        /// ONNX Runtime's message.
        message: String,
    },
    /// The network produced NaN or infinite values: the model is broken (the extractor never
    /// turns them into keypoints or descriptors).
    #[error(
        "model '{model}' output '{output}' has {count} non-finite values (NaN or infinite) of \
         {total} on a {width}x{height} input: the model is broken (check its export and weights)"
    )]
    NonFiniteOutput {
        /// The model file.
        model: String,
        /// The output's name.
        output: String,
        /// Non-finite values.
        count: usize,
        /// All values of the output.
        total: usize,
        /// Network input width.
        width: usize,
        /// Network input height.
        height: usize,
    },
    /// A frame whose buffer does not match its size.
    #[error("bad frame: {width}x{height} needs {} bytes, got {len}", width * height)]
    BadFrame {
        /// Claimed width.
        width: usize,
        /// Claimed height.
        height: usize,
        /// Bytes given.
        len: usize,
    },
    /// A mask of the wrong size.
    #[error("mask has {len} bytes, the {width}x{height} frame needs {}", width * height)]
    BadMask {
        /// Frame width.
        width: usize,
        /// Frame height.
        height: usize,
        /// Mask bytes given.
        len: usize,
    },
    /// A model file that cannot be found or identified.
    #[error("model '{name}': {detail}")]
    Model {
        /// The name or path asked for.
        name: String,
        /// What went wrong.
        detail: String,
    },
    /// An invalid configuration value.
    #[error("invalid extractor configuration: {0}")]
    Config(String),
}

/// A keypoint detector and descriptor. One instance owns one ONNX Runtime session; it is `Send`
/// so that inference can run on its own thread while frames are decoded on another.
pub trait Extractor: Send {
    /// The model's short name (e.g. "xfeat").
    fn name(&self) -> &str;
    /// Descriptor length.
    fn descriptor_dim(&self) -> usize;
    /// The COLMAP descriptor `type` to store (-1: UNDEFINED, as for every non-SIFT float descriptor).
    fn colmap_descriptor_type(&self) -> i64 {
        -1
    }
    /// Runs the network only (the part that needs the session), for pipelines that post-process
    /// on another thread while the next frame is inferred.
    fn run_network(&mut self, frame: &GrayFrame<'_>) -> Result<RawOutputs, FeatureError>;
    /// The post-processing of [`Extractor::run_network`]'s outputs, independent of the session.
    fn postprocessor(&self) -> Postprocessor;
    /// Detects and describes the keypoints of one frame.
    fn extract(
        &mut self,
        frame: &GrayFrame<'_>,
        mask: &MaskOptions<'_>,
    ) -> Result<Features, FeatureError> {
        check_mask(frame, mask)?;
        let mut raw = self.run_network(frame)?;
        Ok((self.postprocessor())(&mut raw, frame, mask))
    }
}

/// Raw network outputs of one frame: the padded input size and each output's data, in the order
/// the extractor defines.
#[derive(Debug, Clone)]
pub struct RawOutputs {
    /// Padded input width.
    pub width: usize,
    /// Padded input height.
    pub height: usize,
    /// Output tensors, (1, C, H/8, W/8) each, row-major.
    pub outputs: Vec<Vec<f32>>,
}

/// Post-processing as a thread-safe function (the frame and mask must be the ones inferred; the
/// mask must have been checked with the frame's size).
pub type Postprocessor =
    Box<dyn Fn(&mut RawOutputs, &GrayFrame<'_>, &MaskOptions<'_>) -> Features + Send + Sync>;

/// The network input: the frame as f32 in [0, 1], padded on the right and bottom to multiples of
/// `stride` by repeating the last column / row (zero padding would add a strong edge that the
/// detector fires on). Returns (data, padded width, padded height).
pub(crate) fn padded_input(frame: &GrayFrame<'_>, stride: usize) -> (Vec<f32>, usize, usize) {
    let pw = frame.width.div_ceil(stride) * stride;
    let ph = frame.height.div_ceil(stride) * stride;
    let mut lut = [0f32; 256];
    for (i, v) in lut.iter_mut().enumerate() {
        *v = i as f32 / 255.0;
    }
    let mut out = vec![0f32; pw * ph];
    for y in 0..ph {
        let sy = y.min(frame.height - 1);
        let src = &frame.data[sy * frame.width..(sy + 1) * frame.width];
        let dst = &mut out[y * pw..(y + 1) * pw];
        for (d, s) in dst.iter_mut().zip(src) {
            *d = lut[*s as usize];
        }
        let last = lut[src[frame.width - 1] as usize];
        dst[frame.width..].iter_mut().for_each(|d| *d = last);
    }
    (out, pw, ph)
}

/// True when the keypoint at integer pixel (x, y) survives the mask options.
pub(crate) fn keep_pixel(
    frame: &GrayFrame<'_>,
    mask: &MaskOptions<'_>,
    x: usize,
    y: usize,
) -> bool {
    if let Some(valid) = mask.valid {
        if valid[y * frame.width + x] == 0 {
            return false;
        }
    }
    if let Some(max) = mask.max_gray {
        if frame.at(x, y) as f32 / 255.0 > max {
            return false;
        }
    }
    true
}

/// Checks that a mask fits the frame.
pub fn check_mask(frame: &GrayFrame<'_>, mask: &MaskOptions<'_>) -> Result<(), FeatureError> {
    if let Some(v) = mask.valid {
        if v.len() != frame.width * frame.height {
            return Err(FeatureError::BadMask {
                width: frame.width,
                height: frame.height,
                len: v.len(),
            });
        }
    }
    Ok(())
}

/// Sorts candidates by decreasing score (ties: raster order, so results are deterministic) and
/// keeps the first `max`.
pub(crate) fn top_k(mut kps: Vec<Keypoint>, max: usize) -> Vec<Keypoint> {
    kps.sort_by(|a, b| {
        b.score
            .total_cmp(&a.score)
            .then(a.y.total_cmp(&b.y))
            .then(a.x.total_cmp(&b.x))
    });
    kps.truncate(max);
    kps
}

pub(crate) fn count_specular(frame: &GrayFrame<'_>, kps: &[Keypoint]) -> usize {
    kps.iter()
        .filter(|k| frame.at(k.x as usize, k.y as usize) as f32 / 255.0 > SPECULAR_THRESHOLD)
        .count()
}

/// Which extractor a model file is for, from its output names.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum Architecture {
    /// XFeat: outputs `feats`, `keypoints`, `heatmap`.
    XFeat,
    /// SuperPoint / E-SuperPoint: outputs `semi`, `desc`.
    SuperPoint,
}

impl Architecture {
    /// Lower-case name.
    pub fn name(self) -> &'static str {
        match self {
            Architecture::XFeat => "xfeat",
            Architecture::SuperPoint => "superpoint",
        }
    }
}

impl std::str::FromStr for Architecture {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s.to_ascii_lowercase().as_str() {
            "xfeat" => Ok(Architecture::XFeat),
            "superpoint" | "e-superpoint" | "esuperpoint" => Ok(Architecture::SuperPoint),
            _ => Err(format!(
                "unknown architecture '{s}' (expected xfeat or superpoint)"
            )),
        }
    }
}

/// Settings common to creating any extractor.
#[derive(Debug, Clone, Default)]
pub struct ExtractorOptions {
    /// ONNX Runtime session settings (threads, library).
    pub session: crate::runtime::SessionOptions,
    /// Maximum keypoints (None: the architecture's default, 4096 XFeat / 10000 SuperPoint).
    pub max_keypoints: Option<usize>,
    /// Detection threshold (None: 0.05 XFeat / 0.015 SuperPoint).
    pub threshold: Option<f32>,
    /// Descriptor interpolation (None: bicubic).
    pub interpolation: Option<Interpolation>,
    /// Run the network on frames upsampled by this integer factor (1..=4; 0 and 1 mean none):
    /// finer keypoint localisation at about factor² the inference cost (see [`Upscaled`]).
    pub upscale: usize,
}

/// Opens the extractor for a model file of the given architecture.
pub fn open_extractor(
    model: &std::path::Path,
    arch: Architecture,
    options: &ExtractorOptions,
) -> Result<Box<dyn Extractor>, FeatureError> {
    let inner = open_network_extractor(model, arch, options)?;
    Ok(match options.upscale {
        0 | 1 => inner,
        s => Box::new(upscale::Upscaled::new(inner, s)?),
    })
}

fn open_network_extractor(
    model: &std::path::Path,
    arch: Architecture,
    options: &ExtractorOptions,
) -> Result<Box<dyn Extractor>, FeatureError> {
    // The options a user may set override the architecture's defaults, field by field.
    let (max_keypoints, threshold, interpolation) = (
        options.max_keypoints,
        options.threshold,
        options.interpolation,
    );
    match arch {
        Architecture::XFeat => {
            let d = XFeatConfig::default();
            let c = XFeatConfig {
                max_keypoints: max_keypoints.unwrap_or(d.max_keypoints),
                threshold: threshold.unwrap_or(d.threshold),
                interpolation: interpolation.unwrap_or(d.interpolation),
                ..d
            };
            Ok(Box::new(XFeatExtractor::open(model, c, &options.session)?))
        }
        Architecture::SuperPoint => {
            let d = SuperPointConfig::default();
            let c = SuperPointConfig {
                max_keypoints: max_keypoints.unwrap_or(d.max_keypoints),
                threshold: threshold.unwrap_or(d.threshold),
                interpolation: interpolation.unwrap_or(d.interpolation),
                ..d
            };
            Ok(Box::new(SuperPointExtractor::open(
                model,
                c,
                &options.session,
            )?))
        }
    }
}

/// Model file path used in error messages.
pub(crate) fn label(p: &std::path::Path) -> String {
    PathBuf::from(p).display().to_string()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn padding_repeats_edges() {
        let data = [0u8, 255, 51, 102];
        let f = GrayFrame::new(2, 2, &data).unwrap();
        let (p, w, h) = padded_input(&f, 4);
        assert_eq!((w, h), (4, 4));
        assert_eq!(&p[0..4], &[0.0, 1.0, 1.0, 1.0]);
        assert_eq!(&p[4..8], &[0.2, 0.4, 0.4, 0.4]);
        assert_eq!(&p[12..16], &[0.2, 0.4, 0.4, 0.4]);
        assert!(GrayFrame::new(3, 2, &data).is_err());
    }

    #[test]
    fn top_k_is_deterministic() {
        let k = |x, y, s| Keypoint { x, y, score: s };
        let v = vec![
            k(5.0, 1.0, 0.5),
            k(1.0, 1.0, 0.5),
            k(0.0, 0.0, 0.9),
            k(3.0, 0.0, 0.1),
        ];
        let t = top_k(v, 3);
        assert_eq!(
            t,
            vec![k(0.0, 0.0, 0.9), k(1.0, 1.0, 0.5), k(5.0, 1.0, 0.5)]
        );
    }

    #[test]
    fn masking_and_specular_count() {
        let data = [10u8, 200, 250, 30];
        let f = GrayFrame::new(2, 2, &data).unwrap();
        let valid = [1u8, 1, 0, 1];
        let m = MaskOptions {
            valid: Some(&valid),
            max_gray: Some(0.7),
        };
        assert!(keep_pixel(&f, &m, 0, 0));
        assert!(!keep_pixel(&f, &m, 1, 0)); // 200/255 = 0.78 > 0.7
        assert!(!keep_pixel(&f, &m, 0, 1)); // masked out
        let kps = [
            Keypoint {
                x: 1.0,
                y: 0.0,
                score: 1.0,
            },
            Keypoint {
                x: 0.0,
                y: 0.0,
                score: 1.0,
            },
        ];
        assert_eq!(count_specular(&f, &kps), 1);
        let bad = [1u8; 3];
        let m2 = MaskOptions {
            valid: Some(&bad),
            max_gray: None,
        };
        assert!(matches!(
            check_mask(&f, &m2),
            Err(FeatureError::BadMask { .. })
        ));
    }
}
