//! Running the network on an upsampled frame.
//!
//! Learned detectors localise keypoints to about a pixel of their input, and that error is not
//! scale-covariant: between two frames of a forward-moving scope the matched keypoints follow the
//! change of scale only partly (docs/BENCHMARKS.md, "The hard scene"), which a rigid reconstruction
//! turns into scale drift. Running the network on a frame upsampled by an integer factor `s`
//! shrinks that error by `s` in frame pixels — as COLMAP's SIFT does by starting at octave -1. The
//! keypoints come back in the frame's own pixels, so databases, cameras and masks stay as they are.

use super::{Extractor, FeatureError, Features, GrayFrame, MaskOptions, Postprocessor, RawOutputs};

/// Wraps an extractor so that it sees every frame (and mask) upsampled by `factor`.
pub struct Upscaled {
    inner: Box<dyn Extractor>,
    factor: usize,
}

impl Upscaled {
    /// `factor` must be in 1..=4 (1 is the inner extractor unchanged).
    pub fn new(inner: Box<dyn Extractor>, factor: usize) -> Result<Self, FeatureError> {
        if !(1..=4).contains(&factor) {
            return Err(FeatureError::Config(format!(
                "upscale factor {factor} is not in 1..=4"
            )));
        }
        Ok(Self { inner, factor })
    }
}

/// Position in the frame (pixel-index coordinates, pixel centres at integers) of the centre of
/// pixel `i` of the frame upsampled by `s`.
fn source_coordinate(i: usize, s: usize) -> f32 {
    (i as f32 + 0.5) / s as f32 - 0.5
}

/// Bilinear upsampling by `s` (pixel centres aligned as above, borders clamped).
pub fn upsample_gray(data: &[u8], width: usize, height: usize, s: usize) -> Vec<u8> {
    let (w2, h2) = (width * s, height * s);
    let taps = |i: usize, n: usize| {
        let x = source_coordinate(i, s).clamp(0.0, (n - 1) as f32);
        let x0 = x.floor() as usize;
        let x1 = (x0 + 1).min(n - 1);
        (x0, x1, x - x0 as f32)
    };
    let cols: Vec<(usize, usize, f32)> = (0..w2).map(|x| taps(x, width)).collect();
    let mut out = vec![0u8; w2 * h2];
    for (y2, row) in out.chunks_exact_mut(w2).enumerate() {
        let (y0, y1, fy) = taps(y2, height);
        let (r0, r1) = (&data[y0 * width..][..width], &data[y1 * width..][..width]);
        for (o, &(x0, x1, fx)) in row.iter_mut().zip(&cols) {
            let top = r0[x0] as f32 * (1.0 - fx) + r0[x1] as f32 * fx;
            let bottom = r1[x0] as f32 * (1.0 - fx) + r1[x1] as f32 * fx;
            *o = (top * (1.0 - fy) + bottom * fy).round().clamp(0.0, 255.0) as u8;
        }
    }
    out
}

/// Nearest-neighbour upsampling by `s` (for masks).
pub fn upsample_mask(data: &[u8], width: usize, height: usize, s: usize) -> Vec<u8> {
    let mut out = Vec::with_capacity(width * height * s * s);
    for y in 0..height * s {
        let row = &data[(y / s) * width..][..width];
        for x in 0..width * s {
            out.push(row[x / s]);
        }
    }
    out
}

impl Extractor for Upscaled {
    fn name(&self) -> &str {
        self.inner.name()
    }
    fn descriptor_dim(&self) -> usize {
        self.inner.descriptor_dim()
    }
    fn colmap_descriptor_type(&self) -> i64 {
        self.inner.colmap_descriptor_type()
    }
    fn run_network(&mut self, frame: &GrayFrame<'_>) -> Result<RawOutputs, FeatureError> {
        if self.factor == 1 {
            return self.inner.run_network(frame);
        }
        let s = self.factor;
        let up = upsample_gray(frame.data, frame.width, frame.height, s);
        self.inner
            .run_network(&GrayFrame::new(frame.width * s, frame.height * s, &up)?)
    }
    fn postprocessor(&self) -> Postprocessor {
        let inner = self.inner.postprocessor();
        let s = self.factor;
        if s == 1 {
            return inner;
        }
        Box::new(move |raw, frame, mask| -> Features {
            let (w, h) = (frame.width * s, frame.height * s);
            let up = upsample_gray(frame.data, frame.width, frame.height, s);
            let valid = mask
                .valid
                .map(|m| upsample_mask(m, frame.width, frame.height, s));
            let up_frame = GrayFrame {
                width: w,
                height: h,
                data: &up,
            };
            let up_mask = MaskOptions {
                valid: valid.as_deref(),
                max_gray: mask.max_gray,
            };
            let mut features = inner(raw, &up_frame, &up_mask);
            for k in &mut features.keypoints {
                k.x = (k.x + 0.5) / s as f32 - 0.5;
                k.y = (k.y + 0.5) / s as f32 - 0.5;
            }
            features
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn upsampling_keeps_pixel_centres() {
        // A horizontal ramp: value = 10 x. Upsampled by 2, pixel X's centre is at x = (X + 0.5)/2
        // - 0.5, so the inner pixels take the interpolated values and the borders clamp.
        let (w, h) = (4, 2);
        let data: Vec<u8> = (0..h)
            .flat_map(|_| (0..w).map(|x| (10 * x) as u8))
            .collect();
        let up = upsample_gray(&data, w, h, 2);
        assert_eq!(up.len(), 8 * 4);
        let row: Vec<u8> = up[..8].to_vec();
        // x = -0.25 (clamped to 0), 0.25, 0.75, 1.25, 1.75, 2.25, 2.75, 3.25 (clamped to 3)
        assert_eq!(row, vec![0, 3, 8, 13, 18, 23, 28, 30]);
        assert!(up.chunks(8).all(|r| r == row.as_slice()));
        // The keypoint map back is the inverse of the centre mapping.
        for s in 1..=4 {
            for i in 0..12 {
                let x = source_coordinate(i, s);
                assert!((((x + 0.5) * s as f32 - 0.5) - i as f32).abs() < 1e-5);
            }
        }
    }

    #[test]
    fn masks_upsample_by_nearest_neighbour() {
        let m = vec![0u8, 255, 255, 0];
        assert_eq!(
            upsample_mask(&m, 2, 2, 2),
            vec![0, 0, 255, 255, 0, 0, 255, 255, 255, 255, 0, 0, 255, 255, 0, 0]
        );
    }
}
