//! `link-emulator`: a delay line per directed link `j -> i`.
//!
//! It subscribes to every estimate and releases each one to its receiver by its time stamp:
//! - lock-step mode: after `tau_ij` steps, i.e. once receiver `i` has published step
//!   `m + tau_ij` (it then computes `m + tau_ij + 1`, the step that uses stamp `m`);
//! - real-time mode: `tau_ij * P` of wall-clock time after the sender's send time.
//!
//! Releases on a link keep the order of the stamps. Gaps and reordering are counted and stop the
//! run.

use std::collections::VecDeque;

use iceoryx2::prelude::*;

use super::payload::*;
use super::sensor_node::{lost, send_report};
use super::services::{self, ServiceNames, BEACON_BUFFER, ESTIMATE_BUFFER};
use super::{drain, mono_ns, Ctx, Histogram, IpcError, Mode, RoleArgs, RoleContext, Timer, Waiter};

struct Line {
    from: usize,
    to: usize,
    tau: u64,
    queue: VecDeque<Estimate>,
    seq: u64,
}

/// Runs the link emulator until the supervisor's exit beacon.
pub fn run_link_emulator(args: &RoleArgs) -> Result<(), IpcError> {
    let role = "link-emulator".to_string();
    let cx = RoleContext::load(&role, args)?;
    let n = cx.sc.n();
    let names = ServiceNames::default();
    let node = cx.node("link-emulator")?;
    let (b_ps, b_ev) = services::beacon(&node, &role, &names, n)?;
    let (e_ps, e_ev) = services::estimate(&node, &role, &names, n)?;
    let (r_ps, r_ev) = services::report(&node, &role, &names, n)?;
    let b_sub =
        b_ps.subscriber_builder().buffer_size(BEACON_BUFFER).create().ctx(&role, "creating the beacon subscriber")?;
    let e_sub = e_ps
        .subscriber_builder()
        .buffer_size(ESTIMATE_BUFFER)
        .create()
        .ctx(&role, "creating the estimate subscriber")?;
    let b_lis = b_ev.listener_builder().create().ctx(&role, "creating the beacon listener")?;
    let e_lis = e_ev.listener_builder().create().ctx(&role, "creating the estimate listener")?;
    let mut l_pub = Vec::with_capacity(n);
    let mut l_not = Vec::with_capacity(n);
    let mut l_fac = Vec::with_capacity(n);
    for i in 0..n {
        let (ps, ev) = services::link(&node, &role, &names, n, i)?;
        l_pub.push(services::publisher(&ps, &role, &format!("link {i}"), cx.timeout)?);
        l_not.push(ev.notifier_builder().create().ctx(&role, &format!("creating the notifier of link {i}"))?);
        l_fac.push((ps, ev));
    }
    let r_pub = services::publisher(&r_ps, &role, "report", cx.timeout)?;
    let r_not = r_ev.notifier_builder().create().ctx(&role, "creating the report notifier")?;
    let ws = WaitSetBuilder::new().create::<ipc::Service>().ctx(&role, "creating the WaitSet")?;
    let _gb = ws.attach_notification(&b_lis).ctx(&role, "attaching the beacon listener")?;
    let _ge = ws.attach_notification(&e_lis).ctx(&role, "attaching the estimate listener")?;
    let timer = Timer::new(&role)?;
    let _gt = ws.attach_notification(&timer).ctx(&role, "attaching the release timer")?;

    let mut lines: Vec<Line> = Vec::new();
    let mut out_lines: Vec<Vec<usize>> = vec![Vec::new(); n];
    for i in 0..n {
        for &j in cx.sc.graph.neighbors(i) {
            out_lines[j].push(lines.len());
            lines.push(Line { from: j, to: i, tau: cx.sc.delays.tau(i, j) as u64, queue: VecDeque::new(), seq: 0 });
        }
    }
    let mut clock = vec![0u64; n];
    let mut next_seq = vec![0u64; n];
    let mut next_beacon_seq = 0u64;
    let mut stop_at: Option<u64> = None;
    let mut reported = false;
    let (mut h_est, mut h_late) = (Histogram::default(), Histogram::default());
    let realtime = cx.mode == Mode::Realtime;
    let mut waiter = Waiter::new(cx.timeout);
    loop {
        drain(&role, &b_lis)?;
        drain(&role, &e_lis)?;
        while let Some(s) = b_sub.receive().ctx(&role, "receiving a beacon")? {
            waiter.progressed(&role);
            let b: &Beacon = &s;
            if b.seq != next_beacon_seq {
                return Err(lost(&role, "beacon", b.seq, next_beacon_seq));
            }
            next_beacon_seq += 1;
            match b.kind {
                BEACON_STOP => stop_at = Some(b.step),
                BEACON_EXIT => {
                    if !reported {
                        return Err(cx.protocol("the supervisor sent exit before the emulator finished".into()));
                    }
                    return Ok(());
                }
                _ => {}
            }
        }
        while let Some(s) = e_sub.receive().ctx(&role, "receiving an estimate")? {
            waiter.progressed(&role);
            let now = mono_ns();
            let e: Estimate = *s;
            h_est.record(now.saturating_sub(e.send_time_ns));
            let j = e.sender as usize;
            if j >= n {
                return Err(cx.protocol(format!("estimate from sensor {j}, the scenario has {n}")));
            }
            if e.seq != next_seq[j] || e.step != clock[j] + 1 {
                return Err(lost(&role, &format!("estimate of sensor {j} (stamp)"), e.step, clock[j] + 1));
            }
            next_seq[j] += 1;
            clock[j] = e.step;
            for &l in &out_lines[j] {
                lines[l].queue.push_back(e);
            }
        }
        // release what is due
        let now = mono_ns();
        let mut notify = vec![false; n];
        let mut next_due = u64::MAX;
        for line in &mut lines {
            while let Some(e) = line.queue.front() {
                let due_ns = e.send_time_ns + line.tau * cx.period_ns;
                let ready = if realtime { now >= due_ns } else { clock[line.to] >= e.step + line.tau };
                if !ready {
                    if realtime {
                        next_due = next_due.min(due_ns);
                    }
                    break;
                }
                let t = mono_ns();
                let msg = LinkSample {
                    step: e.step,
                    sender: line.from as u32,
                    receiver: line.to as u32,
                    seq: line.seq,
                    send_time_ns: t,
                    origin_send_time_ns: e.send_time_ns,
                    due_time_ns: if realtime { due_ns } else { 0 },
                    tau: line.tau,
                    xhat: e.xhat,
                };
                l_pub[line.to]
                    .send_copy(msg)
                    .ctx(&role, &format!("releasing stamp {} on link {} -> {}", e.step, line.from, line.to))?;
                if realtime {
                    h_late.record(t.saturating_sub(due_ns));
                }
                line.seq += 1;
                notify[line.to] = true;
                line.queue.pop_front();
            }
        }
        for (i, &b) in notify.iter().enumerate() {
            if b {
                l_not[i].notify().ctx(&role, &format!("notifying link {i}"))?;
            }
        }
        if let Some(s) = stop_at {
            if !reported && clock.iter().all(|&c| c >= s) {
                let done = *clock.iter().min().unwrap_or(&0);
                send_report(&r_pub, &role, done, EMULATOR_ID, REPORT_ESTIMATE_HOP, 0, &h_est, 0, 0)?;
                send_report(&r_pub, &role, done, EMULATOR_ID, REPORT_LATENESS, 1, &h_late, 0, 0)?;
                r_not.notify().ctx(&role, "notifying the report")?;
                reported = true;
            }
        }
        // wait for events, or until the next release is due (real time)
        if next_due != u64::MAX {
            timer.arm_at(next_due);
        } else {
            timer.disarm();
        }
        if !waiter.wait(&role, &ws)? {
            let what = if reported {
                "the supervisor's exit beacon".to_string()
            } else {
                let (j, c) = clock.iter().enumerate().min_by_key(|(_, c)| **c).map(|(j, c)| (j, *c)).unwrap_or((0, 0));
                format!("the estimate of sensor {j} stamped {}", c + 1)
            };
            return Err(cx.timeout_err(what));
        }
    }
}
