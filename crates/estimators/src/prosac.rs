//! PROSAC's sampling schedule and stopping rule (Chum and Matas, "Matching with PROSAC:
//! progressive sample consensus", CVPR 2005), for [`crate::Sampler::Progressive`].
//!
//! The data are ordered best first. Iteration `t` draws its sample from the first `n` data,
//! always with the `n`-th among them while `t` is within `T'_n` (the paper's schedule: `T_n`, the
//! expected number of samples of `n` that a uniform run of `T_N` samples draws from the first `n`
//! data, rounded up as the paper's integer `T'_n`). The prefix grows to all data unless the
//! stopping rule fixes its end `n*` first.

use rand::Rng;

/// The non-randomness test's significance (the paper's ψ).
const NON_RANDOM_SIGNIFICANCE: f64 = 0.05;
/// Probability that a datum supports a wrong model (the paper's β; the SPRT starts from it too).
const BAD_MODEL_SUPPORT: f64 = 0.05;

/// The shortest prefix the stopping rule considers: a quarter of the data (see
/// [`crate::Sampler::Progressive`] for why).
pub(crate) fn min_stopping_prefix(total: usize) -> usize {
    total.div_ceil(4)
}

/// The growing prefix that samples are drawn from.
#[derive(Debug, Clone)]
pub(crate) struct Schedule {
    /// Minimal sample size.
    m: usize,
    /// Size of the prefix sampled now.
    n: usize,
    /// Largest prefix the schedule may grow to (`n*`).
    limit: usize,
    /// `T_n`, real.
    t_n: f64,
    /// `T'_n`, the iteration up to which samples include the `n`-th datum.
    t_prime: usize,
    /// The non-randomness bound of each prefix ([`non_random_inliers`]).
    non_random: Vec<usize>,
}

impl Schedule {
    /// The schedule of `total` data (`total >= m`) with `T_N = samples`.
    pub(crate) fn new(m: usize, total: usize, samples: usize) -> Self {
        // T_m = T_N · C(m, m) / C(N, m).
        let mut t_n = samples as f64;
        for i in 0..m {
            t_n *= (m - i) as f64 / (total - i) as f64;
        }
        Self {
            m,
            n: m,
            limit: total,
            t_n,
            t_prime: 1,
            non_random: non_random_inliers(m, total),
        }
    }

    /// The non-randomness bound of each prefix length.
    pub(crate) fn non_random(&self) -> &[usize] {
        &self.non_random
    }

    /// Size of the prefix sampled now.
    pub(crate) fn prefix(&self) -> usize {
        self.n
    }

    /// Stops the prefix from growing beyond `limit` (at least the current prefix).
    pub(crate) fn limit_to(&mut self, limit: usize) {
        self.limit = limit.max(self.n);
    }

    /// The indices of iteration `t`'s sample (`t` counted from 1, one call per iteration).
    pub(crate) fn sample(&mut self, t: usize, rng: &mut impl Rng, out: &mut Vec<usize>) {
        if t > self.t_prime && self.n < self.limit {
            // T_{n+1} = T_n (n + 1) / (n + 1 - m); T'_{n+1} = T'_n + ⌈T_{n+1} − T_n⌉.
            let next = self.t_n * (self.n + 1) as f64 / (self.n + 1 - self.m) as f64;
            self.t_prime += (next - self.t_n).ceil() as usize;
            self.t_n = next;
            self.n += 1;
        }
        out.clear();
        if self.t_prime < t {
            out.extend(rand::seq::index::sample(rng, self.n, self.m));
        } else {
            out.extend(rand::seq::index::sample(rng, self.n - 1, self.m - 1));
            out.push(self.n - 1);
        }
    }
}

/// For each prefix length `n` (index `n`, up to `total`), the fewest inliers among the first `n`
/// data that a wrong model reaches with probability under ψ: the paper's non-randomness bound,
/// `m` (its own sample) plus the smallest `j` with `P(X ≥ j) < ψ` for `X ~ Binomial(n − m, β)`.
/// Prefixes no count can pass (e.g. `n = m`) get `usize::MAX`.
pub(crate) fn non_random_inliers(m: usize, total: usize) -> Vec<usize> {
    let (b, psi) = (BAD_MODEL_SUPPORT, NON_RANDOM_SIGNIFICANCE);
    let mut out = vec![usize::MAX; total + 1];
    // Walked along k = n − m, in O(1) per step: the bound j, tail = P(X_k ≥ j) and
    // at = P(X_k = j − 1). From k to k + 1 the tail gains b · P(X_k = j − 1), and the quantile
    // moves by at most one. X_0 = 0: j = 1, tail 0, P(X_0 = 0) = 1.
    let (mut j, mut tail, mut at) = (1usize, 0.0f64, 1.0f64);
    for (n, bound) in out.iter_mut().enumerate().skip(m) {
        let k = n - m;
        if k > 0 {
            tail += b * at;
            // P(X_k = i) = P(X_{k−1} = i) · k / (k − i) · (1 − b), for i = j − 1 < k.
            at *= k as f64 / (k - (j - 1)) as f64 * (1.0 - b);
            while tail >= psi && j <= k {
                // P(X_k = j) from P(X_k = j − 1); it leaves the tail as j moves past it.
                at *= (k - (j - 1)) as f64 / j as f64 * b / (1.0 - b);
                tail -= at;
                j += 1;
            }
        }
        if j <= k {
            *bound = m + j;
        }
    }
    out
}

/// PROSAC's stopping rule for a new best model whose inlier flags (data order, best first) are
/// `inliers`: over the prefixes `n` from `from` to all data whose inlier count passes the
/// non-randomness bound `non_random` (of [`non_random_inliers`]), the prefix `n*` that needs the fewest samples for `confidence`
/// (maximality), and that number. A sample of `n` is good with probability
/// `Π_{j<m} (I_n − j) / (n − j)`, times `survival` (the SPRT's chance of keeping a good model).
/// None when no prefix passes.
pub(crate) fn stopping_prefix(
    inliers: &[bool],
    non_random: &[usize],
    m: usize,
    from: usize,
    confidence: f64,
    survival: f64,
) -> Option<(usize, usize)> {
    let mut count = 0usize;
    let mut best: Option<(usize, usize)> = None;
    for (i, &inlier) in inliers.iter().enumerate() {
        count += inlier as usize;
        let n = i + 1;
        if n < from.max(m) || count < non_random[n] {
            continue;
        }
        let p_good = (0..m).fold(survival, |p, j| {
            p * (count.saturating_sub(j)) as f64 / (n - j) as f64
        });
        let k = crate::ransac::iterations_for_good_sample(p_good, confidence);
        // Ties go to the longer prefix: the same bound over more data.
        if best.is_none_or(|(_, b)| k <= b) {
            best = Some((n, k));
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn the_schedule_starts_with_the_best_data_and_grows_to_all() {
        let (m, total) = (3, 50);
        let mut s = Schedule::new(m, total, 1000);
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let mut out = Vec::new();
        let mut prefix = Vec::new();
        for t in 1..=2000 {
            s.sample(t, &mut rng, &mut out);
            let mut sorted = out.clone();
            sorted.sort();
            sorted.dedup();
            assert_eq!(sorted.len(), m, "distinct indices at iteration {t}");
            assert!(
                out.iter().all(|&i| i < s.prefix()),
                "{out:?} outside {}",
                s.prefix()
            );
            if t == 1 {
                assert_eq!(sorted, vec![0, 1, 2], "the first sample is the best m");
            }
            prefix.push(s.prefix());
        }
        assert!(
            prefix.windows(2).all(|w| w[0] <= w[1]),
            "the prefix never shrinks"
        );
        assert_eq!(*prefix.last().unwrap(), total);
        // T_n for a uniform run of T_N = 1000 samples: the prefix reaches n when T'_n passes
        // about 1000 C(n, 3) / C(50, 3), e.g. n = 25 near iteration 1000 · 2300 / 19600 ≈ 117.
        let at = prefix.iter().position(|&n| n >= 25).unwrap() + 1;
        assert!((100..=140).contains(&at), "prefix 25 at iteration {at}");
    }

    #[test]
    fn a_limited_schedule_stays_within_its_prefix() {
        let mut s = Schedule::new(4, 100, 500);
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let mut out = Vec::new();
        for t in 1..=10 {
            s.sample(t, &mut rng, &mut out);
        }
        let n = s.prefix();
        s.limit_to(n);
        for t in 11..=300 {
            s.sample(t, &mut rng, &mut out);
            assert!(out.iter().all(|&i| i < n));
        }
        assert_eq!(s.prefix(), n);
    }

    #[test]
    fn the_non_randomness_bound_is_the_binomial_tail() {
        let bound = non_random_inliers(5, 200);
        // n = m: the sample's own inliers prove nothing; one more datum: P(X ≥ 1) = β is not
        // below ψ = β.
        assert_eq!(bound[5], usize::MAX);
        assert_eq!(bound[6], usize::MAX);
        // 10 more: P(X ≥ 2) = 0.086, P(X ≥ 3) = 0.0115.
        assert_eq!(bound[15], 5 + 3);
        // 195 more: mean 9.75; P(X ≥ 15) = 0.066, P(X ≥ 16) = 0.037.
        assert_eq!(bound[200], 5 + 16);
        assert!(bound[5..]
            .windows(2)
            .all(|w| w[0] <= w[1] || w[0] == usize::MAX));
    }

    #[test]
    fn the_stopping_rule_picks_the_prefix_rich_in_inliers() {
        // 1,000 data: the first 100 are 90 % inliers, the rest 20 %. Over all data (27 %) a
        // five-point sample needs 6,400 samples for 0.9999; within the first 100 it needs 13.
        let inliers: Vec<bool> = (0..1000)
            .map(|i| if i < 100 { i % 10 != 0 } else { i % 5 == 0 })
            .collect();
        let bound = non_random_inliers(5, 1000);
        let (n, k) = stopping_prefix(&inliers, &bound, 5, 5, 0.9999, 1.0).unwrap();
        let all = crate::required_iterations(0.27, 5, 0.9999);
        assert!(n <= 120, "prefix {n}");
        assert!(k < 20 && all > 6000, "{k} against {all}");
        // From a prefix of 300 on, the first 100 are out of reach: the bound is that of 300 or more.
        let (n, k) = stopping_prefix(&inliers, &bound, 5, 300, 0.9999, 1.0).unwrap();
        assert!(n >= 300 && k > 500, "prefix {n}, {k} samples");
        // Inliers at the rate a wrong model reaches by chance pass no prefix.
        let chance: Vec<bool> = (0..1000).map(|i| i % 25 == 0).collect();
        assert_eq!(stopping_prefix(&chance, &bound, 5, 5, 0.9999, 1.0), None);
    }
}
