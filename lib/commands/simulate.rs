//! `delaytrack simulate`: the Monte Carlo run of the delay-aware consensus filter (eq. 12-13)
//! over the scenario's trials, writing the output folder (`scenario.json`, `truth.csv`,
//! `estimates.csv`, `measurements.csv`, `mse.csv`, `summary.json`, with FDI `fdi.csv` and
//! `fdi_mse.csv`).

use std::path::Path;
use std::time::Instant;

use indicatif::ProgressBar;
use serde::Serialize;

use super::fdi_summary::{FdiAcc, FdiSummary};
use super::{resolve_gains, CommandError, Ui};
use crate::io::output::{self, ResolvedScenarioJson, SeriesWriters};
use crate::math::fdi::FdiSetup;
use crate::math::filter::{DelayCompensation, FilterError};
use crate::math::gain::ResolvedGains;
use crate::run::scenario::Scenario;
use crate::run::simulation::ci95;
use crate::run::simulation::{self, steady_state_start, tail_mean};

/// `summary.json` of `simulate`.
#[derive(Debug, Clone, Serialize)]
pub struct SimulationSummary {
    pub scenario: String,
    pub gains_method: String,
    pub steps: u64,
    pub trials: u64,
    pub steady_state_mse: f64,
    /// Half-width of the 95% confidence interval of `steady_state_mse` over the trials.
    pub steady_state_mse_ci95: f64,
    pub final_mse: f64,
    pub rho_delay_free: f64,
    pub rho_augmented: f64,
    pub stable: bool,
    /// How `rho_augmented` was computed (dense, or Krylov-Schur on the sparse operator for large N).
    pub rho_method: String,
    pub taubar: usize,
    pub max_delay: usize,
    /// Fault detection and isolation, when the scenario enables it or injects faults.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub fdi: Option<FdiSummary>,
    /// Under a link model: the model and what `rho_augmented` means for it.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub links: Option<LinksSummary>,
    pub elapsed_s: f64,
}

/// `summary.json`'s `links` object (only under a link model, [`crate::run::link_model`]).
#[derive(Debug, Clone, Serialize)]
pub struct LinksSummary {
    pub model: crate::run::link_model::LinkModel,
    /// Whether `rho_augmented` (with the delays `taubar_ij`) certifies this run's filter.
    pub certified_by_rho_augmented: bool,
    pub note: String,
}

impl LinksSummary {
    pub fn of(sc: &Scenario) -> Option<Self> {
        use crate::run::link_model::Processing;
        let m = sc.links;
        if m.is_fixed() {
            return None;
        }
        let (certified, note) = match (m.processing, m.drop > 0.0) {
            (Processing::Hold, false) => {
                (true, "hold without loss is the fixed-delay filter with taubar_ij: rho_augmented certifies it".into())
            }
            (Processing::Hold, true) => {
                (false, "hold with losses: the lag grows over a loss run; no certificate, Monte Carlo only".into())
            }
            (Processing::OnArrival, false) => (
                false,
                "on-arrival: a switched loop with lags in [tau_min_ij, taubar_ij]; rho_augmented is one frozen pattern (every link at taubar_ij), not a certificate; see `delaytrack links`".into(),
            ),
            (Processing::OnArrival, true) => {
                (false, "on-arrival with losses: unbounded lags; no certificate, Monte Carlo only".into())
            }
        };
        Some(LinksSummary { model: m, certified_by_rho_augmented: certified, note })
    }
}

/// A finished Monte Carlo run: its summary, the MSE series, and trial 0 in full when asked for
/// ([`simulate_with_trial0`]).
#[derive(Debug, Clone)]
pub struct SimulationRun {
    pub summary: SimulationSummary,
    pub mse: Vec<f64>,
    pub trial0: Option<simulation::TrialResult>,
    pub gains: ResolvedGains,
}

/// `delaytrack simulate`: Monte Carlo over the trials, writing the output folder.
pub fn simulate(sc: &Scenario, out: &Path, ui: Ui) -> Result<SimulationSummary, CommandError> {
    let gains = resolve_gains(sc, ui)?;
    Ok(simulate_with(sc, gains, out, ui)?.summary)
}

/// [`simulate`], then (`record`: a file and a trial) trial `T` again into an MCAP recording
/// ([`record_trial`]), so the run's own files are written as without it.
pub fn simulate_recorded(
    sc: &Scenario,
    out: &Path,
    record: Option<(&Path, u64)>,
    ui: Ui,
) -> Result<SimulationSummary, CommandError> {
    if let Some((_, trial)) = record.filter(|&(_, t)| t >= sc.trials) {
        return Err(CommandError::Input(format!(
            "--record-trial {trial}: the run has {} trial(s), 0..={}",
            sc.trials,
            sc.trials.saturating_sub(1)
        )));
    }
    let gains = resolve_gains(sc, ui)?;
    let run = simulate_with(sc, gains, out, ui)?;
    if let Some((path, trial)) = record {
        record_trial(sc, &run.gains, trial, path)?;
    }
    Ok(run.summary)
}

/// Trial `trial` stepped once more, each step logged into the MCAP file `path`
/// ([`crate::io::record`]): the same computation as `simulate`'s (the same streams, filters
/// and link model), so the estimates in the file are those of `estimates.csv`; `/mse` is the
/// trial's own squared error (`mse.csv` when the run has one trial). Log time `k T`.
pub fn record_trial(sc: &Scenario, gains: &ResolvedGains, trial: u64, path: &Path) -> Result<(), CommandError> {
    use crate::io::record::{step_time_ns, FdiState, Frame, Network, Recorder};
    let sc = &*sc.with_weights_of(gains);
    let rec = Recorder::to_file(Network::of(sc).with_ellipsoids(sc, &gains.K), path)?;
    let mut stream = simulation::TrialStream::new(sc, trial);
    let filters = simulation::make_filters(sc, &gains.K, DelayCompensation::Exact);
    let mut runner = simulation::TrialRunner::for_trial(sc, trial, filters);
    let T = sc.system.model.T;
    let mse = |x: &nalgebra::Vector6<f64>, xs: &[nalgebra::Vector6<f64>]| {
        simulation::mse_per_step(std::slice::from_ref(x), &[xs.to_vec()])[0]
    };
    let (x_0, xs) = (stream.x_0(), vec![sc.system.xhat_0; sc.n()]);
    rec.record(&Frame { step: 0, time_ns: step_time_ns(0, T), truth: &x_0, xhat: &xs, fdi: &[], mse: mse(&x_0, &xs) })?;
    while let Some(s) = stream.next_step() {
        let (xs, status) = runner.step(&s.y)?;
        let fdi: Vec<FdiState> = status.into_iter().map(FdiState::of).collect();
        let f =
            Frame { step: s.k, time_ns: step_time_ns(s.k, T), truth: &s.x, xhat: &xs, fdi: &fdi, mse: mse(&s.x, &xs) };
        rec.record(&f)?;
    }
    Ok(rec.finish()?)
}

/// [`simulate`] with gains already resolved, returning the mean MSE series too. Each trial
/// streams its rows to the files as it steps, so the memory per trial does not grow with the
/// run's length (only the mean MSE series does, 8 bytes a step); fault detection's comparison
/// (faults injected) holds each trial whole.
pub fn simulate_with(sc: &Scenario, gains: ResolvedGains, out: &Path, ui: Ui) -> Result<SimulationRun, CommandError> {
    simulate_run(sc, gains, out, ui, false)
}

/// Trial 0 of the scenario run by the peer of the literature `run` on every sensor, in process
/// ([`crate::math::baselines::peers`], the project's timing): the files a launch with `--peer`
/// shares with the in-process run (`scenario.json` with the launch's gains, `truth.csv`,
/// `measurements.csv`, `estimates.csv`, `mse.csv`), written into `out`.
pub fn simulate_peer(
    sc: &Scenario,
    gains: &ResolvedGains,
    run: crate::math::baselines::peers::PeerRun,
    out: &Path,
) -> Result<(), CommandError> {
    use crate::math::baselines::peers::{PeerInputs, PeerNet, Timing};
    let sc = &*sc.with_weights_of(gains);
    let mut w = SeriesWriters::create(out)?;
    output::write_json(&out.join("scenario.json"), &ResolvedScenarioJson::new(sc, &gains.K))?;
    let inputs = simulation::TrialInputs::generate(sc, 0);
    let net = PeerNet::of(&sc.system, Timing::Delayed);
    let xhat = run.run(&net, &PeerInputs::new(&sc.system, &net, &inputs.y))?;
    w.write_start(0, &inputs.truth[0], &xhat[0])?;
    for k in 1..xhat.len() {
        w.write_step(0, k as u64, (&inputs.truth[k], &inputs.y[k - 1]), &sc.system.graph, &xhat[k])?;
    }
    w.finish()?;
    output::write_mse(&out.join("mse.csv"), &simulation::mse_per_step(&inputs.truth, &xhat))?;
    Ok(())
}

/// [`simulate_with`], also returning trial 0 in full (truth, measurements, estimates).
pub fn simulate_with_trial0(
    sc: &Scenario,
    gains: ResolvedGains,
    out: &Path,
    ui: Ui,
) -> Result<SimulationRun, CommandError> {
    simulate_run(sc, gains, out, ui, true)
}

fn simulate_run(
    sc: &Scenario,
    gains: ResolvedGains,
    out: &Path,
    ui: Ui,
    keep_trial0: bool,
) -> Result<SimulationRun, CommandError> {
    let t0 = Instant::now();
    // with matrix weights in the gains file the filters run them (and the radii are theirs)
    let sc = &*sc.with_weights_of(&gains);
    let cl = sc.system.closed_loop(gains.K.clone())?;
    let (rho_augmented, rho_delay_free) = match &sc.system.matrix_weights {
        Some(W) => matrix_weight_radii(sc, &gains.K, W)?,
        None => (
            match crate::math::gain::local::cached_rho(&sc.system, &gains) {
                Some(r) => r,
                None => cl.rho_augmented(&sc.system.delays)?,
            },
            cl.rho_delay_free()?,
        ),
    };
    if sc.system.matrix_weights.is_some() && sc.fdi.enabled {
        return Err(CommandError::Input(
            "fdi.enabled: fault detection is set up from the scalar-weight steady state; the gains file carries matrix weights".into(),
        ));
    }
    let mut w = SeriesWriters::create(out)?;
    output::write_json(&out.join("scenario.json"), &ResolvedScenarioJson::new(sc, &gains.K))?;
    let pb = ui.bar(sc.trials, "Monte Carlo trials");
    let ss = steady_state_start(sc.steps);
    let mut per_trial_ss = Vec::with_capacity(sc.trials as usize);
    // FDI: set up once (S_i from the predicted steady state); an error is fatal only when enabled
    if sc.system.matrix_weights.is_some() && !sc.faults.is_empty() {
        tracing::warn!(
            "matrix consensus weights: no FDI comparison of the faults (set up from the scalar-weight steady state)"
        );
    }
    let setup = if sc.fdi.enabled || (!sc.faults.is_empty() && sc.system.matrix_weights.is_none()) {
        match FdiSetup::new(&sc.system, &sc.fdi, &gains.K) {
            Ok(s) => Some(s),
            Err(e) if sc.fdi.enabled => return Err(e.into()),
            Err(e) => {
                tracing::warn!("{e}: no FDI comparison");
                None
            }
        }
    } else {
        None
    };
    let mut fdi_csv = match sc.fdi.enabled {
        true => Some(output::CsvWriter::for_rows::<output::FdiRow>(&out.join("fdi.csv"))?),
        false => None,
    };
    let mut fdi_acc = setup.clone().map(|s| FdiAcc::new(sc, s));
    let fdi_filters = setup.as_ref().filter(|_| sc.fdi.enabled);
    let (trial0, mse);
    if let Some(acc) = &mut fdi_acc {
        let mut sum = vec![0.0; sc.steps as usize + 1];
        let mut sums = TrialSums { mse: &mut sum, per_trial_ss: &mut per_trial_ss, ss };
        let files = (&mut w, &mut fdi_csv);
        trial0 = run_whole_trials(sc, &gains, fdi_filters, acc, files, &mut sums, &pb, keep_trial0)
            .map_err(|e| name_the_gain(e, &gains, rho_augmented))?;
        for m in &mut sum {
            *m /= sc.trials as f64;
        }
        output::write_mse(&out.join("mse.csv"), &sum)?;
        mse = MeanMse { steady_state: tail_mean(&sum, ss), last: sum[sc.steps as usize], series: sum };
    } else {
        let files = TrialFiles { series: w, fdi: fdi_csv };
        let mut sums = MseSums::new(sc, out, keep_trial0);
        let trials = (&mut per_trial_ss, &mut sums);
        let (files, kept) = stream_trials(sc, &gains, fdi_filters, out, files, trials, &pb, keep_trial0)
            .map_err(|e| name_the_gain(e, &gains, rho_augmented))?;
        (w, fdi_csv, trial0, mse) = (files.series, files.fdi, kept, sums.finish());
    }
    pb.finish_and_clear();
    w.finish()?;
    if let Some(w) = fdi_csv {
        w.finish()?;
    }
    let fdi = fdi_acc.map(|a| a.finish(sc, &gains.K, out)).transpose()?;
    let summary = SimulationSummary {
        scenario: sc.name.clone(),
        gains_method: gains.record.method.clone(),
        steps: sc.steps,
        trials: sc.trials,
        steady_state_mse: mse.steady_state,
        steady_state_mse_ci95: ci95(&per_trial_ss),
        final_mse: mse.last,
        rho_delay_free,
        rho_augmented,
        stable: rho_augmented < 1.0,
        rho_method: if sc.system.matrix_weights.is_some() {
            format!(
                "dense eigen-solve of the matrix-weight error recursion, order {}",
                cl.minimal_order(&sc.system.delays)
            )
        } else if cl.dense_for(&sc.system.delays) {
            format!("dense eigen-solve, order {}", cl.minimal_order(&sc.system.delays))
        } else {
            format!("Krylov-Schur on the block-sparse step operator, order {}", cl.minimal_order(&sc.system.delays))
        },
        taubar: sc.system.delays.taubar(),
        max_delay: sc.system.delays.max_delay(),
        fdi,
        links: LinksSummary::of(sc),
        elapsed_s: t0.elapsed().as_secs_f64(),
    };
    output::write_json(&out.join("summary.json"), &summary)?;
    Ok(SimulationRun { summary, mse: mse.series, trial0, gains })
}

/// A non-finite estimate, with the gain of its sensor and the closed loop's radius.
fn name_the_gain(e: CommandError, gains: &ResolvedGains, rho_augmented: f64) -> CommandError {
    match e {
        CommandError::Filter(source @ FilterError::NotFinite { sensor, .. }) => {
            let stable = if rho_augmented < 1.0 { "stable" } else { "not stable" };
            let gains = format!(
                "the {} gains, K_{sensor} of sensor {sensor} (augmented spectral radius {rho_augmented:.6}, {stable})",
                gains.record.method
            );
            CommandError::Diverged { source, gains }
        }
        e => e,
    }
}

/// What every trial adds to the run: its squared error per step to the sum `mse` (in trial
/// order, so the bits are those of a sequential run) and its steady-state mean.
struct TrialSums<'a> {
    mse: &'a mut Vec<f64>,
    per_trial_ss: &'a mut Vec<f64>,
    ss: usize,
}

/// Trials run in parallel a group at a time; each trial's seeds depend on its number only.
fn group_size() -> u64 {
    (2 * rayon::current_num_threads() as u64).max(1)
}

/// The trials held whole, as fault detection's comparison needs them (it reruns each trial
/// with and without faults and FDI): a group of trials at a time, in parallel (rayon), and
/// everything after (files, sums) in trial order, so the output is the same bytes as a
/// sequential run.
#[allow(clippy::too_many_arguments)]
fn run_whole_trials(
    sc: &Scenario,
    gains: &ResolvedGains,
    fdi: Option<&FdiSetup>,
    acc: &mut FdiAcc,
    (w, fdi_csv): (&mut SeriesWriters, &mut Option<output::CsvWriter>),
    sums: &mut TrialSums,
    pb: &ProgressBar,
    keep_trial0: bool,
) -> Result<Option<simulation::TrialResult>, CommandError> {
    let run_one = |trial: u64| -> Result<_, CommandError> {
        let inputs = simulation::TrialInputs::generate(sc, trial);
        let mut filters = simulation::make_filters_with(sc, &gains.K, DelayCompensation::Exact, fdi);
        let (xhat, status) = simulation::run_trial_filters(sc, trial, &mut filters, &inputs.y)?;
        Ok((trial, inputs, xhat, status))
    };
    let chunk = group_size();
    let chunks = (0..sc.trials).step_by(chunk as usize).map(|c0| {
        use rayon::prelude::*;
        (c0..(c0 + chunk).min(sc.trials)).into_par_iter().map(run_one).collect::<Result<Vec<_>, _>>()
    });
    let mut trial0 = None;
    for done in chunks {
        stop_point()?;
        for (trial, inputs, xhat, status) in done? {
            let mse_k = simulation::mse_per_step(&inputs.truth, &xhat);
            if let Some(w) = fdi_csv.as_mut() {
                for (k0, sk) in status.iter().enumerate() {
                    output::write_fdi_step(w, trial, k0 as u64 + 1, sk)?;
                }
            }
            acc.add_trial(sc, &gains.K, trial, &inputs, (&xhat, &status))?;
            let r = simulation::TrialResult { inputs, xhat, mse: mse_k };
            w.write_trial(trial, &r.inputs.truth, &r.inputs.y, &sc.system.graph, &r.xhat)?;
            for (m, v) in sums.mse.iter_mut().zip(&r.mse) {
                *m += v;
            }
            sums.per_trial_ss.push(tail_mean(&r.mse, sums.ss));
            if trial == 0 && keep_trial0 {
                trial0 = Some(r);
            }
            pb.inc(1);
        }
    }
    Ok(trial0)
}

/// The files a trial's rows go to: the output's own for the first trial of a group, parts for
/// the others (appended in trial order when the group ends).
struct TrialFiles {
    series: SeriesWriters,
    fdi: Option<output::CsvWriter>,
}

impl TrialFiles {
    fn parts(out: &Path, trial: u64, fdi: bool) -> Result<Self, CommandError> {
        let prefix = out.join(format!(".part-{trial}-"));
        let fdi_part = std::path::PathBuf::from(format!("{}fdi.csv", prefix.display()));
        Ok(TrialFiles {
            series: SeriesWriters::create_parts(&prefix)?,
            fdi: if fdi { Some(output::CsvWriter::create_part(&fdi_part)?) } else { None },
        })
    }

    /// Appends the parts of a later trial and removes them.
    fn append(&mut self, parts: TrialFiles) -> Result<(), CommandError> {
        self.series.append(parts.series)?;
        if let (Some(w), Some(p)) = (self.fdi.as_mut(), parts.fdi) {
            w.append(p)?;
        }
        Ok(())
    }
}

/// One trial stepping through its steps, its rows streamed to its files.
struct TrialCursor<'a> {
    trial: u64,
    sc: &'a Scenario,
    stream: simulation::TrialStream,
    runner: simulation::TrialRunner<Vec<crate::math::filter::SensorFilter>>,
    files: TrialFiles,
    tail: simulation::TailMean,
    /// Trial 0 in full, when asked for.
    kept: Option<simulation::TrialResult>,
}

impl<'a> TrialCursor<'a> {
    /// Trial `trial` at step 0 (written); also its squared error at step 0.
    fn new(
        sc: &'a Scenario,
        gains: &ResolvedGains,
        fdi: Option<&FdiSetup>,
        trial: u64,
        mut files: TrialFiles,
        keep: bool,
    ) -> Result<(Self, f64), CommandError> {
        let filters = simulation::make_filters_with(sc, &gains.K, DelayCompensation::Exact, fdi);
        let stream = simulation::TrialStream::new(sc, trial);
        let x_0 = stream.x_0();
        let xs = vec![sc.system.xhat_0; sc.n()];
        files.series.write_start(trial, &x_0, &xs)?;
        let mse_0 = simulation::mse_per_step(&[x_0], std::slice::from_ref(&xs))[0];
        let mut tail = simulation::TailMean::new(steady_state_start(sc.steps));
        tail.push(mse_0);
        let kept = keep.then(|| simulation::TrialResult {
            inputs: simulation::TrialInputs { truth: vec![x_0], y: Vec::new() },
            xhat: vec![xs],
            mse: vec![mse_0],
        });
        let runner = simulation::TrialRunner::for_trial(sc, trial, filters);
        Ok((TrialCursor { trial, sc, stream, runner, files, tail, kept }, mse_0))
    }

    /// Up to `steps` more steps, written: their squared errors.
    fn advance(&mut self, steps: u64) -> Result<Vec<f64>, CommandError> {
        let mut mse = Vec::with_capacity(steps as usize);
        for _ in 0..steps {
            let Some(s) = self.stream.next_step() else { break };
            let (xs, status) = self.runner.step(&s.y)?;
            self.files.series.write_step(self.trial, s.k, (&s.x, &s.y), &self.sc.system.graph, &xs)?;
            if let Some(w) = self.files.fdi.as_mut() {
                output::write_fdi_step(w, self.trial, s.k, &status)?;
            }
            let m = simulation::mse_per_step(&[s.x], std::slice::from_ref(&xs))[0];
            self.tail.push(m);
            mse.push(m);
            if let Some(r) = self.kept.as_mut() {
                r.inputs.truth.push(s.x);
                r.inputs.y.push(s.y);
                r.xhat.push(xs);
                r.mse.push(m);
            }
        }
        Ok(mse)
    }
}

/// Ends the run when this process was asked to stop ([`crate::run::progress::request_stop`]:
/// the launcher's stop signal during its comparison with this run), between blocks of steps.
fn stop_point() -> Result<(), CommandError> {
    match crate::run::progress::stop_requested() {
        true => Err(CommandError::Failed("the in-process run was stopped by a stop request".into())),
        false => Ok(()),
    }
}

/// Steps every trial of a group takes before the group's squared errors are summed.
const STREAM_BLOCK: u64 = 256;

/// The trials streamed: a group at a time, the group's trials stepping in parallel (rayon) a
/// block of steps at a time, each writing its rows as it goes (the group's first trial into the
/// output's files, the others into parts appended in trial order when the group ends) and its
/// squared errors added in trial order, so the output is the same bytes as a sequential run.
#[allow(clippy::too_many_arguments)]
fn stream_trials(
    sc: &Scenario,
    gains: &ResolvedGains,
    fdi: Option<&FdiSetup>,
    out: &Path,
    files: TrialFiles,
    (per_trial_ss, mse): (&mut Vec<f64>, &mut MseSums),
    pb: &ProgressBar,
    keep_trial0: bool,
) -> Result<(TrialFiles, Option<simulation::TrialResult>), CommandError> {
    use rayon::prelude::*;
    let mut trial0 = None;
    let mut main = Some(files);
    let group = group_size();
    for g0 in (0..sc.trials).step_by(group as usize) {
        let trials = g0..(g0 + group).min(sc.trials);
        mse.begin_group(g0, trials.end == sc.trials)?;
        let mut cursors = Vec::with_capacity(group as usize);
        let mut mse_0 = Vec::with_capacity(group as usize);
        for t in trials.clone() {
            let f = match main.take() {
                Some(f) => f,
                None => TrialFiles::parts(out, t, sc.fdi.enabled)?,
            };
            let (c, e) = TrialCursor::new(sc, gains, fdi, t, f, t == 0 && keep_trial0)?;
            mse_0.push(e);
            cursors.push(c);
        }
        mse.add(0, mse_0.into_iter())?;
        let mut k = 1;
        while k <= sc.steps {
            stop_point()?;
            let n = STREAM_BLOCK.min(sc.steps + 1 - k);
            let block: Vec<Vec<f64>> = cursors.par_iter_mut().map(|c| c.advance(n)).collect::<Result<_, _>>()?;
            for j in 0..n {
                mse.add(k + j, block.iter().map(|m| m[j as usize]))?;
            }
            k += n;
        }
        mse.end_group()?;
        let mut cursors = cursors.into_iter();
        let Some(first) = cursors.next() else { continue };
        let mut files = first.files;
        per_trial_ss.push(first.tail.mean());
        trial0 = trial0.or(first.kept);
        for c in cursors {
            files.append(c.files)?;
            per_trial_ss.push(c.tail.mean());
        }
        main = Some(files);
        pb.inc(trials.end - trials.start);
    }
    let files = main.ok_or_else(|| CommandError::Input("a group of trials without a trial".into()))?;
    Ok((files, trial0))
}

/// The run's mean squared error per step: `mse.csv`, its steady-state mean and its last value,
/// and the series itself when it is kept (for figures, or with fault detection's comparison).
struct MeanMse {
    steady_state: f64,
    last: f64,
    series: Vec<f64>,
}

/// The sum over the trials of the squared error per step, built a group of trials at a time in
/// constant memory: a group's running sums go to the next group through a file of raw `f64`
/// (8 bytes a step, on disk), and the last group divides by the number of trials and writes
/// `mse.csv`. Each step's sum is `((0 + e_0) + e_1) + ...` in trial order, the bits of a
/// sequential run.
struct MseSums {
    out: std::path::PathBuf,
    trials: u64,
    keep: bool,
    prev: Option<(std::io::BufReader<std::fs::File>, std::path::PathBuf)>,
    sink: Option<MseSink>,
    tail: simulation::TailMean,
    last: f64,
    series: Vec<f64>,
}

enum MseSink {
    Part(std::io::BufWriter<std::fs::File>, std::path::PathBuf),
    Csv(Box<output::CsvWriter>),
}

impl MseSums {
    fn new(sc: &Scenario, out: &Path, keep: bool) -> Self {
        MseSums {
            out: out.to_path_buf(),
            trials: sc.trials,
            keep,
            prev: None,
            sink: None,
            tail: simulation::TailMean::new(steady_state_start(sc.steps)),
            last: f64::NAN,
            series: Vec::new(),
        }
    }

    /// The group of trials starting at `g0`; `last` when it ends the run.
    fn begin_group(&mut self, g0: u64, last: bool) -> Result<(), CommandError> {
        let io = |p: &Path, e| CommandError::from(output::OutputError::io(p, e));
        self.sink = Some(if last {
            MseSink::Csv(Box::new(output::CsvWriter::for_rows::<output::MseRow>(&self.out.join("mse.csv"))?))
        } else {
            let p = self.out.join(format!(".part-mse-{g0}"));
            MseSink::Part(std::io::BufWriter::new(std::fs::File::create(&p).map_err(|e| io(&p, e))?), p)
        });
        Ok(())
    }

    /// Step `k`'s squared errors of the group's trials, in trial order.
    fn add(&mut self, k: u64, errors: impl Iterator<Item = f64>) -> Result<(), CommandError> {
        use std::io::{Read, Write};
        let mut s = 0.0;
        if let Some((r, p)) = self.prev.as_mut() {
            let mut b = [0u8; 8];
            r.read_exact(&mut b).map_err(|e| CommandError::from(output::OutputError::io(p, e)))?;
            s = f64::from_le_bytes(b);
        }
        for e in errors {
            s += e;
        }
        match self.sink.as_mut() {
            Some(MseSink::Part(w, p)) => {
                w.write_all(&s.to_le_bytes()).map_err(|e| CommandError::from(output::OutputError::io(p, e)))?
            }
            Some(MseSink::Csv(w)) => {
                let mean = s / self.trials as f64;
                w.write(&output::MseRow { step: k, mse: output::Real(mean) })?;
                self.tail.push(mean);
                self.last = mean;
                if self.keep {
                    self.series.push(mean);
                }
            }
            None => return Err(CommandError::Input("squared errors outside a group of trials".into())),
        }
        Ok(())
    }

    /// The group is done: its sums become the next group's start.
    fn end_group(&mut self) -> Result<(), CommandError> {
        use std::io::Write;
        if let Some((_, p)) = self.prev.take() {
            std::fs::remove_file(&p).map_err(|e| CommandError::from(output::OutputError::io(&p, e)))?;
        }
        match self.sink.take() {
            Some(MseSink::Part(mut w, p)) => {
                w.flush().map_err(|e| CommandError::from(output::OutputError::io(&p, e)))?;
                let f = std::fs::File::open(&p).map_err(|e| CommandError::from(output::OutputError::io(&p, e)))?;
                self.prev = Some((std::io::BufReader::new(f), p));
            }
            Some(MseSink::Csv(w)) => w.finish()?,
            None => {}
        }
        Ok(())
    }

    fn finish(self) -> MeanMse {
        MeanMse { steady_state: self.tail.mean(), last: self.last, series: self.series }
    }
}

/// `(rho_augmented, rho_delay_free)` with matrix weights `W`: the dense spectral radius of the
/// homogeneous error recursion with `A_ij = (I - K_i D_i) W_ij F^(tau_ij+1)`
/// ([`crate::math::prediction::MsePredictor::augmented_matrix_weights`]) for the scenario's delays
/// and for none.
pub fn matrix_weight_radii(
    sc: &Scenario,
    K: &[nalgebra::Matrix6<f64>],
    W: &crate::math::system::MatrixWeights,
) -> Result<(f64, f64), CommandError> {
    use crate::math::prediction::MsePredictor;
    let zero = crate::math::network::Delays::constant(&sc.system.graph, 0, 0)
        .map_err(|e| CommandError::Input(e.to_string()))?;
    let radius = |d: &crate::math::network::Delays| -> Result<f64, CommandError> {
        let fail = |e: String| CommandError::Input(format!("matrix consensus weights: {e}"));
        let p = MsePredictor::with_weights(&sc.system, d, &sc.system.W).map_err(|e| fail(e.to_string()))?;
        let A = p.augmented_matrix_weights(K, W).map_err(|e| fail(e.to_string()))?;
        crate::math::linalg::spectral_radius(&A).map_err(|e| fail(e.to_string()))
    };
    Ok((radius(&sc.system.delays)?, radius(&zero)?))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::run::link_model::Variation;
    use crate::run::scenario::Overrides;

    /// `simulate` streams its trials a group at a time (one rayon thread: groups of 2, so 5
    /// groups for 9 trials), the later trials of a group through part files and the MSE sums
    /// from group to group through a file. Every file is the same bytes as the trials computed
    /// whole one after another ([`simulation::run_trial`]) and written whole
    /// ([`SeriesWriters::write_trial`], [`output::write_mse`] of the sequential sum), with fixed
    /// delays and under a link model, and no part file is left behind.
    #[test]
    fn streamed_trials_write_the_bytes_of_whole_trials_in_order() {
        for variation in [None, Some(Variation::Bursty)] {
            let trials = 9;
            let ov = Overrides { steps: Some(300), trials: Some(trials), variation, ..Default::default() };
            let sc = Scenario::load(None, &ov).unwrap();
            let gains = resolve_gains(&sc, Ui { quiet: true }).unwrap();
            let sc = &*sc.with_weights_of(&gains);
            let dir = tempfile::tempdir().unwrap();
            let (got, want) = (dir.path().join("got"), dir.path().join("want"));
            let one = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
            let run = one.install(|| simulate_with(sc, gains.clone(), &got, Ui { quiet: true })).unwrap();
            let mut w = SeriesWriters::create(&want).unwrap();
            let mut sum = vec![0.0; sc.steps as usize + 1];
            let mut ss = Vec::new();
            for t in 0..trials {
                let r = simulation::run_trial(sc, &gains.K, t, DelayCompensation::Exact).unwrap();
                w.write_trial(t, &r.inputs.truth, &r.inputs.y, &sc.system.graph, &r.xhat).unwrap();
                sum.iter_mut().zip(&r.mse).for_each(|(s, v)| *s += v);
                ss.push(tail_mean(&r.mse, steady_state_start(sc.steps)));
            }
            w.finish().unwrap();
            sum.iter_mut().for_each(|s| *s /= trials as f64);
            output::write_mse(&want.join("mse.csv"), &sum).unwrap();
            for f in ["truth.csv", "measurements.csv", "estimates.csv", "mse.csv"] {
                let (a, b) = (std::fs::read(got.join(f)).unwrap(), std::fs::read(want.join(f)).unwrap());
                assert!(a == b, "{f} ({variation:?}) differs from the whole trials' file");
            }
            assert_eq!(run.summary.steady_state_mse.to_bits(), tail_mean(&sum, steady_state_start(sc.steps)).to_bits());
            assert_eq!(run.summary.final_mse.to_bits(), sum[sc.steps as usize].to_bits());
            assert_eq!(run.summary.steady_state_mse_ci95.to_bits(), ci95(&ss).to_bits());
            let left: Vec<_> = std::fs::read_dir(&got)
                .unwrap()
                .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
                .filter(|n| n.starts_with(".part-"))
                .collect();
            assert!(left.is_empty(), "parts left: {left:?}");
        }
    }
}
