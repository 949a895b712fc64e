//! The bridge as a state machine, without Zenoh or iceoryx2: [`Bridge`] takes one event at a
//! time (a local estimate, beacon or report read from iceoryx2; a message or liveliness token
//! from Zenoh; the end of a pass) and answers with what to send ([`Out`]). It holds the rules
//! that matter: which remote senders a domain republishes, the batching of local estimates (one
//! Zenoh message of [`ESTIMATE_BYTES`]-byte records per pass), when the receivers are notified,
//! the start-up handshake and the end. The wire format (payload bytes) lives here too.
//! [`super::run_bridge`] wires it to the transports.

use std::collections::{BTreeSet, VecDeque};

use crate::deploy::domain::Domain;
use crate::deploy::histogram::{Histogram, Percentiles};
use crate::deploy::payload::*;
use crate::deploy::IpcError;
use crate::run::scenario::Scenario;
use serde::Serialize;

use super::LEASE_MS;

/// A payload that crosses hosts as its bytes.
pub trait Wire: Copy {}
impl Wire for Beacon {}
impl Wire for Estimate {}
impl Wire for Report {}
impl Wire for Monitor {}
impl Wire for MonitorSensor {}
impl Wire for f64 {}

/// The bytes of `x`.
pub fn to_bytes<T: Wire>(x: &T) -> &[u8] {
    // SAFETY: every Wire type is #[repr(C)] with its padding written out as fields, so all of
    // its size_of::<T>() bytes are initialised.
    unsafe { std::slice::from_raw_parts((x as *const T).cast::<u8>(), std::mem::size_of::<T>()) }
}

/// The payload in `b`, if it has the payload's size.
pub fn from_bytes<T: Wire>(b: &[u8]) -> Option<T> {
    if b.len() != std::mem::size_of::<T>() {
        return None;
    }
    // SAFETY: the length is checked; every bit pattern is a valid Wire type (integers and f64
    // only); read_unaligned copes with any alignment of the buffer.
    Some(unsafe { std::ptr::read_unaligned(b.as_ptr().cast::<T>()) })
}

/// A header and its slice as they cross hosts: the header's bytes, then the elements'.
pub fn slice_to_bytes<H: Wire, E: Wire>(head: &H, elems: &[E]) -> Vec<u8> {
    let mut b = Vec::with_capacity(std::mem::size_of::<H>() + std::mem::size_of_val(elems));
    b.extend_from_slice(to_bytes(head));
    for e in elems {
        b.extend_from_slice(to_bytes(e));
    }
    b
}

/// The header and the `len(head)` elements in `b`, if its size is exactly theirs.
fn slice_from_bytes<H: Wire, E: Wire>(b: &[u8], len: impl Fn(&H) -> usize) -> Option<(H, Vec<E>)> {
    let h = std::mem::size_of::<H>();
    let head: H = from_bytes(b.get(..h)?)?;
    let rest = &b[h..];
    let e = std::mem::size_of::<E>();
    if rest.len() != e * len(&head) {
        return None;
    }
    Some((head, rest.chunks_exact(e).map(|c| from_bytes(c).expect("the element's size")).collect()))
}

/// A beacon as it crosses hosts: its header's bytes, then its values' (native f64s).
pub fn beacon_to_bytes(head: &Beacon, values: &[f64]) -> Vec<u8> {
    slice_to_bytes(head, values)
}

/// The beacon in `b`, if its size is the header's plus its `n_values` values.
pub fn beacon_from_bytes(b: &[u8]) -> Option<(Beacon, Vec<f64>)> {
    slice_from_bytes(b, |h: &Beacon| h.n_values as usize)
}

/// A monitor sample as it crosses hosts: its header's bytes, then its `n_sensors` entries'.
pub fn monitor_to_bytes(head: &Monitor, sensors: &[MonitorSensor]) -> Vec<u8> {
    slice_to_bytes(head, sensors)
}

/// The monitor sample in `b`, if its size is the header's plus its `n_sensors` entries.
pub fn monitor_from_bytes(b: &[u8]) -> Option<(Monitor, Vec<MonitorSensor>)> {
    slice_from_bytes(b, |h: &Monitor| h.n_sensors as usize)
}

/// Most remote estimates republished before the bridge notifies their receivers (an iceoryx2
/// queue holds 32, [`crate::deploy::services::ServiceSpec::of`]).
pub const NOTIFY_EVERY: u64 = 8;

/// Bytes of an estimate on the wire.
pub const ESTIMATE_BYTES: usize = std::mem::size_of::<Estimate>();

/// The estimates of a batch as it crosses hosts (their bytes back to back), if its length is a
/// whole number of estimates.
pub fn estimates_from_bytes(b: &[u8]) -> Option<Vec<Estimate>> {
    if !b.len().is_multiple_of(ESTIMATE_BYTES) {
        return None;
    }
    b.chunks_exact(ESTIMATE_BYTES).map(from_bytes).collect()
}

/// What the Zenoh callbacks hand to the bridge's thread.
#[derive(Debug, Clone)]
pub enum Incoming {
    Beacon(Vec<u8>),
    /// Estimates of another domain, [`ESTIMATE_BYTES`] each, back to back.
    Estimates(Vec<u8>),
    Report(Vec<u8>),
    /// A monitor sample of the supervisor's domain (elsewhere than there).
    Monitor(Vec<u8>),
    /// A liveliness token of domain `d` appeared (`true`) or went away (`false`).
    Token {
        what: Token,
        d: usize,
        put: bool,
    },
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Token {
    Alive,
    Ready,
    Bye,
}

/// What the bridge asks its transports to do, in order.
#[derive(Debug, Clone)]
pub enum Out {
    /// Send this remote estimate into the domain's estimate service. Empty the bridge's own
    /// estimate inbox into [`Bridge::on_local_estimate`] first: the bridge reads its own
    /// republished estimates too, so its own queue must never hold the send back (the local
    /// estimates found go out with this pass's batch).
    Republish(Box<Estimate>),
    /// Notify the estimate service's receivers.
    NotifyEstimates,
    /// Send this beacon into the domain's beacon service and notify.
    Beacon(Beacon, Vec<f64>),
    /// Send this report into the domain's report service and notify.
    Report(Box<Report>),
    /// Send this monitor sample into the domain's monitor service and notify (observers only:
    /// a failure is logged, never the run's).
    Monitor(Monitor, Vec<MonitorSensor>),
    /// Publish on Zenoh: a pass's local estimates (whole records), a beacon, a report, a monitor
    /// sample (dropped by Zenoh rather than ever holding the bridge back).
    PutEstimates(Vec<u8>),
    PutBeacon(Vec<u8>),
    PutReport(Vec<u8>),
    PutMonitor(Vec<u8>),
}

/// `bridge.json` in the domain's output folder: what crossed and how long the hop took.
#[derive(Debug, Clone, Serialize)]
pub struct BridgeStats {
    pub host: String,
    pub domain: usize,
    /// Estimates of other domains republished here.
    pub estimates_in: u64,
    /// Local estimates sent to other domains.
    pub estimates_out: u64,
    pub beacons: u64,
    pub reports: u64,
    /// Monitor samples sent to the other domains (the supervisor's domain) or republished here
    /// (elsewhere), and those that came malformed and were dropped.
    pub monitor_out: u64,
    pub monitor_in: u64,
    pub monitor_dropped: u64,
    /// Cross-domain hop: the sender's send time to the republication here, us (one clock:
    /// meaningful when the domains share a machine, as under `launch --hosts K`).
    pub cross_domain_estimate_us: Percentiles,
    /// The supervisor's domain's `CLOCK_MONOTONIC` minus this domain's, ns, measured at start-up
    /// ([`super::clock_offset`]; `None` on the supervisor's domain). On one machine the true
    /// offset is 0, so it stays within half the round trip.
    pub clock_offset_ns: Option<i64>,
    /// The round trip of that measurement, ns.
    pub clock_rtt_ns: Option<u64>,
}

/// Round trips of the start-up clock exchange; the one with the shortest round trip is kept.
pub const CLOCK_PINGS: usize = 8;

/// The start-up clock exchange, NTP-style: a query sent at `t0` (local clock), answered with the
/// peer's clock `t1`, back at `t2`; offset `t1 - (t0 + t2) / 2`, error at most half the round
/// trip `t2 - t0`. Of [`CLOCK_PINGS`] replies the one with the shortest round trip is kept.
#[derive(Debug, Default)]
pub struct ClockFit {
    best: Option<(i64, u64)>,
    got: usize,
}

impl ClockFit {
    pub fn on_reply(&mut self, t0: u64, t1: u64, t2: u64) {
        let offset = (t1 as i128 - (t0 as i128 + t2 as i128) / 2) as i64;
        let rtt = t2 - t0;
        if self.best.is_none_or(|(_, r)| rtt < r) {
            self.best = Some((offset, rtt));
        }
        self.got += 1;
    }

    pub fn done(&self) -> bool {
        self.got >= CLOCK_PINGS
    }

    /// `(offset_ns, rtt_ns)` of the shortest round trip, if any reply came.
    pub fn best(&self) -> Option<(i64, u64)> {
        self.best
    }
}

/// The remote senders whose estimates domain `dom` needs: all of them where the supervisor is,
/// else the neighbours of the local sensors.
pub fn needed(sc: &Scenario, dom: &Domain) -> Vec<bool> {
    let mut need = vec![dom.has_supervisor(); sc.n()];
    for i in dom.sensors() {
        for &j in sc.system.graph.neighbors(i) {
            need[j] = true;
        }
    }
    for (i, x) in need.iter_mut().enumerate() {
        *x &= !dom.local(i);
    }
    need
}

/// One domain's bridge: what it knows of the other domains, the batch of local estimates it is
/// collecting, and what it counted.
pub struct Bridge {
    role: String,
    sup: bool,
    /// Whether remote sender `j`'s estimates are republished here.
    need: Vec<bool>,
    /// Whether sensor `i` is on this domain.
    local: Vec<bool>,
    peers: Peers,
    /// The supervisor's domain: every other domain is ready and the beacon inbox is open (until
    /// then what comes from Zenoh is kept in `pending`). Elsewhere always true.
    started: bool,
    pending: VecDeque<Incoming>,
    /// This pass's local estimates, their records back to back.
    batch: Vec<u8>,
    /// Estimates republished up to the last notification: the bridge notifies only for what it
    /// republished (its own listener hears the notification too, so one on every pass would wake
    /// it again at once and it would never sleep).
    notified: u64,
    exit_seen: bool,
    /// The supervisor's `End` monitor sample passed ([`Bridge::monitor_ended`]).
    monitor_end: bool,
    h_cross: Histogram,
    stats: BridgeStats,
}

impl Bridge {
    /// The bridge of `dom`, republishing the remote senders of `need` ([`needed`]).
    pub fn new(role: &str, dom: &Domain, need: Vec<bool>) -> Self {
        let sup = dom.has_supervisor();
        Bridge {
            role: role.to_string(),
            sup,
            local: (0..need.len()).map(|i| dom.local(i)).collect(),
            need,
            peers: Peers::new(dom),
            started: !sup,
            pending: VecDeque::new(),
            batch: Vec::new(),
            notified: 0,
            exit_seen: false,
            monitor_end: false,
            h_cross: Histogram::default(),
            stats: BridgeStats {
                host: dom.name().to_string(),
                domain: dom.index,
                estimates_in: 0,
                estimates_out: 0,
                beacons: 0,
                reports: 0,
                monitor_out: 0,
                monitor_in: 0,
                monitor_dropped: 0,
                cross_domain_estimate_us: Histogram::default().summary_us(),
                clock_offset_ns: None,
                clock_rtt_ns: None,
            },
        }
    }

    fn protocol(&self, msg: String) -> IpcError {
        IpcError::Protocol { role: self.role.clone(), msg }
    }

    pub fn is_supervisor_domain(&self) -> bool {
        self.sup
    }

    /// Something from Zenoh, at `now_ns`. Before the start (the supervisor's domain) only the
    /// tokens count; the rest is kept for [`Bridge::next_pending`].
    pub fn on_incoming(&mut self, m: Incoming, now_ns: u64) -> Result<Vec<Out>, IpcError> {
        match m {
            Incoming::Token { what, d, put } => {
                self.on_token(what, d, put)?;
                Ok(Vec::new())
            }
            m if !self.started => {
                self.pending.push_back(m);
                Ok(Vec::new())
            }
            Incoming::Beacon(b) => self.on_remote_beacon(&b).map(|o| vec![o]),
            Incoming::Estimates(b) => self.on_remote_estimates(&b, now_ns),
            Incoming::Report(r) => self.on_remote_report(&r).map(|o| vec![o]),
            Incoming::Monitor(b) => Ok(self.on_remote_monitor(&b).into_iter().collect()),
        }
    }

    /// A monitor sample from Zenoh (not on the supervisor's domain): republished for this
    /// domain's observers; a malformed one is counted and dropped (observers never end a run).
    pub fn on_remote_monitor(&mut self, b: &[u8]) -> Option<Out> {
        match monitor_from_bytes(b) {
            Some((head, sensors)) => {
                self.stats.monitor_in += 1;
                self.monitor_end |= head.kind == MonitorKind::End as u32;
                Some(Out::Monitor(head, sensors))
            }
            None => {
                self.stats.monitor_dropped += 1;
                None
            }
        }
    }

    /// The supervisor's `End` monitor sample has passed this bridge.
    pub fn monitor_ended(&self) -> bool {
        self.monitor_end
    }

    /// A monitor sample of the supervisor (on its domain), for the other domains' observers.
    pub fn on_local_monitor(&mut self, head: &Monitor, sensors: &[MonitorSensor]) -> Out {
        self.stats.monitor_out += 1;
        self.monitor_end |= head.kind == MonitorKind::End as u32;
        Out::PutMonitor(monitor_to_bytes(head, sensors))
    }

    /// A liveliness token came or went; an `alive` gone without `bye` before the exit beacon
    /// passed is a lost domain.
    pub fn on_token(&mut self, what: Token, d: usize, put: bool) -> Result<(), IpcError> {
        self.peers.on_token(what, d, put, self.exit_seen)
    }

    /// The supervisor's beacon from Zenoh (not on the supervisor's domain).
    pub fn on_remote_beacon(&mut self, b: &[u8]) -> Result<Out, IpcError> {
        let (b, values) = beacon_from_bytes(b).ok_or_else(|| {
            self.protocol(format!("a beacon of {} bytes from Zenoh, not a header and its values", b.len()))
        })?;
        self.stats.beacons += 1;
        self.exit_seen |= b.kind == BeaconKind::Exit as u32;
        Ok(Out::Beacon(b, values))
    }

    /// A batch of another domain's estimates: each needed one is republished, with a
    /// notification after every [`NOTIFY_EVERY`] and at the end (the receivers hear of a batch
    /// as soon as it is republished: a send to a full queue blocks until its receiver reads, and
    /// a receiver that was never notified sleeps on).
    pub fn on_remote_estimates(&mut self, b: &[u8], now_ns: u64) -> Result<Vec<Out>, IpcError> {
        let batch = estimates_from_bytes(b).ok_or_else(|| {
            self.protocol(format!(
                "estimates of {} bytes from Zenoh, not a whole number of {ESTIMATE_BYTES}-byte estimates",
                b.len()
            ))
        })?;
        let mut out = Vec::new();
        for e in batch {
            if !self.need.get(e.sender as usize).copied().unwrap_or(false) {
                continue;
            }
            self.h_cross.record(now_ns.saturating_sub(e.send_time_ns));
            out.push(Out::Republish(Box::new(e)));
            self.stats.estimates_in += 1;
            if self.stats.estimates_in - self.notified >= NOTIFY_EVERY {
                out.push(Out::NotifyEstimates);
                self.notified = self.stats.estimates_in;
            }
        }
        if self.stats.estimates_in > self.notified {
            out.push(Out::NotifyEstimates);
            self.notified = self.stats.estimates_in;
        }
        Ok(out)
    }

    /// A report from Zenoh (on the supervisor's domain).
    pub fn on_remote_report(&mut self, r: &[u8]) -> Result<Out, IpcError> {
        let r: Report = from_bytes(r).ok_or_else(|| {
            self.protocol(format!(
                "a report of {} bytes from Zenoh, expected {}",
                r.len(),
                std::mem::size_of::<Report>()
            ))
        })?;
        self.stats.reports += 1;
        Ok(Out::Report(Box::new(r)))
    }

    /// An estimate read from the domain's estimate service: a local one joins this pass's batch
    /// (returns `true`); a remote one is this bridge's own republication and is skipped.
    pub fn on_local_estimate(&mut self, e: &Estimate) -> bool {
        if !self.local.get(e.sender as usize).copied().unwrap_or(false) {
            return false;
        }
        self.batch.extend_from_slice(to_bytes(e));
        self.stats.estimates_out += 1;
        true
    }

    /// The end of a pass over the inboxes: the batch of local estimates, if any, as one message.
    pub fn flush(&mut self) -> Option<Out> {
        (!self.batch.is_empty()).then(|| Out::PutEstimates(std::mem::take(&mut self.batch)))
    }

    /// A local report (not on the supervisor's domain), for the supervisor's domain.
    pub fn on_local_report(&mut self, r: &Report) -> Out {
        self.stats.reports += 1;
        Out::PutReport(to_bytes(r).to_vec())
    }

    /// A local beacon (on the supervisor's domain), for every other domain.
    pub fn on_local_beacon(&mut self, head: &Beacon, values: &[f64]) -> Out {
        self.stats.beacons += 1;
        self.exit_seen |= head.kind == BeaconKind::Exit as u32;
        Out::PutBeacon(beacon_to_bytes(head, values))
    }

    /// Every other domain is ready (the handshake of the supervisor's domain).
    pub fn all_ready(&self) -> bool {
        self.peers.all_ready()
    }

    /// The handshake is over: what came before it is next ([`Bridge::next_pending`]).
    pub fn start(&mut self) {
        self.started = true;
    }

    /// A message that came from Zenoh before the start, oldest first.
    pub fn next_pending(&mut self) -> Option<Incoming> {
        if self.started {
            self.pending.pop_front()
        } else {
            None
        }
    }

    /// The start-up clock measurement ([`ClockFit`]).
    pub fn on_clock(&mut self, offset_ns: i64, rtt_ns: u64) {
        (self.stats.clock_offset_ns, self.stats.clock_rtt_ns) = (Some(offset_ns), Some(rtt_ns));
    }

    /// The exit beacon passed: the relay ends after this pass.
    pub fn stopping(&self) -> bool {
        self.exit_seen
    }

    /// Every other domain has left (after the exit beacon).
    pub fn all_gone(&self) -> bool {
        self.peers.all_gone()
    }

    /// What this bridge is waiting for, for a timeout message.
    pub fn waiting_for(&self) -> String {
        self.peers.waiting_for(self.sup, self.started)
    }

    pub fn stats(&self) -> BridgeStats {
        BridgeStats { cross_domain_estimate_us: self.h_cross.summary_us(), ..self.stats.clone() }
    }
}

/// What the bridge knows of the other domains.
pub struct Peers {
    me: usize,
    hosts: Vec<String>,
    alive: BTreeSet<usize>,
    ready: BTreeSet<usize>,
    bye: BTreeSet<usize>,
    gone: BTreeSet<usize>,
}

impl Peers {
    pub fn new(dom: &Domain) -> Self {
        Peers {
            me: dom.index,
            hosts: dom.hosts.clone(),
            alive: BTreeSet::new(),
            ready: BTreeSet::new(),
            bye: BTreeSet::new(),
            gone: BTreeSet::new(),
        }
    }

    fn others(&self) -> impl Iterator<Item = usize> + '_ {
        (0..self.hosts.len()).filter(move |&d| d != self.me)
    }

    /// A liveliness token came or went. An `alive` token gone without a `bye` is a lost domain
    /// (unless this bridge already passed the exit beacon on).
    pub fn on_token(&mut self, what: Token, d: usize, put: bool, ending: bool) -> Result<(), IpcError> {
        if d == self.me || d >= self.hosts.len() {
            return Ok(());
        }
        match (what, put) {
            (Token::Alive, true) => {
                self.alive.insert(d);
            }
            (Token::Ready, true) => {
                self.ready.insert(d);
            }
            (Token::Bye, true) => {
                self.bye.insert(d);
            }
            (Token::Alive, false) => {
                self.gone.insert(d);
                if !ending && !self.bye.contains(&d) {
                    return Err(IpcError::Protocol {
                        role: format!("bridge {}", self.hosts[self.me]),
                        msg: format!(
                            "{} is gone: its Zenoh session closed or stopped answering (lease {LEASE_MS} ms) before the end of the run",
                            Domain::describe(d, &self.hosts)
                        ),
                    });
                }
            }
            _ => {}
        }
        Ok(())
    }

    pub fn all_ready(&self) -> bool {
        self.others().all(|d| self.ready.contains(&d))
    }

    pub fn all_gone(&self) -> bool {
        self.others().all(|d| self.gone.contains(&d))
    }

    pub fn waiting_for(&self, sup: bool, started: bool) -> String {
        let list = |f: &dyn Fn(usize) -> bool| {
            self.others().filter(|&d| f(d)).map(|d| Domain::describe(d, &self.hosts)).collect::<Vec<_>>().join(", ")
        };
        if sup && !started {
            format!("every other domain to be ready; not yet: {}", list(&|d| !self.ready.contains(&d)))
        } else {
            format!(
                "samples from the other domains (not seen alive: {})",
                Some(list(&|d| !self.alive.contains(&d))).filter(|s| !s.is_empty()).unwrap_or_else(|| "none".into())
            )
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{RngExt, SeedableRng};
    use std::collections::BTreeMap;

    /// The bytes of a payload read back bit for bit (the estimates of a multi-host run cross
    /// as these bytes), and a buffer of the wrong size is refused.
    #[test]
    fn payload_bytes_round_trip() {
        let e = Estimate {
            step: 7,
            sender: 3,
            receiver: ALL,
            seq: 6,
            send_time_ns: 123,
            xhat: [1.0 / 3.0, -0.0, f64::MIN_POSITIVE, 1e300, -2.5, 0.1],
            fdi_statistic: 0.25,
            fdi_threshold: 9.0,
            degraded: 1,
            fdi: 1,
            round: 0,
            _pad: 0,
            peer: [0.0; PEER_VALUES],
        };
        let b = to_bytes(&e).to_vec();
        assert_eq!(b.len(), 784);
        let back: Estimate = from_bytes(&b[..]).unwrap();
        assert_eq!(to_bytes(&back), &b[..]);
        for (x, y) in e.xhat.iter().zip(back.xhat) {
            assert_eq!(x.to_bits(), y.to_bits());
        }
        // an odd offset: read_unaligned
        let mut shifted = vec![0u8];
        shifted.extend_from_slice(&b);
        let back: Estimate = from_bytes(&shifted[1..]).unwrap();
        assert_eq!(back.step, 7);
        assert!(from_bytes::<Estimate>(&b[1..]).is_none());
        // a batch: estimates back to back, read back in order; a partial estimate is refused
        // (a named copy, not `Estimate { sender: i, ..e }` inside the closure: that form hit an
        // internal compiler error in rustc's borrow checker with the const-sized `peer` array)
        let with_sender = |i: u32| {
            let mut x = e;
            x.sender = i;
            x
        };
        let batch: Vec<u8> = (0..3u32).flat_map(|i| to_bytes(&with_sender(i)).to_vec()).collect();
        let back = estimates_from_bytes(&batch).unwrap();
        assert_eq!(back.iter().map(|e| e.sender).collect::<Vec<_>>(), vec![0, 1, 2]);
        assert_eq!(to_bytes(&back[2]), to_bytes(&Estimate { sender: 2, ..e }));
        assert!(estimates_from_bytes(&batch[..2 * ESTIMATE_BYTES + 1]).is_none());
        assert_eq!(estimates_from_bytes(&[]).map(|v| v.len()), Some(0));
    }

    /// A beacon crosses as its header and its values, read back bit for bit; a buffer whose
    /// length does not match the header's `n_values` is refused.
    #[test]
    fn beacon_bytes_round_trip() {
        let values = [0.1, -0.0, 1e-300, f64::MAX, 7.0];
        let head = Beacon { step: 3, sender: SUPERVISOR_ID, seq: 2, n_sensors: 64, n_values: 5, ..Default::default() };
        let b = beacon_to_bytes(&head, &values);
        assert_eq!(b.len(), 48 + 5 * 8);
        let (h, v) = beacon_from_bytes(&b).unwrap();
        assert_eq!((h.step, h.seq, h.n_sensors, h.n_values), (3, 2, 64, 5));
        assert_eq!(v.iter().map(|x| x.to_bits()).collect::<Vec<_>>(), values.map(f64::to_bits).to_vec());
        assert!(beacon_from_bytes(&b[..b.len() - 8]).is_none());
        assert!(beacon_from_bytes(&b[..40]).is_none());
    }

    /// A monitor sample crosses from the supervisor's domain to another as its header and its
    /// `n_sensors` entries, bit for bit, and is republished there; a sample whose length does not
    /// match its header is counted and dropped, never an error of the run.
    #[test]
    fn a_monitor_sample_crosses_bit_for_bit_and_a_malformed_one_is_dropped() {
        let f = crate::deploy::domain::DeploymentFile::local("r", &[0, 1, 0], &[1, 2]);
        let mut sup = Bridge::new("bridge h0", &f.domain("h0").unwrap(), vec![false, true, false]);
        let mut other = Bridge::new("bridge h1", &f.domain("h1").unwrap(), vec![true, false, true]);
        let head = Monitor {
            step: 41,
            seq: 40,
            n_sensors: 3,
            mse: 1.0 / 3.0,
            truth: [0.5, -0.0, 1e-300, 2.0, 3.0, 4.0],
            ..Default::default()
        };
        let sensors: Vec<MonitorSensor> = (0..3)
            .map(|i| MonitorSensor { xhat: [i as f64 / 7.0; 6], sq_err: 1e-3 * i as f64, fdi: i, _pad: 0 })
            .collect();
        let Out::PutMonitor(bytes) = sup.on_local_monitor(&head, &sensors) else { panic!("not a Zenoh put") };
        assert_eq!(bytes.len(), std::mem::size_of::<Monitor>() + 3 * std::mem::size_of::<MonitorSensor>());
        let outs = other.on_incoming(Incoming::Monitor(bytes.clone()), 0).unwrap();
        let [Out::Monitor(h, v)] = &outs[..] else { panic!("{outs:?}") };
        assert_eq!(to_bytes(h), to_bytes(&head));
        assert_eq!(v, &sensors);
        assert!(other.on_incoming(Incoming::Monitor(bytes[..bytes.len() - 1].to_vec()), 0).unwrap().is_empty());
        // the End sample is what a bridge elsewhere waits for before it leaves
        assert!(!other.monitor_ended());
        let end = Monitor { kind: MonitorKind::End as u32, ..head };
        assert_eq!(other.on_incoming(Incoming::Monitor(monitor_to_bytes(&end, &sensors)), 0).unwrap().len(), 1);
        assert!(other.monitor_ended());
        let stats = (sup.stats().monitor_out, other.stats().monitor_in, other.stats().monitor_dropped);
        assert_eq!(stats, (1, 2, 1));
    }

    /// A peer that leaves without `bye` is a lost domain, named with its host; after `bye`, or
    /// once the run is ending, leaving is normal.
    #[test]
    fn a_peer_gone_without_bye_is_lost() {
        let f = crate::deploy::domain::DeploymentFile::local("r", &[0, 1, 2], &[1, 2, 3]);
        let mut p = Peers::new(&f.domain("h0").unwrap());
        for d in 1..3 {
            p.on_token(Token::Alive, d, true, false).unwrap();
            p.on_token(Token::Ready, d, true, false).unwrap();
        }
        assert!(p.all_ready());
        p.on_token(Token::Bye, 2, true, false).unwrap();
        p.on_token(Token::Alive, 2, false, false).unwrap();
        let e = p.on_token(Token::Alive, 1, false, false).unwrap_err().to_string();
        assert!(e.contains("domain 1 (host h1) is gone"), "{e}");
        assert!(p.on_token(Token::Alive, 1, false, true).is_ok());
        assert!(p.all_gone());
    }

    /// The clock fit keeps the reply of the shortest round trip: offset `t1 - (t0 + t2) / 2`.
    #[test]
    fn clock_fit_keeps_the_shortest_round_trip() {
        let mut f = ClockFit::default();
        assert_eq!(f.best(), None);
        f.on_reply(100, 1_000_150, 300); // rtt 200, offset 1_000_150 - 200
        f.on_reply(400, 1_000_440, 480); // rtt 80, offset 1_000_440 - 440
        f.on_reply(500, 0, 1_500); // rtt 1000, a peer clock behind ours
        assert_eq!(f.best(), Some((1_000_000, 80)));
        assert!(!f.done());
        for _ in 3..CLOCK_PINGS {
            f.on_reply(0, 0, 1_000);
        }
        assert!(f.done());
    }

    /// Zenoh publishers of a simulated domain: one FIFO per publisher and link (Zenoh keeps one
    /// publisher's order on a link, not the order across publishers), plus the liveliness tokens.
    const ESTIMATES: usize = 0;
    const BEACONS: usize = 1;
    const REPORTS: usize = 2;
    const TOKENS: usize = 3;
    const KINDS: usize = 4;

    /// One simulated domain: its bridge and the in-memory queues that stand for its iceoryx2
    /// services and its Zenoh subscriptions.
    struct Sim {
        b: Bridge,
        dom: Domain,
        need: Vec<bool>,
        /// The estimate service as the bridge's inbox sees it: the local sensors' estimates and
        /// the bridge's own republications.
        est_inbox: VecDeque<Estimate>,
        /// What the bridge republished into the domain (what its receivers get).
        republished: Vec<Estimate>,
        /// Supervisor's domain: the supervisor's beacons; elsewhere: the local reports.
        beacon_inbox: VecDeque<(Beacon, Vec<f64>)>,
        report_inbox: VecDeque<Report>,
        /// Elsewhere: the beacons republished; supervisor's domain: the reports republished.
        beacons: Vec<(Beacon, Vec<f64>)>,
        reports: Vec<Report>,
        /// From domain `d`, publisher `k`: `zin[d * KINDS + k]`.
        zin: Vec<VecDeque<Incoming>>,
        /// Every batch this domain put on Zenoh, decoded.
        batches: Vec<Vec<Estimate>>,
        done: bool,
        /// Coverage: the most estimates republished for one message; messages held back during
        /// the handshake.
        most: usize,
        held: usize,
    }

    /// What a run ends with, compared across schedules: per domain, each sender's republished
    /// estimates (bytes) in order, the beacons and the reports republished (per origin), the
    /// local estimates sent (per sender, in order) and the counters.
    #[derive(Debug, PartialEq)]
    struct Outcome {
        republished: Vec<BTreeMap<u32, Vec<Vec<u8>>>>,
        beacons: Vec<Vec<Vec<u8>>>,
        reports: Vec<BTreeMap<u32, Vec<u64>>>,
        sent: Vec<BTreeMap<u32, Vec<u64>>>,
        counts: Vec<(u64, u64, u64, u64)>,
    }

    fn estimate(i: usize, seq: u64) -> Estimate {
        let x = (i * 1000) as f64 + seq as f64 / 7.0;
        Estimate {
            step: seq + 1,
            sender: i as u32,
            receiver: ALL,
            seq,
            send_time_ns: seq,
            xhat: [x, -x, x / 3.0, 1.0, 2.0, 3.0],
            fdi_statistic: 0.0,
            fdi_threshold: 0.0,
            degraded: seq.is_multiple_of(5) as u32,
            fdi: 0,
            round: 0,
            _pad: 0,
            peer: [0.0; PEER_VALUES],
        }
    }

    fn beacon(kind: BeaconKind, step: u64, seq: u64) -> (Beacon, Vec<f64>) {
        let values = vec![step as f64, 0.5, -(seq as f64)];
        let head = Beacon {
            step,
            sender: SUPERVISOR_ID,
            kind: kind as u32,
            seq,
            n_values: values.len() as u32,
            ..Default::default()
        };
        (head, values)
    }

    /// Checks the notification rule on what one Zenoh message produced: a notification after
    /// every [`NOTIFY_EVERY`] republished estimates and one at the end for the rest; none without
    /// a republication before it; the message ends notified.
    fn check_notifications(outs: &[Out]) -> usize {
        let (mut run, mut republished) = (0, 0);
        for (k, o) in outs.iter().enumerate() {
            match o {
                Out::Republish(_) => {
                    assert!(run < NOTIFY_EVERY, "more than {NOTIFY_EVERY} republished without a notification");
                    run += 1;
                    republished += 1;
                }
                Out::NotifyEstimates => {
                    assert!(run == NOTIFY_EVERY || (run > 0 && k + 1 == outs.len()), "a notification for nothing new");
                    run = 0;
                }
                _ => assert_eq!(outs.len(), 1, "a beacon or report is one action"),
            }
        }
        assert_eq!(run, 0, "a message that republished estimates ends with a notification");
        republished
    }

    /// One pass of domain `d`'s bridge, as [`super::super::run_bridge`]'s loop makes it, over
    /// `take` of the Zenoh messages that have arrived (a random subset of the publishers'
    /// FIFOs, each in order): messages, then the batch of local estimates, the local reports and
    /// beacons. Returns the Zenoh puts, by publisher kind.
    fn pass(sim: &mut Sim, take: usize, rng: &mut impl RngExt) -> Vec<(usize, Vec<u8>)> {
        let mut next = |sim: &mut Sim| {
            let open: Vec<usize> = (0..sim.zin.len()).filter(|&q| !sim.zin[q].is_empty()).collect();
            (!open.is_empty()).then(|| sim.zin[open[rng.random_range(0..open.len())]].pop_front().unwrap())
        };
        if !sim.b.started {
            // the handshake of the supervisor's domain: tokens count, the rest waits
            for _ in 0..take {
                let Some(m) = next(sim) else { break };
                let token = matches!(m, Incoming::Token { .. });
                assert!(sim.b.on_incoming(m, 0).unwrap().is_empty(), "nothing goes out before the start");
                sim.held += !token as usize;
            }
            if sim.b.all_ready() {
                sim.b.start();
            }
            return Vec::new();
        }
        let mut puts = Vec::new();
        let mut local_read = 0;
        let collect = |sim: &mut Sim, local_read: &mut usize| {
            while let Some(e) = sim.est_inbox.pop_front() {
                let local = sim.dom.local(e.sender as usize);
                assert_eq!(sim.b.on_local_estimate(&e), local, "only local estimates are sent on");
                *local_read += local as usize;
            }
        };
        for _ in 0..take {
            let Some(m) = sim.b.next_pending().or_else(|| next(sim)) else { break };
            let outs = sim.b.on_incoming(m, 0).unwrap();
            sim.most = sim.most.max(check_notifications(&outs));
            for o in outs {
                match o {
                    Out::Republish(e) => {
                        collect(sim, &mut local_read);
                        assert!(!sim.dom.local(e.sender as usize) && sim.need[e.sender as usize]);
                        sim.republished.push(*e);
                        // the bridge's own inbox reads what it republished
                        sim.est_inbox.push_back(*e);
                    }
                    Out::NotifyEstimates => {}
                    Out::Beacon(b, v) => sim.beacons.push((b, v)),
                    Out::Report(r) => sim.reports.push(*r),
                    o => panic!("a put in answer to Zenoh: {o:?}"),
                }
            }
        }
        collect(sim, &mut local_read);
        match sim.b.flush() {
            Some(Out::PutEstimates(bytes)) => {
                assert!(!bytes.is_empty() && bytes.len() % ESTIMATE_BYTES == 0, "whole records");
                let batch = estimates_from_bytes(&bytes).unwrap();
                assert_eq!(batch.len(), local_read, "one message holds the pass's local estimates");
                assert!(batch.iter().all(|e| sim.dom.local(e.sender as usize)));
                sim.batches.push(batch);
                puts.push((ESTIMATES, bytes));
            }
            None => assert_eq!(local_read, 0),
            o => panic!("flush gave {o:?}"),
        }
        assert!(sim.b.flush().is_none(), "the batch is sent once");
        while let Some(r) = sim.report_inbox.pop_front() {
            let Out::PutReport(b) = sim.b.on_local_report(&r) else { panic!("a report put") };
            puts.push((REPORTS, b));
        }
        while let Some((h, v)) = sim.beacon_inbox.pop_front() {
            let Out::PutBeacon(b) = sim.b.on_local_beacon(&h, &v) else { panic!("a beacon put") };
            puts.push((BEACONS, b));
        }
        sim.done = sim.b.stopping();
        puts
    }

    /// Runs `k` domains (sensor `i` on domain `placement[i]`, the supervisor on domain 0) under
    /// the schedule of `seed` and returns the outcome, having checked it against what each
    /// domain needs.
    fn run(sc: &Scenario, placement: &[usize], k: usize, steps: u64, seed: u64) -> (Outcome, usize, usize) {
        let n = sc.n();
        let file = crate::deploy::domain::DeploymentFile::local("r", placement, &(0..k as u16).collect::<Vec<_>>());
        let mut sims: Vec<Sim> = (0..k)
            .map(|d| {
                let dom = file.domain(&format!("h{d}")).unwrap();
                let need = needed(sc, &dom);
                Sim {
                    b: Bridge::new(&format!("bridge h{d}"), &dom, need.clone()),
                    dom,
                    need,
                    est_inbox: VecDeque::new(),
                    republished: Vec::new(),
                    beacon_inbox: VecDeque::new(),
                    report_inbox: VecDeque::new(),
                    beacons: Vec::new(),
                    reports: Vec::new(),
                    zin: vec![VecDeque::new(); k * KINDS],
                    batches: Vec::new(),
                    done: false,
                    most: 0,
                    held: 0,
                }
            })
            .collect();
        // every domain's `alive` and `ready` tokens reach every other domain
        for (from, to) in (0..k).flat_map(|a| (0..k).map(move |b| (a, b))).filter(|(a, b)| a != b) {
            for what in [Token::Alive, Token::Ready] {
                sims[to].zin[from * KINDS + TOKENS].push_back(Incoming::Token { what, d: from, put: true });
            }
        }
        const REPORTS_PER_DOMAIN: u64 = 3;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let (mut next_seq, mut beacons_sent, mut reports_sent) = (vec![0u64; n], 0u64, vec![0u64; k]);
        let mut exit_sent = false;
        let mut rounds = 0;
        while !sims.iter().all(|s| s.done) {
            rounds += 1;
            assert!(rounds < 1_000_000, "no progress (seed {seed})");
            match rng.random_range(0..4) {
                0 => {
                    // a burst of the sensors' estimates
                    for _ in 0..rng.random_range(1..=3 * n) {
                        let left: Vec<usize> = (0..n).filter(|&i| next_seq[i] < steps).collect();
                        if let Some(&i) = left.get(rng.random_range(0..left.len().max(1))) {
                            sims[placement[i]].est_inbox.push_back(estimate(i, next_seq[i]));
                            next_seq[i] += 1;
                        }
                    }
                }
                1 if beacons_sent <= steps => {
                    let kind = if beacons_sent < steps { BeaconKind::Step } else { BeaconKind::Stop };
                    sims[0].beacon_inbox.push_back(beacon(kind, (beacons_sent + 1).min(steps), beacons_sent));
                    beacons_sent += 1;
                }
                2 => {
                    let d = rng.random_range(1..k);
                    if reports_sent[d] < REPORTS_PER_DOMAIN {
                        let r = crate::deploy::report(
                            steps,
                            d as u32,
                            ReportKind::BeaconHop,
                            &Histogram::default(),
                            (0, 0),
                        );
                        sims[d].report_inbox.push_back(Report { seq: reports_sent[d], ..r });
                        reports_sent[d] += 1;
                    }
                }
                _ => {
                    let d = rng.random_range(0..k);
                    if sims[d].done {
                        continue;
                    }
                    let arrived: usize = sims[d].zin.iter().map(VecDeque::len).sum();
                    let take = rng.random_range(0..=arrived + sims[d].b.pending.len());
                    for (kind, bytes) in pass(&mut sims[d], take, &mut rng) {
                        for to in (0..k).filter(|&to| to != d) {
                            let m = match kind {
                                ESTIMATES => Incoming::Estimates(bytes.clone()),
                                BEACONS => Incoming::Beacon(bytes.clone()),
                                _ if to == 0 => Incoming::Report(bytes.clone()),
                                _ => continue,
                            };
                            sims[to].zin[d * KINDS + kind].push_back(m);
                        }
                    }
                }
            }
            // the supervisor sends the exit beacon once the run is complete: every needed
            // estimate, the stop beacon and every report republished where they are needed
            let complete = sims.iter().all(|s| {
                let want: u64 = s.need.iter().filter(|&&x| x).count() as u64 * steps;
                s.republished.len() as u64 == want && (s.dom.has_supervisor() || s.beacons.len() as u64 == steps + 1)
            }) && sims[0].reports.len() as u64 == REPORTS_PER_DOMAIN * (k as u64 - 1);
            if complete && !exit_sent {
                sims[0].beacon_inbox.push_back(beacon(BeaconKind::Exit, steps, steps + 1));
                exit_sent = true;
            }
            assert!(exit_sent || sims.iter().all(|s| !s.done), "a bridge stopped before the exit beacon");
        }
        // the end: the others' `bye`, then their `alive` goes: not a loss
        for s in &mut sims {
            for d in (0..k).filter(|&d| d != s.dom.index) {
                s.b.on_token(Token::Bye, d, true).unwrap();
                s.b.on_token(Token::Alive, d, false).unwrap();
            }
            assert!(s.b.all_gone());
        }
        check(&sims, steps, k);
        let most = sims.iter().map(|s| s.most).max().unwrap_or(0);
        (outcome(&sims), most, sims[0].held)
    }

    /// Every estimate is delivered exactly once, in order per sender, to the domains that need
    /// it (and only those); every local estimate left its domain exactly once, in order, in
    /// whole-record batches; every beacon reached every other domain once, in order; every report
    /// reached the supervisor's domain once, in order per domain.
    fn check(sims: &[Sim], steps: u64, k: usize) {
        let n = sims[0].need.len();
        for s in sims {
            let d = s.dom.index;
            let got = |j: usize| s.republished.iter().filter(|e| e.sender as usize == j).collect::<Vec<_>>();
            for j in 0..n {
                let got = got(j);
                if s.need[j] {
                    assert_eq!(got.len() as u64, steps, "domain {d}, sender {j}: each estimate once");
                    for (m, e) in got.iter().enumerate() {
                        assert_eq!(to_bytes(*e), to_bytes(&estimate(j, m as u64)), "domain {d}, sender {j}, seq {m}");
                    }
                } else {
                    assert!(got.is_empty(), "domain {d} republished sender {j}, which it does not need");
                }
            }
            let sent: Vec<&Estimate> = s.batches.iter().flatten().collect();
            for i in s.dom.sensors() {
                let seqs: Vec<u64> = sent.iter().filter(|e| e.sender as usize == i).map(|e| e.seq).collect();
                assert_eq!(
                    seqs,
                    (0..steps).collect::<Vec<_>>(),
                    "domain {d}: local sensor {i} sent once each, in order"
                );
            }
            assert_eq!(sent.len() as u64, s.dom.sensors().len() as u64 * steps);
            let st = s.b.stats();
            assert_eq!(st.estimates_out, sent.len() as u64);
            assert_eq!(st.estimates_in, s.republished.len() as u64);
            if s.dom.has_supervisor() {
                assert_eq!(s.reports.len(), 3 * (k - 1));
                for from in 1..k {
                    let seqs: Vec<u64> =
                        s.reports.iter().filter(|r| r.sender as usize == from).map(|r| r.seq).collect();
                    assert_eq!(seqs, vec![0, 1, 2], "reports of domain {from}");
                }
            } else {
                let want: Vec<(u32, u64)> = (0..=steps + 1)
                    .map(|s| {
                        (
                            if s < steps {
                                0
                            } else if s == steps {
                                1
                            } else {
                                2
                            },
                            s,
                        )
                    })
                    .collect();
                let got: Vec<(u32, u64)> = s.beacons.iter().map(|(b, _)| (b.kind, b.seq)).collect();
                assert_eq!(got, want, "domain {d}: every beacon once, in order");
                assert!(s.beacons.iter().all(|(b, v)| v.len() == b.n_values as usize && v[0] == b.step as f64));
            }
        }
    }

    fn outcome(sims: &[Sim]) -> Outcome {
        let by_sender = |es: &mut dyn Iterator<Item = &Estimate>| {
            let mut m: BTreeMap<u32, Vec<Vec<u8>>> = BTreeMap::new();
            for e in es {
                m.entry(e.sender).or_default().push(to_bytes(e).to_vec());
            }
            m
        };
        Outcome {
            republished: sims.iter().map(|s| by_sender(&mut s.republished.iter())).collect(),
            beacons: sims.iter().map(|s| s.beacons.iter().map(|(b, v)| beacon_to_bytes(b, v)).collect()).collect(),
            reports: sims
                .iter()
                .map(|s| {
                    let mut m: BTreeMap<u32, Vec<u64>> = BTreeMap::new();
                    s.reports.iter().for_each(|r| m.entry(r.sender).or_default().push(r.seq));
                    m
                })
                .collect(),
            sent: sims
                .iter()
                .map(|s| {
                    let mut m: BTreeMap<u32, Vec<u64>> = BTreeMap::new();
                    s.batches.iter().flatten().for_each(|e| m.entry(e.sender).or_default().push(e.seq));
                    m
                })
                .collect(),
            counts: sims
                .iter()
                .map(|s| {
                    let st = s.b.stats();
                    (st.estimates_in, st.estimates_out, st.beacons, st.reports)
                })
                .collect(),
        }
    }

    /// The relay without Zenoh or iceoryx2: two and three simulated domains, each a [`Bridge`]
    /// whose iceoryx2 services and Zenoh links are in-memory queues (one FIFO per publisher and
    /// link, as Zenoh orders), driven by a seeded random schedule that interleaves the sensors'
    /// estimates, the supervisor's beacons (step, stop, and exit once the run is complete), the
    /// domains' reports, and bridge passes over a random subset of the messages that arrived
    /// (so the supervisor's domain also holds messages back during its handshake). It proves
    /// that: every estimate is republished exactly once, in order per sender, on every domain
    /// that needs its sender and on no other (the supervisor's domain needs every remote
    /// sender), and a bridge never sends on what it republished itself; each pass's local
    /// estimates leave as one message of whole 104-byte records, each exactly once and in order;
    /// the receivers are notified after every 8 republished estimates and at the end of each
    /// message, and never for nothing new; beacons and reports arrive once each, in order; no
    /// bridge stops before the exit beacon and every bridge stops after it; and the outcome
    /// (what each domain got from each sender, byte for byte, and the counters) is the same
    /// under every schedule. It also checks that the schedules reach the rules: some message
    /// republishes more than 8 estimates, and the supervisor's domain holds messages back.
    #[test]
    fn relay_delivers_each_estimate_once_in_order_under_any_schedule() {
        let sc = Scenario::load(None, &Default::default()).unwrap();
        let n = sc.n();
        let steps = 40;
        for k in [2usize, 3] {
            let placement: Vec<usize> = (0..n).map(|i| i % k).collect();
            let (first, mut most, mut held) = run(&sc, &placement, k, steps, 0);
            for seed in 1..25 {
                let (o, m, h) = run(&sc, &placement, k, steps, seed);
                assert_eq!(o, first, "{k} domains, seed {seed}");
                (most, held) = (most.max(m), held + h);
            }
            // the schedules reach the rules under test
            assert!(most > NOTIFY_EVERY as usize, "{k} domains: at most {most} estimates in one message");
            assert!(held > 0, "{k} domains: nothing held back during the handshake");
        }
    }

    /// A batch that is not whole records is refused, naming its length; so is a short report or a
    /// beacon whose values do not match its header.
    #[test]
    fn malformed_messages_are_refused() {
        let f = crate::deploy::domain::DeploymentFile::local("r", &[0, 1, 0, 1], &[1, 2]);
        let dom = f.domain("h0").unwrap();
        let mut b = Bridge::new("bridge h0", &dom, vec![false, true, false, true]);
        b.on_token(Token::Ready, 1, true).unwrap();
        b.start();
        let e = b.on_incoming(Incoming::Estimates(vec![0; 2 * ESTIMATE_BYTES + 1]), 0).unwrap_err().to_string();
        assert!(e.contains("estimates of 1569 bytes from Zenoh, not a whole number of 784-byte estimates"), "{e}");
        assert!(b.on_incoming(Incoming::Report(vec![0; 10]), 0).is_err());
        let (h, v) = beacon(BeaconKind::Step, 1, 0);
        let mut bytes = beacon_to_bytes(&h, &v);
        bytes.pop();
        assert!(b.on_incoming(Incoming::Beacon(bytes), 0).is_err());
        // 17 needed estimates in one message: notified after 8, 16 and at the end; the local and
        // unneeded ones are skipped
        let batch: Vec<u8> =
            (0..20u64).flat_map(|s| to_bytes(&estimate(if s < 17 { 1 } else { 2 }, s)).to_vec()).collect();
        let outs = b.on_incoming(Incoming::Estimates(batch), 0).unwrap();
        assert_eq!(check_notifications(&outs), 17);
        assert_eq!(outs.iter().filter(|o| matches!(o, Out::NotifyEstimates)).count(), 3);
        assert!(b.on_incoming(Incoming::Estimates(Vec::new()), 0).unwrap().is_empty(), "no notification for nothing");
    }
}
