//! `sensor-node --id i`: one sensor's filter in its own process.
//!
//! Per step `k` it waits for its beacon (the measurement `y_i(k)`) and for every neighbour
//! estimate due at `k` (stamp `k-1-tau_ij`; stamps `<= 0` are `xhat_0` and never travel), hands
//! them to [`SensorFilter::deliver_marked`] with their sender's degraded mark, runs
//! [`SensorFilter::step`] (eq. 12-13) and publishes `xhat_i(k)` with its own mark and FDI test.
//!
//! Under a link model ([`crate::run::link_model`]) the samples come as they arrive, in any stamp
//! order and some never, each closed per step by the emulator's end-of-step mark
//! ([`super::link_emulator::END_OF_STEP`]); step `k` runs once every link is closed for `k`, with
//! the samples that arrived for steps `<= k` handed over by [`SensorFilter::receive`].
//!
//! When the launch records (`--link-times FILE`), the node appends the send, release and read
//! time of every link sample a step uses to its file ([`crate::io::link_times`]): a 48-byte copy
//! into a buffer per sample, written out every 1365 samples and before its end-of-run reports.
//!
//! [`SensorNode`] is the role as a state machine, one method per event; [`run_sensor_node`] wires
//! it to iceoryx2.

use std::collections::VecDeque;

use nalgebra::{Matrix6, Vector6};

use super::histogram::Histogram;
use super::lifecycle::{mono_ns, waitset};
use super::link_emulator::END_OF_STEP;
use super::payload::*;
use super::services::{settle, Inbox, Outbox, ServiceKind};
use super::{lost, report, Ctx, Flow, IpcError, RoleArgs, RoleContext};
use crate::io::link_times::{LinkTime, LinkTimeWriter};
use crate::math::filter::{DelayCompensation, SensorFilter};
use crate::run::scenario::Scenario;
use crate::run::simulation::make_filters;

/// One sensor of the deployment: its filter and the inputs that have arrived for it.
pub struct SensorNode {
    role: String,
    id: usize,
    n: usize,
    filter: SensorFilter,
    nbrs: Vec<usize>,
    taus: Vec<usize>,
    /// Where this sensor's measurements are in a beacon's values.
    at: std::ops::Range<usize>,
    /// Measurements of steps not yet run, oldest first.
    beacons: VecDeque<(u64, Vec<f64>)>,
    /// Neighbour estimates received and not yet delivered, per neighbour, oldest first, with
    /// their sender's degraded mark.
    pending: Vec<VecDeque<(i64, Vector6<f64>, bool)>>,
    next_stamp: Vec<u64>,
    next_link_seq: Vec<u64>,
    next_beacon: u64,
    next_beacon_seq: u64,
    stop_at: Option<u64>,
    reported: bool,
    seq: u64,
    h_beacon: Histogram,
    h_link: Histogram,
    /// Link model: the last step each link was closed for (end-of-step marks).
    closed: Option<Vec<u64>>,
    /// Link model: samples received and not yet handed over, per neighbour: (arrival step,
    /// stamp, estimate).
    arrived: Vec<VecDeque<(u64, i64, Vector6<f64>)>>,
    /// A recording launch: the times of every link sample a step uses go to this file.
    times: Option<LinkTimeWriter>,
    /// The run's last step: samples arriving after it (released, never used) are not logged.
    last_step: u64,
}

impl SensorNode {
    pub fn new(role: &str, sc: &Scenario, K: &[Matrix6<f64>], id: usize) -> Result<Self, IpcError> {
        let n = sc.n();
        if id >= n {
            return Err(IpcError::Input(format!("{role}: --id {id}, but the scenario has {n} sensors (ids 0..{n})")));
        }
        let mut filter = make_filters(sc, K, DelayCompensation::Exact).swap_remove(id);
        if !sc.links.is_fixed() {
            filter = filter.with_processing(sc.links.processing);
        }
        let nbrs: Vec<usize> = sc.system.graph.neighbors(id).to_vec();
        let taus = nbrs.iter().map(|&j| sc.system.delays.tau(id, j)).collect();
        let deg = nbrs.len();
        let offsets = beacon_offsets((0..n).map(|i| sc.system.graph.degree(i)));
        Ok(SensorNode {
            at: offsets[id]..offsets[id + 1],
            role: role.to_string(),
            id,
            n,
            filter,
            nbrs,
            taus,
            beacons: VecDeque::new(),
            pending: vec![VecDeque::new(); deg],
            next_stamp: vec![1; deg],
            next_link_seq: vec![0; deg],
            next_beacon: 1,
            next_beacon_seq: 0,
            stop_at: None,
            reported: false,
            seq: 0,
            h_beacon: Histogram::default(),
            h_link: Histogram::default(),
            closed: (!sc.links.is_fixed()).then(|| vec![0; deg]),
            arrived: vec![VecDeque::new(); deg],
            times: None,
            last_step: sc.steps,
        })
    }

    /// Appends every link sample's times to `w` (a recording launch).
    pub fn with_link_times(mut self, w: Option<LinkTimeWriter>) -> Self {
        self.times = w;
        self
    }

    /// The times of a link sample read at `now_ns` go to the link-time file when a step of the
    /// run uses it (its arrival step `m + 1 + tau` is at most the last step: in lock-step the
    /// emulator releases later stamps too, read or not before the exit as it happens). A
    /// recording is an observer: a write that fails is said once and the node goes on without it.
    fn log_link_time(&mut self, m: &LinkSample, now_ns: u64) {
        let Some(w) = self.times.as_mut() else { return };
        if m.step.saturating_add(1).saturating_add(m.tau) > self.last_step {
            return;
        }
        let t = LinkTime {
            step: m.step,
            tau: m.tau,
            send_ns: m.origin_send_time_ns,
            release_ns: m.send_time_ns,
            read_ns: now_ns,
            from: m.sender,
            to: m.receiver,
        };
        if let Err(e) = w.append(&t) {
            tracing::warn!("{}: {e}; no more link times recorded", self.role);
            self.times = None;
        }
    }

    fn protocol(&self, msg: String) -> IpcError {
        IpcError::Protocol { role: self.role.clone(), msg }
    }

    /// A beacon from the supervisor (header `b`, its `values`): the next step's measurement, the
    /// stop or the exit.
    pub fn on_beacon(&mut self, b: &Beacon, values: &[f64], now_ns: u64) -> Result<Flow, IpcError> {
        self.h_beacon.record(now_ns.saturating_sub(b.send_time_ns));
        if b.seq != self.next_beacon_seq {
            return Err(lost(&self.role, "beacon", b.seq, self.next_beacon_seq));
        }
        self.next_beacon_seq += 1;
        match Command::try_from(b).map_err(|source| IpcError::Decode { role: self.role.clone(), source })? {
            Command::Step { step, beacon } => {
                if step != self.next_beacon {
                    return Err(lost(&self.role, "beacon step", step, self.next_beacon));
                }
                self.next_beacon += 1;
                let y = beacon
                    .measurement(values, self.id, self.at.clone(), self.n)
                    .map_err(|source| IpcError::Decode { role: self.role.clone(), source })?;
                self.beacons.push_back((step, y.to_vec()));
            }
            Command::Stop { last_step } => self.stop_at = Some(last_step),
            Command::Exit => {
                if !self.reported {
                    return Err(self.protocol("the supervisor sent exit before this node finished".into()));
                }
                return Ok(Flow::Exit);
            }
        }
        Ok(Flow::Continue)
    }

    /// A neighbour's estimate released by the link emulator.
    pub fn on_link_sample(&mut self, m: &LinkSample, now_ns: u64) -> Result<(), IpcError> {
        self.h_link.record(now_ns.saturating_sub(m.send_time_ns));
        let Some(l) = self.nbrs.iter().position(|&j| j == m.sender as usize) else {
            return Err(self.protocol(format!("link sample from {}, which is not a neighbour", m.sender)));
        };
        if m.receiver as usize != self.id {
            return Err(self.protocol(format!("link sample for sensor {} on my link service", m.receiver)));
        }
        if m.tau != END_OF_STEP {
            self.log_link_time(m, now_ns);
        }
        if let Some(closed) = &mut self.closed {
            if m.seq != self.next_link_seq[l] {
                let what = format!("sample of sensor {} (seq)", m.sender);
                return Err(lost(&self.role, &what, m.seq, self.next_link_seq[l]));
            }
            self.next_link_seq[l] += 1;
            if m.tau == END_OF_STEP {
                if m.step != closed[l] + 1 {
                    let what = format!("end-of-step mark of sensor {}", m.sender);
                    return Err(lost(&self.role, &what, m.step, closed[l] + 1));
                }
                closed[l] = m.step;
            } else {
                let arrival = m.step.saturating_add(1).saturating_add(m.tau);
                if arrival <= closed[l] {
                    let msg = format!(
                        "sample of sensor {} stamped {} arrives for step {arrival}, already closed",
                        m.sender, m.step
                    );
                    return Err(self.protocol(msg));
                }
                self.arrived[l].push_back((arrival, m.step as i64, Vector6::from_column_slice(&m.xhat)));
            }
            return Ok(());
        }
        if m.step != self.next_stamp[l] || m.seq != self.next_link_seq[l] {
            let what = format!("estimate of sensor {} (stamp/seq)", m.sender);
            return Err(lost(&self.role, &what, m.step, self.next_stamp[l]));
        }
        self.next_stamp[l] += 1;
        self.next_link_seq[l] += 1;
        self.pending[l].push_back((m.step as i64, Vector6::from_column_slice(&m.xhat), m.degraded != 0));
        Ok(())
    }

    /// Runs every step whose inputs are all there, handing each estimate to `publish`; returns
    /// how many steps ran.
    pub fn step_ready(&mut self, mut publish: impl FnMut(Estimate) -> Result<(), IpcError>) -> Result<usize, IpcError> {
        let mut ran = 0;
        loop {
            let k = self.filter.next_step();
            if self.stop_at.is_some_and(|s| k > s) {
                return Ok(ran);
            }
            let Some((bk, _)) = self.beacons.front() else { return Ok(ran) };
            if *bk != k {
                return Err(self.protocol(format!("beacon of step {bk} while the filter is at step {k}")));
            }
            if let Some(closed) = &self.closed {
                if closed.iter().any(|&c| c < k) {
                    return Ok(ran);
                }
                for l in 0..self.nbrs.len() {
                    while self.arrived[l].front().is_some_and(|&(a, _, _)| a <= k) {
                        let (_, s, x) = self.arrived[l].pop_front().expect("front exists");
                        self.filter.receive(self.nbrs[l], s, x)?;
                    }
                }
            }
            for l in 0..self.nbrs.len() {
                if self.closed.is_some() {
                    break;
                }
                let due = crate::math::network::due_stamp(k, self.taus[l]);
                while self.pending[l].front().is_some_and(|&(s, _, _)| s <= due) {
                    let (s, x, d) = self.pending[l].pop_front().expect("front exists");
                    self.filter.deliver_marked(self.nbrs[l], s, x, d)?;
                }
            }
            if self.closed.is_none() && self.filter.missing().is_some() {
                return Ok(ran);
            }
            let (_, y) = self.beacons.pop_front().expect("front exists");
            let x = self.filter.step(&y)?;
            let mut xhat = [0.0; 6];
            xhat.copy_from_slice(x.as_slice());
            let st = self.filter.fdi_status();
            publish(Estimate {
                step: k,
                sender: self.id as u32,
                receiver: ALL,
                seq: self.seq,
                send_time_ns: mono_ns(),
                xhat,
                fdi_statistic: st.map_or(0.0, |s| s.statistic),
                fdi_threshold: st.map_or(0.0, |s| s.threshold),
                degraded: self.filter.degraded() as u32,
                fdi: st.is_some() as u32,
                round: 0,
                _pad: 0,
                peer: [0.0; PEER_VALUES],
            })?;
            self.seq += 1;
            ran += 1;
        }
    }

    /// The end-of-run reports, once, when the last step has run.
    pub fn take_reports(&mut self, waiter: (u64, u64)) -> Option<[Report; 2]> {
        let done = self.filter.next_step() - 1;
        if self.reported || self.stop_at.is_none_or(|s| done < s) {
            return None;
        }
        self.reported = true;
        if let Some(Err(e)) = self.times.as_mut().map(LinkTimeWriter::flush) {
            tracing::warn!("{}: {e}", self.role);
        }
        let id = self.id as u32;
        Some([
            report(done, id, ReportKind::BeaconHop, &self.h_beacon, waiter),
            report(done, id, ReportKind::LinkHop, &self.h_link, waiter),
        ])
    }

    /// What this node is waiting for, for a timeout message.
    pub fn waiting_for(&self) -> String {
        let k = self.filter.next_step();
        if self.reported {
            "the supervisor's exit beacon".to_string()
        } else if self.beacons.is_empty() {
            format!("the beacon of step {k} from the supervisor")
        } else if let Some(l) = self.closed.as_ref().and_then(|c| c.iter().position(|&c| c < k)) {
            format!("the end-of-step mark of step {k} on the link from sensor {} (link emulator)", self.nbrs[l])
        } else if let Some((j, stamp)) = self.filter.missing() {
            let tau = self.nbrs.iter().position(|&x| x == j).map(|l| self.taus[l]).unwrap_or(0);
            format!("the estimate of sensor {j} stamped {stamp} (link delay {tau}) from the link emulator, needed at step {k}")
        } else {
            format!("inputs of step {k}")
        }
    }
}

/// Runs sensor-node `id` until the supervisor's exit beacon (appending its link times to
/// `link_times` when given).
pub fn run_sensor_node(args: &RoleArgs, id: usize, link_times: Option<&std::path::Path>) -> Result<(), IpcError> {
    let role = format!("sensor-node {id}");
    let cx = RoleContext::load(&role, args)?;
    if let Some(run) = cx.peer {
        return super::peer_node::run_peer_node(&cx, run, id);
    }
    let times = link_times.map(LinkTimeWriter::create).transpose()?;
    let mut me = SensorNode::new(&role, &cx.sc, &cx.K, id)?.with_link_times(times);

    let node = cx.node(&format!("sensor-node-{id}"))?;
    let beacons = Inbox::<[f64], Beacon>::open(&node, &role, &cx.spec(ServiceKind::Beacon))?;
    let links = Inbox::<LinkSample>::open(&node, &role, &cx.spec(ServiceKind::Link(id)))?;
    let estimates = Outbox::<Estimate>::open(&node, &role, &cx.spec(ServiceKind::Estimate), cx.timeout)?;
    let reports = Outbox::<Report>::open(&node, &role, &cx.spec(ServiceKind::Report), cx.timeout)?;
    let ws = waitset(&role)?;
    let _gb = ws.attach_notification(&beacons).ctx(&role, "attaching the beacon inbox")?;
    let _gl = ws.attach_notification(&links).ctx(&role, "attaching the link inbox")?;

    let mut waiter = cx.waiter();
    loop {
        // drain first: data may have arrived before the WaitSet existed
        beacons.drain()?;
        links.drain()?;
        while let Some(b) = beacons.receive()? {
            let head = b.user_header();
            waiter.progressed(beacons.noticed(), head.send_time_ns);
            if me.on_beacon(head, b.payload(), mono_ns())? == Flow::Exit {
                return Ok(());
            }
        }
        while let Some(s) = links.receive()? {
            waiter.progressed(links.noticed(), s.send_time_ns);
            me.on_link_sample(&s, mono_ns())?;
        }
        if me.step_ready(|e| estimates.send(e))? > 0 {
            estimates.notify()?;
        }
        if let Some(rs) = me.take_reports((waiter.recovered, waiter.interrupted)) {
            for r in rs {
                reports.send_with(r)?;
            }
            reports.notify()?;
        }
        if !settle(&[&beacons, &links])? {
            waiter.wait(&ws, || me.waiting_for())?;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::link_emulator::LinkEmulator;
    use super::super::Mode;
    use super::*;
    use crate::run::scenario::Overrides;
    use crate::run::simulation::{run_trial_filters, TrialInputs};
    use rand::{RngExt, SeedableRng};
    use std::collections::VecDeque;

    fn beacon(sc: &Scenario, y: &[Vec<f64>], step: u64, seq: u64) -> (Beacon, Vec<f64>) {
        let values = y.concat();
        let head = Beacon {
            step,
            sender: SUPERVISOR_ID,
            kind: 0,
            seq,
            send_time_ns: 0,
            tick_time_ns: 0,
            n_sensors: sc.n() as u32,
            n_values: values.len() as u32,
        };
        (head, values)
    }

    /// The link emulator and every sensor-node as state machines, without iceoryx2, under a
    /// seeded random schedule (which role acts next, how many of its messages it takes): under
    /// a link model with delay variation and drops the nodes compute exactly the simulator's
    /// estimates, whatever the interleaving (the end-of-step marks make each step's inputs
    /// independent of timing); and so do the fixed-delay protocol's releases.
    #[test]
    fn nodes_and_emulator_match_the_simulator_under_any_schedule() {
        for (links, schedule) in [
            (("uniform", "on-arrival", 0.2), 1u64),
            (("bursty", "hold", 0.3), 2),
            (("uniform", "hold", 0.0), 3),
            (("fixed", "hold", 0.0), 4),
        ] {
            let ov = Overrides {
                steps: Some(150),
                variation: Some(links.0.parse().unwrap()),
                processing: Some(links.1.parse().unwrap()),
                drop: Some(links.2),
                ..Default::default()
            };
            let sc = Scenario::load(None, &ov).unwrap();
            let K = sc.read_gains_file().unwrap().K;
            let n = sc.n();
            let inputs = TrialInputs::generate(&sc, 0);
            let want =
                run_trial_filters(&sc, 0, &mut make_filters(&sc, &K, DelayCompensation::Exact), &inputs.y).unwrap().0;
            let mut em = LinkEmulator::new("emulator", &sc, Mode::Lockstep, 0);
            let mut nodes: Vec<SensorNode> = (0..n).map(|i| SensorNode::new("node", &sc, &K, i).unwrap()).collect();
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(schedule);
            let mut to_node: Vec<VecDeque<LinkSample>> = vec![VecDeque::new(); n];
            let mut to_em: VecDeque<Estimate> = VecDeque::new();
            let mut got: Vec<Vec<Vector6<f64>>> = vec![Vec::new(); n];
            let steps = sc.steps;
            let mut sent = 0u64;
            let mut rounds = 0;
            while got.iter().any(|g| (g.len() as u64) < steps) {
                rounds += 1;
                assert!(rounds < 200_000, "no progress");
                // the supervisor: beacons at most 4 steps ahead of the slowest node
                let done = got.iter().map(|g| g.len() as u64).min().unwrap();
                while sent < steps && sent < done + 4 {
                    sent += 1;
                    let (b, values) = beacon(&sc, &inputs.y[sent as usize - 1], sent, sent - 1);
                    em.on_beacon(&b).unwrap();
                    for nd in &mut nodes {
                        nd.on_beacon(&b, &values, 0).unwrap();
                    }
                }
                if rng.random_range(0..=n) == n {
                    for _ in 0..rng.random_range(0..=to_em.len()) {
                        em.on_estimate(&to_em.pop_front().unwrap(), 0).unwrap();
                    }
                    em.release_due(0, |i, s| {
                        to_node[i].push_back(s);
                        Ok(())
                    })
                    .unwrap();
                } else {
                    let i = rng.random_range(0..n);
                    for _ in 0..rng.random_range(0..=to_node[i].len()) {
                        nodes[i].on_link_sample(&to_node[i].pop_front().unwrap(), 0).unwrap();
                    }
                    nodes[i]
                        .step_ready(|e| {
                            got[i].push(Vector6::from_column_slice(&e.xhat));
                            to_em.push_back(e);
                            Ok(())
                        })
                        .unwrap();
                }
            }
            for k in 1..=steps as usize {
                for i in 0..n {
                    assert_eq!(got[i][k - 1], want[k][i], "{links:?}: sensor {i} step {k}");
                }
            }
        }
    }
}
