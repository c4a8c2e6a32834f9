//! Realism statistics of rendered (and real) endoscopy frames.
//!
//! Per image: luminance histogram, saturated and specular-like pixel fractions, gradient-magnitude
//! percentiles ([`image_stats`], usable on real frames too). Per rendered sequence: the fraction
//! of frames whose image circle is mostly lit texture, the ground-truth optical flow (from depth
//! and poses) against the flow measured on the images by pyramidal Lucas-Kanade, and the intended
//! camera speed.

use image::RgbImage;
use nalgebra::{Vector2, Vector3};
use serde::Serialize;

use crate::render::{Frame, Scene};

/// Statistics of one image (inside its mask).
#[derive(Debug, Clone, Serialize, Default)]
pub struct ImageStats {
    /// Pixels inside the mask.
    pub pixels: usize,
    /// Mean luminance (0-255).
    pub mean_luma: f64,
    /// Luminance histogram, 8 bins of 32 levels, fractions.
    pub histogram: [f64; 8],
    /// Fraction of pixels with any channel at 255.
    pub saturated_fraction: f64,
    /// Fraction of specular-like pixels: luminance >= 235 and low chroma (max - min <= 40).
    pub specular_fraction: f64,
    /// Sobel gradient magnitude of the luminance: 50th, 90th, 99th percentiles.
    pub gradient_p50: f64,
    /// See `gradient_p50`.
    pub gradient_p90: f64,
    /// See `gradient_p50`.
    pub gradient_p99: f64,
}

/// Loads an image file (any bit depth, with or without alpha) as 8-bit RGB.
pub fn load_rgb8(path: &std::path::Path) -> Result<RgbImage, crate::SceneError> {
    image::open(path)
        .map(|i| i.to_rgb8())
        .map_err(|source| crate::SceneError::Image {
            path: path.to_path_buf(),
            source,
        })
}

fn luma(p: &[u8]) -> f64 {
    0.299 * p[0] as f64 + 0.587 * p[1] as f64 + 0.114 * p[2] as f64
}

/// Statistics of an image over the pixels where `mask` is true (all pixels when None).
pub fn image_stats(img: &RgbImage, mask: Option<&[bool]>) -> ImageStats {
    let (w, h) = (img.width() as usize, img.height() as usize);
    let raw = img.as_raw();
    let lum: Vec<f64> = raw.chunks_exact(3).map(luma).collect();
    let inside = |i: usize| mask.is_none_or(|m| m[i]);
    let mut st = ImageStats::default();
    let mut grads = Vec::new();
    for y in 0..h {
        for x in 0..w {
            let i = y * w + x;
            if !inside(i) {
                continue;
            }
            let p = &raw[3 * i..3 * i + 3];
            st.pixels += 1;
            let l = lum[i];
            st.mean_luma += l;
            st.histogram[((l / 32.0) as usize).min(7)] += 1.0;
            if p.contains(&255) {
                st.saturated_fraction += 1.0;
            }
            let chroma = *p.iter().max().unwrap() as i32 - *p.iter().min().unwrap() as i32;
            if l >= 235.0 && chroma <= 40 {
                st.specular_fraction += 1.0;
            }
            if x > 0 && y > 0 && x + 1 < w && y + 1 < h {
                let all_in = [i - w - 1, i - w + 1, i + w - 1, i + w + 1]
                    .iter()
                    .all(|&j| inside(j));
                if all_in {
                    let l_ =
                        |dx: isize, dy: isize| lum[(i as isize + dy * w as isize + dx) as usize];
                    let gx = (l_(1, -1) + 2.0 * l_(1, 0) + l_(1, 1))
                        - (l_(-1, -1) + 2.0 * l_(-1, 0) + l_(-1, 1));
                    let gy = (l_(-1, 1) + 2.0 * l_(0, 1) + l_(1, 1))
                        - (l_(-1, -1) + 2.0 * l_(0, -1) + l_(1, -1));
                    grads.push((gx * gx + gy * gy).sqrt() / 8.0);
                }
            }
        }
    }
    let n = st.pixels.max(1) as f64;
    st.mean_luma /= n;
    for b in st.histogram.iter_mut() {
        *b /= n;
    }
    st.saturated_fraction /= n;
    st.specular_fraction /= n;
    grads.sort_by(|a, b| a.total_cmp(b));
    let pct = |q: f64| {
        if grads.is_empty() {
            0.0
        } else {
            grads[((grads.len() - 1) as f64 * q).round() as usize]
        }
    };
    st.gradient_p50 = pct(0.5);
    st.gradient_p90 = pct(0.9);
    st.gradient_p99 = pct(0.99);
    st
}

/// Statistics of a rendered sequence.
#[derive(Debug, Clone, Serialize, Default)]
pub struct SequenceStats {
    /// Frames rendered.
    pub frames: usize,
    /// Mean over frames of the in-circle saturated-pixel fraction.
    pub saturated_fraction: f64,
    /// Mean over frames of the highlight-mask fraction (renderer's specular mask).
    pub specular_mask_fraction: f64,
    /// Fraction of frames whose image circle is at least half lit texture (surface seen and
    /// luminance >= 10).
    pub textured_frame_fraction: f64,
    /// Ground-truth image motion between consecutive frames (px/frame, mean over frame pairs of
    /// the median over a point grid), from depth + poses.
    pub gt_flow_px: f64,
    /// The same statistic for the motion measured on the images by pyramidal Lucas-Kanade
    /// (tracks passing a forward-backward check), at the same points.
    pub measured_flow_px: f64,
    /// Median |measured − GT| flow error of those tracks (px).
    pub flow_error_median_px: f64,
    /// Mean intended camera speed (mm/frame) from the trajectory's speed profile.
    pub intended_speed_mm_per_frame: f64,
    /// Mean camera-centre displacement per frame (mm).
    pub actual_speed_mm_per_frame: f64,
    /// Mean image statistics over the frames.
    pub mean_luma: f64,
    /// Sobel gradient magnitude of the luminance, 50th percentile, mean over frames.
    pub gradient_p50: f64,
    /// The same, 90th percentile.
    pub gradient_p90: f64,
}

/// Accumulates [`SequenceStats`] frame by frame.
pub struct SequenceAccumulator {
    st: SequenceStats,
    prev: Option<(Vec<f32>, Frame)>,
    flow_pairs: usize,
    flow_errs: Vec<f64>,
    mask: Vec<bool>,
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

fn gray(img: &RgbImage) -> Vec<f32> {
    img.as_raw()
        .chunks_exact(3)
        .map(|p| luma(p) as f32)
        .collect()
}

struct Pyramid {
    levels: Vec<(Vec<f32>, usize, usize)>,
}

impl Pyramid {
    fn new(g: &[f32], w: usize, h: usize, n: usize) -> Pyramid {
        let mut levels = vec![(g.to_vec(), w, h)];
        for _ in 1..n {
            let (prev, pw, ph) = levels.last().unwrap();
            let (nw, nh) = (pw / 2, ph / 2);
            // Stop while the coarsest level still holds a tracking window with margin.
            if nw < 40 || nh < 40 {
                break;
            }
            let mut out = vec![0f32; nw * nh];
            for y in 0..nh {
                for x in 0..nw {
                    let i = 2 * y * pw + 2 * x;
                    out[y * nw + x] =
                        0.25 * (prev[i] + prev[i + 1] + prev[i + pw] + prev[i + pw + 1]);
                }
            }
            levels.push((out, nw, nh));
        }
        Pyramid { levels }
    }
}

fn bilinear(img: &[f32], w: usize, h: usize, x: f64, y: f64) -> Option<f64> {
    if !(x >= 0.0 && y >= 0.0 && x < (w - 1) as f64 && y < (h - 1) as f64) {
        return None;
    }
    let (xi, yi) = (x as usize, y as usize);
    let (fx, fy) = (x - xi as f64, y - yi as f64);
    let i = yi * w + xi;
    let a = img[i] as f64 * (1.0 - fx) + img[i + 1] as f64 * fx;
    let b = img[i + w] as f64 * (1.0 - fx) + img[i + w + 1] as f64 * fx;
    Some(a * (1.0 - fy) + b * fy)
}

/// Pyramidal Lucas-Kanade: where the point `p` (pixel-index coordinates) of `a` moved in `b`.
fn lk_track(a: &Pyramid, b: &Pyramid, p: Vector2<f64>) -> Option<Vector2<f64>> {
    let r = 5i32;
    let mut d = Vector2::zeros();
    for lvl in (0..a.levels.len()).rev() {
        let (ia, w, h) = (&a.levels[lvl].0, a.levels[lvl].1, a.levels[lvl].2);
        let ib = &b.levels[lvl].0;
        let sc = (1u32 << lvl) as f64;
        let pl = p / sc;
        d *= 2.0;
        if lvl == a.levels.len() - 1 {
            d = Vector2::zeros();
        }
        // Structure tensor of the template.
        let mut gxx = 0.0;
        let mut gxy = 0.0;
        let mut gyy = 0.0;
        let mut tpl = Vec::with_capacity(((2 * r + 1) * (2 * r + 1)) as usize);
        for dy in -r..=r {
            for dx in -r..=r {
                let (x, y) = (pl.x + dx as f64, pl.y + dy as f64);
                let v = bilinear(ia, w, h, x, y)?;
                let gx = 0.5 * (bilinear(ia, w, h, x + 1.0, y)? - bilinear(ia, w, h, x - 1.0, y)?);
                let gy = 0.5 * (bilinear(ia, w, h, x, y + 1.0)? - bilinear(ia, w, h, x, y - 1.0)?);
                gxx += gx * gx;
                gxy += gx * gy;
                gyy += gy * gy;
                tpl.push((x, y, v, gx, gy));
            }
        }
        let det = gxx * gyy - gxy * gxy;
        if det < 1e-3 * ((2 * r + 1) as f64).powi(4) {
            return None;
        }
        for _ in 0..15 {
            let mut bx = 0.0;
            let mut by = 0.0;
            for &(x, y, v, gx, gy) in &tpl {
                let e = bilinear(ib, w, h, x + d.x, y + d.y)? - v;
                bx += gx * e;
                by += gy * e;
            }
            let step = Vector2::new(-(gyy * bx - gxy * by) / det, -(gxx * by - gxy * bx) / det);
            d += step;
            if step.norm() < 0.01 {
                break;
            }
        }
    }
    Some(p + d)
}

impl SequenceAccumulator {
    /// An empty accumulator for the frames of `scene`.
    pub fn new(scene: &Scene) -> SequenceAccumulator {
        let (w, h) = (scene.camera.width as usize, scene.camera.height as usize);
        let mask = (0..w * h)
            .map(|i| scene.in_mask((i % w) as f64 + 0.5, (i / w) as f64 + 0.5))
            .collect();
        SequenceAccumulator {
            st: SequenceStats::default(),
            prev: None,
            flow_pairs: 0,
            flow_errs: Vec::new(),
            mask,
        }
    }

    /// Adds a frame (frames in order).
    pub fn add(&mut self, scene: &Scene, frame: &Frame) {
        let (w, h) = (scene.camera.width as usize, scene.camera.height as usize);
        let ist = image_stats(&frame.image, Some(&self.mask));
        let st = &mut self.st;
        st.frames += 1;
        st.saturated_fraction += ist.saturated_fraction;
        st.mean_luma += ist.mean_luma;
        st.gradient_p50 += ist.gradient_p50;
        st.gradient_p90 += ist.gradient_p90;
        let in_circle = self.mask.iter().filter(|&&m| m).count().max(1);
        st.specular_mask_fraction +=
            frame.specular.as_raw().iter().filter(|&&v| v > 0).count() as f64 / in_circle as f64;
        let lit = (0..w * h)
            .filter(|&i| {
                self.mask[i]
                    && frame.depth[i] > 0.0
                    && luma(&frame.image.as_raw()[3 * i..3 * i + 3]) >= 10.0
            })
            .count();
        if lit as f64 >= 0.5 * in_circle as f64 {
            st.textured_frame_fraction += 1.0;
        }
        let dt = 1.0 / scene.spec.camera.fps;
        st.intended_speed_mm_per_frame += scene.trajectory.speed(frame.time).abs() * dt;
        let g = gray(&frame.image);
        if let Some((pg, pf)) = &self.prev {
            st.actual_speed_mm_per_frame +=
                (frame.cam_from_world.center() - pf.cam_from_world.center()).norm();
            let pa = Pyramid::new(pg, w, h, 4);
            let pb = Pyramid::new(&g, w, h, 4);
            let inv_prev = pf.cam_from_world.inverse();
            let (mut gts, mut meas) = (Vec::new(), Vec::new());
            let stepx = (w / 16).max(4);
            let stepy = (h / 16).max(4);
            for y in (stepy / 2..h).step_by(stepy) {
                for x in (stepx / 2..w).step_by(stepx) {
                    let i = y * w + x;
                    let z = pf.depth[i] as f64;
                    if !self.mask[i] || z <= 0.0 || z > 150.0 {
                        continue;
                    }
                    let uv = Vector2::new(x as f64 + 0.5, y as f64 + 0.5);
                    let Some(b) = scene.camera.unproject(&uv) else {
                        continue;
                    };
                    let pc: Vector3<f64> = b * (z / b.z);
                    let pw = inv_prev.transform_point(&pc);
                    let Some(uv2) = scene
                        .camera
                        .project(&frame.cam_from_world.transform_point(&pw))
                    else {
                        continue;
                    };
                    // LK in pixel-index coordinates (centre of pixel x at x), kept only when the
                    // backward track returns to the start (the usual forward-backward check).
                    let p0 = Vector2::new(x as f64, y as f64);
                    let Some(q) = lk_track(&pa, &pb, p0) else {
                        continue;
                    };
                    let Some(back) = lk_track(&pb, &pa, q) else {
                        continue;
                    };
                    if (back - p0).norm() > 0.5 {
                        continue;
                    }
                    let m = q - p0;
                    self.flow_errs.push((m - (uv2 - uv)).norm());
                    gts.push((uv2 - uv).norm());
                    meas.push(m.norm());
                }
            }
            if !gts.is_empty() {
                st.gt_flow_px += median(&mut gts);
                st.measured_flow_px += median(&mut meas);
                self.flow_pairs += 1;
            }
        }
        self.prev = Some((g, frame.clone()));
    }

    /// The statistics of the frames added.
    pub fn finish(mut self) -> SequenceStats {
        let n = self.st.frames.max(1) as f64;
        let st = &mut self.st;
        st.saturated_fraction /= n;
        st.specular_mask_fraction /= n;
        st.textured_frame_fraction /= n;
        st.intended_speed_mm_per_frame /= n;
        st.mean_luma /= n;
        st.gradient_p50 /= n;
        st.gradient_p90 /= n;
        st.actual_speed_mm_per_frame /= (st.frames.saturating_sub(1)).max(1) as f64;
        let p = self.flow_pairs.max(1) as f64;
        self.st.gt_flow_px /= p;
        self.st.measured_flow_px /= p;
        self.flow_errs.sort_by(|a, b| a.total_cmp(b));
        self.st.flow_error_median_px = if self.flow_errs.is_empty() {
            f64::NAN
        } else {
            self.flow_errs[self.flow_errs.len() / 2]
        };
        self.st
    }
}
