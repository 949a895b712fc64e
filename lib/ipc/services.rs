//! Service names (a root plus the role of the service) and the one place every service is built,
//! so that every process opens each service with identical settings.
//!
//! Each name carries a publish-subscribe service and an event service of the same name (the
//! event wakes the receivers' WaitSets). Isolation between launches comes from the iceoryx2
//! config prefix, not from the names.

use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::{event, publish_subscribe};

use super::payload::{Beacon, Estimate, LinkSample, Report};
use super::{Ctx, IpcError};

/// How many beacons the supervisor publishes ahead of the slowest collected step (lock-step).
pub const BEACON_WINDOW: u64 = 4;
/// Subscriber queue of the beacon service.
pub const BEACON_BUFFER: usize = 16;
/// Subscriber queue of the estimate service, per publisher.
pub const ESTIMATE_BUFFER: usize = 32;
/// Subscriber queue of a link service.
pub const LINK_BUFFER: usize = 64;
/// Subscriber queue of the report service, per publisher.
pub const REPORT_BUFFER: usize = 8;

/// The names of a deployment's services.
#[derive(Debug, Clone)]
pub struct ServiceNames {
    pub root: String,
}

impl Default for ServiceNames {
    fn default() -> Self {
        ServiceNames { root: "delaytrack".into() }
    }
}

impl ServiceNames {
    /// `<root>/beacon`: supervisor -> sensor-nodes and link emulator, [`Beacon`].
    pub fn beacon(&self) -> String {
        format!("{}/beacon", self.root)
    }
    /// `<root>/estimate`: sensor-nodes -> supervisor and link emulator, [`Estimate`].
    pub fn estimate(&self) -> String {
        format!("{}/estimate", self.root)
    }
    /// `<root>/link/<i>`: link emulator -> sensor-node `i`, [`LinkSample`].
    pub fn link(&self, i: usize) -> String {
        format!("{}/link/{i}", self.root)
    }
    /// `<root>/report`: sensor-nodes and link emulator -> supervisor at the end, [`Report`].
    pub fn report(&self) -> String {
        format!("{}/report", self.root)
    }
}

pub type PubSub<T> = publish_subscribe::PortFactory<ipc::Service, T, ()>;
pub type Event = event::PortFactory<ipc::Service>;

fn name(role: &str, s: &str) -> Result<ServiceName, IpcError> {
    ServiceName::new(s).ctx(role, &format!("naming service {s}"))
}

fn event(
    node: &Node<ipc::Service>,
    role: &str,
    s: &str,
    notifiers: usize,
    listeners: usize,
    nodes: usize,
) -> Result<Event, IpcError> {
    node.service_builder(&name(role, s)?)
        .event()
        .max_notifiers(notifiers)
        .max_listeners(listeners)
        .max_nodes(nodes)
        .open_or_create()
        .ctx(role, &format!("opening event service {s}"))
}

/// Beacon service for `n` sensors.
pub fn beacon(
    node: &Node<ipc::Service>,
    role: &str,
    names: &ServiceNames,
    n: usize,
) -> Result<(PubSub<Beacon>, Event), IpcError> {
    let s = names.beacon();
    let ps = node
        .service_builder(&name(role, &s)?)
        .publish_subscribe::<Beacon>()
        .max_publishers(1)
        .max_subscribers(n + 1)
        .max_nodes(n + 3)
        .history_size(0)
        .subscriber_max_buffer_size(BEACON_BUFFER)
        .subscriber_max_borrowed_samples(2)
        .enable_safe_overflow(false)
        .open_or_create()
        .ctx(role, &format!("opening publish-subscribe service {s}"))?;
    Ok((ps, event(node, role, &s, 1, n + 1, n + 3)?))
}

/// Estimate service for `n` sensors.
pub fn estimate(
    node: &Node<ipc::Service>,
    role: &str,
    names: &ServiceNames,
    n: usize,
) -> Result<(PubSub<Estimate>, Event), IpcError> {
    let s = names.estimate();
    let ps = node
        .service_builder(&name(role, &s)?)
        .publish_subscribe::<Estimate>()
        .max_publishers(n)
        .max_subscribers(2)
        .max_nodes(n + 3)
        .history_size(0)
        .subscriber_max_buffer_size(ESTIMATE_BUFFER)
        .subscriber_max_borrowed_samples(2)
        .enable_safe_overflow(false)
        .open_or_create()
        .ctx(role, &format!("opening publish-subscribe service {s}"))?;
    Ok((ps, event(node, role, &s, n, 2, n + 3)?))
}

/// Link service towards sensor `i`.
pub fn link(
    node: &Node<ipc::Service>,
    role: &str,
    names: &ServiceNames,
    n: usize,
    i: usize,
) -> Result<(PubSub<LinkSample>, Event), IpcError> {
    let s = names.link(i);
    let ps = node
        .service_builder(&name(role, &s)?)
        .publish_subscribe::<LinkSample>()
        .max_publishers(1)
        .max_subscribers(1)
        .max_nodes(n + 3)
        .history_size(0)
        .subscriber_max_buffer_size(LINK_BUFFER)
        .subscriber_max_borrowed_samples(2)
        .enable_safe_overflow(false)
        .open_or_create()
        .ctx(role, &format!("opening publish-subscribe service {s}"))?;
    Ok((ps, event(node, role, &s, 1, 1, n + 3)?))
}

/// Report service for `n` sensors and the emulator.
pub fn report(
    node: &Node<ipc::Service>,
    role: &str,
    names: &ServiceNames,
    n: usize,
) -> Result<(PubSub<Report>, Event), IpcError> {
    let s = names.report();
    let ps = node
        .service_builder(&name(role, &s)?)
        .publish_subscribe::<Report>()
        .max_publishers(n + 1)
        .max_subscribers(1)
        .max_nodes(n + 3)
        .history_size(0)
        .subscriber_max_buffer_size(REPORT_BUFFER)
        .subscriber_max_borrowed_samples(2)
        .enable_safe_overflow(false)
        .open_or_create()
        .ctx(role, &format!("opening publish-subscribe service {s}"))?;
    Ok((ps, event(node, role, &s, n + 1, 1, n + 3)?))
}

/// A publisher that never overwrites and never blocks for long: when a receiver's queue stays
/// full for `timeout`, the send fails (and the process stops with an error) instead of dropping.
pub fn publisher<T: std::fmt::Debug + ZeroCopySend>(
    ps: &PubSub<T>,
    role: &str,
    what: &str,
    timeout: std::time::Duration,
) -> Result<iceoryx2::port::publisher::Publisher<ipc::Service, T, ()>, IpcError> {
    use iceoryx2::port::{BackpressureAction, BackpressureInfo};
    ps.publisher_builder()
        .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
        .set_backpressure_handler(move |info: &BackpressureInfo| {
            if info.elapsed_time > timeout {
                BackpressureAction::DiscardDataAndFail
            } else {
                BackpressureAction::Retry
            }
        })
        .create()
        .ctx(role, &format!("creating the {what} publisher"))
}
