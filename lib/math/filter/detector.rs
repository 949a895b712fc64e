//! The run-time half of the local fault detection and isolation: one sensor's tests
//! ([`SensorTest`]) and the [`Detector`] that runs them on its innovations, step by step. The
//! per-step filter needs only this; the design-time half (the thresholds from the predicted
//! innovation covariances, the certificates of the isolated loops) is [`crate::math::fdi`].

use std::collections::VecDeque;

use nalgebra::DMatrix;

/// For `p + window` steps after a neighbour's estimate marked degraded was last in the prior,
/// a new flag needs the statistic above this multiple of its threshold ([`Detector::update`]).
/// Measured on paper.toml (docs/fdi.md): the alarms a neighbour's isolation sets off reach at
/// most 2.6 times the threshold, 90 % of them below 1.5, while a bias or noise fault of
/// 5 sigma_r peaks above 1.6 times it within 15 steps.
pub const NEIGHBOUR_ALARM_FACTOR: f64 = 1.5;

/// While the prior holds a neighbour's estimate marked degraded (that neighbour's skipped
/// corrections, extrapolated over `tau_ij + 1` steps), a new flag needs the statistic above
/// this multiple of its threshold. On paper.toml sensor 3's alarms set off by sensor 4's
/// isolation came at these steps (8 to 13 steps after sensor 4's onset, `tau_34 = 7`) and
/// peaked at 1.5-2.6 times the threshold (docs/fdi.md, Calibration).
pub const NEIGHBOUR_MARKED_FACTOR: f64 = 2.0;

/// One sensor's test: `S_i^-1` and the threshold `gamma_i`.
#[derive(Debug, Clone)]
pub struct SensorTest {
    /// The whitening predictor `A_1 .. A_p` (empty: no whitening); `S_inv` and the thresholds
    /// are then those of `e_i`.
    pub predictor: Vec<DMatrix<f64>>,
    /// With whitening, the windowed NIS of the raw innovations beside it (see [`crate::math::fdi`]).
    pub level: Option<LevelTest>,
    pub S_inv: DMatrix<f64>,
    /// `gamma_i`.
    pub threshold: f64,
    /// Satterthwaite scale `g` and dof `h` of the windowed statistic.
    pub scale: f64,
    pub dof: f64,
    pub window: usize,
    pub warmup: u64,
    pub hold: u64,
    /// The linear tests (bias, jump) that are on.
    pub linear: Vec<LinearTest>,
}

/// The windowed NIS of the raw innovations, `sum_{a<L} iota^T S^-1 iota`, against its
/// exact threshold: run beside the whitened test, it holds the flag under a persistent bias, which
/// the whitening predictor learns away after about `p` steps. It raises a flag only while the
/// whitened test rests after one.
#[derive(Debug, Clone)]
pub struct LevelTest {
    pub S_inv: DMatrix<f64>,
    pub threshold: f64,
}

/// A test on a linear combination of the recent innovations: `s_i(k) = sum_a c_a iota_i(k-a)`,
/// `z_i(k) = s^T V_i^-1 s` with `V_i = sum_{a,b} c_a c_b C_i(b-a)` (`C_i(-d) = C_i(d)^T`),
/// exactly chi-square with `m_i` dof for Gaussian innovations, against `chi2_inv(1 - p, m_i)`.
/// Bias test: `c = (1, .., 1)` (`M` ones); jump test: `J` ones then `J` minus ones (a change of
/// the innovation's mean, blind to a slowly varying prior error).
#[derive(Debug, Clone)]
pub struct LinearTest {
    pub coeffs: Vec<f64>,
    pub V_inv: DMatrix<f64>,
    pub threshold: f64,
}

/// The result of one step's test.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FdiStatus {
    /// `t_i(k)`.
    pub statistic: f64,
    /// `gamma_i`.
    pub threshold: f64,
    /// Flagged (and so isolated) at this step.
    pub flagged: bool,
}

/// One sensor's running test (state carried from step to step).
#[derive(Debug, Clone)]
pub struct Detector {
    test: SensorTest,
    /// The last `p` raw innovations, newest first, for the whitening predictor.
    history: VecDeque<DMatrix<f64>>,
    /// The level test's window of raw nis.
    level_window: VecDeque<f64>,
    /// `e_i(k)`, and the steps in a row the predictor has had its `p` past innovations.
    white: DMatrix<f64>,
    fresh: usize,
    window: VecDeque<f64>,
    /// The recent innovations, newest first, for the linear tests.
    recent: VecDeque<DMatrix<f64>>,
    sum: f64,
    flagged: bool,
    below: u64,
    /// Steps since the prior last used a neighbour estimate marked degraded.
    since_marked: u64,
}

impl Detector {
    pub fn new(test: SensorTest) -> Self {
        let recent = VecDeque::with_capacity(test.linear.iter().map(|t| t.coeffs.len()).max().unwrap_or(0) + 1);
        Detector {
            history: VecDeque::with_capacity(test.predictor.len() + 1),
            level_window: VecDeque::with_capacity(test.window + 1),
            white: DMatrix::zeros(test.S_inv.nrows(), 1),
            fresh: 0,
            window: VecDeque::with_capacity(test.window),
            recent,
            test,
            sum: 0.0,
            flagged: false,
            below: 0,
            since_marked: u64::MAX,
        }
    }

    pub fn flagged(&self) -> bool {
        self.flagged
    }

    /// Tests the innovation `iota_i(k)` of step `k`; `neighbour_marked`: the prior of this step
    /// used a neighbour's estimate marked degraded. A neighbour's isolation leaves this sensor's
    /// prior worse for a while and so its innovations larger: while such an estimate is in the
    /// prior a flag is raised only above [`NEIGHBOUR_MARKED_FACTOR`] times the threshold, and
    /// for `p + window` steps after (the re-arm time of the whitened test) only above
    /// [`NEIGHBOUR_ALARM_FACTOR`] times it, so that one sensor's alarm does not set off its
    /// neighbours' while a large fault still shows. A flag already raised is held as usual.
    pub fn update(&mut self, k: u64, iota_raw: &DMatrix<f64>, neighbour_marked: bool) -> FdiStatus {
        let p = self.test.predictor.len();
        self.since_marked = if neighbour_marked { 0 } else { self.since_marked.saturating_add(1) };
        let quiet = self.since_marked >= (p + self.test.window) as u64;
        // e_i(k) = iota_i(k) - sum_l A_l iota_i(k-l); the whitened test is armed once the
        // predictor has held its p past innovations for a whole window
        if p > 0 {
            self.white.copy_from(iota_raw);
            for (A, past) in self.test.predictor.iter().zip(&self.history) {
                self.white.gemm(-1.0, A, past, 1.0);
            }
            self.fresh = if self.history.len() == p { self.fresh + 1 } else { 0 };
            if !self.flagged {
                let mut slot = if self.history.len() == p {
                    self.history.pop_back().unwrap_or_else(|| iota_raw.clone())
                } else {
                    iota_raw.clone()
                };
                slot.copy_from(iota_raw);
                self.history.push_front(slot);
            }
        }
        let iota = if p == 0 { iota_raw } else { &self.white };
        let nis = (iota.transpose() * &self.test.S_inv * iota)[0];
        self.window.push_back(nis);
        if self.window.len() > self.test.window {
            self.window.pop_front();
        }
        // summed afresh: no drift of a running sum, and the same bits in every process
        self.sum = self.window.iter().sum();
        let armed = k > self.test.warmup && self.window.len() == self.test.window;
        // while flagged, the whitened test rests (its predictor holds no faulty innovation) and the
        // level test holds the flag
        let armed_main = armed && (p == 0 || (!self.flagged && self.fresh >= self.test.window));
        let gate = if neighbour_marked {
            NEIGHBOUR_MARKED_FACTOR
        } else if quiet {
            1.0
        } else {
            NEIGHBOUR_ALARM_FACTOR
        };
        let mut over = armed_main && self.sum > gate * self.test.threshold;
        // the status shows the test nearer to (or further over) its threshold
        let (mut statistic, mut threshold) = (self.sum, self.test.threshold);
        if let Some(t) = &self.test.level {
            self.level_window.push_back((iota_raw.transpose() * &t.S_inv * iota_raw)[0]);
            if self.level_window.len() > self.test.window {
                self.level_window.pop_front();
            }
            let z: f64 = self.level_window.iter().sum();
            // it holds a flag, and raises one only while the whitened test rests after a flag (the
            // fault may go on when the flag clears); on its own it would raise alarms at a rate
            // its time-correlated statistic makes hard to calibrate
            let resting = self.fresh < self.test.window;
            over |= armed && (self.flagged || resting) && z > t.threshold;
            if !armed_main || z / t.threshold > statistic / threshold {
                (statistic, threshold) = (z, t.threshold);
            }
        }
        let keep = self.test.linear.iter().map(|t| t.coeffs.len()).max().unwrap_or(0);
        if keep > 0 {
            self.recent.push_front(iota.clone());
            self.recent.truncate(keep);
        }
        for t in &self.test.linear {
            if self.recent.len() < t.coeffs.len() {
                continue;
            }
            let mut s = DMatrix::zeros(iota.nrows(), 1);
            for (c, v) in t.coeffs.iter().zip(&self.recent) {
                s += v * *c;
            }
            let z = (s.transpose() * &t.V_inv * &s)[0];
            // on e_i they rest like the whitened test
            let fresh = p == 0 || (!self.flagged && self.fresh >= t.coeffs.len());
            if !(k > self.test.warmup && fresh) {
                continue;
            }
            over |= z > if self.flagged { 1.0 } else { gate } * t.threshold;
            if z / t.threshold > statistic / threshold {
                (statistic, threshold) = (z, t.threshold);
            }
        }
        if over {
            if !self.flagged {
                // the predictor starts afresh once the flag clears
                self.history.clear();
            }
            self.flagged = true;
            self.below = 0;
        } else if self.flagged {
            self.below += 1;
            if self.below >= self.test.hold.max(1) {
                self.flagged = false;
                self.below = 0;
            }
        }
        FdiStatus { statistic, threshold, flagged: self.flagged }
    }
}
