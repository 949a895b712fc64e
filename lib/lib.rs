//! delaytrack: delay-tolerant distributed target tracking with linear TDOA measurements.
//!
//! The library follows the pipeline of `docs/design.md`:
//!
//! - [`model`]: the target's motion model (NCV, eq. 1-2);
//! - [`network`]: the sensor graph, consensus weights and per-link delays (section II-C);
//! - [`measurement`]: the linear TDOA measurement (eq. 5-7) and its noise models;
//! - [`filter`]: one sensor's delay-aware consensus filter (eq. 12-13, with the erratum);
//! - [`gain`]: the feedback gains `K_i` (LMI, tuned, or read from a file);
//! - [`analysis`]: observability, closed-loop spectral radii, Theorem 1;
//! - [`fault`], [`fdi`]: injected measurement faults, and each sensor's local fault detection
//!   and isolation on its own innovations;
//! - [`scalable`], [`krylov`]: the same certificates for large networks, without dense matrices;
//! - [`scenario`]: the TOML scenario, its validation and resolution;
//! - [`link_model`]: per-sample delay variation, packet loss, hold or on-arrival processing;
//! - [`simulation`]: the in-process Monte Carlo simulator;
//! - [`output`]: the CSV/JSON files every command writes and reads;
//! - [`plot`]: the figures (PNG and SVG) drawn from those files;
//! - [`commands`]: the work of each `delaytrack` subcommand, and [`ui`]: its command line and
//!   the text it prints (`bins/delaytrack.rs` only parses, dispatches and maps errors);
//! - [`error`]: the one shape of a failed I/O at a path, shared by the error enums.
//!
//! The mathematics knows nothing of processes or shared memory; the deployment in [`ipc`] runs
//! the same [`filter::SensorFilter::step`] in separate processes.

// index loops over sensors and states read like the paper's sums
#![allow(clippy::needless_range_loop)]
// the paper's letters: F, H, K, W, Dbar, P, Q, R (for the whole crate: modules do not repeat it)
#![allow(non_snake_case)]

// links the system OpenBLAS/LAPACK that clarabel's SDP cones need
#[cfg(feature = "lmi")]
extern crate openblas_src;

pub mod commands;
pub mod deploy;
pub mod error;
pub mod io;
pub mod math;
pub mod run;
pub mod ui;
