//! Post-processing shared by the detector-descriptor networks: heatmaps from 65-channel cell
//! logits, max-pool non-maximum suppression, and sparse sampling of coarse maps (bilinear and
//! bicubic with PyTorch `grid_sample` semantics: zero padding, cubic convolution a = -0.75).

use super::Interpolation;

/// Softmax over the 65 channels of each cell, the dustbin (channel 64) dropped, and the 64
/// remaining channels laid out as an 8x8 block (depth-to-space: channel `i * 8 + j` is the
/// pixel at row `i`, column `j` of the cell). `logits` is (65, hc, wc) row-major; the result is
/// the full-resolution heatmap (hc*8, wc*8), row-major.
pub fn cell_softmax_to_heatmap(logits: &[f32], hc: usize, wc: usize) -> Vec<f32> {
    const CELL: usize = 8;
    const CH: usize = CELL * CELL + 1;
    assert_eq!(logits.len(), CH * hc * wc, "logits must be (65, hc, wc)");
    let plane = hc * wc;
    let (h, w) = (hc * CELL, wc * CELL);
    let mut heat = vec![0f32; h * w];
    let mut e = [0f32; CH];
    for cy in 0..hc {
        for cx in 0..wc {
            let idx = cy * wc + cx;
            let mut max = f32::NEG_INFINITY;
            for (c, v) in e.iter_mut().enumerate() {
                *v = logits[c * plane + idx];
                max = max.max(*v);
            }
            let mut sum = 0f32;
            for v in e.iter_mut() {
                *v = (*v - max).exp();
                sum += *v;
            }
            let inv = 1.0 / sum;
            for i in 0..CELL {
                let row = (cy * CELL + i) * w + cx * CELL;
                for j in 0..CELL {
                    heat[row + j] = e[i * CELL + j] * inv;
                }
            }
        }
    }
    heat
}

/// Positions `(x, y)` where `heat` is above `threshold` and equal to the maximum of the
/// `(2 * radius + 1)`-square window around it (max-pool NMS; windows are clipped at the border,
/// equal neighbours both survive, as with `max_pool2d` + `==`). Only pixels with `x < valid_w`
/// and `y < valid_h` are reported (the rest is padding). Raster order.
pub fn nms(
    heat: &[f32],
    width: usize,
    height: usize,
    radius: usize,
    threshold: f32,
    valid_w: usize,
    valid_h: usize,
) -> Vec<(usize, usize)> {
    assert_eq!(heat.len(), width * height);
    let mut out = Vec::new();
    let (vw, vh) = (valid_w.min(width), valid_h.min(height));
    for y in 0..vh {
        let row = &heat[y * width..(y + 1) * width];
        let y0 = y.saturating_sub(radius);
        let y1 = (y + radius).min(height - 1);
        for (x, &v) in row.iter().enumerate().take(vw) {
            if v <= threshold {
                continue;
            }
            let x0 = x.saturating_sub(radius);
            let x1 = (x + radius).min(width - 1);
            let mut is_max = true;
            'win: for yy in y0..=y1 {
                for &n in &heat[yy * width + x0..=yy * width + x1] {
                    if n > v {
                        is_max = false;
                        break 'win;
                    }
                }
            }
            if is_max {
                out.push((x, y));
            }
        }
    }
    out
}

fn cubic_weights(t: f32) -> [f32; 4] {
    // Keys' cubic convolution with a = -0.75 (PyTorch's choice), for taps at -1, 0, 1, 2.
    const A: f32 = -0.75;
    let near = |x: f32| ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0;
    let far = |x: f32| ((A * x - 5.0 * A) * x + 8.0 * A) * x - 4.0 * A;
    [far(t + 1.0), near(t), near(1.0 - t), far(2.0 - t)]
}

/// Samples every channel of `map` (`channels`, `h`, `w`, row-major) at the continuous map
/// coordinate `(u, v)` (pixel centres at integers) and writes the channels to `out`. Taps
/// outside the map count as zero (PyTorch's `padding_mode='zeros'`).
#[allow(clippy::too_many_arguments)]
pub fn sample_map(
    map: &[f32],
    channels: usize,
    h: usize,
    w: usize,
    u: f32,
    v: f32,
    mode: Interpolation,
    out: &mut [f32],
) {
    debug_assert_eq!(map.len(), channels * h * w);
    debug_assert_eq!(out.len(), channels);
    let plane = h * w;
    let (taps, n) = taps(h, w, u, v, mode);
    for (c, o) in out.iter_mut().enumerate() {
        let base = &map[c * plane..(c + 1) * plane];
        let mut acc = 0f32;
        for &(i, wt) in &taps[..n] {
            acc += base[i] * wt;
        }
        *o = acc;
    }
}

/// The interpolation taps of `mode` at the map coordinate `(u, v)` of an `h` x `w` map: (pixel
/// index, weight) in row-major order, taps outside the map left out (they count as zero), and
/// their number.
fn taps(h: usize, w: usize, u: f32, v: f32, mode: Interpolation) -> ([(usize, f32); 16], usize) {
    let (x0, y0) = (u.floor(), v.floor());
    let (tx, ty) = (u - x0, v - y0);
    let (x0, y0) = (x0 as i64, y0 as i64);
    let (wx, wy, off, n): ([f32; 4], [f32; 4], i64, usize) = match mode {
        Interpolation::Bilinear => ([1.0 - tx, tx, 0.0, 0.0], [1.0 - ty, ty, 0.0, 0.0], 0, 2),
        Interpolation::Bicubic => (cubic_weights(tx), cubic_weights(ty), 1, 4),
    };
    let mut taps = [(0usize, 0f32); 16];
    let mut count = 0;
    for (dy, wyv) in wy.iter().enumerate().take(n) {
        let yy = y0 - off + dy as i64;
        if yy < 0 || yy as usize >= h {
            continue;
        }
        for (dx, wxv) in wx.iter().enumerate().take(n) {
            let xx = x0 - off + dx as i64;
            if xx < 0 || xx as usize >= w {
                continue;
            }
            taps[count] = (yy as usize * w + xx as usize, wxv * wyv);
            count += 1;
        }
    }
    (taps, count)
}

/// Transposes a (`channels`, `h`, `w`) map to pixel-major (`h`, `w`, `channels`) so that sampling
/// many channels at a point reads contiguous memory.
pub fn to_hwc(map: &[f32], channels: usize, h: usize, w: usize) -> Vec<f32> {
    let plane = h * w;
    let mut out = vec![0f32; map.len()];
    for c in 0..channels {
        for (i, v) in map[c * plane..(c + 1) * plane].iter().enumerate() {
            out[i * channels + c] = *v;
        }
    }
    out
}

/// As [`sample_map`], for a pixel-major (`h`, `w`, `channels`) map (see [`to_hwc`]).
#[allow(clippy::too_many_arguments)]
pub fn sample_map_hwc(
    map: &[f32],
    channels: usize,
    h: usize,
    w: usize,
    u: f32,
    v: f32,
    mode: Interpolation,
    out: &mut [f32],
) {
    debug_assert_eq!(map.len(), channels * h * w);
    out.iter_mut().for_each(|o| *o = 0.0);
    let (taps, n) = taps(h, w, u, v, mode);
    for &(i, wt) in &taps[..n] {
        for (o, m) in out.iter_mut().zip(&map[i * channels..(i + 1) * channels]) {
            *o += wt * m;
        }
    }
}

/// Normalises every pixel's channel vector of a (`channels`, `h`, `w`) map to unit L2 norm in
/// place (PyTorch's `F.normalize(dim=1)`, eps 1e-12).
pub fn normalize_dense(map: &mut [f32], channels: usize, h: usize, w: usize) {
    let plane = h * w;
    let mut norms = vec![0f32; plane];
    for c in 0..channels {
        for (n, v) in norms.iter_mut().zip(&map[c * plane..(c + 1) * plane]) {
            *n += v * v;
        }
    }
    for n in norms.iter_mut() {
        *n = 1.0 / n.sqrt().max(1e-12);
    }
    for c in 0..channels {
        for (v, n) in map[c * plane..(c + 1) * plane].iter_mut().zip(&norms) {
            *v *= n;
        }
    }
}

/// Normalises `v` to unit L2 norm in place (eps 1e-12, so a zero vector stays zero).
pub fn l2_normalize(v: &mut [f32]) {
    let n = v.iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-12);
    v.iter_mut().for_each(|x| *x /= n);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn softmax_layout_and_sum() {
        // One cell; logit 10 on channel 8*3+5 puts almost all mass at row 3, column 5.
        let mut logits = vec![0f32; 65];
        logits[3 * 8 + 5] = 10.0;
        let heat = cell_softmax_to_heatmap(&logits, 1, 1);
        let total: f32 = heat.iter().sum();
        let e10 = 10f32.exp();
        let denom = e10 + 64.0;
        assert!((heat[3 * 8 + 5] - e10 / denom).abs() < 1e-6);
        assert!((heat[0] - 1.0 / denom).abs() < 1e-7);
        // The dustbin's share is dropped.
        assert!((total - (e10 + 63.0) / denom).abs() < 1e-5);
        // Two cells side by side: cell (0, 1) maps to columns 8..16.
        let mut l2 = vec![0f32; 65 * 2];
        l2[2 + 2] = 20.0; // channel 1 (row 0, col 1), cell 0? channel c at c*plane + idx
        let heat2 = cell_softmax_to_heatmap(&l2, 1, 2);
        // channel 2, cell index 0 -> row 0, col 2 of cell 0
        assert!(heat2[2] > 0.99);
        let mut l3 = vec![0f32; 65 * 2];
        l3[9 * 2 + 1] = 20.0; // channel 9 (row 1, col 1) of cell 1
        let heat3 = cell_softmax_to_heatmap(&l3, 1, 2);
        assert!(heat3[16 + 8 + 1] > 0.99);
    }

    #[test]
    fn nms_keeps_local_maxima_above_threshold() {
        let (w, h) = (7, 5);
        let mut heat = vec![0f32; w * h];
        heat[2 * w + 2] = 0.5;
        heat[2 * w + 3] = 0.4; // suppressed by its neighbour
        heat[2 * w + 6] = 0.3; // 3 columns away: survives with radius 1 and 2
        heat[4 * w] = 0.01; // below threshold
        assert_eq!(nms(&heat, w, h, 1, 0.05, w, h), vec![(2, 2), (6, 2)]);
        assert_eq!(nms(&heat, w, h, 2, 0.05, w, h), vec![(2, 2), (6, 2)]);
        assert_eq!(nms(&heat, w, h, 4, 0.05, w, h), vec![(2, 2)]);
        // Padding excluded.
        assert_eq!(nms(&heat, w, h, 1, 0.05, 6, h), vec![(2, 2)]);
        // Ties both survive.
        heat[2 * w + 3] = 0.5;
        assert_eq!(
            nms(&heat, w, h, 1, 0.05, w, h),
            vec![(2, 2), (3, 2), (6, 2)]
        );
    }

    #[test]
    fn sampling_matches_pytorch_grid_sample() {
        // f(x, y) = 2x + 3y + 1 + x^2 / 2 on a 6x5 map; expected values are PyTorch 2.15's
        // F.grid_sample(mode='bicubic' / 'bilinear', align_corners=False, padding_mode='zeros')
        // at the same map coordinates (including points near and beyond the border).
        let (w, h) = (6, 5);
        let map: Vec<f32> = (0..h)
            .flat_map(|y| {
                (0..w).map(move |x| 2.0 * x as f32 + 3.0 * y as f32 + 1.0 + (x * x) as f32 * 0.5)
            })
            .collect();
        let cases = [
            (1.25f32, 1.5f32, 8.898426f32, 8.875f32),
            (2.7, 2.1, 16.211494, 16.450003),
            (0.2, 0.3, 2.374079, 2.4),
            (-0.4, 4.2, 6.509522, 6.240002),
        ];
        let mut out = [0f32];
        for &(u, v, bicubic, bilinear) in &cases {
            sample_map(&map, 1, h, w, u, v, Interpolation::Bicubic, &mut out);
            assert!(
                (out[0] - bicubic).abs() < 1e-4,
                "bicubic {u},{v}: {}",
                out[0]
            );
            sample_map(&map, 1, h, w, u, v, Interpolation::Bilinear, &mut out);
            assert!(
                (out[0] - bilinear).abs() < 1e-4,
                "bilinear {u},{v}: {}",
                out[0]
            );
        }
        // Cubic weights sum to one and interpolate at the nodes.
        for t in [0.0f32, 0.3, 0.5, 0.99] {
            let s: f32 = cubic_weights(t).iter().sum();
            assert!((s - 1.0).abs() < 1e-6);
        }
        assert_eq!(cubic_weights(0.0), [0.0, 1.0, 0.0, 0.0]);
    }

    #[test]
    fn pixel_major_sampling_equals_channel_major() {
        let (c, h, w) = (5, 4, 7);
        let map: Vec<f32> = (0..c * h * w)
            .map(|i| ((i * 7919) % 101) as f32 / 17.0 - 2.0)
            .collect();
        let hwc = to_hwc(&map, c, h, w);
        assert_eq!(hwc[(2 * w + 3) * c + 4], map[4 * h * w + 2 * w + 3]);
        let (mut a, mut b) = (vec![0f32; c], vec![0f32; c]);
        for &(u, v) in &[(0.3f32, 0.7f32), (-0.6, 2.2), (6.4, 3.9), (3.0, 1.0)] {
            for mode in [Interpolation::Bilinear, Interpolation::Bicubic] {
                sample_map(&map, c, h, w, u, v, mode, &mut a);
                sample_map_hwc(&hwc, c, h, w, u, v, mode, &mut b);
                for (x, y) in a.iter().zip(&b) {
                    assert!((x - y).abs() < 1e-5, "{mode:?} at {u},{v}: {x} vs {y}");
                }
            }
        }
    }

    #[test]
    fn normalisation() {
        let mut m = vec![3.0, 0.0, 4.0, 0.0]; // 2 channels, 1x2 map: pixel 0 = (3, 4), pixel 1 = (0, 0)
        normalize_dense(&mut m, 2, 1, 2);
        assert_eq!(m, vec![0.6, 0.0, 0.8, 0.0]);
        let mut v = vec![1.0, 1.0, 1.0, 1.0];
        l2_normalize(&mut v);
        assert!(v.iter().all(|x| (x - 0.5).abs() < 1e-7));
    }
}
