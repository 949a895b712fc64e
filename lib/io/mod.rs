//! Files and figures: the CSV and JSON files every command writes and reads, the ownership of an
//! output folder, the figures (PNG and SVG) drawn from those files, and the MCAP recordings
//! (and live channels) of a run for Foxglove and the other tools that read MCAP, with the link
//! times of a launch merged in after the run.

pub mod link_times;
pub mod output;
#[cfg(feature = "plot")]
pub mod plot;
pub mod record;
pub mod record_merge;
