//! The endoscope mask: which pixels of the frame show the scene.
//!
//! Endoscopes deliver an image circle (or an octagon) on a black frame, and recorders burn
//! static overlays (text, logos, a position panel) into the picture. Detection works on a sample
//! of frames ([`MaskAccumulator`]):
//!
//! 1. Per pixel the maximum and minimum gray level over the sample.
//! 2. The black border: pixels never brighter than [`MaskOptions::dark_level`] that are connected
//!    to the frame edge (a dark lumen in the middle is not connected to the edge).
//! 3. The scene region: the largest connected component of the rest.
//! 4. Its shape: a circle fitted to the region's border (algebraic least squares on the
//!    half-way points between border pixels and their outside neighbours), used when it fits
//!    within [`MaskOptions::circle_max_rms`]; otherwise the region itself (octagons, odd shapes).
//! 5. Static overlays: with enough frames and enough motion in the sample, pixels inside the
//!    region whose gray level barely changed are overlays; components of at least
//!    [`MaskOptions::overlay_min_area`] pixels are removed, grown by [`MaskOptions::overlay_grow`].
//! 6. A safety margin: the mask is eroded by [`MaskOptions::margin_px`] pixels, so that the sharp
//!    scope border does not produce keypoints.
//!
//! Masks are 8-bit images with 255 = valid and 0 = ignore (COLMAP's convention for mask files).

use std::collections::VecDeque;
use std::path::{Path, PathBuf};

use image::GrayImage;

use crate::error::{Result, VideoError};
use crate::imgproc::{dilate3x3, erode3x3};
use crate::options::{DecodeOptions, FrameGeometry};
use crate::source::{FrameSource, SourceKind};

/// How the outline of the scene region is represented.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MaskShape {
    /// A circle when one fits the border well, else the detected region.
    Auto,
    /// Always the fitted circle (fails when no border is visible).
    Circle,
    /// Always the detected region.
    Free,
}

/// Parameters of mask detection.
#[derive(Debug, Clone, PartialEq)]
pub struct MaskOptions {
    /// Pixels whose maximum over the sample is at most this gray level may be border.
    pub dark_level: u8,
    /// Outline representation.
    pub shape: MaskShape,
    /// Largest RMS distance (pixels) of border points from the fitted circle for `Auto` to use it.
    pub circle_max_rms: f64,
    /// Erosion of the final mask, in pixels.
    pub margin_px: u32,
    /// Detect static overlays.
    pub static_overlays: bool,
    /// A pixel whose gray level range over the sample is at most this is static.
    pub static_range: u8,
    /// Frames needed before static overlays are looked for.
    pub min_frames_for_static: usize,
    /// Smallest static component (pixels) counted as an overlay.
    pub overlay_min_area: usize,
    /// Growth of each overlay (pixels), to cover anti-aliased and compressed edges.
    pub overlay_grow: u32,
}

impl Default for MaskOptions {
    fn default() -> Self {
        MaskOptions {
            dark_level: 24,
            shape: MaskShape::Auto,
            circle_max_rms: 1.0,
            margin_px: 3,
            static_overlays: true,
            static_range: 3,
            min_frames_for_static: 8,
            overlay_min_area: 16,
            overlay_grow: 2,
        }
    }
}

/// A circle in pixel coordinates (top-left corner of the image at 0,0; pixel centres at +0.5).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Circle {
    /// Centre x.
    pub cx: f64,
    /// Centre y.
    pub cy: f64,
    /// Radius.
    pub r: f64,
}

/// Where a mask came from.
#[derive(Debug, Clone, PartialEq)]
pub enum MaskOrigin {
    /// Detected from frames.
    Detected,
    /// Read from a user's PNG.
    File(PathBuf),
    /// Everything valid.
    Full,
}

/// The valid region of the frames (255 = valid, 0 = ignore).
#[derive(Debug, Clone, PartialEq)]
pub struct EndoscopeMask {
    /// The mask, at the size of the delivered frames.
    pub mask: GrayImage,
    /// The fitted image circle, when the outline is a circle.
    pub circle: Option<Circle>,
    /// Pixels removed as static overlays.
    pub overlay_pixels: usize,
    /// Frames the detection looked at.
    pub frames_used: usize,
    /// Detected, from a file, or full.
    pub origin: MaskOrigin,
}

impl EndoscopeMask {
    /// A mask that keeps every pixel.
    pub fn full(width: u32, height: u32) -> Self {
        EndoscopeMask {
            mask: GrayImage::from_pixel(width, height, image::Luma([255])),
            circle: None,
            overlay_pixels: 0,
            frames_used: 0,
            origin: MaskOrigin::Full,
        }
    }

    /// Detects the mask from a sample of frames of one size (one frame works; more frames make the
    /// border and overlays reliable).
    pub fn detect<'a>(
        frames: impl IntoIterator<Item = &'a GrayImage>,
        opts: &MaskOptions,
    ) -> Result<Self> {
        let mut acc: Option<MaskAccumulator> = None;
        for f in frames {
            acc.get_or_insert_with(|| MaskAccumulator::new(f.width(), f.height()))
                .add(f)?;
        }
        acc.ok_or_else(|| {
            VideoError::InvalidOption("mask detection needs at least one frame".into())
        })?
        .finish(opts)
    }

    /// [`Self::detect_in_source`], except that a source without a lit pixel (a black video, a
    /// scope not yet lit) has no mask: `Ok(None)`, with a warning, so that frame selection gives
    /// each of its frames a reason (underexposed) instead of the run ending here.
    pub fn detect_in_source_if_lit(
        path: &Path,
        decode: &DecodeOptions,
        opts: &MaskOptions,
        max_frames: usize,
    ) -> Result<Option<Self>> {
        match Self::detect_in_source(path, decode, opts, max_frames) {
            Ok(m) => Ok(Some(m)),
            Err(e @ VideoError::NoLitPixels { .. }) => {
                tracing::warn!(
                    "{}: {e}: no endoscope mask (a black video?)",
                    path.display()
                );
                Ok(None)
            }
            Err(e) => Err(e),
        }
    }

    /// Detects the mask from frames spread over a video or image folder, decoded with `decode` (so
    /// crop and resize match the frames the pipeline will see). For videos it first decodes only
    /// the key frames of the requested range (fast; up to `4 * max_frames` of them); when there
    /// are fewer than 8 it samples up to `max_frames` frames evenly with a full decoding pass.
    pub fn detect_in_source(
        path: &Path,
        decode: &DecodeOptions,
        opts: &MaskOptions,
        max_frames: usize,
    ) -> Result<Self> {
        let max_frames = max_frames.max(1);
        let probe_src = FrameSource::open(path, decode)?;
        let g = *probe_src.geometry();
        let total = match probe_src.kind() {
            SourceKind::Video(info) => info.expected_frames().unwrap_or(max_frames as u64),
            SourceKind::Folder { files, .. } => files.len() as u64,
        };
        let is_video = matches!(probe_src.kind(), SourceKind::Video(_));
        drop(probe_src);
        if is_video && total > max_frames as u64 {
            let keys = DecodeOptions {
                keyframes_only: true,
                step: 1,
                target_fps: None,
                rgb: false,
                ..decode.clone()
            };
            let mut acc = MaskAccumulator::new(g.width, g.height);
            for f in FrameSource::open(path, &keys)?.take(4 * max_frames) {
                match f {
                    Ok(f) => acc.add(&f.gray)?,
                    Err(VideoError::NoFrames { .. }) => break,
                    Err(e) => return Err(e),
                }
            }
            if acc.frames() >= 8.min(max_frames) {
                return acc.finish(opts);
            }
        }
        let step = (total / (decode.step.max(1) as u64 * max_frames as u64)).max(1);
        let sampled = DecodeOptions {
            step: decode
                .step
                .max(1)
                .saturating_mul(step.min(u32::MAX as u64) as u32),
            target_fps: None,
            rgb: false,
            ..decode.clone()
        };
        let mut src = FrameSource::open(path, &sampled)?;
        let mut acc = MaskAccumulator::new(g.width, g.height);
        for f in (&mut src).take(max_frames) {
            acc.add(&f?.gray)?;
        }
        acc.finish(opts)
    }

    /// Detects the mask from the first `n` frames of `src` without a second decoding pass; returns
    /// the mask and those frames, which the caller processes before continuing with `src`. Static
    /// overlays are found only when the camera moves during these frames.
    pub fn detect_from_first(
        src: &mut FrameSource,
        n: usize,
        opts: &MaskOptions,
    ) -> Result<(Self, Vec<crate::source::Frame>)> {
        let g = *src.geometry();
        let mut acc = MaskAccumulator::new(g.width, g.height);
        let mut frames = Vec::with_capacity(n);
        for f in src.by_ref().take(n.max(1)) {
            let f = f?;
            acc.add(&f.gray)?;
            frames.push(f);
        }
        if frames.is_empty() {
            return Err(VideoError::InvalidOption(
                "mask detection: the source has no frames".into(),
            ));
        }
        Ok((acc.finish(opts)?, frames))
    }

    /// Reads a user's mask PNG (non-zero = valid). It may have the source size (it is then cropped
    /// and resized like the frames, nearest neighbour) or the delivered size.
    pub fn from_png(path: &Path, geometry: &FrameGeometry) -> Result<Self> {
        if !path.exists() {
            return Err(VideoError::NotFound {
                path: path.to_path_buf(),
            });
        }
        let img = image::open(path)
            .map_err(|e| VideoError::Image {
                path: path.to_path_buf(),
                source: e,
            })?
            .to_luma8();
        let g = geometry;
        let mask = if img.dimensions() == (g.width, g.height) {
            binarise(&img)
        } else if img.dimensions() == (g.source_width, g.source_height) {
            let (sx, sy) = g.scale();
            GrayImage::from_fn(g.width, g.height, |x, y| {
                let u = ((x as f64 + 0.5) / sx + g.crop.x as f64).floor() as u32;
                let v = ((y as f64 + 0.5) / sy + g.crop.y as f64).floor() as u32;
                let p = img.get_pixel(u.min(g.source_width - 1), v.min(g.source_height - 1))[0];
                image::Luma([if p != 0 { 255 } else { 0 }])
            })
        } else {
            return Err(VideoError::size_mismatch(
                path,
                img.dimensions(),
                (g.source_width, g.source_height),
            ));
        };
        Ok(EndoscopeMask {
            mask,
            circle: None,
            overlay_pixels: 0,
            frames_used: 0,
            origin: MaskOrigin::File(path.to_path_buf()),
        })
    }

    /// Width of the mask.
    pub fn width(&self) -> u32 {
        self.mask.width()
    }

    /// Height of the mask.
    pub fn height(&self) -> u32 {
        self.mask.height()
    }

    /// Whether the pixel containing the continuous point (x, y) is valid (COLMAP keypoint
    /// convention: pixel (i, j) covers [i, i+1) x [j, j+1)); points outside the frame are not.
    pub fn contains(&self, x: f64, y: f64) -> bool {
        if !(x >= 0.0 && y >= 0.0) {
            return false;
        }
        let (i, j) = (x.floor() as u64, y.floor() as u64);
        i < self.width() as u64
            && j < self.height() as u64
            && self.mask.get_pixel(i as u32, j as u32)[0] != 0
    }

    /// Fraction of valid pixels.
    pub fn valid_fraction(&self) -> f64 {
        let n = self.mask.as_raw().iter().filter(|&&v| v != 0).count();
        n as f64 / self.mask.as_raw().len().max(1) as f64
    }

    /// Writes the mask as an 8-bit PNG (255 valid, 0 ignored).
    pub fn save_png(&self, path: &Path) -> Result<()> {
        save_gray_png(&self.mask, path)
    }
}

/// Writes an 8-bit gray PNG, creating missing parent folders.
pub fn save_gray_png(img: &GrayImage, path: &Path) -> Result<()> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| VideoError::io(dir, e))?;
    }
    img.save_with_format(path, image::ImageFormat::Png)
        .map_err(|e| VideoError::Image {
            path: path.to_path_buf(),
            source: e,
        })
}

fn binarise(img: &GrayImage) -> GrayImage {
    let data = img
        .as_raw()
        .iter()
        .map(|&v| if v != 0 { 255 } else { 0 })
        .collect();
    GrayImage::from_raw(img.width(), img.height(), data).expect("size")
}

/// Per-pixel statistics of a sample of frames, for [`EndoscopeMask`] detection.
#[derive(Debug, Clone)]
pub struct MaskAccumulator {
    width: u32,
    height: u32,
    max: Vec<u8>,
    min: Vec<u8>,
    frames: usize,
}

impl MaskAccumulator {
    /// An empty accumulator for frames of `width x height`.
    pub fn new(width: u32, height: u32) -> Self {
        let n = width as usize * height as usize;
        MaskAccumulator {
            width,
            height,
            max: vec![0; n],
            min: vec![255; n],
            frames: 0,
        }
    }

    /// Adds one frame.
    pub fn add(&mut self, gray: &GrayImage) -> Result<()> {
        if gray.dimensions() != (self.width, self.height) {
            return Err(VideoError::InvalidOption(format!(
                "mask detection: frame is {}x{}, earlier frames were {}x{}",
                gray.width(),
                gray.height(),
                self.width,
                self.height
            )));
        }
        for ((mx, mn), &v) in self
            .max
            .iter_mut()
            .zip(self.min.iter_mut())
            .zip(gray.as_raw())
        {
            *mx = (*mx).max(v);
            *mn = (*mn).min(v);
        }
        self.frames += 1;
        Ok(())
    }

    /// Frames added so far.
    pub fn frames(&self) -> usize {
        self.frames
    }

    /// Runs the detection (see the module docs).
    pub fn finish(&self, opts: &MaskOptions) -> Result<EndoscopeMask> {
        let (w, h) = (self.width as usize, self.height as usize);
        if self.frames == 0 || w == 0 || h == 0 {
            return Err(VideoError::InvalidOption(
                "mask detection needs at least one frame".into(),
            ));
        }
        let dark: Vec<bool> = self.max.iter().map(|&v| v <= opts.dark_level).collect();
        let outside = flood_from_edges(&dark, w, h);
        let candidate: Vec<bool> = outside.iter().map(|&o| !o).collect();
        let region = largest_component(&candidate, w, h);
        let region_px = region.iter().filter(|&&v| v).count();
        if region_px == 0 {
            return Err(VideoError::NoLitPixels {
                frames: self.frames,
                level: opts.dark_level,
            });
        }
        let fit = fit_border_circle(&region, w, h);
        let use_circle = match (opts.shape, fit) {
            (MaskShape::Free, _) => None,
            (MaskShape::Circle, Some((c, _))) => Some(c),
            (MaskShape::Circle, None) => {
                return Err(VideoError::InvalidOption(
                    "mask detection: no scope border visible to fit a circle to".into(),
                ))
            }
            (MaskShape::Auto, Some((c, rms))) if rms <= opts.circle_max_rms => Some(c),
            (MaskShape::Auto, _) => None,
        };
        let mut valid: Vec<bool> = match use_circle {
            Some(c) => (0..w * h)
                .map(|i| {
                    let (x, y) = ((i % w) as f64 + 0.5 - c.cx, (i / w) as f64 + 0.5 - c.cy);
                    x * x + y * y <= c.r * c.r
                })
                .collect(),
            None => region.clone(),
        };

        let mut overlay_pixels = 0;
        if opts.static_overlays && self.frames >= opts.min_frames_for_static {
            let mut ranges: Vec<u8> = (0..w * h)
                .filter(|&i| valid[i])
                .map(|i| self.max[i] - self.min[i])
                .collect();
            let mid = ranges.len() / 2;
            let median_range = if ranges.is_empty() {
                0
            } else {
                *ranges.select_nth_unstable(mid).1
            };
            // Without motion in the sample every pixel looks static: then nothing can be said.
            if median_range as u32 >= 4 * opts.static_range.max(1) as u32 {
                let is_static: Vec<bool> = (0..w * h)
                    .map(|i| valid[i] && self.max[i] - self.min[i] <= opts.static_range)
                    .collect();
                let mut overlay = vec![false; w * h];
                for comp in components(&is_static, w, h) {
                    if comp.len() >= opts.overlay_min_area {
                        for i in comp {
                            overlay[i] = true;
                        }
                    }
                }
                let mut ov = to_image(&overlay, w, h);
                for _ in 0..opts.overlay_grow {
                    ov = dilate3x3(&ov);
                }
                for (v, o) in valid.iter_mut().zip(ov.as_raw()) {
                    if *v && *o != 0 {
                        *v = false;
                        overlay_pixels += 1;
                    }
                }
            } else {
                tracing::debug!(
                    "mask detection: too little motion in {} frames to look for static overlays",
                    self.frames
                );
            }
        }
        let mut mask = to_image(&valid, w, h);
        for _ in 0..opts.margin_px {
            mask = erode3x3(&mask);
        }
        Ok(EndoscopeMask {
            mask,
            circle: use_circle,
            overlay_pixels,
            frames_used: self.frames,
            origin: MaskOrigin::Detected,
        })
    }
}

fn to_image(v: &[bool], w: usize, h: usize) -> GrayImage {
    GrayImage::from_raw(
        w as u32,
        h as u32,
        v.iter().map(|&b| if b { 255 } else { 0 }).collect(),
    )
    .expect("size")
}

/// Pixels of `set` reachable from the frame edge through `set` (4-connected).
fn flood_from_edges(set: &[bool], w: usize, h: usize) -> Vec<bool> {
    let mut seen = vec![false; w * h];
    let mut queue = VecDeque::new();
    let push = |i: usize, seen: &mut Vec<bool>, q: &mut VecDeque<usize>| {
        if set[i] && !seen[i] {
            seen[i] = true;
            q.push_back(i);
        }
    };
    for x in 0..w {
        push(x, &mut seen, &mut queue);
        push((h - 1) * w + x, &mut seen, &mut queue);
    }
    for y in 0..h {
        push(y * w, &mut seen, &mut queue);
        push(y * w + w - 1, &mut seen, &mut queue);
    }
    while let Some(i) = queue.pop_front() {
        let (x, y) = (i % w, i / w);
        if x > 0 {
            push(i - 1, &mut seen, &mut queue);
        }
        if x + 1 < w {
            push(i + 1, &mut seen, &mut queue);
        }
        if y > 0 {
            push(i - w, &mut seen, &mut queue);
        }
        if y + 1 < h {
            push(i + w, &mut seen, &mut queue);
        }
    }
    seen
}

/// 8-connected components of `set`, each as its pixel indices, in scan order of their first pixel.
fn components(set: &[bool], w: usize, h: usize) -> Vec<Vec<usize>> {
    let mut label = vec![false; w * h];
    let mut out = Vec::new();
    let mut stack = Vec::new();
    for start in 0..w * h {
        if !set[start] || label[start] {
            continue;
        }
        let mut comp = Vec::new();
        label[start] = true;
        stack.push(start);
        while let Some(i) = stack.pop() {
            comp.push(i);
            let (x, y) = ((i % w) as isize, (i / w) as isize);
            for dy in -1..=1 {
                for dx in -1..=1 {
                    let (nx, ny) = (x + dx, y + dy);
                    if nx < 0 || ny < 0 || nx >= w as isize || ny >= h as isize {
                        continue;
                    }
                    let j = ny as usize * w + nx as usize;
                    if set[j] && !label[j] {
                        label[j] = true;
                        stack.push(j);
                    }
                }
            }
        }
        out.push(comp);
    }
    out
}

fn largest_component(set: &[bool], w: usize, h: usize) -> Vec<bool> {
    let mut out = vec![false; w * h];
    if let Some(best) = components(set, w, h).into_iter().max_by_key(|c| c.len()) {
        for i in best {
            out[i] = true;
        }
    }
    out
}

/// Fits a circle to the region's border away from the frame edge; returns it and the RMS
/// distance of the border points from it. `None` with fewer than 12 border points.
fn fit_border_circle(region: &[bool], w: usize, h: usize) -> Option<(Circle, f64)> {
    let mut pts = Vec::new();
    for y in 0..h {
        for x in 0..w {
            if !region[y * w + x] {
                continue;
            }
            let (cx, cy) = (x as f64 + 0.5, y as f64 + 0.5);
            // Half-way points to outside 4-neighbours sit on the edge (unbiased for a sharp step).
            for (dx, dy) in [(-1i64, 0i64), (1, 0), (0, -1), (0, 1)] {
                let (nx, ny) = (x as i64 + dx, y as i64 + dy);
                if nx < 0 || ny < 0 || nx >= w as i64 || ny >= h as i64 {
                    continue;
                }
                if !region[ny as usize * w + nx as usize] {
                    pts.push((cx + 0.5 * dx as f64, cy + 0.5 * dy as f64));
                }
            }
        }
    }
    if pts.len() < 12 {
        return None;
    }
    // Kasa: x² + y² + D x + E y + F = 0, least squares in (D, E, F), centred for conditioning.
    let n = pts.len() as f64;
    let (mx, my) = (
        pts.iter().map(|p| p.0).sum::<f64>() / n,
        pts.iter().map(|p| p.1).sum::<f64>() / n,
    );
    let mut a = [[0f64; 3]; 3];
    let mut b = [0f64; 3];
    for &(x, y) in &pts {
        let (u, v) = (x - mx, y - my);
        let row = [u, v, 1.0];
        let rhs = -(u * u + v * v);
        for i in 0..3 {
            for j in 0..3 {
                a[i][j] += row[i] * row[j];
            }
            b[i] += row[i] * rhs;
        }
    }
    let sol = solve3(a, b)?;
    let (cu, cv) = (-sol[0] / 2.0, -sol[1] / 2.0);
    let r2 = cu * cu + cv * cv - sol[2];
    if r2.is_nan() || r2 <= 0.0 {
        return None;
    }
    let c = Circle {
        cx: cu + mx,
        cy: cv + my,
        r: r2.sqrt(),
    };
    let rms = (pts
        .iter()
        .map(|&(x, y)| {
            let d = ((x - c.cx).powi(2) + (y - c.cy).powi(2)).sqrt() - c.r;
            d * d
        })
        .sum::<f64>()
        / n)
        .sqrt();
    Some((c, rms))
}

fn solve3(a: [[f64; 3]; 3], b: [f64; 3]) -> Option<[f64; 3]> {
    let det = |m: &[[f64; 3]; 3]| {
        m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
            - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
            + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
    };
    let d = det(&a);
    if d.abs() < 1e-12 {
        return None;
    }
    let mut out = [0f64; 3];
    for (k, o) in out.iter_mut().enumerate() {
        let mut m = a;
        for i in 0..3 {
            m[i][k] = b[i];
        }
        *o = det(&m) / d;
    }
    Some(out)
}

/// Intersection over union of the valid pixels of two masks of one size.
pub fn mask_iou(a: &GrayImage, b: &GrayImage) -> f64 {
    let (mut inter, mut union) = (0u64, 0u64);
    for (&x, &y) in a.as_raw().iter().zip(b.as_raw()) {
        let (x, y) = (x != 0, y != 0);
        inter += (x && y) as u64;
        union += (x || y) as u64;
    }
    if union == 0 {
        1.0
    } else {
        inter as f64 / union as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn hash(x: u32, y: u32, s: u32) -> u8 {
        let mut v =
            x.wrapping_mul(0x9E37_79B9) ^ y.wrapping_mul(0x85EB_CA6B) ^ s.wrapping_mul(0xC2B2_AE35);
        v ^= v >> 15;
        v = v.wrapping_mul(0x2C1B_3C6D);
        v ^= v >> 12;
        (v & 0xFF) as u8
    }

    fn scene(w: u32, h: u32, seed: u32) -> GrayImage {
        GrayImage::from_fn(w, h, |x, y| {
            image::Luma([60 + hash(x / 2, y / 2, seed) / 2])
        })
    }

    fn circle_truth(w: u32, h: u32, c: Circle) -> GrayImage {
        GrayImage::from_fn(w, h, |x, y| {
            let (dx, dy) = (x as f64 + 0.5 - c.cx, y as f64 + 0.5 - c.cy);
            image::Luma([if dx * dx + dy * dy <= c.r * c.r {
                255
            } else {
                0
            }])
        })
    }

    fn framed(img: &GrayImage, truth: &GrayImage) -> GrayImage {
        GrayImage::from_fn(img.width(), img.height(), |x, y| {
            image::Luma([if truth.get_pixel(x, y)[0] != 0 {
                img.get_pixel(x, y)[0]
            } else {
                3
            }])
        })
    }

    #[test]
    fn circle_is_recovered_exactly_from_clean_frames() {
        let c = Circle {
            cx: 61.3,
            cy: 47.8,
            r: 40.6,
        };
        let truth = circle_truth(128, 96, c);
        let frames: Vec<GrayImage> = (0..3).map(|s| framed(&scene(128, 96, s), &truth)).collect();
        let opts = MaskOptions {
            margin_px: 0,
            ..Default::default()
        };
        let m = EndoscopeMask::detect(&frames, &opts).unwrap();
        let fit = m.circle.expect("a circle");
        assert!(
            (fit.cx - c.cx).abs() < 0.3 && (fit.cy - c.cy).abs() < 0.3,
            "{fit:?}"
        );
        assert!((fit.r - c.r).abs() < 0.3, "{fit:?}");
        assert!(mask_iou(&m.mask, &truth) > 0.99);
        assert_eq!(m.origin, MaskOrigin::Detected);
        // The margin erodes the border.
        let m3 = EndoscopeMask::detect(&frames, &MaskOptions::default()).unwrap();
        assert!(m3.valid_fraction() < m.valid_fraction());
        assert!(!m3.contains(c.cx + c.r - 1.0, c.cy));
        assert!(m3.contains(c.cx, c.cy));
    }

    #[test]
    fn octagon_stays_an_octagon_and_dark_lumen_stays_valid() {
        let (w, h) = (120u32, 100u32);
        // An octagon: a square with cut corners.
        let truth = GrayImage::from_fn(w, h, |x, y| {
            let (u, v) = ((x as i32 - 60).abs(), (y as i32 - 50).abs());
            image::Luma([if u <= 40 && v <= 40 && u + v <= 48 {
                255
            } else {
                0
            }])
        });
        let mut f = framed(&scene(w, h, 4), &truth);
        // A dark lumen in the middle (not connected to the border) must stay valid.
        for y in 45..55 {
            for x in 55..65 {
                f.put_pixel(x, y, image::Luma([5]));
            }
        }
        let opts = MaskOptions {
            margin_px: 0,
            ..Default::default()
        };
        let m = EndoscopeMask::detect([&f], &opts).unwrap();
        assert!(
            m.circle.is_none(),
            "an octagon is not a circle: {:?}",
            m.circle
        );
        assert_eq!(m.mask, truth);
        assert!(m.contains(60.0, 50.0));
    }

    #[test]
    fn static_overlay_is_removed_and_no_border_means_full() {
        let (w, h) = (100u32, 80u32);
        let logo = |x: u32, y: u32| (10..30).contains(&x) && (60..70).contains(&y);
        let frames: Vec<GrayImage> = (0..10)
            .map(|s| {
                let mut f = scene(w, h, s + 20);
                for (x, y, p) in f.enumerate_pixels_mut() {
                    if logo(x, y) {
                        p[0] = 230;
                    }
                }
                f
            })
            .collect();
        let opts = MaskOptions {
            margin_px: 0,
            overlay_grow: 1,
            ..Default::default()
        };
        let m = EndoscopeMask::detect(&frames, &opts).unwrap();
        assert!(m.circle.is_none());
        for (x, y, p) in m.mask.enumerate_pixels() {
            let near_logo = (9..31).contains(&x) && (59..71).contains(&y);
            assert_eq!(p[0] == 0, near_logo, "({x},{y})");
        }
        assert_eq!(m.overlay_pixels, 22 * 12);
        // Too few frames: overlays are not looked for.
        let few = EndoscopeMask::detect(&frames[..3], &opts).unwrap();
        assert_eq!(few.overlay_pixels, 0);
        assert_eq!(few.valid_fraction(), 1.0);
    }

    #[test]
    fn user_png_in_source_or_output_size() {
        let d = tempfile::tempdir().unwrap();
        let src_mask =
            GrayImage::from_fn(200, 100, |x, _| image::Luma([if x < 100 { 0 } else { 7 }]));
        let p = d.path().join("mask.png");
        src_mask.save(&p).unwrap();
        // Source size 200x100, crop the right 100x100 half... then resize to 50x50.
        let g =
            FrameGeometry::new(200, 100, Some("150:100:50:0".parse().unwrap()), Some(60)).unwrap();
        assert_eq!((g.width, g.height), (60, 40));
        let m = EndoscopeMask::from_png(&p, &g).unwrap();
        assert_eq!(m.mask.dimensions(), (60, 40));
        // Output column x maps to source column 50 + (x + 0.5) * 2.5: valid from source 100 on.
        for x in 0..60u32 {
            let src_x = 50.0 + (x as f64 + 0.5) * 2.5;
            assert_eq!(m.mask.get_pixel(x, 0)[0] != 0, src_x >= 100.0, "x={x}");
        }
        let out_mask = GrayImage::from_pixel(60, 40, image::Luma([1]));
        let p2 = d.path().join("out.png");
        out_mask.save(&p2).unwrap();
        assert_eq!(
            EndoscopeMask::from_png(&p2, &g).unwrap().valid_fraction(),
            1.0
        );
        let p3 = d.path().join("bad.png");
        GrayImage::new(7, 7).save(&p3).unwrap();
        assert!(matches!(
            EndoscopeMask::from_png(&p3, &g),
            Err(VideoError::SizeMismatch { .. })
        ));
        assert!(matches!(
            EndoscopeMask::from_png(&d.path().join("none.png"), &g),
            Err(VideoError::NotFound { .. })
        ));
        let saved = d.path().join("sub").join("m.png");
        m.save_png(&saved).unwrap();
        assert_eq!(image::open(&saved).unwrap().to_luma8(), m.mask);
    }

    #[test]
    fn all_dark_is_an_error() {
        let f = GrayImage::new(20, 20);
        assert!(EndoscopeMask::detect([&f], &MaskOptions::default()).is_err());
    }
}
