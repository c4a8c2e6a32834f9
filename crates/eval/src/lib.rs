//! endosfm-eval: Metrics, model comparison, ground-truth evaluation and reports.
