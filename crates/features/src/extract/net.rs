//! A network with one gray image input and named float outputs: I/O checks at load time and
//! one inference call that copies the outputs out of ONNX Runtime's buffers.

use std::path::Path;

use ort::session::Session;
use ort::value::{Tensor, TensorElementType, ValueType};

use super::{label, FeatureError};
use crate::runtime::{create_session, SessionOptions};

/// An output the extractor needs: its name and, where fixed, its channel count (dimension 1).
pub(crate) struct OutputSpec {
    pub name: &'static str,
    pub channels: i64,
}

/// One output's data, copied out of ONNX Runtime (shape checked to be (1, C, H/8, W/8)).
pub(crate) struct Output {
    pub data: Vec<f32>,
}

/// A session plus the names the extractor uses.
pub(crate) struct Network {
    session: Session,
    model: String,
    input: String,
    outputs: Vec<&'static str>,
}

fn dims(vt: &ValueType) -> Option<(TensorElementType, Vec<i64>)> {
    match vt {
        ValueType::Tensor { ty, shape, .. } => Some((*ty, shape.to_vec())),
        _ => None,
    }
}

impl Network {
    /// Opens `model` and checks that it has exactly one float32 input of shape [1|?, 1, ?, ?] and
    /// the named outputs, each float32 of rank 4 with the given channel count.
    pub fn open(
        model: &Path,
        arch: &'static str,
        outputs: &[OutputSpec],
        options: &SessionOptions,
    ) -> Result<Network, FeatureError> {
        let session = create_session(model, options)?;
        Self::check(session, &label(model), arch, outputs)
    }

    /// As [`Network::open`], for a session already created.
    pub fn check(
        session: Session,
        model: &str,
        arch: &'static str,
        outputs: &[OutputSpec],
    ) -> Result<Network, FeatureError> {
        let bad = |detail: String| FeatureError::ModelIo {
            model: model.to_string(),
            arch,
            detail,
        };
        let inputs = session.inputs();
        if inputs.len() != 1 {
            return Err(bad(format!(
                "expected exactly one input (a gray image [1, 1, H, W]), found {}: {}",
                inputs.len(),
                inputs
                    .iter()
                    .map(|i| i.name().to_string())
                    .collect::<Vec<_>>()
                    .join(", ")
            )));
        }
        let inp = &inputs[0];
        let (ty, shape) = dims(inp.dtype())
            .ok_or_else(|| bad(format!("input '{}' is not a tensor", inp.name())))?;
        if ty != TensorElementType::Float32 {
            return Err(bad(format!(
                "input '{}' has type {ty:?}, expected float32",
                inp.name()
            )));
        }
        if shape.len() != 4 || !(shape[0] == 1 || shape[0] < 0) || !(shape[1] == 1 || shape[1] < 0)
        {
            return Err(bad(format!(
                "input '{}' has shape {shape:?}, expected [1, 1, H, W]",
                inp.name()
            )));
        }
        let input = inp.name().to_string();
        let outs = session.outputs();
        for spec in outputs {
            let o = outs.iter().find(|o| o.name() == spec.name).ok_or_else(|| {
                bad(format!(
                    "missing output '{}' (outputs are: {})",
                    spec.name,
                    outs.iter()
                        .map(|o| o.name().to_string())
                        .collect::<Vec<_>>()
                        .join(", ")
                ))
            })?;
            let (ty, shape) = dims(o.dtype())
                .ok_or_else(|| bad(format!("output '{}' is not a tensor", spec.name)))?;
            if ty != TensorElementType::Float32 {
                return Err(bad(format!(
                    "output '{}' has type {ty:?}, expected float32",
                    spec.name
                )));
            }
            if shape.len() != 4 || (shape[1] >= 0 && shape[1] != spec.channels) {
                return Err(bad(format!(
                    "output '{}' has shape {shape:?}, expected [1, {}, H/8, W/8]",
                    spec.name, spec.channels
                )));
            }
        }
        Ok(Network {
            session,
            model: model.to_string(),
            input,
            outputs: outputs.iter().map(|s| s.name).collect(),
        })
    }

    /// Runs the network on a (1, 1, h, w) input and returns the outputs in the order given at
    /// open time, each checked to be (1, C, h/8, w/8).
    pub fn run(&mut self, data: Vec<f32>, w: usize, h: usize) -> Result<Vec<Output>, FeatureError> {
        let err = |message: String| FeatureError::Inference {
            model: self.model.clone(),
            width: w,
            height: h,
            message,
        };
        let tensor =
            Tensor::from_array(([1usize, 1, h, w], data)).map_err(|e| err(e.to_string()))?;
        let input = self.input.clone();
        let names = self.outputs.clone();
        let model = self.model.clone();
        let results = self
            .session
            .run(ort::inputs![input.as_str() => tensor])
            .map_err(|e| FeatureError::Inference {
                model: model.clone(),
                width: w,
                height: h,
                message: e.to_string(),
            })?;
        let mut out = Vec::with_capacity(names.len());
        for name in names {
            let v = results.get(name).ok_or_else(|| FeatureError::Inference {
                model: model.clone(),
                width: w,
                height: h,
                message: format!("output '{name}' missing from the results"),
            })?;
            let (shape, data) =
                v.try_extract_tensor::<f32>()
                    .map_err(|e| FeatureError::Inference {
                        model: model.clone(),
                        width: w,
                        height: h,
                        message: format!("output '{name}': {e}"),
                    })?;
            let shape: Vec<usize> = shape.iter().map(|&d| d.max(0) as usize).collect();
            if shape.len() != 4 || shape[0] != 1 || shape[2] * 8 != h || shape[3] * 8 != w {
                return Err(FeatureError::Inference {
                    model: model.clone(),
                    width: w,
                    height: h,
                    message: format!(
                        "output '{name}' has shape {shape:?}, expected [1, C, {}, {}]",
                        h / 8,
                        w / 8
                    ),
                });
            }
            // NaN or infinite outputs (a broken export, uninitialised or diverged weights, an
            // fp16 overflow) would silently give no keypoints or NaN descriptors downstream.
            let non_finite = data.iter().filter(|v| !v.is_finite()).count();
            if non_finite > 0 {
                return Err(FeatureError::NonFiniteOutput {
                    model: model.clone(),
                    output: name.to_string(),
                    count: non_finite,
                    total: data.len(),
                    width: w,
                    height: h,
                });
            }
            out.push(Output {
                data: data.to_vec(),
            });
        }
        Ok(out)
    }
}
