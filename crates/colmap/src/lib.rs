//! endosfm-colmap: COLMAP database, model files (binary and text) and PLY point clouds.
