//! `delaytrack bench`: throughput and cost figures of the in-process method, measured in one run
//! so that ratios are meaningful on a shared, noisy machine. Each figure is the median of
//! several repetitions.

use std::time::Instant;

use serde::Serialize;

use crate::commands::{resolve_gains, CommandError, Ui};
use crate::math::filter::DelayCompensation;
use crate::math::linalg::spectral_radius;
use crate::math::network::Delays;
use crate::run::overrides::{GainArgs, ScenarioArgs};
use crate::run::scenario::Scenario;
use crate::run::simulation::{make_filters, run_filters, run_filters_reference, TrialInputs};

/// One measured figure.
#[derive(Debug, Clone, Serialize)]
pub struct Figure {
    pub name: String,
    pub value: f64,
    pub unit: String,
    pub repetitions: usize,
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

fn time<T>(reps: usize, mut f: impl FnMut() -> Result<T, CommandError>) -> Result<f64, CommandError> {
    let mut t = Vec::with_capacity(reps);
    for _ in 0..reps {
        let t0 = Instant::now();
        std::hint::black_box(f()?);
        t.push(t0.elapsed().as_secs_f64());
    }
    Ok(median(t))
}

/// Measures the in-process figures for a scenario.
pub fn bench_in_process(sc: &Scenario, reps: usize, ui: Ui) -> Result<Vec<Figure>, CommandError> {
    let reps = reps.max(1);
    let gains = resolve_gains(sc, ui)?;
    let inputs = TrialInputs::generate(sc, 0);
    let n = sc.n();
    let steps = inputs.y.len();
    let mut figs = Vec::new();
    let fig =
        |name: &str, value: f64, unit: &str| Figure { name: name.into(), value, unit: unit.into(), repetitions: reps };
    let t_filter = time(reps, || {
        let mut f = make_filters(sc, &gains.K, DelayCompensation::Exact);
        Ok(run_filters(&mut f, &inputs.y, sc.system.xhat_0)?)
    })?;
    figs.push(fig("filter steps per second (all sensors, in process)", steps as f64 / t_filter, "steps/s"));
    figs.push(fig("time per sensor filter step", t_filter / (steps * n) as f64 * 1e9, "ns"));
    let t_gen = time(reps, || Ok(TrialInputs::generate(sc, 0)))?;
    figs.push(fig("truth and measurement generation per step", t_gen / steps as f64 * 1e9, "ns"));
    let cl = sc.system.closed_loop(gains.K.clone())?;
    let t_min = time(reps, || Ok(cl.rho_augmented(&sc.system.delays)?))?;
    let t_full = time(reps, || {
        Ok(spectral_radius(&cl.augmented(&sc.system.delays)).map_err(crate::math::analysis::AnalysisError::from)?)
    })?;
    figs.push(fig(
        &format!("rho augmented, minimal realisation (order {})", cl.augmented_minimal(&sc.system.delays).nrows()),
        t_min * 1e3,
        "ms",
    ));
    figs.push(fig(
        &format!("rho augmented, paper's eq. 16 form (order {})", cl.augmented(&sc.system.delays).nrows()),
        t_full * 1e3,
        "ms",
    ));
    figs.push(fig("speed-up of the minimal realisation", t_full / t_min, "x"));
    let worst = Delays::constant(&sc.system.graph, sc.system.delays.taubar(), sc.system.delays.taubar())
        .map_err(crate::run::scenario::ScenarioError::from)?;
    let t_dense = time(reps, || Ok(cl.rho_augmented(&worst)?))?;
    let t_nyq = time(reps, || Ok(cl.uniform_delay_unstable_roots(sc.system.delays.taubar())?))?;
    figs.push(fig(
        &format!("stability at uniform delay {} by dense eigenvalues", sc.system.delays.taubar()),
        t_dense * 1e3,
        "ms",
    ));
    figs.push(fig(
        &format!("stability at uniform delay {} by the argument principle", sc.system.delays.taubar()),
        t_nyq * 1e3,
        "ms",
    ));
    let t_nyq100 = time(reps, || Ok(cl.uniform_delay_unstable_roots(100)?))?;
    figs.push(fig("stability at uniform delay 100 by the argument principle", t_nyq100 * 1e3, "ms"));
    Ok(figs)
}

/// Runs the lock-step deployment `reps` times (one process per sensor, emulator, supervisor)
/// and reports the median throughput and hop latencies.
pub fn bench_deployment(sc: &ScenarioArgs, gain: &GainArgs, reps: usize) -> Result<Vec<Figure>, CommandError> {
    use crate::deploy::launch::{launch, LaunchArgs, LaunchOptions};
    let reps = reps.max(1);
    let base = std::env::temp_dir().join(format!("delaytrack-bench-{}", std::process::id()));
    let (mut sps, mut p50, mut p99) = (Vec::new(), Vec::new(), Vec::new());
    for r in 0..reps {
        let out = base.join(format!("run{r}"));
        let args = LaunchArgs {
            sc: sc.clone(),
            gain: gain.clone(),
            out: out.clone(),
            // a benchmark records the late ticks; it does not fail on them
            max_late_ticks: crate::deploy::launch::LateBudget::Fraction(1.0),
            ..LaunchArgs::default()
        };
        let opts = LaunchOptions::new(args, true);
        let res = launch(&opts);
        let rep = match res {
            Ok(rep) => rep,
            Err(e) => {
                let _ = std::fs::remove_dir_all(&base);
                return Err(CommandError::Failed(format!("deployment benchmark: {e}")));
            }
        };
        let s = &rep.summary;
        sps.push(s.steps_per_second);
        p50.push(s.latency_us.all.p50_us);
        p99.push(s.latency_us.all.p99_us);
    }
    let _ = std::fs::remove_dir_all(&base);
    let fig = |name: &str, v: Vec<f64>, unit: &str| Figure {
        name: name.into(),
        value: median(v),
        unit: unit.into(),
        repetitions: reps,
    };
    Ok(vec![
        fig("deployment steps per second (lockstep, N+2 processes)", sps, "steps/s"),
        fig("deployment hop latency p50 (send to receive)", p50, "us"),
        fig("deployment hop latency p99 (send to receive)", p99, "us"),
    ])
}

/// One row of `delaytrack bench --scaling`: the cost of each stage at one network size.
#[derive(Debug, Clone, Serialize)]
pub struct ScalingRow {
    pub scenario: String,
    pub n_sensors: usize,
    pub links: usize,
    /// Order of the minimal realisation of the delayed closed loop.
    pub order: usize,
    /// `local` gain design (all sensors) [s].
    pub design_local_s: f64,
    /// Augmented spectral radius by Krylov-Schur on the sparse step operator [s].
    pub certificate_sparse_s: f64,
    pub certificate_matvecs: usize,
    /// The same radius by a dense eigen-solve [s], where the order allows (<= 2500).
    pub certificate_dense_s: Option<f64>,
    /// `|rho_sparse - rho_dense|` where both ran.
    pub certificate_difference: Option<f64>,
    pub rho_augmented: f64,
    /// Predicted steady-state MSE of the local gain by the scalable factored impulse response
    /// ([`crate::math::prediction::MsePredictor::predict_factored`]) and its cost [s], up to 300 sensors.
    pub predicted_mse: Option<f64>,
    pub predict_s: Option<f64>,
    /// Impulse-response steps the prediction summed.
    pub predict_horizon: Option<usize>,
    /// One filter step of every sensor [ms].
    pub simulate_step_ms: f64,
    /// Truth and measurements of one step [ms].
    pub generate_step_ms: f64,
}

/// The scenario family of `bench --scaling`: `ipc_config/geo100.toml` with its density kept
/// (cube side `10 (N/100)^(1/3)`, link radius 3, delays uniform up to taubar 20), the first
/// sensor seed from the file's that gives a connected graph; N = 100 and 1000 are the shipped
/// files themselves.
pub fn scaling_scenario(dir: &std::path::Path, n: usize, steps: u64) -> Result<Scenario, CommandError> {
    use crate::run::scenario::{load_spec, SensorsSpec, Source};
    let shipped = dir.join(format!("geo{n}.toml"));
    if shipped.exists() {
        let mut sc = Scenario::load(Some(&shipped), &Default::default())?;
        sc.steps = steps;
        return Ok(sc);
    }
    let (mut spec, _) = load_spec(Some(&dir.join("geo100.toml")))?;
    let side = 10.0 * (n as f64 / 100.0).cbrt();
    spec.steps = steps;
    spec.name = Some(format!("geo{n} (bench)"));
    let mut last = None;
    for s in 0..100u64 {
        spec.sensors = SensorsSpec::RandomBox { count: n, low: [0.0; 3], high: [side; 3], seed: n as u64 + 1 + s };
        spec.target =
            crate::run::scenario::TargetSpec::Explicit { state: [0.5 * side, 0.5 * side, 0.5 * side, 0.1, -0.1, 0.05] };
        match Scenario::resolve(spec.clone(), Source::File(dir.join("geo100.toml"))) {
            Ok(sc) => return Ok(sc),
            Err(e) => last = Some(e),
        }
    }
    Err(last.map(CommandError::from).unwrap_or_else(|| CommandError::Failed("no scaling scenario".into())))
}

/// `delaytrack bench --scaling`: design, certificate and simulation cost for each `n`.
pub fn bench_scaling(dir: &std::path::Path, sizes: &[usize], steps: u64) -> Result<Vec<ScalingRow>, CommandError> {
    use crate::math::analysis::scalable::StepOperator;
    let mut rows = Vec::new();
    for &n in sizes {
        let sc = scaling_scenario(dir, n, steps)?;
        let t = Instant::now();
        let d = crate::math::gain::local::design(
            &sc.system.W,
            &sc.system.graph,
            &sc.system.delays,
            &sc.system.Dbar,
            sc.system.model.T,
        );
        let design_local_s = t.elapsed().as_secs_f64();
        let cl = sc.system.closed_loop(d.K.clone())?;
        let t = Instant::now();
        let op = StepOperator::delayed(&cl, &sc.system.delays, false);
        let kr = op.spectral_radius()?;
        let certificate_sparse_s = t.elapsed().as_secs_f64();
        let order = op.order();
        let (certificate_dense_s, certificate_difference) = if order <= 2500 {
            let t = Instant::now();
            let r = cl.rho_augmented_dense(&sc.system.delays)?;
            (Some(t.elapsed().as_secs_f64()), Some((r - kr.rho).abs()))
        } else {
            (None, None)
        };
        // the factored prediction costs about N^2 x horizon: many minutes at N = 1000
        let pred = if sc.n() <= 300 { crate::commands::predicted_mse_scalable(&sc, &d.K) } else { None };
        let t = Instant::now();
        let inputs = TrialInputs::generate(&sc, 0);
        let generate_step_ms = t.elapsed().as_secs_f64() * 1e3 / steps as f64;
        let t = Instant::now();
        let mut f = make_filters(&sc, &d.K, DelayCompensation::Exact);
        std::hint::black_box(run_filters(&mut f, &inputs.y, sc.system.xhat_0)?);
        let simulate_step_ms = t.elapsed().as_secs_f64() * 1e3 / steps as f64;
        rows.push(ScalingRow {
            scenario: sc.name.clone(),
            n_sensors: sc.n(),
            links: 2 * sc.system.graph.edges().len(),
            order,
            design_local_s,
            certificate_sparse_s,
            certificate_matvecs: kr.matvecs,
            certificate_dense_s,
            certificate_difference,
            rho_augmented: kr.rho,
            predicted_mse: pred.map(|(p, _)| p.mse),
            predict_s: pred.map(|(_, t)| t),
            predict_horizon: pred.map(|(p, _)| p.horizon),
            simulate_step_ms,
            generate_step_ms,
        });
    }
    Ok(rows)
}

/// The cases of `delaytrack bench` (one JSON line each with `--json`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Case {
    /// iceoryx2 ping-pong one-way latency, deployment payloads, two cores and one core.
    IpcFloor,
    /// timerfd wake-up lateness at each period, in the real-time run's scheduling class.
    TimerFloor,
    /// The lock-step deployment: steps/s, hop latency, CPU per step per role, ratio to ipc-floor.
    Deploy,
    /// The real-time deployment at each period: release lateness, ratio to timer-floor.
    Realtime,
    /// The in-process filter: sensor-steps/s.
    Simulate,
    /// The older in-process figures (rho, stability checks) as a table.
    Figures,
    /// The lock-step deployment over `--hosts K` domains (Zenoh over 127.0.0.1): the
    /// cross-domain hop beside the in-host iceoryx2 hop, ratio to a Zenoh ping-pong floor
    /// (`zenoh` feature; `bench --deployment --hosts K`).
    Hosts,
}

/// Settings of [`run_cases`].
#[derive(Debug, Clone)]
pub struct CaseOptions {
    /// The scenario and its overrides.
    pub sc: ScenarioArgs,
    /// The gain flags.
    pub gain: GainArgs,
    /// Repetitions of `deploy` and `simulate` (medians); `realtime` runs once per period.
    pub reps: usize,
    pub ipc_rounds: u64,
    pub deploy_steps: u64,
    /// Length of each real-time run and of each timer-floor measurement, s.
    pub rt_seconds: f64,
    pub periods_ms: Vec<f64>,
    pub rt_priority: Option<i32>,
    pub cpus: Vec<String>,
    pub spin_us: u64,
    /// `--timeout-s` of every launch.
    pub timeout_s: f64,
    /// Domains of the `hosts` case.
    pub hosts: usize,
}

fn median_of(v: &[f64]) -> f64 {
    median(v.to_vec())
}

/// The hypervisor's steal time since `before` ([`crate::deploy::sched::steal_ms`]), in ms.
fn steal_since(before: Option<f64>) -> Option<f64> {
    Some(crate::deploy::sched::steal_ms()? - before?)
}

/// Runs `cases` in the order ipc-floor, timer-floor, deploy, realtime, simulate, handing each
/// result line to `emit` as soon as it is measured. The floors a ratio needs are measured in
/// the same run even when their case was not asked for (then emitted too).
pub fn run_cases(
    cases: &[Case],
    o: &CaseOptions,
    ui: Ui,
    mut emit: impl FnMut(serde_json::Value),
) -> Result<(), CommandError> {
    use serde_json::json;
    let has = |c: Case| cases.contains(&c);
    let fail = |e: crate::deploy::IpcError| CommandError::Failed(e.to_string());
    let cpus = crate::deploy::sched::allowed_cpus();
    let mut floor_p50_us: Option<f64> = None;
    let mut floor_cpu_us: Option<f64> = None;
    let mut floor_cpu_same_core_us: Option<f64> = None;
    if has(Case::IpcFloor) || has(Case::Deploy) {
        let cross = (cpus.len() >= 2).then(|| [cpus[0], cpus[1]]);
        let payloads: &[&str] = if has(Case::IpcFloor) { &crate::deploy::floor::FLOOR_PAYLOADS } else { &["estimate"] };
        for &p in payloads {
            for place in [cross, Some([cpus[0], cpus[0]])].into_iter().flatten() {
                let f = crate::deploy::floor::ipc_floor(p, place, o.ipc_rounds).map_err(fail)?;
                if p == "estimate" && (f.placement == "cross-core" || floor_p50_us.is_none()) {
                    floor_p50_us = Some(f.one_way.p50_us);
                    floor_cpu_us = Some(f.cpu_us_per_wakeup);
                }
                if p == "estimate" && f.placement == "same-core" {
                    floor_cpu_same_core_us = Some(f.cpu_us_per_wakeup);
                }
                emit(json!({
                    "case": "ipc-floor", "payload": f.payload, "payload_bytes": f.payload_bytes,
                    "placement": f.placement, "cpus": f.cpus, "rounds": f.rounds,
                    "p50_us": f.one_way.p50_us, "p99_us": f.one_way.p99_us, "max_us": f.one_way.max_us,
                    "round_trip_p50_us": f.round_trip.p50_us,
                    "cpu_us_per_round_trip": { "pinger": f.cpu_us_per_round_trip.pinger, "peer": f.cpu_us_per_round_trip.peer },
                    "cpu_us_per_wakeup": f.cpu_us_per_wakeup, "ratio_to_floor": 1.0,
                }));
            }
        }
        if floor_p50_us.is_none() {
            eprintln!("warning: one CPU only: no cross-core ipc floor; deploy's ratio uses the same-core floor");
        }
    }
    let mut timer_p99: Vec<(f64, f64)> = Vec::new();
    if has(Case::TimerFloor) || has(Case::Realtime) {
        for &p in &o.periods_ms {
            let period_ns = (p * 1e6).round() as u64;
            let d = std::time::Duration::from_secs_f64(o.rt_seconds);
            let s0 = crate::deploy::sched::steal_ms();
            let t =
                crate::deploy::floor::timer_floor(period_ns, d, o.rt_priority, None).map_err(CommandError::Failed)?;
            let steal = steal_since(s0);
            timer_p99.push((p, t.lateness.p99_us));
            emit(json!({
                "case": "timer-floor", "period_ms": p, "class": t.class.label(), "ticks": t.ticks,
                "p50_us": t.lateness.p50_us, "p99_us": t.lateness.p99_us, "max_us": t.lateness.max_us,
                "ticks_late": t.ticks_late, "steal_ms": steal, "ratio_to_floor": 1.0,
            }));
        }
    }
    if has(Case::Deploy) {
        deploy_case(o, (floor_p50_us, floor_cpu_us, floor_cpu_same_core_us), &mut emit)?;
    }
    if has(Case::Realtime) {
        for &p in &o.periods_ms {
            let steps = ((o.rt_seconds * 1e3 / p).round() as u64).max(10);
            let ov = ScenarioArgs { steps: Some(steps), ..o.sc.clone() };
            let s0 = crate::deploy::sched::steal_ms();
            let rep = launch_once(o, &ov, crate::deploy::Mode::Realtime, p)?;
            let steal = steal_since(s0);
            let s = &rep.summary;
            let late = s.release_lateness_us.clone().unwrap_or(crate::deploy::Percentiles {
                count: 0,
                p50_us: f64::NAN,
                p99_us: f64::NAN,
                max_us: f64::NAN,
            });
            let floor = timer_p99.iter().find(|(q, _)| *q == p).map(|(_, v)| *v);
            let class = match o.rt_priority {
                Some(_) => rep.children.first().and_then(|c| c.sched.clone()).unwrap_or_default(),
                None => "SCHED_OTHER".into(),
            };
            emit(json!({
                "case": "realtime", "period_ms": p, "steps": steps, "rt_priority": o.rt_priority,
                "class_requested": o.rt_priority.map(|q| format!("SCHED_FIFO {q}")).unwrap_or("SCHED_OTHER".into()),
                "class": class, "spin_us": o.spin_us,
                "p50_us": late.p50_us, "p99_us": late.p99_us, "max_us": late.max_us,
                "ticks_late": s.ticks_late, "steal_ms": steal, "timer_floor_p99_us": floor,
                "ratio_to_floor": floor.map(|f| late.p99_us / f),
            }));
        }
    }
    if has(Case::Hosts) {
        hosts_case(o, &mut emit)?;
    }
    if has(Case::Simulate) {
        let sc = crate::commands::load(o.sc.scenario.as_deref(), &o.sc.overrides_with(&o.gain, None))?;
        let gains = resolve_gains(&sc, ui)?;
        let inputs = TrialInputs::generate(&sc, 0);
        let (n, steps) = (sc.n(), inputs.y.len());
        let t_filter = time(o.reps.max(1), || {
            let mut f = make_filters(&sc, &gains.K, DelayCompensation::Exact);
            Ok(run_filters(&mut f, &inputs.y, sc.system.xhat_0)?)
        })?;
        // the unstructured step, timed in the same run as the reference
        let t_ref = time(o.reps.max(1), || {
            let mut f = make_filters(&sc, &gains.K, DelayCompensation::Exact);
            Ok(run_filters_reference(&mut f, &inputs.y, sc.system.xhat_0)?)
        })?;
        let t_gen = time(o.reps.max(1), || Ok(TrialInputs::generate(&sc, 0)))?;
        emit(json!({
            "case": "simulate", "n_sensors": n, "steps": steps, "runs": o.reps.max(1),
            "sensor_steps_per_second": (steps * n) as f64 / t_filter,
            "ns_per_sensor_step": t_filter / (steps * n) as f64 * 1e9,
            "reference_ns_per_sensor_step": t_ref / (steps * n) as f64 * 1e9,
            "speedup_over_reference": t_ref / t_filter,
            "generate_ns_per_step": t_gen / steps as f64 * 1e9,
            "filter_ns_per_step": t_filter / steps as f64 * 1e9,
            "ratio_to_floor": null,
        }));
    }
    Ok(())
}

/// The `hosts` case: first the floor, a Zenoh ping-pong of an estimate's size between two
/// processes over 127.0.0.1 TCP ([`crate::deploy::zenoh_floor`], emitted as case `zenoh-floor`);
/// then one lock-step `launch --hosts K` of `deploy_steps` steps, which measures in the same run
/// the in-host hop (sensor-node -> link emulator, iceoryx2) and the cross-domain hop (a remote
/// estimate's send time to its republication by the receiving bridge, per receiving domain; the
/// headline figures are the slowest domain's). `ratio_to_floor` = cross-domain p50 / floor
/// one-way p50.
#[cfg(feature = "zenoh")]
fn hosts_case(o: &CaseOptions, emit: &mut impl FnMut(serde_json::Value)) -> Result<(), CommandError> {
    use crate::deploy::multihost::{launch_hosts, HostsOptions};
    use serde_json::json;
    if o.hosts < 2 {
        return Err(CommandError::Input("case hosts: run it as bench --deployment --hosts K (K >= 2)".into()));
    }
    let bytes = std::mem::size_of::<crate::deploy::payload::Estimate>();
    let fl = crate::deploy::zenoh_floor::zenoh_floor(bytes, o.ipc_rounds)
        .map_err(|e| CommandError::Failed(e.to_string()))?;
    emit(json!({
        "case": "zenoh-floor", "payload_bytes": fl.payload_bytes, "endpoint": fl.endpoint, "rounds": fl.rounds,
        "p50_us": fl.one_way.p50_us, "p99_us": fl.one_way.p99_us, "max_us": fl.one_way.max_us,
        "round_trip_p50_us": fl.round_trip.p50_us, "ratio_to_floor": 1.0,
    }));
    let out = bench_dir("delaytrack-bench-hosts-")?;
    let ov = ScenarioArgs { steps: Some(o.deploy_steps), ..o.sc.clone() };
    let opts = launch_options(o, &ov, crate::deploy::Mode::Lockstep, 1.0, out.path().join("run"));
    let h = HostsOptions { hosts: o.hosts, placement: None, port_base: None };
    let rep = launch_hosts(&opts, &h).map_err(|e| CommandError::Failed(format!("bench --hosts {}: {e}", o.hosts)))?;
    let s = &rep.summary;
    let in_host = &s.latency_us.estimate_to_emulator;
    let cross: Vec<serde_json::Value> = rep
        .json
        .bridges
        .iter()
        .map(|b| {
            let c = &b["cross_domain_estimate_us"];
            json!({ "into": b["host"], "count": c["count"], "p50_us": c["p50_us"], "p99_us": c["p99_us"] })
        })
        .collect();
    let worst = |k: &str| cross.iter().filter_map(|c| c[k].as_f64()).fold(f64::NAN, f64::max);
    let offsets: Vec<serde_json::Value> = rep
        .json
        .bridges
        .iter()
        .filter(|b| !b["clock_offset_ns"].is_null())
        .map(|b| json!({ "host": b["host"], "offset_us": b["clock_offset_ns"].as_f64().map(|v| v / 1e3), "round_trip_us": b["clock_rtt_ns"].as_f64().map(|v| v / 1e3) }))
        .collect();
    let cross_p50 = worst("p50_us");
    emit(json!({
        "case": "hosts", "mode": "lockstep", "hosts": o.hosts, "steps": s.steps, "n_sensors": s.n_sensors,
        "steps_per_second": s.steps_per_second, "wall_s": s.wall_s,
        "cross_domain_p50_us": cross_p50, "cross_domain_p99_us": worst("p99_us"), "cross_domain": cross,
        "in_host_p50_us": in_host.p50_us, "in_host_p99_us": in_host.p99_us,
        "all_hops_p50_us": s.latency_us.all.p50_us, "all_hops_p99_us": s.latency_us.all.p99_us,
        "clock_offsets": offsets,
        "zenoh_floor_p50_us": fl.one_way.p50_us, "zenoh_floor_p99_us": fl.one_way.p99_us,
        "ratio_to_floor": cross_p50 / fl.one_way.p50_us,
    }));
    Ok(())
}

/// The `deploy` case: lock-step throughput, hop latency and CPU per step of each role, over
/// `o.reps` launches of `o.deploy_steps` steps; its ratio to the ipc floor.
///
/// CPU: every child's user + system time from wait4(2) holds its start-up (node, services, the
/// wait for every port), which a short run does not amortise; so one more launch of a fifth of
/// the steps is run and the CPU per step reported is the marginal one, (CPU of the long run -
/// CPU of the short run) / (difference of the steps), per role. `cpu_ratio_to_floor` sets the
/// whole deployment's marginal CPU per step beside `(N + 2)` wake-ups of the floor (one per
/// process and step, each with a receive and a send: the estimate ping-pong's CPU per wake-up,
/// measured in this run; `cpu_ratio_to_same_core_floor` against the same-core ping-pong's, which
/// a wake-up on a busy core, without the cross-core hand-over, costs).
fn deploy_case(
    o: &CaseOptions,
    (floor_p50_us, floor_cpu_us, floor_cpu_same_us): (Option<f64>, Option<f64>, Option<f64>),
    emit: &mut impl FnMut(serde_json::Value),
) -> Result<(), CommandError> {
    use serde_json::json;
    /// CPU seconds of one launch: supervisor, link emulator, every sensor-node summed.
    fn role_cpu(rep: &crate::deploy::launch::LaunchReport) -> ([f64; 3], usize) {
        let sum = |pred: &dyn Fn(&str) -> bool| -> (f64, usize) {
            let v: Vec<f64> = rep.children.iter().filter(|c| pred(&c.name)).filter_map(|c| c.cpu_s).collect();
            (v.iter().sum(), v.len())
        };
        let (nodes, count) = sum(&|n| n.starts_with("sensor-node"));
        ([sum(&|n| n == "supervisor").0, sum(&|n| n == "link-emulator").0, nodes], count)
    }
    let short_steps = (o.deploy_steps / 5).max(1);
    let short =
        launch_once(o, &ScenarioArgs { steps: Some(short_steps), ..o.sc.clone() }, crate::deploy::Mode::Lockstep, 1.0)?;
    let (cpu0, _) = role_cpu(&short);
    let ov = ScenarioArgs { steps: Some(o.deploy_steps), ..o.sc.clone() };
    let (mut sps, mut p50, mut p99) = (vec![], vec![], vec![]);
    let (mut with_startup, mut marginal): (Vec<[f64; 3]>, Vec<[f64; 3]>) = (vec![], vec![]);
    let (mut n, mut processes) = (0, 0);
    for _ in 0..o.reps.max(1) {
        let rep = launch_once(o, &ov, crate::deploy::Mode::Lockstep, 1.0)?;
        let s = &rep.summary;
        (n, processes) = (s.n_sensors, s.processes);
        sps.push(s.steps_per_second);
        p50.push(s.latency_us.all.p50_us);
        p99.push(s.latency_us.all.p99_us);
        let (cpu, nodes) = role_cpu(&rep);
        let per_node = |v: [f64; 3]| [v[0], v[1], v[2] / nodes.max(1) as f64];
        with_startup.push(per_node(cpu.map(|c| c / s.steps as f64 * 1e6)));
        let extra = (s.steps.saturating_sub(short_steps)).max(1) as f64;
        marginal.push(per_node([0, 1, 2].map(|r| (cpu[r] - cpu0[r]) / extra * 1e6)));
    }
    let col = |v: &[[f64; 3]], r: usize| median_of(&v.iter().map(|x| x[r]).collect::<Vec<_>>());
    let total: Vec<f64> = marginal.iter().map(|m| m[0] + m[1] + m[2] * n as f64).collect();
    let total_m = median_of(&total);
    let sps_m = median_of(&sps);
    let step_us = 1e6 / sps_m;
    emit(json!({
        "case": "deploy", "mode": "lockstep", "steps": o.deploy_steps, "runs": sps.len(),
        "n_sensors": n, "processes": processes,
        "steps_per_second": sps_m, "step_time_us": step_us,
        "steps_per_second_runs": sps,
        "hop_p50_us": median_of(&p50), "hop_p99_us": median_of(&p99),
        "cpu_us_per_step": {
            "supervisor": col(&marginal, 0), "link_emulator": col(&marginal, 1),
            "sensor_node_mean": col(&marginal, 2), "total": total_m,
            "marginal_over_steps": [short_steps, o.deploy_steps],
        },
        "cpu_us_per_step_with_startup": {
            "supervisor": col(&with_startup, 0), "link_emulator": col(&with_startup, 1),
            "sensor_node_mean": col(&with_startup, 2),
        },
        "cpu_floor_us_per_wakeup": floor_cpu_us,
        "cpu_ratio_to_floor": floor_cpu_us.map(|f| total_m / (processes as f64 * f)),
        "cpu_floor_same_core_us_per_wakeup": floor_cpu_same_us,
        "cpu_ratio_to_same_core_floor": floor_cpu_same_us.map(|f| total_m / (processes as f64 * f)),
        "ipc_floor_p50_us": floor_p50_us,
        "ratio_to_floor": floor_p50_us.map(|f| step_us / f),
    }));
    Ok(())
}

#[cfg(not(feature = "zenoh"))]
fn hosts_case(_: &CaseOptions, _: &mut impl FnMut(serde_json::Value)) -> Result<(), CommandError> {
    Err(no_zenoh())
}

/// What `bench --hosts` says in a build without the `zenoh` feature.
pub fn no_zenoh() -> CommandError {
    crate::deploy::IpcError::no_zenoh("--hosts").into()
}

fn launch_once(
    o: &CaseOptions,
    ov: &ScenarioArgs,
    mode: crate::deploy::Mode,
    period_ms: f64,
) -> Result<crate::deploy::launch::LaunchReport, CommandError> {
    let out = bench_dir("delaytrack-bench-")?;
    let opts = launch_options(o, ov, mode, period_ms, out.path().join("run"));
    crate::deploy::launch::launch(&opts)
        .map_err(|e| CommandError::Failed(format!("bench {} deployment: {e}", mode.as_str())))
}

/// A temporary folder for a bench run (removed when dropped).
fn bench_dir(prefix: &str) -> Result<tempfile::TempDir, CommandError> {
    tempfile::Builder::new()
        .prefix(prefix)
        .tempdir()
        .map_err(|e| CommandError::Failed(format!("temporary folder: {e}")))
}

/// The launch of a deployment case: quiet, not compared, into `out`.
fn launch_options(
    o: &CaseOptions,
    ov: &ScenarioArgs,
    mode: crate::deploy::Mode,
    period_ms: f64,
    out: std::path::PathBuf,
) -> crate::deploy::launch::LaunchOptions {
    let args = crate::deploy::launch::LaunchArgs {
        sc: ov.clone(),
        gain: o.gain.clone(),
        mode,
        period_ms,
        out,
        rt_priority: o.rt_priority,
        cpus: o.cpus.clone(),
        spin_us: o.spin_us,
        timeout_s: o.timeout_s,
        // a benchmark records the late ticks; it does not fail on them
        max_late_ticks: crate::deploy::launch::LateBudget::Fraction(1.0),
        ..Default::default()
    };
    crate::deploy::launch::LaunchOptions::new(args, true)
}

/// One table row of a case's JSON line.
pub fn case_row(v: &serde_json::Value) -> String {
    let f = |k: &str| v.get(k).and_then(|x| x.as_f64()).map(|x| format!("{x:.1}")).unwrap_or_else(|| "-".into());
    let r = v.get("ratio_to_floor").and_then(|x| x.as_f64()).map(|x| format!("{x:.2}")).unwrap_or_else(|| "-".into());
    match v["case"].as_str().unwrap_or("") {
        "ipc-floor" => format!(
            "ipc-floor   {:<8} {:>5} B {:<10}  one-way p50 {:>7} us  p99 {:>7} us  max {:>8} us  cpu {} us/wake-up",
            v["payload"].as_str().unwrap_or(""),
            v["payload_bytes"],
            v["placement"].as_str().unwrap_or(""),
            f("p50_us"),
            f("p99_us"),
            f("max_us"),
            f("cpu_us_per_wakeup")
        ),
        "timer-floor" => format!(
            "timer-floor P {:>4} ms {:<13}  lateness p50 {:>6} us  p99 {:>6} us  max {:>8} us  late {}/{}  steal {} ms",
            v["period_ms"],
            v["class"].as_str().unwrap_or(""),
            f("p50_us"),
            f("p99_us"),
            f("max_us"),
            v["ticks_late"],
            v["ticks"],
            f("steal_ms")
        ),
        "deploy" => format!(
            "deploy      {} steps  {:>8} steps/s  step {:>6} us  hop p50 {} / p99 {} us  cpu us/step sup {:.1} emu {:.1} node {:.1} total {:.1} = {} x (N + 2) wake-ups  ratio_to_floor {r}",
            v["steps"],
            f("steps_per_second"),
            f("step_time_us"),
            f("hop_p50_us"),
            f("hop_p99_us"),
            v["cpu_us_per_step"]["supervisor"].as_f64().unwrap_or(f64::NAN),
            v["cpu_us_per_step"]["link_emulator"].as_f64().unwrap_or(f64::NAN),
            v["cpu_us_per_step"]["sensor_node_mean"].as_f64().unwrap_or(f64::NAN),
            v["cpu_us_per_step"]["total"].as_f64().unwrap_or(f64::NAN),
            v.get("cpu_ratio_to_floor").and_then(|x| x.as_f64()).map(|x| format!("{x:.2}")).unwrap_or_else(|| "-".into()),
        ),
        "realtime" => format!(
            "realtime  P {:>4} ms {:<13}  lateness p50 {:>6} us  p99 {:>6} us  max {:>8} us  late {}/{}  steal {} ms  ratio_to_floor {r}",
            v["period_ms"],
            v["class"].as_str().unwrap_or(""),
            f("p50_us"),
            f("p99_us"),
            f("max_us"),
            v["ticks_late"],
            v["steps"],
            f("steal_ms")
        ),
        "zenoh-floor" => format!(
            "zenoh-floor {:>5} B {:<20}  one-way p50 {:>7} us  p99 {:>7} us  max {:>8} us",
            v["payload_bytes"],
            v["endpoint"].as_str().unwrap_or(""),
            f("p50_us"),
            f("p99_us"),
            f("max_us")
        ),
        "hosts" => format!(
            "hosts       {} domains, {} sensors, {} steps  {:>8} steps/s  cross-domain hop p50 {} / p99 {} us  in-host hop p50 {} / p99 {} us  zenoh floor p50 {} us  ratio_to_floor {r}",
            v["hosts"],
            v["n_sensors"],
            v["steps"],
            f("steps_per_second"),
            f("cross_domain_p50_us"),
            f("cross_domain_p99_us"),
            f("in_host_p50_us"),
            f("in_host_p99_us"),
            f("zenoh_floor_p50_us")
        ),
        "simulate" => format!(
            "simulate    {:>12} sensor-steps/s  {:>6} ns per sensor-step (reference {} ns)  generation {:>6} ns per step (filter {})",
            f("sensor_steps_per_second"),
            f("ns_per_sensor_step"),
            f("reference_ns_per_sensor_step"),
            f("generate_ns_per_step"),
            f("filter_ns_per_step")
        ),
        _ => v.to_string(),
    }
}

/// The cases `bench` runs when none is named: all but [`Case::Figures`].
pub const DEFAULT_CASES: [Case; 5] = [Case::IpcFloor, Case::TimerFloor, Case::Deploy, Case::Realtime, Case::Simulate];

impl CaseOptions {
    /// Refuses settings no case can run with (exit code 2).
    pub fn check(&self) -> Result<(), CommandError> {
        if !(self.rt_seconds.is_finite() && self.rt_seconds > 0.0) {
            return Err(CommandError::Input(format!("--rt-seconds must be a number > 0, got {}", self.rt_seconds)));
        }
        if let Some(p) = self.periods_ms.iter().find(|p| !(p.is_finite() && **p > 0.0)) {
            return Err(CommandError::Input(format!("--periods-ms: every period must be > 0, got {p}")));
        }
        if !(self.timeout_s.is_finite() && self.timeout_s > 0.0) {
            return Err(CommandError::Input(format!("--timeout-s must be a number > 0, got {}", self.timeout_s)));
        }
        if self.ipc_rounds == 0 || self.deploy_steps == 0 {
            return Err(CommandError::Input("--ipc-rounds and --deploy-steps must be > 0".into()));
        }
        if self.hosts > 0 && !cfg!(feature = "zenoh") {
            return Err(no_zenoh());
        }
        Ok(())
    }
}

/// The folder of the scenarios of `bench --scaling`: that of `scenario`, else the shipped
/// `ipc_config/`.
pub fn scaling_dir(scenario: Option<&std::path::Path>) -> std::path::PathBuf {
    scenario
        .and_then(|p| p.parent())
        .map(std::path::PathBuf::from)
        .unwrap_or_else(|| std::path::PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/ipc_config")))
}

/// `bench --case figures`: [`bench_in_process`] on `sc`; with `deployment`, also
/// [`bench_deployment`] (at most 3 repetitions) and the ratio of the two throughputs.
pub fn bench_figures(
    sc: &Scenario,
    args: &ScenarioArgs,
    gain: &GainArgs,
    reps: usize,
    deployment: bool,
    ui: Ui,
) -> Result<Vec<Figure>, CommandError> {
    let mut figs = bench_in_process(sc, reps, ui)?;
    if deployment {
        // the first figure of each list is its steps per second
        let dep = bench_deployment(args, gain, reps.min(3))?;
        let ratio = figs[0].value / dep[0].value;
        figs.extend(dep);
        figs.push(Figure {
            name: "in-process / deployment throughput".into(),
            value: ratio,
            unit: "x".into(),
            repetitions: reps.min(3),
        });
    }
    Ok(figs)
}
