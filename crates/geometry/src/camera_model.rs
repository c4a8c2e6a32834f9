use std::fmt;
use std::str::FromStr;

/// Every camera model COLMAP 4.x knows. Files naming any of them can be read and written; the
/// projection functions in [`Camera`](crate::Camera) support the subset listed in
/// [`CameraModelId::supports_projection`].
///
/// The numeric ids and parameter orders are COLMAP's (src/colmap/sensor/models.h); they are written
/// into databases and model files verbatim, so they must never change.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize, serde::Deserialize,
)]
#[repr(i32)]
pub enum CameraModelId {
    /// `SIMPLE_PINHOLE` (0): `f, cx, cy`; no distortion.
    SimplePinhole = 0,
    /// `PINHOLE` (1): `fx, fy, cx, cy`; no distortion.
    Pinhole = 1,
    /// `SIMPLE_RADIAL` (2): `f, cx, cy, k`; one radial term.
    SimpleRadial = 2,
    /// `RADIAL` (3): `f, cx, cy, k1, k2`; two radial terms.
    Radial = 3,
    /// `OPENCV` (4): `fx, fy, cx, cy, k1, k2, p1, p2`; radial and tangential distortion.
    OpenCv = 4,
    /// `OPENCV_FISHEYE` (5): `fx, fy, cx, cy, k1, k2, k3, k4`; Kannala-Brandt on the
    /// angle to the axis (endoscopes).
    OpenCvFisheye = 5,
    /// `FULL_OPENCV` (6): `fx, fy, cx, cy, k1, k2, p1, p2, k3, k4, k5, k6`; rational radial
    /// and tangential distortion.
    FullOpenCv = 6,
    /// `FOV` (7): `fx, fy, cx, cy, omega`; field-of-view model (files only, no projection here).
    Fov = 7,
    /// `SIMPLE_RADIAL_FISHEYE` (8): `f, cx, cy, k` (files only).
    SimpleRadialFisheye = 8,
    /// `RADIAL_FISHEYE` (9): `f, cx, cy, k1, k2` (files only).
    RadialFisheye = 9,
    /// `THIN_PRISM_FISHEYE` (10): `fx, fy, cx, cy, k1, k2, p1, p2, k3, k4, sx1, sy1`
    /// (files only).
    ThinPrismFisheye = 10,
    /// `RAD_TAN_THIN_PRISM_FISHEYE` (11): 16 parameters, `fx, fy, cx, cy, k0..k5, p0, p1,
    /// s0..s3` (files only).
    RadTanThinPrismFisheye = 11,
    /// `SIMPLE_DIVISION` (12): `f, cx, cy, k`; division distortion (files only).
    SimpleDivision = 12,
    /// `DIVISION` (13): `fx, fy, cx, cy, k` (files only).
    Division = 13,
    /// `SIMPLE_FISHEYE` (14): `f, cx, cy`; equidistant fisheye (files only).
    SimpleFisheye = 14,
    /// `FISHEYE` (15): `fx, fy, cx, cy`; equidistant fisheye (files only).
    Fisheye = 15,
    /// `EUCM` (16): `fx, fy, cx, cy, alpha, beta`; extended unified camera model (files only).
    Eucm = 16,
    /// `EQUIRECTANGULAR` (17): `w, h`; panoramas (files only).
    Equirectangular = 17,
}

use CameraModelId as M;

const ALL: [CameraModelId; 18] = [
    M::SimplePinhole,
    M::Pinhole,
    M::SimpleRadial,
    M::Radial,
    M::OpenCv,
    M::OpenCvFisheye,
    M::FullOpenCv,
    M::Fov,
    M::SimpleRadialFisheye,
    M::RadialFisheye,
    M::ThinPrismFisheye,
    M::RadTanThinPrismFisheye,
    M::SimpleDivision,
    M::Division,
    M::SimpleFisheye,
    M::Fisheye,
    M::Eucm,
    M::Equirectangular,
];

impl CameraModelId {
    /// All models, in id order.
    pub fn all() -> &'static [CameraModelId] {
        &ALL
    }

    /// The model with COLMAP's numeric id, if there is one.
    pub fn from_id(id: i32) -> Option<Self> {
        usize::try_from(id).ok().and_then(|i| ALL.get(i).copied())
    }

    /// COLMAP's numeric id.
    pub fn id(self) -> i32 {
        self as i32
    }

    /// COLMAP's upper-case name, e.g. `OPENCV_FISHEYE`.
    pub fn name(self) -> &'static str {
        match self {
            M::SimplePinhole => "SIMPLE_PINHOLE",
            M::Pinhole => "PINHOLE",
            M::SimpleRadial => "SIMPLE_RADIAL",
            M::Radial => "RADIAL",
            M::OpenCv => "OPENCV",
            M::OpenCvFisheye => "OPENCV_FISHEYE",
            M::FullOpenCv => "FULL_OPENCV",
            M::Fov => "FOV",
            M::SimpleRadialFisheye => "SIMPLE_RADIAL_FISHEYE",
            M::RadialFisheye => "RADIAL_FISHEYE",
            M::ThinPrismFisheye => "THIN_PRISM_FISHEYE",
            M::RadTanThinPrismFisheye => "RAD_TAN_THIN_PRISM_FISHEYE",
            M::SimpleDivision => "SIMPLE_DIVISION",
            M::Division => "DIVISION",
            M::SimpleFisheye => "SIMPLE_FISHEYE",
            M::Fisheye => "FISHEYE",
            M::Eucm => "EUCM",
            M::Equirectangular => "EQUIRECTANGULAR",
        }
    }

    /// Parameter names in COLMAP's order.
    pub fn param_names(self) -> &'static [&'static str] {
        match self {
            M::SimplePinhole => &["f", "cx", "cy"],
            M::Pinhole => &["fx", "fy", "cx", "cy"],
            M::SimpleRadial => &["f", "cx", "cy", "k"],
            M::Radial => &["f", "cx", "cy", "k1", "k2"],
            M::OpenCv => &["fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2"],
            M::OpenCvFisheye => &["fx", "fy", "cx", "cy", "k1", "k2", "k3", "k4"],
            M::FullOpenCv => &[
                "fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6",
            ],
            M::Fov => &["fx", "fy", "cx", "cy", "omega"],
            M::SimpleRadialFisheye => &["f", "cx", "cy", "k"],
            M::RadialFisheye => &["f", "cx", "cy", "k1", "k2"],
            M::ThinPrismFisheye => &[
                "fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "k4", "sx1", "sy1",
            ],
            M::RadTanThinPrismFisheye => &[
                "fx", "fy", "cx", "cy", "k0", "k1", "k2", "k3", "k4", "k5", "p0", "p1", "s0", "s1",
                "s2", "s3",
            ],
            M::SimpleDivision => &["f", "cx", "cy", "k"],
            M::Division => &["fx", "fy", "cx", "cy", "k"],
            M::SimpleFisheye => &["f", "cx", "cy"],
            M::Fisheye => &["fx", "fy", "cx", "cy"],
            M::Eucm => &["fx", "fy", "cx", "cy", "alpha", "beta"],
            M::Equirectangular => &["w", "h"],
        }
    }

    /// Number of parameters COLMAP stores for this model.
    pub fn num_params(self) -> usize {
        self.param_names().len()
    }

    /// Whether the model has a single focal length `f` (rather than `fx`, `fy`).
    pub fn has_single_focal(self) -> bool {
        self.param_names()[0] == "f"
    }

    /// Whether [`crate::Camera`] can project and unproject with this model.
    pub fn supports_projection(self) -> bool {
        matches!(
            self,
            M::SimplePinhole
                | M::Pinhole
                | M::SimpleRadial
                | M::Radial
                | M::OpenCv
                | M::OpenCvFisheye
                | M::FullOpenCv
        )
    }
}

impl fmt::Display for CameraModelId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// A camera model name that COLMAP does not know.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown camera model '{0}' (expected one of COLMAP's names, e.g. PINHOLE, OPENCV, OPENCV_FISHEYE)")]
pub struct UnknownCameraModel(pub String);

impl FromStr for CameraModelId {
    type Err = UnknownCameraModel;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let upper = s.trim().to_ascii_uppercase();
        ALL.iter()
            .copied()
            .find(|m| m.name() == upper)
            .ok_or_else(|| UnknownCameraModel(s.to_string()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ids_round_trip_and_match_colmap() {
        for (i, m) in CameraModelId::all().iter().enumerate() {
            assert_eq!(m.id(), i as i32);
            assert_eq!(CameraModelId::from_id(i as i32), Some(*m));
            assert_eq!(m.name().parse::<CameraModelId>().unwrap(), *m);
        }
        assert_eq!(CameraModelId::from_id(18), None);
        assert_eq!(CameraModelId::from_id(-1), None);
        assert_eq!(CameraModelId::OpenCvFisheye.id(), 5);
        assert_eq!(CameraModelId::FullOpenCv.num_params(), 12);
        assert_eq!(CameraModelId::RadTanThinPrismFisheye.num_params(), 16);
        assert_eq!(CameraModelId::Equirectangular.num_params(), 2);
        assert!("opencv_fisheye".parse::<CameraModelId>().is_ok());
        assert!("KANNALA".parse::<CameraModelId>().is_err());
    }
}
