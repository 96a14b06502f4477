//! PNG plots of an [`Evaluation`]: a top view of the (aligned) estimate against the ground truth,
//! and the error over time.
//!
//! Drawn directly on an [`image::RgbImage`]: no plotting crate, no system fonts (numbers are
//! written with a built-in 3x5 pixel font). Layout: left panel, top view in the plane of the two
//! axes along which the ground truth extends most, with equal scale on both axes, ground truth in
//! grey, estimate in blue, start marked by a square, and a scale bar with its length in metres;
//! right panel, the error of every pose (APE, TartanAir ATE), pair (RPE, at the pair's end pose)
//! or first frame (KITTI drift, mean translational drift in percent over the segment lengths)
//! against seconds from the start (frame index without stamps), with the maximum and the end time
//! written on the axes and the mean as a light red line.

use super::{EvalError, Evaluation, MetricResult};
use flowloop_geometry::Vec3;
use image::{Rgb, RgbImage};
use std::path::Path;

const WIDTH: u32 = 1400;
const HEIGHT: u32 = 620;
const MARGIN: i64 = 40;
const GT: Rgb<u8> = Rgb([90, 90, 90]);
const EST: Rgb<u8> = Rgb([31, 119, 180]);
const ERR: Rgb<u8> = Rgb([214, 39, 40]);
const MEAN: Rgb<u8> = Rgb([245, 170, 170]);
const AXIS: Rgb<u8> = Rgb([0, 0, 0]);
const FRAME: Rgb<u8> = Rgb([200, 200, 200]);

/// 3x5 glyphs, rows top to bottom, bit 2 = left column.
fn glyph(c: char) -> [u8; 5] {
    match c {
        '0' => [7, 5, 5, 5, 7],
        '1' => [2, 6, 2, 2, 7],
        '2' => [7, 1, 7, 4, 7],
        '3' => [7, 1, 7, 1, 7],
        '4' => [5, 5, 7, 1, 1],
        '5' => [7, 4, 7, 1, 7],
        '6' => [7, 4, 7, 5, 7],
        '7' => [7, 1, 1, 1, 1],
        '8' => [7, 5, 7, 5, 7],
        '9' => [7, 5, 7, 1, 7],
        '.' => [0, 0, 0, 0, 2],
        '-' => [0, 0, 7, 0, 0],
        '+' => [0, 2, 7, 2, 0],
        'e' => [0, 7, 7, 4, 3],
        'm' => [0, 0, 7, 7, 5],
        's' => [0, 3, 4, 1, 6],
        'x' => [0, 5, 2, 5, 0],
        'y' => [0, 5, 7, 1, 6],
        'z' => [0, 7, 1, 2, 7],
        'd' => [1, 1, 7, 5, 7],
        'g' => [3, 5, 3, 1, 6],
        'r' => [0, 5, 6, 4, 4],
        'a' => [0, 6, 3, 5, 3],
        't' => [2, 7, 2, 2, 3],
        'f' => [3, 4, 6, 4, 4],
        '%' => [5, 1, 2, 4, 5],
        '/' => [1, 1, 2, 4, 4],
        _ => [0; 5],
    }
}

struct Canvas {
    img: RgbImage,
}

impl Canvas {
    fn put(&mut self, x: i64, y: i64, c: Rgb<u8>) {
        if x >= 0 && y >= 0 && x < i64::from(self.img.width()) && y < i64::from(self.img.height()) {
            self.img.put_pixel(x as u32, y as u32, c);
        }
    }

    fn dot(&mut self, x: i64, y: i64, r: i64, c: Rgb<u8>) {
        for dy in -r..=r {
            for dx in -r..=r {
                self.put(x + dx, y + dy, c);
            }
        }
    }

    /// Bresenham line of half-width `r`.
    fn line(&mut self, (x0, y0): (i64, i64), (x1, y1): (i64, i64), r: i64, c: Rgb<u8>) {
        let (dx, dy) = ((x1 - x0).abs(), -(y1 - y0).abs());
        let (sx, sy) = (if x0 < x1 { 1 } else { -1 }, if y0 < y1 { 1 } else { -1 });
        let (mut x, mut y, mut err) = (x0, y0, dx + dy);
        loop {
            self.dot(x, y, r, c);
            if x == x1 && y == y1 {
                break;
            }
            let e2 = 2 * err;
            if e2 >= dy {
                err += dy;
                x += sx;
            }
            if e2 <= dx {
                err += dx;
                y += sy;
            }
        }
    }

    fn rect(&mut self, (x0, y0): (i64, i64), (x1, y1): (i64, i64), c: Rgb<u8>) {
        self.line((x0, y0), (x1, y0), 0, c);
        self.line((x1, y0), (x1, y1), 0, c);
        self.line((x1, y1), (x0, y1), 0, c);
        self.line((x0, y1), (x0, y0), 0, c);
    }

    /// Writes `text` with its top-left corner at `(x, y)`, glyphs scaled by `s`.
    fn text(&mut self, x: i64, y: i64, s: i64, text: &str, c: Rgb<u8>) {
        for (k, ch) in text.chars().enumerate() {
            let g = glyph(ch);
            let ox = x + k as i64 * 4 * s;
            for (row, bits) in g.iter().enumerate() {
                for col in 0..3 {
                    if bits & (4 >> col) != 0 {
                        for py in 0..s {
                            for px in 0..s {
                                self.put(ox + col * s + px, y + row as i64 * s + py, c);
                            }
                        }
                    }
                }
            }
        }
    }
}

fn text_width(text: &str, s: i64) -> i64 {
    text.chars().count() as i64 * 4 * s
}

/// A compact number: 3 significant digits, scientific outside `[1e-3, 1e5)`.
fn number(v: f64) -> String {
    let a = v.abs();
    if a != 0.0 && !(1e-3..1e5).contains(&a) {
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

fn top_view(c: &mut Canvas, eval: &Evaluation, (x0, y0, x1, y1): (i64, i64, i64, i64)) {
    c.rect((x0, y0), (x1, y1), FRAME);
    let gt = eval.reference.positions();
    let est = eval.estimate.positions();
    let (a, b) = plane_axes(gt);
    let all = gt.iter().chain(est.iter());
    let (mut lo_a, mut hi_a, mut lo_b, mut hi_b) = (
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
    );
    for p in all {
        if p[a].is_finite() && p[b].is_finite() {
            lo_a = lo_a.min(p[a]);
            hi_a = hi_a.max(p[a]);
            lo_b = lo_b.min(p[b]);
            hi_b = hi_b.max(p[b]);
        }
    }
    if !(hi_a >= lo_a && hi_b >= lo_b) {
        return;
    }
    let span = (hi_a - lo_a).max(hi_b - lo_b).max(1e-9);
    let (w, h) = ((x1 - x0 - 2 * MARGIN) as f64, (y1 - y0 - 2 * MARGIN) as f64);
    let k = w.min(h) / span;
    let (ca, cb) = (0.5 * (lo_a + hi_a), 0.5 * (lo_b + hi_b));
    let (cx, cy) = (0.5 * (x0 + x1) as f64, 0.5 * (y0 + y1) as f64);
    let to_px = |p: &Vec3| {
        (
            (cx + (p[a] - ca) * k).round() as i64,
            (cy - (p[b] - cb) * k).round() as i64,
        )
    };
    for (pts, color) in [(gt, GT), (est, EST)] {
        for w in pts.windows(2) {
            c.line(to_px(&w[0]), to_px(&w[1]), 1, color);
        }
        if let Some(p) = pts.first() {
            let (px, py) = to_px(p);
            c.dot(px, py, 4, color);
        }
    }
    // Axis names and a scale bar of a round length.
    let names = ['x', 'y', 'z'];
    c.text(x1 - 30, y1 - 20, 2, &format!("{}", names[a]), AXIS);
    c.text(x0 + 8, y0 + 8, 2, &format!("{}", names[b]), AXIS);
    let target = span / 4.0;
    let pow = 10f64.powf(target.log10().floor());
    let bar = [1.0, 2.0, 5.0, 10.0]
        .iter()
        .map(|m| m * pow)
        .rfind(|&v| v <= target)
        .unwrap_or(pow);
    let bar_px = (bar * k).round() as i64;
    let (bx, by) = (x0 + 16, y1 - 16);
    c.line((bx, by), (bx + bar_px, by), 1, AXIS);
    c.text(bx, by - 16, 2, &format!("{} m", number(bar)), AXIS);
}

fn error_curve(eval: &Evaluation) -> (Vec<f64>, Vec<f64>, &'static str) {
    let t = eval.reference.times_from_start();
    match &eval.result {
        MetricResult::Errors(e) => {
            let (xs, ys) = e
                .ids
                .iter()
                .zip(&e.errors)
                .filter_map(|(&i, &y)| t.get(i).map(|&x| (x, y)))
                .unzip();
            (xs, ys, "")
        }
        MetricResult::Tartan(s) => {
            let n = t.len().min(s.ate_errors.len());
            (t[..n].to_vec(), s.ate_errors[..n].to_vec(), "m")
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
            (xs, ys, "%")
        }
    }
}

fn error_panel(c: &mut Canvas, eval: &Evaluation, (x0, y0, x1, y1): (i64, i64, i64, i64)) {
    let (xs, ys, unit) = error_curve(eval);
    let (px0, py0, px1, py1) = (x0 + 70, y0 + 20, x1 - 20, y1 - 40);
    c.line((px0, py1), (px1, py1), 0, AXIS);
    c.line((px0, py0), (px0, py1), 0, AXIS);
    let finite: Vec<(f64, f64)> = xs
        .iter()
        .zip(&ys)
        .filter(|(x, y)| x.is_finite() && y.is_finite())
        .map(|(x, y)| (*x, *y))
        .collect();
    if finite.is_empty() {
        return;
    }
    let x_max = finite.iter().map(|p| p.0).fold(f64::NEG_INFINITY, f64::max);
    let x_min = finite.iter().map(|p| p.0).fold(f64::INFINITY, f64::min);
    let y_max = finite.iter().map(|p| p.1).fold(0.0, f64::max).max(1e-12);
    let x_span = (x_max - x_min).max(1e-12);
    let to_px = |(x, y): (f64, f64)| {
        (
            px0 + ((x - x_min) / x_span * (px1 - px0) as f64).round() as i64,
            py1 - (y / y_max * (py1 - py0) as f64).round() as i64,
        )
    };
    let mean = finite.iter().map(|p| p.1).sum::<f64>() / finite.len() as f64;
    let (_, my) = to_px((x_min, mean));
    c.line((px0, my), (px1, my), 0, MEAN);
    if finite.len() == 1 {
        let (x, y) = to_px(finite[0]);
        c.dot(x, y, 2, ERR);
    }
    for w in finite.windows(2) {
        c.line(to_px(w[0]), to_px(w[1]), 0, ERR);
    }
    let unit = if unit.is_empty() {
        super::report::json(eval)["unit"]
            .as_str()
            .unwrap_or("m")
            .to_string()
    } else {
        unit.to_string()
    };
    let label = format!("{} {unit}", number(y_max));
    c.text(px0 - text_width(&label, 2) - 6, py0, 2, &label, AXIS);
    c.text(px0 - 20, py1 - 10, 2, "0", AXIS);
    let time_unit = if eval.reference.stamps().is_some() {
        "s"
    } else {
        ""
    };
    let end = format!("{}{time_unit}", number(x_max));
    c.text(px1 - text_width(&end, 2), py1 + 10, 2, &end, AXIS);
    c.text(px0, py1 + 10, 2, &number(x_min), AXIS);
}

/// Renders the plot of `eval` as a PNG (see the [module docs](self)).
///
/// # Errors
/// [`EvalError::Plot`] if the file cannot be written.
pub fn write_plot(path: &Path, eval: &Evaluation) -> Result<(), EvalError> {
    let mut c = Canvas {
        img: RgbImage::from_pixel(WIDTH, HEIGHT, Rgb([255, 255, 255])),
    };
    let h = i64::from(HEIGHT);
    top_view(&mut c, eval, (10, 10, h - 10, h - 10));
    error_panel(&mut c, eval, (h, 10, i64::from(WIDTH) - 10, h - 10));
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| EvalError::Plot {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
    }
    c.img
        .save_with_format(path, image::ImageFormat::Png)
        .map_err(|e| EvalError::Plot {
            path: path.to_path_buf(),
            message: e.to_string(),
        })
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
    }
}
