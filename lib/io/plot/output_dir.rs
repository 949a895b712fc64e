//! [`plot_output_dir`]: reads a simulation output folder and draws every figure it can.

use std::collections::BTreeMap;
use std::fs::File;
use std::path::{Path, PathBuf};

use serde::Deserialize;

use super::{line_chart, network_graph, path_3d, state_errors, PlotError, Series};

/// The parts of `scenario.json` the figures use; every key is optional here, unknown keys are
/// ignored.
#[derive(Debug, Default, Deserialize)]
#[serde(default)]
struct Scenario {
    #[serde(rename = "T")]
    t: Option<f64>,
    sigma_q: Option<f64>,
    sigma_r: Option<f64>,
    noise_model: Option<String>,
    positions: Vec<[f64; 3]>,
    edges: Vec<[usize; 2]>,
    delays: Vec<Vec<usize>>,
    taubar: Option<u64>,
    trials: Option<u64>,
}

impl Scenario {
    /// One line of parameters for the figure subtitles.
    fn summary(&self) -> String {
        let mut parts = Vec::new();
        let n = self.positions.len().max(self.delays.len());
        if n > 0 {
            parts.push(format!("N = {n} sensors"));
        }
        if let Some(tb) = self.taubar {
            parts.push(format!("max delay {tb} steps"));
        }
        if let Some(q) = self.sigma_q {
            parts.push(format!("σq = {q}"));
        }
        if let Some(r) = self.sigma_r {
            parts.push(format!("σr = {r}"));
        }
        if let Some(m) = &self.noise_model {
            parts.push(format!("noise: {m}"));
        }
        if let Some(t) = self.t {
            parts.push(format!("T = {t} s"));
        }
        if let Some(k) = self.trials {
            parts.push(format!("{k} MC trials"));
        }
        parts.join(",  ")
    }
}

fn read_scenario(path: &Path) -> Result<Scenario, PlotError> {
    let text = std::fs::read_to_string(path).map_err(|e| PlotError::io(path, e))?;
    serde_json::from_str(&text).map_err(|e| PlotError::Parse {
        file: path.to_path_buf(),
        line: e.line(),
        msg: e.to_string(),
    })
}

/// Streams the rows of a CSV file of numbers (read through the `csv` crate): calls
/// `row(line, values)` with the values of `columns` (found by header name, in that order) for
/// every non-empty data line. Returns the header's names.
fn for_each_row(
    path: &Path,
    columns: &[&str],
    mut row: impl FnMut(usize, &[f64]) -> Result<(), PlotError>,
) -> Result<Vec<String>, PlotError> {
    let parse_err = |line: usize, msg: String| PlotError::Parse { file: path.to_path_buf(), line, msg };
    let file = File::open(path).map_err(|e| PlotError::io(path, e))?;
    let csv_err = |e: csv::Error| {
        let line = e.position().map_or(0, |p| p.line() as usize);
        match e.into_kind() {
            csv::ErrorKind::Io(e) => PlotError::io(path, e),
            csv::ErrorKind::UnequalLengths { expected_len, len, .. } => {
                parse_err(line, format!("{len} fields, but the header has {expected_len}"))
            }
            other => parse_err(line, format!("{other:?}")),
        }
    };
    let mut rdr = csv::ReaderBuilder::new().trim(csv::Trim::All).from_reader(file);
    let text = |line: usize, b: &[u8]| {
        std::str::from_utf8(b).map(str::to_string).map_err(|_| parse_err(line, "not valid UTF-8 text".into()))
    };
    let header = rdr.byte_headers().map_err(csv_err)?.clone();
    let names: Vec<String> = header.iter().map(|f| text(1, f)).collect::<Result<_, _>>()?;
    if names.iter().all(String::is_empty) {
        return Err(parse_err(0, "empty file: expected a header line".into()));
    }
    let idx: Vec<usize> = columns
        .iter()
        .map(|c| {
            names.iter().position(|n| n == c).ok_or_else(|| {
                parse_err(
                    1,
                    format!("header has no column \"{c}\" (expected {}; found {})", columns.join(","), names.join(",")),
                )
            })
        })
        .collect::<Result<_, _>>()?;
    let mut values = vec![0.0; columns.len()];
    let mut rec = csv::ByteRecord::new();
    while rdr.read_byte_record(&mut rec).map_err(csv_err)? {
        let line_no = rec.position().map_or(0, |p| p.line() as usize);
        for (v, (&i, c)) in values.iter_mut().zip(idx.iter().zip(columns)) {
            let f = std::str::from_utf8(&rec[i]).map_err(|_| parse_err(line_no, "not valid UTF-8 text".into()))?;
            *v = f.parse().map_err(|_| parse_err(line_no, format!("column \"{c}\": \"{f}\" is not a number")))?;
        }
        row(line_no, &values)?;
    }
    Ok(names)
}

fn whole(path: &Path, line: usize, what: &str, v: f64) -> Result<i64, PlotError> {
    if v.fract() == 0.0 && v.abs() < 9e15 {
        Ok(v as i64)
    } else {
        Err(PlotError::Parse {
            file: path.to_path_buf(),
            line,
            msg: format!("{what} must be a whole number, found {v}"),
        })
    }
}

const STATE_COLS: [&str; 6] = ["px", "py", "pz", "vx", "vy", "vz"];

/// The rows of the lowest-numbered trial (trial 0 in a normal run), keyed by step.
fn read_states(path: &Path, sensor: Option<usize>) -> Result<(i64, BTreeMap<i64, [f64; 6]>), PlotError> {
    let mut cols = vec!["trial", "step"];
    if sensor.is_some() {
        cols.push("sensor");
    }
    cols.extend(STATE_COLS);
    let off = cols.len() - 6;
    let mut trial = None;
    let mut rows = BTreeMap::new();
    for_each_row(path, &cols, |line, v| {
        let t = whole(path, line, "trial", v[0])?;
        let step = whole(path, line, "step", v[1])?;
        if let Some(s) = sensor {
            if whole(path, line, "sensor", v[2])? != s as i64 {
                return Ok(());
            }
        }
        match trial {
            Some(cur) if t > cur => return Ok(()),
            Some(cur) if t == cur => {}
            _ => {
                trial = Some(t);
                rows.clear();
            }
        }
        let mut x = [0.0; 6];
        x.copy_from_slice(&v[off..off + 6]);
        rows.insert(step, x);
        Ok(())
    })?;
    Ok((trial.unwrap_or(0), rows))
}

/// Reads the simulation output folder `dir` and draws into `out` every figure its files allow:
///
/// - `mse.csv` → `mse` (log-y MC mean squared error against step);
/// - `compare_mse.csv` → `compare_mse` (every method's MSE on one log chart; with
///   `compare.json`, its information limit as a dashed line and the run's facts as a subtitle);
/// - `truth.csv` (+ `scenario.json` for the sensors and links) → `path_3d`;
/// - `truth.csv` + `estimates.csv` → `state_errors_sensor{sensor}` (`x - xhat` of that sensor);
/// - `scenario.json` → `network` (positions, links and both directions' delays);
/// - `fdi.csv` → `fdi_statistic` (each sensor's windowed NIS over its threshold, trial 0, log-y,
///   the threshold at 1) and `fdi_flags` (each sensor's flag, drawn at the height of its id);
/// - `fdi_mse.csv` → `fdi_mse` (MSE with and without FDI, with the fault-free runs).
///
/// The path and state figures use trial 0 (the lowest trial number present). A missing file
/// skips its figures; a malformed one is an error naming the file and line. When `dir` holds
/// none of these files the result is an [`PlotError::Io`] with kind `NotFound`.
/// Returns the files written.
pub fn plot_output_dir(dir: &Path, out: &Path, sensor: usize) -> Result<Vec<PathBuf>, PlotError> {
    if !dir.is_dir() {
        return Err(PlotError::io(
            dir,
            std::io::Error::new(std::io::ErrorKind::NotFound, "simulation output folder not found"),
        ));
    }
    let file = |n: &str| Some(dir.join(n)).filter(|p| p.is_file());
    let scenario = file("scenario.json").map(|p| read_scenario(&p)).transpose()?;
    let t = Titles { summary: scenario.as_ref().map(Scenario::summary).unwrap_or_default() };
    let mut written = Vec::new();
    let mut found = scenario.is_some();
    if let Some(p) = file("mse.csv") {
        found = true;
        written.extend(plot_mse(&p, out, &t)?);
    }
    if let Some(p) = file("compare_mse.csv") {
        found = true;
        let report = file("compare.json").map(|p| read_compare(&p)).transpose()?;
        written.extend(plot_compare_mse(&p, report.as_ref(), out, &t)?);
    }
    if let Some(p) = file("truth.csv") {
        found = true;
        written.extend(plot_truth(&p, file("estimates.csv").as_deref(), scenario.as_ref(), sensor, out, &t)?);
    }
    if let Some(p) = file("fdi.csv") {
        found = true;
        written.extend(plot_fdi(&p, out, &t)?);
    }
    if let Some(p) = file("fdi_mse.csv") {
        found = true;
        written.extend(plot_fdi_mse(&p, out, &t)?);
    }
    if let Some(s) = &scenario {
        if !s.positions.is_empty() || !s.edges.is_empty() {
            let title = match s.taubar {
                Some(tb) => format!("Sensor network and link delays (x-y projection, max delay {tb} steps)"),
                None => "Sensor network and link delays (x-y projection)".to_string(),
            };
            written.extend(network_graph(out, "network", &title, &s.positions, &s.edges, &s.delays)?);
        }
    }
    if !found {
        return Err(PlotError::io(
            dir,
            std::io::Error::new(
                std::io::ErrorKind::NotFound,
                "no simulation output here (scenario.json, mse.csv, compare_mse.csv, truth.csv)",
            ),
        ));
    }
    Ok(written)
}

/// The figure titles of one folder: each with the scenario's summary as its subtitle.
struct Titles {
    summary: String,
}

impl Titles {
    /// `t`, with the summary (when there is one) on a second line.
    fn titled(&self, t: &str) -> String {
        self.with(t, &self.summary)
    }

    /// `t` with the subtitle `sub` (when there is one) on a second line.
    fn with(&self, t: &str, sub: &str) -> String {
        if sub.is_empty() {
            t.to_string()
        } else {
            format!("{t}\n{sub}")
        }
    }
}

/// The parts of `compare.json` its figure uses.
#[derive(Debug, Default, Deserialize)]
#[serde(default)]
struct CompareFacts {
    scenario: String,
    steps: u64,
    trials: u64,
    taubar: usize,
    info_limit: Option<f64>,
}

fn read_compare(path: &Path) -> Result<CompareFacts, PlotError> {
    let text = std::fs::read_to_string(path).map_err(|e| PlotError::io(path, e))?;
    serde_json::from_str(&text).map_err(|e| PlotError::Parse {
        file: path.to_path_buf(),
        line: e.line(),
        msg: format!("not a compare.json: {e}"),
    })
}

/// The columns `cols` of the CSV `p`: the first as x, the others as one y each.
fn read_columns(p: &Path, cols: &[&str]) -> Result<(Vec<f64>, Vec<Vec<f64>>), PlotError> {
    let mut x = Vec::new();
    let mut ys = vec![Vec::new(); cols.len().saturating_sub(1)];
    for_each_row(p, cols, |_, v| {
        x.push(v[0]);
        for (y, val) in ys.iter_mut().zip(&v[1..]) {
            y.push(*val);
        }
        Ok(())
    })?;
    Ok((x, ys))
}

/// `mse`: the Monte Carlo MSE of `mse.csv`.
fn plot_mse(p: &Path, out: &Path, t: &Titles) -> Result<Vec<PathBuf>, PlotError> {
    let (mut x, mut y) = (Vec::new(), Vec::new());
    for_each_row(p, &["step", "mse"], |_, v| {
        x.push(v[0]);
        y.push(v[1]);
        Ok(())
    })?;
    line_chart(
        out,
        "mse",
        &t.titled("Monte-Carlo mean squared estimation error (all sensors and states)"),
        "step k",
        "mean squared error [m², (m/s)²]",
        &[Series::new("MSE", x, y)],
        true,
        None,
    )
}

/// `compare_mse`: every method's MSE of `compare_mse.csv`, with the information limit and the
/// run's facts as the subtitle when `compare.json` is there.
fn plot_compare_mse(
    p: &Path,
    report: Option<&CompareFacts>,
    out: &Path,
    t: &Titles,
) -> Result<Vec<PathBuf>, PlotError> {
    // the header first, for the method names
    let names = for_each_row(p, &["step"], |_, _| Ok(()))?;
    let methods: Vec<&str> = names.iter().map(String::as_str).filter(|n| *n != "step").collect();
    let mut cols = vec!["step"];
    cols.extend(methods.iter().copied());
    let (x, ys) = read_columns(p, &cols)?;
    let series: Vec<Series> = methods.iter().zip(ys).map(|(m, y)| Series::new(*m, x.clone(), y)).collect();
    let title = "Mean squared estimation error by method";
    let title = match (t.summary.is_empty(), report) {
        (true, Some(r)) => t.with(
            title,
            &format!(
                "scenario {}, {} MC trials x {} steps, max delay {} steps; dashed: the information limit of the delays",
                r.scenario, r.trials, r.steps, r.taubar
            ),
        ),
        _ => t.titled(title),
    };
    let limit = report.and_then(|r| r.info_limit).map(|l| (l, "information limit"));
    line_chart(out, "compare_mse", &title, "step k", "mean squared error [m², (m/s)²]", &series, true, limit)
}

/// `path_3d` (the truth of `truth.csv` with the sensors and links) and, with `estimates.csv`,
/// `state_errors_sensor{sensor}`.
fn plot_truth(
    p: &Path,
    estimates: Option<&Path>,
    scenario: Option<&Scenario>,
    sensor: usize,
    out: &Path,
    t: &Titles,
) -> Result<Vec<PathBuf>, PlotError> {
    let (trial, truth) = read_states(p, None)?;
    let path: Vec<[f64; 3]> = truth.values().map(|x| [x[0], x[1], x[2]]).collect();
    let (sensors, edges) = scenario.map(|s| (s.positions.as_slice(), s.edges.as_slice())).unwrap_or_default();
    let mut written = path_3d(
        out,
        "path_3d",
        &t.titled(&format!("Target path (trial {trial}), sensors and network")),
        sensors,
        edges,
        &path,
    )?;
    if let Some(p) = estimates {
        let (_, est) = read_states(p, Some(sensor))?;
        if est.is_empty() {
            return Err(PlotError::Parse {
                file: p.to_path_buf(),
                line: 0,
                msg: format!("no rows for sensor {sensor}"),
            });
        }
        let (mut steps, mut errors) = (Vec::new(), Vec::new());
        for (k, xh) in &est {
            if let Some(x) = truth.get(k) {
                steps.push(*k as f64);
                errors.push(std::array::from_fn(|s| x[s] - xh[s]));
            }
        }
        written.extend(state_errors(
            out,
            &format!("state_errors_sensor{sensor}"),
            &t.titled(&format!("Estimation error (true − estimated state) at sensor {sensor}, trial {trial}")),
            &steps,
            &errors,
        )?);
    }
    Ok(written)
}

/// `fdi_statistic` and `fdi_flags` of `fdi.csv` (trial 0).
fn plot_fdi(p: &Path, out: &Path, t: &Titles) -> Result<Vec<PathBuf>, PlotError> {
    // per sensor: steps, statistic / threshold, flag
    type Trace = (Vec<f64>, Vec<f64>, Vec<f64>);
    let mut per: BTreeMap<usize, Trace> = BTreeMap::new();
    for_each_row(p, &["trial", "step", "sensor", "statistic", "threshold", "flagged"], |line, v| {
        if whole(p, line, "trial", v[0])? != 0 {
            return Ok(());
        }
        let e = per.entry(whole(p, line, "sensor", v[2])? as usize).or_default();
        e.0.push(v[1]);
        e.1.push(v[3] / v[4]);
        e.2.push(v[5]);
        Ok(())
    })?;
    let stat: Vec<Series> =
        per.iter().map(|(i, (x, r, _))| Series::new(format!("sensor {i}"), x.clone(), r.clone())).collect();
    let mut written = line_chart(
        out,
        "fdi_statistic",
        &t.titled("FDI: test statistic over its threshold per sensor (trial 0; the nearest test)"),
        "step k",
        "statistic / threshold",
        &stat,
        true,
        Some((1.0, "threshold")),
    )?;
    let flags: Vec<Series> = per
        .iter()
        .map(|(i, (x, _, f))| {
            Series::new(format!("sensor {i}"), x.clone(), f.iter().map(|v| *i as f64 + 0.8 * v).collect())
        })
        .collect();
    written.extend(line_chart(
        out,
        "fdi_flags",
        &t.titled("FDI flags (trial 0): sensor i at height i, raised to i + 0.8 while flagged and isolated"),
        "step k",
        "sensor (+0.8 flagged)",
        &flags,
        false,
        None,
    )?);
    Ok(written)
}

/// `fdi_mse`: the MSE with and without fault isolation of `fdi_mse.csv`.
fn plot_fdi_mse(p: &Path, out: &Path, t: &Titles) -> Result<Vec<PathBuf>, PlotError> {
    let cols = ["step", "with_fdi", "without_fdi", "fault_free", "fault_free_fdi"];
    let (x, ys) = read_columns(p, &cols)?;
    let labels = ["faults, FDI on", "faults, FDI off", "fault-free", "fault-free, FDI on"];
    let series: Vec<Series> = labels.iter().zip(ys).map(|(l, y)| Series::new(*l, x.clone(), y)).collect();
    line_chart(
        out,
        "fdi_mse",
        &t.titled("MSE with and without fault isolation (same trials)"),
        "step k",
        "mean squared error [m², (m/s)²]",
        &series,
        true,
        None,
    )
}
