//! Shared look: palette, font sizes, axis ticks and their labels, the legend panel, data clean-up.

use std::ops::Range;

use plotters::coord::ranged1d::Ranged;
use plotters::coord::types::RangedCoordf64;
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

use super::{draw_err, PlotError, FONT};

/// Title size, in pixels.
pub(crate) const TITLE_PX: f64 = 30.0;
/// Axis-description size.
pub(crate) const AXIS_DESC_PX: f64 = 24.0;
/// Tick-label size.
pub(crate) const TICK_PX: f64 = 19.0;
/// Legend text size.
pub(crate) const LEGEND_PX: f64 = 19.0;
/// Small annotations (node and delay labels).
pub(crate) const NOTE_PX: f64 = 17.0;

/// Colour-blind-friendly categorical palette (matplotlib's tab10).
pub(crate) const PALETTE: [RGBColor; 10] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(255, 127, 14),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
    RGBColor(188, 189, 34),
    RGBColor(23, 190, 207),
];
/// Sensors (paper Fig. 3: orange).
pub(crate) const SENSOR: RGBColor = RGBColor(255, 140, 0);
/// Network links.
pub(crate) const LINK: RGBColor = RGBColor(150, 150, 150);
/// Light grid lines.
pub(crate) const GRID_LIGHT: RGBColor = RGBColor(235, 235, 235);
/// Bold grid lines.
pub(crate) const GRID_BOLD: RGBColor = RGBColor(205, 205, 205);

pub(crate) fn color(i: usize) -> RGBColor {
    PALETTE[i % PALETTE.len()]
}

pub(crate) fn font(px: f64) -> TextStyle<'static> {
    (FONT, px).into_font().color(&BLACK)
}

pub(crate) fn bold(px: f64) -> TextStyle<'static> {
    (FONT, px).into_font().style(FontStyle::Bold).color(&BLACK)
}

/// Splits `(x[k], y[k])` into runs of drawable points: both finite and, when `log_y`, `y > 0`.
pub(crate) fn segments(x: &[f64], y: &[f64], log_y: bool) -> Vec<Vec<(f64, f64)>> {
    let mut out = Vec::new();
    let mut run = Vec::new();
    for (&a, &b) in x.iter().zip(y) {
        if a.is_finite() && b.is_finite() && (!log_y || b > 0.0) {
            run.push((a, b));
        } else if !run.is_empty() {
            out.push(std::mem::take(&mut run));
        }
    }
    if !run.is_empty() {
        out.push(run);
    }
    out
}

/// Smallest and largest of the finite values, if any.
pub(crate) fn extent(values: impl IntoIterator<Item = f64>) -> Option<(f64, f64)> {
    values.into_iter().filter(|v| v.is_finite()).fold(None, |acc, v| match acc {
        None => Some((v, v)),
        Some((lo, hi)) => Some((lo.min(v), hi.max(v))),
    })
}

/// A linear axis: padded range, tick positions, tick step.
pub(crate) struct LinAxis {
    pub range: Range<f64>,
    pub ticks: Vec<f64>,
    pub step: f64,
}

/// Linear axis over `[lo, hi]`, widened by `pad` (fraction of the span) on each side, with about
/// `target` ticks at multiples of 1, 2 or 5 times a power of ten.
pub(crate) fn lin_axis(lo: f64, hi: f64, pad: f64, target: usize) -> LinAxis {
    let (mut lo, mut hi) = if lo.is_finite() && hi.is_finite() && lo <= hi { (lo, hi) } else { (0.0, 1.0) };
    if hi - lo <= f64::EPSILON * lo.abs().max(hi.abs()).max(1e-300) {
        let d = if lo == 0.0 { 1.0 } else { 0.1 * lo.abs() };
        lo -= d;
        hi += d;
    }
    let span = hi - lo;
    lo -= pad * span;
    hi += pad * span;
    let step = nice_step((hi - lo) / target.max(1) as f64);
    let first = (lo / step).ceil() as i64;
    let last = (hi / step).floor() as i64;
    let ticks = (first..=last).map(|k| k as f64 * step).collect();
    LinAxis { range: lo..hi, ticks, step }
}

fn nice_step(raw: f64) -> f64 {
    let p = 10f64.powf(raw.log10().floor());
    let m = raw / p;
    let n = if m <= 1.0 {
        1.0
    } else if m <= 2.0 {
        2.0
    } else if m <= 5.0 {
        5.0
    } else {
        10.0
    };
    n * p
}

/// Label for a tick of a linear axis whose ticks are `step` apart.
pub(crate) fn lin_label(v: f64, step: f64) -> String {
    let v = if v.abs() < step * 1e-9 { 0.0 } else { v };
    let mag = v.abs().max(step);
    if mag >= 1e5 || step < 1e-4 {
        return sci_label(v);
    }
    let decimals = (-step.log10().floor()).max(0.0) as usize;
    // A true minus sign, as in typeset figures.
    format!("{v:.decimals$}").replace('-', "−")
}

/// A logarithmic axis snapped to whole decades.
pub(crate) struct LogAxis {
    pub range: Range<f64>,
    pub ticks: Vec<f64>,
    pub light: Vec<f64>,
}

/// Log axis covering the positive `[lo, hi]`: whole decades; labels every decade (every second or
/// third one over many decades), plus 2 and 5 when the axis spans at most two decades.
pub(crate) fn log_axis(lo: f64, hi: f64) -> LogAxis {
    let (lo, hi) = if lo > 0.0 && hi >= lo && hi.is_finite() { (lo, hi) } else { (0.1, 1.0) };
    let a = lo.log10().floor() as i32;
    let mut b = hi.log10().ceil() as i32;
    if b <= a {
        b = a + 1;
    }
    let decades = b - a;
    let stride = match decades {
        0..=10 => 1,
        11..=20 => 2,
        21..=40 => 5,
        _ => 10,
    };
    let mut ticks = Vec::new();
    let mut light = Vec::new();
    for e in a..=b {
        let d = 10f64.powi(e);
        if (e - a) % stride == 0 {
            ticks.push(d);
        } else {
            light.push(d);
        }
        if e < b && decades <= 12 {
            for m in 2..=9 {
                if decades <= 2 && (m == 2 || m == 5) {
                    ticks.push(m as f64 * d);
                } else {
                    light.push(m as f64 * d);
                }
            }
        }
    }
    ticks.sort_by(f64::total_cmp);
    LogAxis { range: 10f64.powi(a)..10f64.powi(b), ticks, light }
}

/// Label for a tick of a log axis: `10⁻³` for decades, a plain number or `2×10⁻⁵` otherwise.
pub(crate) fn log_label(v: f64) -> String {
    if v.is_nan() || v <= 0.0 {
        return String::new();
    }
    let e = v.log10().round() as i32;
    if (v / 10f64.powi(e) - 1.0).abs() < 1e-6 {
        return format!("10{}", superscript(e));
    }
    if (1e-3..1e4).contains(&v) {
        let decimals = (-v.log10().floor()).max(0.0) as usize;
        return format!("{v:.decimals$}");
    }
    sci_label(v)
}

fn sci_label(v: f64) -> String {
    if v == 0.0 {
        return "0".into();
    }
    let e = v.abs().log10().floor() as i32;
    let m = v / 10f64.powi(e);
    let m = format!("{m:.2}").replace('-', "−");
    let m = m.trim_end_matches('0').trim_end_matches('.');
    if m == "1" {
        format!("10{}", superscript(e))
    } else if m == "−1" {
        format!("−10{}", superscript(e))
    } else {
        format!("{m}×10{}", superscript(e))
    }
}

fn superscript(e: i32) -> String {
    e.to_string()
        .chars()
        .map(|c| match c {
            '-' => '⁻',
            '0' => '⁰',
            '1' => '¹',
            '2' => '²',
            '3' => '³',
            '4' => '⁴',
            '5' => '⁵',
            '6' => '⁶',
            '7' => '⁷',
            '8' => '⁸',
            _ => '⁹',
        })
        .collect()
}

/// What a legend entry shows next to its label.
#[derive(Clone, Copy)]
pub(crate) enum Mark {
    Line(RGBColor, u32),
    Dashed(RGBColor, u32),
    Dot(RGBColor, i32),
    Ring(RGBColor, i32),
    Patch(RGBAColor),
    /// No sample: the label is a note (indented like the other labels).
    Note,
}

/// Width of a legend panel that fits the longest label (at least `min`, at most a third of the
/// area).
pub(crate) fn legend_width<DB: DrawingBackend>(area: &DrawingArea<DB, Shift>, labels: &[&str], min: u32) -> u32 {
    let style = font(LEGEND_PX);
    let text = labels.iter().map(|l| area.estimate_text_size(l, &style).map(|s| s.0).unwrap_or(0)).max().unwrap_or(0);
    (text + 110).clamp(min, area.dim_in_pixel().0 / 3)
}

/// Draws a boxed legend at the top-left of `area` (a panel beside the plot, never over data).
/// Returns the height used.
pub(crate) fn draw_legend<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    entries: &[(String, Mark)],
    top: i32,
) -> Result<i32, PlotError> {
    if entries.is_empty() {
        return Ok(0);
    }
    let (w, _) = area.dim_in_pixel();
    let row = 32;
    let h = row * entries.len() as i32 + 16;
    let x0 = 8;
    let x1 = w as i32 - 8;
    area.draw(&Rectangle::new([(x0, top), (x1, top + h)], WHITE.filled())).map_err(draw_err)?;
    area.draw(&Rectangle::new([(x0, top), (x1, top + h)], RGBColor(120, 120, 120).stroke_width(1)))
        .map_err(draw_err)?;
    let text_style = font(LEGEND_PX).pos(Pos::new(HPos::Left, VPos::Center));
    for (k, (label, mark)) in entries.iter().enumerate() {
        let cy = top + 8 + row * k as i32 + row / 2;
        let (sx0, sx1) = (x0 + 12, x0 + 52);
        let sample: Result<(), PlotError> = match *mark {
            Mark::Line(c, wdt) => {
                area.draw(&PathElement::new(vec![(sx0, cy), (sx1, cy)], c.stroke_width(wdt))).map_err(draw_err)
            }
            Mark::Dashed(c, wdt) => {
                stroke_dashed(area, &[(f64::from(sx0), f64::from(cy)), (f64::from(sx1), f64::from(cy))], c, wdt)
            }
            Mark::Dot(c, r) => area.draw(&Circle::new(((sx0 + sx1) / 2, cy), r, c.filled())).map_err(draw_err),
            Mark::Ring(c, r) => area.draw(&Circle::new(((sx0 + sx1) / 2, cy), r, c.stroke_width(3))).map_err(draw_err),
            Mark::Note => Ok(()),
            Mark::Patch(c) => area.draw(&Rectangle::new([(sx0, cy - 9), (sx1, cy + 9)], c.filled())).map_err(draw_err),
        };
        sample?;
        let room = (x1 - sx1 - 24).max(10) as u32;
        area.draw(&Text::new(fit_text(area, label, &text_style, room), (sx1 + 12, cy), text_style.clone()))
            .map_err(draw_err)?;
    }
    Ok(h)
}

/// Draws a centred "no data" note on `area`.
pub(crate) fn no_data<DB: DrawingBackend>(area: &DrawingArea<DB, Shift>) -> Result<(), PlotError> {
    let (w, h) = area.dim_in_pixel();
    area.draw(&Text::new(
        "no data",
        (w as i32 / 2, h as i32 / 2),
        font(AXIS_DESC_PX).color(&RGBColor(150, 0, 0)).pos(Pos::new(HPos::Center, VPos::Center)),
    ))
    .map_err(draw_err)
}

/// Draws `title` centred at the top of `root` (a second line after `\n` is drawn smaller, as a
/// subtitle) and returns the area below it.
pub(crate) fn with_title<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    title: &str,
) -> Result<DrawingArea<DB, Shift>, PlotError> {
    let (w, _) = root.dim_in_pixel();
    let mut lines = title.lines();
    let main = lines.next().unwrap_or("");
    let sub: Vec<&str> = lines.collect();
    let mut y = 12;
    root.draw(&Text::new(main.to_string(), (w as i32 / 2, y), bold(TITLE_PX).pos(Pos::new(HPos::Center, VPos::Top))))
        .map_err(draw_err)?;
    y += TITLE_PX as i32 + 8;
    for line in sub {
        root.draw(&Text::new(
            line.to_string(),
            (w as i32 / 2, y),
            font(LEGEND_PX).color(&RGBColor(70, 70, 70)).pos(Pos::new(HPos::Center, VPos::Top)),
        ))
        .map_err(draw_err)?;
        y += LEGEND_PX as i32 + 6;
    }
    Ok(root.split_vertically(y + 6).1)
}

/// Splits `area` into a plot area and, when there are legend entries, a legend panel on the
/// right, so the legend never covers data.
pub(crate) fn plot_and_legend<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    legend: &[(String, Mark)],
) -> Result<DrawingArea<DB, Shift>, PlotError> {
    if legend.is_empty() {
        return Ok(area.clone());
    }
    let labels: Vec<&str> = legend.iter().map(|(l, _)| l.as_str()).collect();
    let lw = legend_width(area, &labels, 170);
    let (w, _) = area.dim_in_pixel();
    let (plot, side) = area.split_horizontally(w - lw);
    draw_legend(&side.margin(0, 0, 0, 12), legend, 20)?;
    Ok(plot)
}

/// `v` with three significant digits, in plain or scientific notation.
pub(crate) fn sig3(v: f64) -> String {
    if v == 0.0 || !v.is_finite() {
        return format!("{v}");
    }
    let e = v.abs().log10().floor() as i32;
    if (-3..5).contains(&e) {
        let decimals = (2 - e).max(0) as usize;
        format!("{v:.decimals$}")
    } else {
        sci_label(v)
    }
}

/// An axis with exactly the given bold (labelled) and light tick positions. Unlike plotters'
/// `WithKeyPoints` it works for linear `f64` axes with `configure_mesh` (its format option is
/// the default one; labels always come from our own formatters).
pub(crate) struct Ticked<R> {
    inner: R,
    bold: Vec<f64>,
    light: Vec<f64>,
}

impl<R: Ranged<ValueType = f64>> Ticked<R> {
    pub(crate) fn new(inner: impl Into<R>, bold: Vec<f64>, light: Vec<f64>) -> Self {
        Ticked { inner: inner.into(), bold, light }
    }
}

impl<R: Ranged<ValueType = f64>> Ranged for Ticked<R> {
    type ValueType = f64;
    type FormatOption = plotters::coord::ranged1d::DefaultFormatting;

    fn range(&self) -> Range<f64> {
        self.inner.range()
    }

    fn map(&self, value: &f64, limit: (i32, i32)) -> i32 {
        self.inner.map(value, limit)
    }

    fn key_points<Hint: plotters::coord::ranged1d::KeyPointHint>(&self, hint: Hint) -> Vec<f64> {
        if hint.weight().allow_light_points() {
            self.light.clone()
        } else {
            self.bold.clone()
        }
    }

    fn axis_pixel_range(&self, limit: (i32, i32)) -> Range<i32> {
        self.inner.axis_pixel_range(limit)
    }
}

/// A linear axis with our ticks.
pub(crate) fn lin_coord(a: &LinAxis) -> Ticked<RangedCoordf64> {
    Ticked::new(a.range.clone(), a.ticks.clone(), Vec::new())
}

/// `text`, shortened with "…" until it is at most `width` pixels wide in `style`.
pub(crate) fn fit_text<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    text: &str,
    style: &TextStyle,
    width: u32,
) -> String {
    let fits = |t: &str| area.estimate_text_size(t, style).map(|s| s.0 <= width).unwrap_or(true);
    if fits(text) {
        return text.to_string();
    }
    let chars: Vec<char> = text.chars().collect();
    for n in (1..chars.len()).rev() {
        let t: String = chars[..n].iter().chain(['…'].iter()).collect();
        if fits(&t) {
            return t;
        }
    }
    "…".to_string()
}

/// Dash pattern of dashed curves, in pixels: `(dash, gap)`, the same in the plot and in the
/// legend sample.
pub(crate) const DASH: (f64, f64) = (14.0, 8.0);

/// Whether `DB` is the PNG (bitmap) backend: it strokes wide lines with [`stroke`]'s own
/// rasteriser; vector backends (SVG) get a native path.
fn raster<DB: DrawingBackend>() -> bool {
    std::any::type_name::<DB>().contains("BitMapBackend")
}

/// Strokes the polyline `pts` (pixel coordinates inside `area`) `width` pixels wide.
///
/// On a bitmap, plotters fills a line wider than 1 px as one polygon with integer corners: a
/// noisy polyline makes that polygon self-intersect (holes), and steps shorter than a pixel
/// (1000 steps across a 260 px panel) become slivers the scan converter drops, so a curve read
/// as dots and dashes. Here every pixel takes the coverage of its distance to the nearest
/// segment (`width / 2 + 0.5 - d`, clamped to `[0, 1]`, the largest over all segments, so joins
/// are round and never blended twice): a solid, anti-aliased line of even width.
pub(crate) fn stroke<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    pts: &[(f64, f64)],
    color: RGBColor,
    width: u32,
) -> Result<(), PlotError> {
    if pts.len() < 2 {
        return Ok(());
    }
    if !raster::<DB>() {
        let ip: Vec<(i32, i32)> = pts.iter().map(|p| (p.0.round() as i32, p.1.round() as i32)).collect();
        return area.draw(&PathElement::new(ip, color.stroke_width(width))).map_err(draw_err);
    }
    let (w, h) = area.dim_in_pixel();
    let r = f64::from(width.max(1)) / 2.0;
    let reach = r + 1.0;
    let Some((xa, xb)) = extent(pts.iter().map(|p| p.0)) else { return Ok(()) };
    let Some((ya, yb)) = extent(pts.iter().map(|p| p.1)) else { return Ok(()) };
    let x0 = ((xa - reach).floor() as i64).max(0);
    let x1 = ((xb + reach).ceil() as i64).min(i64::from(w) - 1);
    let y0 = ((ya - reach).floor() as i64).max(0);
    let y1 = ((yb + reach).ceil() as i64).min(i64::from(h) - 1);
    if x1 < x0 || y1 < y0 {
        return Ok(());
    }
    let bw = (x1 - x0 + 1) as usize;
    let mut cover = vec![0f32; bw * (y1 - y0 + 1) as usize];
    for s in pts.windows(2) {
        let (a, b) = (s[0], s[1]);
        if !(a.0.is_finite() && a.1.is_finite() && b.0.is_finite() && b.1.is_finite()) {
            continue;
        }
        let (dx, dy) = (b.0 - a.0, b.1 - a.1);
        let l2 = dx * dx + dy * dy;
        let sx0 = ((a.0.min(b.0) - reach).floor() as i64).max(x0);
        let sx1 = ((a.0.max(b.0) + reach).ceil() as i64).min(x1);
        let sy0 = ((a.1.min(b.1) - reach).floor() as i64).max(y0);
        let sy1 = ((a.1.max(b.1) + reach).ceil() as i64).min(y1);
        for y in sy0..=sy1 {
            for x in sx0..=sx1 {
                let (px, py) = (x as f64 - a.0, y as f64 - a.1);
                let t = if l2 > 0.0 { ((px * dx + py * dy) / l2).clamp(0.0, 1.0) } else { 0.0 };
                let d = (px - t * dx).hypot(py - t * dy);
                let c = (r + 0.5 - d).clamp(0.0, 1.0) as f32;
                let k = (y - y0) as usize * bw + (x - x0) as usize;
                if c > cover[k] {
                    cover[k] = c;
                }
            }
        }
    }
    for (k, &c) in cover.iter().enumerate() {
        if c > 0.0 {
            let (x, y) = (x0 + (k % bw) as i64, y0 + (k / bw) as i64);
            area.draw_pixel((x as i32, y as i32), &color.mix(f64::from(c))).map_err(draw_err)?;
        }
    }
    Ok(())
}

/// Strokes the polyline `pts` dashed with [`DASH`]: the pattern runs on along the whole
/// polyline (not restarting at each point), so dense data still reads as dashes.
pub(crate) fn stroke_dashed<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    pts: &[(f64, f64)],
    color: RGBColor,
    width: u32,
) -> Result<(), PlotError> {
    let (on, off) = DASH;
    let mut dash: Vec<(f64, f64)> = Vec::new();
    let mut solid = true;
    let mut left = on;
    for s in pts.windows(2) {
        let (mut a, b) = (s[0], s[1]);
        if solid && dash.is_empty() {
            dash.push(a);
        }
        let mut d = (b.0 - a.0).hypot(b.1 - a.1);
        while d >= left {
            let t = left / d;
            a = (a.0 + t * (b.0 - a.0), a.1 + t * (b.1 - a.1));
            d -= left;
            if solid {
                dash.push(a);
                stroke(area, &dash, color, width)?;
                dash.clear();
                left = off;
            } else {
                dash.push(a);
                left = on;
            }
            solid = !solid;
        }
        left -= d;
        if solid {
            dash.push(b);
        }
    }
    if solid && dash.len() > 1 {
        stroke(area, &dash, color, width)?;
    }
    Ok(())
}
