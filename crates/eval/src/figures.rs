//! PNG figures for reports, drawn with the image crate and an embedded 8x8 bitmap font (no system
//! fonts needed): line/scatter plots with axes (e.g. rotation-error CDFs), grouped bar charts (time
//! per stage) and trajectory views (top and side, ground truth vs reconstructions, equal aspect).

use std::path::Path;

use font8x8::UnicodeFonts;
use image::{Rgb, RgbImage};
use nalgebra::{Matrix3, Vector3};

pub type Color = [u8; 3];

/// A palette that stays distinguishable in print: ground truth first (black), then segments.
pub const PALETTE: [Color; 8] = [
    [20, 20, 20],
    [214, 39, 40],
    [31, 119, 180],
    [44, 160, 44],
    [255, 127, 14],
    [148, 103, 189],
    [140, 86, 75],
    [23, 190, 207],
];

const WHITE: Rgb<u8> = Rgb([255, 255, 255]);
const AXIS: Color = [60, 60, 60];
const GRID: Color = [225, 225, 225];

/// A drawing surface with pixel-level primitives.
pub struct Canvas {
    pub image: RgbImage,
}

impl Canvas {
    pub fn new(width: u32, height: u32) -> Self {
        Self {
            image: RgbImage::from_pixel(width, height, WHITE),
        }
    }

    fn put(&mut self, x: i64, y: i64, c: Color) {
        if x >= 0 && y >= 0 && (x as u32) < self.image.width() && (y as u32) < self.image.height() {
            self.image.put_pixel(x as u32, y as u32, Rgb(c));
        }
    }

    /// A line `width` pixels thick.
    pub fn line(&mut self, (x0, y0): (f64, f64), (x1, y1): (f64, f64), c: Color, width: u32) {
        if ![x0, y0, x1, y1].iter().all(|v| v.is_finite()) {
            return;
        }
        let steps = ((x1 - x0).abs().max((y1 - y0).abs()).ceil() as usize).clamp(1, 20_000);
        let r = width as i64 / 2;
        for i in 0..=steps {
            let t = i as f64 / steps as f64;
            let (x, y) = (
                (x0 + t * (x1 - x0)).round() as i64,
                (y0 + t * (y1 - y0)).round() as i64,
            );
            for dx in -r..=r {
                for dy in -r..=r {
                    self.put(x + dx, y + dy, c);
                }
            }
        }
    }

    /// A filled disc.
    pub fn dot(&mut self, (x, y): (f64, f64), radius: f64, c: Color) {
        if !(x.is_finite() && y.is_finite()) {
            return;
        }
        let r = radius.ceil() as i64;
        for dx in -r..=r {
            for dy in -r..=r {
                if ((dx * dx + dy * dy) as f64) <= radius * radius {
                    self.put(x.round() as i64 + dx, y.round() as i64 + dy, c);
                }
            }
        }
    }

    /// Text in the 8x8 font, each font pixel drawn as `scale` x `scale`.
    pub fn text(&mut self, x: i64, y: i64, s: &str, c: Color, scale: u32) {
        let scale = scale.max(1) as i64;
        for (k, ch) in s.chars().enumerate() {
            let glyph = font8x8::BASIC_FONTS
                .get(ch)
                .or_else(|| font8x8::BASIC_FONTS.get('?'))
                .unwrap_or([0; 8]);
            for (row, bits) in glyph.iter().enumerate() {
                for col in 0..8 {
                    if bits >> col & 1 == 1 {
                        for sy in 0..scale {
                            for sx in 0..scale {
                                self.put(
                                    x + (k as i64 * 8 + col) * scale + sx,
                                    y + row as i64 * scale + sy,
                                    c,
                                );
                            }
                        }
                    }
                }
            }
        }
    }

    pub fn save(&self, path: &Path) -> image::ImageResult<()> {
        self.image.save(path)
    }
}

/// Text width in pixels at `scale`.
pub fn text_width(s: &str, scale: u32) -> i64 {
    s.chars().count() as i64 * 8 * scale as i64
}

/// How a series is drawn.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Style {
    Line,
    Dots,
    /// A line through the points plus a dot on each.
    LineDots,
}

/// One named series of a plot.
#[derive(Debug, Clone)]
pub struct Series {
    pub label: String,
    pub color: Color,
    pub style: Style,
    pub points: Vec<(f64, f64)>,
}

/// A rectangular plot area mapping data to pixels.
struct Frame {
    left: f64,
    top: f64,
    width: f64,
    height: f64,
    x_range: (f64, f64),
    y_range: (f64, f64),
}

impl Frame {
    fn map(&self, (x, y): (f64, f64)) -> (f64, f64) {
        let u = self.left + (x - self.x_range.0) / (self.x_range.1 - self.x_range.0) * self.width;
        let v = self.top + self.height
            - (y - self.y_range.0) / (self.y_range.1 - self.y_range.0) * self.height;
        (u, v)
    }
}

/// "Nice" tick positions (1, 2, 5 x 10^k) covering `lo..hi`.
pub fn ticks(lo: f64, hi: f64, target: usize) -> Vec<f64> {
    if !(hi > lo) || !lo.is_finite() || !hi.is_finite() {
        return vec![lo];
    }
    let raw = (hi - lo) / target.max(1) as f64;
    let mag = 10f64.powf(raw.log10().floor());
    let step = [1.0, 2.0, 5.0, 10.0]
        .iter()
        .map(|m| m * mag)
        .find(|s| *s >= raw)
        .unwrap_or(10.0 * mag);
    let first = (lo / step).ceil() as i64;
    let last = (hi / step).floor() as i64;
    (first..=last).map(|i| i as f64 * step).collect()
}

fn format_tick(v: f64) -> String {
    if v == 0.0 {
        return "0".into();
    }
    let a = v.abs();
    if !(1e-3..1e5).contains(&a) {
        format!("{v:.0e}")
    } else if a >= 100.0 || (v.fract() == 0.0) {
        format!("{v:.0}")
    } else if a >= 1.0 {
        format!("{v:.1}")
    } else {
        let digits = (-a.log10().floor()) as usize + 1;
        format!("{v:.digits$}")
    }
}

fn bounds(series: &[Series]) -> Option<((f64, f64), (f64, f64))> {
    let pts = series
        .iter()
        .flat_map(|s| s.points.iter())
        .filter(|(x, y)| x.is_finite() && y.is_finite());
    let mut b: Option<((f64, f64), (f64, f64))> = None;
    for &(x, y) in pts {
        b = Some(match b {
            None => ((x, x), (y, y)),
            Some(((x0, x1), (y0, y1))) => ((x0.min(x), x1.max(x)), (y0.min(y), y1.max(y))),
        });
    }
    b
}

fn widen((lo, hi): (f64, f64)) -> (f64, f64) {
    if hi > lo {
        let pad = 0.04 * (hi - lo);
        (lo - pad, hi + pad)
    } else {
        (lo - 0.5, hi + 0.5)
    }
}

/// Draws axes, grid, ticks and the series into `frame`; `legend` lists the series in a corner.
fn draw_axes_and_series(
    c: &mut Canvas,
    f: &Frame,
    series: &[Series],
    xlabel: &str,
    ylabel: &str,
    legend: bool,
) {
    for t in ticks(f.x_range.0, f.x_range.1, 6) {
        let (u, _) = f.map((t, f.y_range.0));
        c.line((u, f.top), (u, f.top + f.height), GRID, 1);
        let label = format_tick(t);
        c.text(
            u as i64 - text_width(&label, 1) / 2,
            (f.top + f.height) as i64 + 6,
            &label,
            AXIS,
            1,
        );
    }
    for t in ticks(f.y_range.0, f.y_range.1, 5) {
        let (_, v) = f.map((f.x_range.0, t));
        c.line((f.left, v), (f.left + f.width, v), GRID, 1);
        let label = format_tick(t);
        c.text(
            f.left as i64 - text_width(&label, 1) - 6,
            v as i64 - 4,
            &label,
            AXIS,
            1,
        );
    }
    let (l, t, r, b) = (f.left, f.top, f.left + f.width, f.top + f.height);
    for (p, q) in [
        ((l, t), (l, b)),
        ((l, b), (r, b)),
        ((r, b), (r, t)),
        ((r, t), (l, t)),
    ] {
        c.line(p, q, AXIS, 1);
    }
    c.text(
        (l + f.width / 2.0) as i64 - text_width(xlabel, 1) / 2,
        b as i64 + 22,
        xlabel,
        AXIS,
        1,
    );
    // Vertical axis label, written horizontally above the axis (the font has no rotation).
    c.text(l as i64 - 40, t as i64 - 14, ylabel, AXIS, 1);
    for s in series {
        let mapped: Vec<(f64, f64)> = s.points.iter().map(|&p| f.map(p)).collect();
        if matches!(s.style, Style::Line | Style::LineDots) {
            for w in mapped.windows(2) {
                c.line(w[0], w[1], s.color, 2);
            }
        }
        if matches!(s.style, Style::Dots | Style::LineDots) {
            for &p in &mapped {
                c.dot(p, 2.0, s.color);
            }
        }
    }
    if legend {
        let mut y = t as i64 + 8;
        for s in series.iter().filter(|s| !s.label.is_empty()) {
            let x = r as i64 - 8 - text_width(&s.label, 1) - 24;
            c.line(
                (x as f64, y as f64 + 4.0),
                (x as f64 + 16.0, y as f64 + 4.0),
                s.color,
                3,
            );
            c.text(x + 22, y, &s.label, AXIS, 1);
            y += 14;
        }
    }
}

/// A line/scatter plot with auto-scaled axes.
pub fn plot(
    title: &str,
    xlabel: &str,
    ylabel: &str,
    series: &[Series],
    width: u32,
    height: u32,
) -> Canvas {
    let mut c = Canvas::new(width, height);
    c.text(12, 10, title, AXIS, 2);
    let ((x0, x1), (y0, y1)) = bounds(series).unwrap_or(((0.0, 1.0), (0.0, 1.0)));
    let f = Frame {
        left: 70.0,
        top: 50.0,
        width: width as f64 - 95.0,
        height: height as f64 - 95.0,
        x_range: widen((x0, x1)),
        y_range: widen((y0, y1)),
    };
    draw_axes_and_series(&mut c, &f, series, xlabel, ylabel, true);
    c
}

/// The empirical CDF of `values` (sorted, y from 1/n to 1), for [`plot`].
pub fn cdf(values: &[f64]) -> Vec<(f64, f64)> {
    let mut v: Vec<f64> = values.iter().copied().filter(|x| x.is_finite()).collect();
    v.sort_by(f64::total_cmp);
    let n = v.len() as f64;
    v.iter()
        .enumerate()
        .map(|(i, &x)| (x, (i + 1) as f64 / n))
        .collect()
}

/// Grouped bars: one group per category, one bar per series (e.g. seconds per stage, endosfm vs COLMAP).
pub fn bar_chart(
    title: &str,
    ylabel: &str,
    categories: &[String],
    series: &[(String, Color, Vec<f64>)],
    width: u32,
    height: u32,
) -> Canvas {
    let mut c = Canvas::new(width, height);
    c.text(12, 10, title, AXIS, 2);
    let max = series
        .iter()
        .flat_map(|s| s.2.iter())
        .copied()
        .filter(|v| v.is_finite())
        .fold(0.0, f64::max);
    let f = Frame {
        left: 70.0,
        top: 50.0,
        width: width as f64 - 95.0,
        height: height as f64 - 100.0,
        x_range: (0.0, categories.len().max(1) as f64),
        y_range: (0.0, if max > 0.0 { max * 1.1 } else { 1.0 }),
    };
    let legend: Vec<Series> = series
        .iter()
        .map(|(l, col, _)| Series {
            label: l.clone(),
            color: *col,
            style: Style::Line,
            points: vec![],
        })
        .collect();
    draw_axes_and_series(
        &mut c,
        &Frame {
            x_range: (0.0, 1.0),
            ..f
        },
        &legend,
        "",
        ylabel,
        true,
    );
    let n = series.len().max(1) as f64;
    for (k, cat) in categories.iter().enumerate() {
        let (u0, _) = f.map((k as f64 + 0.1, 0.0));
        let (u1, _) = f.map((k as f64 + 0.9, 0.0));
        let bw = (u1 - u0) / n;
        for (j, (_, col, values)) in series.iter().enumerate() {
            let Some(&v) = values.get(k) else { continue };
            if !v.is_finite() {
                continue;
            }
            let (_, top) = f.map((0.0, v));
            let (_, base) = f.map((0.0, 0.0));
            for x in (u0 + j as f64 * bw) as i64..(u0 + (j as f64 + 0.9) * bw) as i64 {
                c.line((x as f64, top), (x as f64, base), *col, 1);
            }
        }
        let cx = ((u0 + u1) / 2.0) as i64;
        c.text(
            cx - text_width(cat, 1) / 2,
            (f.top + f.height) as i64 + 8,
            cat,
            AXIS,
            1,
        );
    }
    c
}

/// A named 3D trajectory (camera centres in frame order) or point set for [`trajectory_views`].
#[derive(Debug, Clone)]
pub struct Trajectory3 {
    pub label: String,
    pub color: Color,
    pub points: Vec<Vector3<f64>>,
}

/// Top and side views of trajectories in a frame fitted to the first one: its principal direction
/// horizontal, the second principal direction vertical in the top view, the third in the side view.
/// Both panels use equal scales on both axes, so shapes are not distorted.
pub fn trajectory_views(
    title: &str,
    trajectories: &[Trajectory3],
    width: u32,
    height: u32,
) -> Canvas {
    let mut c = Canvas::new(width, height);
    c.text(12, 10, title, AXIS, 2);
    let reference: Vec<&Vector3<f64>> = trajectories.iter().flat_map(|t| t.points.iter()).collect();
    let n = reference.len().max(1) as f64;
    let mean = reference.iter().fold(Vector3::zeros(), |a, p| a + *p) / n;
    let mut cov = Matrix3::zeros();
    for p in trajectories
        .first()
        .map(|t| t.points.as_slice())
        .unwrap_or(&[])
    {
        let d = p - mean;
        cov += d * d.transpose();
    }
    let eig = cov.symmetric_eigen();
    let mut order = [0usize, 1, 2];
    order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
    let axes: Vec<Vector3<f64>> =
        if eig.eigenvalues.iter().all(|v| v.is_finite()) && eig.eigenvalues.max() > 0.0 {
            order
                .iter()
                .map(|&i| eig.eigenvectors.column(i).into_owned())
                .collect()
        } else {
            vec![Vector3::x(), Vector3::y(), Vector3::z()]
        };
    let panel_w = (width as f64 - 40.0) / 2.0;
    for (panel, (vertical, name)) in [(1usize, "top view"), (2usize, "side view")]
        .into_iter()
        .enumerate()
    {
        let series: Vec<Series> = trajectories
            .iter()
            .map(|t| Series {
                label: t.label.clone(),
                color: t.color,
                style: Style::Line,
                points: t
                    .points
                    .iter()
                    .map(|p| ((p - mean).dot(&axes[0]), (p - mean).dot(&axes[vertical])))
                    .collect(),
            })
            .collect();
        let ((x0, x1), (y0, y1)) = bounds(&series).unwrap_or(((0.0, 1.0), (0.0, 1.0)));
        let (pw, ph) = (panel_w - 90.0, height as f64 - 100.0);
        // Equal aspect: one data unit is the same number of pixels on both axes.
        let span = ((x1 - x0) / pw).max((y1 - y0) / ph).max(1e-12) * 1.08;
        let (cx, cy) = ((x0 + x1) / 2.0, (y0 + y1) / 2.0);
        let f = Frame {
            left: 20.0 + panel as f64 * panel_w + 70.0,
            top: 50.0,
            width: pw,
            height: ph,
            x_range: (cx - span * pw / 2.0, cx + span * pw / 2.0),
            y_range: (cy - span * ph / 2.0, cy + span * ph / 2.0),
        };
        draw_axes_and_series(
            &mut c,
            &f,
            &series,
            &format!("{name}: along the path"),
            "across",
            panel == 1,
        );
        for t in &series {
            if let Some(&p) = t.points.first() {
                c.dot(f.map(p), 4.0, t.color);
            }
        }
    }
    c
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ticks_are_nice_and_cover_the_range() {
        assert_eq!(ticks(0.0, 10.0, 5), vec![0.0, 2.0, 4.0, 6.0, 8.0, 10.0]);
        let t = ticks(0.013, 0.087, 4);
        assert!(
            t.iter().all(|v| (0.013..=0.087).contains(v)) && t.len() >= 3,
            "{t:?}"
        );
        assert_eq!(ticks(1.0, 1.0, 5), vec![1.0]);
    }

    #[test]
    fn cdf_is_monotone_and_ends_at_one() {
        let c = cdf(&[3.0, 1.0, f64::NAN, 2.0]);
        assert_eq!(c, vec![(1.0, 1.0 / 3.0), (2.0, 2.0 / 3.0), (3.0, 1.0)]);
    }

    #[test]
    fn figures_draw_their_data() {
        let s = Series {
            label: "x".into(),
            color: PALETTE[1],
            style: Style::LineDots,
            points: vec![(0.0, 0.0), (1.0, 1.0)],
        };
        let c = plot("t", "x", "y", &[s], 400, 300);
        let red = c.image.pixels().filter(|p| p.0 == PALETTE[1]).count();
        assert!(red > 100, "the series is drawn ({red} pixels)");
        let traj = Trajectory3 {
            label: "gt".into(),
            color: PALETTE[2],
            points: (0..50)
                .map(|i| Vector3::new(i as f64, (i as f64 * 0.2).sin(), 0.1 * i as f64))
                .collect(),
        };
        let v = trajectory_views("traj", &[traj], 900, 400);
        assert!(v.image.pixels().filter(|p| p.0 == PALETTE[2]).count() > 200);
        let b = bar_chart(
            "time",
            "s",
            &["extract".into(), "map".into()],
            &[("a".into(), PALETTE[3], vec![1.0, 2.0])],
            500,
            300,
        );
        assert!(b.image.pixels().filter(|p| p.0 == PALETTE[3]).count() > 500);
    }
}
