//! Bring your own node: the external sensor-node slot of a launch (`launch --external-node I`).
//!
//! The launcher starts every role but sensor-node `I` and writes `<out>/node-I.json`, a
//! [`NodeFile`]: everything a node of any language needs to take sensor `I`'s ports (the
//! launch's prefix and iceoryx2 config, the services with the settings to open them with, the
//! payload layouts, the sensor's neighbours, delays, weights, matrices and gain). The supervisor
//! then waits for that node's ports as for any role's, and scores every estimate it publishes
//! against the reference filter ([`super::referee`]). The protocol is docs/write-a-node.md.
//!
//! The interface is versioned ([`NODE_INTERFACE_VERSION`], the file's `interface_version`): a
//! node checks it and refuses a file of another version instead of misreading it.

use std::mem::{align_of, offset_of, size_of};
use std::path::{Path, PathBuf};

use iceoryx2::node::NodeView;
use iceoryx2::prelude::*;
use nalgebra::Matrix6;
use serde::{Deserialize, Serialize};

use super::payload::*;
use super::services::{ServiceKind, ServiceSpec};
use super::{IpcError, Mode};
use crate::math::filter::gain_times_h_transpose;
use crate::math::model::mat_pow;
use crate::run::scenario::Scenario;

/// The version of the node interface `node-I.json` describes. Raise it whenever a node written
/// for the old files would misread the new ones (a field's meaning, a layout, the protocol).
pub const NODE_INTERFACE_VERSION: u32 = 1;

/// The node file of sensor `i` in the output folder `out`.
pub fn node_file_path(out: &Path, i: usize) -> PathBuf {
    out.join(format!("node-{i}.json"))
}

/// Whether an output-folder entry is a node file of some sensor (`node-<digits>.json`), which
/// a launch removes before it starts (so a node never reads an earlier run's file).
pub fn is_node_file(name: &str) -> bool {
    name.strip_prefix("node-")
        .and_then(|r| r.strip_suffix(".json"))
        .is_some_and(|d| !d.is_empty() && d.bytes().all(|b| b.is_ascii_digit()))
}

/// The external sensors of a launch, checked: each a sensor of the scenario, at most once, and a
/// scenario the interface covers (the fixed-delay protocol with scalar weights, no FDI;
/// `matrix_weights`: the gains carry matrix consensus weights).
pub fn check_external(sc: &Scenario, external: &[usize], matrix_weights: bool) -> Result<(), IpcError> {
    let n = sc.n();
    for (k, &i) in external.iter().enumerate() {
        if i >= n {
            return Err(IpcError::Input(format!(
                "--external-node {i}: the scenario has {n} sensors (0..{})",
                n.saturating_sub(1)
            )));
        }
        if external[..k].contains(&i) {
            return Err(IpcError::Input(format!("--external-node: sensor {i} is given twice")));
        }
    }
    if external.is_empty() {
        return Ok(());
    }
    let unsupported = if !sc.links.is_fixed() {
        Some("a link model (delay variation or drops)")
    } else if sc.fdi.enabled {
        Some("fault detection (--fdi on)")
    } else if matrix_weights || sc.system.matrix_weights.is_some() {
        Some("matrix consensus weights")
    } else {
        None
    };
    match unsupported {
        Some(what) => Err(IpcError::Input(format!(
            "--external-node: node interface {NODE_INTERFACE_VERSION} covers the fixed-delay protocol with scalar weights and no FDI; this run has {what}"
        ))),
        None => Ok(()),
    }
}

/// One service as an external node opens it: the settings every process of the launch opens it
/// with (iceoryx2 refuses an `open` that asks for more than the service has), and which port the
/// node takes.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct NodeService {
    pub name: String,
    /// `subscribe` (a subscriber and a listener) or `publish` (a publisher and a notifier).
    pub port: String,
    /// The payload's `type_name` (a slice payload: of its element, here `f64`).
    pub payload_type: String,
    /// `true`: a slice payload of `payload_type` elements.
    pub slice: bool,
    /// The user header's `type_name`, `()` for none.
    pub user_header_type: String,
    pub max_publishers: usize,
    pub max_subscribers: usize,
    pub max_nodes: usize,
    pub history_size: usize,
    pub subscriber_max_buffer_size: usize,
    pub subscriber_max_borrowed_samples: usize,
    pub safe_overflow: bool,
    /// The event service of the same name: `max_notifiers`, `max_listeners` (its `max_nodes` is
    /// `max_nodes`).
    pub max_notifiers: usize,
    pub max_listeners: usize,
}

/// One field of a payload: its name, byte offset and type (`u32`, `u64`, `f64`, `f64[6]`, ...).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Field {
    pub name: String,
    pub offset: usize,
    pub ty: String,
}

/// A payload's layout (`#[repr(C)]`, little-endian), as `lib/deploy/payload.rs` defines it.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Layout {
    pub type_name: String,
    pub size: usize,
    pub align: usize,
    pub fields: Vec<Field>,
}

/// One incoming link `j -> i`, in the order of the rows of `H_i` and of the beacon's values.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Neighbour {
    pub sensor: usize,
    /// `tau_ij` in steps: step `k` uses `j`'s estimate stamped `k - 1 - tau_ij`.
    pub tau: usize,
    /// `w_ij`.
    pub weight: f64,
    /// `F^(tau_ij + 1)`, row-major (6 rows of 6), exactly the matrix the reference uses.
    pub phi: Vec<[f64; 6]>,
}

/// The sensor's filter, every matrix exact (row-major, f64 as JSON numbers that read back to the
/// same bits).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct NodeFilter {
    /// `F`, the target's transition matrix.
    pub f: Vec<[f64; 6]>,
    /// `w_ii`.
    pub self_weight: f64,
    /// `xhat_0`: the estimate of step 0, and of every stamp `<= 0`.
    pub xhat_0: [f64; 6],
    pub neighbours: Vec<Neighbour>,
    /// `H_i`, one row per neighbour.
    pub h: Vec<[f64; 6]>,
    /// `K_i`, row-major.
    pub k: Vec<[f64; 6]>,
    /// The columns of `K_i H_i^T`, one per neighbour (what the correction multiplies).
    pub kht_columns: Vec<[f64; 6]>,
}

/// `node-I.json`: what an external node needs to serve sensor `I` of a launch.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct NodeFile {
    /// [`NODE_INTERFACE_VERSION`]: a node refuses any other.
    pub interface_version: u32,
    pub sensor: usize,
    pub n_sensors: usize,
    /// The steps of the run (the stop beacon's `step` is the last).
    pub steps: u64,
    pub mode: Mode,
    /// Real time: the tick period, ns; lock-step: 0.
    pub period_ns: u64,
    /// Every wait of the launch gives up after this long without progress.
    pub timeout_s: f64,
    /// The launcher's pid: a node stops when it is gone.
    pub launcher_pid: u32,
    /// The launch's iceoryx2 prefix and the config file that carries it (absolute path).
    pub prefix: String,
    pub iox_config: String,
    /// The iceoryx2 node name to create (the one the Rust node uses).
    pub node_name: String,
    /// Sender ids of the supervisor and the emulator, and the receiver id "all".
    pub supervisor_id: u32,
    pub emulator_id: u32,
    pub all_id: u32,
    /// Where this sensor's measurements are in a step beacon's values: `start .. end`.
    pub beacon_values: [usize; 2],
    /// The reports to send at the end, by `kind` (0 beacon hop, 1 link hop).
    pub report_kinds: [u32; 2],
    pub services: Vec<NodeService>,
    pub payloads: Vec<Layout>,
    pub filter: NodeFilter,
}

/// The launch details a node file carries beside the scenario.
pub struct LaunchFacts<'a> {
    pub mode: Mode,
    pub period_ns: u64,
    pub timeout_s: f64,
    pub prefix: &'a str,
    pub iox_config: &'a Path,
}

fn rows(m: &Matrix6<f64>) -> Vec<[f64; 6]> {
    (0..6).map(|r| std::array::from_fn(|c| m[(r, c)])).collect()
}

fn node_service(spec: &ServiceSpec, port: &str, header: &str, slice: bool) -> NodeService {
    NodeService {
        name: spec.name.clone(),
        port: port.to_string(),
        payload_type: spec.payload.to_string(),
        slice,
        user_header_type: header.to_string(),
        max_publishers: spec.publishers,
        max_subscribers: spec.subscribers,
        max_nodes: spec.nodes,
        history_size: 0,
        subscriber_max_buffer_size: spec.buffer,
        subscriber_max_borrowed_samples: super::services::BORROWED,
        safe_overflow: spec.safe_overflow,
        max_notifiers: spec.publishers,
        max_listeners: spec.subscribers,
    }
}

fn field(name: &str, offset: usize, ty: &str) -> Field {
    Field { name: name.to_string(), offset, ty: ty.to_string() }
}

/// The layouts of the four payloads a node handles.
pub fn layouts() -> Vec<Layout> {
    let head = |seq: usize, send: usize, third: &str| {
        vec![field("step", 0, "u64"), field("sender", 8, "u32"), field(third, 12, "u32"), field("seq", seq, "u64")]
            .into_iter()
            .chain([field("send_time_ns", send, "u64")])
            .collect::<Vec<_>>()
    };
    let mut beacon = head(offset_of!(Beacon, seq), offset_of!(Beacon, send_time_ns), "kind");
    beacon.extend([
        field("tick_time_ns", offset_of!(Beacon, tick_time_ns), "u64"),
        field("n_sensors", offset_of!(Beacon, n_sensors), "u32"),
        field("n_values", offset_of!(Beacon, n_values), "u32"),
    ]);
    let mut estimate = head(offset_of!(Estimate, seq), offset_of!(Estimate, send_time_ns), "receiver");
    estimate.extend([
        field("xhat", offset_of!(Estimate, xhat), "f64[6]"),
        field("fdi_statistic", offset_of!(Estimate, fdi_statistic), "f64"),
        field("fdi_threshold", offset_of!(Estimate, fdi_threshold), "f64"),
        field("degraded", offset_of!(Estimate, degraded), "u32"),
        field("fdi", offset_of!(Estimate, fdi), "u32"),
        field("round", offset_of!(Estimate, round), "u32"),
        field("_pad", offset_of!(Estimate, _pad), "u32"),
        field("peer", offset_of!(Estimate, peer), &format!("f64[{PEER_VALUES}]")),
    ]);
    let mut link = head(offset_of!(LinkSample, seq), offset_of!(LinkSample, send_time_ns), "receiver");
    link.extend([
        field("origin_send_time_ns", offset_of!(LinkSample, origin_send_time_ns), "u64"),
        field("due_time_ns", offset_of!(LinkSample, due_time_ns), "u64"),
        field("tau", offset_of!(LinkSample, tau), "u64"),
        field("xhat", offset_of!(LinkSample, xhat), "f64[6]"),
        field("degraded", offset_of!(LinkSample, degraded), "u32"),
        field("round", offset_of!(LinkSample, round), "u32"),
        field("peer", offset_of!(LinkSample, peer), &format!("f64[{PEER_VALUES}]")),
    ]);
    let mut report = head(offset_of!(Report, seq), offset_of!(Report, send_time_ns), "kind");
    report.extend([
        field("lost", offset_of!(Report, lost), "u64"),
        field("out_of_order", offset_of!(Report, out_of_order), "u64"),
        field("recovered", offset_of!(Report, recovered), "u64"),
        field("interrupted", offset_of!(Report, interrupted), "u64"),
        field("count", offset_of!(Report, count), "u64"),
        field("max_ns", offset_of!(Report, max_ns), "u64"),
        field("hist", offset_of!(Report, hist), &format!("u64[{HIST_BUCKETS}]")),
    ]);
    let layout = |t: &str, size, align, fields| Layout { type_name: t.to_string(), size, align, fields };
    vec![
        layout("delaytrack::Beacon", size_of::<Beacon>(), align_of::<Beacon>(), beacon),
        layout("delaytrack::Estimate", size_of::<Estimate>(), align_of::<Estimate>(), estimate),
        layout("delaytrack::LinkSample", size_of::<LinkSample>(), align_of::<LinkSample>(), link),
        layout("delaytrack::Report", size_of::<Report>(), align_of::<Report>(), report),
    ]
}

/// The filter of sensor `i` as its node file gives it.
fn node_filter(sc: &Scenario, K: &[Matrix6<f64>], i: usize) -> NodeFilter {
    let F = sc.system.F();
    let neighbours = sc
        .system
        .graph
        .neighbors(i)
        .iter()
        .map(|&j| {
            let tau = sc.system.delays.tau(i, j);
            Neighbour { sensor: j, tau, weight: sc.system.W[(i, j)], phi: rows(&mat_pow(&F, tau + 1)) }
        })
        .collect();
    let H = &sc.system.H[i];
    let KHt = gain_times_h_transpose(&K[i], H);
    NodeFilter {
        f: rows(&F),
        self_weight: sc.system.W[(i, i)],
        xhat_0: std::array::from_fn(|a| sc.system.xhat_0[a]),
        neighbours,
        h: (0..H.nrows()).map(|r| std::array::from_fn(|c| H[(r, c)])).collect(),
        k: rows(&K[i]),
        kht_columns: (0..KHt.ncols()).map(|c| std::array::from_fn(|a| KHt[(a, c)])).collect(),
    }
}

/// The node file of sensor `i` (`specs`: the launch's services, sized as every process opens
/// them).
pub fn node_file(sc: &Scenario, K: &[Matrix6<f64>], i: usize, facts: &LaunchFacts, specs: &[ServiceSpec]) -> NodeFile {
    let spec =
        |kind: ServiceKind| specs.iter().find(|s| s.kind == kind).cloned().unwrap_or(ServiceSpec::of(kind, sc.n()));
    let offsets = beacon_offsets((0..sc.n()).map(|s| sc.system.graph.degree(s)));
    NodeFile {
        interface_version: NODE_INTERFACE_VERSION,
        sensor: i,
        n_sensors: sc.n(),
        steps: sc.steps,
        mode: facts.mode,
        period_ns: if facts.mode == Mode::Realtime { facts.period_ns } else { 0 },
        timeout_s: facts.timeout_s,
        launcher_pid: std::process::id(),
        prefix: facts.prefix.to_string(),
        iox_config: facts.iox_config.display().to_string(),
        node_name: format!("sensor-node-{i}"),
        supervisor_id: SUPERVISOR_ID,
        emulator_id: EMULATOR_ID,
        all_id: ALL,
        beacon_values: [offsets[i], offsets[i + 1]],
        report_kinds: [ReportKind::BeaconHop as u32, ReportKind::LinkHop as u32],
        services: vec![
            node_service(&spec(ServiceKind::Beacon), "subscribe", "delaytrack::Beacon", true),
            node_service(&spec(ServiceKind::Link(i)), "subscribe", "()", false),
            node_service(&spec(ServiceKind::Estimate), "publish", "()", false),
            node_service(&spec(ServiceKind::Report), "publish", "()", false),
        ],
        payloads: layouts(),
        filter: node_filter(sc, K, i),
    }
}

/// Writes the node file of every external sensor into `out`.
pub fn write_node_files(
    out: &Path,
    sc: &Scenario,
    K: &[Matrix6<f64>],
    external: &[usize],
    facts: &LaunchFacts,
    specs: &[ServiceSpec],
) -> Result<(), IpcError> {
    for &i in external {
        crate::io::output::write_json(&node_file_path(out, i), &node_file(sc, K, i, facts, specs))?;
    }
    Ok(())
}

/// The launcher's watch on the external sensor-nodes: not its children, so it cannot reap
/// them, but their iceoryx2 nodes tell a killed process (a dead node) from one that ended
/// (its node removed).
pub struct ExternalWatch {
    cfg: Config,
    names: Vec<(usize, String)>,
}

impl ExternalWatch {
    pub fn new(cfg: &Config, external: &[usize]) -> Self {
        ExternalWatch { cfg: cfg.clone(), names: external.iter().map(|&i| (i, format!("sensor-node-{i}"))).collect() }
    }

    /// The failure headline once the node of an external sensor is dead (its process was killed
    /// or crashed), else `None`.
    pub fn poll(&self) -> Option<String> {
        if self.names.is_empty() {
            return None;
        }
        let mut dead = Vec::new();
        let _ = Node::<ipc::Service>::list(&self.cfg, |state| {
            if let NodeState::Dead(v) = &state {
                if let Some(d) = v.details() {
                    dead.push(d.name().as_str().to_string());
                }
            }
            CallbackProgression::Continue
        });
        let (i, name) = self.names.iter().find(|(_, n)| dead.contains(n))?;
        Some(format!(
            "external sensor-node {i} (iceoryx2 node {name}) is gone: its process died without leaving the run (killed or crashed)"
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::run::scenario::Overrides;

    /// The node file's layouts are the payloads' own (`size_of`, `offset_of`), and its matrices
    /// read back from JSON to the same bits the reference filter uses.
    #[test]
    fn node_file_matches_the_payloads_and_round_trips_every_bit() {
        let sc = Scenario::load(None, &Overrides::default()).unwrap();
        let K: Vec<Matrix6<f64>> = (0..sc.n()).map(|i| Matrix6::identity() * (0.1 + i as f64 / 7.0)).collect();
        let facts = LaunchFacts {
            mode: Mode::Lockstep,
            period_ns: 0,
            timeout_s: 10.0,
            prefix: "p_",
            iox_config: Path::new("/c"),
        };
        let specs = ServiceSpec::all(sc.n(), super::super::beacon_values(&sc));
        let f = node_file(&sc, &K, 3, &facts, &specs);
        let back: NodeFile = serde_json::from_str(&serde_json::to_string(&f).unwrap()).unwrap();
        assert_eq!(back, f);
        let bits = |v: &[[f64; 6]]| v.iter().flatten().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&back.filter.kht_columns), bits(&f.filter.kht_columns));
        let est = f.payloads.iter().find(|l| l.type_name == "delaytrack::Estimate").unwrap();
        assert_eq!((est.size, est.align), (size_of::<Estimate>(), 8));
        assert_eq!(est.fields.iter().find(|x| x.name == "xhat").unwrap().offset, 32);
        let link = f.payloads.iter().find(|l| l.type_name == "delaytrack::LinkSample").unwrap();
        // the last field, the peer's message (f64[PEER_VALUES]), ends the payload: no trailing padding
        let last = link.fields.last().unwrap();
        assert_eq!((last.name.as_str(), last.offset + 8 * PEER_VALUES), ("peer", link.size));
        // the neighbours are the graph's, each F^(tau+1) with tau the scenario's delay
        let nb = &f.filter.neighbours;
        assert_eq!(nb.iter().map(|n| n.sensor).collect::<Vec<_>>(), sc.system.graph.neighbors(3).to_vec());
        for n in nb {
            let want = mat_pow(&sc.system.F(), sc.system.delays.tau(3, n.sensor) + 1);
            assert_eq!(n.phi[0][3], want[(0, 3)]);
        }
        assert_eq!(f.beacon_values[1] - f.beacon_values[0], nb.len());
        assert!(is_node_file("node-3.json") && !is_node_file("node-.json") && !is_node_file("node-a.json"));
    }
}
