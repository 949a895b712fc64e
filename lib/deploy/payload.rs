//! The payloads of the deployment, defined once for every process (and documented for other
//! iceoryx2 clients in docs/deployment.md, section "Payloads").
//!
//! All are `#[repr(C)]`, [`ZeroCopySend`] and carry an explicit `type_name`, so any process (in
//! any language) that uses the same layout and name can open the services. Every payload (or,
//! for the two services whose size grows with the scenario, its iceoryx2 user header) starts
//! with the same four header fields: step stamp, sender, sequence number and the sender's
//! `CLOCK_MONOTONIC` send time in nanoseconds. Padding is explicit.
//!
//! Fixed-size: [`Estimate`], [`LinkSample`], [`Report`] (none depends on the sensor count; an
//! estimate and a link sample also carry one round's message of a peer of the literature,
//! [`PEER_VALUES`] numbers).
//! Sized from the scenario, with an iceoryx2 slice payload whose publisher reserves
//! `initial_max_slice_len` elements: the beacon (user header [`Beacon`], payload `[f64]`, every
//! measurement value of the step) and the monitor (user header [`Monitor`], payload
//! `[MonitorSensor]`, one entry per sensor).

use iceoryx2::prelude::*;

/// Sender id of the supervisor.
pub const SUPERVISOR_ID: u32 = 0xFFFF_FFFE;
/// Sender id of the link emulator.
pub const EMULATOR_ID: u32 = 0xFFFF_FFFD;
/// Receiver id meaning "every subscriber".
pub const ALL: u32 = 0xFFFF_FFFF;

/// What a [`Beacon`] asks for ([`Beacon::kind`] on the wire).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum BeaconKind {
    /// The measurements of step `step`.
    Step = 0,
    /// No more steps; `step` is the last step of the run. Every process answers with its report.
    Stop = 1,
    /// The supervisor has every report; every process may exit.
    Exit = 2,
}

/// What a [`Report`] measures ([`Report::kind`] on the wire).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum ReportKind {
    /// Supervisor -> sensor beacon hop, measured by a sensor-node.
    BeaconHop = 0,
    /// Emulator -> sensor link hop, measured by a sensor-node.
    LinkHop = 1,
    /// Sensor -> emulator estimate hop, measured by the emulator.
    EstimateHop = 2,
    /// Release lateness against the due time, measured by the emulator.
    Lateness = 3,
}

impl ReportKind {
    pub const ALL: [ReportKind; 4] =
        [ReportKind::BeaconHop, ReportKind::LinkHop, ReportKind::EstimateHop, ReportKind::Lateness];
}

/// A payload field that no valid sender writes.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum DecodeError {
    #[error("beacon of unknown kind {0}")]
    BeaconKind(u32),
    #[error("report of unknown kind {0}")]
    ReportKind(u32),
    #[error("monitor sample of unknown kind {0}")]
    MonitorKind(u32),
    #[error("beacon of step {step} has {sensors} sensors and {values} of {n_values} values, sensor {id} reads {a}..{z}; expected {n} sensors")]
    BeaconShape { step: u64, sensors: u32, values: usize, n_values: u32, a: usize, z: usize, id: usize, n: usize },
}

impl TryFrom<u32> for BeaconKind {
    type Error = DecodeError;
    fn try_from(v: u32) -> Result<Self, DecodeError> {
        match v {
            0 => Ok(BeaconKind::Step),
            1 => Ok(BeaconKind::Stop),
            2 => Ok(BeaconKind::Exit),
            k => Err(DecodeError::BeaconKind(k)),
        }
    }
}

impl TryFrom<u32> for ReportKind {
    type Error = DecodeError;
    fn try_from(v: u32) -> Result<Self, DecodeError> {
        ReportKind::ALL.get(v as usize).copied().ok_or(DecodeError::ReportKind(v))
    }
}

/// A [`Beacon`] decoded once at the boundary: the role logic never reads `kind`.
#[derive(Debug, Clone, Copy)]
pub enum Command<'a> {
    /// Step `step` with its beacon (read the measurements with [`Beacon::measurement`]).
    Step { step: u64, beacon: &'a Beacon },
    /// No more steps after `last_step`.
    Stop { last_step: u64 },
    /// Every process may exit.
    Exit,
}

impl<'a> TryFrom<&'a Beacon> for Command<'a> {
    type Error = DecodeError;
    fn try_from(b: &'a Beacon) -> Result<Self, DecodeError> {
        Ok(match BeaconKind::try_from(b.kind)? {
            BeaconKind::Step => Command::Step { step: b.step, beacon: b },
            BeaconKind::Stop => Command::Stop { last_step: b.step },
            BeaconKind::Exit => Command::Exit,
        })
    }
}

impl Beacon {
    /// Sensor `id`'s measurement vector `y_id(k)` in the beacon's `values`: the range `at` (see
    /// [`beacon_offsets`]), checked against the scenario's `n` sensors.
    pub fn measurement<'v>(
        &self,
        values: &'v [f64],
        id: usize,
        at: std::ops::Range<usize>,
        n: usize,
    ) -> Result<&'v [f64], DecodeError> {
        let fits = self.n_sensors as usize == n && values.len() == self.n_values as usize && at.end <= values.len();
        if !fits {
            let (sensors, n_values, a, z, step) = (self.n_sensors, self.n_values, at.start, at.end, self.step);
            return Err(DecodeError::BeaconShape { step, sensors, values: values.len(), n_values, a, z, id, n });
        }
        Ok(&values[at])
    }
}

/// Where each sensor's measurements start in a beacon's values: `offsets[i]..offsets[i+1]` for
/// sensors of `degrees[i]` neighbours (`offsets[N]` is the slice length, `sum_i |N_i|`).
pub fn beacon_offsets(degrees: impl IntoIterator<Item = usize>) -> Vec<usize> {
    let mut offsets = vec![0];
    for d in degrees {
        offsets.push(offsets[offsets.len() - 1] + d);
    }
    offsets
}

/// The iceoryx2 user header of the beacon service (supervisor -> every sensor-node and the link
/// emulator, once per step, service `<root>/beacon`); its payload is a slice of `n_values` f64s:
/// every sensor's measurement vector `y_i(k)` of step `k`, exact `f64`s, sensor after sensor,
/// each in the order of its neighbours (sensor `i`'s start is the sum of the degrees of the
/// sensors before it, [`beacon_offsets`]). Stop and exit beacons carry no values.
#[derive(Debug, Clone, Copy, Default, ZeroCopySend)]
#[type_name("delaytrack::Beacon")]
#[repr(C)]
pub struct Beacon {
    /// Step `k` (1-based); for [`BEACON_STOP`] the last step of the run.
    pub step: u64,
    /// [`SUPERVISOR_ID`].
    pub sender: u32,
    /// [`BeaconKind`] as `u32`.
    pub kind: u32,
    /// Sequence number of this publisher, 0, 1, 2, ...
    pub seq: u64,
    /// Send time, `CLOCK_MONOTONIC` in ns.
    pub send_time_ns: u64,
    /// Nominal tick time of the step (`CLOCK_MONOTONIC` ns); equals `send_time_ns` in lock-step mode.
    pub tick_time_ns: u64,
    /// Number of sensors `N`.
    pub n_sensors: u32,
    /// Number of values in the slice payload (`sum_i |N_i|` for a step beacon, else 0).
    pub n_values: u32,
}

/// A sensor-node's estimate `xhat_i(k)` (service `<root>/estimate`, N publishers, read by the
/// supervisor and the link emulator).
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[type_name("delaytrack::Estimate")]
#[repr(C)]
pub struct Estimate {
    /// Time stamp: the step `k` the estimate was computed at.
    pub step: u64,
    /// Sensor id `i`.
    pub sender: u32,
    /// [`ALL`].
    pub receiver: u32,
    /// Sequence number of this sensor, 0, 1, 2, ...
    pub seq: u64,
    pub send_time_ns: u64,
    /// `(px, py, pz, vx, vy, vz)`, exact `f64`s.
    pub xhat: [f64; 6],
    /// The sensor's FDI statistic `t_i(k)` of this step (0 without FDI, see `fdi`).
    pub fdi_statistic: f64,
    /// Its threshold `gamma_i` (0 without FDI).
    pub fdi_threshold: f64,
    /// 1: the estimate is degraded (the sensor's own measurement is isolated at step `k`); else 0.
    pub degraded: u32,
    /// 1: the sensor runs FDI (the two fields above are its test of step `k`); 0: it does not.
    pub fdi: u32,
    /// A peer of the literature (`launch --peer`): the consensus round `l` of this sample
    /// (`0..L`, a step is `L` samples of the same `step` and `xhat`, one per round); the
    /// consensus filter: 0 (one sample a step).
    pub round: u32,
    pub _pad: u32,
    /// A peer: its round-`l` message, exact `f64`s, in its own order (`PeerStep::encode`, at
    /// most [`PEER_VALUES`] numbers, the rest 0); the consensus filter: zeros.
    pub peer: [f64; PEER_VALUES],
}

/// Numbers of one round's message of a peer of the literature in an [`Estimate`] and a
/// [`LinkSample`]: the longest, HCMCI's (two 6-vectors and two 6 x 6 matrices in full, 84;
/// KCF sends 48, ICF 42).
pub const PEER_VALUES: usize = 84;

/// The link emulator releasing a neighbour estimate to its receiver after the link delay
/// (service `<root>/link/<receiver>`, one per receiving sensor).
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[type_name("delaytrack::LinkSample")]
#[repr(C)]
pub struct LinkSample {
    /// Time stamp of the estimate (the step `m` it was computed at).
    pub step: u64,
    /// The sensor `j` that computed it.
    pub sender: u32,
    /// The receiving sensor `i`.
    pub receiver: u32,
    /// Sequence number on this directed link `j -> i`, 0, 1, 2, ...
    pub seq: u64,
    /// Release (send) time by the emulator, `CLOCK_MONOTONIC` ns.
    pub send_time_ns: u64,
    /// Sensor `j`'s own send time of the estimate.
    pub origin_send_time_ns: u64,
    /// When the release was due: real-time mode `origin_send_time_ns + tau_ij * P`; lock-step
    /// mode 0 (due by step, not by time).
    pub due_time_ns: u64,
    /// Link delay `tau_ij` in steps.
    pub tau: u64,
    pub xhat: [f64; 6],
    /// Sensor `j`'s degraded mark of stamp `m` ([`Estimate::degraded`]).
    pub degraded: u32,
    /// [`Estimate::round`] of the estimate.
    pub round: u32,
    /// [`Estimate::peer`] of the estimate.
    pub peer: [f64; PEER_VALUES],
}

/// What a [`Monitor`] sample is ([`Monitor::kind`] on the wire).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum MonitorKind {
    /// Step `step` is complete: every sensor's estimate is in.
    Step = 0,
    /// The run is over (every report is in); the counters and latencies are final.
    End = 1,
}

/// Mode of the run on the wire ([`Monitor::mode`]).
pub const MONITOR_LOCKSTEP: u32 = 0;
/// Mode of the run on the wire ([`Monitor::mode`]).
pub const MONITOR_REALTIME: u32 = 1;

/// The supervisor's live view of a run for observers (service `<root>/monitor`, safe overflow:
/// a slow or frozen reader loses its oldest samples and never slows the run). One sample per
/// completed step, and one [`MonitorKind::End`] sample after the last report. This is the
/// iceoryx2 user header; the payload is a slice of `n_sensors` [`MonitorSensor`]s.
#[derive(Debug, Clone, Copy, Default, ZeroCopySend)]
#[type_name("delaytrack::Monitor")]
#[repr(C)]
pub struct Monitor {
    /// The completed step `k` (for `End`, the last step).
    pub step: u64,
    /// [`SUPERVISOR_ID`].
    pub sender: u32,
    /// [`MonitorKind`] as `u32`.
    pub kind: u32,
    /// Sequence number, 0, 1, 2, ... (a gap: the reader lost samples to the overflow).
    pub seq: u64,
    pub send_time_ns: u64,
    /// Number of sensors `N`: the length of the slice payload.
    pub n_sensors: u32,
    /// [`MONITOR_LOCKSTEP`] or [`MONITOR_REALTIME`].
    pub mode: u32,
    /// Steps of the run.
    pub steps: u64,
    /// Real time: the tick period in ns; lock-step: 0.
    pub period_ns: u64,
    /// Wall-clock time since the first beacon, s.
    pub elapsed_s: f64,
    /// `mse(k)` of `mse.csv`: the squared error averaged over sensors and the 6 states.
    pub mse: f64,
    /// Real time: ticks published more than one period late, so far.
    pub ticks_late: u64,
    /// Samples lost or out of order (live: the supervisor's own, which end the run; `End`: every
    /// process's).
    pub lost: u64,
    pub out_of_order: u64,
    /// Lost wake-ups caught by the safety net, and waits interrupted by a non-stop signal
    /// (live: the supervisor's; `End`: every process's).
    pub recovered: u64,
    pub interrupted: u64,
    /// Hop latency, send to receive, us: live the sensor-node -> supervisor hop; `End` every hop.
    pub hop_count: u64,
    pub hop_p50_us: f64,
    pub hop_p99_us: f64,
    pub hop_max_us: f64,
    /// Real time, `End` only: release lateness of the link emulator, us (else 0).
    pub lateness_p99_us: f64,
    pub lateness_max_us: f64,
    /// The true state `x(k)`, `(px, py, pz, vx, vy, vz)`.
    pub truth: [f64; 6],
    /// The external sensor-node with the largest deviation so far ([`ALL`]: none in this run),
    /// and its score so far (`lib/deploy/referee.rs`): 1 while every estimate is bit-identical
    /// to the reference filter's, the largest deviation, the first step past the tolerance (0:
    /// none) and its step latency p99 in us (refreshed every 64 steps).
    pub external_sensor: u32,
    pub external_bit_identical: u32,
    pub external_max_deviation: f64,
    pub external_first_deviating_step: u64,
    pub external_step_p99_us: f64,
}

/// One sensor's entry of a monitor sample (the slice payload of `<root>/monitor`, entry `i` is
/// sensor `i`).
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("delaytrack::MonitorSensor")]
#[repr(C)]
pub struct MonitorSensor {
    /// The sensor's estimate `xhat_i(k)`.
    pub xhat: [f64; 6],
    /// Its squared error averaged over the 6 states, `|xhat_i(k) - x(k)|^2 / 6` (the mean over
    /// the sensors is [`Monitor::mse`]).
    pub sq_err: f64,
    /// Its FDI state at step `k`: [`FDI_OFF`], [`FDI_CLEAR`] or [`FDI_ISOLATED`].
    pub fdi: u32,
    pub _pad: u32,
}

/// A monitor sample as a process holds it: the header and one entry per sensor.
#[derive(Debug, Clone, Default)]
pub struct MonitorSample {
    pub head: Monitor,
    pub sensors: Vec<MonitorSensor>,
}

/// [`Monitor::fdi`]: the sensor runs no fault detection.
pub const FDI_OFF: u32 = 0;
/// [`Monitor::fdi`]: the sensor's test is below its threshold.
pub const FDI_CLEAR: u32 = 1;
/// [`Monitor::fdi`]: the sensor is flagged; its measurement is isolated (its estimate degraded).
pub const FDI_ISOLATED: u32 = 2;

impl TryFrom<u32> for MonitorKind {
    type Error = DecodeError;
    fn try_from(v: u32) -> Result<Self, DecodeError> {
        match v {
            0 => Ok(MonitorKind::Step),
            1 => Ok(MonitorKind::End),
            k => Err(DecodeError::MonitorKind(k)),
        }
    }
}

/// Number of histogram buckets of a [`Report`].
pub const HIST_BUCKETS: usize = 1152;

/// End-of-run report of a sensor-node or the emulator to the supervisor (service
/// `<root>/report`): one latency histogram (ns, log-linear buckets, see
/// [`crate::deploy::Histogram`]) plus the sender's counts of lost and out-of-order samples.
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[type_name("delaytrack::Report")]
#[repr(C)]
pub struct Report {
    /// Last step the sender completed.
    pub step: u64,
    /// Sensor id or [`EMULATOR_ID`].
    pub sender: u32,
    /// [`ReportKind`] as `u32`.
    pub kind: u32,
    pub seq: u64,
    pub send_time_ns: u64,
    /// Samples the sender found missing (a gap in stamps or sequence numbers).
    pub lost: u64,
    /// Samples the sender received out of order.
    pub out_of_order: u64,
    /// Data the sender found after a wait slice ran out without a notification (lost wake-ups
    /// caught by the safety net).
    pub recovered: u64,
    /// Waits of the sender interrupted by a signal other than a stop request (and retried).
    pub interrupted: u64,
    /// Number of values in the histogram.
    pub count: u64,
    /// Largest value, ns.
    pub max_ns: u64,
    pub hist: [u64; HIST_BUCKETS],
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::mem::{align_of, offset_of, size_of};

    /// The layouts documented in docs/deployment.md, section "Payloads".
    #[test]
    fn layouts_match_the_documented_offsets() {
        assert_eq!((size_of::<Beacon>(), align_of::<Beacon>()), (48, 8));
        assert_eq!(offset_of!(Beacon, n_sensors), 40);
        assert_eq!(offset_of!(Beacon, n_values), 44);
        assert_eq!(size_of::<Estimate>(), 784);
        assert_eq!(offset_of!(Estimate, round), 104);
        assert_eq!(offset_of!(Estimate, peer), 112);
        assert_eq!(offset_of!(Estimate, xhat), 32);
        assert_eq!(offset_of!(Estimate, fdi_statistic), 80);
        assert_eq!(offset_of!(Estimate, fdi_threshold), 88);
        assert_eq!(offset_of!(Estimate, degraded), 96);
        assert_eq!(offset_of!(Estimate, fdi), 100);
        assert_eq!(size_of::<LinkSample>(), 784);
        assert_eq!(offset_of!(LinkSample, round), 108);
        assert_eq!(offset_of!(LinkSample, peer), 112);
        assert_eq!(offset_of!(LinkSample, tau), 48);
        assert_eq!(offset_of!(LinkSample, xhat), 56);
        assert_eq!(offset_of!(LinkSample, degraded), 104);
        assert_eq!(size_of::<Report>(), 9296);
        assert_eq!(offset_of!(Report, recovered), 48);
        assert_eq!(offset_of!(Report, hist), 80);
        assert_eq!((size_of::<Monitor>(), align_of::<Monitor>()), (240, 8));
        assert_eq!(offset_of!(Monitor, external_sensor), 208);
        assert_eq!(offset_of!(Monitor, external_max_deviation), 216);
        assert_eq!(offset_of!(Monitor, external_first_deviating_step), 224);
        assert_eq!(offset_of!(Monitor, external_step_p99_us), 232);
        assert_eq!((size_of::<MonitorSensor>(), align_of::<MonitorSensor>()), (64, 8));
        assert_eq!(offset_of!(MonitorSensor, sq_err), 48);
        assert_eq!(offset_of!(MonitorSensor, fdi), 56);
        assert_eq!(offset_of!(Monitor, n_sensors), 32);
        assert_eq!(offset_of!(Monitor, mse), 64);
        assert_eq!(offset_of!(Monitor, hop_count), 112);
        assert_eq!(offset_of!(Monitor, truth), 160);
        for off in [
            offset_of!(Beacon, seq),
            offset_of!(Estimate, seq),
            offset_of!(LinkSample, seq),
            offset_of!(Report, seq),
            offset_of!(Monitor, seq),
        ] {
            assert_eq!(off, 16);
        }
    }
}
