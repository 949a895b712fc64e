//! The link times of a launch recording (`launch --record`): for every sample a sensor-node
//! reads from a link, the three clock readings of its trip (`CLOCK_MONOTONIC` ns, one clock for
//! every process of the machine): its sender's publish time, the link emulator's release time
//! and the receiving node's read time.
//!
//! Each sensor-node appends them, only when the launch records, as fixed-size little-endian
//! records ([`RECORD_BYTES`]) to a file of its own in the run's folder ([`node_file`]); the
//! launcher merges the files into the recording after the run ([`super::record_merge`]). A node
//! that dies mid-run leaves a file whose last record may be cut short: the reader drops that
//! partial record and keeps every whole one.

use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use super::output::OutputError;

/// The bytes of one record: `step`, `tau`, `send_ns`, `release_ns`, `read_ns` (u64) and `from`,
/// `to` (u32), in that order, little-endian.
pub const RECORD_BYTES: usize = 48;

/// The folder of a run's link-time files (removed once they are merged).
pub const LINK_TIMES_DIR: &str = "link-times";

/// One sample's trip over the directed link `from -> to`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LinkTime {
    /// The sample's time stamp: the step `m` its sender computed it at.
    pub step: u64,
    /// The link delay `tau` it travelled with, in steps.
    pub tau: u64,
    /// The sender's publish time of its estimate.
    pub send_ns: u64,
    /// The link emulator's release time to the receiver.
    pub release_ns: u64,
    /// The receiving sensor-node's read time.
    pub read_ns: u64,
    pub from: u32,
    pub to: u32,
}

impl LinkTime {
    pub fn encode(&self) -> [u8; RECORD_BYTES] {
        let mut b = [0u8; RECORD_BYTES];
        for (k, v) in [self.step, self.tau, self.send_ns, self.release_ns, self.read_ns].iter().enumerate() {
            b[8 * k..8 * k + 8].copy_from_slice(&v.to_le_bytes());
        }
        b[40..44].copy_from_slice(&self.from.to_le_bytes());
        b[44..48].copy_from_slice(&self.to.to_le_bytes());
        b
    }

    pub fn decode(b: &[u8; RECORD_BYTES]) -> LinkTime {
        let u64_at = |k: usize| u64::from_le_bytes(b[8 * k..8 * k + 8].try_into().expect("8 bytes"));
        let u32_at = |o: usize| u32::from_le_bytes(b[o..o + 4].try_into().expect("4 bytes"));
        LinkTime {
            step: u64_at(0),
            tau: u64_at(1),
            send_ns: u64_at(2),
            release_ns: u64_at(3),
            read_ns: u64_at(4),
            from: u32_at(40),
            to: u32_at(44),
        }
    }

    /// The step at which the receiver uses the sample: `m + 1 + tau` (eq. 12's delayed term).
    pub fn arrival_step(&self) -> u64 {
        self.step.saturating_add(1).saturating_add(self.tau)
    }
}

/// Sensor-node `i`'s link-time file in the run's folder `out`.
pub fn node_file(out: &Path, i: usize) -> PathBuf {
    out.join(LINK_TIMES_DIR).join(format!("node-{i}.bin"))
}

/// `--link-times FILE` of a sensor-node (given by the launcher when it records).
#[derive(clap::Args, Clone, Debug, Default)]
pub struct LinkTimesArgs {
    /// Append the send, release and read time of every link sample this node reads to FILE
    /// (fixed-size binary records; the launcher merges them into its recording).
    #[arg(long, value_name = "FILE")]
    pub link_times: Option<PathBuf>,
}

/// The appending end of a node's link-time file (buffered: a write call every 1365 records).
pub struct LinkTimeWriter {
    w: BufWriter<std::fs::File>,
    path: PathBuf,
}

impl LinkTimeWriter {
    /// Creates (or truncates) `path` and its folder.
    pub fn create(path: &Path) -> Result<LinkTimeWriter, OutputError> {
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(|e| OutputError::io(dir, e))?;
        }
        let f = std::fs::File::create(path).map_err(|e| OutputError::io(path, e))?;
        Ok(LinkTimeWriter { w: BufWriter::with_capacity(1 << 16, f), path: path.to_path_buf() })
    }

    pub fn append(&mut self, t: &LinkTime) -> Result<(), OutputError> {
        self.w.write_all(&t.encode()).map_err(|e| OutputError::io(&self.path, e))
    }

    /// Writes out what is buffered.
    pub fn flush(&mut self) -> Result<(), OutputError> {
        self.w.flush().map_err(|e| OutputError::io(&self.path, e))
    }
}

/// The records of a link-time file and whether its end was cut short (a partial last record,
/// dropped).
pub fn read_link_times(path: &Path) -> Result<(Vec<LinkTime>, bool), OutputError> {
    let bytes = std::fs::read(path).map_err(|e| OutputError::io(path, e))?;
    let chunks = bytes.chunks_exact(RECORD_BYTES);
    let cut = !chunks.remainder().is_empty();
    let v = chunks.map(|c| LinkTime::decode(c.try_into().expect("exact chunk"))).collect();
    Ok((v, cut))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(k: u64) -> LinkTime {
        LinkTime {
            step: k,
            tau: k % 7,
            send_ns: u64::MAX - k,
            release_ns: 1 << 40 | k,
            read_ns: 3 * k + 1,
            from: (k % 5) as u32,
            to: u32::MAX - k as u32,
        }
    }

    /// Records written by the writer read back equal, field by field (extreme values
    /// included); a file cut inside its last record yields every whole record and says so.
    #[test]
    fn link_times_round_trip_and_a_cut_file_keeps_its_whole_records() {
        let dir = tempfile::tempdir().unwrap();
        let path = node_file(dir.path(), 3);
        let mut w = LinkTimeWriter::create(&path).unwrap();
        let want: Vec<LinkTime> = (0..5000).map(sample).collect();
        for t in &want {
            w.append(t).unwrap();
        }
        w.flush().unwrap();
        assert_eq!(std::fs::metadata(&path).unwrap().len(), (5000 * RECORD_BYTES) as u64);
        assert_eq!(read_link_times(&path).unwrap(), (want.clone(), false));
        let f = std::fs::OpenOptions::new().write(true).open(&path).unwrap();
        f.set_len((4321 * RECORD_BYTES + 17) as u64).unwrap();
        assert_eq!(read_link_times(&path).unwrap(), (want[..4321].to_vec(), true));
        assert_eq!(sample(9).arrival_step(), 9 + 1 + 2);
    }
}
