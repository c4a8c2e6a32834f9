//! endosfm-features: Learned local features through ONNX Runtime, matching and geometric verification.
