//! XFeat (Potje et al., CVPR 2024): the backbone runs in ONNX Runtime, the sparse keypoint
//! post-processing in Rust, following the reference `detectAndCompute`: softmax over the 65
//! cell channels, dustbin dropped, depth-to-space by 8, 5x5 max-pool NMS above 0.05, score =
//! keypoint heat x bilinearly sampled reliability, top-k, 64-d descriptors sampled bicubically
//! from the L2-normalised 1/8 map and L2-normalised again.

use std::path::Path;

use super::net::{Network, OutputSpec};
use super::{
    count_specular, keep_pixel, padded_input, top_k, Extractor, FeatureError, Features, GrayFrame,
    Keypoint, MaskOptions, Postprocessor, RawOutputs,
};
use super::{post, Interpolation};
use crate::runtime::SessionOptions;

/// The network's stride requirement: H and W must be multiples of 32.
pub const XFEAT_STRIDE: usize = 32;
/// Descriptor length.
pub const XFEAT_DIM: usize = 64;

/// XFeat post-processing settings; defaults are the reference implementation's.
#[derive(Debug, Clone, PartialEq)]
pub struct XFeatConfig {
    /// Heat threshold for NMS candidates (0.05).
    pub threshold: f32,
    /// NMS window radius: 2 gives the 5x5 window.
    pub nms_radius: usize,
    /// Keypoints kept, best score first (4096).
    pub max_keypoints: usize,
    /// Descriptor interpolation (bicubic).
    pub interpolation: Interpolation,
}

impl Default for XFeatConfig {
    fn default() -> Self {
        XFeatConfig {
            threshold: 0.05,
            nms_radius: 2,
            max_keypoints: 4096,
            interpolation: Interpolation::Bicubic,
        }
    }
}

/// The XFeat extractor: one ONNX Runtime session, reused for every frame.
pub struct XFeatExtractor {
    net: Network,
    config: XFeatConfig,
}

/// The raw network outputs for one padded input, kept for tests and diagnostics.
pub struct XFeatRaw {
    /// Padded input width.
    pub width: usize,
    /// Padded input height.
    pub height: usize,
    /// Dense descriptors (64, H/8, W/8), not normalised.
    pub feats: Vec<f32>,
    /// Cell logits (65, H/8, W/8).
    pub keypoints: Vec<f32>,
    /// Reliability (1, H/8, W/8).
    pub heatmap: Vec<f32>,
}

impl XFeatExtractor {
    /// Opens an XFeat ONNX model and checks its inputs and outputs.
    pub fn open(
        model: &Path,
        config: XFeatConfig,
        session: &SessionOptions,
    ) -> Result<Self, FeatureError> {
        if config.max_keypoints == 0 {
            return Err(FeatureError::Config(
                "max_keypoints must be at least 1".into(),
            ));
        }
        let net = Network::open(
            model,
            "XFeat",
            &[
                OutputSpec {
                    name: "feats",
                    channels: XFEAT_DIM as i64,
                },
                OutputSpec {
                    name: "keypoints",
                    channels: 65,
                },
                OutputSpec {
                    name: "heatmap",
                    channels: 1,
                },
            ],
            session,
        )?;
        Ok(XFeatExtractor { net, config })
    }

    /// The settings in use.
    pub fn config(&self) -> &XFeatConfig {
        &self.config
    }

    /// Runs the network on the padded frame.
    pub fn run_raw(&mut self, frame: &GrayFrame<'_>) -> Result<XFeatRaw, FeatureError> {
        let (input, w, h) = padded_input(frame, XFEAT_STRIDE);
        let mut outs = self.net.run(input, w, h)?.into_iter();
        let mut next = || outs.next().map(|o| o.data).unwrap_or_default();
        let feats = next();
        let keypoints = next();
        let heatmap = next();
        Ok(XFeatRaw {
            width: w,
            height: h,
            feats,
            keypoints,
            heatmap,
        })
    }
}

/// XFeat's sampling convention: positions normalised by (W - 1, H - 1) of the full-resolution
/// input and `grid_sample(align_corners=False)` on the 1/8 map, i.e. u = x * wc / (W - 1) - 0.5.
fn xfeat_map_coord(x: f32, full: usize, coarse: usize) -> f32 {
    x * coarse as f32 / (full as f32 - 1.0) - 0.5
}

/// Post-processing of the raw outputs (public for tests against the reference implementation).
pub fn xfeat_postprocess(
    raw: &mut XFeatRaw,
    frame: &GrayFrame<'_>,
    mask: &MaskOptions<'_>,
    config: &XFeatConfig,
) -> Features {
    let (w, h) = (raw.width, raw.height);
    let (wc, hc) = (w / 8, h / 8);
    let heat = post::cell_softmax_to_heatmap(&raw.keypoints, hc, wc);
    let cands = post::nms(
        &heat,
        w,
        h,
        config.nms_radius,
        config.threshold,
        frame.width,
        frame.height,
    );
    let mut rel = [0f32];
    let mut kps = Vec::with_capacity(cands.len());
    for (x, y) in cands {
        if !keep_pixel(frame, mask, x, y) {
            continue;
        }
        let (u, v) = (
            xfeat_map_coord(x as f32, w, wc),
            xfeat_map_coord(y as f32, h, hc),
        );
        post::sample_map(
            &raw.heatmap,
            1,
            hc,
            wc,
            u,
            v,
            Interpolation::Bilinear,
            &mut rel,
        );
        let score = heat[y * w + x] * rel[0];
        // The reference keeps only positive scores.
        if score > 0.0 {
            kps.push(Keypoint {
                x: x as f32,
                y: y as f32,
                score,
            });
        }
    }
    let kps = top_k(kps, config.max_keypoints);
    post::normalize_dense(&mut raw.feats, XFEAT_DIM, hc, wc);
    let feats = post::to_hwc(&raw.feats, XFEAT_DIM, hc, wc);
    let mut descriptors = vec![0f32; kps.len() * XFEAT_DIM];
    for (k, d) in kps.iter().zip(descriptors.chunks_exact_mut(XFEAT_DIM)) {
        let (u, v) = (xfeat_map_coord(k.x, w, wc), xfeat_map_coord(k.y, h, hc));
        post::sample_map_hwc(&feats, XFEAT_DIM, hc, wc, u, v, config.interpolation, d);
        post::l2_normalize(d);
    }
    let specular_keypoints = count_specular(frame, &kps);
    Features {
        keypoints: kps,
        descriptors,
        descriptor_dim: XFEAT_DIM,
        specular_keypoints,
    }
}

impl Extractor for XFeatExtractor {
    fn name(&self) -> &str {
        "xfeat"
    }

    fn descriptor_dim(&self) -> usize {
        XFEAT_DIM
    }

    fn run_network(&mut self, frame: &GrayFrame<'_>) -> Result<RawOutputs, FeatureError> {
        let r = self.run_raw(frame)?;
        Ok(RawOutputs {
            width: r.width,
            height: r.height,
            outputs: vec![r.feats, r.keypoints, r.heatmap],
        })
    }

    fn postprocessor(&self) -> Postprocessor {
        let config = self.config.clone();
        Box::new(move |raw, frame, mask| {
            let mut outs = std::mem::take(&mut raw.outputs).into_iter();
            let mut r = XFeatRaw {
                width: raw.width,
                height: raw.height,
                feats: outs.next().unwrap_or_default(),
                keypoints: outs.next().unwrap_or_default(),
                heatmap: outs.next().unwrap_or_default(),
            };
            xfeat_postprocess(&mut r, frame, mask, &config)
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn map_coordinates_follow_the_reference() {
        // x = 0 maps to -0.5; x = W - 1 maps to wc - 0.5 (the outer edge of the last cell).
        assert_eq!(xfeat_map_coord(0.0, 640, 80), -0.5);
        assert!((xfeat_map_coord(639.0, 640, 80) - 79.5).abs() < 1e-5);
    }
}
