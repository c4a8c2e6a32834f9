use std::collections::VecDeque;
use std::fmt;
use std::io::Write;
use std::path::{Path, PathBuf};

use image::GrayImage;

use crate::error::{Result, VideoError};
use crate::imgproc::{erode3x3, laplacian_variance01, thumbnail01, to01, Thumbnail};
use crate::source::Frame;

/// Thresholds of the selection policy.
#[derive(Debug, Clone, PartialEq)]
pub struct SelectionOptions {
    /// Frames in the window of sharpness values, centred on the frame judged (half of them
    /// before it, half after; the frame itself counts too).
    pub blur_window: usize,
    /// A frame is blurred when its sharpness is below this fraction of the window's median.
    pub blur_ratio: f64,
    /// A frame is blurred when its sharpness is below this absolute value (0 disables).
    pub min_sharpness: f64,
    /// Under-exposed when the mean gray level of the valid region is below this.
    pub min_mean: f64,
    /// Over-exposed when the mean gray level is above this.
    pub max_mean: f64,
    /// Over-exposed when more than this fraction of valid pixels is saturated (>= 250).
    pub max_saturated_fraction: f64,
    /// Too little motion when the mean absolute difference (gray levels) of block-averaged
    /// thumbnails (blocks of longest side / 80 pixels, 2 to 8) against the last kept frame is
    /// below this (0 disables).
    pub min_motion: f64,
    /// Keep a frame anyway after this many consecutive "too little motion" drops (0 = never), so
    /// that slow stretches still get a frame now and then.
    pub max_static_run: usize,
}

impl Default for SelectionOptions {
    fn default() -> Self {
        SelectionOptions {
            blur_window: 31,
            blur_ratio: 0.5,
            min_sharpness: 0.0,
            min_mean: 20.0,
            max_mean: 235.0,
            max_saturated_fraction: 0.3,
            min_motion: 1.0,
            max_static_run: 25,
        }
    }
}

impl SelectionOptions {
    /// A policy that keeps every frame (selection off), still measuring each one.
    pub fn keep_all() -> Self {
        SelectionOptions {
            blur_ratio: 0.0,
            min_sharpness: 0.0,
            min_mean: f64::NEG_INFINITY,
            max_mean: f64::INFINITY,
            max_saturated_fraction: f64::INFINITY,
            min_motion: 0.0,
            ..Default::default()
        }
    }
}

/// Why a frame was dropped.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum DropReason {
    /// Sharpness below the adaptive or absolute threshold.
    Blurred,
    /// Too dark.
    UnderExposed,
    /// Too bright or too much saturation.
    OverExposed,
    /// Nearly identical to the last kept frame.
    TooLittleMotion,
}

impl DropReason {
    /// The word written to frames.csv.
    pub fn as_str(&self) -> &'static str {
        match self {
            DropReason::Blurred => "blurred",
            DropReason::UnderExposed => "underexposed",
            DropReason::OverExposed => "overexposed",
            DropReason::TooLittleMotion => "too_little_motion",
        }
    }
}

impl fmt::Display for DropReason {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// The decision for one frame and the measurements behind it.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameDecision {
    /// The frame's index.
    pub index: u64,
    /// The frame's time stamp in seconds.
    pub timestamp_s: f64,
    /// `None` when kept.
    pub dropped: Option<DropReason>,
    /// Variance of the Laplacian in the valid region.
    pub sharpness: f64,
    /// The blur threshold in force for this frame.
    pub sharpness_threshold: f64,
    /// Mean gray level of the valid region.
    pub mean: f64,
    /// Fraction of valid pixels at 250 or above.
    pub saturated_fraction: f64,
    /// Difference to the last kept frame (None for the first frame or when not measured).
    pub motion: Option<f64>,
}

impl FrameDecision {
    /// True when the frame is kept.
    pub fn kept(&self) -> bool {
        self.dropped.is_none()
    }
}

/// The mask in the forms the measurements use, computed once.
#[derive(Debug, Clone)]
struct MaskCache {
    width: u32,
    height: u32,
    valid01: Vec<u8>,
    eroded01: Vec<u8>,
}

/// Decides, frame by frame in decoding order, which frames to keep.
///
/// Frame selection for structure from motion: drop badly exposed frames, blurred frames
/// (variance of the Laplacian below a fraction of the median over the frames around it) and
/// frames that barely differ from the last kept one. Every frame gets a decision with its
/// reason and measurements, written to `frames.csv` so that a user can see why a stretch was
/// skipped.
///
/// The checks run in this order: exposure, blur, motion. Only the masked (valid) region of the
/// frame is measured when an endoscope mask is set.
///
/// The blur window is centred on the frame: a frame is decided once the `blur_window / 2`
/// frames after it are measured ([`FrameSelector::push`]; the last ones at
/// [`FrameSelector::finish`]). Motion blur is a dip below the frames on both sides; a slow
/// fall of the Laplacian's variance is the scene, not the lens. With a trailing window,
/// memory_2000's approach to the wall (variance 260 -> 47 in 1.5 s) lagged the median by a
/// second and dropped 14 frames that matched with 1,500-2,100 inliers each.
#[derive(Debug, Clone)]
pub struct FrameSelector {
    opts: SelectionOptions,
    mask: Option<MaskCache>,
    /// The sharpness of the last `blur_window / 2` well-exposed frames already decided.
    before: VecDeque<f64>,
    /// The frames measured and not yet decided, in order.
    pending: VecDeque<Measured>,
    last_kept: Option<Thumbnail>,
    static_run: usize,
}

/// A frame waiting for the frames after it, with the measurements taken on arrival. Only the
/// exposure checks decide on arrival, so a waiting frame with a drop reason is badly exposed:
/// decided already, and its sharpness stays out of every window (it says nothing about focus).
#[derive(Debug, Clone)]
struct Measured {
    frame: Frame,
    decision: FrameDecision,
}

impl FrameSelector {
    /// A selector without a mask (the whole frame is measured).
    pub fn new(opts: SelectionOptions) -> Self {
        FrameSelector {
            opts,
            mask: None,
            before: VecDeque::new(),
            pending: VecDeque::new(),
            last_kept: None,
            static_run: 0,
        }
    }

    /// Measures only where `mask` is non-zero (it must have the frames' size).
    pub fn with_mask(mut self, mask: GrayImage) -> Self {
        self.mask = Some(MaskCache {
            width: mask.width(),
            height: mask.height(),
            valid01: to01(&mask),
            eroded01: to01(&erode3x3(&mask)),
        });
        self
    }

    /// Frames on each side of the centred blur window.
    fn half_window(&self) -> usize {
        self.opts.blur_window / 2
    }

    /// Takes the next frame in decoding order and returns the frames decided now (those with
    /// `blur_window / 2` frames after them), in order, each with its decision.
    pub fn push(&mut self, frame: Frame) -> Vec<(Frame, FrameDecision)> {
        let measured = self.measure(frame);
        self.pending.push_back(measured);
        let mut out = Vec::new();
        while self.pending.len() > self.half_window() {
            out.push(self.decide_front());
        }
        out
    }

    /// Decides the frames still waiting (the window after them is what the stream had).
    pub fn finish(&mut self) -> Vec<(Frame, FrameDecision)> {
        let mut out = Vec::with_capacity(self.pending.len());
        while !self.pending.is_empty() {
            out.push(self.decide_front());
        }
        out
    }

    /// Decides every frame of `frames` in order (all of them: the selector is finished).
    pub fn decide_all(
        &mut self,
        frames: impl IntoIterator<Item = Frame>,
    ) -> Vec<(Frame, FrameDecision)> {
        let mut out = Vec::new();
        for f in frames {
            out.extend(self.push(f));
        }
        out.extend(self.finish());
        out
    }

    /// Exposure and sharpness, on arrival.
    fn measure(&mut self, frame: Frame) -> Measured {
        let gray = &frame.gray;
        if let Some(m) = self
            .mask
            .as_ref()
            .filter(|m| (m.width, m.height) != gray.dimensions())
        {
            // A mask of another size cannot be applied: measure the whole frame, say so once.
            tracing::warn!(
                "frame selection: the {}x{} mask does not fit {}x{} frames; measuring whole frames",
                m.width,
                m.height,
                gray.width(),
                gray.height()
            );
            self.mask = None;
        }
        let mask = self.mask.as_ref();
        let (mean, saturated_fraction) = exposure(gray, mask.map(|m| m.valid01.as_slice()));
        let sharpness = laplacian_variance01(gray, mask.map(|m| m.eroded01.as_slice()));
        let o = &self.opts;
        let dropped = if mean < o.min_mean {
            Some(DropReason::UnderExposed)
        } else if mean > o.max_mean || saturated_fraction > o.max_saturated_fraction {
            Some(DropReason::OverExposed)
        } else {
            None
        };
        let decision = FrameDecision {
            index: frame.index,
            timestamp_s: frame.timestamp_s,
            dropped,
            sharpness,
            sharpness_threshold: 0.0,
            mean,
            saturated_fraction,
            motion: None,
        };
        Measured { frame, decision }
    }

    /// Decides the first waiting frame: blur against the well-exposed frames around it, then
    /// motion against the last kept frame.
    fn decide_front(&mut self) -> (Frame, FrameDecision) {
        let Measured {
            frame,
            mut decision,
        } = self.pending.pop_front().expect("a frame waits");
        if !decision.kept() {
            return (frame, decision); // badly exposed
        }
        let h = self.half_window();
        let after = self
            .pending
            .iter()
            .filter(|m| m.decision.kept())
            .map(|m| m.decision.sharpness);
        let mut window: Vec<f64> = self.before.iter().copied().chain(after).collect();
        window.push(decision.sharpness);
        window.sort_by(f64::total_cmp);
        let median = window[window.len() / 2];
        self.before.push_back(decision.sharpness);
        while self.before.len() > h {
            self.before.pop_front();
        }
        let o = &self.opts;
        decision.sharpness_threshold = (o.blur_ratio * median).max(o.min_sharpness);
        if decision.sharpness < decision.sharpness_threshold {
            decision.dropped = Some(DropReason::Blurred);
            return (frame, decision);
        }
        // Cells of about 1/80 of the frame: coarse enough to average out noise, fine enough
        // that a pixel of motion at small sizes still shows.
        let gray = &frame.gray;
        let cell = (gray.width().max(gray.height()) as usize / 80).clamp(2, 8);
        let mask = self.mask.as_ref();
        let thumb = thumbnail01(gray, mask.map(|m| m.valid01.as_slice()), cell);
        if let Some(last) = &self.last_kept {
            decision.motion = thumb.mean_abs_diff(last);
            let forced = o.max_static_run > 0 && self.static_run >= o.max_static_run;
            if decision.motion.is_some_and(|m| m < o.min_motion) && !forced {
                self.static_run += 1;
                decision.dropped = Some(DropReason::TooLittleMotion);
                return (frame, decision);
            }
        }
        self.static_run = 0;
        self.last_kept = Some(thumb);
        (frame, decision)
    }
}

fn exposure(gray: &GrayImage, valid01: Option<&[u8]>) -> (f64, f64) {
    let g = gray.as_raw();
    let (sum, sat, n) = match valid01 {
        None => (
            g.iter().map(|&v| v as u64).sum::<u64>(),
            g.iter().filter(|&&v| v >= 250).count() as u64,
            g.len() as u64,
        ),
        Some(m) => {
            let (mut sum, mut sat, mut n) = (0u64, 0u64, 0u64);
            // Row chunks keep the u32 partial sums from overflowing while the loop vectorises.
            for (gc, mc) in g.chunks(1 << 16).zip(m.chunks(1 << 16)) {
                let (mut s, mut t, mut k) = (0u32, 0u32, 0u32);
                for (&v, &mv) in gc.iter().zip(mc) {
                    s += v as u32 * mv as u32;
                    t += (v >= 250) as u32 * mv as u32;
                    k += mv as u32;
                }
                sum += s as u64;
                sat += t as u64;
                n += k as u64;
            }
            (sum, sat, n)
        }
    };
    if n == 0 {
        return (0.0, 0.0);
    }
    (sum as f64 / n as f64, sat as f64 / n as f64)
}

/// The header line of frames.csv.
pub const FRAMES_CSV_HEADER: &str =
    "index,timestamp_s,kept,reason,sharpness,sharpness_threshold,mean,saturated_fraction,motion";

/// Writes frames.csv incrementally (one line per decision, flushed at the end).
pub struct FramesCsvWriter {
    path: PathBuf,
    out: std::io::BufWriter<std::fs::File>,
}

impl FramesCsvWriter {
    /// Creates (truncates) `path` and writes the header.
    pub fn create(path: &Path) -> Result<Self> {
        let f = std::fs::File::create(path).map_err(|e| VideoError::io(path, e))?;
        let mut w = FramesCsvWriter {
            path: path.to_path_buf(),
            out: std::io::BufWriter::new(f),
        };
        writeln!(w.out, "{FRAMES_CSV_HEADER}").map_err(|e| VideoError::io(path, e))?;
        Ok(w)
    }

    /// Appends one decision.
    pub fn write(&mut self, d: &FrameDecision) -> Result<()> {
        writeln!(self.out, "{}", csv_line(d)).map_err(|e| VideoError::io(&self.path, e))
    }

    /// Flushes the file.
    pub fn finish(mut self) -> Result<()> {
        self.out.flush().map_err(|e| VideoError::io(&self.path, e))
    }
}

/// One frames.csv line (without newline).
pub fn csv_line(d: &FrameDecision) -> String {
    format!(
        "{},{:.6},{},{},{:.3},{:.3},{:.3},{:.6},{}",
        d.index,
        d.timestamp_s,
        d.kept() as u8,
        d.dropped.map(|r| r.as_str()).unwrap_or("kept"),
        d.sharpness,
        d.sharpness_threshold,
        d.mean,
        d.saturated_fraction,
        d.motion.map(|m| format!("{m:.3}")).unwrap_or_default()
    )
}

/// Writes all decisions to `path` as frames.csv.
pub fn write_frames_csv(path: &Path, decisions: &[FrameDecision]) -> Result<()> {
    let mut w = FramesCsvWriter::create(path)?;
    for d in decisions {
        w.write(d)?;
    }
    w.finish()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn noise(w: u32, h: u32, seed: u32, amp: u32) -> GrayImage {
        GrayImage::from_fn(w, h, |x, y| {
            let v = (x.wrapping_mul(73_856_093)
                ^ y.wrapping_mul(19_349_663)
                ^ seed.wrapping_mul(83_492_791))
                % 997;
            image::Luma([(128 - amp / 2 + v % amp.max(1)) as u8])
        })
    }

    fn frame(index: u64, gray: GrayImage) -> Frame {
        Frame {
            index,
            timestamp_s: index as f64 / 25.0,
            gray,
            rgb: None,
            file_name: None,
        }
    }

    /// The decisions about `images`, in order.
    fn decide(s: &mut FrameSelector, images: Vec<GrayImage>) -> Vec<FrameDecision> {
        let frames = images
            .into_iter()
            .enumerate()
            .map(|(i, g)| frame(i as u64, g));
        let decided = s.decide_all(frames);
        for (k, (f, d)) in decided.iter().enumerate() {
            assert_eq!((f.index, d.index), (k as u64, k as u64), "decided in order");
        }
        decided.into_iter().map(|(_, d)| d).collect()
    }

    #[test]
    fn exposure_checks() {
        let mut s = FrameSelector::new(SelectionOptions::default());
        let dark = GrayImage::from_pixel(32, 32, image::Luma([10]));
        let bright = GrayImage::from_pixel(32, 32, image::Luma([240]));
        // 40% saturated pixels with a normal mean are still over-exposed.
        let sat = GrayImage::from_fn(40, 10, |x, _| image::Luma([if x < 16 { 255 } else { 60 }]));
        let d = decide(&mut s, vec![dark, bright, sat]);
        assert_eq!(d[0].dropped, Some(DropReason::UnderExposed));
        assert_eq!(d[1].dropped, Some(DropReason::OverExposed));
        assert_eq!(d[2].dropped, Some(DropReason::OverExposed));
        assert!((d[2].saturated_fraction - 0.4).abs() < 1e-12);
        // The mask decides what is measured: a dark border does not make a frame under-exposed.
        let mut framed = noise(32, 32, 1, 100);
        let mut mask = GrayImage::new(32, 32);
        for y in 8..24 {
            for x in 8..24 {
                mask.put_pixel(x, y, image::Luma([255]));
            }
        }
        for (x, y, p) in framed.enumerate_pixels_mut() {
            if mask.get_pixel(x, y)[0] == 0 {
                p[0] = 0;
            }
        }
        let mut masked = FrameSelector::new(SelectionOptions {
            min_mean: 60.0,
            ..Default::default()
        })
        .with_mask(mask);
        let d = decide(&mut masked, vec![framed]);
        assert!(d[0].kept(), "{d:?}");
    }

    #[test]
    fn blur_is_relative_to_the_frames_around_and_motion_to_the_last_kept() {
        let mut s = FrameSelector::new(SelectionOptions::default());
        // Sharp noisy frames with changing content, then lower-contrast noise (a quarter of the
        // Laplacian variance or less), then the last sharp frame again.
        let mut images: Vec<GrayImage> = (0..10).map(|i| noise(48, 48, i, 100)).collect();
        images.push(noise(48, 48, 99, 40));
        images.push(noise(48, 48, 9, 100));
        let d = decide(&mut s, images);
        assert!(d[..10].iter().all(|d| d.kept()), "{d:?}");
        assert_eq!(d[10].dropped, Some(DropReason::Blurred), "{:?}", d[10]);
        assert!(d[10].sharpness < d[10].sharpness_threshold);
        // The same image as the last kept frame: too little motion.
        assert_eq!(
            d[11].dropped,
            Some(DropReason::TooLittleMotion),
            "{:?}",
            d[11]
        );
        assert_eq!(d[11].motion, Some(0.0));
        // keep_all keeps even that.
        let mut all = FrameSelector::new(SelectionOptions::keep_all());
        let same = vec![noise(48, 48, 1, 100), noise(48, 48, 1, 100)];
        assert!(decide(&mut all, same).iter().all(|d| d.kept()));
    }

    #[test]
    fn a_slow_fall_of_sharpness_is_the_scene_and_a_dip_in_it_is_blur() {
        // Contrast falls from 100 to 30 over 20 frames and stays there (the wall approaching):
        // a trailing window's median lags, a centred one follows.
        let amp = |i: u32| if i < 20 { 100 - 7 * i / 2 } else { 30 };
        let images: Vec<GrayImage> = (0..50).map(|i| noise(48, 48, i, amp(i))).collect();
        let mut s = FrameSelector::new(SelectionOptions::default());
        let d = decide(&mut s, images.clone());
        assert!(
            d.iter().all(|d| d.kept()),
            "{:?}",
            d.iter().filter(|d| !d.kept()).collect::<Vec<_>>()
        );
        // The same fall with one frame at a third of its neighbours' contrast.
        let mut dipped = images;
        dipped[30] = noise(48, 48, 30, 10);
        let d = decide(&mut FrameSelector::new(SelectionOptions::default()), dipped);
        let dropped: Vec<u64> = d.iter().filter(|d| !d.kept()).map(|d| d.index).collect();
        assert_eq!(dropped, vec![30]);
        assert_eq!(d[30].dropped, Some(DropReason::Blurred));
    }

    #[test]
    fn static_runs_are_broken_periodically() {
        let opts = SelectionOptions {
            max_static_run: 3,
            ..Default::default()
        };
        let mut s = FrameSelector::new(opts);
        let img = noise(32, 32, 5, 100);
        let kept: Vec<bool> = decide(&mut s, vec![img; 9])
            .iter()
            .map(|d| d.kept())
            .collect();
        assert_eq!(
            kept,
            vec![true, false, false, false, true, false, false, false, true]
        );
    }

    #[test]
    fn csv_lines() {
        let d = FrameDecision {
            index: 7,
            timestamp_s: 0.28,
            dropped: Some(DropReason::Blurred),
            sharpness: 12.5,
            sharpness_threshold: 30.25,
            mean: 100.0,
            saturated_fraction: 0.01,
            motion: None,
        };
        assert_eq!(
            csv_line(&d),
            "7,0.280000,0,blurred,12.500,30.250,100.000,0.010000,"
        );
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("frames.csv");
        write_frames_csv(
            &p,
            &[
                d.clone(),
                FrameDecision {
                    dropped: None,
                    motion: Some(3.0),
                    ..d
                },
            ],
        )
        .unwrap();
        let text = std::fs::read_to_string(&p).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines.len(), 3);
        assert_eq!(lines[0], FRAMES_CSV_HEADER);
        assert_eq!(
            lines[2],
            "7,0.280000,1,kept,12.500,30.250,100.000,0.010000,3.000"
        );
    }
}
