//! `sensor-node --id i`: one sensor's filter in its own process.
//!
//! Per step `k` it waits for its beacon (the measurement `y_i(k)`) and for every neighbour
//! estimate due at `k` (stamp `k-1-tau_ij`; stamps `<= 0` are `xhat_0` and never travel), hands
//! them to [`SensorFilter::deliver`], runs [`SensorFilter::step`] and publishes `xhat_i(k)`.
#![allow(non_snake_case)]

use std::collections::VecDeque;

use iceoryx2::prelude::*;
use nalgebra::Vector6;

use super::payload::*;
use super::services::{self, ServiceNames, BEACON_BUFFER, LINK_BUFFER};
use super::{drain, mono_ns, Ctx, Histogram, IpcError, RoleArgs, RoleContext, Waiter};
use crate::filter::{DelayCompensation, SensorFilter};
use crate::simulation::make_filters;

/// Runs sensor-node `id` until the supervisor's exit beacon.
pub fn run_sensor_node(args: &RoleArgs, id: usize) -> Result<(), IpcError> {
    let role = format!("sensor-node {id}");
    let cx = RoleContext::load(&role, args)?;
    let n = cx.sc.n();
    if id >= n {
        return Err(IpcError::Input(format!("{role}: --id {id}, but the scenario has {n} sensors (ids 0..{n})")));
    }
    let mut f: SensorFilter = make_filters(&cx.sc, &cx.K, DelayCompensation::Exact).swap_remove(id);
    let nbrs: Vec<usize> = cx.sc.graph.neighbors(id).to_vec();
    let taus: Vec<usize> = nbrs.iter().map(|&j| cx.sc.delays.tau(id, j)).collect();
    let deg = nbrs.len();

    let names = ServiceNames::default();
    let node = cx.node(&format!("sensor-node-{id}"))?;
    let (b_ps, b_ev) = services::beacon(&node, &role, &names, n)?;
    let (e_ps, e_ev) = services::estimate(&node, &role, &names, n)?;
    let (l_ps, l_ev) = services::link(&node, &role, &names, n, id)?;
    let (r_ps, r_ev) = services::report(&node, &role, &names, n)?;
    let b_sub =
        b_ps.subscriber_builder().buffer_size(BEACON_BUFFER).create().ctx(&role, "creating the beacon subscriber")?;
    let l_sub =
        l_ps.subscriber_builder().buffer_size(LINK_BUFFER).create().ctx(&role, "creating the link subscriber")?;
    let b_lis = b_ev.listener_builder().create().ctx(&role, "creating the beacon listener")?;
    let l_lis = l_ev.listener_builder().create().ctx(&role, "creating the link listener")?;
    let e_pub = services::publisher(&e_ps, &role, "estimate", cx.timeout)?;
    let e_not = e_ev.notifier_builder().create().ctx(&role, "creating the estimate notifier")?;
    let r_pub = services::publisher(&r_ps, &role, "report", cx.timeout)?;
    let r_not = r_ev.notifier_builder().create().ctx(&role, "creating the report notifier")?;
    let ws = WaitSetBuilder::new().create::<ipc::Service>().ctx(&role, "creating the WaitSet")?;
    let _gb = ws.attach_notification(&b_lis).ctx(&role, "attaching the beacon listener")?;
    let _gl = ws.attach_notification(&l_lis).ctx(&role, "attaching the link listener")?;

    let mut beacons: VecDeque<(u64, Vec<f64>)> = VecDeque::new();
    let mut pending: Vec<VecDeque<(i64, Vector6<f64>)>> = vec![VecDeque::new(); deg];
    let mut next_stamp = vec![1u64; deg];
    let mut next_link_seq = vec![0u64; deg];
    let mut next_beacon = 1u64;
    let mut next_beacon_seq = 0u64;
    let mut stop_at: Option<u64> = None;
    let mut reported = false;
    let (mut h_beacon, mut h_link) = (Histogram::default(), Histogram::default());
    let mut seq = 0u64;
    let mut waiter = Waiter::new(cx.timeout);
    loop {
        // drain first: data may have arrived before the WaitSet existed
        drain(&role, &b_lis)?;
        drain(&role, &l_lis)?;
        while let Some(s) = b_sub.receive().ctx(&role, "receiving a beacon")? {
            waiter.progressed(&role);
            let now = mono_ns();
            let b: &Beacon = &s;
            h_beacon.record(now.saturating_sub(b.send_time_ns));
            if b.seq != next_beacon_seq {
                return Err(lost(&role, "beacon", b.seq, next_beacon_seq));
            }
            next_beacon_seq += 1;
            match b.kind {
                BEACON_STEP => {
                    if b.step != next_beacon {
                        return Err(lost(&role, "beacon step", b.step, next_beacon));
                    }
                    next_beacon += 1;
                    let (a, z) = (b.offsets[id] as usize, b.offsets[id + 1] as usize);
                    if b.n_sensors as usize != n || z < a || z - a != deg || z > MAX_VALUES {
                        return Err(cx.protocol(format!(
                            "beacon of step {} has {} sensors and {} values for me; expected {n} sensors and {deg} values",
                            b.step,
                            b.n_sensors,
                            z.saturating_sub(a)
                        )));
                    }
                    beacons.push_back((b.step, b.values[a..z].to_vec()));
                }
                BEACON_STOP => stop_at = Some(b.step),
                BEACON_EXIT => {
                    if !reported {
                        return Err(cx.protocol("the supervisor sent exit before this node finished".into()));
                    }
                    return Ok(());
                }
                other => return Err(cx.protocol(format!("beacon of unknown kind {other}"))),
            }
        }
        while let Some(s) = l_sub.receive().ctx(&role, "receiving a link sample")? {
            waiter.progressed(&role);
            let now = mono_ns();
            let m: &LinkSample = &s;
            h_link.record(now.saturating_sub(m.send_time_ns));
            let Some(l) = nbrs.iter().position(|&j| j == m.sender as usize) else {
                return Err(cx.protocol(format!("link sample from {}, which is not a neighbour", m.sender)));
            };
            if m.receiver as usize != id {
                return Err(cx.protocol(format!("link sample for sensor {} on my link service", m.receiver)));
            }
            if m.step != next_stamp[l] || m.seq != next_link_seq[l] {
                return Err(lost(
                    &role,
                    &format!("estimate of sensor {} (stamp/seq)", m.sender),
                    m.step,
                    next_stamp[l],
                ));
            }
            next_stamp[l] += 1;
            next_link_seq[l] += 1;
            pending[l].push_back((m.step as i64, Vector6::from_column_slice(&m.xhat)));
        }
        // step as far as the inputs allow
        loop {
            let k = f.next_step();
            if stop_at.is_some_and(|s| k > s) {
                break;
            }
            let Some((bk, _)) = beacons.front() else { break };
            if *bk != k {
                return Err(cx.protocol(format!("beacon of step {bk} while the filter is at step {k}")));
            }
            for l in 0..deg {
                let due = k as i64 - 1 - taus[l] as i64;
                while pending[l].front().is_some_and(|&(s, _)| s <= due) {
                    let (s, x) = pending[l].pop_front().expect("front exists");
                    f.deliver(nbrs[l], s, x)?;
                }
            }
            if f.missing().is_some() {
                break;
            }
            let (_, y) = beacons.pop_front().expect("front exists");
            let x = f.step(&y)?;
            let mut xhat = [0.0; 6];
            xhat.copy_from_slice(x.as_slice());
            let msg = Estimate { step: k, sender: id as u32, receiver: ALL, seq, send_time_ns: mono_ns(), xhat };
            e_pub.send_copy(msg).ctx(&role, &format!("publishing the estimate of step {k}"))?;
            e_not.notify().ctx(&role, "notifying the estimate")?;
            seq += 1;
        }
        if let Some(s) = stop_at {
            if f.next_step() > s && !reported {
                let done = f.next_step() - 1;
                for (kind, h) in [(REPORT_BEACON_HOP, &h_beacon), (REPORT_LINK_HOP, &h_link)] {
                    send_report(&r_pub, &role, done, id as u32, kind, kind as u64, h, 0, 0)?;
                }
                r_not.notify().ctx(&role, "notifying the report")?;
                reported = true;
            }
        }
        if !waiter.wait(&role, &ws)? {
            let k = f.next_step();
            let what = if reported {
                "the supervisor's exit beacon".to_string()
            } else if stop_at.is_some_and(|s| k > s) {
                "nothing (finished)".to_string()
            } else if beacons.is_empty() {
                format!("the beacon of step {k} from the supervisor")
            } else if let Some((j, stamp)) = f.missing() {
                let tau = cx.sc.delays.tau(id, j);
                format!("the estimate of sensor {j} stamped {stamp} (link delay {tau}) from the link emulator, needed at step {k}")
            } else {
                format!("inputs of step {k}")
            };
            return Err(cx.timeout_err(what));
        }
    }
}

pub(crate) fn lost(role: &str, what: &str, got: u64, expected: u64) -> IpcError {
    let (lost, ooo) = if got > expected { (got - expected, 0) } else { (0, 1) };
    IpcError::Lost {
        role: role.to_string(),
        lost,
        out_of_order: ooo,
        detail: format!("{what}: got {got}, expected {expected}"),
    }
}

#[allow(clippy::too_many_arguments)]
pub(crate) fn send_report(
    p: &iceoryx2::port::publisher::Publisher<ipc::Service, Report, ()>,
    role: &str,
    step: u64,
    sender: u32,
    kind: u32,
    seq: u64,
    h: &Histogram,
    lost: u64,
    out_of_order: u64,
) -> Result<(), IpcError> {
    let s = p.loan_uninit().ctx(role, "loaning a report sample")?;
    let mut hist = [0u64; HIST_BUCKETS];
    h.fill(&mut hist);
    let s = s.write_payload(Report {
        step,
        sender,
        kind,
        seq,
        send_time_ns: mono_ns(),
        lost,
        out_of_order,
        count: h.count,
        max_ns: h.max_ns,
        hist,
    });
    s.send().ctx(role, "sending a report")?;
    Ok(())
}
