//! `bridge`: one per domain of a multi-host run (cargo feature `zenoh`); the only path between
//! domains. It carries over Zenoh every sample whose receiver is on another domain, and
//! republishes what arrives into its own domain's iceoryx2 services:
//!
//! | key expression | from | to |
//! |---|---|---|
//! | `delaytrack/<run>/beacon` | the supervisor's domain (local beacons) | every other domain's beacon service |
//! | `delaytrack/<run>/estimate/<d>` | domain `d` (its local estimates, batched) | every other domain (each keeps the senders it needs) |
//! | `delaytrack/<run>/report/<d>` | domain `d` (local reports) | the supervisor's domain |
//!
//! Liveliness tokens `delaytrack/<run>/alive/<d>` (declared at start), `ready/<d>` (every local
//! port of domain `d` is connected) and `bye/<d>` (domain `d` ends normally) tell the domains
//! about each other: the supervisor's bridge subscribes to the beacons (which lets the
//! supervisor start) only once every other domain is ready, and an `alive` token that goes
//! away without a `bye` (the session closed, or its 1 s lease ran out) ends the run with a
//! message naming the domain and its host.
//!
//! The payloads travel as their `#[repr(C)]` bytes (little-endian hosts), unchanged: the
//! receiving domain's link emulator still releases each estimate by its time stamp (stamp `m`
//! of `j` at the receiver's step `m + tau_ij + 1`, eq. 12), so what the network adds never
//! changes an estimate. Samples go out with `CongestionControl::Block` (never dropped) and
//! `express` (not held back by Zenoh); Zenoh keeps the order of one publisher's samples on a
//! link. The estimates are batched by the bridge: every local estimate it finds in its inbox in
//! one pass goes out in one Zenoh message (their 104-byte records back to back, in the order
//! received), so a step's estimates cost one put per domain rather than one per sensor (with
//! express puts, each one takes a whole batch of Zenoh's transmission queue, whose
//! [`TX_QUEUE_DATA`] batches then run out and block the bridge until Zenoh's I/O thread runs).
//!
//! Why a role of its own and not a thread of the link emulator: Zenoh brings its own tokio
//! runtime and threads, which stay out of the emulator's single-threaded release loop; a
//! bridge that fails (a lost peer, an endpoint in use) is named by the launcher as itself;
//! and killing a domain's bridge cuts exactly that domain off.
//!
//! Clocks: at start-up every bridge but the supervisor's measures the offset of the
//! supervisor's domain's `CLOCK_MONOTONIC` from its own with a query/reply exchange on
//! `delaytrack/<run>/clock/<d>` ([`clock_offset`]) and writes it to `bridge.json`.
//!
//! Waiting: the Zenoh callbacks put what arrives on a channel and write an eventfd, which the
//! bridge's WaitSet watches beside its iceoryx2 inboxes, so one thread holds every iceoryx2
//! port and every wait is bounded (the role's timeout, in slices).

use std::collections::BTreeSet;
use std::path::Path;
use std::sync::mpsc;
use std::sync::Arc;
use std::time::{Duration, Instant};

use iceoryx2_bb_posix::file_descriptor::{FileDescriptor, FileDescriptorBased};
use iceoryx2_bb_posix::file_descriptor_set::SynchronousMultiplexing;
use serde::Serialize;
use zenoh::qos::CongestionControl;
use zenoh::sample::SampleKind;
use zenoh::Wait;

use super::domain::Domain;
use super::histogram::{Histogram, Percentiles};
use super::lifecycle::{mono_ns, waitset};
use super::payload::*;
use super::services::{settle, Inbox, Outbox, ServiceKind};
use super::{Ctx, IpcError, RoleArgs, RoleContext};

/// Batches in the transmission queue of the data priority of a Zenoh link (Zenoh's default 2,
/// its most 16): room for the express puts of several passes before a put waits for the link.
pub const TX_QUEUE_DATA: usize = 16;

/// Lease of a Zenoh link, ms: a peer that stops answering is declared gone after this long.
pub const LEASE_MS: u64 = 1000;

/// How long a bridge that ends normally keeps its session open after its `bye` token, so that
/// the token reaches every peer before the link closes.
const LINGER: Duration = Duration::from_millis(100);

/// A payload that crosses hosts as its bytes.
pub trait Wire: Copy {}
impl Wire for Beacon {}
impl Wire for Estimate {}
impl Wire for Report {}

/// The bytes of `x`.
pub fn to_bytes<T: Wire>(x: &T) -> &[u8] {
    // SAFETY: every Wire type is #[repr(C)] with its padding written out as fields, so all of
    // its size_of::<T>() bytes are initialised.
    unsafe { std::slice::from_raw_parts((x as *const T).cast::<u8>(), std::mem::size_of::<T>()) }
}

/// The payload in `b`, if it has the payload's size.
pub fn from_bytes<T: Wire>(b: &[u8]) -> Option<T> {
    if b.len() != std::mem::size_of::<T>() {
        return None;
    }
    // SAFETY: the length is checked; every bit pattern is a valid Wire type (integers and f64
    // only); read_unaligned copes with any alignment of the buffer.
    Some(unsafe { std::ptr::read_unaligned(b.as_ptr().cast::<T>()) })
}

/// A beacon as it crosses hosts: its header's bytes, then its values' (native f64s).
pub fn beacon_to_bytes(head: &Beacon, values: &[f64]) -> Vec<u8> {
    let mut b = Vec::with_capacity(std::mem::size_of::<Beacon>() + 8 * values.len());
    b.extend_from_slice(to_bytes(head));
    for v in values {
        b.extend_from_slice(&v.to_ne_bytes());
    }
    b
}

/// The beacon in `b`, if its size is the header's plus its `n_values` values.
pub fn beacon_from_bytes(b: &[u8]) -> Option<(Beacon, Vec<f64>)> {
    let h = std::mem::size_of::<Beacon>();
    let head: Beacon = from_bytes(b.get(..h)?)?;
    let rest = &b[h..];
    if rest.len() != 8 * head.n_values as usize {
        return None;
    }
    let values = rest.chunks_exact(8).map(|c| f64::from_ne_bytes(c.try_into().expect("8 bytes"))).collect();
    Some((head, values))
}

/// An eventfd that the Zenoh callbacks write and the bridge's WaitSet watches.
#[derive(Debug)]
pub struct Wake {
    fd: FileDescriptor,
}

impl Wake {
    pub fn new(role: &str) -> Result<Self, IpcError> {
        // SAFETY: plain syscall; the fd is owned by the FileDescriptor below.
        let raw = unsafe { libc::eventfd(0, libc::EFD_NONBLOCK | libc::EFD_CLOEXEC) };
        let fd = FileDescriptor::new(raw).ok_or_else(|| {
            let e = std::io::Error::last_os_error();
            IpcError::Iceoryx {
                role: role.into(),
                what: "creating an eventfd".into(),
                msg: e.to_string(),
                source: Box::new(e),
            }
        })?;
        Ok(Wake { fd })
    }

    fn raw(&self) -> i32 {
        // SAFETY: the fd stays open as long as self.
        unsafe { self.fd.native_handle() }
    }

    /// Makes the fd readable (from any thread).
    pub fn notify(&self) {
        let one = 1u64;
        // SAFETY: an 8-byte write to our own eventfd.
        unsafe { libc::write(self.raw(), (&one as *const u64).cast(), 8) };
    }

    /// Consumes the pending notifications.
    pub fn clear(&self) {
        let mut buf = [0u8; 8];
        // SAFETY: non-blocking 8-byte read into a local buffer.
        unsafe { libc::read(self.raw(), buf.as_mut_ptr().cast(), 8) };
    }
}

impl FileDescriptorBased for Wake {
    fn file_descriptor(&self) -> &FileDescriptor {
        &self.fd
    }
}

impl SynchronousMultiplexing for Wake {}

/// What the Zenoh callbacks hand to the bridge's thread.
#[derive(Debug)]
enum Incoming {
    Beacon(Vec<u8>),
    /// Estimates of another domain, [`ESTIMATE_BYTES`] each, back to back.
    Estimates(Vec<u8>),
    Report(Vec<u8>),
    /// A liveliness token of domain `d` appeared (`true`) or went away (`false`).
    Token {
        what: Token,
        d: usize,
        put: bool,
    },
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Token {
    Alive,
    Ready,
    Bye,
}

/// `bridge.json` in the domain's output folder: what crossed and how long the hop took.
#[derive(Debug, Clone, Serialize)]
pub struct BridgeStats {
    pub host: String,
    pub domain: usize,
    /// Estimates of other domains republished here.
    pub estimates_in: u64,
    /// Local estimates sent to other domains.
    pub estimates_out: u64,
    pub beacons: u64,
    pub reports: u64,
    /// Cross-domain hop: the sender's send time to the republication here, us (one clock:
    /// meaningful when the domains share a machine, as under `launch --hosts K`).
    pub cross_domain_estimate_us: Percentiles,
    /// The supervisor's domain's `CLOCK_MONOTONIC` minus this domain's, ns, measured at start-up
    /// ([`clock_offset`]; `None` on the supervisor's domain). On one machine the true offset is
    /// 0, so it stays within half the round trip.
    pub clock_offset_ns: Option<i64>,
    /// The round trip of that measurement, ns.
    pub clock_rtt_ns: Option<u64>,
}

/// Round trips of the start-up clock exchange; the one with the shortest round trip is kept.
pub const CLOCK_PINGS: usize = 8;

/// The offset of the supervisor's domain's clock from this one's, NTP-style: a query sent at
/// `t0` (local clock), answered with the peer's clock `t1`, back at `t2`; offset `t1 - (t0 +
/// t2) / 2`, error at most half the round trip `t2 - t0`. Of [`CLOCK_PINGS`] exchanges the one
/// with the shortest round trip is kept. Returns `(offset_ns, rtt_ns)`; retries until `deadline`
/// while the peer's queryable is not there yet.
fn clock_offset(session: &zenoh::Session, key: &str, deadline: Instant) -> Option<(i64, u64)> {
    let mut best: Option<(i64, u64)> = None;
    let mut got = 0;
    while got < CLOCK_PINGS && Instant::now() < deadline {
        let t0 = mono_ns();
        let Ok(replies) = session.get(key).timeout(Duration::from_millis(500)).wait() else { return best };
        let answer = replies.recv().ok().and_then(|r| r.into_result().ok());
        let t2 = mono_ns();
        match answer.and_then(|s| <[u8; 8]>::try_from(&*s.payload().to_bytes()).ok()) {
            Some(b) => {
                let t1 = u64::from_le_bytes(b) as i128;
                let offset = (t1 - (t0 as i128 + t2 as i128) / 2) as i64;
                let rtt = t2 - t0;
                if best.is_none_or(|(_, r)| rtt < r) {
                    best = Some((offset, rtt));
                }
                got += 1;
            }
            None => std::thread::sleep(Duration::from_millis(20)),
        }
    }
    best
}

/// The Zenoh configuration of domain `dom`: a peer, no multicast or gossip scouting, listening
/// and connecting only on the endpoints of the deployment file; the connection to every peer
/// it connects to is retried for `timeout`, then the start fails; a link lease of [`LEASE_MS`].
pub fn zenoh_config(dom: &Domain, timeout: Duration) -> Result<zenoh::Config, String> {
    let list = |v: &[String]| serde_json::to_string(v).expect("strings serialise");
    let mut c = zenoh::Config::default();
    let ms = timeout.as_millis().max(1).to_string();
    for (k, v) in [
        ("mode", "\"peer\"".to_string()),
        ("scouting/multicast/enabled", "false".into()),
        ("scouting/gossip/enabled", "false".into()),
        ("listen/endpoints", list(&dom.listen)),
        ("listen/exit_on_failure", "true".into()),
        ("connect/endpoints", list(&dom.connect)),
        ("connect/timeout_ms", ms),
        ("connect/exit_on_failure", "true".into()),
        ("transport/link/tx/lease", LEASE_MS.to_string()),
        ("transport/link/tx/keep_alive", "4".into()),
        ("transport/link/tx/queue/size/data", TX_QUEUE_DATA.to_string()),
    ] {
        c.insert_json5(k, &v).map_err(|e| format!("zenoh config {k} = {v}: {e}"))?;
    }
    Ok(c)
}

/// Opens the domain's Zenoh session: a listen endpoint in use, or a peer that cannot be reached
/// within `timeout`, is an input error (exit 2) naming the endpoints.
pub fn open_session(role: &str, dom: &Domain, timeout: Duration) -> Result<zenoh::Session, IpcError> {
    let cfg = zenoh_config(dom, timeout).map_err(|e| IpcError::Input(format!("{role}: {e}")))?;
    zenoh::open(cfg).wait().map_err(|e| {
        IpcError::Input(format!(
            "{role}: could not open the Zenoh session (listen {}, connect {} within {:.0} s): {e}",
            dom.listen.join(" "),
            if dom.connect.is_empty() { "-".to_string() } else { dom.connect.join(" ") },
            timeout.as_secs_f64()
        ))
    })
}

fn zerr(role: &str, what: &str) -> impl FnOnce(zenoh::Error) -> IpcError {
    let (role, what) = (role.to_string(), what.to_string());
    move |e| IpcError::Protocol { role, msg: format!("Zenoh failed while {what}: {e}") }
}

/// Runs domain `--host`'s bridge until the run ends (the exit beacon) or a domain is lost.
pub fn run_bridge(args: &RoleArgs, out: Option<&Path>) -> Result<(), IpcError> {
    let host = args.host.clone().unwrap_or_default();
    let role = format!("bridge {host}");
    let cx = RoleContext::load(&role, args)?;
    let dom = cx.domain.clone().ok_or_else(|| IpcError::Input(format!("{role}: needs --deployment and --host")))?;
    let n = cx.sc.n();
    let base = format!("delaytrack/{}", dom.run);
    let sup = dom.has_supervisor();
    // the remote senders whose estimates this domain needs: all of them where the supervisor
    // is, else the neighbours of the local sensors
    let mut need = vec![sup; n];
    for i in dom.sensors() {
        for &j in cx.sc.system.graph.neighbors(i) {
            need[j] = true;
        }
    }
    for (i, x) in need.iter_mut().enumerate() {
        *x &= !dom.local(i);
    }

    let session = open_session(&role, &dom, cx.timeout)?;
    let wake = Arc::new(Wake::new(&role)?);
    let (tx, rx) = mpsc::channel::<Incoming>();
    let deliver = {
        let (tx, wake) = (tx.clone(), wake.clone());
        move |m: Incoming| {
            if tx.send(m).is_ok() {
                wake.notify();
            }
        }
    };
    let tail = |s: &zenoh::sample::Sample| -> Option<usize> { s.key_expr().as_str().rsplit('/').next()?.parse().ok() };

    // Zenoh subscribers (kept until the end: dropping one undeclares it)
    let mut subscribers = Vec::new();
    let mut subscribe = |key: String, make: fn(Vec<u8>) -> Incoming, filter: Option<Vec<bool>>| {
        let deliver = deliver.clone();
        let s = session
            .declare_subscriber(key.clone())
            .callback(move |s| {
                if let Some(f) = &filter {
                    if !tail(&s).is_some_and(|i| f.get(i).copied().unwrap_or(false)) {
                        return;
                    }
                }
                deliver(make(s.payload().to_bytes().into_owned()));
            })
            .wait()
            .map_err(zerr(&role, &format!("subscribing to {key}")))?;
        subscribers.push(s);
        Ok::<(), IpcError>(())
    };
    if !sup {
        subscribe(format!("{base}/beacon"), Incoming::Beacon, None)?;
    }
    let others: Vec<bool> = (0..dom.hosts.len()).map(|d| d != dom.index).collect();
    subscribe(format!("{base}/estimate/*"), Incoming::Estimates, Some(others))?;
    if sup {
        subscribe(format!("{base}/report/*"), Incoming::Report, None)?;
    }
    let mut tokens_subs = Vec::new();
    for (what, name) in [(Token::Alive, "alive"), (Token::Ready, "ready"), (Token::Bye, "bye")] {
        let deliver = deliver.clone();
        let key = format!("{base}/{name}/*");
        let s = session
            .liveliness()
            .declare_subscriber(key.clone())
            .history(true)
            .callback(move |s| {
                if let Some(d) = tail(&s) {
                    deliver(Incoming::Token { what, d, put: s.kind() == SampleKind::Put });
                }
            })
            .wait()
            .map_err(zerr(&role, &format!("subscribing to the liveliness of {key}")))?;
        tokens_subs.push(s);
    }
    let me = dom.index;
    let _alive = session
        .liveliness()
        .declare_token(format!("{base}/alive/{me}"))
        .wait()
        .map_err(zerr(&role, "declaring its liveliness token"))?;
    let publisher = |key: String| {
        session
            .declare_publisher(key.clone())
            .congestion_control(CongestionControl::Block)
            .express(true)
            .wait()
            .map_err(zerr(&role, &format!("declaring the publisher of {key}")))
    };
    let est_pub = EstimatePub {
        publisher: publisher(format!("{base}/estimate/{}", dom.index))?,
        local: (0..n).map(|i| dom.local(i)).collect(),
        buf: Vec::new(),
    };
    let mut est_pub = est_pub;
    let beacon_pub = if sup { Some(publisher(format!("{base}/beacon"))?) } else { None };
    let report_pub = if sup { None } else { Some(publisher(format!("{base}/report/{me}"))?) };

    // iceoryx2 ports of this domain
    let node = cx.node(&format!("bridge-{me}"))?;
    let est_out = Outbox::<Estimate>::open(&node, &role, &cx.spec(ServiceKind::Estimate), cx.timeout)?;
    let est_in = Inbox::<Estimate>::open(&node, &role, &cx.spec(ServiceKind::Estimate))?;
    let (beacon_out, report_in, report_out) = if sup {
        (None, None, Some(Outbox::<Report>::open(&node, &role, &cx.spec(ServiceKind::Report), cx.timeout)?))
    } else {
        (
            Some(Outbox::<[f64], Beacon>::open(&node, &role, &cx.spec(ServiceKind::Beacon), cx.timeout)?),
            Some(Inbox::<Report>::open(&node, &role, &cx.spec(ServiceKind::Report))?),
            None,
        )
    };
    let mut peers = Peers::new(&dom);
    let mut stats = BridgeStats {
        host: dom.name().to_string(),
        domain: me,
        estimates_in: 0,
        estimates_out: 0,
        beacons: 0,
        reports: 0,
        cross_domain_estimate_us: Histogram::default().summary_us(),
        clock_offset_ns: None,
        clock_rtt_ns: None,
    };
    // every bridge answers clock queries with its CLOCK_MONOTONIC (8 bytes, little-endian)
    let _clock = session
        .declare_queryable(format!("{base}/clock/{me}"))
        .callback(|q| {
            let _ = q.reply(q.key_expr().clone(), mono_ns().to_le_bytes().to_vec()).wait();
        })
        .wait()
        .map_err(zerr(&role, "declaring its clock queryable"))?;
    let mut h_cross = Histogram::default();
    let mut waiter = cx.waiter();

    // start-up. Elsewhere: every local port connected, then `ready`. On the supervisor's domain:
    // every other domain ready, then the beacon inbox (the supervisor waits for it).
    let mut pending = std::collections::VecDeque::new();
    let mut _ready = None;
    if sup {
        let ws0 = waitset(&role)?;
        let _gw = ws0.attach_notification(&*wake).ctx(&role, "attaching the Zenoh wake-up")?;
        while !peers.all_ready() {
            wake.clear();
            while let Ok(m) = rx.try_recv() {
                match m {
                    Incoming::Token { what, d, put } => peers.on_token(what, d, put, false)?,
                    m => pending.push_back(m),
                }
            }
            if !peers.all_ready() {
                waiter.wait(&ws0, || peers.waiting_for(true, false))?;
            }
        }
    } else {
        let ws0 = waitset(&role)?;
        super::supervisor::wait_for_connections(&cx, &node, &cx.specs(), &ws0)?;
        let deadline = Instant::now() + cx.timeout;
        if let Some((offset, rtt)) = clock_offset(&session, &format!("{base}/clock/{}", dom.supervisor), deadline) {
            (stats.clock_offset_ns, stats.clock_rtt_ns) = (Some(offset), Some(rtt));
        }
        _ready = Some(
            session
                .liveliness()
                .declare_token(format!("{base}/ready/{me}"))
                .wait()
                .map_err(zerr(&role, "declaring its ready token"))?,
        );
    }
    let beacon_in =
        if sup { Some(Inbox::<[f64], Beacon>::open(&node, &role, &cx.spec(ServiceKind::Beacon))?) } else { None };
    let ws = waitset(&role)?;
    let _gw = ws.attach_notification(&*wake).ctx(&role, "attaching the Zenoh wake-up")?;
    let _ge = ws.attach_notification(&est_in).ctx(&role, "attaching the estimate inbox")?;
    let _gr = match &report_in {
        Some(r) => Some(ws.attach_notification(r).ctx(&role, "attaching the report inbox")?),
        None => None,
    };
    let _gb = match &beacon_in {
        Some(b) => Some(ws.attach_notification(b).ctx(&role, "attaching the beacon inbox")?),
        None => None,
    };
    let mut exit_seen = false;
    // estimates republished up to the last notification: the bridge notifies only for what it
    // republished (its own listener hears the notification too, so one on every pass would wake
    // it again at once and it would never sleep)
    let mut notified = 0u64;
    loop {
        wake.clear();
        est_in.drain()?;
        if let Some(r) = &report_in {
            r.drain()?;
        }
        if let Some(b) = &beacon_in {
            b.drain()?;
        }
        // from the other domains
        while let Some(m) = pending.pop_front().or_else(|| rx.try_recv().ok()) {
            waiter.progressed(false, mono_ns());
            match m {
                Incoming::Token { what, d, put } => peers.on_token(what, d, put, exit_seen)?,
                Incoming::Beacon(b) => {
                    let (b, values) = beacon_from_bytes(&b).ok_or_else(|| IpcError::Protocol {
                        role: role.clone(),
                        msg: format!("a beacon of {} bytes from Zenoh, not a header and its values", b.len()),
                    })?;
                    let exit = b.kind == BeaconKind::Exit as u32;
                    let out = beacon_out.as_ref().expect("beacons come in only where the supervisor is not");
                    out.send_slice(b, &values)?;
                    out.notify()?;
                    stats.beacons += 1;
                    exit_seen |= exit;
                }
                Incoming::Estimates(b) => {
                    let batch = estimates_from_bytes(&b).ok_or_else(|| IpcError::Protocol {
                        role: role.clone(),
                        msg: format!(
                            "estimates of {} bytes from Zenoh, not a whole number of {ESTIMATE_BYTES}-byte estimates",
                            b.len()
                        ),
                    })?;
                    for e in batch {
                        if !need.get(e.sender as usize).copied().unwrap_or(false) {
                            continue;
                        }
                        h_cross.record(mono_ns().saturating_sub(e.send_time_ns));
                        // the bridge reads its own republished estimates too: empty its inbox
                        // first, so that its own queue never holds the send back (the local
                        // estimates found go out with this pass's batch)
                        est_pub.collect(&est_in, &mut stats, &mut waiter)?;
                        est_out.send(e)?;
                        stats.estimates_in += 1;
                        if stats.estimates_in - notified >= NOTIFY_EVERY {
                            est_out.notify()?;
                            notified = stats.estimates_in;
                        }
                    }
                    // the receivers hear of a batch as soon as it is republished: a send to
                    // a full queue blocks until its receiver reads, and a receiver that was
                    // never notified sleeps on
                    if stats.estimates_in > notified {
                        est_out.notify()?;
                        notified = stats.estimates_in;
                    }
                }
                Incoming::Report(r) => {
                    let r: Report = decode(&role, &r, "report")?;
                    let out = report_out.as_ref().expect("reports come in only where the supervisor is");
                    out.send_with(r)?;
                    out.notify()?;
                    stats.reports += 1;
                }
            }
        }
        // to the other domains
        est_pub.collect(&est_in, &mut stats, &mut waiter)?;
        est_pub.flush(&role)?;
        if let Some(r) = &report_in {
            while let Some(s) = r.receive()? {
                waiter.progressed(r.noticed(), s.send_time_ns);
                let p = report_pub.as_ref().expect("a report publisher where the supervisor is not");
                p.put(to_bytes(&*s)).wait().map_err(zerr(&role, "publishing a report"))?;
                stats.reports += 1;
            }
        }
        if let Some(b) = &beacon_in {
            while let Some(s) = b.receive()? {
                let head = s.user_header();
                waiter.progressed(b.noticed(), head.send_time_ns);
                let p = beacon_pub.as_ref().expect("a beacon publisher where the supervisor is");
                p.put(beacon_to_bytes(head, s.payload())).wait().map_err(zerr(&role, "publishing a beacon"))?;
                stats.beacons += 1;
                exit_seen |= head.kind == BeaconKind::Exit as u32;
            }
        }
        if exit_seen {
            break;
        }
        let inboxes: Vec<&dyn super::services::Drain> = match (&report_in, &beacon_in) {
            (Some(r), _) => vec![&est_in, r],
            (None, Some(b)) => vec![&est_in, b],
            (None, None) => vec![&est_in],
        };
        if !settle(&inboxes)? {
            waiter.wait(&ws, || peers.waiting_for(sup, beacon_in.is_some()))?;
        }
    }

    // the end: say bye; where the supervisor is, wait (bounded) until every other domain has
    // taken the exit beacon and left, so that it is never cut off before it arrives
    let _bye =
        session.liveliness().declare_token(format!("{base}/bye/{me}")).wait().map_err(zerr(&role, "saying bye"))?;
    if sup {
        let until = Instant::now() + cx.timeout.min(Duration::from_secs(5));
        while !peers.all_gone() && Instant::now() < until {
            if let Ok(Incoming::Token { what, d, put }) = rx.recv_timeout(Duration::from_millis(20)) {
                peers.on_token(what, d, put, true)?;
            }
        }
    }
    std::thread::sleep(LINGER);
    stats.cross_domain_estimate_us = h_cross.summary_us();
    if let Some(out) = out {
        crate::io::output::write_json(&out.join("bridge.json"), &stats)?;
    }
    drop(subscribers);
    drop(tokens_subs);
    let _ = session.close().wait();
    Ok(())
}

/// Most remote estimates republished before the bridge notifies their receivers (an iceoryx2
/// queue holds 32, [`super::services::ServiceSpec::of`]).
const NOTIFY_EVERY: u64 = 8;

/// Bytes of an estimate on the wire.
pub const ESTIMATE_BYTES: usize = std::mem::size_of::<Estimate>();

/// The estimates of a batch as it crosses hosts (their bytes back to back), if its length is a
/// whole number of estimates.
pub fn estimates_from_bytes(b: &[u8]) -> Option<Vec<Estimate>> {
    if !b.len().is_multiple_of(ESTIMATE_BYTES) {
        return None;
    }
    b.chunks_exact(ESTIMATE_BYTES).map(from_bytes).collect()
}

/// The domain's estimate publisher and the batch of local estimates it is collecting.
struct EstimatePub {
    publisher: zenoh::pubsub::Publisher<'static>,
    /// Whether sensor `i` is on this domain.
    local: Vec<bool>,
    buf: Vec<u8>,
}

impl EstimatePub {
    /// Adds every local estimate in `est_in` to the batch (and skips the remote ones this bridge
    /// republished itself).
    fn collect(
        &mut self,
        est_in: &Inbox<Estimate>,
        stats: &mut BridgeStats,
        waiter: &mut super::lifecycle::Waiter,
    ) -> Result<(), IpcError> {
        while let Some(e) = est_in.receive()? {
            if self.local.get(e.sender as usize).copied().unwrap_or(false) {
                waiter.progressed(est_in.noticed(), e.send_time_ns);
                self.buf.extend_from_slice(to_bytes(&*e));
                stats.estimates_out += 1;
            }
        }
        Ok(())
    }

    /// Sends the batch, if any, as one Zenoh message.
    fn flush(&mut self, role: &str) -> Result<(), IpcError> {
        if self.buf.is_empty() {
            return Ok(());
        }
        let n = self.buf.len() / ESTIMATE_BYTES;
        let b = std::mem::take(&mut self.buf);
        self.publisher.put(b).wait().map_err(zerr(role, &format!("publishing a batch of {n} estimates")))
    }
}

fn decode<T: Wire>(role: &str, b: &[u8], what: &str) -> Result<T, IpcError> {
    from_bytes(b).ok_or_else(|| IpcError::Protocol {
        role: role.to_string(),
        msg: format!("a {what} of {} bytes from Zenoh, expected {}", b.len(), std::mem::size_of::<T>()),
    })
}

/// What the bridge knows of the other domains.
struct Peers {
    me: usize,
    hosts: Vec<String>,
    alive: BTreeSet<usize>,
    ready: BTreeSet<usize>,
    bye: BTreeSet<usize>,
    gone: BTreeSet<usize>,
}

impl Peers {
    fn new(dom: &Domain) -> Self {
        Peers {
            me: dom.index,
            hosts: dom.hosts.clone(),
            alive: BTreeSet::new(),
            ready: BTreeSet::new(),
            bye: BTreeSet::new(),
            gone: BTreeSet::new(),
        }
    }

    fn others(&self) -> impl Iterator<Item = usize> + '_ {
        (0..self.hosts.len()).filter(move |&d| d != self.me)
    }

    /// A liveliness token came or went. An `alive` token gone without a `bye` is a lost domain
    /// (unless this bridge already passed the exit beacon on).
    fn on_token(&mut self, what: Token, d: usize, put: bool, ending: bool) -> Result<(), IpcError> {
        if d == self.me || d >= self.hosts.len() {
            return Ok(());
        }
        match (what, put) {
            (Token::Alive, true) => {
                self.alive.insert(d);
            }
            (Token::Ready, true) => {
                self.ready.insert(d);
            }
            (Token::Bye, true) => {
                self.bye.insert(d);
            }
            (Token::Alive, false) => {
                self.gone.insert(d);
                if !ending && !self.bye.contains(&d) {
                    return Err(IpcError::Protocol {
                        role: format!("bridge {}", self.hosts[self.me]),
                        msg: format!(
                            "{} is gone: its Zenoh session closed or stopped answering (lease {LEASE_MS} ms) before the end of the run",
                            Domain::describe(d, &self.hosts)
                        ),
                    });
                }
            }
            _ => {}
        }
        Ok(())
    }

    fn all_ready(&self) -> bool {
        self.others().all(|d| self.ready.contains(&d))
    }

    fn all_gone(&self) -> bool {
        self.others().all(|d| self.gone.contains(&d))
    }

    fn waiting_for(&self, sup: bool, started: bool) -> String {
        let list = |f: &dyn Fn(usize) -> bool| {
            self.others().filter(|&d| f(d)).map(|d| Domain::describe(d, &self.hosts)).collect::<Vec<_>>().join(", ")
        };
        if sup && !started {
            format!("every other domain to be ready; not yet: {}", list(&|d| !self.ready.contains(&d)))
        } else {
            format!(
                "samples from the other domains (not seen alive: {})",
                Some(list(&|d| !self.alive.contains(&d))).filter(|s| !s.is_empty()).unwrap_or_else(|| "none".into())
            )
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The bytes of a payload read back bit for bit (the estimates of a multi-host run cross
    /// as these bytes), and a buffer of the wrong size is refused.
    #[test]
    fn payload_bytes_round_trip() {
        let e = Estimate {
            step: 7,
            sender: 3,
            receiver: ALL,
            seq: 6,
            send_time_ns: 123,
            xhat: [1.0 / 3.0, -0.0, f64::MIN_POSITIVE, 1e300, -2.5, 0.1],
            fdi_statistic: 0.25,
            fdi_threshold: 9.0,
            degraded: 1,
            fdi: 1,
        };
        let b = to_bytes(&e).to_vec();
        assert_eq!(b.len(), 104);
        let back: Estimate = from_bytes(&b[..]).unwrap();
        assert_eq!(to_bytes(&back), &b[..]);
        for (x, y) in e.xhat.iter().zip(back.xhat) {
            assert_eq!(x.to_bits(), y.to_bits());
        }
        // an odd offset: read_unaligned
        let mut shifted = vec![0u8];
        shifted.extend_from_slice(&b);
        let back: Estimate = from_bytes(&shifted[1..]).unwrap();
        assert_eq!(back.step, 7);
        assert!(from_bytes::<Estimate>(&b[1..]).is_none());
        // a batch: estimates back to back, read back in order; a partial estimate is refused
        let batch: Vec<u8> = (0..3u32).flat_map(|i| to_bytes(&Estimate { sender: i, ..e }).to_vec()).collect();
        let back = estimates_from_bytes(&batch).unwrap();
        assert_eq!(back.iter().map(|e| e.sender).collect::<Vec<_>>(), vec![0, 1, 2]);
        assert_eq!(to_bytes(&back[2]), to_bytes(&Estimate { sender: 2, ..e }));
        assert!(estimates_from_bytes(&batch[..2 * ESTIMATE_BYTES + 1]).is_none());
        assert_eq!(estimates_from_bytes(&[]).map(|v| v.len()), Some(0));
    }

    /// A beacon crosses as its header and its values, read back bit for bit; a buffer whose
    /// length does not match the header's `n_values` is refused.
    #[test]
    fn beacon_bytes_round_trip() {
        let values = [0.1, -0.0, 1e-300, f64::MAX, 7.0];
        let head = Beacon { step: 3, sender: SUPERVISOR_ID, seq: 2, n_sensors: 64, n_values: 5, ..Default::default() };
        let b = beacon_to_bytes(&head, &values);
        assert_eq!(b.len(), 48 + 5 * 8);
        let (h, v) = beacon_from_bytes(&b).unwrap();
        assert_eq!((h.step, h.seq, h.n_sensors, h.n_values), (3, 2, 64, 5));
        assert_eq!(v.iter().map(|x| x.to_bits()).collect::<Vec<_>>(), values.map(f64::to_bits).to_vec());
        assert!(beacon_from_bytes(&b[..b.len() - 8]).is_none());
        assert!(beacon_from_bytes(&b[..40]).is_none());
    }

    /// A peer that leaves without `bye` is a lost domain, named with its host; after `bye`, or
    /// once the run is ending, leaving is normal.
    #[test]
    fn a_peer_gone_without_bye_is_lost() {
        let f = super::super::domain::DeploymentFile::local("r", &[0, 1, 2], &[1, 2, 3]);
        let mut p = Peers::new(&f.domain("h0").unwrap());
        for d in 1..3 {
            p.on_token(Token::Alive, d, true, false).unwrap();
            p.on_token(Token::Ready, d, true, false).unwrap();
        }
        assert!(p.all_ready());
        p.on_token(Token::Bye, 2, true, false).unwrap();
        p.on_token(Token::Alive, 2, false, false).unwrap();
        let e = p.on_token(Token::Alive, 1, false, false).unwrap_err().to_string();
        assert!(e.contains("domain 1 (host h1) is gone"), "{e}");
        assert!(p.on_token(Token::Alive, 1, false, true).is_ok());
        assert!(p.all_gone());
    }
}
