//! 2-D charts: [`line_chart`], [`state_errors`], [`stability_vs_delay`].

use std::path::{Path, PathBuf};

use plotters::coord::combinators::LogCoord;
use plotters::coord::ranged1d::{DefaultFormatting, Ranged};
use plotters::coord::Shift;
use plotters::prelude::*;

use super::style::{self, Mark};
use super::{draw_err, write_figure, Figure, PlotError, Series};

/// One curve of a panel, already split into drawable runs.
pub(crate) struct Curve {
    pub label: String,
    pub segs: Vec<Vec<(f64, f64)>>,
    pub color: RGBColor,
    pub width: u32,
    pub dashed: bool,
    pub markers: bool,
    /// 95% intervals, `[(x, lo), (x, hi)]` (`lo` NaN: to the axis' bottom).
    pub whiskers: Vec<[(f64, f64); 2]>,
    /// Half-width of the bars the points are drawn as (`None`: a line).
    pub bar: Option<f64>,
}

impl Curve {
    /// A solid or dashed line, no markers, intervals or bars.
    fn line(label: String, segs: Vec<Vec<(f64, f64)>>, color: RGBColor, width: u32, dashed: bool) -> Self {
        Curve { label, segs, color, width, dashed, markers: false, whiskers: Vec::new(), bar: None }
    }

    fn mark(&self) -> Mark {
        if self.dashed {
            Mark::Dashed(self.color, self.width)
        } else {
            Mark::Line(self.color, self.width)
        }
    }
}

/// One set of axes with its curves.
pub(crate) struct Panel {
    pub caption: Option<String>,
    pub x_label: String,
    pub y_label: String,
    pub curves: Vec<Curve>,
    pub log_y: bool,
    /// About how many ticks on each axis.
    pub x_ticks: usize,
    pub y_ticks: usize,
    /// Fill everything below this y value (the stable region of a radius plot).
    pub shade_below: Option<(f64, RGBAColor)>,
    /// Vertical bands `[x0, x1]` to highlight.
    pub bands: Vec<(f64, f64)>,
    pub band_color: RGBAColor,
    /// Draw a thin line at y = 0 (linear axes only).
    pub zero_line: bool,
    /// Category names of the x positions 0, 1, ... (empty: a numeric x axis).
    pub x_names: Vec<String>,
}

impl Panel {
    fn new(x_label: &str, y_label: &str, curves: Vec<Curve>, log_y: bool) -> Self {
        Panel {
            caption: None,
            x_label: x_label.to_string(),
            y_label: y_label.to_string(),
            curves,
            log_y,
            x_ticks: 8,
            y_ticks: 7,
            shade_below: None,
            bands: Vec::new(),
            band_color: RGBAColor(255, 200, 0, 0.25),
            zero_line: false,
            x_names: Vec::new(),
        }
    }

    fn points(&self) -> impl Iterator<Item = &(f64, f64)> {
        self.curves.iter().flat_map(|c| c.segs.iter().flatten().chain(c.whiskers.iter().flatten()))
    }

    fn legend(&self) -> Vec<(String, Mark)> {
        self.curves.iter().filter(|c| !c.label.is_empty()).map(|c| (c.label.clone(), c.mark())).collect()
    }
}

/// Draws `panel` on `area` (axes, grid, curves; no legend).
pub(crate) fn draw_panel<DB: DrawingBackend>(area: &DrawingArea<DB, Shift>, panel: &Panel) -> Result<(), PlotError> {
    let Some((x0, x1)) = style::extent(panel.points().map(|p| p.0)) else {
        draw_empty_axes(area, panel)?;
        return style::no_data(area);
    };
    // Integer-valued x (steps, delays) never gets fractional ticks.
    let integer_x = panel.points().all(|p| p.0.fract() == 0.0);
    let mut x = style::lin_axis(x0, x1, 0.0, panel.x_ticks);
    if integer_x && x.step < 1.0 {
        x = style::lin_axis(x0, x1, 0.0, ((x1 - x0) as usize).max(1));
    }
    if !panel.x_names.is_empty() {
        // categories: one tick at each, half a step of room on either side
        let n = panel.x_names.len() as f64;
        x = style::LinAxis {
            range: -0.5..n - 0.5,
            ticks: (0..panel.x_names.len()).map(|i| i as f64).collect(),
            step: 1.0,
        };
    }
    let bars = panel.curves.iter().any(|c| c.bar.is_some());
    let (mut y0, y1) = style::extent(panel.points().map(|p| p.1)).unwrap_or((0.0, 1.0));
    if bars && !panel.log_y {
        // bars on a linear axis rise from 0
        y0 = y0.min(0.0);
    }
    if panel.log_y {
        let y = style::log_axis(y0, y1);
        let coord: style::Ticked<LogCoord<f64>> =
            style::Ticked::new(y.range.clone().log_scale(), y.ticks.clone(), y.light.clone());
        draw_panel_on(area, panel, &x, coord, &y.ticks, &|v: &f64| style::log_label(*v))
    } else {
        let y = style::lin_axis(y0, y1, 0.05, panel.y_ticks);
        let step = y.step;
        let coord = style::lin_coord(&y);
        draw_panel_on(area, panel, &x, coord, &y.ticks, &move |v: &f64| style::lin_label(*v, step))
    }
}

fn draw_empty_axes<DB: DrawingBackend>(area: &DrawingArea<DB, Shift>, panel: &Panel) -> Result<(), PlotError> {
    let x = style::lin_axis(0.0, 1.0, 0.0, 5);
    let coord = style::lin_coord(&x);
    let empty = Panel {
        curves: Vec::new(),
        caption: panel.caption.clone(),
        x_label: panel.x_label.clone(),
        y_label: panel.y_label.clone(),
        ..Panel::new("", "", Vec::new(), false)
    };
    draw_panel_on(area, &empty, &x, coord, &[0.0, 1.0], &|v: &f64| style::lin_label(*v, 0.5))
}

fn draw_panel_on<DB, Y>(
    area: &DrawingArea<DB, Shift>,
    panel: &Panel,
    x: &style::LinAxis,
    y_coord: Y,
    y_ticks: &[f64],
    y_fmt: &dyn Fn(&f64) -> String,
) -> Result<(), PlotError>
where
    DB: DrawingBackend,
    Y: Ranged<ValueType = f64, FormatOption = DefaultFormatting>,
{
    let y_range = y_coord.range();
    let tick_style = style::font(style::TICK_PX);
    let widest = y_ticks
        .iter()
        .map(|v| area.estimate_text_size(&y_fmt(v), &tick_style).map(|s| s.0).unwrap_or(60))
        .max()
        .unwrap_or(60);
    let mut builder = ChartBuilder::on(area);
    builder
        .margin_top(10)
        .margin_right(28)
        .margin_left(8)
        .margin_bottom(6)
        .x_label_area_size(58)
        .y_label_area_size((widest + style::AXIS_DESC_PX as u32 + 26).max(100));
    if let Some(c) = &panel.caption {
        builder.caption(c, style::bold(style::AXIS_DESC_PX - 2.0));
    }
    let x_coord = style::lin_coord(x);
    let mut chart = builder.build_cartesian_2d(x_coord, y_coord).map_err(draw_err)?;

    let (xa, xb) = (x.range.start, x.range.end);
    if let Some((level, c)) = panel.shade_below {
        if level > y_range.start {
            let top = level.min(y_range.end);
            chart
                .draw_series(std::iter::once(Rectangle::new([(xa, y_range.start), (xb, top)], c.filled())))
                .map_err(draw_err)?;
        }
    }
    for &(b0, b1) in &panel.bands {
        chart
            .draw_series(std::iter::once(Rectangle::new(
                [(b0.max(xa), y_range.start), (b1.min(xb), y_range.end)],
                panel.band_color.filled(),
            )))
            .map_err(draw_err)?;
    }

    let step = x.step;
    let names = &panel.x_names;
    let x_fmt = move |v: &f64| x_label(names, *v, step);
    chart
        .configure_mesh()
        .x_desc(panel.x_label.as_str())
        .y_desc(panel.y_label.as_str())
        .axis_desc_style(style::font(style::AXIS_DESC_PX))
        .label_style(tick_style)
        .x_label_formatter(&x_fmt)
        .y_label_formatter(y_fmt)
        .bold_line_style(style::GRID_BOLD.stroke_width(1))
        .light_line_style(style::GRID_LIGHT.stroke_width(1))
        .axis_style(BLACK.stroke_width(1))
        .draw()
        .map_err(draw_err)?;

    if panel.zero_line && !panel.log_y && y_range.start < 0.0 && y_range.end > 0.0 {
        chart
            .draw_series(LineSeries::new([(xa, 0.0), (xb, 0.0)], RGBColor(90, 90, 90).stroke_width(1)))
            .map_err(draw_err)?;
    }

    // Curves are stroked by `style::stroke` in pixels of the plotting area (see there for why
    // plotters' own wide lines are not used).
    let area = chart.plotting_area().strip_coord_spec();
    let base = area.get_base_pixel();
    for c in &panel.curves {
        if let Some(h) = c.bar {
            // from 0 on a linear axis, from the bottom on a log one
            let floor = if panel.log_y { y_range.start } else { y_range.start.max(0.0) };
            let bars = c.segs.iter().flatten().filter(|p| p.1 > floor).map(|&(bx, by)| {
                Rectangle::new([(bx - h, floor), (bx + h, by.min(y_range.end))], c.color.mix(0.75).filled())
            });
            chart.draw_series(bars).map_err(draw_err)?;
        }
        draw_whiskers(&mut chart, c, (xb - xa) * 0.012, y_range.start)?;
        if c.bar.is_some() {
            continue;
        }
        for seg in &c.segs {
            let px: Vec<(f64, f64)> = seg
                .iter()
                .map(|p| {
                    let (a, b) = chart.backend_coord(p);
                    (f64::from(a - base.0), f64::from(b - base.1))
                })
                .collect();
            if c.dashed {
                style::stroke_dashed(&area, &px, c.color, c.width)?;
            } else {
                style::stroke(&area, &px, c.color, c.width)?;
            }
            if c.markers || seg.len() == 1 {
                chart.draw_series(seg.iter().map(|&p| Circle::new(p, 5, c.color.filled()))).map_err(draw_err)?;
            }
        }
    }
    Ok(())
}

/// The x tick label at `v`: the number (tick step `step`), or with category `names` a
/// category's name at its position and nothing between.
fn x_label(names: &[String], v: f64, step: f64) -> String {
    let i = v.round();
    match names.is_empty() {
        true => style::lin_label(v, step),
        false if (v - i).abs() < 1e-9 && i >= 0.0 => names.get(i as usize).cloned().unwrap_or_default(),
        false => String::new(),
    }
}

/// The 95% intervals of `c`: a vertical line with a cap of half-width `cap` at each end (a
/// NaN bottom: from `bottom`, the axis' bottom, without a cap).
fn draw_whiskers<DB, CT>(
    chart: &mut ChartContext<'_, DB, CT>,
    c: &Curve,
    cap: f64,
    bottom: f64,
) -> Result<(), PlotError>
where
    DB: DrawingBackend,
    CT: CoordTranslate<From = (f64, f64)>,
{
    let style = c.color.stroke_width(2);
    for [(x, lo), (_, hi)] in &c.whiskers {
        let lo_open = !lo.is_finite();
        let lo = if lo_open { bottom } else { lo.max(bottom) };
        let mut lines = vec![vec![(*x, lo), (*x, *hi)], vec![(x - cap, *hi), (x + cap, *hi)]];
        if !lo_open {
            lines.push(vec![(x - cap, lo), (x + cap, lo)]);
        }
        chart.draw_series(lines.into_iter().map(|l| PathElement::new(l, style))).map_err(draw_err)?;
    }
    Ok(())
}

struct LineChart<'a> {
    title: &'a str,
    panel: Panel,
    extra_legend: Vec<(String, Mark)>,
}

impl Figure for LineChart<'_> {
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<(), PlotError> {
        let body = style::with_title(root, self.title)?;
        let mut legend = self.panel.legend();
        legend.extend(self.extra_legend.iter().cloned());
        let plot = style::plot_and_legend(&body, &legend)?;
        draw_panel(&plot, &self.panel)
    }
}

fn series_curves(series: &[Series], log_y: bool) -> Vec<Curve> {
    series
        .iter()
        .enumerate()
        .map(|(i, s)| {
            let whiskers =
                s.x.iter()
                    .zip(&s.y)
                    .zip(&s.ci95)
                    .filter(|((x, y), c)| x.is_finite() && y.is_finite() && c.is_finite() && (!log_y || **y > 0.0))
                    .map(|((&x, &y), &c)| {
                        let lo = if log_y && y - c <= 0.0 { f64::NAN } else { y - c };
                        [(x, lo), (x, y + c)]
                    })
                    .collect();
            Curve {
                markers: s.markers,
                whiskers,
                bar: s.bars.then_some(0.18),
                ..Curve::line(
                    s.label.clone(),
                    style::segments(&s.x, &s.y, log_y),
                    style::color(s.color.unwrap_or(i)),
                    2,
                    s.dashed,
                )
            }
        })
        .collect()
}

fn reference_curve(value: f64, label: &str, series: &[Series], log_y: bool) -> Option<Curve> {
    let (x0, x1) = style::extent(series.iter().flat_map(|s| s.x.iter().copied()))?;
    let segs = style::segments(&[x0, x1], &[value, value], log_y);
    (!segs.is_empty()).then(|| Curve::line(label.to_string(), segs, BLACK, 2, true))
}

/// Line chart of several series against a common x axis, written as `dir/NAME.png` and
/// `dir/NAME.svg`.
///
/// `log_y` draws the y axis logarithmically with decade ticks (non-positive values are left out).
/// `reference` adds a dashed black horizontal line `(value, label)` across the data's x range.
/// A `\n` in `title` starts a smaller subtitle line. The legend sits beside the plot.
#[allow(clippy::too_many_arguments)]
pub fn line_chart(
    dir: &Path,
    name: &str,
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[Series],
    log_y: bool,
    reference: Option<(f64, &str)>,
) -> Result<Vec<PathBuf>, PlotError> {
    let mut curves = series_curves(series, log_y);
    if let Some((v, l)) = reference {
        curves.extend(reference_curve(v, l, series, log_y));
    }
    let fig = LineChart { title, panel: Panel::new(x_label, y_label, curves, log_y), extra_legend: Vec::new() };
    write_figure(dir, name, &fig)
}

/// Names, units and descriptions of the six NCV states.
pub(crate) const STATES: [(&str, &str, &str); 6] = [
    ("px", "m", "position x"),
    ("py", "m", "position y"),
    ("pz", "m", "position z"),
    ("vx", "m/s", "velocity x"),
    ("vy", "m/s", "velocity y"),
    ("vz", "m/s", "velocity z"),
];

struct StateErrors<'a> {
    title: &'a str,
    steps: &'a [f64],
    errors: &'a [[f64; 6]],
}

impl Figure for StateErrors<'_> {
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<(), PlotError> {
        let body = style::with_title(root, self.title)?;
        let cells = body.split_evenly((2, 3));
        for (s, cell) in cells.iter().enumerate() {
            let (name, unit, what) = STATES[s];
            let y: Vec<f64> = self.errors.iter().map(|e| e[s]).collect();
            let segs = style::segments(self.steps, &y, false);
            let n = segs.iter().map(Vec::len).sum::<usize>();
            let rms = (n > 0).then(|| (segs.iter().flatten().map(|p| p.1 * p.1).sum::<f64>() / n as f64).sqrt());
            let mut panel = Panel::new(
                "step",
                &format!("{name} error [{unit}]"),
                vec![Curve::line(String::new(), segs, style::color(s % 3), 2, false)],
                false,
            );
            panel.caption = Some(match rms {
                Some(r) => format!("{what}   (RMS {} {unit})", style::sig3(r)),
                None => what.to_string(),
            });
            panel.x_ticks = 5;
            panel.y_ticks = 6;
            panel.zero_line = true;
            draw_panel(cell, &panel)?;
        }
        Ok(())
    }
}

/// A chart over the categories `names` (x positions 0, 1, ...; a series' x may sit between
/// them, as side-by-side bars do), written as `dir/NAME.png` and `dir/NAME.svg`: the series as
/// [`line_chart`] draws them (bars, markers and intervals as each asks), the names under the
/// x axis.
#[allow(clippy::too_many_arguments)]
pub fn category_chart(
    dir: &Path,
    name: &str,
    title: &str,
    x_label: &str,
    y_label: &str,
    names: &[&str],
    series: &[Series],
    log_y: bool,
) -> Result<Vec<PathBuf>, PlotError> {
    let mut panel = Panel::new(x_label, y_label, series_curves(series, log_y), log_y);
    panel.x_names = names.iter().map(|n| n.to_string()).collect();
    write_figure(dir, name, &LineChart { title, panel, extra_legend: Vec::new() })
}

/// Six panels (px, py, pz in m; vx, vy, vz in m/s) of one sensor's estimation error `x - xhat`
/// against step (paper Fig. 3, middle). `errors[k]` belongs to `steps[k]`.
pub fn state_errors(
    dir: &Path,
    name: &str,
    title: &str,
    steps: &[f64],
    errors: &[[f64; 6]],
) -> Result<Vec<PathBuf>, PlotError> {
    write_figure(dir, name, &StateErrors { title, steps, errors })
}

/// Spectral radius against a uniform delay on every link: the augmented closed loop's radius
/// (the stability verdict), Theorem 1's left-hand side (the theorem's condition, LHS < 1; the
/// yellow bands show where its verdict and the radius' disagree) and the line at 1, with the
/// first delay whose radius reaches 1 marked. The region below 1 is tinted; delays at which the two verdicts (`< 1`) disagree are
/// marked with yellow bands. Values are paired by index with `delays`.
pub fn stability_vs_delay(
    dir: &Path,
    name: &str,
    title: &str,
    delays: &[f64],
    rho_augmented: &[f64],
    theorem1_lhs: &[f64],
) -> Result<Vec<PathBuf>, PlotError> {
    let all: Vec<f64> = rho_augmented.iter().chain(theorem1_lhs).copied().filter(|v| v.is_finite()).collect();
    // Log only when the radii span more than two decades (and are all positive).
    let log_y = match style::extent(all.iter().copied()) {
        Some((lo, hi)) => lo > 0.0 && hi / lo > 100.0,
        None => false,
    };
    let markers = delays.len() <= 60;
    let mut curves = vec![
        Curve {
            markers,
            ..Curve::line(
                "augmented closed loop ρ".into(),
                style::segments(delays, rho_augmented, log_y),
                style::color(0),
                3,
                false,
            )
        },
        Curve {
            markers,
            ..Curve::line(
                "Theorem 1 LHS (its condition: < 1)".into(),
                style::segments(delays, theorem1_lhs, log_y),
                style::color(1),
                3,
                true,
            )
        },
    ];
    // where the radius first reaches 1: the largest delay before it is the last one certified
    if let Some((d, r)) = delays.iter().zip(rho_augmented).find(|(_, r)| **r >= 1.0) {
        curves.push(Curve {
            markers: true,
            width: 5,
            ..Curve::line(format!("ρ reaches 1 at τ = {d}"), vec![vec![(*d, *r)]], RGBColor(214, 39, 40), 5, false)
        });
    }
    if let Some(c) = reference_curve(1.0, "ρ = 1", &[Series::new("", delays.to_vec(), vec![1.0; delays.len()])], log_y)
    {
        curves.push(c);
    }
    let mut panel = Panel::new("uniform delay τ on every link [steps]", "spectral radius ρ [-]", curves, log_y);
    panel.shade_below = Some((1.0, RGBAColor(44, 160, 44, 0.10)));
    // Disagreement bands, half the smallest spacing to each side.
    let mut xs: Vec<f64> = delays.iter().copied().filter(|d| d.is_finite()).collect();
    xs.sort_by(f64::total_cmp);
    let half = xs.windows(2).map(|w| w[1] - w[0]).filter(|d| *d > 0.0).fold(f64::INFINITY, f64::min);
    let half = if half.is_finite() { half / 2.0 } else { 0.5 };
    for ((&d, &a), &t) in delays.iter().zip(rho_augmented).zip(theorem1_lhs) {
        if d.is_finite() && a.is_finite() && t.is_finite() && (a < 1.0) != (t < 1.0) {
            panel.bands.push((d - half, d + half));
        }
    }
    let mut extra = vec![("ρ < 1 (stable)".to_string(), Mark::Patch(RGBAColor(44, 160, 44, 0.25)))];
    if !panel.bands.is_empty() {
        extra.push(("verdicts disagree".to_string(), Mark::Patch(panel.band_color)));
    }
    let fig = LineChart { title, panel, extra_legend: extra };
    write_figure(dir, name, &fig)
}
