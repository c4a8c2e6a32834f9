//! Small image operations used by selection and masks, written for speed on 8-bit gray frames.

use image::GrayImage;

/// Variance of the 4-neighbour Laplacian `[0 1 0; 1 -4 1; 0 1 0]` over interior pixels; with a
/// mask, only pixels whose whole 3x3 neighbourhood is valid (non-zero) count. Returns 0 when no
/// pixel counts. (Tests call it; production code passes the eroded 0/1 mask to
/// `laplacian_variance01`.)
#[cfg(test)]
pub fn laplacian_variance(gray: &GrayImage, mask: Option<&GrayImage>) -> f64 {
    // The eroded mask ("whole neighbourhood valid") keeps the scope's border edge out of the sum.
    let valid = mask.map(|m| to01(&erode3x3(m)));
    laplacian_variance01(gray, valid.as_deref())
}

/// A mask as 0/1 bytes (non-zero = 1), the form the inner loops multiply with.
pub(crate) fn to01(mask: &GrayImage) -> Vec<u8> {
    mask.as_raw().iter().map(|&v| (v != 0) as u8).collect()
}

/// Variance of the 4-neighbour Laplacian over interior pixels whose (already eroded) validity,
/// as 0/1 bytes, is set; 0 when no pixel counts.
pub(crate) fn laplacian_variance01(gray: &GrayImage, valid: Option<&[u8]>) -> f64 {
    let (w, h) = (gray.width() as usize, gray.height() as usize);
    if w < 3 || h < 3 {
        return 0.0;
    }
    let g = gray.as_raw();
    let (mut n, mut sum, mut sum2) = (0i64, 0i64, 0i64);
    for y in 1..h - 1 {
        let up = &g[(y - 1) * w + 1..y * w - 1];
        let down = &g[(y + 1) * w + 1..(y + 2) * w - 1];
        let left = &g[y * w..(y + 1) * w - 2];
        let mid = &g[y * w + 1..(y + 1) * w - 1];
        let right = &g[y * w + 2..(y + 1) * w];
        // Branch-free (multiply by 0/1) so that the loop vectorises; i32 row sums cannot
        // overflow for up to 2000 pixels (|l| <= 1020), so longer rows are summed in chunks.
        for start in (0..w - 2).step_by(2000) {
            let end = (start + 2000).min(w - 2);
            let (mut rs, mut rs2, mut rn) = (0i32, 0i32, 0i32);
            match valid {
                None => {
                    for x in start..end {
                        let l = up[x] as i32 + down[x] as i32 + left[x] as i32 + right[x] as i32
                            - 4 * mid[x] as i32;
                        rs += l;
                        rs2 += l * l;
                    }
                    rn = (end - start) as i32;
                }
                Some(v) => {
                    let vrow = &v[y * w + 1..(y + 1) * w - 1];
                    for x in start..end {
                        let m = vrow[x] as i32;
                        let l = (up[x] as i32 + down[x] as i32 + left[x] as i32 + right[x] as i32
                            - 4 * mid[x] as i32)
                            * m;
                        rs += l;
                        rs2 += l * l;
                        rn += m;
                    }
                }
            }
            sum += rs as i64;
            sum2 += rs2 as i64;
            n += rn as i64;
        }
    }
    if n == 0 {
        return 0.0;
    }
    let mean = sum as f64 / n as f64;
    (sum2 as f64 / n as f64 - mean * mean).max(0.0)
}

/// 3x3 erosion of a binary mask (0 = invalid); pixels outside the image count as valid, so the
/// frame edge itself does not erode.
pub fn erode3x3(mask: &GrayImage) -> GrayImage {
    morph3x3(mask, false)
}

/// 3x3 dilation of a binary mask (non-zero = set); pixels outside the image count as unset.
pub fn dilate3x3(mask: &GrayImage) -> GrayImage {
    morph3x3(mask, true)
}

fn morph3x3(mask: &GrayImage, dilate: bool) -> GrayImage {
    let (w, h) = (mask.width() as usize, mask.height() as usize);
    let src: Vec<u8> = mask
        .as_raw()
        .iter()
        .map(|&v| if v != 0 { 255 } else { 0 })
        .collect();
    if w == 0 || h == 0 {
        return mask.clone();
    }
    // Separable max (dilation) or min (erosion) over 0/255 bytes; written on slices so that it
    // vectorises. The outside value is the operation's neutral element.
    let op = |a: u8, b: u8| if dilate { a.max(b) } else { a.min(b) };
    let mut horiz = vec![0u8; w * h];
    for y in 0..h {
        let row = &src[y * w..(y + 1) * w];
        let out = &mut horiz[y * w..(y + 1) * w];
        if w == 1 {
            out[0] = row[0];
            continue;
        }
        out[0] = op(row[0], row[1]);
        out[w - 1] = op(row[w - 2], row[w - 1]);
        for (x, o) in out[1..w - 1].iter_mut().enumerate() {
            *o = op(op(row[x], row[x + 1]), row[x + 2]);
        }
    }
    let mut out = vec![0u8; w * h];
    for y in 0..h {
        let c = &horiz[y * w..(y + 1) * w];
        let o = &mut out[y * w..(y + 1) * w];
        o.copy_from_slice(c);
        if y > 0 {
            for (ov, &u) in o.iter_mut().zip(&horiz[(y - 1) * w..y * w]) {
                *ov = op(*ov, u);
            }
        }
        if y + 1 < h {
            for (ov, &d) in o.iter_mut().zip(&horiz[(y + 1) * w..(y + 2) * w]) {
                *ov = op(*ov, d);
            }
        }
    }
    GrayImage::from_raw(w as u32, h as u32, out).expect("size")
}

/// Normalised 1-D Gaussian of `size` taps (odd) and standard deviation `sigma`, as OpenCV's
/// `getGaussianKernel`: `k[i] ∝ exp(-(i - (size-1)/2)² / (2σ²))`.
pub fn gaussian_kernel(size: usize, sigma: f64) -> Vec<f32> {
    let c = (size as f64 - 1.0) / 2.0;
    let k: Vec<f64> = (0..size)
        .map(|i| (-((i as f64 - c).powi(2)) / (2.0 * sigma * sigma)).exp())
        .collect();
    let s: f64 = k.iter().sum();
    k.iter().map(|v| (v / s) as f32).collect()
}

/// Reflect-101 border index (OpenCV's default): `-1 -> 1`, `n -> n-2`.
#[inline]
pub fn reflect101(i: isize, n: usize) -> usize {
    if n == 1 {
        return 0;
    }
    let n = n as isize;
    let mut i = i;
    // Loop for kernels wider than the image.
    loop {
        if i < 0 {
            i = -i;
        } else if i >= n {
            i = 2 * n - 2 - i;
        } else {
            return i as usize;
        }
    }
}

/// Separable convolution of a `w x h` f32 image with the same 1-D kernel along x and y,
/// reflect-101 borders. Rows that are all zero are skipped (most of a specularity mask).
pub fn separable_blur(src: &[f32], w: usize, h: usize, k: &[f32]) -> Vec<f32> {
    let r = k.len() / 2;
    let mut tmp = vec![0f32; w * h];
    let mut row_nonzero = vec![false; h];
    for y in 0..h {
        let row = &src[y * w..(y + 1) * w];
        if row.iter().all(|&v| v == 0.0) {
            continue;
        }
        row_nonzero[y] = true;
        let out = &mut tmp[y * w..(y + 1) * w];
        for x in 0..w {
            let mut s = 0f32;
            if x >= r && x + r < w {
                let win = &row[x - r..=x + r];
                for (a, b) in win.iter().zip(k) {
                    s += a * b;
                }
            } else {
                for (j, kv) in k.iter().enumerate() {
                    s += row[reflect101(x as isize + j as isize - r as isize, w)] * kv;
                }
            }
            out[x] = s;
        }
    }
    let mut out = vec![0f32; w * h];
    for y in 0..h {
        let o = &mut out[y * w..(y + 1) * w];
        for (j, kv) in k.iter().enumerate() {
            let yy = reflect101(y as isize + j as isize - r as isize, h);
            if !row_nonzero[yy] {
                continue;
            }
            let t = &tmp[yy * w..(yy + 1) * w];
            for (ov, tv) in o.iter_mut().zip(t) {
                *ov += kv * tv;
            }
        }
    }
    out
}

/// Box-averaged thumbnail: each cell of `f x f` pixels becomes its mean; with a mask, the mean
/// of the valid pixels and a cell weight (fraction valid). Partial cells at the right and
/// bottom edges are dropped. (Tests call it; production code passes 0/1 masks to
/// `thumbnail01`.)
#[cfg(test)]
pub fn thumbnail(gray: &GrayImage, mask: Option<&GrayImage>, f: usize) -> Thumbnail {
    let m01 = mask.map(to01);
    thumbnail01(gray, m01.as_deref(), f)
}

/// Box-averaged thumbnail with the mask as 0/1 bytes: each cell of `f x f` pixels becomes the
/// mean of its valid pixels, with a cell weight (fraction valid); partial cells at the right and
/// bottom edges are dropped.
pub(crate) fn thumbnail01(gray: &GrayImage, mask: Option<&[u8]>, f: usize) -> Thumbnail {
    let (w, h) = (gray.width() as usize, gray.height() as usize);
    let f = f.max(1);
    let (tw, th) = ((w / f).max(1), (h / f).max(1));
    let (fx, fy) = (f.min(w), f.min(h));
    let mut sums = vec![0u32; tw * th];
    let mut counts = vec![0u32; tw * th];
    let g = gray.as_raw();
    for y in 0..th * fy {
        let ty = y / fy;
        let row = &g[y * w..y * w + tw * fx];
        let (s, c) = (
            &mut sums[ty * tw..(ty + 1) * tw],
            &mut counts[ty * tw..(ty + 1) * tw],
        );
        match mask {
            None => {
                for ((cell, sv), cv) in row.chunks_exact(fx).zip(s.iter_mut()).zip(c.iter_mut()) {
                    *sv += cell.iter().map(|&v| v as u32).sum::<u32>();
                    *cv += fx as u32;
                }
            }
            Some(m) => {
                let mrow = &m[y * w..y * w + tw * fx];
                for (((cell, mc), sv), cv) in row
                    .chunks_exact(fx)
                    .zip(mrow.chunks_exact(fx))
                    .zip(s.iter_mut())
                    .zip(c.iter_mut())
                {
                    *sv += cell
                        .iter()
                        .zip(mc)
                        .map(|(&v, &mv)| v as u32 * mv as u32)
                        .sum::<u32>();
                    *cv += mc.iter().map(|&mv| mv as u32).sum::<u32>();
                }
            }
        }
    }
    let full = (fx * fy) as f32;
    let mean = sums
        .iter()
        .zip(&counts)
        .map(|(&s, &c)| if c > 0 { s as f32 / c as f32 } else { 0.0 })
        .collect();
    let weight = counts.iter().map(|&c| c as f32 / full).collect();
    Thumbnail {
        width: tw,
        height: th,
        mean,
        weight,
    }
}

/// A block-averaged image (see `thumbnail01`).
#[derive(Debug, Clone, PartialEq)]
pub struct Thumbnail {
    /// Cells across.
    pub width: usize,
    /// Cells down.
    pub height: usize,
    /// Mean gray level per cell.
    pub mean: Vec<f32>,
    /// Fraction of valid pixels per cell.
    pub weight: Vec<f32>,
}

impl Thumbnail {
    /// Mean absolute difference over cells that are at least half valid in both; `None` when the
    /// sizes differ or no cell qualifies.
    pub fn mean_abs_diff(&self, other: &Thumbnail) -> Option<f64> {
        if self.width != other.width || self.height != other.height {
            return None;
        }
        let (mut s, mut n) = (0f64, 0usize);
        for i in 0..self.mean.len() {
            if self.weight[i] >= 0.5 && other.weight[i] >= 0.5 {
                s += (self.mean[i] - other.mean[i]).abs() as f64;
                n += 1;
            }
        }
        (n > 0).then(|| s / n as f64)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn laplacian_variance_of_known_patterns() {
        let flat = GrayImage::from_pixel(10, 10, image::Luma([77]));
        assert_eq!(laplacian_variance(&flat, None), 0.0);
        // One bright pixel in the middle of a 5x5 image: interior Laplacians are
        // -4a at the centre, +a at its 4 neighbours, 0 at the 4 diagonal pixels.
        let mut img = GrayImage::new(5, 5);
        img.put_pixel(2, 2, image::Luma([10]));
        let vals = [-40.0f64, 10.0, 10.0, 10.0, 10.0, 0.0, 0.0, 0.0, 0.0];
        let mean = vals.iter().sum::<f64>() / 9.0;
        let var = vals.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / 9.0;
        assert!((laplacian_variance(&img, None) - var).abs() < 1e-9);
        // Masking out everything leaves nothing to measure.
        let none = GrayImage::new(5, 5);
        assert_eq!(laplacian_variance(&img, Some(&none)), 0.0);
    }

    #[test]
    fn laplacian_variance_matches_naive_sum_with_mask_and_long_rows() {
        let (w, h) = (2103u32, 5u32);
        let img = GrayImage::from_fn(w, h, |x, y| {
            image::Luma([((x * 7919 + y * 104_729) % 251) as u8])
        });
        let mask = GrayImage::from_fn(w, h, |x, y| image::Luma([((x + y) % 7 != 0) as u8 * 255]));
        for m in [None, Some(&mask)] {
            let valid = m.map(erode3x3);
            let (mut vals, mut n) = (Vec::new(), 0);
            for y in 1..h - 1 {
                for x in 1..w - 1 {
                    if valid.as_ref().is_some_and(|v| v.get_pixel(x, y)[0] == 0) {
                        continue;
                    }
                    let p = |dx: i32, dy: i32| {
                        img.get_pixel((x as i32 + dx) as u32, (y as i32 + dy) as u32)[0] as f64
                    };
                    vals.push(p(0, -1) + p(0, 1) + p(-1, 0) + p(1, 0) - 4.0 * p(0, 0));
                    n += 1;
                }
            }
            let mean = vals.iter().sum::<f64>() / n as f64;
            let var = vals.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n as f64;
            let got = laplacian_variance(&img, m);
            assert!((got - var).abs() < 1e-6 * var, "{got} vs {var}");
        }
    }

    #[test]
    fn morphology() {
        let mut m = GrayImage::new(5, 4);
        m.put_pixel(0, 0, image::Luma([255]));
        m.put_pixel(3, 2, image::Luma([1]));
        let d = dilate3x3(&m);
        let set: Vec<(u32, u32)> = d
            .enumerate_pixels()
            .filter(|p| p.2[0] != 0)
            .map(|p| (p.0, p.1))
            .collect();
        assert_eq!(
            set,
            vec![
                (0, 0),
                (1, 0),
                (0, 1),
                (1, 1),
                (2, 1),
                (3, 1),
                (4, 1),
                (2, 2),
                (3, 2),
                (4, 2),
                (2, 3),
                (3, 3),
                (4, 3)
            ]
        );
        let full = GrayImage::from_pixel(4, 4, image::Luma([255]));
        let e = erode3x3(&full);
        // The frame edge does not erode; a hole does.
        assert_eq!(e.pixels().filter(|p| p[0] != 0).count(), 16);
        let mut holed = full.clone();
        holed.put_pixel(0, 0, image::Luma([0]));
        assert_eq!(erode3x3(&holed).pixels().filter(|p| p[0] == 0).count(), 4);
    }

    #[test]
    fn gaussian_kernel_matches_formula() {
        let k = gaussian_kernel(9, 4.0);
        assert!((k.iter().sum::<f32>() - 1.0).abs() < 1e-6);
        let raw: Vec<f64> = (0..9)
            .map(|i| (-((i as f64 - 4.0).powi(2)) / 32.0).exp())
            .collect();
        let s: f64 = raw.iter().sum();
        for (a, b) in k.iter().zip(&raw) {
            assert!((*a as f64 - b / s).abs() < 1e-7);
        }
        assert_eq!(reflect101(-1, 5), 1);
        assert_eq!(reflect101(-4, 5), 4);
        assert_eq!(reflect101(5, 5), 3);
        assert_eq!(reflect101(7, 3), 1);
    }

    #[test]
    fn blur_equals_direct_2d_convolution() {
        let (w, h) = (13, 7);
        let src: Vec<f32> = (0..w * h)
            .map(|i| if i % 5 == 0 || i == 47 { 1.0 } else { 0.0 })
            .collect();
        let k = gaussian_kernel(9, 4.0);
        let fast = separable_blur(&src, w, h, &k);
        for y in 0..h {
            for x in 0..w {
                let mut s = 0f64;
                for j in 0..9 {
                    for i in 0..9 {
                        let yy = reflect101(y as isize + j as isize - 4, h);
                        let xx = reflect101(x as isize + i as isize - 4, w);
                        s += k[j] as f64 * k[i] as f64 * src[yy * w + xx] as f64;
                    }
                }
                assert!((fast[y * w + x] as f64 - s).abs() < 1e-6, "({x},{y})");
            }
        }
    }

    #[test]
    fn thumbnails_and_differences() {
        let a = GrayImage::from_fn(16, 8, |x, _| image::Luma([if x < 8 { 10 } else { 30 }]));
        let t = thumbnail(&a, None, 8);
        assert_eq!((t.width, t.height), (2, 1));
        assert_eq!(t.mean, vec![10.0, 30.0]);
        let b = GrayImage::from_pixel(16, 8, image::Luma([20]));
        assert_eq!(t.mean_abs_diff(&thumbnail(&b, None, 8)), Some(10.0));
        let mut m = GrayImage::from_pixel(16, 8, image::Luma([255]));
        for y in 0..8 {
            for x in 8..16 {
                m.put_pixel(x, y, image::Luma([0]));
            }
        }
        let tm = thumbnail(&a, Some(&m), 8);
        assert_eq!(tm.weight, vec![1.0, 0.0]);
        assert_eq!(tm.mean_abs_diff(&thumbnail(&b, Some(&m), 8)), Some(10.0));
    }
}
