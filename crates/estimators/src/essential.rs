//! Essential matrices from unit bearing vectors: the five-point minimal solver and the linear
//! N-point solver, plus [`EssentialEstimator`] for [`crate::LoRansac`].
//!
//! The five-point solver follows Stewénius, Engels and Nistér (2006): the nine epipolar rows of five
//! correspondences leave a four-dimensional null space `E = xX + yY + zZ + W`; the ten cubic
//! constraints `det E = 0` and `2 E Eᵀ E − tr(E Eᵀ) E = 0` are reduced by Gauss-Jordan elimination
//! in Nistér's (2004) monomial order, which leaves a 3x3 polynomial matrix in `z` whose
//! determinant is a degree-10 polynomial; its real roots come from Sturm sequences
//! (`poly.rs`), several times cheaper than the eigenvalues of a 10x10 action matrix.
//! Working on rays instead of normalised image points makes it valid for any central camera.

use nalgebra::{Matrix3, SMatrix, Vector3};

#[cfg(target_arch = "x86_64")]
use crate::linalg::ray_lanes;
use crate::linalg::{
    epipolar_row, four_at_a_time, least_squares_null_vector_9, mat3_from_row_major, null_space_9,
    FourLaneKernel,
};
use crate::poly::horner;
use crate::ransac::Estimator;
use crate::BearingPair;

type Lin = [f64; 4];
type Quad = [f64; 10];
type Cubic = [f64; 20];

/// Exponents (x, y, z) of the cubic monomial basis; the last ten are the quadratic basis and also
/// the basis of the quotient ring used for the action matrix.
const CUBIC_EXP: [(u8, u8, u8); 20] = [
    (3, 0, 0),
    (2, 1, 0),
    (2, 0, 1),
    (1, 2, 0),
    (1, 1, 1),
    (1, 0, 2),
    (0, 3, 0),
    (0, 2, 1),
    (0, 1, 2),
    (0, 0, 3),
    (2, 0, 0),
    (1, 1, 0),
    (1, 0, 1),
    (0, 2, 0),
    (0, 1, 1),
    (0, 0, 2),
    (1, 0, 0),
    (0, 1, 0),
    (0, 0, 1),
    (0, 0, 0),
];
const LIN_EXP: [(u8, u8, u8); 4] = [(1, 0, 0), (0, 1, 0), (0, 0, 1), (0, 0, 0)];

const fn cubic_index(e: (u8, u8, u8)) -> usize {
    let mut i = 0;
    while i < 20 {
        let c = CUBIC_EXP[i];
        if c.0 == e.0 && c.1 == e.1 && c.2 == e.2 {
            return i;
        }
        i += 1;
    }
    panic!("monomial outside the cubic basis")
}

/// lin × lin → index into the quadratic basis.
const LL: [[usize; 4]; 4] = {
    let mut t = [[0usize; 4]; 4];
    let mut i = 0;
    while i < 4 {
        let mut j = 0;
        while j < 4 {
            let a = LIN_EXP[i];
            let b = LIN_EXP[j];
            t[i][j] = cubic_index((a.0 + b.0, a.1 + b.1, a.2 + b.2)) - 10;
            j += 1;
        }
        i += 1;
    }
    t
};

/// quad × lin → index into the cubic basis.
const QL: [[usize; 4]; 10] = {
    let mut t = [[0usize; 4]; 10];
    let mut i = 0;
    while i < 10 {
        let mut j = 0;
        while j < 4 {
            let a = CUBIC_EXP[i + 10];
            let b = LIN_EXP[j];
            t[i][j] = cubic_index((a.0 + b.0, a.1 + b.1, a.2 + b.2));
            j += 1;
        }
        i += 1;
    }
    t
};

fn mul_ll(a: &Lin, b: &Lin) -> Quad {
    let mut q = [0.0; 10];
    for i in 0..4 {
        for j in 0..4 {
            q[LL[i][j]] += a[i] * b[j];
        }
    }
    q
}

fn mul_ql(a: &Quad, b: &Lin) -> Cubic {
    let mut c = [0.0; 20];
    for i in 0..10 {
        if a[i] == 0.0 {
            continue;
        }
        for j in 0..4 {
            c[QL[i][j]] += a[i] * b[j];
        }
    }
    c
}

fn add_assign<const N: usize>(a: &mut [f64; N], b: &[f64; N], s: f64) {
    for i in 0..N {
        a[i] += s * b[i];
    }
}

/// All essential matrices (up to ten, Frobenius-normalised) consistent with five ray pairs.
///
/// Returns an empty vector for degenerate configurations (e.g. repeated or collinear samples).
pub fn essential_five_point(x1: &[Vector3<f64>; 5], x2: &[Vector3<f64>; 5]) -> Vec<Matrix3<f64>> {
    let rows: Vec<[f64; 9]> = (0..5).map(|i| epipolar_row(&x1[i], &x2[i])).collect();
    let Some(v) = null_space_9(&rows) else {
        return Vec::new();
    };
    let basis = [v[0], v[1], v[2], v[3]];
    // E entries as linear polynomials in (x, y, z, 1).
    let mut e = [[[0.0f64; 4]; 3]; 3];
    for r in 0..3 {
        for c in 0..3 {
            for (k, b) in basis.iter().enumerate() {
                e[r][c][k] = b[3 * r + c];
            }
        }
    }
    // E Eᵀ (quadratic).
    let mut eet = [[[0.0f64; 10]; 3]; 3];
    for i in 0..3 {
        for j in i..3 {
            let mut q = [0.0; 10];
            for (a, b) in e[i].iter().zip(&e[j]) {
                add_assign(&mut q, &mul_ll(a, b), 1.0);
            }
            eet[i][j] = q;
            eet[j][i] = q;
        }
    }
    let mut trace = [0.0; 10];
    for (i, row) in eet.iter().enumerate() {
        add_assign(&mut trace, &row[i], 1.0);
    }
    // A = 2 E Eᵀ − tr(E Eᵀ) I, then the nine constraints A E = 0.
    let mut a = eet;
    for (i, row) in a.iter_mut().enumerate() {
        for q in row.iter_mut() {
            for v in q.iter_mut() {
                *v *= 2.0;
            }
        }
        add_assign(&mut row[i], &trace, -1.0);
    }
    let mut m = SMatrix::<f64, 10, 20>::zeros();
    for i in 0..3 {
        for j in 0..3 {
            let mut c = [0.0; 20];
            for k in 0..3 {
                add_assign(&mut c, &mul_ql(&a[i][k], &e[k][j]), 1.0);
            }
            for (col, val) in c.iter().enumerate() {
                m[(3 * i + j, col)] = *val;
            }
        }
    }
    // det E by cofactor expansion along the third row.
    let minor = |r0: usize, c0: usize, r1: usize, c1: usize| -> Quad {
        let mut q = mul_ll(&e[r0][c0], &e[r1][c1]);
        add_assign(&mut q, &mul_ll(&e[r0][c1], &e[r1][c0]), -1.0);
        q
    };
    let mut det = mul_ql(&minor(0, 1, 1, 2), &e[2][0]);
    add_assign(&mut det, &mul_ql(&minor(0, 2, 1, 0), &e[2][1]), 1.0);
    add_assign(&mut det, &mul_ql(&minor(0, 0, 1, 1), &e[2][2]), 1.0);
    for (col, val) in det.iter().enumerate() {
        m[(9, col)] = *val;
    }

    // Gauss-Jordan in Nistér's monomial order: each of the ten leading monomials becomes a
    // polynomial in x·(z², z, 1), y·(z², z, 1) and (z³, z², z, 1).
    let mut lead = SMatrix::<f64, 10, 10>::zeros();
    let mut rest = SMatrix::<f64, 10, 10>::zeros();
    for r in 0..10 {
        for k in 0..10 {
            lead[(r, k)] = m[(r, NISTER_ORDER[k])];
            rest[(r, k)] = m[(r, NISTER_ORDER[10 + k])];
        }
    }
    let Some(reduced) = lead.lu().solve(&rest) else {
        return Vec::new();
    };
    if !reduced.iter().all(|v| v.is_finite()) {
        return Vec::new();
    }
    // Rows 4..9 lead with x²z, x², y²z, y², xyz, xy: (x²z row) − z·(x² row) and the two like it
    // leave three equations B(z)·(x, y, 1)ᵀ = 0, B of degrees (3, 3, 4) in z.
    let b: [[Vec<f64>; 3]; 3] = std::array::from_fn(|q| {
        let (p, r) = (4 + 2 * q, 5 + 2 * q);
        // Ascending coefficients in z of each part of a reduced row.
        let part = |row: usize, cols: &[usize]| -> Vec<f64> {
            cols.iter().rev().map(|&c| reduced[(row, c)]).collect()
        };
        let minus_z = |a: Vec<f64>, b: Vec<f64>| -> Vec<f64> {
            let mut out = vec![0.0; b.len() + 1];
            for (k, v) in a.iter().enumerate() {
                out[k] += v;
            }
            for (k, v) in b.iter().enumerate() {
                out[k + 1] -= v;
            }
            out
        };
        [
            minus_z(part(p, &[0, 1, 2]), part(r, &[0, 1, 2])),
            minus_z(part(p, &[3, 4, 5]), part(r, &[3, 4, 5])),
            minus_z(part(p, &[6, 7, 8, 9]), part(r, &[6, 7, 8, 9])),
        ]
    });
    let minor = |r0: usize, r1: usize, c0: usize, c1: usize| {
        poly_sub(
            &poly_mul(&b[r0][c0], &b[r1][c1]),
            &poly_mul(&b[r0][c1], &b[r1][c0]),
        )
    };
    let mut det = poly_mul(&b[0][0], &minor(1, 2, 1, 2));
    det = poly_sub(&det, &poly_mul(&b[0][1], &minor(1, 2, 0, 2)));
    det = poly_add(&det, &poly_mul(&b[0][2], &minor(1, 2, 0, 1)));

    let mut out = Vec::new();
    for z in crate::poly::real_roots(&det) {
        let rows: [Vector3<f64>; 3] = std::array::from_fn(|q| {
            Vector3::new(
                horner(&b[q][0], z),
                horner(&b[q][1], z),
                horner(&b[q][2], z),
            )
        });
        // (x, y, 1) spans the null space of B(z): the best-conditioned cross product of two rows.
        let v = [
            rows[0].cross(&rows[1]),
            rows[0].cross(&rows[2]),
            rows[1].cross(&rows[2]),
        ]
        .into_iter()
        .max_by(|a, b| a.z.abs().total_cmp(&b.z.abs()))
        .expect("three candidates");
        if v.z.abs() <= 1e-14 * v.norm() || !v.z.is_finite() {
            continue;
        }
        let (x, y) = (v.x / v.z, v.y / v.z);
        let ev = basis[0] * x + basis[1] * y + basis[2] * z + basis[3];
        let em = mat3_from_row_major(&ev);
        let n = em.norm();
        if n > 0.0 && n.is_finite() {
            out.push(em / n);
        }
    }
    out
}

/// Nistér's column order: the ten monomials eliminated first (x³, y³, x²y, xy², x²z, x², y²z, y²,
/// xyz, xy), then x·(z², z, 1), y·(z², z, 1), z³, z², z, 1; as indices into `CUBIC_EXP`.
const NISTER_ORDER: [usize; 20] = {
    const E: [(u8, u8, u8); 20] = [
        (3, 0, 0),
        (0, 3, 0),
        (2, 1, 0),
        (1, 2, 0),
        (2, 0, 1),
        (2, 0, 0),
        (0, 2, 1),
        (0, 2, 0),
        (1, 1, 1),
        (1, 1, 0),
        (1, 0, 2),
        (1, 0, 1),
        (1, 0, 0),
        (0, 1, 2),
        (0, 1, 1),
        (0, 1, 0),
        (0, 0, 3),
        (0, 0, 2),
        (0, 0, 1),
        (0, 0, 0),
    ];
    let mut t = [0usize; 20];
    let mut i = 0;
    while i < 20 {
        t[i] = cubic_index(E[i]);
        i += 1;
    }
    t
};

fn poly_mul(a: &[f64], b: &[f64]) -> Vec<f64> {
    let mut out = vec![0.0; a.len() + b.len() - 1];
    for (i, x) in a.iter().enumerate() {
        for (j, y) in b.iter().enumerate() {
            out[i + j] += x * y;
        }
    }
    out
}

fn poly_add_scaled(a: &[f64], b: &[f64], s: f64) -> Vec<f64> {
    let mut out = vec![0.0; a.len().max(b.len())];
    for (k, v) in a.iter().enumerate() {
        out[k] += v;
    }
    for (k, v) in b.iter().enumerate() {
        out[k] += s * v;
    }
    out
}

fn poly_add(a: &[f64], b: &[f64]) -> Vec<f64> {
    poly_add_scaled(a, b, 1.0)
}

fn poly_sub(a: &[f64], b: &[f64]) -> Vec<f64> {
    poly_add_scaled(a, b, -1.0)
}

/// Least-squares essential matrix from eight or more ray pairs, projected onto the essential
/// manifold (singular values 1, 1, 0). `None` if fewer than eight pairs or degenerate.
pub fn essential_linear(x1: &[Vector3<f64>], x2: &[Vector3<f64>]) -> Option<Matrix3<f64>> {
    if x1.len() < 8 || x1.len() != x2.len() {
        return None;
    }
    let rows: Vec<[f64; 9]> = x1.iter().zip(x2).map(|(a, b)| epipolar_row(a, b)).collect();
    let v = least_squares_null_vector_9(&rows)?;
    let e = mat3_from_row_major(&v);
    project_to_essential_matrix(&e)
}

/// Closest essential matrix (Frobenius) up to scale: singular values (1, 1, 0).
pub fn project_to_essential_matrix(e: &Matrix3<f64>) -> Option<Matrix3<f64>> {
    let svd = e.try_svd(true, true, f64::EPSILON, 200)?;
    let (u, v_t) = (svd.u?, svd.v_t?);
    let mut s = svd.singular_values;
    // nalgebra sorts singular values in descending order for 3x3.
    let mut idx = [0usize, 1, 2];
    idx.sort_by(|&a, &b| s[b].total_cmp(&s[a]));
    let mut d = Matrix3::zeros();
    d[(idx[0], idx[0])] = 1.0;
    d[(idx[1], idx[1])] = 1.0;
    s[idx[2]] = 0.0;
    let out = u * d * v_t;
    let n = out.norm();
    (n > 0.0 && n.is_finite()).then(|| out / n)
}

/// Squared angular epipolar error of a ray pair under `e`: the mean of the squared sines of the
/// angles between each ray and its epipolar plane. Multiply the square root by a focal length to
/// get an error comparable to pixels at the image centre.
pub fn angular_epipolar_error_sq(e: &Matrix3<f64>, x1: &Vector3<f64>, x2: &Vector3<f64>) -> f64 {
    // Written out, in the order nalgebra evaluates `e * x1`, `eᵀ x2` and the dot products, so that
    // the batched residuals (`EpipolarRows`) give exactly the same values.
    let m = EpipolarRows::new(e);
    m.error_sq([x1[0], x1[1], x1[2]], [x2[0], x2[1], x2[2]])
}

/// An essential or fundamental matrix's entries, for evaluating the angular epipolar error of
/// many ray pairs.
#[derive(Debug, Clone, Copy)]
pub(crate) struct EpipolarRows {
    e: [[f64; 3]; 3],
}

impl EpipolarRows {
    pub(crate) fn new(e: &Matrix3<f64>) -> Self {
        Self {
            e: std::array::from_fn(|r| std::array::from_fn(|c| e[(r, c)])),
        }
    }

    #[inline(always)]
    pub(crate) fn error_sq(&self, x1: [f64; 3], x2: [f64; 3]) -> f64 {
        let e = &self.e;
        let ex1: [f64; 3] =
            std::array::from_fn(|r| e[r][0] * x1[0] + e[r][1] * x1[1] + e[r][2] * x1[2]);
        let etx2: [f64; 3] =
            std::array::from_fn(|c| e[0][c] * x2[0] + e[1][c] * x2[1] + e[2][c] * x2[2]);
        let c = x2[0] * ex1[0] + x2[1] * ex1[1] + x2[2] * ex1[2];
        let n2 = ex1[0] * ex1[0] + ex1[1] * ex1[1] + ex1[2] * ex1[2];
        let n1 = etx2[0] * etx2[0] + etx2[1] * etx2[1] + etx2[2] * etx2[2];
        if n1 == 0.0 || n2 == 0.0 {
            return f64::INFINITY;
        }
        0.5 * c * c * (1.0 / n1 + 1.0 / n2)
    }

    /// [`Self::error_sq`] of every pair in `data` into `out` (equal lengths): four pairs at a
    /// time in AVX2 where the CPU has it, with the same operations per lane (separate multiplies
    /// and adds, no fused multiply-add), so the values are bit-identical to the scalar ones.
    pub(crate) fn errors_sq(&self, data: &[BearingPair], out: &mut [f64]) {
        four_at_a_time(self, data, out);
    }

    /// The whole groups of four of [`Self::errors_sq`]; returns how many pairs it wrote.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn errors_sq_avx2(&self, data: &[BearingPair], out: &mut [f64]) -> usize {
        use std::arch::x86_64::*;
        let n = data.len().min(out.len()) / 4 * 4;
        let e: [[__m256d; 3]; 3] =
            std::array::from_fn(|r| std::array::from_fn(|c| _mm256_set1_pd(self.e[r][c])));
        let (zero, inf, half, one) = (
            _mm256_setzero_pd(),
            _mm256_set1_pd(f64::INFINITY),
            _mm256_set1_pd(0.5),
            _mm256_set1_pd(1.0),
        );
        for k in (0..n).step_by(4) {
            let (x1, x2) = ray_lanes(&data[k..k + 4]);
            let (mul, add) = (|a, b| _mm256_mul_pd(a, b), |a, b| _mm256_add_pd(a, b));
            let ex1: [__m256d; 3] = std::array::from_fn(|r| {
                add(
                    add(mul(e[r][0], x1[0]), mul(e[r][1], x1[1])),
                    mul(e[r][2], x1[2]),
                )
            });
            let etx2: [__m256d; 3] = std::array::from_fn(|c| {
                add(
                    add(mul(e[0][c], x2[0]), mul(e[1][c], x2[1])),
                    mul(e[2][c], x2[2]),
                )
            });
            let c = add(
                add(mul(x2[0], ex1[0]), mul(x2[1], ex1[1])),
                mul(x2[2], ex1[2]),
            );
            let n2 = add(
                add(mul(ex1[0], ex1[0]), mul(ex1[1], ex1[1])),
                mul(ex1[2], ex1[2]),
            );
            let n1 = add(
                add(mul(etx2[0], etx2[0]), mul(etx2[1], etx2[1])),
                mul(etx2[2], etx2[2]),
            );
            let r = mul(
                mul(mul(half, c), c),
                add(_mm256_div_pd(one, n1), _mm256_div_pd(one, n2)),
            );
            let degenerate = _mm256_or_pd(
                _mm256_cmp_pd::<_CMP_EQ_OQ>(n1, zero),
                _mm256_cmp_pd::<_CMP_EQ_OQ>(n2, zero),
            );
            _mm256_storeu_pd(
                out[k..k + 4].as_mut_ptr(),
                _mm256_blendv_pd(r, inf, degenerate),
            );
        }
        n
    }
}

impl FourLaneKernel for EpipolarRows {
    fn value(&self, d: &BearingPair) -> f64 {
        self.error_sq([d.x1[0], d.x1[1], d.x1[2]], [d.x2[0], d.x2[1], d.x2[2]])
    }

    #[cfg(target_arch = "x86_64")]
    unsafe fn groups_avx2(&self, data: &[BearingPair], out: &mut [f64]) -> usize {
        // SAFETY: the caller guarantees AVX2.
        unsafe { self.errors_sq_avx2(data, out) }
    }
}

/// [`Estimator`] for essential matrices on [`BearingPair`]s; residuals are
/// [`angular_epipolar_error_sq`] (radians²), so the RANSAC threshold is `(pixels / focal)²`.
#[derive(Debug, Clone, Copy, Default)]
pub struct EssentialEstimator;

impl Estimator for EssentialEstimator {
    type Datum = BearingPair;
    type Model = Matrix3<f64>;

    fn min_samples(&self) -> usize {
        5
    }

    fn estimate(&self, samples: &[BearingPair]) -> Vec<Matrix3<f64>> {
        match samples.len() {
            0..=4 => Vec::new(),
            5..=7 => {
                let x1: [Vector3<f64>; 5] = std::array::from_fn(|i| samples[i].x1);
                let x2: [Vector3<f64>; 5] = std::array::from_fn(|i| samples[i].x2);
                essential_five_point(&x1, &x2)
            }
            _ => {
                let x1: Vec<_> = samples.iter().map(|s| s.x1).collect();
                let x2: Vec<_> = samples.iter().map(|s| s.x2).collect();
                essential_linear(&x1, &x2).into_iter().collect()
            }
        }
    }

    fn residual(&self, model: &Matrix3<f64>, datum: &BearingPair) -> f64 {
        angular_epipolar_error_sq(model, &datum.x1, &datum.x2)
    }

    fn residuals(&self, model: &Matrix3<f64>, data: &[BearingPair], out: &mut [f64]) {
        EpipolarRows::new(model).errors_sq(data, out);
    }

    fn is_valid(&self, d: &BearingPair) -> bool {
        d.is_finite()
    }
}

#[cfg(test)]
mod batch_tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    #[test]
    fn batched_epipolar_errors_equal_the_scalar_ones_bit_for_bit() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let e = Matrix3::from_fn(|_, _| rng.random_range(-1.0..1.0));
        let mut data: Vec<BearingPair> = (0..103)
            .map(|_| BearingPair {
                x1: Vector3::from_fn(|_, _| rng.random_range(-1.0..1.0)).normalize(),
                x2: Vector3::from_fn(|_, _| rng.random_range(-1.0..1.0)).normalize(),
            })
            .collect();
        // A zero ray: the infinite-error branch in a batched lane.
        data[6].x1 = Vector3::zeros();
        let mut out = vec![0.0; data.len()];
        EpipolarRows::new(&e).errors_sq(&data, &mut out);
        for (d, &o) in data.iter().zip(&out) {
            let want = angular_epipolar_error_sq(&e, &d.x1, &d.x2);
            assert_eq!(o.to_bits(), want.to_bits(), "{o} vs {want}");
        }
        assert!(out[6].is_infinite());
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use nalgebra::{Rotation3, UnitQuaternion};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// A random scene: relative pose and `n` exact ray pairs (points in front of both cameras,
    /// optionally wide-angle so that some rays have z <= 0 as with a fisheye lens).
    pub(crate) fn synthetic_pair(
        seed: u64,
        n: usize,
        wide: bool,
    ) -> (UnitQuaternion<f64>, Vector3<f64>, Vec<BearingPair>) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let axis = Vector3::new(
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
        );
        let angle = rng.random_range(0.05..0.5);
        let r = UnitQuaternion::from_scaled_axis(axis.normalize() * angle);
        let t = Vector3::new(
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
            rng.random_range(-0.5..0.5),
        )
        .normalize();
        let mut pairs = Vec::with_capacity(n);
        while pairs.len() < n {
            // Points around camera 1; a wide field of view includes points beside and behind.
            let p = if wide {
                let dir = Vector3::new(
                    rng.random_range(-1.0..1.0),
                    rng.random_range(-1.0..1.0),
                    rng.random_range(-0.3..1.0),
                );
                dir.normalize() * rng.random_range(2.0..8.0)
            } else {
                Vector3::new(
                    rng.random_range(-2.0..2.0),
                    rng.random_range(-2.0..2.0),
                    rng.random_range(3.0..8.0),
                )
            };
            let q = r * p + t;
            if !wide && q.z < 0.5 {
                continue;
            }
            pairs.push(BearingPair::new(p, q));
        }
        (r, t, pairs)
    }

    pub(crate) fn essential_from_pose(r: &UnitQuaternion<f64>, t: &Vector3<f64>) -> Matrix3<f64> {
        let e = crate::linalg::skew(t) * r.to_rotation_matrix().into_inner();
        e / e.norm()
    }

    fn distance_up_to_sign(a: &Matrix3<f64>, b: &Matrix3<f64>) -> f64 {
        (a - b).norm().min((a + b).norm())
    }

    #[test]
    fn five_point_recovers_exact_essential() {
        for seed in 0..50 {
            let wide = seed % 2 == 1;
            let (r, t, pairs) = synthetic_pair(seed, 5, wide);
            let x1: [Vector3<f64>; 5] = std::array::from_fn(|i| pairs[i].x1);
            let x2: [Vector3<f64>; 5] = std::array::from_fn(|i| pairs[i].x2);
            let sols = essential_five_point(&x1, &x2);
            assert!(!sols.is_empty() && sols.len() <= 10, "seed {seed}");
            let truth = essential_from_pose(&r, &t);
            let best = sols
                .iter()
                .map(|e| distance_up_to_sign(e, &truth))
                .fold(f64::INFINITY, f64::min);
            // The bound is 1e-8 (rotation error in radians); E from the degree-10
            // polynomial lands within a few 1e-9 of the truth.
            assert!(best < 1e-8, "seed {seed}: best {best}");
            let inl: Vec<BearingPair> = pairs.clone();
            let best_rot = sols
                .iter()
                .filter_map(|e| crate::relative_pose_from_essential(e, &inl))
                .map(|(p, _)| p.rotation.angle_to(&r))
                .fold(f64::INFINITY, f64::min);
            assert!(best_rot < 1e-8, "seed {seed}: rotation error {best_rot}");
            // Every returned solution satisfies the five epipolar constraints.
            for e in &sols {
                for i in 0..5 {
                    assert!(x2[i].dot(&(e * x1[i])).abs() < 1e-9);
                }
            }
        }
    }

    #[test]
    fn linear_recovers_exact_essential() {
        let (r, t, pairs) = synthetic_pair(7, 30, true);
        let x1: Vec<_> = pairs.iter().map(|p| p.x1).collect();
        let x2: Vec<_> = pairs.iter().map(|p| p.x2).collect();
        let e = essential_linear(&x1, &x2).unwrap();
        assert!(distance_up_to_sign(&e, &essential_from_pose(&r, &t)) < 1e-10);
        assert!(essential_linear(&x1[..7], &x2[..7]).is_none());
    }

    #[test]
    fn degenerate_samples_do_not_panic() {
        let x = Vector3::new(0.0, 0.0, 1.0);
        let sols = essential_five_point(&[x; 5], &[x; 5]);
        for e in sols {
            assert!(e.iter().all(|v| v.is_finite()));
        }
        let nan = Vector3::new(f64::NAN, 0.0, 1.0);
        let sols = essential_five_point(&[nan; 5], &[x; 5]);
        assert!(sols.iter().all(|e| e.iter().all(|v| v.is_finite())));
    }

    #[test]
    fn angular_error_matches_geometry() {
        // Pure translation along x: epipolar planes contain the x axis. A ray in camera 2 tilted by
        // a known angle out of its epipolar plane has exactly that sine as error.
        let e = essential_from_pose(&UnitQuaternion::identity(), &Vector3::x());
        let x1 = Vector3::new(0.0, 0.0, 1.0);
        let a = 0.01f64;
        let rot = Rotation3::from_axis_angle(&Vector3::x_axis(), a);
        let x2 = rot * x1;
        let err = angular_epipolar_error_sq(&e, &x1, &x2);
        // Both rays are off their epipolar planes by sin(a)·cos(0)…: the plane through the x axis
        // and x1 is y = 0 in both frames; x2 has y = sin(a), x1 has y = 0 for plane of x2.
        let expected = 0.5 * (a.sin().powi(2) + a.sin().powi(2));
        assert!((err - expected).abs() < 1e-15, "{err} vs {expected}");
    }
}
