//! endosfm-matching: pair selection for video, mutual-nearest-neighbour matching, geometric
//! verification into COLMAP `two_view_geometries`, and the paper's matching metrics.
