use endosfm_colmap::{DescriptorType, Descriptors};
use rayon::prelude::*;

use crate::error::MatchError;

/// How to read descriptor bytes from the database.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
pub enum DescriptorFormat {
    /// SIFT → uint8; ALIKED → float32; undefined types: float32 when the bytes decode to finite,
    /// roughly unit-length rows (learned descriptors are L2-normalised), else uint8.
    #[default]
    Auto,
    /// Little-endian float32, 4 bytes per dimension.
    Float32,
    /// One byte per dimension (SIFT).
    Uint8,
}

/// Row-major, L2-normalised descriptors of one image.
#[derive(Debug, Clone, PartialEq)]
pub struct DescriptorSet {
    dim: usize,
    data: Vec<f32>,
}

impl DescriptorSet {
    /// From `n x dim` row-major floats; rows are L2-normalised (zero rows stay zero).
    pub fn from_f32(dim: usize, mut data: Vec<f32>) -> Result<Self, MatchError> {
        if dim == 0 || !data.len().is_multiple_of(dim) {
            return Err(MatchError::Descriptors(format!(
                "{} values are not a whole number of {dim}-dimensional rows",
                data.len()
            )));
        }
        if let Some(i) = data.iter().position(|v| !v.is_finite()) {
            return Err(MatchError::Descriptors(format!(
                "descriptor {} has a non-finite value",
                i / dim
            )));
        }
        for row in data.chunks_exact_mut(dim) {
            let n = row.iter().map(|v| v * v).sum::<f32>().sqrt();
            if n > 0.0 {
                row.iter_mut().for_each(|v| *v /= n);
            }
        }
        Ok(Self { dim, data })
    }

    /// From a database descriptors row (`image` names the image in errors).
    pub fn from_db(
        d: &Descriptors,
        format: DescriptorFormat,
        image: u32,
    ) -> Result<Self, MatchError> {
        let err = |m: String| MatchError::Descriptors(format!("image {image}: {m}"));
        let as_u8 = || -> Result<Self, MatchError> {
            let v: Vec<f32> = d.bytes().iter().map(|&b| b as f32).collect();
            Self::from_f32(d.cols().max(1), v).map_err(|e| err(e.to_string()))
        };
        let as_f32 = || -> Result<Self, MatchError> {
            let v = d
                .to_f32()
                .ok_or_else(|| err(format!("{} bytes per row is not a multiple of 4", d.cols())))?;
            Self::from_f32((d.cols() / 4).max(1), v).map_err(|e| err(e.to_string()))
        };
        if d.rows() == 0 {
            let dim = match format {
                DescriptorFormat::Uint8 => d.cols().max(1),
                _ => (d.cols() / 4).max(1),
            };
            return Ok(Self {
                dim,
                data: Vec::new(),
            });
        }
        match format {
            DescriptorFormat::Float32 => as_f32(),
            DescriptorFormat::Uint8 => as_u8(),
            DescriptorFormat::Auto => match d.kind {
                DescriptorType::Sift => as_u8(),
                _ if d.is_float() => as_f32(),
                _ => {
                    if looks_like_unit_f32(d) {
                        as_f32()
                    } else {
                        as_u8()
                    }
                }
            },
        }
    }

    /// Number of descriptors.
    pub fn len(&self) -> usize {
        self.data.len() / self.dim
    }

    /// True when there are no descriptors.
    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }

    /// Dimension.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// Descriptor `i`.
    pub fn row(&self, i: usize) -> &[f32] {
        &self.data[i * self.dim..(i + 1) * self.dim]
    }

    /// All rows, row-major.
    pub fn data(&self) -> &[f32] {
        &self.data
    }
}

fn looks_like_unit_f32(d: &Descriptors) -> bool {
    let Some(v) = d.to_f32() else { return false };
    let dim = d.cols() / 4;
    if dim == 0 {
        return false;
    }
    v.chunks_exact(dim).take(64).all(|row| {
        let n2: f32 = row.iter().map(|x| x * x).sum();
        row.iter().all(|x| x.is_finite()) && (0.25..=4.0).contains(&n2)
    })
}

/// Matching settings. The default is the paper's plain mutual nearest neighbour.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct MatchOptions {
    /// Lowe's ratio test on descriptor distances (best / second best < ratio); None disables it.
    pub max_ratio: Option<f32>,
    /// Minimum cosine similarity of a match; None disables it.
    pub min_similarity: Option<f32>,
    /// Keep only mutual nearest neighbours (true) or every row's nearest neighbour (false).
    pub mutual: bool,
}

impl Default for MatchOptions {
    fn default() -> Self {
        Self {
            max_ratio: None,
            min_similarity: None,
            mutual: true,
        }
    }
}

/// Rows of `S` computed per block. `sgemm` repacks B on every call, so larger blocks cut that
/// traffic (4 MB of S per block at 4,096 columns; measured best among 64/256/512).
const BLOCK_ROWS: usize = 256;

#[derive(Clone)]
struct ColumnBest {
    sim: Vec<f32>,
    row: Vec<u32>,
}

impl ColumnBest {
    fn new(n: usize) -> Self {
        Self {
            sim: vec![f32::NEG_INFINITY; n],
            row: vec![u32::MAX; n],
        }
    }
    fn merge(mut self, other: Self) -> Self {
        for j in 0..self.sim.len() {
            let (s, r) = (other.sim[j], other.row[j]);
            if s > self.sim[j] || (s == self.sim[j] && r < self.row[j]) {
                self.sim[j] = s;
                self.row[j] = r;
            }
        }
        self
    }
}

/// `s = rows · bᵀ` for `rows` (m x d) and `b` (n x d), both row-major; `s` is m x n row-major.
/// (The `gemm` crate's AVX-512 kernels measured no faster here than `matrixmultiply`.)
pub(crate) fn similarity_block(
    rows: &[f32],
    b: &[f32],
    m: usize,
    n: usize,
    d: usize,
    s: &mut [f32],
) {
    assert!(rows.len() >= m * d && b.len() >= n * d && s.len() >= m * n);
    // SAFETY: the assert bounds every access: `rows` is m x d (row stride d), `b` read as bᵀ is
    // d x n (row stride 1, column stride d), `s` is m x n (row stride n) and only written (beta 0).
    unsafe {
        matrixmultiply::sgemm(
            m,
            d,
            n,
            1.0,
            rows.as_ptr(),
            d as isize,
            1,
            b.as_ptr(),
            1,
            d as isize,
            0.0,
            s.as_mut_ptr(),
            n as isize,
            1,
        );
    }
}

/// Updates row bests (appended to `best`) and column bests from a block of similarities whose
/// first row is row `base` of `a`. Dispatches to AVX-512 or AVX2 builds of the same loops when the
/// CPU has them (the default x86-64 target only has SSE2), which makes the scans 2-4x faster.
fn scan_block(
    s: &[f32],
    n2: usize,
    base: u32,
    need_second: bool,
    cols: &mut ColumnBest,
    best: &mut Vec<RowBest>,
) {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            // SAFETY: the CPU supports the features the function was compiled for.
            return unsafe { scan_block_avx512(s, n2, base, need_second, cols, best) };
        }
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: as above.
            return unsafe { scan_block_avx2(s, n2, base, need_second, cols, best) };
        }
    }
    scan_block_generic(s, n2, base, need_second, cols, best)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn scan_block_avx512(
    s: &[f32],
    n2: usize,
    base: u32,
    need_second: bool,
    cols: &mut ColumnBest,
    best: &mut Vec<RowBest>,
) {
    scan_block_generic(s, n2, base, need_second, cols, best)
}

/// The scan of `scan_block_generic` in one pass per row with explicit AVX2: the compiler keeps the
/// row maximum's fold and the position search scalar (they were two thirds of the scan's time).
/// Same results: the maximum skips NaN like the fold, ties keep the first column, and the column
/// bests keep the first row.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn scan_block_avx2(
    s: &[f32],
    n2: usize,
    base: u32,
    need_second: bool,
    cols: &mut ColumnBest,
    best: &mut Vec<RowBest>,
) {
    use std::arch::x86_64::*;
    if need_second {
        return scan_block_generic(s, n2, base, need_second, cols, best);
    }
    assert!(cols.sim.len() == n2 && cols.row.len() == n2);
    let vectors = n2 / 8 * 8;
    for (r, srow) in s.chunks_exact(n2).enumerate() {
        let i = base + r as u32;
        let row_index = _mm256_set1_epi32(i as i32);
        let mut max8 = _mm256_set1_ps(f32::NEG_INFINITY);
        for j in (0..vectors).step_by(8) {
            // SAFETY: j + 8 <= n2, the length of the row and of both column arrays.
            unsafe {
                let v = _mm256_loadu_ps(srow.as_ptr().add(j));
                // max(v, m) returns m when v is NaN, as the fold skips it.
                max8 = _mm256_max_ps(v, max8);
                let cs = _mm256_loadu_ps(cols.sim.as_ptr().add(j));
                let better = _mm256_cmp_ps::<_CMP_GT_OQ>(v, cs);
                _mm256_storeu_ps(
                    cols.sim.as_mut_ptr().add(j),
                    _mm256_blendv_ps(cs, v, better),
                );
                let cr_ptr = cols.row.as_mut_ptr().add(j) as *mut __m256i;
                let cr = _mm256_loadu_si256(cr_ptr);
                let rows = _mm256_blendv_epi8(cr, row_index, _mm256_castps_si256(better));
                _mm256_storeu_si256(cr_ptr, rows);
            }
        }
        let mut lanes = [0f32; 8];
        // SAFETY: lanes holds 8 floats.
        unsafe { _mm256_storeu_ps(lanes.as_mut_ptr(), max8) };
        let mut b1 = lanes
            .iter()
            .fold(f32::NEG_INFINITY, |a, &v| if v > a { v } else { a });
        let tail = srow[vectors..]
            .iter()
            .zip(&mut cols.sim[vectors..])
            .zip(&mut cols.row[vectors..]);
        for ((&v, cs), cr) in tail {
            b1 = if v > b1 { v } else { b1 };
            if v > *cs {
                *cs = v;
                *cr = i;
            }
        }
        let target = _mm256_set1_ps(b1);
        let mut bj = None;
        for j in (0..vectors).step_by(8) {
            // SAFETY: j + 8 <= n2.
            let v = unsafe { _mm256_loadu_ps(srow.as_ptr().add(j)) };
            let equal = _mm256_movemask_ps(_mm256_cmp_ps::<_CMP_EQ_OQ>(v, target));
            if equal != 0 {
                bj = Some(j + equal.trailing_zeros() as usize);
                break;
            }
        }
        let bj = bj
            .or_else(|| (vectors..n2).find(|&j| srow[j] == b1))
            .unwrap_or(0);
        best.push((bj as u32, b1, f32::NEG_INFINITY));
    }
}

#[inline(always)]
fn scan_block_generic(
    s: &[f32],
    n2: usize,
    base: u32,
    need_second: bool,
    cols: &mut ColumnBest,
    best: &mut Vec<RowBest>,
) {
    for (r, srow) in s.chunks_exact(n2).enumerate() {
        let i = base + r as u32;
        // Separate simple passes vectorise; a fused loop with branches does not.
        let b1 = srow
            .iter()
            .fold(f32::NEG_INFINITY, |a, &v| if v > a { v } else { a });
        let bj = srow.iter().position(|&v| v == b1).unwrap_or(0);
        let b2 = if need_second {
            srow.iter().enumerate().fold(
                f32::NEG_INFINITY,
                |a, (j, &v)| if j != bj && v > a { v } else { a },
            )
        } else {
            f32::NEG_INFINITY
        };
        // Rows arrive in increasing order: strict > keeps the smallest row on ties.
        for ((cs, cr), &v) in cols.sim.iter_mut().zip(cols.row.iter_mut()).zip(srow) {
            let better = v > *cs;
            *cs = if better { v } else { *cs };
            *cr = if better { i } else { *cr };
        }
        best.push((bj as u32, b1, b2));
    }
}

/// Per row of `a`: (best column, best similarity, second-best similarity).
type RowBest = (u32, f32, f32);

/// Whether there is anything to match: false when a set is empty, an error when the dimensions
/// differ.
fn comparable(a: &DescriptorSet, b: &DescriptorSet) -> Result<bool, MatchError> {
    if a.is_empty() || b.is_empty() {
        return Ok(false);
    }
    if a.dim != b.dim {
        return Err(MatchError::Descriptors(format!(
            "descriptor dimensions differ: {} vs {}",
            a.dim, b.dim
        )));
    }
    Ok(true)
}

/// Matches between two descriptor sets of equal dimension, as (index in `a`, index in `b`) sorted by
/// the index in `a`.
///
/// Similarities `S = A Bᵀ` are computed block by block (`sgemm` from `matrixmultiply`), so memory
/// stays at a few rows of `S`; each block updates the best and second-best match of its rows and
/// the best row of every column. Blocks run on rayon; a match (i, j) is kept when j is i's best, i is
/// j's best (the paper's bi-directional brute force), and the optional ratio and similarity tests
/// pass. Ties go to the smaller index, so results do not depend on the thread count.
pub fn match_descriptors(
    a: &DescriptorSet,
    b: &DescriptorSet,
    options: &MatchOptions,
) -> Result<Vec<[u32; 2]>, MatchError> {
    if !comparable(a, b)? {
        return Ok(Vec::new());
    }
    // The ratio test needs second-best similarities, which the int8 pass does not keep.
    if options.max_ratio.is_none() {
        if let Some(bests) = crate::mnn_int8::row_col_bests(a, b) {
            let rows = bests
                .row_best
                .iter()
                .map(|&(j, s)| (j, s as f32, f32::NEG_INFINITY));
            return Ok(select(rows.collect(), &bests.col_best, b.len(), options));
        }
    }
    match_descriptors_f32(a, b, options)
}

/// The descriptor similarity of each match (dot product of the two L2-normalised rows: the
/// cosine, higher is better), the quality by which verification may try the best matches first.
/// Every match must index existing rows (`verify_pair` checks the same before using it).
pub fn match_quality(a: &DescriptorSet, b: &DescriptorSet, matches: &[[u32; 2]]) -> Vec<f32> {
    fn row(s: &DescriptorSet, i: u32) -> Option<&[f32]> {
        let i = i as usize;
        s.data.get(i * s.dim..(i + 1) * s.dim)
    }
    matches
        .iter()
        .map(|&[i, j]| match (row(a, i), row(b, j)) {
            (Some(x), Some(y)) if a.dim == b.dim => x.iter().zip(y).map(|(p, q)| p * q).sum(),
            _ => f32::NEG_INFINITY,
        })
        .collect()
}

/// [`match_descriptors`] on the portable f32 path only (blocked `sgemm` and scans), whatever
/// the CPU: the reference the int8 kernel is checked against. Same results up to ties within
/// f32 rounding.
pub fn match_descriptors_f32(
    a: &DescriptorSet,
    b: &DescriptorSet,
    options: &MatchOptions,
) -> Result<Vec<[u32; 2]>, MatchError> {
    if !comparable(a, b)? {
        return Ok(Vec::new());
    }
    let (n1, n2, d) = (a.len(), b.len(), a.dim);
    let need_second = options.max_ratio.is_some();
    let row_chunks: Vec<(usize, Vec<RowBest>, ColumnBest)> = a
        .data
        .par_chunks(BLOCK_ROWS * d)
        .enumerate()
        // One similarity buffer per rayon job, not per block: zeroing a fresh one per block took
        // 1.5 % of the stage (perf). The GEMM overwrites it (beta = 0), so its old contents do
        // not matter.
        .map_init(Vec::new, |s: &mut Vec<f32>, (block, rows)| {
            let m = rows.len() / d;
            s.resize(m * n2, 0.0);
            similarity_block(rows, &b.data, m, n2, d, s);
            let mut cols = ColumnBest::new(n2);
            let mut best = Vec::with_capacity(m);
            let base = (block * BLOCK_ROWS) as u32;
            scan_block(s, n2, base, need_second, &mut cols, &mut best);
            (block, best, cols)
        })
        .collect();
    let mut cols = ColumnBest::new(n2);
    let mut rows: Vec<RowBest> = Vec::with_capacity(n1);
    for (_, best, c) in row_chunks {
        rows.extend(best);
        cols = cols.merge(c);
    }
    Ok(select(rows, &cols.row, n2, options))
}

/// The mutual, similarity and ratio tests on per-row bests and per-column best rows.
fn select(rows: Vec<RowBest>, col_row: &[u32], n2: usize, options: &MatchOptions) -> Vec<[u32; 2]> {
    let mut out = Vec::new();
    for (i, &(j, s1, s2)) in rows.iter().enumerate() {
        if options.mutual && col_row[j as usize] != i as u32 {
            continue;
        }
        if let Some(t) = options.min_similarity {
            if s1 < t {
                continue;
            }
        }
        if let Some(ratio) = options.max_ratio {
            // Distances of unit vectors: ‖a − b‖² = 2 − 2 s.
            let d1 = (2.0 - 2.0 * s1).max(0.0).sqrt();
            let d2 = (2.0 - 2.0 * s2).max(0.0).sqrt();
            if n2 > 1 && d1 >= ratio * d2 {
                continue;
            }
        }
        out.push([i as u32, j]);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn random_set(rng: &mut ChaCha8Rng, n: usize, d: usize) -> DescriptorSet {
        let v: Vec<f32> = (0..n * d).map(|_| rng.random_range(-1.0..1.0)).collect();
        DescriptorSet::from_f32(d, v).unwrap()
    }

    /// Brute-force reference with explicit dot products.
    fn reference(a: &DescriptorSet, b: &DescriptorSet, o: &MatchOptions) -> Vec<[u32; 2]> {
        let dot = |x: &[f32], y: &[f32]| x.iter().zip(y).map(|(p, q)| p * q).sum::<f32>();
        let mut out = Vec::new();
        for i in 0..a.len() {
            let sims: Vec<f32> = (0..b.len()).map(|j| dot(a.row(i), b.row(j))).collect();
            let j = (0..b.len()).fold(0, |m, j| if sims[j] > sims[m] { j } else { m });
            let ii = (0..a.len()).fold(0, |m, k| {
                if dot(a.row(k), b.row(j)) > dot(a.row(m), b.row(j)) {
                    k
                } else {
                    m
                }
            });
            if o.mutual && ii != i {
                continue;
            }
            if let Some(t) = o.min_similarity {
                if sims[j] < t {
                    continue;
                }
            }
            if let Some(r) = o.max_ratio {
                let mut s = sims.clone();
                s.sort_by(|x, y| y.total_cmp(x));
                let d1 = (2.0 - 2.0 * s[0]).max(0.0).sqrt();
                let d2 = (2.0 - 2.0 * s[1]).max(0.0).sqrt();
                if d1 >= r * d2 {
                    continue;
                }
            }
            out.push([i as u32, j as u32]);
        }
        out
    }

    #[test]
    fn agrees_with_brute_force() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let a = random_set(&mut rng, 300, 16);
        let b = random_set(&mut rng, 217, 16);
        for o in [
            MatchOptions::default(),
            MatchOptions {
                max_ratio: Some(0.9),
                ..Default::default()
            },
            MatchOptions {
                min_similarity: Some(0.7),
                mutual: false,
                ..Default::default()
            },
        ] {
            assert_eq!(
                match_descriptors(&a, &b, &o).unwrap(),
                reference(&a, &b, &o)
            );
        }
    }

    #[test]
    fn recovers_a_permutation() {
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let a = random_set(&mut rng, 200, 64);
        // b = a permuted with small noise: every match must be found, exactly.
        let perm: Vec<usize> = (0..200).map(|i| (i * 37 + 11) % 200).collect();
        let mut v = Vec::new();
        for &p in &perm {
            v.extend(a.row(p).iter().map(|x| x + rng.random_range(-0.01..0.01)));
        }
        let b = DescriptorSet::from_f32(64, v).unwrap();
        let m = match_descriptors(&a, &b, &MatchOptions::default()).unwrap();
        assert_eq!(m.len(), 200);
        for [i, j] in m {
            assert_eq!(perm[j as usize], i as usize);
        }
    }

    #[test]
    fn bad_input_is_an_error() {
        assert!(DescriptorSet::from_f32(3, vec![0.0; 4]).is_err());
        assert!(DescriptorSet::from_f32(2, vec![0.0, f32::NAN]).is_err());
        let a = DescriptorSet::from_f32(2, vec![1.0, 0.0]).unwrap();
        let b = DescriptorSet::from_f32(3, vec![1.0, 0.0, 0.0]).unwrap();
        assert!(match_descriptors(&a, &b, &MatchOptions::default()).is_err());
        let empty = DescriptorSet::from_f32(2, vec![]).unwrap();
        assert!(match_descriptors(&a, &empty, &MatchOptions::default())
            .unwrap()
            .is_empty());
    }

    #[test]
    fn database_formats() {
        let f = [0.6f32, 0.8, 0.0, 1.0];
        let d = Descriptors::from_f32(DescriptorType::Undefined, 2, &f).unwrap();
        let s = DescriptorSet::from_db(&d, DescriptorFormat::Auto, 1).unwrap();
        assert_eq!((s.len(), s.dim()), (2, 2));
        assert!((s.row(0)[1] - 0.8).abs() < 1e-6);
        let sift =
            Descriptors::from_u8(DescriptorType::Sift, 4, vec![3, 4, 0, 0, 0, 0, 0, 9]).unwrap();
        let s = DescriptorSet::from_db(&sift, DescriptorFormat::Auto, 1).unwrap();
        assert_eq!((s.len(), s.dim()), (2, 4));
        assert!((s.row(0)[0] - 0.6).abs() < 1e-6 && (s.row(1)[3] - 1.0).abs() < 1e-6);
        // Undefined type with SIFT-like bytes: uint8 bytes do not decode to unit floats.
        let u = Descriptors::from_u8(
            DescriptorType::Undefined,
            8,
            vec![10, 20, 30, 40, 50, 60, 70, 80],
        )
        .unwrap();
        assert_eq!(
            DescriptorSet::from_db(&u, DescriptorFormat::Auto, 1)
                .unwrap()
                .dim(),
            8
        );
        let odd = Descriptors::from_u8(DescriptorType::Undefined, 3, vec![1, 2, 3]).unwrap();
        assert!(DescriptorSet::from_db(&odd, DescriptorFormat::Float32, 5)
            .unwrap_err()
            .to_string()
            .contains("image 5"));
    }

    /// The AVX2 scan against the portable one, on blocks with ties (quantised similarities), a
    /// NaN and widths that leave a scalar tail.
    #[cfg(target_arch = "x86_64")]
    #[test]
    fn avx2_scan_gives_the_portable_scans_bests() {
        if !std::arch::is_x86_feature_detected!("avx2") {
            return;
        }
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        for n2 in [1usize, 7, 8, 13, 64, 203] {
            let rows = 37;
            let mut s: Vec<f32> = (0..rows * n2)
                .map(|_| (rng.random_range(-1.0f32..1.0) * 8.0).round() / 8.0)
                .collect();
            s[rows * n2 / 2] = f32::NAN;
            let (mut cols_a, mut cols_b) = (ColumnBest::new(n2), ColumnBest::new(n2));
            let (mut best_a, mut best_b) = (Vec::new(), Vec::new());
            for (k, block) in s.chunks(n2 * 10).enumerate() {
                let base = (k * 10) as u32;
                scan_block_generic(block, n2, base, false, &mut cols_a, &mut best_a);
                // SAFETY: the CPU has AVX2 (checked above).
                unsafe { scan_block_avx2(block, n2, base, false, &mut cols_b, &mut best_b) };
            }
            let key = |b: &Vec<RowBest>| -> Vec<(u32, u32)> {
                b.iter().map(|&(j, v, _)| (j, v.to_bits())).collect()
            };
            assert_eq!(key(&best_a), key(&best_b), "row bests, width {n2}");
            assert_eq!(cols_a.row, cols_b.row, "column rows, width {n2}");
            assert_eq!(
                cols_a.sim.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                cols_b.sim.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                "column similarities, width {n2}"
            );
        }
    }
}
