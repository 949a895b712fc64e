//! `supervisor`: owns the clock and the truth.
//!
//! It generates the target path and the measurements with the same library code and seeds as
//! `simulate` ([`TrialInputs::generate`], trial 0), publishes each step's beacon, collects every
//! sensor's estimate, computes the errors, and writes the same files as `simulate` for trial 0
//! (`truth.csv`, `estimates.csv`, `measurements.csv`, `mse.csv`, `scenario.json`) plus the
//! deployment's own figures in `summary.json`.
#![allow(non_snake_case)]

use std::path::Path;
use std::time::Duration;

use iceoryx2::prelude::*;
use nalgebra::Vector6;
use serde::Serialize;

use super::payload::*;
use super::sensor_node::lost;
use super::services::{self, ServiceNames, BEACON_BUFFER, BEACON_WINDOW, ESTIMATE_BUFFER, REPORT_BUFFER};
use super::{drain, mono_ns, Ctx, Histogram, IpcError, Mode, Percentiles, RoleArgs, RoleContext, Timer, Waiter};
use crate::output::{self, ResolvedScenarioJson, SeriesWriters};
use crate::simulation::{mse_per_step, steady_state_start, tail_mean, TrialInputs};

/// Latency of each hop, send to receive.
#[derive(Debug, Clone, Serialize)]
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
#[derive(Debug, Clone, Serialize)]
pub struct DeploymentSummary {
    pub scenario: String,
    pub gains_method: String,
    pub mode: Mode,
    pub n_sensors: usize,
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
    pub steady_state_mse: f64,
    pub final_mse: f64,
}

/// Runs the supervisor and writes the output folder `out`.
pub fn run_supervisor(args: &RoleArgs, out: &Path) -> Result<DeploymentSummary, IpcError> {
    let role = "supervisor".to_string();
    let cx = RoleContext::load(&role, args)?;
    let sc = &cx.sc;
    let n = sc.n();
    let steps = sc.steps;
    let inputs = TrialInputs::generate(sc, 0);

    // the files of `simulate` for trial 0
    let mut w = SeriesWriters::create(out)?;
    output::write_json(&out.join("scenario.json"), &ResolvedScenarioJson::new(sc, &cx.K))?;
    for (k, x) in inputs.truth.iter().enumerate() {
        w.truth.row(&[0, k as u64], x.as_slice())?;
    }
    for (k0, yk) in inputs.y.iter().enumerate() {
        for (i, yi) in yk.iter().enumerate() {
            for (r, &v) in yi.iter().enumerate() {
                w.measurements.row(&[0, k0 as u64 + 1, i as u64, sc.graph.neighbors(i)[r] as u64], &[v])?;
            }
        }
    }
    let mut mse = Vec::with_capacity(steps as usize + 1);
    let x0 = vec![sc.xhat_0; n];
    output::write_estimates(&mut w.estimates, 0, std::slice::from_ref(&x0))?;
    mse.push(mse_per_step(&inputs.truth[0..1], std::slice::from_ref(&x0))[0]);

    let mut offsets = [0u32; MAX_SENSORS + 1];
    for i in 0..n {
        offsets[i + 1] = offsets[i] + sc.graph.degree(i) as u32;
    }

    let names = ServiceNames::default();
    let node = cx.node("supervisor")?;
    let (b_ps, b_ev) = services::beacon(&node, &role, &names, n)?;
    let (e_ps, e_ev) = services::estimate(&node, &role, &names, n)?;
    let (r_ps, r_ev) = services::report(&node, &role, &names, n)?;
    let links = (0..n).map(|i| services::link(&node, &role, &names, n, i)).collect::<Result<Vec<_>, _>>()?;
    let e_sub = e_ps
        .subscriber_builder()
        .buffer_size(ESTIMATE_BUFFER)
        .create()
        .ctx(&role, "creating the estimate subscriber")?;
    let r_sub =
        r_ps.subscriber_builder().buffer_size(REPORT_BUFFER).create().ctx(&role, "creating the report subscriber")?;
    let e_lis = e_ev.listener_builder().create().ctx(&role, "creating the estimate listener")?;
    let r_lis = r_ev.listener_builder().create().ctx(&role, "creating the report listener")?;
    let b_pub = services::publisher(&b_ps, &role, "beacon", cx.timeout)?;
    let b_not = b_ev.notifier_builder().create().ctx(&role, "creating the beacon notifier")?;
    let ws = WaitSetBuilder::new().create::<ipc::Service>().ctx(&role, "creating the WaitSet")?;
    let _ge = ws.attach_notification(&e_lis).ctx(&role, "attaching the estimate listener")?;
    let _gr = ws.attach_notification(&r_lis).ctx(&role, "attaching the report listener")?;
    let timer = Timer::new(&role)?;
    let _gt = ws.attach_notification(&timer).ctx(&role, "attaching the tick timer")?;

    // start-up: every port of every process must exist before the first beacon (a notification
    // sent before a listener exists wakes nobody)
    {
        let tick = ws.attach_interval(Duration::from_millis(2)).ctx(&role, "attaching the start-up tick")?;
        let t0 = mono_ns();
        loop {
            let mut missing = Vec::new();
            let bp = b_ps.dynamic_config();
            let be = b_ev.dynamic_config();
            if bp.number_of_subscribers() < n + 1 || be.number_of_listeners() < n + 1 {
                missing.push(format!(
                    "beacon subscribers/listeners {}/{} of {}",
                    bp.number_of_subscribers(),
                    be.number_of_listeners(),
                    n + 1
                ));
            }
            let ep = e_ps.dynamic_config();
            let ee = e_ev.dynamic_config();
            if ep.number_of_publishers() < n
                || ee.number_of_notifiers() < n
                || ep.number_of_subscribers() < 2
                || ee.number_of_listeners() < 2
            {
                missing.push(format!(
                    "estimate publishers/notifiers {}/{} of {n}, subscribers/listeners {}/{} of 2",
                    ep.number_of_publishers(),
                    ee.number_of_notifiers(),
                    ep.number_of_subscribers(),
                    ee.number_of_listeners()
                ));
            }
            for (i, (lp, le)) in links.iter().enumerate() {
                let (a, b) = (lp.dynamic_config(), le.dynamic_config());
                if a.number_of_publishers() < 1
                    || a.number_of_subscribers() < 1
                    || b.number_of_notifiers() < 1
                    || b.number_of_listeners() < 1
                {
                    missing.push(format!("link {i} (emulator publisher or sensor-node {i} subscriber)"));
                }
            }
            let rp = r_ps.dynamic_config();
            let re = r_ev.dynamic_config();
            if rp.number_of_publishers() < n + 1 || re.number_of_notifiers() < n + 1 {
                missing.push(format!(
                    "report publishers/notifiers {}/{} of {}",
                    rp.number_of_publishers(),
                    re.number_of_notifiers(),
                    n + 1
                ));
            }
            if missing.is_empty() {
                break;
            }
            if mono_ns() - t0 > cx.timeout.as_nanos() as u64 {
                return Err(cx.timeout_err(format!("every process to connect; missing: {}", missing.join("; "))));
            }
            let mut ticked = false;
            let r = ws
                .wait_and_process_once_with_timeout(
                    |a| {
                        ticked |= a.has_event_from(&tick);
                        CallbackProgression::Continue
                    },
                    Duration::from_millis(50),
                )
                .ctx(&role, "waiting for the processes to connect")?;
            if matches!(
                r,
                iceoryx2::waitset::WaitSetRunResult::TerminationRequest
                    | iceoryx2::waitset::WaitSetRunResult::Interrupt
            ) {
                return Err(IpcError::Terminated { role });
            }
        }
    }

    let mut beacon_seq = 0u64;
    let send_beacon = |seq: &mut u64, kind: u32, step: u64, tick: u64| -> Result<(), IpcError> {
        let s = b_pub.loan_uninit().ctx(&role, "loaning a beacon")?;
        let mut values = [0.0f64; MAX_VALUES];
        if kind == BEACON_STEP {
            let yk = &inputs.y[step as usize - 1];
            for (i, yi) in yk.iter().enumerate() {
                values[offsets[i] as usize..offsets[i + 1] as usize].copy_from_slice(yi);
            }
        }
        let now = mono_ns();
        let s = s.write_payload(Beacon {
            step,
            sender: SUPERVISOR_ID,
            kind,
            seq: *seq,
            send_time_ns: now,
            tick_time_ns: if tick == 0 { now } else { tick },
            n_sensors: n as u32,
            n_values: offsets[n],
            offsets,
            _pad: 0,
            values,
        });
        s.send().ctx(&role, &format!("publishing the beacon of step {step}"))?;
        b_not.notify().ctx(&role, "notifying the beacon")?;
        *seq += 1;
        Ok(())
    };

    let realtime = cx.mode == Mode::Realtime;
    let P = cx.period_ns;
    let window = if realtime { BEACON_BUFFER as u64 - 2 } else { BEACON_WINDOW };
    let mut next_stamp = vec![1u64; n];
    let mut next_seq = vec![0u64; n];
    // estimates of steps done+1 .. done+window+1
    let mut pending: Vec<Vec<Option<Vector6<f64>>>> = Vec::new();
    let mut done = 0u64;
    let mut next_beacon = 1u64;
    let mut h_sup = Histogram::default();
    let mut ticks_late = 0u64;
    let t_start = mono_ns();
    let tick_of = |k: u64| t_start + k * P;
    let mut waiter = Waiter::new(cx.timeout);
    while done < steps {
        drain(&role, &e_lis)?;
        while let Some(s) = e_sub.receive().ctx(&role, "receiving an estimate")? {
            waiter.progressed(&role);
            let now = mono_ns();
            let e: Estimate = *s;
            h_sup.record(now.saturating_sub(e.send_time_ns));
            let i = e.sender as usize;
            if i >= n {
                return Err(cx.protocol(format!("estimate from sensor {i}, the scenario has {n}")));
            }
            if e.step != next_stamp[i] || e.seq != next_seq[i] {
                return Err(lost(&role, &format!("estimate of sensor {i} (stamp)"), e.step, next_stamp[i]));
            }
            next_stamp[i] += 1;
            next_seq[i] += 1;
            let slot = (e.step - done - 1) as usize;
            while pending.len() <= slot {
                pending.push(vec![None; n]);
            }
            pending[slot][i] = Some(Vector6::from_column_slice(&e.xhat));
        }
        while pending.first().is_some_and(|p| p.iter().all(|x| x.is_some())) {
            let xs: Vec<Vector6<f64>> = pending.remove(0).into_iter().map(|x| x.expect("checked")).collect();
            done += 1;
            for (i, x) in xs.iter().enumerate() {
                w.estimates.row(&[0, done, i as u64], x.as_slice())?;
            }
            mse.push(mse_per_step(&inputs.truth[done as usize..done as usize + 1], std::slice::from_ref(&xs))[0]);
        }
        if done >= steps {
            break;
        }
        // publish what the clock and the window allow
        let now = mono_ns();
        while next_beacon <= steps && next_beacon <= done + window && (!realtime || now >= tick_of(next_beacon)) {
            let tick = if realtime { tick_of(next_beacon) } else { 0 };
            if realtime && now > tick + P {
                ticks_late += 1;
            }
            send_beacon(&mut beacon_seq, BEACON_STEP, next_beacon, tick)?;
            next_beacon += 1;
        }
        if realtime && next_beacon <= steps && next_beacon <= done + window {
            timer.arm_at(tick_of(next_beacon));
        } else {
            timer.disarm();
        }
        if !waiter.wait(&role, &ws)? {
            let missing: Vec<String> = match pending.first() {
                Some(p) => p.iter().enumerate().filter(|(_, x)| x.is_none()).map(|(i, _)| i.to_string()).collect(),
                None => (0..n).map(|i| i.to_string()).collect(),
            };
            return Err(cx.timeout_err(format!(
                "the estimates of step {} from sensor-node(s) {}",
                done + 1,
                missing.join(", ")
            )));
        }
    }
    let wall_s = (mono_ns() - t_start) as f64 / 1e9;
    timer.disarm();
    send_beacon(&mut beacon_seq, BEACON_STOP, steps, 0)?;

    // end-of-run reports: two from every sensor-node and two from the emulator
    let mut h_beacon = Histogram::default();
    let mut h_link = Histogram::default();
    let mut h_emu = Histogram::default();
    let mut h_late = Histogram::default();
    let (mut lost_n, mut ooo_n) = (0u64, 0u64);
    let mut got = vec![[false; 4]; n + 1];
    let expected = 2 * n + 2;
    let mut have = 0;
    while have < expected {
        drain(&role, &r_lis)?;
        drain(&role, &e_lis)?;
        while let Some(s) = r_sub.receive().ctx(&role, "receiving a report")? {
            waiter.progressed(&role);
            let r: &Report = &s;
            let who = if r.sender == EMULATOR_ID { n } else { r.sender as usize };
            if who > n || r.kind > 3 || got[who][r.kind as usize] {
                return Err(cx.protocol(format!("unexpected report from {} of kind {}", r.sender, r.kind)));
            }
            got[who][r.kind as usize] = true;
            have += 1;
            lost_n += r.lost;
            ooo_n += r.out_of_order;
            let h = Histogram::from_report(r);
            match r.kind {
                REPORT_BEACON_HOP => h_beacon.merge(&h),
                REPORT_LINK_HOP => h_link.merge(&h),
                REPORT_ESTIMATE_HOP => h_emu.merge(&h),
                _ => h_late.merge(&h),
            }
        }
        if have < expected && !waiter.wait(&role, &ws)? {
            let missing: Vec<String> = (0..=n)
                .filter(|&p| got[p].iter().filter(|b| **b).count() < 2)
                .map(|p| if p == n { "link-emulator".to_string() } else { format!("sensor-node {p}") })
                .collect();
            return Err(cx.timeout_err(format!("the end-of-run reports of {}", missing.join(", "))));
        }
    }
    send_beacon(&mut beacon_seq, BEACON_EXIT, steps, 0)?;

    w.finish()?;
    output::write_mse(&out.join("mse.csv"), &mse)?;
    let mut all = Histogram::default();
    for h in [&h_beacon, &h_link, &h_emu, &h_sup] {
        all.merge(h);
    }
    let summary = DeploymentSummary {
        scenario: sc.name.clone(),
        gains_method: cx.gains.method.clone(),
        mode: cx.mode,
        n_sensors: n,
        steps,
        period_ms: realtime.then_some(P as f64 / 1e6),
        wall_s,
        steps_per_second: steps as f64 / wall_s,
        latency_us: HopLatencies {
            beacon: h_beacon.summary_us(),
            estimate_to_emulator: h_emu.summary_us(),
            estimate_to_supervisor: h_sup.summary_us(),
            link: h_link.summary_us(),
            all: all.summary_us(),
        },
        release_lateness_us: realtime.then(|| h_late.summary_us()),
        ticks_late,
        lost: lost_n,
        out_of_order: ooo_n,
        steady_state_mse: tail_mean(&mse, steady_state_start(steps)),
        final_mse: mse[steps as usize],
    };
    output::write_json(&out.join("summary.json"), &summary)?;
    if lost_n + ooo_n > 0 {
        return Err(IpcError::Lost {
            role,
            lost: lost_n,
            out_of_order: ooo_n,
            detail: "reported by the processes at the end of the run".into(),
        });
    }
    Ok(summary)
}
