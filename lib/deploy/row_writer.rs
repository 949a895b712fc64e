//! The supervisor's files, written by a thread of their own: the step clock hands each step's
//! rows over a bounded queue and never formats or writes a row itself, and nothing of a run is
//! kept after its rows are out, so the supervisor's memory does not grow with the run's length.
//!
//! The rows are those `simulate` writes for trial 0, in the same order in each file (truth,
//! measurements, estimates, `fdi.csv`, `mse.csv`), so the bytes are the same. With `launch
//! --record FILE.mcap` the same thread also logs every step into the recording
//! ([`crate::io::record`]): off the step clock and lossless, as the rows are.

use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::sync::mpsc::{sync_channel, Receiver, SyncSender};
use std::thread::JoinHandle;

use nalgebra::Vector6;

use super::IpcError;
use crate::io::output::{self, CsvRow, CsvWriter, MseRow, OutputError, SeriesWriters};
use crate::io::record::{step_time_ns, FdiState, Frame, Hop, Recorder};
use crate::math::fdi::FdiStatus;

/// Steps the queue holds before the step clock waits for the writer (a disk slower than the
/// run), two messages a step (inputs, estimates): some 0.5 MB for 6 sensors, 4 MB for 64.
pub const QUEUE_STEPS: usize = 1024;

/// One step's rows.
pub enum Rows {
    /// Truth `x_k` and the measurements `y_k` (sensor after sensor, neighbour order), written
    /// when step `k`'s beacon goes out.
    Inputs { k: u64, x: Vector6<f64>, y: Vec<Vec<f64>> },
    /// The estimates of step `k` (every sensor), their FDI tests and the step's squared error,
    /// written when the last of them is in.
    Estimates { k: u64, xs: Vec<Vector6<f64>>, fdi: Vec<Option<FdiStatus>>, mse: f64, stamp: Option<Stamp> },
}

/// What a recording adds to a step's estimates: when the step completed on the real clock (a
/// real-time run; lock-step: `None`, the log time is the step time) and every estimate's hop.
#[derive(Debug, Clone, Default)]
pub struct Stamp {
    pub wall_ns: Option<u64>,
    /// Per sensor (empty at step 0).
    pub hops: Vec<Hop>,
}

/// The recording of a launch, in the writer thread: the truth of the steps whose estimates are
/// not in yet (they come later in the queue), and the sampling period of the step time.
pub struct Recording {
    pub rec: Recorder,
    pub T: f64,
    truth: VecDeque<(u64, Vector6<f64>)>,
}

impl Recording {
    pub fn new(rec: Recorder, T: f64) -> Self {
        Recording { rec, T, truth: VecDeque::new() }
    }

    fn estimates(&mut self, k: u64, xs: &[Vector6<f64>], fdi: &[Option<FdiStatus>], mse: f64, stamp: Option<Stamp>) {
        while self.truth.front().is_some_and(|(s, _)| *s < k) {
            self.truth.pop_front();
        }
        let Some((_, x)) = self.truth.pop_front() else { return };
        let stamp = stamp.unwrap_or_default();
        let time_ns = stamp.wall_ns.unwrap_or_else(|| step_time_ns(k, self.T));
        let fdi: Vec<FdiState> = fdi.iter().map(|s| FdiState::of(*s)).collect();
        let f = Frame { step: k, time_ns, truth: &x, xhat: xs, fdi: &fdi, mse };
        let r = self.rec.record(&f);
        let r = r.and_then(|_| match stamp.hops.is_empty() {
            true => Ok(()),
            false => self.rec.record_latency(k, time_ns, &stamp.hops),
        });
        if let Err(e) = r {
            // a recording is an observer: it never ends the run
            tracing::warn!("{e}");
        }
    }
}

/// The writing end held by the supervisor.
pub struct RowWriter {
    tx: Option<SyncSender<Rows>>,
    thread: Option<JoinHandle<Result<(), OutputError>>>,
}

/// The files of the writer thread.
struct Files {
    series: SeriesWriters,
    fdi: Option<CsvWriter>,
    mse: CsvWriter,
    /// Neighbours of each sensor, in the order of its measurement rows.
    nbrs: Vec<Vec<usize>>,
    record: Option<Recording>,
}

impl RowWriter {
    /// Creates the files in `out` (`fdi.csv` when `fdi`) and starts the writer thread, which
    /// also logs every step into `record` when given.
    pub fn create(out: &Path, nbrs: Vec<Vec<usize>>, fdi: bool, record: Option<Recording>) -> Result<Self, IpcError> {
        let files = Files {
            series: SeriesWriters::create(out)?,
            fdi: match fdi {
                true => Some(CsvWriter::create(&out.join("fdi.csv"), output::FDI_CSV_HEADER)?),
                false => None,
            },
            mse: CsvWriter::create(&out.join("mse.csv"), MseRow::HEADER)?,
            nbrs,
            record,
        };
        let (tx, rx) = sync_channel(2 * QUEUE_STEPS);
        let thread = std::thread::Builder::new()
            .name("supervisor-rows".into())
            .spawn(move || files.run(rx))
            .map_err(|e| IpcError::io(&PathBuf::from("the supervisor's row-writer thread"), e))?;
        Ok(RowWriter { tx: Some(tx), thread: Some(thread) })
    }

    /// Queues one step's rows; waits only while the queue is full. A writer that failed (a
    /// full disk) ends the run with its error, naming the file.
    pub fn send(&mut self, rows: Rows) -> Result<(), IpcError> {
        let sent = self.tx.as_ref().map(|tx| tx.send(rows).is_ok()).unwrap_or(false);
        if sent {
            Ok(())
        } else {
            self.finish()?;
            Err(IpcError::Child("the supervisor's row writer ended before the run".into()))
        }
    }

    /// Writes what is queued, closes the files and returns the writer's first error.
    pub fn finish(&mut self) -> Result<(), IpcError> {
        self.tx = None;
        match self.thread.take().map(JoinHandle::join) {
            None => Ok(()),
            Some(Ok(r)) => Ok(r?),
            Some(Err(_)) => Err(IpcError::Child("the supervisor's row writer panicked".into())),
        }
    }
}

impl Drop for RowWriter {
    fn drop(&mut self) {
        // an abandoned run (an error on the step path): the rows queued so far are still written
        let _ = self.finish();
    }
}

impl Files {
    fn run(mut self, rx: Receiver<Rows>) -> Result<(), OutputError> {
        for rows in rx {
            match rows {
                Rows::Inputs { k, x, y } => self.inputs(k, &x, &y)?,
                Rows::Estimates { k, xs, fdi, mse, stamp } => {
                    self.estimates(k, &xs, &fdi, mse)?;
                    if let Some(r) = self.record.as_mut() {
                        r.estimates(k, &xs, &fdi, mse, stamp);
                    }
                }
            }
        }
        if let Some(r) = self.record.take() {
            if let Err(e) = r.rec.finish() {
                tracing::warn!("{e}");
            }
        }
        self.series.finish()?;
        if let Some(f) = self.fdi {
            f.finish()?;
        }
        self.mse.finish()
    }

    fn inputs(&mut self, k: u64, x: &Vector6<f64>, y: &[Vec<f64>]) -> Result<(), OutputError> {
        if let Some(r) = self.record.as_mut() {
            r.truth.push_back((k, *x));
        }
        self.series.truth.row(&[0, k], x.as_slice())?;
        for (i, yi) in y.iter().enumerate() {
            for (r, &v) in yi.iter().enumerate() {
                self.series.measurements.row(&[0, k, i as u64, self.nbrs[i][r] as u64], &[v])?;
            }
        }
        Ok(())
    }

    fn estimates(
        &mut self,
        k: u64,
        xs: &[Vector6<f64>],
        fdi: &[Option<FdiStatus>],
        mse: f64,
    ) -> Result<(), OutputError> {
        for (i, x) in xs.iter().enumerate() {
            self.series.estimates.row(&[0, k, i as u64], x.as_slice())?;
        }
        if let Some(w) = self.fdi.as_mut() {
            for (i, s) in fdi.iter().enumerate() {
                if let Some(s) = s {
                    w.row(&[0, k, i as u64], &[s.statistic, s.threshold, s.flagged as u64 as f64])?;
                }
            }
        }
        self.mse.write(&MseRow { step: k, mse: output::Real(mse) })
    }
}
