//! The floor of the cross-domain hop (`bench --deployment --hosts K`): a Zenoh ping-pong
//! between this process and a second process of the same program (`delaytrack role
//! zenoh-floor-peer`, hidden) over TCP on 127.0.0.1, with the bridges' session settings
//! ([`super::bridge::open_session`]), express publishers with blocking congestion control and a
//! payload of the size of a crossing estimate. Each message carries its round, the peer's receive
//! time and its send time (`CLOCK_MONOTONIC`, one clock on one machine), so both legs give a
//! one-way latency. The peer answers from its main thread, as a bridge republishes: the Zenoh
//! callback hands the ping over a channel.

use std::sync::mpsc;
use std::time::{Duration, Instant};

use serde::Serialize;
use zenoh::qos::CongestionControl;
use zenoh::Wait;

use super::domain::DeploymentFile;
use super::floor::LatencyUs;
use super::lifecycle::mono_ns;
use super::IpcError;

/// How long the floor waits for the peer and for each pong.
const FLOOR_TIMEOUT: Duration = Duration::from_secs(10);
/// The round of the stop message.
const STOP: u64 = u64::MAX;
/// The round of the messages that wait for the peer to be there.
const HELLO: u64 = u64::MAX - 1;

/// One-way and round-trip latency of the Zenoh ping-pong.
#[derive(Debug, Clone, Serialize)]
pub struct ZenohFloor {
    pub payload_bytes: usize,
    /// The endpoint this process listened on (the peer connected to it).
    pub endpoint: String,
    pub rounds: u64,
    pub one_way: LatencyUs,
    pub round_trip: LatencyUs,
}

/// `round, echo, sent` in the first 24 bytes of a `bytes`-byte message.
fn message(bytes: usize, round: u64, echo: u64, sent: u64) -> Vec<u8> {
    let mut m = vec![0u8; bytes.max(24)];
    for (i, v) in [round, echo, sent].into_iter().enumerate() {
        m[8 * i..8 * i + 8].copy_from_slice(&v.to_le_bytes());
    }
    m
}

fn fields(m: &[u8]) -> Option<[u64; 3]> {
    let f = |i: usize| Some(u64::from_le_bytes(m.get(8 * i..8 * i + 8)?.try_into().ok()?));
    Some([f(0)?, f(1)?, f(2)?])
}

/// The floor's two domains: `h0` (this process) listening on `ports[0]`, `h1` (the peer) on
/// `ports[1]`, connecting to `h0`.
fn floor_file(run: &str, ports: [u16; 2]) -> DeploymentFile {
    DeploymentFile::local(run, &[0, 1], &ports)
}

/// A Zenoh session of the floor's domain `host`, a subscriber on `listen_key` whose messages
/// arrive on the returned channel with their receive time, and a publisher on `send_key`.
type Ends =
    (zenoh::Session, zenoh::pubsub::Subscriber<()>, zenoh::pubsub::Publisher<'static>, mpsc::Receiver<(u64, Vec<u8>)>);

fn ends(role: &str, file: &DeploymentFile, host: &str, listen_key: String, send_key: String) -> Result<Ends, IpcError> {
    let dom = file.domain(host)?;
    let session = super::bridge::open_session(role, &dom, FLOOR_TIMEOUT)?;
    let zerr = |what: &str| {
        let (role, what) = (role.to_string(), what.to_string());
        move |e: zenoh::Error| IpcError::Protocol { role, msg: format!("Zenoh failed while {what}: {e}") }
    };
    let (tx, rx) = mpsc::channel();
    let sub = session
        .declare_subscriber(listen_key)
        .callback(move |s| {
            let _ = tx.send((mono_ns(), s.payload().to_bytes().into_owned()));
        })
        .wait()
        .map_err(zerr("subscribing"))?;
    let publisher = session
        .declare_publisher(send_key)
        .congestion_control(CongestionControl::Block)
        .express(true)
        .wait()
        .map_err(zerr("declaring the publisher"))?;
    Ok((session, sub, publisher, rx))
}

fn put(role: &str, p: &zenoh::pubsub::Publisher<'static>, m: Vec<u8>) -> Result<(), IpcError> {
    p.put(m).wait().map_err(|e| IpcError::Protocol { role: role.into(), msg: format!("Zenoh put: {e}") })
}

/// The peer's side: answers every ping with a pong carrying the ping's receive time; ends on
/// the stop message, or when `parent` is gone.
pub fn run_zenoh_floor_peer(run: &str, ports: [u16; 2], bytes: usize, parent: u32) -> Result<(), IpcError> {
    let role = "zenoh-floor-peer";
    let base = format!("delaytrack/{run}/floor");
    let (session, _sub, pongs, pings) =
        ends(role, &floor_file(run, ports), "h1", format!("{base}/ping"), format!("{base}/pong"))?;
    loop {
        match pings.recv_timeout(Duration::from_millis(200)) {
            Ok((t_recv, m)) => {
                let [round, _, _] = fields(&m).ok_or_else(|| IpcError::Protocol {
                    role: role.into(),
                    msg: format!("a ping of {} bytes", m.len()),
                })?;
                if round == STOP {
                    break;
                }
                put(role, &pongs, message(bytes, round, t_recv, mono_ns()))?;
            }
            Err(mpsc::RecvTimeoutError::Timeout) if super::lifecycle::alive(parent) => {}
            Err(_) => break,
        }
    }
    let _ = session.close().wait();
    Ok(())
}

/// Measures `rounds` ping-pongs (after `rounds / 10` of warm-up) of `bytes`-byte messages.
pub fn zenoh_floor(bytes: usize, rounds: u64) -> Result<ZenohFloor, IpcError> {
    let role = "zenoh-floor";
    let ports = super::multihost::free_ports(2)?;
    let ports = [ports[0], ports[1]];
    let run = format!("f{}x{:06x}", std::process::id(), (mono_ns() / 1000) & 0xff_ffff);
    let base = format!("delaytrack/{run}/floor");
    let (session, _sub, pings, pongs) =
        ends(role, &floor_file(&run, ports), "h0", format!("{base}/pong"), format!("{base}/ping"))?;
    let (port_list, size) = (format!("{},{}", ports[0], ports[1]), bytes.to_string());
    let mut child =
        super::floor::spawn_peer(&["zenoh-floor-peer", "--run", &run, "--ports", &port_list, "--bytes", &size])?;
    let pid = child.id();
    let timeout =
        |what: &str| IpcError::Timeout { role: role.into(), secs: FLOOR_TIMEOUT.as_secs_f64(), what: what.into() };
    let result = (|| {
        // the peer is there once it answers a hello
        let t = Instant::now();
        loop {
            put(role, &pings, message(bytes, HELLO, 0, mono_ns()))?;
            if pongs.recv_timeout(Duration::from_millis(50)).is_ok() {
                break;
            }
            if t.elapsed() > FLOOR_TIMEOUT {
                return Err(timeout("the Zenoh floor peer"));
            }
            if let Ok(Some(s)) = child.try_wait() {
                return Err(IpcError::Child(format!("{role}: the peer (pid {pid}) ended early: {s}")));
            }
        }
        let warm = rounds / 10;
        let (mut one, mut rt) = (Vec::with_capacity(2 * rounds as usize), Vec::with_capacity(rounds as usize));
        for r in 0..warm + rounds {
            let t_send = mono_ns();
            put(role, &pings, message(bytes, r, 0, t_send))?;
            let (t_recv, [round, echo, sent]) = loop {
                let (t, m) = pongs.recv_timeout(FLOOR_TIMEOUT).map_err(|_| timeout("a pong"))?;
                match fields(&m) {
                    Some([HELLO, _, _]) => continue,
                    Some(f) => break (t, f),
                    None => {
                        let msg = format!("a pong of {} bytes", m.len());
                        return Err(IpcError::Protocol { role: role.into(), msg });
                    }
                }
            };
            if round != r {
                return Err(IpcError::Protocol {
                    role: role.into(),
                    msg: format!("pong of round {round} for ping {r}"),
                });
            }
            if r >= warm {
                one.push(echo.saturating_sub(t_send));
                one.push(t_recv.saturating_sub(sent));
                rt.push(t_recv - t_send);
            }
        }
        put(role, &pings, message(bytes, STOP, 0, mono_ns()))?;
        Ok(ZenohFloor {
            payload_bytes: bytes,
            endpoint: format!("tcp/127.0.0.1:{}", ports[0]),
            rounds,
            one_way: LatencyUs::of(one),
            round_trip: LatencyUs::of(rt),
        })
    })();
    // reap the peer by pid: it ends on the stop message or when this process is gone
    let status = super::floor::reap_within(&mut child, Duration::from_secs(3));
    let _ = session.close().wait();
    let r = result?;
    match status {
        Some(s) if s.success() => Ok(r),
        s => Err(IpcError::Child(format!("{role}: the peer (pid {pid}) ended with {s:?}"))),
    }
}
