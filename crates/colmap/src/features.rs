//! Feature containers stored in the database: keypoints, descriptors, matches and two-view
//! geometries, with their COLMAP blob layouts.

use nalgebra::Matrix3;

use endosfm_geometry::{Camera, Rigid3};

use crate::error::{Error, Result};

/// Offset between integer pixel indices and COLMAP image coordinates: COLMAP puts the centre of
/// the top-left pixel at (0.5, 0.5), so a detector that reports the pixel (col, row) must store
/// (col + 0.5, row + 0.5).
pub const PIXEL_CENTER_OFFSET: f32 = 0.5;

/// Keypoints of one image, `f32` row-major with 2 (x, y), 4 (x, y, scale, orientation) or 6
/// (x, y, a11, a12, a21, a22) columns: the only widths COLMAP accepts.
///
/// Coordinates follow COLMAP's convention: the centre of the top-left pixel is (0.5, 0.5), the
/// image spans [0, width] x [0, height]. Use [`Keypoints::from_pixel_indices`] for detectors that
/// report integer pixel positions (it adds [`PIXEL_CENTER_OFFSET`]).
#[derive(Debug, Clone, PartialEq)]
pub struct Keypoints {
    cols: usize,
    data: Vec<f32>,
}

impl Keypoints {
    /// Keypoints from row-major data with `cols` columns (2, 4 or 6), already in COLMAP coordinates.
    pub fn new(cols: usize, data: Vec<f32>) -> Result<Self> {
        if !matches!(cols, 2 | 4 | 6) {
            return Err(Error::Invalid(format!(
                "keypoints must have 2, 4 or 6 columns, not {cols}"
            )));
        }
        if !data.len().is_multiple_of(cols) {
            return Err(Error::Invalid(format!(
                "keypoint data has {} values, not a multiple of {cols} columns",
                data.len()
            )));
        }
        Ok(Keypoints { cols, data })
    }

    /// Two-column keypoints from (x, y) positions in COLMAP coordinates.
    pub fn from_xy(xy: &[[f32; 2]]) -> Self {
        Keypoints {
            cols: 2,
            data: xy.iter().flatten().copied().collect(),
        }
    }

    /// Two-column keypoints from integer-pixel detector output (column, row): adds 0.5 to each
    /// coordinate so the stored positions follow COLMAP's pixel-centre convention.
    pub fn from_pixel_indices(xy: &[[f32; 2]]) -> Self {
        Keypoints {
            cols: 2,
            data: xy
                .iter()
                .flat_map(|p| [p[0] + PIXEL_CENTER_OFFSET, p[1] + PIXEL_CENTER_OFFSET])
                .collect(),
        }
    }

    /// Number of keypoints (rows).
    pub fn len(&self) -> usize {
        self.data.len() / self.cols
    }
    /// True when there are no keypoints.
    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }
    /// Columns per keypoint: 2, 4 or 6.
    pub fn cols(&self) -> usize {
        self.cols
    }
    /// Row-major values.
    pub fn data(&self) -> &[f32] {
        &self.data
    }
    /// All columns of keypoint `i`.
    pub fn row(&self, i: usize) -> &[f32] {
        &self.data[i * self.cols..(i + 1) * self.cols]
    }
    /// Position of keypoint `i` (COLMAP coordinates).
    pub fn xy(&self, i: usize) -> [f32; 2] {
        [self.data[i * self.cols], self.data[i * self.cols + 1]]
    }
    /// Iterator over all positions.
    pub fn iter_xy(&self) -> impl Iterator<Item = [f32; 2]> + '_ {
        self.data.chunks_exact(self.cols).map(|r| [r[0], r[1]])
    }

    pub(crate) fn to_blob(&self) -> Vec<u8> {
        f32_blob(&self.data)
    }
}

/// The descriptor `type` column of COLMAP 4 (`FeatureExtractorType`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum DescriptorType {
    /// -1: unknown / not recorded (also what a COLMAP 3.x database implies).
    Undefined,
    /// 0: SIFT, uint8 x 128.
    Sift,
    /// 1: ALIKED n16rot, float32.
    AlikedN16Rot,
    /// 2: ALIKED n32, float32.
    AlikedN32,
    /// Any other value a future COLMAP may write.
    Other(i64),
}

impl DescriptorType {
    /// The integer stored in the database.
    pub fn id(self) -> i64 {
        match self {
            DescriptorType::Undefined => -1,
            DescriptorType::Sift => 0,
            DescriptorType::AlikedN16Rot => 1,
            DescriptorType::AlikedN32 => 2,
            DescriptorType::Other(v) => v,
        }
    }
    /// The type for a stored integer.
    pub fn from_id(id: i64) -> Self {
        match id {
            -1 => DescriptorType::Undefined,
            0 => DescriptorType::Sift,
            1 => DescriptorType::AlikedN16Rot,
            2 => DescriptorType::AlikedN32,
            v => DescriptorType::Other(v),
        }
    }
    /// COLMAP's name for the type.
    pub fn name(self) -> String {
        match self {
            DescriptorType::Undefined => "UNDEFINED".into(),
            DescriptorType::Sift => "SIFT".into(),
            DescriptorType::AlikedN16Rot => "ALIKED_N16ROT".into(),
            DescriptorType::AlikedN32 => "ALIKED_N32".into(),
            DescriptorType::Other(v) => format!("type {v}"),
        }
    }
}

/// Descriptors of one image as COLMAP stores them: `rows` x `cols` bytes, where `cols` is bytes per
/// descriptor. uint8 descriptors (SIFT) have cols = dimension; float descriptors of dimension d are
/// raw little-endian f32 with cols = 4 d.
#[derive(Debug, Clone, PartialEq)]
pub struct Descriptors {
    /// The `type` column.
    pub kind: DescriptorType,
    rows: usize,
    cols: usize,
    data: Vec<u8>,
}

impl Descriptors {
    /// uint8 descriptors of dimension `dim` (row-major, `data.len() == rows * dim`).
    pub fn from_u8(kind: DescriptorType, dim: usize, data: Vec<u8>) -> Result<Self> {
        if dim == 0 || !data.len().is_multiple_of(dim) {
            return Err(Error::Invalid(format!(
                "descriptor data of {} bytes is not a whole number of {dim}-byte rows",
                data.len()
            )));
        }
        Ok(Descriptors {
            kind,
            rows: data.len() / dim,
            cols: dim,
            data,
        })
    }

    /// float32 descriptors of dimension `dim`, stored as raw bytes (cols = 4 * dim).
    pub fn from_f32(kind: DescriptorType, dim: usize, data: &[f32]) -> Result<Self> {
        if dim == 0 || !data.len().is_multiple_of(dim) {
            return Err(Error::Invalid(format!(
                "descriptor data of {} floats is not a whole number of {dim}-float rows",
                data.len()
            )));
        }
        Ok(Descriptors {
            kind,
            rows: data.len() / dim,
            cols: 4 * dim,
            data: f32_blob(data),
        })
    }

    pub(crate) fn from_raw(kind: DescriptorType, rows: usize, cols: usize, data: Vec<u8>) -> Self {
        Descriptors {
            kind,
            rows,
            cols,
            data,
        }
    }

    /// Number of descriptors.
    pub fn rows(&self) -> usize {
        self.rows
    }
    /// Bytes per descriptor (the `cols` column).
    pub fn cols(&self) -> usize {
        self.cols
    }
    /// The raw bytes (uint8 descriptors as they are).
    pub fn bytes(&self) -> &[u8] {
        &self.data
    }
    /// True for the types COLMAP stores as float32 (ALIKED).
    pub fn is_float(&self) -> bool {
        matches!(
            self.kind,
            DescriptorType::AlikedN16Rot | DescriptorType::AlikedN32
        )
    }
    /// The bytes reinterpreted as little-endian f32 (None when cols is not a multiple of 4).
    pub fn to_f32(&self) -> Option<Vec<f32>> {
        if !self.cols.is_multiple_of(4) {
            return None;
        }
        Some(
            self.data
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect(),
        )
    }
}

/// Feature matches between two images: (index in image 1, index in image 2).
pub type Matches = Vec<[u32; 2]>;

/// `two_view_geometries.config` (COLMAP's `TwoViewGeometry::ConfigurationType`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum TwoViewConfig {
    /// 0: not verified (or no geometry found).
    Undefined,
    /// 1: too few inliers, or a geometry that cannot be used.
    Degenerate,
    /// 2: an essential matrix explains the inliers (known intrinsics).
    Calibrated,
    /// 3: only a fundamental matrix explains them (unknown intrinsics).
    Uncalibrated,
    /// 4: a homography of a plane, with enough parallax to decompose.
    Planar,
    /// 5: a homography of a pure rotation (no translation).
    Panoramic,
    /// 6: a homography, plane or rotation not told apart.
    PlanarOrPanoramic,
    /// 7: a pure 2D translation at the image border (overlaid text, a watermark).
    Watermark,
    /// 8: several motions.
    Multiple,
    /// 9: calibrated, between sensors of one rig.
    CalibratedRig,
    /// A value this version does not know.
    Other(i64),
}

impl TwoViewConfig {
    /// The stored integer.
    pub fn id(self) -> i64 {
        use TwoViewConfig::*;
        match self {
            Undefined => 0,
            Degenerate => 1,
            Calibrated => 2,
            Uncalibrated => 3,
            Planar => 4,
            Panoramic => 5,
            PlanarOrPanoramic => 6,
            Watermark => 7,
            Multiple => 8,
            CalibratedRig => 9,
            Other(v) => v,
        }
    }
    /// The config for a stored integer.
    pub fn from_id(id: i64) -> Self {
        use TwoViewConfig::*;
        match id {
            0 => Undefined,
            1 => Degenerate,
            2 => Calibrated,
            3 => Uncalibrated,
            4 => Planar,
            5 => Panoramic,
            6 => PlanarOrPanoramic,
            7 => Watermark,
            8 => Multiple,
            9 => CalibratedRig,
            v => Other(v),
        }
    }
    /// COLMAP's name.
    pub fn name(self) -> String {
        use TwoViewConfig::*;
        match self {
            Undefined => "UNDEFINED".into(),
            Degenerate => "DEGENERATE".into(),
            Calibrated => "CALIBRATED".into(),
            Uncalibrated => "UNCALIBRATED".into(),
            Planar => "PLANAR".into(),
            Panoramic => "PANORAMIC".into(),
            PlanarOrPanoramic => "PLANAR_OR_PANORAMIC".into(),
            Watermark => "WATERMARK".into(),
            Multiple => "MULTIPLE".into(),
            CalibratedRig => "CALIBRATED_RIG".into(),
            Other(v) => format!("config {v}"),
        }
    }
}

/// A camera as the database stores it: id, intrinsics and the prior-focal-length flag.
#[derive(Debug, Clone, PartialEq)]
pub struct DbCamera {
    /// COLMAP's `camera_id` (1-based).
    pub camera_id: u32,
    /// Model, size and parameters.
    pub camera: Camera,
    /// True when the focal length is trusted (e.g. from EXIF or calibration).
    pub has_prior_focal_length: bool,
}

/// A verified image pair (`two_view_geometries` row), oriented from image 1 to image 2 of the
/// request that produced or reads it.
#[derive(Debug, Clone, PartialEq)]
pub struct TwoViewGeometry {
    /// COLMAP's configuration of the pair; says which of `f`, `e`, `h` mean something.
    pub config: TwoViewConfig,
    /// Inlier matches (index in image 1, index in image 2).
    pub inlier_matches: Matches,
    /// Fundamental matrix, x2ᵀ F x1 = 0.
    pub f: Option<Matrix3<f64>>,
    /// Essential matrix.
    pub e: Option<Matrix3<f64>>,
    /// Homography, x2 ~ H x1.
    pub h: Option<Matrix3<f64>>,
    /// Relative pose cam2_from_cam1 (stored as qvec/tvec).
    pub cam2_from_cam1: Option<Rigid3>,
    /// The cameras used for verification (COLMAP 4.2 `camera1`/`camera2` blobs).
    pub camera1: Option<DbCamera>,
    /// The camera of image 2, as `camera1` is image 1's.
    pub camera2: Option<DbCamera>,
}

impl TwoViewGeometry {
    /// A geometry with only a configuration and inliers.
    pub fn new(config: TwoViewConfig, inlier_matches: Matches) -> Self {
        TwoViewGeometry {
            config,
            inlier_matches,
            f: None,
            e: None,
            h: None,
            cam2_from_cam1: None,
            camera1: None,
            camera2: None,
        }
    }

    /// The same geometry seen from image 2 to image 1: match columns swapped, F and E transposed,
    /// H inverted (None when singular), the relative pose inverted, the cameras swapped.
    pub fn inverted(&self) -> Self {
        TwoViewGeometry {
            config: self.config,
            inlier_matches: self.inlier_matches.iter().map(|m| [m[1], m[0]]).collect(),
            f: self.f.map(|f| f.transpose()),
            e: self.e.map(|e| e.transpose()),
            h: self.h.and_then(|h| h.try_inverse()),
            cam2_from_cam1: self.cam2_from_cam1.as_ref().map(|p| p.inverse()),
            camera1: self.camera2.clone(),
            camera2: self.camera1.clone(),
        }
    }
}

pub(crate) fn f32_blob(v: &[f32]) -> Vec<u8> {
    let mut out = Vec::with_capacity(v.len() * 4);
    for x in v {
        out.extend_from_slice(&x.to_le_bytes());
    }
    out
}

pub(crate) fn u32_pairs_blob(v: &[[u32; 2]]) -> Vec<u8> {
    let mut out = Vec::with_capacity(v.len() * 8);
    for m in v {
        out.extend_from_slice(&m[0].to_le_bytes());
        out.extend_from_slice(&m[1].to_le_bytes());
    }
    out
}

pub(crate) fn mat3_blob(m: &Matrix3<f64>) -> Vec<u8> {
    let mut out = Vec::with_capacity(72);
    for r in 0..3 {
        for c in 0..3 {
            out.extend_from_slice(&m[(r, c)].to_le_bytes());
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keypoint_widths_are_checked() {
        assert!(Keypoints::new(3, vec![0.0; 6]).is_err());
        assert!(Keypoints::new(4, vec![0.0; 6]).is_err());
        let k = Keypoints::new(6, vec![1.0, 2.0, 1.0, 0.0, 0.0, 1.0]).unwrap();
        assert_eq!(k.len(), 1);
        assert_eq!(k.xy(0), [1.0, 2.0]);
    }

    #[test]
    fn pixel_indices_get_the_half_pixel_offset() {
        let k = Keypoints::from_pixel_indices(&[[0.0, 0.0], [639.0, 479.0]]);
        assert_eq!(k.xy(0), [0.5, 0.5]);
        assert_eq!(k.xy(1), [639.5, 479.5]);
    }

    #[test]
    fn float_descriptors_are_raw_bytes() {
        let d =
            Descriptors::from_f32(DescriptorType::AlikedN32, 2, &[1.0, -2.0, 0.5, 3.0]).unwrap();
        assert_eq!((d.rows(), d.cols()), (2, 8));
        assert_eq!(&d.bytes()[0..4], &1.0f32.to_le_bytes());
        assert_eq!(d.to_f32().unwrap(), vec![1.0, -2.0, 0.5, 3.0]);
        assert!(Descriptors::from_u8(DescriptorType::Sift, 128, vec![0; 129]).is_err());
    }

    #[test]
    fn inversion_transposes_and_inverts() {
        let f = Matrix3::new(1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 10.0);
        let mut g = TwoViewGeometry::new(TwoViewConfig::Uncalibrated, vec![[1, 7], [2, 9]]);
        g.f = Some(f);
        g.h = Some(f);
        let inv = g.inverted();
        assert_eq!(inv.inlier_matches, vec![[7, 1], [9, 2]]);
        assert_eq!(inv.f.unwrap(), f.transpose());
        let prod = inv.h.unwrap() * f;
        assert!((prod - Matrix3::identity()).abs().max() < 1e-12);
        assert_eq!(inv.inverted().inlier_matches, g.inlier_matches);
    }
}
