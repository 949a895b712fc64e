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
            observer: None,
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
    use crate::scenario::{load_spec, SensorsSpec, Source};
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
            crate::scenario::TargetSpec::Explicit { state: [0.5 * side, 0.5 * side, 0.5 * side, 0.1, -0.1, 0.05] };
        match Scenario::resolve(spec.clone(), Source::File(dir.join("geo100.toml"))) {
            Ok(sc) => return Ok(sc),
            Err(e) => last = Some(e),
        }
    }
    Err(last.map(CommandError::from).unwrap_or_else(|| CommandError::Failed("no scaling scenario".into())))
}

/// `delaytrack bench --scaling`: design, certificate and simulation cost for each `n`.
pub fn bench_scaling(dir: &std::path::Path, sizes: &[usize], steps: u64) -> Result<Vec<ScalingRow>, CommandError> {
    use crate::scalable::StepOperator;
    let mut rows = Vec::new();
    for &n in sizes {
        let sc = scaling_scenario(dir, n, steps)?;
        let t = Instant::now();
        let d = crate::gain::local::design(&sc.W, &sc.graph, &sc.delays, &sc.Dbar, sc.T);
        let design_local_s = t.elapsed().as_secs_f64();
        let cl = ClosedLoop::new(sc.W.clone(), sc.F(), sc.Dbar.clone(), d.K.clone())?;
        let t = Instant::now();
        let op = StepOperator::delayed(&cl, &sc.delays, false);
        let kr = op.spectral_radius()?;
        let certificate_sparse_s = t.elapsed().as_secs_f64();
        let order = op.order();
        let (certificate_dense_s, certificate_difference) = if order <= 2500 {
            let t = Instant::now();
            let r = cl.rho_augmented_dense(&sc.delays)?;
            (Some(t.elapsed().as_secs_f64()), Some((r - kr.rho).abs()))
        } else {
            (None, None)
        };
        let t = Instant::now();
        let inputs = TrialInputs::generate(&sc, 0);
        let generate_step_ms = t.elapsed().as_secs_f64() * 1e3 / steps as f64;
        let t = Instant::now();
        let mut f = make_filters(&sc, &d.K, DelayCompensation::Exact);
        std::hint::black_box(run_filters(&mut f, &inputs.y, sc.xhat_0)?);
        let simulate_step_ms = t.elapsed().as_secs_f64() * 1e3 / steps as f64;
        rows.push(ScalingRow {
            scenario: sc.name.clone(),
            n_sensors: sc.n(),
            links: 2 * sc.graph.edges().len(),
            order,
            design_local_s,
            certificate_sparse_s,
            certificate_matvecs: kr.matvecs,
            certificate_dense_s,
            certificate_difference,
            rho_augmented: kr.rho,
            simulate_step_ms,
            generate_step_ms,
        });
    }
    Ok(rows)
}
