//! Scenarios: the TOML description of a tracking problem, its validation, and its resolution
//! into concrete positions, graph, weights, delays and gains.
//!
//! Every random draw of a scenario comes from a generator seeded for that purpose (sensor
//! positions, delays, target state), so a scenario file and its seeds fix the whole problem.
#![allow(non_snake_case)]

use std::path::{Path, PathBuf};

use nalgebra::{DMatrix, Matrix6, Vector6};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::gain::{GainError, GainsFile};
use crate::linalg::numerical_rank;
use crate::measurement::{Dbar_block, H_matrix, NoiseModel, TdoaMeasurement};
use crate::model::{MotionModel, Ncv};
use crate::network::{metropolis_weights, validate_weights, Delays, Graph, NetworkError};

/// The built-in default scenario (the paper's simulation section).
pub const PAPER_TOML: &str = include_str!("../ipc_config/paper.toml");
/// The LMI gains of `paper.toml`, written by `delaytrack design --method lmi`.
pub const PAPER_GAINS_JSON: &str = include_str!("../ipc_config/paper-gains.json");

/// Anything wrong with a scenario. Every message names the field.
#[derive(Debug, Error)]
pub enum ScenarioError {
    #[error("cannot read scenario {path}: {msg}")]
    Read { path: String, msg: String },
    #[error("scenario {path}: {msg}")]
    Parse { path: String, msg: String },
    #[error("scenario field `{field}`: {msg}")]
    Field { field: String, msg: String },
    #[error("scenario: {0}")]
    Network(#[from] NetworkError),
    #[error("scenario gains: {0}")]
    Gains(#[from] GainError),
}

fn field(f: &str, msg: impl Into<String>) -> ScenarioError {
    ScenarioError::Field { field: f.to_string(), msg: msg.into() }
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
#[serde(tag = "kind", rename_all = "kebab-case", deny_unknown_fields)]
pub enum SensorsSpec {
    Explicit { positions: Vec<[f64; 3]> },
    RandomBox { count: usize, low: [f64; 3], high: [f64; 3], seed: u64 },
}

/// `[topology]`.
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(tag = "kind", rename_all = "kebab-case", deny_unknown_fields)]
pub enum TopologySpec {
    Cycle {},
    RingLattice { k: usize },
    RandomGeometric { radius: f64 },
    Complete {},
    Explicit { edges: Vec<[usize; 2]> },
}

/// `[weights]`.
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(tag = "kind", rename_all = "kebab-case", deny_unknown_fields)]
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
#[serde(tag = "kind", rename_all = "kebab-case", deny_unknown_fields)]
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
#[serde(tag = "kind", rename_all = "kebab-case", deny_unknown_fields)]
pub enum TargetSpec {
    Explicit { state: [f64; 6] },
    RandomBox { low: [f64; 3], high: [f64; 3], velocity_low: [f64; 3], velocity_high: [f64; 3], seed: u64 },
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
    /// ([`crate::gain::optimal`]).
    Optimal,
    /// Minimises the worst predicted MSE over the actual delays, every link at `taubar`, and no
    /// delay; certified stable on each.
    RobustOptimal,
    /// Each sensor's gain from its own geometry and its links' delays ([`crate::gain::local`]),
    /// O(N); certified afterwards by the (sparse) augmented radius.
    Local,
}

impl GainMethod {
    /// The name used in scenario files and on the command line.
    pub fn as_str(&self) -> &'static str {
        match self {
            GainMethod::Lmi => "lmi",
            GainMethod::Tuned => "tuned",
            GainMethod::File => "file",
            GainMethod::Optimal => "optimal",
            GainMethod::RobustOptimal => "robust-optimal",
            GainMethod::Local => "local",
        }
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
    /// `constant:D`, `uniform:TAUBAR:SEED` or `zero`.
    pub delays: Option<String>,
    /// Gain method name.
    pub gain: Option<String>,
}

/// A fully resolved scenario: everything the filter, the simulator and the deployment need.
#[derive(Debug, Clone)]
pub struct Scenario {
    pub name: String,
    pub spec: ScenarioSpec,
    pub source: Source,
    pub T: f64,
    pub sigma_q: f64,
    pub sigma_r: f64,
    pub noise_model: NoiseModel,
    pub positions: Vec<[f64; 3]>,
    pub graph: Graph,
    pub W: DMatrix<f64>,
    pub delays: Delays,
    pub x_0: Vector6<f64>,
    pub xhat_0: Vector6<f64>,
    pub steps: u64,
    pub trials: u64,
    pub seed: u64,
    /// `H_i` per sensor (eq. 7).
    pub H: Vec<DMatrix<f64>>,
    /// `H_i^T H_i` per sensor.
    pub Dbar: Vec<Matrix6<f64>>,
}

/// The resolved gains with the record of their design.
#[derive(Debug, Clone)]
pub struct ResolvedGains {
    pub K: Vec<Matrix6<f64>>,
    pub record: GainsFile,
}

fn check_finite(name: &str, v: &[f64]) -> Result<(), ScenarioError> {
    match v.iter().position(|x| !x.is_finite()) {
        Some(i) => Err(field(name, format!("entry {i} is {}, not a finite number", v[i]))),
        None => Ok(()),
    }
}

/// A 64-bit mix (splitmix64 finaliser) to derive independent seeds per purpose and trial.
pub fn derive_seed(seed: u64, purpose: u64, index: u64) -> u64 {
    let mut z = seed ^ purpose.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ index.wrapping_mul(0xD1B5_4A32_D192_ED03);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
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
            let text = std::fs::read_to_string(p)
                .map_err(|e| ScenarioError::Read { path: p.display().to_string(), msg: e.to_string() })?;
            Ok((ScenarioSpec::parse(&text, &p.display().to_string())?, Source::File(p.to_path_buf())))
        }
    }
}

/// Parses a `--delays` override: `constant:D`, `zero`, or `uniform:TAUBAR[:SEED]`.
pub fn parse_delay_override(s: &str) -> Result<DelaySpec, ScenarioError> {
    let parts: Vec<&str> = s.split(':').collect();
    let num =
        |p: &str| p.parse::<i64>().map_err(|_| field("--delays", format!("`{p}` is not a whole number in `{s}`")));
    match parts.as_slice() {
        ["zero"] => Ok(DelaySpec::Constant { value: 0, taubar: None }),
        ["constant", d] => Ok(DelaySpec::Constant { value: num(d)?, taubar: None }),
        ["uniform", t] => Ok(DelaySpec::UniformRandom { taubar: num(t)?.max(0) as usize, seed: 0 }),
        ["uniform", t, seed] => {
            Ok(DelaySpec::UniformRandom { taubar: num(t)?.max(0) as usize, seed: num(seed)? as u64 })
        }
        _ => Err(field("--delays", format!("`{s}` is not one of constant:D, zero, uniform:TAUBAR[:SEED]"))),
    }
}

impl Scenario {
    /// Loads, applies overrides and validates a scenario (gains are resolved separately with
    /// [`Scenario::resolve_gains`], since designing them can take a while).
    pub fn load(path: Option<&Path>, ov: &Overrides) -> Result<Self, ScenarioError> {
        let (mut spec, source) = load_spec(path)?;
        if let Some(s) = ov.steps {
            spec.steps = s;
        }
        if let Some(t) = ov.trials {
            spec.trials = t;
        }
        if let Some(s) = ov.seed {
            spec.seed = s;
        }
        if let Some(d) = &ov.delays {
            spec.delays = parse_delay_override(d)?;
        }
        if let Some(g) = &ov.gain {
            spec.gains.method = match g.as_str() {
                "lmi" => GainMethod::Lmi,
                "tuned" => GainMethod::Tuned,
                "file" => GainMethod::File,
                "optimal" => GainMethod::Optimal,
                "robust-optimal" => GainMethod::RobustOptimal,
                "local" => GainMethod::Local,
                other => {
                    return Err(field(
                        "--gain",
                        format!("unknown gain method `{other}` (lmi, tuned, file, optimal, robust-optimal, local)"),
                    ))
                }
            };
        }
        Scenario::resolve(spec, source)
    }

    /// Validates and resolves a parsed scenario.
    pub fn resolve(spec: ScenarioSpec, source: Source) -> Result<Self, ScenarioError> {
        if !(spec.T.is_finite() && spec.T > 0.0) {
            return Err(field("T", format!("sampling period must be a finite number > 0, got {}", spec.T)));
        }
        for (f, v) in [("noise.sigma_q", spec.noise.sigma_q), ("noise.sigma_r", spec.noise.sigma_r)] {
            if !v.is_finite() || v < 0.0 {
                return Err(field(f, format!("noise standard deviation must be finite and >= 0, got {v}")));
            }
        }
        if spec.steps == 0 {
            return Err(field("steps", "must be at least 1"));
        }
        if spec.trials == 0 {
            return Err(field("trials", "must be at least 1"));
        }
        let positions = resolve_sensors(&spec.sensors)?;
        let graph = match &spec.topology {
            TopologySpec::Cycle {} => Graph::cycle(positions.len()),
            TopologySpec::RingLattice { k } => {
                if *k == 0 {
                    return Err(field("topology.k", "must be at least 1"));
                }
                Graph::ring_lattice(positions.len(), *k)
            }
            TopologySpec::RandomGeometric { radius } => {
                if !radius.is_finite() || *radius <= 0.0 {
                    return Err(field("topology.radius", format!("must be a finite number > 0, got {radius}")));
                }
                Graph::random_geometric(&positions, *radius)
            }
            TopologySpec::Complete {} => Graph::complete(positions.len()),
            TopologySpec::Explicit { edges } => Graph::new(positions.len(), edges),
        }?;
        let W = match &spec.weights {
            WeightsSpec::Metropolis {} => metropolis_weights(&graph),
            WeightsSpec::Explicit { matrix } => {
                let n = graph.n();
                if matrix.len() != n || matrix.iter().any(|r| r.len() != n) {
                    return Err(field("weights.matrix", format!("must be {n} x {n}")));
                }
                DMatrix::from_fn(n, n, |i, j| matrix[i][j])
            }
        };
        validate_weights(&graph, &W)?;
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
        Ok(Scenario {
            name: spec.name.clone().unwrap_or_else(|| "scenario".to_string()),
            T: spec.T,
            sigma_q: spec.noise.sigma_q,
            sigma_r: spec.noise.sigma_r,
            noise_model: spec.noise.model,
            positions,
            graph,
            W,
            delays,
            x_0,
            xhat_0,
            steps: spec.steps,
            trials: spec.trials,
            seed: spec.seed,
            H,
            Dbar,
            spec,
            source,
        })
    }

    /// Number of sensors `N`.
    pub fn n(&self) -> usize {
        self.graph.n()
    }

    /// The target model.
    pub fn model(&self) -> Ncv {
        Ncv { T: self.T, sigma_q: self.sigma_q }
    }

    /// `F` of the target model.
    pub fn F(&self) -> Matrix6<f64> {
        self.model().F()
    }

    /// The measurement model.
    pub fn measurement(&self) -> TdoaMeasurement {
        TdoaMeasurement::new(self.positions.clone(), self.graph.clone(), self.sigma_r, self.noise_model)
    }

    /// The same delays with every link at `taubar` (the worst case of DESIGN section 4).
    pub fn worst_case_delays(&self) -> Delays {
        Delays::constant(&self.graph, self.delays.taubar(), self.delays.taubar())
            .expect("taubar is within its own bound")
    }

    /// Reads the gains file named by `gains.path` (relative to the scenario's folder; the
    /// built-in scenario carries its own).
    pub fn read_gains_file(&self) -> Result<ResolvedGains, ScenarioError> {
        let name =
            self.spec.gains.path.clone().ok_or_else(|| field("gains.path", "required when gains.method = \"file\""))?;
        let (text, shown) = match &self.source {
            Source::BuiltIn if name == "paper-gains.json" => {
                (PAPER_GAINS_JSON.to_string(), "built-in paper-gains.json".to_string())
            }
            Source::BuiltIn => {
                let p = PathBuf::from(&name);
                (
                    std::fs::read_to_string(&p).map_err(|e| field("gains.path", format!("{}: {e}", p.display())))?,
                    p.display().to_string(),
                )
            }
            Source::File(f) => {
                let p = f.parent().unwrap_or(Path::new(".")).join(&name);
                (
                    std::fs::read_to_string(&p).map_err(|e| field("gains.path", format!("{}: {e}", p.display())))?,
                    p.display().to_string(),
                )
            }
        };
        let (record, K) = GainsFile::parse(&text, &shown, self.n())?;
        if !record.positions.is_empty() && record.positions != self.positions {
            tracing::warn!("gains file {shown} was designed for other sensor positions than this scenario's");
        }
        Ok(ResolvedGains { K, record })
    }
}

fn resolve_sensors(s: &SensorsSpec) -> Result<Vec<[f64; 3]>, ScenarioError> {
    let positions = match s {
        SensorsSpec::Explicit { positions } => {
            for (i, p) in positions.iter().enumerate() {
                check_finite(&format!("sensors.positions[{i}]"), p)?;
            }
            positions.clone()
        }
        SensorsSpec::RandomBox { count, low, high, seed } => {
            check_finite("sensors.low", low)?;
            check_finite("sensors.high", high)?;
            if (0..3).any(|a| high[a] <= low[a]) {
                return Err(field("sensors.high", "every coordinate must be above sensors.low"));
            }
            let mut rng = ChaCha8Rng::seed_from_u64(derive_seed(*seed, 1, 0));
            (0..*count).map(|_| std::array::from_fn(|a| rng.random_range(low[a]..high[a]))).collect()
        }
    };
    if positions.len() < 2 {
        return Err(ScenarioError::Network(NetworkError::TooFewSensors(positions.len())));
    }
    let scale = positions.iter().flatten().fold(1.0f64, |m, v| m.max(v.abs()));
    for i in 0..positions.len() {
        for j in i + 1..positions.len() {
            if crate::network::distance(&positions[i], &positions[j]) <= 1e-9 * scale {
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
    let taubar = match d {
        DelaySpec::Explicit { taubar, matrix, links } => {
            match (matrix, links) {
                (Some(_), Some(_)) => return Err(field("delays", "give either `matrix` or `links`, not both")),
                (None, None) => return Err(field("delays", "kind = \"explicit\" needs `matrix` or `links`")),
                (Some(mat), None) => {
                    if mat.len() != n || mat.iter().any(|r| r.len() != n) {
                        return Err(field("delays.matrix", format!("must be {n} x {n}")));
                    }
                    m = mat.clone();
                }
                (None, Some(ls)) => {
                    for l in ls {
                        if l.from >= n || l.to >= n {
                            return Err(field(
                                "delays.links",
                                format!("link {} -> {} names a missing sensor", l.from, l.to),
                            ));
                        }
                        m[l.to][l.from] = l.tau;
                    }
                }
            }
            *taubar
        }
        DelaySpec::Constant { value, taubar } => {
            if *value < 0 {
                return Err(ScenarioError::Network(NetworkError::DelayNegative { i: 0, j: 1, tau: *value }));
            }
            for &[i, j] in g.edges() {
                m[i][j] = *value;
                m[j][i] = *value;
            }
            taubar.unwrap_or(*value as usize)
        }
        DelaySpec::UniformRandom { taubar, seed } => {
            let mut rng = ChaCha8Rng::seed_from_u64(derive_seed(*seed, 2, 0));
            for i in 0..n {
                for &j in g.neighbors(i) {
                    m[i][j] = rng.random_range(0..=*taubar as i64);
                }
            }
            *taubar
        }
        DelaySpec::Distance { taubar, steps_per_unit } => {
            if !steps_per_unit.is_finite() || *steps_per_unit < 0.0 {
                return Err(field("delays.steps_per_unit", format!("must be finite and >= 0, got {steps_per_unit}")));
            }
            for &[i, j] in g.edges() {
                let t = (steps_per_unit * crate::network::distance(&positions[i], &positions[j])).round() as i64;
                m[i][j] = t;
                m[j][i] = t;
            }
            *taubar
        }
    };
    Ok(Delays::new(g, &m, taubar)?)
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
            if (0..3).any(|a| high[a] <= low[a] || velocity_high[a] < velocity_low[a]) {
                return Err(field("target", "each `high` must be above its `low`"));
            }
            let mut rng = ChaCha8Rng::seed_from_u64(derive_seed(*seed, 3, 0));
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
