//! One sensor's delay-aware consensus filter (paper eq. 12-13, docs/design.md §3).
//!
//! At step `k = 1, 2, ...` sensor `i` computes
//!
//! ```text
//! prior_i(k) = w_ii F xhat_i(k-1) + sum_{j in N_i} w_ij F^(tau_ij+1) xhat_j(k-1-tau_ij)
//! xhat_i(k)  = prior_i(k) + K_i H_i^T (y_i(k) - H_i prior_i(k))
//! ```
//!
//! with the erratum of docs/design.md §3 (`k-1-tau`, not `k-tau`). Estimates stamped `m <= 0`
//! are the common initial estimate `xhat_0` (docs/design.md §2).
//!
//! With fault detection and isolation ([`crate::math::fdi`], optional) the filter tests its innovation
//! `y_i(k) - H_i prior_i(k)` before the correction and, while the test is flagged, skips it:
//! `xhat_i(k) = prior_i(k)`. Each estimate travels with its sender's degraded mark of the same
//! stamp, `d_j(k-1-tau_ij)` ([`SensorFilter::deliver_marked`]); with a down-weight fraction `d`
//! ([`SensorFilter::with_downweight`]) eq. (12) becomes
//!
//! ```text
//! prior_i(k) = (w_ii + sum_{j marked} d w_ij) F xhat_i(k-1) + sum_j (1 - d [j marked]) w_ij F^(tau_ij+1) xhat_j(k-1-tau_ij)
//! ```
//!
//! (the row of `W` stays stochastic; unmarked estimates, and `d = 0`, give eq. (12) bit for bit).
//!
//! Under a link model ([`crate::run::link_model`], [`SensorFilter::with_processing`]) the samples
//! are handed over as they arrive ([`SensorFilter::receive`], any order, some never) and the
//! neighbour term of eq. (12) becomes `w_ij F^(k - s*) xhat_j(s*)`, `s*` the stamp the
//! processing rule picks (`hold`: the newest received `<= k - 1 - tau_ij`; `on-arrival`: the
//! newest received; none: `min(0, k - 1 - tau_ij)`, i.e. `xhat_0`). With `s* = k - 1 - tau_ij` the
//! term is the fixed-delay one bit for bit (the same `F^(tau_ij + 1)`).
//!
//! With matrix consensus weights ([`SensorSpec::W`]) each link carries a `6 x 6`
//! block and eq. (12) becomes
//!
//! ```text
//! prior_i(k) = W_ii F xhat_i(k-1) + sum_{j in N_i} W_ij F^(tau_ij+1) xhat_j(k-1-tau_ij),   sum_j W_ij = I
//! ```
//!
//! (a degraded mark moves `d W_ij` to `W_ii`; under a link model the neighbour term is
//! `W_ij F^(k - s*) xhat_j(s*)`). The scalar weights keep their own arithmetic: a filter without
//! matrix weights computes what it computed before, bit for bit.
//!
//! [`SensorFilter`] is free of global state and I/O: the in-process simulator and the
//! `sensor-node` process both feed it with [`SensorFilter::deliver`] and advance it with
//! [`SensorFilter::step`].

pub mod detector;

use std::collections::{BTreeMap, VecDeque};

use nalgebra::{DMatrix, Matrix6, Vector6};
use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::math::filter::detector::{Detector, FdiStatus};
use crate::math::model::{mat_pow, transition_powers};
use crate::math::network::due_stamp;

/// What the receiver does with the samples that have arrived.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum Processing {
    /// The paper's: the sample of stamp `k - 1 - taubar_ij`.
    #[default]
    Hold,
    /// The freshest sample that has arrived.
    OnArrival,
}

impl Processing {
    pub fn as_str(&self) -> &'static str {
        match self {
            Processing::Hold => "hold",
            Processing::OnArrival => "on-arrival",
        }
    }
}

/// A filter step could not run, or a delivered estimate was refused.
#[derive(Debug, Error, PartialEq)]
pub enum FilterError {
    #[error("sensor {sensor}: received an estimate from {from}, which is not a neighbour")]
    UnknownNeighbor { sensor: usize, from: usize },
    #[error("sensor {sensor}: estimate from {from} stamped {stamp} arrived after stamp {last} (out of order)")]
    OutOfOrder { sensor: usize, from: usize, stamp: i64, last: i64 },
    #[error("sensor {sensor}: step {step} needs the estimate of {from} stamped {stamp}, which has not arrived")]
    Missing { sensor: usize, step: u64, from: usize, stamp: i64 },
    #[error("sensor {sensor}: measurement has {got} values, expected {expected} (one per neighbour)")]
    MeasurementShape { sensor: usize, expected: usize, got: usize },
    #[error("sensor {sensor}: non-finite {what} at step {step}")]
    NotFinite { sensor: usize, step: u64, what: &'static str },
    #[error("sensor {sensor}: more than {cap} estimates from {from} waiting; the link delay is exceeded")]
    Overflow { sensor: usize, from: usize, cap: usize },
}

/// How a delayed neighbour estimate is brought to the current step.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DelayCompensation {
    /// `F^(tau_ij + 1)`: the paper's eq. (12).
    Exact,
    /// `F` as if the estimate were current: the naive baseline.
    Naive,
}

/// One incoming link `j -> i` as the filter sees it.
#[derive(Debug, Clone)]
struct Link {
    from: usize,
    w: f64,
    tau: usize,
    /// `F^(tau+1)` (or `F` for the naive baseline).
    Phi: Matrix6<f64>,
    /// Its offsets when it has the constant-velocity structure ([`ncv_offsets`]).
    Phi_ncv: Option<[f64; 3]>,
    /// The estimate and weight this step uses (scratch of [`SensorFilter::step`]).
    due: (Vector6<f64>, f64),
    /// Pending estimates with their sender's degraded mark, stamps strictly increasing.
    buffer: VecDeque<(i64, Vector6<f64>, bool)>,
    last_stamp: i64,
    /// Link model: samples received and not yet used, by stamp.
    arrived: BTreeMap<i64, Vector6<f64>>,
    /// Link model: the sample the last step used (stamp >= 1).
    held: Option<(i64, Vector6<f64>)>,
}

/// Everything that defines one sensor's filter.
#[derive(Debug, Clone)]
pub struct SensorSpec {
    pub id: usize,
    /// Transition matrix `F` of the target model.
    pub F: Matrix6<f64>,
    /// Self weight `w_ii`.
    pub w_ii: f64,
    /// Incoming links `(j, w_ij, tau_ij)`, in the order of the rows of `H`.
    pub links: Vec<(usize, f64, usize)>,
    /// `H_i`, one row per neighbour (eq. 7).
    pub H: DMatrix<f64>,
    /// Gain `K_i`.
    pub K: Matrix6<f64>,
    /// Common initial estimate `xhat_0`.
    pub xhat_0: Vector6<f64>,
    pub compensation: DelayCompensation,
    /// Matrix consensus weights `[W_ii, W_ij for the links in order]` used instead of `w_ii` and
    /// the links' `w_ij` (module docs); `None`: the scalar weights.
    pub W: Option<Vec<Matrix6<f64>>>,
}

/// A sensor's matrix consensus weights (module docs).
#[derive(Debug, Clone)]
struct MatrixRow {
    /// `W_ii`.
    W_self: Matrix6<f64>,
    /// `W_ij`, in link order.
    W: Vec<Matrix6<f64>>,
}

/// The delay-aware consensus filter of one sensor (eq. 12-13).
#[derive(Debug, Clone)]
pub struct SensorFilter {
    id: usize,
    F: Matrix6<f64>,
    w_ii: f64,
    links: Vec<Link>,
    H: DMatrix<f64>,
    /// `K_i H_i^T` (6 x |N_i|), fixed.
    KHt: DMatrix<f64>,
    /// The columns of `K_i H_i^T`.
    KHt_cols: Vec<[f64; 6]>,
    /// The rows of `H_i`.
    H_rows: Vec<[f64; 6]>,
    /// The offsets of `F` ([`ncv_offsets`]).
    F_ncv: Option<[f64; 3]>,
    xhat_0: Vector6<f64>,
    xhat: Vector6<f64>,
    /// The step the next call to `step` computes.
    k: u64,
    /// Local fault detection and isolation, when enabled.
    fdi: Option<Detector>,
    /// The test of the last step.
    status: Option<FdiStatus>,
    /// Whether the prior of the current step used an estimate marked degraded (FDI: a
    /// neighbour's isolation explains an excursion of this sensor's innovations).
    used_marked: bool,
    /// The innovation of the last step.
    innovation: DMatrix<f64>,
    /// Link model: the receiver's processing rule (`None`: the fixed-delay protocol).
    processing: Option<Processing>,
    /// Link model: `F^0 ..= F^(max tau + 1)`, equal to [`mat_pow`] bit for bit.
    powers: Vec<Matrix6<f64>>,
    compensation: DelayCompensation,
    /// Fraction of a degraded neighbour's weight moved to `w_ii` (0: marks ignored).
    downweight: f64,
    /// Matrix consensus weights, when the spec has them.
    matrix: Option<MatrixRow>,
}

impl SensorFilter {
    pub fn new(spec: SensorSpec) -> Self {
        let links = spec
            .links
            .iter()
            .map(|&(from, w, tau)| {
                let p = match spec.compensation {
                    DelayCompensation::Exact => tau + 1,
                    DelayCompensation::Naive => 1,
                };
                let Phi = mat_pow(&spec.F, p);
                Link {
                    from,
                    w,
                    tau,
                    Phi,
                    Phi_ncv: ncv_offsets(&Phi),
                    due: (Vector6::zeros(), 0.0),
                    buffer: VecDeque::new(),
                    last_stamp: 0,
                    arrived: BTreeMap::new(),
                    held: None,
                }
            })
            .collect();
        let KHt = gain_times_h_transpose(&spec.K, &spec.H);
        let KHt_cols = (0..KHt.ncols()).map(|c| std::array::from_fn(|a| KHt[(a, c)])).collect();
        let H_rows = (0..spec.H.nrows()).map(|r| std::array::from_fn(|c| spec.H[(r, c)])).collect();
        let m = spec.H.nrows();
        let matrix = spec.W.as_ref().map(|W| MatrixRow {
            W_self: W.first().copied().unwrap_or_else(Matrix6::zeros),
            W: (0..spec.links.len()).map(|l| W.get(l + 1).copied().unwrap_or_else(Matrix6::zeros)).collect(),
        });
        SensorFilter {
            matrix,
            id: spec.id,
            F_ncv: ncv_offsets(&spec.F),
            KHt_cols,
            H_rows,
            F: spec.F,
            w_ii: spec.w_ii,
            links,
            H: spec.H,
            KHt,
            xhat_0: spec.xhat_0,
            xhat: spec.xhat_0,
            k: 1,
            fdi: None,
            status: None,
            used_marked: false,
            innovation: DMatrix::zeros(m, 1),
            processing: None,
            downweight: 0.0,
            powers: Vec::new(),
            compensation: spec.compensation,
        }
    }

    /// The same filter under a link model: samples come through [`SensorFilter::receive`] as
    /// they arrive and `processing` picks the one each step uses (module docs).
    pub fn with_processing(mut self, processing: Processing) -> Self {
        let max = self.links.iter().map(|l| l.tau).max().unwrap_or(0) + 1;
        self.powers = transition_powers(&self.F, max);
        self.processing = Some(processing);
        self
    }

    /// The processing rule of a link model, if any.
    pub fn processing(&self) -> Option<Processing> {
        self.processing
    }

    /// Link model: hands over a neighbour sample stamped `stamp` that has arrived for the next
    /// step. Samples may come in any order and some never; one older than the sample already in
    /// use is of no use and is ignored, as are stamps `<= 0` (they are `xhat_0`).
    pub fn receive(&mut self, from: usize, stamp: i64, xhat: Vector6<f64>) -> Result<(), FilterError> {
        let (sensor, k) = (self.id, self.k);
        let Some(link) = self.links.iter_mut().find(|l| l.from == from) else {
            return Err(FilterError::UnknownNeighbor { sensor, from });
        };
        if xhat.iter().any(|v| !v.is_finite()) {
            return Err(FilterError::NotFinite { sensor, step: k, what: "neighbour estimate" });
        }
        if stamp <= 0 || link.held.is_some_and(|(s, _)| stamp <= s) {
            return Ok(());
        }
        if stamp >= k as i64 {
            // computed at the end of step `stamp`: it cannot have arrived for step k <= stamp
            return Err(FilterError::OutOfOrder { sensor, from, stamp, last: k as i64 - 1 });
        }
        link.arrived.insert(stamp, xhat);
        Ok(())
    }

    /// `F^p` (from the table when it holds it, else [`mat_pow`]; the same bits either way).
    fn power(&self, p: usize) -> Matrix6<f64> {
        self.powers.get(p).copied().unwrap_or_else(|| mat_pow(&self.F, p))
    }

    /// Link model: the neighbour terms of eq. (12), `sum_j w_ij F^(k - s*) xhat_j(s*)` (with
    /// matrix weights `W_ij F^(k - s*) xhat_j(s*)`), added to
    /// `prior`; each link keeps the sample it used and forgets older ones.
    fn link_model_terms(&mut self, k: u64, processing: Processing, prior: &mut Vector6<f64>) {
        for l in 0..self.links.len() {
            let due = due_stamp(k, self.links[l].tau);
            let link = &mut self.links[l];
            let limit = match processing {
                Processing::Hold => due,
                Processing::OnArrival => i64::MAX,
            };
            if let Some((&s, &x)) = link.arrived.range(..=limit).next_back() {
                link.held = Some((s, x));
                link.arrived = link.arrived.split_off(&(s + 1));
            }
            let (s, xj) = link.held.unwrap_or((due.min(0), self.xhat_0));
            let w = link.w;
            let Phi = match self.compensation {
                DelayCompensation::Exact => self.power((k as i64 - s) as usize),
                DelayCompensation::Naive => self.F,
            };
            match &self.matrix {
                None => *prior += (Phi * xj) * w,
                Some(m) => *prior += m.W[l] * (Phi * xj),
            }
        }
    }

    /// The same filter with fault detection and isolation ([`crate::math::fdi`]).
    pub fn with_detector(mut self, d: Detector) -> Self {
        self.fdi = Some(d);
        self
    }

    /// The same filter moving the fraction `d` of a degraded neighbour's weight to its own.
    pub fn with_downweight(mut self, d: f64) -> Self {
        self.downweight = d;
        self
    }

    /// The FDI test of the last step (`None` without FDI or before the first step).
    pub fn fdi_status(&self) -> Option<FdiStatus> {
        self.status
    }

    /// Whether the estimate this sensor shares is degraded: its own measurement is isolated.
    pub fn degraded(&self) -> bool {
        self.fdi.as_ref().is_some_and(|d| d.flagged())
    }

    /// The innovation `y_i(k) - H_i prior_i(k)` of the last step (eq. 13; zeros before the first).
    pub fn innovation(&self) -> &DMatrix<f64> {
        &self.innovation
    }

    pub fn id(&self) -> usize {
        self.id
    }

    /// The step the next [`SensorFilter::step`] computes (starts at 1).
    pub fn next_step(&self) -> u64 {
        self.k
    }

    /// The newest estimate `xhat_i(k-1)`.
    pub fn estimate(&self) -> &Vector6<f64> {
        &self.xhat
    }

    /// Replaces the newest estimate `xhat_i(k-1)` with `xhat`: the next [`SensorFilter::step`]
    /// starts from it. A referee recomputes one step of another implementation of this sensor
    /// from the estimate that implementation published (`deploy::referee`).
    pub fn set_estimate(&mut self, xhat: Vector6<f64>) {
        self.xhat = xhat;
    }

    /// Neighbours in link order.
    pub fn neighbors(&self) -> impl Iterator<Item = usize> + '_ {
        self.links.iter().map(|l| l.from)
    }

    /// The stamp of `from`'s estimate that step `k` uses: `k - 1 - tau_ij` (docs/design.md §3).
    pub fn due_stamp(&self, k: u64, tau: usize) -> i64 {
        crate::math::network::due_stamp(k, tau)
    }

    /// Hands the filter a neighbour's estimate stamped `stamp` (the step it was computed at).
    /// Estimates stamped `<= 0` are ignored: by convention they are `xhat_0`.
    pub fn deliver(&mut self, from: usize, stamp: i64, xhat: Vector6<f64>) -> Result<(), FilterError> {
        self.deliver_marked(from, stamp, xhat, false)
    }

    /// [`SensorFilter::deliver`] with the sender's degraded mark of the same stamp.
    pub fn deliver_marked(
        &mut self,
        from: usize,
        stamp: i64,
        xhat: Vector6<f64>,
        degraded: bool,
    ) -> Result<(), FilterError> {
        let sensor = self.id;
        let k = self.k;
        let Some(link) = self.links.iter_mut().find(|l| l.from == from) else {
            return Err(FilterError::UnknownNeighbor { sensor, from });
        };
        if stamp <= 0 {
            return Ok(());
        }
        if stamp <= link.last_stamp {
            return Err(FilterError::OutOfOrder { sensor, from, stamp, last: link.last_stamp });
        }
        if xhat.iter().any(|v| !v.is_finite()) {
            return Err(FilterError::NotFinite { sensor, step: k, what: "neighbour estimate" });
        }
        let cap = link.tau + 2;
        if link.buffer.len() >= cap {
            return Err(FilterError::Overflow { sensor, from, cap });
        }
        link.last_stamp = stamp;
        link.buffer.push_back((stamp, xhat, degraded));
        Ok(())
    }

    /// The first neighbour whose estimate for the next step is missing, with the stamp needed.
    pub fn missing(&self) -> Option<(usize, i64)> {
        self.links.iter().find_map(|l| {
            let due = self.due_stamp(self.k, l.tau);
            let ok = due <= 0 || l.buffer.front().is_some_and(|&(s, _, _)| s == due);
            (!ok).then_some((l.from, due))
        })
    }

    /// One step of eq. (12)-(13) with the measurement `y_i(k)` (one value per neighbour, in
    /// link order). Consumes the neighbour estimates due at this step; on error nothing changes.
    ///
    /// `F x` and `F^(tau+1) x` use the block structure of the constant-velocity model
    /// ([`ncv_apply`]) and the step allocates nothing; the estimates are bit for bit those of
    /// [`SensorFilter::step_reference`] (the same sums in the same order, module docs).
    pub fn step(&mut self, y: &[f64]) -> Result<Vector6<f64>, FilterError> {
        self.check_step(y)?;
        let k = self.k;
        // eq. (12), with the erratum's index k-1-tau
        let mut prior;
        if let Some(p) = self.processing {
            prior = self.self_term(self.F * self.xhat);
            self.link_model_terms(k, p, &mut prior);
        } else if self.matrix.is_some() {
            prior = self.matrix_prior(k, true);
        } else {
            // a degraded estimate's weight moves to w_ii
            let mut w_self = self.w_ii;
            for l in &mut self.links {
                let due = due_stamp(k, l.tau);
                let popped = if due <= 0 { None } else { l.buffer.pop_front() };
                let (xj, marked) = match popped {
                    Some((_, x, d)) => (x, d),
                    None => (self.xhat_0, false),
                };
                self.used_marked |= marked;
                let moved = if marked { self.downweight * l.w } else { 0.0 };
                w_self += moved;
                l.due = (xj, l.w - moved);
            }
            prior = ncv_apply(&self.F, self.F_ncv, &self.xhat) * w_self;
            for l in &self.links {
                let (xj, w) = l.due;
                prior += ncv_apply(&l.Phi, l.Phi_ncv, &xj) * w;
            }
        }
        // eq. (13): the innovation in place; each row of H_i times the prior is summed over the
        // columns in order, as nalgebra's product does (the rows side by side)
        let m = y.len();
        let innovation = self.innovation.as_mut_slice();
        for (s, h) in innovation.iter_mut().zip(&self.H_rows) {
            *s = h[0] * prior[0];
        }
        for j in 1..6 {
            for (s, h) in innovation.iter_mut().zip(&self.H_rows) {
                *s += h[j] * prior[j];
            }
        }
        for (s, &yr) in innovation.iter_mut().zip(y) {
            *s = yr - *s;
        }
        // FDI: test the innovation; while flagged, the measurement is dropped (no correction)
        let isolate = match &mut self.fdi {
            Some(d) => {
                let st = d.update(k, &self.innovation, std::mem::take(&mut self.used_marked));
                self.status = Some(st);
                st.flagged
            }
            None => false,
        };
        let mut xhat = prior;
        if !isolate {
            // K_i H_i^T (y - H_i prior), summed over the columns in order as nalgebra's product does
            // (the 6 sums side by side; no neighbour: a zero correction, added as the product's
            // zeros were)
            let mut c = [0.0; 6];
            let innovation = self.innovation.as_slice();
            if m > 0 {
                let col = &self.KHt_cols[0];
                for a in 0..6 {
                    c[a] = col[a] * innovation[0];
                }
                for (col, &e) in self.KHt_cols[1..].iter().zip(&innovation[1..]) {
                    for a in 0..6 {
                        c[a] += col[a] * e;
                    }
                }
            }
            for a in 0..6 {
                xhat[a] += c[a];
            }
        }
        self.xhat = xhat;
        self.k += 1;
        Ok(xhat)
    }

    /// `w_ii Fx` (or `W_ii Fx` with matrix weights) for `Fx = F xhat_i(k-1)`.
    fn self_term(&self, Fx: Vector6<f64>) -> Vector6<f64> {
        match &self.matrix {
            None => Fx * self.w_ii,
            Some(m) => m.W_self * Fx,
        }
    }

    /// Eq. (12) with matrix weights under the fixed-delay protocol, consuming the estimates due
    /// at step `k`: `W_ii F xhat_i(k-1) + sum_j W_ij F^(tau_ij+1) xhat_j(k-1-tau_ij)`, a degraded
    /// estimate's `d W_ij` moved to `W_ii` (module docs). `structured`: `F x`, `F^(tau+1) x` by
    /// [`ncv_apply`] (the same bits as the full products).
    fn matrix_prior(&mut self, k: u64, structured: bool) -> Vector6<f64> {
        let Some(m) = &self.matrix else { return Vector6::zeros() };
        let apply = |Phi: &Matrix6<f64>, c: Option<[f64; 3]>, x: &Vector6<f64>| match structured {
            true => ncv_apply(Phi, c, x),
            false => Phi * x,
        };
        let mut W_self = m.W_self;
        for (l, Wl) in self.links.iter_mut().zip(&m.W) {
            let due = due_stamp(k, l.tau);
            let popped = if due <= 0 { None } else { l.buffer.pop_front() };
            let (xj, marked) = match popped {
                Some((_, x, d)) => (x, d),
                None => (self.xhat_0, false),
            };
            self.used_marked |= marked;
            // l.due.1: the factor of W_ij (1 - d for a marked estimate, else exactly 1)
            if marked && self.downweight != 0.0 {
                W_self += Wl * self.downweight;
                l.due = (xj, 1.0 - self.downweight);
            } else {
                l.due = (xj, 1.0);
            }
        }
        let mut prior = W_self * apply(&self.F, self.F_ncv, &self.xhat);
        for (l, Wl) in self.links.iter().zip(&m.W) {
            let (xj, f) = l.due;
            let t = Wl * apply(&l.Phi, l.Phi_ncv, &xj);
            prior += if f == 1.0 { t } else { t * f };
        }
        prior
    }

    /// The checks of a step (nothing changes when one fails).
    fn check_step(&self, y: &[f64]) -> Result<(), FilterError> {
        let (sensor, k) = (self.id, self.k);
        if y.len() != self.H.nrows() {
            return Err(FilterError::MeasurementShape { sensor, expected: self.H.nrows(), got: y.len() });
        }
        if y.iter().any(|v| !v.is_finite()) {
            return Err(FilterError::NotFinite { sensor, step: k, what: "measurement" });
        }
        if self.processing.is_none() {
            if let Some((from, stamp)) = self.missing() {
                return Err(FilterError::Missing { sensor, step: k, from, stamp });
            }
        }
        Ok(())
    }

    /// [`SensorFilter::step`] as first written: general 6x6 products `F x`, `F^(tau+1) x` and
    /// fresh matrices for the innovation and the correction at every step. Kept as the
    /// reference the structured step is tested against bit for bit and benchmarked beside
    /// (`delaytrack bench --case simulate`).
    pub fn step_reference(&mut self, y: &[f64]) -> Result<Vector6<f64>, FilterError> {
        self.check_step(y)?;
        let k = self.k;
        let mut prior;
        if let Some(p) = self.processing {
            prior = self.self_term(self.F * self.xhat);
            self.link_model_terms(k, p, &mut prior);
        } else if self.matrix.is_some() {
            prior = self.matrix_prior(k, false);
        } else {
            let mut due_x = Vec::with_capacity(self.links.len());
            let mut w_self = self.w_ii;
            for l in &mut self.links {
                let due = due_stamp(k, l.tau);
                let popped = if due <= 0 { None } else { l.buffer.pop_front() };
                let (xj, marked) = match popped {
                    Some((_, x, d)) => (x, d),
                    None => (self.xhat_0, false),
                };
                self.used_marked |= marked;
                let moved = if marked { self.downweight * l.w } else { 0.0 };
                w_self += moved;
                due_x.push((xj, l.w - moved));
            }
            prior = (self.F * self.xhat) * w_self;
            for (l, (xj, w)) in self.links.iter().zip(due_x) {
                prior += (l.Phi * xj) * w;
            }
        }
        let mut innovation = DMatrix::<f64>::zeros(y.len(), 1);
        for (r, &yr) in y.iter().enumerate() {
            innovation[r] = yr - (self.H.row(r) * prior)[0];
        }
        let isolate = match &mut self.fdi {
            Some(d) => {
                let st = d.update(k, &innovation, std::mem::take(&mut self.used_marked));
                self.status = Some(st);
                st.flagged
            }
            None => false,
        };
        let mut xhat = prior;
        if !isolate {
            let correction = &self.KHt * &innovation;
            for a in 0..6 {
                xhat[a] += correction[a];
            }
        }
        self.innovation = innovation;
        self.xhat = xhat;
        self.k += 1;
        Ok(xhat)
    }
}

/// `K_i H_i^T` (6 x |N_i|), each entry summed over the 6 states in order: the matrix the
/// filter's correction uses, bit for bit (an external node is given it, `deploy::external`).
pub fn gain_times_h_transpose(K: &Matrix6<f64>, H: &DMatrix<f64>) -> DMatrix<f64> {
    DMatrix::from_fn(6, H.nrows(), |r, c| (0..6).map(|a| K[(r, a)] * H[(c, a)]).sum())
}

/// The offsets `c` when `Phi = [I, diag(c); 0, I]` entry for entry, the form of every power
/// `F^n = [I, nT I; 0, I]` of the constant-velocity model (eq. 2); `None` for any other matrix.
pub fn ncv_offsets(Phi: &Matrix6<f64>) -> Option<[f64; 3]> {
    for r in 0..6 {
        for c in 0..6 {
            let want = if r == c { 1.0 } else { 0.0 };
            if !(r < 3 && c == r + 3) && Phi[(r, c)] != want {
                return None;
            }
        }
    }
    let c = [Phi[(0, 3)], Phi[(1, 4)], Phi[(2, 5)]];
    c.iter().all(|v| v.is_finite()).then_some(c)
}

/// `Phi x` for `Phi = [I, diag(c); 0, I]` ([`ncv_offsets`]) as the scaled add
/// `(p + c v, v)`: 3 products instead of 36.
///
/// The same bits as nalgebra's `Phi * x`, which sums `Phi[(r, j)] x_j` over `j` in order: the
/// other terms are `0 x_j = +-0`, and adding a signed zero to a non-zero partial sum changes
/// nothing, so every non-zero entry is `x_r + c x_(r+3)` (or `x_r`) rounded once, as here. Only
/// the sign of an exact zero could differ; if an entry is zero, the product is taken in full.
#[inline(always)]
pub fn ncv_apply(Phi: &Matrix6<f64>, offsets: Option<[f64; 3]>, x: &Vector6<f64>) -> Vector6<f64> {
    if let Some(c) = offsets {
        let y = Vector6::new(x[0] + c[0] * x[3], x[1] + c[1] * x[4], x[2] + c[2] * x[5], x[3], x[4], x[5]);
        if y.iter().all(|&v| v != 0.0) {
            return y;
        }
    }
    Phi * x
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::math::model::{MotionModel, Ncv};

    fn two_sensor(tau01: usize, tau10: usize, K: Matrix6<f64>) -> [SensorFilter; 2] {
        let F = Ncv { T: 1.0, sigma_q: 0.0 }.F();
        let xhat_0 = Vector6::zeros();
        let H0 = DMatrix::from_row_slice(1, 6, &[1.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
        let H1 = DMatrix::from_row_slice(1, 6, &[-1.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
        let mk = |id, from, tau, H| {
            SensorFilter::new(SensorSpec {
                id,
                F,
                w_ii: 0.5,
                links: vec![(from, 0.5, tau)],
                H,
                K,
                xhat_0,
                compensation: DelayCompensation::Exact,
                W: None,
            })
        };
        [mk(0, 1, tau01, H0), mk(1, 0, tau10, H1)]
    }

    /// Hand-computed two-sensor case: with K = 0, tau_01 = 2, F = [[1,1],[0,1]] per axis, the
    /// prior of sensor 0 at step k uses xhat_1(k-3) pushed by F^3. Sensor 1 holds x0 = (0,..,
    /// v=1) style states we set by delivering hand-made estimates.
    #[test]
    fn delay_index_is_k_minus_1_minus_tau() {
        let [mut s0, _] = two_sensor(2, 0, Matrix6::zeros());
        // step 1, 2, 3 use stamps -2, -1, 0 -> xhat_0 = 0: prior stays 0
        for _ in 0..3 {
            assert_eq!(s0.step(&[0.0]).unwrap(), Vector6::zeros());
        }
        // deliver stamps 1..=2 from sensor 1: position 10*stamp, velocity 1
        for m in 1..=2 {
            s0.deliver(1, m, Vector6::new(10.0 * m as f64, 0.0, 0.0, 1.0, 0.0, 0.0)).unwrap();
        }
        // step 4 needs stamp 4-1-2 = 1: prior = 0.5 F xhat_0(3) + 0.5 F^3 (10, v=1) = 0.5 (13, v=1)
        let x4 = s0.step(&[0.0]).unwrap();
        assert_eq!(x4[0], 6.5);
        assert_eq!(x4[3], 0.5);
        // step 5 needs stamp 2: 0.5 F x4 + 0.5 F^3 (20, v=1) = 0.5 (7.0) + 0.5 (23) ; v = 0.25+0.5
        let x5 = s0.step(&[0.0]).unwrap();
        assert_eq!(x5[0], 0.5 * (6.5 + 0.5) + 0.5 * 23.0);
        assert_eq!(x5[3], 0.5 * 0.5 + 0.5);
        // step 6 needs stamp 3, not delivered
        assert_eq!(s0.step(&[0.0]), Err(FilterError::Missing { sensor: 0, step: 6, from: 1, stamp: 3 }));
    }

    #[test]
    fn deliver_rejects_bad_samples() {
        let [mut s0, _] = two_sensor(1, 0, Matrix6::zeros());
        let x = Vector6::zeros();
        assert!(matches!(s0.deliver(5, 1, x), Err(FilterError::UnknownNeighbor { .. })));
        s0.deliver(1, 2, x).unwrap();
        assert!(matches!(s0.deliver(1, 1, x), Err(FilterError::OutOfOrder { .. })));
        let [mut s0, _] = two_sensor(0, 0, Matrix6::zeros());
        s0.step(&[0.0]).unwrap();
        assert!(matches!(s0.step(&[0.0]), Err(FilterError::Missing { stamp: 1, .. })));
        for m in 1..=2 {
            s0.deliver(1, m, x).unwrap();
        }
        assert!(matches!(s0.deliver(1, 4, x), Err(FilterError::Overflow { cap: 2, .. })));
        assert!(matches!(s0.step(&[f64::NAN]), Err(FilterError::NotFinite { .. })));
        assert!(matches!(s0.step(&[0.0, 1.0]), Err(FilterError::MeasurementShape { .. })));
    }

    /// A marked estimate is down-weighted at the step it is due and only then: with d = 0.5 and
    /// w_ii = w_01 = 0.5, step 3 (tau 1, stamp 1, marked) uses 0.75 F xhat_0(2) + 0.25 F^2 xhat_1(1);
    /// step 4 (stamp 2, unmarked) uses 0.5 / 0.5 again; with d = 0 the mark changes nothing.
    #[test]
    fn degraded_mark_moves_weight_to_self_when_due() {
        let [s0, _] = two_sensor(1, 0, Matrix6::zeros());
        let mut s0 = s0.with_downweight(0.5);
        let v = |p: f64| Vector6::new(p, 0.0, 0.0, 0.0, 0.0, 0.0);
        s0.deliver_marked(1, 1, v(8.0), true).unwrap();
        s0.deliver_marked(1, 2, v(16.0), false).unwrap();
        // steps 1, 2 use stamps -1, 0: xhat_0 = 0 (and the marked estimate waits)
        assert_eq!(s0.step(&[0.0]).unwrap(), Vector6::zeros());
        assert_eq!(s0.step(&[0.0]).unwrap(), Vector6::zeros());
        assert_eq!(s0.step(&[0.0]).unwrap(), v(0.25 * 8.0)); // 0.75 * 0 + 0.25 * 8
        assert_eq!(s0.step(&[0.0]).unwrap(), v(0.5 * 2.0 + 0.5 * 16.0));
        let [mut plain, _] = two_sensor(1, 0, Matrix6::zeros());
        plain.deliver_marked(1, 1, v(8.0), true).unwrap();
        plain.step(&[0.0]).unwrap();
        plain.step(&[0.0]).unwrap();
        assert_eq!(plain.step(&[0.0]).unwrap(), v(0.5 * 8.0));
    }

    /// `ncv_apply` is nalgebra's `Phi * x` bit for bit for the powers `F^n` of the NCV model
    /// (T = 0.1, whose offsets are sums of 0.1 and not exactly n/10), over random states with
    /// exact and negative zeros mixed in; and a matrix without the structure is not taken for one.
    #[test]
    fn ncv_apply_is_the_full_product_bit_for_bit() {
        use rand::{RngExt, SeedableRng};
        let F = Ncv { T: 0.1, sigma_q: 0.0 }.F();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
        for n in 0..25 {
            let Phi = mat_pow(&F, n);
            let c = ncv_offsets(&Phi).expect("F^n has the NCV structure");
            for _ in 0..400 {
                let x = Vector6::from_fn(|_, _| match rng.random_range(0..4) {
                    0 => 0.0,
                    1 => -0.0,
                    _ => rng.random_range(-1e3..1e3),
                });
                let (a, b) = (ncv_apply(&Phi, Some(c), &x), Phi * x);
                assert!(a.iter().zip(b.iter()).all(|(p, q)| p.to_bits() == q.to_bits()), "n {n}: {a} vs {b}");
            }
        }
        let mut G = F;
        G[(3, 0)] = 1e-300;
        assert_eq!(ncv_offsets(&G), None);
        G = F;
        G[(1, 4)] = 0.0;
        assert_eq!(ncv_offsets(&G), Some([0.1, 0.0, 0.1]));
    }

    /// The correction term is K_i H_i^T (y - H_i prior), computed by hand for one step.
    #[test]
    fn correction_matches_eq13() {
        let mut K = Matrix6::zeros();
        K[(0, 0)] = 0.25;
        K[(3, 0)] = 0.125;
        let [mut s0, _] = two_sensor(0, 0, K);
        // step 1: prior = 0 (xhat_0 = 0); y = 2: innovation 2, H^T = e_0
        let x1 = s0.step(&[2.0]).unwrap();
        assert_eq!(x1[0], 0.5);
        assert_eq!(x1[3], 0.25);
    }
}
