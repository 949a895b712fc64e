//! The files every command writes and reads: CSV series and JSON summaries. Floats are written
//! with Rust's shortest round-trip formatting, so they read back exactly.

#![allow(non_snake_case)]
use std::fs::File;
use std::io::{BufRead, BufReader, BufWriter, Write};
use std::path::{Path, PathBuf};

use nalgebra::{Matrix6, Vector6};
use serde::Serialize;
use thiserror::Error;

use crate::scenario::Scenario;

#[derive(Debug, Error)]
pub enum OutputError {
    #[error("{path}: {source}")]
    Io { path: String, source: std::io::Error },
    #[error("{path}:{line}: {msg}")]
    Parse { path: String, line: usize, msg: String },
}

fn io(path: &Path) -> impl Fn(std::io::Error) -> OutputError + '_ {
    move |source| OutputError::Io { path: path.display().to_string(), source }
}

/// The header of `fdi.csv` (written by `simulate` and by the deployment's supervisor).
pub const FDI_CSV_HEADER: &str = "trial,step,sensor,statistic,threshold,flagged";

/// A CSV writer with round-trip float formatting.
pub struct CsvWriter {
    w: BufWriter<File>,
    path: PathBuf,
    /// The row being formatted, reused (no allocation per row or value).
    line: String,
}

impl CsvWriter {
    pub fn create(path: &Path, header: &str) -> Result<Self, OutputError> {
        let f = File::create(path).map_err(io(path))?;
        let mut w = BufWriter::new(f);
        writeln!(w, "{header}").map_err(io(path))?;
        Ok(CsvWriter { w, path: path.to_path_buf(), line: String::with_capacity(256) })
    }

    /// Writes one row: integer keys then floats.
    /// The floats are formatted as [`fmt_f64`] does, into one reused buffer.
    pub fn row(&mut self, keys: &[u64], values: &[f64]) -> Result<(), OutputError> {
        use std::fmt::Write as _;
        let line = &mut self.line;
        line.clear();
        for (n, k) in keys.iter().enumerate() {
            if n > 0 {
                line.push(',');
            }
            // writing into a String cannot fail
            let _ = write!(line, "{k}");
        }
        for v in values {
            line.push(',');
            let _ = write!(line, "{v:?}");
        }
        line.push('\n');
        self.w.write_all(line.as_bytes()).map_err(io(&self.path))
    }

    pub fn finish(mut self) -> Result<(), OutputError> {
        self.w.flush().map_err(io(&self.path))
    }
}

/// Shortest representation that parses back to the same `f64`.
pub fn fmt_f64(v: f64) -> String {
    format!("{v:?}")
}

/// `scenario.json`: the scenario fully resolved (exactly the documented keys).
#[derive(Debug, Serialize)]
#[allow(non_snake_case)]
pub struct ResolvedScenarioJson {
    pub T: f64,
    pub sigma_q: f64,
    pub sigma_r: f64,
    pub noise_model: String,
    pub positions: Vec<[f64; 3]>,
    pub edges: Vec<[usize; 2]>,
    pub weights: Vec<Vec<f64>>,
    pub delays: Vec<Vec<usize>>,
    pub taubar: usize,
    pub xhat_0: Vec<f64>,
    pub gains: Vec<Vec<Vec<f64>>>,
    pub steps: u64,
    pub trials: u64,
    pub seed: u64,
    /// The link model, when it is not the fixed-delay protocol (`fixed`, no drops).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub links: Option<crate::link_model::LinkModel>,
}

impl ResolvedScenarioJson {
    pub fn new(sc: &Scenario, K: &[Matrix6<f64>]) -> Self {
        let n = sc.n();
        ResolvedScenarioJson {
            T: sc.T,
            sigma_q: sc.sigma_q,
            sigma_r: sc.sigma_r,
            noise_model: sc.noise_model.as_str().to_string(),
            positions: sc.positions.clone(),
            edges: sc.graph.edges().to_vec(),
            weights: (0..n).map(|i| (0..n).map(|j| sc.W[(i, j)]).collect()).collect(),
            delays: sc.delays.matrix().to_vec(),
            taubar: sc.delays.taubar(),
            xhat_0: sc.xhat_0.iter().copied().collect(),
            gains: K.iter().map(crate::gain::to_rows).collect(),
            steps: sc.steps,
            trials: sc.trials,
            seed: sc.seed,
            links: (!sc.links.is_fixed()).then_some(sc.links),
        }
    }
}

/// Writes any serialisable value as pretty JSON.
pub fn write_json<T: Serialize>(path: &Path, value: &T) -> Result<(), OutputError> {
    let text = serde_json::to_string_pretty(value)
        .map_err(|e| OutputError::Io { path: path.display().to_string(), source: e.into() })?;
    std::fs::write(path, text + "\n").map_err(io(path))
}

/// The standard series writers of an output folder.
pub struct SeriesWriters {
    pub truth: CsvWriter,
    pub estimates: CsvWriter,
    pub measurements: CsvWriter,
}

impl SeriesWriters {
    pub fn create(dir: &Path) -> Result<Self, OutputError> {
        std::fs::create_dir_all(dir).map_err(io(dir))?;
        Ok(SeriesWriters {
            truth: CsvWriter::create(&dir.join("truth.csv"), "trial,step,px,py,pz,vx,vy,vz")?,
            estimates: CsvWriter::create(&dir.join("estimates.csv"), "trial,step,sensor,px,py,pz,vx,vy,vz")?,
            measurements: CsvWriter::create(&dir.join("measurements.csv"), "trial,step,sensor,neighbor,value")?,
        })
    }

    pub fn finish(self) -> Result<(), OutputError> {
        self.truth.finish()?;
        self.estimates.finish()?;
        self.measurements.finish()
    }
}

/// Writes one trial's estimates `xhat[k][i]`, `k = 0..`.
pub fn write_estimates(w: &mut CsvWriter, trial: u64, xhat: &[Vec<Vector6<f64>>]) -> Result<(), OutputError> {
    for (k, xs) in xhat.iter().enumerate() {
        for (i, x) in xs.iter().enumerate() {
            w.row(&[trial, k as u64, i as u64], x.as_slice())?;
        }
    }
    Ok(())
}

/// Writes `mse.csv`.
pub fn write_mse(path: &Path, mse: &[f64]) -> Result<(), OutputError> {
    let mut w = CsvWriter::create(path, "step,mse")?;
    for (k, m) in mse.iter().enumerate() {
        w.row(&[k as u64], &[*m])?;
    }
    w.finish()
}

/// Recorded measurements: `y[trial][k-1][i][r]` for the `r`-th neighbour of sensor `i`.
pub type Recorded = Vec<Vec<Vec<Vec<f64>>>>;

/// Reads a `measurements.csv` (`trial,step,sensor,neighbor,value`) for a scenario: every
/// trial `0..T`, step `1..=steps`, sensor, and neighbour of the graph must appear exactly once.
pub fn read_measurements(path: &Path, sc: &Scenario) -> Result<Recorded, OutputError> {
    let f = File::open(path).map_err(io(path))?;
    let perr = |line: usize, msg: String| OutputError::Parse { path: path.display().to_string(), line, msg };
    let n = sc.n();
    let mut out: Recorded = Vec::new();
    let mut seen: Vec<Vec<Vec<Vec<bool>>>> = Vec::new();
    let mut steps = 0u64;
    for (ln, line) in BufReader::new(f).lines().enumerate() {
        let line = line.map_err(io(path))?;
        let lnum = ln + 1;
        if ln == 0 {
            if line.trim() != "trial,step,sensor,neighbor,value" {
                return Err(perr(1, format!("header must be `trial,step,sensor,neighbor,value`, got `{line}`")));
            }
            continue;
        }
        if line.trim().is_empty() {
            continue;
        }
        let c: Vec<&str> = line.split(',').collect();
        if c.len() != 5 {
            return Err(perr(lnum, format!("expected 5 columns, got {}", c.len())));
        }
        let int = |s: &str, what: &str| {
            s.trim().parse::<u64>().map_err(|_| perr(lnum, format!("{what} `{s}` is not a whole number")))
        };
        let (t, k, i, j) =
            (int(c[0], "trial")?, int(c[1], "step")?, int(c[2], "sensor")? as usize, int(c[3], "neighbor")? as usize);
        let v: f64 = c[4].trim().parse().map_err(|_| perr(lnum, format!("value `{}` is not a number", c[4])))?;
        if !v.is_finite() {
            return Err(perr(lnum, format!("value {v} is not finite")));
        }
        if k == 0 {
            return Err(perr(lnum, "steps start at 1".into()));
        }
        if i >= n {
            return Err(perr(lnum, format!("sensor {i} does not exist (N = {n})")));
        }
        let Some(r) = sc.graph.neighbors(i).iter().position(|&x| x == j) else {
            return Err(perr(lnum, format!("{j} is not a neighbour of sensor {i}")));
        };
        let (t, k) = (t as usize, k as usize);
        while out.len() <= t {
            out.push(Vec::new());
            seen.push(Vec::new());
        }
        while out[t].len() < k {
            out[t].push((0..n).map(|i| vec![0.0; sc.graph.degree(i)]).collect());
            seen[t].push((0..n).map(|i| vec![false; sc.graph.degree(i)]).collect());
        }
        if seen[t][k - 1][i][r] {
            return Err(perr(lnum, format!("duplicate measurement for trial {t}, step {k}, sensor {i}, neighbor {j}")));
        }
        seen[t][k - 1][i][r] = true;
        out[t][k - 1][i][r] = v;
        steps = steps.max(k as u64);
    }
    for (t, st) in seen.iter().enumerate() {
        if st.len() as u64 != steps {
            return Err(perr(0, format!("trial {t} has {} steps, others {steps}", st.len())));
        }
        for (k, sk) in st.iter().enumerate() {
            for (i, si) in sk.iter().enumerate() {
                if let Some(r) = si.iter().position(|b| !b) {
                    return Err(perr(
                        0,
                        format!(
                            "missing measurement: trial {t}, step {}, sensor {i}, neighbor {}",
                            k + 1,
                            sc.graph.neighbors(i)[r]
                        ),
                    ));
                }
            }
        }
    }
    if out.is_empty() {
        return Err(perr(0, "no measurements".into()));
    }
    Ok(out)
}
