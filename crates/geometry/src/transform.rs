use nalgebra::{Matrix3, Matrix3x4, Quaternion, Rotation3, UnitQuaternion, Vector3};
use std::ops::Mul;

/// A rigid transform `x' = R x + t`. As a camera pose it is `cam_from_world` (COLMAP's convention).
///
/// A pose is `cam_from_world`: `x_cam = R * x_world + t`. Quaternions are exchanged with COLMAP files
/// in (w, x, y, z) order. [`Sim3::umeyama`] is Umeyama's closed-form least-squares alignment
/// (IEEE PAMI 13(4), 1991).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rigid3 {
    /// `R`.
    pub rotation: UnitQuaternion<f64>,
    /// `t`.
    pub translation: Vector3<f64>,
}

impl Default for Rigid3 {
    fn default() -> Self {
        Self::identity()
    }
}

impl Rigid3 {
    /// The identity transform.
    pub fn identity() -> Self {
        Self {
            rotation: UnitQuaternion::identity(),
            translation: Vector3::zeros(),
        }
    }

    /// `x' = rotation * x + translation`.
    pub fn new(rotation: UnitQuaternion<f64>, translation: Vector3<f64>) -> Self {
        Self {
            rotation,
            translation,
        }
    }

    /// From a COLMAP `QW QX QY QZ` quaternion (normalised here, as COLMAP does on read) and `TX TY TZ`.
    pub fn from_colmap(qvec_wxyz: [f64; 4], tvec: [f64; 3]) -> Self {
        let [w, x, y, z] = qvec_wxyz;
        Self {
            rotation: UnitQuaternion::from_quaternion(Quaternion::new(w, x, y, z)),
            translation: Vector3::new(tvec[0], tvec[1], tvec[2]),
        }
    }

    /// The rotation as COLMAP's `[QW, QX, QY, QZ]`.
    pub fn qvec_wxyz(&self) -> [f64; 4] {
        let q = self.rotation.quaternion();
        [q.w, q.i, q.j, q.k]
    }

    /// The translation as `[TX, TY, TZ]`.
    pub fn tvec(&self) -> [f64; 3] {
        [self.translation.x, self.translation.y, self.translation.z]
    }

    /// `R p + t`.
    #[inline]
    pub fn transform_point(&self, p: &Vector3<f64>) -> Vector3<f64> {
        self.rotation * p + self.translation
    }

    /// The inverse transform (`world_from_cam` for a `cam_from_world` pose).
    pub fn inverse(&self) -> Self {
        let r_inv = self.rotation.inverse();
        Self {
            rotation: r_inv,
            translation: -(r_inv * self.translation),
        }
    }

    /// `self ∘ rhs`: `(self * rhs)(x) = self(rhs(x))`, e.g. `cam_from_world = cam_from_rig * rig_from_world`.
    pub fn compose(&self, rhs: &Rigid3) -> Rigid3 {
        Rigid3 {
            rotation: self.rotation * rhs.rotation,
            translation: self.rotation * rhs.translation + self.translation,
        }
    }

    /// The camera centre in world coordinates when `self` is `cam_from_world`: `-Rᵀ t`.
    pub fn center(&self) -> Vector3<f64> {
        -(self.rotation.inverse() * self.translation)
    }

    /// The 3x4 matrix `[R | t]`.
    pub fn to_matrix3x4(&self) -> Matrix3x4<f64> {
        let r = self.rotation.to_rotation_matrix().into_inner();
        let mut m = Matrix3x4::zeros();
        m.fixed_view_mut::<3, 3>(0, 0).copy_from(&r);
        m.set_column(3, &self.translation);
        m
    }
}

impl Mul for Rigid3 {
    type Output = Rigid3;
    fn mul(self, rhs: Rigid3) -> Rigid3 {
        self.compose(&rhs)
    }
}

impl Mul<&Rigid3> for &Rigid3 {
    type Output = Rigid3;
    fn mul(self, rhs: &Rigid3) -> Rigid3 {
        self.compose(rhs)
    }
}

/// A similarity transform `x' = s R x + t` with `s > 0`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sim3 {
    /// `s`.
    pub scale: f64,
    /// `R`.
    pub rotation: UnitQuaternion<f64>,
    /// `t`.
    pub translation: Vector3<f64>,
}

impl Default for Sim3 {
    fn default() -> Self {
        Self::identity()
    }
}

impl Sim3 {
    /// The identity transform.
    pub fn identity() -> Self {
        Self {
            scale: 1.0,
            rotation: UnitQuaternion::identity(),
            translation: Vector3::zeros(),
        }
    }

    /// `x' = scale * rotation * x + translation`.
    pub fn new(scale: f64, rotation: UnitQuaternion<f64>, translation: Vector3<f64>) -> Self {
        Self {
            scale,
            rotation,
            translation,
        }
    }

    /// `s R p + t`.
    #[inline]
    pub fn transform_point(&self, p: &Vector3<f64>) -> Vector3<f64> {
        self.scale * (self.rotation * p) + self.translation
    }

    /// The inverse: `x = (1/s) Rᵀ (x' - t)`.
    pub fn inverse(&self) -> Self {
        let r_inv = self.rotation.inverse();
        let s_inv = 1.0 / self.scale;
        Self {
            scale: s_inv,
            rotation: r_inv,
            translation: -s_inv * (r_inv * self.translation),
        }
    }

    /// `self ∘ rhs`: `(self * rhs)(x) = self(rhs(x))`.
    pub fn compose(&self, rhs: &Sim3) -> Sim3 {
        Sim3 {
            scale: self.scale * rhs.scale,
            rotation: self.rotation * rhs.rotation,
            translation: self.scale * (self.rotation * rhs.translation) + self.translation,
        }
    }

    /// The pose of the same camera after the world is mapped by `self` (new_world_from_old_world).
    ///
    /// The camera frame is scaled with the world so that the result is rigid again and projects
    /// `self(X)` to the same pixel as the old pose projected `X`; its centre is `self(old centre)`.
    pub fn transform_pose(&self, cam_from_world: &Rigid3) -> Rigid3 {
        let rotation = cam_from_world.rotation * self.rotation.inverse();
        let translation = self.scale * cam_from_world.translation - rotation * self.translation;
        Rigid3 {
            rotation,
            translation,
        }
    }

    /// Least-squares similarity (or rigid, when `estimate_scale` is false) with `dst ≈ S(src)`
    /// (Umeyama 1991). `None` for mismatched lengths, fewer than 3 points, non-finite input, or
    /// degenerate configurations (all source points coincident or collinear) where the rotation is
    /// not determined.
    pub fn umeyama(
        src: &[Vector3<f64>],
        dst: &[Vector3<f64>],
        estimate_scale: bool,
    ) -> Option<Sim3> {
        let n = src.len();
        if n != dst.len() || n < 3 {
            return None;
        }
        if src
            .iter()
            .chain(dst.iter())
            .any(|p| !p.iter().all(|v| v.is_finite()))
        {
            return None;
        }
        let inv_n = 1.0 / n as f64;
        let mu_src = src.iter().fold(Vector3::zeros(), |a, p| a + p) * inv_n;
        let mu_dst = dst.iter().fold(Vector3::zeros(), |a, p| a + p) * inv_n;
        let mut cov = Matrix3::zeros();
        let mut var_src = 0.0;
        let mut var_dst = 0.0;
        for (s, d) in src.iter().zip(dst) {
            let sc = s - mu_src;
            let dc = d - mu_dst;
            cov += dc * sc.transpose();
            var_src += sc.norm_squared();
            var_dst += dc.norm_squared();
        }
        cov *= inv_n;
        var_src *= inv_n;
        var_dst *= inv_n;
        let scale_ref = var_src.max(var_dst);
        if !(var_src > 0.0) || !(var_dst > 0.0) || var_src <= 1e-24 * scale_ref.max(1e-300) {
            return None;
        }
        let svd = cov.svd(true, true);
        let (u, v_t) = (svd.u?, svd.v_t?);
        let mut sv = svd.singular_values;
        // nalgebra does not promise an order; sort descending along with the vectors' roles below.
        let mut order = [0usize, 1, 2];
        order.sort_by(|&a, &b| sv[b].total_cmp(&sv[a]));
        let u =
            Matrix3::from_columns(&[u.column(order[0]), u.column(order[1]), u.column(order[2])]);
        let v_t = Matrix3::from_rows(&[v_t.row(order[0]), v_t.row(order[1]), v_t.row(order[2])]);
        sv = Vector3::new(sv[order[0]], sv[order[1]], sv[order[2]]);
        // Collinear or coincident points leave the rotation about their line undetermined.
        if !(sv[1] > 1e-12 * sv[0]) {
            return None;
        }
        let mut d = Vector3::new(1.0, 1.0, 1.0);
        if u.determinant() * v_t.determinant() < 0.0 {
            d[2] = -1.0;
        }
        let r = u * Matrix3::from_diagonal(&d) * v_t;
        let scale = if estimate_scale {
            sv.dot(&d) / var_src
        } else {
            1.0
        };
        if !(scale > 0.0) || !scale.is_finite() {
            return None;
        }
        // Shepperd's closed form: exact for an orthonormal input, unlike the iterative `from_matrix`.
        let rotation = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
        let translation = mu_dst - scale * (rotation * mu_src);
        Some(Sim3 {
            scale,
            rotation,
            translation,
        })
    }
}

impl Mul for Sim3 {
    type Output = Sim3;
    fn mul(self, rhs: Sim3) -> Sim3 {
        self.compose(&rhs)
    }
}

impl Mul<&Sim3> for &Sim3 {
    type Output = Sim3;
    fn mul(self, rhs: &Sim3) -> Sim3 {
        self.compose(rhs)
    }
}

/// The angle in radians, in `[0, π]`, of the rotation taking `a` to `b`.
///
/// Computed with `atan2` on the relative quaternion, which stays accurate for tiny angles where
/// `acos` of the scalar part would lose half the digits.
pub fn rotation_angle_between(a: &UnitQuaternion<f64>, b: &UnitQuaternion<f64>) -> f64 {
    let q = (a.inverse() * b).into_inner();
    2.0 * q.imag().norm().atan2(q.w.abs())
}

#[cfg(test)]
#[path = "transform_tests.rs"]
mod tests;
