//! Files and figures: the CSV and JSON files every command writes and reads, the ownership of an
//! output folder, and the figures (PNG and SVG) drawn from those files.

pub mod output;
#[cfg(feature = "plot")]
pub mod plot;
