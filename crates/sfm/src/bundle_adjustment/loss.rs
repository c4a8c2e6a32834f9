//! Robust loss functions ρ(s) of the squared residual norm s = |r|², with the Ceres conventions:
//! the cost of one residual block is ½ ρ(s), and ρ(s) ≈ s for small s whatever the scale.

use serde::{Deserialize, Serialize};

/// Robust loss applied to each observation's squared reprojection error (pixels²).
///
/// `scale` is the residual norm (pixels) where the loss starts to down-weight, as in Ceres
/// (`HuberLoss(a)`, `SoftLOneLoss(a)`, `CauchyLoss(a)`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
pub enum LossFunction {
    /// ρ(s) = s: plain least squares.
    #[default]
    Trivial,
    /// ρ(s) = s for s ≤ a², 2a√s − a² otherwise.
    Huber {
        /// `a`, where the loss turns linear (pixels).
        scale: f64,
    },
    /// ρ(s) = 2a²(√(1 + s/a²) − 1).
    SoftL1 {
        /// `a`, the residual where the loss bends (pixels).
        scale: f64,
    },
    /// ρ(s) = a² log(1 + s/a²).
    Cauchy {
        /// `a`, the residual where the loss bends (pixels).
        scale: f64,
    },
}

impl LossFunction {
    /// Returns [ρ(s), ρ'(s), ρ''(s)].
    pub fn evaluate(&self, s: f64) -> [f64; 3] {
        match *self {
            LossFunction::Trivial => [s, 1.0, 0.0],
            LossFunction::Huber { scale } => {
                let b = scale * scale;
                if s > b {
                    let r = s.sqrt();
                    [
                        2.0 * scale * r - b,
                        (scale / r).max(f64::MIN_POSITIVE),
                        -0.5 * scale / (s * r),
                    ]
                } else {
                    [s, 1.0, 0.0]
                }
            }
            LossFunction::SoftL1 { scale } => {
                let b = scale * scale;
                let c = 1.0 / b;
                let sum = 1.0 + s * c;
                let tmp = sum.sqrt();
                [
                    2.0 * b * (tmp - 1.0),
                    (1.0 / tmp).max(f64::MIN_POSITIVE),
                    -(c * 0.5) / (sum * tmp),
                ]
            }
            LossFunction::Cauchy { scale } => {
                let b = scale * scale;
                let c = 1.0 / b;
                let sum = 1.0 + s * c;
                let inv = 1.0 / sum;
                [b * sum.ln(), inv.max(f64::MIN_POSITIVE), -c * inv * inv]
            }
        }
    }

    /// Checks the scale parameter (must be finite and positive).
    pub fn is_valid(&self) -> bool {
        match *self {
            LossFunction::Trivial => true,
            LossFunction::Huber { scale }
            | LossFunction::SoftL1 { scale }
            | LossFunction::Cauchy { scale } => scale.is_finite() && scale > 0.0,
        }
    }
}

/// Triggs' correction (as in Ceres' `Corrector`): rescales a residual r and its Jacobian J so that the
/// Gauss-Newton model of ½|r'|² matches the second-order model of ½ρ(|r|²).
#[derive(Debug, Clone, Copy)]
pub(crate) struct Corrector {
    residual_scaling: f64,
    alpha_sq_norm: f64,
    sqrt_rho1: f64,
}

impl Corrector {
    pub(crate) fn new(sq_norm: f64, rho: [f64; 3]) -> Self {
        let sqrt_rho1 = rho[1].sqrt();
        // ρ'' ≤ 0 (all losses above outside their quadratic zone) or a zero residual: plain
        // √ρ' scaling keeps the model a valid (under-)approximation.
        if sq_norm == 0.0 || rho[2] <= 0.0 {
            return Self {
                residual_scaling: sqrt_rho1,
                alpha_sq_norm: 0.0,
                sqrt_rho1,
            };
        }
        let d = 1.0 + 2.0 * sq_norm * rho[2] / rho[1];
        let alpha = 1.0 - d.max(0.0).sqrt();
        Self {
            residual_scaling: sqrt_rho1 / (1.0 - alpha),
            alpha_sq_norm: alpha / sq_norm,
            sqrt_rho1,
        }
    }

    /// Whether the correction is a plain scalar scaling (true for every loss in [`LossFunction`]).
    pub(crate) fn is_scalar(&self) -> bool {
        self.alpha_sq_norm == 0.0
    }

    pub(crate) fn residual_scaling(&self) -> f64 {
        self.residual_scaling
    }

    /// Corrects the Jacobian columns of a 2-vector residual `r` (before the residual itself is scaled):
    /// J ← √ρ' (I − α r rᵀ/|r|²) J.
    pub(crate) fn correct_jacobian_cols(&self, r: [f64; 2], cols: &mut [[f64; 2]]) {
        if self.is_scalar() {
            for c in cols.iter_mut() {
                c[0] *= self.sqrt_rho1;
                c[1] *= self.sqrt_rho1;
            }
            return;
        }
        for c in cols.iter_mut() {
            let dot = r[0] * c[0] + r[1] * c[1];
            c[0] = self.sqrt_rho1 * (c[0] - self.alpha_sq_norm * r[0] * dot);
            c[1] = self.sqrt_rho1 * (c[1] - self.alpha_sq_norm * r[1] * dot);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn numeric_derivatives(loss: LossFunction, s: f64) -> (f64, f64) {
        let h = 1e-5 * s.max(1e-3);
        let f = |x: f64| loss.evaluate(x)[0];
        let d1 = (f(s + h) - f(s - h)) / (2.0 * h);
        let g = |x: f64| loss.evaluate(x)[1];
        let d2 = (g(s + h) - g(s - h)) / (2.0 * h);
        (d1, d2)
    }

    #[test]
    fn derivatives_match_finite_differences() {
        let losses = [
            LossFunction::Trivial,
            LossFunction::Huber { scale: 1.5 },
            LossFunction::SoftL1 { scale: 0.7 },
            LossFunction::Cauchy { scale: 2.0 },
        ];
        for loss in losses {
            for s in [0.01, 0.5, 1.0, 3.0, 10.0, 400.0] {
                let [_, d1, d2] = loss.evaluate(s);
                let (n1, n2) = numeric_derivatives(loss, s);
                assert!(
                    (d1 - n1).abs() < 1e-6 * (1.0 + n1.abs()),
                    "{loss:?} s={s} d1 {d1} vs {n1}"
                );
                assert!(
                    (d2 - n2).abs() < 1e-5 * (1.0 + n2.abs()),
                    "{loss:?} s={s} d2 {d2} vs {n2}"
                );
            }
        }
    }

    #[test]
    fn closed_forms() {
        // Huber with a = 2 at |r| = 4: 2·2·4 − 4 = 12.
        assert!((LossFunction::Huber { scale: 2.0 }.evaluate(16.0)[0] - 12.0).abs() < 1e-12);
        // Cauchy with a = 1 at s = e − 1: log(e) = 1.
        let e1 = std::f64::consts::E - 1.0;
        assert!((LossFunction::Cauchy { scale: 1.0 }.evaluate(e1)[0] - 1.0).abs() < 1e-12);
        // Soft-L1 with a = 1 at s = 3: 2(2 − 1) = 2.
        assert!((LossFunction::SoftL1 { scale: 1.0 }.evaluate(3.0)[0] - 2.0).abs() < 1e-12);
        // All behave like s near zero.
        for l in [
            LossFunction::Huber { scale: 3.0 },
            LossFunction::SoftL1 { scale: 3.0 },
            LossFunction::Cauchy { scale: 3.0 },
        ] {
            let v = l.evaluate(1e-6)[0];
            assert!((v - 1e-6).abs() < 1e-12, "{l:?}");
        }
        assert!(!LossFunction::Huber { scale: 0.0 }.is_valid());
        assert!(!LossFunction::Cauchy { scale: f64::NAN }.is_valid());
    }
}
