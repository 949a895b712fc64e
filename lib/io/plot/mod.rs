//! Figures for delaytrack: plain data in, `NAME.png` + `NAME.svg` out.
//!
//! Every public function writes one figure twice, as a `WIDTH` x `HEIGHT` PNG and as an SVG of the
//! same size, into `dir` (created if missing), and returns the two paths written.
//!
//! - [`line_chart`]: several series against one x axis, optionally log-y, optional reference line
//!   (the MC mean squared error of paper Fig. 3 left, method comparisons).
//! - [`state_errors`]: the six state errors `x - xhat` of one sensor against step (Fig. 3 middle).
//! - [`path_3d`]: the target path, the sensors and the links in 3-D (Fig. 3 right).
//! - [`network_graph`]: the sensor network with both directions' link delays.
//! - [`stability_vs_delay`]: spectral radii against a uniform delay (Theorem 1 vs. augmented loop).
//! - [`plot_output_dir`]: reads a simulation output folder and draws every figure it can.
//!
//! Text is rendered with DejaVu Sans (from the `dejavu` crate), registered once with plotters'
//! `ab_glyph` font table, so no system font library (fontconfig, freetype) is needed. Greek
//! letters, `²`, `⊗`, `→` and superscripts render; combining accents (`τ̄`, `x̂`) do not (plotters'
//! glyph placement ignores them, so the accent lands after the letter in the PNG): write
//! "max delay" rather than `τ̄` in titles and labels. Nothing here prints or panics on bad
//! input: every failure is a [`PlotError`].
//!
//! Chart curves are stroked by `style::stroke` (in the PNG, an anti-aliased line of even width
//! from each pixel's distance to the polyline; in the SVG, one native path per curve), not by
//! plotters' wide lines, which a noisy, dense curve breaks into dots and dashes; dashed curves
//! use one dash pattern (`style::DASH`) in the plot and in the legend.

mod charts;
mod output_dir;
mod spatial;
mod style;
#[cfg(test)]
mod tests;

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use plotters::coord::Shift;
use plotters::prelude::*;

pub use charts::{category_chart, line_chart, stability_vs_delay, state_errors};
pub use output_dir::plot_output_dir;
pub use spatial::{network_graph, network_graph_with_layout, path_3d, GraphLayout};

/// Width of every figure, in pixels (PNG) or user units (SVG).
pub const WIDTH: u32 = 1200;
/// Height of every figure, in pixels (PNG) or user units (SVG).
pub const HEIGHT: u32 = 800;

/// One named curve: `y[k]` against `x[k]`. Extra points of the longer vector are ignored; points
/// that are not finite (or not positive on a log axis) are left out and break the line there.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Series {
    pub label: String,
    pub x: Vec<f64>,
    pub y: Vec<f64>,
    /// The palette colour of series `i` instead of its own place (a line drawn for another).
    pub color: Option<usize>,
    /// Dashed instead of solid.
    pub dashed: bool,
    /// A marker on every point.
    pub markers: bool,
    /// Half-widths of the 95% intervals, paired by index with `y` (empty: none), drawn as
    /// whiskers (on a log axis an interval reaching 0 or below runs to the axis' bottom).
    pub ci95: Vec<f64>,
    /// Each point as a bar (from the axis' bottom) instead of a line.
    pub bars: bool,
}

impl Series {
    pub fn new(label: impl Into<String>, x: Vec<f64>, y: Vec<f64>) -> Self {
        Self { label: label.into(), x, y, ..Default::default() }
    }

    /// Drawn in the palette colour of series `i`.
    pub fn colored(self, i: usize) -> Self {
        Self { color: Some(i), ..self }
    }

    /// Drawn dashed.
    pub fn dashed(self) -> Self {
        Self { dashed: true, ..self }
    }

    /// A marker on every point, with the 95% interval half-widths `ci95`.
    pub fn with_intervals(self, ci95: Vec<f64>) -> Self {
        Self { markers: true, ci95, ..self }
    }

    /// Each point as a bar.
    pub fn as_bars(self) -> Self {
        Self { bars: true, ..self }
    }
}

/// Everything that can go wrong while reading data or drawing a figure.
#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    /// Reading or writing a file failed.
    #[error(transparent)]
    Io(#[from] crate::error::IoError),
    /// `file` is malformed at `line` (1-based; 0 when the whole file is at fault).
    #[error("{}:{line}: {msg}", file.display())]
    Parse { file: PathBuf, line: usize, msg: String },
    /// The drawing library failed, or the figure's inputs cannot be drawn.
    #[error("drawing failed: {0}")]
    Draw(String),
}

impl PlotError {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        PlotError::Io(crate::error::IoError::new(path, source))
    }
}

/// Converts a plotters error into [`PlotError::Draw`].
pub(crate) fn draw_err<E: std::error::Error + Send + Sync>(e: DrawingAreaErrorKind<E>) -> PlotError {
    PlotError::Draw(e.to_string())
}

/// The font family every figure uses; DejaVu Sans is registered under it.
pub(crate) const FONT: &str = "sans-serif";

/// Registers DejaVu Sans (normal and bold) with plotters, once per process.
fn ensure_font() -> Result<(), PlotError> {
    static REGISTERED: OnceLock<Result<(), String>> = OnceLock::new();
    REGISTERED
        .get_or_init(|| {
            plotters::style::register_font(FONT, FontStyle::Normal, dejavu::sans::regular())
                .map_err(|_| "the embedded DejaVu Sans font is not a valid TrueType font")?;
            plotters::style::register_font(FONT, FontStyle::Bold, dejavu::sans::bold())
                .map_err(|_| "the embedded DejaVu Sans Bold font is not a valid TrueType font")?;
            Ok(())
        })
        .clone()
        .map_err(PlotError::Draw)
}

/// A figure that can draw itself on any plotters backend.
pub(crate) trait Figure {
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<(), PlotError>;
}

/// Draws `fig` into `dir/NAME.png` and `dir/NAME.svg`; returns both paths.
///
/// Both backends render into memory first, so a failed draw leaves no half-written file and
/// plotters never gets the chance to panic while saving.
pub(crate) fn write_figure(dir: &Path, name: &str, fig: &impl Figure) -> Result<Vec<PathBuf>, PlotError> {
    ensure_font()?;
    if name.is_empty() || name.contains(['/', '\\']) || name == "." || name == ".." {
        return Err(PlotError::io(
            dir.join(name),
            std::io::Error::new(
                std::io::ErrorKind::InvalidInput,
                "figure name must be a plain file stem such as \"mse\"",
            ),
        ));
    }
    std::fs::create_dir_all(dir).map_err(|e| PlotError::io(dir, e))?;

    let mut rgb = vec![255u8; (WIDTH * HEIGHT * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut rgb, (WIDTH, HEIGHT)).into_drawing_area();
        root.fill(&WHITE).map_err(draw_err)?;
        fig.draw(&root)?;
        root.present().map_err(draw_err)?;
    }
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (WIDTH, HEIGHT)).into_drawing_area();
        root.fill(&WHITE).map_err(draw_err)?;
        fig.draw(&root)?;
        root.present().map_err(draw_err)?;
    }

    let png_path = dir.join(format!("{name}.png"));
    write_png(&png_path, &rgb)?;
    let svg_path = dir.join(format!("{name}.svg"));
    std::fs::write(&svg_path, svg).map_err(|e| PlotError::io(&svg_path, e))?;
    Ok(vec![png_path, svg_path])
}

fn write_png(path: &Path, rgb: &[u8]) -> Result<(), PlotError> {
    let to_err = |e: png::EncodingError| match e {
        png::EncodingError::IoError(io) => PlotError::io(path, io),
        other => PlotError::Draw(format!("PNG encoding of {}: {other}", path.display())),
    };
    let file = std::fs::File::create(path).map_err(|e| PlotError::io(path, e))?;
    let mut encoder = png::Encoder::new(std::io::BufWriter::new(file), WIDTH, HEIGHT);
    encoder.set_color(png::ColorType::Rgb);
    encoder.set_depth(png::BitDepth::Eight);
    let mut writer = encoder.write_header().map_err(to_err)?;
    writer.write_image_data(rgb).map_err(to_err)?;
    writer.finish().map_err(to_err)
}
