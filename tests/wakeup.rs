//! Lost wake-ups in the deployment's waiting pattern, two processes, iceoryx2 0.10.
//!
//! Proves: with the deployment's exact pattern (a publish-subscribe service and an event
//! service of the same name; the sender does `send_copy` then `notify`; the receiver drains its
//! listener with `try_wait`, receives every sample, answers, then waits on a WaitSet with the
//! listener attached), a ping-pong of [`ROUNDS`] round trips between two processes loses no
//! wake-up: no wait runs out while a sample whose notification had been sent is waiting.
//!
//! Waits are long ([`WAIT`], no slices), so a wait that runs out while the peer is alive is
//! itself the symptom. After each timeout the test polls the listener's fd (readable: the
//! notification arrived after the timeout, nothing was lost), drains, and receives; a sample
//! found then, sent at least 1 ms before the wait ran out, with the fd still unreadable, is a
//! lost wake-up (a sender stalled for the whole 2 s between `send_copy` and `notify` would be
//! the only other explanation).
//!
//! The peer is this test binary re-executed (`std::env::current_exe()`, selected by the
//! environment variable `DELAYTRACK_WAKEUP_PEER`). Both processes use a private iceoryx2 config
//! (prefix `dtw<pid>x<nonce>_`, root path in a temporary directory), so the test cannot collide
//! with a deployment or another run. The child is killed and reaped by pid even when the test
//! fails, and every /dev/shm file of the prefix is removed afterwards (checked).
//!
//! Run: `cargo test --release --test wakeup` (about a second alone; `DELAYTRACK_WAKEUP_ROUNDS=N`
//! changes the number of round trips).
#![allow(non_snake_case)]

use std::process::{Child, Command};
use std::time::Duration;

use iceoryx2::port::listener::Listener;
use iceoryx2::prelude::*;

/// Round trips of the ping-pong (override: `DELAYTRACK_WAKEUP_ROUNDS`).
const ROUNDS: u64 = 20_000;
/// One wait on the WaitSet: long, so that a timeout is itself the symptom.
const WAIT: Duration = Duration::from_secs(2);
/// Consecutive idle waits after which a side gives up (the peer is gone or stuck).
const MAX_IDLE_WAITS: u32 = 5;
/// Sent this long before a wait ran out, a sample's notification should have woken the wait.
const MARGIN_NS: u64 = 1_000_000;
const PEER_ENV: &str = "DELAYTRACK_WAKEUP_PEER";
const ROOT_ENV: &str = "DELAYTRACK_WAKEUP_ROOT";
const TEST_NAME: &str = "ping_pong_between_two_processes_loses_no_wake_up";
const STOP: u64 = u64::MAX;
/// The peer's first message: its ports exist.
const HELLO: u64 = u64::MAX - 1;

/// 80 bytes, like the deployment's payload headers plus some.
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[type_name("delaytrack::test::WakeupPing")]
#[repr(C)]
struct Ping {
    seq: u64,
    send_time_ns: u64,
    pad: [u64; 8],
}

fn mono_ns() -> u64 {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: clock_gettime only writes the timespec we pass.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

fn config(prefix: &str, root: &str) -> Config {
    let mut c = Config::default();
    c.global.prefix = FileName::new(prefix.as_bytes()).expect("prefix is a valid file name");
    c.global.set_root_path(&Path::new(root.as_bytes()).expect("root is a valid path"));
    c
}

/// One side's ports: it sends on `<side>` and receives on the other side's service.
struct Side {
    _node: Node<ipc::Service>,
    publisher: iceoryx2::port::publisher::Publisher<ipc::Service, Ping, ()>,
    notifier: iceoryx2::port::notifier::Notifier<ipc::Service>,
    subscriber: iceoryx2::port::subscriber::Subscriber<ipc::Service, Ping, ()>,
    listener: Listener<ipc::Service>,
}

fn open_side(cfg: &Config, name: &str, send: &str, recv: &str) -> Side {
    let node = NodeBuilder::new()
        .name(&NodeName::new(name).unwrap())
        .config(cfg)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .expect("creating the node");
    let service = |s: &str| {
        let sn = ServiceName::new(s).unwrap();
        let ps = node
            .service_builder(&sn)
            .publish_subscribe::<Ping>()
            .max_publishers(1)
            .max_subscribers(1)
            .history_size(0)
            .subscriber_max_buffer_size(4)
            .enable_safe_overflow(false)
            .open_or_create()
            .expect("opening the publish-subscribe service");
        let ev = node
            .service_builder(&sn)
            .event()
            .max_notifiers(1)
            .max_listeners(1)
            .open_or_create()
            .expect("opening the event service");
        (ps, ev)
    };
    let (rps, rev) = service(recv);
    // the receiving ports first, so the peer's first notification finds the listener
    let subscriber = rps.subscriber_builder().buffer_size(4).create().expect("subscriber");
    let listener = rev.listener_builder().create().expect("listener");
    let (sps, sev) = service(send);
    let publisher = sps.publisher_builder().create().expect("publisher");
    let notifier = sev.notifier_builder().create().expect("notifier");
    Side { _node: node, publisher, notifier, subscriber, listener }
}

#[derive(Debug, Default)]
struct Count {
    waits: u64,
    timeouts: u64,
    /// Timeouts after which a sample was there: notification arrived late (fd readable) ...
    late_notification: u64,
    /// ... sample sent within MARGIN_NS of the timeout or after it ...
    late_sample: u64,
    /// ... or the notification of a sample sent well before the timeout never came.
    lost: Vec<String>,
}

/// The receive loop of both sides. `answer(seq)` is called for every sample and returns the
/// samples to send (the caller sends them with send_copy + notify). Returns when `done()`.
fn run(side: &Side, mut answer: impl FnMut(&Ping) -> Vec<u64>, mut done: impl FnMut() -> bool) -> Count {
    let ws = WaitSetBuilder::new()
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .expect("WaitSet");
    let _guard = ws.attach_notification(&side.listener).expect("attaching the listener");
    // SAFETY: the fd lives as long as the listener; only polled.
    let fd = unsafe { side.listener.file_descriptor().native_handle() };
    let mut c = Count::default();
    let mut timed_out: Option<(u64, u64, bool)> = None; // (wait began, wait ended, fd readable)
    let mut idle = 0;
    loop {
        side.listener.try_wait(|_| {}).expect("draining the listener");
        let mut first_sent = None;
        while let Some(s) = side.subscriber.receive().expect("receiving") {
            let p = *s;
            drop(s);
            first_sent = Some(first_sent.unwrap_or(p.send_time_ns).min(p.send_time_ns));
            for seq in answer(&p) {
                let t = mono_ns();
                side.publisher.send_copy(Ping { seq, send_time_ns: t, pad: [0; 8] }).expect("sending");
                side.notifier.notify().expect("notifying");
            }
        }
        if let (Some((t_begin, t_end, readable)), Some(t0)) = (timed_out.take(), first_sent) {
            if readable {
                c.late_notification += 1;
            } else if t0 + MARGIN_NS <= t_end {
                c.lost.push(format!(
                    "a sample sent {:.3} ms after a {:.0} ms wait began was found only after the wait ran out",
                    (t0 as f64 - t_begin as f64) / 1e6,
                    (t_end - t_begin) as f64 / 1e6
                ));
            } else {
                c.late_sample += 1;
            }
        }
        if first_sent.is_some() {
            idle = 0;
        }
        if done() {
            return c;
        }
        if idle >= MAX_IDLE_WAITS {
            panic!("{idle} waits of {WAIT:?} in a row without data: the peer is gone or stuck ({c:?})");
        }
        let mut fired = false;
        let t_begin = mono_ns();
        ws.wait_and_process_once_with_timeout(
            |_| {
                fired = true;
                CallbackProgression::Continue
            },
            WAIT,
        )
        .expect("waiting on the WaitSet");
        c.waits += 1;
        if !fired {
            let t_end = mono_ns();
            c.timeouts += 1;
            idle += 1;
            let mut p = libc::pollfd { fd, events: libc::POLLIN, revents: 0 };
            // SAFETY: one valid pollfd, zero timeout.
            let readable = unsafe { libc::poll(&mut p, 1, 0) } > 0 && p.revents & libc::POLLIN != 0;
            timed_out = Some((t_begin, t_end, readable));
        }
    }
}

/// Kills and reaps the peer by pid (if it still runs), then removes the prefix's /dev/shm files.
struct Cleanup {
    child: Option<Child>,
    prefix: String,
}

impl Cleanup {
    fn shm_files(&self) -> Vec<String> {
        std::fs::read_dir("/dev/shm")
            .map(|rd| {
                rd.flatten()
                    .map(|e| e.file_name().to_string_lossy().to_string())
                    .filter(|n| n.starts_with(&self.prefix))
                    .collect()
            })
            .unwrap_or_default()
    }

    fn remove_shm(&self) {
        for n in self.shm_files() {
            let _ = std::fs::remove_file(format!("/dev/shm/{n}"));
        }
    }
}

impl Drop for Cleanup {
    fn drop(&mut self) {
        if let Some(mut c) = self.child.take() {
            if matches!(c.try_wait(), Ok(None)) {
                // SAFETY: signals only our own child, by its pid.
                unsafe { libc::kill(c.id() as libc::pid_t, libc::SIGKILL) };
            }
            let _ = c.wait();
        }
        self.remove_shm();
    }
}

fn peer(prefix: &str, root: &str) {
    // the peer dies with the test process
    // SAFETY: plain prctl.
    unsafe { libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL) };
    let cfg = config(prefix, root);
    let side = open_side(&cfg, "peer", "wakeup/pong", "wakeup/ping");
    side.publisher.send_copy(Ping { seq: HELLO, send_time_ns: mono_ns(), pad: [0; 8] }).expect("hello");
    side.notifier.notify().expect("notifying the hello");
    let stop = std::cell::Cell::new(false);
    let c = run(
        &side,
        |p| {
            if p.seq == STOP {
                stop.set(true);
                vec![]
            } else {
                vec![p.seq]
            }
        },
        || stop.get(),
    );
    // the parent asserts; the peer reports what it saw on stderr
    eprintln!("peer: {c:?}");
    assert!(c.lost.is_empty(), "peer lost wake-ups: {:?}", c.lost);
}

#[test]
fn ping_pong_between_two_processes_loses_no_wake_up() {
    if let Ok(prefix) = std::env::var(PEER_ENV) {
        let root = std::env::var(ROOT_ENV).expect("the parent sets the root path");
        return peer(&prefix, &root);
    }
    let rounds: u64 = std::env::var("DELAYTRACK_WAKEUP_ROUNDS").ok().and_then(|v| v.parse().ok()).unwrap_or(ROUNDS);
    let tmp = tempfile::tempdir().expect("temporary directory");
    let prefix = format!("dtw{}x{:06x}_", std::process::id(), (mono_ns() / 1000) & 0xff_ffff);
    let root = format!("{}/{prefix}/", tmp.path().display());
    let cfg = config(&prefix, &root);
    // declared before the ports: dropped after them (kills the peer, then removes the files)
    let mut cleanup = Cleanup { child: None, prefix: prefix.clone() };
    let (count, status) = {
        let side = open_side(&cfg, "parent", "wakeup/ping", "wakeup/pong");
        let exe = std::env::current_exe().expect("the test binary");
        let child = Command::new(exe)
            .args([TEST_NAME, "--exact", "--include-ignored", "--nocapture", "--test-threads=1"])
            .env(PEER_ENV, &prefix)
            .env(ROOT_ENV, &root)
            .spawn()
            .expect("starting the peer");
        cleanup.child = Some(child);
        // the peer says hello once its ports exist; then ping 0, 1, ..., rounds - 1, STOP
        let next = std::cell::Cell::new(0u64);
        let finished = std::cell::Cell::new(false);
        let count = run(
            &side,
            |p| {
                if p.seq == HELLO {
                    return vec![0];
                }
                assert_eq!(p.seq, next.get(), "pong {} arrived, pong {} expected", p.seq, next.get());
                next.set(p.seq + 1);
                if next.get() == rounds {
                    finished.set(true);
                    vec![STOP]
                } else {
                    vec![next.get()]
                }
            },
            || finished.get(),
        );
        // the peer exits after STOP (bounded wait, then Cleanup kills it)
        let child = cleanup.child.as_mut().unwrap();
        let deadline = std::time::Instant::now() + Duration::from_secs(20);
        let status = loop {
            if let Some(st) = child.try_wait().expect("waiting for the peer") {
                break Some(st);
            }
            if std::time::Instant::now() > deadline {
                break None;
            }
            std::thread::sleep(Duration::from_millis(2));
        };
        (count, status)
    };
    let shm = {
        let c = &cleanup;
        c.remove_shm();
        c.shm_files()
    };
    drop(cleanup);
    eprintln!("parent: {rounds} round trips, {count:?}");
    assert!(count.lost.is_empty(), "lost wake-ups in the parent: {:?}", count.lost);
    let status = status.expect("the peer did not exit within 20 s after STOP");
    assert!(status.success(), "the peer failed ({status}): it lost a wake-up or a sample, see its stderr");
    assert!(shm.is_empty(), "files of prefix {prefix} left in /dev/shm: {shm:?}");
}
