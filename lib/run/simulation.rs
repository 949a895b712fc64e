//! The in-process Monte Carlo simulator: truth, measurements, and N sensor filters stepping in
//! lock-step with the delays applied by time stamp.
//!
//! Random streams (docs/design.md §6): trial `t` draws its process noise from a generator seeded
//! by `derive_seed(seed, TRUTH, t)` and its measurement noise from `derive_seed(seed, NOISE, t)`.
//! The deployment's supervisor uses the same [`TrialInputs::generate`], so both faces of
//! delaytrack see the same truth and measurements, faults ([`crate::run::fault`]) included; and the
//! sensor-nodes build their filters with the same [`make_filters`], so they run the same fault
//! detection and isolation ([`crate::math::fdi`]).
//!
//! Under a link model ([`crate::run::link_model`], not `fixed` or with drops) [`run_filters_links`]
//! draws each sample's delay and drop from the link's streams (purposes
//! [`crate::math::seeds::PURPOSE_LINK_DELAY`], [`crate::math::seeds::PURPOSE_LINK_DROP`]) and
//! hands it to the receiver for step `s + 1 + d_s`; [`run_trial_filters`] picks the path.

use std::borrow::BorrowMut;

use nalgebra::{Matrix6, Vector3, Vector6};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

use crate::math::fdi::{Detector, FdiSetup, FdiStatus};
use crate::math::filter::{DelayCompensation, FilterError, SensorFilter, SensorSpec};
use crate::math::model::MotionModel;
use crate::math::seeds::{derive_seed, PURPOSE_NOISE, PURPOSE_TRUTH};
use crate::run::fault::{self, FaultSpec};
use crate::run::link_model::LinkModel;
use crate::run::scenario::Scenario;

/// One trial's truth and measurements.
#[derive(Debug, Clone)]
pub struct TrialInputs {
    /// `x_k` for `k = 0..=steps`.
    pub truth: Vec<Vector6<f64>>,
    /// `y[k-1][i]`: sensor `i`'s measurement vector at step `k = 1..=steps` (neighbour order).
    pub y: Vec<Vec<Vec<f64>>>,
}

impl TrialInputs {
    /// Generates the target path (eq. 1) and the measurements (eq. 5-7) of trial `trial`, with
    /// the scenario's faults.
    pub fn generate(sc: &Scenario, trial: u64) -> Self {
        Self::generate_with_faults(sc, trial, &sc.faults)
    }

    /// [`TrialInputs::generate`] with other faults (none: the fault-free run of the same trial).
    pub fn generate_with_faults(sc: &Scenario, trial: u64, faults: &[FaultSpec]) -> Self {
        let mut stream = TrialStream::with_faults(sc, trial, faults);
        let mut truth = Vec::with_capacity(sc.steps as usize + 1);
        truth.push(stream.x_0());
        let mut y = Vec::with_capacity(sc.steps as usize);
        while let Some(s) = stream.next_step() {
            truth.push(s.x);
            y.push(s.y);
        }
        TrialInputs { truth, y }
    }
}

/// One step of a trial: the truth `x_k` and every sensor's measurements `y_k` (neighbour order).
#[derive(Debug, Clone)]
pub struct TrialStep {
    pub k: u64,
    pub x: Vector6<f64>,
    pub y: Vec<Vec<f64>>,
}

/// A trial's truth and measurements generated step by step, in constant memory: the same random
/// streams in the same order as [`TrialInputs::generate`] (which collects this stream), so a run
/// of any length sees the same numbers as a run that holds the whole trial.
pub struct TrialStream {
    model: crate::math::model::Ncv,
    x_0: Vector6<f64>,
    steps: u64,
    graph: crate::math::network::Graph,
    H: Vec<nalgebra::DMatrix<f64>>,
    faults: Vec<FaultSpec>,
    meas: crate::math::measurement::TdoaMeasurement,
    truth_rng: ChaCha8Rng,
    noise_rng: ChaCha8Rng,
    x: Vector6<f64>,
    k: u64,
    /// The values a stuck fault holds, per fault ([`fault::apply`]).
    frozen: Vec<Option<Vec<f64>>>,
}

impl TrialStream {
    /// Trial `trial` of the scenario, with its faults.
    pub fn new(sc: &Scenario, trial: u64) -> Self {
        Self::with_faults(sc, trial, &sc.faults)
    }

    /// Trial `trial` with the faults `faults` (none: the fault-free run of the same trial).
    pub fn with_faults(sc: &Scenario, trial: u64, faults: &[FaultSpec]) -> Self {
        TrialStream {
            model: sc.system.model,
            x_0: sc.system.x_0,
            steps: sc.steps,
            graph: sc.system.graph.clone(),
            H: sc.system.H.clone(),
            faults: faults.to_vec(),
            meas: sc.system.measurement(),
            truth_rng: ChaCha8Rng::seed_from_u64(derive_seed(sc.seed, PURPOSE_TRUTH, trial)),
            noise_rng: ChaCha8Rng::seed_from_u64(derive_seed(sc.seed, PURPOSE_NOISE, trial)),
            x: sc.system.x_0,
            k: 0,
            frozen: vec![None; faults.len()],
        }
    }

    /// `x_0`, the target's initial state.
    pub fn x_0(&self) -> Vector6<f64> {
        self.x_0
    }

    /// The next step (eq. 1, then eq. 5-7 with the faults), `None` after the last.
    pub fn next_step(&mut self) -> Option<TrialStep> {
        if self.k >= self.steps {
            return None;
        }
        self.k += 1;
        let (model, rng) = (self.model, &mut self.truth_rng);
        let q = Vector3::from_fn(|_, _| {
            let e: f64 = StandardNormal.sample(rng);
            model.sigma_q * e
        });
        self.x = model.propagate(&self.x, &q);
        let mut y = self.meas.measure(&self.x, &mut self.noise_rng);
        fault::apply(&self.faults, &self.graph, &self.H, self.k, &self.x, &mut y, &mut self.frozen);
        Some(TrialStep { k: self.k, x: self.x, y })
    }
}

/// The filter of every sensor for the scenario and gains, with fault detection and isolation
/// when the scenario enables it (`[fdi] enabled`, `--fdi on`). Should its set-up fail (gains not
/// stable, so no steady state), the error is logged and the filters run without it;
/// [`FdiSetup::new`] reports the error itself.
pub fn make_filters(sc: &Scenario, K: &[Matrix6<f64>], compensation: DelayCompensation) -> Vec<SensorFilter> {
    let setup = if sc.fdi.enabled {
        FdiSetup::new(&sc.system, &sc.fdi, K).map_err(|e| tracing::error!("{e}; running without FDI")).ok()
    } else {
        None
    };
    make_filters_with(sc, K, compensation, setup.as_ref())
}

/// The filter of every sensor, with the FDI tests of `fdi` when given.
pub fn make_filters_with(
    sc: &Scenario,
    K: &[Matrix6<f64>],
    compensation: DelayCompensation,
    fdi: Option<&FdiSetup>,
) -> Vec<SensorFilter> {
    let F = sc.system.F();
    (0..sc.n())
        .map(|i| {
            let links = sc
                .system
                .graph
                .neighbors(i)
                .iter()
                .map(|&j| (j, sc.system.W[(i, j)], sc.system.delays.tau(i, j)))
                .collect();
            let f = SensorFilter::new(SensorSpec {
                id: i,
                F,
                w_ii: sc.system.W[(i, i)],
                links,
                H: sc.system.H[i].clone(),
                K: K[i],
                xhat_0: sc.system.xhat_0,
                compensation,
                W: sc.system.matrix_weights.as_ref().map(|W| W[i].clone()),
            });
            match fdi {
                Some(s) => f.with_detector(Detector::new(s.tests[i].clone())).with_downweight(s.spec.downweight),
                None => f,
            }
        })
        .collect()
}

/// Runs all sensor filters over the measurements `y` (indexed as in [`TrialInputs::y`]).
/// Returns `xhat[k][i]` for `k = 0..=steps`. Each new estimate is delivered to the neighbours
/// right away, with the sender's degraded mark of the same step; the filter's buffer holds both
/// until they are due (`tau_ij` steps later).
pub fn run_filters(
    filters: &mut [SensorFilter],
    y: &[Vec<Vec<f64>>],
    xhat_0: Vector6<f64>,
) -> Result<Vec<Vec<Vector6<f64>>>, FilterError> {
    Ok(run_filters_fdi(filters, y, xhat_0)?.0)
}

/// `xhat[k][i]` for `k = 0..=steps`.
pub type Estimates = Vec<Vec<Vector6<f64>>>;
/// Every sensor's FDI test per step, `status[k-1][i]`.
pub type FdiTrace = Vec<Vec<Option<FdiStatus>>>;

/// [`run_filters`], also returning every sensor's FDI test per step (`status[k-1][i]`, `None`
/// for a filter without FDI).
pub fn run_filters_fdi(
    filters: &mut [SensorFilter],
    y: &[Vec<Vec<f64>>],
    xhat_0: Vector6<f64>,
) -> Result<(Estimates, FdiTrace), FilterError> {
    run_fixed(filters, y, xhat_0, SensorFilter::step)
}

/// [`run_filters_fdi`] with [`SensorFilter::step_reference`], the unstructured step: the
/// reference of the bit-identity test and of `delaytrack bench --case simulate`.
pub fn run_filters_reference(
    filters: &mut [SensorFilter],
    y: &[Vec<Vec<f64>>],
    xhat_0: Vector6<f64>,
) -> Result<(Estimates, FdiTrace), FilterError> {
    run_fixed(filters, y, xhat_0, SensorFilter::step_reference)
}

/// The fixed-delay lock-step loop with the filter step `step`.
fn run_fixed(
    filters: &mut [SensorFilter],
    y: &[Vec<Vec<f64>>],
    xhat_0: Vector6<f64>,
    step: fn(&mut SensorFilter, &[f64]) -> Result<Vector6<f64>, FilterError>,
) -> Result<(Estimates, FdiTrace), FilterError> {
    collect(TrialRunner::fixed(filters, step), y, xhat_0)
}

/// Every step of `runner` over `y`, collected (`xhat[0] = xhat_0`).
fn collect(
    mut runner: TrialRunner<&mut [SensorFilter]>,
    y: &[Vec<Vec<f64>>],
    xhat_0: Vector6<f64>,
) -> Result<(Estimates, FdiTrace), FilterError> {
    let mut out = Vec::with_capacity(y.len() + 1);
    let mut status = Vec::with_capacity(y.len());
    out.push(vec![xhat_0; runner.n()]);
    for yk in y {
        let (xk, sk) = runner.step(yk)?;
        out.push(xk);
        status.push(sk);
    }
    Ok((out, status))
}

/// Runs the filters of trial `trial` over `y` with the scenario's link model: the fixed-delay
/// protocol ([`run_filters_fdi`]) when it is `fixed` without drops, else [`run_filters_links`].
pub fn run_trial_filters(
    sc: &Scenario,
    trial: u64,
    filters: &mut [SensorFilter],
    y: &[Vec<Vec<f64>>],
) -> Result<(Estimates, FdiTrace), FilterError> {
    collect(TrialRunner::for_trial(sc, trial, filters), y, sc.system.xhat_0)
}

/// One step of every sensor: its estimate and its FDI test.
pub type StepEstimates = (Vec<Vector6<f64>>, Vec<Option<FdiStatus>>);

/// A sample in flight: (receiver, sender, stamp, estimate).
type InFlight = (usize, usize, i64, Vector6<f64>);

/// [`run_filters_fdi`] under the link model `model`: after step `k` sensor `j`'s estimate is
/// given, on each link `j -> i`, the next delay `d` and drop of that link's streams (trial
/// `trial`); unless dropped, it is handed to `i` ([`SensorFilter::receive`]) just before step
/// `k + 1 + d`, and each filter applies `model.processing`.
pub fn run_filters_links(
    sc: &Scenario,
    model: &LinkModel,
    trial: u64,
    filters: &mut [SensorFilter],
    y: &[Vec<Vec<f64>>],
) -> Result<(Estimates, FdiTrace), FilterError> {
    collect(TrialRunner::links(sc, model, trial, filters), y, sc.system.xhat_0)
}

/// The filters of one trial, stepped one step at a time: the loop of every run in process, so a
/// run that keeps each step ([`run_trial_filters`]) and one that streams it (`simulate`) are the
/// same computation. Its memory is the filters' (their delay buffers) and, under a link model,
/// the samples in flight: nothing grows with the run's length.
pub struct TrialRunner<F: BorrowMut<[SensorFilter]>> {
    filters: F,
    neighbors: Vec<Vec<usize>>,
    step: fn(&mut SensorFilter, &[f64]) -> Result<Vector6<f64>, FilterError>,
    /// Fixed delays: the degraded marks of the step (sent with the estimates).
    marks: Vec<bool>,
    /// A link model: the links leaving each sensor with their streams, and the samples in
    /// flight by the step they arrive before.
    links: Option<Links>,
    k: u64,
}

struct Links {
    /// `draws[j]`: the links leaving `j`, as (receiver, its streams).
    draws: Vec<Vec<(usize, crate::run::link_model::LinkDraws)>>,
    inflight: std::collections::BTreeMap<u64, Vec<InFlight>>,
}

impl<F: BorrowMut<[SensorFilter]>> TrialRunner<F> {
    /// The fixed-delay protocol with the filter step `step`: each new estimate is delivered to
    /// the neighbours right away, with the sender's degraded mark of the same step; the filter's
    /// buffer holds both until they are due (`tau_ij` steps later).
    pub fn fixed(mut filters: F, step: fn(&mut SensorFilter, &[f64]) -> Result<Vector6<f64>, FilterError>) -> Self {
        let f = filters.borrow_mut();
        let neighbors = f.iter().map(|f| f.neighbors().collect()).collect();
        let marks = Vec::with_capacity(f.len());
        TrialRunner { marks, filters, neighbors, step, links: None, k: 0 }
    }

    /// Trial `trial` of the scenario: fixed delays when its link model is `fixed` without
    /// drops, else the link model.
    pub fn for_trial(sc: &Scenario, trial: u64, filters: F) -> Self {
        if sc.links.is_fixed() {
            Self::fixed(filters, SensorFilter::step)
        } else {
            Self::links(sc, &sc.links, trial, filters)
        }
    }

    /// The link model `model` (see [`run_filters_links`]).
    pub fn links(sc: &Scenario, model: &LinkModel, trial: u64, mut filters: F) -> Self {
        let fs = filters.borrow_mut();
        for f in fs.iter_mut() {
            *f = f.clone().with_processing(model.processing);
        }
        let neighbors: Vec<Vec<usize>> = fs.iter().map(|f| f.neighbors().collect()).collect();
        let mut draws: Vec<Vec<_>> = vec![Vec::new(); fs.len()];
        for (i, nb) in neighbors.iter().enumerate() {
            for &j in nb {
                draws[j].push((i, model.draws(sc.seed, trial, &sc.system.delays, i, j)));
            }
        }
        let links = Some(Links { draws, inflight: Default::default() });
        TrialRunner { marks: Vec::new(), filters, neighbors, step: SensorFilter::step, links, k: 0 }
    }

    /// The number of sensors.
    pub fn n(&self) -> usize {
        self.neighbors.len()
    }

    /// The next step with the measurements `yk` of every sensor: every sensor's estimate and
    /// FDI test.
    pub fn step(&mut self, yk: &[Vec<f64>]) -> Result<StepEstimates, FilterError> {
        self.k += 1;
        let k = self.k;
        let filters = self.filters.borrow_mut();
        let n = filters.len();
        if let Some(l) = self.links.as_mut() {
            if let Some(arrivals) = l.inflight.remove(&k) {
                for (i, j, s, x) in arrivals {
                    filters[i].receive(j, s, x)?;
                }
            }
        }
        let mut xk = Vec::with_capacity(n);
        let mut sk = Vec::with_capacity(n);
        self.marks.clear();
        for (f, yi) in filters.iter_mut().zip(yk) {
            xk.push((self.step)(f, yi)?);
            sk.push(f.fdi_status());
            if self.links.is_none() {
                self.marks.push(f.degraded());
            }
        }
        match self.links.as_mut() {
            // xhat_j(k) travels with j's degraded mark of step k
            None => {
                for (j, nb) in self.neighbors.iter().enumerate() {
                    for &i in nb {
                        filters[i].deliver_marked(j, k as i64, xk[j], self.marks[j])?;
                    }
                }
            }
            Some(l) => {
                for (j, links) in l.draws.iter_mut().enumerate() {
                    for (i, d) in links.iter_mut() {
                        let fate = d.next_sample();
                        if !fate.dropped {
                            l.inflight.entry(k + 1 + fate.delay as u64).or_default().push((*i, j, k as i64, xk[j]));
                        }
                    }
                }
            }
        }
        Ok((xk, sk))
    }
}

/// Squared error averaged over sensors and the 6 states, per step.
pub fn mse_per_step(truth: &[Vector6<f64>], xhat: &[Vec<Vector6<f64>>]) -> Vec<f64> {
    truth
        .iter()
        .zip(xhat)
        .map(|(x, xs)| xs.iter().map(|e| (x - e).norm_squared()).sum::<f64>() / (6.0 * xs.len() as f64))
        .collect()
}

/// The results of one trial.
#[derive(Debug, Clone)]
pub struct TrialResult {
    pub inputs: TrialInputs,
    pub xhat: Vec<Vec<Vector6<f64>>>,
    pub mse: Vec<f64>,
}

/// Runs one trial of the distributed filter.
pub fn run_trial(
    sc: &Scenario,
    K: &[Matrix6<f64>],
    trial: u64,
    compensation: DelayCompensation,
) -> Result<TrialResult, FilterError> {
    let inputs = TrialInputs::generate(sc, trial);
    let mut filters = make_filters(sc, K, compensation);
    let xhat = run_trial_filters(sc, trial, &mut filters, &inputs.y)?.0;
    let mse = mse_per_step(&inputs.truth, &xhat);
    Ok(TrialResult { inputs, xhat, mse })
}

/// The 0.975 quantile of Student's t distribution with `dof` degrees of freedom: the factor of
/// a two-sided 95% interval of a mean estimated from `dof + 1` samples (statrs: the inverse of
/// the regularized incomplete beta function). NaN for `dof = 0`.
pub fn student_t975(dof: usize) -> f64 {
    use statrs::distribution::{ContinuousCDF, StudentsT};
    if dof == 0 {
        return f64::NAN;
    }
    StudentsT::new(0.0, 1.0, dof as f64).map_or(f64::NAN, |t| t.inverse_cdf(0.975))
}

/// Half-width of a 95% confidence interval of the mean of `v` (one value per Monte Carlo
/// trial): `t_{0.975, n-1} s / sqrt(n)` with the sample standard deviation `s` and Student's
/// quantile ([`student_t975`]). NaN for fewer than 2 values: one trial gives no interval.
pub fn ci95(v: &[f64]) -> f64 {
    let n = v.len() as f64;
    if v.len() < 2 {
        return f64::NAN;
    }
    let m = v.iter().sum::<f64>() / n;
    let var = v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1.0);
    student_t975(v.len() - 1) * (var / n).sqrt()
}

/// Mean of `v[from..]` (NaN when empty).
pub fn tail_mean(v: &[f64], from: usize) -> f64 {
    let mut m = TailMean::new(from);
    v.iter().for_each(|&x| m.push(x));
    m.mean()
}

/// [`tail_mean`] of a series given value by value (`v[0]`, `v[1]`, ...) without keeping it: the
/// same sum in the same order, so the same bits.
#[derive(Debug, Clone, Copy)]
pub struct TailMean {
    from: usize,
    next: usize,
    sum: f64,
    count: usize,
}

impl TailMean {
    /// The mean of the values from index `from` on.
    pub fn new(from: usize) -> Self {
        TailMean { from, next: 0, sum: 0.0, count: 0 }
    }

    /// The next value of the series.
    pub fn push(&mut self, v: f64) {
        if self.next >= self.from {
            self.sum += v;
            self.count += 1;
        }
        self.next += 1;
    }

    /// The mean so far (NaN before the window starts).
    pub fn mean(&self) -> f64 {
        match self.count {
            0 => f64::NAN,
            c => self.sum / c as f64,
        }
    }
}

/// Index of the first step of the steady-state window: the last half of the steps `1..=steps`.
pub fn steady_state_start(steps: u64) -> usize {
    (steps as usize).div_ceil(2) + 1
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::math::analysis::ClosedLoop;
    use crate::math::gain::tuned;
    use crate::run::scenario::{Overrides, Scenario};

    /// Student's 0.975 quantile against the printed tables (3 decimals) and the normal limit.
    #[test]
    fn student_t975_matches_the_table_values() {
        for (dof, table) in [(1, 12.706), (3, 3.182), (9, 2.262), (29, 2.045), (1_000_000, 1.960)] {
            let t = student_t975(dof);
            assert!((t - table).abs() < 5e-4, "t_0.975,{dof} = {t}, table {table}");
        }
        assert!(student_t975(0).is_nan());
    }

    /// The interval is `t_{0.975,n-1} s / sqrt(n)`: for the values 1, 2, 3, 4 (mean 2.5, sample
    /// variance 5/3) that is 3.182 * sqrt(5/12); one value gives none.
    #[test]
    fn ci95_is_student_t_times_the_standard_error() {
        let ci = ci95(&[1.0, 2.0, 3.0, 4.0]);
        assert!((ci - 3.182446305284263 * (5.0f64 / 12.0).sqrt()).abs() < 1e-6, "{ci}");
        assert!(ci95(&[1.0]).is_nan());
    }

    fn noise_free(delays: &str) -> Scenario {
        let mut sc =
            Scenario::load(None, &Overrides { delays: Some(delays.parse().unwrap()), ..Default::default() }).unwrap();
        sc.system.model.sigma_q = 0.0;
        sc.system.sigma_r = 0.0;
        sc
    }

    /// The empirical decay rate of the noise-free error over a window where the slowest mode
    /// dominates and the error is still far above the rounding floor.
    fn decay_rate(mse: &[f64]) -> f64 {
        let e: Vec<f64> = mse.iter().map(|m| m.sqrt()).collect();
        let a = e.iter().position(|&v| v < 1e-3 * e[1]).unwrap();
        let b = e.iter().position(|&v| v < 1e-9 * e[1]).unwrap();
        assert!(b > a + 20, "window {a}..{b}");
        (e[b] / e[a]).powf(1.0 / (b - a) as f64)
    }

    fn with_links(variation: &str, processing: &str, drop: f64, steps: u64) -> Scenario {
        let ov = Overrides {
            steps: Some(steps),
            variation: Some(variation.parse().unwrap()),
            processing: Some(processing.parse().unwrap()),
            drop: Some(drop),
            ..Default::default()
        };
        Scenario::load(None, &ov).unwrap()
    }

    /// The link model's filter straight from its definition (`crate::run::link_model` docs), as an
    /// independent check of [`run_filters_links`]: every fate drawn first, `s*(k)` found by a
    /// scan over every stamp, `F^(k - s*)` by repeated products, the correction
    /// `K_i H_i^T (y - H_i prior)` by plain matrix algebra.
    fn by_definition(sc: &Scenario, K: &[Matrix6<f64>], trial: u64, y: &[Vec<Vec<f64>>]) -> Estimates {
        use crate::math::model::mat_pow;
        use crate::run::link_model::Processing;
        let (n, steps, F) = (sc.n(), y.len(), sc.system.F());
        let fates: Vec<Vec<Vec<_>>> = (0..n)
            .map(|i| {
                sc.system
                    .graph
                    .neighbors(i)
                    .iter()
                    .map(|&j| {
                        let mut d = sc.links.draws(sc.seed, trial, &sc.system.delays, i, j);
                        std::iter::once(None).chain((1..=steps).map(|_| Some(d.next_sample()))).collect()
                    })
                    .collect()
            })
            .collect();
        let mut x = vec![vec![sc.system.xhat_0; n]];
        for k in 1..=steps {
            let mut xk = Vec::new();
            for i in 0..n {
                let mut prior = F * x[k - 1][i] * sc.system.W[(i, i)];
                for (l, &j) in sc.system.graph.neighbors(i).iter().enumerate() {
                    let due = crate::math::network::due_stamp(k as u64, sc.system.delays.tau(i, j));
                    let ok = |s: usize| {
                        let f: crate::run::link_model::SampleFate = fates[i][l][s].unwrap();
                        !f.dropped
                            && match sc.links.processing {
                                Processing::Hold => s as i64 <= due,
                                Processing::OnArrival => s + 1 + f.delay <= k,
                            }
                    };
                    let s = (1..k).rev().find(|&s| ok(s)).map(|s| s as i64).unwrap_or(due.min(0));
                    let xj = if s <= 0 { sc.system.xhat_0 } else { x[s as usize][j] };
                    prior += mat_pow(&F, (k as i64 - s) as usize) * xj * sc.system.W[(i, j)];
                }
                let H = nalgebra::DMatrix::from_fn(sc.system.H[i].nrows(), 6, |r, c| sc.system.H[i][(r, c)]);
                let innov = nalgebra::DVector::from_column_slice(&y[k - 1][i])
                    - &H * nalgebra::DVector::from_column_slice(prior.as_slice());
                let Kd = nalgebra::DMatrix::from_fn(6, 6, |r, c| K[i][(r, c)]);
                let corr = Kd * H.transpose() * innov;
                xk.push(prior + Vector6::from_column_slice(corr.as_slice()));
            }
            x.push(xk);
        }
        x
    }

    /// The paper's rule: with hold and no loss, any delay variation gives exactly the
    /// fixed-delay filter with the delays taubar_ij, bit for bit (every sample has arrived when
    /// it is due). Also with a lower bound tau_min > 0.
    #[test]
    fn hold_without_loss_is_the_fixed_delay_filter_bit_for_bit() {
        for (variation, tau_min) in [("uniform", 0), ("uniform", 7), ("bursty", 0)] {
            let mut sc = with_links(variation, "hold", 0.0, 400);
            sc.links.tau_min = tau_min;
            assert!(!sc.links.is_fixed());
            let K = sc.read_gains_file().unwrap().K;
            let inputs = TrialInputs::generate(&sc, 3);
            let fixed =
                run_filters_fdi(&mut make_filters(&sc, &K, DelayCompensation::Exact), &inputs.y, sc.system.xhat_0);
            let linked = run_trial_filters(&sc, 3, &mut make_filters(&sc, &K, DelayCompensation::Exact), &inputs.y);
            assert_eq!(linked.unwrap().0, fixed.unwrap().0, "{variation}, tau_min {tau_min}");
        }
    }

    /// On-arrival with fixed delays (forced through the link-model path) is the fixed-delay
    /// filter too: the freshest sample to have arrived is always the one of stamp k-1-tau.
    #[test]
    fn on_arrival_with_fixed_delays_is_the_fixed_delay_filter() {
        let sc = with_links("fixed", "on-arrival", 0.0, 300);
        let K = sc.read_gains_file().unwrap().K;
        let inputs = TrialInputs::generate(&sc, 0);
        let fixed = run_filters_fdi(&mut make_filters(&sc, &K, DelayCompensation::Exact), &inputs.y, sc.system.xhat_0);
        let mut f = make_filters(&sc, &K, DelayCompensation::Exact);
        let linked = run_filters_links(&sc, &sc.links, 0, &mut f, &inputs.y);
        assert_eq!(linked.unwrap().0, fixed.unwrap().0);
    }

    /// Both rules with delay variation and drops (independent and bursty) against the filter
    /// computed from the definition; they differ from the fixed-delay run and from each other.
    #[test]
    fn link_model_filter_matches_its_definition() {
        let mut runs = Vec::new();
        for (variation, processing, drop_model) in [
            ("uniform", "hold", "independent"),
            ("uniform", "on-arrival", "independent"),
            ("bursty", "on-arrival", "bursty"),
            ("bursty", "hold", "bursty"),
        ] {
            let mut sc = with_links(variation, processing, 0.3, 300);
            sc.links.tau_min = 2;
            sc.links.drop_model = crate::run::link_model::DropModel::Independent;
            if drop_model == "bursty" {
                sc.links.drop_model = crate::run::link_model::DropModel::Bursty;
            }
            let K = sc.read_gains_file().unwrap().K;
            let inputs = TrialInputs::generate(&sc, 1);
            let got =
                run_trial_filters(&sc, 1, &mut make_filters(&sc, &K, DelayCompensation::Exact), &inputs.y).unwrap().0;
            let want = by_definition(&sc, &K, 1, &inputs.y);
            for (k, (a, b)) in got.iter().zip(&want).enumerate() {
                for (xa, xb) in a.iter().zip(b) {
                    let err = (xa - xb).amax();
                    assert!(err <= 1e-9 * (1.0 + xb.amax()), "{variation}/{processing}/{drop_model} step {k}: {err}");
                }
            }
            runs.push(got);
        }
        assert_ne!(runs[0], runs[1], "hold and on-arrival gave the same estimates");
        let sc = with_links("fixed", "hold", 0.0, 300);
        let K = sc.read_gains_file().unwrap().K;
        let inputs = TrialInputs::generate(&sc, 1);
        let fixed =
            run_filters(&mut make_filters(&sc, &K, DelayCompensation::Exact), &inputs.y, sc.system.xhat_0).unwrap();
        assert_ne!(runs[0], fixed, "drops under hold changed nothing");
    }

    /// Bit-for-bit equality of two runs' estimates (signed zeros included).
    fn same_bits(a: &Estimates, b: &Estimates) -> bool {
        a.len() == b.len()
            && a.iter().zip(b).all(|(xa, xb)| {
                xa.iter().zip(xb).all(|(u, v)| u.iter().zip(v.iter()).all(|(p, q)| p.to_bits() == q.to_bits()))
            })
    }

    /// The structured, allocation-free step gives the estimates, FDI tests and innovations of the
    /// unstructured reference step bit for bit: the paper scenario with a bias fault, FDI and a
    /// down-weight (marked estimates), the naive compensation, and a noise-free run from
    /// `xhat_0 = 0` whose exact zeros take the full-product fallback.
    #[test]
    fn structured_step_is_the_reference_step_bit_for_bit() {
        let ov = Overrides {
            steps: Some(600),
            faults: vec!["bias:2:200:400:3".into()],
            fdi: Some(true),
            ..Default::default()
        };
        let mut sc = Scenario::load(None, &ov).unwrap();
        sc.fdi.downweight = 0.5;
        let K = sc.read_gains_file().unwrap().K;
        let inputs = TrialInputs::generate(&sc, 3);
        for comp in [DelayCompensation::Exact, DelayCompensation::Naive] {
            let (a, sa) = run_filters_fdi(&mut make_filters(&sc, &K, comp), &inputs.y, sc.system.xhat_0).unwrap();
            let (b, sb) = run_filters_reference(&mut make_filters(&sc, &K, comp), &inputs.y, sc.system.xhat_0).unwrap();
            assert!(same_bits(&a, &b), "{comp:?}: estimates differ");
            assert_eq!(sa, sb, "{comp:?}: FDI tests differ");
            assert!(sa.iter().flatten().any(|s| s.is_some_and(|s| s.flagged)), "the fault was never flagged");
        }
        let mut zero = noise_free("constant:2");
        zero.steps = 50;
        zero.system.x_0 = Vector6::new(0.0, -0.0, 0.0, 0.0, 0.0, 0.0);
        zero.system.xhat_0 = Vector6::new(-0.0, 0.0, 0.0, 0.0, -0.0, 0.0);
        let inputs = TrialInputs::generate(&zero, 0);
        let a =
            run_filters(&mut make_filters(&zero, &K, DelayCompensation::Exact), &inputs.y, zero.system.xhat_0).unwrap();
        let b = run_filters_reference(
            &mut make_filters(&zero, &K, DelayCompensation::Exact),
            &inputs.y,
            zero.system.xhat_0,
        )
        .unwrap()
        .0;
        assert!(a.iter().flatten().flatten().any(|v| *v == 0.0), "no exact zero exercised");
        assert!(same_bits(&a, &b), "noise-free zeros differ");
    }

    /// The paper's LMI gains (the shipped file) on the default heterogeneous delays: the
    /// noise-free error decays to zero at the augmented spectral radius.
    #[test]
    fn noise_free_error_decays_with_paper_gains() {
        let mut sc = noise_free("uniform:20:3");
        sc.steps = 6000;
        let g = sc.read_gains_file().unwrap();
        let cl = ClosedLoop::new(sc.system.W.clone(), sc.system.F(), sc.system.Dbar.clone(), g.K.clone()).unwrap();
        let rho = cl.rho_augmented(&sc.system.delays).unwrap();
        let r = run_trial(&sc, &g.K, 0, DelayCompensation::Exact).unwrap();
        assert!(r.mse[6000] < 1e-20 * r.mse[1], "{} -> {}", r.mse[1], r.mse[6000]);
        let rate = decay_rate(&r.mse);
        assert!((rate - rho).abs() < 2e-3, "rate {rate} vs rho {rho}");
    }

    /// With zero noise and a stabilising gain the error decays to zero, and the decay rate seen
    /// equals the augmented spectral radius.
    #[test]
    fn noise_free_error_decays_at_augmented_rate() {
        for delays in ["zero", "constant:3", "uniform:5:9"] {
            let mut sc = noise_free(delays);
            sc.steps = 6000;
            let ws = [&sc.system.delays];
            let t = tuned::design(&sc.system.W, &sc.system.F(), &sc.system.Dbar, &ws, |_| {}).unwrap();
            let cl = ClosedLoop::new(sc.system.W.clone(), sc.system.F(), sc.system.Dbar.clone(), t.K.clone()).unwrap();
            let rho = cl.rho_augmented(&sc.system.delays).unwrap();
            assert!((rho - t.rho).abs() < 1e-12);
            assert!(rho < 1.0, "{delays}: rho {rho}");
            let r = run_trial(&sc, &t.K, 0, DelayCompensation::Exact).unwrap();
            let e: Vec<f64> = r.mse.iter().map(|m| m.sqrt()).collect();
            // error decays towards 0
            assert!(e[6000] < 1e-6 * e[1].max(1e-300) || e[6000] < 1e-12, "{delays}: {} -> {}", e[1], e[6000]);
            // empirical rate over a window where the slowest mode dominates and the error is still
            // far above the rounding floor
            let a = e.iter().position(|&v| v < 1e-3 * e[1]).unwrap();
            let b = e.iter().position(|&v| v < 1e-9 * e[1]).unwrap();
            assert!(b > a + 20, "{delays}: window {a}..{b}");
            let rate = (e[b] / e[a]).powf(1.0 / (b - a) as f64);
            assert!((rate - rho).abs() < 2e-3, "{delays}: rate {rate} vs rho {rho}");
        }
    }
}
