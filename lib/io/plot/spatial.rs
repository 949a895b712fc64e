//! Figures in space: [`path_3d`] and [`network_graph`].

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

use super::style::{self, Mark};
use super::{draw_err, write_figure, Figure, PlotError};

/// Each undirected edge once, as `(i, j)` with `i < j`; self-loops and indices `>= n` dropped.
fn undirected(edges: &[[usize; 2]], n: usize) -> Vec<(usize, usize)> {
    edges
        .iter()
        .filter(|e| e[0] != e[1] && e[0] < n && e[1] < n)
        .map(|e| (e[0].min(e[1]), e[0].max(e[1])))
        .collect::<BTreeSet<_>>()
        .into_iter()
        .collect()
}

fn finite3(p: &[f64; 3]) -> bool {
    p.iter().all(|v| v.is_finite())
}

/// Azimuth (yaw) of the 3-D view, in radians.
const YAW: f64 = 0.75;
/// Elevation (pitch) of the 3-D view, in radians.
const PITCH: f64 = 0.32;

struct Path3d<'a> {
    title: &'a str,
    sensors: &'a [[f64; 3]],
    edges: &'a [[usize; 2]],
    truth: &'a [[f64; 3]],
}

impl Figure for Path3d<'_> {
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<(), PlotError> {
        let body = style::with_title(root, self.title)?;
        let path: Vec<[f64; 3]> = self.truth.iter().copied().filter(finite3).collect();
        let legend = vec![
            ("target path".to_string(), Mark::Line(BLACK, 3)),
            ("final position".to_string(), Mark::Dot(BLACK, 12)),
            ("start".to_string(), Mark::Ring(BLACK, 8)),
            ("sensors (index)".to_string(), Mark::Dot(style::SENSOR, 9)),
            ("network links".to_string(), Mark::Line(style::LINK, 2)),
            ("shadow on the floor".to_string(), Mark::Line(RGBColor(200, 200, 200), 2)),
        ];
        let plot = style::plot_and_legend(&body, &legend)?;

        let all = || self.sensors.iter().filter(|p| finite3(p)).chain(path.iter());
        let axis = |k: usize| {
            let (lo, hi) = style::extent(all().map(|p| p[k])).unwrap_or((0.0, 1.0));
            style::lin_axis(lo, hi, 0.06, 5)
        };
        // Plot axes: x = px, y (vertical) = pz, z = py.
        let (ax, ay, az) = (axis(0), axis(2), axis(1));
        let mut chart = ChartBuilder::on(&plot)
            .margin(30)
            .build_cartesian_3d(ax.range.clone(), ay.range.clone(), az.range.clone())
            .map_err(draw_err)?;
        chart.with_projection(|mut pb| {
            pb.yaw = YAW;
            pb.pitch = PITCH;
            pb.scale = 0.86;
            pb.into_matrix()
        });
        let (sx, sy, sz) = (ax.step, ay.step, az.step);
        let fx = move |v: &f64| style::lin_label(*v, sx);
        let fy = move |v: &f64| style::lin_label(*v, sy);
        let fz = move |v: &f64| style::lin_label(*v, sz);
        chart
            .configure_axes()
            .label_style(style::font(style::TICK_PX - 2.0))
            .x_formatter(&fx)
            .y_formatter(&fy)
            .z_formatter(&fz)
            .x_labels(ax.ticks.len().clamp(2, 7))
            .y_labels(ay.ticks.len().clamp(2, 7))
            .z_labels(az.ticks.len().clamp(2, 7))
            .light_grid_style(style::GRID_LIGHT)
            .bold_grid_style(style::GRID_BOLD)
            .max_light_lines(1)
            .axis_panel_style(RGBAColor(245, 245, 250, 1.0))
            .draw()
            .map_err(draw_err)?;

        let (x0, x1) = (ax.range.start, ax.range.end);
        let (y0, y1) = (ay.range.start, ay.range.end);
        let (z0, z1) = (az.range.start, az.range.end);
        let to3 = |p: &[f64; 3]| (p[0], p[2], p[1]);
        // Axis names, placed just outside the box edges that carry the tick labels.
        let desc = style::font(style::AXIS_DESC_PX - 2.0).pos(Pos::new(HPos::Center, VPos::Center));
        let gx = 0.32 * (z1 - z0);
        let gz = 0.32 * (x1 - x0);
        let names = [
            ("x [m]", ((x0 + x1) / 2.0, y0, z1 + gx)),
            ("y [m]", (x1 + gz, y0, (z0 + z1) / 2.0)),
            ("z [m]", (x0 - 0.22 * (x1 - x0), (y0 + y1) / 2.0, z1)),
        ];
        chart.draw_series(names.iter().map(|(t, c)| Text::new(t.to_string(), *c, desc.clone()))).map_err(draw_err)?;

        // Shadow of the path on the floor, and drop lines from the sensors to it.
        let shadow = RGBColor(200, 200, 200).stroke_width(2);
        chart.draw_series(LineSeries::new(path.iter().map(|p| (p[0], y0, p[1])), shadow)).map_err(draw_err)?;
        for p in self.sensors.iter().filter(|p| finite3(p)) {
            chart
                .draw_series(DashedLineSeries::new(
                    [(p[0], y0, p[1]), to3(p)],
                    6,
                    5,
                    RGBColor(230, 190, 140).stroke_width(1),
                ))
                .map_err(draw_err)?;
        }

        // Links.
        let n = self.sensors.len();
        for (i, j) in undirected(self.edges, n) {
            let (a, b) = (&self.sensors[i], &self.sensors[j]);
            if finite3(a) && finite3(b) {
                chart.draw_series(LineSeries::new([to3(a), to3(b)], style::LINK.stroke_width(2))).map_err(draw_err)?;
            }
        }

        // Target path, start and final position.
        chart.draw_series(LineSeries::new(path.iter().map(to3), BLACK.stroke_width(3))).map_err(draw_err)?;
        if let (Some(first), Some(last)) = (path.first(), path.last()) {
            chart
                .draw_series([
                    Circle::new(to3(first), 8, BLACK.stroke_width(3)),
                    Circle::new(to3(last), 12, BLACK.filled()),
                ])
                .map_err(draw_err)?;
        }

        // Sensors with their index.
        let label = style::bold(style::NOTE_PX + 1.0).pos(Pos::new(HPos::Left, VPos::Bottom));
        for (i, p) in self.sensors.iter().enumerate().filter(|(_, p)| finite3(p)) {
            chart
                .draw_series(std::iter::once(
                    EmptyElement::at(to3(p))
                        + Circle::new((0, 0), 9, style::SENSOR.filled())
                        + Circle::new((0, 0), 9, RGBColor(120, 60, 0).stroke_width(1))
                        + Text::new(i.to_string(), (9, -7), label.clone()),
                ))
                .map_err(draw_err)?;
        }
        self.sensor_inset(&plot)
    }
}

impl Path3d<'_> {
    /// An inset in the top-left corner of `plot`: the sensors and links seen from above (x-y),
    /// at their own scale, which the path's scale may shrink to a cluster in the 3-D view.
    fn sensor_inset<DB: DrawingBackend>(&self, plot: &DrawingArea<DB, Shift>) -> Result<(), PlotError> {
        let pts: Vec<&[f64; 3]> = self.sensors.iter().filter(|p| finite3(p)).collect();
        let (Some((x0, x1)), Some((y0, y1))) =
            (style::extent(pts.iter().map(|p| p[0])), style::extent(pts.iter().map(|p| p[1])))
        else {
            return Ok(());
        };
        let (w, h) = plot.dim_in_pixel();
        let side = (w.min(h) as f64 * 0.30) as u32;
        let inset = plot.clone().shrink((6, 6), (side, side));
        inset.fill(&WHITE).map_err(draw_err)?;
        let ax = style::lin_axis(x0, x1, 0.12, 3);
        let ay = style::lin_axis(y0, y1, 0.12, 3);
        let mut chart = ChartBuilder::on(&inset)
            .caption("sensors from above (x-y) [m]", style::font(style::TICK_PX - 2.0))
            .margin(6)
            .x_label_area_size(22)
            .y_label_area_size(40)
            .build_cartesian_2d(ax.range.clone(), ay.range.clone())
            .map_err(draw_err)?;
        let (sx, sy) = (ax.step, ay.step);
        let fx = move |v: &f64| style::lin_label(*v, sx);
        let fy = move |v: &f64| style::lin_label(*v, sy);
        chart
            .configure_mesh()
            .x_labels(4)
            .y_labels(4)
            .x_label_formatter(&fx)
            .y_label_formatter(&fy)
            .label_style(style::font(style::TICK_PX - 5.0))
            .light_line_style(WHITE)
            .bold_line_style(style::GRID_LIGHT)
            .draw()
            .map_err(draw_err)?;
        let n = self.sensors.len();
        for (i, j) in undirected(self.edges, n) {
            let (a, b) = (&self.sensors[i], &self.sensors[j]);
            if finite3(a) && finite3(b) {
                chart
                    .draw_series(LineSeries::new([(a[0], a[1]), (b[0], b[1])], style::LINK.stroke_width(2)))
                    .map_err(draw_err)?;
            }
        }
        let label = style::bold(style::NOTE_PX - 1.0).pos(Pos::new(HPos::Left, VPos::Bottom));
        for (i, p) in self.sensors.iter().enumerate().filter(|(_, p)| finite3(p)) {
            chart
                .draw_series(std::iter::once(
                    EmptyElement::at((p[0], p[1]))
                        + Circle::new((0, 0), 6, style::SENSOR.filled())
                        + Text::new(i.to_string(), (6, -5), label.clone()),
                ))
                .map_err(draw_err)?;
        }
        inset
            .draw(&Rectangle::new([(0, 0), (side as i32 - 1, side as i32 - 1)], BLACK.stroke_width(1)))
            .map_err(draw_err)?;
        Ok(())
    }
}

/// 3-D view (fixed azimuth and elevation; z up) of the target path (black line, hollow circle at
/// the start, big black dot at the final position), the sensors (orange dots labelled by index)
/// and the network links (grey lines) (paper Fig. 3, right). Non-finite points are skipped.
pub fn path_3d(
    dir: &Path,
    name: &str,
    title: &str,
    sensors: &[[f64; 3]],
    edges: &[[usize; 2]],
    truth: &[[f64; 3]],
) -> Result<Vec<PathBuf>, PlotError> {
    write_figure(dir, name, &Path3d { title, sensors, edges, truth })
}

/// Where [`network_graph_with_layout`] puts the sensors.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum GraphLayout {
    /// At their (x, y) positions, with axes in metres; falls back to `Circular` when positions
    /// are missing, not finite, or all at the same (x, y).
    #[default]
    Positions,
    /// Evenly on a circle, sensor 0 at the top, indices increasing clockwise; no axes.
    Circular,
}

struct Network<'a> {
    title: &'a str,
    positions: &'a [[f64; 3]],
    edges: &'a [[usize; 2]],
    delays: &'a [Vec<usize>],
    layout: GraphLayout,
}

impl Network<'_> {
    /// Sensors are the positions given; without positions, the rows of `delays`; without
    /// either, the indices named by the edges (at most 1000).
    fn node_count(&self) -> usize {
        if !self.positions.is_empty() {
            return self.positions.len();
        }
        if !self.delays.is_empty() {
            return self.delays.len();
        }
        self.edges.iter().map(|e| e[0].max(e[1]).saturating_add(1)).max().unwrap_or(0).min(1000)
    }

    /// Node coordinates and whether they are real positions (metres).
    fn layout(&self, n: usize) -> (Vec<(f64, f64)>, bool) {
        let usable = n <= self.positions.len()
            && self.positions[..n].iter().all(|p| p[0].is_finite() && p[1].is_finite())
            && style::extent(self.positions[..n].iter().map(|p| p[0]))
                .zip(style::extent(self.positions[..n].iter().map(|p| p[1])))
                .is_some_and(|((a, b), (c, d))| b - a > 0.0 || d - c > 0.0);
        if self.layout == GraphLayout::Positions && usable {
            return (self.positions[..n].iter().map(|p| (p[0], p[1])).collect(), true);
        }
        let pts = (0..n)
            .map(|k| {
                let a = std::f64::consts::FRAC_PI_2 - std::f64::consts::TAU * k as f64 / n.max(1) as f64;
                (a.cos(), a.sin())
            })
            .collect();
        (pts, false)
    }

    fn delay(&self, to: usize, from: usize) -> String {
        self.delays.get(to).and_then(|row| row.get(from)).map_or_else(|| "?".to_string(), |d| d.to_string())
    }

    /// The label of link `i`–`j` (`i < j`): `"delay j->i / delay i->j"`, or one number when the
    /// two are equal.
    fn label(&self, i: usize, j: usize) -> String {
        let (a, b) = (self.delay(i, j), self.delay(j, i));
        if a == b {
            a
        } else {
            format!("{a} / {b}")
        }
    }
}

impl Figure for Network<'_> {
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<(), PlotError> {
        let body = style::with_title(root, self.title)?;
        let mut legend = legend_entries();
        // Room for the notes drawn only when a label was left out or a link runs behind a sensor.
        let notes = link_notes(true, &[(10, 11, 12)]);
        let labels: Vec<&str> = legend.iter().chain(&notes).map(|(l, _)| l.as_str()).collect();
        let lw = style::legend_width(&body, &labels, 170);
        let (bw, _) = body.dim_in_pixel();
        let (plot, side) = body.split_horizontally(bw - lw);
        let n = self.node_count();
        if n == 0 {
            style::draw_legend(&side.margin(0, 0, 0, 12), &legend, 20)?;
            return style::no_data(&plot);
        }
        let (pts, metric) = self.layout(n);

        // Equal scale on both axes, with room for the node discs and labels.
        let (w, h) = plot.dim_in_pixel();
        let margin = 20u32;
        let (lx, ly) = if metric { (80u32, 60u32) } else { (0, 0) };
        let pw = w.saturating_sub(lx + 2 * margin + 8).max(50) as f64;
        let ph = h.saturating_sub(ly + 2 * margin + 8).max(50) as f64;
        let (xa, xb) = style::extent(pts.iter().map(|p| p.0)).unwrap_or((0.0, 1.0));
        let (ya, yb) = style::extent(pts.iter().map(|p| p.1)).unwrap_or((0.0, 1.0));
        let room = 70.0;
        let scale = ((pw - 2.0 * room) / (xb - xa).max(1e-12)).min((ph - 2.0 * room) / (yb - ya).max(1e-12)).max(1e-12);
        let (cx, cy) = ((xa + xb) / 2.0, (ya + yb) / 2.0);
        let (hx, hy) = (pw / 2.0 / scale, ph / 2.0 / scale);
        let xr = style::lin_axis(cx - hx, cx + hx, 0.0, 8);
        let yr = style::lin_axis(cy - hy, cy + hy, 0.0, 6);

        let mut chart = ChartBuilder::on(&plot)
            .margin(margin)
            .x_label_area_size(ly)
            .y_label_area_size(lx)
            .build_cartesian_2d(style::lin_coord(&xr), style::lin_coord(&yr))
            .map_err(draw_err)?;
        if metric {
            let (sx, sy) = (xr.step, yr.step);
            let fx = move |v: &f64| style::lin_label(*v, sx);
            let fy = move |v: &f64| style::lin_label(*v, sy);
            chart
                .configure_mesh()
                .x_desc("x [m]")
                .y_desc("y [m]")
                .axis_desc_style(style::font(style::AXIS_DESC_PX))
                .label_style(style::font(style::TICK_PX))
                .x_label_formatter(&fx)
                .y_label_formatter(&fy)
                .bold_line_style(RGBColor(235, 235, 235))
                .light_line_style(TRANSPARENT)
                .draw()
                .map_err(draw_err)?;
        }

        let edges = undirected(self.edges, n);
        for &(i, j) in &edges {
            chart.draw_series(LineSeries::new([pts[i], pts[j]], style::LINK.stroke_width(3))).map_err(draw_err)?;
        }

        // Delay labels: boxed, on their own link (the line passes behind the box) or just beside
        // it, never over another label or a sensor (`place_labels`); a link left without room
        // gets no label, and the legend says where its delays are.
        let note = style::font(style::NOTE_PX + 1.0).pos(Pos::new(HPos::Center, VPos::Center));
        let area = chart.plotting_area().strip_coord_spec();
        let base = area.get_base_pixel();
        let px = |p: (f64, f64)| {
            let (a, b) = chart.backend_coord(&p);
            (f64::from(a - base.0), f64::from(b - base.1))
        };
        let texts: Vec<String> = edges.iter().map(|&(i, j)| self.label(i, j)).collect();
        let sizes: Vec<(f64, f64)> = texts
            .iter()
            .map(|t| {
                plot.estimate_text_size(t, &note)
                    .map(|(a, b)| (a as f64 + 12.0, b as f64 + 8.0))
                    .unwrap_or((72.0, 26.0))
            })
            .collect();
        let segs: Vec<PixelSegment> = edges.iter().map(|&(i, j)| (px(pts[i]), px(pts[j]))).collect();
        let discs: Vec<(f64, f64)> = pts.iter().map(|&p| px(p)).collect();
        let placed = place_labels(&segs, &sizes, &discs, 20.0);
        for (e, c) in placed.iter().enumerate() {
            let Some(c) = *c else { continue };
            let b = centred_box(c, sizes[e]);
            let corners = [(b.0.round() as i32, b.1.round() as i32), (b.2.round() as i32, b.3.round() as i32)];
            area.draw(&Rectangle::new(corners, WHITE.filled())).map_err(draw_err)?;
            area.draw(&Rectangle::new(corners, style::LINK.stroke_width(1))).map_err(draw_err)?;
            let at = (c.0.round() as i32, c.1.round() as i32 + 1);
            area.draw(&Text::new(texts[e].clone(), at, note.clone())).map_err(draw_err)?;
        }
        let behind = links_behind_sensors(&edges, &segs, &discs, 17.0);
        legend.extend(link_notes(placed.iter().any(Option::is_none), &behind));
        style::draw_legend(&side.margin(0, 0, 0, 12), &legend, 20)?;

        let label = style::bold(style::NOTE_PX + 2.0).pos(Pos::new(HPos::Center, VPos::Center));
        for (i, p) in pts.iter().enumerate() {
            chart
                .draw_series(std::iter::once(
                    EmptyElement::at(*p)
                        + Circle::new((0, 0), 17, style::SENSOR.filled())
                        + Circle::new((0, 0), 17, RGBColor(120, 60, 0).stroke_width(2))
                        + Text::new(i.to_string(), (1, 2), label.clone()),
                ))
                .map_err(draw_err)?;
        }
        Ok(())
    }
}

/// The network legend's fixed entries.
fn legend_entries() -> Vec<(String, Mark)> {
    vec![
        ("sensor (index)".to_string(), Mark::Dot(style::SENSOR, 12)),
        ("link i–j, i < j".to_string(), Mark::Line(style::LINK, 3)),
        ("label on a link, in steps:".to_string(), Mark::Note),
        ("   delay j→i / delay i→j,".to_string(), Mark::Note),
        ("   one number if equal".to_string(), Mark::Note),
    ]
}

/// The legend's notes on the links: where the delays of links left without a label are (when
/// `unlabelled`), and each link whose line runs under another sensor's disc (`behind`, as
/// `(i, j, k)`), so it is not read as two links through that sensor.
fn link_notes(unlabelled: bool, behind: &[(usize, usize, usize)]) -> Vec<(String, Mark)> {
    let mut notes = Vec::new();
    if unlabelled {
        notes.push(("links without a label:".to_string(), Mark::Note));
        notes.push(("   delays in scenario.json".to_string(), Mark::Note));
    }
    if !behind.is_empty() {
        notes.push(("links drawn behind a sensor:".to_string(), Mark::Note));
        notes.extend(behind.iter().map(|(i, j, k)| (format!("   {i}–{j} behind sensor {k}"), Mark::Note)));
    }
    notes
}

/// The sensor network at the sensors' (x, y) positions (see [`network_graph_with_layout`]).
pub fn network_graph(
    dir: &Path,
    name: &str,
    title: &str,
    positions: &[[f64; 3]],
    edges: &[[usize; 2]],
    delays: &[Vec<usize>],
) -> Result<Vec<PathBuf>, PlotError> {
    network_graph_with_layout(dir, name, title, positions, edges, delays, GraphLayout::Positions)
}

/// The sensor network: sensors as labelled orange discs, each undirected edge drawn once, and
/// on it (near its midpoint where there is room) both directions' delays as `"a / b"`, where for
/// the edge `i–j` with `i < j` `a = delays[i][j]` (the delay of `j -> i`) and `b = delays[j][i]`
/// (of `i -> j`), in steps (`?` where `delays` has no entry), or just `"a"` when `a == b`. Where
/// links crowd so that a label fits neither on nor beside its own link without covering another
/// label or a sensor, the link is left unlabelled and the legend points to `scenario.json`,
/// which holds every delay.
#[allow(clippy::too_many_arguments)]
pub fn network_graph_with_layout(
    dir: &Path,
    name: &str,
    title: &str,
    positions: &[[f64; 3]],
    edges: &[[usize; 2]],
    delays: &[Vec<usize>],
    layout: GraphLayout,
) -> Result<Vec<PathBuf>, PlotError> {
    write_figure(dir, name, &Network { title, positions, edges, delays, layout })
}

/// The links `(i, j)` of `edges` (pixel lines `segs`) that pass within `radius` of the disc
/// centre of a sensor `k` other than their ends (`discs`), as `(i, j, k)`.
pub(crate) fn links_behind_sensors(
    edges: &[(usize, usize)],
    segs: &[PixelSegment],
    discs: &[(f64, f64)],
    radius: f64,
) -> Vec<(usize, usize, usize)> {
    let dist = |(p, q): PixelSegment, c: (f64, f64)| {
        let (dx, dy) = (q.0 - p.0, q.1 - p.1);
        let len2 = dx * dx + dy * dy;
        let t = if len2 > 0.0 { (((c.0 - p.0) * dx + (c.1 - p.1) * dy) / len2).clamp(0.0, 1.0) } else { 0.0 };
        ((p.0 + t * dx - c.0).powi(2) + (p.1 + t * dy - c.1).powi(2)).sqrt()
    };
    let mut out = Vec::new();
    for (&(i, j), &s) in edges.iter().zip(segs) {
        for (k, &c) in discs.iter().enumerate() {
            if k != i && k != j && dist(s, c) < radius {
                out.push((i, j, k));
            }
        }
    }
    out
}

/// A line between two pixel positions.
pub(crate) type PixelSegment = ((f64, f64), (f64, f64));

/// A label box in pixels: `(x0, y0, x1, y1)`.
pub(crate) type PixelBox = (f64, f64, f64, f64);

/// The box of size `(w, h)` centred on `c`.
pub(crate) fn centred_box(c: (f64, f64), (w, h): (f64, f64)) -> PixelBox {
    (c.0 - w / 2.0, c.1 - h / 2.0, c.0 + w / 2.0, c.1 + h / 2.0)
}

/// Whether two boxes share some area (touching edges do not count).
pub(crate) fn boxes_overlap(a: PixelBox, b: PixelBox) -> bool {
    a.0 < b.2 && b.0 < a.2 && a.1 < b.3 && b.1 < a.3
}

/// Whether the segment `p`-`q` passes through the box `b` (Liang-Barsky clipping).
pub(crate) fn segment_crosses(p: (f64, f64), q: (f64, f64), b: PixelBox) -> bool {
    let (dx, dy) = (q.0 - p.0, q.1 - p.1);
    let (mut lo, mut hi) = (0.0f64, 1.0f64);
    for (den, num) in [(-dx, p.0 - b.0), (dx, b.2 - p.0), (-dy, p.1 - b.1), (dy, b.3 - p.1)] {
        if den == 0.0 {
            if num < 0.0 {
                return false;
            }
        } else {
            let t = num / den;
            if den < 0.0 {
                lo = lo.max(t);
            } else {
                hi = hi.min(t);
            }
        }
    }
    lo <= hi
}

/// Gap between a label set beside its link and the link, in pixels.
const BESIDE_GAP: f64 = 2.0;
/// A label beside its link keeps every other link at least this far from its box, in pixels,
/// so that its own link is the one it reads with.
const BESIDE_CLEAR: f64 = 10.0;

/// Where each link's label goes, in pixels: `segs[e]` is link `e` (end points), `sizes[e]` its
/// label box (width, height), `discs` the sensor centres (radius `r`). Returns per link the
/// centre of its box, or `None` when the label is left out.
///
/// A label sits on its own link (the line passes behind the box) at one of several fractions
/// along it, from the midpoint outwards, or, failing that, just beside it (`BESIDE_GAP` pixels
/// off the line) where no other link comes within `BESIDE_CLEAR` pixels, so every label reads
/// as its own link's. It never
/// overlaps a label already placed or a sensor disc; among the places left, the one crossing
/// the fewest other links and nearest the midpoint wins. Shortest links are placed first (they
/// have the least room). A link with no such place gets no label: in a dense network a label
/// floating between links would name the wrong one.
pub(crate) fn place_labels(
    segs: &[PixelSegment],
    sizes: &[(f64, f64)],
    discs: &[(f64, f64)],
    r: f64,
) -> Vec<Option<(f64, f64)>> {
    let len = |e: usize| {
        let (p, q) = segs[e];
        (q.0 - p.0).hypot(q.1 - p.1)
    };
    let mut order: Vec<usize> = (0..segs.len()).collect();
    order.sort_by(|&a, &b| len(a).total_cmp(&len(b)));
    let mut out = vec![None; segs.len()];
    let mut boxes: Vec<PixelBox> = Vec::new();
    for e in order {
        let ((x0, y0), (x1, y1)) = segs[e];
        let (w, h) = sizes[e];
        let l = len(e).max(1e-9);
        let normal = (-(y1 - y0) / l, (x1 - x0) / l);
        // centre distance at which the box just clears the line
        let clear = w * 0.5 * normal.0.abs() + h * 0.5 * normal.1.abs() + BESIDE_GAP;
        let mut best: Option<(f64, (f64, f64))> = None;
        for shift in [0.0, 1.0, -1.0] {
            let off = (normal.0 * shift * clear, normal.1 * shift * clear);
            for (rank, t) in [0.5, 0.42, 0.58, 0.34, 0.66, 0.27, 0.73, 0.2, 0.8].into_iter().enumerate() {
                let c = (x0 + t * (x1 - x0) + off.0, y0 + t * (y1 - y0) + off.1);
                let b = centred_box(c, (w, h));
                if boxes.iter().any(|&o| boxes_overlap(b, o))
                    || discs.iter().any(|&(dx, dy)| boxes_overlap(b, (dx - r, dy - r, dx + r, dy + r)))
                {
                    continue;
                }
                // beside its link, no other link may come within BESIDE_CLEAR of the box
                let reach = if shift == 0.0 { 0.0 } else { BESIDE_CLEAR };
                let near = (b.0 - reach, b.1 - reach, b.2 + reach, b.3 + reach);
                let others =
                    segs.iter().enumerate().filter(|&(f, &(p, q))| f != e && segment_crosses(p, q, near)).count();
                if shift != 0.0 && others > 0 {
                    continue;
                }
                let cost = others as f64 * 100.0 + shift.abs() * 20.0 + rank as f64;
                if best.is_none_or(|(bc, _)| cost < bc) {
                    best = Some((cost, c));
                }
            }
        }
        if let Some((_, c)) = best {
            boxes.push(centred_box(c, (w, h)));
            out[e] = Some(c);
        }
    }
    out
}

#[cfg(test)]
mod label_tests {
    use super::{boxes_overlap, centred_box, place_labels};

    /// Two links that run 12 px apart and side by side: their midpoint labels (60 x 24 px) would
    /// overlap; the placed boxes overlap neither each other nor a sensor disc, and a lone link
    /// keeps its label at the midpoint, on the line.
    #[test]
    fn labels_of_close_links_do_not_overlap() {
        let segs = [((0.0, 0.0), (300.0, 0.0)), ((0.0, 12.0), (300.0, 12.0)), ((500.0, 0.0), (500.0, 300.0))];
        let sizes = [(60.0, 24.0); 3];
        let discs = [(0.0, 0.0), (300.0, 0.0), (0.0, 12.0), (300.0, 12.0), (500.0, 0.0), (500.0, 300.0)];
        let placed = place_labels(&segs, &sizes, &discs, 20.0);
        let rect = |e: usize| centred_box(placed[e].expect("placed"), sizes[e]);
        assert!(!boxes_overlap(rect(0), rect(1)), "{placed:?}");
        for e in 0..3 {
            for &(x, y) in &discs {
                assert!(
                    !boxes_overlap(rect(e), (x - 20.0, y - 20.0, x + 20.0, y + 20.0)),
                    "label {e} on a sensor: {placed:?}"
                );
            }
        }
        assert_eq!(placed[2], Some((500.0, 150.0)));
    }
}
