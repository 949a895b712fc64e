//! How a deployment process waits and when it stops.
//!
//! - Only SIGINT, SIGTERM and SIGHUP mean "stop" ([`install_stop_handler`], [`stop_signal`]).
//!   Every other interruption of a wait (SIGSTOP/SIGCONT, Ctrl-Z and `fg`, a debugger or
//!   `strace` attaching, SIGUSR1, SIGWINCH, ...) is retried. A wait that was interrupted, or a
//!   gap between two waits longer than [`STALL`], restarts the idle clock: the process was
//!   stopped, not its peers.
//! - A role process also stops when its launcher is gone ([`Waiter::with_parent`]; the launcher
//!   sets `PR_SET_PDEATHSIG` too, this is the second line).
//! - [`Waiter`] cuts every wait into slices of [`POLL_SLICE`]: a safety net that re-checks the
//!   inboxes even without a notification. A wake-up that the net caught (a sample whose
//!   notification never made the fd readable) is counted ([`Waiter::recovered`]) and logged;
//!   [`super::services::settle`] is what keeps that count at zero.

use std::sync::atomic::{AtomicI32, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use iceoryx2::prelude::*;
use iceoryx2::waitset::WaitSetRunResult;
use iceoryx2_bb_posix::file_descriptor::{FileDescriptor, FileDescriptorBased};
use iceoryx2_bb_posix::file_descriptor_set::SynchronousMultiplexing;
use iceoryx2_bb_posix::signal::{FetchableSignal, SignalHandler};

use super::{Ctx, IpcError};

/// The stop signal received, 0 for none.
static STOP: AtomicI32 = AtomicI32::new(0);

/// When the first stop signal came ([`mono_ns`]), 0 for none.
static STOP_AT_NS: AtomicU64 = AtomicU64::new(0);

fn on_stop_signal(s: FetchableSignal) {
    // the first signal's time (clock_gettime is async-signal-safe)
    let _ = STOP_AT_NS.compare_exchange(0, mono_ns(), Ordering::SeqCst, Ordering::SeqCst);
    STOP.store(s as i32, Ordering::SeqCst);
    crate::run::progress::request_stop();
}

/// Seconds since the first stop signal came, if one came: how long the process took to end
/// what it was doing (a launch stopped by a signal reports it in `launch.json`).
pub fn since_stop_signal_s() -> Option<f64> {
    match STOP_AT_NS.load(Ordering::SeqCst) {
        0 => None,
        t => Some(mono_ns().saturating_sub(t) as f64 / 1e9),
    }
}

/// Registers SIGINT, SIGTERM and SIGHUP as stop requests for the whole process (idempotent).
/// It goes through iceoryx2's signal handler, which also catches the other non-fatal signals
/// (so SIGUSR1 and the like interrupt a wait but do not end the process); SIGTSTP keeps its
/// default action, so Ctrl-Z suspends a run and `fg` resumes it.
pub fn install_stop_handler() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        let signals = vec![FetchableSignal::Interrupt, FetchableSignal::Terminate, FetchableSignal::Hangup];
        match SignalHandler::register_multiple_signals(&signals, &on_stop_signal) {
            // the handler stays for the life of the process
            Ok(guard) => std::mem::forget(guard),
            Err(e) => tracing::warn!("could not register the SIGINT/SIGTERM/SIGHUP handler: {e:?}"),
        }
        // iceoryx2's handler also catches SIGTSTP, which would make Ctrl-Z do nothing: give it
        // back its default action (suspend the process; `fg` continues it). SIGTTIN/SIGTTOU stay
        // caught: no role reads or writes a terminal, so they can only be stray.
        // SAFETY: restoring the default disposition of a signal.
        unsafe { libc::signal(libc::SIGTSTP, libc::SIG_DFL) };
    });
}

/// The stop signal received so far (SIGINT, SIGTERM or SIGHUP), if any.
pub fn stop_signal() -> Option<i32> {
    match STOP.load(Ordering::SeqCst) {
        0 => None,
        s => Some(s),
    }
}

/// The conventional name of a signal.
pub fn signal_name(s: i32) -> String {
    let n = match s {
        libc::SIGHUP => "SIGHUP",
        libc::SIGINT => "SIGINT",
        libc::SIGQUIT => "SIGQUIT",
        libc::SIGILL => "SIGILL",
        libc::SIGTRAP => "SIGTRAP",
        libc::SIGABRT => "SIGABRT",
        libc::SIGBUS => "SIGBUS",
        libc::SIGFPE => "SIGFPE",
        libc::SIGKILL => "SIGKILL",
        libc::SIGUSR1 => "SIGUSR1",
        libc::SIGSEGV => "SIGSEGV",
        libc::SIGUSR2 => "SIGUSR2",
        libc::SIGPIPE => "SIGPIPE",
        libc::SIGALRM => "SIGALRM",
        libc::SIGTERM => "SIGTERM",
        libc::SIGXCPU => "SIGXCPU",
        libc::SIGXFSZ => "SIGXFSZ",
        libc::SIGSYS => "SIGSYS",
        _ => return format!("signal {s}"),
    };
    n.to_string()
}

/// Whether process `pid` runs (a zombie, dead but not yet reaped, does not).
pub fn alive(pid: u32) -> bool {
    // SAFETY: signal 0 only checks whether the process exists.
    let r = unsafe { libc::kill(pid as libc::pid_t, 0) };
    let exists = r == 0 || std::io::Error::last_os_error().raw_os_error() != Some(libc::ESRCH);
    exists && proc_state(pid).is_none_or(|s| s != 'Z' && s != 'X')
}

/// The scheduler state of a process from /proc (`R`, `S`, `T` stopped, `t` traced, `Z`, ...).
pub fn proc_state(pid: u32) -> Option<char> {
    let s = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    s[s.rfind(')')? + 1..].trim_start().chars().next()
}

/// The start time of process `pid`, in clock ticks since boot (field 22 of `/proc/<pid>/stat`).
/// With the pid and the boot id it names one process for the life of the system: a pid that
/// the kernel hands out again later belongs to a process with another start time.
pub fn start_time(pid: u32) -> Option<u64> {
    let s = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    // the fields after the command name (which may hold spaces and parentheses): state is field 3
    s[s.rfind(')')? + 1..].split_whitespace().nth(19)?.parse().ok()
}

/// This boot of the machine (`/proc/sys/kernel/random/boot_id`), so that a process recorded
/// before a reboot is never taken for one that runs now.
pub fn boot_id() -> Option<String> {
    std::fs::read_to_string("/proc/sys/kernel/random/boot_id").ok().map(|s| s.trim().to_string())
}

/// Whether the process recorded as (`pid`, `start`, `boot`) still runs: the same pid, started at
/// the same tick of the same boot, and not a zombie.
pub fn recorded_alive(pid: u32, start: Option<u64>, boot: Option<&str>) -> bool {
    if !alive(pid) {
        return false;
    }
    let same_boot = boot.is_none_or(|b| boot_id().is_none_or(|now| now == b));
    let same_start = start.is_none_or(|t| start_time(pid) == Some(t));
    same_boot && same_start
}

/// Longest single sleep of a [`Waiter`]: after it the role re-checks its inboxes, its launcher
/// and the stop flag even without a notification.
pub const POLL_SLICE: Duration = Duration::from_millis(50);

/// A gap this long between two waits means the process itself was stopped (SIGSTOP, Ctrl-Z, a
/// debugger): the idle clock restarts.
pub const STALL: Duration = Duration::from_secs(1);

/// Outcome of [`Waiter::wait`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Woke {
    /// A notification or the timer fired: drain and receive.
    Events,
    /// A slice ran out: look at the inboxes anyway (the safety net).
    Slice,
}

/// Event-driven waiting on a WaitSet with an overall idle timeout, in slices of [`POLL_SLICE`].
#[derive(Debug)]
pub struct Waiter {
    role: String,
    timeout: Duration,
    idle_since: Instant,
    last_return: Instant,
    parent: Option<u32>,
    /// The last wait ended on a slice, at this `CLOCK_MONOTONIC` time.
    slice_end_ns: Option<u64>,
    /// Data found after a slice ran out while its listener had no notification pending.
    pub recovered: u64,
    /// Waits interrupted by a signal other than a stop request (retried).
    pub interrupted: u64,
    /// Added to the timeout of every wait ([`Waiter::with_grace`]).
    grace: Duration,
}

impl Waiter {
    pub fn new(role: &str, timeout: Duration) -> Self {
        let now = Instant::now();
        Waiter {
            role: role.to_string(),
            timeout,
            idle_since: now,
            last_return: now,
            parent: None,
            slice_end_ns: None,
            recovered: 0,
            interrupted: 0,
            grace: Duration::ZERO,
        }
    }

    /// Every wait may take `grace` longer than the timeout: with an external sensor-node the
    /// supervisor's timeouts name it (not taking its slot, or frozen or silent later), so the
    /// other roles must not time out first waiting for a beacon or an estimate it holds up.
    pub fn with_grace(mut self, grace: Duration) -> Self {
        self.grace = grace;
        self
    }

    /// Also stop when process `pid` (the launcher) is gone.
    pub fn with_parent(mut self, pid: Option<u32>) -> Self {
        self.parent = pid;
        self
    }

    fn check_stop(&self) -> Result<(), IpcError> {
        if let Some(s) = stop_signal() {
            return Err(IpcError::Terminated { role: self.role.clone(), signal: signal_name(s) });
        }
        if let Some(p) = self.parent {
            // the launcher is our parent: once it is gone we are re-parented (a zombie launcher
            // still answers kill(pid, 0), so ask for the parent instead)
            // SAFETY: getppid cannot fail.
            if unsafe { libc::getppid() } as u32 != p {
                return Err(IpcError::LauncherGone { role: self.role.clone(), pid: p });
            }
        }
        Ok(())
    }

    /// Waits on `ws` at most one slice. `Err(Timeout)` after `timeout` without progress;
    /// `Err(Terminated)` on SIGINT/SIGTERM/SIGHUP; `Err(LauncherGone)` when the launcher died.
    pub fn wait(&mut self, ws: &WaitSet<ipc::Service>, what: impl FnOnce() -> String) -> Result<Woke, IpcError> {
        if self.last_return.elapsed() > STALL {
            // we were stopped between two waits: our peers did not stall, we did
            self.idle_since = Instant::now();
        }
        loop {
            self.check_stop()?;
            let left = (self.timeout + self.grace).saturating_sub(self.idle_since.elapsed());
            if left.is_zero() {
                return Err(IpcError::Timeout {
                    role: self.role.clone(),
                    secs: (self.timeout + self.grace).as_secs_f64(),
                    what: what(),
                });
            }
            let mut fired = false;
            let r = ws
                .wait_and_process_once_with_timeout(
                    |_| {
                        fired = true;
                        CallbackProgression::Continue
                    },
                    left.min(POLL_SLICE),
                )
                .ctx(&self.role, "waiting on the WaitSet")?;
            match r {
                WaitSetRunResult::Interrupt | WaitSetRunResult::TerminationRequest => {
                    // a stop request is seen by check_stop; anything else (SIGCONT after a stop,
                    // a debugger, SIGUSR1, ...) is retried, and the idle clock restarts
                    self.interrupted += 1;
                    self.idle_since = Instant::now();
                    continue;
                }
                _ => {}
            }
            self.last_return = Instant::now();
            self.slice_end_ns = (!fired).then(mono_ns);
            return Ok(if fired { Woke::Events } else { Woke::Slice });
        }
    }

    /// The role received a sample sent at `send_time_ns`; `noticed`: its inbox had a
    /// notification pending when drained. Counted as a recovered (lost) wake-up: the wait ran
    /// out a whole slice, the fd never became readable, yet the drain after it found a
    /// notification for a sample sent more than 1 ms before the slice ended. (No notification
    /// at all means the sender had not yet notified; a notification sent after the slice ended
    /// is merely late. Neither is a loss.)
    pub fn progressed(&mut self, noticed: bool, send_time_ns: u64) {
        if let Some(end) = self.slice_end_ns.take() {
            if noticed && send_time_ns + 1_000_000 < end {
                self.recovered += 1;
                tracing::warn!(
                    "{}: a sample sent {:.1} ms before a {POLL_SLICE:?} wait ran out woke nothing (lost wake-up #{}, caught by the slice)",
                    self.role,
                    (end - send_time_ns) as f64 / 1e6,
                    self.recovered
                );
            }
        }
        self.idle_since = Instant::now();
    }
}

/// Creates a WaitSet that leaves signals to [`install_stop_handler`].
pub fn waitset(role: &str) -> Result<WaitSet<ipc::Service>, IpcError> {
    WaitSetBuilder::new()
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .ctx(role, "creating the WaitSet")
}

/// A one-shot `CLOCK_MONOTONIC` timerfd that a WaitSet can wait on next to the inboxes, with
/// nanosecond precision (WaitSet timeouts are whole milliseconds).
#[derive(Debug)]
pub struct Timer {
    fd: FileDescriptor,
}

impl Timer {
    pub fn new(role: &str) -> Result<Self, IpcError> {
        // SAFETY: plain syscall; the fd is owned by the FileDescriptor below.
        let raw = unsafe { libc::timerfd_create(libc::CLOCK_MONOTONIC, libc::TFD_NONBLOCK | libc::TFD_CLOEXEC) };
        let fd = FileDescriptor::new(raw).ok_or_else(|| {
            let e = std::io::Error::last_os_error();
            IpcError::Iceoryx {
                role: role.into(),
                what: "creating a timerfd".into(),
                msg: e.to_string(),
                source: Box::new(e),
            }
        })?;
        Ok(Timer { fd })
    }

    fn raw(&self) -> i32 {
        // SAFETY: the fd stays open as long as self.
        unsafe { self.fd.native_handle() }
    }

    fn set(&self, flags: i32, t_ns: u64) {
        let spec = libc::itimerspec {
            it_interval: libc::timespec { tv_sec: 0, tv_nsec: 0 },
            it_value: libc::timespec {
                tv_sec: (t_ns / 1_000_000_000) as libc::time_t,
                tv_nsec: (t_ns % 1_000_000_000) as libc::c_long,
            },
        };
        // SAFETY: valid fd and itimerspec.
        unsafe { libc::timerfd_settime(self.raw(), flags, &spec, std::ptr::null_mut()) };
    }

    /// Fires once at `CLOCK_MONOTONIC` time `t_ns` (at once if it has passed).
    pub fn arm_at(&self, t_ns: u64) {
        self.clear();
        self.set(libc::TFD_TIMER_ABSTIME, t_ns.max(1));
    }

    /// Disarms the timer and consumes an expiry.
    pub fn disarm(&self) {
        self.set(0, 0);
        self.clear();
    }

    /// Consumes a pending expiry (the fd is level-triggered).
    pub fn clear(&self) {
        let mut buf = [0u8; 8];
        // SAFETY: non-blocking read of 8 bytes into a local buffer.
        unsafe { libc::read(self.raw(), buf.as_mut_ptr().cast(), 8) };
    }
}

impl FileDescriptorBased for Timer {
    fn file_descriptor(&self) -> &FileDescriptor {
        &self.fd
    }
}

impl SynchronousMultiplexing for Timer {}

/// `CLOCK_MONOTONIC` in ns: system-wide on Linux, so comparable across processes.
pub fn mono_ns() -> u64 {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: clock_gettime only writes the timespec we pass.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// CPU time (user + system) of the calling thread, ns (`CLOCK_THREAD_CPUTIME_ID`).
pub fn thread_cpu_ns() -> u64 {
    cpu_clock_ns(libc::CLOCK_THREAD_CPUTIME_ID)
}

/// CPU time (user + system) of the whole process, every thread, ns (`CLOCK_PROCESS_CPUTIME_ID`).
pub fn process_cpu_ns() -> u64 {
    cpu_clock_ns(libc::CLOCK_PROCESS_CPUTIME_ID)
}

fn cpu_clock_ns(clock: libc::clockid_t) -> u64 {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: clock_gettime only writes the timespec we pass.
    unsafe { libc::clock_gettime(clock, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

#[cfg(test)]
mod tests {
    use super::{boot_id, recorded_alive, start_time};

    /// A process is recognised by pid, start time and boot: this one is alive as recorded, not
    /// with another start time or boot; a child that has been reaped is not alive.
    #[test]
    fn recorded_processes_are_told_apart_by_start_time() {
        let me = std::process::id();
        let t = start_time(me).expect("a start time of this process");
        let boot = boot_id();
        assert!(boot.is_some());
        assert!(recorded_alive(me, Some(t), boot.as_deref()));
        assert!(!recorded_alive(me, Some(t + 1), boot.as_deref()));
        assert!(!recorded_alive(me, Some(t), Some("another-boot")));
        let mut c = std::process::Command::new("true").spawn().unwrap();
        let pid = c.id();
        let tc = start_time(pid);
        c.wait().unwrap();
        assert!(tc.is_some_and(|tc| tc >= t), "a child starts after its parent");
        assert!(!recorded_alive(pid, tc, boot.as_deref()));
    }
}
