//! Sampling a patch through an affine warp: the inner loop of every alignment iteration (one
//! bilinear sample per patch pixel).
//!
//! A patch well inside the image needs no per-pixel bounds check, and four of its samples are
//! computed at once in AVX2 where the CPU has it. Every lane does the scalar [`sample`]'s
//! operations in the same order (no fused multiply-add), so the result is the same bit for bit.

use super::{sample, Intensity, Rejection};

/// Samples `img` at `c + M u` for every offset `u = (du, dv)` of the (2r+1)² patch, row by row
/// (`du` fastest), into `out`; `Outside` as soon as one sample leaves the image.
pub(super) fn sample_warped(
    img: &Intensity,
    c: [f64; 2],
    m: [f64; 4],
    r: i32,
    out: &mut [f32],
) -> Result<(), Rejection> {
    let at = |du: f64, dv: f64| [c[0] + m[0] * du + m[1] * dv, c[1] + m[2] * du + m[3] * dv];
    // The warp is affine, so every sample lies within the corners' hull; rounding may put one a
    // hair beyond it, so patches within a pixel of the border take the checked path.
    let rf = r as f64;
    let (w, h) = (img.width as f64, img.height as f64);
    let inside = [(-rf, -rf), (rf, -rf), (-rf, rf), (rf, rf)]
        .iter()
        .all(|&(du, dv)| {
            let [x, y] = at(du, dv);
            (1.5..w - 1.5).contains(&x) && (1.5..h - 1.5).contains(&y)
        });
    if !inside {
        let mut k = 0;
        for dv in -r..=r {
            for du in -r..=r {
                let [x, y] = at(du as f64, dv as f64);
                out[k] = sample(img, x as f32, y as f32).ok_or(Rejection::Outside)?;
                k += 1;
            }
        }
        return Ok(());
    }
    let side = (2 * r + 1) as usize;
    for (row, dv) in (-r..=r).enumerate() {
        let line = &mut out[row * side..(row + 1) * side];
        let mut done = 0;
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: AVX2 is present (checked just above) and every sample of the patch is at
            // least a pixel inside the image (checked above).
            done = unsafe { row_avx2(img, c, m, -r, dv as f64, line) };
        }
        for (i, o) in line.iter_mut().enumerate().skip(done) {
            let [x, y] = at((i as i32 - r) as f64, dv as f64);
            *o = interior_sample(img, x as f32, y as f32);
        }
    }
    Ok(())
}

/// [`sample`] at a point known to be inside the image, without its checks.
#[inline(always)]
fn interior_sample(img: &Intensity, x: f32, y: f32) -> f32 {
    let (fx, fy) = (x - 0.5, y - 0.5);
    let (x0, y0) = (fx as usize, fy as usize);
    let (ax, ay) = (fx - x0 as f32, fy - y0 as f32);
    let w = img.width;
    let i = y0 * w + x0;
    let raw = &img.levels;
    let (p00, p01) = (raw[i], raw[i + 1]);
    let (p10, p11) = (raw[i + w], raw[i + w + 1]);
    let top = p00 + ax * (p01 - p00);
    let bottom = p10 + ax * (p11 - p10);
    top + ay * (bottom - top)
}

/// The samples of one patch row (offsets `du0`, `du0 + 1`, ... at `dv`) four at a time; returns
/// how many of `line` it filled (a multiple of four).
///
/// # Safety
/// The CPU must have AVX2, and every sample of the row must lie at least a pixel inside `img`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn row_avx2(
    img: &Intensity,
    c: [f64; 2],
    m: [f64; 4],
    du0: i32,
    dv: f64,
    line: &mut [f32],
) -> usize {
    use std::arch::x86_64::*;
    let groups = line.len() / 4;
    let w = img.width as i32;
    let base = img.levels.as_ptr();
    // c + M u evaluated as the scalar code does: (c0 + m0 du) + m1 dv.
    let (c0, c1) = (_mm256_set1_pd(c[0]), _mm256_set1_pd(c[1]));
    let (m0, m1, m2, m3) = (
        _mm256_set1_pd(m[0]),
        _mm256_set1_pd(m[1]),
        _mm256_set1_pd(m[2]),
        _mm256_set1_pd(m[3]),
    );
    let dv = _mm256_set1_pd(dv);
    let (m1dv, m3dv) = (_mm256_mul_pd(m1, dv), _mm256_mul_pd(m3, dv));
    let half = _mm_set1_ps(0.5);
    let one = _mm_set1_epi32(1);
    let width = _mm_set1_epi32(w);
    for g in 0..groups {
        let d = (du0 + 4 * g as i32) as f64;
        let du = _mm256_setr_pd(d, d + 1.0, d + 2.0, d + 3.0);
        let x = _mm256_add_pd(_mm256_add_pd(c0, _mm256_mul_pd(m0, du)), m1dv);
        let y = _mm256_add_pd(_mm256_add_pd(c1, _mm256_mul_pd(m2, du)), m3dv);
        let fx = _mm_sub_ps(_mm256_cvtpd_ps(x), half);
        let fy = _mm_sub_ps(_mm256_cvtpd_ps(y), half);
        // Truncation, as `as usize` of the non-negative scalar.
        let (x0, y0) = (_mm_cvttps_epi32(fx), _mm_cvttps_epi32(fy));
        let ax = _mm_sub_ps(fx, _mm_cvtepi32_ps(x0));
        let ay = _mm_sub_ps(fy, _mm_cvtepi32_ps(y0));
        let i = _mm_add_epi32(_mm_mullo_epi32(y0, width), x0);
        let p00 = _mm_i32gather_ps::<4>(base, i);
        let p01 = _mm_i32gather_ps::<4>(base, _mm_add_epi32(i, one));
        let below = _mm_add_epi32(i, width);
        let p10 = _mm_i32gather_ps::<4>(base, below);
        let p11 = _mm_i32gather_ps::<4>(base, _mm_add_epi32(below, one));
        let top = _mm_add_ps(p00, _mm_mul_ps(ax, _mm_sub_ps(p01, p00)));
        let bottom = _mm_add_ps(p10, _mm_mul_ps(ax, _mm_sub_ps(p11, p10)));
        let v = _mm_add_ps(top, _mm_mul_ps(ay, _mm_sub_ps(bottom, top)));
        _mm_storeu_ps(line.as_mut_ptr().add(4 * g), v);
    }
    4 * groups
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    #[test]
    fn warped_patches_equal_the_checked_samples_bit_for_bit() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let (w, h) = (97usize, 61usize);
        let img = Intensity {
            width: w,
            height: h,
            levels: (0..w * h).map(|_| rng.random_range(0.0..255.0)).collect(),
        };
        let r = 6;
        let side = (2 * r + 1) as usize;
        let (mut inside, mut outside) = (0, 0);
        for _ in 0..3000 {
            // Centres from beyond the border to well inside, warps from mild to strong.
            let c = [
                rng.random_range(-5.0..w as f64 + 5.0),
                rng.random_range(-5.0..h as f64 + 5.0),
            ];
            let m = [
                rng.random_range(0.6..1.6),
                rng.random_range(-0.4..0.4),
                rng.random_range(-0.4..0.4),
                rng.random_range(0.6..1.6),
            ];
            let mut got = vec![0f32; side * side];
            let result = sample_warped(&img, c, m, r, &mut got);
            let mut want = Vec::with_capacity(side * side);
            let mut failed = false;
            for dv in -r..=r {
                for du in -r..=r {
                    let (du, dv) = (du as f64, dv as f64);
                    let x = c[0] + m[0] * du + m[1] * dv;
                    let y = c[1] + m[2] * du + m[3] * dv;
                    match sample(&img, x as f32, y as f32) {
                        Some(s) => want.push(s),
                        None => failed = true,
                    }
                }
            }
            if failed {
                assert_eq!(result, Err(Rejection::Outside));
                outside += 1;
            } else {
                assert_eq!(result, Ok(()));
                let bits = |v: &[f32]| v.iter().map(|s| s.to_bits()).collect::<Vec<_>>();
                assert_eq!(bits(&got), bits(&want), "centre {c:?}, warp {m:?}");
                inside += 1;
            }
        }
        assert!(
            inside > 500 && outside > 500,
            "{inside} inside, {outside} outside"
        );
    }
}
