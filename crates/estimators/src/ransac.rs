//! A generic, seeded LO-RANSAC.
//!
//! Hypotheses come from random minimal samples; each is scored with MSAC (truncated squared
//! residuals), which ranks models more stably than plain inlier counts ([`Ranking::InlierCount`]
//! ranks by count first, for callers whose result is defined by it). Whenever a new best model
//! appears, local optimisation re-estimates it from all its inliers ([`Estimator::refine`]) until
//! the score stops improving (Chum et al., "Locally optimized RANSAC"). The number of iterations follows
//! the usual confidence bound `log(1 - p) / log(1 - wᵐ)` on the best inlier ratio `w`.
//! Hypotheses are evaluated with Wald's sequential probability ratio test (Matas and Chum,
//! "Randomized RANSAC with sequential probability ratio test"): a model stops being evaluated as
//! soon as the likelihood ratio of "bad model" over "good model" exceeds a threshold, so bad
//! hypotheses cost a few residuals instead of all of them; the iteration bound accounts for the
//! small chance of rejecting a good model.
//! Samples are drawn uniformly or, for data ordered best first, progressively
//! ([`Sampler::Progressive`], PROSAC). Sampling uses ChaCha8 seeded by [`RansacOptions::seed`], so
//! results are reproducible.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::prosac::{min_stopping_prefix, stopping_prefix, Schedule};

/// Residuals computed per batch in full scores (the model's entries loaded once per batch).
const BLOCK: usize = 64;
/// Batch of the SPRT: a bad model is rejected after a few residuals, so a smaller one wastes less.
const SPRT_BLOCK: usize = 16;

/// A model family that RANSAC can fit: a minimal solver, a non-minimal solver and a residual.
pub trait Estimator {
    /// One observation (e.g. a correspondence).
    type Datum: Clone;
    /// A fitted model.
    type Model: Clone;

    /// Number of data in a minimal sample.
    fn min_samples(&self) -> usize;

    /// All models consistent with `samples` (minimal when `samples.len() == min_samples()`,
    /// least squares otherwise). Degenerate samples give an empty vector, never a panic.
    fn estimate(&self, samples: &[Self::Datum]) -> Vec<Self::Model>;

    /// Squared residual of one datum (same unit as [`RansacOptions::max_error`] squared).
    fn residual(&self, model: &Self::Model, datum: &Self::Datum) -> f64;

    /// [`Self::residual`] of each datum of `data` into `out` (of the same length), exactly equal
    /// to one call per datum; estimators override it where a batch is cheaper (the model's
    /// entries loaded once, independent data in flight together).
    fn residuals(&self, model: &Self::Model, data: &[Self::Datum], out: &mut [f64]) {
        for (o, d) in out.iter_mut().zip(data) {
            *o = self.residual(model, d);
        }
    }

    /// Whether a datum can be used at all (finite coordinates); invalid data are an error.
    fn is_valid(&self, _datum: &Self::Datum) -> bool {
        true
    }

    /// Minimum number of inliers for the non-minimal re-estimation of local optimisation.
    fn min_nonminimal_samples(&self) -> usize {
        self.min_samples()
    }

    /// Local optimisation's re-estimate of `model` from its `inliers`: by default the non-minimal
    /// [`Self::estimate`]; an estimator whose non-minimal fit is iterative starts from `model`.
    fn refine(&self, _model: &Self::Model, inliers: &[Self::Datum]) -> Vec<Self::Model> {
        self.estimate(inliers)
    }
}

/// How RANSAC ranks two models.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Ranking {
    /// The lower MSAC score wins.
    #[default]
    Msac,
    /// More inliers win; equal counts go to the lower MSAC score. For results defined by their
    /// inlier count (e.g. an evaluation's alignment); SPRT is not used with it, and every score
    /// is computed in full.
    InlierCount,
}

/// A model's standing: its MSAC score and inlier count.
#[derive(Debug, Clone, Copy)]
struct Quality {
    score: f64,
    inliers: usize,
}

impl Ranking {
    /// Whether `a` ranks strictly above `b`.
    fn better(self, a: Quality, b: Quality) -> bool {
        match self {
            Ranking::Msac => a.score < b.score,
            Ranking::InlierCount => {
                a.inliers > b.inliers || (a.inliers == b.inliers && a.score < b.score)
            }
        }
    }
}

/// How minimal samples are drawn.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Sampler {
    /// Every sample uniformly from all data; the iteration bound from the best model's inlier
    /// ratio over all data.
    #[default]
    Uniform,
    /// PROSAC (Chum and Matas, "Matching with PROSAC: progressive sample consensus") for data
    /// ordered best first: the samples are drawn from a prefix of the data that grows on the
    /// paper's schedule (its `T_N` is [`RansacOptions::max_iterations`]) from the best `m` to all
    /// data, and the run stops by the paper's criterion. That is, when the best model's inliers
    /// within some prefix of `n` data are more than chance gives (non-randomness at 5 %, with a
    /// bad model's inlier probability taken as 5 %) and enough samples were drawn for that
    /// prefix's inlier ratio (maximality); the prefix then stops growing. Unlike the paper, only
    /// prefixes of at least a quarter of the data (and the current one) count: the best-ranked
    /// matches of an image pair crowd into its most textured part, and a model proven on a few of
    /// them alone can be a local one (measured on video pairs: 4 % fewer inliers than uniform
    /// sampling without the bound, 1 % with it). When the best-ranked data hold more inliers than
    /// the rest, it stops far earlier than uniform sampling; with data in random order it
    /// behaves as uniform sampling.
    Progressive,
}

/// RANSAC settings. Defaults follow COLMAP and the paper: confidence 0.9999.
#[derive(Debug, Clone, PartialEq)]
pub struct RansacOptions {
    /// Inlier threshold on the (unsquared) residual.
    pub max_error: f64,
    /// Probability of having drawn at least one all-inlier sample when stopping.
    pub confidence: f64,
    /// Lower bound on the iteration count.
    pub min_iterations: usize,
    /// Upper bound on the iteration count.
    pub max_iterations: usize,
    /// Maximum number of re-estimation rounds per local optimisation.
    pub local_iterations: usize,
    /// Seed of the sampler.
    pub seed: u64,
    /// Sequential probability ratio test of hypotheses (faster; exact scores for good models).
    /// Only with [`Ranking::Msac`].
    pub sprt: bool,
    /// How models are ranked.
    pub ranking: Ranking,
    /// How minimal samples are drawn.
    pub sampler: Sampler,
}

impl Default for RansacOptions {
    fn default() -> Self {
        Self {
            max_error: 1.0,
            confidence: 0.9999,
            min_iterations: 20,
            max_iterations: 10_000,
            local_iterations: 4,
            seed: 0,
            sprt: true,
            ranking: Ranking::Msac,
            sampler: Sampler::Uniform,
        }
    }
}

/// The best model found, its inliers and bookkeeping.
#[derive(Debug, Clone)]
pub struct RansacReport<M> {
    /// Best model by [`RansacOptions::ranking`].
    pub model: M,
    /// `inliers[i]`: residual of datum `i` within the threshold.
    pub inliers: Vec<bool>,
    /// Number of `true` entries in `inliers`.
    pub num_inliers: usize,
    /// Hypothesis iterations run.
    pub iterations: usize,
    /// MSAC score (lower is better).
    pub score: f64,
}

/// Why RANSAC produced no model.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RansacError {
    /// Fewer data than a minimal sample.
    #[error("RANSAC needs at least {needed} data, got {got}")]
    NotEnoughData {
        /// Minimal sample size.
        needed: usize,
        /// Data given.
        got: usize,
    },
    /// A datum with non-finite coordinates.
    #[error("datum {index} is not finite")]
    InvalidDatum {
        /// Index of the offending datum.
        index: usize,
    },
    /// Option out of range.
    #[error("invalid RANSAC option: {0}")]
    InvalidOptions(&'static str),
    /// Every sample was degenerate; no model has a minimal set of inliers.
    #[error("no model found (degenerate data)")]
    NoModel,
}

/// LO-RANSAC over an [`Estimator`].
#[derive(Debug, Clone)]
pub struct LoRansac<E> {
    /// The model family.
    pub estimator: E,
    /// Settings.
    pub options: RansacOptions,
}

/// Iterations needed so that an all-inlier minimal sample was drawn with probability `confidence`.
pub fn required_iterations(inlier_ratio: f64, min_samples: usize, confidence: f64) -> usize {
    if inlier_ratio >= 1.0 {
        return 1;
    }
    iterations_for_good_sample(inlier_ratio.powi(min_samples as i32), confidence)
}

/// Iterations needed so that a sample that is good with probability `p_good` each time was
/// drawn with probability `confidence`.
pub(crate) fn iterations_for_good_sample(p_good: f64, confidence: f64) -> usize {
    if p_good >= 1.0 {
        return 1;
    }
    if p_good <= 0.0 {
        return usize::MAX;
    }
    let denom = (1.0 - p_good).ln();
    if denom >= 0.0 {
        return usize::MAX;
    }
    let n = ((1.0 - confidence).ln() / denom).ceil();
    if n.is_finite() && n >= 0.0 {
        n.min(usize::MAX as f64 / 2.0) as usize
    } else {
        usize::MAX
    }
}

/// State of the sequential probability ratio test.
#[derive(Debug, Clone, Copy)]
struct Sprt {
    /// Probability that a datum is consistent with a good model (inlier ratio estimate).
    epsilon: f64,
    /// Probability that a datum is consistent with a bad model.
    delta: f64,
    /// Decision threshold on the likelihood ratio.
    threshold: f64,
    /// Rejections so far (a good model is rejected with probability about 1 / threshold).
    rejections: usize,
}

impl Sprt {
    fn new(epsilon: f64, delta: f64, models_per_sample: f64) -> Self {
        let mut s = Self {
            epsilon,
            delta,
            threshold: 0.0,
            rejections: 0,
        };
        s.update_threshold(models_per_sample);
        s
    }

    /// Optimal threshold A from Matas and Chum's recursion A = K1/K2 + 1 + ln A, with the cost of
    /// a hypothesis taken as 200 residual evaluations per model.
    fn update_threshold(&mut self, models_per_sample: f64) {
        let (e, d) = (self.epsilon, self.delta);
        let c = (1.0 - d) * ((1.0 - d) / (1.0 - e)).ln() + d * (d / e).ln();
        let k = 200.0 * c / models_per_sample.max(1.0) + 1.0;
        let mut a = k;
        for _ in 0..10 {
            a = k + a.ln();
        }
        self.threshold = a.max(1.5);
    }
}

impl<E: Estimator> LoRansac<E> {
    /// SPRT-evaluated MSAC score: `None` when the test rejects the model early. `shuffled` is
    /// the data in a random order: the test assumes that inliers and outliers arrive in random
    /// order, which the input order (e.g. sorted matches) need not satisfy.
    fn score_sprt(
        &self,
        model: &E::Model,
        shuffled: &[E::Datum],
        t2: f64,
        sprt: &Sprt,
    ) -> Option<f64> {
        let up = sprt.delta / sprt.epsilon;
        let down = (1.0 - sprt.delta) / (1.0 - sprt.epsilon);
        let mut lambda = 1.0;
        let mut s = 0.0;
        // Small blocks: a bad model is usually rejected after a few residuals.
        let mut buf = [0f64; SPRT_BLOCK];
        for chunk in shuffled.chunks(SPRT_BLOCK) {
            let rs = &mut buf[..chunk.len()];
            self.estimator.residuals(model, chunk, rs);
            for &r in rs.iter() {
                if r < t2 {
                    s += r;
                    lambda *= up;
                } else {
                    s += t2;
                    lambda *= down;
                    if lambda > sprt.threshold {
                        return None;
                    }
                }
            }
        }
        Some(s)
    }

    /// A RANSAC with the given estimator and options.
    pub fn new(estimator: E, options: RansacOptions) -> Self {
        Self { estimator, options }
    }

    /// MSAC score and inlier count of `model`; under [`Ranking::Msac`] the score stops early
    /// (infinite) once it exceeds `bound`, the score of the best model so far.
    fn score(&self, model: &E::Model, data: &[E::Datum], t2: f64, bound: f64) -> Quality {
        let bound = match self.options.ranking {
            Ranking::Msac => bound,
            Ranking::InlierCount => f64::INFINITY,
        };
        let (mut s, mut inliers) = (0.0, 0);
        let mut buf = [0f64; BLOCK];
        for chunk in data.chunks(BLOCK) {
            let rs = &mut buf[..chunk.len()];
            self.estimator.residuals(model, chunk, rs);
            for &r in rs.iter() {
                inliers += (r <= t2) as usize;
                s += if r < t2 { r } else { t2 };
                if s > bound {
                    return Quality {
                        score: f64::INFINITY,
                        inliers,
                    };
                }
            }
        }
        Quality { score: s, inliers }
    }

    /// Calls `keep(i, inlier)` for every datum, in order.
    fn for_each_inlier(
        &self,
        model: &E::Model,
        data: &[E::Datum],
        t2: f64,
        mut keep: impl FnMut(usize, bool),
    ) {
        let mut buf = [0f64; BLOCK];
        for (c, chunk) in data.chunks(BLOCK).enumerate() {
            let rs = &mut buf[..chunk.len()];
            self.estimator.residuals(model, chunk, rs);
            for (k, &r) in rs.iter().enumerate() {
                keep(c * BLOCK + k, r <= t2);
            }
        }
    }

    fn inliers(&self, model: &E::Model, data: &[E::Datum], t2: f64) -> (Vec<bool>, usize) {
        let mut mask = Vec::with_capacity(data.len());
        self.for_each_inlier(model, data, t2, |_, inlier| mask.push(inlier));
        let n = mask.iter().filter(|&&b| b).count();
        (mask, n)
    }

    /// Re-estimates from inliers while the model's rank improves.
    fn local_optimize(
        &self,
        mut model: E::Model,
        mut quality: Quality,
        data: &[E::Datum],
        t2: f64,
        buffer: &mut Vec<E::Datum>,
    ) -> (E::Model, Quality) {
        for _ in 0..self.options.local_iterations {
            buffer.clear();
            self.for_each_inlier(&model, data, t2, |i, inlier| {
                if inlier {
                    buffer.push(data[i].clone());
                }
            });
            if buffer.len() < self.estimator.min_nonminimal_samples().max(1)
                || buffer.len() <= self.estimator.min_samples()
            {
                break;
            }
            let mut improved = false;
            for candidate in self.estimator.refine(&model, buffer) {
                let q = self.score(&candidate, data, t2, quality.score);
                if self.options.ranking.better(q, quality) {
                    quality = q;
                    model = candidate;
                    improved = true;
                }
            }
            if !improved {
                break;
            }
        }
        (model, quality)
    }

    /// Runs RANSAC on `data`.
    pub fn run(&self, data: &[E::Datum]) -> Result<RansacReport<E::Model>, RansacError> {
        let m = self.estimator.min_samples();
        let o = &self.options;
        if !(o.max_error > 0.0 && o.max_error.is_finite()) {
            return Err(RansacError::InvalidOptions(
                "max_error must be positive and finite",
            ));
        }
        if !(o.confidence > 0.0 && o.confidence < 1.0) {
            return Err(RansacError::InvalidOptions("confidence must be in (0, 1)"));
        }
        if o.max_iterations == 0 || o.min_iterations > o.max_iterations {
            return Err(RansacError::InvalidOptions(
                "need 0 < max_iterations and min_iterations <= max_iterations",
            ));
        }
        if o.sprt && o.ranking != Ranking::Msac {
            return Err(RansacError::InvalidOptions(
                "SPRT needs the MSAC ranking (it rejects models by their score)",
            ));
        }
        if data.len() < m {
            return Err(RansacError::NotEnoughData {
                needed: m,
                got: data.len(),
            });
        }
        if let Some(index) = data.iter().position(|d| !self.estimator.is_valid(d)) {
            return Err(RansacError::InvalidDatum { index });
        }
        let t2 = o.max_error * o.max_error;
        let n = data.len();
        let mut rng = ChaCha8Rng::seed_from_u64(o.seed);
        let mut sample: Vec<E::Datum> = Vec::with_capacity(m);
        let mut buffer: Vec<E::Datum> = Vec::new();
        let mut best: Option<(E::Model, Quality)> = None;
        let mut max_iter = o.max_iterations;
        let mut iterations = 0;
        // SPRT starts pessimistic (10% inliers) and learns the inlier ratio from the best model.
        let mut sprt = Sprt::new(0.1, 0.05, 1.0);
        // The data in the random order the test assumes, copied once so that it reads them in
        // sequence.
        let shuffled: Vec<E::Datum> = if o.sprt {
            let mut v: Vec<u32> = (0..n as u32).collect();
            rand::seq::SliceRandom::shuffle(v.as_mut_slice(), &mut rng);
            v.iter().map(|&i| data[i as usize].clone()).collect()
        } else {
            Vec::new()
        };
        let mut models_seen = 0usize;
        let mut schedule =
            (o.sampler == Sampler::Progressive).then(|| Schedule::new(m, n, o.max_iterations));
        let mut picks = Vec::with_capacity(m);
        while iterations < max_iter.max(o.min_iterations) && iterations < o.max_iterations {
            iterations += 1;
            sample.clear();
            match schedule.as_mut() {
                None => sample.extend(
                    rand::seq::index::sample(&mut rng, n, m)
                        .into_iter()
                        .map(|i| data[i].clone()),
                ),
                Some(s) => {
                    s.sample(iterations, &mut rng, &mut picks);
                    sample.extend(picks.iter().map(|&i| data[i].clone()));
                }
            }
            for model in self.estimator.estimate(&sample) {
                models_seen += 1;
                let bound = best.as_ref().map_or(f64::INFINITY, |b| b.1.score);
                // The first model is scored in full so that a best model (and an iteration
                // bound) exists even when no model would pass the test.
                let q = if o.sprt && best.is_some() {
                    match self.score_sprt(&model, &shuffled, t2, &sprt) {
                        // The count is not needed under the MSAC ranking, the only one with SPRT.
                        Some(score) => Quality { score, inliers: 0 },
                        None => {
                            sprt.rejections += 1;
                            continue;
                        }
                    }
                } else {
                    self.score(&model, data, t2, bound)
                };
                if best.as_ref().is_none_or(|b| o.ranking.better(q, b.1)) {
                    let (model, q) = self.local_optimize(model, q, data, t2, &mut buffer);
                    let (mask, count) = self.inliers(&model, data, t2);
                    best = Some((model, q));
                    let w = count as f64 / n as f64;
                    if o.sprt && w > sprt.epsilon {
                        sprt.epsilon = w.clamp(1e-3, 0.999);
                        sprt.delta = sprt.delta.min(sprt.epsilon * 0.5);
                        sprt.update_threshold(models_seen as f64 / iterations as f64);
                    }
                    // With SPRT a good sample's model survives with probability 1 - 1/A.
                    let w_eff = if o.sprt {
                        w * (1.0 - 1.0 / sprt.threshold).powf(1.0 / m as f64)
                    } else {
                        w
                    };
                    max_iter = required_iterations(w_eff, m, o.confidence).min(o.max_iterations);
                    if let Some(s) = schedule.as_mut() {
                        let survival = if o.sprt {
                            1.0 - 1.0 / sprt.threshold
                        } else {
                            1.0
                        };
                        let stop = stopping_prefix(
                            &mask,
                            s.non_random(),
                            m,
                            s.prefix().max(min_stopping_prefix(n)),
                            o.confidence,
                            survival,
                        );
                        if let Some((prefix, k)) = stop {
                            max_iter = k.min(o.max_iterations);
                            s.limit_to(prefix);
                        }
                    }
                }
            }
        }
        let (model, quality) = best.ok_or(RansacError::NoModel)?;
        let (inliers, num_inliers) = self.inliers(&model, data, t2);
        if num_inliers < m {
            return Err(RansacError::NoModel);
        }
        Ok(RansacReport {
            model,
            inliers,
            num_inliers,
            iterations,
            score: quality.score,
        })
    }
}

impl<E> LoRansac<E>
where
    E: Estimator + Sync,
    E::Datum: Sync,
    E::Model: Send,
{
    /// Runs `chains` independent RANSAC chains and returns the best of their models (by
    /// [`RansacOptions::ranking`]; the first chain wins ties), so that one problem uses several
    /// threads.
    ///
    /// Chain `c` samples with its own seed (derived from [`RansacOptions::seed`] and `c`) and stops
    /// at confidence `1 - (1 - p)^(1/chains)`, so that the probability that no chain drew an
    /// all-inlier sample is still `1 - p`: together they draw as many samples as one chain would.
    /// The iteration bounds are shared out the same way. The chains run on rayon's pool; the result
    /// depends on `chains` and the seed, never on the number of threads. `chains <= 1` is
    /// [`LoRansac::run`].
    pub fn run_chains(
        &self,
        data: &[E::Datum],
        chains: usize,
    ) -> Result<RansacReport<E::Model>, RansacError> {
        if chains <= 1 {
            return self.run(data);
        }
        let o = &self.options;
        if !(o.confidence > 0.0 && o.confidence < 1.0) {
            return Err(RansacError::InvalidOptions("confidence must be in (0, 1)"));
        }
        let k = chains as f64;
        let confidence = 1.0 - (1.0 - o.confidence).powf(1.0 / k);
        let share = |n: usize| n.div_ceil(chains).max(1);
        let chain = |c: usize| {
            let options = RansacOptions {
                confidence,
                min_iterations: share(o.min_iterations),
                max_iterations: share(o.max_iterations),
                seed: o
                    .seed
                    .wrapping_add((c as u64 + 1).wrapping_mul(0xD1B5_4A32_D192_ED03)),
                ..o.clone()
            };
            LoRansac {
                estimator: &self.estimator,
                options,
            }
            .run(data)
        };
        use rayon::prelude::*;
        let reports: Vec<Result<RansacReport<E::Model>, RansacError>> =
            (0..chains).into_par_iter().map(chain).collect();
        let iterations: usize = reports
            .iter()
            .map(|r| r.as_ref().map_or(0, |r| r.iterations))
            .sum();
        let mut best: Option<RansacReport<E::Model>> = None;
        let mut first_error = None;
        for r in reports {
            match r {
                Ok(r) => {
                    let quality = |r: &RansacReport<E::Model>| Quality {
                        score: r.score,
                        inliers: r.num_inliers,
                    };
                    if best
                        .as_ref()
                        .is_none_or(|b| o.ranking.better(quality(&r), quality(b)))
                    {
                        best = Some(r);
                    }
                }
                Err(e) => {
                    first_error.get_or_insert(e);
                }
            }
        }
        match best {
            Some(mut b) => {
                b.iterations = iterations;
                Ok(b)
            }
            None => Err(first_error.unwrap_or(RansacError::NoModel)),
        }
    }
}

/// A borrowed estimator is an estimator (lets chains share one without cloning it).
impl<E: Estimator> Estimator for &E {
    type Datum = E::Datum;
    type Model = E::Model;
    fn min_samples(&self) -> usize {
        (**self).min_samples()
    }
    fn estimate(&self, samples: &[Self::Datum]) -> Vec<Self::Model> {
        (**self).estimate(samples)
    }
    fn residual(&self, model: &Self::Model, datum: &Self::Datum) -> f64 {
        (**self).residual(model, datum)
    }
    fn residuals(&self, model: &Self::Model, data: &[Self::Datum], out: &mut [f64]) {
        (**self).residuals(model, data, out)
    }
    fn is_valid(&self, datum: &Self::Datum) -> bool {
        (**self).is_valid(datum)
    }
    fn min_nonminimal_samples(&self) -> usize {
        (**self).min_nonminimal_samples()
    }
    fn refine(&self, model: &Self::Model, inliers: &[Self::Datum]) -> Vec<Self::Model> {
        (**self).refine(model, inliers)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::Rng;

    /// A line y = a x + b through two points; residual squared vertical distance.
    struct Line;
    impl Estimator for Line {
        type Datum = (f64, f64);
        type Model = (f64, f64);
        fn min_samples(&self) -> usize {
            2
        }
        fn estimate(&self, s: &[(f64, f64)]) -> Vec<(f64, f64)> {
            // Least squares (exact for two points).
            let n = s.len() as f64;
            let (sx, sy) = s.iter().fold((0.0, 0.0), |a, p| (a.0 + p.0, a.1 + p.1));
            let (mx, my) = (sx / n, sy / n);
            let sxx: f64 = s.iter().map(|p| (p.0 - mx).powi(2)).sum();
            if sxx < 1e-12 {
                return vec![];
            }
            let sxy: f64 = s.iter().map(|p| (p.0 - mx) * (p.1 - my)).sum();
            let a = sxy / sxx;
            vec![(a, my - a * mx)]
        }
        fn residual(&self, m: &(f64, f64), d: &(f64, f64)) -> f64 {
            (d.1 - m.0 * d.0 - m.1).powi(2)
        }
        fn is_valid(&self, d: &(f64, f64)) -> bool {
            d.0.is_finite() && d.1.is_finite()
        }
    }

    fn line_data() -> Vec<(f64, f64)> {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        (0..200)
            .map(|i| {
                let x = i as f64 * 0.1;
                if i % 2 == 0 {
                    (x, 2.0 * x - 1.0)
                } else {
                    (x, rng.random_range(-50.0..50.0))
                }
            })
            .collect()
    }

    #[test]
    fn recovers_line_with_half_outliers() {
        let data = line_data();
        let r = LoRansac::new(
            Line,
            RansacOptions {
                max_error: 1e-6,
                ..Default::default()
            },
        )
        .run(&data)
        .unwrap();
        assert!((r.model.0 - 2.0).abs() < 1e-9 && (r.model.1 + 1.0).abs() < 1e-9);
        // Exactly the even-indexed points are inliers (outliers are far off the line w.p. 1).
        for (i, &b) in r.inliers.iter().enumerate() {
            assert_eq!(b, i % 2 == 0, "datum {i}");
        }
        assert_eq!(r.num_inliers, 100);
    }

    #[test]
    fn sprt_is_insensitive_to_data_order() {
        // All outliers first: a test that evaluated data in input order would reject the true
        // line after a few outliers every time.
        let mut data = line_data();
        data.sort_by_key(|&(x, y)| ((y - (2.0 * x - 1.0)).abs() < 1e-9) as u8);
        for sprt in [true, false] {
            let r = LoRansac::new(
                Line,
                RansacOptions {
                    max_error: 1e-6,
                    sprt,
                    ..Default::default()
                },
            )
            .run(&data)
            .unwrap();
            assert_eq!(r.num_inliers, 100, "sprt {sprt}");
        }
    }

    /// 400 points on y = 2x - 1 or random: 135 of the first 150 on the line, 30 of the other 250
    /// (41 % in all), as matches ranked by quality tend to be.
    fn ranked_line_data() -> Vec<(f64, f64)> {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        (0..400)
            .map(|i| {
                let x = rng.random_range(0.0..20.0);
                let on_line = if i < 150 { i % 10 != 0 } else { i % 25 < 3 };
                if on_line {
                    (x, 2.0 * x - 1.0)
                } else {
                    (x, rng.random_range(-50.0..50.0))
                }
            })
            .collect()
    }

    #[test]
    fn progressive_sampling_finds_the_model_in_fewer_iterations_when_the_best_come_first() {
        let data = ranked_line_data();
        let truth: Vec<bool> = data
            .iter()
            .map(|&(x, y)| (y - (2.0 * x - 1.0)).abs() < 1e-9)
            .collect();
        assert_eq!(truth.iter().filter(|&&b| b).count(), 165);
        let run = |sampler: Sampler, seed: u64| {
            LoRansac::new(
                Line,
                RansacOptions {
                    max_error: 1e-6,
                    min_iterations: 1,
                    seed,
                    sampler,
                    ..Default::default()
                },
            )
            .run(&data)
            .unwrap()
        };
        let (mut uniform, mut progressive) = (0, 0);
        for seed in 0..10 {
            let (u, p) = (run(Sampler::Uniform, seed), run(Sampler::Progressive, seed));
            for r in [&u, &p] {
                assert!((r.model.0 - 2.0).abs() < 1e-9 && (r.model.1 + 1.0).abs() < 1e-9);
                assert_eq!(r.inliers, truth, "seed {seed}");
            }
            // The same seed gives the same run.
            let again = run(Sampler::Progressive, seed);
            assert_eq!((again.model, again.iterations), (p.model, p.iterations));
            uniform += u.iterations;
            progressive += p.iterations;
        }
        // Uniform sampling needs about log(1e-4) / log(1 - 0.41²) = 50 iterations (more with the
        // SPRT's margin); the first 150 points, 90 % inliers, need 6.
        assert!(
            uniform >= 10 * 45,
            "uniform: {uniform} iterations over 10 seeds"
        );
        assert!(
            progressive <= 10 * 10,
            "progressive: {progressive} iterations over 10 seeds"
        );
    }

    #[test]
    fn progressive_sampling_of_unranked_data_still_finds_the_model() {
        // The inliers last: the schedule reaches them and the stopping rule waits for them.
        let mut data = ranked_line_data();
        data.reverse();
        let r = LoRansac::new(
            Line,
            RansacOptions {
                max_error: 1e-6,
                sampler: Sampler::Progressive,
                ..Default::default()
            },
        )
        .run(&data)
        .unwrap();
        assert!((r.model.0 - 2.0).abs() < 1e-9 && (r.model.1 + 1.0).abs() < 1e-9);
        assert_eq!(r.num_inliers, 165);
    }

    #[test]
    fn deterministic_for_a_seed() {
        let data = line_data();
        let opts = RansacOptions {
            max_error: 1.0,
            seed: 42,
            ..Default::default()
        };
        let a = LoRansac::new(Line, opts.clone()).run(&data).unwrap();
        let b = LoRansac::new(Line, opts).run(&data).unwrap();
        assert_eq!(a.model, b.model);
        assert_eq!(a.iterations, b.iterations);
        assert_eq!(a.inliers, b.inliers);
    }

    #[test]
    fn chains_recover_the_line_and_do_not_depend_on_the_thread_count() {
        let data = line_data();
        let ransac = LoRansac::new(
            Line,
            RansacOptions {
                max_error: 1e-6,
                seed: 7,
                ..Default::default()
            },
        );
        let on = |threads: usize| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap()
                .install(|| ransac.run_chains(&data, 2).unwrap())
        };
        let (one, two) = (on(1), on(2));
        assert!((two.model.0 - 2.0).abs() < 1e-9 && (two.model.1 + 1.0).abs() < 1e-9);
        assert_eq!(two.num_inliers, 100);
        assert_eq!(one.model, two.model);
        assert_eq!(one.inliers, two.inliers);
        assert_eq!(one.iterations, two.iterations);
        // One chain is plain `run`.
        let single = ransac.run_chains(&data, 1).unwrap();
        let plain = ransac.run(&data).unwrap();
        assert_eq!(
            (single.model, single.iterations),
            (plain.model, plain.iterations)
        );
    }

    /// A constant y = c from one or more values (their mean); residual the squared difference.
    struct Constant;
    impl Estimator for Constant {
        type Datum = f64;
        type Model = f64;
        fn min_samples(&self) -> usize {
            1
        }
        fn estimate(&self, s: &[f64]) -> Vec<f64> {
            vec![s.iter().sum::<f64>() / s.len() as f64]
        }
        fn residual(&self, c: &f64, y: &f64) -> f64 {
            (y - c).powi(2)
        }
    }

    #[test]
    fn inlier_count_ranking_prefers_more_inliers_over_a_tighter_fit() {
        // 50 values at 0 and 60 spread over 9.4, 10 and 10.6, threshold 1: c = 0 has 50 exact
        // inliers (MSAC 0 + 60 outliers x 1 = 60); c = 10 has 60 inliers (MSAC 40 x 0.36 + 50 =
        // 64.4). MSAC ranks the first higher, the count the second.
        let mut data = vec![0.0; 50];
        for y in [9.4, 10.0, 10.6] {
            data.extend(std::iter::repeat_n(y, 20));
        }
        let run = |ranking: Ranking, chains: usize| {
            let options = RansacOptions {
                max_error: 1.0,
                sprt: false,
                ranking,
                ..Default::default()
            };
            LoRansac::new(Constant, options)
                .run_chains(&data, chains)
                .unwrap()
        };
        for chains in [1, 3] {
            let msac = run(Ranking::Msac, chains);
            assert_eq!((msac.model, msac.num_inliers), (0.0, 50), "chains {chains}");
            assert!((msac.score - 60.0).abs() < 1e-9);
            let count = run(Ranking::InlierCount, chains);
            assert!((count.model - 10.0).abs() < 1e-12, "chains {chains}");
            assert_eq!(count.num_inliers, 60);
            assert!((count.score - 64.4).abs() < 1e-9);
        }
        // SPRT rejects models by their score: not with the count ranking.
        let bad = LoRansac::new(
            Constant,
            RansacOptions {
                ranking: Ranking::InlierCount,
                ..Default::default()
            },
        );
        assert!(matches!(
            bad.run(&data),
            Err(RansacError::InvalidOptions(_))
        ));
    }

    #[test]
    fn chains_share_the_confidence() {
        // Two chains at 1 - sqrt(1 - p) need half the samples of one chain at p each.
        let p: f64 = 0.9999;
        let per_chain = 1.0 - (1.0 - p).sqrt();
        let one = required_iterations(0.5, 5, p);
        let each = required_iterations(0.5, 5, per_chain);
        assert!(each.abs_diff(one.div_ceil(2)) <= 1, "{one} vs 2 x {each}");
    }

    #[test]
    fn errors_not_panics() {
        let l = LoRansac::new(Line, RansacOptions::default());
        assert_eq!(
            l.run(&[(0.0, 0.0)]).unwrap_err(),
            RansacError::NotEnoughData { needed: 2, got: 1 }
        );
        assert_eq!(
            l.run(&[(0.0, 0.0), (f64::NAN, 1.0)]).unwrap_err(),
            RansacError::InvalidDatum { index: 1 }
        );
        // All points at the same x: every sample is degenerate.
        assert_eq!(
            l.run(&[(1.0, 0.0), (1.0, 1.0), (1.0, 2.0)]).unwrap_err(),
            RansacError::NoModel
        );
        let bad = LoRansac::new(
            Line,
            RansacOptions {
                confidence: 1.0,
                ..Default::default()
            },
        );
        for chains in [1, 2] {
            assert!(matches!(
                bad.run_chains(&line_data(), chains),
                Err(RansacError::InvalidOptions(_))
            ));
        }
    }

    #[test]
    fn iteration_bound() {
        // 50% inliers, 5-point samples, 0.9999 confidence: log(1e-4)/log(1-1/32) = 290.1
        assert_eq!(required_iterations(0.5, 5, 0.9999), 291);
        assert_eq!(required_iterations(1.0, 5, 0.9999), 1);
        assert_eq!(required_iterations(0.0, 5, 0.9999), usize::MAX);
    }
}
