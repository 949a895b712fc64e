//! `supervisor`: owns the clock and the truth.
//!
//! It generates the target path and the measurements step by step with the same library code
//! and seeds as `simulate` ([`TrialStream`], trial 0), publishes each step's beacon, collects every
//! sensor's estimate, computes the errors, and writes the same files as `simulate` for trial 0
//! (`truth.csv`, `estimates.csv`, `measurements.csv`, `mse.csv`, `scenario.json`, with FDI
//! `fdi.csv` from the tests the estimates carry) plus the
//! deployment's own figures in `summary.json` ([`DeploymentSummary`]). The rows go to a thread of
//! their own ([`RowWriter`]) as they are produced; nothing of a step is kept once it is complete,
//! so the memory does not grow with the run's length.
//!
//! [`Supervisor`] is the role as a state machine (estimates in, beacons out, reports in);
//! [`run_supervisor`] wires it to iceoryx2, waits until every process is connected, and drives it.

use std::collections::VecDeque;
use std::path::Path;
use std::time::Duration;

use iceoryx2::prelude::*;
use nalgebra::{Matrix6, Vector6};

use super::histogram::Histogram;
use super::lifecycle::{mono_ns, waitset, Timer};
use super::payload::*;
use super::referee::Referee;
use super::row_writer::{Recording, RowWriter, Rows, Stamp};
use super::services::{connected, lockstep_window, rounds_window, settle, Inbox, Outbox, ServiceKind, ServiceSpec};
use super::summary::{DeploymentSummary, ExternalScore, HopLatencies};
use super::{lost, Ctx, IpcError, Mode, RoleArgs, RoleContext};
use crate::io::output::{self, ResolvedScenarioJson};
use crate::io::record::{wall_clock_ns, Hop, Network, Recorder};
use crate::math::fdi::FdiStatus;
use crate::run::scenario::Scenario;
use crate::run::simulation::{mse_per_step, steady_state_start, TailMean, TrialStream};

/// The supervisor's state: the truth, the clock, the estimates collected so far.
pub struct Supervisor {
    role: String,
    n: usize,
    steps: u64,
    /// Truth and measurements of the steps to come, generated as their beacons go out.
    stream: TrialStream,
    /// The truth of the steps whose beacon is out and whose estimates are not all in
    /// (`done + 1 .. next_beacon`).
    ahead: VecDeque<Vector6<f64>>,
    /// The values of the beacon being built (every sensor's measurements, sensor after sensor).
    values: Vec<f64>,
    /// Real time: the tick period in ns; lock-step: `None`.
    period_ns: Option<u64>,
    window: u64,
    rows: RowWriter,
    /// The squared error of the last step completed, and the steady-state mean so far.
    mse_last: f64,
    mse_tail: TailMean,
    /// The FDI tests of the pending steps (as `pending`).
    pending_fdi: VecDeque<Vec<Option<FdiStatus>>>,
    /// A recording (`--record`): every estimate's send and receive time, of the pending steps.
    pending_hops: Option<VecDeque<Vec<Hop>>>,
    next_stamp: Vec<u64>,
    next_seq: Vec<u64>,
    /// Samples a step per sensor: a peer's consensus rounds `L` (`--peer`), else 1; and the
    /// round each sensor's next sample must be.
    rounds: usize,
    next_round: Vec<usize>,
    /// Estimates of steps `done+1 ..`, per step and sensor.
    pending: VecDeque<Vec<Option<Vector6<f64>>>>,
    done: u64,
    next_beacon: u64,
    beacon_seq: u64,
    t_start: u64,
    t_end: u64,
    ticks_late: u64,
    h_sup: Histogram,
    /// Reports received: `[process][kind]`, processes `n..` are the emulators (one per domain).
    got: Vec<[bool; 4]>,
    /// Link emulators (one per domain; 1 on one host).
    emulators: usize,
    hops: [Histogram; 4],
    lost: u64,
    out_of_order: u64,
    recovered: u64,
    interrupted: u64,
    /// Monitor samples of the steps completed since the run loop last took them.
    monitor: Vec<MonitorSample>,
    monitor_seq: u64,
    /// The last step's sample (the `End` sample repeats its truth and estimates).
    last_monitor: Option<MonitorSample>,
    /// The live hop percentiles of the monitor (p50, p99, max in us), refreshed every
    /// [`HOP_REFRESH`] steps rather than per sample.
    hop_live: (f64, f64, f64),
    /// External sensor-nodes: their referees and what scoring them needs.
    ext: Option<Externals>,
}

/// What the supervisor keeps to score the external sensor-nodes ([`Referee`]): per pending
/// step (as `ahead`) its beacon's send time and the external sensors' measurements.
struct Externals {
    referees: Vec<Referee>,
    is_external: Vec<bool>,
    sent: VecDeque<u64>,
    y: VecDeque<Vec<Vec<f64>>>,
    /// The Rust sensor-nodes' step latency, and their squared errors summed over steps.
    rust_latency: Histogram,
    rust_sq_err: f64,
    rust_terms: u64,
    /// The monitor's step latency p99 of the external node it shows: (sensor, us).
    p99_live: (usize, f64),
}

/// Steps between two refreshes of the monitor's live hop percentiles.
const HOP_REFRESH: u64 = 64;

impl Supervisor {
    /// Starts trial 0 and the files (the scenario, step 0 of the truth and the estimates), and
    /// the MCAP recording `record` when given.
    pub fn new(
        role: &str,
        sc: &Scenario,
        K: &[Matrix6<f64>],
        (mode, period_ns): (Mode, u64),
        out: &Path,
        record: Option<&Path>,
    ) -> Result<Self, IpcError> {
        let n = sc.n();
        let stream = TrialStream::new(sc, 0);
        let nbrs = (0..n).map(|i| sc.system.graph.neighbors(i).to_vec()).collect();
        let recording = match record {
            Some(p) => {
                Some(Recording::new(Recorder::to_file(Network::of(sc).with_ellipsoids(sc, K), p)?, sc.system.model.T))
            }
            None => None,
        };
        let pending_hops = recording.as_ref().map(|_| VecDeque::new());
        let realtime = mode == Mode::Realtime;
        let stamp = recording.as_ref().map(|_| Stamp { wall_ns: realtime.then(wall_clock_ns), hops: Vec::new() });
        let mut rows = RowWriter::create(out, nbrs, sc.fdi.enabled, recording)?;
        output::write_json(&out.join("scenario.json"), &ResolvedScenarioJson::new(sc, K))?;
        let x_0 = stream.x_0();
        let xs = vec![sc.system.xhat_0; n];
        let mse = mse_per_step(&[x_0], std::slice::from_ref(&xs))[0];
        let mut mse_tail = TailMean::new(steady_state_start(sc.steps));
        mse_tail.push(mse);
        rows.send(Rows::Inputs { k: 0, x: x_0, y: Vec::new() })?;
        rows.send(Rows::Estimates { k: 0, xs, fdi: Vec::new(), mse, stamp })?;
        Ok(Supervisor {
            role: role.to_string(),
            n,
            steps: sc.steps,
            stream,
            ahead: VecDeque::new(),
            values: Vec::with_capacity(super::beacon_values(sc)),
            period_ns: realtime.then_some(period_ns),
            // real time: as far ahead as the beacon queue allows; lock-step: sized from the delays
            window: if realtime {
                ServiceSpec::of(ServiceKind::Beacon, n).buffer as u64 - 2
            } else {
                let max_degree = (0..n).map(|i| sc.system.graph.degree(i)).max().unwrap_or(1);
                lockstep_window(n, sc.system.delays.max_delay(), max_degree)
            },
            rows,
            mse_last: mse,
            mse_tail,
            pending_fdi: VecDeque::new(),
            pending_hops,
            next_stamp: vec![1; n],
            next_seq: vec![0; n],
            rounds: 1,
            next_round: vec![0; n],
            pending: VecDeque::new(),
            done: 0,
            next_beacon: 1,
            beacon_seq: 0,
            t_start: 0,
            t_end: 0,
            ticks_late: 0,
            h_sup: Histogram::default(),
            got: vec![[false; 4]; n + 1],
            emulators: 1,
            hops: Default::default(),
            lost: 0,
            out_of_order: 0,
            recovered: 0,
            interrupted: 0,
            monitor: Vec::new(),
            monitor_seq: 0,
            last_monitor: None,
            hop_live: (0.0, 0.0, 0.0),
            ext: None,
        })
    }

    /// Scores the sensor-nodes `external` (not this program's) against the reference filter,
    /// each estimate within `tolerance` ([`Referee`]).
    pub fn with_external(mut self, sc: &Scenario, K: &[Matrix6<f64>], external: &[usize], tolerance: f64) -> Self {
        if external.is_empty() {
            return self;
        }
        let mut is_external = vec![false; self.n];
        for &i in external {
            is_external[i] = true;
        }
        self.ext = Some(Externals {
            referees: external.iter().map(|&i| Referee::new(sc, K, i, tolerance)).collect(),
            is_external,
            sent: VecDeque::new(),
            y: VecDeque::new(),
            rust_latency: Histogram::default(),
            rust_sq_err: 0.0,
            rust_terms: 0,
            p99_live: (usize::MAX, 0.0),
        });
        self
    }

    /// Sensor-nodes that publish `rounds` samples a step (a peer of the literature with `L =
    /// rounds` consensus rounds, [`super::peer_node`]): the estimate is taken from the last,
    /// and the look-ahead is held to what the queues carry at `rounds` samples a step.
    pub fn with_rounds(mut self, sc: &Scenario, rounds: usize) -> Self {
        self.rounds = rounds.max(1);
        if self.rounds > 1 {
            let max_degree = (0..self.n).map(|i| sc.system.graph.degree(i)).max().unwrap_or(1);
            self.window = self.window.min(rounds_window(self.n, max_degree, self.rounds));
        }
        self
    }

    /// The scores of the external sensor-nodes so far (none in an all-Rust run).
    pub fn external_scores(&self) -> Vec<ExternalScore> {
        let Some(x) = &self.ext else { return Vec::new() };
        let rust_mse = x.rust_sq_err / x.rust_terms.max(1) as f64;
        x.referees.iter().map(|r| r.score(rust_mse, &x.rust_latency)).collect()
    }

    /// The label of sensor-node `i` in a message: `3 (external)` for an external node.
    fn node_label(&self, i: usize) -> String {
        match &self.ext {
            Some(x) if x.is_external[i] => format!("{i} (external)"),
            _ => i.to_string(),
        }
    }

    /// Scores the external nodes' estimates of the step just completed (`self.done`).
    fn score_step(&mut self, x: &Vector6<f64>, xs: &[Vector6<f64>]) -> Result<(), IpcError> {
        let k = self.done;
        let Some(ext) = &mut self.ext else { return Ok(()) };
        let ys = ext.y.pop_front().unwrap_or_default();
        ext.sent.pop_front();
        for (r, y) in ext.referees.iter_mut().zip(&ys) {
            r.on_step(k, xs, y, x)?;
        }
        for (xi, _) in xs.iter().zip(&ext.is_external).filter(|(_, e)| !**e) {
            ext.rust_sq_err += (x - xi).norm_squared() / 6.0;
            ext.rust_terms += 1;
        }
        Ok(())
    }

    /// The monitor's external-node fields at step `k`: the external node with the largest
    /// deviation so far.
    fn monitor_external(&mut self, m: &mut Monitor, k: u64) {
        let Some(ext) = &mut self.ext else { return };
        let Some(r) = ext.referees.iter().reduce(|a, b| if b.max_deviation() > a.max_deviation() { b } else { a })
        else {
            return;
        };
        if k % HOP_REFRESH == 1 || k == self.steps || ext.p99_live.0 != r.sensor() {
            ext.p99_live = (r.sensor(), r.latency.summary_us().p99_us);
        }
        m.external_sensor = r.sensor() as u32;
        m.external_bit_identical = r.bit_identical() as u32;
        m.external_max_deviation = r.max_deviation();
        m.external_first_deviating_step = r.first_deviating_step().unwrap_or(0);
        m.external_step_p99_us = ext.p99_live.1;
    }

    /// The step latency of an estimate of step `step` from sensor `i` received at `now_ns`.
    fn record_step_latency(&mut self, i: usize, step: u64, now_ns: u64) {
        let slot = step.wrapping_sub(self.done + 1) as usize;
        let Some(ext) = &mut self.ext else { return };
        let Some(&sent) = ext.sent.get(slot) else { return };
        let ns = now_ns.saturating_sub(sent);
        match ext.referees.iter_mut().find(|r| r.sensor() == i) {
            Some(r) => r.latency.record(ns),
            None => ext.rust_latency.record(ns),
        }
    }

    /// A multi-host run: one link emulator per domain, each reporting as
    /// [`super::domain::emulator_id`] of its domain.
    pub fn with_emulators(mut self, k: usize) -> Self {
        self.emulators = k.max(1);
        self.got = vec![[false; 4]; self.n + self.emulators];
        self
    }

    /// Every step collected from every sensor.
    pub fn finished(&self) -> bool {
        self.done >= self.steps
    }

    /// The clock starts (the first tick of real time is one period later).
    pub fn start(&mut self, now_ns: u64) {
        self.t_start = now_ns;
    }

    fn tick_of(&self, k: u64) -> Option<u64> {
        self.period_ns.map(|p| self.t_start + k * p)
    }

    /// Generates step `step` (the next of the trial): its measurements are left in
    /// `self.values` for its beacon, its truth is kept until its estimates are in, and both go
    /// to the writer.
    fn next_step(&mut self, step: u64) -> Result<(), IpcError> {
        let s = self.stream.next_step().filter(|s| s.k == step).ok_or_else(|| IpcError::Protocol {
            role: self.role.clone(),
            msg: format!("step {step} is not the next of the trial's {} steps", self.steps),
        })?;
        self.values.clear();
        for yi in &s.y {
            self.values.extend_from_slice(yi);
        }
        self.ahead.push_back(s.x);
        if let Some(ext) = &mut self.ext {
            ext.y.push_back(ext.referees.iter().map(|r| s.y[r.sensor()].clone()).collect());
        }
        self.rows.send(Rows::Inputs { k: s.k, x: s.x, y: s.y })
    }

    /// The header of a beacon; its values (a step's measurements from [`Self::next_step`], none
    /// for stop and exit) are in `self.values`.
    fn beacon(&mut self, kind: BeaconKind, step: u64, tick: Option<u64>) -> Beacon {
        if kind != BeaconKind::Step {
            self.values.clear();
        }
        let now = mono_ns();
        let b = Beacon {
            step,
            sender: SUPERVISOR_ID,
            kind: kind as u32,
            seq: self.beacon_seq,
            send_time_ns: now,
            tick_time_ns: tick.unwrap_or(now),
            n_sensors: self.n as u32,
            n_values: self.values.len() as u32,
        };
        self.beacon_seq += 1;
        b
    }

    /// The beacons the clock and the pipeline window allow at `now_ns`, through `publish`;
    /// returns how many were sent and, in real time, the next tick to wake up for.
    pub fn beacons_due(
        &mut self,
        now_ns: u64,
        mut publish: impl FnMut(Beacon, &[f64]) -> Result<(), IpcError>,
    ) -> Result<(usize, Option<u64>), IpcError> {
        let mut sent = 0;
        if self.period_ns.is_none() && !self.lockstep_batch_due() {
            return Ok((0, None));
        }
        while self.next_beacon <= self.steps && self.next_beacon <= self.done + self.window {
            let tick = self.tick_of(self.next_beacon);
            if let (Some(t), Some(p)) = (tick, self.period_ns) {
                if now_ns < t {
                    return Ok((sent, Some(t)));
                }
                if now_ns > t + p {
                    self.ticks_late += 1;
                }
            }
            self.next_step(self.next_beacon)?;
            let b = self.beacon(BeaconKind::Step, self.next_beacon, tick);
            if let Some(ext) = &mut self.ext {
                ext.sent.push_back(b.send_time_ns);
            }
            publish(b, &self.values)?;
            self.next_beacon += 1;
            sent += 1;
        }
        Ok((sent, None))
    }

    /// Lock-step pacing: publish beacons in batches of half the look-ahead (or the rest of the
    /// run), not one per collected step, so every node and the emulator wake once per batch of
    /// beacons instead of once per step. The nodes keep at least half the look-ahead of beacons
    /// in hand, so they never wait for one while their neighbours' estimates are there.
    fn lockstep_batch_due(&self) -> bool {
        let room = (self.done + self.window + 1).saturating_sub(self.next_beacon);
        let remaining = (self.steps + 1).saturating_sub(self.next_beacon);
        let batch = (self.window / 2).max(1);
        room >= batch.min(remaining) && remaining > 0
    }

    /// A sensor's estimate; a step whose estimates are all in is written out.
    pub fn on_estimate(&mut self, e: &Estimate, now_ns: u64) -> Result<(), IpcError> {
        self.h_sup.record(now_ns.saturating_sub(e.send_time_ns));
        let i = e.sender as usize;
        if i >= self.n {
            let msg = format!("estimate from sensor {i}, the scenario has {}", self.n);
            return Err(IpcError::Protocol { role: self.role.clone(), msg });
        }
        if e.step != self.next_stamp[i] || e.seq != self.next_seq[i] {
            return Err(lost(&self.role, &format!("estimate of sensor {i} (stamp)"), e.step, self.next_stamp[i]));
        }
        if e.round as usize != self.next_round[i] {
            let msg = format!(
                "estimate of sensor {i} stamped {} is round {}, expected round {} of {}",
                e.step, e.round, self.next_round[i], self.rounds
            );
            return Err(IpcError::Protocol { role: self.role.clone(), msg });
        }
        self.next_seq[i] += 1;
        if self.next_round[i] + 1 < self.rounds {
            // a peer's earlier round: its message is for the neighbours
            self.next_round[i] += 1;
            return Ok(());
        }
        self.next_round[i] = 0;
        self.next_stamp[i] += 1;
        self.record_step_latency(i, e.step, now_ns);
        let slot = (e.step - self.done - 1) as usize;
        while self.pending.len() <= slot {
            self.pending.push_back(vec![None; self.n]);
        }
        self.pending[slot][i] = Some(Vector6::from_column_slice(&e.xhat));
        self.record_fdi(slot, e);
        if let Some(h) = self.pending_hops.as_mut() {
            while h.len() <= slot {
                h.push_back(vec![Hop { send_ns: 0, recv_ns: 0 }; self.n]);
            }
            h[slot][i] = Hop { send_ns: e.send_time_ns, recv_ns: now_ns };
        }
        while self.pending.front().is_some_and(|p| p.iter().all(Option::is_some)) {
            let xs: Vec<Vector6<f64>> =
                self.pending.pop_front().expect("front exists").into_iter().map(|x| x.expect("checked")).collect();
            self.done += 1;
            let fdi = self.pending_fdi.pop_front().unwrap_or_default();
            let x = self.ahead.pop_front().ok_or_else(|| IpcError::Protocol {
                role: self.role.clone(),
                msg: format!("estimates of step {} before its beacon", self.done),
            })?;
            self.score_step(&x, &xs)?;
            self.mse_last = mse_per_step(&[x], std::slice::from_ref(&xs))[0];
            self.mse_tail.push(self.mse_last);
            let m = self.monitor_step(x, &xs, &fdi, now_ns);
            self.monitor.push(m);
            let stamp = self.pending_hops.as_mut().map(|h| Stamp {
                wall_ns: self.period_ns.map(|_| wall_clock_ns()),
                hops: h.pop_front().unwrap_or_default(),
            });
            self.rows.send(Rows::Estimates { k: self.done, xs, fdi, mse: self.mse_last, stamp })?;
        }
        if self.finished() && self.t_end == 0 {
            self.t_end = mono_ns();
        }
        Ok(())
    }

    /// The monitor sample of the step just completed (`self.done`), estimates `xs`.
    fn monitor_step(
        &mut self,
        x: Vector6<f64>,
        xs: &[Vector6<f64>],
        fdi: &[Option<FdiStatus>],
        now_ns: u64,
    ) -> MonitorSample {
        let k = self.done;
        if k % HOP_REFRESH == 1 || k == self.steps {
            let p = self.h_sup.summary_us();
            self.hop_live = (p.p50_us, p.p99_us, p.max_us);
        }
        let mut m = self.monitor_base(MonitorKind::Step, k, now_ns);
        m.mse = self.mse_last;
        m.truth.copy_from_slice(x.as_slice());
        let mut sensors = vec![MonitorSensor::default(); self.n];
        for (e, xi) in sensors.iter_mut().zip(xs) {
            e.xhat.copy_from_slice(xi.as_slice());
            e.sq_err = (x - xi).norm_squared() / 6.0;
        }
        for (e, st) in sensors.iter_mut().zip(fdi) {
            e.fdi = match st {
                None => FDI_OFF,
                Some(s) if s.flagged => FDI_ISOLATED,
                Some(_) => FDI_CLEAR,
            };
        }
        m.ticks_late = self.ticks_late;
        m.recovered = self.recovered;
        m.interrupted = self.interrupted;
        m.hop_count = self.h_sup.count;
        (m.hop_p50_us, m.hop_p99_us, m.hop_max_us) = self.hop_live;
        self.monitor_external(&mut m, k);
        MonitorSample { head: m, sensors }
    }

    fn monitor_base(&mut self, kind: MonitorKind, step: u64, now_ns: u64) -> Monitor {
        let m = Monitor {
            step,
            sender: SUPERVISOR_ID,
            kind: kind as u32,
            seq: self.monitor_seq,
            send_time_ns: mono_ns(),
            n_sensors: self.n as u32,
            mode: if self.period_ns.is_some() { MONITOR_REALTIME } else { MONITOR_LOCKSTEP },
            steps: self.steps,
            period_ns: self.period_ns.unwrap_or(0),
            elapsed_s: now_ns.saturating_sub(self.t_start) as f64 / 1e9,
            mse: 0.0,
            ticks_late: 0,
            lost: 0,
            out_of_order: 0,
            recovered: 0,
            interrupted: 0,
            hop_count: 0,
            hop_p50_us: 0.0,
            hop_p99_us: 0.0,
            hop_max_us: 0.0,
            lateness_p99_us: 0.0,
            lateness_max_us: 0.0,
            truth: [0.0; 6],
            external_sensor: ALL,
            external_bit_identical: 0,
            external_max_deviation: 0.0,
            external_first_deviating_step: 0,
            external_step_p99_us: 0.0,
        };
        self.monitor_seq += 1;
        m
    }

    /// The monitor samples of the steps completed since the last call.
    pub fn take_monitor(&mut self) -> Vec<MonitorSample> {
        if let Some(m) = self.monitor.last() {
            self.last_monitor = Some(m.clone());
        }
        std::mem::take(&mut self.monitor)
    }

    /// The final monitor sample: the run's counters and every hop's latency, from `summary`.
    pub fn monitor_end(&mut self, s: &DeploymentSummary) -> MonitorSample {
        let base = self.monitor_base(MonitorKind::End, self.steps, self.t_end.max(self.t_start));
        let (mut m, sensors) = match self.last_monitor.take() {
            Some(last) => {
                (Monitor { kind: base.kind, seq: base.seq, send_time_ns: base.send_time_ns, ..last.head }, last.sensors)
            }
            None => (base, vec![MonitorSensor::default(); self.n]),
        };
        m.elapsed_s = s.wall_s;
        m.mse = s.final_mse;
        m.ticks_late = s.ticks_late;
        m.lost = s.lost;
        m.out_of_order = s.out_of_order;
        m.recovered = s.recovered_wakeups;
        m.interrupted = s.interrupted_waits;
        let all = &s.latency_us.all;
        (m.hop_count, m.hop_p50_us, m.hop_p99_us, m.hop_max_us) = (all.count, all.p50_us, all.p99_us, all.max_us);
        if let Some(l) = &s.release_lateness_us {
            (m.lateness_p99_us, m.lateness_max_us) = (l.p99_us, l.max_us);
        }
        MonitorSample { head: m, sensors }
    }

    /// Keeps the FDI test an estimate carries until its step is complete.
    fn record_fdi(&mut self, slot: usize, e: &Estimate) {
        while self.pending_fdi.len() <= slot {
            self.pending_fdi.push_back(vec![None; self.n]);
        }
        let st = FdiStatus { statistic: e.fdi_statistic, threshold: e.fdi_threshold, flagged: e.degraded != 0 };
        self.pending_fdi[slot][e.sender as usize] = (e.fdi != 0).then_some(st);
    }

    /// The stop beacon (after the last step).
    pub fn stop_beacon(&mut self) -> Beacon {
        self.beacon(BeaconKind::Stop, self.steps, None)
    }

    /// The exit beacon (after every report).
    pub fn exit_beacon(&mut self) -> Beacon {
        self.beacon(BeaconKind::Exit, self.steps, None)
    }

    /// An end-of-run report of a sensor-node or the emulator.
    pub fn on_report(&mut self, r: &Report) -> Result<(), IpcError> {
        let emu = EMULATOR_ID.wrapping_sub(r.sender) as usize;
        let who = if emu < self.emulators { self.n + emu } else { r.sender as usize };
        let kind =
            ReportKind::try_from(r.kind).map_err(|source| IpcError::Decode { role: self.role.clone(), source })?;
        if who >= self.got.len() || self.got[who][kind as usize] {
            let msg = format!("unexpected report from {} of kind {kind:?}", r.sender);
            return Err(IpcError::Protocol { role: self.role.clone(), msg });
        }
        self.got[who][kind as usize] = true;
        self.lost += r.lost;
        self.out_of_order += r.out_of_order;
        if matches!(kind, ReportKind::BeaconHop | ReportKind::EstimateHop) {
            // once per process
            self.recovered += r.recovered;
            self.interrupted += r.interrupted;
        }
        self.hops[kind as usize].merge(&Histogram::from_report(r));
        Ok(())
    }

    /// Every process sent both of its reports.
    pub fn all_reported(&self) -> bool {
        self.got.iter().all(|g| g.iter().filter(|b| **b).count() == 2)
    }

    /// What the supervisor is waiting for, for a timeout message.
    pub fn waiting_for(&self) -> String {
        if self.finished() {
            let missing: Vec<String> = (0..self.got.len())
                .filter(|&p| self.got[p].iter().filter(|b| **b).count() < 2)
                .map(|p| match p.checked_sub(self.n) {
                    Some(0) if self.emulators == 1 => "link-emulator".to_string(),
                    Some(d) => format!("link-emulator of domain {d}"),
                    None => format!("sensor-node {}", self.node_label(p)),
                })
                .collect();
            return format!("the end-of-run reports of {}", missing.join(", "));
        }
        let missing: Vec<String> = match self.pending.front() {
            Some(p) => p.iter().enumerate().filter(|(_, x)| x.is_none()).map(|(i, _)| self.node_label(i)).collect(),
            None => (0..self.n).map(|i| self.node_label(i)).collect(),
        };
        format!("the estimates of step {} from sensor-node(s) {}", self.done + 1, missing.join(", "))
    }

    /// Closes the files, writes `mse.csv` and `summary.json`.
    pub fn finish(
        &mut self,
        out: &Path,
        sc: &Scenario,
        gains_method: &str,
        own: (u64, u64),
    ) -> Result<DeploymentSummary, IpcError> {
        self.rows.finish()?;
        let [h_beacon, h_link, h_emu, h_late] = &self.hops;
        let mut all = Histogram::default();
        for h in [h_beacon, h_link, h_emu, &self.h_sup] {
            all.merge(h);
        }
        let wall_s = (self.t_end.max(self.t_start) - self.t_start) as f64 / 1e9;
        let steps = self.steps;
        let summary = DeploymentSummary {
            scenario: sc.name.clone(),
            gains_method: gains_method.to_string(),
            mode: if self.period_ns.is_some() { Mode::Realtime } else { Mode::Lockstep },
            n_sensors: self.n,
            // one host: nodes, emulator, supervisor; K domains: also K - 1 emulators, K bridges
            processes: if self.emulators > 1 { self.n + 1 + 2 * self.emulators } else { self.n + 2 },
            steps,
            period_ms: self.period_ns.map(|p| p as f64 / 1e6),
            wall_s,
            steps_per_second: steps as f64 / wall_s,
            latency_us: HopLatencies {
                beacon: h_beacon.summary_us(),
                estimate_to_emulator: h_emu.summary_us(),
                estimate_to_supervisor: self.h_sup.summary_us(),
                link: h_link.summary_us(),
                all: all.summary_us(),
            },
            release_lateness_us: self.period_ns.map(|_| h_late.summary_us()),
            ticks_late: self.ticks_late,
            lost: self.lost,
            out_of_order: self.out_of_order,
            recovered_wakeups: self.recovered + own.0,
            interrupted_waits: self.interrupted + own.1,
            steady_state_mse: self.mse_tail.mean(),
            final_mse: self.mse_last,
            external_nodes: self.external_scores(),
        };
        output::write_json(&out.join("summary.json"), &summary)?;
        if self.lost + self.out_of_order > 0 {
            return Err(IpcError::Lost {
                role: self.role.clone(),
                lost: self.lost,
                out_of_order: self.out_of_order,
                detail: "reported by the processes at the end of the run".into(),
            });
        }
        Ok(summary)
    }
}

/// Runs the supervisor and writes the output folder `out` (and the recording `record`).
pub fn run_supervisor(args: &RoleArgs, out: &Path, record: Option<&Path>) -> Result<DeploymentSummary, IpcError> {
    let role = "supervisor".to_string();
    let cx = RoleContext::load(&role, args)?;
    let k = cx.domain.as_ref().map_or(1, |d| d.k());
    let mut me = Supervisor::new(&role, &cx.sc, &cx.K, (cx.mode, cx.period_ns), out, record)?
        .with_emulators(k)
        .with_external(&cx.sc, &cx.K, &args.external_node, args.external_tolerance)
        .with_rounds(&cx.sc, cx.peer.map_or(1, |p| p.rounds));

    let node = cx.node("supervisor")?;
    let specs = cx.specs();
    let beacons = Outbox::<[f64], Beacon>::open(&node, &role, &cx.spec(ServiceKind::Beacon), cx.timeout)?;
    let estimates = Inbox::<Estimate>::open(&node, &role, &cx.spec(ServiceKind::Estimate))?;
    let reports = Inbox::<Report>::open(&node, &role, &cx.spec(ServiceKind::Report))?;
    let monitor = Outbox::<[MonitorSensor], Monitor>::open_lossy(&node, &role, &cx.spec(ServiceKind::Monitor))?;
    let mut observers = Observers::default();
    let ws = waitset(&role)?;
    let _ge = ws.attach_notification(&estimates).ctx(&role, "attaching the estimate inbox")?;
    let _gr = ws.attach_notification(&reports).ctx(&role, "attaching the report inbox")?;
    let timer = Timer::new(&role)?;
    let _gt = ws.attach_notification(&timer).ctx(&role, "attaching the tick timer")?;
    let mut waiter = cx.waiter();

    // start-up: every port of every process must exist before the first beacon (a notification
    // sent before a listener exists wakes nobody)
    wait_for_connections(&cx, &node, &specs, &ws, &external_hint(&args.external_node, out))?;

    me.start(mono_ns());
    while !me.finished() {
        estimates.drain()?;
        timer.clear();
        while let Some(e) = estimates.receive()? {
            waiter.progressed(estimates.noticed(), e.send_time_ns);
            me.on_estimate(&e, mono_ns())?;
        }
        observers.publish(&monitor, me.take_monitor());
        if me.finished() {
            break;
        }
        let (sent, next_tick) = me.beacons_due(mono_ns(), |b, v| beacons.send_slice(b, v))?;
        if sent > 0 {
            beacons.notify()?;
        }
        // real time: sleep until shortly before the next tick, then spin to it (as the emulator)
        match super::link_emulator::release_wake(next_tick, mono_ns(), cx.spin_ns) {
            super::link_emulator::Wake::Spin(t) => {
                while mono_ns() < t {
                    std::hint::spin_loop();
                }
                continue;
            }
            super::link_emulator::Wake::At(t) => timer.arm_at(t),
            super::link_emulator::Wake::Idle => timer.disarm(),
        }
        if !settle(&[&estimates])? {
            waiter.wait(&ws, || me.waiting_for())?;
        }
    }
    timer.disarm();
    beacons.send_slice(me.stop_beacon(), &[])?;
    beacons.notify()?;

    // end-of-run reports: two from every sensor-node and two from the emulator
    while !me.all_reported() {
        reports.drain()?;
        estimates.drain()?;
        while let Some(r) = reports.receive()? {
            waiter.progressed(reports.noticed(), r.send_time_ns);
            me.on_report(&r)?;
        }
        if !me.all_reported() && !settle(&[&reports, &estimates])? {
            waiter.wait(&ws, || me.waiting_for())?;
        }
    }
    beacons.send_slice(me.exit_beacon(), &[])?;
    beacons.notify()?;
    let summary = me.finish(out, &cx.sc, &cx.gains.method, (waiter.recovered, waiter.interrupted));
    if let Ok(s) = &summary {
        let end = me.monitor_end(s);
        observers.publish(&monitor, vec![end]);
    }
    summary
}

/// The monitor's publisher side: observers never fail or slow the run, so a failed send or
/// notification is logged once and counted, never returned.
#[derive(Default)]
struct Observers {
    failures: u64,
}

impl Observers {
    fn publish(&mut self, monitor: &Outbox<[MonitorSensor], Monitor>, samples: Vec<MonitorSample>) {
        if samples.is_empty() {
            return;
        }
        let r = samples.iter().try_for_each(|m| monitor.send_slice(m.head, &m.sensors)).and_then(|_| monitor.notify());
        if let Err(e) = r {
            if self.failures == 0 {
                tracing::warn!("monitor: {e} (observers only; the run goes on)");
            }
            self.failures += 1;
        }
    }
}

/// Waits until every service shows every port of every process (the counts of the table).
pub(crate) fn wait_for_connections(
    cx: &RoleContext,
    node: &Node<ipc::Service>,
    specs: &[ServiceSpec],
    ws: &WaitSet<ipc::Service>,
    hint: &str,
) -> Result<(), IpcError> {
    let counters = specs.iter().map(|s| port_counter(node, &cx.role, s)).collect::<Result<Vec<_>, _>>()?;
    let _tick = ws.attach_interval(Duration::from_millis(2)).ctx(&cx.role, "attaching the start-up tick")?;
    let mut waiter = cx.waiter();
    loop {
        let mut missing = Vec::new();
        for (s, count) in specs.iter().zip(&counters) {
            let [pubs, subs, nots, lis] = count();
            if !connected(s, pubs, subs, nots, lis) {
                missing.push(format!(
                    "{}: publishers/notifiers {pubs}/{nots} of {}, subscribers/listeners {subs}/{lis} of {}",
                    s.name, s.publishers, s.subscribers
                ));
            }
        }
        if missing.is_empty() {
            return Ok(());
        }
        waiter.wait(ws, || format!("every process to connect{hint}; missing: {}", missing.join("; ")))?;
    }
}

/// What the start-up's timeout message adds when sensor-nodes are external: which, and the node
/// files they are to be started with.
fn external_hint(external: &[usize], out: &Path) -> String {
    if external.is_empty() {
        return String::new();
    }
    let files: Vec<String> =
        external.iter().map(|&i| super::external::node_file_path(out, i).display().to_string()).collect();
    let who: Vec<String> = external.iter().map(|i| i.to_string()).collect();
    format!(
        " (no program took the ports of external sensor-node(s) {}: start each with its node file, {})",
        who.join(", "),
        files.join(", ")
    )
}

/// Reads the publishers, subscribers, notifiers and listeners a service shows right now.
type PortCounter = Box<dyn Fn() -> [usize; 4]>;

fn port_counter(node: &Node<ipc::Service>, role: &str, s: &ServiceSpec) -> Result<PortCounter, IpcError> {
    fn counter<T: super::services::Payload + ?Sized, H: super::services::Header>(
        node: &Node<ipc::Service>,
        role: &str,
        s: &ServiceSpec,
    ) -> Result<PortCounter, IpcError> {
        let (ps, ev) = super::services::open::<T, H>(node, role, s)?;
        Ok(Box::new(move || {
            let (p, e) = (ps.dynamic_config(), ev.dynamic_config());
            [p.number_of_publishers(), p.number_of_subscribers(), e.number_of_notifiers(), e.number_of_listeners()]
        }))
    }
    match s.kind {
        ServiceKind::Beacon => counter::<[f64], Beacon>(node, role, s),
        ServiceKind::Estimate => counter::<Estimate, ()>(node, role, s),
        ServiceKind::Link(_) => counter::<LinkSample, ()>(node, role, s),
        ServiceKind::Report => counter::<Report, ()>(node, role, s),
        ServiceKind::Monitor => counter::<[MonitorSensor], Monitor>(node, role, s),
    }
}
