//! Order and robust statistics shared by the metrics and reports of every crate: percentiles
//! (numpy's linear interpolation), median, mean, root mean square, fraction below a threshold.

/// The `q`-th percentile (`q` in [0, 100], clamped) of values sorted ascending, by linear
/// interpolation between the closest order statistics (numpy's default). NaN when empty.
pub fn percentile_sorted(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let q = q.clamp(0.0, 100.0) / 100.0;
    let pos = q * (sorted.len() - 1) as f64;
    let lo = pos.floor() as usize;
    let hi = pos.ceil() as usize;
    let frac = pos - lo as f64;
    sorted[lo] + (sorted[hi] - sorted[lo]) * frac
}

/// The `q`-th percentile (q in [0, 100]) of `values` by linear interpolation between order statistics
/// (numpy's default). `None` when empty or when a value is NaN.
pub fn percentile(values: &[f64], q: f64) -> Option<f64> {
    if values.is_empty() || values.iter().any(|v| v.is_nan()) {
        return None;
    }
    let mut sorted = values.to_vec();
    sorted.sort_by(f64::total_cmp);
    Some(percentile_sorted(&sorted, q))
}

/// The median, see [`percentile`].
pub fn median(values: &[f64]) -> Option<f64> {
    percentile(values, 50.0)
}

/// Arithmetic mean; `None` when empty.
pub fn mean(values: &[f64]) -> Option<f64> {
    (!values.is_empty()).then(|| values.iter().sum::<f64>() / values.len() as f64)
}

/// Root mean square; `None` when empty.
pub fn rms(values: &[f64]) -> Option<f64> {
    (!values.is_empty())
        .then(|| (values.iter().map(|v| v * v).sum::<f64>() / values.len() as f64).sqrt())
}

/// Fraction (0..1) of values strictly below `threshold`; `None` when empty.
pub fn fraction_below(values: &[f64], threshold: f64) -> Option<f64> {
    (!values.is_empty())
        .then(|| values.iter().filter(|&&v| v < threshold).count() as f64 / values.len() as f64)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn interpolates_between_order_statistics() {
        let v = [1.0, 2.0, 3.0, 4.0, 5.0];
        assert_eq!(percentile_sorted(&v, 50.0), 3.0);
        assert_eq!(percentile_sorted(&v, 10.0), 1.4);
        assert_eq!(percentile_sorted(&v, 0.0), 1.0);
        assert_eq!(percentile_sorted(&v, 100.0), 5.0);
        assert_eq!(percentile_sorted(&v, 150.0), 5.0);
        assert!(percentile_sorted(&[], 50.0).is_nan());
    }

    #[test]
    fn percentiles_match_numpy_linear_interpolation() {
        // numpy.percentile([1, 2, 3, 4], [0, 10, 50, 90, 100]) = [1, 1.3, 2.5, 3.7, 4]
        let v = [4.0, 1.0, 3.0, 2.0];
        let got: Vec<f64> = [0.0, 10.0, 50.0, 90.0, 100.0]
            .iter()
            .map(|&q| percentile(&v, q).unwrap())
            .collect();
        for (g, w) in got.iter().zip([1.0, 1.3, 2.5, 3.7, 4.0]) {
            assert!((g - w).abs() < 1e-12, "{got:?}");
        }
        assert_eq!(median(&[5.0]), Some(5.0));
        assert_eq!(percentile(&[], 50.0), None);
        assert_eq!(percentile(&[1.0, f64::NAN], 50.0), None);
    }

    #[test]
    fn mean_rms_fraction() {
        assert_eq!(mean(&[1.0, 2.0, 6.0]), Some(3.0));
        assert!((rms(&[3.0, 4.0]).unwrap() - (12.5f64).sqrt()).abs() < 1e-15);
        assert_eq!(fraction_below(&[1.0, 2.0, 3.0, 4.0], 3.0), Some(0.5));
        assert_eq!(mean(&[]), None);
    }
}
