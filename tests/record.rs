//! MCAP recordings (`simulate --record`, `launch --record`) read back with the `mcap` crate, a
//! reader independent of the writer (Foxglove's SDK): the channels and schemas are those
//! documented in docs/conventions.md, every channel has one message per step with increasing
//! log times, and the estimates and the truth decoded from the file are those of
//! `estimates.csv` and `truth.csv`, bit for bit; the MSE is recomputed from the CSV files.

use std::collections::BTreeMap;
use std::path::Path;
use std::process::Command;

use foxglove::Decode;

#[path = "common/bin_dir.rs"]
mod bin_dir;
use bin_dir::foreign_supervisor_bin_dir;

fn delaytrack() -> Command {
    Command::new(env!("CARGO_BIN_EXE_delaytrack"))
}

/// One channel of a recording: its schema name and encoding, its message encoding, and every
/// message as (log time, data), in file order.
#[derive(Default)]
struct Topic {
    schema: (String, String),
    encoding: String,
    messages: Vec<(u64, Vec<u8>)>,
}

/// Reads a recording to its end, and checks it is a whole MCAP file: every record parses, and
/// its summary section (written last, when the file is closed) is there and counts the
/// messages read, channel by channel.
fn read_mcap(path: &Path) -> BTreeMap<String, Topic> {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut topics: BTreeMap<String, Topic> = BTreeMap::new();
    let mut per_channel: BTreeMap<u16, u64> = BTreeMap::new();
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap_or_else(|e| panic!("{}: unreadable past a point: {e}", path.display()));
        *per_channel.entry(m.channel.id).or_default() += 1;
        let t = topics.entry(m.channel.topic.clone()).or_default();
        let s = m.channel.schema.as_ref().expect("every channel has a schema");
        t.schema = (s.name.clone(), s.encoding.clone());
        t.encoding = m.channel.message_encoding.clone();
        t.messages.push((m.log_time, m.data.into_owned()));
    }
    let summary = mcap::Summary::read(&bytes)
        .unwrap_or_else(|e| panic!("{}: summary: {e}", path.display()))
        .unwrap_or_else(|| panic!("{}: no summary section (not closed)", path.display()));
    let stats = summary.stats.unwrap_or_else(|| panic!("{}: no statistics", path.display()));
    assert_eq!(stats.message_count, per_channel.values().sum::<u64>(), "{}: messages", path.display());
    let counted: BTreeMap<u16, u64> =
        stats.channel_message_counts.iter().map(|(c, n)| (*c, *n)).filter(|(_, n)| *n > 0).collect();
    assert_eq!(counted, per_channel, "{}: messages per channel", path.display());
    topics
}

/// The rows of a CSV file of numbers (header skipped), parsed as `f64` (the files hold the
/// shortest round-trip form, so the parse is the written value).
fn csv_rows(path: &Path) -> Vec<Vec<f64>> {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    text.lines().skip(1).map(|l| l.split(',').map(|v| v.parse().unwrap()).collect()).collect()
}

fn json(data: &[u8]) -> serde_json::Value {
    serde_json::from_slice(data).unwrap()
}

fn floats(v: &serde_json::Value) -> Vec<f64> {
    v.as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect()
}

fn bits(v: &[f64]) -> Vec<u64> {
    v.iter().map(|x| x.to_bits()).collect()
}

/// The documented channels: topic -> (schema name, schema encoding, message encoding).
fn documented() -> BTreeMap<&'static str, (&'static str, &'static str, &'static str)> {
    BTreeMap::from([
        ("/scene", ("foxglove.SceneUpdate", "protobuf", "protobuf")),
        ("/truth", ("delaytrack.State", "jsonschema", "json")),
        ("/estimates", ("delaytrack.Estimates", "jsonschema", "json")),
        ("/errors", ("delaytrack.Errors", "jsonschema", "json")),
        ("/mse", ("delaytrack.Mse", "jsonschema", "json")),
        ("/latency", ("delaytrack.Latency", "jsonschema", "json")),
        ("/links", ("delaytrack.LinkTime", "jsonschema", "json")),
    ])
}

/// Checks a recording of `trial` against the CSV files of `out`: channels, counts, times, and
/// the values. Returns the FDI states seen (`/errors`).
fn check_recording(rec: &BTreeMap<String, Topic>, out: &Path, trial: f64, steps: usize, n: usize, lockstep: bool) {
    let doc = documented();
    for (topic, t) in rec {
        let (name, schema_enc, enc) = doc.get(topic.as_str()).unwrap_or_else(|| panic!("undocumented channel {topic}"));
        assert_eq!((t.schema.0.as_str(), t.schema.1.as_str(), t.encoding.as_str()), (*name, *schema_enc, *enc));
        if topic == "/links" {
            // one message per link sample, not per step: check_links
            continue;
        }
        let want = if topic == "/latency" { steps } else { steps + 1 };
        assert_eq!(t.messages.len(), want, "{topic}: messages");
        assert!(t.messages.windows(2).all(|w| w[0].0 < w[1].0), "{topic}: log times do not increase");
        if lockstep {
            // the step time k T, T = 0.1 s in the paper scenario
            let first = steps + 1 - want;
            for (k, (time, _)) in t.messages.iter().enumerate() {
                assert_eq!(*time, ((k + first) as f64 * 0.1 * 1e9).round() as u64, "{topic}: log time of step {k}");
            }
        }
    }
    let truth: Vec<Vec<f64>> = csv_rows(&out.join("truth.csv")).into_iter().filter(|r| r[0] == trial).collect();
    let est: Vec<Vec<f64>> = csv_rows(&out.join("estimates.csv")).into_iter().filter(|r| r[0] == trial).collect();
    assert_eq!((truth.len(), est.len()), (steps + 1, (steps + 1) * n));
    for k in 0..=steps {
        let x = json(&rec["/truth"].messages[k].1);
        assert_eq!(x["step"].as_u64(), Some(k as u64));
        assert_eq!(bits(&floats(&x["x"])), bits(&truth[k][2..]), "truth of step {k}");
        let e = json(&rec["/estimates"].messages[k].1);
        let xhat = e["xhat"].as_array().unwrap();
        assert_eq!(xhat.len(), n);
        let mut sq = 0.0;
        for (i, xi) in xhat.iter().enumerate() {
            let row = &est[k * n + i];
            assert_eq!((row[1], row[2]), (k as f64, i as f64));
            assert_eq!(bits(&floats(xi)), bits(&row[3..]), "estimate of sensor {i}, step {k}");
            sq += (0..6).map(|c| (row[3 + c] - truth[k][2 + c]).powi(2)).sum::<f64>();
        }
        let mse = json(&rec["/mse"].messages[k].1)["mse"].as_f64().unwrap();
        let want = sq / (6 * n) as f64;
        assert!((mse - want).abs() <= 1e-12 * want.abs().max(1e-300), "mse of step {k}: {mse} vs {want}");
        let errs = floats(&json(&rec["/errors"].messages[k].1)["sq_err"]);
        let mean = errs.iter().sum::<f64>() / n as f64;
        assert!((mean - want).abs() <= 1e-12 * want.abs().max(1e-300), "sq_err of step {k}");
        // the scene's target is the truth, and it shows every estimate
        let scene = foxglove::messages::SceneUpdate::decode(rec["/scene"].messages[k].1.as_slice()).unwrap();
        let target = scene.entities.iter().find(|e| e.id == "target").expect("a target entity");
        let p = target.spheres[0].pose.unwrap().position.unwrap();
        assert_eq!(bits(&[p.x, p.y, p.z]), bits(&truth[k][2..5]), "scene target of step {k}");
        let shown = scene.entities.iter().find(|e| e.id == "estimates").expect("an estimates entity");
        assert_eq!(shown.spheres.len(), n);
        // every estimate's error ellipsoid, centred on it, the same ellipsoids every step
        let ell = scene.entities.iter().find(|e| e.id == "ellipsoids").expect("an ellipsoids entity");
        assert_eq!(ell.spheres.len(), n);
        for (i, s) in ell.spheres.iter().enumerate() {
            let c = s.pose.unwrap().position.unwrap();
            assert_eq!(bits(&[c.x, c.y, c.z]), bits(&est[k * n + i][3..6]), "ellipsoid of sensor {i}, step {k}");
        }
        let first = ellipsoids(&rec["/scene"].messages[0].1);
        assert_eq!(ellipsoids(&rec["/scene"].messages[k].1), first, "the ellipsoids of step {k}");
    }
    let net = rec["/scene"].messages.iter().filter(|(_, d)| {
        let s = foxglove::messages::SceneUpdate::decode(d.as_slice()).unwrap();
        s.entities.iter().any(|e| e.id == "network" && e.spheres.len() == n && !e.lines.is_empty())
    });
    assert_eq!(net.count(), steps / 64 + 1, "the network at step 0 and every 64 steps");
}

/// The error ellipsoids of a `/scene` message: per sensor the covariance they draw,
/// `R diag((d / 6)^2) R^T` with `d` the diameters along the ellipsoid's axes (semi-axes
/// `3 sqrt(lambda)`) and `R` the rotation of its orientation quaternion, computed here from the
/// quaternion's components (not with the writer's nalgebra).
fn ellipsoids(scene: &[u8]) -> Vec<[[f64; 3]; 3]> {
    let scene = foxglove::messages::SceneUpdate::decode(scene).unwrap();
    let e = scene.entities.iter().find(|e| e.id == "ellipsoids").expect("an ellipsoids entity");
    e.spheres
        .iter()
        .map(|s| {
            let q = s.pose.unwrap().orientation.unwrap();
            let norm = (q.x * q.x + q.y * q.y + q.z * q.z + q.w * q.w).sqrt();
            assert!((norm - 1.0).abs() < 1e-9, "orientation not a unit quaternion: {norm}");
            let (x, y, z, w) = (q.x, q.y, q.z, q.w);
            let r = [
                [1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - z * w), 2.0 * (x * z + y * w)],
                [2.0 * (x * y + z * w), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - x * w)],
                [2.0 * (x * z - y * w), 2.0 * (y * z + x * w), 1.0 - 2.0 * (x * x + y * y)],
            ];
            let d = s.size.unwrap();
            let l = [d.x, d.y, d.z].map(|d| (d / 6.0).powi(2));
            let mut p = [[0.0; 3]; 3];
            for (a, row) in p.iter_mut().enumerate() {
                for (b, v) in row.iter_mut().enumerate() {
                    *v = (0..3).map(|c| r[a][c] * l[c] * r[b][c]).sum();
                }
            }
            p
        })
        .collect()
}

/// A run's `scenario.json`: its sampling period `T` and the delay `tau_ij` of every directed
/// link `j -> i`, keyed `(i, j)`.
fn links_of(out: &Path) -> (f64, BTreeMap<(u64, u64), u64>) {
    let s: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("scenario.json")).unwrap()).unwrap();
    let mut taus = BTreeMap::new();
    for e in s["edges"].as_array().unwrap() {
        let (a, b) = (e[0].as_u64().unwrap(), e[1].as_u64().unwrap());
        for (i, j) in [(a, b), (b, a)] {
            taus.insert((i, j), s["delays"][i as usize][j as usize].as_u64().unwrap());
        }
    }
    (s["T"].as_f64().unwrap(), taus)
}

/// The number of link samples a run of `steps` steps uses: stamps `m <= 0` are `xhat_0` and
/// never travel, stamp `m` on a link of delay `tau` is used at step `m + 1 + tau <= steps`, so
/// the link carries the stamps `1..=steps - 1 - tau` (none when `tau >= steps - 1`).
fn samples_used(taus: &BTreeMap<(u64, u64), u64>, steps: u64) -> u64 {
    taus.values().map(|&tau| steps.saturating_sub(1 + tau)).sum()
}

/// `/links` of a fixed-delay launch of `steps` steps: one message per link sample a step used,
/// every stamp `1..=steps - 1 - tau` of every link exactly once with the link's `tau`, its three
/// clock readings in order (sent <= released <= read), log times in file order; returned as
/// (log time, message) for the caller's clock checks.
fn check_links(rec: &BTreeMap<String, Topic>, out: &Path, steps: u64) -> Vec<(u64, serde_json::Value)> {
    let (_, taus) = links_of(out);
    let links: Vec<(u64, serde_json::Value)> = rec["/links"].messages.iter().map(|(t, d)| (*t, json(d))).collect();
    assert_eq!(links.len() as u64, samples_used(&taus, steps), "one /links message per link sample used");
    assert!(links.windows(2).all(|w| w[0].0 <= w[1].0), "/links: log times decrease");
    let mut stamps: BTreeMap<(u64, u64), Vec<u64>> = BTreeMap::new();
    for (_, m) in &links {
        let u = |k: &str| m[k].as_u64().unwrap_or_else(|| panic!("{k} of {m}"));
        let (i, j, step) = (u("to"), u("from"), u("step"));
        let tau = *taus.get(&(i, j)).unwrap_or_else(|| panic!("a sample on {j} -> {i}, not a link: {m}"));
        assert_eq!(u("tau"), tau, "{m}");
        assert_eq!(u("arrival_step"), step + 1 + tau, "{m}");
        let (s, r, d) = (u("send_ns"), u("release_ns"), u("read_ns"));
        assert!(s > 0 && s <= r && r <= d, "sent {s}, released {r}, read {d}: {m}");
        assert_eq!(m["latency_us"].as_f64().unwrap(), (d - s) as f64 / 1e3, "{m}");
        stamps.entry((i, j)).or_default().push(step);
    }
    for (link, tau) in &taus {
        let mut got = stamps.remove(link).unwrap_or_default();
        got.sort_unstable();
        let want: Vec<u64> = (1..=steps.saturating_sub(1 + tau)).collect();
        assert_eq!(got, want, "the stamps of link {} -> {}", link.1, link.0);
    }
    links
}

/// `/links` of a lock-step launch against the supervisor's own record of every estimate
/// (`/latency`, written by another process from the estimates it received): a sample's send time
/// is its sender's publish time of the estimate of its stamp `m`, bit for bit; the step that uses
/// it is `tau_ij + 1` steps after its stamp, `tau_ij` from `scenario.json` (its log time, in
/// steps, minus its stamp); and the receiving node had read it before it published the estimate
/// of that step (`read_ns` before the receiver's send time of step `m + 1 + tau_ij`).
fn check_links_against_latency(rec: &BTreeMap<String, Topic>, out: &Path, steps: u64) {
    let (period, taus) = links_of(out);
    // sent[k][i]: sensor i's publish time of its estimate of step k (k = 1..=steps)
    let mut sent: Vec<Vec<u64>> = vec![Vec::new()];
    for (_, d) in &rec["/latency"].messages {
        let m = json(d);
        assert_eq!(m["step"].as_u64(), Some(sent.len() as u64));
        sent.push(m["send_ns"].as_array().unwrap().iter().map(|v| v.as_u64().unwrap()).collect());
    }
    assert_eq!(sent.len() as u64, steps + 1);
    for (time, m) in rec["/links"].messages.iter().map(|(t, d)| (*t, json(d))) {
        let u = |k: &str| m[k].as_u64().unwrap();
        let (stamp, i, j) = (u("step"), u("to") as usize, u("from") as usize);
        let tau = taus[&(i as u64, j as u64)];
        let used = (time as f64 / (period * 1e9)).round() as u64;
        assert_eq!(used, stamp + tau + 1, "used at step {used}, stamp {stamp}, the link's delay {tau}: {m}");
        assert_eq!(u("send_ns"), sent[stamp as usize][j], "the send time is not the sender's of step {stamp}: {m}");
        assert!(u("read_ns") <= sent[used as usize][i], "read after the receiver's step {used}: {m}");
    }
}

/// The FDI states of every step of a recording, `fdi[k][i]`.
fn fdi_states(rec: &BTreeMap<String, Topic>) -> Vec<Vec<String>> {
    rec["/errors"]
        .messages
        .iter()
        .map(|(_, d)| json(d)["fdi"].as_array().unwrap().iter().map(|s| s.as_str().unwrap().to_string()).collect())
        .collect()
}

/// `simulate --record --record-trial 2` of three trials with a fault and FDI: the recording holds
/// trial 2 (not trial 0) as `estimates.csv` and `truth.csv` have it, bit for bit, and its FDI
/// states are those of `fdi.csv` (isolated exactly where flagged).
#[test]
fn simulate_recording_holds_the_chosen_trial_bit_for_bit() {
    let dir = tempfile::tempdir().unwrap();
    let (out, file) = (dir.path().join("out"), dir.path().join("run.mcap"));
    // the FDI test is armed after its warm-up of 300 steps
    let steps = 500;
    let o = delaytrack()
        .args(["simulate", "--quiet", "--steps", &steps.to_string(), "--trials", "3", "--record-trial", "2"])
        .args(["--fault", "bias:2:350:2.5", "--fdi", "on", "--record"])
        .arg(&file)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let rec = read_mcap(&file);
    let topics: Vec<&str> = rec.keys().map(String::as_str).collect();
    assert_eq!(topics, ["/errors", "/estimates", "/mse", "/scene", "/truth"], "simulate records no latency");
    check_recording(&rec, &out, 2.0, steps, 6, true);
    let fdi = fdi_states(&rec);
    let rows: Vec<Vec<f64>> = csv_rows(&out.join("fdi.csv")).into_iter().filter(|r| r[0] == 2.0).collect();
    assert_eq!(rows.len(), steps * 6);
    for r in &rows {
        let want = if r[5] == 1.0 { "isolated" } else { "clear" };
        assert_eq!(fdi[r[1] as usize][r[2] as usize], want, "fdi of sensor {} at step {}", r[2], r[1]);
    }
    assert!(fdi.iter().flatten().any(|s| s == "isolated"), "the fault was never isolated");
    assert!(fdi[0].iter().all(|s| s == "off"), "step 0 has no test");
}

/// `--record-trial` past the trials is refused with a message naming it, and writes no file.
#[test]
fn simulate_refuses_a_recorded_trial_it_does_not_run() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("run.mcap");
    let o = delaytrack()
        .args(["simulate", "--quiet", "--steps", "10", "--trials", "2", "--record-trial", "2", "--record"])
        .arg(&file)
        .arg("--out")
        .arg(dir.path().join("out"))
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("--record-trial 2") && err.contains("2 trial(s)"), "{err}");
    assert!(!file.exists());
}

/// `launch --record`: the recorder in the supervisor's row-writer thread is an observer, the
/// launch still verifies byte-identical with the in-process run; the recording holds trial 0 as
/// the launch's files have it, bit for bit, every estimate's hop (received after sent), and on
/// `/links` every link sample a step used (sent <= released <= read), at its step time.
#[test]
fn launch_recording_matches_the_launch_files_and_it_still_verifies() {
    let dir = tempfile::tempdir().unwrap();
    let (out, file) = (dir.path().join("out"), dir.path().join("launch.mcap"));
    let steps = 400;
    let o = delaytrack()
        .args(["launch", "--quiet", "--json", "--steps", &steps.to_string(), "--record"])
        .arg(&file)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{stdout}\n{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_str(stdout.trim()).unwrap();
    let lj: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("launch.json")).unwrap()).unwrap();
    assert_eq!(lj["verification"]["identical"], true, "{v}");
    let rec = read_mcap(&file);
    assert_eq!(rec.len(), 7, "every channel, /latency and /links included");
    check_recording(&rec, &out, 0.0, steps, 6, true);
    // lock-step: a sample's log time is the step time of the step that uses it
    let (period, _) = links_of(&out);
    for (time, m) in check_links(&rec, &out, steps as u64) {
        assert_eq!(time, (m["arrival_step"].as_f64().unwrap() * period * 1e9).round() as u64, "{m}");
    }
    check_links_against_latency(&rec, &out, steps as u64);
    assert!(!out.join("link-times").exists(), "the nodes' link-time files were left");
    for (k, (_, d)) in rec["/latency"].messages.iter().enumerate() {
        let m = json(d);
        assert_eq!(m["step"].as_u64(), Some(k as u64 + 1));
        let (s, r) = (m["send_ns"].as_array().unwrap(), m["recv_ns"].as_array().unwrap());
        assert_eq!((s.len(), r.len()), (6, 6));
        for (s, r) in s.iter().zip(r) {
            let (s, r) = (s.as_u64().unwrap(), r.as_u64().unwrap());
            assert!(s > 0 && r >= s, "step {}: sent {s}, received {r}", k + 1);
        }
    }
}

/// `launch --foxglove ADDR` checks the address before any process starts: a malformed one is
/// refused (exit 2) naming it and what is wrong; a good one in a build without the feature is
/// refused with the command that builds it.
#[test]
fn launch_refuses_a_foxglove_address_it_cannot_serve() {
    let dir = tempfile::tempdir().unwrap();
    let mut cases = vec![("8765", "no port"), ("localhost:http", "not a number"), (":8765", "no host")];
    if !cfg!(feature = "foxglove") {
        cases.push(("127.0.0.1:0", "--features foxglove"));
    }
    for (addr, why) in cases {
        let o = delaytrack()
            .args(["launch", "--quiet", "--steps", "10", "--foxglove", addr, "--out"])
            .arg(dir.path().join("out"))
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{addr}: {err}");
        assert!(err.contains(&format!("--foxglove {addr}")) || err.contains("--foxglove:"), "{addr}: {err}");
        assert!(err.contains(why), "{addr}: {err}");
        assert!(!dir.path().join("out/launch.json").exists(), "{addr}: a launch started");
    }
}

/// `simulate --record` of a small network (`--delays uniform:3:5`): every sensor's error
/// ellipsoid on `/scene` draws its predicted steady-state position error covariance, computed
/// here another way: the fixed point of `Sigma = A Sigma A^T + B B^T` of the dense augmented noise
/// system (by doubling, not the writer's impulse-response sum), its 3 x 3 position block,
/// against the covariance rebuilt from the ellipsoid's quaternion and diameters; each semi-axis
/// is 3 sqrt of an eigenvalue of that block.
#[test]
fn recorded_ellipsoids_are_the_dense_lyapunov_position_covariances() {
    use delaytrack::math::gain::GainsFile;
    use delaytrack::math::prediction::MsePredictor;
    use delaytrack::run::scenario::{Overrides, Scenario};
    let dir = tempfile::tempdir().unwrap();
    let (out, file) = (dir.path().join("out"), dir.path().join("run.mcap"));
    let o = delaytrack()
        .args(["simulate", "--quiet", "--steps", "20", "--trials", "1", "--delays", "uniform:3:5", "--record"])
        .arg(&file)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let scene = read_mcap(&file)["/scene"].messages[0].1.clone();
    let drawn = ellipsoids(&scene);
    let scene = foxglove::messages::SceneUpdate::decode(scene.as_slice()).unwrap();
    let spheres = &scene.entities.iter().find(|e| e.id == "ellipsoids").expect("an ellipsoids entity").spheres;
    let sc = Scenario::load(None, &Overrides { delays: Some("uniform:3:5".parse().unwrap()), ..Default::default() })
        .unwrap();
    // the gains the run used: scenario.json's `gains` (K_i), read as a gains file
    let resolved: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("scenario.json")).unwrap()).unwrap();
    let text = serde_json::json!({ "method": "file", "gains": resolved["gains"] }).to_string();
    let (_, gains) = GainsFile::parse(&text, "gains.json", sc.n()).unwrap();
    let (a, b, rows) = MsePredictor::new(&sc.system).unwrap().augmented_system(&gains).unwrap();
    let (mut sigma, mut a_pow) = (&b * b.transpose(), a.clone());
    for _ in 0..40 {
        sigma = &sigma + &a_pow * &sigma * a_pow.transpose();
        a_pow = &a_pow * &a_pow;
    }
    assert!(a_pow.norm() < 1e-12, "the doubling has not converged: |A^(2^40)| = {}", a_pow.norm());
    assert_eq!(drawn.len(), sc.n());
    for (i, (&r, d)) in rows.iter().zip(&drawn).enumerate() {
        let want = nalgebra::Matrix3::from_fn(|u, v| sigma[(r + u, r + v)]);
        let got = nalgebra::Matrix3::from_fn(|u, v| d[u][v]);
        assert!((got - want).norm() <= 1e-9 * want.norm(), "sensor {i}: drawn {got} vs dense Lyapunov {want}");
        // the diameters are 2 * 3 sqrt of the block's eigenvalues (sorted: the axes' order is free)
        let mut want_d: Vec<f64> =
            nalgebra::SymmetricEigen::new(want).eigenvalues.iter().map(|l| 6.0 * l.sqrt()).collect();
        let size = spheres[i].size.unwrap();
        let mut got_d = vec![size.x, size.y, size.z];
        want_d.sort_by(f64::total_cmp);
        got_d.sort_by(f64::total_cmp);
        for (g, w) in got_d.iter().zip(&want_d) {
            assert!(*w > 0.0 && (g - w).abs() <= 1e-9 * w, "sensor {i}: diameters {got_d:?} vs {want_d:?}");
        }
    }
}

/// The nanoseconds since the Unix epoch now (`CLOCK_REALTIME`, the log time of a real-time
/// recording).
fn wall_ns() -> u64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_nanos() as u64
}

/// A real-time `launch --record` (200 ticks of 2 ms): the log times are the real clock, every
/// channel's increase, and all of them lie between the test's clock readings before and after
/// the launch; steps 1 to 200 span at least 199 periods and at most the run's wall time
/// (`summary.json`) with 20 ms to spare; `/links` holds every link sample a step used, read
/// while the run went, each released by the emulator at least `tau_ij` periods after its send.
#[test]
fn realtime_launch_recording_runs_on_the_real_clock() {
    let dir = tempfile::tempdir().unwrap();
    let (out, file) = (dir.path().join("out"), dir.path().join("rt.mcap"));
    let steps = 200;
    let t0 = wall_ns();
    let o = delaytrack()
        .args(["launch", "--quiet", "--mode", "realtime", "--period-ms", "2", "--max-late-ticks", "100%"])
        .args(["--steps", &steps.to_string(), "--record"])
        .arg(&file)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    let t1 = wall_ns();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let rec = read_mcap(&file);
    assert_eq!(rec.len(), 7, "every channel, /latency and /links included");
    check_recording(&rec, &out, 0.0, steps, 6, false);
    for (topic, t) in &rec {
        assert!(t.messages.iter().all(|(time, _)| (t0..=t1).contains(time)), "{topic}: a log time off the run");
    }
    let s: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("summary.json")).unwrap()).unwrap();
    let wall = (s["wall_s"].as_f64().unwrap() * 1e9) as u64;
    let mse = &rec["/mse"].messages;
    // step 0 is stamped when the supervisor starts (before the start-up handshake), steps
    // 1..=200 each at the end of its tick
    let span = mse[steps].0 - mse[1].0;
    assert!(span >= 199 * 2_000_000, "steps 1..=200, 2 ms apart, in {span} ns");
    assert!(span <= wall + 20_000_000, "the steps span {span} ns, the run {wall} ns");
    let links = check_links(&rec, &out, steps as u64);
    // real time: the emulator holds a sample tau_ij periods after its send time
    for (_, m) in &links {
        let u = |k: &str| m[k].as_u64().unwrap();
        assert!(u("release_ns") - u("send_ns") >= u("tau") * 2_000_000, "released before tau periods: {m}");
    }
    let (first, last) = (links[0].0, links[links.len() - 1].0);
    assert!(first >= mse[0].0 && last <= t1, "links read from {first} to {last}, steps from {}", mse[0].0);
}

/// The launcher and every child of a launch started by a test, killed by pid and reaped when the
/// test ends (also when it fails).
struct Running {
    child: Option<std::process::Child>,
    out: std::path::PathBuf,
}

impl Running {
    /// `(name, pid)` of every child that `launch.json` names so far.
    fn children(&self) -> Vec<(String, i32)> {
        let Ok(t) = std::fs::read_to_string(self.out.join("launch.json")) else { return Vec::new() };
        let v: serde_json::Value = serde_json::from_str(&t).unwrap_or_default();
        let name_pid =
            |c: &serde_json::Value| (c["name"].as_str().unwrap_or("").to_string(), c["pid"].as_i64().unwrap_or(0));
        v["children"]
            .as_array()
            .map(|a| a.iter().map(name_pid).map(|(n, p)| (n, p as i32)).collect())
            .unwrap_or_default()
    }
}

impl Drop for Running {
    fn drop(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
            for (_, pid) in self.children().into_iter().filter(|&(_, p)| p > 0) {
                // SAFETY: kill(2) on a pid our (now dead) launcher started.
                unsafe { libc::kill(pid, libc::SIGKILL) };
            }
        }
    }
}

/// A recording launch that fails: sensor-node 2 killed by pid (SIGKILL) mid-run. The launch
/// exits non-zero naming it, and its recording is a whole MCAP file (the reader reads it to its
/// end without an error) with the steps up to the failure, in increasing log times, and the
/// link samples that the nodes read before it; no link-time file is left.
#[test]
fn failed_launch_leaves_a_recording_the_reader_opens() {
    use std::time::{Duration, Instant};
    let dir = tempfile::tempdir().unwrap();
    let (out, file) = (dir.path().join("out"), dir.path().join("failed.mcap"));
    let child = delaytrack()
        .args(["launch", "--quiet", "--mode", "realtime", "--period-ms", "2", "--max-late-ticks", "100%"])
        .args(["--steps", "30000", "--record"])
        .arg(&file)
        .arg("--out")
        .arg(&out)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let mut l = Running { child: Some(child), out: out.clone() };
    let t0 = Instant::now();
    let victim = loop {
        let est = std::fs::metadata(out.join("estimates.csv")).map(|m| m.len()).unwrap_or(0);
        if let Some((_, pid)) = l.children().into_iter().find(|(n, _)| n == "sensor-node 2") {
            if est > 4096 {
                break pid;
            }
        }
        assert!(t0.elapsed() < Duration::from_secs(120), "the launch did not get going");
        std::thread::sleep(Duration::from_millis(20));
    };
    // a second of steps in the recording
    std::thread::sleep(Duration::from_millis(1000));
    // SAFETY: the pid of a child of our launcher (it runs until the exit beacon of a 60 s run).
    unsafe { libc::kill(victim, libc::SIGKILL) };
    let mut c = l.child.take().unwrap();
    let t1 = Instant::now();
    while c.try_wait().unwrap().is_none() {
        if t1.elapsed() > Duration::from_secs(60) {
            l.child = Some(c);
            panic!("the launch did not end within 60 s of the kill");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let o = c.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "{err}");
    assert!(err.contains(&format!("sensor-node 2 (pid {victim})")), "{err}");
    let rec = read_mcap(&file);
    let scene = &rec["/scene"].messages;
    assert!(scene.len() > 100 && scene.len() < 30001, "{} steps recorded", scene.len());
    for (topic, t) in &rec {
        assert!(t.messages.windows(2).all(|w| w[0].0 <= w[1].0), "{topic}: log times decrease");
    }
    for (k, (_, d)) in rec["/truth"].messages.iter().enumerate() {
        assert_eq!(json(d)["step"].as_u64(), Some(k as u64), "the steps recorded are 0, 1, ...");
    }
    let links = &rec["/links"].messages;
    assert!(!links.is_empty(), "no link sample recorded");
    for (_, d) in links {
        let m = json(d);
        let u = |k: &str| m[k].as_u64().unwrap();
        assert!(u("send_ns") <= u("release_ns") && u("release_ns") <= u("read_ns"), "{m}");
    }
    assert!(!out.join("link-times").exists(), "the nodes' link-time files were left");
}

/// A lock-step recording launch that fails its byte-for-byte comparison (its supervisor ran
/// another seed): it exits 3 naming the files that differ, and its recording is still whole
/// (read to its end, summary included) and complete: every channel, every step, as the
/// launch's own files have them bit for bit, and every link sample of the run on `/links`.
#[test]
fn a_launch_that_fails_its_comparison_exits_3_and_leaves_a_whole_recording() {
    let dir = tempfile::tempdir().unwrap();
    let (out, file) = (dir.path().join("out"), dir.path().join("different.mcap"));
    let bin = foreign_supervisor_bin_dir(dir.path());
    let steps = 300;
    let o = delaytrack()
        .args(["launch", "--quiet", "--steps", &steps.to_string(), "--bin-dir"])
        .arg(&bin)
        .arg("--record")
        .arg(&file)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(3), "{err}");
    assert!(err.contains("differ from the in-process run: estimates.csv"), "{err}");
    let lj: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("launch.json")).unwrap()).unwrap();
    assert_eq!(lj["verification"]["identical"], false, "{lj}");
    let rec = read_mcap(&file);
    assert_eq!(rec.len(), 7, "every channel, /latency and /links included");
    // the recording is the run's (the foreign supervisor's files), not the in-process run's
    check_recording(&rec, &out, 0.0, steps, 6, true);
    check_links(&rec, &out, steps as u64);
    check_links_against_latency(&rec, &out, steps as u64);
    assert!(!out.join("link-times").exists(), "the nodes' link-time files were left");
}
