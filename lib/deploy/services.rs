//! The deployment's services, defined once in one table ([`ServiceSpec::of`]), and the two kinds
//! of port a role holds: an [`Outbox`] (publisher + notifier) and an [`Inbox`] (subscriber +
//! listener, attachable to a WaitSet as one unit).
//!
//! Each service name carries a publish-subscribe service and an event service of the same name
//! (the event wakes the receivers' WaitSets). Every process opens a service with the settings of
//! the table, so `open` never fails on a mismatch. Isolation between launches comes from the
//! iceoryx2 config prefix, not from the names.

use std::fmt::Debug;
use std::time::Duration;

use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;
use iceoryx2::service::port_factory::publisher::PortFactoryPublisher;
use iceoryx2::service::port_factory::{event, publish_subscribe};
use iceoryx2_bb_posix::file_descriptor::{FileDescriptor, FileDescriptorBased};
use iceoryx2_bb_posix::file_descriptor_set::SynchronousMultiplexing;

use super::payload::{Beacon, Estimate, LinkSample, Monitor, MonitorSensor, Report};
use super::{Ctx, IpcError};

/// Every service name starts with this.
pub const ROOT: &str = "delaytrack";

/// Node slots of every service beyond the deployment's own processes, so that observers (the
/// `iox2` CLI, a Python client, `delaytrack watch`) can open a service while a launch runs.
pub const SPARE_NODES: usize = 8;

/// Subscribers (and listeners) the monitor service admits: every one is an external observer.
pub const MONITOR_SUBSCRIBERS: usize = 8;

/// How many beacons the supervisor published ahead of the slowest collected step before the
/// look-ahead was sized from the delays ([`lockstep_window`]); still the least it allows.
pub const BEACON_WINDOW: u64 = 4;

/// The supervisor's lock-step beacon look-ahead: how many steps past the slowest collected step
/// the sensor-nodes may run. A link of delay `tau` lets its receiver run `tau + 1` steps ahead of
/// its sender, so nodes drift apart by up to the largest delay plus one; the look-ahead allows
/// that (`max_tau + 2`), within what the queues hold: the beacon queue (its buffer less 2) and
/// each node's link queue, which carries up to `look-ahead` samples of each of its `max_degree`
/// neighbours.
pub fn lockstep_window(n: usize, max_tau: usize, max_degree: usize) -> u64 {
    let beacon = ServiceSpec::of(ServiceKind::Beacon, n).buffer - 2;
    let link = ServiceSpec::of(ServiceKind::Link(0), n).buffer / max_degree.max(1);
    let estimate = ServiceSpec::of(ServiceKind::Estimate, n).buffer - 2;
    ((max_tau + 2).min(beacon).min(link).min(estimate) as u64).max(BEACON_WINDOW)
}

/// The most steps of look-ahead the queues carry when every sensor-node publishes `rounds`
/// samples a step (a peer of the literature, one per consensus round): a sender's estimate
/// queue (its buffer less 2) and a receiver's link queue over its `max_degree` neighbours hold
/// `rounds` samples of each step; at least 1.
pub fn rounds_window(n: usize, max_degree: usize, rounds: usize) -> u64 {
    let r = rounds.max(1);
    let link = ServiceSpec::of(ServiceKind::Link(0), n).buffer / (max_degree.max(1) * r);
    let estimate = (ServiceSpec::of(ServiceKind::Estimate, n).buffer - 2) / r;
    (link.min(estimate) as u64).max(1)
}

/// One service of the deployment: its name, the payload it carries and its port counts.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ServiceSpec {
    pub kind: ServiceKind,
    pub name: String,
    /// The payload's `type_name` (of the slice element for a slice payload).
    pub payload: &'static str,
    /// Bytes of a sample of `slice_len` elements (with its user header, for a slice payload).
    pub payload_size: usize,
    /// A slice payload's most elements, which its publisher reserves (`initial_max_slice_len`):
    /// beacon `sum_i |N_i|` measurement values ([`ServiceSpec::with_values`]), monitor `N`
    /// sensors; 0 for a fixed-size payload.
    pub slice_len: usize,
    pub publishers: usize,
    pub subscribers: usize,
    /// Subscriber queue length.
    pub buffer: usize,
    /// Subscribers of the deployment's own processes, which must exist before the first beacon
    /// (the rest of `subscribers` are slots for observers).
    pub own_subscribers: usize,
    /// A full subscriber queue loses its oldest sample instead of holding the publisher back.
    pub safe_overflow: bool,
    /// Node slots: every deployment process plus [`SPARE_NODES`].
    pub nodes: usize,
}

/// The services of a deployment of `n` sensors.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ServiceKind {
    /// Supervisor -> every sensor-node and the link emulator, [`Beacon`] header, `[f64]`.
    Beacon,
    /// Sensor-nodes -> supervisor and link emulator, [`Estimate`].
    Estimate,
    /// Link emulator -> sensor-node `i`, [`LinkSample`].
    Link(usize),
    /// Sensor-nodes and link emulator -> supervisor at the end, [`Report`].
    Report,
    /// Supervisor -> observers, [`Monitor`] header, `[MonitorSensor]` (safe overflow: observers
    /// never slow the run).
    Monitor,
}

impl ServiceSpec {
    /// The table: every service of a deployment of `n` sensors (`n + 2` processes). The beacon's
    /// slice is sized by [`ServiceSpec::with_values`].
    pub fn of(kind: ServiceKind, n: usize) -> ServiceSpec {
        use std::mem::size_of;
        let nodes = n + 2 + SPARE_NODES;
        let (name, payload, payload_size, publishers, subscribers, buffer) = match kind {
            ServiceKind::Beacon => ("beacon".to_string(), "f64", size_of::<Beacon>(), 1, n + 1, 16),
            ServiceKind::Estimate => ("estimate".to_string(), "delaytrack::Estimate", size_of::<Estimate>(), n, 2, 32),
            ServiceKind::Link(i) => (format!("link/{i}"), "delaytrack::LinkSample", size_of::<LinkSample>(), 1, 1, 64),
            ServiceKind::Report => ("report".to_string(), "delaytrack::Report", size_of::<Report>(), n + 1, 1, 8),
            ServiceKind::Monitor => {
                let size = size_of::<Monitor>() + n * size_of::<MonitorSensor>();
                ("monitor".to_string(), "delaytrack::MonitorSensor", size, 1, MONITOR_SUBSCRIBERS, 128)
            }
        };
        let slice_len = if kind == ServiceKind::Monitor { n } else { 0 };
        let (own_subscribers, safe_overflow) = match kind {
            ServiceKind::Monitor => (0, true),
            _ => (subscribers, false),
        };
        ServiceSpec {
            kind,
            name: format!("{ROOT}/{name}"),
            payload,
            payload_size,
            slice_len,
            publishers,
            subscribers,
            buffer,
            own_subscribers,
            safe_overflow,
            nodes,
        }
    }

    /// The beacon sized for `values` measurement values per step (`sum_i |N_i|`); any other
    /// service unchanged.
    pub fn with_values(self, values: usize) -> ServiceSpec {
        match self.kind {
            ServiceKind::Beacon => ServiceSpec {
                slice_len: values,
                payload_size: std::mem::size_of::<Beacon>() + values * std::mem::size_of::<f64>(),
                ..self
            },
            _ => self,
        }
    }

    /// What an observer asks of the monitor service: one node, subscriber and listener slot of
    /// its own, whatever the size of the launch (`open` checks only that the service offers at
    /// least this).
    pub fn monitor_for_observer() -> ServiceSpec {
        ServiceSpec { nodes: 1, publishers: 1, subscribers: 1, ..Self::of(ServiceKind::Monitor, 0) }
    }

    /// Every service of a deployment of `n` sensors and `values` measurement values per step.
    pub fn all(n: usize, values: usize) -> Vec<ServiceSpec> {
        let mut v = vec![Self::of(ServiceKind::Beacon, n).with_values(values), Self::of(ServiceKind::Estimate, n)];
        v.extend((0..n).map(|i| Self::of(ServiceKind::Link(i), n)));
        v.push(Self::of(ServiceKind::Report, n));
        v.push(Self::of(ServiceKind::Monitor, n));
        v
    }

    /// Upper estimate of the shared memory the service's data segments take: every publisher
    /// holds samples for each subscriber's queue, its borrowed samples and one loan.
    pub fn shm_bytes(&self) -> u64 {
        let samples = self.subscribers * (self.buffer + BORROWED) + 2;
        (self.publishers * samples * (self.payload_size + 64)) as u64 + 64 * 1024
    }
}

/// The error of a hot-path call; the message is only formatted when the call failed (every
/// send, receive, notify and drain ran `format!` before, even on success: a heap allocation per
/// sample, visible in the deployment's profile).
fn fail<E: std::fmt::Debug + Send + Sync + 'static>(role: &str, e: E, what: impl FnOnce() -> String) -> IpcError {
    IpcError::iceoryx(role, what(), e)
}

/// Samples a subscriber may hold at once.
pub const BORROWED: usize = 2;

type PubSubBuilder<T, H> = iceoryx2::service::builder::publish_subscribe::Builder<T, H, ipc::Service>;

type PublisherBuilder<'a, T, H> = PortFactoryPublisher<'a, ipc::Service, T, H>;

/// A payload type of a service: a fixed-size `#[repr(C)]` struct, or a slice `[E]` of them
/// (iceoryx2 opens the two kinds through different methods).
pub trait Payload: Debug + IceoryxSend + 'static {
    /// Opens, or with `create` opens or creates, the service `b` describes.
    fn open_service<H: Header>(b: PubSubBuilder<Self, H>, create: bool) -> Result<PubSub<Self, H>, String>;
    /// A publisher that reserves samples of `slice_len` elements (a slice payload; a fixed-size
    /// payload has its size).
    fn reserve<H: Header>(b: PublisherBuilder<'_, Self, H>, slice_len: usize) -> PublisherBuilder<'_, Self, H>;
}

impl<T: Debug + ZeroCopySend + 'static> Payload for T {
    fn reserve<H: Header>(b: PublisherBuilder<'_, T, H>, _: usize) -> PublisherBuilder<'_, T, H> {
        b
    }

    fn open_service<H: Header>(b: PubSubBuilder<T, H>, create: bool) -> Result<PubSub<T, H>, String> {
        if create {
            b.open_or_create().map_err(|e| format!("{e:?}"))
        } else {
            b.open().map_err(|e| format!("{e:?}"))
        }
    }
}

impl<E: Debug + ZeroCopySend + 'static> Payload for [E] {
    fn reserve<H: Header>(b: PublisherBuilder<'_, [E], H>, slice_len: usize) -> PublisherBuilder<'_, [E], H> {
        b.initial_max_slice_len(slice_len)
    }

    fn open_service<H: Header>(b: PubSubBuilder<[E], H>, create: bool) -> Result<PubSub<[E], H>, String> {
        if create {
            b.open_or_create().map_err(|e| format!("{e:?}"))
        } else {
            b.open().map_err(|e| format!("{e:?}"))
        }
    }
}
/// A user header type of a service (`()` for none).
pub trait Header: Debug + ZeroCopySend + 'static {}
impl<H: Debug + ZeroCopySend + 'static> Header for H {}

pub type PubSub<T, H = ()> = publish_subscribe::PortFactory<ipc::Service, T, H>;
pub type Event = event::PortFactory<ipc::Service>;

/// Opens (or creates) the publish-subscribe and event services of `spec`, payload `T`, user
/// header `H`.
pub fn open<T: Payload + ?Sized, H: Header>(
    node: &Node<ipc::Service>,
    role: &str,
    spec: &ServiceSpec,
) -> Result<(PubSub<T, H>, Event), IpcError> {
    open_as(node, role, spec, true)
}

/// Opens the services of `spec` only if they exist (an observer never creates a service).
pub fn open_existing<T: Payload + ?Sized, H: Header>(
    node: &Node<ipc::Service>,
    role: &str,
    spec: &ServiceSpec,
) -> Result<(PubSub<T, H>, Event), IpcError> {
    open_as(node, role, spec, false)
}

fn open_as<T: Payload + ?Sized, H: Header>(
    node: &Node<ipc::Service>,
    role: &str,
    spec: &ServiceSpec,
    create: bool,
) -> Result<(PubSub<T, H>, Event), IpcError> {
    let s = &spec.name;
    let name = ServiceName::new(s).ctx(role, &format!("naming service {s}"))?;
    let ps = node
        .service_builder(&name)
        .publish_subscribe::<T>()
        .user_header::<H>()
        .max_publishers(spec.publishers)
        .max_subscribers(spec.subscribers)
        .max_nodes(spec.nodes)
        .history_size(0)
        .subscriber_max_buffer_size(spec.buffer)
        .subscriber_max_borrowed_samples(BORROWED)
        .enable_safe_overflow(spec.safe_overflow);
    let what = format!("opening publish-subscribe service {s}");
    let ps = T::open_service(ps, create).ctx(role, &what)?;
    let ev = node
        .service_builder(&name)
        .event()
        .max_notifiers(spec.publishers)
        .max_listeners(spec.subscribers)
        .max_nodes(spec.nodes);
    let what = format!("opening event service {s}");
    let ev = if create { ev.open_or_create().ctx(role, &what)? } else { ev.open().ctx(role, &what)? };
    Ok((ps, ev))
}

/// Publisher + notifier of one service. [`Outbox::send`] never overwrites and never blocks for
/// long: when a receiver's queue stays full for the role's timeout, the send fails (and the
/// process stops with an error) instead of dropping a sample.
pub struct Outbox<T: Payload + ?Sized, H: Header = ()> {
    publisher: Publisher<ipc::Service, T, H>,
    notifier: Notifier<ipc::Service>,
    service: String,
    role: String,
    _factory: (PubSub<T, H>, Event),
}

/// How a publisher meets a full receiver queue.
#[derive(Clone, Copy)]
enum Backpressure {
    /// Retry for up to the timeout, then fail the send.
    Reliable(Duration),
    /// Drop the oldest sample (safe-overflow services only).
    Lossy,
}

impl<T: Payload + ?Sized, H: Header> Outbox<T, H> {
    fn build(node: &Node<ipc::Service>, role: &str, spec: &ServiceSpec, bp: Backpressure) -> Result<Self, IpcError> {
        use iceoryx2::port::{BackpressureAction, BackpressureInfo};
        debug_assert!(
            matches!(bp, Backpressure::Reliable(_)) || spec.safe_overflow,
            "{} has no safe overflow",
            spec.name
        );
        let (ps, ev) = open::<T, H>(node, role, spec)?;
        let b = match bp {
            Backpressure::Reliable(timeout) => ps
                .publisher_builder()
                .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
                .set_backpressure_handler(move |info: &BackpressureInfo| {
                    if info.elapsed_time > timeout {
                        BackpressureAction::DiscardDataAndFail
                    } else {
                        BackpressureAction::Retry
                    }
                }),
            Backpressure::Lossy => ps.publisher_builder().backpressure_strategy(BackpressureStrategy::DiscardData),
        };
        let publisher =
            T::reserve(b, spec.slice_len).create().ctx(role, &format!("creating the publisher of {}", spec.name))?;
        let notifier = ev.notifier_builder().create().ctx(role, &format!("creating the notifier of {}", spec.name))?;
        Ok(Outbox { publisher, notifier, service: spec.name.clone(), role: role.to_string(), _factory: (ps, ev) })
    }

    /// The outbox of a reliable service (a slice payload's publisher reserves
    /// [`ServiceSpec::slice_len`] elements a sample).
    pub fn open(
        node: &Node<ipc::Service>,
        role: &str,
        spec: &ServiceSpec,
        timeout: Duration,
    ) -> Result<Self, IpcError> {
        Self::build(node, role, spec, Backpressure::Reliable(timeout))
    }

    /// The outbox of a safe-overflow service ([`ServiceSpec::safe_overflow`]): a send never
    /// waits for a receiver; a full queue loses its oldest sample.
    pub fn open_lossy(node: &Node<ipc::Service>, role: &str, spec: &ServiceSpec) -> Result<Self, IpcError> {
        Self::build(node, role, spec, Backpressure::Lossy)
    }

    fn failed<E: Debug + Send + Sync + 'static>(&self, what: &'static str) -> impl FnOnce(E) -> IpcError + '_ {
        move |e| fail(&self.role, e, || format!("{what} {}", self.service))
    }

    /// Wakes every listener of the service (once per batch of sends).
    pub fn notify(&self) -> Result<(), IpcError> {
        self.notifier.notify().map_err(self.failed("notifying")).map(|_| ())
    }
}

impl<T: Debug + ZeroCopySend + 'static> Outbox<T> {
    /// Publishes a copy of `msg` (no notification yet: see [`Outbox::notify`]).
    pub fn send(&self, msg: T) -> Result<(), IpcError> {
        self.publisher.send_copy(msg).map_err(self.failed("publishing on")).map(|_| ())
    }

    /// Publishes `msg` written in place (for large payloads).
    pub fn send_with(&self, msg: T) -> Result<(), IpcError> {
        let s = self.publisher.loan_uninit().map_err(self.failed("loaning a sample of"))?;
        s.write_payload(msg).send().map_err(self.failed("publishing on")).map(|_| ())
    }

    /// Sends and notifies.
    pub fn publish(&self, msg: T) -> Result<(), IpcError> {
        self.send(msg)?;
        self.notify()
    }
}

/// The outbox of a slice payload with a user header.
impl<E: Debug + Copy + ZeroCopySend + 'static, H: Header + Default> Outbox<[E], H> {
    /// Publishes `head` and a copy of `values`, written in place (no notification yet).
    pub fn send_slice(&self, head: H, values: &[E]) -> Result<(), IpcError> {
        let mut s = self.publisher.loan_slice_uninit(values.len()).map_err(self.failed("loaning a sample of"))?;
        *s.user_header_mut() = head;
        s.write_from_slice(values).send().map_err(self.failed("publishing on")).map(|_| ())
    }
}

/// Subscriber + listener of one service. It implements [`FileDescriptorBased`], so a WaitSet
/// attaches the inbox itself (`waitset.attach_notification(&inbox)`).
pub struct Inbox<T: Payload + ?Sized, H: Header = ()> {
    subscriber: Subscriber<ipc::Service, T, H>,
    listener: Listener<ipc::Service>,
    /// A drain consumed a notification since the inbox was last found empty.
    noticed: std::cell::Cell<bool>,
    service: String,
    role: String,
    _factory: (PubSub<T, H>, Event),
}

impl<T: Payload + ?Sized, H: Header> Debug for Inbox<T, H> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Inbox({})", self.service)
    }
}

impl<T: Payload + ?Sized, H: Header> Inbox<T, H> {
    pub fn open(node: &Node<ipc::Service>, role: &str, spec: &ServiceSpec) -> Result<Self, IpcError> {
        Self::from_services(open::<T, H>(node, role, spec)?, role, spec)
    }

    /// The inbox of an existing service (an observer's: it never creates the service).
    pub fn open_existing(node: &Node<ipc::Service>, role: &str, spec: &ServiceSpec) -> Result<Self, IpcError> {
        Self::from_services(open_existing::<T, H>(node, role, spec)?, role, spec)
    }

    fn from_services((ps, ev): (PubSub<T, H>, Event), role: &str, spec: &ServiceSpec) -> Result<Self, IpcError> {
        let subscriber = ps
            .subscriber_builder()
            .buffer_size(spec.buffer)
            .create()
            .ctx(role, &format!("creating the subscriber of {}", spec.name))?;
        let listener = ev.listener_builder().create().ctx(role, &format!("creating the listener of {}", spec.name))?;
        Ok(Inbox {
            subscriber,
            listener,
            noticed: std::cell::Cell::new(false),
            service: spec.name.clone(),
            role: role.to_string(),
            _factory: (ps, ev),
        })
    }

    /// Consumes every pending notification (the listener's fd is level-triggered); returns how
    /// many there were.
    pub fn drain(&self) -> Result<usize, IpcError> {
        let mut n = 0;
        self.listener
            .try_wait(|_| n += 1)
            .map_err(|e| fail(&self.role, e, || format!("draining the listener of {}", self.service)))?;
        if n > 0 {
            self.noticed.set(true);
        }
        Ok(n)
    }

    /// Whether the samples now in the inbox came with a notification (a drain consumed one since
    /// the inbox was last found empty).
    pub fn noticed(&self) -> bool {
        self.noticed.get()
    }

    /// What a receive returned: an empty inbox clears [`Inbox::noticed`].
    fn received<S, E: Debug + Send + Sync + 'static>(&self, r: Result<Option<S>, E>) -> Result<Option<S>, IpcError> {
        let s = r.map_err(|e| fail(&self.role, e, || format!("receiving from {}", self.service)))?;
        if s.is_none() {
            self.noticed.set(false);
        }
        Ok(s)
    }
}

impl<T: Debug + ZeroCopySend + 'static> Inbox<T> {
    /// The next sample, if any.
    pub fn receive(&self) -> Result<Option<Sample<ipc::Service, T, ()>>, IpcError> {
        self.received(self.subscriber.receive())
    }
}

impl<E: Debug + ZeroCopySend + 'static, H: Header> Inbox<[E], H> {
    /// The next sample, if any (its `user_header()` and its `payload()` slice).
    pub fn receive(&self) -> Result<Option<Sample<ipc::Service, [E], H>>, IpcError> {
        self.received(self.subscriber.receive())
    }
}

impl<T: Payload + ?Sized, H: Header> FileDescriptorBased for Inbox<T, H> {
    fn file_descriptor(&self) -> &FileDescriptor {
        self.listener.file_descriptor()
    }
}

impl<T: Payload + ?Sized, H: Header> SynchronousMultiplexing for Inbox<T, H> {}

/// Drains every inbox; `true` when any drain consumed a notification. Call it right before
/// waiting, and do not wait when it returns `true` (process the inboxes again instead).
///
/// Why: iceoryx2 0.10's event has a race when several notifiers feed one listener (the
/// estimate and report services here). If a notifier sends its wake-up datagram between the
/// listener storing IDLE and emptying its socket in `try_wait`, the state ends NOTIFIED with an
/// empty socket: the sample is there, but every later `notify` sends nothing and the fd never
/// becomes readable until the next `try_wait`. A `try_wait` that suffered the race always counts
/// the intruder's event, so waiting only after a drain that consumed nothing avoids the lost
/// wake-up (measured: docs/deployment.md, "Lost wake-ups").
pub fn settle(inboxes: &[&dyn Drain]) -> Result<bool, IpcError> {
    let mut any = false;
    for i in inboxes {
        any |= i.drain_events()? > 0;
    }
    Ok(any)
}

/// An inbox whose notifications can be drained, whatever its payload.
pub trait Drain {
    fn drain_events(&self) -> Result<usize, IpcError>;
}

impl<T: Payload + ?Sized, H: Header> Drain for Inbox<T, H> {
    fn drain_events(&self) -> Result<usize, IpcError> {
        self.drain()
    }
}

/// Port counts a service must show before the first beacon (a notification sent before a
/// listener exists wakes nobody).
pub fn connected(spec: &ServiceSpec, ps_pubs: usize, ps_subs: usize, notifiers: usize, listeners: usize) -> bool {
    ps_pubs >= spec.publishers
        && notifiers >= spec.publishers
        && ps_subs >= spec.own_subscribers
        && listeners >= spec.own_subscribers
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The service table of docs/deployment.md: counts and buffers per service.
    #[test]
    fn service_table_matches_the_readme() {
        let n = 6;
        let b = ServiceSpec::of(ServiceKind::Beacon, n);
        assert_eq!((b.name.as_str(), b.publishers, b.subscribers, b.buffer), ("delaytrack/beacon", 1, 7, 16));
        let e = ServiceSpec::of(ServiceKind::Estimate, n);
        assert_eq!((e.name.as_str(), e.publishers, e.subscribers, e.buffer), ("delaytrack/estimate", 6, 2, 32));
        let l = ServiceSpec::of(ServiceKind::Link(3), n);
        assert_eq!((l.name.as_str(), l.publishers, l.subscribers, l.buffer), ("delaytrack/link/3", 1, 1, 64));
        let r = ServiceSpec::of(ServiceKind::Report, n);
        assert_eq!((r.name.as_str(), r.publishers, r.subscribers, r.buffer), ("delaytrack/report", 7, 1, 8));
        let m = ServiceSpec::of(ServiceKind::Monitor, n);
        assert_eq!((m.name.as_str(), m.publishers, m.subscribers, m.buffer), ("delaytrack/monitor", 1, 8, 128));
        assert!(m.safe_overflow && m.own_subscribers == 0);
        assert_eq!((ServiceSpec::all(n, 12)[0].slice_len, m.slice_len), (12, n));
        assert!(ServiceSpec::all(n, 12).iter().filter(|s| s.kind != ServiceKind::Monitor).all(|s| !s.safe_overflow));
        assert_eq!(ServiceSpec::all(n, 12).len(), n + 4);
        assert!(ServiceSpec::all(n, 12).iter().all(|s| s.nodes == n + 2 + SPARE_NODES));
    }

    /// The lock-step look-ahead: `max tau + 2` where the queues allow it (a cycle of 6 with
    /// delays up to 20: the beacon queue's 14), never below the old fixed 4; a dense network is
    /// held back by its link queue.
    #[test]
    fn lockstep_window_follows_the_delays_within_the_queues() {
        assert_eq!(lockstep_window(6, 20, 2), 14);
        assert_eq!(lockstep_window(6, 5, 2), 7);
        assert_eq!(lockstep_window(6, 0, 2), BEACON_WINDOW);
        assert_eq!(lockstep_window(20, 20, 10), 6);
    }
}
