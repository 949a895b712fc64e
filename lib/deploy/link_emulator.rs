//! `link-emulator`: a delay line per directed link `j -> i`.
//!
//! It subscribes to every estimate and releases each one to its receiver by its time stamp:
//! - lock-step mode: as soon as it arrives ([`lockstep_ready`]); the receiver holds stamp `m`
//!   until its step `m + tau_ij + 1` (the step that uses it), so the delay is the receiver's rule
//!   and a receiver may run up to `tau_ij + 1` steps ahead of its sender;
//! - real-time mode: `tau_ij * P` of wall-clock time after the sender's send time.
//!
//! Releases on a link keep the order of the stamps. Gaps and reordering are counted and stop the
//! run.
//!
//! Under a link model ([`crate::run::link_model`]: not `fixed`, or with drops) each estimate gets, on
//! each link, the next delay `d` and drop of that link's streams (the same draws as the in-process
//! simulator, in stamp order) and is released for step `m + 1 + d`, or never. The receiver cannot
//! tell a lost sample from a late one, so the emulator closes every step of every link with an
//! end-of-step mark (a `LinkSample` with `tau = `[`END_OF_STEP`], `step = k`): every sample that
//! arrives for step `k` on that link was released before it. Mark `k` goes out once the sender has
//! published `k - 1` (every stamp that can arrive by `k` exists), the receiver has published
//! `k - 1` (lock-step) and the supervisor's beacon `k` was seen; in real time a sample is also
//! held until `send_time + d P`. Stamps on a link may then be released out of order (a later
//! stamp with a shorter delay); the per-link `seq` stays gap-free. [`LinkEmulator`] is the role as a state machine; [`run_link_emulator`] wires it to
//! iceoryx2.

use std::collections::{BTreeMap, VecDeque};

use super::histogram::Histogram;
use super::lifecycle::{mono_ns, waitset, Timer};
use super::payload::*;
use super::services::{settle, Inbox, Outbox, ServiceKind};
use super::{lost, report, Ctx, Flow, IpcError, Mode, RoleArgs, RoleContext};
use crate::run::link_model::LinkDraws;
use crate::run::scenario::Scenario;

/// `LinkSample::tau` of an end-of-step mark (link model only): link `sender -> receiver` has
/// released everything that arrives for step `step`; `xhat` is unused (zero).
pub const END_OF_STEP: u64 = u64::MAX;

/// One directed link `from -> to` and the estimates in flight on it.
struct Line {
    from: usize,
    to: usize,
    tau: u64,
    queue: VecDeque<Estimate>,
    seq: u64,
    /// Link model: the link's delay and drop streams (trial 0).
    draws: Option<LinkDraws>,
    /// Link model: samples in flight by (arrival step, stamp), with their drawn delay.
    inflight: BTreeMap<(u64, u64), (Estimate, u64)>,
    /// Link model: the last step closed by an end-of-step mark.
    marked: u64,
    /// Fixed delays: the newest stamp released (0: none yet).
    released: u64,
}

/// Every link of the network as a delay line.
pub struct LinkEmulator {
    role: String,
    n: usize,
    lines: Vec<Line>,
    /// Lines leaving each sensor.
    out_lines: Vec<Vec<usize>>,
    /// Newest stamp published by each sensor (all its rounds).
    clock: Vec<u64>,
    next_seq: Vec<u64>,
    /// Samples a step per sensor (a peer's consensus rounds, else 1), and the round each
    /// sensor's next sample must be.
    rounds: usize,
    next_round: Vec<usize>,
    next_beacon_seq: u64,
    stop_at: Option<u64>,
    reported: bool,
    /// Real time: the step period in ns; lock-step: `None`.
    period_ns: Option<u64>,
    h_est: Histogram,
    h_late: Histogram,
    /// Link model: the newest beacon step seen.
    max_beacon: u64,
    /// Link model: samples dropped.
    dropped: u64,
    /// Senders whose estimates this emulator must see (multi-host: its domain's sensors and
    /// their neighbours; one host: every sensor).
    expected: Vec<bool>,
    /// Sender id of its reports ([`super::domain::emulator_id`]).
    id: u32,
    /// Senders on this emulator's own host: only their hop is recorded (the iceoryx2 hop; a
    /// remote estimate's hop is the bridge's `cross_domain_estimate_us`).
    local: Vec<bool>,
    /// Lock-step with fixed delays on one host: a receiver is notified only when its next step's
    /// link inputs are all released ([`LinkEmulator::release_due`]), not at every release.
    wake_when_complete: bool,
    /// Lines ending at each receiver.
    in_lines: Vec<Vec<usize>>,
    /// The newest step of each receiver whose completed inputs were notified.
    notified_for: Vec<u64>,
    /// Receivers to check for completed inputs: a release reached them or their clock moved.
    dirty: Vec<bool>,
}

impl LinkEmulator {
    pub fn new(role: &str, sc: &Scenario, mode: Mode, period_ns: u64) -> Self {
        Self::for_domain(role, sc, mode, period_ns, None)
    }

    /// The emulator of domain `dom`: the links `j -> i` that end on it (receiver `i` local).
    pub fn for_domain(
        role: &str,
        sc: &Scenario,
        mode: Mode,
        period_ns: u64,
        dom: Option<&super::domain::Domain>,
    ) -> Self {
        let n = sc.n();
        let mut lines = Vec::new();
        let mut out_lines = vec![Vec::new(); n];
        let mut expected = vec![dom.is_none(); n];
        for i in (0..n).filter(|&i| dom.is_none_or(|d| d.local(i))) {
            expected[i] = true;
            for &j in sc.system.graph.neighbors(i) {
                expected[j] = true;
            }
            for &j in sc.system.graph.neighbors(i) {
                out_lines[j].push(lines.len());
                let draws = (!sc.links.is_fixed()).then(|| sc.links.draws(sc.seed, 0, &sc.system.delays, i, j));
                lines.push(Line {
                    from: j,
                    to: i,
                    tau: sc.system.delays.tau(i, j) as u64,
                    queue: VecDeque::new(),
                    seq: 0,
                    draws,
                    inflight: BTreeMap::new(),
                    marked: 0,
                    released: 0,
                });
            }
        }
        let mut in_lines = vec![Vec::new(); n];
        for (l, line) in lines.iter().enumerate() {
            in_lines[line.to].push(l);
        }
        LinkEmulator {
            role: role.to_string(),
            n,
            lines,
            out_lines,
            clock: vec![0; n],
            next_seq: vec![0; n],
            rounds: 1,
            next_round: vec![0; n],
            next_beacon_seq: 0,
            stop_at: None,
            reported: false,
            period_ns: (mode == Mode::Realtime).then_some(period_ns),
            h_est: Histogram::default(),
            h_late: Histogram::default(),
            max_beacon: 0,
            dropped: 0,
            expected,
            id: super::domain::emulator_id(dom.map_or(0, |d| d.index)),
            local: (0..n).map(|j| dom.is_none_or(|d| d.local(j))).collect(),
            wake_when_complete: mode == Mode::Lockstep && sc.links.is_fixed() && dom.is_none(),
            in_lines,
            notified_for: vec![0; n],
            dirty: vec![false; n],
        }
    }

    /// Sensor-nodes that publish `rounds` samples a step, one per consensus round of a peer of
    /// the literature ([`super::peer_node`]): each is released on its own, a stamp is complete
    /// after its last round.
    /// A peer's nodes wait for other inputs than the paper's filter (the rounds of a step), so
    /// every release notifies its receiver (no [`LinkEmulator::completed_receivers`]).
    pub fn with_rounds(mut self, rounds: usize) -> Self {
        self.rounds = rounds.max(1);
        self.wake_when_complete = false;
        self
    }

    /// Samples dropped so far by the link model.
    pub fn dropped(&self) -> u64 {
        self.dropped
    }

    /// A beacon: only stop and exit concern the emulator.
    pub fn on_beacon(&mut self, b: &Beacon) -> Result<Flow, IpcError> {
        if b.seq != self.next_beacon_seq {
            return Err(lost(&self.role, "beacon", b.seq, self.next_beacon_seq));
        }
        self.next_beacon_seq += 1;
        match Command::try_from(b).map_err(|source| IpcError::Decode { role: self.role.clone(), source })? {
            Command::Step { step, .. } => self.max_beacon = self.max_beacon.max(step),
            Command::Stop { last_step } => self.stop_at = Some(last_step),
            Command::Exit => {
                if !self.reported {
                    return Err(IpcError::Protocol {
                        role: self.role.clone(),
                        msg: "the supervisor sent exit before the emulator finished".into(),
                    });
                }
                return Ok(Flow::Exit);
            }
        }
        Ok(Flow::Continue)
    }

    /// A sensor's estimate: onto every line leaving the sensor.
    pub fn on_estimate(&mut self, e: &Estimate, now_ns: u64) -> Result<(), IpcError> {
        let j = e.sender as usize;
        if j >= self.n {
            let msg = format!("estimate from sensor {j}, the scenario has {}", self.n);
            return Err(IpcError::Protocol { role: self.role.clone(), msg });
        }
        if self.local[j] {
            self.h_est.record(now_ns.saturating_sub(e.send_time_ns));
        }
        if e.seq != self.next_seq[j] || e.step != self.clock[j] + 1 {
            return Err(lost(&self.role, &format!("estimate of sensor {j} (stamp)"), e.step, self.clock[j] + 1));
        }
        if e.round as usize != self.next_round[j] {
            let msg = format!(
                "estimate of sensor {j} stamped {} is round {}, expected round {} of {}",
                e.step, e.round, self.next_round[j], self.rounds
            );
            return Err(IpcError::Protocol { role: self.role.clone(), msg });
        }
        self.next_seq[j] += 1;
        self.next_round[j] += 1;
        if self.next_round[j] == self.rounds {
            self.next_round[j] = 0;
            self.clock[j] = e.step;
            self.dirty[j] = true;
        }
        for &l in &self.out_lines[j] {
            let line = &mut self.lines[l];
            match &mut line.draws {
                None => line.queue.push_back(*e),
                Some(d) => {
                    let fate = d.next_sample();
                    if fate.dropped {
                        self.dropped += 1;
                    } else {
                        line.inflight.insert((e.step + 1 + fate.delay as u64, e.step), (*e, fate.delay as u64));
                    }
                }
            }
        }
        Ok(())
    }

    /// [`LinkEmulator::release_due`] under a link model: per link, every sample arriving for the
    /// next step to close, then that step's end-of-step mark (module docs).
    fn release_links(
        &mut self,
        now_ns: u64,
        mut release: impl FnMut(usize, LinkSample) -> Result<(), IpcError>,
    ) -> Result<(Vec<bool>, Option<u64>), IpcError> {
        let mut touched = vec![false; self.n];
        let mut next_due: Option<u64> = None;
        for line in &mut self.lines {
            'steps: loop {
                let k = line.marked + 1;
                if self.clock[line.from] + 1 < k || self.clock[line.to] + 1 < k || self.max_beacon < k {
                    break;
                }
                while let Some((&(arrival, stamp), &(e, d))) = line.inflight.first_key_value() {
                    if arrival > k {
                        break;
                    }
                    let due_ns = self.period_ns.map(|p| e.send_time_ns + d * p);
                    if let Some(due) = due_ns.filter(|&due| now_ns < due) {
                        next_due = Some(next_due.map_or(due, |a: u64| a.min(due)));
                        break 'steps;
                    }
                    let t = mono_ns();
                    release(
                        line.to,
                        link_sample(line.from, line.to, line.seq, stamp, t, Some((&e, due_ns.unwrap_or(0))), d),
                    )?;
                    if let Some(due) = due_ns {
                        self.h_late.record(t.saturating_sub(due));
                    }
                    line.seq += 1;
                    line.inflight.pop_first();
                }
                release(line.to, link_sample(line.from, line.to, line.seq, k, mono_ns(), None, END_OF_STEP))?;
                line.seq += 1;
                line.marked = k;
                touched[line.to] = true;
            }
        }
        Ok((touched, next_due))
    }

    /// Releases every sample that is due at `now_ns` through `release(receiver, sample)`.
    /// Returns which receivers got something and, in real time, when the next release is due.
    pub fn release_due(
        &mut self,
        now_ns: u64,
        mut release: impl FnMut(usize, LinkSample) -> Result<(), IpcError>,
    ) -> Result<(Vec<bool>, Option<u64>), IpcError> {
        if self.lines.iter().any(|l| l.draws.is_some()) {
            return self.release_links(now_ns, release);
        }
        let mut touched = vec![false; self.n];
        let mut next_due: Option<u64> = None;
        for line in &mut self.lines {
            while let Some(e) = line.queue.front() {
                let due_ns = self.period_ns.map(|p| e.send_time_ns + line.tau * p);
                let ready = match due_ns {
                    Some(d) => now_ns >= d,
                    None => lockstep_ready(self.clock[line.to], e.step, line.tau),
                };
                if !ready {
                    next_due = match (next_due, due_ns) {
                        (Some(a), Some(b)) => Some(a.min(b)),
                        (a, b) => a.or(b),
                    };
                    break;
                }
                let t = mono_ns();
                release(
                    line.to,
                    link_sample(line.from, line.to, line.seq, e.step, t, Some((e, due_ns.unwrap_or(0))), line.tau),
                )?;
                if let Some(d) = due_ns {
                    self.h_late.record(t.saturating_sub(d));
                }
                line.seq += 1;
                line.released = e.step;
                touched[line.to] = true;
                line.queue.pop_front();
            }
        }
        if self.wake_when_complete {
            for (d, t) in self.dirty.iter_mut().zip(&touched) {
                *d |= *t;
            }
            touched = self.completed_receivers();
        }
        Ok((touched, next_due))
    }

    /// The receivers whose next step now has every link input released and were not told yet:
    /// one notification per receiver and step instead of one per release (the receiver can do
    /// nothing with part of its inputs). The receiver's next step is the one after its newest
    /// estimate seen here; it waits only for inputs of that step, since it publishes every step
    /// it runs, and its estimate reaches this emulator before it can wait for the next.
    fn completed_receivers(&mut self) -> Vec<bool> {
        let mut wake = vec![false; self.n];
        for i in 0..self.n {
            if !std::mem::take(&mut self.dirty[i]) || !self.local[i] {
                continue;
            }
            let k = self.clock[i] + 1;
            if k <= self.notified_for[i] {
                continue;
            }
            let lines = &self.lines;
            let complete = self.in_lines[i]
                .iter()
                .all(|&l| crate::math::network::due_stamp(k, lines[l].tau as usize) <= lines[l].released as i64);
            if complete {
                self.notified_for[i] = k;
                wake[i] = true;
            }
        }
        wake
    }

    /// The end-of-run reports, once, when every sensor has published the last step.
    pub fn take_reports(&mut self, waiter: (u64, u64)) -> Option<[Report; 2]> {
        let s = self.stop_at?;
        let watched = || self.clock.iter().zip(&self.expected).filter(|(_, e)| **e).map(|(c, _)| *c);
        if self.reported || watched().any(|c| c < s) {
            return None;
        }
        self.reported = true;
        let done = watched().min().unwrap_or(0);
        Some([
            report(done, self.id, ReportKind::EstimateHop, &self.h_est, waiter),
            report(done, self.id, ReportKind::Lateness, &self.h_late, waiter),
        ])
    }

    /// What the emulator is waiting for, for a timeout message.
    pub fn waiting_for(&self) -> String {
        if self.reported {
            return "the supervisor's exit beacon".to_string();
        }
        let (j, c) = self
            .clock
            .iter()
            .enumerate()
            .filter(|(j, _)| self.expected[*j])
            .min_by_key(|(_, c)| **c)
            .map(|(j, c)| (j, *c))
            .unwrap_or((0, 0));
        format!("the estimate of sensor {j} stamped {}", c + 1)
    }
}

/// Runs the link emulator until the supervisor's exit beacon.
pub fn run_link_emulator(args: &RoleArgs) -> Result<(), IpcError> {
    let role = "link-emulator".to_string();
    let cx = RoleContext::load(&role, args)?;
    let n = cx.sc.n();
    let mut me = LinkEmulator::for_domain(&role, &cx.sc, cx.mode, cx.period_ns, cx.domain.as_ref());
    if let Some(p) = cx.peer {
        me = me.with_rounds(p.rounds);
    }

    let node = cx.node("link-emulator")?;
    let beacons = Inbox::<[f64], Beacon>::open(&node, &role, &cx.spec(ServiceKind::Beacon))?;
    let estimates = Inbox::<Estimate>::open(&node, &role, &cx.spec(ServiceKind::Estimate))?;
    // one outbox per receiver on this domain (every sensor on one host)
    let links = (0..n)
        .map(|i| match &cx.domain {
            Some(d) if !d.local(i) => Ok(None),
            _ => Outbox::<LinkSample>::open(&node, &role, &cx.spec(ServiceKind::Link(i)), cx.timeout).map(Some),
        })
        .collect::<Result<Vec<_>, _>>()?;
    let link = |i: usize| links[i].as_ref().expect("a line ends only on a local receiver");
    let reports = Outbox::<Report>::open(&node, &role, &cx.spec(ServiceKind::Report), cx.timeout)?;
    let ws = waitset(&role)?;
    let _gb = ws.attach_notification(&beacons).ctx(&role, "attaching the beacon inbox")?;
    let _ge = ws.attach_notification(&estimates).ctx(&role, "attaching the estimate inbox")?;
    let timer = Timer::new(&role)?;
    let _gt = ws.attach_notification(&timer).ctx(&role, "attaching the release timer")?;

    let mut waiter = cx.waiter();
    loop {
        beacons.drain()?;
        estimates.drain()?;
        timer.clear();
        while let Some(b) = beacons.receive()? {
            let b = b.user_header();
            waiter.progressed(beacons.noticed(), b.send_time_ns);
            if me.on_beacon(b)? == Flow::Exit {
                return Ok(());
            }
        }
        while let Some(e) = estimates.receive()? {
            waiter.progressed(estimates.noticed(), e.send_time_ns);
            me.on_estimate(&e, mono_ns())?;
        }
        let (touched, next_due) = me.release_due(mono_ns(), |i, s| link(i).send(s))?;
        for (i, _) in touched.iter().enumerate().filter(|(_, t)| **t) {
            link(i).notify()?;
        }
        if let Some(rs) = me.take_reports((waiter.recovered, waiter.interrupted)) {
            for r in rs {
                reports.send_with(r)?;
            }
            reports.notify()?;
        }
        // wait for events, or until shortly before the next release is due (real time)
        match release_wake(next_due, mono_ns(), cx.spin_ns) {
            Wake::Spin(t) => {
                while mono_ns() < t {
                    std::hint::spin_loop();
                }
                continue;
            }
            Wake::At(t) => timer.arm_at(t),
            Wake::Idle => timer.disarm(),
        }
        if !settle(&[&beacons, &estimates])? {
            waiter.wait(&ws, || me.waiting_for())?;
        }
    }
}

/// The lock-step release rule of stamp `stamp` on a link of delay `tau` to a receiver that has
/// published up to `receiver_clock`: at once. The receiver's filter takes stamp `m` at its step
/// `m + tau + 1` (eq. 12, [`crate::math::filter::SensorFilter::deliver`] holds earlier arrivals), so
/// releasing early changes no estimate, and it takes the emulator off the critical path: before,
/// a sample waited for the receiver to publish `m + tau`, one emulator round trip per step on
/// every link. The supervisor's beacon look-ahead ([`super::services::lockstep_window`]) bounds
/// what is in flight.
pub fn lockstep_ready(receiver_clock: u64, stamp: u64, tau: u64) -> bool {
    let _ = (receiver_clock, stamp, tau);
    true
}

/// How the emulator waits for its next real-time release.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Wake {
    /// The release is due within the spin window: spin until this time, then release.
    Spin(u64),
    /// Sleep on the timerfd until this time (the spin window before the due time).
    At(u64),
    /// Nothing due: wait for events only.
    Idle,
}

/// The release rule of real time: sleep on the timerfd until `spin_ns` before `due`, then spin
/// to the due time, so that a release is late by the spin's granularity rather than by the
/// timer's wake-up latency (`spin_ns` 0: sleep until the due time itself).
pub fn release_wake(due: Option<u64>, now_ns: u64, spin_ns: u64) -> Wake {
    match due {
        None => Wake::Idle,
        Some(t) if spin_ns > 0 && t <= now_ns + spin_ns => Wake::Spin(t),
        Some(t) => Wake::At(t - spin_ns),
    }
}

/// The sample of link `from -> to` with sequence number `seq` and stamp `step`, sent at
/// `send_time_ns`: the estimate `e` due at `due_ns` (0 in lock-step), or with `None` an
/// end-of-step mark (`tau` = [`END_OF_STEP`], no payload).
fn link_sample(
    from: usize,
    to: usize,
    seq: u64,
    step: u64,
    send_time_ns: u64,
    e: Option<(&Estimate, u64)>,
    tau: u64,
) -> LinkSample {
    let (origin_send_time_ns, due_time_ns, xhat, degraded, round, peer) = match e {
        Some((e, due)) => (e.send_time_ns, due, e.xhat, e.degraded, e.round, e.peer),
        None => (0, 0, [0.0; 6], 0, 0, [0.0; PEER_VALUES]),
    };
    LinkSample {
        step,
        sender: from as u32,
        receiver: to as u32,
        seq,
        send_time_ns,
        origin_send_time_ns,
        due_time_ns,
        tau,
        xhat,
        degraded,
        round,
        peer,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Over the domains of a multi-host run, the emulators' links partition the network's: every
    /// directed link `j -> i` is released by exactly one emulator, the one of receiver `i`'s
    /// domain, and each reports under its own sender id.
    #[test]
    fn domain_emulators_partition_the_links() {
        use crate::run::scenario::Overrides;
        use std::collections::BTreeSet;
        let sc = Scenario::load(None, &Overrides::default()).unwrap();
        let n = sc.n();
        let f = super::super::domain::DeploymentFile::local("t", &[0, 1, 2, 0, 1, 2][..n], &[1, 2, 3]);
        let mut seen = BTreeSet::new();
        for d in 0..3 {
            let dom = f.domain(&format!("h{d}")).unwrap();
            let mut em = LinkEmulator::for_domain("e", &sc, Mode::Lockstep, 0, Some(&dom));
            assert_eq!(em.id, super::super::domain::emulator_id(d));
            for j in 0..n {
                let e = Estimate {
                    step: 1,
                    sender: j as u32,
                    receiver: ALL,
                    seq: 0,
                    send_time_ns: 0,
                    xhat: [j as f64; 6],
                    fdi_statistic: 0.0,
                    fdi_threshold: 0.0,
                    degraded: 0,
                    fdi: 0,
                    round: 0,
                    _pad: 0,
                    peer: [0.0; PEER_VALUES],
                };
                em.on_estimate(&e, 0).unwrap();
            }
            em.release_due(0, |to, s| {
                assert!(dom.local(to), "domain {d} released to remote sensor {to}");
                assert!(seen.insert((s.sender as usize, to)), "link {} -> {to} released twice", s.sender);
                Ok(())
            })
            .unwrap();
        }
        let all: BTreeSet<(usize, usize)> =
            (0..n).flat_map(|i| sc.system.graph.neighbors(i).iter().map(move |&j| (j, i))).collect();
        assert_eq!(seen, all);
    }

    /// The spin window: sleep until `spin` before the due time, spin inside the window, and a
    /// window of 0 sleeps until the due time itself.
    #[test]
    fn release_sleeps_then_spins_inside_the_window() {
        assert_eq!(release_wake(None, 10, 5), Wake::Idle);
        assert_eq!(release_wake(Some(100), 10, 20), Wake::At(80));
        assert_eq!(release_wake(Some(100), 80, 20), Wake::Spin(100));
        assert_eq!(release_wake(Some(100), 200, 20), Wake::Spin(100));
        assert_eq!(release_wake(Some(100), 99, 0), Wake::At(100));
    }
}
