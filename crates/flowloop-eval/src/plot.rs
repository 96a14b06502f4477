//! Plots, drawn with [`plotters`]: PNG or SVG by the output file's extension.
//!
//! - [`write_plot`]: an [`Evaluation`] as two panels. Left, a top view of the (aligned) estimate
//!   against the ground truth in the plane of the two axes along which the ground truth extends
//!   most, equal scale on both axes, ground truth grey, estimate blue, the start marked. Right,
//!   the error of every pose (APE, TartanAir ATE), pair (RPE, at the pair's end pose) or first
//!   frame (KITTI drift, mean translational drift in percent over the segment lengths) against
//!   seconds from the start (frame index without stamps), with the mean as a light red line.
//! - [`write_panels`] / [`render_panels`]: generic line plots ([`Panel`], [`Series`]) side by
//!   side, used by the continual-learning report.
//!
//! PNG text is rendered with the DejaVu Sans subset embedded in this crate (`fonts/`: ASCII and a
//! few symbols such as `°`, `±`, `σ`), so no system font is needed; SVG text names the
//! `sans-serif` family and is drawn by the viewer (laid out with the same font's metrics).

use super::{EvalError, Evaluation, MetricResult};
use flowloop_geometry::Vec3;
use plotters::coord::{CoordTranslate, Shift};
use plotters::prelude::*;
use std::path::Path;

/// The embedded font (a subset of DejaVu Sans; licence in `fonts/LICENSE`).
static FONT: &[u8] = include_bytes!("../fonts/DejaVuSans-subset.ttf");
/// The family name the plots ask for.
const FAMILY: &str = "sans-serif";

const GT: RGBColor = RGBColor(90, 90, 90);
const EST: RGBColor = RGBColor(31, 119, 180);
const ERR: RGBColor = RGBColor(214, 39, 40);
const MEAN: RGBColor = RGBColor(245, 170, 170);

/// Size of [`write_plot`]'s image in pixels.
pub const EVAL_PLOT_SIZE: (u32, u32) = (1400, 620);

/// Distinct colours for up to eight series (matplotlib's `tab10`).
pub const PALETTE: [[u8; 3]; 8] = [
    [31, 119, 180],
    [255, 127, 14],
    [44, 160, 44],
    [214, 39, 40],
    [148, 103, 189],
    [140, 86, 75],
    [227, 119, 194],
    [127, 127, 127],
];

/// One polyline of a [`Panel`].
#[derive(Clone, Debug, PartialEq)]
pub struct Series {
    /// Legend text.
    pub label: String,
    /// Line colour.
    pub color: [u8; 3],
    /// `(x, y)` points in drawing order; non-finite points (and `x <= 0` on a log axis) are
    /// skipped.
    pub points: Vec<(f64, f64)>,
}

/// One set of axes.
#[derive(Clone, Debug, PartialEq)]
pub struct Panel {
    /// Title drawn above the axes.
    pub title: String,
    /// x-axis label.
    pub x_label: String,
    /// y-axis label.
    pub y_label: String,
    /// Logarithmic x axis.
    pub log_x: bool,
    /// x tick positions (data units); empty = automatic.
    pub x_ticks: Vec<f64>,
    /// The series.
    pub series: Vec<Series>,
}

/// Why a plot could not be drawn or written.
#[derive(Debug, thiserror::Error)]
#[error("{path}: cannot write plot: {message}")]
pub struct PlotError {
    /// The output file (empty for an in-memory image).
    pub path: std::path::PathBuf,
    /// What failed.
    pub message: String,
}

impl From<PlotError> for EvalError {
    fn from(e: PlotError) -> Self {
        EvalError::Plot {
            path: e.path,
            message: e.message,
        }
    }
}

type DrawResult = Result<(), String>;

/// Something drawable on any plotters backend (the bitmap for PNG, SVG).
trait Drawing {
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> DrawResult;
}

struct EvalDrawing<'a>(&'a Evaluation);

impl Drawing for EvalDrawing<'_> {
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> DrawResult {
        root.fill(&WHITE).map_err(|e| e.to_string())?;
        let (_, h) = root.dim_in_pixel();
        let (left, right) = root.split_horizontally(h);
        top_view(&left, self.0)?;
        error_panel(&right, self.0)
    }
}

struct PanelsDrawing<'a>(&'a [Panel]);

impl Drawing for PanelsDrawing<'_> {
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> DrawResult {
        root.fill(&WHITE).map_err(|e| e.to_string())?;
        let areas = root.split_evenly((1, self.0.len().max(1)));
        for (area, p) in areas.iter().zip(self.0) {
            draw_panel(area, p)?;
        }
        Ok(())
    }
}

fn register_font() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        // The bytes are a valid TrueType font (checked by the unit test below); a failure would
        // only leave PNG text undrawn.
        let _ = plotters::style::register_font(FAMILY, FontStyle::Normal, FONT);
    });
}

fn color(c: [u8; 3]) -> RGBColor {
    RGBColor(c[0], c[1], c[2])
}

/// Draws `draw` on a `w x h` canvas and writes it to `path` (`.svg`: SVG, otherwise PNG).
fn write_with(path: &Path, (w, h): (u32, u32), drawing: &impl Drawing) -> Result<(), PlotError> {
    // The SVG backend, too, measures text with the registered font to lay out the axes.
    register_font();
    let err = |message: String| PlotError {
        path: path.to_path_buf(),
        message,
    };
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| err(e.to_string()))?;
    }
    if path
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("svg"))
    {
        let mut svg = String::new();
        {
            let root = SVGBackend::with_string(&mut svg, (w, h)).into_drawing_area();
            drawing.draw(&root).map_err(err)?;
            root.present().map_err(|e| err(e.to_string()))?;
        }
        std::fs::write(path, svg).map_err(|e| err(e.to_string()))
    } else {
        let img = render_with((w, h), drawing).map_err(err)?;
        img.save_with_format(path, image::ImageFormat::Png)
            .map_err(|e| err(e.to_string()))
    }
}

/// Draws `draw` into an RGB image of `w x h`.
fn render_with((w, h): (u32, u32), drawing: &impl Drawing) -> Result<image::RgbImage, String> {
    register_font();
    let mut buf = vec![255u8; w as usize * h as usize * 3];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        drawing.draw(&root)?;
        root.present().map_err(|e| e.to_string())?;
    }
    image::RgbImage::from_raw(w, h, buf).ok_or_else(|| "plot buffer of the wrong size".into())
}

/// A compact number: 3 significant digits, scientific outside `[1e-3, 1e5)`.
fn number(v: f64) -> String {
    let a = v.abs();
    if a == 0.0 {
        "0".into()
    } else if !(1e-3..1e5).contains(&a) {
        format!("{v:.2e}")
    } else if a >= 100.0 {
        format!("{v:.0}")
    } else if a >= 10.0 {
        format!("{v:.1}")
    } else if a >= 1.0 {
        format!("{v:.2}")
    } else {
        format!("{v:.3}")
    }
}

/// The two axes along which `points` extend most, in axis order.
fn plane_axes(points: &[Vec3]) -> (usize, usize) {
    let mut ranges = [0.0f64; 3];
    for (k, r) in ranges.iter_mut().enumerate() {
        let (lo, hi) = points
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), p| {
                (lo.min(p[k]), hi.max(p[k]))
            });
        *r = if hi >= lo { hi - lo } else { 0.0 };
    }
    let smallest = (0..3)
        .min_by(|&a, &b| ranges[a].total_cmp(&ranges[b]))
        .unwrap_or(2);
    match smallest {
        0 => (1, 2),
        1 => (0, 2),
        _ => (0, 1),
    }
}

/// `(lo, hi)` of the finite values, padded by `pad` of the span (at least `min_span` wide).
fn padded_range(values: impl Iterator<Item = f64>, pad: f64, min_span: f64) -> Option<(f64, f64)> {
    let (lo, hi) = values
        .filter(|v| v.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
            (lo.min(v), hi.max(v))
        });
    if hi < lo {
        return None;
    }
    let c = 0.5 * (lo + hi);
    let half = (0.5 * (hi - lo) * (1.0 + 2.0 * pad)).max(0.5 * min_span);
    Some((c - half, c + half))
}

fn top_view<DB: DrawingBackend>(area: &DrawingArea<DB, Shift>, eval: &Evaluation) -> DrawResult {
    let gt = eval.reference.positions();
    let est = eval.estimate.positions();
    let (a, b) = plane_axes(gt);
    let names = ["x (m)", "y (m)", "z (m)"];
    let pts = || gt.iter().chain(est.iter());
    let (Some((lo_a, hi_a)), Some((lo_b, hi_b))) = (
        padded_range(pts().map(|p| p[a]), 0.05, 1e-9),
        padded_range(pts().map(|p| p[b]), 0.05, 1e-9),
    ) else {
        return Ok(());
    };
    // Equal scale: both axes get the larger span (the panel is square).
    let span = (hi_a - lo_a).max(hi_b - lo_b);
    let (ca, cb) = (0.5 * (lo_a + hi_a), 0.5 * (lo_b + hi_b));
    let mut chart = ChartBuilder::on(area)
        .caption("top view (aligned)", (FAMILY, 20))
        .margin(12)
        .x_label_area_size(36)
        .y_label_area_size(56)
        .build_cartesian_2d(
            (ca - 0.5 * span)..(ca + 0.5 * span),
            (cb - 0.5 * span)..(cb + 0.5 * span),
        )
        .map_err(|e| e.to_string())?;
    chart
        .configure_mesh()
        .x_desc(names[a])
        .y_desc(names[b])
        .x_label_formatter(&|v| number(*v))
        .y_label_formatter(&|v| number(*v))
        .label_style((FAMILY, 14))
        .light_line_style(RGBColor(238, 238, 238))
        .draw()
        .map_err(|e| e.to_string())?;
    for (pts, c, label) in [(gt, GT, "ground truth"), (est, EST, "estimate")] {
        let line = pts
            .iter()
            .filter(|p| p[a].is_finite() && p[b].is_finite())
            .map(|p| (p[a], p[b]));
        chart
            .draw_series(LineSeries::new(line, c.stroke_width(2)))
            .map_err(|e| e.to_string())?
            .label(label)
            .legend(move |(x, y)| Rectangle::new([(x, y - 3), (x + 16, y + 3)], c.filled()));
        if let Some(p) = pts.first().filter(|p| p[a].is_finite() && p[b].is_finite()) {
            chart
                .draw_series(std::iter::once(Circle::new((p[a], p[b]), 5, c.filled())))
                .map_err(|e| e.to_string())?;
        }
    }
    legend(&mut chart, SeriesLabelPosition::UpperLeft)
}

/// The legend of the series drawn with a label, in a light box at `position`.
fn legend<'a, DB: DrawingBackend + 'a, CT: CoordTranslate>(
    chart: &mut ChartContext<'a, DB, CT>,
    position: SeriesLabelPosition,
) -> DrawResult {
    chart
        .configure_series_labels()
        .position(position)
        .label_font((FAMILY, 14))
        .background_style(WHITE.mix(0.85))
        .border_style(RGBColor(200, 200, 200))
        .draw()
        .map_err(|e| e.to_string())
}

fn error_curve(eval: &Evaluation) -> (Vec<f64>, Vec<f64>, String) {
    let t = eval.reference.times_from_start();
    match &eval.result {
        MetricResult::Errors(e) => {
            let (xs, ys) = e
                .ids
                .iter()
                .zip(&e.errors)
                .filter_map(|(&i, &y)| t.get(i).map(|&x| (x, y)))
                .unzip();
            let unit = super::report::json(eval)["unit"]
                .as_str()
                .unwrap_or("m")
                .to_string();
            (xs, ys, unit)
        }
        MetricResult::Tartan(s) => {
            let n = t.len().min(s.ate_errors.len());
            (t[..n].to_vec(), s.ate_errors[..n].to_vec(), "m".into())
        }
        MetricResult::Drift(d) => {
            let (mut xs, mut ys) = (Vec::new(), Vec::new());
            let mut k = 0;
            while k < d.all.len() {
                let first = d.all[k].first;
                let (mut sum, mut n) = (0.0, 0.0);
                while k < d.all.len() && d.all[k].first == first {
                    sum += d.all[k].t_err;
                    n += 1.0;
                    k += 1;
                }
                if let Some(&x) = t.get(first) {
                    xs.push(x);
                    ys.push(100.0 * sum / n);
                }
            }
            (xs, ys, "%".into())
        }
    }
}

fn error_panel<DB: DrawingBackend>(area: &DrawingArea<DB, Shift>, eval: &Evaluation) -> DrawResult {
    let (xs, ys, unit) = error_curve(eval);
    let finite: Vec<(f64, f64)> = xs
        .iter()
        .zip(&ys)
        .filter(|(x, y)| x.is_finite() && y.is_finite())
        .map(|(x, y)| (*x, *y))
        .collect();
    let (x_lo, x_hi) = padded_range(finite.iter().map(|p| p.0), 0.0, 1e-9).unwrap_or((0.0, 1.0));
    let y_hi = finite.iter().map(|p| p.1).fold(0.0, f64::max).max(1e-12) * 1.05;
    let time = if eval.reference.stamps().is_some() {
        "time from start (s)"
    } else {
        "frame"
    };
    let mut chart = ChartBuilder::on(area)
        .caption(format!("error ({unit})"), (FAMILY, 20))
        .margin(12)
        .x_label_area_size(36)
        .y_label_area_size(64)
        .build_cartesian_2d(x_lo..x_hi, 0.0..y_hi)
        .map_err(|e| e.to_string())?;
    chart
        .configure_mesh()
        .x_desc(time)
        .y_desc(unit.as_str())
        .x_label_formatter(&|v| number(*v))
        .y_label_formatter(&|v| number(*v))
        .label_style((FAMILY, 14))
        .light_line_style(RGBColor(238, 238, 238))
        .draw()
        .map_err(|e| e.to_string())?;
    if finite.is_empty() {
        return Ok(());
    }
    let mean = finite.iter().map(|p| p.1).sum::<f64>() / finite.len() as f64;
    chart
        .draw_series(LineSeries::new(
            [(x_lo, mean), (x_hi, mean)],
            MEAN.stroke_width(2),
        ))
        .map_err(|e| e.to_string())?
        .label(format!("mean {}", number(mean)))
        .legend(|(x, y)| Rectangle::new([(x, y - 3), (x + 16, y + 3)], MEAN.filled()));
    chart
        .draw_series(LineSeries::new(finite.iter().copied(), ERR.stroke_width(2)))
        .map_err(|e| e.to_string())?
        .label("error")
        .legend(|(x, y)| Rectangle::new([(x, y - 3), (x + 16, y + 3)], ERR.filled()));
    if finite.len() == 1 {
        chart
            .draw_series(std::iter::once(Circle::new(finite[0], 3, ERR.filled())))
            .map_err(|e| e.to_string())?;
    }
    legend(&mut chart, SeriesLabelPosition::UpperRight)
}

/// Writes the plot of `eval` (see the [module docs](self)), [`EVAL_PLOT_SIZE`] pixels, as SVG
/// when `path` ends in `.svg` and as PNG otherwise; the folder is created.
///
/// # Errors
/// [`EvalError::Plot`] if the plot cannot be drawn or the file cannot be written.
pub fn write_plot(path: &Path, eval: &Evaluation) -> Result<(), EvalError> {
    Ok(write_with(path, EVAL_PLOT_SIZE, &EvalDrawing(eval))?)
}

/// A linear `f64` axis whose ticks are given (plotters' own `WithKeyPoints` has no default
/// formatting, so the mesh could not label it); automatic ticks when none are given.
#[derive(Clone)]
struct TickedAxis {
    linear: plotters::coord::types::RangedCoordf64,
    ticks: Vec<f64>,
}

impl plotters::coord::ranged1d::Ranged for TickedAxis {
    type FormatOption = plotters::coord::ranged1d::DefaultFormatting;
    type ValueType = f64;

    fn map(&self, value: &f64, limit: (i32, i32)) -> i32 {
        self.linear.map(value, limit)
    }

    fn key_points<Hint: plotters::coord::ranged1d::KeyPointHint>(&self, hint: Hint) -> Vec<f64> {
        if self.ticks.is_empty() {
            self.linear.key_points(hint)
        } else {
            let r = self.linear.range();
            self.ticks
                .iter()
                .copied()
                .filter(|t| r.contains(t))
                .collect()
        }
    }

    fn range(&self) -> std::ops::Range<f64> {
        self.linear.range()
    }
}

fn draw_panel<DB: DrawingBackend>(area: &DrawingArea<DB, Shift>, p: &Panel) -> DrawResult {
    let keep = |&&(x, y): &&(f64, f64)| x.is_finite() && y.is_finite() && (!p.log_x || x > 0.0);
    let tx = |x: f64| if p.log_x { x.log10() } else { x };
    let all = || p.series.iter().flat_map(|s| s.points.iter()).filter(keep);
    let (x_lo, x_hi) = padded_range(all().map(|q| tx(q.0)), 0.04, 1.0).unwrap_or((0.0, 1.0));
    let (y_lo, y_hi) = padded_range(all().map(|q| q.1), 0.08, 1e-3).unwrap_or((0.0, 1.0));
    let ticks: Vec<f64> = p.x_ticks.iter().map(|&x| tx(x)).collect();
    let mut chart = ChartBuilder::on(area)
        .caption(&p.title, (FAMILY, 20))
        .margin(12)
        .x_label_area_size(44)
        .y_label_area_size(56)
        .build_cartesian_2d(
            TickedAxis {
                linear: (x_lo..x_hi).into(),
                ticks,
            },
            y_lo..y_hi,
        )
        .map_err(|e| e.to_string())?;
    let log = p.log_x;
    let label = move |v: &f64| {
        let x = if log { 10f64.powf(*v) } else { *v };
        if (x - x.round()).abs() < 1e-6 * x.abs().max(1.0) {
            format!("{}", x.round())
        } else {
            number(x)
        }
    };
    chart
        .configure_mesh()
        .x_desc(p.x_label.as_str())
        .y_desc(p.y_label.as_str())
        .x_labels(8)
        .x_label_formatter(&label)
        .label_style((FAMILY, 14))
        .light_line_style(RGBColor(238, 238, 238))
        .draw()
        .map_err(|e| e.to_string())?;
    for s in &p.series {
        let c = color(s.color);
        // A gap (non-finite point) splits the polyline.
        let mut runs: Vec<Vec<(f64, f64)>> = vec![Vec::new()];
        for q in &s.points {
            if keep(&q) {
                if let Some(r) = runs.last_mut() {
                    r.push((tx(q.0), q.1));
                }
            } else if runs.last().is_some_and(|r| !r.is_empty()) {
                runs.push(Vec::new());
            }
        }
        for (k, run) in runs.iter().enumerate() {
            let drawn = chart
                .draw_series(LineSeries::new(run.iter().copied(), c.stroke_width(2)))
                .map_err(|e| e.to_string())?;
            if k == 0 {
                drawn.label(s.label.as_str()).legend(move |(x, y)| {
                    Rectangle::new([(x, y - 3), (x + 16, y + 3)], c.filled())
                });
            }
            chart
                .draw_series(
                    run.iter().map(|&q| {
                        EmptyElement::at(q) + Rectangle::new([(-3, -3), (3, 3)], c.filled())
                    }),
                )
                .map_err(|e| e.to_string())?;
        }
    }
    legend(&mut chart, SeriesLabelPosition::UpperLeft)
}

/// The panels side by side, each `panel_w x panel_h` pixels, as an RGB image.
///
/// # Errors
/// [`PlotError`] (with an empty path) if plotters cannot draw them.
pub fn render_panels(
    panels: &[Panel],
    panel_w: u32,
    panel_h: u32,
) -> Result<image::RgbImage, PlotError> {
    let n = panels.len().max(1) as u32;
    render_with((panel_w * n, panel_h), &PanelsDrawing(panels)).map_err(|message| PlotError {
        path: Default::default(),
        message,
    })
}

/// Writes the panels side by side (each `panel_w x panel_h` pixels) to `path`: SVG when it ends
/// in `.svg`, PNG otherwise; the folder is created.
///
/// # Errors
/// [`PlotError`] if the plot cannot be drawn or the file cannot be written.
pub fn write_panels(
    path: &Path,
    panels: &[Panel],
    panel_w: u32,
    panel_h: u32,
) -> Result<(), PlotError> {
    let n = panels.len().max(1) as u32;
    write_with(path, (panel_w * n, panel_h), &PanelsDrawing(panels))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plane_axes_drop_the_flattest_axis() {
        let pts = [Vec3::new(0.0, 0.0, 0.0), Vec3::new(10.0, 0.1, -30.0)];
        assert_eq!(plane_axes(&pts), (0, 2));
    }

    #[test]
    fn numbers_are_compact() {
        assert_eq!(number(0.0123456), "0.012");
        assert_eq!(number(1.23456), "1.23");
        assert_eq!(number(123456.0), "1.23e5");
        assert_eq!(number(250.0), "250");
        assert_eq!(number(0.0), "0");
    }

    #[test]
    fn the_embedded_font_loads_and_draws_text() {
        assert!(plotters::style::register_font(FAMILY, FontStyle::Normal, FONT).is_ok());
        struct Text;
        impl Drawing for Text {
            fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> DrawResult {
                root.fill(&WHITE).map_err(|e| e.to_string())?;
                root.draw_text("1.25 m", &(FAMILY, 24).into_font().color(&BLACK), (4, 4))
                    .map_err(|e| e.to_string())
            }
        }
        let img = render_with((120, 40), &Text).unwrap_or_else(|e| panic!("{e}"));
        let dark = img
            .pixels()
            .filter(|p| p.0.iter().all(|&c| c < 100))
            .count();
        assert!(dark > 60, "{dark} dark pixels of text");
    }
}
