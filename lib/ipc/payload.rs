//! The payloads of the deployment, defined once for every process (and documented for other
//! iceoryx2 clients in README.md, section "Deployment").
//!
//! All are `#[repr(C)]`, fixed-size, [`ZeroCopySend`] and carry an explicit `type_name`, so any
//! process (in any language) that uses the same layout and name can open the services. Every
//! payload starts with the same four header fields: step stamp, sender, sequence number and the
//! sender's `CLOCK_MONOTONIC` send time in nanoseconds. Padding is explicit.
#![allow(non_snake_case)]

use iceoryx2::prelude::*;

/// Most sensors a deployment supports (fixed payload sizes).
pub const MAX_SENSORS: usize = 32;
/// Most measurement values of one step over all sensors (`sum_i |N_i|`).
pub const MAX_VALUES: usize = 1024;
/// Sender id of the supervisor.
pub const SUPERVISOR_ID: u32 = 0xFFFF_FFFE;
/// Sender id of the link emulator.
pub const EMULATOR_ID: u32 = 0xFFFF_FFFD;
/// Receiver id meaning "every subscriber".
pub const ALL: u32 = 0xFFFF_FFFF;

/// [`Beacon::kind`]: the step's measurements.
pub const BEACON_STEP: u32 = 0;
/// [`Beacon::kind`]: no more steps; `step` is the last step of the run.
pub const BEACON_STOP: u32 = 1;
/// [`Beacon::kind`]: the supervisor has every report; every process may exit.
pub const BEACON_EXIT: u32 = 2;

/// Supervisor -> every sensor-node and the link emulator, once per step (service `<root>/beacon`):
/// every sensor's measurement vector `y_i(k)` of step `k`, exact `f64`s.
/// `y_i(k) = values[offsets[i] .. offsets[i+1]]`, in the order of sensor `i`'s neighbours.
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[type_name("delaytrack::Beacon")]
#[repr(C)]
pub struct Beacon {
    /// Step `k` (1-based); for [`BEACON_STOP`] the last step of the run.
    pub step: u64,
    /// [`SUPERVISOR_ID`].
    pub sender: u32,
    /// [`BEACON_STEP`], [`BEACON_STOP`] or [`BEACON_EXIT`].
    pub kind: u32,
    /// Sequence number of this publisher, 0, 1, 2, ...
    pub seq: u64,
    /// Send time, `CLOCK_MONOTONIC` in ns.
    pub send_time_ns: u64,
    /// Nominal tick time of the step (`CLOCK_MONOTONIC` ns); equals `send_time_ns` in lock-step mode.
    pub tick_time_ns: u64,
    /// Number of sensors `N`.
    pub n_sensors: u32,
    /// Number of values used in `values` (`offsets[N]`).
    pub n_values: u32,
    /// Start of each sensor's measurements in `values`; `offsets[N]` = `n_values`.
    pub offsets: [u32; MAX_SENSORS + 1],
    pub _pad: u32,
    pub values: [f64; MAX_VALUES],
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
}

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
}

/// Number of histogram buckets of a [`Report`].
pub const HIST_BUCKETS: usize = 1152;

/// [`Report::kind`]: supervisor -> sensor beacon hop, measured by a sensor-node.
pub const REPORT_BEACON_HOP: u32 = 0;
/// [`Report::kind`]: emulator -> sensor link hop, measured by a sensor-node.
pub const REPORT_LINK_HOP: u32 = 1;
/// [`Report::kind`]: sensor -> emulator estimate hop, measured by the emulator.
pub const REPORT_ESTIMATE_HOP: u32 = 2;
/// [`Report::kind`]: release lateness against the due time, measured by the emulator.
pub const REPORT_LATENESS: u32 = 3;

/// End-of-run report of a sensor-node or the emulator to the supervisor (service
/// `<root>/report`): one latency histogram (ns, log-linear buckets, see
/// [`crate::ipc::Histogram`]) plus the sender's counts of lost and out-of-order samples.
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[type_name("delaytrack::Report")]
#[repr(C)]
pub struct Report {
    /// Last step the sender completed.
    pub step: u64,
    /// Sensor id or [`EMULATOR_ID`].
    pub sender: u32,
    /// `REPORT_*`.
    pub kind: u32,
    pub seq: u64,
    pub send_time_ns: u64,
    /// Samples the sender found missing (a gap in stamps or sequence numbers).
    pub lost: u64,
    /// Samples the sender received out of order.
    pub out_of_order: u64,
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

    /// The layouts documented in README.md, section "Deployment".
    #[test]
    fn layouts_match_the_readme() {
        assert_eq!((size_of::<Beacon>(), align_of::<Beacon>()), (8376, 8));
        assert_eq!(offset_of!(Beacon, n_sensors), 40);
        assert_eq!(offset_of!(Beacon, offsets), 48);
        assert_eq!(offset_of!(Beacon, values), 184);
        assert_eq!(size_of::<Estimate>(), 80);
        assert_eq!(offset_of!(Estimate, xhat), 32);
        assert_eq!(size_of::<LinkSample>(), 104);
        assert_eq!(offset_of!(LinkSample, tau), 48);
        assert_eq!(offset_of!(LinkSample, xhat), 56);
        assert_eq!(size_of::<Report>(), 9280);
        assert_eq!(offset_of!(Report, hist), 64);
        for off in
            [offset_of!(Beacon, seq), offset_of!(Estimate, seq), offset_of!(LinkSample, seq), offset_of!(Report, seq)]
        {
            assert_eq!(off, 16);
        }
    }
}
