//! A deployment across hosts (`launch --hosts K`: K domains on this machine connected only by
//! Zenoh over 127.0.0.1, each with its own iceoryx2 prefix and root path) against the in-process
//! simulator: the same estimates, byte for byte, for K = 2 and 3 and two placements; a killed
//! domain ends the run naming it; an endpoint in use, an unreachable peer and a bad deployment
//! file are clear start-up errors. Nothing is left in /dev/shm and every process is reaped.
#![cfg(feature = "zenoh")]

use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

#[path = "common/geo64.rs"]
mod geo64;

const STEPS: &str = "400";

fn delaytrack() -> Command {
    Command::new(env!("CARGO_BIN_EXE_delaytrack"))
}

fn json(p: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    serde_json::from_str(&text).unwrap()
}

fn alive(pid: u32) -> bool {
    let st = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok();
    let state = st.and_then(|s| s.rfind(')').and_then(|i| s[i + 1..].trim_start().chars().next()));
    !matches!(state, None | Some('Z' | 'X'))
}

fn kill(pid: u32, sig: i32) {
    // SAFETY: kill(2) on a pid this test started (directly or through its launchers).
    unsafe { libc::kill(pid as libc::pid_t, sig) };
}

/// `simulate --trials 1` and a gains file with the gains it used (shared by the tests).
struct Reference {
    _dir: tempfile::TempDir,
    out: PathBuf,
    gains: PathBuf,
}

fn reference() -> &'static Reference {
    static R: OnceLock<Reference> = OnceLock::new();
    R.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("sim");
        let o = delaytrack()
            .args(["-q", "simulate", "--trials", "1", "--steps", STEPS, "--out"])
            .arg(&out)
            .output()
            .unwrap();
        assert!(o.status.success(), "simulate failed: {}", String::from_utf8_lossy(&o.stderr));
        let sc = json(&out.join("scenario.json"));
        let gains = dir.path().join("gains.json");
        let g = serde_json::json!({ "method": "tuned", "gains": sc["gains"] });
        std::fs::write(&gains, serde_json::to_string(&g).unwrap()).unwrap();
        Reference { _dir: dir, out, gains }
    })
}

/// A `launch --hosts` run; dropping it kills the launcher and every process of every domain it
/// started, by pid.
struct Hosts {
    child: Option<Child>,
    out: PathBuf,
    _dir: tempfile::TempDir,
}

impl Hosts {
    fn start(args: &[&str]) -> Hosts {
        let mut a = vec!["--gains", reference().gains.to_str().unwrap()];
        a.extend(args);
        Self::start_own_gains(&a)
    }

    /// A run that resolves its gains itself (or takes them from `args`).
    fn start_own_gains(args: &[&str]) -> Hosts {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("hosts");
        let child = delaytrack()
            .process_group(0)
            .args(["-q", "launch", "--out"])
            .arg(&out)
            .args(args)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        Hosts { child: Some(child), out, _dir: dir }
    }

    /// Every pid of domain `host` in its launch.json (its launcher and its children).
    fn pids(&self, host: &str) -> Vec<u32> {
        let p = self.out.join(host).join("launch.json");
        let Ok(text) = std::fs::read_to_string(p) else { return vec![] };
        let Ok(j) = serde_json::from_str::<serde_json::Value>(&text) else { return vec![] };
        let mut v = vec![j["launcher_pid"].as_u64().unwrap_or(0) as u32];
        v.extend(j["children"].as_array().into_iter().flatten().filter_map(|c| c["pid"].as_u64()).map(|p| p as u32));
        v
    }

    fn prefix(&self, host: &str) -> Option<String> {
        let text = std::fs::read_to_string(self.out.join(host).join("launch.json")).ok()?;
        serde_json::from_str::<serde_json::Value>(&text).ok()?["prefix"].as_str().map(String::from)
    }

    fn wait(mut self) -> (Output, Hosts) {
        let o = self.child.take().unwrap().wait_with_output().unwrap();
        (o, self)
    }
}

impl Drop for Hosts {
    fn drop(&mut self) {
        let hosts: Vec<String> = (0..4).map(|d| format!("h{d}")).collect();
        let pids: Vec<u32> = hosts.iter().flat_map(|h| self.pids(h)).collect();
        if let Some(mut c) = self.child.take() {
            kill(c.id(), libc::SIGKILL);
            let _ = c.wait();
        }
        for p in pids.into_iter().filter(|&p| p != 0 && alive(p)) {
            kill(p, libc::SIGKILL);
        }
    }
}

fn shm_files(prefix: &str) -> Vec<String> {
    std::fs::read_dir("/dev/shm")
        .map(|d| {
            d.flatten().map(|e| e.file_name().to_string_lossy().to_string()).filter(|n| n.starts_with(prefix)).collect()
        })
        .unwrap_or_default()
}

/// One K-domain run: succeeds, its files are the reference's byte for byte (compared here, and
/// by the launch's own comparison), every domain has its own prefix and root path, and nothing
/// of any domain is left (processes, /dev/shm).
fn same_as_simulate(k: usize, placement: Option<&str>) {
    let ks = k.to_string();
    let mut args = vec!["--hosts", ks.as_str(), "--steps", STEPS];
    if let Some(p) = placement {
        args.extend(["--placement", p]);
    }
    let (o, h) = Hosts::start(&args).wait();
    assert!(o.status.success(), "launch --hosts {k} failed: {}", String::from_utf8_lossy(&o.stderr));
    for f in ["estimates.csv", "truth.csv", "measurements.csv", "mse.csv", "scenario.json"] {
        let a = std::fs::read(h.out.join("h0").join(f)).unwrap();
        let b = std::fs::read(reference().out.join(f)).unwrap();
        assert!(a == b, "{f} of the {k}-domain launch ({placement:?}) differs from simulate --trials 1");
    }
    let hj = json(&h.out.join("hosts.json"));
    assert_eq!(hj["verification"]["identical"], true);
    let doms = hj["domains"].as_array().unwrap();
    assert_eq!(doms.len(), k);
    let prefixes: std::collections::BTreeSet<&str> = doms.iter().map(|d| d["prefix"].as_str().unwrap()).collect();
    let roots: std::collections::BTreeSet<&str> = doms.iter().map(|d| d["root_path"].as_str().unwrap()).collect();
    assert_eq!((prefixes.len(), roots.len()), (k, k), "domains share a prefix or root: {doms:?}");
    // estimates crossed domains in both directions through the bridges
    let bridges = hj["bridges"].as_array().unwrap();
    assert_eq!(bridges.len(), k);
    assert!(bridges.iter().all(|b| b["estimates_in"].as_u64().unwrap() > 0), "{bridges:?}");
    // the start-up clock exchange: one machine, one clock, so the measured offset of the
    // supervisor's domain lies within half the round trip (the reply is stamped between the
    // query and the answer)
    for b in bridges.iter().filter(|b| b["host"] != "h0") {
        let (off, rtt) = (b["clock_offset_ns"].as_i64().unwrap(), b["clock_rtt_ns"].as_i64().unwrap());
        assert!(off.abs() <= rtt / 2 + 1, "offset {off} ns with a round trip of {rtt} ns: {b}");
    }
    assert!(bridges.iter().any(|b| b["host"] == "h0" && b["clock_offset_ns"].is_null()));
    let summary = json(&h.out.join("summary.json"));
    assert_eq!(summary["processes"], 6 + 1 + 2 * k);
    for d in 0..k {
        let host = format!("h{d}");
        for p in h.pids(&host) {
            assert!(!alive(p), "process {p} of {host} still runs");
        }
        let prefix = h.prefix(&host).unwrap();
        assert!(shm_files(&prefix).is_empty(), "{host} left {:?}", shm_files(&prefix));
    }
}

/// Two domains, round-robin (every link crosses) and in halves (two links cross).
#[test]
fn two_domains_match_simulate_byte_for_byte() {
    same_as_simulate(2, None);
    same_as_simulate(2, Some("0,0,0,1,1,1"));
}

/// Three domains, round-robin and uneven.
#[test]
fn three_domains_match_simulate_byte_for_byte() {
    same_as_simulate(3, None);
    same_as_simulate(3, Some("0,1,1,2,2,2"));
}

/// Past the old 32-sensor limit of the fixed payloads (the beacon and the monitor are sized from
/// the scenario): 64 sensors (ipc_config/geo64.toml, local gains) over two domains, lock-step,
/// give the files of `simulate --trials 1` byte for byte, and leave nothing in /dev/shm.
#[test]
fn sixty_four_sensors_over_two_domains_match_simulate() {
    let dir = tempfile::tempdir().unwrap();
    let sim = geo64::simulate(dir.path());
    // 69 processes over two domains, beside the other tests of this file: the default 10 s wait
    // ran out on a loaded 2-core machine (this test is about the bytes)
    let args = ["--hosts", "2", "--scenario", geo64::GEO64, "--steps", geo64::STEPS, "--timeout-s", "30"];
    let (o, h) = Hosts::start_own_gains(&args).wait();
    assert!(o.status.success(), "launch --hosts 2 of 64 sensors failed: {}", String::from_utf8_lossy(&o.stderr));
    for f in ["estimates.csv", "truth.csv", "measurements.csv", "mse.csv", "scenario.json"] {
        let a = std::fs::read(h.out.join("h0").join(f)).unwrap();
        let b = std::fs::read(sim.join(f)).unwrap();
        assert!(a == b, "{f} of the 64-sensor 2-domain launch differs from simulate --trials 1");
    }
    let hj = json(&h.out.join("hosts.json"));
    assert_eq!(hj["verification"]["identical"], true);
    assert_eq!(json(&h.out.join("summary.json"))["processes"], 64 + 1 + 2 * 2);
    for host in ["h0", "h1"] {
        for p in h.pids(host) {
            assert!(!alive(p), "process {p} of {host} still runs");
        }
        let prefix = h.prefix(host).unwrap();
        assert!(shm_files(&prefix).is_empty(), "{host} left {:?}", shm_files(&prefix));
    }
}

/// The monitor crosses domains: `delaytrack watch --json` on domain h1, where the supervisor is
/// not, of a real-time 2-domain run sees step samples with every sensor's estimate (those of
/// domain h0 too), equal bit for bit to the run's estimates.csv at their steps, then the run's
/// `End` sample (it exits 0); the run still matches itself byte for byte, and h1's bridge counts
/// what it republished.
#[test]
fn watch_on_a_domain_without_the_supervisor_sees_every_sensor() {
    let args =
        ["--hosts", "2", "--mode", "realtime", "--period-ms", "2", "--max-late-ticks", "100%", "--steps", "1500"];
    let h = Hosts::start(&args);
    let h1 = h.out.join("h1");
    let t0 = Instant::now();
    while h.prefix("h1").is_none() {
        assert!(t0.elapsed() < Duration::from_secs(60), "domain h1 wrote no launch.json");
        std::thread::sleep(Duration::from_millis(20));
    }
    let w = delaytrack().args(["watch", "--json", "--timeout-s", "30", "--out"]).arg(&h1).output().unwrap();
    let (o, h) = h.wait();
    assert!(o.status.success(), "launch --hosts 2 failed: {}", String::from_utf8_lossy(&o.stderr));
    assert!(w.status.success(), "watch on h1: {}", String::from_utf8_lossy(&w.stderr));
    let lines: Vec<serde_json::Value> =
        String::from_utf8_lossy(&w.stdout).lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    let steps: Vec<&serde_json::Value> = lines.iter().filter(|l| l["kind"] == "step").collect();
    assert!(steps.len() >= 100, "{} step samples on h1", steps.len());
    assert_eq!(lines.last().unwrap()["kind"], "end", "the run's End sample reached h1");
    // every sensor's estimate, read back against the supervisor's rows of the same step
    let text = std::fs::read_to_string(h.out.join("h0").join("estimates.csv")).unwrap();
    let rows: std::collections::HashMap<(u64, u64), Vec<f64>> = text
        .lines()
        .skip(1)
        .map(|l| {
            let v: Vec<&str> = l.split(',').collect();
            ((v[1].parse().unwrap(), v[2].parse().unwrap()), v[3..9].iter().map(|x| x.parse().unwrap()).collect())
        })
        .collect();
    for s in &steps {
        let xhat = s["xhat"].as_array().unwrap();
        assert_eq!(xhat.len(), 6, "every sensor in the sample of step {}", s["step"]);
        let k = s["step"].as_u64().unwrap();
        for (i, x) in xhat.iter().enumerate() {
            let got: Vec<f64> = x.as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
            assert_eq!(got, rows[&(k, i as u64)], "sensor {i} at step {k}");
        }
    }
    let hj = json(&h.out.join("hosts.json"));
    assert_eq!(hj["verification"]["identical"], true);
    let b1 = hj["bridges"].as_array().unwrap().iter().find(|b| b["host"] == "h1").unwrap().clone();
    assert!(b1["monitor_in"].as_u64().unwrap() >= steps.len() as u64, "{b1}");
    assert_eq!(b1["monitor_dropped"], 0, "{b1}");
}

/// Killing every process of domain h1 (its launcher and children, SIGKILL, by pid) ends the run:
/// the bridge of h0 sees h1's Zenoh session go (not a timeout), the launch exits non-zero naming
/// domain 1 and host h1, and h0 and the launcher remove all shared memory (h1's too).
#[test]
fn a_killed_domain_ends_the_run_naming_it() {
    let h = Hosts::start(&["--hosts", "2", "--steps", "200000", "--no-verify"]);
    let t0 = Instant::now();
    // every process of both domains started; then the run itself (the estimates reach the files
    // only every 65536 steps, a minute on a loaded machine, so it is given a few seconds instead)
    let running = |host: &str| {
        let text = std::fs::read_to_string(h.out.join(host).join("launch.json")).unwrap_or_default();
        serde_json::from_str::<serde_json::Value>(&text).is_ok_and(|j| j["status"] == "running")
    };
    let (pids, prefixes) = loop {
        let p1 = h.pids("h1");
        if p1.len() >= 4 && running("h0") && running("h1") {
            break (p1, [h.prefix("h0").unwrap(), h.prefix("h1").unwrap()]);
        }
        assert!(t0.elapsed() < Duration::from_secs(60), "the run did not start");
        std::thread::sleep(Duration::from_millis(50));
    };
    std::thread::sleep(Duration::from_secs(3));
    let killed = Instant::now();
    for p in &pids {
        kill(*p, libc::SIGKILL);
    }
    let (o, h) = h.wait();
    let took = killed.elapsed();
    let err = String::from_utf8_lossy(&o.stderr);
    eprintln!("the run ended {:.2} s after the kill: {err}", took.as_secs_f64());
    assert!(!o.status.success());
    assert!(err.contains("domain 1 (host h1"), "{err}");
    let log0 = std::fs::read_to_string(h.out.join("logs").join("h0.log")).unwrap();
    assert!(log0.contains("domain 1 (host h1) is gone"), "h0 did not see h1 go: {log0}");
    for prefix in &prefixes {
        assert!(shm_files(prefix).is_empty(), "{prefix}: {:?}", shm_files(prefix));
    }
    for p in h.pids("h0").into_iter().chain(pids) {
        assert!(!alive(p), "process {p} still runs");
    }
}

/// A deployment file with two hosts on free loopback ports.
fn two_host_file(dir: &Path, ports: [u16; 2], extra: &str) -> PathBuf {
    let text = format!(
        "run = \"t\"\nsupervisor = \"a\"\n\n[[host]]\nname = \"a\"\nsensors = [0, 1, 2]\nlisten = [\"tcp/127.0.0.1:{}\"]\n{extra}\n[[host]]\nname = \"b\"\nsensors = [3, 4, 5]\nlisten = [\"tcp/127.0.0.1:{}\"]\n",
        ports[0], ports[1]
    );
    let p = dir.join("deployment.toml");
    std::fs::write(&p, text).unwrap();
    p
}

/// Two loopback ports that can be bound now and that the kernel never hands out for port 0
/// (below `net.ipv4.ip_local_port_range`), picked from the test's pid.
fn unallocated_ports() -> [u16; 2] {
    let range = std::fs::read_to_string("/proc/sys/net/ipv4/ip_local_port_range").unwrap_or_default();
    let low: u16 = range.split_whitespace().next().and_then(|v| v.parse().ok()).unwrap_or(32768);
    let base = low.saturating_sub(8000).max(1024);
    let free = |p: u16| std::net::TcpListener::bind(("127.0.0.1", p)).is_ok();
    let mut ports = (0..4000u16)
        .map(|k| base + ((std::process::id() as u16).wrapping_mul(7).wrapping_add(k * 2) % 7000))
        .filter(|&p| free(p) && free(p + 1));
    let p = ports.next().expect("a free pair of ports below the ephemeral range");
    [p, p + 1]
}

fn free_port() -> (std::net::TcpListener, u16) {
    let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let p = l.local_addr().unwrap().port();
    (l, p)
}

fn domain(file: &Path, host: &str, out: &Path, extra: &[&str]) -> Output {
    delaytrack()
        .args(["-q", "launch", "--steps", "50", "--timeout-s", "2", "--deployment"])
        .arg(file)
        .args(["--host", host, "--out"])
        .arg(out)
        .arg("--gains")
        .arg(&reference().gains)
        .args(extra)
        .output()
        .unwrap()
}

/// A listen endpoint already in use is refused before any process starts (exit 2, naming the
/// endpoint); a peer that never answers fails the start within the timeout, naming the endpoint
/// it tried; a file with an unknown field is exit 2 naming the field.
#[test]
fn endpoint_in_use_unreachable_peer_and_bad_file_are_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    let (busy, p_busy) = free_port();
    let (_l, p_free) = free_port();
    drop(_l);
    let f = two_host_file(dir.path(), [p_busy, p_free], "");
    let o = domain(&f, "a", &dir.path().join("a"), &[]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.contains(&format!("tcp/127.0.0.1:{p_busy}")) && err.contains("cannot be listened on"), "{err}");
    drop(busy);

    // host b connects to a, which is not running. The ports come from below the kernel's
    // ephemeral range: a port freed by `free_port` could be handed to a parallel test's domain
    // (launch --hosts binds port 0), and b would then open a session with it.
    let [p_a, p_b] = unallocated_ports();
    let f = two_host_file(dir.path(), [p_a, p_b], "");
    let o = domain(&f, "b", &dir.path().join("b"), &[]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success());
    assert!(err.contains("could not open the Zenoh session") && err.contains(&format!("tcp/127.0.0.1:{p_a}")), "{err}");

    let f = two_host_file(dir.path(), [p_a, p_b], "port = 1\n");
    let o = domain(&f, "a", &dir.path().join("a2"), &[]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.contains("unknown field `port`"), "{err}");
}
