//! PNG figures for reports and for the run page, drawn with `plotters` (bitmap backend) in DejaVu
//! Sans, embedded (crates/eval/fonts: its licence and origin beside it; no system font needed):
//! line/scatter plots with axes (rotation-error CDFs, error per frame), grouped bar charts (time
//! per stage) and trajectory views (top and side, ground truth vs reconstructions, equal aspect).

use std::path::Path;
use std::sync::Once;

use image::RgbImage;
use nalgebra::{Matrix3, Vector3};
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};
use plotters::style::Color as _;

/// An sRGB colour.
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

const AXIS: RGBColor = RGBColor(60, 60, 60);
const GRID: RGBColor = RGBColor(232, 232, 232);
const FONT: &str = "sans-serif";
/// DejaVu Sans 2.37 (Bitstream Vera licence): crates/eval/fonts/{LICENSE,ORIGIN}.
static FONT_BYTES: &[u8] = include_bytes!("../fonts/DejaVuSans.ttf");

fn register_font() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        for style in [FontStyle::Normal, FontStyle::Bold] {
            // The embedded font parses (tested); registering cannot fail otherwise.
            plotters::style::register_font(FONT, style, FONT_BYTES)
                .unwrap_or_else(|_| panic!("the embedded DejaVu Sans does not parse"));
        }
    });
}

fn rgb(c: Color) -> RGBColor {
    RGBColor(c[0], c[1], c[2])
}

/// A drawn figure.
pub struct Canvas {
    /// The figure's pixels.
    pub image: RgbImage,
}

impl Canvas {
    /// Writes the figure as an image file (format from the extension).
    pub fn save(&self, path: &Path) -> image::ImageResult<()> {
        self.image.save(path)
    }

    /// The figure as PNG bytes (for the run page).
    pub fn png(&self) -> Vec<u8> {
        let mut out = std::io::Cursor::new(Vec::new());
        self.image
            .write_to(&mut out, image::ImageFormat::Png)
            .expect("PNG encoding into memory");
        out.into_inner()
    }
}

type DrawResult = Result<(), Box<dyn std::error::Error>>;

/// Draws with `f` on a white `width` x `height` bitmap. Drawing into memory with the embedded
/// font fails only on a bug, which is reported as a panic naming the figure.
fn draw(
    width: u32,
    height: u32,
    what: &str,
    f: impl FnOnce(&DrawingArea<BitMapBackend<'_>, Shift>) -> DrawResult,
) -> Canvas {
    register_font();
    let (width, height) = (width.max(64), height.max(64));
    let mut buf = vec![255u8; width as usize * height as usize * 3];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (width, height)).into_drawing_area();
        f(&root)
            .and_then(|()| root.present().map_err(Into::into))
            .unwrap_or_else(|e| panic!("drawing the figure '{what}': {e}"));
    }
    Canvas {
        image: RgbImage::from_raw(width, height, buf).expect("buffer of the figure's size"),
    }
}

/// How a series is drawn.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Style {
    /// A line through the points.
    Line,
    /// A dot on each point.
    Dots,
    /// A line through the points plus a dot on each.
    LineDots,
}

/// One named series of a plot.
#[derive(Debug, Clone)]
pub struct Series {
    /// The legend's name.
    pub label: String,
    /// Its colour.
    pub color: Color,
    /// How it is drawn.
    pub style: Style,
    /// (x, y) in data units.
    pub points: Vec<(f64, f64)>,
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

/// Runs of consecutive finite points (a non-finite point breaks a line).
fn finite_runs(points: &[(f64, f64)]) -> Vec<Vec<(f64, f64)>> {
    let mut runs = vec![Vec::new()];
    for &(x, y) in points {
        if x.is_finite() && y.is_finite() {
            runs.last_mut().expect("non-empty").push((x, y));
        } else if !runs.last().expect("non-empty").is_empty() {
            runs.push(Vec::new());
        }
    }
    runs.retain(|r| !r.is_empty());
    runs
}

type Chart<'a, 'b> = ChartContext<
    'a,
    BitMapBackend<'b>,
    Cartesian2d<plotters::coord::types::RangedCoordf64, plotters::coord::types::RangedCoordf64>,
>;

/// The series of a plot, with legend entries for the labelled ones.
fn draw_series<'a, 'b: 'a>(chart: &mut Chart<'a, 'b>, series: &[Series]) -> DrawResult {
    for s in series {
        let color = rgb(s.color);
        let mut labelled = s.label.is_empty();
        if matches!(s.style, Style::Line | Style::LineDots) {
            for run in finite_runs(&s.points) {
                let anno = chart.draw_series(LineSeries::new(run, color.stroke_width(2)))?;
                if !labelled {
                    anno.label(s.label.clone()).legend(move |(x, y)| {
                        PathElement::new(vec![(x, y), (x + 18, y)], color.stroke_width(3))
                    });
                    labelled = true;
                }
            }
        }
        if matches!(s.style, Style::Dots | Style::LineDots) {
            let dots = s
                .points
                .iter()
                .filter(|(x, y)| x.is_finite() && y.is_finite())
                .map(|&p| Circle::new(p, 2, color.filled()));
            let anno = chart.draw_series(dots)?;
            if !labelled {
                anno.label(s.label.clone())
                    .legend(move |(x, y)| Circle::new((x + 9, y), 3, color.filled()));
            }
        }
    }
    if series.iter().any(|s| !s.label.is_empty()) {
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperRight)
            .background_style(WHITE.mix(0.85))
            .border_style(AXIS.mix(0.5))
            .label_font((FONT, 13))
            .draw()?;
    }
    Ok(())
}

fn mesh(
    chart: &mut Chart<'_, '_>,
    xlabel: &str,
    ylabel: &str,
    (x0, x1): (f64, f64),
    (y0, y1): (f64, f64),
) -> DrawResult {
    let nx = ticks(x0, x1, 6).len().max(2);
    let ny = ticks(y0, y1, 5).len().max(2);
    chart
        .configure_mesh()
        .x_labels(nx)
        .y_labels(ny)
        .max_light_lines(0)
        .bold_line_style(GRID)
        .axis_style(AXIS)
        .x_desc(xlabel)
        .y_desc(ylabel)
        .label_style((FONT, 12).into_font().color(&AXIS))
        .axis_desc_style((FONT, 13).into_font().color(&AXIS))
        .x_label_formatter(&|v| format_tick(*v))
        .y_label_formatter(&|v| format_tick(*v))
        .draw()?;
    Ok(())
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
    draw(width, height, title, |root| {
        root.fill(&WHITE)?;
        let ((x0, x1), (y0, y1)) = bounds(series).unwrap_or(((0.0, 1.0), (0.0, 1.0)));
        let (xr, yr) = (widen((x0, x1)), widen((y0, y1)));
        let mut chart = ChartBuilder::on(root)
            .caption(title, (FONT, 18).into_font().color(&AXIS))
            .margin(12)
            .x_label_area_size(44)
            .y_label_area_size(64)
            .build_cartesian_2d(xr.0..xr.1, yr.0..yr.1)?;
        mesh(&mut chart, xlabel, ylabel, xr, yr)?;
        draw_series(&mut chart, series)
    })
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
    draw(width, height, title, |root| {
        root.fill(&WHITE)?;
        let max = series
            .iter()
            .flat_map(|s| s.2.iter())
            .copied()
            .filter(|v| v.is_finite())
            .fold(0.0, f64::max);
        let y1 = if max > 0.0 { max * 1.12 } else { 1.0 };
        let ncat = categories.len().max(1) as f64;
        let mut chart = ChartBuilder::on(root)
            .caption(title, (FONT, 18).into_font().color(&AXIS))
            .margin(12)
            .x_label_area_size(34)
            .y_label_area_size(64)
            .build_cartesian_2d(0.0..ncat, 0.0..y1)?;
        chart
            .configure_mesh()
            .disable_x_mesh()
            .x_labels(0)
            .y_labels(ticks(0.0, y1, 5).len().max(2))
            .max_light_lines(0)
            .bold_line_style(GRID)
            .axis_style(AXIS)
            .y_desc(ylabel)
            .label_style((FONT, 12).into_font().color(&AXIS))
            .axis_desc_style((FONT, 13).into_font().color(&AXIS))
            .y_label_formatter(&|v| format_tick(*v))
            .draw()?;
        let n = series.len().max(1) as f64;
        for (j, (label, col, values)) in series.iter().enumerate() {
            let color = rgb(*col);
            let bars = values
                .iter()
                .enumerate()
                .filter(|(k, v)| v.is_finite() && (*k as f64) < ncat)
                .map(|(k, &v)| {
                    let x0 = k as f64 + 0.1 + 0.8 * j as f64 / n;
                    let x1 = x0 + 0.8 / n * 0.9;
                    Rectangle::new([(x0, 0.0), (x1, v)], color.filled())
                });
            chart
                .draw_series(bars)?
                .label(label.clone())
                .legend(move |(x, y)| {
                    Rectangle::new([(x, y - 5), (x + 12, y + 5)], color.filled())
                });
        }
        let label_font = (FONT, 12)
            .into_font()
            .color(&AXIS)
            .pos(Pos::new(HPos::Center, VPos::Top));
        for (k, cat) in categories.iter().enumerate() {
            let (px, py) = chart.backend_coord(&(k as f64 + 0.5, 0.0));
            root.draw(&Text::new(cat.clone(), (px, py + 8), label_font.clone()))?;
        }
        if !series.is_empty() {
            chart
                .configure_series_labels()
                .position(SeriesLabelPosition::UpperRight)
                .background_style(WHITE.mix(0.85))
                .border_style(AXIS.mix(0.5))
                .label_font((FONT, 13))
                .draw()?;
        }
        Ok(())
    })
}

/// A named 3D trajectory (camera centres in frame order) or point set for [`trajectory_views`].
#[derive(Debug, Clone)]
pub struct Trajectory3 {
    /// The legend's name.
    pub label: String,
    /// Its colour.
    pub color: Color,
    /// Camera centres or points, in the reference's frame.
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
    draw(width, height, title, |root| {
        root.fill(&WHITE)?;
        let root = root.titled(title, (FONT, 18).into_font().color(&AXIS))?;
        let (w, h) = root.dim_in_pixel();
        let panels = root.split_evenly((1, 2));
        for (panel, (vertical, name)) in [(1usize, "top view"), (2usize, "side view")]
            .into_iter()
            .enumerate()
        {
            let series: Vec<Series> = trajectories
                .iter()
                .map(|t| Series {
                    label: if panel == 0 {
                        t.label.clone()
                    } else {
                        String::new()
                    },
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
            // Equal aspect: one data unit is the same number of pixels on both axes.
            let (margin, xl, yl) = (10.0, 44.0, 64.0);
            let pw = (w as f64 / 2.0 - 2.0 * margin - yl).max(10.0);
            let ph = (h as f64 - 2.0 * margin - xl).max(10.0);
            let span = ((x1 - x0) / pw).max((y1 - y0) / ph).max(1e-12) * 1.08;
            let (cx, cy) = ((x0 + x1) / 2.0, (y0 + y1) / 2.0);
            let xr = (cx - span * pw / 2.0, cx + span * pw / 2.0);
            let yr = (cy - span * ph / 2.0, cy + span * ph / 2.0);
            let mut chart = ChartBuilder::on(&panels[panel])
                .margin(margin as i32)
                .x_label_area_size(xl as i32)
                .y_label_area_size(yl as i32)
                .build_cartesian_2d(xr.0..xr.1, yr.0..yr.1)?;
            mesh(
                &mut chart,
                &format!("{name}: along the path"),
                "across",
                xr,
                yr,
            )?;
            draw_series(&mut chart, &series)?;
            for t in &series {
                if let Some(&p) = t
                    .points
                    .iter()
                    .find(|(x, y)| x.is_finite() && y.is_finite())
                {
                    chart.draw_series(std::iter::once(Circle::new(p, 4, rgb(t.color).filled())))?;
                }
            }
        }
        Ok(())
    })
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
        // Text is drawn: dark anti-aliased pixels beyond the axes' own.
        assert!(
            b.image
                .pixels()
                .filter(|p| p.0[0] < 128 && p.0 != PALETTE[3])
                .count()
                > 300
        );
        assert!(c.png().starts_with(b"\x89PNG"));
        if let Some(dir) = std::env::var_os("ENDOSFM_FIGURE_DIR") {
            let dir = std::path::Path::new(&dir);
            c.save(&dir.join("plot.png")).unwrap();
            v.save(&dir.join("trajectory.png")).unwrap();
            b.save(&dir.join("bars.png")).unwrap();
        }
    }
}
