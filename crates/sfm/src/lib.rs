//! endosfm-sfm: Reconstruction state, bundle adjustment on faer, incremental mapper.
