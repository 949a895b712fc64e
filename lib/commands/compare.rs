//! `delaytrack compare`: every method on the same trials (same truth and measurements) with
//! its certificate, prediction and message cost, against the centralized Kalman filter and the
//! information limit of the delays.

use std::path::Path;
use std::time::Instant;

use serde::Serialize;

use super::{resolve_gains, CommandError, Ui};
use crate::io::output::{self, OutputError};
use crate::math::filter::DelayCompensation;
use crate::math::gain::optimal;
use crate::run::gains::{joint_weights, matrix_weight_gains, optimal_gains, FamilyAb, MATRIX_ITERATIONS};
use crate::run::scenario::{GainMethod, Scenario};
use crate::run::simulation::ci95;
use crate::run::simulation::{self, steady_state_start, tail_mean};

/// One method of `delaytrack compare`.
#[derive(Debug, Clone, Serialize)]
pub struct CompareMethod {
    pub method: String,
    /// Mean over the trials of the per-step MSE, averaged over the last half of the steps.
    pub steady_state_mse: f64,
    pub steady_state_mse_ci95: f64,
    pub ratio_to_centralized_kf: f64,
    /// `steady_state_mse / info_limit` (the information limit of the network's delays).
    pub ratio_to_info_limit: Option<f64>,
    /// Messages (one estimate, or one origin's measurement packet, over one link) and scalars
    /// sent per step, for the methods that run on the network.
    pub messages_per_step: Option<usize>,
    pub scalars_per_step: Option<usize>,
    /// Seconds of the method's offline design (its gains or weights); `null` for the methods
    /// with none (the Kalman baselines); the peers, which have no optimisation and compute
    /// their covariances online: the seconds of their set-up (weights, `N_i`, `eps`, the
    /// model's powers, every node at step 0).
    pub design_seconds: Option<f64>,
    /// Exact predicted steady-state MSE where a prediction exists (Riccati for the KF, the
    /// augmented error recursion for the exact-compensation consensus filters).
    pub predicted_mse: Option<f64>,
    /// Augmented spectral radius for the scenario's delays (consensus filters with a fixed gain).
    pub rho_augmented: Option<f64>,
    /// Certified stable (augmented radius < 1, or detectability for the Kalman baselines);
    /// `null` where no certificate applies (time-varying linearisation).
    pub stable: Option<bool>,
    pub note: String,
    /// Why the method was not run (its row's figures are then `null`, never a made-up number;
    /// `note` starts `skipped: `); absent for the methods that ran ([`skipped_methods`]).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub skipped: Option<String>,
}

/// `compare.json`.
#[derive(Debug, Clone, Serialize)]
pub struct CompareReport {
    /// The link-model sweep of the same scenario ([`crate::commands::links::links`]).
    pub links: Option<crate::commands::links::LinksReport>,
    pub scenario: String,
    pub steps: u64,
    pub trials: u64,
    pub taubar: usize,
    pub max_delay: usize,
    pub gains_method: String,
    /// Range-difference noise of the nonlinear TDOA baselines (`sigma_r / dbar`).
    pub nonlinear_sigma_d: f64,
    /// The information limit: the steady-state MSE of the best estimator at each sensor from the
    /// data the delayed network can have delivered ([`crate::math::info_limit`]), averaged over sensors
    /// and states; `null` for the `range` noise model.
    pub info_limit: Option<f64>,
    pub info_limit_per_sensor: Option<Vec<f64>>,
    /// The delay-aware weights of `consensus_optimal_weights` (`w[i][j]`, rows sum to 1) and the
    /// rule that stopped their optimiser.
    pub optimal_weights: Option<Vec<Vec<f64>>>,
    pub optimal_weights_stop: Option<String>,
    /// Design time of the delay-aware optimal gain [s].
    pub optimal_design_seconds: Option<f64>,
    /// The rule that stopped the optimal gain's optimiser (`gradient`, `relative-decrease`,
    /// `line-search`, `iteration-cap`).
    pub optimal_stopped_by: Option<String>,
    pub methods: Vec<CompareMethod>,
    /// Consensus rounds `L` per step of the iterating peers (`icf`, `hcmci`; `--peer-rounds`).
    pub peer_rounds: usize,
    /// `--quick`: how the designs were bounded (absent without `--quick`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub quick: Option<String>,
    /// `--skip-designs`: what was left out ([`SKIPPED_DESIGNS`]; absent without it).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub skipped_designs: Option<String>,
    pub elapsed_s: f64,
}

/// A method of `compare`, in the order of `compare.json` and the columns of `compare_mse.csv`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Method {
    /// All measurements, no delay (the floor).
    CentralizedKf,
    /// Raw measurements relayed hop by hop (only with the information limit, `tdoa` noise).
    Flooding,
    /// The scenario's gains, exact compensation `F^(tau+1)`.
    ScenarioGains,
    /// The same gains with naive `F`.
    ScenarioGainsNaive,
    /// The delay-aware optimal gain (absent when the scenario's gains are `optimal`).
    Optimal,
    /// Delay-aware weights and gains designed jointly (when their optimiser succeeded).
    OptimalWeights,
    /// Matrix weights `W_ij` (6 x 6 per link) and gains designed jointly from `OptimalWeights`
    /// (when that design and theirs succeeded, and the iteration cap is not 0).
    MatrixWeights,
    LocalKf,
    NonlinearEkf,
    NonlinearConsensus,
    /// The peers of the literature with the project's delays ([`crate::math::baselines::peers`];
    /// `tdoa` noise only): the Kalman-consensus filter,
    Kcf,
    /// the information-weighted consensus filter,
    Icf,
    /// hybrid consensus on measurements and information.
    Hcmci,
}

impl Method {
    /// The method's name in `compare.json` and `compare_mse.csv`; `own` is the scenario's gain
    /// method (`consensus_{own}`, `-` written `_`).
    pub fn name(self, own: &str) -> String {
        let own = own.replace('-', "_");
        match self {
            Method::CentralizedKf => "centralized_kf".into(),
            Method::Flooding => "flooding".into(),
            Method::ScenarioGains => format!("consensus_{own}"),
            Method::ScenarioGainsNaive => format!("consensus_{own}_naive"),
            Method::Optimal => "consensus_optimal".into(),
            Method::OptimalWeights => "consensus_optimal_weights".into(),
            Method::MatrixWeights => "consensus_matrix_weights".into(),
            Method::LocalKf => "local_kf".into(),
            Method::NonlinearEkf => "nonlinear_ekf".into(),
            Method::NonlinearConsensus => "nonlinear_consensus".into(),
            Method::Kcf => "kcf".into(),
            Method::Icf => "icf".into(),
            Method::Hcmci => "hcmci".into(),
        }
    }

    /// The peer of the literature the method is, if it is one.
    fn peer(self) -> Option<crate::math::baselines::peers::PeerKind> {
        use crate::math::baselines::peers::PeerKind;
        match self {
            Method::Kcf => Some(PeerKind::Kcf),
            Method::Icf => Some(PeerKind::Icf),
            Method::Hcmci => Some(PeerKind::Hcmci),
            _ => None,
        }
    }

    /// Whether the method sends estimates (or packets) over the network's links.
    fn on_network(self) -> bool {
        !matches!(self, Method::CentralizedKf | Method::LocalKf | Method::NonlinearEkf)
    }
}

struct Acc {
    method: Method,
    name: String,
    sum: Vec<f64>,
    per_trial: Vec<f64>,
    /// Wall seconds of the method's runs over the trials (summed over the threads).
    seconds: f64,
}

impl Acc {
    fn new(method: Method, name: String, steps: u64) -> Self {
        Acc { method, name, sum: vec![0.0; steps as usize + 1], per_trial: Vec::new(), seconds: 0.0 }
    }
    fn add(&mut self, mse: &[f64], ss: usize) {
        for (a, v) in self.sum.iter_mut().zip(mse) {
            *a += v;
        }
        self.per_trial.push(tail_mean(mse, ss));
    }
}

/// `delaytrack compare`: every method on the same trials (same truth and measurements; the
/// nonlinear TDOA baselines measure the same truth with their own noise stream). Writes
/// `compare.json` and `compare_mse.csv` (`step,METHOD1,...`) into `out`. The matrix weights
/// get [`MATRIX_ITERATIONS`] iterations ([`compare_with`]).
pub fn compare(sc: &Scenario, out: &Path, ui: Ui) -> Result<CompareReport, CommandError> {
    compare_with(sc, out, ui, MATRIX_ITERATIONS)
}

/// The iteration cap of the joint weight design with `--quick` (600 without).
pub const QUICK_JOINT_ITERATIONS: usize = 40;
/// What `--skip-designs` leaves out (`compare.json`: `skipped_designs`, and the table).
pub const SKIPPED_DESIGNS: &str = "no delay-aware design: consensus_optimal, consensus_optimal_weights and consensus_matrix_weights left out; nonlinear_consensus runs the tuned family at a = b = 0.3 unless the scenario's gains are tuned (no search)";

/// The nonlinear consensus's tuned-family `(a, b)` when no search picks it: with
/// `--skip-designs` (the search predicts 36 gains, minutes on geo100) and when the search finds
/// no certified member.
pub const SKIP_DESIGNS_AB: (f64, f64) = (0.3, 0.3);

/// The matrix-weight design's iteration cap with `--quick`: left out.
pub const QUICK_MATRIX_ITERATIONS: usize = 0;

/// How `compare` designs its methods.
#[derive(Debug, Clone, Copy)]
pub struct CompareOptions {
    /// Iteration cap of the matrix-weight design (0: no `consensus_matrix_weights`).
    pub matrix_iterations: usize,
    /// `--quick`: the joint weight design capped at [`QUICK_JOINT_ITERATIONS`] (the caller
    /// also sets `matrix_iterations` to [`QUICK_MATRIX_ITERATIONS`]); the report says so.
    pub quick: bool,
    /// Consensus rounds `L >= 1` per step of `icf` and `hcmci` (one message per link and round).
    pub peer_rounds: usize,
    /// `--skip-designs`: no delay-aware design (no `consensus_optimal`,
    /// `consensus_optimal_weights` or `consensus_matrix_weights`): the scenario's gains, the
    /// baselines and the peers only, so that a network of hundreds of sensors compares in
    /// minutes; the report says so ([`CompareReport::skipped_designs`]).
    pub skip_designs: bool,
}

/// [`compare`] with at most `matrix_iterations` iterations of the matrix-weight design (0: no
/// `consensus_matrix_weights`).
pub fn compare_with(
    sc: &Scenario,
    out: &Path,
    ui: Ui,
    matrix_iterations: usize,
) -> Result<CompareReport, CommandError> {
    compare_opts(
        sc,
        out,
        ui,
        &CompareOptions {
            matrix_iterations,
            quick: false,
            peer_rounds: crate::math::baselines::peers::kind::DEFAULT_ROUNDS,
            skip_designs: false,
        },
    )
}

/// The designs of `compare`: the scenario's gains, the delay-aware optimal gain, the joint
/// weights and the matrix weights (when they succeed).
struct Designs {
    gains: crate::math::gain::ResolvedGains,
    /// Seconds of the scenario's gains (`None` when they are the optimal gain, timed there).
    gains_seconds: Option<f64>,
    /// The delay-aware optimal gain and its facts (`None` with `--skip-designs`, unless it is
    /// the scenario's own gain).
    opt: Option<(Vec<nalgebra::Matrix6<f64>>, crate::run::gains::OptimalInfo)>,
    joint: Option<crate::math::gain::weights::JointDesign>,
    /// The scenario with the joint scalar weights.
    sc_w: Option<Scenario>,
    /// The scenario the matrix-weight filters run from, their gains and the design's facts.
    matrix: Option<(Scenario, Vec<nalgebra::Matrix6<f64>>, crate::run::gains::MatrixWeightInfo)>,
    /// The tuned family's `(a, b)` of the nonlinear consensus.
    ab: (f64, f64),
    /// The designs not run and why (the `range` noise model: [`RANGE_NO_DESIGN`]).
    skipped: Vec<(Method, String)>,
}

/// Runs `design` as design `k` of `of` named `name`: a line before and after without a
/// terminal (its time), the spinners inside on one.
fn timed<T>(ui: Ui, (k, of): (usize, usize), name: &str, design: impl FnOnce() -> T) -> T {
    ui.note(&format!("compare: design {k}/{of}: {name} ..."));
    let t = Instant::now();
    let r = design();
    ui.note(&format!("compare: design {k}/{of}: {name} done in {:.1} s", t.elapsed().as_secs_f64()));
    r
}

/// The designs of `compare` ([`Designs`]), each announced by name ([`timed`]).
fn design_all(sc: &Scenario, ui: Ui, o: &CompareOptions) -> Result<Designs, CommandError> {
    let is_optimal = matches!(sc.gains.method, GainMethod::Optimal);
    // the delay-aware designs predict the MSE: not with the `range` noise model (rows say so)
    let range = sc.system.noise_model != crate::math::measurement::NoiseModel::Tdoa;
    let skip = o.skip_designs || range;
    let mut skipped = Vec::new();
    if range && !o.skip_designs && !is_optimal {
        skipped.extend([Method::Optimal, Method::OptimalWeights].map(|m| (m, RANGE_NO_DESIGN.to_string())));
        if o.matrix_iterations > 0 {
            skipped.push((Method::MatrixWeights, RANGE_NO_DESIGN.to_string()));
        }
    }
    // design k of `of`: the scenario's gains first unless they are the optimal gain
    let first = usize::from(!is_optimal);
    let of = match skip {
        true => 1,
        false => 2 + first + usize::from(o.matrix_iterations > 0),
    };
    // the delay-aware optimal gain: the scenario's own when its method is `optimal`
    let design_optimal = || optimal_gains(sc, ui, std::slice::from_ref(&sc.system.delays), GainMethod::Optimal);
    let t_gains = Instant::now();
    let gains = match is_optimal {
        true => None,
        false => Some(timed(ui, (first, of), &format!("the scenario's gains ({})", sc.gains.method.as_str()), || {
            resolve_gains(sc, ui)
        })?),
    };
    let gains_seconds = gains.as_ref().map(|_| t_gains.elapsed().as_secs_f64());
    // with --skip-designs only the scenario's own gains (which may be the optimal gain)
    let (gains, opt) = match gains {
        Some(g) if skip => (g, None),
        gains => {
            let (g, opt_info) = timed(ui, ((1 + first).min(of), of), "delay-aware optimal gain", design_optimal)?;
            let opt = Some((g.K.clone(), opt_info));
            (gains.unwrap_or(g), opt)
        }
    };
    // delay-aware weights jointly with the gains, from the optimal gain and Metropolis weights
    let cap = o.quick.then_some(QUICK_JOINT_ITERATIONS);
    let joint = match &opt {
        Some((opt_K, _)) if !skip => {
            timed(ui, (2 + first, of), "joint weights and gains", || joint_weights(sc, ui, opt_K, cap))
        }
        _ => None,
    };
    let sc_w = joint.as_ref().map(|j| {
        let mut s = sc.clone();
        s.system.W = j.W.clone();
        s
    });
    // matrix weights jointly with the gains, from the joint scalar optimum; the filters run
    // them from the scenario with the joint scalar weights (the predictor's link order)
    let matrix = match (&joint, &sc_w) {
        (Some(j), Some(scw)) if o.matrix_iterations > 0 => {
            match timed(ui, (3 + first, of), "matrix weights and gains", || {
                matrix_weight_gains(scw, ui, j, o.matrix_iterations)
            }) {
                Ok((g, info)) => Some((scw.with_weights_of(&g).into_owned(), g.K, info)),
                Err(e) => {
                    tracing::warn!("{e}: no consensus_matrix_weights");
                    None
                }
            }
        }
        _ => None,
    };
    // the nonlinear consensus's tuned-family gain: the scenario's own family member, else the
    // certified member of lowest predicted MSE on the optimal design's grid (36 predictions: the
    // bulk of `--skip-designs` on geo100, so that option takes the grid's fallback instead)
    let ab = match FamilyAb::of(&gains.record) {
        Some(ab) => ab,
        None if skip => SKIP_DESIGNS_AB,
        None => optimal::design(
            &sc.system,
            std::slice::from_ref(&sc.system.delays),
            None,
            optimal::OptimalOptions { max_iterations: 0, ..Default::default() },
            |_, _| {},
        )
        .ok()
        .and_then(|d| d.start_ab)
        .unwrap_or(SKIP_DESIGNS_AB),
    };
    Ok(Designs { gains, gains_seconds, opt, joint, sc_w, matrix, ab, skipped })
}

/// Sensors above which `compare` skips `flooding` (its row says so): every sensor runs a
/// delayed-measurement KF over every relayed measurement, `L_i + 1` Kalman steps each fusing up
/// to `N` sensors, so `O(N^2 L)` a step (`L` the largest lag, about 60 on geo100 and far more on
/// geo1000), and the relay sends `O(N |E|)` packets a step (77 100 on geo100).
pub const FLOODING_MAX_SENSORS: usize = 200;

/// Sensors above which `compare` gives no predicted MSE of the consensus filters (their notes
/// say so): the factored impulse response
/// ([`crate::math::prediction::MsePredictor::predict_factored`]) costs about `N^2` times its
/// horizon, many minutes at 1000 sensors (the limit `bench` uses too).
pub const PREDICTION_MAX_SENSORS: usize = 300;

/// Measurement rows above which `compare` skips the centralized KF of the `range` noise model
/// (its row says so): that `R` is not diagonal, so the update factors an `m x m` matrix each
/// step (`O(m^3)`; the `tdoa` model's takes the information form instead,
/// [`crate::math::baselines::DENSE_UPDATE_MAX_ROWS`]).
pub const RANGE_KF_MAX_ROWS: usize = 1000;

/// Why the delay-aware designs are not run with the `range` noise model (their rows say so).
pub const RANGE_NO_DESIGN: &str = "the delay-aware design minimises the predicted MSE, which needs the tdoa noise model (state-independent noise); the scenario's noise.model = \"range\"";

/// The methods `compare` runs, in the order of [`Method`], and those it skips with the reason
/// (`limit_err`: why there is no information limit, if there is none).
fn method_list(
    sc: &Scenario,
    d: &Designs,
    limit_err: Option<&crate::math::info_limit::InfoLimitError>,
    is_optimal: bool,
) -> (Vec<Method>, Vec<(Method, String)>) {
    let tdoa = sc.system.noise_model == crate::math::measurement::NoiseModel::Tdoa;
    let (mut run, mut skip) = (Vec::new(), d.skipped.clone());
    let rows: usize = sc.system.H.iter().map(|H| H.nrows()).sum();
    match tdoa || rows <= RANGE_KF_MAX_ROWS {
        true => run.push(Method::CentralizedKf),
        false => skip.push((Method::CentralizedKf, format!("range noise: the update factors the m x m correlated R each step, m = {rows} > {RANGE_KF_MAX_ROWS} rows"))),
    }
    match limit_err {
        Some(e) => skip.push((Method::Flooding, format!("flooding needs the information limit's lags and R = sigma_r^2 I: {e}"))),
        None if sc.n() > FLOODING_MAX_SENSORS => skip.push((Method::Flooding, format!("a delayed-measurement KF at every sensor over every relayed measurement is O(N^2 L) a step: N = {} > {FLOODING_MAX_SENSORS} sensors", sc.n()))),
        None => run.push(Method::Flooding),
    }
    run.extend([Method::ScenarioGains, Method::ScenarioGainsNaive]);
    if !is_optimal && d.opt.is_some() {
        run.push(Method::Optimal);
    }
    if d.joint.is_some() {
        run.push(Method::OptimalWeights);
    }
    if d.matrix.is_some() {
        run.push(Method::MatrixWeights);
    }
    run.extend([Method::LocalKf, Method::NonlinearEkf, Method::NonlinearConsensus]);
    for m in [Method::Kcf, Method::Icf, Method::Hcmci] {
        match tdoa {
            true => run.push(m),
            false => skip.push((m, "the peers are linear-TDOA filters (R = sigma_r^2 I, state independent); the scenario's noise.model = \"range\"".into())),
        }
    }
    (run, skip)
}

/// Runs `f` announced as a phase of `compare` (a line before and after, with its seconds).
fn phase<T>(ui: Ui, name: &str, f: impl FnOnce() -> T) -> T {
    ui.note(&format!("compare: {name} ..."));
    let t = Instant::now();
    let r = f();
    ui.note(&format!("compare: {name} done in {:.1} s", t.elapsed().as_secs_f64()));
    r
}

/// [`compare`] with the designs bounded by `o` ([`CompareOptions`]).
pub fn compare_opts(sc: &Scenario, out: &Path, ui: Ui, o: &CompareOptions) -> Result<CompareReport, CommandError> {
    use crate::math::baselines::{centralized_kf::CentralizedKf, nonlinear_tdoa};
    let t0 = Instant::now();
    if o.peer_rounds == 0 {
        return Err(CommandError::Input(
            "--peer-rounds: the peers need at least 1 consensus round a step, got 0".into(),
        ));
    }
    std::fs::create_dir_all(out).map_err(|e| OutputError::io(out, e))?;
    let is_optimal = matches!(sc.gains.method, GainMethod::Optimal);
    let d = design_all(sc, ui, o)?;
    let Designs { gains, opt, joint, .. } = &d;
    let sigma_d = nonlinear_tdoa::comparable_sigma(&sc.system);
    let kf = CentralizedKf::new(&sc.system);
    let limit =
        phase(ui, "the information limit", || crate::math::info_limit::info_limit(&sc.system, &sc.system.delays));
    let (list, skipped) = method_list(sc, &d, limit.as_ref().err(), is_optimal);
    let limit = limit.ok();

    let mut acc: Vec<Acc> = list.iter().map(|&m| Acc::new(m, m.name(&gains.record.method), sc.steps)).collect();
    run_trials(sc, ui, &d, &kf, sigma_d, o.peer_rounds, &mut acc)?;
    let times: Vec<String> = acc.iter().map(|a| format!("{} {:.1}", a.name, a.seconds)).collect();
    ui.note(&format!("compare: seconds of each method over the trials: {}", times.join(", ")));
    let mut methods = phase(ui, "the certificates and predictions", || {
        method_rows(sc, &d, (&acc, &skipped), limit.as_ref(), &kf, sigma_d, o.peer_rounds)
    })?;
    let base = methods[0].steady_state_mse;
    for m in &mut methods {
        m.ratio_to_centralized_kf = m.steady_state_mse / base;
    }
    // compare_mse.csv
    let header = format!("step,{}", acc.iter().map(|a| a.name.as_str()).collect::<Vec<_>>().join(","));
    let mut w = output::CsvWriter::create(&out.join("compare_mse.csv"), &header)?;
    for k in 0..=sc.steps as usize {
        let row: Vec<f64> = acc.iter().map(|a| a.sum[k]).collect();
        w.row(&[k as u64], &row)?;
    }
    w.finish()?;
    let report = CompareReport {
        scenario: sc.name.clone(),
        steps: sc.steps,
        trials: sc.trials,
        taubar: sc.system.delays.taubar(),
        max_delay: sc.system.delays.max_delay(),
        gains_method: gains.record.method.clone(),
        nonlinear_sigma_d: sigma_d,
        info_limit: limit.as_ref().map(|l| l.mse),
        info_limit_per_sensor: limit.as_ref().map(|l| l.per_sensor.clone()),
        optimal_weights: joint
            .as_ref()
            .map(|j| (0..sc.n()).map(|i| (0..sc.n()).map(|c| j.W[(i, c)]).collect::<Vec<f64>>()).collect::<Vec<_>>()),
        optimal_weights_stop: joint.as_ref().map(|j| j.stop.as_str().to_string()),
        optimal_design_seconds: opt.as_ref().map(|(_, i)| i.design_seconds),
        optimal_stopped_by: opt.as_ref().map(|(_, i)| i.stopped_by.clone()),
        methods,
        peer_rounds: o.peer_rounds,
        // link models on the same trials: MSE against the drop probability and the delay
        // variation, for hold and on-arrival (links.json, links.csv and two figures in `out`)
        // (the scenario's gains resolved once: on geo1000 their design takes half a minute; the
        // optimal gain is resolved again, as before)
        links: Some(phase(ui, "the link models (links.json)", || {
            use crate::commands::links::{links, links_with, DROPS};
            match is_optimal {
                true => links(sc, &DROPS, out, ui),
                false => links_with(sc, gains, &DROPS, out, ui),
            }
        })?),
        quick: o.quick.then(|| {
            let full = crate::math::gain::weights::JointOptions::default().max_iterations;
            format!("the joint weight design capped at {QUICK_JOINT_ITERATIONS} iterations ({full} without --quick), no matrix-weight design")
        }),
        skipped_designs: o.skip_designs.then(|| SKIPPED_DESIGNS.to_string()),
        elapsed_s: t0.elapsed().as_secs_f64(),
    };
    output::write_json(&out.join("compare.json"), &report)?;
    Ok(report)
}

/// The trials of `compare`: every method of `acc` on each trial, the per-step MSE summed in
/// `acc` and divided by the trials.
fn run_trials(
    sc: &Scenario,
    ui: Ui,
    d: &Designs,
    kf: &crate::math::baselines::centralized_kf::CentralizedKf,
    sigma_d: f64,
    peer_rounds: usize,
    acc: &mut [Acc],
) -> Result<(), CommandError> {
    use crate::math::baselines::peers::{PeerInputs, PeerNet, PeerRun, Timing};
    use crate::math::baselines::{flooding, local, mse_single, nonlinear_tdoa};
    let Designs { gains, opt, joint, sc_w, matrix, ab, .. } = d;
    let ss = steady_state_start(sc.steps);
    let pb = ui.bar(sc.trials, "compare: trials");
    // trials run in parallel (rayon), a chunk at a time so memory stays bounded; each trial's
    // seeds depend on its number only and the sums below go in trial order, so the files are
    // the same bytes as a sequential run. One trial gives the MSE series of every method.
    let order: Vec<Method> = acc.iter().map(|a| a.method).collect();
    let net = PeerNet::of(&sc.system, Timing::Delayed);
    let run_one = |trial: u64| -> Result<Vec<(Vec<f64>, f64)>, CommandError> {
        let inputs = simulation::TrialInputs::generate(sc, trial);
        let pin = order
            .iter()
            .any(|m| matches!(m, Method::Kcf | Method::Icf | Method::Hcmci))
            .then(|| PeerInputs::new(&sc.system, &net, &inputs.y));
        let peer = |xh: Vec<Vec<nalgebra::Vector6<f64>>>| simulation::mse_per_step(&inputs.truth, &xh);
        let yn = nonlinear_tdoa::measure(&sc.system, sc.seed, &inputs.truth, trial, sigma_d);
        let consensus = |sc: &Scenario, K: &[nalgebra::Matrix6<f64>], comp| -> Result<Vec<f64>, CommandError> {
            let mut f = simulation::make_filters(sc, K, comp);
            let xh = simulation::run_trial_filters(sc, trial, &mut f, &inputs.y)?.0;
            Ok(simulation::mse_per_step(&inputs.truth, &xh))
        };
        order
            .iter()
            .map(|method| {
                let t = Instant::now();
                Ok((
                    match method {
                        Method::CentralizedKf => mse_single(&inputs.truth, &kf.run(&inputs.y)?),
                        Method::Flooding => {
                            simulation::mse_per_step(&inputs.truth, &flooding::run_flooding(&sc.system, &inputs.y)?)
                        }
                        Method::ScenarioGains => {
                            consensus(&sc.with_weights_of(gains), &gains.K, DelayCompensation::Exact)?
                        }
                        Method::ScenarioGainsNaive => {
                            consensus(&sc.with_weights_of(gains), &gains.K, DelayCompensation::Naive)?
                        }
                        Method::Optimal => match opt {
                            Some((opt_K, _)) => consensus(sc, opt_K, DelayCompensation::Exact)?,
                            None => unreachable!("listed only with the optimal design"),
                        },
                        Method::OptimalWeights => match (&joint, &sc_w) {
                            (Some(j), Some(scw)) => consensus(scw, &j.K, DelayCompensation::Exact)?,
                            _ => unreachable!("listed only with the joint design"),
                        },
                        Method::MatrixWeights => match &matrix {
                            Some((scm, K, _)) => consensus(scm, K, DelayCompensation::Exact)?,
                            None => unreachable!("listed only with the matrix design"),
                        },
                        Method::LocalKf => {
                            simulation::mse_per_step(&inputs.truth, &local::run_local(&sc.system, &inputs.y)?)
                        }
                        Method::NonlinearEkf => {
                            mse_single(&inputs.truth, &nonlinear_tdoa::ekf(&sc.system, &yn, sigma_d)?)
                        }
                        Method::NonlinearConsensus => {
                            match nonlinear_tdoa::run_consensus(&sc.system, &yn, ab.0, ab.1) {
                                Ok(xn) => simulation::mse_per_step(&inputs.truth, &xn),
                                Err(_) => vec![f64::INFINITY; sc.steps as usize + 1],
                            }
                        }
                        Method::Kcf | Method::Icf | Method::Hcmci => {
                            let run = PeerRun::new(method.peer().expect("a peer"), peer_rounds);
                            peer(run.run(&net, pin.as_ref().expect("peers listed"))?)
                        }
                    },
                    t.elapsed().as_secs_f64(),
                ))
            })
            .collect()
    };
    let chunk = (2 * rayon::current_num_threads()).max(1) as u64;
    for c0 in (0..sc.trials).step_by(chunk as usize) {
        use rayon::prelude::*;
        let done = (c0..(c0 + chunk).min(sc.trials)).into_par_iter().map(run_one).collect::<Result<Vec<_>, _>>()?;
        for mse in done {
            for (a, (m, secs)) in acc.iter_mut().zip(&mse) {
                a.add(m, ss);
                a.seconds += secs;
            }
            pb.inc(1);
        }
    }
    pb.finish_and_clear();
    for a in acc.iter_mut() {
        for v in &mut a.sum {
            *v /= sc.trials as f64;
        }
    }
    Ok(())
}

/// The rows of `compare.json` (`ratio_to_centralized_kf` left NaN): each method's MSE with its
/// certificate, prediction, message cost and note.
fn method_rows(
    sc: &Scenario,
    d: &Designs,
    (acc, skipped): (&[Acc], &[(Method, String)]),
    limit: Option<&crate::math::info_limit::InfoLimit>,
    kf: &crate::math::baselines::centralized_kf::CentralizedKf,
    sigma_d: f64,
    peer_rounds: usize,
) -> Result<Vec<CompareMethod>, CommandError> {
    let cx = RowContext::new(sc, d, limit, kf, sigma_d, peer_rounds)?;
    let ss = steady_state_start(sc.steps);
    let mut rows: Vec<(Method, CompareMethod)> = acc
        .iter()
        .map(|a| {
            let (predicted_mse, rho_augmented, stable, note) = cx.facts(a.method);
            let (messages_per_step, scalars_per_step) = cx.messages(a.method);
            let mse = tail_mean(&a.sum, ss);
            let row = CompareMethod {
                method: a.name.clone(),
                steady_state_mse: mse,
                steady_state_mse_ci95: ci95(&a.per_trial),
                ratio_to_centralized_kf: f64::NAN,
                ratio_to_info_limit: limit.as_ref().map(|l| mse / l.mse),
                messages_per_step,
                scalars_per_step,
                design_seconds: design_seconds(a.method, d)
                    .or_else(|| a.method.peer().map(|k| peer_setup_seconds(sc, k))),
                predicted_mse,
                rho_augmented,
                stable,
                note,
                skipped: None,
            };
            (a.method, row)
        })
        .collect();
    let own = &d.gains.record.method;
    rows.extend(skipped.iter().map(|(m, why)| (*m, skipped_row(*m, own, why, cx.messages(*m)))));
    // the order of `Method` (a stable sort: the methods that ran are in that order already)
    rows.sort_by_key(|(m, _)| *m);
    Ok(rows.into_iter().map(|(_, r)| r).collect())
}

/// The row of a method that was not run: its name, message cost (a property of its protocol)
/// and why; no figure from trials, prediction or certificate (`null` in `compare.json`).
fn skipped_row(
    m: Method,
    own: &str,
    why: &str,
    (messages_per_step, scalars_per_step): (Option<usize>, Option<usize>),
) -> CompareMethod {
    CompareMethod {
        method: m.name(own),
        steady_state_mse: f64::NAN,
        steady_state_mse_ci95: f64::NAN,
        ratio_to_centralized_kf: f64::NAN,
        ratio_to_info_limit: None,
        messages_per_step,
        scalars_per_step,
        design_seconds: None,
        predicted_mse: None,
        rho_augmented: None,
        stable: None,
        note: format!("skipped: {why}"),
        skipped: Some(why.to_string()),
    }
}

/// What the rows of `compare.json` share: the certificates and predictions of the designs, the
/// message costs of the protocols.
struct RowContext<'a> {
    d: &'a Designs,
    limit_mse: Option<f64>,
    sigma_d: f64,
    peer_rounds: usize,
    /// The scenario gains: predicted MSE, radius, certified.
    own: (Option<f64>, Option<f64>, bool),
    naive_rho: Option<f64>,
    /// The optimal gain: predicted MSE and certificate (certified, radius).
    opt: Option<(Option<f64>, Certificate)>,
    local_ok: bool,
    riccati: Option<f64>,
    relay: crate::math::baselines::flooding::Relay,
    /// `; no prediction: ...` above [`PREDICTION_MAX_SENSORS`] sensors, else empty.
    no_prediction: String,
    consensus_messages: (usize, usize),
    net: crate::math::baselines::peers::PeerNet,
}

impl<'a> RowContext<'a> {
    fn new(
        sc: &Scenario,
        d: &'a Designs,
        limit: Option<&crate::math::info_limit::InfoLimit>,
        kf: &crate::math::baselines::centralized_kf::CentralizedKf,
        sigma_d: f64,
        peer_rounds: usize,
    ) -> Result<Self, CommandError> {
        use crate::math::baselines::peers::{PeerNet, Timing};
        use crate::math::baselines::{flooding, local};
        use crate::math::prediction::MsePredictor;
        let gains = &d.gains;
        // the predicted MSE: the impulse response (the fixtures' bits) up to COUNT_MAX_DIM / 6
        // sensors, its factored form (the same sum at 1e-9, fewer columns) up to
        // PREDICTION_MAX_SENSORS, none above (the rows say so)
        let n = sc.n();
        // above COUNT_MAX_DIM / 6 sensors the root count (determinants of order 6N on the circle)
        // takes longer than the trials (geo100: over 10 min, not finished): the sparse radius of
        // the step operator instead, as `analyze` reports it, and the factored prediction
        let sparse = 6 * n > crate::math::analysis::COUNT_MAX_DIM;
        let pred = (n <= PREDICTION_MAX_SENSORS).then(|| MsePredictor::new(&sc.system).ok()).flatten();
        let predict = |K: &[nalgebra::Matrix6<f64>]| {
            let p = pred.as_ref()?;
            match sparse {
                true => p.predict_factored(K, crate::math::prediction::FactoredOptions::default()).ok().map(|r| r.mse),
                false => p.predict(K).ok().map(|p| p.mse),
            }
        };
        let cert = |K: &[nalgebra::Matrix6<f64>]| -> Result<Certificate, CommandError> {
            if sparse {
                let rho = sc.system.closed_loop(K.to_vec())?.rho_augmented(&sc.system.delays)?;
                return Ok((rho < 1.0, Some(rho)));
            }
            Ok(optimal::certify_with_radius(&sc.system, K, &sc.system.delays)?)
        };
        // scenario gains that carry matrix weights: their design's prediction and certificate
        let own = match gains.W.as_ref() {
            Some(_) => {
                let f = |k: &str| gains.record.info.get(k).and_then(|v| v.as_f64());
                let rho = f("rho_augmented");
                (f("predicted_mse"), rho, rho.is_some_and(|r| r < 1.0))
            }
            None => {
                let (stable, rho) = cert(&gains.K)?;
                (predict(&gains.K), rho, stable)
            }
        };
        let naive_rho = if gains.W.is_none() && sc.system.delays.max_delay() <= 30 {
            Some(sc.system.closed_loop(gains.K.clone())?.rho_augmented_naive(&sc.system.delays)?)
        } else {
            None
        };
        let opt = match &d.opt {
            Some((opt_K, _)) => Some((predict(opt_K), cert(opt_K)?)),
            None => None,
        };
        Ok(RowContext {
            d,
            limit_mse: limit.map(|l| l.mse),
            sigma_d,
            peer_rounds,
            own,
            naive_rho,
            opt,
            local_ok: sc.system.H.iter().all(|H| local::locally_detectable(&sc.system.F(), H)),
            riccati: kf.riccati().and_then(|r| r.ok()).map(|r| r.mse),
            relay: flooding::relay(&sc.system.graph, &sc.system.delays),
            no_prediction: match n > PREDICTION_MAX_SENSORS {
                true => format!("; no predicted MSE: the factored impulse response costs about N^2 x its horizon, N = {n} > {PREDICTION_MAX_SENSORS} sensors"),
                false => String::new(),
            },
            consensus_messages: flooding::consensus_messages(&sc.system.graph),
            net: PeerNet::of(&sc.system, Timing::Delayed),
        })
    }

    /// The prediction, radius, certificate and note of `method`.
    fn facts(&self, method: Method) -> Facts {
        let d = self.d;
        match method {
            Method::Flooding => (
                self.limit_mse,
                None,
                Some(true),
                format!(
                    "raw time-stamped measurements relayed hop by hop (1 + tau per hop), delayed-measurement KF at every sensor: reaches the information limit; up to {} KF steps per sensor and step",
                    self.relay.lags.iter().map(|l| l.iter().max().copied().unwrap_or(0) + 1).max().unwrap_or(1)
                ),
            ),
            Method::CentralizedKf => (
                self.riccati,
                None,
                Some(true),
                "all measurements, no delay: the lower bound; predicted = trace(P_posterior)/6 of the DARE".to_string(),
            ),
            Method::ScenarioGains => (
                self.own.0,
                self.own.1,
                Some(self.own.2),
                format!("scenario gains ({}), exact compensation F^(tau+1){}", d.gains.record.method, self.no_prediction),
            ),
            Method::ScenarioGainsNaive => (None, self.naive_rho, self.naive_rho.map(|r| r < 1.0), "same gains, naive F instead of F^(tau+1); rho of its homogeneous recursion (the velocity-driven error term is not stationary: no prediction)".to_string()),
            Method::Optimal => (
                self.opt.and_then(|o| o.0),
                self.opt.and_then(|o| o.1 .1),
                self.opt.map(|o| o.1 .0),
                "delay-aware gains minimising the predicted MSE (gains.method = optimal)".to_string(),
            ),
            Method::OptimalWeights => joint_facts(d.joint.as_ref().expect("listed only with the joint design")),
            Method::MatrixWeights => matrix_facts(&d.matrix.as_ref().expect("listed only with the matrix design").2),
            Method::LocalKf => (
                None,
                None,
                Some(self.local_ok),
                "each sensor alone with its own H_i (position rank 2): not detectable".to_string(),
            ),
            Method::NonlinearEkf => {
                (None, None, None, format!("range-difference TDOA eq. (3)-(4), centralised EKF, sigma_d = {:.4}", self.sigma_d))
            }
            Method::NonlinearConsensus => (None, None, None, format!("range-difference TDOA, consensus with per-step tuned-family gain (a = {:.4}, b = {:.4}) from H_i(xhat)", d.ab.0, d.ab.1)),
            Method::Kcf | Method::Icf | Method::Hcmci => peer_facts(method, &self.net, self.peer_rounds),
        }
    }

    /// Messages and scalars per step of `method` (`None` off the network).
    fn messages(&self, method: Method) -> (Option<usize>, Option<usize>) {
        use crate::math::baselines::peers::PeerRun;
        match method {
            Method::Flooding => (Some(self.relay.packets_per_step), Some(self.relay.scalars_per_step)),
            Method::Kcf | Method::Icf | Method::Hcmci => {
                let kind = method.peer().expect("a peer");
                let m = PeerRun::new(kind, self.peer_rounds).messages_per_step(&self.net);
                (Some(m), Some(m * kind.scalars_per_message()))
            }
            m if m.on_network() => (Some(self.consensus_messages.0), Some(self.consensus_messages.1)),
            _ => (None, None),
        }
    }
}

/// A certificate: certified stable, and the augmented radius where one was computed.
type Certificate = (bool, Option<f64>);

/// A method's prediction, radius, certificate and note (a row of `compare.json`).
type Facts = (Option<f64>, Option<f64>, Option<bool>, String);

/// [`Facts`] of `consensus_optimal_weights`.
fn joint_facts(j: &crate::math::gain::weights::JointDesign) -> Facts {
    (
        Some(j.predicted_mse),
        j.rho,
        Some(true),
        format!(
            "delay-aware weights (row-stochastic on the edges) and gains jointly minimising the predicted MSE, every iterate certified; {} iterations, stopped by the {} rule (relative gradient {:.1e}), {:.1} s",
            j.iterations,
            j.stop.as_str(),
            j.relative_gradient,
            j.seconds
        ),
    )
}

/// [`Facts`] of `consensus_matrix_weights`.
fn matrix_facts(m: &crate::run::gains::MatrixWeightInfo) -> Facts {
    (
        Some(m.predicted_mse),
        Some(m.rho_augmented),
        Some(m.certified_stable),
        format!(
            "matrix weights W_ij (6 x 6 per link, rows summing to I) and gains jointly minimising the predicted MSE from consensus_optimal_weights, every iterate certified (dense radius); {} of at most {} iterations, stopped by the {} rule (relative gradient {:.1e}), {:.1} s",
            m.iterations,
            m.max_iterations,
            m.stopped_by,
            m.relative_gradient,
            m.design_seconds
        ),
    )
}

/// The seconds of a method's offline design ([`CompareMethod::design_seconds`]).
fn design_seconds(m: Method, d: &Designs) -> Option<f64> {
    match m {
        Method::ScenarioGains | Method::ScenarioGainsNaive => {
            d.gains_seconds.or(d.opt.as_ref().map(|(_, i)| i.design_seconds))
        }
        Method::Optimal => d.opt.as_ref().map(|(_, i)| i.design_seconds),
        Method::OptimalWeights => d.joint.as_ref().map(|j| j.seconds),
        Method::MatrixWeights => d.matrix.as_ref().map(|m| m.2.design_seconds),
        _ => None,
    }
}

/// Seconds of a peer's set-up, its [`CompareMethod::design_seconds`]: the network with its
/// weights and delays, `N_i`, KCF's `eps`, the model's powers `F^d`, `F^-d`, `Q_d` and every
/// sensor's node at step 0 (what a sensor-node of the deployment builds). A peer has no offline
/// optimisation; its covariances are computed online, inside the trials.
fn peer_setup_seconds(sc: &Scenario, kind: crate::math::baselines::peers::PeerKind) -> f64 {
    use crate::math::baselines::peers::{hcmci::HcmciNode, icf::IcfNode, kcf, peer_inputs, PeerKind};
    let t = Instant::now();
    let (net, inp) = peer_inputs(&sc.system);
    let nodes = match kind {
        PeerKind::Kcf => kcf::KcfNode::network(&net, &inp, kcf::default_epsilon(&net)).len(),
        PeerKind::Icf => IcfNode::network(&net, &inp).map_or(0, |v| v.len()),
        PeerKind::Hcmci => HcmciNode::network(&net, &inp).map_or(0, |v| v.len()),
    };
    std::hint::black_box(nodes);
    t.elapsed().as_secs_f64()
}

/// [`Facts`] of a peer of the literature (no prediction, no certificate).
fn peer_facts(m: Method, net: &crate::math::baselines::peers::PeerNet, rounds: usize) -> Facts {
    use crate::math::baselines::peers::{hcmci, icf, kcf};
    let note = match m {
        Method::Kcf => format!(
            "Kalman-consensus filter (Olfati-Saber, CDC 2009), eps = {:.4}; message (u_j, U_j, xbar_j) = {} numbers, delayed 1 + tau, brought over with F^(tau+1) / F^-(tau+1)",
            kcf::default_epsilon(net),
            kcf::SCALARS_PER_MESSAGE
        ),
        Method::Icf => format!(
            "information-weighted consensus filter (Kamal, Farrell, Roy-Chowdhury, TAC 2013), L = {rounds} round(s) a step, weights W; message (v_j, V_j) = {} numbers, delayed 1 + tau, predicted over tau + 1 steps",
            icf::SCALARS_PER_MESSAGE
        ),
        _ => format!(
            "hybrid consensus on measurements and information (Battistelli et al., TAC 2015), L = {rounds} round(s) a step, omega = N, weights W; message (q, Omega, dq, dOmega) = {} numbers, delayed 1 + tau, predicted over tau + 1 steps",
            hcmci::SCALARS_PER_MESSAGE
        ),
    };
    (None, None, None, note)
}
