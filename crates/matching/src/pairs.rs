//! Image pair selection for video.
//!
//! Frames are ordered (by name, which for extracted video frames is time order). Strategies:
//! sequential (each frame with the next `overlap`, optionally also at quadratic offsets
//! 2^k as COLMAP's `quadratic_overlap`), exhaustive, retrieval (VLAD global descriptors from the
//! local features, top-k most similar frames outside the sequential window, for revisits), and
//! COLMAP's `match_list.txt` (one "NAME1 NAME2" per line).

use std::collections::{BTreeSet, HashMap};
use std::path::Path;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::error::MatchError;
use crate::matcher::DescriptorSet;

/// Pairs (i, j), i < j, of indices into the ordered frame list: each frame with the next
/// `overlap` frames, plus frames at offsets 2^k (k ≥ 0, up to `overlap` of them) when `quadratic`.
pub fn sequential_pairs(n: usize, overlap: usize, quadratic: bool) -> Vec<(usize, usize)> {
    let mut set = BTreeSet::new();
    for i in 0..n {
        for o in 1..=overlap {
            if i + o < n {
                set.insert((i, i + o));
            }
        }
        if quadratic {
            for k in 0..overlap.min(63) {
                let o = 1usize << k;
                if i + o < n {
                    set.insert((i, i + o));
                } else {
                    break;
                }
            }
        }
    }
    set.into_iter().collect()
}

/// Every pair (i, j), i < j.
pub fn exhaustive_pairs(n: usize) -> Vec<(usize, usize)> {
    (0..n)
        .flat_map(|i| (i + 1..n).map(move |j| (i, j)))
        .collect()
}

/// A VLAD vocabulary: `k` cluster centres of unit descriptors (spherical k-means, seeded).
#[derive(Debug, Clone, PartialEq)]
pub struct Vocabulary {
    dim: usize,
    centres: Vec<f32>,
}

fn dot(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

impl Vocabulary {
    /// Trains `k` centres on at most `max_samples` descriptors drawn from `sets` (k-means++
    /// seeding, then `iterations` rounds of spherical k-means). `None` if there are fewer
    /// descriptors than `k` or the sets have different dimensions.
    pub fn train(
        sets: &[&DescriptorSet],
        k: usize,
        max_samples: usize,
        iterations: usize,
        seed: u64,
    ) -> Option<Self> {
        let dim = sets.iter().find(|s| !s.is_empty())?.dim();
        if sets.iter().any(|s| !s.is_empty() && s.dim() != dim) || k == 0 {
            return None;
        }
        let total: usize = sets.iter().map(|s| s.len()).sum();
        if total < k {
            return None;
        }
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let stride = (total / max_samples.max(1)).max(1);
        let mut samples: Vec<&[f32]> = Vec::new();
        let mut g = 0usize;
        for s in sets {
            for i in 0..s.len() {
                if g.is_multiple_of(stride) {
                    samples.push(s.row(i));
                }
                g += 1;
            }
        }
        // k-means++ seeding on cosine distance 1 - s.
        let mut centres: Vec<Vec<f32>> = vec![samples[rng.random_range(0..samples.len())].to_vec()];
        let mut dist: Vec<f32> = samples.iter().map(|x| 1.0 - dot(x, &centres[0])).collect();
        while centres.len() < k {
            let sum: f32 = dist.iter().map(|d| d.max(0.0)).sum();
            let pick = if sum > 0.0 {
                let mut r = rng.random_range(0.0..sum);
                let mut idx = samples.len() - 1;
                for (i, d) in dist.iter().enumerate() {
                    r -= d.max(0.0);
                    if r <= 0.0 {
                        idx = i;
                        break;
                    }
                }
                idx
            } else {
                rng.random_range(0..samples.len())
            };
            centres.push(samples[pick].to_vec());
            let c = centres.last().unwrap();
            for (d, x) in dist.iter_mut().zip(&samples) {
                *d = d.min(1.0 - dot(x, c));
            }
        }
        for _ in 0..iterations {
            let mut acc = vec![vec![0.0f32; dim]; k];
            for x in &samples {
                let a = nearest(&centres, x);
                acc[a].iter_mut().zip(x.iter()).for_each(|(s, v)| *s += v);
            }
            for (c, a) in centres.iter_mut().zip(acc) {
                let n = a.iter().map(|v| v * v).sum::<f32>().sqrt();
                if n > 0.0 {
                    *c = a.into_iter().map(|v| v / n).collect();
                }
            }
        }
        Some(Self {
            dim,
            centres: centres.concat(),
        })
    }

    /// Number of centres.
    pub fn k(&self) -> usize {
        self.centres.len() / self.dim
    }

    /// VLAD of one image: residuals to the nearest centre summed per centre, intra-normalised,
    /// signed square root, then L2-normalised (length `k * dim`; zero for no descriptors).
    pub fn vlad(&self, set: &DescriptorSet) -> Vec<f32> {
        let k = self.k();
        let cs: Vec<&[f32]> = self.centres.chunks_exact(self.dim).collect();
        let mut v = vec![0.0f32; k * self.dim];
        if set.dim() != self.dim {
            return v;
        }
        for i in 0..set.len() {
            let x = set.row(i);
            let a = nearest(&cs, x);
            for (t, (xv, cv)) in v[a * self.dim..(a + 1) * self.dim]
                .iter_mut()
                .zip(x.iter().zip(cs[a]))
            {
                *t += xv - cv;
            }
        }
        for block in v.chunks_exact_mut(self.dim) {
            let n = block.iter().map(|x| x * x).sum::<f32>().sqrt();
            if n > 0.0 {
                block.iter_mut().for_each(|x| *x /= n);
            }
        }
        v.iter_mut().for_each(|x| *x = x.signum() * x.abs().sqrt());
        let n = v.iter().map(|x| x * x).sum::<f32>().sqrt();
        if n > 0.0 {
            v.iter_mut().for_each(|x| *x /= n);
        }
        v
    }
}

/// The centre of largest dot product with `x` (the first on ties).
fn nearest<C: AsRef<[f32]>>(centres: &[C], x: &[f32]) -> usize {
    let mut best = (0, f32::NEG_INFINITY);
    for (i, c) in centres.iter().enumerate() {
        let s = dot(c.as_ref(), x);
        if s > best.1 {
            best = (i, s);
        }
    }
    best.0
}

/// For each frame, its `top_k` most similar frames (cosine of global descriptors) that are more than
/// `window` frames away (revisits), as pairs (i, j), i < j, deduplicated.
pub fn retrieval_pairs(global: &[Vec<f32>], top_k: usize, window: usize) -> Vec<(usize, usize)> {
    let n = global.len();
    let mut set = BTreeSet::new();
    for i in 0..n {
        let mut cands: Vec<(f32, usize)> = (0..n)
            .filter(|&j| i.abs_diff(j) > window)
            .map(|j| (dot(&global[i], &global[j]), j))
            .collect();
        // Highest similarity first; ties by index for determinism.
        cands.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)));
        for &(_, j) in cands.iter().take(top_k) {
            set.insert((i.min(j), i.max(j)));
        }
    }
    set.into_iter().collect()
}

/// Parses COLMAP's match-list text ("NAME1 NAME2" per line; `#` comments and blank lines
/// ignored) into pairs of indices via `index_of_name`. Unknown names and self-pairs are errors that
/// name the line; duplicates (in either order) are kept once, oriented as first listed.
pub fn parse_match_list(
    text: &str,
    path: &Path,
    index_of_name: &HashMap<String, usize>,
) -> Result<Vec<(usize, usize)>, MatchError> {
    let mut seen = BTreeSet::new();
    let mut out = Vec::new();
    for (ln, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let err = |message: String| MatchError::PairList {
            path: path.to_path_buf(),
            line: ln + 1,
            message,
        };
        let mut it = line.split_whitespace();
        let (Some(a), Some(b), None) = (it.next(), it.next(), it.next()) else {
            return Err(err(format!("expected two image names, got {line:?}")));
        };
        let ia = *index_of_name
            .get(a)
            .ok_or_else(|| err(format!("unknown image {a:?}")))?;
        let ib = *index_of_name
            .get(b)
            .ok_or_else(|| err(format!("unknown image {b:?}")))?;
        if ia == ib {
            return Err(err(format!("image {a:?} paired with itself")));
        }
        if seen.insert((ia.min(ib), ia.max(ib))) {
            out.push((ia, ib));
        }
    }
    Ok(out)
}

/// Reads and parses a match-list file.
pub fn read_match_list(
    path: &Path,
    index_of_name: &HashMap<String, usize>,
) -> Result<Vec<(usize, usize)>, MatchError> {
    let text = std::fs::read_to_string(path).map_err(|source| MatchError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    parse_match_list(&text, path, index_of_name)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sequential_and_quadratic() {
        assert_eq!(
            sequential_pairs(4, 2, false),
            vec![(0, 1), (0, 2), (1, 2), (1, 3), (2, 3)]
        );
        // Quadratic offsets 1, 2, 4, 8 for overlap 4 (beyond the linear window 1..=4: 8).
        let q = sequential_pairs(10, 4, true);
        assert!(q.contains(&(0, 8)) && q.contains(&(1, 9)) && !q.contains(&(0, 5)));
        assert_eq!(q.len(), sequential_pairs(10, 4, false).len() + 2);
        assert!(sequential_pairs(1, 5, true).is_empty());
        assert_eq!(exhaustive_pairs(4).len(), 6);
    }

    #[test]
    fn match_list_parsing() {
        let names: HashMap<String, usize> = [("a.png", 0), ("b.png", 1), ("c.png", 2)]
            .into_iter()
            .map(|(n, i)| (n.to_string(), i))
            .collect();
        let p = Path::new("list.txt");
        let pairs =
            parse_match_list("# c\na.png b.png\n\nc.png a.png\nb.png a.png\n", p, &names).unwrap();
        assert_eq!(pairs, vec![(0, 1), (2, 0)]);
        let e = parse_match_list("a.png b.png\na.png x.png\n", p, &names).unwrap_err();
        assert_eq!(e.to_string(), "list.txt:2: unknown image \"x.png\"");
        assert!(parse_match_list("a.png\n", p, &names).is_err());
        assert!(parse_match_list("a.png a.png\n", p, &names).is_err());
    }

    #[test]
    fn retrieval_finds_revisits() {
        // Frames 0..10 walk away along two "places"; frame 9 revisits frame 1's place.
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let place: Vec<Vec<f32>> = (0..10)
            .map(|_| (0..16).map(|_| rng.random_range(-1.0f32..1.0)).collect())
            .collect();
        let mut sets = Vec::new();
        for f in 0..10 {
            let p = if f == 9 { 1 } else { f };
            let mut v = Vec::new();
            for _ in 0..40 {
                v.extend(place[p].iter().map(|x| x + rng.random_range(-0.3f32..0.3)));
            }
            for _ in 0..40 {
                v.extend((0..16).map(|_| rng.random_range(-1.0f32..1.0)));
            }
            sets.push(DescriptorSet::from_f32(16, v).unwrap());
        }
        let refs: Vec<&DescriptorSet> = sets.iter().collect();
        let voc = Vocabulary::train(&refs, 8, 10_000, 10, 0).unwrap();
        let g: Vec<Vec<f32>> = sets.iter().map(|s| voc.vlad(s)).collect();
        let pairs = retrieval_pairs(&g, 1, 3);
        assert!(pairs.contains(&(1, 9)), "{pairs:?}");
        assert!(pairs.iter().all(|&(i, j)| j - i > 3));
        // Deterministic.
        let voc2 = Vocabulary::train(&refs, 8, 10_000, 10, 0).unwrap();
        assert_eq!(voc, voc2);
    }
}
