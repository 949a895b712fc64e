//! `bridge`: one per domain of a multi-host run (cargo feature `zenoh`); the only path between
//! domains. It carries over Zenoh every sample whose receiver is on another domain, and
//! republishes what arrives into its own domain's iceoryx2 services:
//!
//! | key expression | from | to |
//! |---|---|---|
//! | `delaytrack/<run>/beacon` | the supervisor's domain (local beacons) | every other domain's beacon service |
//! | `delaytrack/<run>/estimate/<d>` | domain `d` (its local estimates, batched) | every other domain (each keeps the senders it needs) |
//! | `delaytrack/<run>/report/<d>` | domain `d` (local reports) | the supervisor's domain |
//! | `delaytrack/<run>/monitor` | the supervisor's domain (its monitor samples) | every other domain's monitor service |
//!
//! The monitor crosses for the observers: `watch` on any host sees every sensor. Its puts use
//! `CongestionControl::Drop` and the services stay lossy (safe overflow), so an observer, near
//! or far, never slows the run; the `End` sample is relayed only if it comes before the
//! bridges end (the supervisor publishes it after the exit beacon).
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
//! one pass goes out in one Zenoh message (their 784-byte records back to back, in the order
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
//!
//! Structure: [`Bridge`] (in `bridge/state.rs`) is the role as a state machine without any
//! transport, one method per event; [`run_bridge`] is its loop over the transports, with the
//! set-up ([`ZenohSide::open`], [`Ports::open`]), the start-up handshake ([`start_up`]) and the
//! end ([`finish`]) beside it.

use std::path::Path;
use std::sync::mpsc;
use std::sync::Arc;
use std::time::{Duration, Instant};

use iceoryx2::prelude::{ipc, Node, WaitSet, WaitSetGuard};
use iceoryx2_bb_posix::file_descriptor::{FileDescriptor, FileDescriptorBased};
use iceoryx2_bb_posix::file_descriptor_set::SynchronousMultiplexing;
use zenoh::liveliness::LivelinessToken;
use zenoh::pubsub::{Publisher, Subscriber};
use zenoh::qos::CongestionControl;
use zenoh::query::Queryable;
use zenoh::sample::SampleKind;
use zenoh::Wait;

use super::domain::Domain;
use super::lifecycle::{mono_ns, waitset, Waiter};
use super::payload::*;
use super::services::{settle, Drain, Inbox, Outbox, ServiceKind};
use super::{Ctx, IpcError, RoleArgs, RoleContext};

mod state;
pub use state::{
    beacon_from_bytes, beacon_to_bytes, estimates_from_bytes, from_bytes, needed, to_bytes, Bridge, BridgeStats,
    ClockFit, Incoming, Out, Token, Wire, CLOCK_PINGS, ESTIMATE_BYTES, NOTIFY_EVERY,
};

/// Batches in the transmission queue of the data priority of a Zenoh link (Zenoh's default 2,
/// its most 16): room for the express puts of several passes before a put waits for the link.
pub const TX_QUEUE_DATA: usize = 16;

/// Lease of a Zenoh link, ms: a peer that stops answering is declared gone after this long.
pub const LEASE_MS: u64 = 1000;

/// How long a bridge that ends normally keeps its session open after its `bye` token, so that
/// the token reaches every peer before the link closes.
const LINGER: Duration = Duration::from_millis(100);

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

/// The offset of the supervisor's domain's clock from this one's ([`ClockFit`]): queries `key`
/// until [`CLOCK_PINGS`] replies came; retries until `deadline` while the peer's queryable is
/// not there yet. Returns `(offset_ns, rtt_ns)`.
fn clock_offset(session: &zenoh::Session, key: &str, deadline: Instant) -> Option<(i64, u64)> {
    let mut fit = ClockFit::default();
    while !fit.done() && Instant::now() < deadline {
        let t0 = mono_ns();
        let Ok(replies) = session.get(key).timeout(Duration::from_millis(500)).wait() else { return fit.best() };
        let answer = replies.recv().ok().and_then(|r| r.into_result().ok());
        let t2 = mono_ns();
        match answer.and_then(|s| <[u8; 8]>::try_from(&*s.payload().to_bytes()).ok()) {
            Some(b) => fit.on_reply(t0, u64::from_le_bytes(b), t2),
            None => std::thread::sleep(Duration::from_millis(20)),
        }
    }
    fit.best()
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

/// The Zenoh side of a bridge: the session, what its callbacks deliver (a channel and the
/// eventfd that wakes the bridge), its declarations (kept until the end: dropping one undeclares
/// it) and its publishers.
struct ZenohSide {
    role: String,
    /// `delaytrack/<run>`.
    base: String,
    me: usize,
    session: zenoh::Session,
    wake: Arc<Wake>,
    rx: mpsc::Receiver<Incoming>,
    subscribers: Vec<Subscriber<()>>,
    tokens: Vec<Subscriber<()>>,
    _alive: LivelinessToken,
    _clock: Queryable<()>,
    estimates: Publisher<'static>,
    beacon: Option<Publisher<'static>>,
    report: Option<Publisher<'static>>,
    monitor: Option<Publisher<'static>>,
}

impl ZenohSide {
    /// Opens the session; subscribes to the beacons (elsewhere than the supervisor's domain), the
    /// other domains' estimates, the reports (on the supervisor's domain) and the liveliness
    /// tokens; declares `alive`, the clock queryable and the publishers.
    fn open(role: &str, dom: &Domain, timeout: Duration) -> Result<Self, IpcError> {
        let (base, me, sup) = (format!("delaytrack/{}", dom.run), dom.index, dom.has_supervisor());
        let session = open_session(role, dom, timeout)?;
        let wake = Arc::new(Wake::new(role)?);
        let (tx, rx) = mpsc::channel::<Incoming>();
        let deliver = {
            let wake = wake.clone();
            move |m: Incoming| {
                if tx.send(m).is_ok() {
                    wake.notify();
                }
            }
        };
        let tail =
            |s: &zenoh::sample::Sample| -> Option<usize> { s.key_expr().as_str().rsplit('/').next()?.parse().ok() };
        let mut subscribers = Vec::new();
        let k = dom.hosts.len();
        let mut subscribe = |key: String, make: fn(Vec<u8>) -> Incoming, from_others: bool| {
            let deliver = deliver.clone();
            let s = session
                .declare_subscriber(key.clone())
                .callback(move |s| {
                    if from_others && !tail(&s).is_some_and(|d| d != me && d < k) {
                        return;
                    }
                    deliver(make(s.payload().to_bytes().into_owned()));
                })
                .wait()
                .map_err(zerr(role, &format!("subscribing to {key}")))?;
            subscribers.push(s);
            Ok::<(), IpcError>(())
        };
        if !sup {
            subscribe(format!("{base}/beacon"), Incoming::Beacon, false)?;
            subscribe(format!("{base}/monitor"), Incoming::Monitor, false)?;
        }
        subscribe(format!("{base}/estimate/*"), Incoming::Estimates, true)?;
        if sup {
            subscribe(format!("{base}/report/*"), Incoming::Report, false)?;
        }
        let mut tokens = Vec::new();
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
                .map_err(zerr(role, &format!("subscribing to the liveliness of {key}")))?;
            tokens.push(s);
        }
        let _alive = token(&session, role, &format!("{base}/alive/{me}"), "declaring its liveliness token")?;
        let publisher = |key: String| {
            session
                .declare_publisher(key.clone())
                .congestion_control(CongestionControl::Block)
                .express(true)
                .wait()
                .map_err(zerr(role, &format!("declaring the publisher of {key}")))
        };
        let estimates = publisher(format!("{base}/estimate/{me}"))?;
        let beacon = if sup { Some(publisher(format!("{base}/beacon"))?) } else { None };
        let report = if sup { None } else { Some(publisher(format!("{base}/report/{me}"))?) };
        let monitor = if sup {
            let key = format!("{base}/monitor");
            let p = session
                .declare_publisher(key.clone())
                .congestion_control(CongestionControl::Drop)
                .express(true)
                .wait()
                .map_err(zerr(role, &format!("declaring the publisher of {key}")))?;
            Some(p)
        } else {
            None
        };
        // every bridge answers clock queries with its CLOCK_MONOTONIC (8 bytes, little-endian)
        let _clock = session
            .declare_queryable(format!("{base}/clock/{me}"))
            .callback(|q| {
                let _ = q.reply(q.key_expr().clone(), mono_ns().to_le_bytes().to_vec()).wait();
            })
            .wait()
            .map_err(zerr(role, "declaring its clock queryable"))?;
        let role = role.to_string();
        Ok(ZenohSide {
            role,
            base,
            me,
            session,
            wake,
            rx,
            subscribers,
            tokens,
            _alive,
            _clock,
            estimates,
            beacon,
            report,
            monitor,
        })
    }

    /// Declares the liveliness token `<base>/<name>/<me>`.
    fn declare(&self, name: &str, what: &str) -> Result<LivelinessToken, IpcError> {
        token(&self.session, &self.role, &format!("{}/{name}/{}", self.base, self.me), what)
    }

    /// Publishes one of the bridge's puts.
    fn put(&self, o: Out) -> Result<(), IpcError> {
        let (p, b, what) = match o {
            Out::PutEstimates(b) => {
                let n = b.len() / ESTIMATE_BYTES;
                (Some(&self.estimates), b, format!("publishing a batch of {n} estimates"))
            }
            Out::PutBeacon(b) => (self.beacon.as_ref(), b, "publishing a beacon".into()),
            Out::PutReport(b) => (self.report.as_ref(), b, "publishing a report".into()),
            Out::PutMonitor(b) => (self.monitor.as_ref(), b, "publishing a monitor sample".into()),
            o => unreachable!("not a Zenoh put: {o:?}"),
        };
        let p = p.expect("a publisher for each put the bridge makes on its domain");
        p.put(b).wait().map_err(zerr(&self.role, &what))
    }

    /// Undeclares the subscribers and closes the session.
    fn close(self) {
        drop(self.subscribers);
        drop(self.tokens);
        let _ = self.session.close().wait();
    }
}

/// A failure on the observers' path (the monitor): logged the first time and counted, never
/// returned, as the supervisor's own monitor publisher does.
fn observer_failure(count: &std::cell::Cell<u64>, what: &str) {
    if count.get() == 0 {
        tracing::warn!("monitor: {what} (observers only; the run goes on)");
    }
    count.set(count.get() + 1);
}

fn token(session: &zenoh::Session, role: &str, key: &str, what: &str) -> Result<LivelinessToken, IpcError> {
    session.liveliness().declare_token(key.to_string()).wait().map_err(zerr(role, what))
}

/// The domain's iceoryx2 ports. The estimate service is both ways (the bridge republishes remote
/// estimates into it and reads the local ones from it); the beacon service is read on the
/// supervisor's domain (opened once the handshake is over) and written elsewhere; the report
/// service the other way round.
struct Ports {
    est_out: Outbox<Estimate>,
    est_in: Inbox<Estimate>,
    beacon_out: Option<Outbox<[f64], Beacon>>,
    beacon_in: Option<Inbox<[f64], Beacon>>,
    report_out: Option<Outbox<Report>>,
    report_in: Option<Inbox<Report>>,
    /// The supervisor's monitor samples, read on its domain and republished elsewhere.
    monitor_in: Option<Inbox<[MonitorSensor], Monitor>>,
    monitor_out: Option<Outbox<[MonitorSensor], Monitor>>,
    /// Failures on the monitor's path, put or republish (logged once; observers never fail the
    /// run).
    monitor_failures: std::cell::Cell<u64>,
}

impl Ports {
    fn open(cx: &RoleContext, node: &Node<ipc::Service>, role: &str, sup: bool) -> Result<Self, IpcError> {
        let spec = |k| cx.spec(k);
        Ok(Ports {
            est_out: Outbox::open(node, role, &spec(ServiceKind::Estimate), cx.timeout)?,
            est_in: Inbox::open(node, role, &spec(ServiceKind::Estimate))?,
            beacon_out: if sup {
                None
            } else {
                Some(Outbox::open(node, role, &spec(ServiceKind::Beacon), cx.timeout)?)
            },
            beacon_in: None,
            report_out: if sup {
                Some(Outbox::open(node, role, &spec(ServiceKind::Report), cx.timeout)?)
            } else {
                None
            },
            report_in: if sup { None } else { Some(Inbox::open(node, role, &spec(ServiceKind::Report))?) },
            monitor_in: if sup { Some(Inbox::open(node, role, &spec(ServiceKind::Monitor))?) } else { None },
            monitor_out: if sup { None } else { Some(Outbox::open_lossy(node, role, &spec(ServiceKind::Monitor))?) },
            monitor_failures: std::cell::Cell::new(0),
        })
    }

    fn inboxes(&self) -> Vec<&dyn Drain> {
        let mut v: Vec<&dyn Drain> = vec![&self.est_in];
        v.extend(self.report_in.as_ref().map(|r| r as &dyn Drain).or(self.beacon_in.as_ref().map(|b| b as &dyn Drain)));
        v.extend(self.monitor_in.as_ref().map(|m| m as &dyn Drain));
        v
    }

    /// The WaitSet's attachments: the Zenoh wake-up and the inboxes.
    fn attach<'a>(
        &'a self,
        ws: &'a WaitSet<ipc::Service>,
        wake: &'a Wake,
        role: &str,
    ) -> Result<Vec<WaitSetGuard<'a, 'a, ipc::Service>>, IpcError> {
        let mut g = vec![ws.attach_notification(wake).ctx(role, "attaching the Zenoh wake-up")?];
        g.push(ws.attach_notification(&self.est_in).ctx(role, "attaching the estimate inbox")?);
        if let Some(r) = &self.report_in {
            g.push(ws.attach_notification(r).ctx(role, "attaching the report inbox")?);
        }
        if let Some(b) = &self.beacon_in {
            g.push(ws.attach_notification(b).ctx(role, "attaching the beacon inbox")?);
        }
        if let Some(m) = &self.monitor_in {
            g.push(ws.attach_notification(m).ctx(role, "attaching the monitor inbox")?);
        }
        Ok(g)
    }

    fn drain(&self) -> Result<(), IpcError> {
        self.inboxes().iter().try_for_each(|i| i.drain_events().map(|_| ()))
    }

    /// Empties the estimate inbox into the bridge (local estimates join the batch).
    fn collect(&self, me: &mut Bridge, waiter: &mut Waiter) -> Result<(), IpcError> {
        while let Some(e) = self.est_in.receive()? {
            if me.on_local_estimate(&e) {
                waiter.progressed(self.est_in.noticed(), e.send_time_ns);
            }
        }
        Ok(())
    }

    /// The supervisor's domain: every monitor sample that is there goes to the other domains.
    fn relay_monitor(&self, me: &mut Bridge, z: &ZenohSide) -> Result<(), IpcError> {
        if let Some(m) = &self.monitor_in {
            while let Some(s) = m.receive()? {
                if let Err(e) = z.put(me.on_local_monitor(s.user_header(), s.payload())) {
                    observer_failure(&self.monitor_failures, &e.to_string());
                }
            }
        }
        Ok(())
    }

    /// Republishes a monitor sample for this domain's observers (a failure is logged once and
    /// counted, never the run's).
    fn apply_monitor(&self, o: Out) {
        let Out::Monitor(head, sensors) = o else { return };
        let out = self.monitor_out.as_ref().expect("monitor samples come in only where the supervisor is not");
        if let Err(e) = out.send_slice(head, &sensors).and_then(|_| out.notify()) {
            observer_failure(&self.monitor_failures, &e.to_string());
        }
    }

    /// Carries out one of the bridge's actions.
    fn apply(&self, o: Out, me: &mut Bridge, z: &ZenohSide, waiter: &mut Waiter) -> Result<(), IpcError> {
        match o {
            Out::Republish(e) => {
                self.collect(me, waiter)?;
                self.est_out.send(*e)
            }
            Out::NotifyEstimates => self.est_out.notify(),
            Out::Beacon(b, values) => {
                let out = self.beacon_out.as_ref().expect("beacons come in only where the supervisor is not");
                out.send_slice(b, &values)?;
                out.notify()
            }
            Out::Report(r) => {
                let out = self.report_out.as_ref().expect("reports come in only where the supervisor is");
                out.send_with(*r)?;
                out.notify()
            }
            o @ Out::Monitor(..) => {
                self.apply_monitor(o);
                Ok(())
            }
            o => z.put(o),
        }
    }
}

/// Start-up. Elsewhere than the supervisor's domain: every local port connected, the clock
/// measured, then `ready` (returned: it lives until the end). On the supervisor's domain: every
/// other domain ready, then the beacon inbox (the supervisor waits for it).
fn start_up(
    cx: &RoleContext,
    node: &Node<ipc::Service>,
    z: &ZenohSide,
    ports: &mut Ports,
    me: &mut Bridge,
    waiter: &mut Waiter,
) -> Result<Option<LivelinessToken>, IpcError> {
    let ws0 = waitset(&z.role)?;
    if me.is_supervisor_domain() {
        let _gw = ws0.attach_notification(&*z.wake).ctx(&z.role, "attaching the Zenoh wake-up")?;
        while !me.all_ready() {
            z.wake.clear();
            while let Ok(m) = z.rx.try_recv() {
                me.on_incoming(m, mono_ns())?;
            }
            if !me.all_ready() {
                waiter.wait(&ws0, || me.waiting_for())?;
            }
        }
        me.start();
        ports.beacon_in = Some(Inbox::open(node, &z.role, &cx.spec(ServiceKind::Beacon))?);
        return Ok(None);
    }
    super::supervisor::wait_for_connections(cx, node, &cx.specs(), &ws0, "")?;
    let sup = cx.domain.as_ref().expect("a multi-host role has a domain").supervisor;
    let deadline = Instant::now() + cx.timeout;
    if let Some((offset, rtt)) = clock_offset(&z.session, &format!("{}/clock/{sup}", z.base), deadline) {
        me.on_clock(offset, rtt);
    }
    Ok(Some(z.declare("ready", "declaring its ready token")?))
}

/// How long a bridge elsewhere than the supervisor's domain waits, after the exit beacon, for
/// the supervisor's `End` monitor sample (published once the supervisor has written its files,
/// usually a few ms later): its observers then see the run end, not a launch that went away.
const END_SAMPLE_WAIT: Duration = Duration::from_secs(2);

/// The end: say bye; where the supervisor is, wait (bounded) until every other domain has taken
/// the exit beacon and left, so that it is never cut off before it arrives. Meanwhile the monitor
/// still crosses (the supervisor's `End` sample comes after the exit beacon): relayed where the
/// supervisor is; elsewhere the bridge waits for it (at most [`END_SAMPLE_WAIT`]) and
/// republishes it before it leaves.
fn finish(z: &ZenohSide, ports: &Ports, me: &mut Bridge, timeout: Duration) -> Result<LivelinessToken, IpcError> {
    if me.is_supervisor_domain() {
        let bye = z.declare("bye", "saying bye")?;
        let until = Instant::now() + timeout.min(Duration::from_secs(5)).max(END_SAMPLE_WAIT);
        while !me.all_gone() && Instant::now() < until {
            ports.relay_monitor(me, z)?;
            if let Ok(Incoming::Token { what, d, put }) = z.rx.recv_timeout(Duration::from_millis(5)) {
                me.on_token(what, d, put)?;
            }
        }
        std::thread::sleep(LINGER);
        return Ok(bye);
    }
    let until = Instant::now() + END_SAMPLE_WAIT;
    while !me.monitor_ended() {
        let Some(left) = until.checked_duration_since(Instant::now()) else { break };
        match z.rx.recv_timeout(left) {
            Ok(Incoming::Monitor(b)) => {
                if let Some(o) = me.on_remote_monitor(&b) {
                    ports.apply_monitor(o);
                }
            }
            Ok(_) => {}
            Err(_) => break,
        }
    }
    let bye = z.declare("bye", "saying bye")?;
    std::thread::sleep(LINGER);
    Ok(bye)
}

/// Runs domain `--host`'s bridge until the run ends (the exit beacon) or a domain is lost.
pub fn run_bridge(args: &RoleArgs, out: Option<&Path>) -> Result<(), IpcError> {
    let role = format!("bridge {}", args.host.clone().unwrap_or_default());
    let cx = RoleContext::load(&role, args)?;
    let dom = cx.domain.clone().ok_or_else(|| IpcError::Input(format!("{role}: needs --deployment and --host")))?;
    let mut me = Bridge::new(&role, &dom, needed(&cx.sc, &dom));
    let z = ZenohSide::open(&role, &dom, cx.timeout)?;
    let node = cx.node(&format!("bridge-{}", dom.index))?;
    let mut ports = Ports::open(&cx, &node, &role, dom.has_supervisor())?;
    let mut waiter = cx.waiter();
    let _ready = start_up(&cx, &node, &z, &mut ports, &mut me, &mut waiter)?;
    let ws = waitset(&role)?;
    let guards = ports.attach(&ws, &z.wake, &role)?;
    loop {
        z.wake.clear();
        ports.drain()?;
        // from the other domains (first what came during the handshake)
        while let Some(m) = me.next_pending().or_else(|| z.rx.try_recv().ok()) {
            waiter.progressed(false, mono_ns());
            for o in me.on_incoming(m, mono_ns())? {
                ports.apply(o, &mut me, &z, &mut waiter)?;
            }
        }
        // to the other domains
        ports.collect(&mut me, &mut waiter)?;
        if let Some(o) = me.flush() {
            z.put(o)?;
        }
        if let Some(r) = &ports.report_in {
            while let Some(s) = r.receive()? {
                waiter.progressed(r.noticed(), s.send_time_ns);
                z.put(me.on_local_report(&s))?;
            }
        }
        if let Some(b) = &ports.beacon_in {
            while let Some(s) = b.receive()? {
                waiter.progressed(b.noticed(), s.user_header().send_time_ns);
                z.put(me.on_local_beacon(s.user_header(), s.payload()))?;
            }
        }
        ports.relay_monitor(&mut me, &z)?;
        if me.stopping() {
            break;
        }
        if !settle(&ports.inboxes())? {
            waiter.wait(&ws, || me.waiting_for())?;
        }
    }
    let _bye = finish(&z, &ports, &mut me, cx.timeout)?;
    if let Some(out) = out {
        crate::io::output::write_json(&out.join("bridge.json"), &me.stats())?;
    }
    drop(guards);
    z.close();
    Ok(())
}
