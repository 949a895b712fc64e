//! The files every command writes and reads: CSV series and JSON summaries. Floats are written
//! with Rust's shortest round-trip formatting, so they read back exactly.

use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use nalgebra::{Matrix6, Vector6};
use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::error::IoError;
use crate::math::network::Graph;
use crate::run::scenario::Scenario;

#[derive(Debug, Error)]
pub enum OutputError {
    /// Reading or writing a file failed.
    #[error(transparent)]
    Io(#[from] IoError),
    /// `path` is malformed at `line` (1-based; 0 when the whole file is at fault).
    #[error("{path}:{line}: {msg}")]
    Parse { path: String, line: usize, msg: String },
    /// The output folder is held by another live run.
    #[error("--out {}: held by a live run ({holder}); wait for it to end or choose another --out", path.display())]
    Held { path: PathBuf, holder: String },
    /// The output path exists and is not a folder.
    #[error("--out {}: exists and is not a directory", path.display())]
    NotADirectory { path: PathBuf },
    /// Writing the recording (or a channel of it) `path` failed in the Foxglove SDK.
    #[error("recording {}: {msg}", path.display())]
    Record { path: PathBuf, msg: String },
}

/// The file in an output folder whose lock the run that writes there holds.
pub const LOCK_FILE: &str = ".delaytrack.lock";

/// An output folder owned by this process: an exclusive `flock(2)` on its [`LOCK_FILE`], held
/// until the value is dropped or the process dies (the kernel releases it then, also on
/// SIGKILL). The file holds the owner's pid and command, for the message of a refused run.
#[derive(Debug)]
pub struct OutLock {
    _file: File,
    pub dir: PathBuf,
    /// This lock made `dir`: if the run writes nothing there (bad input found after the lock),
    /// dropping the lock removes the folder again.
    created: bool,
}

impl OutLock {
    /// Creates `dir` if needed and takes its lock, or names the live run that holds it.
    pub fn acquire(dir: &Path) -> Result<OutLock, OutputError> {
        use std::io::{Read, Seek, Write};
        if std::fs::metadata(dir).is_ok_and(|m| !m.is_dir()) {
            return Err(OutputError::NotADirectory { path: dir.to_path_buf() });
        }
        let created = std::fs::symlink_metadata(dir).is_err();
        std::fs::create_dir_all(dir).map_err(io(dir))?;
        let path = dir.join(LOCK_FILE);
        let mut f = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(&path)
            .map_err(io(&path))?;
        match f.try_lock() {
            Ok(()) => {}
            Err(std::fs::TryLockError::WouldBlock) => {
                let mut holder = String::new();
                let _ = f.read_to_string(&mut holder);
                let holder = holder.trim();
                let holder = if holder.is_empty() { "a process that has not written its pid yet" } else { holder };
                return Err(OutputError::Held { path: dir.to_path_buf(), holder: holder.to_string() });
            }
            Err(std::fs::TryLockError::Error(e)) => return Err(OutputError::io(&path, e)),
        }
        let me: Vec<String> = std::env::args().take(3).collect();
        let text = format!("pid {}: {}\n", std::process::id(), me.join(" "));
        f.set_len(0).map_err(io(&path))?;
        f.seek(std::io::SeekFrom::Start(0)).map_err(io(&path))?;
        f.write_all(text.as_bytes()).map_err(io(&path))?;
        Ok(OutLock { _file: f, dir: dir.to_path_buf(), created })
    }
}

impl Drop for OutLock {
    /// A folder this lock made that holds nothing but the lock file is removed: a run refused
    /// for bad input leaves no empty `--out` behind. Anything else in it stays.
    fn drop(&mut self) {
        if !self.created {
            return;
        }
        let only_lock =
            std::fs::read_dir(&self.dir).map(|es| es.flatten().all(|e| e.file_name() == LOCK_FILE)).unwrap_or(false);
        if only_lock {
            let _ = std::fs::remove_file(self.dir.join(LOCK_FILE));
            let _ = std::fs::remove_dir(&self.dir);
        }
    }
}

impl OutputError {
    /// 2 for bad input (a recorded file that does not parse, a folder another run holds or
    /// that is not a folder), 1 for a failed read or write.
    pub fn exit_code(&self) -> i32 {
        match self {
            OutputError::Parse { .. } | OutputError::Held { .. } | OutputError::NotADirectory { .. } => 2,
            _ => 1,
        }
    }

    /// I/O on `path` failed.
    pub fn io(path: &Path, source: std::io::Error) -> Self {
        OutputError::Io(IoError::new(path, source))
    }
}

fn io(path: &Path) -> impl Fn(std::io::Error) -> OutputError + '_ {
    move |source| OutputError::io(path, source)
}

/// A `csv` crate error while writing `path` (only I/O can fail there: every row is flat).
fn csv_io(path: &Path) -> impl Fn(csv::Error) -> OutputError + '_ {
    move |e| OutputError::io(path, e.into())
}

/// The header of `fdi.csv` (written by `simulate` and by the deployment's supervisor).
pub const FDI_CSV_HEADER: &str = FdiRow::HEADER;

/// A real number in a CSV file: written in Rust's shortest round-trip form (`{:?}`, e.g.
/// `5e-5`, `0.1`, `1.0`), read as any `f64`. The `csv` crate's own float form (ryu) writes
/// `0.00005` for `5e-5`; this keeps the files' bytes as they were before the crate.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(transparent)]
pub struct Real(pub f64);

impl Serialize for Real {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_str(&format_args!("{:?}", self.0))
    }
}

/// A row type of one of the project's CSV files, with its header (the serde field names).
pub trait CsvRow: Serialize {
    const HEADER: &'static str;
}

/// `truth.csv`: the target's state `x_k` of one trial and step.
#[derive(Debug, Clone, Serialize)]
pub struct TruthRow {
    pub trial: u64,
    pub step: u64,
    pub px: Real,
    pub py: Real,
    pub pz: Real,
    pub vx: Real,
    pub vy: Real,
    pub vz: Real,
}

impl CsvRow for TruthRow {
    const HEADER: &'static str = "trial,step,px,py,pz,vx,vy,vz";
}

/// `estimates.csv`: sensor `i`'s estimate `xhat_i(k)`.
#[derive(Debug, Clone, Serialize)]
pub struct EstimateRow {
    pub trial: u64,
    pub step: u64,
    pub sensor: u64,
    pub px: Real,
    pub py: Real,
    pub pz: Real,
    pub vx: Real,
    pub vy: Real,
    pub vz: Real,
}

impl CsvRow for EstimateRow {
    const HEADER: &'static str = "trial,step,sensor,px,py,pz,vx,vy,vz";
}

/// `measurements.csv`: sensor `i`'s TDOA measurement against its neighbour `j` at step `k` (eq. 5).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct MeasurementRow {
    pub trial: u64,
    pub step: u64,
    pub sensor: usize,
    pub neighbor: usize,
    pub value: Real,
}

impl CsvRow for MeasurementRow {
    const HEADER: &'static str = "trial,step,sensor,neighbor,value";
}

/// `mse.csv`: the Monte Carlo mean squared error of step `k`.
#[derive(Debug, Clone, Serialize)]
pub struct MseRow {
    pub step: u64,
    pub mse: Real,
}

impl CsvRow for MseRow {
    const HEADER: &'static str = "step,mse";
}

/// `fdi.csv`: sensor `i`'s windowed test at step `k` (`flagged` written as 0.0 or 1.0).
#[derive(Debug, Clone, Serialize)]
pub struct FdiRow {
    pub trial: u64,
    pub step: u64,
    pub sensor: u64,
    pub statistic: Real,
    pub threshold: Real,
    pub flagged: Real,
}

impl CsvRow for FdiRow {
    const HEADER: &'static str = "trial,step,sensor,statistic,threshold,flagged";
}

/// `fdi_mse.csv`: the MSE of step `k` with and without FDI, and of the fault-free runs.
#[derive(Debug, Clone, Serialize)]
pub struct FdiMseRow {
    pub step: u64,
    pub with_fdi: Real,
    pub without_fdi: Real,
    pub fault_free: Real,
    pub fault_free_fdi: Real,
}

impl CsvRow for FdiMseRow {
    const HEADER: &'static str = "step,with_fdi,without_fdi,fault_free,fault_free_fdi";
}

/// A CSV file being written through the `csv` crate: the header at creation (also when no row
/// follows), then typed rows ([`CsvWriter::write`]) or, for files whose columns depend on the
/// run (`compare_mse.csv`), integer keys then reals ([`CsvWriter::row`]).
pub struct CsvWriter {
    w: csv::Writer<BufWriter<File>>,
    path: PathBuf,
    record: csv::ByteRecord,
    field: String,
}

impl CsvWriter {
    /// Creates `path` and writes `header` (comma-separated names).
    pub fn create(path: &Path, header: &str) -> Result<Self, OutputError> {
        let f = File::create(path).map_err(io(path))?;
        let mut w = csv::WriterBuilder::new().has_headers(false).from_writer(BufWriter::new(f));
        w.write_record(header.split(',')).map_err(csv_io(path))?;
        Ok(CsvWriter { w, path: path.to_path_buf(), record: csv::ByteRecord::new(), field: String::new() })
    }

    /// Creates `path` without a header: a part of a file whose rows are appended to it later
    /// ([`CsvWriter::append`]).
    pub fn create_part(path: &Path) -> Result<Self, OutputError> {
        let f = File::create(path).map_err(io(path))?;
        let w = csv::WriterBuilder::new().has_headers(false).from_writer(BufWriter::new(f));
        Ok(CsvWriter { w, path: path.to_path_buf(), record: csv::ByteRecord::new(), field: String::new() })
    }

    /// Finishes the part `part` (written by [`CsvWriter::create_part`]), appends its rows in
    /// constant memory, and removes it.
    pub fn append(&mut self, part: CsvWriter) -> Result<(), OutputError> {
        let path = part.path.clone();
        part.finish()?;
        self.w.flush().map_err(io(&self.path))?;
        let mut f = File::open(&path).map_err(io(&path))?;
        // everything written so far is flushed, so the file's own offset is its end
        let mut dst: &File = self.w.get_ref().get_ref();
        std::io::copy(&mut f, &mut dst).map_err(io(&self.path))?;
        std::fs::remove_file(&path).map_err(io(&path))
    }

    /// Creates `path` for rows of type `R`, with `R`'s header.
    pub fn for_rows<R: CsvRow>(path: &Path) -> Result<Self, OutputError> {
        Self::create(path, R::HEADER)
    }

    /// Writes one typed row.
    pub fn write<R: CsvRow>(&mut self, row: &R) -> Result<(), OutputError> {
        self.w.serialize(row).map_err(csv_io(&self.path))
    }

    /// Writes one row: integer keys then reals (round-trip form).
    pub fn row(&mut self, keys: &[u64], values: &[f64]) -> Result<(), OutputError> {
        use std::fmt::Write as _;
        self.record.clear();
        for k in keys {
            self.field.clear();
            let _ = write!(self.field, "{k}");
            self.record.push_field(self.field.as_bytes());
        }
        for v in values {
            self.field.clear();
            let _ = write!(self.field, "{v:?}");
            self.record.push_field(self.field.as_bytes());
        }
        self.w.write_byte_record(&self.record).map_err(csv_io(&self.path))
    }

    pub fn finish(mut self) -> Result<(), OutputError> {
        self.w.flush().map_err(io(&self.path))
    }
}

/// Where two files first differ: the byte offset and its 1-based line in the first file.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct FirstDifference {
    pub byte: u64,
    pub line: u64,
}

/// Compares the files `a` and `b` byte for byte in blocks, in constant memory whatever their
/// length: `a`'s length and, unless they are the same bytes, where they first differ (a file
/// that is a prefix of the other differs at the shorter one's end). A stop request
/// ([`crate::run::progress::request_stop`]) ends it between two blocks with an interrupted read.
pub fn compare_files(a: &Path, b: &Path) -> Result<(u64, Option<FirstDifference>), OutputError> {
    use std::io::Read;
    const BLOCK: usize = 1 << 16;
    let mut fa = File::open(a).map_err(io(a))?;
    let mut fb = File::open(b).map_err(io(b))?;
    let (mut ba, mut bb) = (vec![0u8; BLOCK], vec![0u8; BLOCK]);
    let (mut offset, mut line, mut first) = (0u64, 1u64, None);
    loop {
        if crate::run::progress::stop_requested() {
            let e = std::io::Error::new(std::io::ErrorKind::Interrupted, "comparison stopped by a stop request");
            return Err(io(a)(e));
        }
        let na = read_full(&mut fa, &mut ba).map_err(io(a))?;
        let nb = read_full(&mut fb, &mut bb).map_err(io(b))?;
        if first.is_none() {
            let same = ba[..na.min(nb)].iter().zip(&bb[..na.min(nb)]).position(|(x, y)| x != y);
            let at = same.or((na != nb).then_some(na.min(nb)));
            let upto = at.unwrap_or(na);
            line += ba[..upto].iter().filter(|&&c| c == b'\n').count() as u64;
            if let Some(at) = at {
                first = Some(FirstDifference { byte: offset + at as u64, line });
            }
        }
        offset += na as u64;
        if na == 0 && nb == 0 {
            return Ok((offset, first));
        }
        if first.is_some() && na == 0 {
            return Ok((offset, first));
        }
    }

    /// Reads until `buf` is full or the file ends.
    fn read_full(f: &mut File, buf: &mut [u8]) -> std::io::Result<usize> {
        let mut n = 0;
        while n < buf.len() {
            match f.read(&mut buf[n..])? {
                0 => break,
                k => n += k,
            }
        }
        Ok(n)
    }
}

/// The largest absolute difference between the numbers of two CSV files of the same shape, line
/// by line in constant memory (a field that is not a number must be the same text); `None` when
/// the files differ in shape (lines, fields) or in a field that is not a number.
pub fn max_numeric_difference(a: &Path, b: &Path) -> Result<Option<f64>, OutputError> {
    use std::io::BufRead;
    let mut ra = std::io::BufReader::new(File::open(a).map_err(io(a))?);
    let mut rb = std::io::BufReader::new(File::open(b).map_err(io(b))?);
    let (mut la, mut lb) = (String::new(), String::new());
    let mut max = 0.0f64;
    loop {
        la.clear();
        lb.clear();
        let na = ra.read_line(&mut la).map_err(io(a))?;
        let nb = rb.read_line(&mut lb).map_err(io(b))?;
        if na == 0 || nb == 0 {
            return Ok((na == nb).then_some(max));
        }
        let (fa, fb) = (la.trim_end().split(','), lb.trim_end().split(','));
        if fa.clone().count() != fb.clone().count() {
            return Ok(None);
        }
        for (x, y) in fa.zip(fb) {
            match (x.parse::<f64>(), y.parse::<f64>()) {
                (Ok(u), Ok(v)) if u == v => {}
                (Ok(u), Ok(v)) => max = max.max(if (u - v).is_nan() { f64::INFINITY } else { (u - v).abs() }),
                _ if x == y => {}
                _ => return Ok(None),
            }
        }
    }
}

/// Shortest representation that parses back to the same `f64`.
pub fn fmt_f64(v: f64) -> String {
    format!("{v:?}")
}

/// The rows of `fdi.csv` of one step `k` of trial `trial`: one per sensor that ran its test.
pub fn write_fdi_step(
    w: &mut CsvWriter,
    trial: u64,
    k: u64,
    status: &[Option<crate::math::fdi::FdiStatus>],
) -> Result<(), OutputError> {
    for (i, s) in status.iter().enumerate() {
        if let Some(s) = s {
            w.write(&FdiRow {
                trial,
                step: k,
                sensor: i as u64,
                statistic: Real(s.statistic),
                threshold: Real(s.threshold),
                flagged: Real(s.flagged as u64 as f64),
            })?;
        }
    }
    Ok(())
}

/// A CSV file of numbers read whole through the `csv` crate: its header and rows (`NaN` where a
/// field is not a number).
pub fn read_table(path: &Path) -> Result<(Vec<String>, Vec<Vec<f64>>), OutputError> {
    let mut r = csv::ReaderBuilder::new().trim(csv::Trim::All).from_path(path).map_err(csv_io(path))?;
    let header: Vec<String> = r.headers().map_err(csv_io(path))?.iter().map(String::from).collect();
    let mut rows = Vec::new();
    for rec in r.records() {
        let rec = rec.map_err(|e| csv_error(path, e))?;
        rows.push(rec.iter().map(|v| v.parse().unwrap_or(f64::NAN)).collect());
    }
    Ok((header, rows))
}

/// A `csv` crate error while reading `path`, as a parse error at its line (or I/O).
fn csv_error(path: &Path, e: csv::Error) -> OutputError {
    let line = e.position().map_or(0, |p| p.line() as usize);
    match e.into_kind() {
        csv::ErrorKind::Io(source) => OutputError::io(path, source),
        csv::ErrorKind::UnequalLengths { expected_len, len, .. } => OutputError::Parse {
            path: path.display().to_string(),
            line,
            msg: format!("expected {expected_len} columns, got {len}"),
        },
        csv::ErrorKind::Deserialize { err, .. } => {
            let field = match (err.field(), err.kind()) {
                (Some(f), _) => format!("column {}: ", f + 1),
                _ => String::new(),
            };
            OutputError::Parse { path: path.display().to_string(), line, msg: format!("{field}{err}") }
        }
        other => OutputError::Parse { path: path.display().to_string(), line, msg: format!("{other:?}") },
    }
}

/// `scenario.json`: the scenario fully resolved (exactly the documented keys).
#[derive(Debug, Serialize)]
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
    pub links: Option<crate::run::link_model::LinkModel>,
    /// The matrix consensus weights the filters ran instead of `weights`, when the gains file
    /// carries them (`to`, `from`, `matrix` as in the gains file).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub matrix_weights: Option<Vec<crate::math::gain::LinkWeight>>,
}

impl ResolvedScenarioJson {
    pub fn new(sc: &Scenario, K: &[Matrix6<f64>]) -> Self {
        let n = sc.n();
        ResolvedScenarioJson {
            T: sc.system.model.T,
            sigma_q: sc.system.model.sigma_q,
            sigma_r: sc.system.sigma_r,
            noise_model: sc.system.noise_model.as_str().to_string(),
            positions: sc.system.positions.clone(),
            edges: sc.system.graph.edges().to_vec(),
            weights: (0..n).map(|i| (0..n).map(|j| sc.system.W[(i, j)]).collect()).collect(),
            delays: sc.system.delays.matrix().to_vec(),
            taubar: sc.system.delays.taubar(),
            xhat_0: sc.system.xhat_0.iter().copied().collect(),
            gains: K.iter().map(crate::math::gain::to_rows).collect(),
            steps: sc.steps,
            trials: sc.trials,
            seed: sc.seed,
            links: (!sc.links.is_fixed()).then_some(sc.links),
            matrix_weights: sc
                .system
                .matrix_weights
                .as_ref()
                .map(|W| crate::math::gain::link_weights(&sc.system.graph, W)),
        }
    }
}

/// Writes any serialisable value as pretty JSON.
pub fn write_json<T: Serialize>(path: &Path, value: &T) -> Result<(), OutputError> {
    let text = serde_json::to_string_pretty(value).map_err(|e| OutputError::io(path, e.into()))?;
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
            truth: CsvWriter::for_rows::<TruthRow>(&dir.join("truth.csv"))?,
            estimates: CsvWriter::for_rows::<EstimateRow>(&dir.join("estimates.csv"))?,
            measurements: CsvWriter::for_rows::<MeasurementRow>(&dir.join("measurements.csv"))?,
        })
    }

    /// The parts of the three files for one trial, `<prefix>truth.csv` and so on (no headers;
    /// appended with [`SeriesWriters::append`]).
    pub fn create_parts(prefix: &Path) -> Result<Self, OutputError> {
        let part = |f: &str| PathBuf::from(format!("{}{f}", prefix.display()));
        Ok(SeriesWriters {
            truth: CsvWriter::create_part(&part("truth.csv"))?,
            estimates: CsvWriter::create_part(&part("estimates.csv"))?,
            measurements: CsvWriter::create_part(&part("measurements.csv"))?,
        })
    }

    /// Appends the finished parts `parts` ([`SeriesWriters::create_parts`]) and removes them.
    pub fn append(&mut self, parts: SeriesWriters) -> Result<(), OutputError> {
        self.truth.append(parts.truth)?;
        self.estimates.append(parts.estimates)?;
        self.measurements.append(parts.measurements)
    }

    /// Step 0 of a trial: `x_0` and every sensor's `xhat_0`.
    pub fn write_start(&mut self, trial: u64, x_0: &Vector6<f64>, xhat_0: &[Vector6<f64>]) -> Result<(), OutputError> {
        self.write_truth(trial, 0, x_0)?;
        write_estimates_of(&mut self.estimates, trial, 0, xhat_0)
    }

    /// Step `k >= 1` of a trial: the truth, the measurements `y[i][r]` against the `r`-th
    /// neighbour of sensor `i`, and the estimates: the rows of [`SeriesWriters::write_trial`],
    /// one step at a time.
    pub fn write_step(
        &mut self,
        trial: u64,
        k: u64,
        (x, y): (&Vector6<f64>, &[Vec<f64>]),
        graph: &Graph,
        xs: &[Vector6<f64>],
    ) -> Result<(), OutputError> {
        self.write_truth(trial, k, x)?;
        self.write_measurements(trial, k, y, graph)?;
        write_estimates_of(&mut self.estimates, trial, k, xs)
    }

    fn write_truth(&mut self, trial: u64, k: u64, x: &Vector6<f64>) -> Result<(), OutputError> {
        let [px, py, pz, vx, vy, vz] = state_cols(x);
        self.truth.write(&TruthRow { trial, step: k, px, py, pz, vx, vy, vz })
    }

    fn write_measurements(&mut self, trial: u64, k: u64, y: &[Vec<f64>], graph: &Graph) -> Result<(), OutputError> {
        for (i, yi) in y.iter().enumerate() {
            for (&j, &v) in graph.neighbors(i).iter().zip(yi) {
                self.measurements.write(&MeasurementRow { trial, step: k, sensor: i, neighbor: j, value: Real(v) })?;
            }
        }
        Ok(())
    }

    /// One trial's truth `x_k` (`k = 0..`), measurements `y[k-1][i][r]` against the `r`-th
    /// neighbour of sensor `i` (`k = 1..`) and estimates `xhat[k][i]` (`k = 0..`), in that order.
    pub fn write_trial(
        &mut self,
        trial: u64,
        truth: &[Vector6<f64>],
        y: &[Vec<Vec<f64>>],
        graph: &Graph,
        xhat: &[Vec<Vector6<f64>>],
    ) -> Result<(), OutputError> {
        for (k, x) in truth.iter().enumerate() {
            self.write_truth(trial, k as u64, x)?;
        }
        for (k0, yk) in y.iter().enumerate() {
            self.write_measurements(trial, k0 as u64 + 1, yk, graph)?;
        }
        write_estimates(&mut self.estimates, trial, xhat)
    }

    pub fn finish(self) -> Result<(), OutputError> {
        self.truth.finish()?;
        self.estimates.finish()?;
        self.measurements.finish()
    }
}

/// The six state columns `px, py, pz, vx, vy, vz` of `x`.
fn state_cols(x: &Vector6<f64>) -> [Real; 6] {
    std::array::from_fn(|r| Real(x[r]))
}

/// Writes one trial's estimates `xhat[k][i]`, `k = 0..`.
pub fn write_estimates(w: &mut CsvWriter, trial: u64, xhat: &[Vec<Vector6<f64>>]) -> Result<(), OutputError> {
    for (k, xs) in xhat.iter().enumerate() {
        write_estimates_of(w, trial, k as u64, xs)?;
    }
    Ok(())
}

/// The estimates rows of step `k`, every sensor's `xs[i]`.
fn write_estimates_of(w: &mut CsvWriter, trial: u64, k: u64, xs: &[Vector6<f64>]) -> Result<(), OutputError> {
    for (i, x) in xs.iter().enumerate() {
        let [px, py, pz, vx, vy, vz] = state_cols(x);
        w.write(&EstimateRow { trial, step: k, sensor: i as u64, px, py, pz, vx, vy, vz })?;
    }
    Ok(())
}

/// Writes `mse.csv`.
pub fn write_mse(path: &Path, mse: &[f64]) -> Result<(), OutputError> {
    let mut w = CsvWriter::for_rows::<MseRow>(path)?;
    for (k, m) in mse.iter().enumerate() {
        w.write(&MseRow { step: k as u64, mse: Real(*m) })?;
    }
    w.finish()
}

/// Recorded measurements: `y[trial][k-1][i][r]` for the `r`-th neighbour of sensor `i`.
pub type Recorded = Vec<Vec<Vec<Vec<f64>>>>;

/// Reads a `measurements.csv` (`trial,step,sensor,neighbor,value`, [`MeasurementRow`]) for the
/// network `graph`: every trial `0..T`, step `1..=steps`, sensor, and neighbour of the graph must
/// appear exactly once.
pub fn read_measurements(path: &Path, graph: &Graph) -> Result<Recorded, OutputError> {
    let perr = |line: usize, msg: String| OutputError::Parse { path: path.display().to_string(), line, msg };
    let mut rdr = csv::ReaderBuilder::new().trim(csv::Trim::All).from_path(path).map_err(csv_io(path))?;
    let header = rdr.headers().map_err(|e| csv_error(path, e))?.clone();
    if header.iter().collect::<Vec<_>>().join(",") != MeasurementRow::HEADER {
        let got = header.iter().collect::<Vec<_>>().join(",");
        return Err(perr(1, format!("header must be `{}`, got `{got}`", MeasurementRow::HEADER)));
    }
    let n = graph.n();
    let mut out: Recorded = Vec::new();
    let mut seen: Vec<Vec<Vec<Vec<bool>>>> = Vec::new();
    let mut steps = 0u64;
    for rec in rdr.records() {
        let rec = rec.map_err(|e| csv_error(path, e))?;
        let lnum = rec.position().map_or(0, |p| p.line() as usize);
        let row: MeasurementRow = rec.deserialize(Some(&header)).map_err(|e| csv_error(path, e))?;
        let MeasurementRow { trial: t, step: k, sensor: i, neighbor: j, value: Real(v) } = row;
        if !v.is_finite() {
            return Err(perr(lnum, format!("value {v} is not finite")));
        }
        if k == 0 {
            return Err(perr(lnum, "steps start at 1".into()));
        }
        if i >= n {
            return Err(perr(lnum, format!("sensor {i} does not exist (N = {n})")));
        }
        let Some(r) = graph.neighbors(i).iter().position(|&x| x == j) else {
            return Err(perr(lnum, format!("{j} is not a neighbour of sensor {i}")));
        };
        let (t, k) = (t as usize, k as usize);
        while out.len() <= t {
            out.push(Vec::new());
            seen.push(Vec::new());
        }
        while out[t].len() < k {
            out[t].push((0..n).map(|i| vec![0.0; graph.degree(i)]).collect());
            seen[t].push((0..n).map(|i| vec![false; graph.degree(i)]).collect());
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
                            graph.neighbors(i)[r]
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

#[cfg(test)]
mod tests {
    use super::*;

    /// An `--out` folder the lock made and nobody wrote to is gone when the lock drops (a run
    /// refused for bad input leaves nothing); one with a run's file in it stays, and so does a
    /// folder that existed before the lock, even empty.
    #[test]
    fn a_lock_removes_only_the_empty_folder_it_made() {
        let root = tempfile::tempdir().unwrap();
        let made = root.path().join("new");
        drop(OutLock::acquire(&made).unwrap());
        assert!(std::fs::symlink_metadata(&made).is_err(), "the empty folder the lock made is left");
        let written = root.path().join("written");
        let lock = OutLock::acquire(&written).unwrap();
        std::fs::write(written.join("mse.csv"), "step,mse\n").unwrap();
        drop(lock);
        assert!(written.join("mse.csv").is_file(), "a run's file was removed");
        let existing = root.path().join("existing");
        std::fs::create_dir(&existing).unwrap();
        drop(OutLock::acquire(&existing).unwrap());
        assert!(existing.is_dir(), "a folder that existed before the lock was removed");
    }

    /// The block comparison finds a single changed byte far past the first block, at its byte
    /// and line (counted independently from the text), says nothing for equal files, and
    /// reports a file that is a prefix of the other at the shorter one's end.
    #[test]
    fn compare_files_finds_one_changed_byte_in_a_late_block() {
        let dir = tempfile::tempdir().unwrap();
        let text: String = (0..60_000).map(|k| format!("{k},{}\n", k as f64 / 7.0)).collect();
        assert!(text.len() > 10 * (1 << 16), "several blocks");
        let (a, b) = (dir.path().join("a"), dir.path().join("b"));
        std::fs::write(&a, &text).unwrap();
        std::fs::write(&b, &text).unwrap();
        assert_eq!(compare_files(&a, &b).unwrap(), (text.len() as u64, None));
        let at = text.len() - 12_345;
        let mut changed = text.clone().into_bytes();
        changed[at] = if changed[at] == b'1' { b'2' } else { b'1' };
        std::fs::write(&b, &changed).unwrap();
        let line = 1 + text[..at].matches('\n').count() as u64;
        let want = FirstDifference { byte: at as u64, line };
        assert_eq!(compare_files(&a, &b).unwrap(), (text.len() as u64, Some(want)));
        std::fs::write(&b, &text[..at]).unwrap();
        assert_eq!(compare_files(&a, &b).unwrap(), (text.len() as u64, Some(want)));
        assert_eq!(compare_files(&b, &a).unwrap().1, Some(want));
    }

    /// The numeric comparison of two CSV files: the largest difference of their numbers (a
    /// known one, planted), 0 for the same numbers written apart, `None` for another shape.
    #[test]
    fn max_numeric_difference_finds_the_largest_planted_difference() {
        let dir = tempfile::tempdir().unwrap();
        let (a, b) = (dir.path().join("a"), dir.path().join("b"));
        std::fs::write(&a, "k,x,y\n0,1.5,2.0\n1,3.0,-4.25\n").unwrap();
        std::fs::write(&b, "k,x,y\n0,1.5,2.0000000001\n1,3.0,-4.2500000003\n").unwrap();
        let d = max_numeric_difference(&a, &b).unwrap().unwrap();
        assert!((d - 3e-10).abs() < 1e-15, "{d}");
        std::fs::write(&b, "k,x,y\n0,1.50,2\n1,3,-4.25\n").unwrap();
        assert_eq!(max_numeric_difference(&a, &b).unwrap(), Some(0.0));
        std::fs::write(&b, "k,x,y\n0,1.5,2.0\n").unwrap();
        assert_eq!(max_numeric_difference(&a, &b).unwrap(), None);
        std::fs::write(&b, "k,x,z\n0,1.5,2.0\n1,3.0,-4.25\n").unwrap();
        assert_eq!(max_numeric_difference(&a, &b).unwrap(), None);
    }

    /// Serialises `row` with the `csv` crate's own header line (the serde field names).
    fn with_serde_header<R: CsvRow>(row: &R) -> String {
        let mut w = csv::Writer::from_writer(Vec::new());
        w.serialize(row).unwrap();
        String::from_utf8(w.into_inner().unwrap()).unwrap()
    }

    /// Every row type's `HEADER` is its serde field names, so the header written at creation
    /// and the rows' columns cannot drift apart.
    #[test]
    fn headers_are_the_serde_field_names() {
        let r = Real(0.0);
        let first = |s: String| s.lines().next().unwrap().to_string();
        assert_eq!(
            first(with_serde_header(&TruthRow { trial: 0, step: 0, px: r, py: r, pz: r, vx: r, vy: r, vz: r })),
            TruthRow::HEADER
        );
        let e = EstimateRow { trial: 0, step: 0, sensor: 0, px: r, py: r, pz: r, vx: r, vy: r, vz: r };
        assert_eq!(first(with_serde_header(&e)), EstimateRow::HEADER);
        let m = MeasurementRow { trial: 0, step: 1, sensor: 0, neighbor: 1, value: r };
        assert_eq!(first(with_serde_header(&m)), MeasurementRow::HEADER);
        assert_eq!(first(with_serde_header(&MseRow { step: 0, mse: r })), MseRow::HEADER);
        let f = FdiRow { trial: 0, step: 0, sensor: 0, statistic: r, threshold: r, flagged: r };
        assert_eq!(first(with_serde_header(&f)), FdiRow::HEADER);
        let f = FdiMseRow { step: 0, with_fdi: r, without_fdi: r, fault_free: r, fault_free_fdi: r };
        assert_eq!(first(with_serde_header(&f)), FdiMseRow::HEADER);
    }

    /// Reals are written as `{:?}` writes them (where the csv crate's ryu form differs, e.g.
    /// `5e-5` against `0.00005`), and every written value reads back to the same bits.
    #[test]
    fn reals_keep_the_round_trip_form_and_read_back_exactly() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("m.csv");
        let vals = [5e-5, 1e-7, 0.1, 1.0, -0.0, 1e16, 123456.789, f64::MIN_POSITIVE, 2.5e-300, 1e300, 7.0e-5];
        let mut w = CsvWriter::for_rows::<MseRow>(&p).unwrap();
        for (k, &v) in vals.iter().enumerate() {
            w.write(&MseRow { step: k as u64, mse: Real(v) }).unwrap();
        }
        w.row(&[99], &[5e-5]).unwrap();
        w.finish().unwrap();
        let text = std::fs::read_to_string(&p).unwrap();
        let mut want = String::from("step,mse\n");
        for (k, v) in vals.iter().enumerate() {
            want += &format!("{k},{v:?}\n");
        }
        want += "99,5e-5\n";
        assert_eq!(text, want);
        assert!(text.contains("0,5e-5\n") && !text.contains("0.00005"));
        let (header, rows) = read_table(&p).unwrap();
        assert_eq!(header, ["step", "mse"]);
        for (row, &v) in rows.iter().zip(&vals) {
            assert_eq!(row[1].to_bits(), v.to_bits());
        }
    }

    /// A measurements file is read through the typed row: a bad number names its line and
    /// column, a short row its column count.
    #[test]
    fn measurement_rows_name_the_line_of_a_bad_field() {
        let g = Graph::new(3, &[[0, 1], [1, 2], [2, 0]]).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("m.csv");
        std::fs::write(&p, "trial,step,sensor,neighbor,value\n0,1,0,1,0.5\n0,1,x,1,0.5\n").unwrap();
        let e = read_measurements(&p, &g).unwrap_err().to_string();
        assert!(e.contains("m.csv:3") && e.contains("column 3"), "{e}");
        std::fs::write(&p, "trial,step,sensor,neighbor,value\n0,1,0,1\n").unwrap();
        let e = read_measurements(&p, &g).unwrap_err().to_string();
        assert!(e.contains("m.csv:2") && e.contains("expected 5 columns, got 4"), "{e}");
        std::fs::write(&p, "trial,step,sensor,value\n").unwrap();
        let e = read_measurements(&p, &g).unwrap_err().to_string();
        assert!(e.contains("m.csv:1") && e.contains("header must be"), "{e}");
    }
}
