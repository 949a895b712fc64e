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
    /// The score of every external sensor-node (none in an all-Rust run, and then not written).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub external_nodes: Vec<ExternalScore>,
}

/// The score of one external sensor-node (`launch --external-node I`, [`super::referee`]):
/// every estimate it published against the reference filter's step from the same inputs.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ExternalScore {
    pub sensor: usize,
    /// Steps scored (every step of a completed run).
    pub steps: u64,
    /// The largest deviation over the steps, `max_a |xhat_i(k)_a - ref_i(k)_a|` (infinite for a
    /// non-finite estimate), and the first step where it was reached (0: no step scored).
    pub max_deviation: f64,
    pub max_deviation_step: u64,
    /// Every estimate equal to the reference's, bit for bit.
    pub bit_identical: bool,
    /// The first step whose estimate is not bit for bit the reference's.
    pub first_difference_step: Option<u64>,
    /// The deviation allowed (`--external-tolerance`) and the first step past it.
    pub tolerance: f64,
    pub first_deviating_step: Option<u64>,
    pub within_tolerance: bool,
    /// Mean over the steps of the sensor's squared error `|xhat_i(k) - x(k)|^2 / 6`; the same for
    /// the reference filter's estimates (what the Rust node computes from the same inputs); and
    /// the mean over the Rust sensor-nodes of the run.
    pub mse: f64,
    pub reference_mse: f64,
    pub rust_nodes_mse: f64,
    /// Step latency: from the supervisor's beacon of step k to its receipt of this node's
    /// estimate of step k; beside it the same over every Rust sensor-node of the run.
    pub step_latency_us: Percentiles,
    pub rust_step_latency_us: Percentiles,
}
