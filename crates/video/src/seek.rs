//! Seeking to a start frame instead of decoding a video from frame 0 (chunked runs).
//!
//! A frame's index is its position among all decoded frames of the source, so decoding from
//! frame 0 defines it. A seeking decoder (ffmpeg's input-side `-ss` with `-copyts`) starts at
//! the key frame before the seek time and reports raw time stamps; it gives the same frames
//! with the same indices when the stream's frames sit on a constant-rate grid up to the start
//! frame. That is checked, not assumed:
//!
//! - before decoding, on the demuxed packets up to the start frame (ffprobe, no decoding): every
//!   presentation time stamp in sorted order lies within 0.1 frame of `first + i / fps`, none
//!   is missing or flagged for discarding. A stream that fails this (variable rate, gaps,
//!   missing facts) is decoded from 0, with a log line saying why;
//! - while decoding, the decoder's first frame and every frame up to the start frame must carry
//!   the time stamps the packets promised, else the decoder is restarted from 0 (nothing has
//!   been delivered by then).
//!
//! The seek lands `margin` frames (at least a second) before the start frame: the frames in
//! between are decoded and dropped, which keeps open-GOP leading pictures (B-frames that
//! reference the GOP before the seek's key frame) out of the delivered range. When the check
//! fails (the decoder drops the leading pictures of an open-GOP key frame the seek landed on,
//! or a transport stream's coarse seek lands after the target), the seek is retried 16 frames
//! (more than B-frames reorder), 3 s and 10 s earlier before falling back to frame 0.

use std::process::{Command, Stdio};

use crate::options::DecodeOptions;
use crate::probe::VideoInfo;
use crate::tools::FfmpegTools;

/// Setting this environment variable (to anything) disables seeking: every start frame is
/// reached by decoding from frame 0, the reference behaviour.
pub const NO_SEEK_ENV: &str = "ENDOSFM_NO_SEEK";

/// How a seeking decode starts and what it must find.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) struct SeekPlan {
    /// Index of the first frame the seeking decoder passes on (`start_frame - margin`).
    pub first_index: u64,
    /// Raw presentation time stamps (stream time base) of frames `first_index..=start_frame`,
    /// as the demuxer reported them; the decoder must report the same.
    pub expected_pts: Vec<i64>,
    /// ffmpeg's `-ss`: microseconds after the container start, half a frame before
    /// `first_index`, so that ffmpeg's frame-exact trim starts the chain there.
    pub ss_us: i64,
    /// What ffmpeg subtracts from raw time stamps when it decodes from the start (the container
    /// start time in the stream time base): subtracting it gives the same time stamps.
    pub pts_offset: i64,
    /// The stream time base the time stamps are in.
    pub time_base: (i64, i64),
    /// The container start time in microseconds.
    pub format_start_us: i64,
}

impl SeekPlan {
    /// The same plan starting at frame `index` (after `first_index`, at most the start frame):
    /// for a seek that landed on a key frame after its target, which seeking just before that
    /// frame reaches.
    pub fn starting_at(&self, index: u64) -> Option<SeekPlan> {
        let j = index.checked_sub(self.first_index)? as usize;
        if j == 0 || j >= self.expected_pts.len() {
            return None;
        }
        let ss_us = seek_time(
            self.expected_pts[j - 1],
            self.expected_pts[j],
            self.time_base,
            self.format_start_us,
        )
        .ok()?;
        Some(SeekPlan {
            first_index: index,
            expected_pts: self.expected_pts[j..].to_vec(),
            ss_us,
            ..self.clone()
        })
    }

    /// `-ss` as ffmpeg parses it (exact microseconds).
    pub fn ss_arg(&self) -> String {
        format!("{}.{:06}", self.ss_us / 1_000_000, self.ss_us % 1_000_000)
    }
}

/// `a * b / c` rounded to the nearest integer, halves away from zero (`av_rescale` with
/// `AV_ROUND_NEAR_INF`, as ffmpeg converts its time offsets). `c > 0`.
pub(crate) fn rescale_near_inf(a: i64, b: i64, c: i64) -> i64 {
    let (a, b, c) = (a as i128, b as i128, c as i128);
    let p = a * b;
    let r = (p.abs() + c / 2) / c;
    (if p < 0 { -r } else { r }) as i64
}

/// Frames decoded and dropped before the start frame: a second's worth, at least 16.
fn margin_frames(fps: (i64, i64)) -> u64 {
    let per_second = (fps.0 as u64).div_ceil(fps.1 as u64);
    per_second.max(16)
}

/// Whether a decode with `opts` should try to seek, and if so the plans to try in order (the
/// same start, seeking further back each time). Empty: no start frame worth seeking to (decode
/// from 0 as always); `Err(why)`: seeking would help but is not safe for this stream (the
/// caller logs `why` and decodes from 0).
pub(crate) fn plan_seek(
    tools: &FfmpegTools,
    info: &VideoInfo,
    opts: &DecodeOptions,
) -> Result<Vec<SeekPlan>, String> {
    let Some(start) = opts.start_frame else {
        return Ok(Vec::new());
    };
    if !opts.seek
        || opts.keyframes_only
        || opts.start_s.is_some()
        || std::env::var_os(NO_SEEK_ENV).is_some()
    {
        return Ok(Vec::new());
    }
    let Some(fps) = info.fps_ratio else {
        return Err("the stream has no frame rate".into());
    };
    let margin = margin_frames(fps);
    if start <= margin {
        return Ok(Vec::new());
    }
    let Some(format_start_us) = info.format_start_us else {
        return Err("the container has no start time".into());
    };
    // Packets in decoding order; B-frames reorder at most 16 deep, so the first `start + 64`
    // packets hold every presentation time up to the start frame.
    let packets = read_packet_pts(tools, info, start + 64)?;
    let plan = |m| plan_from_packets(&packets, start, m, fps, info.time_base, format_start_us);
    let mut plans = vec![plan(margin)?];
    let second = (fps.0 as u64).div_ceil(fps.1 as u64);
    for m in [margin + 16, margin + 3 * second, margin + 10 * second] {
        if m < start {
            if let Ok(p) = plan(m) {
                plans.push(p);
            }
        }
    }
    Ok(plans)
}

/// The plan from the demuxed packets (`(pts, discard flag)` in decoding order): checks the
/// constant-rate grid up to `start` and places the seek.
pub(crate) fn plan_from_packets(
    packets: &[(Option<i64>, bool)],
    start: u64,
    margin: u64,
    fps: (i64, i64),
    time_base: (i64, i64),
    format_start_us: i64,
) -> Result<SeekPlan, String> {
    let mut pts = Vec::with_capacity(packets.len());
    for (i, &(p, discard)) in packets.iter().enumerate() {
        if discard {
            return Err(format!("packet {i} is marked for discarding (edit list)"));
        }
        pts.push(p.ok_or_else(|| format!("packet {i} has no time stamp"))?);
    }
    pts.sort_unstable();
    let start_us = start as usize;
    if pts.len() <= start_us {
        return Err(format!(
            "the stream has {} frames, not more than the start frame {start}",
            pts.len()
        ));
    }
    let (tb_n, tb_d) = (time_base.0 as i128, time_base.1 as i128);
    let (f_n, f_d) = (fps.0 as i128, fps.1 as i128);
    // Frame i at (pts - first) * tb * fps = i within 0.1 frame, in exact integer arithmetic:
    // |(pts - first) * tb_n * f_n - i * tb_d * f_d| * 10 < tb_d * f_d.
    let unit = tb_d * f_d;
    for (i, &p) in pts[..=start_us].iter().enumerate() {
        let dev = (p - pts[0]) as i128 * tb_n * f_n - i as i128 * unit;
        if dev.abs() * 10 >= unit {
            let at = (p - pts[0]) as f64 * time_base.0 as f64 / time_base.1 as f64;
            return Err(format!(
                "not a constant frame rate: frame {i} is at {at:.6} s, off the {:.6} fps grid",
                fps.0 as f64 / fps.1 as f64
            ));
        }
    }
    let first = (start - margin) as usize;
    Ok(SeekPlan {
        first_index: first as u64,
        expected_pts: pts[first..=start_us].to_vec(),
        ss_us: seek_time(pts[first - 1], pts[first], time_base, format_start_us)?,
        pts_offset: rescale_near_inf(format_start_us, time_base.1, time_base.0 * 1_000_000),
        time_base,
        format_start_us,
    })
}

/// `-ss` (microseconds after the container start) half-way between the frames at raw time
/// stamps `prev` and `at`, so that ffmpeg's trim keeps `at` and drops `prev`.
fn seek_time(
    prev: i64,
    at: i64,
    time_base: (i64, i64),
    format_start_us: i64,
) -> Result<i64, String> {
    let mid_us = rescale_near_inf(prev + at, time_base.0 * 1_000_000, 2 * time_base.1);
    let ss_us = mid_us - format_start_us;
    let trim_pts = rescale_near_inf(mid_us, time_base.1, time_base.0 * 1_000_000);
    if ss_us <= 0 || trim_pts <= prev || trim_pts > at {
        return Err("frames are too close for a microsecond seek time".into());
    }
    Ok(ss_us)
}

/// The first `count` video packets' presentation time stamps and discard flags (ffprobe reads
/// and demuxes them; nothing is decoded).
fn read_packet_pts(
    tools: &FfmpegTools,
    info: &VideoInfo,
    count: u64,
) -> Result<Vec<(Option<i64>, bool)>, String> {
    let out = Command::new(&tools.ffprobe)
        // `V`: the stream ffmpeg decodes (`-map 0:V:0`), never an attached cover picture.
        .args(["-v", "error", "-select_streams", "V:0"])
        .args(["-show_entries", "packet=pts,flags", "-of", "compact=p=0"])
        .arg("-read_intervals")
        .arg(format!("%+#{count}"))
        .arg(&info.path)
        .stdin(Stdio::null())
        .stderr(Stdio::null())
        .output()
        .map_err(|e| format!("ffprobe did not run ({e})"))?;
    if !out.status.success() {
        return Err(format!("ffprobe failed to list packets ({})", out.status));
    }
    parse_packets(&String::from_utf8_lossy(&out.stdout))
}

/// Parses `pts=512|flags=K_` lines (`pts=N/A` for a packet without time stamp).
fn parse_packets(text: &str) -> Result<Vec<(Option<i64>, bool)>, String> {
    let mut packets = Vec::new();
    for line in text.lines().filter(|l| !l.trim().is_empty()) {
        let (mut pts, mut flags) = (None, None);
        for field in line.trim().split('|') {
            match field.split_once('=') {
                Some(("pts", v)) => pts = Some(v.parse::<i64>().ok()),
                Some(("flags", v)) => flags = Some(v.contains('D')),
                _ => {}
            }
        }
        match (pts, flags) {
            (Some(p), Some(d)) => packets.push((p, d)),
            _ => return Err(format!("unexpected ffprobe packet line '{line}'")),
        }
    }
    Ok(packets)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grid(n: usize, step: i64, first: i64) -> Vec<(Option<i64>, bool)> {
        // Decoding order of an I P B B pattern: each pair of frames swapped after the first.
        let mut p: Vec<i64> = (0..n as i64).map(|i| first + i * step).collect();
        for c in p[1..].chunks_mut(2) {
            c.reverse();
        }
        p.into_iter().map(|x| (Some(x), false)).collect()
    }

    #[test]
    fn rescale_rounds_halves_away_from_zero() {
        assert_eq!(rescale_near_inf(1_466_667, 90_000, 1_000_000), 132_000);
        assert_eq!(rescale_near_inf(5, 1, 2), 3);
        assert_eq!(rescale_near_inf(-5, 1, 2), -3);
        assert_eq!(rescale_near_inf(4, 1, 3), 1);
    }

    #[test]
    fn plan_places_the_seek_half_a_frame_before_the_margin() {
        // 30 fps in 1/15360: 512 ticks per frame; container start 0.
        let pk = grid(200, 512, 0);
        let p = plan_from_packets(&pk, 100, 30, (30, 1), (1, 15360), 0).unwrap();
        assert_eq!(p.first_index, 70);
        assert_eq!(p.expected_pts.len(), 31);
        assert_eq!(p.expected_pts[0], 70 * 512);
        assert_eq!(*p.expected_pts.last().unwrap(), 100 * 512);
        // 69.5 frames = 2.316667 s.
        assert_eq!(p.ss_us, 2_316_667);
        assert_eq!(p.ss_arg(), "2.316667");
        assert_eq!(p.pts_offset, 0);
        // A transport stream starting at 1.466667 s (90 kHz).
        let pk = grid(200, 3000, 132_000);
        let p = plan_from_packets(&pk, 100, 30, (30, 1), (1, 90000), 1_466_667).unwrap();
        assert_eq!(p.pts_offset, 132_000);
        assert_eq!(p.expected_pts[0], 132_000 + 70 * 3000);
        assert_eq!(p.ss_us, 2_316_667 - 1);
        // Landed on frame 90 (a key frame after the target): half a frame before it.
        let q = p.starting_at(90).unwrap();
        assert_eq!(q.first_index, 90);
        assert_eq!(q.expected_pts[0], 132_000 + 90 * 3000);
        assert_eq!(q.expected_pts.len(), 11);
        assert_eq!(q.ss_us, 2_983_333);
        assert_eq!(p.starting_at(70), None);
        assert_eq!(p.starting_at(101), None);
    }

    #[test]
    fn plan_refuses_what_is_not_a_safe_constant_rate() {
        let ok = grid(200, 33, 0);
        // Millisecond time stamps of 30 fps round by up to half a tick: still the grid.
        let ms: Vec<_> = (0..200)
            .map(|i| (Some((i as f64 * 1000.0 / 30.0).round() as i64), false))
            .collect();
        assert!(plan_from_packets(&ms, 100, 30, (30, 1), (1, 1000), 0).is_ok());
        assert!(plan_from_packets(&ok, 100, 30, (1000, 33), (1, 1000), 0).is_ok());
        // A gap of one frame before the start.
        let mut gap = grid(200, 512, 0);
        for p in gap.iter_mut().skip(50) {
            p.0 = p.0.map(|x| x + 512);
        }
        assert!(plan_from_packets(&gap, 100, 30, (30, 1), (1, 15360), 0)
            .unwrap_err()
            .contains("constant frame rate"));
        // The gap after the start frame does not matter.
        let mut late = grid(200, 512, 0);
        for p in late.iter_mut().skip(150) {
            p.0 = p.0.map(|x| x + 5000);
        }
        assert!(plan_from_packets(&late, 100, 30, (30, 1), (1, 15360), 0).is_ok());
        let mut nopts = grid(200, 512, 0);
        nopts[10].0 = None;
        assert!(plan_from_packets(&nopts, 100, 30, (30, 1), (1, 15360), 0).is_err());
        let mut discard = grid(200, 512, 0);
        discard[0].1 = true;
        assert!(plan_from_packets(&discard, 100, 30, (30, 1), (1, 15360), 0).is_err());
        let short = grid(100, 512, 0);
        assert!(plan_from_packets(&short, 100, 30, (30, 1), (1, 15360), 0).is_err());
    }

    #[test]
    fn packet_lines_parse() {
        assert_eq!(
            parse_packets("pts=0|flags=K_\npts=N/A|flags=__\npts=-1024|flags=_D\n").unwrap(),
            vec![(Some(0), false), (None, false), (Some(-1024), true)]
        );
        assert!(parse_packets("garbage\n").is_err());
    }

    #[test]
    fn margin_is_a_second_or_16_frames() {
        assert_eq!(margin_frames((30000, 1001)), 30);
        assert_eq!(margin_frames((25, 1)), 25);
        assert_eq!(margin_frames((5, 1)), 16);
    }
}
