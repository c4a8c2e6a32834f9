//! Exact mutual nearest neighbours through int8 dot products (AVX-512 VNNI), with no similarity
//! matrix in memory.
//!
//! Descriptors are quantised to int8 with one scale per set, `x ≈ s·q`. For a pair the quantised
//! similarity `s_a s_b (q_a·q_b)` differs from the exact `a·b` by at most
//! `ε = ‖â‖‖e_b‖ + ‖e_a‖‖b̂‖ + ‖e_a‖‖e_b‖` (Cauchy–Schwarz on `a = â + e_a`), computed per row
//! from the actual rounding errors. So the exact arg-max of a row is among the entries whose
//! quantised value is within `2ε` of the row's quantised maximum; the same holds for columns.
//! One pass over `A Bᵀ` in 6 x 64 register tiles (`vpdpbusd`) keeps running row/column maxima and
//! emits every entry within that margin of the running maximum (a running maximum is never above
//! the final one, so the emitted set contains the final candidates). The candidates are then
//! re-scored exactly (f64 sums of f32 products) and the arg-maxes taken with the same tie rule as
//! the f32 path (smaller index wins). The result is therefore the exact MNN, independent of the
//! quantisation and of the thread count.

use std::sync::atomic::{AtomicI32, Ordering};

use rayon::prelude::*;

use crate::matcher::DescriptorSet;

/// Rows per register tile.
const MR: usize = 6;
/// Columns per register tile (4 vectors of 16 int32).
const NR: usize = 64;

/// One descriptor set quantised to int8 with a single scale, plus its error norms.
struct Quantized {
    n: usize,
    /// Dimension rounded up to a multiple of 4 (one `vpdpbusd` step).
    d4: usize,
    /// n x d4 row-major, zero padded.
    q: Vec<i8>,
    scale: f64,
    /// ‖s·q_i‖ per row.
    norm_hat: Vec<f64>,
    /// ‖x_i − s·q_i‖ per row.
    norm_err: Vec<f64>,
}

impl Quantized {
    fn new(set: &DescriptorSet) -> Option<Self> {
        let (n, d) = (set.len(), set.dim());
        let amax = set.data().iter().fold(0.0f32, |m, v| m.max(v.abs()));
        if amax == 0.0 || !amax.is_finite() {
            return None;
        }
        let d4 = d.div_ceil(4) * 4;
        let scale = amax as f64 / 127.0;
        let mut q = vec![0i8; n * d4];
        let (mut norm_hat, mut norm_err) = (Vec::with_capacity(n), Vec::with_capacity(n));
        for (i, row) in set.data().chunks_exact(d).enumerate() {
            let (mut h, mut e) = (0.0f64, 0.0f64);
            for (k, &x) in row.iter().enumerate() {
                let v = (x as f64 / scale).round().clamp(-127.0, 127.0);
                q[i * d4 + k] = v as i8;
                let xh = v * scale;
                h += xh * xh;
                e += (x as f64 - xh) * (x as f64 - xh);
            }
            norm_hat.push(h.sqrt());
            norm_err.push(e.sqrt());
        }
        Some(Self {
            n,
            d4,
            q,
            scale,
            norm_hat,
            norm_err,
        })
    }

    fn max_hat(&self) -> f64 {
        self.norm_hat.iter().fold(0.0, |m, &v| m.max(v))
    }

    fn max_err(&self) -> f64 {
        self.norm_err.iter().fold(0.0, |m, &v| m.max(v))
    }

    /// Per row, the candidate margin in integer units: `2ε / (s_a s_b)` rounded up, plus slack
    /// for the f64 arithmetic of the bound itself.
    fn margins(&self, other: &Quantized) -> Vec<i32> {
        let (oh, oe) = (other.max_hat(), other.max_err());
        let unit = self.scale * other.scale;
        self.norm_hat
            .iter()
            .zip(&self.norm_err)
            .map(|(&h, &e)| {
                let eps = h * oe + e * oh + e * oe;
                ((2.0 * eps * (1.0 + 1e-9) / unit).ceil() as i32).saturating_add(2)
            })
            .collect()
    }
}

/// True when the CPU has what the int8 kernel needs.
pub(crate) fn available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx512f")
            && std::arch::is_x86_feature_detected!("avx512bw")
            && std::arch::is_x86_feature_detected!("avx512vnni")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Per row of `a`: best column and its exact similarity; per column of `b`: best row. `None`
/// when the kernel is unavailable or the descriptors cannot be quantised (all zero).
pub(crate) struct Bests {
    pub row_best: Vec<(u32, f64)>,
    pub col_best: Vec<u32>,
}

/// Exact row and column arg-maxes of `A Bᵀ` (see the module comment); `None` when the CPU lacks
/// AVX-512 VNNI or a set is all zeros (the caller then uses the f32 path).
pub(crate) fn row_col_bests(a: &DescriptorSet, b: &DescriptorSet) -> Option<Bests> {
    if !available() || a.dim() != b.dim() || a.is_empty() || b.is_empty() {
        return None;
    }
    let qa = Quantized::new(a)?;
    let qb = Quantized::new(b)?;
    let candidates = candidates(&qa, &qb)?;
    Some(rescore(a, b, &candidates))
}

/// Exact scores of the candidates and the arg-maxes among them (ties: smaller index).
fn rescore(a: &DescriptorSet, b: &DescriptorSet, cands: &[(u32, u32)]) -> Bests {
    let scores: Vec<f64> = cands
        .par_chunks(4096)
        .flat_map_iter(|chunk| {
            chunk
                .iter()
                .map(|&(i, j)| dot_f64(a.row(i as usize), b.row(j as usize)))
                .collect::<Vec<_>>()
        })
        .collect();
    let mut row_best = vec![(u32::MAX, f64::NEG_INFINITY); a.len()];
    let mut col_best = vec![(u32::MAX, f64::NEG_INFINITY); b.len()];
    for (&(i, j), &s) in cands.iter().zip(&scores) {
        let r = &mut row_best[i as usize];
        if s > r.1 || (s == r.1 && j < r.0) {
            *r = (j, s);
        }
        let c = &mut col_best[j as usize];
        if s > c.1 || (s == c.1 && i < c.0) {
            *c = (i, s);
        }
    }
    Bests {
        row_best,
        col_best: col_best.into_iter().map(|c| c.0).collect(),
    }
}

/// `Σ x_k y_k` in f64 (products of f32 are exact in f64).
fn dot_f64(x: &[f32], y: &[f32]) -> f64 {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            // SAFETY: the CPU has AVX-512F.
            return unsafe { dot_f64_avx512(x, y) };
        }
    }
    dot_f64_generic(x, y)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn dot_f64_avx512(x: &[f32], y: &[f32]) -> f64 {
    dot_f64_generic(x, y)
}

#[inline(always)]
fn dot_f64_generic(x: &[f32], y: &[f32]) -> f64 {
    // Eight independent sums so the loop vectorises.
    let mut acc = [0.0f64; 8];
    let (xc, yc) = (x.chunks_exact(8), y.chunks_exact(8));
    let (xr, yr) = (xc.remainder(), yc.remainder());
    for (p, q) in xc.zip(yc) {
        for k in 0..8 {
            acc[k] += p[k] as f64 * q[k] as f64;
        }
    }
    let mut s: f64 = acc.iter().sum();
    for (p, q) in xr.iter().zip(yr) {
        s += *p as f64 * *q as f64;
    }
    s
}

/// B quantised and packed for the kernel: per 64-column block, per 4-dimension group, 4 vectors of
/// 16 columns x 4 bytes, stored as `q + 128` (vpdpbusd multiplies unsigned by signed bytes).
fn pack_b(qb: &Quantized) -> Vec<u8> {
    let blocks = qb.n.div_ceil(NR);
    let groups = qb.d4 / 4;
    let mut out = vec![128u8; blocks * groups * NR * 4];
    for j in 0..qb.n {
        let (blk, lane) = (j / NR, j % NR);
        let row = &qb.q[j * qb.d4..(j + 1) * qb.d4];
        for g in 0..groups {
            let at = ((blk * groups + g) * NR + lane) * 4;
            for t in 0..4 {
                out[at + t] = (row[4 * g + t] as i16 + 128) as u8;
            }
        }
    }
    out
}

/// Entries `(i, j)` that may be a row's or a column's arg-max, from one pass of the kernel.
fn candidates(qa: &Quantized, qb: &Quantized) -> Option<Vec<(u32, u32)>> {
    let (n1, n2, d4) = (qa.n, qb.n, qa.d4);
    if qb.d4 != d4 {
        return None;
    }
    // Products are bounded by 255·127·d4 (and the bias by 128·127·d4): keep them in i32.
    if (d4 as i64) * 383 * 127 >= (1i64 << 30) {
        return None;
    }
    let n1p = n1.div_ceil(MR) * MR;
    let mut a = qa.q.clone();
    a.resize(n1p * d4, 0);
    // Accumulators start at −128·Σq_a so that the u8 bias of B cancels; padding rows start far
    // below any real score so that they never become a column's maximum.
    let init: Vec<i32> = (0..n1p)
        .map(|i| {
            if i < n1 {
                -128 * a[i * d4..(i + 1) * d4]
                    .iter()
                    .map(|&v| v as i32)
                    .sum::<i32>()
            } else {
                -(1 << 30)
            }
        })
        .collect();
    let mut row_margin = qa.margins(qb);
    // Padding rows never pass the row test (the threshold saturates to i32::MAX).
    row_margin.resize(n1p, i32::MIN);
    let col_margin = qb.margins(qa);
    let bp = pack_b(qb);
    let row_max: Vec<AtomicI32> = (0..n1p).map(|_| AtomicI32::new(i32::MIN)).collect();
    let groups = d4 / 4;
    let blocks = n2.div_ceil(NR);
    let out: Vec<Vec<(u32, u32)>> = (0..blocks)
        .into_par_iter()
        .map(|blk| {
            let j0 = blk * NR;
            let width = (n2 - j0).min(NR);
            let mut cm = [0i32; NR];
            cm.iter_mut().enumerate().for_each(|(l, m)| {
                *m = col_margin.get(j0 + l).copied().unwrap_or(0);
            });
            let job = Block {
                a: &a,
                init: &init,
                row_margin: &row_margin,
                row_max: &row_max,
                b: &bp[blk * groups * NR * 4..(blk + 1) * groups * NR * 4],
                col_margin: &cm,
                d4,
                j0,
                width,
                n1,
            };
            let mut c = Vec::new();
            #[cfg(target_arch = "x86_64")]
            // SAFETY: `available()` checked AVX-512F/BW/VNNI; `Block` slices are sized for
            // n1p rows of d4 bytes, one packed 64-column block and 64 column margins.
            unsafe {
                job.run(&mut c)
            };
            c
        })
        .collect();
    Some(out.into_iter().flatten().collect())
}

/// One 64-column block of the kernel's pass.
struct Block<'a> {
    a: &'a [i8],
    init: &'a [i32],
    row_margin: &'a [i32],
    /// Shared running row maxima. Updates may race and be lost; any value seen is a maximum of
    /// some entries of the row, never above the final maximum, so thresholds stay valid.
    row_max: &'a [AtomicI32],
    b: &'a [u8],
    col_margin: &'a [i32; NR],
    d4: usize,
    j0: usize,
    width: usize,
    n1: usize,
}

#[cfg(target_arch = "x86_64")]
impl Block<'_> {
    #[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
    unsafe fn run(&self, out: &mut Vec<(u32, u32)>) {
        use std::arch::x86_64::*;
        let groups = self.d4 / 4;
        assert!(self.b.len() >= groups * NR * 4 && self.a.len() >= self.init.len() * self.d4);
        assert!(self.init.len().is_multiple_of(MR) && self.row_margin.len() >= self.init.len());
        let valid: [__mmask16; 4] = std::array::from_fn(|c| {
            let w = self.width.saturating_sub(16 * c).min(16);
            ((1u32 << w) - 1) as __mmask16
        });
        let floor = _mm512_set1_epi32(-(1 << 30));
        let mut col_max = [_mm512_set1_epi32(i32::MIN); 4];
        let col_margin: [__m512i; 4] =
            std::array::from_fn(|c| _mm512_loadu_si512(self.col_margin[16 * c..].as_ptr().cast()));
        let bptr = self.b.as_ptr();
        for i0 in (0..self.init.len()).step_by(MR) {
            let mut acc = [[_mm512_setzero_si512(); 4]; MR];
            for r in 0..MR {
                let v = _mm512_set1_epi32(self.init[i0 + r]);
                acc[r] = [v; 4];
            }
            let arow: [*const u8; MR] =
                std::array::from_fn(|r| self.a.as_ptr().add((i0 + r) * self.d4).cast());
            for g in 0..groups {
                // SAFETY: g < groups, so the 256 bytes at g·256 lie inside `b` (asserted).
                let bg = bptr.add(g * NR * 4);
                let bv: [__m512i; 4] =
                    std::array::from_fn(|c| _mm512_loadu_si512(bg.add(64 * c).cast()));
                for r in 0..MR {
                    // SAFETY: row i0 + r < n1p and 4g + 4 <= d4 (asserted sizes).
                    let av = _mm512_set1_epi32(arow[r].add(4 * g).cast::<i32>().read_unaligned());
                    for c in 0..4 {
                        acc[r][c] = _mm512_dpbusd_epi32(acc[r][c], bv[c], av);
                    }
                }
            }
            if self.width < NR {
                for row in acc.iter_mut() {
                    for c in 0..4 {
                        row[c] = _mm512_mask_mov_epi32(floor, valid[c], row[c]);
                    }
                }
            }
            let mut hits = [[0 as __mmask16; 4]; MR];
            for r in 0..MR {
                let m = _mm512_max_epi32(
                    _mm512_max_epi32(acc[r][0], acc[r][1]),
                    _mm512_max_epi32(acc[r][2], acc[r][3]),
                );
                let tile_max = _mm512_reduce_max_epi32(m);
                let slot = &self.row_max[i0 + r];
                let mut rm = slot.load(Ordering::Relaxed);
                if tile_max > rm {
                    slot.store(tile_max, Ordering::Relaxed);
                    rm = tile_max;
                }
                let t = _mm512_set1_epi32(rm.saturating_sub(self.row_margin[i0 + r]));
                for c in 0..4 {
                    hits[r][c] = _mm512_cmpge_epi32_mask(acc[r][c], t);
                }
            }
            for c in 0..4 {
                let mut m = acc[0][c];
                for row in acc.iter().skip(1) {
                    m = _mm512_max_epi32(m, row[c]);
                }
                col_max[c] = _mm512_max_epi32(col_max[c], m);
                let t = _mm512_sub_epi32(col_max[c], col_margin[c]);
                for r in 0..MR {
                    hits[r][c] |= _mm512_cmpge_epi32_mask(acc[r][c], t);
                }
            }
            for (r, h) in hits.iter().enumerate() {
                let i = i0 + r;
                if i >= self.n1 {
                    break;
                }
                for (c, &mask) in h.iter().enumerate() {
                    let mut k = (mask & valid[c]) as u32;
                    while k != 0 {
                        let lane = k.trailing_zeros() as usize;
                        k &= k - 1;
                        out.push((i as u32, (self.j0 + 16 * c + lane) as u32));
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// Exact (f64) row and column arg-maxes by brute force, smaller index on ties.
    fn brute(a: &DescriptorSet, b: &DescriptorSet) -> (Vec<u32>, Vec<u32>) {
        let mut rows = vec![(0u32, f64::NEG_INFINITY); a.len()];
        let mut cols = vec![(0u32, f64::NEG_INFINITY); b.len()];
        for i in 0..a.len() {
            for j in 0..b.len() {
                let s: f64 = a
                    .row(i)
                    .iter()
                    .zip(b.row(j))
                    .map(|(&x, &y)| x as f64 * y as f64)
                    .sum();
                if s > rows[i].1 {
                    rows[i] = (j as u32, s);
                }
                if s > cols[j].1 {
                    cols[j] = (i as u32, s);
                }
            }
        }
        (
            rows.into_iter().map(|r| r.0).collect(),
            cols.into_iter().map(|c| c.0).collect(),
        )
    }

    fn random(rng: &mut ChaCha8Rng, n: usize, d: usize) -> Vec<f32> {
        (0..n * d).map(|_| rng.random_range(-1.0f32..1.0)).collect()
    }

    fn check(a: Vec<f32>, b: Vec<f32>, d: usize) {
        let a = DescriptorSet::from_f32(d, a).unwrap();
        let b = DescriptorSet::from_f32(d, b).unwrap();
        let got = row_col_bests(&a, &b).expect("the kernel runs on this CPU");
        let (rows, cols) = brute(&a, &b);
        let got_rows: Vec<u32> = got.row_best.iter().map(|r| r.0).collect();
        assert_eq!(
            got_rows,
            rows,
            "row arg-maxes, {}x{} d={d}",
            a.len(),
            b.len()
        );
        assert_eq!(got.col_best, cols, "column arg-maxes");
    }

    #[test]
    fn exact_on_random_and_near_duplicate_descriptors() {
        if !available() {
            eprintln!("no AVX-512 VNNI: int8 kernel not tested on this CPU");
            return;
        }
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        // Sizes off the 6 x 64 tile and dimensions off the 4-byte group.
        for &(n1, n2, d) in &[
            (1, 1, 3),
            (7, 65, 64),
            (131, 200, 256),
            (300, 129, 13),
            (64, 64, 1),
        ] {
            check(random(&mut rng, n1, d), random(&mut rng, n2, d), d);
        }
        // Near duplicates (differences far below the int8 step) and exact duplicates: the
        // candidates must be re-scored exactly and ties go to the smaller index.
        let d = 64;
        let a = random(&mut rng, 150, d);
        let mut b = Vec::new();
        for i in 0..150 {
            let src = &a[(i * 7 % 150) * d..(i * 7 % 150 + 1) * d];
            b.extend(src.iter().map(|&x| x + rng.random_range(-1e-4f32..1e-4)));
        }
        b.extend_from_slice(&a[..5 * d]);
        check(a.clone(), b, d);
        // Peaky descriptors (a few large components, the XFeat-like case).
        let peaky: Vec<f32> = (0..400 * d)
            .map(|k| {
                let x: f32 = rng.random_range(-1.0..1.0);
                if k % 17 == 0 {
                    8.0 * x
                } else {
                    x * x * x
                }
            })
            .collect();
        check(peaky[..200 * d].to_vec(), peaky[200 * d..].to_vec(), d);
    }

    #[test]
    fn all_zero_sets_fall_back() {
        let z = DescriptorSet::from_f32(4, vec![0.0; 8]).unwrap();
        assert!(row_col_bests(&z, &z).is_none());
    }
}
