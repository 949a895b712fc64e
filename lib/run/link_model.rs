//! Link models: per-sample delay variation, packet loss and the receiver's processing rule
//! (paper section II, "The Time-Delay Model", last paragraph; docs/design.md §2-§3).
//!
//! Every directed link `j -> i` has the bound `taubar_ij`, the scenario's delay of that link
//! (`Delays::tau(i, j)`), and a lower bound `tau_min_ij = min(links.tau_min, taubar_ij)`. The
//! sample `xhat_j(s)` sent at the end of step `s` is given a delay `d_s` and a drop flag:
//!
//! - `fixed`: `d_s = taubar_ij` (the fixed-delay protocol of eq. 12);
//! - `uniform`: `d_s` uniform on `tau_min_ij..=taubar_ij`;
//! - `bursty`: a two-state Markov chain per link, stepped once per sample before the draw
//!   (good -> bad with `p_to_bad`, bad -> good with `p_to_good`, starting good); in the good state
//!   `d_s` is uniform on `tau_min..=tau_min + q`, in the bad state on `taubar - q..=taubar`,
//!   `q = (taubar_ij - tau_min_ij) / 4` (integer division);
//! - drops, `independent`: each sample lost with probability `drop`; `bursty` (Gilbert): a
//!   two-state chain, a sample is lost in the loss state, mean loss burst `burst` samples and
//!   stationary loss rate `drop` (loss -> kept `1 / burst`, kept -> loss
//!   `drop / (burst (1 - drop))`; the first sample is lost with probability `drop`).
//!
//! It arrives for step `s + 1 + d_s` (with `d_s = tau` this is the `k - 1 - tau` index of the
//! erratum). The receiver at step `k` uses the stamp
//!
//! ```text
//! hold:       s*(k) = max { s <= k - 1 - taubar_ij received }           (the paper's rule)
//! on-arrival: s*(k) = max { s : s + 1 + d_s <= k, not dropped }        (the freshest arrived)
//! ```
//!
//! with the convention of docs/design.md §2 that the stamps `m <= 0` are `xhat_0`, available
//! from the start: when no sample qualifies, `s*(k) = min(0, k - 1 - taubar_ij)`. The sample
//! enters eq. (12) as `w_ij F^(k - s*) xhat_j(s*)`. With no loss, hold always finds
//! `s* = k - 1 - taubar_ij` (every `d_s <= taubar_ij`), so it is the fixed-delay filter with the
//! delays `taubar_ij`, bit for bit, whatever the variation. With a loss under hold the receiver
//! falls back to the last sample it received (stamp `s < k - 1 - taubar_ij`), compensated by
//! `F^(k-s)`.
//!
//! Draws (docs/design.md §6): link `j -> i` of trial `t` has two streams, its delays from
//! `derive_seed(derive_seed(seed, PURPOSE_LINK_DELAY, t), i, j)` and its drops from
//! `derive_seed(derive_seed(seed, PURPOSE_LINK_DROP, t), i, j)`, each consumed once per sample in
//! stamp order ([`LinkDraws`]). The in-process simulator and the deployment's link emulator both
//! draw from them, so they see the same delays and drops. `fixed` draws no delays and `drop = 0`
//! no drops: such a link model changes nothing ([`LinkModel::is_fixed`]).

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

pub use crate::math::filter::Processing;
use crate::math::network::Delays;
use crate::math::seeds::{derive_seed, PURPOSE_LINK_DELAY, PURPOSE_LINK_DROP};
use crate::run::limits::{field, ScenarioError, MAX_TAUBAR};

/// How each sample's delay is drawn.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum Variation {
    /// Every sample at `taubar_ij`.
    #[default]
    Fixed,
    /// Uniform on `tau_min_ij..=taubar_ij`.
    Uniform,
    /// A good/bad Markov chain per link.
    Bursty,
}

/// How drops are drawn.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum DropModel {
    #[default]
    Independent,
    /// Gilbert: loss bursts of mean length `burst`.
    Bursty,
}

impl Variation {
    pub fn as_str(&self) -> &'static str {
        match self {
            Variation::Fixed => "fixed",
            Variation::Uniform => "uniform",
            Variation::Bursty => "bursty",
        }
    }

    /// Parses `fixed`, `uniform` or `bursty`; `what` names the field in the error.
    pub fn parse(s: &str, what: &str) -> Result<Self, ScenarioError> {
        match s {
            "fixed" => Ok(Variation::Fixed),
            "uniform" => Ok(Variation::Uniform),
            "bursty" => Ok(Variation::Bursty),
            _ => Err(field(what, format!("`{s}` is not one of fixed, uniform, bursty"))),
        }
    }
}

impl std::str::FromStr for Variation {
    type Err = ScenarioError;

    /// `--variation`: [`Variation::parse`] naming the option.
    fn from_str(s: &str) -> Result<Self, ScenarioError> {
        Variation::parse(s, "--variation")
    }
}

impl std::str::FromStr for Processing {
    type Err = ScenarioError;

    /// `--processing`: [`Processing::parse`] naming the option.
    fn from_str(s: &str) -> Result<Self, ScenarioError> {
        Processing::parse(s, "--processing")
    }
}

/// The parser lives here, next to the other link options, so the filter knows no scenario error.
impl Processing {
    /// Parses `hold` or `on-arrival`; `what` names the field in the error.
    pub fn parse(s: &str, what: &str) -> Result<Self, ScenarioError> {
        match s {
            "hold" => Ok(Processing::Hold),
            "on-arrival" => Ok(Processing::OnArrival),
            _ => Err(field(what, format!("`{s}` is not one of hold, on-arrival"))),
        }
    }
}

impl DropModel {
    pub fn as_str(&self) -> &'static str {
        match self {
            DropModel::Independent => "independent",
            DropModel::Bursty => "bursty",
        }
    }

    fn parse(s: &str, what: &str) -> Result<Self, ScenarioError> {
        match s {
            "independent" => Ok(DropModel::Independent),
            "bursty" => Ok(DropModel::Bursty),
            _ => Err(field(what, format!("`{s}` is not one of independent, bursty"))),
        }
    }
}

/// `[links]` of a scenario file, as written (strings are checked in [`LinkSpec::resolve`], so a
/// bad value names its field).
#[derive(Debug, Clone, Default, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct LinkSpec {
    /// `fixed` (default), `uniform`, `bursty`.
    #[serde(default)]
    pub variation: Option<String>,
    /// Lower delay bound of every link in steps (default 0; clipped to each link's `taubar_ij`).
    #[serde(default)]
    pub tau_min: Option<i64>,
    /// `bursty` variation: good -> bad per sample (default 0.05).
    #[serde(default)]
    pub p_to_bad: Option<f64>,
    /// `bursty` variation: bad -> good per sample (default 0.2).
    #[serde(default)]
    pub p_to_good: Option<f64>,
    /// Probability that a sample is lost, in `[0, 1)` (default 0).
    #[serde(default)]
    pub drop: Option<f64>,
    /// `independent` (default) or `bursty`.
    #[serde(default)]
    pub drop_model: Option<String>,
    /// `bursty` drops: mean loss burst in samples, `>= 1` (default 4).
    #[serde(default)]
    pub burst: Option<f64>,
    /// `hold` (default) or `on-arrival`.
    #[serde(default)]
    pub processing: Option<String>,
}

impl LinkSpec {
    /// Nothing set: the section is left out of a written scenario.
    pub fn is_empty(&self) -> bool {
        *self == LinkSpec::default()
    }

    /// Validates the section; every error names its field (`links.drop`, ...).
    pub fn resolve(&self) -> Result<LinkModel, ScenarioError> {
        let variation = match &self.variation {
            Some(s) => Variation::parse(s, "links.variation")?,
            None => Variation::Fixed,
        };
        let processing = match &self.processing {
            Some(s) => Processing::parse(s, "links.processing")?,
            None => Processing::Hold,
        };
        let drop_model = match &self.drop_model {
            Some(s) => DropModel::parse(s, "links.drop_model")?,
            None => DropModel::Independent,
        };
        let tau_min = self.tau_min.unwrap_or(0);
        if !(0..=MAX_TAUBAR as i64).contains(&tau_min) {
            return Err(field("links.tau_min", format!("must be in 0..={} steps, got {tau_min}", MAX_TAUBAR)));
        }
        let drop = self.drop.unwrap_or(0.0);
        if !(0.0..1.0).contains(&drop) {
            return Err(field("links.drop", format!("a probability in [0, 1), got {drop:?}")));
        }
        let prob = |name: &str, v: Option<f64>, default: f64| -> Result<f64, ScenarioError> {
            let p = v.unwrap_or(default);
            if !(p > 0.0 && p <= 1.0) {
                return Err(field(name, format!("a probability in (0, 1], got {p:?}")));
            }
            Ok(p)
        };
        let p_to_bad = prob("links.p_to_bad", self.p_to_bad, 0.05)?;
        let p_to_good = prob("links.p_to_good", self.p_to_good, 0.2)?;
        let burst = self.burst.unwrap_or(4.0);
        if !(burst.is_finite() && (1.0..=1e9).contains(&burst)) {
            return Err(field("links.burst", format!("a mean burst length in 1..=1e9 samples, got {burst:?}")));
        }
        if drop_model == DropModel::Bursty && drop > 0.0 && drop / (burst * (1.0 - drop)) > 1.0 {
            return Err(field(
                "links.burst",
                format!("with drop = {drop} the loss bursts must be at least {:.3} long", drop / (1.0 - drop)),
            ));
        }
        Ok(LinkModel { variation, processing, drop, drop_model, tau_min: tau_min as usize, p_to_bad, p_to_good, burst })
    }
}

/// The resolved link model of a scenario.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct LinkModel {
    pub variation: Variation,
    pub processing: Processing,
    pub drop: f64,
    pub drop_model: DropModel,
    pub tau_min: usize,
    pub p_to_bad: f64,
    pub p_to_good: f64,
    pub burst: f64,
}

impl Default for LinkModel {
    fn default() -> Self {
        LinkSpec::default().resolve().expect("the defaults are valid")
    }
}

impl LinkModel {
    /// Fixed delays and no loss: the fixed-delay protocol, whatever the processing (with every
    /// `d_s = taubar_ij` the freshest arrived sample is the one of stamp `k - 1 - taubar_ij`).
    /// The simulator and the deployment then run exactly today's code.
    pub fn is_fixed(&self) -> bool {
        self.variation == Variation::Fixed && self.drop == 0.0
    }

    /// `tau_min_ij` of link `j -> i`.
    pub fn tau_min(&self, delays: &Delays, i: usize, j: usize) -> usize {
        self.tau_min.min(delays.tau(i, j))
    }

    /// The two streams of link `j -> i` in trial `trial`.
    pub fn draws(&self, seed: u64, trial: u64, delays: &Delays, i: usize, j: usize) -> LinkDraws {
        let stream =
            |purpose| ChaCha8Rng::seed_from_u64(derive_seed(derive_seed(seed, purpose, trial), i as u64, j as u64));
        LinkDraws {
            model: *self,
            tau_min: self.tau_min(delays, i, j),
            taubar: delays.tau(i, j),
            delay_rng: stream(PURPOSE_LINK_DELAY),
            drop_rng: stream(PURPOSE_LINK_DROP),
            bad: false,
            losing: None,
        }
    }
}

/// One link's draws, one sample at a time in stamp order.
#[derive(Debug, Clone)]
pub struct LinkDraws {
    model: LinkModel,
    tau_min: usize,
    taubar: usize,
    delay_rng: ChaCha8Rng,
    drop_rng: ChaCha8Rng,
    /// Bursty variation: in the bad state.
    bad: bool,
    /// Bursty drops: in the loss state (`None` before the first sample).
    losing: Option<bool>,
}

/// The fate of one sample on its link.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SampleFate {
    /// Its delay `d_s` in steps: it arrives for step `s + 1 + d_s`.
    pub delay: usize,
    pub dropped: bool,
}

impl LinkDraws {
    /// `taubar_ij`.
    pub fn taubar(&self) -> usize {
        self.taubar
    }

    /// The delay and drop of the next sample (stamps 1, 2, ... in order).
    pub fn next_sample(&mut self) -> SampleFate {
        let (lo, hi) = (self.tau_min, self.taubar);
        let delay = match self.model.variation {
            Variation::Fixed => hi,
            Variation::Uniform => self.delay_rng.random_range(lo..=hi),
            Variation::Bursty => {
                let u: f64 = self.delay_rng.random();
                self.bad = if self.bad { u >= self.model.p_to_good } else { u < self.model.p_to_bad };
                let q = (hi - lo) / 4;
                if self.bad {
                    self.delay_rng.random_range(hi - q..=hi)
                } else {
                    self.delay_rng.random_range(lo..=lo + q)
                }
            }
        };
        let p = self.model.drop;
        let dropped = if p == 0.0 {
            false
        } else {
            let u: f64 = self.drop_rng.random();
            match self.model.drop_model {
                DropModel::Independent => u < p,
                DropModel::Bursty => {
                    let leave = 1.0 / self.model.burst;
                    let enter = p * leave / (1.0 - p);
                    let now = match self.losing {
                        None => u < p,
                        Some(true) => u >= leave,
                        Some(false) => u < enter,
                    };
                    self.losing = Some(now);
                    now
                }
            }
        };
        SampleFate { delay, dropped }
    }
}

/// Applies the command-line overrides to a `[links]` section.
pub fn apply_overrides(
    spec: &mut LinkSpec,
    variation: Option<Variation>,
    processing: Option<Processing>,
    drop: Option<f64>,
) -> Result<(), ScenarioError> {
    if let Some(v) = variation {
        spec.variation = Some(v.as_str().to_string());
    }
    if let Some(p) = processing {
        spec.processing = Some(p.as_str().to_string());
    }
    if let Some(d) = drop {
        if !(0.0..1.0).contains(&d) {
            return Err(field("--drop", format!("a probability in [0, 1), got {d:?}")));
        }
        spec.drop = Some(d);
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::math::network::Graph;

    fn delays(tau: usize) -> Delays {
        let g = Graph::cycle(4).unwrap();
        Delays::constant(&g, tau, tau).unwrap()
    }

    fn model(s: &str) -> LinkModel {
        let spec: LinkSpec = toml::from_str(s).unwrap();
        spec.resolve().unwrap()
    }

    /// `uniform` stays within `[tau_min, taubar]`, reaches both ends, and its mean is the
    /// midpoint (Monte Carlo, 20000 samples: standard error 0.02 for a spread of 0..=8).
    #[test]
    fn uniform_delays_cover_their_range_with_the_right_mean() {
        let m = model("variation = \"uniform\"\ntau_min = 2");
        let d = delays(8);
        let mut s = m.draws(7, 0, &d, 1, 0);
        let v: Vec<usize> = (0..20000).map(|_| s.next_sample().delay).collect();
        assert!(v.iter().all(|&x| (2..=8).contains(&x)));
        assert!(v.contains(&2) && v.contains(&8));
        let mean = v.iter().sum::<usize>() as f64 / v.len() as f64;
        assert!((mean - 5.0).abs() < 0.08, "mean {mean}");
    }

    /// The drop rate of both drop models is `drop` (Monte Carlo), and the bursty model's mean
    /// loss burst is `burst` (the chain leaves the loss state with probability 1 / burst).
    #[test]
    fn drop_rates_and_burst_length() {
        let d = delays(3);
        for (text, burst) in [("drop = 0.3", 1.0 / 0.7), ("drop = 0.3\ndrop_model = \"bursty\"\nburst = 5.0", 5.0)] {
            let m = model(text);
            let mut s = m.draws(3, 1, &d, 0, 1);
            let v: Vec<bool> = (0..100_000).map(|_| s.next_sample().dropped).collect();
            let rate = v.iter().filter(|&&x| x).count() as f64 / v.len() as f64;
            assert!((rate - 0.3).abs() < 0.01, "{text}: rate {rate}");
            let runs = v.windows(2).filter(|w| w[0] && !w[1]).count();
            let mean_burst = v.iter().filter(|&&x| x).count() as f64 / runs as f64;
            assert!((mean_burst - burst).abs() < 0.05 * burst, "{text}: burst {mean_burst} vs {burst}");
        }
    }

    /// Bursty variation: the delays sit in the low quarter (good) or the high quarter (bad),
    /// and the fraction in the bad state is p_to_bad / (p_to_bad + p_to_good).
    #[test]
    fn bursty_delays_switch_between_two_bands() {
        let m = model("variation = \"bursty\"\np_to_bad = 0.1\np_to_good = 0.3");
        let d = delays(12);
        let mut s = m.draws(5, 0, &d, 2, 3);
        let v: Vec<usize> = (0..50_000).map(|_| s.next_sample().delay).collect();
        assert!(v.iter().all(|&x| x <= 3 || x >= 9));
        let bad = v.iter().filter(|&&x| x >= 9).count() as f64 / v.len() as f64;
        assert!((bad - 0.25).abs() < 0.02, "bad fraction {bad}");
    }

    /// The streams depend on seed, trial and link only: the same arguments give the same
    /// sequence, another link or trial another one; `fixed` with no drop is `taubar`, never lost.
    #[test]
    fn draws_are_a_function_of_seed_trial_and_link() {
        let m = model("variation = \"uniform\"\ndrop = 0.2");
        let d = delays(6);
        let seq = |seed, trial, i, j| {
            let mut s = m.draws(seed, trial, &d, i, j);
            (0..50).map(|_| s.next_sample()).collect::<Vec<_>>()
        };
        assert_eq!(seq(1, 2, 0, 1), seq(1, 2, 0, 1));
        assert_ne!(seq(1, 2, 0, 1), seq(1, 2, 1, 0));
        assert_ne!(seq(1, 2, 0, 1), seq(1, 3, 0, 1));
        let f = LinkModel::default();
        assert!(f.is_fixed());
        let mut s = f.draws(1, 0, &d, 0, 1);
        assert!((0..20).all(|_| s.next_sample() == SampleFate { delay: 6, dropped: false }));
    }

    #[test]
    fn bad_values_name_their_field() {
        let bad = |s: &str, f: &str| {
            let spec: LinkSpec = toml::from_str(s).unwrap();
            let e = spec.resolve().unwrap_err().to_string();
            assert!(e.contains(f), "{s}: {e}");
        };
        bad("variation = \"wobbly\"", "links.variation");
        bad("processing = \"later\"", "links.processing");
        bad("drop = 1.0", "links.drop");
        bad("drop = -0.1", "links.drop");
        bad("drop_model = \"x\"", "links.drop_model");
        bad("tau_min = -1", "links.tau_min");
        bad("p_to_bad = 0.0", "links.p_to_bad");
        bad("burst = 0.5", "links.burst");
        bad("drop = 0.9\ndrop_model = \"bursty\"\nburst = 2.0", "links.burst");
        assert!(toml::from_str::<LinkSpec>("jitter = 1").is_err());
    }
}
