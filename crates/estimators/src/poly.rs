//! Real roots of a univariate polynomial: Sturm sequences isolate each distinct real root in an
//! interval (bisection on the sign-change count), then a bracketed Newton iteration polishes it.
//! Used by the five-point solver on its degree-10 polynomial, where this is several times cheaper
//! than the eigenvalues of a 10x10 companion or action matrix.

/// Degree after dropping leading coefficients that are negligible against the largest one (a
/// root near infinity is of no use to the solvers).
fn effective_degree(c: &[f64]) -> Option<usize> {
    let scale = c.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    if !(scale > 0.0 && scale.is_finite()) {
        return None;
    }
    (0..c.len()).rev().find(|&i| c[i].abs() > 1e-13 * scale)
}

/// `c[0] + c[1] x + …` by Horner's rule.
#[inline]
pub(crate) fn horner(c: &[f64], x: f64) -> f64 {
    c.iter().rev().fold(0.0, |acc, &v| acc * x + v)
}

/// Value and derivative.
#[inline]
fn horner_d(c: &[f64], x: f64) -> (f64, f64) {
    let (mut p, mut d) = (0.0, 0.0);
    for &v in c.iter().rev() {
        d = d * x + p;
        p = p * x + v;
    }
    (p, d)
}

/// Remainder of `a / b` (ascending coefficients, `b` with a non-zero leading coefficient).
fn remainder(a: &[f64], b: &[f64]) -> Vec<f64> {
    let mut r = a.to_vec();
    let (nb, lb) = (b.len() - 1, b[b.len() - 1]);
    while r.len() > nb {
        let q = r[r.len() - 1] / lb;
        let shift = r.len() - 1 - nb;
        for (k, &bk) in b.iter().enumerate() {
            r[shift + k] -= q * bk;
        }
        r.pop();
    }
    r
}

/// Sturm sequence of `p` (ascending coefficients, non-zero leading coefficient).
fn sturm_sequence(p: &[f64]) -> Vec<Vec<f64>> {
    let deriv: Vec<f64> = p
        .iter()
        .enumerate()
        .skip(1)
        .map(|(k, &v)| k as f64 * v)
        .collect();
    let mut seq = vec![p.to_vec(), deriv];
    loop {
        let n = seq.len();
        if seq[n - 1].len() <= 1 {
            break;
        }
        let mut r: Vec<f64> = remainder(&seq[n - 2], &seq[n - 1])
            .into_iter()
            .map(|v| -v)
            .collect();
        // Trim to the true degree; a vanishing remainder means repeated roots: the last
        // polynomial is then their gcd and the sequence still counts distinct roots.
        let scale = seq[n - 2].iter().fold(0.0f64, |m, v| m.max(v.abs()));
        while r.last().is_some_and(|v| v.abs() <= 1e-14 * scale) {
            r.pop();
        }
        if r.is_empty() {
            break;
        }
        seq.push(r);
    }
    seq
}

fn sign_changes(seq: &[Vec<f64>], x: f64) -> usize {
    let mut changes = 0;
    let mut last = 0.0f64;
    for s in seq {
        let v = horner(s, x);
        if v != 0.0 {
            if last != 0.0 && (v > 0.0) != (last > 0.0) {
                changes += 1;
            }
            last = v;
        }
    }
    changes
}

/// Polishes a root of `p` bracketed by a sign change on `[lo, hi]`: Newton steps that stay in the
/// bracket, bisection otherwise.
fn polish(p: &[f64], mut lo: f64, mut hi: f64) -> f64 {
    let mut flo = horner(p, lo);
    let mut x = 0.5 * (lo + hi);
    for _ in 0..100 {
        let (f, d) = horner_d(p, x);
        if f == 0.0 {
            return x;
        }
        if (f > 0.0) == (flo > 0.0) {
            lo = x;
            flo = f;
        } else {
            hi = x;
        }
        let newton = x - f / d;
        let next = if d != 0.0 && newton > lo && newton < hi {
            newton
        } else {
            0.5 * (lo + hi)
        };
        if (next - x).abs() <= 4.0 * f64::EPSILON * x.abs().max(1e-300) {
            return next;
        }
        x = next;
    }
    x
}

/// Distinct real roots of `c[0] + c[1] z + … + c[n] zⁿ`, ascending.
pub(crate) fn real_roots(c: &[f64]) -> Vec<f64> {
    let Some(n) = effective_degree(c) else {
        return Vec::new();
    };
    if n == 0 {
        return Vec::new();
    }
    let lead = c[n];
    let p: Vec<f64> = c[..=n].iter().map(|v| v / lead).collect();
    // Fujiwara's bound on the root magnitudes of a monic polynomial.
    let bound = 2.0
        * (0..n)
            .map(|i| {
                let a = if i == 0 { p[0].abs() / 2.0 } else { p[i].abs() };
                a.powf(1.0 / (n - i) as f64)
            })
            .fold(0.0f64, f64::max)
        + 1e-300;
    let seq = sturm_sequence(&p);
    let mut roots = Vec::new();
    // Intervals (a, b] with their sign-change counts.
    let mut stack = vec![(
        -bound,
        bound,
        sign_changes(&seq, -bound),
        sign_changes(&seq, bound),
        0,
    )];
    while let Some((a, b, ca, cb, depth)) = stack.pop() {
        let k = ca.saturating_sub(cb);
        if k == 0 {
            continue;
        }
        let (fa, fb) = (horner(&p, a), horner(&p, b));
        if k == 1 && (fa > 0.0) != (fb > 0.0) && fa != 0.0 {
            roots.push(polish(&p, a, b));
            continue;
        }
        let m = 0.5 * (a + b);
        if depth > 80 || m <= a || m >= b {
            // Unresolvable cluster (repeated root to working precision): one representative.
            roots.push(m);
            continue;
        }
        let cm = sign_changes(&seq, m);
        stack.push((a, m, ca, cm, depth + 1));
        stack.push((m, b, cm, cb, depth + 1));
    }
    roots.sort_by(f64::total_cmp);
    roots
}

#[cfg(test)]
mod tests {
    use super::*;

    fn from_roots(roots: &[f64], scale: f64) -> Vec<f64> {
        let mut c = vec![scale];
        for &r in roots {
            let mut next = vec![0.0; c.len() + 1];
            for (k, &v) in c.iter().enumerate() {
                next[k + 1] += v;
                next[k] -= r * v;
            }
            c = next;
        }
        c
    }

    #[test]
    fn degree_ten_with_close_and_far_roots() {
        let truth = [-7.5, -2.0, -0.3, 0.001, 0.002, 0.9, 1.5, 3.25, 12.0, 40.0];
        let got = real_roots(&from_roots(&truth, -3.0));
        assert_eq!(got.len(), truth.len(), "{got:?}");
        for (g, t) in got.iter().zip(&truth) {
            assert!((g - t).abs() < 1e-9 * (1.0 + t.abs()), "{g} vs {t}");
        }
    }

    #[test]
    fn complex_pairs_are_skipped() {
        // (z² + 1)(z² − 2z + 5)(z − 0.5)(z + 4): two real roots.
        let mut c = from_roots(&[0.5, -4.0], 1.0);
        for q in [[1.0, 0.0, 1.0], [5.0, -2.0, 1.0]] {
            let mut next = vec![0.0; c.len() + 2];
            for (i, &a) in c.iter().enumerate() {
                for (j, &b) in q.iter().enumerate() {
                    next[i + j] += a * b;
                }
            }
            c = next;
        }
        let got = real_roots(&c);
        assert_eq!(got.len(), 2);
        assert!((got[0] + 4.0).abs() < 1e-12 && (got[1] - 0.5).abs() < 1e-12);
    }

    #[test]
    fn degenerate_inputs() {
        assert!(real_roots(&[]).is_empty());
        assert!(real_roots(&[0.0, 0.0]).is_empty());
        assert!(real_roots(&[3.0]).is_empty());
        assert!(real_roots(&[f64::NAN, 1.0]).is_empty());
        // A double root is reported once.
        let got = real_roots(&from_roots(&[2.0, 2.0, -1.0], 1.0));
        assert_eq!(got.len(), 2, "{got:?}");
        assert!((got[1] - 2.0).abs() < 1e-6);
    }
}
