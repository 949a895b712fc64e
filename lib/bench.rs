//! `delaytrack bench`: throughput and cost figures of the in-process method, measured in one run
//! so that ratios are meaningful on a shared, noisy machine. Each figure is the median of
//! several repetitions.
#![allow(non_snake_case)]

use std::time::Instant;

use serde::Serialize;

use crate::analysis::ClosedLoop;
use crate::commands::{resolve_gains, CommandError, Ui};
use crate::filter::DelayCompensation;
use crate::linalg::spectral_radius;
use crate::network::Delays;
use crate::scenario::Scenario;
use crate::simulation::{make_filters, run_filters, TrialInputs};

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
        Ok(run_filters(&mut f, &inputs.y, sc.xhat_0)?)
    })?;
    figs.push(fig("filter steps per second (all sensors, in process)", steps as f64 / t_filter, "steps/s"));
    figs.push(fig("time per sensor filter step", t_filter / (steps * n) as f64 * 1e9, "ns"));
    let t_gen = time(reps, || Ok(TrialInputs::generate(sc, 0)))?;
    figs.push(fig("truth and measurement generation per step", t_gen / steps as f64 * 1e9, "ns"));
    let cl = ClosedLoop::new(sc.W.clone(), sc.F(), sc.Dbar.clone(), gains.K.clone())?;
    let t_min = time(reps, || Ok(cl.rho_augmented(&sc.delays)?))?;
    let t_full =
        time(reps, || Ok(spectral_radius(&cl.augmented(&sc.delays)).map_err(crate::analysis::AnalysisError::from)?))?;
    figs.push(fig(
        &format!("rho augmented, minimal realisation (order {})", cl.augmented_minimal(&sc.delays).nrows()),
        t_min * 1e3,
        "ms",
    ));
    figs.push(fig(
        &format!("rho augmented, paper's eq. 16 form (order {})", cl.augmented(&sc.delays).nrows()),
        t_full * 1e3,
        "ms",
    ));
    figs.push(fig("speed-up of the minimal realisation", t_full / t_min, "x"));
    let worst = Delays::constant(&sc.graph, sc.delays.taubar(), sc.delays.taubar())
        .map_err(crate::scenario::ScenarioError::from)?;
    let t_dense = time(reps, || Ok(cl.rho_augmented(&worst)?))?;
    let t_nyq = time(reps, || Ok(cl.uniform_delay_unstable_roots(sc.delays.taubar())?))?;
    figs.push(fig(
        &format!("stability at uniform delay {} by dense eigenvalues", sc.delays.taubar()),
        t_dense * 1e3,
        "ms",
    ));
    figs.push(fig(
        &format!("stability at uniform delay {} by the argument principle", sc.delays.taubar()),
        t_nyq * 1e3,
        "ms",
    ));
    let t_nyq100 = time(reps, || Ok(cl.uniform_delay_unstable_roots(100)?))?;
    figs.push(fig("stability at uniform delay 100 by the argument principle", t_nyq100 * 1e3, "ms"));
    Ok(figs)
}

/// Runs the lock-step deployment `reps` times (one process per sensor, emulator, supervisor)
/// and reports the median throughput and hop latencies.
pub fn bench_deployment(
    scenario: Option<&std::path::Path>,
    overrides: &crate::scenario::Overrides,
    reps: usize,
) -> Result<Vec<Figure>, CommandError> {
    use crate::ipc::launch::{launch, LaunchOptions};
    use crate::ipc::Mode;
    let reps = reps.max(1);
    let base = std::env::temp_dir().join(format!("delaytrack-bench-{}", std::process::id()));
    let (mut sps, mut p50, mut p99) = (Vec::new(), Vec::new(), Vec::new());
    for r in 0..reps {
        let out = base.join(format!("run{r}"));
        let opts = LaunchOptions {
            scenario: scenario.map(|p| p.to_path_buf()),
            overrides: overrides.clone(),
            gains: None,
            iox_config: None,
            mode: Mode::Lockstep,
            period_ms: 1.0,
            out: out.clone(),
            timeout_s: 10.0,
            run_timeout_s: None,
            bin_dir: None,
            verify: false,
            quiet: true,
        };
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
