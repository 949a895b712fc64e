//! The floors the machine allows, measured by `delaytrack bench` in the same run as the
//! deployment's own figures.
//!
//! - [`ipc_floor`]: one-way latency of an iceoryx2 event-driven ping-pong between this process
//!   and a second process of the same program (`delaytrack role floor-peer`, [`run_floor_peer`]),
//!   through the deployment's own ports ([`Inbox`], [`Outbox`]), payload types and waiting
//!   (drain, [`settle`], a WaitSet wait with a timeout), on two cores or on one;
//! - [`timer_floor`]: wake-up lateness of a periodic `CLOCK_MONOTONIC` timerfd at period P (what
//!   `cyclictest` measures), in the scheduling class the real-time deployment runs in
//!   ([`crate::deploy::sched`]).
//!
//! Every wait has a timeout; the peer is reaped by pid and the private iceoryx2 prefix of the
//! measurement is removed from /dev/shm afterwards (checked).

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use iceoryx2::prelude::*;
use serde::Serialize;

use super::sched::{
    allowed_cpus, lock_memory_if_realtime, request_rt_priority, set_affinity, set_normal_priority, SchedClass,
};
use crate::deploy::lifecycle::{mono_ns, process_cpu_ns, thread_cpu_ns, waitset, Waiter};
use crate::deploy::payload::{Estimate, LinkSample};
use crate::deploy::services::{settle, Inbox, Outbox, ServiceKind, ServiceSpec};
use crate::deploy::{Ctx, IpcError};

/// Percentiles of a set of durations in ns, reported in us.
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct LatencyUs {
    pub count: usize,
    pub p50_us: f64,
    pub p99_us: f64,
    pub max_us: f64,
}

impl LatencyUs {
    /// Exact order statistics (nearest rank) of `ns`.
    pub fn of(mut ns: Vec<u64>) -> Self {
        if ns.is_empty() {
            return LatencyUs::default();
        }
        ns.sort_unstable();
        let q = |p: f64| ns[((p * ns.len() as f64).ceil() as usize).clamp(1, ns.len()) - 1] as f64 / 1e3;
        LatencyUs {
            count: ns.len(),
            p50_us: q(0.5),
            p99_us: q(0.99),
            max_us: *ns.last().expect("non-empty") as f64 / 1e3,
        }
    }
}

// ------------------------------------------------------------------------------------------
// timer floor

/// Wake-up lateness of a periodic timerfd.
#[derive(Debug, Clone, Serialize)]
pub struct TimerFloor {
    pub period_ms: f64,
    pub class: SchedClass,
    pub cpu: Option<usize>,
    pub ticks: usize,
    pub lateness: LatencyUs,
    /// Wake-ups more than one period late.
    pub ticks_late: usize,
}

/// Arms a periodic `CLOCK_MONOTONIC` timerfd at `period_ns` for `duration` and records, for each
/// wake-up, `now - expiry` (the expiry of the latest period the read reported). Runs on a thread
/// of its own, in `SCHED_FIFO prio` where permitted and pinned to `cpu` if given.
pub fn timer_floor(
    period_ns: u64,
    duration: Duration,
    prio: Option<i32>,
    cpu: Option<usize>,
) -> Result<TimerFloor, String> {
    std::thread::scope(|s| {
        s.spawn(|| {
            if let Some(c) = cpu {
                set_affinity(0, &[c]).map_err(|e| format!("pinning the timer thread to CPU {c}: {e}"))?;
            }
            let class = request_rt_priority("timer-floor", prio);
            // as the real-time roles do (bins/delaytrack.rs)
            let locked = lock_memory_if_realtime("timer-floor");
            let r = timer_loop(period_ns, duration);
            if locked {
                // SAFETY: plain syscall.
                unsafe { libc::munlockall() };
            }
            if class != SchedClass::Other {
                set_normal_priority();
            }
            let (lat, late) = r?;
            let ticks = lat.len();
            Ok(TimerFloor {
                period_ms: period_ns as f64 / 1e6,
                class,
                cpu,
                ticks,
                lateness: LatencyUs::of(lat),
                ticks_late: late,
            })
        })
        .join()
        .map_err(|_| "the timer thread panicked".to_string())?
    })
}

fn timer_loop(period_ns: u64, duration: Duration) -> Result<(Vec<u64>, usize), String> {
    let os = |what: &str| format!("timer-floor: {what}: {}", std::io::Error::last_os_error());
    // SAFETY: plain syscall; the fd is closed below.
    let fd = unsafe { libc::timerfd_create(libc::CLOCK_MONOTONIC, libc::TFD_CLOEXEC) };
    if fd < 0 {
        return Err(os("timerfd_create"));
    }
    let ts = |ns: u64| libc::timespec { tv_sec: (ns / 1_000_000_000) as _, tv_nsec: (ns % 1_000_000_000) as _ };
    let t0 = mono_ns() + period_ns;
    let spec = libc::itimerspec { it_interval: ts(period_ns), it_value: ts(t0) };
    // SAFETY: valid fd and itimerspec.
    if unsafe { libc::timerfd_settime(fd, libc::TFD_TIMER_ABSTIME, &spec, std::ptr::null_mut()) } != 0 {
        let e = os("timerfd_settime");
        // SAFETY: our fd.
        unsafe { libc::close(fd) };
        return Err(e);
    }
    let n = (duration.as_nanos() as u64 / period_ns).max(1);
    let (mut lat, mut late, mut k) = (Vec::with_capacity(n as usize), 0usize, 0u64);
    let timeout_ms = (period_ns / 1_000_000 + 1000) as i32;
    let result = loop {
        if k >= n {
            break Ok(());
        }
        let mut p = libc::pollfd { fd, events: libc::POLLIN, revents: 0 };
        // SAFETY: one valid pollfd.
        let r = unsafe { libc::poll(&mut p, 1, timeout_ms) };
        if r < 0 {
            if std::io::Error::last_os_error().raw_os_error() == Some(libc::EINTR) {
                continue;
            }
            break Err(os("poll"));
        }
        if r == 0 {
            break Err(format!("timer-floor: no expiry within {timeout_ms} ms"));
        }
        let mut buf = 0u64;
        // SAFETY: reads 8 bytes into a u64.
        let got = unsafe { libc::read(fd, (&mut buf as *mut u64).cast(), 8) };
        let now = mono_ns();
        if got != 8 {
            continue;
        }
        k += buf;
        let expiry = t0 + (k - 1) * period_ns;
        let l = now.saturating_sub(expiry);
        if buf > 1 || l > period_ns {
            late += 1;
        }
        lat.push(l);
    };
    // SAFETY: our fd.
    unsafe { libc::close(fd) };
    result.map(|()| (lat, late))
}

// ------------------------------------------------------------------------------------------
// ipc floor

/// The payloads of the deployment used as ping-pong messages: every one starts with `step @0`,
/// `seq @16` and `send_time_ns @24`, which carry the round, the peer's receive time and the
/// send time.
pub trait FloorMsg: std::fmt::Debug + Copy + ZeroCopySend + 'static {
    const NAME: &'static str;
    fn make(round: u64, echo: u64, send_time_ns: u64) -> Self;
    fn round(&self) -> u64;
    fn echo(&self) -> u64;
    fn sent(&self) -> u64;
}

macro_rules! floor_msg {
    ($t:ty, $name:literal) => {
        impl FloorMsg for $t {
            const NAME: &'static str = $name;
            fn make(round: u64, echo: u64, send_time_ns: u64) -> Self {
                // SAFETY: the payloads are repr(C) plain integers and floats: all-zero is valid.
                let mut m: Self = unsafe { std::mem::zeroed() };
                m.step = round;
                m.seq = echo;
                m.send_time_ns = send_time_ns;
                m
            }
            fn round(&self) -> u64 {
                self.step
            }
            fn echo(&self) -> u64 {
                self.seq
            }
            fn sent(&self) -> u64 {
                self.send_time_ns
            }
        }
    };
}
floor_msg!(Estimate, "estimate");
floor_msg!(LinkSample, "link");
floor_msg!(FloorBeacon, "beacon");

/// The floor's large message: the size of the beacon of a 32-sensor network with up to 1024
/// measurement values (the fixed beacon before the beacon became a slice sized from the
/// scenario), with the payload header fields of every deployment payload.
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[type_name("delaytrack::FloorBeacon")]
#[repr(C)]
pub struct FloorBeacon {
    pub step: u64,
    pub sender: u32,
    pub kind: u32,
    pub seq: u64,
    pub send_time_ns: u64,
    pub rest: [u64; 1043],
}

/// The deployment's payloads by size: `estimate` 784 B, `link` 784 B, `beacon` 8376 B.
pub const FLOOR_PAYLOADS: [&str; 3] = ["estimate", "link", "beacon"];

pub fn payload_bytes(name: &str) -> usize {
    match name {
        "link" => std::mem::size_of::<LinkSample>(),
        "beacon" => std::mem::size_of::<FloorBeacon>(),
        _ => std::mem::size_of::<Estimate>(),
    }
}

fn floor_spec<T: FloorMsg>(dir: &str) -> ServiceSpec {
    ServiceSpec {
        kind: ServiceKind::Estimate,
        name: format!("delaytrack/floor/{}/{dir}", T::NAME),
        payload: T::NAME,
        payload_size: std::mem::size_of::<T>(),
        slice_len: 0,
        publishers: 1,
        subscribers: 1,
        buffer: 16,
        own_subscribers: 1,
        safe_overflow: false,
        nodes: 4,
    }
}

fn send<T: FloorMsg>(o: &Outbox<T>, m: T) -> Result<(), IpcError> {
    // as the deployment: large payloads are written in place
    if std::mem::size_of::<T>() > 1024 {
        o.send_with(m)?;
    } else {
        o.send(m)?;
    }
    o.notify()
}

/// Waits, with the deployment's rules, for the next message on `inbox`.
fn next<T: FloorMsg>(
    inbox: &Inbox<T>,
    ws: &WaitSet<ipc::Service>,
    waiter: &mut Waiter,
    what: &str,
) -> Result<(T, u64), IpcError> {
    loop {
        inbox.drain()?;
        if let Some(s) = inbox.receive()? {
            let now = mono_ns();
            waiter.progressed(inbox.noticed(), s.sent());
            return Ok((*s, now));
        }
        if !settle(&[inbox])? {
            waiter.wait(ws, || what.to_string())?;
        }
    }
}

/// One-way latency of one ping-pong configuration.
#[derive(Debug, Clone, Serialize)]
pub struct IpcFloor {
    pub payload: String,
    pub payload_bytes: usize,
    /// `cross-core` or `same-core`.
    pub placement: String,
    pub cpus: [usize; 2],
    pub rounds: u64,
    pub one_way: LatencyUs,
    pub round_trip: LatencyUs,
    /// CPU of the measured rounds per round trip, us: this side's thread and the peer process.
    pub cpu_us_per_round_trip: CpuPerRoundTrip,
    /// The CPU one process spends on one wake-up with a receive and a send: both sides' CPU over
    /// the measured rounds divided by twice the rounds (each round wakes each side once).
    pub cpu_us_per_wakeup: f64,
}

/// CPU per round trip of the two sides of the ping-pong, us.
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct CpuPerRoundTrip {
    pub pinger: f64,
    pub peer: f64,
}

/// The ping's `echo` that marks the first measured round: the peer starts its CPU clock there.
const MEASURE_MARK: u64 = 1;

/// The peer's side: answers every ping with a pong carrying the ping's receive time.
pub fn run_floor_peer(iox_config: &Path, payload: &str, cpu: Option<usize>, parent: u32) -> Result<(), IpcError> {
    let role = "floor-peer";
    if let Some(c) = cpu {
        set_affinity(0, &[c]).map_err(|e| IpcError::Input(format!("{role}: pinning to CPU {c}: {e}")))?;
    }
    crate::deploy::lifecycle::install_stop_handler();
    let cfg = super::config::load_launch_config(role, iox_config)?;
    match payload {
        "estimate" => peer::<Estimate>(&cfg, parent),
        "link" => peer::<LinkSample>(&cfg, parent),
        "beacon" => peer::<FloorBeacon>(&cfg, parent),
        p => Err(IpcError::Input(format!("{role}: --payload {p}: expected estimate, link or beacon"))),
    }
}

fn node(cfg: &Config, name: &str, role: &str) -> Result<Node<ipc::Service>, IpcError> {
    let nn = NodeName::new(name).ctx(role, "naming the node")?;
    NodeBuilder::new()
        .name(&nn)
        .config(cfg)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .ctx(role, "creating the node")
}

const FLOOR_TIMEOUT: Duration = Duration::from_secs(10);

fn peer<T: FloorMsg>(cfg: &Config, parent: u32) -> Result<(), IpcError> {
    let role = "floor-peer";
    let node = node(cfg, "floor-peer", role)?;
    let pings = Inbox::<T>::open(&node, role, &floor_spec::<T>("ping"))?;
    let pongs = Outbox::<T>::open(&node, role, &floor_spec::<T>("pong"), FLOOR_TIMEOUT)?;
    let ws = waitset(role)?;
    let _g = ws.attach_notification(&pings).ctx(role, "attaching the ping inbox")?;
    let mut waiter = Waiter::new(role, FLOOR_TIMEOUT).with_parent(Some(parent));
    let mut cpu_start = process_cpu_ns();
    loop {
        let (m, t_recv) = next(&pings, &ws, &mut waiter, "a ping")?;
        if m.echo() == MEASURE_MARK {
            cpu_start = process_cpu_ns();
        }
        if m.round() == u64::MAX {
            // the last pong carries this process's CPU over the measured rounds, ns
            return send(&pongs, T::make(u64::MAX, process_cpu_ns() - cpu_start, mono_ns()));
        }
        send(&pongs, T::make(m.round(), t_recv, mono_ns()))?;
    }
}

/// Measures the one-way latency of `rounds` ping-pongs (after `rounds / 10` of warm-up) between
/// this thread pinned to `cpus[0]` and a peer process pinned to `cpus[1]`.
pub fn ipc_floor(payload: &str, cpus: [usize; 2], rounds: u64) -> Result<IpcFloor, IpcError> {
    use crate::deploy::cleanup::{check_root_safety, cleanup_prefix, SHM_DIR};
    use crate::deploy::config::{base_config, base_root, launch_config};
    let base = base_config(None)?;
    check_root_safety(&base_root(&base))?;
    let prefix = format!("dtb{}x{:06x}_", std::process::id(), (mono_ns() / 1000) & 0xff_ffff);
    let cfg = launch_config(&base, &prefix)?;
    let dir = tempfile::Builder::new()
        .prefix("delaytrack-floor-")
        .tempdir()
        .map_err(|e| IpcError::io(Path::new("/tmp"), e))?;
    let cfg_path: PathBuf = dir.path().join("iceoryx2.toml");
    let text = toml::to_string(&cfg).map_err(|e| IpcError::Input(format!("iceoryx2 config: {e}")))?;
    std::fs::write(&cfg_path, text).map_err(|e| IpcError::io(&cfg_path, e))?;
    let r = match payload {
        "estimate" => ping::<Estimate>(&cfg, &cfg_path, payload, cpus, rounds),
        "link" => ping::<LinkSample>(&cfg, &cfg_path, payload, cpus, rounds),
        "beacon" => ping::<FloorBeacon>(&cfg, &cfg_path, payload, cpus, rounds),
        p => Err(IpcError::Input(format!("ipc-floor: payload {p}: expected estimate, link or beacon"))),
    };
    let c = cleanup_prefix(&cfg, &prefix);
    let left: Vec<String> = std::fs::read_dir(SHM_DIR)
        .map(|rd| {
            rd.flatten()
                .map(|e| e.file_name().to_string_lossy().to_string())
                .filter(|n| n.starts_with(&prefix))
                .collect()
        })
        .unwrap_or_default();
    if !left.is_empty() || !c.left.is_empty() {
        return Err(IpcError::Child(format!(
            "ipc-floor: files of prefix {prefix} left in {SHM_DIR}: {left:?} {:?}",
            c.left
        )));
    }
    r
}

fn ping<T: FloorMsg>(
    cfg: &Config,
    cfg_path: &Path,
    payload: &str,
    cpus: [usize; 2],
    rounds: u64,
) -> Result<IpcFloor, IpcError> {
    let role = "ipc-floor";
    let before = allowed_cpus();
    set_affinity(0, &[cpus[0]]).map_err(|e| IpcError::Input(format!("{role}: pinning to CPU {}: {e}", cpus[0])))?;
    let node = node(cfg, "floor", role)?;
    let pongs = Inbox::<T>::open(&node, role, &floor_spec::<T>("pong"))?;
    let pings = Outbox::<T>::open(&node, role, &floor_spec::<T>("ping"), FLOOR_TIMEOUT)?;
    let ws = waitset(role)?;
    let _g = ws.attach_notification(&pongs).ctx(role, "attaching the pong inbox")?;
    let cpu = cpus[1].to_string();
    let cfg_arg = cfg_path.display().to_string();
    let mut child = spawn_peer(&["floor-peer", "--iox-config", &cfg_arg, "--payload", payload, "--cpu", &cpu])?;
    let pid = child.id();
    let result = (|| {
        // the peer's ports exist before the first ping (a notification before a listener wakes nobody)
        let (ps, ev) = crate::deploy::services::open::<T, ()>(&node, role, &floor_spec::<T>("ping"))?;
        let (ps2, ev2) = crate::deploy::services::open::<T, ()>(&node, role, &floor_spec::<T>("pong"))?;
        let t = Instant::now();
        while !(ps.dynamic_config().number_of_subscribers() >= 1
            && ev.dynamic_config().number_of_listeners() >= 1
            && ps2.dynamic_config().number_of_publishers() >= 1
            && ev2.dynamic_config().number_of_notifiers() >= 1)
        {
            if t.elapsed() > FLOOR_TIMEOUT {
                return Err(IpcError::Timeout {
                    role: role.into(),
                    secs: FLOOR_TIMEOUT.as_secs_f64(),
                    what: "the floor peer's ports".into(),
                });
            }
            if let Ok(Some(s)) = child.try_wait() {
                return Err(IpcError::Child(format!("{role}: the floor peer (pid {pid}) ended early: {s}")));
            }
            std::thread::sleep(Duration::from_millis(1));
        }
        let mut waiter = Waiter::new(role, FLOOR_TIMEOUT);
        let warm = rounds / 10;
        let (mut one, mut rt) = (Vec::with_capacity(2 * rounds as usize), Vec::with_capacity(rounds as usize));
        let mut cpu_start = thread_cpu_ns();
        for r in 0..warm + rounds {
            if r == warm {
                cpu_start = thread_cpu_ns();
            }
            let t_send = mono_ns();
            send(&pings, T::make(r, if r == warm { MEASURE_MARK } else { 0 }, t_send))?;
            let (m, t_recv) = next(&pongs, &ws, &mut waiter, "a pong")?;
            if m.round() != r {
                return Err(IpcError::Protocol {
                    role: role.into(),
                    msg: format!("pong of round {} for ping {r}", m.round()),
                });
            }
            if r >= warm {
                one.push(m.echo().saturating_sub(t_send));
                one.push(t_recv.saturating_sub(m.sent()));
                rt.push(t_recv - t_send);
            }
        }
        let pinger_ns = thread_cpu_ns() - cpu_start;
        send(&pings, T::make(u64::MAX, 0, mono_ns()))?;
        let (last, _) = next(&pongs, &ws, &mut waiter, "the peer's CPU figure")?;
        if last.round() != u64::MAX {
            return Err(IpcError::Protocol {
                role: role.into(),
                msg: format!("pong of round {} for the stop ping", last.round()),
            });
        }
        let per_rt = |ns: u64| ns as f64 / 1e3 / rounds.max(1) as f64;
        let cpu = CpuPerRoundTrip { pinger: per_rt(pinger_ns), peer: per_rt(last.echo()) };
        Ok(IpcFloor {
            payload: payload.to_string(),
            payload_bytes: std::mem::size_of::<T>(),
            placement: if cpus[0] == cpus[1] { "same-core" } else { "cross-core" }.into(),
            cpus,
            rounds,
            one_way: LatencyUs::of(one),
            round_trip: LatencyUs::of(rt),
            cpu_us_per_round_trip: cpu,
            cpu_us_per_wakeup: (cpu.pinger + cpu.peer) / 2.0,
        })
    })();
    // reap the peer by pid: it exits on the stop ping; if not, within a few seconds, kill it
    let status = reap_within(&mut child, Duration::from_secs(3));
    let _ = set_affinity(0, &before);
    drop(node);
    let r = result?;
    match status {
        Some(s) if s.success() => Ok(r),
        s => Err(IpcError::Child(format!("{role}: the floor peer (pid {pid}) ended with {s:?}"))),
    }
}

/// Starts `delaytrack role <args> --parent <this pid>` (a floor's second process), its standard
/// input and output closed.
pub fn spawn_peer(args: &[&str]) -> Result<std::process::Child, IpcError> {
    let exe = std::env::current_exe().map_err(|e| IpcError::io(Path::new("the current executable"), e))?;
    Command::new(&exe)
        .arg("role")
        .args(args)
        .args(["--parent", &std::process::id().to_string()])
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .env("NO_COLOR", "1")
        .spawn()
        .map_err(|e| IpcError::io(&exe, e))
}

/// Waits up to `limit` for `child` to exit; then kills it (SIGKILL, by its pid) and reaps it.
/// Returns its status if it exited by itself.
pub fn reap_within(child: &mut std::process::Child, limit: Duration) -> Option<std::process::ExitStatus> {
    let t = Instant::now();
    loop {
        match child.try_wait() {
            Ok(Some(s)) => return Some(s),
            Ok(None) if t.elapsed() < limit => std::thread::sleep(Duration::from_millis(2)),
            _ => {
                // SAFETY: kill(2) on our own unreaped child.
                unsafe { libc::kill(child.id() as i32, libc::SIGKILL) };
                let _ = child.wait();
                return None;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Nearest-rank percentiles of 1..=100 us: p50 = 50, p99 = 99, max = 100, whatever the order.
    #[test]
    fn percentiles_are_nearest_rank_order_statistics() {
        let mut v: Vec<u64> = (1..=100).map(|i| i * 1000).collect();
        v.reverse();
        let l = LatencyUs::of(v);
        assert_eq!((l.count, l.p50_us, l.p99_us, l.max_us), (100, 50.0, 99.0, 100.0));
        assert_eq!(LatencyUs::of(vec![]).count, 0);
    }
}
