//! Fault injection: a sensor's TDOA measurement `y_i(k)` (eq. 5-7) made wrong on purpose, to
//! exercise the local fault detection and isolation of [`crate::math::fdi`].
//!
//! A fault acts on sensor `i` for the steps `start..=end` (`end` omitted: to the last step), on
//! one of its TDOA values (the one with neighbour `neighbor`) or on all of them:
//!
//! ```text
//! bias:  y_ij(k) = H_ij x_k + nu_ij(k) + magnitude                    (constant offset, m^2)
//! stuck: y_ij(k) = y_ij(start)                                        (value frozen)
//! noise: y_ij(k) = H_ij x_k + sqrt(magnitude) (y_ij(k) - H_ij x_k)    (variance x magnitude)
//! ```
//!
//! Faults are applied in [`crate::run::simulation::TrialInputs::generate`] after the noise is drawn, with
//! no random draw of their own: the other sensors' measurements, and the faulty sensor's outside
//! the fault window, are bit for bit those of the fault-free run. The deployment's supervisor
//! uses the same function, so it sees the same faults.

use nalgebra::{DMatrix, Vector6};
use serde::{Deserialize, Serialize};

use crate::math::network::Graph;
use crate::run::limits::ScenarioError;

/// What a fault does to the measurement.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum FaultKind {
    /// A constant offset `magnitude` (m^2) added to the value.
    Bias,
    /// The value frozen at its value of step `start` (`magnitude` is ignored).
    Stuck,
    /// The noise variance multiplied by `magnitude` (>= 0).
    Noise,
}

impl FaultKind {
    pub fn as_str(&self) -> &'static str {
        match self {
            FaultKind::Bias => "bias",
            FaultKind::Stuck => "stuck",
            FaultKind::Noise => "noise",
        }
    }
}

/// One `[[faults]]` entry of a scenario (or one `--fault` option).
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct FaultSpec {
    pub sensor: usize,
    pub kind: FaultKind,
    /// First faulty step (>= 1).
    pub start: u64,
    /// Last faulty step (inclusive); default: the last step of the run.
    #[serde(default)]
    pub end: Option<u64>,
    /// Offset (bias, m^2), variance factor (noise), ignored (stuck).
    #[serde(default)]
    pub magnitude: f64,
    /// Only the TDOA value with this neighbour; default: every value of the sensor.
    #[serde(default)]
    pub neighbor: Option<usize>,
}

impl FaultSpec {
    /// Whether the fault acts at step `k`.
    pub fn active(&self, k: u64) -> bool {
        k >= self.start && self.end.is_none_or(|e| k <= e)
    }

    /// Checks the fault against the graph; `at` names the field in messages.
    pub fn validate(&self, g: &Graph, at: &str) -> Result<(), ScenarioError> {
        let f = |name: &str, msg: String| ScenarioError::Field { field: format!("{at}.{name}"), msg };
        if self.sensor >= g.n() {
            return Err(f("sensor", format!("sensor {} does not exist (N = {})", self.sensor, g.n())));
        }
        if self.start == 0 {
            return Err(f("start", "steps start at 1".into()));
        }
        if let Some(e) = self.end {
            if e < self.start {
                return Err(f("end", format!("end {e} is before start {}", self.start)));
            }
        }
        if !self.magnitude.is_finite() {
            return Err(f("magnitude", format!("must be a finite number, got {}", self.magnitude)));
        }
        if self.kind == FaultKind::Noise && self.magnitude < 0.0 {
            return Err(f("magnitude", format!("a variance factor must be >= 0, got {}", self.magnitude)));
        }
        if let Some(j) = self.neighbor {
            if !g.neighbors(self.sensor).contains(&j) {
                return Err(f("neighbor", format!("{j} is not a neighbour of sensor {}", self.sensor)));
            }
        }
        Ok(())
    }
}

/// Parses `--fault KIND:SENSOR:START[:END]:MAGNITUDE`, e.g. `bias:2:400:2.5` or `noise:0:100:300:9`.
pub fn parse_fault_override(s: &str) -> Result<FaultSpec, ScenarioError> {
    let bad = |msg: String| ScenarioError::Field { field: "--fault".into(), msg };
    let p: Vec<&str> = s.split(':').collect();
    if p.len() != 4 && p.len() != 5 {
        return Err(bad(format!("`{s}` is not KIND:SENSOR:START[:END]:MAGNITUDE (e.g. bias:2:400:2.5)")));
    }
    let kind = match p[0] {
        "bias" => FaultKind::Bias,
        "stuck" => FaultKind::Stuck,
        "noise" => FaultKind::Noise,
        other => return Err(bad(format!("unknown fault kind `{other}` in `{s}` (bias, stuck, noise)"))),
    };
    let int =
        |v: &str, what: &str| v.parse::<u64>().map_err(|_| bad(format!("{what} `{v}` is not a whole number in `{s}`")));
    let sensor = int(p[1], "SENSOR")? as usize;
    let start = int(p[2], "START")?;
    let end = if p.len() == 5 { Some(int(p[3], "END")?) } else { None };
    let m = p[p.len() - 1];
    let magnitude = m.parse::<f64>().map_err(|_| bad(format!("MAGNITUDE `{m}` is not a number in `{s}`")))?;
    Ok(FaultSpec { sensor, kind, start, end, magnitude, neighbor: None })
}

/// Applies the faults active at step `k` to the measurements `y[i][r]` of the truth `x`, in
/// the order given (docs/design.md §1: one row of `H_i` per neighbour). `frozen` carries the stuck values
/// between steps (one slot per fault).
pub fn apply(
    faults: &[FaultSpec],
    g: &Graph,
    H: &[DMatrix<f64>],
    k: u64,
    x: &Vector6<f64>,
    y: &mut [Vec<f64>],
    frozen: &mut [Option<Vec<f64>>],
) {
    for (f, fz) in faults.iter().zip(frozen.iter_mut()) {
        if !f.active(k) {
            continue;
        }
        let i = f.sensor;
        let rows: Vec<usize> = match f.neighbor {
            Some(j) => g.neighbors(i).iter().position(|&n| n == j).into_iter().collect(),
            None => (0..y[i].len()).collect(),
        };
        match f.kind {
            FaultKind::Bias => rows.iter().for_each(|&r| y[i][r] += f.magnitude),
            FaultKind::Noise => {
                let s = f.magnitude.sqrt();
                for &r in &rows {
                    let hx = (H[i].row(r) * x)[0];
                    y[i][r] = hx + s * (y[i][r] - hx);
                }
            }
            FaultKind::Stuck => {
                let held = fz.get_or_insert_with(|| y[i].clone());
                rows.iter().for_each(|&r| y[i][r] = held[r]);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_the_command_line_form() {
        let f = parse_fault_override("bias:2:400:2.5").unwrap();
        assert_eq!(
            f,
            FaultSpec { sensor: 2, kind: FaultKind::Bias, start: 400, end: None, magnitude: 2.5, neighbor: None }
        );
        let f = parse_fault_override("noise:0:100:300:9").unwrap();
        assert_eq!((f.kind, f.end, f.magnitude), (FaultKind::Noise, Some(300), 9.0));
        for bad in ["bias:2:400", "drift:1:2:3", "bias:x:1:2", "bias:1:2:3:4:5", "bias:1:2:abc"] {
            let e = parse_fault_override(bad).unwrap_err().to_string();
            assert!(e.contains("--fault"), "{bad}: {e}");
        }
    }

    #[test]
    fn validation_names_the_field() {
        let g = Graph::cycle(4).unwrap();
        let ok = parse_fault_override("bias:1:5:1").unwrap();
        ok.validate(&g, "faults[0]").unwrap();
        let cases = [
            (FaultSpec { sensor: 9, ..ok.clone() }, "faults[0].sensor"),
            (FaultSpec { start: 0, ..ok.clone() }, "faults[0].start"),
            (FaultSpec { end: Some(2), ..ok.clone() }, "faults[0].end"),
            (FaultSpec { magnitude: f64::NAN, ..ok.clone() }, "faults[0].magnitude"),
            (FaultSpec { kind: FaultKind::Noise, magnitude: -1.0, ..ok.clone() }, "faults[0].magnitude"),
            (FaultSpec { neighbor: Some(3), ..ok.clone() }, "faults[0].neighbor"),
        ];
        for (f, name) in cases {
            let e = f.validate(&g, "faults[0]").unwrap_err().to_string();
            assert!(e.contains(name), "{e}");
        }
    }
}
