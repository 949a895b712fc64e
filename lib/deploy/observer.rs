//! Observers: attaching to a running launch from outside and reading its monitor service.
//!
//! A launch publishes `delaytrack/monitor` ([`Monitor`], one sample per completed step and an
//! `End` sample) with safe overflow and [`MONITOR_SUBSCRIBERS`] subscriber slots, so any number
//! of observers up to that can attach, read slowly or be frozen without slowing the run or
//! changing a byte of its output. [`Target`] finds a launch (its output folder's `launch.json`
//! and `config/iceoryx2.toml`, or its prefix), [`Observer`] attaches a node, a subscriber and a
//! listener, and [`WatchState`] folds the samples into what a view shows (the terminal view in
//! [`crate::ui::watch`], or JSON lines).
//!
//! An observer never creates the shared memory of a launch that is not running: it attaches
//! only while the launcher is alive and `launch.json` says `running`, and it stops when the
//! launcher is gone (the launcher removes the launch's shared memory, observers' nodes
//! included).
//!
//! [`MONITOR_SUBSCRIBERS`]: super::services::MONITOR_SUBSCRIBERS

use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use iceoryx2::prelude::*;

use super::cleanup::{cleanup_prefix, global_mgmt_path, nodes_alive, prefix_of};
use super::config::{base_config, base_root, launch_config, CONFIG_FILE};
use super::launch::{LaunchJson, RunState};
use super::lifecycle::{alive, waitset};
use super::payload::{
    Monitor, MonitorKind, MonitorSample, MonitorSensor, ALL, FDI_CLEAR, FDI_ISOLATED, MONITOR_REALTIME,
};
use super::services::{Inbox, ServiceSpec, MONITOR_SUBSCRIBERS};
use super::{Ctx, IpcError};

/// A running launch to attach to.
#[derive(Debug, Clone)]
pub struct Target {
    pub prefix: String,
    pub launcher_pid: u32,
    /// The launch's effective iceoryx2 config.
    pub config: Config,
    /// The output folder, when known.
    pub out: Option<PathBuf>,
}

/// How long [`Target::from_out`] waits for a launch to show up as running.
pub const FIND_TIMEOUT: Duration = Duration::from_secs(10);

impl Target {
    /// The launch writing into `out`: waits up to `timeout` until its `launch.json` says
    /// `running` (the launcher writes it once every process is started).
    pub fn from_out(out: &Path, timeout: Duration) -> Result<Target, IpcError> {
        let lj = out.join("launch.json");
        let cfg = out.join(CONFIG_FILE);
        let start = Instant::now();
        loop {
            let status = match std::fs::read_to_string(&lj) {
                Ok(text) => match serde_json::from_str::<LaunchJson>(&text) {
                    Ok(l) if l.state() == RunState::Live => {
                        let config = base_config(Some(&cfg))?;
                        let t = Target {
                            prefix: l.prefix,
                            launcher_pid: l.launcher_pid,
                            config,
                            out: Some(out.to_path_buf()),
                        };
                        t.check_exists()?;
                        return Ok(t);
                    }
                    Ok(l) if l.state() == RunState::Dead => format!(
                        "launch.json says running, but its launcher (pid {}) is gone: the run died (SIGKILL or a crash)",
                        l.launcher_pid
                    ),
                    Ok(l) => {
                        return Err(IpcError::Input(format!(
                            "the launch in {} has ended (launch.json: status {})",
                            out.display(),
                            l.status
                        )))
                    }
                    Err(_) => "launch.json is being written".to_string(),
                },
                Err(_) => "no launch.json yet".to_string(),
            };
            if start.elapsed() > timeout {
                return Err(IpcError::Input(format!(
                    "no running launch in {} after {:.0} s ({status})",
                    out.display(),
                    timeout.as_secs_f64()
                )));
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// The launch of prefix `prefix` (`dtl<pid>x<nonce>_`, printed by `launch` and in
    /// `launch.json`) with the built-in iceoryx2 settings (or `iox_config`, the base config the
    /// launch was started with).
    pub fn from_prefix(prefix: &str, iox_config: Option<&Path>) -> Result<Target, IpcError> {
        let (p, launcher_pid) = prefix_of(prefix)
            .ok_or_else(|| IpcError::Input(format!("--prefix {prefix}: not a launch prefix (dtl<pid>x<nonce>_)")))?;
        if p != prefix {
            return Err(IpcError::Input(format!("--prefix {prefix}: not a launch prefix (dtl<pid>x<nonce>_)")));
        }
        if !alive(launcher_pid) {
            return Err(IpcError::Input(format!(
                "--prefix {prefix}: its launcher (pid {launcher_pid}) is not running"
            )));
        }
        let config = launch_config(&base_config(iox_config)?, prefix)?;
        let t = Target { prefix: prefix.to_string(), launcher_pid, config, out: None };
        t.check_exists()?;
        Ok(t)
    }

    /// The launch's shared memory exists (its global management segment and root directory,
    /// which the launcher creates before any child): an observer must not be the one to create
    /// them.
    fn check_exists(&self) -> Result<(), IpcError> {
        let root = base_root(&self.config);
        // another user's launch: its files are there but not ours to open
        let owner = global_mgmt_path(&self.prefix).and_then(|m| std::fs::metadata(m).ok()).map(|m| {
            use std::os::unix::fs::MetadataExt;
            m.uid()
        });
        // SAFETY: geteuid cannot fail.
        let me = unsafe { libc::geteuid() };
        if let Some(uid) = owner.filter(|&u| u != me && me != 0) {
            return Err(IpcError::Input(format!(
                "launch {}: it belongs to another user (uid {uid}; this user is uid {me}): only that user or root can watch it",
                self.prefix
            )));
        }
        if global_mgmt_path(&self.prefix).is_none() || !root.is_dir() {
            return Err(IpcError::Input(format!(
                "launch {}: no shared memory of it (no global management segment in /dev/shm or no {}); is it running?",
                self.prefix,
                root.display()
            )));
        }
        Ok(())
    }

    /// Whether the launch may still publish (its launcher runs).
    pub fn alive(&self) -> bool {
        alive(self.launcher_pid)
    }
}

/// Whether `e` says the monitor service has no observer slot left (its subscribers, listeners
/// or nodes are all taken).
fn slots_taken(e: &IpcError) -> bool {
    matches!(e, IpcError::Iceoryx { msg, .. }
        if ["ExceedsMaxSupportedSubscribers", "ExceedsMaxSupportedListeners", "ExceedsMaxNumberOfNodes"]
            .iter()
            .any(|v| msg.contains(v)))
}

/// The error of an observer past the monitor service's slots.
fn observer_limit(role: &str) -> IpcError {
    IpcError::Protocol {
        role: role.to_string(),
        msg: format!(
            "observer limit ({MONITOR_SUBSCRIBERS}) reached: {MONITOR_SUBSCRIBERS} observers are attached to this launch; try again when one ends"
        ),
    }
}

/// An attached observer: a node of its own in the launch, and the monitor inbox.
pub struct Observer {
    pub target: Target,
    inbox: Option<Inbox<[MonitorSensor], Monitor>>,
    ws: WaitSet<ipc::Service>,
    node: Option<Node<ipc::Service>>,
}

impl Drop for Observer {
    /// Ports and node first; then, if the launch ended meanwhile (its launcher and every node
    /// gone), whatever the observer's node may have left of it.
    fn drop(&mut self) {
        self.inbox.take();
        self.node.take();
        if !self.target.alive() && !nodes_alive(&self.target.config) {
            let c = cleanup_prefix(&self.target.config, &self.target.prefix);
            if c.removed > 0 {
                tracing::debug!("observer: removed {} leftovers of launch {}", c.removed, self.target.prefix);
            }
        }
    }
}

impl Observer {
    /// Attaches to `target` as node `name` (an observer slot of the monitor service).
    pub fn attach(target: Target, name: &str) -> Result<Observer, IpcError> {
        let role = format!("observer {name}");
        let node_name = NodeName::new(name).ctx(&role, "naming the observer node")?;
        let node = NodeBuilder::new()
            .name(&node_name)
            .config(&target.config)
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<ipc::Service>()
            .ctx(&role, "creating the observer node")?;
        // the launcher writes `running` once the processes are started, before the supervisor
        // has created its services: retry while the launcher runs
        let start = Instant::now();
        let inbox = loop {
            match Inbox::<[MonitorSensor], Monitor>::open_existing(&node, &role, &ServiceSpec::monitor_for_observer()) {
                Ok(i) => break i,
                Err(e) if slots_taken(&e) => return Err(observer_limit(&role)),
                Err(e) if start.elapsed() < FIND_TIMEOUT && target.alive() => {
                    tracing::debug!("{e}; retrying");
                    std::thread::sleep(Duration::from_millis(20));
                }
                Err(e) => return Err(e),
            }
        };
        let ws = waitset(&role)?;
        Ok(Observer { target, inbox: Some(inbox), ws, node: Some(node) })
    }

    /// Every sample that is there, after waiting up to `timeout` for a notification.
    pub fn next(&self, timeout: Duration) -> Result<Vec<MonitorSample>, IpcError> {
        let mut out = self.take()?;
        if out.is_empty() {
            let inbox = self.inbox.as_ref().expect("present until drop");
            let _g = self.ws.attach_notification(inbox).ctx("observer", "attaching the monitor inbox")?;
            self.ws
                .wait_and_process_once_with_timeout(|_| CallbackProgression::Stop, timeout)
                .ctx("observer", "waiting for monitor samples")?;
            out = self.take()?;
        }
        Ok(out)
    }

    fn take(&self) -> Result<Vec<MonitorSample>, IpcError> {
        let inbox = self.inbox.as_ref().expect("present until drop");
        inbox.drain()?;
        let mut out = Vec::new();
        while let Some(s) = inbox.receive()? {
            out.push(MonitorSample { head: *s.user_header(), sensors: s.payload().to_vec() });
        }
        Ok(out)
    }
}

/// How many steps of the MSE the view keeps.
pub const HISTORY: usize = 600;

/// What a view of a run shows, folded from its monitor samples.
#[derive(Debug, Clone, Default)]
pub struct WatchState {
    pub prefix: String,
    /// The latest sample.
    pub last: Option<MonitorSample>,
    /// `(step, mse)` of the latest [`HISTORY`] samples received.
    pub mse: VecDeque<(u64, f64)>,
    /// Samples received, and samples lost to the overflow (gaps in `seq`): a reader that is slower
    /// than the run sees every step only in part.
    pub received: u64,
    pub lost_to_overflow: u64,
    /// The run's `End` sample came.
    pub ended: bool,
    /// The launcher is gone without an `End` sample (the run failed or was stopped).
    pub gone: bool,
}

impl WatchState {
    pub fn new(prefix: &str) -> Self {
        WatchState { prefix: prefix.to_string(), ..Default::default() }
    }

    pub fn on_sample(&mut self, sample: &MonitorSample) {
        let m = &sample.head;
        if let Some(last) = &self.last {
            self.lost_to_overflow += m.seq.saturating_sub(last.head.seq + 1);
        } else {
            self.lost_to_overflow += m.seq;
        }
        self.received += 1;
        if MonitorKind::try_from(m.kind) == Ok(MonitorKind::End) {
            self.ended = true;
        } else {
            self.mse.push_back((m.step, m.mse));
            while self.mse.len() > HISTORY {
                self.mse.pop_front();
            }
        }
        self.last = Some(sample.clone());
    }

    /// The latest sample's real-time period in ms (lock-step: `None`).
    pub fn period_ms(&self) -> Option<f64> {
        let m = &self.last.as_ref()?.head;
        (m.mode == MONITOR_REALTIME).then(|| m.period_ns as f64 / 1e6)
    }

    /// Steps per second so far.
    pub fn steps_per_second(&self) -> f64 {
        let Some(m) = self.last.as_ref().map(|s| &s.head) else { return 0.0 };
        if m.elapsed_s > 0.0 {
            m.step as f64 / m.elapsed_s
        } else {
            0.0
        }
    }
}

/// One monitor sample as a JSON object (what `delaytrack watch --json` prints per line).
pub fn sample_json(sample: &MonitorSample) -> serde_json::Value {
    let (m, sensors) = (&sample.head, &sample.sensors);
    let n = (m.n_sensors as usize).min(sensors.len());
    let fdi = |f: u32| match f {
        FDI_ISOLATED => "isolated",
        FDI_CLEAR => "clear",
        _ => "off",
    };
    let mut v = serde_json::json!({
        "kind": if m.kind == MonitorKind::End as u32 { "end" } else { "step" },
        "step": m.step,
        "seq": m.seq,
        "steps": m.steps,
        "mode": if m.mode == MONITOR_REALTIME { "realtime" } else { "lockstep" },
        "elapsed_s": m.elapsed_s,
        "mse": m.mse,
        "truth": m.truth,
        "xhat": sensors[..n].iter().map(|e| e.xhat).collect::<Vec<_>>(),
        "sq_err": sensors[..n].iter().map(|e| e.sq_err).collect::<Vec<_>>(),
        "fdi": sensors[..n].iter().map(|e| fdi(e.fdi)).collect::<Vec<_>>(),
        "ticks_late": m.ticks_late,
        "lost": m.lost,
        "out_of_order": m.out_of_order,
        "recovered_wakeups": m.recovered,
        "interrupted_waits": m.interrupted,
        "hop_us": { "count": m.hop_count, "p50": m.hop_p50_us, "p99": m.hop_p99_us, "max": m.hop_max_us },
    });
    if m.external_sensor != ALL {
        v["external"] = serde_json::json!({
            "sensor": m.external_sensor,
            "bit_identical": m.external_bit_identical == 1,
            "max_deviation": m.external_max_deviation,
            "first_deviating_step": (m.external_first_deviating_step > 0).then_some(m.external_first_deviating_step),
            "step_p99_us": m.external_step_p99_us,
        });
    }
    v
}

/// The external-node part of a monitor sample as one line of the view (`None`: no external
/// sensor-node in the run).
pub fn external_line(m: &Monitor) -> Option<String> {
    if m.external_sensor == ALL {
        return None;
    }
    let verdict = match (m.external_bit_identical, m.external_first_deviating_step) {
        (1, _) => "bit-identical to the reference".to_string(),
        (_, 0) => "within tolerance".to_string(),
        (_, k) => format!("DEVIATES from step {k}"),
    };
    Some(format!(
        "external node {}: {verdict}, max deviation {:.2e}, step latency p99 {:.0} us",
        m.external_sensor, m.external_max_deviation, m.external_step_p99_us
    ))
}
