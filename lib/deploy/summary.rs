//! `summary.json` of a deployment run: one typed struct, written by the supervisor and read back
//! by the launcher (and by tests) with serde.

use serde::{Deserialize, Serialize};

use super::histogram::Percentiles;
use super::Mode;

/// Latency of each hop, send to receive.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct HopLatencies {
    /// supervisor -> sensor-node (beacon).
    pub beacon: Percentiles,
    /// sensor-node -> link emulator (estimate).
    pub estimate_to_emulator: Percentiles,
    /// sensor-node -> supervisor (estimate).
    pub estimate_to_supervisor: Percentiles,
    /// link emulator -> sensor-node (released estimate).
    pub link: Percentiles,
    /// All hops together.
    pub all: Percentiles,
}

/// `summary.json` of a deployment run.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct DeploymentSummary {
    pub scenario: String,
    pub gains_method: String,
    pub mode: Mode,
    pub n_sensors: usize,
    /// Processes of the deployment (supervisor, link emulator, one sensor-node per sensor).
    pub processes: usize,
    pub steps: u64,
    /// Real-time mode: the tick period.
    pub period_ms: Option<f64>,
    /// Wall-clock time from the first beacon to the last estimate.
    pub wall_s: f64,
    pub steps_per_second: f64,
    pub latency_us: HopLatencies,
    /// Real-time mode: release time minus due time of every link release.
    pub release_lateness_us: Option<Percentiles>,
    /// Real-time mode: ticks published more than one period late (the sensors were behind).
    pub ticks_late: u64,
    /// Samples lost (gaps in stamps or sequence numbers), over every process. Must be 0.
    pub lost: u64,
    /// Samples out of order, over every process. Must be 0.
    pub out_of_order: u64,
    /// Data found by the wait-slice safety net without a pending notification, over every
    /// process (a lost wake-up; expected 0).
    pub recovered_wakeups: u64,
    /// Waits interrupted by a signal other than a stop request and retried, over every process.
    pub interrupted_waits: u64,
    pub steady_state_mse: f64,
    pub final_mse: f64,
}
