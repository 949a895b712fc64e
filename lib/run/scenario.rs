//! Scenarios: the TOML description of a tracking problem, its validation, and its resolution
//! into concrete positions, graph, weights, delays and gains.
//!
//! Every random draw of a scenario comes from a generator seeded for that purpose (sensor
//! positions, delays, target state), so a scenario file and its seeds fix the whole problem.

use std::path::{Path, PathBuf};

use nalgebra::{DMatrix, Vector6};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::math::fdi::FdiSpec;
use crate::math::gain::{GainError, ResolvedGains};
use crate::math::linalg::numerical_rank;
use crate::math::measurement::{Dbar_block, H_matrix, NoiseModel};
use crate::math::model::Ncv;
use crate::math::network::{metropolis_weights, validate_weights, Delays, Graph, NetworkError};
use crate::math::seeds::{derive_seed, PURPOSE_DELAYS, PURPOSE_SENSOR_POSITIONS, PURPOSE_TARGET_START};
use crate::math::system::System;
use crate::run::fault::{parse_fault_override, FaultSpec};
use crate::run::link_model::{apply_overrides as apply_link_overrides, LinkModel, LinkSpec, Processing, Variation};

/// The built-in default scenario (the paper's simulation section).
pub const PAPER_TOML: &str = include_str!("../../ipc_config/paper.toml");
/// The LMI gains of `paper.toml`, written by `delaytrack design --method lmi`.
pub const PAPER_GAINS_JSON: &str = include_str!("../../ipc_config/paper-gains.json");

use crate::run::limits::field;
pub use crate::run::limits::{ScenarioError, MAX_ABS, MAX_SENSORS, MAX_STEPS, MAX_TAUBAR, MAX_TRIALS};

fn in_field(f: &str) -> impl FnOnce(NetworkError) -> ScenarioError + '_ {
    move |source| ScenarioError::NetworkField { field: f.to_string(), source }
}

/// `[noise]`.
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct NoiseSpec {
    pub sigma_q: f64,
    pub sigma_r: f64,
    #[serde(default = "default_noise_model")]
    pub model: NoiseModel,
}

fn default_noise_model() -> NoiseModel {
    NoiseModel::Tdoa
}

/// `[sensors]`.
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(tag = "kind", rename_all = "kebab-case", try_from = "RawSensors")]
pub enum SensorsSpec {
    Explicit { positions: Vec<[f64; 3]> },
    RandomBox { count: usize, low: [f64; 3], high: [f64; 3], seed: u64 },
}

/// `[topology]`.
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(tag = "kind", rename_all = "kebab-case", try_from = "RawTopology")]
pub enum TopologySpec {
    Cycle {},
    RingLattice { k: usize },
    RandomGeometric { radius: f64 },
    Complete {},
    Explicit { edges: Vec<[usize; 2]> },
}

/// `[weights]`.
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(tag = "kind", rename_all = "kebab-case", try_from = "RawWeights")]
pub enum WeightsSpec {
    Metropolis {},
    Explicit { matrix: Vec<Vec<f64>> },
}

/// One directed link's delay in an explicit list.
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct LinkDelay {
    pub from: usize,
    pub to: usize,
    pub tau: i64,
}

/// `[delays]`: `tau_ij` in whole steps for each directed link `j -> i`.
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(tag = "kind", rename_all = "kebab-case", try_from = "RawDelays")]
pub enum DelaySpec {
    /// `matrix[i][j]` is the delay of `j -> i`; or a `links` list (unlisted links have delay 0).
    Explicit {
        taubar: usize,
        #[serde(default)]
        matrix: Option<Vec<Vec<i64>>>,
        #[serde(default)]
        links: Option<Vec<LinkDelay>>,
    },
    /// Every link at `value` (`taubar` defaults to `value`).
    Constant {
        value: i64,
        #[serde(default)]
        taubar: Option<usize>,
    },
    /// Each directed link drawn uniformly from `0..=taubar`.
    UniformRandom { taubar: usize, seed: u64 },
    /// `tau_ij = round(steps_per_unit * ||p_i - p_j||)`, same both ways.
    Distance { taubar: usize, steps_per_unit: f64 },
}

/// `[target]`: the target's initial state `x_0`.
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(tag = "kind", rename_all = "kebab-case", try_from = "RawTarget")]
pub enum TargetSpec {
    Explicit { state: [f64; 6] },
    RandomBox { low: [f64; 3], high: [f64; 3], velocity_low: [f64; 3], velocity_high: [f64; 3], seed: u64 },
}

// The `kind`-tagged sections are read through plain structs of optional fields, then checked
// against their kind. Serde's internally tagged enums buffer the section before choosing the
// variant, so the TOML parser could only point at the `[section]` header ("invalid type: string,
// expected a sequence"); a plain struct keeps every value's own line, so a wrong type names its
// key, and the kind check below names a missing or misplaced field.

/// Which fields a section's kind takes, to check a raw section against.
struct KindFields<'a> {
    section: &'static str,
    kind: &'a str,
    present: Vec<(&'static str, bool)>,
}

impl<'a> KindFields<'a> {
    fn new(section: &'static str, kind: &'a str) -> Self {
        KindFields { section, kind, present: Vec::new() }
    }

    fn field(mut self, name: &'static str, present: bool) -> Self {
        self.present.push((name, present));
        self
    }

    /// Errs on a field outside `allowed` or a missing one of `required`.
    fn check(&self, allowed: &[&str], required: &[&str]) -> Result<(), String> {
        let (section, kind) = (self.section, self.kind);
        for &(name, present) in &self.present {
            if present && !allowed.contains(&name) {
                return Err(format!(
                    "field `{section}.{name}` does not belong to kind = \"{kind}\" (its fields: {})",
                    if allowed.is_empty() { "none".to_string() } else { allowed.join(", ") }
                ));
            }
            if !present && required.contains(&name) {
                return Err(format!("kind = \"{kind}\" needs field `{section}.{name}`"));
            }
        }
        Ok(())
    }

    fn unknown(&self, kinds: &str) -> String {
        format!("unknown `{}.kind` = \"{}\" (one of {kinds})", self.section, self.kind)
    }
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawSensors {
    kind: String,
    positions: Option<Vec<[f64; 3]>>,
    count: Option<usize>,
    low: Option<[f64; 3]>,
    high: Option<[f64; 3]>,
    seed: Option<u64>,
}

impl TryFrom<RawSensors> for SensorsSpec {
    type Error = String;
    fn try_from(r: RawSensors) -> Result<Self, String> {
        let f = KindFields::new("sensors", &r.kind)
            .field("positions", r.positions.is_some())
            .field("count", r.count.is_some())
            .field("low", r.low.is_some())
            .field("high", r.high.is_some())
            .field("seed", r.seed.is_some());
        match r.kind.as_str() {
            "explicit" => {
                f.check(&["positions"], &["positions"])?;
                Ok(SensorsSpec::Explicit { positions: r.positions.unwrap_or_default() })
            }
            "random-box" => {
                let all = ["count", "low", "high", "seed"];
                f.check(&all, &all)?;
                match (r.count, r.low, r.high, r.seed) {
                    (Some(count), Some(low), Some(high), Some(seed)) => {
                        Ok(SensorsSpec::RandomBox { count, low, high, seed })
                    }
                    _ => Err(f.unknown("explicit, random-box")),
                }
            }
            _ => Err(f.unknown("explicit, random-box")),
        }
    }
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawTopology {
    kind: String,
    k: Option<usize>,
    radius: Option<f64>,
    edges: Option<Vec<[usize; 2]>>,
}

impl TryFrom<RawTopology> for TopologySpec {
    type Error = String;
    fn try_from(r: RawTopology) -> Result<Self, String> {
        let f = KindFields::new("topology", &r.kind)
            .field("k", r.k.is_some())
            .field("radius", r.radius.is_some())
            .field("edges", r.edges.is_some());
        let kinds = "cycle, ring-lattice, random-geometric, complete, explicit";
        let spec = match r.kind.as_str() {
            "cycle" => (&[][..], TopologySpec::Cycle {}),
            "complete" => (&[][..], TopologySpec::Complete {}),
            "ring-lattice" => (&["k"][..], TopologySpec::RingLattice { k: r.k.unwrap_or(0) }),
            "random-geometric" => {
                (&["radius"][..], TopologySpec::RandomGeometric { radius: r.radius.unwrap_or(f64::NAN) })
            }
            "explicit" => (&["edges"][..], TopologySpec::Explicit { edges: r.edges.unwrap_or_default() }),
            _ => return Err(f.unknown(kinds)),
        };
        f.check(spec.0, spec.0)?;
        Ok(spec.1)
    }
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawWeights {
    kind: String,
    matrix: Option<Vec<Vec<f64>>>,
}

impl TryFrom<RawWeights> for WeightsSpec {
    type Error = String;
    fn try_from(r: RawWeights) -> Result<Self, String> {
        let f = KindFields::new("weights", &r.kind).field("matrix", r.matrix.is_some());
        match r.kind.as_str() {
            "metropolis" => {
                f.check(&[], &[])?;
                Ok(WeightsSpec::Metropolis {})
            }
            "explicit" => {
                f.check(&["matrix"], &["matrix"])?;
                Ok(WeightsSpec::Explicit { matrix: r.matrix.unwrap_or_default() })
            }
            _ => Err(f.unknown("metropolis, explicit")),
        }
    }
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawDelays {
    kind: String,
    taubar: Option<usize>,
    matrix: Option<Vec<Vec<i64>>>,
    links: Option<Vec<LinkDelay>>,
    value: Option<i64>,
    seed: Option<u64>,
    steps_per_unit: Option<f64>,
}

impl TryFrom<RawDelays> for DelaySpec {
    type Error = String;
    fn try_from(r: RawDelays) -> Result<Self, String> {
        let f = KindFields::new("delays", &r.kind)
            .field("taubar", r.taubar.is_some())
            .field("matrix", r.matrix.is_some())
            .field("links", r.links.is_some())
            .field("value", r.value.is_some())
            .field("seed", r.seed.is_some())
            .field("steps_per_unit", r.steps_per_unit.is_some());
        let taubar = r.taubar.unwrap_or(0);
        match r.kind.as_str() {
            "explicit" => {
                f.check(&["taubar", "matrix", "links"], &["taubar"])?;
                Ok(DelaySpec::Explicit { taubar, matrix: r.matrix, links: r.links })
            }
            "constant" => {
                f.check(&["value", "taubar"], &["value"])?;
                Ok(DelaySpec::Constant { value: r.value.unwrap_or(0), taubar: r.taubar })
            }
            "uniform-random" => {
                f.check(&["taubar", "seed"], &["taubar", "seed"])?;
                Ok(DelaySpec::UniformRandom { taubar, seed: r.seed.unwrap_or(0) })
            }
            "distance" => {
                f.check(&["taubar", "steps_per_unit"], &["taubar", "steps_per_unit"])?;
                Ok(DelaySpec::Distance { taubar, steps_per_unit: r.steps_per_unit.unwrap_or(f64::NAN) })
            }
            _ => Err(f.unknown("explicit, constant, uniform-random, distance")),
        }
    }
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawTarget {
    kind: String,
    state: Option<[f64; 6]>,
    low: Option<[f64; 3]>,
    high: Option<[f64; 3]>,
    velocity_low: Option<[f64; 3]>,
    velocity_high: Option<[f64; 3]>,
    seed: Option<u64>,
}

impl TryFrom<RawTarget> for TargetSpec {
    type Error = String;
    fn try_from(r: RawTarget) -> Result<Self, String> {
        let f = KindFields::new("target", &r.kind)
            .field("state", r.state.is_some())
            .field("low", r.low.is_some())
            .field("high", r.high.is_some())
            .field("velocity_low", r.velocity_low.is_some())
            .field("velocity_high", r.velocity_high.is_some())
            .field("seed", r.seed.is_some());
        match r.kind.as_str() {
            "explicit" => {
                f.check(&["state"], &["state"])?;
                Ok(TargetSpec::Explicit { state: r.state.unwrap_or_default() })
            }
            "random-box" => {
                let all = ["low", "high", "velocity_low", "velocity_high", "seed"];
                f.check(&all, &all)?;
                match (r.low, r.high, r.velocity_low, r.velocity_high, r.seed) {
                    (Some(low), Some(high), Some(velocity_low), Some(velocity_high), Some(seed)) => {
                        Ok(TargetSpec::RandomBox { low, high, velocity_low, velocity_high, seed })
                    }
                    _ => Err(f.unknown("explicit, random-box")),
                }
            }
            _ => Err(f.unknown("explicit, random-box")),
        }
    }
}

/// `[estimate]`.
#[derive(Debug, Clone, Default, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct EstimateSpec {
    /// Initial estimate `xhat_0`; default: the sensors' centroid with zero velocity.
    pub xhat_0: Option<[f64; 6]>,
}

/// How the gains are obtained.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum GainMethod {
    Lmi,
    Tuned,
    File,
    /// Minimises the exact predicted steady-state MSE for the scenario's delays
    /// ([`crate::math::gain::optimal`]).
    Optimal,
    /// Minimises the worst predicted MSE over the actual delays, every link at `taubar`, and no
    /// delay; certified stable on each.
    RobustOptimal,
    /// Each sensor's gain from its own geometry and its links' delays ([`crate::math::gain::local`]),
    /// O(N); certified afterwards by the (sparse) augmented radius.
    Local,
    /// Matrix weights and gains from the steady state of a delayed covariance-intersection
    /// filter, its two confidences tuned on the exact predicted MSE
    /// ([`crate::math::gain::information`]); for networks of any size.
    Information,
}

impl GainMethod {
    /// Every method, in the order the messages list them.
    pub const ALL: [GainMethod; 7] = [
        GainMethod::Lmi,
        GainMethod::Tuned,
        GainMethod::File,
        GainMethod::Optimal,
        GainMethod::RobustOptimal,
        GainMethod::Local,
        GainMethod::Information,
    ];

    /// The name used in scenario files and on the command line.
    pub fn as_str(&self) -> &'static str {
        match self {
            GainMethod::Lmi => "lmi",
            GainMethod::Tuned => "tuned",
            GainMethod::File => "file",
            GainMethod::Optimal => "optimal",
            GainMethod::RobustOptimal => "robust-optimal",
            GainMethod::Local => "local",
            GainMethod::Information => "information",
        }
    }
}

impl std::str::FromStr for GainMethod {
    type Err = String;

    /// A method by its name ([`GainMethod::as_str`]); the error lists the names.
    fn from_str(s: &str) -> Result<Self, String> {
        GainMethod::ALL.into_iter().find(|m| m.as_str() == s).ok_or_else(|| {
            let names: Vec<&str> = GainMethod::ALL.iter().map(|m| m.as_str()).collect();
            format!("unknown gain method `{s}` ({})", names.join(", "))
        })
    }
}

/// `[gains]`.
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct GainSpec {
    pub method: GainMethod,
    /// Gains file for `file` (relative to the scenario file).
    #[serde(default)]
    pub path: Option<String>,
    /// LMI decay bound; default: the best found by bisection.
    #[serde(default)]
    pub alpha: Option<f64>,
    /// `information`: iterations of the matrix-weight refinement after the confidences' search
    /// (0: none); default [`crate::math::gain::information::default_refine_iterations`].
    #[serde(default)]
    pub refine_iterations: Option<usize>,
    /// `path` came from `--gains FILE` (relative to the current folder), not from the file.
    #[serde(skip)]
    pub from_flag: bool,
    /// `--allow-unstable`: a gains file whose closed loop is unstable is run anyway.
    #[serde(skip)]
    pub allow_unstable: bool,
}

/// The whole scenario file.
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct ScenarioSpec {
    #[serde(default)]
    pub name: Option<String>,
    pub T: f64,
    pub steps: u64,
    pub trials: u64,
    pub seed: u64,
    pub noise: NoiseSpec,
    pub sensors: SensorsSpec,
    pub topology: TopologySpec,
    #[serde(default = "default_weights")]
    pub weights: WeightsSpec,
    pub delays: DelaySpec,
    pub target: TargetSpec,
    #[serde(default)]
    pub estimate: EstimateSpec,
    pub gains: GainSpec,
    /// `[[faults]]`: injected measurement faults ([`crate::run::fault`]).
    #[serde(default)]
    pub faults: Vec<FaultSpec>,
    /// `[fdi]`: local fault detection and isolation ([`crate::math::fdi`]).
    #[serde(default)]
    pub fdi: FdiSpec,
    /// `[links]`: per-sample delay variation, packet loss, processing ([`crate::run::link_model`]).
    #[serde(default, skip_serializing_if = "LinkSpec::is_empty")]
    pub links: LinkSpec,
    /// `[deployment]`: settings of `launch` only.
    #[serde(default, skip_serializing_if = "DeploymentSpec::is_empty")]
    pub deployment: DeploymentSpec,
}

/// `[deployment]`: what only `launch` reads.
#[derive(Debug, Clone, Default, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct DeploymentSpec {
    /// Sensors whose sensor-node is a program of the user's (`launch --external-node`, which
    /// replaces this list): the launch starts every other role and waits for it
    /// (docs/write-a-node.md).
    #[serde(default)]
    pub external_nodes: Vec<usize>,
}

impl DeploymentSpec {
    pub fn is_empty(&self) -> bool {
        self.external_nodes.is_empty()
    }
}

fn default_weights() -> WeightsSpec {
    WeightsSpec::Metropolis {}
}

/// Where a scenario came from: a file (gains files are relative to it) or the built-in default.
#[derive(Debug, Clone)]
pub enum Source {
    BuiltIn,
    File(PathBuf),
}

/// Command-line overrides applied on top of a scenario file.
#[derive(Debug, Clone, Default)]
pub struct Overrides {
    pub steps: Option<u64>,
    pub trials: Option<u64>,
    pub seed: Option<u64>,
    /// `--delays`: `constant:D`, `uniform:TAUBAR:SEED` or `zero` ([`DelaySpec::from_str`]).
    pub delays: Option<DelaySpec>,
    /// `--gain`.
    pub gain: Option<GainMethod>,
    /// `--gains FILE`: the `file` method with this path (relative to the current folder).
    pub gains_file: Option<PathBuf>,
    /// `--allow-unstable`.
    pub allow_unstable: bool,
    /// `--alpha`: the LMI decay bound (`gains.alpha`).
    pub alpha: Option<f64>,
    /// `--fault KIND:SENSOR:START[:END]:MAGNITUDE`, added to the scenario's `[[faults]]`.
    pub faults: Vec<String>,
    /// `--fdi on|off` ([`parse_on_off`]).
    pub fdi: Option<bool>,
    /// `--variation fixed|uniform|bursty` (`links.variation`).
    pub variation: Option<Variation>,
    /// `--processing hold|on-arrival` (`links.processing`).
    pub processing: Option<Processing>,
    /// `--drop P` (`links.drop`).
    pub drop: Option<f64>,
}

/// A fully resolved scenario: the tracking [`System`] the mathematics takes, and the run around
/// it (steps, trials, seeds, faults, detection, link model, how the gains are obtained). Each
/// value is held once: the scenario file's text is not kept beside its resolution.
#[derive(Debug, Clone)]
pub struct Scenario {
    pub name: String,
    pub source: Source,
    /// The target, the sensors and the network.
    pub system: System,
    /// The rule the delays of `system.delays` were drawn by (`paper` draws them again at other
    /// bounds with the same seed).
    pub delay_spec: DelaySpec,
    /// How the gains are obtained (`[gains]`, with `--gain` and `--alpha` applied).
    pub gains: GainSpec,
    pub steps: u64,
    pub trials: u64,
    pub seed: u64,
    /// Injected faults, validated.
    pub faults: Vec<FaultSpec>,
    /// Fault detection and isolation settings, validated.
    pub fdi: FdiSpec,
    /// The link model (`[links]`), validated; the default is the fixed-delay protocol.
    pub links: LinkModel,
    /// `[deployment] external_nodes`, each a sensor of the network, none twice.
    pub external_nodes: Vec<usize>,
}

/// `[deployment] external_nodes`: sensors of the network, none twice.
fn check_external_nodes(nodes: &[usize], n: usize) -> Result<(), ScenarioError> {
    for (k, &i) in nodes.iter().enumerate() {
        if i >= n {
            return Err(field("deployment.external_nodes", format!("sensor {i}: the network has {n} sensors")));
        }
        if nodes[..k].contains(&i) {
            return Err(field("deployment.external_nodes", format!("sensor {i} is given twice")));
        }
    }
    Ok(())
}

/// Every entry finite and within `|x| <= MAX_ABS`.
fn check_finite(name: &str, v: &[f64]) -> Result<(), ScenarioError> {
    for (i, x) in v.iter().enumerate() {
        if !x.is_finite() {
            return Err(field(name, format!("entry {i} is {x:?}, not a finite number")));
        }
        if x.abs() > MAX_ABS {
            return Err(field(name, format!("entry {i} is {x:?}, outside the allowed range |x| <= {MAX_ABS:e}")));
        }
    }
    Ok(())
}

/// One real number: finite, `|x| <= MAX_ABS`, and `> 0` (`positive`) or `>= 0`.
fn check_scalar(name: &str, x: f64, positive: bool) -> Result<(), ScenarioError> {
    let what = if positive { "> 0" } else { ">= 0" };
    if !x.is_finite() || x < 0.0 || (positive && x == 0.0) || x > MAX_ABS {
        return Err(field(name, format!("must be a finite number {what} and at most {MAX_ABS:e}, got {x:?}")));
    }
    Ok(())
}

fn check_taubar(name: &str, taubar: usize) -> Result<(), ScenarioError> {
    if taubar > MAX_TAUBAR {
        return Err(field(name, format!("delay bound {taubar} is above the largest allowed, {MAX_TAUBAR} steps")));
    }
    Ok(())
}

impl ScenarioSpec {
    /// Parses a scenario TOML. Unknown fields and wrong types are errors naming the field.
    pub fn parse(text: &str, path: &str) -> Result<Self, ScenarioError> {
        toml::from_str(text)
            .map_err(|e| ScenarioError::Parse { path: path.to_string(), msg: e.to_string().trim_end().to_string() })
    }
}

/// Reads a scenario: the file at `path`, or the built-in `paper.toml` when `None`.
pub fn load_spec(path: Option<&Path>) -> Result<(ScenarioSpec, Source), ScenarioError> {
    match path {
        None => Ok((ScenarioSpec::parse(PAPER_TOML, "built-in paper.toml")?, Source::BuiltIn)),
        Some(p) => {
            let text = std::fs::read_to_string(p).map_err(|e| ScenarioError::Read(crate::error::IoError::new(p, e)))?;
            Ok((ScenarioSpec::parse(&text, &p.display().to_string())?, Source::File(p.to_path_buf())))
        }
    }
}

/// Parses `--fdi`: `on` or `off`.
pub fn parse_on_off(s: &str) -> Result<bool, ScenarioError> {
    match s {
        "on" => Ok(true),
        "off" => Ok(false),
        other => Err(field("--fdi", format!("`{other}` is not on or off"))),
    }
}

impl std::str::FromStr for DelaySpec {
    type Err = ScenarioError;

    /// Parses a `--delays` override: `constant:D`, `zero`, or `uniform:TAUBAR[:SEED]`.
    fn from_str(s: &str) -> Result<Self, ScenarioError> {
        let parts: Vec<&str> = s.split(':').collect();
        let num =
            |p: &str| p.parse::<i64>().map_err(|_| field("--delays", format!("`{p}` is not a whole number in `{s}`")));
        let bound = |p: &str| {
            let t = num(p)?;
            usize::try_from(t).map_err(|_| field("--delays", format!("taubar must be >= 0, got {t} in `{s}`")))
        };
        match parts.as_slice() {
            ["zero"] => Ok(DelaySpec::Constant { value: 0, taubar: None }),
            ["constant", d] => Ok(DelaySpec::Constant { value: num(d)?, taubar: None }),
            ["uniform", t] => Ok(DelaySpec::UniformRandom { taubar: bound(t)?, seed: 0 }),
            ["uniform", t, seed] => {
                let seed = seed
                    .parse::<u64>()
                    .map_err(|_| field("--delays", format!("seed `{seed}` is not a whole number >= 0 in `{s}`")))?;
                Ok(DelaySpec::UniformRandom { taubar: bound(t)?, seed })
            }
            _ => Err(field("--delays", format!("`{s}` is not one of constant:D, zero, uniform:TAUBAR[:SEED]"))),
        }
    }
}

impl DelaySpec {
    /// The `--delays` text that parses back to this spec ([`DelaySpec::from_str`]), for the
    /// spec forms an override can take; `None` for an explicit list or a constant with its own
    /// bound (only a scenario file can say those).
    pub fn to_override(&self) -> Option<String> {
        match self {
            DelaySpec::Constant { value, taubar: None } => Some(format!("constant:{value}")),
            DelaySpec::UniformRandom { taubar, seed } => Some(format!("uniform:{taubar}:{seed}")),
            _ => None,
        }
    }
}

impl Scenario {
    /// Loads, applies overrides and validates a scenario (gains are resolved separately with
    /// [`Scenario::resolve_gains`], since designing them can take a while).
    pub fn load(path: Option<&Path>, ov: &Overrides) -> Result<Self, ScenarioError> {
        let (spec, source) = load_spec(path)?;
        Scenario::with_overrides(spec, source, ov)
    }

    /// [`Scenario::load`] on scenario text in memory: parses `text` as a scenario file, applies
    /// the overrides and validates, on the same code path. `source` says where gains files are
    /// looked up (`Source::File(p)`: beside `p`).
    pub fn from_toml_str(text: &str, source: Source, ov: &Overrides) -> Result<Self, ScenarioError> {
        let shown = match &source {
            Source::File(p) => p.display().to_string(),
            Source::BuiltIn => "scenario text".to_string(),
        };
        Scenario::with_overrides(ScenarioSpec::parse(text, &shown)?, source, ov)
    }

    fn with_overrides(mut spec: ScenarioSpec, source: Source, ov: &Overrides) -> Result<Self, ScenarioError> {
        if let Some(s) = ov.steps {
            check_count("--steps", s, MAX_STEPS)?;
            spec.steps = s;
        }
        if let Some(t) = ov.trials {
            check_count("--trials", t, MAX_TRIALS)?;
            spec.trials = t;
        }
        if let Some(s) = ov.seed {
            spec.seed = s;
        }
        if let Some(d) = &ov.delays {
            spec.delays = d.clone();
        }
        if let Some(g) = ov.gain {
            spec.gains.method = g;
        }
        if let Some(p) = &ov.gains_file {
            spec.gains.method = GainMethod::File;
            spec.gains.path = Some(p.display().to_string());
            spec.gains.from_flag = true;
        }
        spec.gains.allow_unstable = ov.allow_unstable;
        if let Some(a) = ov.alpha {
            check_scalar("--alpha", a, true)?;
            spec.gains.alpha = Some(a);
        }
        for f in &ov.faults {
            spec.faults.push(parse_fault_override(f)?);
        }
        if let Some(on) = ov.fdi {
            spec.fdi.enabled = on;
        }
        apply_link_overrides(&mut spec.links, ov.variation, ov.processing, ov.drop)?;
        Scenario::resolve(spec, source)
    }

    /// Validates and resolves a parsed scenario.
    pub fn resolve(spec: ScenarioSpec, source: Source) -> Result<Self, ScenarioError> {
        check_run(&spec)?;
        let positions = resolve_sensors(&spec.sensors)?;
        let n = positions.len();
        let graph = match &spec.topology {
            TopologySpec::Cycle {} => Graph::cycle(n).map_err(in_field("topology")),
            TopologySpec::RingLattice { k } => {
                if *k == 0 || *k > n / 2 {
                    return Err(field(
                        "topology.k",
                        format!(
                            "must be in 1..={} (N/2 for N = {n} sensors; beyond that every sensor is linked to every other, use kind = \"complete\"), got {k}",
                            n / 2
                        ),
                    ));
                }
                Graph::ring_lattice(n, *k).map_err(in_field("topology"))
            }
            TopologySpec::RandomGeometric { radius } => {
                check_scalar("topology.radius", *radius, true)?;
                Graph::random_geometric(&positions, *radius).map_err(in_field("topology.radius"))
            }
            TopologySpec::Complete {} => Graph::complete(n).map_err(in_field("topology")),
            TopologySpec::Explicit { edges } => Graph::new(n, edges).map_err(in_field("topology.edges")),
        }?;
        let (W, weights_field) = match &spec.weights {
            WeightsSpec::Metropolis {} => (metropolis_weights(&graph), "weights"),
            WeightsSpec::Explicit { matrix } => {
                if let Some((r, row)) = matrix.iter().enumerate().find(|(_, r)| r.len() != n) {
                    return Err(field(
                        "weights.matrix",
                        format!("must be {n} x {n} (one row per sensor), but row {r} has {} entries", row.len()),
                    ));
                }
                if matrix.len() != n {
                    return Err(field("weights.matrix", format!("must be {n} x {n}, got {} rows", matrix.len())));
                }
                (DMatrix::from_fn(n, n, |i, j| matrix[i][j]), "weights.matrix")
            }
        };
        validate_weights(&graph, &W).map_err(in_field(weights_field))?;
        let delays = resolve_delays(&spec.delays, &graph, &positions)?;
        let x_0 = resolve_target(&spec.target)?;
        let n = positions.len() as f64;
        let xhat_0 = match spec.estimate.xhat_0 {
            Some(x) => {
                check_finite("estimate.xhat_0", &x)?;
                Vector6::from_row_slice(&x)
            }
            None => {
                let c = |a: usize| positions.iter().map(|p| p[a]).sum::<f64>() / n;
                Vector6::new(c(0), c(1), c(2), 0.0, 0.0, 0.0)
            }
        };
        let H: Vec<DMatrix<f64>> = (0..graph.n()).map(|i| H_matrix(&positions, &graph, i)).collect();
        let Dbar = H.iter().map(Dbar_block).collect();
        for (n, f) in spec.faults.iter().enumerate() {
            f.validate(&graph, &format!("faults[{n}]"))?;
        }
        let fdi = check_fdi(&spec)?;
        let links = spec.links.resolve()?;
        check_external_nodes(&spec.deployment.external_nodes, graph.n())?;
        Ok(Scenario {
            links,
            external_nodes: spec.deployment.external_nodes,
            faults: spec.faults,
            fdi,
            name: spec.name.unwrap_or_else(|| "scenario".to_string()),
            system: System {
                model: Ncv { T: spec.T, sigma_q: spec.noise.sigma_q },
                sigma_r: spec.noise.sigma_r,
                noise_model: spec.noise.model,
                positions,
                graph,
                W,
                matrix_weights: None,
                delays,
                x_0,
                xhat_0,
                H,
                Dbar,
            },
            delay_spec: spec.delays,
            gains: spec.gains,
            steps: spec.steps,
            trials: spec.trials,
            seed: spec.seed,
            source,
        })
    }

    /// Number of sensors `N`.
    pub fn n(&self) -> usize {
        self.system.n()
    }

    /// The scenario the filters run with the gains `g`: `self`, or with matrix weights a copy
    /// carrying them ([`System::matrix_weights`]).
    pub fn with_weights_of<'a>(&'a self, g: &ResolvedGains) -> std::borrow::Cow<'a, Scenario> {
        match &g.W {
            None => std::borrow::Cow::Borrowed(self),
            Some(W) => {
                let mut s = self.clone();
                s.system.matrix_weights = Some(W.clone());
                std::borrow::Cow::Owned(s)
            }
        }
    }

    /// Reads the gains file named by `gains.path` (relative to the scenario's folder; the
    /// built-in scenario carries its own) or by `--gains FILE` (relative to the current folder).
    /// A file designed for other sensor positions is refused naming the first that differs.
    pub fn read_gains_file(&self) -> Result<ResolvedGains, ScenarioError> {
        let name =
            self.gains.path.clone().ok_or_else(|| field("gains.path", "required when gains.method = \"file\""))?;
        let read = |p: &Path| std::fs::read_to_string(p).map(|t| (t, p.display().to_string()));
        let (text, shown) = match &self.source {
            _ if self.gains.from_flag => read(Path::new(&name))
                .map_err(|e| ScenarioError::Flag { flag: format!("--gains {name}"), msg: e.to_string() })?,
            Source::BuiltIn if name == "paper-gains.json" => {
                (PAPER_GAINS_JSON.to_string(), "built-in paper-gains.json".to_string())
            }
            Source::BuiltIn => read(Path::new(&name)).map_err(|e| field("gains.path", format!("{name}: {e}")))?,
            Source::File(f) => {
                let dir = f.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(Path::new("."));
                let p = dir.join(&name);
                read(&p).map_err(|e| {
                    let whence = match Path::new(&name).is_relative() {
                        true => format!(" (\"{name}\" is relative to the scenario's folder {})", dir.display()),
                        false => String::new(),
                    };
                    field("gains.path", format!("{}: {e}{whence}", p.display()))
                })?
            }
        };
        let g = ResolvedGains::parse(&text, &shown, &self.system.graph)?;
        let (theirs, ours) = (&g.record.positions, &self.system.positions);
        if !theirs.is_empty() && theirs != ours {
            let i = (0..theirs.len().max(ours.len())).find(|&i| theirs.get(i) != ours.get(i)).unwrap_or(0);
            let at = |p: Option<&[f64; 3]>| p.map_or("absent".to_string(), |p| format!("at {p:?}"));
            return Err(GainError::File {
                path: shown,
                msg: format!(
                    "designed for other sensor positions: sensor {i} is {} in the file, {} in the scenario (design gains for this scenario with `delaytrack design`)",
                    at(theirs.get(i)),
                    at(ours.get(i))
                ),
            }
            .into());
        }
        Ok(g)
    }
}

/// A count given on the command line (`--steps`, `--trials`) is in `1..=max`.
fn check_count(flag: &str, v: u64, max: u64) -> Result<(), ScenarioError> {
    match v {
        0 => Err(ScenarioError::Flag { flag: format!("{flag} 0"), msg: "must be at least 1".into() }),
        v if v > max => Err(ScenarioError::Flag { flag: format!("{flag} {v}"), msg: format!("must be at most {max}") }),
        _ => Ok(()),
    }
}

/// The run's own fields of a scenario: the sampling period, the noise, steps, trials, the gains.
fn check_run(spec: &ScenarioSpec) -> Result<(), ScenarioError> {
    if !(spec.T.is_finite() && spec.T > 0.0 && spec.T <= MAX_ABS) {
        return Err(field(
            "T",
            format!("sampling period must be a finite number > 0 and at most {MAX_ABS:e}, got {:?}", spec.T),
        ));
    }
    for (f, v) in [("noise.sigma_q", spec.noise.sigma_q), ("noise.sigma_r", spec.noise.sigma_r)] {
        if !(0.0..=MAX_ABS).contains(&v) {
            return Err(field(
                f,
                format!("noise standard deviation must be finite, >= 0 and at most {MAX_ABS:e}, got {v:?}"),
            ));
        }
    }
    if !(1..=MAX_STEPS).contains(&spec.steps) {
        return Err(field("steps", format!("must be in 1..={MAX_STEPS}, got {}", spec.steps)));
    }
    if !(1..=MAX_TRIALS).contains(&spec.trials) {
        return Err(field("trials", format!("must be in 1..={MAX_TRIALS}, got {}", spec.trials)));
    }
    if let Some(a) = spec.gains.alpha {
        check_scalar("gains.alpha", a, true)?;
    }
    if spec.gains.method == GainMethod::File && spec.gains.path.is_none() {
        return Err(field("gains.path", "required when gains.method = \"file\""));
    }
    Ok(())
}

/// The `[fdi]` table of a scenario, checked against its noise.
fn check_fdi(spec: &ScenarioSpec) -> Result<FdiSpec, ScenarioError> {
    let fdi = spec.fdi.clone();
    if fdi.window == 0 {
        return Err(field("fdi.window", "must be at least 1"));
    }
    if !(fdi.p_fa > 0.0 && fdi.p_fa < 1.0) {
        return Err(field("fdi.p_fa", format!("a probability in (0, 1), got {}", fdi.p_fa)));
    }
    if !(0.0..=1.0).contains(&fdi.downweight) {
        return Err(field("fdi.downweight", format!("a fraction in [0, 1], got {}", fdi.downweight)));
    }
    if fdi.enabled && spec.noise.model != NoiseModel::Tdoa {
        return Err(field("fdi.enabled", "the test's innovation covariance needs noise.model = \"tdoa\""));
    }
    if fdi.enabled && spec.noise.sigma_r <= 0.0 {
        return Err(field("fdi.enabled", "the test needs measurement noise: noise.sigma_r > 0"));
    }
    Ok(fdi)
}

fn resolve_sensors(s: &SensorsSpec) -> Result<Vec<[f64; 3]>, ScenarioError> {
    let positions = match s {
        SensorsSpec::Explicit { positions } => {
            if positions.len() > MAX_SENSORS {
                return Err(field(
                    "sensors.positions",
                    format!("{} sensors, more than the largest allowed, {MAX_SENSORS}", positions.len()),
                ));
            }
            for (i, p) in positions.iter().enumerate() {
                check_finite(&format!("sensors.positions[{i}]"), p)?;
            }
            positions.clone()
        }
        SensorsSpec::RandomBox { count, low, high, seed } => {
            if *count > MAX_SENSORS {
                return Err(field(
                    "sensors.count",
                    format!("{count} sensors, more than the largest allowed, {MAX_SENSORS}"),
                ));
            }
            check_finite("sensors.low", low)?;
            check_finite("sensors.high", high)?;
            if let Some(a) = (0..3).find(|&a| high[a] <= low[a]) {
                return Err(field(
                    "sensors.high",
                    format!("every coordinate must be above sensors.low, but entry {a} is {} <= {}", high[a], low[a]),
                ));
            }
            let mut rng = ChaCha8Rng::seed_from_u64(derive_seed(*seed, PURPOSE_SENSOR_POSITIONS, 0));
            (0..*count).map(|_| std::array::from_fn(|a| rng.random_range(low[a]..high[a]))).collect()
        }
    };
    if positions.len() < 2 {
        return Err(in_field("sensors")(NetworkError::TooFewSensors(positions.len())));
    }
    let scale = positions.iter().flatten().fold(1.0f64, |m, v| m.max(v.abs()));
    for i in 0..positions.len() {
        for j in i + 1..positions.len() {
            if crate::math::network::distance(&positions[i], &positions[j]) <= 1e-9 * scale {
                return Err(field(
                    "sensors",
                    format!("sensors {i} and {j} are at the same position {:?}", positions[i]),
                ));
            }
        }
    }
    let diffs = DMatrix::from_fn(positions.len() - 1, 3, |r, a| positions[r + 1][a] - positions[0][a]);
    if numerical_rank(&diffs, 1e-9) < 3 {
        return Err(field(
            "sensors",
            "all sensors lie on one plane (or line): the target position is not observable from TDOA; place at least one sensor off the plane",
        ));
    }
    Ok(positions)
}

fn resolve_delays(d: &DelaySpec, g: &Graph, positions: &[[f64; 3]]) -> Result<Delays, ScenarioError> {
    let n = g.n();
    let mut m = vec![vec![0i64; n]; n];
    let mut which = "delays";
    let taubar = match d {
        DelaySpec::Explicit { taubar, matrix, links } => {
            check_taubar("delays.taubar", *taubar)?;
            match (matrix, links) {
                (Some(_), Some(_)) => return Err(field("delays", "give either `matrix` or `links`, not both")),
                (None, None) => return Err(field("delays", "kind = \"explicit\" needs `matrix` or `links`")),
                (Some(mat), None) => {
                    if mat.len() != n || mat.iter().any(|r| r.len() != n) {
                        return Err(field("delays.matrix", format!("must be {n} x {n}")));
                    }
                    m = mat.clone();
                    which = "delays.matrix";
                }
                (None, Some(ls)) => {
                    let mut listed = vec![vec![false; n]; n];
                    for l in ls {
                        if l.from >= n || l.to >= n {
                            return Err(field(
                                "delays.links",
                                format!("link {} -> {} names a missing sensor (sensors are 0..{n})", l.from, l.to),
                            ));
                        }
                        if std::mem::replace(&mut listed[l.to][l.from], true) {
                            return Err(field("delays.links", format!("link {} -> {} is listed twice", l.from, l.to)));
                        }
                        m[l.to][l.from] = l.tau;
                    }
                    which = "delays.links";
                }
            }
            *taubar
        }
        DelaySpec::Constant { value, taubar } => {
            if *value < 0 {
                return Err(field("delays.value", format!("a delay must be >= 0 steps, got {value}")));
            }
            if *value as u64 > MAX_TAUBAR as u64 {
                return Err(field(
                    "delays.value",
                    format!("delay {value} is above the largest allowed, {MAX_TAUBAR} steps"),
                ));
            }
            if let Some(t) = taubar {
                check_taubar("delays.taubar", *t)?;
            }
            for &[i, j] in g.edges() {
                m[i][j] = *value;
                m[j][i] = *value;
            }
            which = "delays.value";
            taubar.unwrap_or(*value as usize)
        }
        DelaySpec::UniformRandom { taubar, seed } => {
            check_taubar("delays.taubar", *taubar)?;
            let mut rng = ChaCha8Rng::seed_from_u64(derive_seed(*seed, PURPOSE_DELAYS, 0));
            for i in 0..n {
                for &j in g.neighbors(i) {
                    m[i][j] = rng.random_range(0..=*taubar as i64);
                }
            }
            *taubar
        }
        DelaySpec::Distance { taubar, steps_per_unit } => {
            check_taubar("delays.taubar", *taubar)?;
            check_scalar("delays.steps_per_unit", *steps_per_unit, false)?;
            which = "delays.steps_per_unit";
            for &[i, j] in g.edges() {
                let t = (steps_per_unit * crate::math::network::distance(&positions[i], &positions[j])).round() as i64;
                m[i][j] = t;
                m[j][i] = t;
            }
            *taubar
        }
    };
    Delays::new(g, &m, taubar).map_err(in_field(which))
}

fn resolve_target(t: &TargetSpec) -> Result<Vector6<f64>, ScenarioError> {
    match t {
        TargetSpec::Explicit { state } => {
            check_finite("target.state", state)?;
            Ok(Vector6::from_row_slice(state))
        }
        TargetSpec::RandomBox { low, high, velocity_low, velocity_high, seed } => {
            for (f, v) in [
                ("target.low", low),
                ("target.high", high),
                ("target.velocity_low", velocity_low),
                ("target.velocity_high", velocity_high),
            ] {
                check_finite(f, v)?;
            }
            if let Some(a) = (0..3).find(|&a| high[a] <= low[a]) {
                return Err(field(
                    "target.high",
                    format!("every coordinate must be above target.low, but entry {a} is {} <= {}", high[a], low[a]),
                ));
            }
            if let Some(a) = (0..3).find(|&a| velocity_high[a] < velocity_low[a]) {
                return Err(field(
                    "target.velocity_high",
                    format!(
                        "every entry must be at least target.velocity_low, but entry {a} is {} < {}",
                        velocity_high[a], velocity_low[a]
                    ),
                ));
            }
            let mut rng = ChaCha8Rng::seed_from_u64(derive_seed(*seed, PURPOSE_TARGET_START, 0));
            let p: [f64; 3] = std::array::from_fn(|a| rng.random_range(low[a]..high[a]));
            let v: [f64; 3] = std::array::from_fn(|a| {
                if velocity_high[a] > velocity_low[a] {
                    rng.random_range(velocity_low[a]..velocity_high[a])
                } else {
                    velocity_low[a]
                }
            });
            Ok(Vector6::new(p[0], p[1], p[2], v[0], v[1], v[2]))
        }
    }
}
