//! delaytrack: delay-tolerant distributed target tracking with linear TDOA measurements.
//!
//! The library is a house with floors (`docs/design.md` §5): each module imports only from its
//! own layer or the ones below, which `tests/architecture.rs` checks.
//!
//! 0. [`error`]: the one shape of a failed I/O at a path, shared by the error enums;
//! 1. [`math`]: the target's motion model (NCV, eq. 1-2), the sensor network, the linear TDOA
//!    measurement (eq. 5-7), the [`math::system::System`] they make, one sensor's delay-aware
//!    consensus filter (eq. 12-13, with its run-time fault detector), the gains and weights and
//!    their design, the predicted MSE, observability and Theorem 1 (dense and scalable), the
//!    information limit, the baselines, the design-time FDI setup and the named seed streams;
//! 2. [`run`]: the TOML scenario, its limits, validation and resolution, injected faults, link
//!    models, the in-process Monte Carlo simulator and the progress display;
//! 3. [`io`]: the CSV/JSON files every command writes and reads, and the figures (feature `plot`);
//! 4. [`deploy`]: the deployment, the same [`math::filter::SensorFilter::step`] in separate
//!    processes over iceoryx2 shared memory (scheduling, floors, observers, Zenoh hosts);
//! 5. [`commands`]: the work of each `delaytrack` subcommand;
//! 6. [`ui`]: its command line and the text it prints (`bins/delaytrack.rs` only parses,
//!    dispatches and maps errors); the terminal view of `watch` (feature `tui`).
//!
//! The mathematics knows nothing of scenario files, processes or shared memory; the deployment
//! needs no figures and no terminal (`--no-default-features` builds it without either).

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
