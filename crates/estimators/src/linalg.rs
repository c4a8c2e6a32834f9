//! Small dense helpers shared by the solvers.

use nalgebra::{Matrix3, SMatrix, Vector3};

use crate::BearingPair;

/// Basis of the right null space of an underdetermined `m x 9` system (`m < 9`), by Gauss-Jordan
/// elimination with full pivoting: one vector per free column. Minimal solvers call this in their
/// inner loop, where an SVD would dominate the cost. `None` if the rows are rank deficient or
/// not finite.
pub(crate) fn null_space_9(rows: &[[f64; 9]]) -> Option<Vec<SMatrix<f64, 9, 1>>> {
    let m = rows.len();
    if m >= 9 || !rows.iter().flatten().all(|v| v.is_finite()) {
        return None;
    }
    // On the stack: this runs once per minimal sample, hundreds of times per image pair.
    let mut storage = [[0.0f64; 9]; 8];
    storage[..m].copy_from_slice(rows);
    let a = &mut storage[..m];
    let scale = a.iter().flatten().fold(0.0f64, |s, v| s.max(v.abs()));
    if scale == 0.0 {
        return None;
    }
    let mut col_of_row = [0usize; 9];
    let mut is_pivot = [false; 9];
    for r in 0..m {
        // Full pivoting: the largest remaining entry.
        let (mut br, mut bc, mut bv) = (r, 0, -1.0);
        for (i, row) in a.iter().enumerate().skip(r) {
            for (c, v) in row.iter().enumerate() {
                if !is_pivot[c] && v.abs() > bv {
                    (br, bc, bv) = (i, c, v.abs());
                }
            }
        }
        if bv <= 1e-12 * scale {
            return None;
        }
        a.swap(r, br);
        is_pivot[bc] = true;
        col_of_row[r] = bc;
        let p = a[r][bc];
        for v in a[r].iter_mut() {
            *v /= p;
        }
        let pivot_row = a[r];
        for (i, row) in a.iter_mut().enumerate() {
            if i != r {
                let f = row[bc];
                if f != 0.0 {
                    for (v, pv) in row.iter_mut().zip(pivot_row.iter()) {
                        *v -= f * pv;
                    }
                }
            }
        }
    }
    let mut out = Vec::with_capacity(9 - m);
    for free in (0..9).filter(|&c| !is_pivot[c]) {
        let mut v = SMatrix::<f64, 9, 1>::zeros();
        v[free] = 1.0;
        for r in 0..m {
            v[col_of_row[r]] = -a[r][free];
        }
        out.push(v.normalize());
    }
    Some(out)
}

/// Least-squares solution (unit norm) of an overdetermined `n x 9` homogeneous system: the
/// eigenvector of the smallest eigenvalue of `AᵀA`. The rows of our systems are products of unit
/// vectors (or Hartley-normalised points), so squaring the condition number costs little
/// precision, and the 9x9 eigenproblem is much cheaper than an SVD of the n rows.
pub(crate) fn least_squares_null_vector_9(rows: &[[f64; 9]]) -> Option<SMatrix<f64, 9, 1>> {
    if rows.len() < 8 || !rows.iter().flatten().all(|v| v.is_finite()) {
        return None;
    }
    let mut ata = SMatrix::<f64, 9, 9>::zeros();
    for r in rows {
        for i in 0..9 {
            if r[i] == 0.0 {
                continue;
            }
            for j in i..9 {
                ata[(i, j)] += r[i] * r[j];
            }
        }
    }
    for i in 0..9 {
        for j in 0..i {
            ata[(i, j)] = ata[(j, i)];
        }
    }
    let eig = nalgebra::SymmetricEigen::try_new(ata, f64::EPSILON, 1000)?;
    let (imin, _) = eig.eigenvalues.argmin();
    let v: SMatrix<f64, 9, 1> = eig.eigenvectors.column(imin).into_owned();
    Some(v)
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

/// All real roots of `c3 x³ + c2 x² + c1 x + c0` (or of the lower-degree polynomial), in closed
/// form (Cardano, or the trigonometric form for three real roots) polished by two Newton steps:
/// the seven-point and P3P solvers call it once per sample.
pub(crate) fn real_cubic_roots(c3: f64, c2: f64, c1: f64, c0: f64) -> Vec<f64> {
    let scale = c3.abs().max(c2.abs()).max(c1.abs()).max(c0.abs());
    if scale == 0.0 || !scale.is_finite() {
        return Vec::new();
    }
    if c3.abs() < 1e-14 * scale {
        return real_quadratic_roots(c2, c1, c0);
    }
    let (a, b, c) = (c2 / c3, c1 / c3, c0 / c3);
    // Depressed cubic t³ + p t + q with x = t - a/3.
    let p = b - a * a / 3.0;
    let q = 2.0 * a * a * a / 27.0 - a * b / 3.0 + c;
    let disc = q * q / 4.0 + p * p * p / 27.0;
    let mut roots = if disc > 0.0 {
        let s = disc.sqrt();
        vec![(-q / 2.0 + s).cbrt() + (-q / 2.0 - s).cbrt()]
    } else {
        let r = (-p / 3.0).max(0.0).sqrt();
        if r == 0.0 {
            vec![0.0]
        } else {
            let phi = (-q / (2.0 * r * r * r)).clamp(-1.0, 1.0).acos();
            (0..3)
                .map(|k| 2.0 * r * ((phi + 2.0 * std::f64::consts::PI * k as f64) / 3.0).cos())
                .collect()
        }
    };
    for t in &mut roots {
        *t -= a / 3.0;
        // Two Newton polishing steps.
        for _ in 0..2 {
            let f = ((*t + a) * *t + b) * *t + c;
            let df = (3.0 * *t + 2.0 * a) * *t + b;
            if df.abs() > 1e-300 {
                *t -= f / df;
            }
        }
    }
    roots
}

/// Real roots of `a x² + b x + c` (the linear root when `a = 0`), in the stable pairing.
pub(crate) fn real_quadratic_roots(a: f64, b: f64, c: f64) -> Vec<f64> {
    if a == 0.0 {
        return if b == 0.0 { Vec::new() } else { vec![-c / b] };
    }
    let d = b * b - 4.0 * a * c;
    if d < 0.0 {
        return Vec::new();
    }
    let s = d.sqrt();
    // Numerically stable pair.
    let q = -0.5 * (b + b.signum() * s);
    if q == 0.0 {
        return vec![0.0];
    }
    vec![q / a, c / q]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn null_spaces() {
        let rows = [
            [1.0, 2.0, 0.0, 0.0, 1.0, 0.0, 0.0, 3.0, 1.0],
            [0.0, 1.0, 1.0, 4.0, 0.0, 0.0, 2.0, 0.0, 0.0],
            [2.0, 0.0, 0.0, 1.0, 1.0, 5.0, 0.0, 0.0, 1.0],
        ];
        let ns = null_space_9(&rows).unwrap();
        assert_eq!(ns.len(), 6);
        for v in &ns {
            for r in &rows {
                let d: f64 = r.iter().zip(v.iter()).map(|(a, b)| a * b).sum();
                assert!(d.abs() < 1e-14);
            }
        }
        // Rank deficient (repeated row) and non-finite input.
        assert!(null_space_9(&[rows[0], rows[0]]).is_none());
        assert!(null_space_9(&[[f64::NAN; 9]]).is_none());
        assert!(least_squares_null_vector_9(&[[f64::INFINITY; 9]; 9]).is_none());
    }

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

/// A residual of ray pairs with a scalar form and a four-lane AVX2 form that performs the same
/// operations per lane (separate multiplies and adds, no fused multiply-add), so both give the
/// same values bit for bit; [`four_at_a_time`] picks between them.
pub(crate) trait FourLaneKernel {
    /// The value of one pair.
    fn value(&self, d: &BearingPair) -> f64;

    /// The values of the whole groups of four at the start of `data` into `out`; returns how
    /// many it wrote.
    ///
    /// # Safety
    /// The CPU must have AVX2.
    #[cfg(target_arch = "x86_64")]
    unsafe fn groups_avx2(&self, data: &[BearingPair], out: &mut [f64]) -> usize;
}

/// `kernel`'s value of every pair of `data` into `out` (equal lengths): four pairs at a time in
/// AVX2 where the CPU has it, the rest one by one.
pub(crate) fn four_at_a_time(kernel: &impl FourLaneKernel, data: &[BearingPair], out: &mut [f64]) {
    let mut done = 0;
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: AVX2 is present (checked just above).
        done = unsafe { kernel.groups_avx2(data, out) };
    }
    for (o, d) in out[done..].iter_mut().zip(&data[done..]) {
        *o = kernel.value(d);
    }
}

/// Four ray pairs as AVX2 lanes: `x1` and `x2` by component.
///
/// # Safety
/// The CPU must have AVX2; `d` holds at least four pairs.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
pub(crate) unsafe fn ray_lanes(
    d: &[BearingPair],
) -> (
    [std::arch::x86_64::__m256d; 3],
    [std::arch::x86_64::__m256d; 3],
) {
    use std::arch::x86_64::_mm256_setr_pd;
    let lane =
        |f: &dyn Fn(&BearingPair) -> f64| _mm256_setr_pd(f(&d[0]), f(&d[1]), f(&d[2]), f(&d[3]));
    (
        [lane(&|p| p.x1[0]), lane(&|p| p.x1[1]), lane(&|p| p.x1[2])],
        [lane(&|p| p.x2[0]), lane(&|p| p.x2[1]), lane(&|p| p.x2[2])],
    )
}
