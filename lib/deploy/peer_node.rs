//! `sensor-node --id i --peer KIND`: one sensor's peer of the literature
//! ([`crate::math::baselines::peers`]) in its own process, over the same services as the
//! consensus filter's sensor-node ([`super::sensor_node`]).
//!
//! A step `k` of a peer with `L` consensus rounds is `L` [`Estimate`] samples of the same stamp
//! `k` and estimate `xhat_i(k)`, round `l = 0..L-1` each carrying the round-`l` message
//! ([`PeerStep::encode`] into [`Estimate::peer`]); the link emulator releases each as a
//! [`LinkSample`] of the same round. With the project's timing a message of stamp `m` on the
//! link `j -> i` is used at step `m + 1 + tau_ij` (stamps `<= 0`: the sender's initial message,
//! which never travels), so every message a step needs is from an earlier step: the node runs
//! its `L` rounds alone, exactly as [`crate::math::baselines::peers::node::run_nodes`] runs
//! them in process, and the estimates are the same bits.
//!
//! [`PeerSensor`] is the role as a state machine; [`run_peer_node`] wires it to iceoryx2.

use std::collections::VecDeque;

use super::histogram::Histogram;
use super::lifecycle::{mono_ns, waitset};
use super::payload::*;
use super::services::{settle, Inbox, Outbox, ServiceKind};
use super::{lost, report, Ctx, Flow, IpcError, RoleContext};
use crate::math::baselines::peers::hcmci::HcmciNode;
use crate::math::baselines::peers::icf::IcfNode;
use crate::math::baselines::peers::kcf::{default_epsilon, KcfNode};
use crate::math::baselines::peers::{
    due, measurement_information_of, peer_inputs, PeerKind, PeerLink, PeerRun, PeerStep, Transport,
};
use crate::math::baselines::BaselineError;
use crate::run::scenario::Scenario;

/// One sensor of a peer deployment: its peer filter and the inputs that have arrived for it.
pub struct PeerSensor<P: PeerStep> {
    role: String,
    id: usize,
    n: usize,
    /// This sensor's measurement rows `H_i` and `sigma_r`.
    H: nalgebra::DMatrix<f64>,
    sigma_r: f64,
    node: P,
    tr: Transport,
    rounds: usize,
    links: Vec<PeerLink>,
    /// The initial message of each link's sender (stamps `<= 0`).
    initial: Vec<P::Msg>,
    /// Where this sensor's measurements are in a beacon's values.
    at: std::ops::Range<usize>,
    beacons: VecDeque<(u64, Vec<f64>)>,
    /// Messages received per link, oldest stamp first: (stamp, its rounds so far).
    pending: Vec<VecDeque<(u64, Vec<P::Msg>)>>,
    next_stamp: Vec<u64>,
    next_round: Vec<usize>,
    next_link_seq: Vec<u64>,
    /// The next step to run.
    next: u64,
    next_beacon: u64,
    next_beacon_seq: u64,
    stop_at: Option<u64>,
    reported: bool,
    seq: u64,
    h_beacon: Histogram,
    h_link: Histogram,
}

/// Sensor `id`'s peer of `run` on the scenario `sc` as a state machine: one of the three kinds
/// (boxed: the kinds differ in size by their matrices, and a process holds one).
pub enum AnyPeerSensor {
    Kcf(Box<PeerSensor<KcfNode>>),
    Icf(Box<PeerSensor<IcfNode>>),
    Hcmci(Box<PeerSensor<HcmciNode>>),
}

/// Calls `$f` on the [`PeerSensor`] inside an [`AnyPeerSensor`].
macro_rules! each {
    ($s:expr, $p:ident => $e:expr) => {
        match $s {
            AnyPeerSensor::Kcf($p) => $e,
            AnyPeerSensor::Icf($p) => $e,
            AnyPeerSensor::Hcmci($p) => $e,
        }
    };
}

impl AnyPeerSensor {
    pub fn new(role: &str, sc: &Scenario, run: PeerRun, id: usize) -> Result<Self, IpcError> {
        let n = sc.n();
        if id >= n {
            return Err(IpcError::Input(format!("{role}: --id {id}, but the scenario has {n} sensors (ids 0..{n})")));
        }
        let (net, inp) = peer_inputs(&sc.system);
        let fail = |source| IpcError::Peer { role: role.to_string(), source };
        Ok(match run.kind {
            PeerKind::Kcf => {
                let eps = default_epsilon(&net);
                AnyPeerSensor::Kcf(Box::new(PeerSensor::new(
                    role,
                    sc,
                    KcfNode::network(&net, &inp, eps),
                    1,
                    id,
                    &inp.transport,
                )))
            }
            PeerKind::Icf => {
                let nodes = IcfNode::network(&net, &inp).map_err(fail)?;
                AnyPeerSensor::Icf(Box::new(PeerSensor::new(role, sc, nodes, run.rounds, id, &inp.transport)))
            }
            PeerKind::Hcmci => {
                let nodes = HcmciNode::network(&net, &inp).map_err(fail)?;
                AnyPeerSensor::Hcmci(Box::new(PeerSensor::new(role, sc, nodes, run.rounds, id, &inp.transport)))
            }
        })
    }

    pub fn on_beacon(&mut self, b: &Beacon, values: &[f64], now_ns: u64) -> Result<Flow, IpcError> {
        each!(self, p => p.on_beacon(b, values, now_ns))
    }

    pub fn on_link_sample(&mut self, m: &LinkSample, now_ns: u64) -> Result<(), IpcError> {
        each!(self, p => p.on_link_sample(m, now_ns))
    }

    pub fn step_ready(&mut self, publish: impl FnMut(Estimate) -> Result<(), IpcError>) -> Result<usize, IpcError> {
        each!(self, p => p.step_ready(publish))
    }

    pub fn take_reports(&mut self, waiter: (u64, u64)) -> Option<[Report; 2]> {
        each!(self, p => p.take_reports(waiter))
    }

    pub fn waiting_for(&self) -> String {
        each!(self, p => p.waiting_for())
    }
}

impl<P: PeerStep> PeerSensor<P> {
    /// Sensor `id` of `nodes` (every sensor's peer at step 0), `rounds` rounds a step.
    fn new(role: &str, sc: &Scenario, mut nodes: Vec<P>, rounds: usize, id: usize, tr: &Transport) -> Self {
        let n = sc.n();
        let initial = nodes[id].links().iter().map(|l| nodes[l.from].initial()).collect();
        let node = nodes.swap_remove(id);
        let links = node.links().to_vec();
        let deg = links.len();
        let offsets = beacon_offsets((0..n).map(|i| sc.system.graph.degree(i)));
        PeerSensor {
            role: role.to_string(),
            id,
            n,
            H: sc.system.H[id].clone(),
            sigma_r: sc.system.sigma_r,
            node,
            tr: tr.clone(),
            rounds,
            links,
            initial,
            at: offsets[id]..offsets[id + 1],
            beacons: VecDeque::new(),
            pending: vec![VecDeque::new(); deg],
            next_stamp: vec![1; deg],
            next_round: vec![0; deg],
            next_link_seq: vec![0; deg],
            next: 1,
            next_beacon: 1,
            next_beacon_seq: 0,
            stop_at: None,
            reported: false,
            seq: 0,
            h_beacon: Histogram::default(),
            h_link: Histogram::default(),
        }
    }

    fn protocol(&self, msg: String) -> IpcError {
        IpcError::Protocol { role: self.role.clone(), msg }
    }

    fn peer_failed(&self, source: BaselineError) -> IpcError {
        IpcError::Peer { role: self.role.clone(), source }
    }

    /// A beacon from the supervisor: the next step's measurement, the stop or the exit.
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

    /// One round's message of a neighbour, released by the link emulator: stamps in order,
    /// each in rounds `0..L`.
    pub fn on_link_sample(&mut self, m: &LinkSample, now_ns: u64) -> Result<(), IpcError> {
        self.h_link.record(now_ns.saturating_sub(m.send_time_ns));
        let Some(l) = self.links.iter().position(|k| k.from == m.sender as usize) else {
            return Err(self.protocol(format!("link sample from {}, which is not a neighbour", m.sender)));
        };
        if m.receiver as usize != self.id {
            return Err(self.protocol(format!("link sample for sensor {} on my link service", m.receiver)));
        }
        if m.seq != self.next_link_seq[l] || m.step != self.next_stamp[l] {
            let what = format!("message of sensor {} (stamp/seq)", m.sender);
            return Err(lost(&self.role, &what, m.step, self.next_stamp[l]));
        }
        if m.round as usize != self.next_round[l] {
            let msg = format!(
                "message of sensor {} stamped {} is round {}, expected round {} of {}",
                m.sender, m.step, m.round, self.next_round[l], self.rounds
            );
            return Err(self.protocol(msg));
        }
        self.next_link_seq[l] += 1;
        let msg = P::decode(&m.peer[..P::WIRE_LEN]);
        if self.next_round[l] == 0 {
            self.pending[l].push_back((m.step, Vec::with_capacity(self.rounds)));
        }
        self.pending[l].back_mut().expect("pushed at round 0").1.push(msg);
        self.next_round[l] += 1;
        if self.next_round[l] == self.rounds {
            self.next_round[l] = 0;
            self.next_stamp[l] += 1;
        }
        Ok(())
    }

    /// Whether every link's messages for step `k` are there (stamps `<= 0` always are).
    fn inputs_ready(&self, k: u64) -> bool {
        self.links.iter().zip(&self.pending).all(|(link, p)| {
            let (m, _) = due(k as usize, link);
            m <= 0 || p.front().is_some_and(|(s, r)| *s == m as u64 && r.len() == self.rounds)
        })
    }

    /// Runs every step whose inputs are all there, handing its `L` samples to `publish`;
    /// returns how many steps ran.
    pub fn step_ready(&mut self, mut publish: impl FnMut(Estimate) -> Result<(), IpcError>) -> Result<usize, IpcError> {
        let mut ran = 0;
        loop {
            let k = self.next;
            if self.stop_at.is_some_and(|s| k > s) {
                return Ok(ran);
            }
            let Some((bk, _)) = self.beacons.front() else { return Ok(ran) };
            if *bk != k {
                return Err(self.protocol(format!("beacon of step {bk} while the filter is at step {k}")));
            }
            if !self.inputs_ready(k) {
                return Ok(ran);
            }
            let (_, y) = self.beacons.pop_front().expect("front exists");
            let ku = k as usize;
            let got: Vec<Option<Vec<P::Msg>>> = (0..self.links.len())
                .map(|l| match due(ku, &self.links[l]).0 {
                    m if m <= 0 => None,
                    _ => self.pending[l].pop_front().map(|(_, r)| r),
                })
                .collect();
            let u = measurement_information_of(&self.H, self.sigma_r, &y);
            self.node.open(&self.tr, ku, &u).map_err(|e| self.peer_failed(e))?;
            let mut sent = Vec::with_capacity(self.rounds);
            for r in 0..self.rounds {
                sent.push(self.node.message());
                let incoming: Vec<(&P::Msg, usize)> = self
                    .links
                    .iter()
                    .enumerate()
                    .map(|(l, link)| {
                        let d = due(ku, link).1;
                        (got[l].as_ref().map_or(&self.initial[l], |g| &g[r]), d)
                    })
                    .collect();
                let done = self.node.round(&self.tr, ku, &incoming);
                done.map_err(|e| self.peer_failed(e))?;
            }
            let x = self.node.close(&self.tr, ku).map_err(|e| self.peer_failed(e))?;
            let mut xhat = [0.0; 6];
            xhat.copy_from_slice(x.as_slice());
            for (r, msg) in sent.iter().enumerate() {
                let mut peer = [0.0; PEER_VALUES];
                P::encode(msg, &mut peer[..P::WIRE_LEN]);
                publish(Estimate {
                    step: k,
                    sender: self.id as u32,
                    receiver: ALL,
                    seq: self.seq,
                    send_time_ns: mono_ns(),
                    xhat,
                    fdi_statistic: 0.0,
                    fdi_threshold: 0.0,
                    degraded: 0,
                    fdi: 0,
                    round: r as u32,
                    _pad: 0,
                    peer,
                })?;
                self.seq += 1;
            }
            self.next += 1;
            ran += 1;
        }
    }

    /// The end-of-run reports, once, when the last step has run.
    pub fn take_reports(&mut self, waiter: (u64, u64)) -> Option<[Report; 2]> {
        let done = self.next - 1;
        if self.reported || self.stop_at.is_none_or(|s| done < s) {
            return None;
        }
        self.reported = true;
        let id = self.id as u32;
        Some([
            report(done, id, ReportKind::BeaconHop, &self.h_beacon, waiter),
            report(done, id, ReportKind::LinkHop, &self.h_link, waiter),
        ])
    }

    /// What this node is waiting for, for a timeout message.
    pub fn waiting_for(&self) -> String {
        let k = self.next;
        if self.reported {
            return "the supervisor's exit beacon".to_string();
        }
        if self.beacons.is_empty() {
            return format!("the beacon of step {k} from the supervisor");
        }
        for (l, link) in self.links.iter().enumerate() {
            let (m, _) = due(k as usize, link);
            let have = self.pending[l].front().map_or(0, |(s, r)| if *s == m as u64 { r.len() } else { 0 });
            if m > 0 && have < self.rounds {
                return format!(
                    "round {have} of {} of sensor {}'s message stamped {m} (link latency {}) from the link emulator, needed at step {k}",
                    self.rounds, link.from, link.latency
                );
            }
        }
        format!("inputs of step {k}")
    }
}

/// Runs sensor-node `id` as the peer `run` until the supervisor's exit beacon.
pub fn run_peer_node(cx: &RoleContext, run: PeerRun, id: usize) -> Result<(), IpcError> {
    let role = cx.role.clone();
    let mut me = AnyPeerSensor::new(&role, &cx.sc, run, id)?;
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
