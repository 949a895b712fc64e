//! Feedback gains `K = blockdiag(K_i)` (docs/design.md §4).
//!
//! - [`tuned`]: a pure-Rust two-parameter family certified by the exact augmented spectral radius;
//! - [`local`]: each sensor's own member of that family from its geometry and link delays, O(N);
//! - `lmi` (cargo feature `lmi`): the paper's LMI design through the clarabel SDP solver;
//! - a gains file (JSON) written by `delaytrack design` and read by a scenario's `file` method.

pub(crate) mod bfgs;
pub mod information;
#[cfg(feature = "lmi")]
pub mod lmi;
pub mod local;
pub mod matrix_weights;
pub mod optimal;
pub mod params;
pub mod tuned;
pub mod weights;

use crate::math::system::MatrixWeights;
use nalgebra::Matrix6;
use serde::{Deserialize, Serialize};
use thiserror::Error;

/// The resolved gains with the record of their design.
#[derive(Debug, Clone)]
pub struct ResolvedGains {
    pub K: Vec<Matrix6<f64>>,
    pub record: GainsFile,
    /// The record's matrix consensus weights, validated against the scenario's graph
    /// ([`GainsFile::matrix_weights`]); `None`: the scenario's scalar weights.
    pub W: Option<MatrixWeights>,
}

impl ResolvedGains {
    /// Gains without matrix weights (the filters use the scenario's scalar weights).
    pub fn scalar(record: GainsFile, K: Vec<Matrix6<f64>>) -> Self {
        ResolvedGains { K, record, W: None }
    }

    /// Parses a gains file for the sensors of `graph`: its gains ([`GainsFile::parse`]) and,
    /// when it has them, its matrix weights checked against `graph` ([`GainsFile::matrix_weights`]).
    pub fn parse(text: &str, path: &str, graph: &crate::math::network::Graph) -> Result<Self, GainError> {
        let (record, K) = GainsFile::parse(text, path, graph.n())?;
        let W = record.matrix_weights(path, graph)?;
        Ok(ResolvedGains { K, record, W })
    }
}

#[derive(Debug, Error)]
pub enum GainError {
    #[error("gains file {path}: {msg}")]
    File { path: String, msg: String },
    #[error("gains file {path}: expected {n} gains of 6 x 6 (N x 6 x 6), {msg}")]
    Shape { path: String, n: usize, msg: String },
    /// A matrix consensus weight of the file breaks a rule; `field` names it (`weights[3].matrix`).
    #[error("gains file {path}: {field}: {msg}")]
    Weights { path: String, field: String, msg: String },
    #[error("gain design failed: {0}")]
    Design(String),
    /// The predicted MSE the design minimises could not be evaluated.
    #[error("gain design failed: {0}")]
    Prediction(#[from] crate::math::prediction::PredictionError),
    /// A closed loop of the design could not be built or its radius solved.
    #[error("gain design failed: {0}")]
    Analysis(#[from] crate::math::analysis::AnalysisError),
    /// An eigenvalue solve of the design failed.
    #[error("gain design failed: {0}")]
    Linalg(#[from] crate::math::linalg::LinalgError),
    /// The LMI could not be set up or solved.
    #[cfg(feature = "lmi")]
    #[error("gain design failed: {0}")]
    Lmi(#[from] lmi::LmiError),
    #[error("gains.method = \"lmi\" needs the `lmi` cargo feature (build with `--features lmi`); use \"tuned\" or \"file\" otherwise")]
    LmiUnavailable,
}

impl GainError {
    /// The exit code of a gain error wherever it surfaces (a command, a launch, a role): 2 for
    /// bad input (an unreadable or misshapen gains file, a build without the LMI), 1 otherwise.
    pub fn exit_code(&self) -> i32 {
        match self {
            GainError::File { .. } | GainError::Shape { .. } | GainError::LmiUnavailable => 2,
            _ => 1,
        }
    }
}

/// A designed gain set with how it was obtained.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct GainsFile {
    /// `lmi`, `tuned`, ...
    pub method: String,
    /// Free-form facts of the design (alpha, margin, solver status, certified radius, ...).
    #[serde(default)]
    pub info: serde_json::Map<String, serde_json::Value>,
    /// Sensor positions the gains were designed for (checked against the scenario).
    #[serde(default)]
    pub positions: Vec<[f64; 3]>,
    /// `K_i`, row-major, N x 6 x 6.
    pub gains: Vec<Vec<Vec<f64>>>,
    /// Matrix consensus weights `W_ij` (6 x 6 per link, self blocks `W_ii` included, rows
    /// summing to `I`), designed jointly with the gains; absent: the scenario's scalar weights.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub weights: Option<Vec<LinkWeight>>,
}

/// One block `W_ij` of the matrix consensus weights of a gains file: what sensor `to` = `i`
/// applies to the estimate of `from` = `j` (`to == from`: the self block `W_ii`).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct LinkWeight {
    pub to: usize,
    pub from: usize,
    /// `W_ij`, row-major, 6 x 6.
    pub matrix: Vec<Vec<f64>>,
}

/// Largest entry of `sum_j W_ij - I` a gains file's weights may have (the designer writes
/// `W_ii = I - sum_{j != i} W_ij`, whose sum is `I` to rounding).
pub const WEIGHT_ROW_SUM_TOL: f64 = 1e-9;

impl GainsFile {
    pub fn new(
        method: &str,
        info: serde_json::Map<String, serde_json::Value>,
        positions: &[[f64; 3]],
        K: &[Matrix6<f64>],
    ) -> Self {
        GainsFile {
            method: method.to_string(),
            info,
            positions: positions.to_vec(),
            gains: K.iter().map(to_rows).collect(),
            weights: None,
        }
    }

    /// The same record carrying the matrix weights `W` (per sensor, self first, then the
    /// neighbours in `graph` order, as [`crate::math::prediction::MsePredictor::links_of`]).
    pub fn with_matrix_weights(mut self, graph: &crate::math::network::Graph, W: &MatrixWeights) -> Self {
        self.weights = Some(link_weights(graph, W));
        self
    }

    /// The file's matrix weights in filter order (per sensor `i`: `W_ii`, then `W_ij` for the
    /// neighbours of `graph` in order; a link the file leaves out weighs 0), or `None` when the
    /// file has none. Each block must be 6 x 6 and finite, sit on an edge of `graph` (or be a
    /// self block), appear once, and every row must sum to `I` within [`WEIGHT_ROW_SUM_TOL`].
    pub fn matrix_weights(
        &self,
        path: &str,
        graph: &crate::math::network::Graph,
    ) -> Result<Option<MatrixWeights>, GainError> {
        let Some(list) = &self.weights else { return Ok(None) };
        let n = graph.n();
        let err = |field: String, msg: String| GainError::Weights { path: path.into(), field, msg };
        let mut W: MatrixWeights = (0..n).map(|i| vec![Matrix6::zeros(); 1 + graph.neighbors(i).len()]).collect();
        let mut seen: Vec<Vec<bool>> = W.iter().map(|r| vec![false; r.len()]).collect();
        for (e, lw) in list.iter().enumerate() {
            let at = format!("weights[{e}] (to {}, from {})", lw.to, lw.from);
            if lw.to >= n || lw.from >= n {
                return Err(err(at, format!("the network has sensors 0..{n}")));
            }
            let slot = if lw.to == lw.from {
                0
            } else {
                match graph.neighbors(lw.to).iter().position(|&j| j == lw.from) {
                    Some(p) => p + 1,
                    None => {
                        return Err(err(at, format!("{} -> {} is not an edge of the graph", lw.from, lw.to)));
                    }
                }
            };
            let m = &lw.matrix;
            if m.len() != 6 || m.iter().any(|r| r.len() != 6) {
                let shape = m.iter().map(|r| r.len()).collect::<Vec<_>>();
                return Err(err(format!("{at}.matrix"), format!("must be 6 x 6, got {} rows of {shape:?}", m.len())));
            }
            if m.iter().flatten().any(|v| !v.is_finite()) {
                return Err(err(format!("{at}.matrix"), "has a non-finite entry".into()));
            }
            if std::mem::replace(&mut seen[lw.to][slot], true) {
                return Err(err(at, "appears twice".into()));
            }
            W[lw.to][slot] = Matrix6::from_fn(|r, c| m[r][c]);
        }
        for (i, row) in W.iter().enumerate() {
            let dev = (row.iter().sum::<Matrix6<f64>>() - Matrix6::identity()).amax();
            if dev > WEIGHT_ROW_SUM_TOL {
                return Err(err(
                    format!("weights (to {i})"),
                    format!("the blocks W_{i}j sum to I only within {dev:.3e} (allowed {WEIGHT_ROW_SUM_TOL:e})"),
                ));
            }
        }
        Ok(Some(W))
    }

    /// Parses and shape-checks a gains file for `n` sensors.
    pub fn parse(text: &str, path: &str, n: usize) -> Result<(GainsFile, Vec<Matrix6<f64>>), GainError> {
        let f: GainsFile =
            serde_json::from_str(text).map_err(|e| GainError::File { path: path.into(), msg: e.to_string() })?;
        let shape = |msg: String| GainError::Shape { path: path.into(), n, msg };
        if f.gains.len() != n {
            return Err(shape(format!("found {} gains", f.gains.len())));
        }
        let mut K = Vec::with_capacity(n);
        for (i, g) in f.gains.iter().enumerate() {
            if g.len() != 6 || g.iter().any(|r| r.len() != 6) {
                return Err(shape(format!(
                    "gain {i} is {} x {:?}",
                    g.len(),
                    g.iter().map(|r| r.len()).collect::<Vec<_>>()
                )));
            }
            if g.iter().flatten().any(|v| !v.is_finite()) {
                return Err(shape(format!("gain {i} has a non-finite entry")));
            }
            K.push(Matrix6::from_fn(|r, c| g[r][c]));
        }
        Ok((f, K))
    }
}

/// Matrix weights in filter order (per sensor `i`: `W_ii`, then the neighbours of `graph`) as
/// the blocks of a gains file.
pub fn link_weights(graph: &crate::math::network::Graph, W: &MatrixWeights) -> Vec<LinkWeight> {
    let mut list = Vec::new();
    for (i, row) in W.iter().enumerate() {
        for (&j, Wl) in std::iter::once(&i).chain(graph.neighbors(i)).zip(row) {
            list.push(LinkWeight { to: i, from: j, matrix: to_rows(Wl) });
        }
    }
    list
}

/// `K_i` as nested rows.
pub fn to_rows(K: &Matrix6<f64>) -> Vec<Vec<f64>> {
    (0..6).map(|r| (0..6).map(|c| K[(r, c)]).collect()).collect()
}
