//! The SuperPoint family (SuperPoint, DeTone et al. 2018; E-SuperPoint, Barbed et al. 2022,
//! which keeps SuperPoint's architecture and retrains it to avoid specularities).
//!
//! ONNX contract: input `image` float32 [1, 1, H, W], gray in [0, 1], H and W multiples of 8;
//! outputs `semi` [1, 65, H/8, W/8] (cell logits, channel 64 = dustbin) and `desc`
//! [1, D, H/8, W/8] (raw coarse descriptors; D = 256). Post-processing defaults are the
//! E-SuperPoint paper's test settings: threshold 0.015, NMS over 3x3 windows, at most 10,000
//! keypoints, a 4-pixel border removed; descriptors bicubic from the L2-normalised coarse map
//! (bilinear as an option), L2-normalised.
//!
//! [`superpoint_graph`] builds that ONNX graph from conv weights (model import, tests).

use std::path::Path;

use super::net::{Network, OutputSpec};
use super::{
    count_specular, keep_pixel, padded_input, top_k, Extractor, FeatureError, Features, GrayFrame,
    Keypoint, MaskOptions, Postprocessor, RawOutputs,
};
use super::{post, Interpolation};
use crate::onnx::{AttrValue, Dim, Graph, Initializer};
use crate::runtime::SessionOptions;

/// Network stride.
pub const SUPERPOINT_STRIDE: usize = 8;
/// Descriptor length.
pub const SUPERPOINT_DIM: usize = 256;

/// SuperPoint's convolutions in Magic Leap's naming: (name, out channels, in channels, kernel).
pub const SUPERPOINT_LAYERS: [(&str, usize, usize, usize); 12] = [
    ("conv1a", 64, 1, 3),
    ("conv1b", 64, 64, 3),
    ("conv2a", 64, 64, 3),
    ("conv2b", 64, 64, 3),
    ("conv3a", 128, 64, 3),
    ("conv3b", 128, 128, 3),
    ("conv4a", 128, 128, 3),
    ("conv4b", 128, 128, 3),
    ("convPa", 256, 128, 3),
    ("convPb", 65, 256, 1),
    ("convDa", 256, 128, 3),
    ("convDb", 256, 256, 1),
];

/// Post-processing settings.
#[derive(Debug, Clone, PartialEq)]
pub struct SuperPointConfig {
    /// Heat threshold (0.015).
    pub threshold: f32,
    /// NMS window radius (1: 3x3).
    pub nms_radius: usize,
    /// Keypoints kept, best first (10,000).
    pub max_keypoints: usize,
    /// Pixels at each image border where keypoints are dropped (4).
    pub border: usize,
    /// Descriptor interpolation (bicubic).
    pub interpolation: Interpolation,
}

impl Default for SuperPointConfig {
    fn default() -> Self {
        SuperPointConfig {
            threshold: 0.015,
            nms_radius: 1,
            max_keypoints: 10_000,
            border: 4,
            interpolation: Interpolation::Bicubic,
        }
    }
}

/// A SuperPoint-family extractor over one ONNX Runtime session.
pub struct SuperPointExtractor {
    net: Network,
    config: SuperPointConfig,
    dim: usize,
}

impl SuperPointExtractor {
    /// Opens a SuperPoint-shaped ONNX model and checks its I/O.
    pub fn open(
        model: &Path,
        config: SuperPointConfig,
        session: &SessionOptions,
    ) -> Result<Self, FeatureError> {
        if config.max_keypoints == 0 {
            return Err(FeatureError::Config(
                "max_keypoints must be at least 1".into(),
            ));
        }
        let net = Network::open(
            model,
            "SuperPoint",
            &[
                OutputSpec {
                    name: "semi",
                    channels: 65,
                },
                OutputSpec {
                    name: "desc",
                    channels: SUPERPOINT_DIM as i64,
                },
            ],
            session,
        )?;
        Ok(SuperPointExtractor {
            net,
            config,
            dim: SUPERPOINT_DIM,
        })
    }

    /// Runs the network and returns (padded width, padded height, semi, desc).
    pub fn run_raw(
        &mut self,
        frame: &GrayFrame<'_>,
    ) -> Result<(usize, usize, Vec<f32>, Vec<f32>), FeatureError> {
        let (input, w, h) = padded_input(frame, SUPERPOINT_STRIDE);
        let mut outs = self.net.run(input, w, h)?.into_iter();
        let semi = outs.next().map(|o| o.data).unwrap_or_default();
        let desc = outs.next().map(|o| o.data).unwrap_or_default();
        Ok((w, h, semi, desc))
    }
}

/// Cell-centre sampling: coarse cell i covers pixels 8i..8i+7, whose centre is 8i + 3.5.
fn cell_coord(x: f32) -> f32 {
    (x + 0.5) / SUPERPOINT_STRIDE as f32 - 0.5
}

/// Post-processing of raw SuperPoint outputs (public for tests).
#[allow(clippy::too_many_arguments)]
pub fn superpoint_postprocess(
    w: usize,
    h: usize,
    semi: &[f32],
    desc: &mut [f32],
    dim: usize,
    frame: &GrayFrame<'_>,
    mask: &MaskOptions<'_>,
    config: &SuperPointConfig,
) -> Features {
    let (wc, hc) = (w / 8, h / 8);
    let heat = post::cell_softmax_to_heatmap(semi, hc, wc);
    let cands = post::nms(
        &heat,
        w,
        h,
        config.nms_radius,
        config.threshold,
        frame.width,
        frame.height,
    );
    let b = config.border;
    let kps: Vec<Keypoint> = cands
        .into_iter()
        .filter(|&(x, y)| x >= b && y >= b && x + b < frame.width && y + b < frame.height)
        .filter(|&(x, y)| keep_pixel(frame, mask, x, y))
        .map(|(x, y)| Keypoint {
            x: x as f32,
            y: y as f32,
            score: heat[y * w + x],
        })
        .collect();
    let kps = top_k(kps, config.max_keypoints);
    post::normalize_dense(desc, dim, hc, wc);
    let desc = post::to_hwc(desc, dim, hc, wc);
    let mut descriptors = vec![0f32; kps.len() * dim];
    for (k, d) in kps.iter().zip(descriptors.chunks_exact_mut(dim)) {
        post::sample_map_hwc(
            &desc,
            dim,
            hc,
            wc,
            cell_coord(k.x),
            cell_coord(k.y),
            config.interpolation,
            d,
        );
        post::l2_normalize(d);
    }
    let specular_keypoints = count_specular(frame, &kps);
    Features {
        keypoints: kps,
        descriptors,
        descriptor_dim: dim,
        specular_keypoints,
    }
}

impl Extractor for SuperPointExtractor {
    fn name(&self) -> &str {
        "superpoint"
    }

    fn descriptor_dim(&self) -> usize {
        self.dim
    }

    fn run_network(&mut self, frame: &GrayFrame<'_>) -> Result<RawOutputs, FeatureError> {
        let (width, height, semi, desc) = self.run_raw(frame)?;
        Ok(RawOutputs {
            width,
            height,
            outputs: vec![semi, desc],
        })
    }

    fn postprocessor(&self) -> Postprocessor {
        let (config, dim) = (self.config.clone(), self.dim);
        Box::new(move |raw, frame, mask| {
            let (w, h) = (raw.width, raw.height);
            let mut outs = std::mem::take(&mut raw.outputs).into_iter();
            let semi = outs.next().unwrap_or_default();
            let mut desc = outs.next().unwrap_or_default();
            superpoint_postprocess(w, h, &semi, &mut desc, dim, frame, mask, &config)
        })
    }
}

/// One convolution's parameters: weight (out, in, k, k) row-major and bias (out).
#[derive(Debug, Clone, PartialEq)]
pub struct ConvParams {
    /// Weight, `out * in * k * k` floats.
    pub weight: Vec<f32>,
    /// Bias, `out` floats.
    pub bias: Vec<f32>,
}

/// Builds SuperPoint's ONNX graph (opset 17) from the 12 convolutions of [`SUPERPOINT_LAYERS`],
/// in that order. Fails naming the layer whose sizes are wrong.
pub fn superpoint_graph(
    layers: &[ConvParams],
    producer: &str,
    metadata: &[(&str, &str)],
) -> Result<Vec<u8>, String> {
    if layers.len() != SUPERPOINT_LAYERS.len() {
        return Err(format!(
            "expected {} convolutions, got {}",
            SUPERPOINT_LAYERS.len(),
            layers.len()
        ));
    }
    let mut g = Graph {
        name: "superpoint".into(),
        ..Default::default()
    };
    for ((name, o, i, k), p) in SUPERPOINT_LAYERS.iter().zip(layers) {
        if p.weight.len() != o * i * k * k {
            return Err(format!(
                "{name}.weight has {} values, expected {o}x{i}x{k}x{k}",
                p.weight.len()
            ));
        }
        if p.bias.len() != *o {
            return Err(format!(
                "{name}.bias has {} values, expected {o}",
                p.bias.len()
            ));
        }
        g.initializers.push(Initializer {
            name: format!("{name}.weight"),
            dims: vec![*o as i64, *i as i64, *k as i64, *k as i64],
            data: p.weight.clone(),
        });
        g.initializers.push(Initializer {
            name: format!("{name}.bias"),
            dims: vec![*o as i64],
            data: p.bias.clone(),
        });
    }
    let dyn_dims = |c: i64, h: &str, w: &str| {
        vec![
            Dim::Fixed(1),
            Dim::Fixed(c),
            Dim::Named(h.into()),
            Dim::Named(w.into()),
        ]
    };
    g.inputs
        .push(("image".into(), dyn_dims(1, "height", "width")));
    let conv = |g: &mut Graph, x: &str, name: &str, k: usize, relu: bool| -> String {
        let pad = (k / 2) as i64;
        let y = g.node(
            "Conv",
            &[x, &format!("{name}.weight"), &format!("{name}.bias")],
            &format!("{name}_out"),
            vec![
                ("kernel_shape", AttrValue::Ints(vec![k as i64, k as i64])),
                ("pads", AttrValue::Ints(vec![pad, pad, pad, pad])),
                ("strides", AttrValue::Ints(vec![1, 1])),
            ],
        );
        if relu {
            g.node("Relu", &[&y], &format!("{name}_relu"), vec![])
        } else {
            y
        }
    };
    let pool = |g: &mut Graph, x: &str, n: usize| -> String {
        g.node(
            "MaxPool",
            &[x],
            &format!("pool{n}"),
            vec![
                ("kernel_shape", AttrValue::Ints(vec![2, 2])),
                ("strides", AttrValue::Ints(vec![2, 2])),
            ],
        )
    };
    let mut x = "image".to_string();
    x = conv(&mut g, &x, "conv1a", 3, true);
    x = conv(&mut g, &x, "conv1b", 3, true);
    x = pool(&mut g, &x, 1);
    x = conv(&mut g, &x, "conv2a", 3, true);
    x = conv(&mut g, &x, "conv2b", 3, true);
    x = pool(&mut g, &x, 2);
    x = conv(&mut g, &x, "conv3a", 3, true);
    x = conv(&mut g, &x, "conv3b", 3, true);
    x = pool(&mut g, &x, 3);
    x = conv(&mut g, &x, "conv4a", 3, true);
    x = conv(&mut g, &x, "conv4b", 3, true);
    let p = conv(&mut g, &x, "convPa", 3, true);
    let semi = conv(&mut g, &p, "convPb", 1, false);
    let d = conv(&mut g, &x, "convDa", 3, true);
    let desc = conv(&mut g, &d, "convDb", 1, false);
    g.node("Identity", &[&semi], "semi", vec![]);
    g.node("Identity", &[&desc], "desc", vec![]);
    g.outputs
        .push(("semi".into(), dyn_dims(65, "height_8", "width_8")));
    g.outputs.push((
        "desc".into(),
        dyn_dims(SUPERPOINT_DIM as i64, "height_8", "width_8"),
    ));
    Ok(g.to_model_bytes(17, producer, metadata))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cell_centres() {
        assert_eq!(cell_coord(3.5), 0.0);
        assert_eq!(cell_coord(11.5), 1.0);
    }

    #[test]
    fn graph_rejects_wrong_sizes() {
        let layers: Vec<ConvParams> = SUPERPOINT_LAYERS
            .iter()
            .map(|(_, o, i, k)| ConvParams {
                weight: vec![0.0; o * i * k * k],
                bias: vec![0.0; *o],
            })
            .collect();
        let bytes = superpoint_graph(&layers, "t", &[]).unwrap();
        let io = crate::onnx::parse_graph_io(&bytes).unwrap();
        assert_eq!(io.inputs, vec!["image".to_string()]);
        assert_eq!(io.outputs, vec!["semi".to_string(), "desc".to_string()]);
        let mut bad = layers.clone();
        bad[4].bias.pop();
        let e = superpoint_graph(&bad, "t", &[]).unwrap_err();
        assert!(e.contains("conv3a.bias"), "{e}");
    }
}
