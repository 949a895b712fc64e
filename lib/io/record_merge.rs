//! After a launch: its recording (written by the supervisor) rewritten with the sensor-nodes'
//! link times ([`super::link_times`]) as the channel `/links`, one message per sample.
//!
//! The supervisor's messages are read back with the `mcap` crate as far as the file goes: a
//! recording closed by its writer is read whole; one cut short (a supervisor killed before it
//! closed the file) yields every message up to the cut. The rewrite is a complete, indexed MCAP
//! file either way (written beside the recording, then renamed over it), so a launch that fails
//! midway still leaves a valid recording of what was recorded up to the failure.

use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use serde::Serialize;

use super::link_times::{read_link_times, LinkTime};
use super::output::OutputError;
use super::record::{json_schema, step_time_ns, TOPIC_LINKS};

/// The log time of a link sample.
#[derive(Debug, Clone, Copy)]
pub enum LinkClock {
    /// Lock-step: the step time `(m + 1 + tau) T` of the step that uses the sample.
    Step { T: f64 },
    /// Real time: its read time on the real clock (`CLOCK_MONOTONIC` + this offset to
    /// `CLOCK_REALTIME`, ns).
    Wall { offset_ns: i128 },
}

impl LinkClock {
    fn log_time(&self, t: &LinkTime) -> u64 {
        match *self {
            LinkClock::Step { T } => step_time_ns(t.arrival_step(), T),
            LinkClock::Wall { offset_ns } => (t.read_ns as i128 + offset_ns).clamp(0, u64::MAX as i128) as u64,
        }
    }
}

/// What a merge found and wrote.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Merged {
    /// The supervisor's messages kept.
    pub messages: usize,
    /// `/links` messages written.
    pub links: usize,
    /// The supervisor's file was cut short (read up to the cut).
    pub cut: bool,
    /// Link-time files whose last record was cut short (dropped).
    pub cut_link_files: usize,
}

#[derive(Serialize)]
struct LinkMsg {
    step: u64,
    from: u32,
    to: u32,
    tau: u64,
    arrival_step: u64,
    send_ns: u64,
    release_ns: u64,
    read_ns: u64,
    latency_us: f64,
    delivery_us: f64,
}

impl LinkMsg {
    fn of(t: &LinkTime) -> LinkMsg {
        LinkMsg {
            step: t.step,
            from: t.from,
            to: t.to,
            tau: t.tau,
            arrival_step: t.arrival_step(),
            send_ns: t.send_ns,
            release_ns: t.release_ns,
            read_ns: t.read_ns,
            latency_us: t.read_ns.saturating_sub(t.send_ns) as f64 / 1e3,
            delivery_us: t.read_ns.saturating_sub(t.release_ns) as f64 / 1e3,
        }
    }
}

/// The JSON schema of `/links` (`delaytrack.LinkTime`).
pub fn links_schema() -> (String, Vec<u8>) {
    let int = serde_json::json!({ "type": "integer" });
    let num = serde_json::json!({ "type": "number" });
    let mut props = serde_json::Map::new();
    for k in ["step", "from", "to", "tau", "arrival_step", "send_ns", "release_ns", "read_ns"] {
        props.insert(k.into(), int.clone());
    }
    for k in ["latency_us", "delivery_us"] {
        props.insert(k.into(), num.clone());
    }
    let s = json_schema("delaytrack.LinkTime", serde_json::Value::Object(props));
    (s.name, s.data.into_owned())
}

/// The messages of an MCAP file in file order, as far as it can be read, and whether it was
/// cut short (or unreadable from the start: then none).
fn read_messages(bytes: &[u8]) -> (Vec<mcap::Message<'static>>, bool) {
    let Ok(stream) = mcap::MessageStream::new(bytes) else { return (Vec::new(), true) };
    let mut v = Vec::new();
    for m in stream {
        match m {
            Ok(m) => v.push(m),
            Err(_) => return (v, true),
        }
    }
    (v, false)
}

/// Rewrites the recording `path` with the link times of `link_files` (missing files: none) on
/// `/links`, in log-time order with the supervisor's messages.
pub fn merge_link_times(path: &Path, link_files: &[PathBuf], clock: LinkClock) -> Result<Merged, OutputError> {
    let bytes = match std::fs::read(path) {
        Ok(b) => b,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Vec::new(),
        Err(e) => return Err(OutputError::io(path, e)),
    };
    let (messages, cut) = read_messages(&bytes);
    let mut links: Vec<(u64, LinkTime)> = Vec::new();
    let mut cut_link_files = 0;
    for f in link_files.iter().filter(|f| f.exists()) {
        let (v, c) = read_link_times(f)?;
        cut_link_files += c as usize;
        links.extend(v.into_iter().map(|t| (clock.log_time(&t), t)));
    }
    links.sort_by_key(|(time, t)| (*time, t.to, t.from, t.step));
    let channel_id = messages.iter().map(|m| m.channel.id).max().map_or(1, |i| i + 1);
    let schema_id = messages.iter().filter_map(|m| m.channel.schema.as_ref().map(|s| s.id)).max().map_or(1, |i| i + 1);
    let (name, data) = links_schema();
    let schema = mcap::Schema { id: schema_id, name, encoding: "jsonschema".into(), data: data.into() };
    let channel = Arc::new(mcap::Channel {
        id: channel_id,
        topic: TOPIC_LINKS.into(),
        schema: Some(Arc::new(schema)),
        message_encoding: "json".into(),
        metadata: Default::default(),
    });
    let tmp = path.with_extension("mcap.merging");
    // a merge that fails leaves the recording as it was, and no half-written file beside it
    if let Err(e) = write_merged(&tmp, &messages, &links, &channel) {
        let _ = std::fs::remove_file(&tmp);
        return Err(e);
    }
    std::fs::rename(&tmp, path).map_err(|e| OutputError::io(path, e))?;
    Ok(Merged { messages: messages.len(), links: links.len(), cut, cut_link_files })
}

/// Writes `messages` and the `links` (on `channel`) merged in log-time order into the new
/// MCAP file `tmp`, synced to disk.
fn write_merged(
    tmp: &Path,
    messages: &[mcap::Message<'static>],
    links: &[(u64, LinkTime)],
    channel: &Arc<mcap::Channel<'static>>,
) -> Result<(), OutputError> {
    let fail = |e: mcap::McapError| OutputError::Record { path: tmp.to_path_buf(), msg: e.to_string() };
    let file = std::fs::File::create(tmp).map_err(|e| OutputError::io(tmp, e))?;
    let options =
        mcap::WriteOptions::new().compression(None).library(format!("delaytrack {}", env!("CARGO_PKG_VERSION")));
    let mut w = options.create(BufWriter::new(file)).map_err(fail)?;
    let mut next = messages.iter().peekable();
    for (seq, (time, t)) in links.iter().enumerate() {
        while let Some(m) = next.next_if(|m| m.log_time <= *time) {
            w.write(m).map_err(fail)?;
        }
        let data = serde_json::to_vec(&LinkMsg::of(t))
            .map_err(|e| OutputError::Record { path: tmp.to_path_buf(), msg: e.to_string() })?;
        let m = mcap::Message {
            channel: channel.clone(),
            sequence: seq as u32,
            log_time: *time,
            publish_time: *time,
            data: data.into(),
        };
        w.write(&m).map_err(fail)?;
    }
    for m in next {
        w.write(m).map_err(fail)?;
    }
    w.finish().map_err(fail)?;
    let file = w.into_inner().into_inner().map_err(|e| OutputError::io(tmp, e.into_error()))?;
    file.sync_all().map_err(|e| OutputError::io(tmp, e))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::super::link_times::{node_file, LinkTimeWriter};
    use super::super::record::{Frame, Network, Recorder};
    use super::*;
    use nalgebra::Vector6;

    fn recording(path: &Path, steps: u64) {
        let net = Network {
            positions: vec![[0.0; 3], [1.0, 0.0, 0.0]],
            links: vec![(0, 1, 2), (1, 0, 2)],
            covariances: Vec::new(),
        };
        let rec = Recorder::to_file(net, path).unwrap();
        let x = Vector6::new(1.0, 2.0, 3.0, 0.1, 0.2, 0.3);
        for k in 0..=steps {
            let xs = [x, x * 0.5];
            let f = Frame { step: k, time_ns: step_time_ns(k, 0.1), truth: &x, xhat: &xs, fdi: &[], mse: 0.25 };
            rec.record(&f).unwrap();
        }
        rec.finish().unwrap();
    }

    /// The merge keeps every message of the recording (same topics, data and log times) and
    /// adds one `/links` message per record of the node files, at the step time of its arrival
    /// step, in log-time order; a recording cut short is read up to the cut and rewritten whole.
    #[test]
    fn merging_keeps_the_recording_and_adds_every_link_sample() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("run.mcap");
        recording(&path, 500);
        let before = std::fs::read(&path).unwrap();
        let (orig, cut) = read_messages(&before);
        assert!(!cut);
        let orig: Vec<(String, u64, Vec<u8>)> =
            orig.iter().map(|m| (m.channel.topic.clone(), m.log_time, m.data.to_vec())).collect();
        let files = [node_file(dir.path(), 0), node_file(dir.path(), 1)];
        for (i, f) in files.iter().enumerate() {
            let mut w = LinkTimeWriter::create(f).unwrap();
            for m in 1..=497u64 {
                let (from, to) = (1 - i as u32, i as u32);
                let t = LinkTime {
                    step: m,
                    tau: 2,
                    send_ns: 100 * m,
                    release_ns: 100 * m + 7,
                    read_ns: 100 * m + 9,
                    from,
                    to,
                };
                w.append(&t).unwrap();
            }
            w.flush().unwrap();
        }
        let r = merge_link_times(&path, &files, LinkClock::Step { T: 0.1 }).unwrap();
        assert_eq!(r, Merged { messages: orig.len(), links: 994, cut: false, cut_link_files: 0 });
        let after = std::fs::read(&path).unwrap();
        let (msgs, cut) = read_messages(&after);
        assert!(!cut);
        let kept: Vec<(String, u64, Vec<u8>)> = msgs
            .iter()
            .filter(|m| m.channel.topic != TOPIC_LINKS)
            .map(|m| (m.channel.topic.clone(), m.log_time, m.data.to_vec()))
            .collect();
        assert_eq!(kept, orig);
        let links: Vec<&mcap::Message> = msgs.iter().filter(|m| m.channel.topic == TOPIC_LINKS).collect();
        assert_eq!(links.len(), 994);
        assert!(msgs.windows(2).all(|w| w[0].log_time <= w[1].log_time), "not in log-time order");
        for m in &links {
            let v: serde_json::Value = serde_json::from_slice(&m.data).unwrap();
            let s = v["step"].as_u64().unwrap();
            assert_eq!(m.log_time, step_time_ns(s + 3, 0.1));
            assert_eq!(v["latency_us"].as_f64(), Some(0.009));
            assert_eq!(v["delivery_us"].as_f64(), Some(0.002));
            assert_eq!(m.channel.schema.as_ref().unwrap().name, "delaytrack.LinkTime");
        }
        // cut inside the data: the messages before the cut are kept, the file is whole again
        std::fs::write(&path, &before[..before.len() / 2]).unwrap();
        let r = merge_link_times(&path, &[], LinkClock::Step { T: 0.1 }).unwrap();
        assert!(r.cut && r.messages > 0 && r.messages < orig.len(), "{r:?}");
        let (again, cut) = read_messages(&std::fs::read(&path).unwrap());
        assert!(!cut);
        assert_eq!(again.len(), r.messages);
        assert!(again.iter().zip(&orig).all(|(m, o)| (m.channel.topic.as_str(), m.log_time) == (o.0.as_str(), o.1)));
    }
}
