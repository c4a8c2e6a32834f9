//! Small dense helpers shared by the solvers.

use nalgebra::{DMatrix, Matrix3, SMatrix, Vector3};

/// Right singular vectors of an `n x 9` system (rows `a`), sorted by ascending singular value.
///
/// Systems with fewer than nine rows are padded with zero rows so that the full 9x9 right basis
/// (null space included) is available.
pub(crate) fn right_singular_vectors_9(rows: &[[f64; 9]]) -> Option<[SMatrix<f64, 9, 1>; 9]> {
    if !rows.iter().flatten().all(|v| v.is_finite()) {
        return None;
    }
    let n = rows.len().max(9);
    let mut a = DMatrix::<f64>::zeros(n, 9);
    for (i, r) in rows.iter().enumerate() {
        for j in 0..9 {
            a[(i, j)] = r[j];
        }
    }
    // The normal matrix squares the condition number; a (thin) SVD of the rows keeps precision.
    let svd = a.try_svd(false, true, f64::EPSILON, 500)?;
    let v_t = svd.v_t?;
    let mut order: Vec<usize> = (0..9).collect();
    order.sort_by(|&i, &j| svd.singular_values[i].total_cmp(&svd.singular_values[j]));
    let mut out = [SMatrix::<f64, 9, 1>::zeros(); 9];
    for (k, &i) in order.iter().enumerate() {
        for j in 0..9 {
            out[k][j] = v_t[(i, j)];
        }
    }
    Some(out)
}

/// Reshapes a row-major 9-vector into a 3x3 matrix.
pub(crate) fn mat3_from_row_major(v: &SMatrix<f64, 9, 1>) -> Matrix3<f64> {
    Matrix3::new(v[0], v[1], v[2], v[3], v[4], v[5], v[6], v[7], v[8])
}

/// The epipolar row `kron(x2, x1)` such that `row · vec_row_major(E) = x2ᵀ E x1`.
pub(crate) fn epipolar_row(x1: &Vector3<f64>, x2: &Vector3<f64>) -> [f64; 9] {
    [
        x2[0] * x1[0],
        x2[0] * x1[1],
        x2[0] * x1[2],
        x2[1] * x1[0],
        x2[1] * x1[1],
        x2[1] * x1[2],
        x2[2] * x1[0],
        x2[2] * x1[1],
        x2[2] * x1[2],
    ]
}

/// Cross-product matrix: `skew(a) b = a × b`.
pub(crate) fn skew(a: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -a[2], a[1], a[2], 0.0, -a[0], -a[1], a[0], 0.0)
}

/// Real roots of `c3 x³ + c2 x² + c1 x + c0` (degree drops gracefully when leading terms vanish).
pub(crate) fn real_cubic_roots(c3: f64, c2: f64, c1: f64, c0: f64) -> Vec<f64> {
    let scale = c3.abs().max(c2.abs()).max(c1.abs()).max(c0.abs());
    if scale == 0.0 || !scale.is_finite() {
        return Vec::new();
    }
    if c3.abs() <= 1e-12 * scale {
        if c2.abs() <= 1e-12 * scale {
            if c1.abs() <= 1e-12 * scale {
                return Vec::new();
            }
            return vec![-c0 / c1];
        }
        let disc = c1 * c1 - 4.0 * c2 * c0;
        if disc < 0.0 {
            return Vec::new();
        }
        let s = disc.sqrt();
        // Numerically stable pair of quadratic roots.
        let q = -0.5 * (c1 + c1.signum() * s);
        let mut r = Vec::with_capacity(2);
        if q != 0.0 {
            r.push(q / c2);
            r.push(c0 / q);
        } else {
            r.push(0.0);
        }
        return r;
    }
    // Companion matrix eigenvalues are robust and cheap for a cubic.
    let (a, b, c) = (c2 / c3, c1 / c3, c0 / c3);
    let m = Matrix3::new(-a, -b, -c, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0);
    if !m.iter().all(|v| v.is_finite()) {
        return Vec::new();
    }
    let Some(schur) = nalgebra::linalg::Schur::try_new(m, f64::EPSILON, 1000) else {
        return Vec::new();
    };
    let mut roots: Vec<f64> = schur
        .complex_eigenvalues()
        .iter()
        .filter(|z| z.im.abs() <= 1e-8 * (1.0 + z.re.abs()))
        .map(|z| z.re)
        .collect();
    // One Newton step polishes each root on the original polynomial.
    for x in roots.iter_mut() {
        let f = ((c3 * *x + c2) * *x + c1) * *x + c0;
        let df = (3.0 * c3 * *x + 2.0 * c2) * *x + c1;
        if df != 0.0 {
            *x -= f / df;
        }
    }
    roots
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cubic_roots_exact() {
        // (x-1)(x+2)(x-3) = x³ - 2x² - 5x + 6
        let mut r = real_cubic_roots(1.0, -2.0, -5.0, 6.0);
        r.sort_by(f64::total_cmp);
        assert_eq!(r.len(), 3);
        for (a, b) in r.iter().zip([-2.0, 1.0, 3.0]) {
            assert!((a - b).abs() < 1e-12, "{a} vs {b}");
        }
        // x² + 1 has no real root; 2x - 4 has 2.
        assert!(real_cubic_roots(0.0, 1.0, 0.0, 1.0).is_empty());
        assert_eq!(real_cubic_roots(0.0, 0.0, 2.0, -4.0), vec![2.0]);
    }
}
