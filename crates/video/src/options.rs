use std::str::FromStr;

use crate::error::{Result, VideoError};

/// A crop rectangle in source pixels: `w x h` starting at column `x`, row `y`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CropRect {
    /// First column kept.
    pub x: u32,
    /// First row kept.
    pub y: u32,
    /// Width kept.
    pub width: u32,
    /// Height kept.
    pub height: u32,
}

impl FromStr for CropRect {
    type Err = VideoError;

    /// Parses `W:H:X:Y` (ffmpeg's crop order) or `WxH+X+Y` (ImageMagick geometry).
    fn from_str(s: &str) -> Result<CropRect> {
        let bad = || {
            VideoError::InvalidOption(format!(
                "crop '{s}': expected W:H:X:Y or WxH+X+Y with non-negative integers"
            ))
        };
        let parts: Vec<&str> = if s.contains(':') {
            s.split(':').collect()
        } else {
            let (wh, rest) = s.split_once('+').ok_or_else(bad)?;
            let (w, h) = wh.split_once('x').ok_or_else(bad)?;
            let (x, y) = rest.split_once('+').ok_or_else(bad)?;
            vec![w, h, x, y]
        };
        if parts.len() != 4 {
            return Err(bad());
        }
        let v: Vec<u32> = parts
            .iter()
            .map(|p| p.trim().parse::<u32>().map_err(|_| bad()))
            .collect::<Result<_>>()?;
        if v[0] == 0 || v[1] == 0 {
            return Err(VideoError::InvalidOption(format!(
                "crop '{s}': empty rectangle"
            )));
        }
        Ok(CropRect {
            width: v[0],
            height: v[1],
            x: v[2],
            y: v[3],
        })
    }
}

/// Parses a time as seconds (`12.5`) or `[HH:]MM:SS[.frac]` (`1:02.5`).
pub fn parse_time(s: &str) -> Result<f64> {
    let bad =
        || VideoError::InvalidOption(format!("time '{s}': expected seconds or [HH:]MM:SS[.ms]"));
    let mut total = 0.0f64;
    let fields: Vec<&str> = s.trim().split(':').collect();
    if fields.is_empty() || fields.len() > 3 {
        return Err(bad());
    }
    for (i, f) in fields.iter().enumerate() {
        let v: f64 = f.parse().map_err(|_| bad())?;
        if !v.is_finite() || v < 0.0 || (i > 0 && v >= 60.0) {
            return Err(bad());
        }
        total = total * 60.0 + v;
    }
    Ok(total)
}

/// What to decode and how to shape the frames. `Default` decodes every frame at full size, gray only.
///
/// The frames' geometry follows from these options: crop first, then resize.
#[derive(Debug, Clone, PartialEq)]
pub struct DecodeOptions {
    /// Start time in seconds (video time line, 0 = first frame). Seeking is frame-accurate.
    pub start_s: Option<f64>,
    /// End time in seconds (exclusive): frames with a time stamp `>= end_s` are not decoded.
    pub end_s: Option<f64>,
    /// First frame index to deliver (position among all frames of the source, as
    /// [`crate::Frame::index`]); frames before it are skipped (decoded, or sought past: see
    /// [`DecodeOptions::seek`]), so indices, names, time stamps and `step` stay those of the
    /// whole source (chunks of one video share frame names).
    pub start_frame: Option<u64>,
    /// Frame index at which delivery stops (exclusive).
    pub end_frame: Option<u64>,
    /// Keep every `step`-th decoded frame (1 = all). Applied before `target_fps`.
    pub step: u32,
    /// Drop frames so that at most this many per second remain (never duplicates frames).
    pub target_fps: Option<f64>,
    /// Crop rectangle in source pixels, applied before resizing.
    pub crop: Option<CropRect>,
    /// Downscale so that the longest side is at most this many pixels (aspect ratio kept; never upscales).
    pub max_side: Option<u32>,
    /// Also deliver RGB frames (`Frame::rgb`); gray is always delivered.
    pub rgb: bool,
    /// Frames buffered between the decoding thread and the consumer.
    pub queue_len: usize,
    /// Frame rate assigned to image folders (their time stamps are `index / folder_fps`).
    pub folder_fps: f64,
    /// Decode only key frames (ffmpeg `-skip_frame nokey`): a fast sample of a long video, e.g. for
    /// mask detection. Indices are then derived from the time stamps and the frame rate; `step`
    /// counts key frames. Ignored for image folders.
    pub keyframes_only: bool,
    /// Reach [`DecodeOptions::start_frame`] by seeking (ffmpeg's `-ss`) instead of decoding from
    /// frame 0, where the stream's packets show a constant frame rate up to it: the same frames,
    /// indices and time stamps, without decoding what comes before (a chunk of a long video).
    /// Otherwise, and when the environment variable `ENDOSFM_NO_SEEK` is set, frames are decoded
    /// from 0. Ignored for image folders.
    pub seek: bool,
}

impl Default for DecodeOptions {
    fn default() -> Self {
        DecodeOptions {
            start_s: None,
            end_s: None,
            start_frame: None,
            end_frame: None,
            step: 1,
            target_fps: None,
            crop: None,
            max_side: None,
            rgb: false,
            queue_len: 8,
            folder_fps: 25.0,
            keyframes_only: false,
            seek: true,
        }
    }
}

impl DecodeOptions {
    /// Checks the options on their own (not yet against a source size).
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(VideoError::InvalidOption(m));
        if self.step == 0 {
            return bad("frame step must be at least 1".into());
        }
        for (name, v) in [("start time", self.start_s), ("end time", self.end_s)] {
            if let Some(v) = v {
                if !v.is_finite() || v < 0.0 {
                    return bad(format!(
                        "{name} {v} must be a non-negative number of seconds"
                    ));
                }
            }
        }
        if let (Some(s), Some(e)) = (self.start_s, self.end_s) {
            if e <= s {
                return bad(format!("end time {e} s is not after start time {s} s"));
            }
        }
        if let (Some(a), Some(b)) = (self.start_frame, self.end_frame) {
            if b <= a {
                return bad(format!("end frame {b} is not after start frame {a}"));
            }
        }
        if let Some(f) = self.target_fps {
            if !f.is_finite() || f <= 0.0 {
                return bad(format!("target fps {f} must be positive"));
            }
        }
        if let Some(m) = self.max_side {
            if m < 8 {
                return bad(format!(
                    "resize to {m} px: the longest side must be at least 8 px"
                ));
            }
        }
        if self.queue_len == 0 {
            return bad("queue length must be at least 1".into());
        }
        if !self.folder_fps.is_finite() || self.folder_fps <= 0.0 {
            return bad(format!("folder fps {} must be positive", self.folder_fps));
        }
        Ok(())
    }

    /// The geometry these options give for a source of `width x height` pixels.
    pub fn geometry(&self, width: u32, height: u32) -> Result<FrameGeometry> {
        FrameGeometry::new(width, height, self.crop, self.max_side)
    }
}

/// How delivered frames relate to source frames: crop first (source pixels), then resize.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FrameGeometry {
    /// Source (stored, un-rotated) width.
    pub source_width: u32,
    /// Source height.
    pub source_height: u32,
    /// The crop in source pixels (the whole frame when no crop was asked for).
    pub crop: CropRect,
    /// Width of the delivered frames.
    pub width: u32,
    /// Height of the delivered frames.
    pub height: u32,
}

impl FrameGeometry {
    /// Crop (if any) must lie inside the source; the resize keeps the aspect ratio (rounded).
    pub fn new(
        source_width: u32,
        source_height: u32,
        crop: Option<CropRect>,
        max_side: Option<u32>,
    ) -> Result<FrameGeometry> {
        if source_width == 0 || source_height == 0 {
            return Err(VideoError::InvalidOption(format!(
                "source size {source_width}x{source_height} is empty"
            )));
        }
        let crop = crop.unwrap_or(CropRect {
            x: 0,
            y: 0,
            width: source_width,
            height: source_height,
        });
        if crop.x as u64 + crop.width as u64 > source_width as u64
            || crop.y as u64 + crop.height as u64 > source_height as u64
        {
            return Err(VideoError::InvalidOption(format!(
                "crop {}x{}+{}+{} lies outside the {source_width}x{source_height} frame",
                crop.width, crop.height, crop.x, crop.y
            )));
        }
        let (mut width, mut height) = (crop.width, crop.height);
        if let Some(m) = max_side {
            let longest = width.max(height);
            if longest > m {
                let s = m as f64 / longest as f64;
                // The longest side gets exactly `m`; the other is rounded, at least 1.
                if width >= height {
                    height = ((height as f64 * s).round() as u32).max(1);
                    width = m;
                } else {
                    width = ((width as f64 * s).round() as u32).max(1);
                    height = m;
                }
            }
        }
        Ok(FrameGeometry {
            source_width,
            source_height,
            crop,
            width,
            height,
        })
    }

    /// True when frames are delivered as stored (no crop, no resize).
    pub fn is_identity(&self) -> bool {
        self.crop.x == 0
            && self.crop.y == 0
            && self.crop.width == self.source_width
            && self.crop.height == self.source_height
            && self.width == self.crop.width
            && self.height == self.crop.height
    }

    /// Horizontal and vertical scale from cropped source pixels to delivered pixels.
    pub fn scale(&self) -> (f64, f64) {
        (
            self.width as f64 / self.crop.width as f64,
            self.height as f64 / self.crop.height as f64,
        )
    }

    /// True when frames are resized.
    pub fn is_resized(&self) -> bool {
        self.width != self.crop.width || self.height != self.crop.height
    }

    /// A source pixel coordinate (continuous, top-left corner of the image at 0,0) in delivered pixels.
    pub fn source_to_output(&self, x: f64, y: f64) -> (f64, f64) {
        let (sx, sy) = self.scale();
        ((x - self.crop.x as f64) * sx, (y - self.crop.y as f64) * sy)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crop_parses_both_syntaxes_and_rejects_garbage() {
        let a: CropRect = "320:240:10:20".parse().unwrap();
        let b: CropRect = "320x240+10+20".parse().unwrap();
        assert_eq!(a, b);
        assert_eq!((a.width, a.height, a.x, a.y), (320, 240, 10, 20));
        for bad in [
            "",
            "320:240:10",
            "0:240:1:1",
            "a:b:c:d",
            "320x240+10",
            "-1:2:3:4",
        ] {
            assert!(bad.parse::<CropRect>().is_err(), "{bad}");
        }
    }

    #[test]
    fn times_parse() {
        assert_eq!(parse_time("12.5").unwrap(), 12.5);
        assert_eq!(parse_time("1:02.5").unwrap(), 62.5);
        assert_eq!(parse_time("01:00:01").unwrap(), 3601.0);
        assert!(parse_time("1:60").is_err());
        assert!(parse_time("-3").is_err());
        assert!(parse_time("x").is_err());
    }

    #[test]
    fn geometry_crop_then_resize() {
        let g = FrameGeometry::new(
            1350,
            1080,
            Some("1000:800:100:50".parse().unwrap()),
            Some(640),
        )
        .unwrap();
        assert_eq!((g.width, g.height), (640, 512));
        assert_eq!(g.scale(), (0.64, 0.64));
        assert_eq!(g.source_to_output(100.0, 50.0), (0.0, 0.0));
        assert_eq!(g.source_to_output(1100.0, 850.0), (640.0, 512.0));
        // Portrait keeps the height as the longest side; no upscaling.
        let p = FrameGeometry::new(480, 1000, None, Some(500)).unwrap();
        assert_eq!((p.width, p.height), (240, 500));
        let n = FrameGeometry::new(320, 240, None, Some(640)).unwrap();
        assert!(n.is_identity());
        assert!(FrameGeometry::new(320, 240, Some("300:200:30:0".parse().unwrap()), None).is_err());
    }

    #[test]
    fn options_validate() {
        assert!(DecodeOptions::default().validate().is_ok());
        let o = DecodeOptions {
            step: 0,
            ..Default::default()
        };
        assert!(o.validate().is_err());
        let o = DecodeOptions {
            start_s: Some(3.0),
            end_s: Some(2.0),
            ..Default::default()
        };
        assert!(o.validate().is_err());
        let o = DecodeOptions {
            target_fps: Some(0.0),
            ..Default::default()
        };
        assert!(o.validate().is_err());
    }
}
