//! Recordings and live views for the tools robotics people use (Foxglove, PlotJuggler, rerun,
//! ROS 2's MCAP readers): the channels of a run, written through Foxglove's Rust SDK (the
//! `foxglove` crate) into an MCAP file (`--record FILE.mcap`) and, with the feature `foxglove`,
//! served live over the Foxglove WebSocket protocol (`launch --foxglove`, `watch --foxglove`).
//!
//! One [`Recorder`] owns a Foxglove context and its channels; whichever sinks are attached to
//! the context (an MCAP file, a WebSocket server) get every message. The channels
//! (docs/conventions.md, "Recordings"):
//!
//! | topic | encoding, schema | one message per step `k = 0..=steps` |
//! |---|---|---|
//! | `/scene` | protobuf `foxglove.SceneUpdate` | the target, every sensor's estimate; the network (sensors, links coloured by their delay) at step 0 and every [`NETWORK_EVERY`] steps |
//! | `/truth` | json `delaytrack.State` | `{step, x: [px, py, pz, vx, vy, vz]}` |
//! | `/estimates` | json `delaytrack.Estimates` | `{step, xhat: [[6 numbers] per sensor]}` |
//! | `/errors` | json `delaytrack.Errors` | `{step, sq_err: [per sensor], fdi: ["off"/"clear"/"isolated" per sensor]}` |
//! | `/mse` | json `delaytrack.Mse` | `{step, mse}` (mse.csv's value) |
//! | `/latency` | json `delaytrack.Latency` | launches only, steps `1..=steps`: every estimate's send and receive time |
//! | `/links` | json `delaytrack.LinkTime` | launches only, one per link sample: its send, release and read time (added after the run, [`super::record_merge`]) |
//!
//! With the scenario's predicted steady-state error covariances ([`Network::with_ellipsoids`]),
//! `/scene` also draws every sensor's [`ELLIPSOID_SIGMA`]-sigma position error ellipsoid round
//! its estimate.
//!
//! JSON numbers are written in their shortest round-trip form (serde_json), so an estimate
//! decoded from the file is the `f64` of `estimates.csv`, bit for bit. The log time of a
//! message is its step time `k T` (lock-step and in process) or the real clock (a real-time
//! launch), in ns.

use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use foxglove::messages::{
    line_primitive, Color, LinePrimitive, Point3, Pose, Quaternion, SceneEntity, SceneUpdate, SpherePrimitive,
    TextPrimitive, Timestamp, Vector3,
};
use foxglove::{Channel, Context, McapWriterHandle, RawChannel, Schema};
use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector6};
use serde::Serialize;

use super::output::OutputError;

/// The channels' topics, in the order they are created.
pub const TOPICS: [&str; 6] = [TOPIC_SCENE, TOPIC_TRUTH, TOPIC_ESTIMATES, TOPIC_ERRORS, TOPIC_MSE, TOPIC_LATENCY];
pub const TOPIC_SCENE: &str = "/scene";
pub const TOPIC_TRUTH: &str = "/truth";
pub const TOPIC_ESTIMATES: &str = "/estimates";
pub const TOPIC_ERRORS: &str = "/errors";
pub const TOPIC_MSE: &str = "/mse";
pub const TOPIC_LATENCY: &str = "/latency";
/// The link samples of a launch, merged into its recording after the run.
pub const TOPIC_LINKS: &str = "/links";

/// The error ellipsoids' size in standard deviations: semi-axes `3 sqrt(lambda_k)` of the
/// position covariance's eigenvalues (for a Gaussian error, 97.1 % of the mass: the chi-square
/// of 3 degrees of freedom below 9).
pub const ELLIPSOID_SIGMA: f64 = 3.0;

/// MCAP chunk size of a recording: a writer killed mid-run leaves every chunk written before
/// (a reader recovers them, [`super::record_merge`]).
pub const CHUNK_BYTES: u64 = 32 * 1024;

/// The scene's frame of reference (the scenario's coordinates, m).
pub const FRAME: &str = "world";

/// Steps between two copies of the network in `/scene` (a live viewer that connects late sees
/// it within this many steps).
pub const NETWORK_EVERY: u64 = 64;

/// The network drawn in the scene: sensor positions and the delay of every directed link.
#[derive(Debug, Clone)]
pub struct Network {
    pub positions: Vec<[f64; 3]>,
    /// `(receiver i, sender j, tau_ij)` of every directed link `j -> i`.
    pub links: Vec<(usize, usize, usize)>,
    /// Every sensor's predicted steady-state position error covariance (3 x 3), or empty: no
    /// ellipsoids.
    pub covariances: Vec<Matrix3<f64>>,
}

/// An error ellipsoid as a Foxglove sphere primitive: its diameters along its own axes and the
/// rotation from the world frame to those axes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Ellipsoid {
    pub size: [f64; 3],
    pub orientation: Quaternion,
}

impl Ellipsoid {
    /// The [`ELLIPSOID_SIGMA`]-sigma ellipsoid of the covariance `P`: with `P = R diag(lambda)
    /// R^T` (`R` a rotation, columns the eigenvectors), diameters `2 sigma sqrt(lambda_k)`
    /// along the columns of `R`.
    pub fn of(P: &Matrix3<f64>) -> Ellipsoid {
        let e = nalgebra::SymmetricEigen::new(P.symmetric_part());
        let mut R = e.eigenvectors;
        if R.determinant() < 0.0 {
            R.column_mut(2).neg_mut();
        }
        let q = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(R));
        let size = e.eigenvalues.map(|l| 2.0 * ELLIPSOID_SIGMA * l.max(0.0).sqrt());
        Ellipsoid { size: [size[0], size[1], size[2]], orientation: Quaternion { x: q.i, y: q.j, z: q.k, w: q.w } }
    }
}

/// A sensor's fault detection state at a step.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FdiState {
    /// The sensor runs no fault detection.
    Off,
    /// Its test is below its threshold.
    Clear,
    /// Flagged: its own measurement is isolated.
    Isolated,
}

impl FdiState {
    pub fn as_str(self) -> &'static str {
        match self {
            FdiState::Off => "off",
            FdiState::Clear => "clear",
            FdiState::Isolated => "isolated",
        }
    }
}

/// One step of a run as recorded.
#[derive(Debug, Clone, Copy)]
pub struct Frame<'a> {
    pub step: u64,
    /// Log time, ns ([`step_time_ns`] or the real clock).
    pub time_ns: u64,
    pub truth: &'a Vector6<f64>,
    pub xhat: &'a [Vector6<f64>],
    /// Per sensor (empty: every sensor [`FdiState::Off`]).
    pub fdi: &'a [FdiState],
    /// The step's MSE as the run writes it in `mse.csv`.
    pub mse: f64,
}

/// Every estimate of one step of a launch: its send time at the sensor-node and its receive
/// time at the supervisor (`CLOCK_MONOTONIC` ns, one clock for every process of the machine).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Hop {
    pub send_ns: u64,
    pub recv_ns: u64,
}

/// The log time of step `k` with sampling period `T` seconds (in process and lock-step).
pub fn step_time_ns(k: u64, T: f64) -> u64 {
    (k as f64 * T * 1e9).round() as u64
}

/// The real clock now (`CLOCK_REALTIME`), ns since the Unix epoch.
pub fn wall_clock_ns() -> u64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_nanos() as u64)
}

#[derive(Serialize)]
struct StateMsg<'a> {
    step: u64,
    x: &'a [f64],
}

#[derive(Serialize)]
struct EstimatesMsg<'a> {
    step: u64,
    xhat: Vec<&'a [f64]>,
}

#[derive(Serialize)]
struct ErrorsMsg {
    step: u64,
    sq_err: Vec<f64>,
    fdi: Vec<&'static str>,
}

#[derive(Serialize)]
struct MseMsg {
    step: u64,
    mse: f64,
}

#[derive(Serialize)]
struct LatencyMsg {
    step: u64,
    send_ns: Vec<u64>,
    recv_ns: Vec<u64>,
    latency_us: Vec<f64>,
}

/// The JSON schema of a channel: `{"type": "object", "properties": {...}}`.
pub fn json_schema(name: &str, properties: serde_json::Value) -> Schema {
    let doc = serde_json::json!({ "title": name, "type": "object", "properties": properties });
    Schema::new(name, "jsonschema", doc.to_string().into_bytes())
}

fn numbers() -> serde_json::Value {
    serde_json::json!({ "type": "array", "items": { "type": "number" } })
}

/// The JSON channels: (topic, schema).
fn json_channels() -> [(&'static str, Schema); 5] {
    let step = serde_json::json!({ "type": "integer" });
    let nested = serde_json::json!({ "type": "array", "items": numbers() });
    let strings = serde_json::json!({ "type": "array", "items": { "type": "string" } });
    let ints = serde_json::json!({ "type": "array", "items": { "type": "integer" } });
    [
        (TOPIC_TRUTH, json_schema("delaytrack.State", serde_json::json!({ "step": step, "x": numbers() }))),
        (TOPIC_ESTIMATES, json_schema("delaytrack.Estimates", serde_json::json!({ "step": step, "xhat": nested }))),
        (
            TOPIC_ERRORS,
            json_schema("delaytrack.Errors", serde_json::json!({ "step": step, "sq_err": numbers(), "fdi": strings })),
        ),
        (TOPIC_MSE, json_schema("delaytrack.Mse", serde_json::json!({ "step": step, "mse": { "type": "number" } }))),
        (
            TOPIC_LATENCY,
            json_schema(
                "delaytrack.Latency",
                serde_json::json!({ "step": step, "send_ns": ints, "recv_ns": ints, "latency_us": numbers() }),
            ),
        ),
    ]
}

/// The channels of a run in a Foxglove context of their own, and the MCAP file they are
/// written to when there is one.
pub struct Recorder {
    ctx: Arc<Context>,
    scene: Channel<SceneUpdate>,
    json: Vec<Arc<RawChannel>>,
    network: Network,
    /// The error ellipsoids of the sensors (empty: none).
    ellipsoids: Vec<Ellipsoid>,
    /// The size of the scene's markers (2% of its extent).
    marker: f64,
    mcap: Option<(McapWriterHandle<BufWriter<std::fs::File>>, PathBuf)>,
}

impl Recorder {
    /// The channels for `network`, with no sink yet.
    pub fn new(network: Network) -> Result<Recorder, OutputError> {
        let ctx = Context::new();
        let scene = ctx.channel_builder(TOPIC_SCENE).build::<SceneUpdate>();
        let json = json_channels()
            .into_iter()
            .map(|(topic, schema)| {
                ctx.channel_builder(topic)
                    .message_encoding("json")
                    .schema(schema)
                    .build_raw()
                    .map_err(|e| OutputError::Record { path: PathBuf::from(topic), msg: e.to_string() })
            })
            .collect::<Result<_, _>>()?;
        let extent = extent(&network.positions);
        let ellipsoids = network.covariances.iter().map(Ellipsoid::of).collect();
        Ok(Recorder { ctx, scene, json, network, ellipsoids, marker: 0.02 * extent, mcap: None })
    }

    /// [`Recorder::new`] writing into the MCAP file `path` (created or truncated).
    pub fn to_file(network: Network, path: &Path) -> Result<Recorder, OutputError> {
        let mut r = Recorder::new(network)?;
        let fail = |e: foxglove::FoxgloveError| OutputError::Record { path: path.to_path_buf(), msg: e.to_string() };
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(|e| OutputError::io(dir, e))?;
        }
        let file = std::fs::File::create(path).map_err(|e| OutputError::io(path, e))?;
        // uncompressed: any MCAP reader opens it, and no compression library is built
        let options = foxglove::McapWriteOptions::new()
            .compression(None)
            .chunk_size(Some(CHUNK_BYTES))
            .library(format!("delaytrack {}", env!("CARGO_PKG_VERSION")));
        let handle = r.ctx.mcap_writer_with_options(options).create(BufWriter::new(file)).map_err(fail)?;
        r.mcap = Some((handle, path.to_path_buf()));
        Ok(r)
    }

    /// The Foxglove context of the channels (a WebSocket server attached to it serves them).
    pub fn context(&self) -> &Arc<Context> {
        &self.ctx
    }

    /// Logs one step on every channel but `/latency`.
    pub fn record(&self, f: &Frame) -> Result<(), OutputError> {
        let t = f.time_ns;
        let sq_err: Vec<f64> = f.xhat.iter().map(|xi| (f.truth - xi).norm_squared() / 6.0).collect();
        let fdi: Vec<&'static str> =
            (0..f.xhat.len()).map(|i| f.fdi.get(i).copied().unwrap_or(FdiState::Off).as_str()).collect();
        self.scene.log_with_time(&self.scene_update(f), t);
        self.log_json(1, &StateMsg { step: f.step, x: f.truth.as_slice() }, t)?;
        let xhat = f.xhat.iter().map(|x| x.as_slice()).collect();
        self.log_json(2, &EstimatesMsg { step: f.step, xhat }, t)?;
        self.log_json(3, &ErrorsMsg { step: f.step, sq_err, fdi }, t)?;
        self.log_json(4, &MseMsg { step: f.step, mse: f.mse }, t)
    }

    /// Logs the estimate hops of step `step` on `/latency`.
    pub fn record_latency(&self, step: u64, time_ns: u64, hops: &[Hop]) -> Result<(), OutputError> {
        let msg = LatencyMsg {
            step,
            send_ns: hops.iter().map(|h| h.send_ns).collect(),
            recv_ns: hops.iter().map(|h| h.recv_ns).collect(),
            latency_us: hops.iter().map(|h| h.recv_ns.saturating_sub(h.send_ns) as f64 / 1e3).collect(),
        };
        self.log_json(5, &msg, time_ns)
    }

    /// `TOPICS[index]` (a JSON channel) gets `msg`.
    fn log_json<T: Serialize>(&self, index: usize, msg: &T, time_ns: u64) -> Result<(), OutputError> {
        let bytes = serde_json::to_vec(msg)
            .map_err(|e| OutputError::Record { path: PathBuf::from(TOPICS[index]), msg: e.to_string() })?;
        self.json[index - 1].log_with_meta(&bytes, foxglove::PartialMetadata::with_log_time(time_ns));
        Ok(())
    }

    /// Closes the MCAP file (its summary and index), if there is one.
    pub fn finish(mut self) -> Result<(), OutputError> {
        if let Some((h, path)) = self.mcap.take() {
            let w = h.close().map_err(|e| OutputError::Record { path: path.clone(), msg: e.to_string() })?;
            let file = w.into_inner().map_err(|e| OutputError::io(&path, e.into_error()))?;
            file.sync_all().map_err(|e| OutputError::io(&path, e))?;
        }
        Ok(())
    }

    /// The scene of step `f.step`: the target, the estimates, and the network when it is due.
    fn scene_update(&self, f: &Frame) -> SceneUpdate {
        let ts = Some(Timestamp::new((f.time_ns / 1_000_000_000) as u32, (f.time_ns % 1_000_000_000) as u32));
        let entity =
            |id: &str| SceneEntity { timestamp: ts, frame_id: FRAME.into(), id: id.into(), ..Default::default() };
        let mut target = entity("target");
        target.spheres.push(self.sphere(&f.truth.fixed_rows::<3>(0).into(), 2.0, color(0.9, 0.1, 0.1, 1.0)));
        let mut estimates = entity("estimates");
        for (i, x) in f.xhat.iter().enumerate() {
            let isolated = f.fdi.get(i) == Some(&FdiState::Isolated);
            let c = if isolated { color(1.0, 0.6, 0.0, 0.9) } else { color(0.1, 0.4, 1.0, 0.8) };
            estimates.spheres.push(self.sphere(&x.fixed_rows::<3>(0).into(), 1.0, c));
        }
        let mut entities = vec![target, estimates];
        if !self.ellipsoids.is_empty() {
            let mut e = entity("ellipsoids");
            for (x, el) in f.xhat.iter().zip(&self.ellipsoids) {
                let p =
                    Pose { position: Some(Vector3 { x: x[0], y: x[1], z: x[2] }), orientation: Some(el.orientation) };
                let size = Some(Vector3 { x: el.size[0], y: el.size[1], z: el.size[2] });
                e.spheres.push(SpherePrimitive { pose: Some(p), size, color: Some(color(0.1, 0.4, 1.0, 0.2)) });
            }
            entities.push(e);
        }
        if f.step.is_multiple_of(NETWORK_EVERY) {
            entities.push(self.network_entity(entity("network")));
        }
        SceneUpdate { deletions: Vec::new(), entities }
    }

    fn sphere(&self, p: &nalgebra::Vector3<f64>, scale: f64, c: Color) -> SpherePrimitive {
        let d = self.marker * scale;
        SpherePrimitive { pose: Some(pose(p.x, p.y, p.z)), size: Some(Vector3 { x: d, y: d, z: d }), color: Some(c) }
    }

    /// Sensors (grey spheres, labelled) and links: each directed link `j -> i` is the half of
    /// the segment at its receiver `i`, coloured by `tau_ij` from green (0) to red (the largest).
    fn network_entity(&self, mut e: SceneEntity) -> SceneEntity {
        let net = &self.network;
        for (i, p) in net.positions.iter().enumerate() {
            e.spheres.push(self.sphere(&nalgebra::Vector3::from(*p), 1.5, color(0.6, 0.6, 0.6, 1.0)));
            e.texts.push(TextPrimitive {
                pose: Some(pose(p[0], p[1], p[2] + self.marker * 2.0)),
                billboard: true,
                font_size: 14.0,
                scale_invariant: true,
                color: Some(color(1.0, 1.0, 1.0, 1.0)),
                text: format!("s{i}"),
            });
        }
        let max_tau = net.links.iter().map(|l| l.2).max().unwrap_or(0).max(1) as f64;
        let mut line = LinePrimitive {
            r#type: line_primitive::Type::LineList as i32,
            pose: Some(pose(0.0, 0.0, 0.0)),
            thickness: 3.0,
            scale_invariant: true,
            ..Default::default()
        };
        for &(i, j, tau) in &net.links {
            let (a, b) = (net.positions[i], net.positions[j]);
            let mid = [(a[0] + b[0]) / 2.0, (a[1] + b[1]) / 2.0, (a[2] + b[2]) / 2.0];
            let u = tau as f64 / max_tau;
            for p in [a, mid] {
                line.points.push(Point3 { x: p[0], y: p[1], z: p[2] });
                line.colors.push(color(u, 1.0 - u, 0.1, 1.0));
            }
        }
        e.lines.push(line);
        e
    }
}

fn pose(x: f64, y: f64, z: f64) -> Pose {
    Pose { position: Some(Vector3 { x, y, z }), orientation: Some(Quaternion { x: 0.0, y: 0.0, z: 0.0, w: 1.0 }) }
}

fn color(r: f64, g: f64, b: f64, a: f64) -> Color {
    Color { r, g, b, a }
}

/// The largest distance of the sensors from their centre (1 for fewer than two sensors).
fn extent(p: &[[f64; 3]]) -> f64 {
    let n = p.len().max(1) as f64;
    let c = (0..3).map(|d| p.iter().map(|q| q[d]).sum::<f64>() / n).collect::<Vec<_>>();
    let r = p.iter().map(|q| ((q[0] - c[0]).powi(2) + (q[1] - c[1]).powi(2) + (q[2] - c[2]).powi(2)).sqrt());
    let r = r.fold(0.0, f64::max);
    if r > 0.0 {
        r
    } else {
        1.0
    }
}

/// `--record FILE.mcap` (on `simulate` and `launch`).
#[derive(clap::Args, Clone, Debug, Default)]
pub struct RecordArgs {
    /// Record the run into this MCAP file for Foxglove and other MCAP readers: the 3-D scene, the
    /// truth and every estimate, each sensor's squared error and FDI state, the MSE (and in a
    /// launch every estimate's send and receive time). An extra file: the run's other files are
    /// the same bytes with it.
    #[arg(long, value_name = "FILE.mcap")]
    pub record: Option<PathBuf>,
}

impl Network {
    /// The scenario's sensors and directed links with their delays `tau_ij`.
    pub fn of(sc: &crate::run::scenario::Scenario) -> Network {
        let s = &sc.system;
        let links =
            (0..s.n()).flat_map(|i| s.graph.neighbors(i).iter().map(move |&j| (i, j, s.delays.tau(i, j)))).collect();
        Network { positions: s.positions.clone(), links, covariances: Vec::new() }
    }

    /// With the error ellipsoids of the gains `K`: every sensor's predicted steady-state
    /// position error covariance ([`crate::math::prediction::MsePredictor::error_covariances`]).
    /// Left without them (and says why) where no prediction holds: a link model (drops or
    /// varying delays), matrix consensus weights, the `range` noise model, an unstable loop, or
    /// more than [`ELLIPSOID_MAX_SENSORS`] sensors (the prediction's cost).
    pub fn with_ellipsoids(mut self, sc: &crate::run::scenario::Scenario, K: &[nalgebra::Matrix6<f64>]) -> Network {
        let why = if !sc.links.is_fixed() {
            Some("a link model".to_string())
        } else if sc.system.matrix_weights.is_some() {
            Some("matrix consensus weights".to_string())
        } else if sc.n() > ELLIPSOID_MAX_SENSORS {
            Some(format!("more than {ELLIPSOID_MAX_SENSORS} sensors"))
        } else {
            let P = crate::math::prediction::MsePredictor::new(&sc.system).and_then(|p| p.error_covariances(K));
            match P {
                Ok(P) => {
                    self.covariances = P.iter().map(|Pi| Pi.fixed_view::<3, 3>(0, 0).into_owned()).collect();
                    None
                }
                Err(e) => Some(e.to_string()),
            }
        };
        if let Some(why) = why {
            tracing::info!("recording without error ellipsoids: {why}");
        }
        self
    }
}

/// The largest network whose recording draws error ellipsoids (their prediction runs before the
/// first step: for 32 sensors some tens of milliseconds).
pub const ELLIPSOID_MAX_SENSORS: usize = 32;

impl FdiState {
    /// The state of a filter's test of a step (`None`: no fault detection).
    pub fn of(status: Option<crate::math::fdi::FdiStatus>) -> FdiState {
        match status {
            None => FdiState::Off,
            Some(s) if s.flagged => FdiState::Isolated,
            Some(_) => FdiState::Clear,
        }
    }
}

/// The keys of `scenario.json` the scene needs (the file has more).
#[derive(serde::Deserialize)]
struct ScenarioFile {
    T: f64,
    positions: Vec<[f64; 3]>,
    edges: Vec<[usize; 2]>,
    /// `delays[i][j] = tau_ij`.
    delays: Vec<Vec<usize>>,
}

impl Network {
    /// The network of a run's `scenario.json` and its sampling period `T`.
    pub fn from_scenario_json(path: &Path) -> Result<(Network, f64), OutputError> {
        let text = std::fs::read_to_string(path).map_err(|e| OutputError::io(path, e))?;
        let bad = |msg: String| OutputError::Parse { path: path.display().to_string(), line: 0, msg };
        let s: ScenarioFile = serde_json::from_str(&text).map_err(|e| bad(e.to_string()))?;
        let n = s.positions.len();
        let tau = |i: usize, j: usize| s.delays.get(i).and_then(|r| r.get(j)).copied();
        let mut links = Vec::new();
        for &[a, b] in &s.edges {
            for (i, j) in [(a, b), (b, a)] {
                let t = tau(i, j).filter(|_| i < n && j < n).ok_or_else(|| bad(format!("edge {a}-{b}: no delay")))?;
                links.push((i, j, t));
            }
        }
        Ok((Network { positions: s.positions, links, covariances: Vec::new() }, s.T))
    }
}
