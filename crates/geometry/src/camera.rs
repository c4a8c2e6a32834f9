use crate::camera_model::{CameraModelId, UnknownCameraModel};
use nalgebra::{Matrix2, Matrix2x3, SMatrix, Vector2, Vector3};
use std::f64::consts::FRAC_PI_2;

/// The most parameters any COLMAP camera model has (RAD_TAN_THIN_PRISM_FISHEYE).
pub const MAX_CAMERA_PARAMS: usize = 16;

/// Intrinsics of one camera: a COLMAP model, the image size in pixels, and the model's parameters
/// in COLMAP's order (see [`CameraModelId::param_names`]).
///
/// Formulas follow COLMAP's `sensor/models.h`. With `(x, y) = (X/Z, Y/Z)` and `s = x² + y²`:
/// - `SIMPLE_PINHOLE`, `PINHOLE`: no distortion.
/// - `SIMPLE_RADIAL` (`k`), `RADIAL` (`k1, k2`), `OPENCV` (`k1, k2, p1, p2`) and `FULL_OPENCV`
///   (`k1, k2, p1, p2, k3, k4, k5, k6`) are all instances of the rational radial-tangential model
///   `R = (1 + k1 s + k2 s² + k3 s³) / (1 + k4 s + k5 s² + k6 s³)`,
///   `x_d = x R + 2 p1 x y + p2 (s + 2x²)`, `y_d = y R + 2 p2 x y + p1 (s + 2y²)`.
/// - `OPENCV_FISHEYE` (Kannala-Brandt): `θ = atan(√s)`, `θ_d = θ (1 + k1 θ² + k2 θ⁴ + k3 θ⁶ + k4 θ⁸)`,
///   `(x_d, y_d) = (θ_d / √s) (x, y)`.
///
/// Pixels are `u = fx x_d + cx`, `v = fy y_d + cy` (one `f` for the `SIMPLE_*`/`RADIAL` models); the
/// centre of the top-left pixel is (0.5, 0.5), as in COLMAP.
///
/// Validity domain: points must be in front of the camera (`Z > 0`), and the radial mapping
/// `r -> r_d` (or `θ -> θ_d` for the fisheye) must be monotone on `[0, r]`; beyond the first turning
/// point the distortion folds back and a pixel no longer has a unique ray. Outside the domain
/// projection returns `None`. Projection allocates nothing: bundle adjustment calls it per residual.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Camera {
    /// COLMAP camera model.
    pub model: CameraModelId,
    /// Image width in pixels.
    pub width: u64,
    /// Image height in pixels.
    pub height: u64,
    /// `model.num_params()` values in COLMAP's order; a wrong length makes projection return `None`.
    pub params: Vec<f64>,
}

/// Why a camera could not be built or parsed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CameraError {
    /// The model name is not one of COLMAP's.
    #[error(transparent)]
    UnknownModel(#[from] UnknownCameraModel),
    /// The parameter list has the wrong length for the model.
    #[error("camera model {model} takes {expected} parameters ({}), got {got}", .model.param_names().join(","))]
    WrongParamCount {
        /// The model named.
        model: CameraModelId,
        /// Parameters the model takes.
        expected: usize,
        /// Parameters given.
        got: usize,
    },
    /// A parameter string entry does not parse as a number.
    #[error("camera parameter {index} ('{name}') of {model} is not a number: '{text}'")]
    BadParam {
        /// The model named.
        model: CameraModelId,
        /// Zero-based position in the list.
        index: usize,
        /// The parameter's name in COLMAP's order (e.g. `fx`).
        name: &'static str,
        /// The entry as given.
        text: String,
    },
    /// A parameter is NaN or infinite.
    #[error("camera parameter {index} ('{name}') of {model} is not finite: {value}")]
    NonFiniteParam {
        /// The model named.
        model: CameraModelId,
        /// Zero-based position in the list.
        index: usize,
        /// The parameter's name in COLMAP's order.
        name: &'static str,
        /// The value given.
        value: f64,
    },
    /// The model can be stored but not projected with.
    #[error("camera model {0} has no projection implemented (supported: SIMPLE_PINHOLE, PINHOLE, SIMPLE_RADIAL, RADIAL, OPENCV, OPENCV_FISHEYE, FULL_OPENCV)")]
    UnsupportedModel(CameraModelId),
    /// The image has no pixels.
    #[error("image size {width}x{height} is empty (width and height must be positive)")]
    EmptyImage {
        /// Width in pixels.
        width: u64,
        /// Height in pixels.
        height: u64,
    },
    /// A focal length is zero or negative.
    #[error("focal length {name} = {} must be positive", format_g17(*.value))]
    NonPositiveFocalLength {
        /// `f`, `fx` or `fy`.
        name: &'static str,
        /// The value given (pixels).
        value: f64,
    },
    /// The principal point lies outside the image.
    #[error("principal point {name} = {} is outside the image (0..{limit})", format_g17(*.value))]
    PrincipalPointOutside {
        /// `cx` or `cy`.
        name: &'static str,
        /// The value given (pixels).
        value: f64,
        /// The image width (for `cx`) or height (for `cy`) in pixels.
        limit: u64,
    },
}

/// A projected pixel with its derivatives, from [`Camera::project_with_jacobians`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ProjectionJacobians {
    /// The pixel.
    pub uv: Vector2<f64>,
    /// `d uv / d p_cam`.
    pub d_point: Matrix2x3<f64>,
    /// `d uv / d params`, columns in the model's parameter order; only the first
    /// `model.num_params()` columns are meaningful (the rest are zero).
    pub d_params: SMatrix<f64, 2, 16>,
}

/// Formats `x` like C's `printf("%.17g")` (what COLMAP writes with `std::setprecision(17)`):
/// 17 significant digits, trailing zeros removed, exponent form outside `1e-4 <= |x| < 1e17`.
/// Parsing the result gives back exactly `x`.
pub fn format_g17(x: f64) -> String {
    if !x.is_finite() {
        return if x.is_nan() {
            "nan".into()
        } else if x > 0.0 {
            "inf".into()
        } else {
            "-inf".into()
        };
    }
    if x == 0.0 {
        return if x.is_sign_negative() { "-0" } else { "0" }.into();
    }
    let sci = format!("{:.16e}", x);
    let (mantissa, exp) = sci.split_once('e').expect("exponent format always has 'e'");
    let exp: i32 = exp.parse().expect("exponent is an integer");
    fn strip(s: &str) -> &str {
        if s.contains('.') {
            s.trim_end_matches('0').trim_end_matches('.')
        } else {
            s
        }
    }
    if (-4..17).contains(&exp) {
        let fixed = format!("{:.*}", (16 - exp) as usize, x);
        strip(&fixed).to_string()
    } else {
        let sign = if exp < 0 { '-' } else { '+' };
        format!("{}e{}{:02}", strip(mantissa), sign, exp.abs())
    }
}

// ---------------------------------------------------------------------------------------------
// Model layout and distortion kernels.

/// General radial-tangential coefficient slots: k1..k6 at 0..6, p1 at 6, p2 at 7.
const RT_P1: usize = 6;
const RT_P2: usize = 7;
/// Where each model's distortion parameters go in the general radial-tangential coefficients.
const MAP_SIMPLE_RADIAL: &[usize] = &[0];
const MAP_RADIAL: &[usize] = &[0, 1];
const MAP_OPENCV: &[usize] = &[0, 1, RT_P1, RT_P2];
const MAP_FULL_OPENCV: &[usize] = &[0, 1, RT_P1, RT_P2, 2, 3, 4, 5];
const MAP_FISHEYE: &[usize] = &[0, 1, 2, 3];

#[derive(Clone, Copy, PartialEq, Eq)]
enum Kind {
    None,
    RadTan,
    Fisheye,
}

/// The model's parameters unpacked for the kernels (copied, so no allocation).
#[derive(Clone, Copy)]
struct Intrinsics {
    fx: f64,
    fy: f64,
    cx: f64,
    cy: f64,
    single_focal: bool,
    kind: Kind,
    /// Index of the first distortion parameter in `params`.
    extra0: usize,
    /// Distortion parameter j of the model is general coefficient `map[j]`.
    map: &'static [usize],
    /// General coefficients: radial-tangential slots, or fisheye k1..k4 in 0..4.
    c: [f64; 8],
}

impl Intrinsics {
    #[inline]
    fn from_camera(cam: &Camera) -> Option<Intrinsics> {
        let p = cam.params.as_slice();
        let (single_focal, kind, map): (bool, Kind, &'static [usize]) = match cam.model {
            CameraModelId::SimplePinhole => (true, Kind::None, &[]),
            CameraModelId::Pinhole => (false, Kind::None, &[]),
            CameraModelId::SimpleRadial => (true, Kind::RadTan, MAP_SIMPLE_RADIAL),
            CameraModelId::Radial => (true, Kind::RadTan, MAP_RADIAL),
            CameraModelId::OpenCv => (false, Kind::RadTan, MAP_OPENCV),
            CameraModelId::FullOpenCv => (false, Kind::RadTan, MAP_FULL_OPENCV),
            CameraModelId::OpenCvFisheye => (false, Kind::Fisheye, MAP_FISHEYE),
            _ => return None,
        };
        let extra0 = if single_focal { 3 } else { 4 };
        if p.len() != extra0 + map.len() {
            return None;
        }
        let (fx, fy, cx, cy) = if single_focal {
            (p[0], p[0], p[1], p[2])
        } else {
            (p[0], p[1], p[2], p[3])
        };
        let mut c = [0.0; 8];
        for (j, &slot) in map.iter().enumerate() {
            c[slot] = p[extra0 + j];
        }
        Some(Intrinsics {
            fx,
            fy,
            cx,
            cy,
            single_focal,
            kind,
            extra0,
            map,
            c,
        })
    }

    /// Whether the normalized point lies in the model's valid domain.
    #[inline]
    fn valid_normalized(&self, x: f64, y: f64) -> bool {
        if !(x.is_finite() && y.is_finite()) {
            return false;
        }
        let s = x * x + y * y;
        match self.kind {
            Kind::None => true,
            Kind::RadTan => radtan_monotone_up_to(&self.c, s),
            Kind::Fisheye => {
                let theta = s.sqrt().atan();
                fisheye_monotone_up_to(&self.c, theta)
            }
        }
    }

    /// Distorted normalized coordinates, `None` outside the valid domain. The fisheye shares its
    /// `atan` between the check and the mapping.
    #[inline]
    fn distort_checked(&self, x: f64, y: f64) -> Option<(f64, f64)> {
        if self.kind == Kind::Fisheye {
            if !(x.is_finite() && y.is_finite()) {
                return None;
            }
            let f = fisheye_factor(&self.c, x * x + y * y);
            return fisheye_monotone_up_to(&self.c, f.theta).then_some((f.scale * x, f.scale * y));
        }
        self.valid_normalized(x, y).then(|| self.distort(x, y))
    }

    /// Distorted normalized coordinates (no validity check).
    #[inline]
    fn distort(&self, x: f64, y: f64) -> (f64, f64) {
        let c = &self.c;
        match self.kind {
            Kind::None => (x, y),
            Kind::RadTan => {
                let s = x * x + y * y;
                let n = 1.0 + s * (c[0] + s * (c[1] + s * c[2]));
                let d = 1.0 + s * (c[3] + s * (c[4] + s * c[5]));
                // Same operation order as `distort_jac`, so both give bit-identical pixels.
                let r = n * (1.0 / d);
                let xy = x * y;
                (
                    x * r + 2.0 * c[RT_P1] * xy + c[RT_P2] * (s + 2.0 * x * x),
                    y * r + 2.0 * c[RT_P2] * xy + c[RT_P1] * (s + 2.0 * y * y),
                )
            }
            Kind::Fisheye => {
                let f = fisheye_factor(c, x * x + y * y);
                (f.scale * x, f.scale * y)
            }
        }
    }

    /// Distorted coordinates, `d(xd, yd)/d(x, y)`, and `d(xd, yd)/d(model distortion param j)` in
    /// columns `0..map.len()`.
    #[inline]
    fn distort_jac(&self, x: f64, y: f64) -> (f64, f64, Matrix2<f64>, [[f64; 8]; 2]) {
        let c = &self.c;
        let mut dk = [[0.0; 8]; 2];
        match self.kind {
            Kind::None => (x, y, Matrix2::identity(), dk),
            Kind::RadTan => {
                let s = x * x + y * y;
                let (p1, p2) = (c[RT_P1], c[RT_P2]);
                let n = 1.0 + s * (c[0] + s * (c[1] + s * c[2]));
                let d = 1.0 + s * (c[3] + s * (c[4] + s * c[5]));
                let dn = c[0] + s * (2.0 * c[1] + 3.0 * s * c[2]);
                let dd = c[3] + s * (2.0 * c[4] + 3.0 * s * c[5]);
                let inv_d = 1.0 / d;
                let r = n * inv_d;
                let r_s = (dn * d - n * dd) * inv_d * inv_d;
                let xy = x * y;
                let xd = x * r + 2.0 * p1 * xy + p2 * (s + 2.0 * x * x);
                let yd = y * r + 2.0 * p2 * xy + p1 * (s + 2.0 * y * y);
                let j = Matrix2::new(
                    r + 2.0 * x * x * r_s + 2.0 * p1 * y + 6.0 * p2 * x,
                    2.0 * xy * r_s + 2.0 * p1 * x + 2.0 * p2 * y,
                    2.0 * xy * r_s + 2.0 * p2 * y + 2.0 * p1 * x,
                    r + 2.0 * y * y * r_s + 2.0 * p2 * x + 6.0 * p1 * y,
                );
                let s2 = s * s;
                let s3 = s2 * s;
                let nd2 = n * inv_d * inv_d;
                // dR / d(k1..k6)
                let dr = [
                    s * inv_d,
                    s2 * inv_d,
                    s3 * inv_d,
                    -nd2 * s,
                    -nd2 * s2,
                    -nd2 * s3,
                ];
                for (col, &slot) in self.map.iter().enumerate() {
                    let (a, b) = match slot {
                        RT_P1 => (2.0 * xy, s + 2.0 * y * y),
                        RT_P2 => (s + 2.0 * x * x, 2.0 * xy),
                        k => (x * dr[k], y * dr[k]),
                    };
                    dk[0][col] = a;
                    dk[1][col] = b;
                }
                (xd, yd, j, dk)
            }
            Kind::Fisheye => {
                let f = fisheye_factor(c, x * x + y * y);
                let j = Matrix2::new(
                    f.scale + f.q * x * x,
                    f.q * x * y,
                    f.q * x * y,
                    f.scale + f.q * y * y,
                );
                // d θd / d k_i = θ^(2i+1), so d xd / d k_i = x (θ/r) θ^(2i).
                let mut tp = f.theta_over_r;
                let [row0, row1] = &mut dk;
                for (d0, d1) in row0.iter_mut().zip(row1.iter_mut()).take(4) {
                    tp *= f.t;
                    *d0 = x * tp;
                    *d1 = y * tp;
                }
                (f.scale * x, f.scale * y, j, dk)
            }
        }
    }
}

/// `θ_d / r` and related quantities of the fisheye at `s = r²`.
struct FisheyeFactor {
    /// `θ_d / r` (tends to 1 at the optical axis).
    scale: f64,
    /// `(d scale / d r) / r` (finite at the axis).
    q: f64,
    /// `θ / r`.
    theta_over_r: f64,
    /// `θ²`.
    t: f64,
    /// `θ`, the angle from the optical axis.
    theta: f64,
}

#[inline]
fn fisheye_factor(k: &[f64; 8], s: f64) -> FisheyeFactor {
    let r = s.sqrt();
    let theta = r.atan();
    let t = theta * theta;
    let poly = 1.0 + t * (k[0] + t * (k[1] + t * (k[2] + t * k[3])));
    // Below this radius the closed forms divide 0 by 0; the Taylor expansions
    // θ/r = 1 - r²/3 + ..., θd/r = 1 + (k1 - 1/3) r² + ... are exact to machine precision there.
    if r < 1e-8 {
        let c1 = k[0] - 1.0 / 3.0;
        return FisheyeFactor {
            scale: 1.0 + c1 * s,
            q: 2.0 * c1,
            theta_over_r: 1.0 - s / 3.0,
            t,
            theta,
        };
    }
    let theta_over_r = theta / r;
    let scale = theta_over_r * poly;
    // d θd/dθ, then chain rule with dθ/dr = 1/(1+r²).
    let dpoly = 1.0 + t * (3.0 * k[0] + t * (5.0 * k[1] + t * (7.0 * k[2] + t * 9.0 * k[3])));
    let dscale_dr = (dpoly / (1.0 + s) - scale) / r;
    FisheyeFactor {
        scale,
        q: dscale_dr / r,
        theta_over_r,
        t,
        theta,
    }
}

// ---------------------------------------------------------------------------------------------
// Polynomial positivity (validity domains).

const POLY_MAX: usize = 8;

#[inline]
fn poly_eval(c: &[f64], t: f64) -> f64 {
    c.iter().rev().fold(0.0, |acc, &a| acc * t + a)
}

/// One root in `[a, b]` of a polynomial monotone there, found by bisection (exact endpoints kept).
fn bisect_monotone(c: &[f64], mut a: f64, mut b: f64) -> Option<f64> {
    let fa = poly_eval(c, a);
    let fb = poly_eval(c, b);
    if fa == 0.0 {
        return Some(a);
    }
    if fb == 0.0 {
        return Some(b);
    }
    if (fa > 0.0) == (fb > 0.0) || !fa.is_finite() || !fb.is_finite() {
        return None;
    }
    let a_pos = fa > 0.0;
    for _ in 0..2100 {
        let m = 0.5 * (a + b);
        if m <= a || m >= b {
            break;
        }
        let fm = poly_eval(c, m);
        if fm == 0.0 {
            return Some(m);
        }
        if (fm > 0.0) == a_pos {
            a = m;
        } else {
            b = m;
        }
    }
    Some(0.5 * (a + b))
}

/// The real roots of `c[0] + c[1] t + ...` in `[lo, hi]`, ascending, written to `out`; returns their
/// count. Exact isolation: between consecutive roots of the derivative (found recursively) the
/// polynomial is monotone, so each such interval holds at most one root.
fn poly_roots_in(c: &[f64], lo: f64, hi: f64, out: &mut [f64; POLY_MAX]) -> usize {
    let mut deg = c.len().saturating_sub(1).min(POLY_MAX - 1);
    while deg > 0 && c[deg] == 0.0 {
        deg -= 1;
    }
    if deg == 0 {
        return 0;
    }
    let c = &c[..=deg];
    if deg == 1 {
        let r = -c[0] / c[1];
        if r >= lo && r <= hi {
            out[0] = r;
            return 1;
        }
        return 0;
    }
    let mut d = [0.0; POLY_MAX];
    for i in 1..=deg {
        d[i - 1] = c[i] * i as f64;
    }
    let mut crit = [0.0; POLY_MAX];
    let nc = poly_roots_in(&d[..deg], lo, hi, &mut crit);
    let mut n = 0;
    let mut a = lo;
    for &b in crit[..nc].iter().chain(std::iter::once(&hi)) {
        if let Some(r) = bisect_monotone(c, a, b) {
            if (n == 0 || r > out[n - 1]) && n < POLY_MAX {
                out[n] = r;
                n += 1;
            }
        }
        a = b;
    }
    n
}

/// The smallest root of the polynomial in `[0, hi]`.
fn poly_first_root(c: &[f64], hi: f64) -> Option<f64> {
    let mut roots = [0.0; POLY_MAX];
    let n = poly_roots_in(c, 0.0, hi, &mut roots);
    (n > 0).then(|| roots[0])
}

/// Sufficient test for positivity on `[0, t0]` (`t0 >= 0`): the negative terms are smallest at
/// `t0`, so `c[0] + Σ_{c[i] < 0} c[i] t0^i > 0` implies the polynomial is positive there.
#[inline]
fn poly_positive_fast(c: &[f64], t0: f64) -> bool {
    let mut lower = c[0];
    let mut tp = 1.0;
    for &a in &c[1..] {
        tp *= t0;
        if a < 0.0 {
            lower += a * tp;
        }
    }
    lower > 0.0
}

/// Per-thread memo of monotone limits for the last few distortion parameter sets: computing a
/// limit isolates polynomial roots (hundreds of ns), while bundle adjustment asks about the same
/// few cameras millions of times. `Camera` keeps public fields, so it cannot cache this itself.
struct LimitCache {
    entries: [(u8, [u64; 8], f64); 8],
    len: usize,
    next: usize,
}

thread_local! {
    static LIMITS: std::cell::RefCell<LimitCache> = const {
        std::cell::RefCell::new(LimitCache { entries: [(0, [0; 8], 0.0); 8], len: 0, next: 0 })
    };
}

#[inline]
fn cached_limit(tag: u8, c: &[f64; 8], compute: fn(&[f64; 8]) -> f64) -> f64 {
    let key = c.map(f64::to_bits);
    let hit = LIMITS.with(|cell| {
        let cache = cell.borrow();
        cache.entries[..cache.len]
            .iter()
            .find(|e| e.0 == tag && e.1 == key)
            .map(|e| e.2)
    });
    if let Some(v) = hit {
        return v;
    }
    let v = compute(c);
    LIMITS.with(|cell| {
        let mut cache = cell.borrow_mut();
        let i = cache.next;
        cache.entries[i] = (tag, key, v);
        cache.next = (i + 1) % cache.entries.len();
        cache.len = (cache.len + 1).min(cache.entries.len());
    });
    v
}

/// Whether the polynomial is strictly positive on `[0, t0]`.
#[inline]
fn poly_positive_on(c: &[f64], t0: f64) -> bool {
    if !(c[0] > 0.0) || !(t0 >= 0.0) {
        return false;
    }
    if poly_positive_fast(c, t0) {
        return true;
    }
    let mut roots = [0.0; POLY_MAX];
    poly_roots_in(c, 0.0, t0, &mut roots) == 0
}

/// Numerator `g(s)` of `d r_d / d r = g(s) / D(s)²` for `r_d = r N(s)/D(s)`, and `D(s)`.
#[inline]
fn radtan_monotone_polys(c: &[f64; 8]) -> ([f64; 7], [f64; 4]) {
    let n = [1.0, c[0], c[1], c[2]];
    let d = [1.0, c[3], c[4], c[5]];
    let dn = [c[0], 2.0 * c[1], 3.0 * c[2]];
    let dd = [c[3], 2.0 * c[4], 3.0 * c[5]];
    let mut g = [0.0; 7];
    for i in 0..4 {
        for j in 0..4 {
            g[i + j] += n[i] * d[j];
        }
    }
    // + 2 s (N' D - N D')
    for i in 0..3 {
        for j in 0..4 {
            g[i + j + 1] += 2.0 * (dn[i] * d[j] - n[j] * dd[i]);
        }
    }
    (g, d)
}

/// Whether the radial part of the radial-tangential model is monotone (and its denominator
/// positive) for all `s' ∈ [0, s]`.
#[inline]
fn radtan_monotone_up_to(c: &[f64; 8], s: f64) -> bool {
    if c[2..6].iter().all(|&k| k == 0.0) {
        // Polynomial radial term (every model but FULL_OPENCV): g = 1 + 3 k1 s + 5 k2 s², D = 1.
        if c[0] >= 0.0 && c[1] >= 0.0 {
            return true;
        }
        return poly_positive_on(&[1.0, 3.0 * c[0], 5.0 * c[1]], s);
    }
    let (g, d) = radtan_monotone_polys(c);
    if !(s >= 0.0) {
        return false;
    }
    if poly_positive_fast(&d, s) && poly_positive_fast(&g, s) {
        return true;
    }
    let limit = radtan_s_limit_cached(c);
    if s <= RADTAN_S_MAX || limit.is_finite() {
        s < limit
    } else {
        poly_positive_on(&d, s) && poly_positive_on(&g, s)
    }
}

/// [`radtan_s_limit`] memoised; infinity when there is no turning point below `RADTAN_S_MAX`.
#[inline]
fn radtan_s_limit_cached(c: &[f64; 8]) -> f64 {
    cached_limit(1, c, |c| radtan_s_limit(c).unwrap_or(f64::INFINITY))
}

#[inline]
fn fisheye_derivative_poly(k: &[f64; 8]) -> [f64; 5] {
    [1.0, 3.0 * k[0], 5.0 * k[1], 7.0 * k[2], 9.0 * k[3]]
}

/// Whether `θ_d(θ')` is increasing for all `θ' ∈ [0, θ]` and `θ < π/2`.
#[inline]
fn fisheye_monotone_up_to(k: &[f64; 8], theta: f64) -> bool {
    theta < FRAC_PI_2
        && (poly_positive_fast(&fisheye_derivative_poly(k), theta * theta)
            || theta < cached_limit(2, k, fisheye_theta_limit))
}

/// The largest angle from the optical axis (radians, at most π/2 exclusive) the fisheye can image.
fn fisheye_theta_limit(k: &[f64; 8]) -> f64 {
    let h = fisheye_derivative_poly(k);
    match poly_first_root(&h, FRAC_PI_2 * FRAC_PI_2) {
        Some(t) => t.sqrt(),
        None => FRAC_PI_2,
    }
}

/// Upper bound on `s = r²` searched for radial-tangential turning points (r = 1e4: 89.994°).
const RADTAN_S_MAX: f64 = 1e8;

/// The largest `s = r²` of the radial-tangential model's monotone region, if it is bounded.
fn radtan_s_limit(c: &[f64; 8]) -> Option<f64> {
    let (g, d) = radtan_monotone_polys(c);
    match (
        poly_first_root(&g, RADTAN_S_MAX),
        poly_first_root(&d, RADTAN_S_MAX),
    ) {
        (Some(a), Some(b)) => Some(a.min(b)),
        (a, b) => a.or(b),
    }
}

/// Safeguarded Newton for an increasing `f` with `f(lo) <= target < f(hi)`.
fn solve_increasing(
    f: impl Fn(f64) -> (f64, f64),
    target: f64,
    mut lo: f64,
    mut hi: f64,
    x0: f64,
) -> f64 {
    let mut x = x0.clamp(lo, hi);
    for _ in 0..200 {
        let (fx, dfx) = f(x);
        let res = fx - target;
        if res == 0.0 {
            return x;
        }
        if res > 0.0 {
            hi = x;
        } else {
            lo = x;
        }
        let mut next = x - res / dfx;
        if !(next > lo && next < hi && dfx > 0.0) {
            next = 0.5 * (lo + hi);
        }
        if (next - x).abs() <= 4.0 * f64::EPSILON * x.abs().max(f64::MIN_POSITIVE) {
            return next;
        }
        x = next;
    }
    x
}

impl Camera {
    /// A camera; fails when the number of parameters does not match the model or one is not finite.
    /// Models without projection support are accepted (they can still be stored and written).
    pub fn new(
        model: CameraModelId,
        width: u64,
        height: u64,
        params: Vec<f64>,
    ) -> Result<Camera, CameraError> {
        if params.len() != model.num_params() {
            return Err(CameraError::WrongParamCount {
                model,
                expected: model.num_params(),
                got: params.len(),
            });
        }
        if let Some((index, &value)) = params.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            return Err(CameraError::NonFiniteParam {
                model,
                index,
                name: model.param_names()[index],
                value,
            });
        }
        Ok(Camera {
            model,
            width,
            height,
            params,
        })
    }

    /// Checks that this camera can describe a real image: width and height positive, the right
    /// number of parameters, every parameter finite, focal lengths (`f`, `fx`, `fy`) positive and
    /// the principal point inside the image (`0 <= cx <= width`, `0 <= cy <= height`). For
    /// cameras given by users or read from calibration files; the first violation is returned.
    /// (A camera cropped from a valid one may legitimately have its principal point outside.)
    pub fn validate(&self) -> Result<(), CameraError> {
        if self.width == 0 || self.height == 0 {
            return Err(CameraError::EmptyImage {
                width: self.width,
                height: self.height,
            });
        }
        let model = self.model;
        if self.params.len() != model.num_params() {
            return Err(CameraError::WrongParamCount {
                model,
                expected: model.num_params(),
                got: self.params.len(),
            });
        }
        let names = model.param_names();
        if let Some((index, &value)) = self.params.iter().enumerate().find(|(_, v)| !v.is_finite())
        {
            return Err(CameraError::NonFiniteParam {
                model,
                index,
                name: names[index],
                value,
            });
        }
        for (&name, &value) in names.iter().zip(&self.params) {
            match name {
                "f" | "fx" | "fy" if !(value > 0.0) => {
                    return Err(CameraError::NonPositiveFocalLength { name, value });
                }
                "cx" | "cy" => {
                    let limit = if name == "cx" {
                        self.width
                    } else {
                        self.height
                    };
                    if !(value >= 0.0 && value <= limit as f64) {
                        return Err(CameraError::PrincipalPointOutside { name, value, limit });
                    }
                }
                _ => {}
            }
        }
        Ok(())
    }

    /// Parses COLMAP's model name and comma-separated parameter list, e.g.
    /// `("OPENCV_FISHEYE", 1440, 1080, "717.21,717.48,735.36,552.80,-0.13893,-0.0012396,0.00091258,-4.07e-5")`.
    /// Whitespace around each value is ignored.
    pub fn from_params_str(
        model: &str,
        width: u64,
        height: u64,
        params: &str,
    ) -> Result<Camera, CameraError> {
        let model: CameraModelId = model.parse()?;
        let names = model.param_names();
        let mut values = Vec::with_capacity(names.len());
        let trimmed = params.trim();
        if !trimmed.is_empty() {
            for (index, text) in trimmed.split(',').enumerate() {
                let text = text.trim();
                let value: f64 = text.parse().map_err(|_| CameraError::BadParam {
                    model,
                    index,
                    name: names.get(index).copied().unwrap_or("extra"),
                    text: text.to_string(),
                })?;
                values.push(value);
            }
        }
        Camera::new(model, width, height, values)
    }

    /// The parameters comma-separated, each with 17 significant digits ([`format_g17`]), as
    /// COLMAP's tools accept them; [`Camera::from_params_str`] reads them back exactly.
    pub fn params_string(&self) -> String {
        let mut s = String::new();
        for (i, &v) in self.params.iter().enumerate() {
            if i > 0 {
                s.push(',');
            }
            s.push_str(&format_g17(v));
        }
        s
    }

    /// COLMAP's initial guess: focal length `1.2 * max(width, height)`, principal point at the
    /// image centre, zero distortion (FOV's `omega` 1e-2 and EUCM's `beta` 1, EQUIRECTANGULAR's
    /// `w, h` the image size).
    pub fn default_guess(model: CameraModelId, width: u64, height: u64) -> Camera {
        let f = 1.2 * width.max(height) as f64;
        let params = model
            .param_names()
            .iter()
            .map(|&name| match name {
                "f" | "fx" | "fy" => f,
                "cx" => width as f64 / 2.0,
                "cy" => height as f64 / 2.0,
                "omega" => 1e-2,
                "beta" => 1.0,
                "w" => width as f64,
                "h" => height as f64,
                _ => 0.0,
            })
            .collect();
        Camera {
            model,
            width,
            height,
            params,
        }
    }

    /// Fails with [`CameraError::UnsupportedModel`] or [`CameraError::WrongParamCount`] when this
    /// camera cannot project.
    pub fn check_projection(&self) -> Result<(), CameraError> {
        if !self.model.supports_projection() {
            return Err(CameraError::UnsupportedModel(self.model));
        }
        if self.params.len() != self.model.num_params() {
            return Err(CameraError::WrongParamCount {
                model: self.model,
                expected: self.model.num_params(),
                got: self.params.len(),
            });
        }
        Ok(())
    }

    fn param_by_name(&self, name: &str) -> Option<f64> {
        let i = self.model.param_names().iter().position(|&n| n == name)?;
        self.params.get(i).copied()
    }

    /// `(fx, fy)`; `(f, f)` for single-focal models; `(0, 0)` for models without a focal length
    /// (EQUIRECTANGULAR) or malformed parameter vectors.
    pub fn focal_lengths(&self) -> (f64, f64) {
        if let Some(f) = self.param_by_name("f") {
            return (f, f);
        }
        match (self.param_by_name("fx"), self.param_by_name("fy")) {
            (Some(fx), Some(fy)) => (fx, fy),
            _ => (0.0, 0.0),
        }
    }

    /// `(cx, cy)`; the image centre for models without a principal point.
    pub fn principal_point(&self) -> (f64, f64) {
        match (self.param_by_name("cx"), self.param_by_name("cy")) {
            (Some(cx), Some(cy)) => (cx, cy),
            _ => (self.width as f64 / 2.0, self.height as f64 / 2.0),
        }
    }

    /// `(fx + fy) / 2`.
    pub fn mean_focal_length(&self) -> f64 {
        let (fx, fy) = self.focal_lengths();
        0.5 * (fx + fy)
    }

    fn set_param(&mut self, name: &str, value: f64) {
        if let Some(i) = self.model.param_names().iter().position(|&n| n == name) {
            if let Some(p) = self.params.get_mut(i) {
                *p = value;
            }
        }
    }

    /// The camera of the image resized by `(sx, sy)` to `new_width x new_height` (COLMAP's
    /// `Camera::Rescale`): focal lengths and principal point scale (a single `f` by `(sx+sy)/2`),
    /// distortion is unchanged. Because pixel centres sit at half-integers, pixel `uv` of the
    /// original maps to `(sx u, sy v)`.
    pub fn rescaled(&self, sx: f64, sy: f64, new_width: u64, new_height: u64) -> Camera {
        let mut out = self.clone();
        out.width = new_width;
        out.height = new_height;
        let (cx, cy) = self.principal_point();
        out.set_param("cx", sx * cx);
        out.set_param("cy", sy * cy);
        if let Some(f) = self.param_by_name("f") {
            out.set_param("f", 0.5 * (sx + sy) * f);
        }
        if let Some(fx) = self.param_by_name("fx") {
            out.set_param("fx", sx * fx);
        }
        if let Some(fy) = self.param_by_name("fy") {
            out.set_param("fy", sy * fy);
        }
        if let Some(w) = self.param_by_name("w") {
            out.set_param("w", sx * w);
        }
        if let Some(h) = self.param_by_name("h") {
            out.set_param("h", sy * h);
        }
        out
    }

    /// The camera of the `new_width x new_height` crop whose top-left corner is at pixel
    /// coordinate `(x0, y0)` of this image: the principal point moves by `-(x0, y0)`.
    pub fn cropped(&self, x0: f64, y0: f64, new_width: u64, new_height: u64) -> Camera {
        let mut out = self.clone();
        out.width = new_width;
        out.height = new_height;
        let (cx, cy) = self.principal_point();
        out.set_param("cx", cx - x0);
        out.set_param("cy", cy - y0);
        out
    }

    /// Normalized image plane `(X/Z, Y/Z)` to pixel, distortion included. `None` outside the valid
    /// domain, for unsupported models or a parameter vector of the wrong length.
    #[inline]
    pub fn img_from_cam(&self, xy: &Vector2<f64>) -> Option<Vector2<f64>> {
        let k = Intrinsics::from_camera(self)?;
        let (xd, yd) = k.distort_checked(xy.x, xy.y)?;
        Some(Vector2::new(k.fx * xd + k.cx, k.fy * yd + k.cy))
    }

    /// Pixel to normalized image plane: the inverse of [`Camera::img_from_cam`], solved by
    /// safeguarded Newton iteration for distorted models (pixel residual below 1e-10 for
    /// well-conditioned calibrations). `None` when the pixel has no ray in the valid domain.
    pub fn cam_from_img(&self, uv: &Vector2<f64>) -> Option<Vector2<f64>> {
        let k = Intrinsics::from_camera(self)?;
        if !(uv.x.is_finite() && uv.y.is_finite()) || k.fx == 0.0 || k.fy == 0.0 {
            return None;
        }
        let xd = (uv.x - k.cx) / k.fx;
        let yd = (uv.y - k.cy) / k.fy;
        match k.kind {
            Kind::None => Some(Vector2::new(xd, yd)),
            Kind::Fisheye => undistort_fisheye(&k, xd, yd),
            Kind::RadTan => undistort_radtan(&k, xd, yd),
        }
    }

    /// Projects a point in camera coordinates to a pixel. `None` behind the camera (`Z <= 0`),
    /// outside the valid domain, or for unsupported models.
    #[inline]
    pub fn project(&self, p_cam: &Vector3<f64>) -> Option<Vector2<f64>> {
        if !(p_cam.z > 0.0) {
            return None;
        }
        let inv_z = 1.0 / p_cam.z;
        self.img_from_cam(&Vector2::new(p_cam.x * inv_z, p_cam.y * inv_z))
    }

    /// The unit-length viewing ray of a pixel (always `z > 0` for the supported models).
    pub fn unproject(&self, uv: &Vector2<f64>) -> Option<Vector3<f64>> {
        let xy = self.cam_from_img(uv)?;
        Some(Vector3::new(xy.x, xy.y, 1.0).normalize())
    }

    /// Projects with analytic derivatives with respect to the point and the parameters.
    #[inline]
    pub fn project_with_jacobians(&self, p_cam: &Vector3<f64>) -> Option<ProjectionJacobians> {
        if !(p_cam.z > 0.0) {
            return None;
        }
        let k = Intrinsics::from_camera(self)?;
        let inv_z = 1.0 / p_cam.z;
        let x = p_cam.x * inv_z;
        let y = p_cam.y * inv_z;
        if !k.valid_normalized(x, y) {
            return None;
        }
        let (xd, yd, j, dk) = k.distort_jac(x, y);
        let uv = Vector2::new(k.fx * xd + k.cx, k.fy * yd + k.cy);
        // d(x, y)/d(X, Y, Z)
        let dxy = Matrix2x3::new(inv_z, 0.0, -x * inv_z, 0.0, inv_z, -y * inv_z);
        let duv_dxy = Matrix2::new(k.fx * j.m11, k.fx * j.m12, k.fy * j.m21, k.fy * j.m22);
        let d_point = duv_dxy * dxy;
        let mut d_params = SMatrix::<f64, 2, 16>::zeros();
        if k.single_focal {
            d_params[(0, 0)] = xd;
            d_params[(1, 0)] = yd;
            d_params[(0, 1)] = 1.0;
            d_params[(1, 2)] = 1.0;
        } else {
            d_params[(0, 0)] = xd;
            d_params[(1, 1)] = yd;
            d_params[(0, 2)] = 1.0;
            d_params[(1, 3)] = 1.0;
        }
        for col in 0..k.map.len() {
            d_params[(0, k.extra0 + col)] = k.fx * dk[0][col];
            d_params[(1, k.extra0 + col)] = k.fy * dk[1][col];
        }
        Some(ProjectionJacobians {
            uv,
            d_point,
            d_params,
        })
    }

    /// Whether [`Camera::project`] gives a pixel for this point.
    pub fn is_in_valid_domain(&self, p_cam: &Vector3<f64>) -> bool {
        if !(p_cam.z > 0.0) {
            return false;
        }
        match Intrinsics::from_camera(self) {
            Some(k) => {
                // Same arithmetic as `project`, so the two agree to the last bit at the edge.
                let inv_z = 1.0 / p_cam.z;
                k.valid_normalized(p_cam.x * inv_z, p_cam.y * inv_z)
            }
            None => false,
        }
    }

    /// The widest angle (radians) between a valid ray and the optical axis: π/2 unless the
    /// distortion turns back earlier (then the angle of its first turning point). For models
    /// with tangential terms only the radial part is considered.
    pub fn max_valid_angle(&self) -> Option<f64> {
        let k = Intrinsics::from_camera(self)?;
        Some(match k.kind {
            Kind::None => FRAC_PI_2,
            Kind::Fisheye => cached_limit(2, &k.c, fisheye_theta_limit),
            Kind::RadTan => match radtan_s_limit_cached(&k.c) {
                s if s.is_finite() => s.sqrt().atan(),
                _ => FRAC_PI_2,
            },
        })
    }
}

fn undistort_fisheye(k: &Intrinsics, xd: f64, yd: f64) -> Option<Vector2<f64>> {
    let rd = (xd * xd + yd * yd).sqrt();
    if rd == 0.0 {
        return Some(Vector2::new(0.0, 0.0));
    }
    let c = &k.c;
    let theta_d = |th: f64| {
        let t = th * th;
        let poly = 1.0 + t * (c[0] + t * (c[1] + t * (c[2] + t * c[3])));
        let dpoly = 1.0 + t * (3.0 * c[0] + t * (5.0 * c[1] + t * (7.0 * c[2] + t * 9.0 * c[3])));
        (th * poly, dpoly)
    };
    let limit = cached_limit(2, c, fisheye_theta_limit);
    if !(rd < theta_d(limit).0) {
        return None;
    }
    let theta = solve_increasing(theta_d, rd, 0.0, limit, rd);
    if !(theta < limit) {
        return None;
    }
    let scale = theta.tan() / rd;
    Some(Vector2::new(xd * scale, yd * scale))
}

fn undistort_radtan(k: &Intrinsics, xd: f64, yd: f64) -> Option<Vector2<f64>> {
    let c = &k.c;
    let rd = (xd * xd + yd * yd).sqrt();
    // Radial-only solve in r: exact bracketing inside the monotone region.
    let radial = |r: f64| {
        let s = r * r;
        let n = 1.0 + s * (c[0] + s * (c[1] + s * c[2]));
        let d = 1.0 + s * (c[3] + s * (c[4] + s * c[5]));
        let dn = c[0] + s * (2.0 * c[1] + 3.0 * s * c[2]);
        let dd = c[3] + s * (2.0 * c[4] + 3.0 * s * c[5]);
        (r * n / d, n / d + 2.0 * s * (dn * d - n * dd) / (d * d))
    };
    let (mut x, mut y) = if rd == 0.0 {
        (0.0, 0.0)
    } else {
        let hi = match radtan_s_limit_cached(c) {
            s if s.is_finite() => s.sqrt(),
            _ => RADTAN_S_MAX.sqrt(),
        };
        if !(rd < radial(hi).0) {
            return None;
        }
        let r = solve_increasing(radial, rd, 0.0, hi, rd);
        (xd * r / rd, yd * r / rd)
    };
    let tangential = c[RT_P1] != 0.0 || c[RT_P2] != 0.0;
    if tangential {
        // 2-D Newton on the full map from the radial-only solution. It stops at machine
        // precision of the distorted coordinates; a result whose pixel residual is still above
        // 1e-8 px (a fold of the tangential terms) is rejected.
        let scale = k.fx.abs().max(k.fy.abs()).max(1.0);
        let tiny = 2.0 * f64::EPSILON * xd.abs().max(yd.abs()).max(1.0);
        let mut converged = false;
        let mut err = f64::INFINITY;
        for _ in 0..100 {
            let (fx, fy, j, _) = k.distort_jac(x, y);
            let (ex, ey) = (fx - xd, fy - yd);
            err = ex.abs().max(ey.abs());
            if err <= tiny {
                converged = true;
                break;
            }
            let det = j.m11 * j.m22 - j.m12 * j.m21;
            if !(det.abs() > 1e-300) || !det.is_finite() {
                return None;
            }
            let dx = (j.m22 * ex - j.m12 * ey) / det;
            let dy = (-j.m21 * ex + j.m11 * ey) / det;
            x -= dx;
            y -= dy;
            if !(x.is_finite() && y.is_finite()) {
                return None;
            }
            if dx.abs().max(dy.abs()) <= 2.0 * f64::EPSILON * (1.0 + x.abs().max(y.abs())) {
                let (fx, fy) = k.distort(x, y);
                err = (fx - xd).abs().max((fy - yd).abs());
                break;
            }
        }
        converged |= err * scale < 1e-8;
        if !converged {
            return None;
        }
    }
    if !k.valid_normalized(x, y) {
        return None;
    }
    Some(Vector2::new(x, y))
}

#[cfg(test)]
#[path = "camera_tests.rs"]
mod tests;
