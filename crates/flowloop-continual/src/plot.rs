//! Line plots drawn straight into an `image::RgbImage` (no fonts exist on the machines: text uses
//! a built-in 5 x 7 bitmap font, lowercase drawn as uppercase).
//!
//! A [`Panel`] maps data to pixels linearly (or logarithmically in x) over the data range padded
//! to "nice" tick steps (1, 2 or 5 times a power of ten); series are polylines with square
//! markers, and a legend lists them in order.

use image::{Rgb, RgbImage};

/// One polyline.
#[derive(Clone, Debug, PartialEq)]
pub struct Series {
    /// Legend text.
    pub label: String,
    /// Line colour.
    pub color: [u8; 3],
    /// `(x, y)` points in drawing order; non-finite points are skipped.
    pub points: Vec<(f64, f64)>,
}

/// One set of axes.
#[derive(Clone, Debug, PartialEq)]
pub struct Panel {
    /// Title drawn above the axes.
    pub title: String,
    /// x-axis label.
    pub x_label: String,
    /// y-axis label (drawn above the axis).
    pub y_label: String,
    /// Logarithmic x axis (all x must be positive).
    pub log_x: bool,
    /// x tick positions (data units); empty = automatic.
    pub x_ticks: Vec<f64>,
    /// The series.
    pub series: Vec<Series>,
}

/// Distinct colours for up to eight series.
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

const GLYPH_W: u32 = 5;

fn glyph(c: char) -> [u8; 7] {
    // Each row: 5 bits, most significant bit = leftmost pixel.
    match c.to_ascii_uppercase() {
        '0' => [0x0E, 0x11, 0x13, 0x15, 0x19, 0x11, 0x0E],
        '1' => [0x04, 0x0C, 0x04, 0x04, 0x04, 0x04, 0x0E],
        '2' => [0x0E, 0x11, 0x01, 0x02, 0x04, 0x08, 0x1F],
        '3' => [0x1F, 0x02, 0x04, 0x02, 0x01, 0x11, 0x0E],
        '4' => [0x02, 0x06, 0x0A, 0x12, 0x1F, 0x02, 0x02],
        '5' => [0x1F, 0x10, 0x1E, 0x01, 0x01, 0x11, 0x0E],
        '6' => [0x06, 0x08, 0x10, 0x1E, 0x11, 0x11, 0x0E],
        '7' => [0x1F, 0x01, 0x02, 0x04, 0x08, 0x08, 0x08],
        '8' => [0x0E, 0x11, 0x11, 0x0E, 0x11, 0x11, 0x0E],
        '9' => [0x0E, 0x11, 0x11, 0x0F, 0x01, 0x02, 0x0C],
        'A' => [0x0E, 0x11, 0x11, 0x1F, 0x11, 0x11, 0x11],
        'B' => [0x1E, 0x11, 0x11, 0x1E, 0x11, 0x11, 0x1E],
        'C' => [0x0E, 0x11, 0x10, 0x10, 0x10, 0x11, 0x0E],
        'D' => [0x1C, 0x12, 0x11, 0x11, 0x11, 0x12, 0x1C],
        'E' => [0x1F, 0x10, 0x10, 0x1E, 0x10, 0x10, 0x1F],
        'F' => [0x1F, 0x10, 0x10, 0x1E, 0x10, 0x10, 0x10],
        'G' => [0x0E, 0x11, 0x10, 0x17, 0x11, 0x11, 0x0F],
        'H' => [0x11, 0x11, 0x11, 0x1F, 0x11, 0x11, 0x11],
        'I' => [0x0E, 0x04, 0x04, 0x04, 0x04, 0x04, 0x0E],
        'J' => [0x07, 0x02, 0x02, 0x02, 0x02, 0x12, 0x0C],
        'K' => [0x11, 0x12, 0x14, 0x18, 0x14, 0x12, 0x11],
        'L' => [0x10, 0x10, 0x10, 0x10, 0x10, 0x10, 0x1F],
        'M' => [0x11, 0x1B, 0x15, 0x15, 0x11, 0x11, 0x11],
        'N' => [0x11, 0x11, 0x19, 0x15, 0x13, 0x11, 0x11],
        'O' => [0x0E, 0x11, 0x11, 0x11, 0x11, 0x11, 0x0E],
        'P' => [0x1E, 0x11, 0x11, 0x1E, 0x10, 0x10, 0x10],
        'Q' => [0x0E, 0x11, 0x11, 0x11, 0x15, 0x12, 0x0D],
        'R' => [0x1E, 0x11, 0x11, 0x1E, 0x14, 0x12, 0x11],
        'S' => [0x0F, 0x10, 0x10, 0x0E, 0x01, 0x01, 0x1E],
        'T' => [0x1F, 0x04, 0x04, 0x04, 0x04, 0x04, 0x04],
        'U' => [0x11, 0x11, 0x11, 0x11, 0x11, 0x11, 0x0E],
        'V' => [0x11, 0x11, 0x11, 0x11, 0x11, 0x0A, 0x04],
        'W' => [0x11, 0x11, 0x11, 0x15, 0x15, 0x15, 0x0A],
        'X' => [0x11, 0x11, 0x0A, 0x04, 0x0A, 0x11, 0x11],
        'Y' => [0x11, 0x11, 0x11, 0x0A, 0x04, 0x04, 0x04],
        'Z' => [0x1F, 0x01, 0x02, 0x04, 0x08, 0x10, 0x1F],
        '.' => [0x00, 0x00, 0x00, 0x00, 0x00, 0x0C, 0x0C],
        ',' => [0x00, 0x00, 0x00, 0x00, 0x0C, 0x04, 0x08],
        '-' => [0x00, 0x00, 0x00, 0x1F, 0x00, 0x00, 0x00],
        '+' => [0x00, 0x04, 0x04, 0x1F, 0x04, 0x04, 0x00],
        ':' => [0x00, 0x0C, 0x0C, 0x00, 0x0C, 0x0C, 0x00],
        '=' => [0x00, 0x00, 0x1F, 0x00, 0x1F, 0x00, 0x00],
        '(' => [0x02, 0x04, 0x08, 0x08, 0x08, 0x04, 0x02],
        ')' => [0x08, 0x04, 0x02, 0x02, 0x02, 0x04, 0x08],
        '/' => [0x00, 0x01, 0x02, 0x04, 0x08, 0x10, 0x00],
        '%' => [0x18, 0x19, 0x02, 0x04, 0x08, 0x13, 0x03],
        '_' => [0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x1F],
        '>' => [0x08, 0x04, 0x02, 0x01, 0x02, 0x04, 0x08],
        '<' => [0x02, 0x04, 0x08, 0x10, 0x08, 0x04, 0x02],
        '|' => [0x04, 0x04, 0x04, 0x04, 0x04, 0x04, 0x04],
        '*' => [0x00, 0x04, 0x15, 0x0E, 0x15, 0x04, 0x00],
        _ => [0x00; 7],
    }
}

fn put(img: &mut RgbImage, x: i64, y: i64, c: [u8; 3]) {
    if x >= 0 && y >= 0 && (x as u32) < img.width() && (y as u32) < img.height() {
        img.put_pixel(x as u32, y as u32, Rgb(c));
    }
}

/// Width in pixels of `text` drawn at `scale`.
pub fn text_width(text: &str, scale: u32) -> u32 {
    text.chars().count() as u32 * (GLYPH_W + 1) * scale
}

/// Draws `text` with its top-left corner at `(x, y)`, each font pixel a `scale x scale` square.
pub fn draw_text(img: &mut RgbImage, x: i64, y: i64, text: &str, color: [u8; 3], scale: u32) {
    let s = i64::from(scale.max(1));
    for (k, ch) in text.chars().enumerate() {
        let g = glyph(ch);
        let x0 = x + k as i64 * i64::from(GLYPH_W + 1) * s;
        for (r, bits) in g.iter().enumerate() {
            for col in 0..GLYPH_W {
                if bits & (1 << (GLYPH_W - 1 - col)) != 0 {
                    for dy in 0..s {
                        for dx in 0..s {
                            put(
                                img,
                                x0 + i64::from(col) * s + dx,
                                y + r as i64 * s + dy,
                                color,
                            );
                        }
                    }
                }
            }
        }
    }
}

/// Draws a line of the given thickness (Bresenham, square pen).
pub fn draw_line(img: &mut RgbImage, a: (i64, i64), b: (i64, i64), color: [u8; 3], thick: i64) {
    let (mut x0, mut y0) = a;
    let (x1, y1) = b;
    let dx = (x1 - x0).abs();
    let dy = -(y1 - y0).abs();
    let sx = if x0 < x1 { 1 } else { -1 };
    let sy = if y0 < y1 { 1 } else { -1 };
    let mut err = dx + dy;
    let h = thick.max(1);
    loop {
        for oy in 0..h {
            for ox in 0..h {
                put(img, x0 + ox - h / 2, y0 + oy - h / 2, color);
            }
        }
        if x0 == x1 && y0 == y1 {
            break;
        }
        let e2 = 2 * err;
        if e2 >= dy {
            err += dy;
            x0 += sx;
        }
        if e2 <= dx {
            err += dx;
            y0 += sy;
        }
    }
}

fn fill_rect(img: &mut RgbImage, x: i64, y: i64, w: i64, h: i64, color: [u8; 3]) {
    for yy in y..y + h {
        for xx in x..x + w {
            put(img, xx, yy, color);
        }
    }
}

/// A tick step of 1, 2 or 5 times a power of ten giving about `target` intervals over `span`.
fn nice_step(span: f64, target: f64) -> f64 {
    let raw = (span / target).max(f64::MIN_POSITIVE);
    let p = 10f64.powf(raw.log10().floor());
    let m = raw / p;
    let k = if m <= 1.0 {
        1.0
    } else if m <= 2.0 {
        2.0
    } else if m <= 5.0 {
        5.0
    } else {
        10.0
    };
    k * p
}

fn fmt_tick(v: f64, step: f64) -> String {
    let decimals = if step >= 1.0 {
        0
    } else {
        (-step.log10().floor()) as usize
    };
    format!("{v:.decimals$}")
}

/// Renders the panels side by side, each `panel_w x panel_h` pixels.
pub fn render_panels(panels: &[Panel], panel_w: u32, panel_h: u32) -> RgbImage {
    let n = panels.len().max(1) as u32;
    let mut img = RgbImage::from_pixel(panel_w * n, panel_h, Rgb([255, 255, 255]));
    for (k, p) in panels.iter().enumerate() {
        draw_panel(&mut img, p, i64::from(k as u32 * panel_w), panel_w, panel_h);
    }
    img
}

fn draw_panel(img: &mut RgbImage, p: &Panel, ox: i64, w: u32, h: u32) {
    let black = [0, 0, 0];
    let grey = [225, 225, 225];
    let (left, right, top, bottom) = (70i64, 20i64, 50i64, 60i64);
    let (pw, ph) = (i64::from(w) - left - right, i64::from(h) - top - bottom);
    if pw <= 10 || ph <= 10 {
        return;
    }
    let tx = |x: f64, log: bool| {
        if log {
            x.max(f64::MIN_POSITIVE).ln()
        } else {
            x
        }
    };
    let pts: Vec<(f64, f64)> = p
        .series
        .iter()
        .flat_map(|s| s.points.iter().copied())
        .filter(|(x, y)| x.is_finite() && y.is_finite() && (!p.log_x || *x > 0.0))
        .collect();
    let (mut xmin, mut xmax, mut ymin, mut ymax) = (
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
    );
    for &(x, y) in &pts {
        xmin = xmin.min(tx(x, p.log_x));
        xmax = xmax.max(tx(x, p.log_x));
        ymin = ymin.min(y);
        ymax = ymax.max(y);
    }
    if !xmin.is_finite() {
        (xmin, xmax, ymin, ymax) = (0.0, 1.0, 0.0, 1.0);
    }
    if xmax - xmin < 1e-12 {
        xmin -= 0.5;
        xmax += 0.5;
    }
    let xpad = 0.04 * (xmax - xmin);
    xmin -= xpad;
    xmax += xpad;
    let ystep = nice_step((ymax - ymin).max(1e-3), 6.0);
    let ylo = (ymin / ystep).floor() * ystep;
    let mut yhi = (ymax / ystep).ceil() * ystep;
    if yhi - ylo < ystep {
        yhi = ylo + ystep;
    }
    let px =
        |x: f64| ox + left + ((tx(x, p.log_x) - xmin) / (xmax - xmin) * pw as f64).round() as i64;
    let py = |y: f64| top + ph - ((y - ylo) / (yhi - ylo) * ph as f64).round() as i64;

    // Grid, ticks and labels.
    let mut y = ylo;
    while y <= yhi + 1e-9 {
        let yy = py(y);
        draw_line(img, (ox + left, yy), (ox + left + pw, yy), grey, 1);
        let t = fmt_tick(y, ystep);
        draw_text(
            img,
            ox + left - 8 - i64::from(text_width(&t, 1)),
            yy - 3,
            &t,
            black,
            1,
        );
        y += ystep;
    }
    let xticks: Vec<f64> = if p.x_ticks.is_empty() {
        let xs = nice_step(xmax - xmin, 6.0);
        let mut v = Vec::new();
        let mut x = (xmin / xs).ceil() * xs;
        while x <= xmax {
            v.push(if p.log_x { x.exp() } else { x });
            x += xs;
        }
        v
    } else {
        p.x_ticks.clone()
    };
    for &x in &xticks {
        let xx = px(x);
        draw_line(img, (xx, top), (xx, top + ph), grey, 1);
        let t = if x.fract() == 0.0 {
            format!("{x:.0}")
        } else {
            format!("{x}")
        };
        draw_text(
            img,
            xx - i64::from(text_width(&t, 1)) / 2,
            top + ph + 8,
            &t,
            black,
            1,
        );
    }
    draw_line(img, (ox + left, top), (ox + left, top + ph), black, 1);
    draw_line(
        img,
        (ox + left, top + ph),
        (ox + left + pw, top + ph),
        black,
        1,
    );
    draw_text(
        img,
        ox + left + pw / 2 - i64::from(text_width(&p.x_label, 2)) / 2,
        top + ph + 28,
        &p.x_label,
        black,
        2,
    );
    draw_text(img, ox + 8, top - 20, &p.y_label, black, 1);
    draw_text(
        img,
        ox + left + pw / 2 - i64::from(text_width(&p.title, 2)) / 2,
        12,
        &p.title,
        black,
        2,
    );

    // Series.
    for s in &p.series {
        let mut prev: Option<(i64, i64)> = None;
        for &(x, y) in &s.points {
            if !(x.is_finite() && y.is_finite()) || (p.log_x && x <= 0.0) {
                prev = None;
                continue;
            }
            let q = (px(x), py(y));
            if let Some(a) = prev {
                draw_line(img, a, q, s.color, 2);
            }
            fill_rect(img, q.0 - 3, q.1 - 3, 7, 7, s.color);
            prev = Some(q);
        }
    }
    // Legend (top-left inside the axes).
    let lx = ox + left + 10;
    let mut ly = top + 8;
    for s in &p.series {
        fill_rect(img, lx, ly, 14, 7, s.color);
        draw_text(img, lx + 20, ly, &s.label, black, 1);
        ly += 12;
    }
}
