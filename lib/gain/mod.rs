//! Feedback gains `K = blockdiag(K_i)` (docs/design.md §4).
//!
//! - [`tuned`]: a pure-Rust two-parameter family certified by the exact augmented spectral radius;
//! - [`local`]: each sensor's own member of that family from its geometry and link delays, O(N);
//! - `lmi` (cargo feature `lmi`): the paper's LMI design through the clarabel SDP solver;
//! - a gains file (JSON) written by `delaytrack design` and read by a scenario's `file` method.

pub(crate) mod bfgs;
#[cfg(feature = "lmi")]
pub mod lmi;
pub mod local;
pub mod matrix_weights;
pub mod optimal;
pub mod tuned;
pub mod weights;

use nalgebra::Matrix6;
use serde::{Deserialize, Serialize};
use thiserror::Error;

#[derive(Debug, Error)]
pub enum GainError {
    #[error("gains file {path}: {msg}")]
    File { path: String, msg: String },
    #[error("gains file {path}: expected {n} gains of 6 x 6 (N x 6 x 6), {msg}")]
    Shape { path: String, n: usize, msg: String },
    #[error("gain design failed: {0}")]
    Design(String),
    #[error("gains.method = \"lmi\" needs the `lmi` cargo feature (build with `--features lmi`); use \"tuned\" or \"file\" otherwise")]
    LmiUnavailable,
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
}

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
        }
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

/// `K_i` as nested rows.
pub fn to_rows(K: &Matrix6<f64>) -> Vec<Vec<f64>> {
    (0..6).map(|r| (0..6).map(|c| K[(r, c)]).collect()).collect()
}
