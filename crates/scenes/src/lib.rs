//! endosfm-scenes: Procedural synthetic colonoscopy scenes with exact ground truth.
