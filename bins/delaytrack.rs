//! `delaytrack`: delay-tolerant distributed target tracking. A thin front end: it parses the
//! arguments, calls the library's command functions, prints a short summary, and maps errors to
//! exit codes (2 for bad input, 1 for failures; the deployment adds 128 + signal when stopped
//! by SIGINT/SIGTERM/SIGHUP and 124 for a timed-out role).

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use clap::{Args, Parser, Subcommand};
use delaytrack::commands::{self, CommandError, Ui};
use delaytrack::scenario::Overrides;

#[derive(Parser)]
#[command(name = "delaytrack", version, about = "Delay-tolerant distributed target tracking with linear TDOA over sensor networks", long_about = None)]
struct Cli {
    /// No progress bars.
    #[arg(long, short, global = true)]
    quiet: bool,
    #[command(subcommand)]
    /// Without a subcommand: `launch` the built-in paper scenario as separate processes
    /// (lock-step) into `out/`, and compare with the in-process run.
    cmd: Option<Cmd>,
}

/// Options shared by every command that runs a scenario.
#[derive(Args, Clone)]
struct ScenarioArgs {
    /// Scenario TOML file (default: the built-in paper scenario, ipc_config/paper.toml).
    #[arg(long, value_name = "FILE")]
    scenario: Option<PathBuf>,
    /// Number of time steps (overrides the scenario).
    #[arg(long)]
    steps: Option<u64>,
    /// Number of Monte Carlo trials (overrides the scenario).
    #[arg(long)]
    trials: Option<u64>,
    /// Seed of the truth and measurement noise (overrides the scenario).
    #[arg(long)]
    seed: Option<u64>,
    /// Override every link's delay: constant:D, zero, uniform:TAUBAR[:SEED].
    #[arg(long, value_name = "SPEC")]
    delays: Option<String>,
    /// Override the gain method: lmi, tuned, file, optimal, robust-optimal, local.
    #[arg(long, value_name = "METHOD")]
    gain: Option<String>,
    /// Inject a fault: KIND:SENSOR:START[:END]:MAGNITUDE, KIND = bias (offset, m^2), stuck (value
    /// frozen) or noise (variance factor); e.g. bias:2:400:2.5. Repeatable.
    #[arg(long = "fault", value_name = "SPEC")]
    faults: Vec<String>,
    /// Local fault detection and isolation: on or off (overrides the scenario's [fdi] enabled).
    #[arg(long, value_name = "on|off")]
    fdi: Option<String>,
    /// Per-sample delay of every link: fixed (at its delay), uniform (on [links.tau_min, its
    /// delay]) or bursty (a good/bad Markov chain); overrides the scenario's [links].
    #[arg(long, value_name = "fixed|uniform|bursty")]
    variation: Option<String>,
    /// What a receiver uses at step k: hold (the sample of stamp k-1-tau, the paper's rule) or
    /// on-arrival (the freshest that has arrived, compensated by F^(k-s)).
    #[arg(long, value_name = "hold|on-arrival")]
    processing: Option<String>,
    /// Probability that a sample is lost on its link, in [0, 1).
    #[arg(long, value_name = "P")]
    drop: Option<f64>,
}

impl ScenarioArgs {
    fn overrides(&self) -> Overrides {
        Overrides {
            steps: self.steps,
            trials: self.trials,
            seed: self.seed,
            delays: self.delays.clone(),
            gain: self.gain.clone(),
            faults: self.faults.clone(),
            fdi: self.fdi.clone(),
            variation: self.variation.clone(),
            processing: self.processing.clone(),
            drop: self.drop,
        }
    }
}

#[derive(Subcommand)]
enum Cmd {
    /// Monte Carlo simulation of the distributed filter; writes truth, estimates, measurements, MSE and a summary.
    Simulate {
        #[command(flatten)]
        sc: ScenarioArgs,
        /// Output folder.
        #[arg(long, default_value = "out")]
        out: PathBuf,
    },
    /// Observability, spectral radii (delay-free, augmented, worst case), Theorem 1, largest stable uniform delay.
    Analyze {
        #[command(flatten)]
        sc: ScenarioArgs,
        /// Print one JSON object instead of text.
        #[arg(long)]
        json: bool,
        /// Scan uniform delays up to this bound.
        #[arg(long, default_value_t = 100)]
        scan_max: usize,
    },
    /// Design gains and write them to a gains file (read by a scenario's `file` gain method).
    Design {
        #[command(flatten)]
        sc: ScenarioArgs,
        /// Design method: lmi (needs the `lmi` feature), tuned, optimal, robust-optimal or local.
        #[arg(long)]
        method: String,
        /// LMI decay bound alpha (default: best found by bisection).
        #[arg(long)]
        alpha: Option<f64>,
        /// Consensus weights: `scalar` (the scenario's, not written) or `matrix` (6 x 6 per link,
        /// designed jointly with the gains from the joint scalar optimum and written into the
        /// gains file; needs `--method optimal`).
        #[arg(long, default_value = "scalar")]
        weights: String,
        /// Iteration cap of the matrix-weight design (`--weights matrix`).
        #[arg(long, default_value_t = commands::gains::MATRIX_ITERATIONS)]
        matrix_iterations: usize,
        /// Gains file to write.
        #[arg(long, default_value = "gains.json")]
        out: PathBuf,
    },
    /// Measure throughput and cost figures (median of repetitions, one run, so ratios are comparable).
    Bench {
        #[command(flatten)]
        sc: ScenarioArgs,
        /// Repetitions per figure.
        #[arg(long, default_value_t = 5)]
        reps: usize,
        /// Print JSON.
        #[arg(long)]
        json: bool,
        /// Also run the lock-step deployment (one process per sensor) and report its throughput.
        #[arg(long)]
        deployment: bool,
        /// Instead: how design (local gains), certificate (sparse and dense radius) and simulation
        /// cost grow with N = 6, 20, 100, 1000 (geo scenarios of ipc_config/, same density).
        #[arg(long)]
        scaling: bool,
        /// Sizes for --scaling.
        #[arg(long, value_delimiter = ',', default_value = "6,20,100,1000")]
        sizes: Vec<usize>,
        /// Cases to run (comma-separated; default all but figures): ipc-floor, timer-floor,
        /// deploy, realtime, simulate, figures (the older in-process table).
        #[arg(long = "case", value_enum, value_delimiter = ',')]
        cases: Vec<delaytrack::bench::Case>,
        /// Round trips of each ipc-floor ping-pong.
        #[arg(long, default_value_t = 5000)]
        ipc_rounds: u64,
        /// Steps of the deploy case (lock-step).
        #[arg(long, default_value_t = 20000)]
        deploy_steps: u64,
        /// Length of each real-time run and each timer-floor measurement, seconds.
        #[arg(long, default_value_t = 3.0)]
        rt_seconds: f64,
        /// Periods of the realtime and timer-floor cases, ms.
        #[arg(long, value_delimiter = ',', default_value = "10,1,0.5")]
        periods_ms: Vec<f64>,
        /// SCHED_FIFO priority of the timer floor and of every role of the deployment cases.
        #[arg(long, value_name = "N", value_parser = clap::value_parser!(i32).range(1..=99))]
        rt_priority: Option<i32>,
        /// CPU affinity of the deployment cases' roles (as launch --cpus).
        #[arg(long = "cpus", value_name = "[ROLE=]LIST")]
        cpus: Vec<String>,
        /// Spin window of the emulator's real-time release, us (as launch --spin-us).
        #[arg(long, default_value_t = delaytrack::ipc::DEFAULT_SPIN_US)]
        spin_us: u64,
    },
    /// Reproduce the paper's simulation section (taubar = 0, 8, 20): figures and report.md.
    Paper {
        #[command(flatten)]
        sc: ScenarioArgs,
        /// Output folder.
        #[arg(long, default_value = "out-paper")]
        out: PathBuf,
        /// Largest uniform delay in the stability figure.
        #[arg(long, default_value_t = 40)]
        scan_max: usize,
        /// Sensor whose state errors are drawn.
        #[arg(long, default_value_t = 0)]
        sensor: usize,
        /// Skip the baselines comparison.
        #[arg(long)]
        no_compare: bool,
    },
    /// Draw the figures (PNG and SVG) of an output folder written by simulate, filter or launch.
    Plot {
        /// Output folder to read.
        dir: PathBuf,
        /// Where to write the figures (default: DIR/figures).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Sensor whose state errors are drawn.
        #[arg(long, default_value_t = 0)]
        sensor: usize,
    },
    /// Run the deployment: supervisor, link emulator and one sensor-node process per sensor over iceoryx2 shared memory (trial 0).
    Launch {
        #[command(flatten)]
        sc: ScenarioArgs,
        /// lockstep: as fast as the machine allows; realtime: one step every --period-ms.
        #[arg(long, value_enum, default_value = "lockstep")]
        mode: delaytrack::ipc::Mode,
        /// Real-time mode: the step period in wall-clock milliseconds.
        #[arg(long, default_value_t = 1.0)]
        period_ms: f64,
        /// Output folder (the files of simulate for trial 0, plus the deployment's summary.json).
        #[arg(long, default_value = "out-launch")]
        out: PathBuf,
        /// Every wait of every process gives up after this many seconds.
        #[arg(long, default_value_t = 10.0)]
        timeout_s: f64,
        /// Use this gains file (delaytrack design) instead of resolving the scenario's gains.
        #[arg(long, value_name = "FILE")]
        gains: Option<PathBuf>,
        /// iceoryx2 settings (default: the built-in copy of ipc_config/iceoryx2.toml).
        #[arg(long, value_name = "FILE")]
        iox_config: Option<PathBuf>,
        /// Start the roles from the supervisor, sensor-node and link-emulator programs in this
        /// folder (default: this program, `delaytrack role ...`).
        #[arg(long, value_name = "DIR")]
        bin_dir: Option<PathBuf>,
        /// Skip the byte-for-byte comparison with the in-process simulator.
        #[arg(long)]
        no_verify: bool,
        /// Run every role in SCHED_FIFO at this priority (1-99) where permitted; a warning and
        /// SCHED_OTHER where not.
        #[arg(long, value_name = "N", value_parser = clap::value_parser!(i32).range(1..=99))]
        rt_priority: Option<i32>,
        /// CPU affinity: LIST (every role, e.g. 0-1) or ROLE=LIST with ROLE supervisor,
        /// link-emulator, sensor-node (every node) or sensor-node-I; repeatable, later wins.
        #[arg(long = "cpus", value_name = "[ROLE=]LIST")]
        cpus: Vec<String>,
        /// Real time: the emulator sleeps until this many us before a release is due, then spins (0: off).
        #[arg(long, default_value_t = delaytrack::ipc::DEFAULT_SPIN_US)]
        spin_us: u64,
        /// Watch the run live in a terminal view (`delaytrack watch`); without a terminal, print
        /// a text frame of it every second. In the view, q closes it (the run goes on) and Ctrl-C
        /// stops the run.
        #[arg(long)]
        watch: bool,
        /// Run K domains on this machine, connected only through Zenoh over 127.0.0.1 (each its
        /// own iceoryx2 prefix; needs the `zenoh` feature). Results in OUT, each domain in OUT/hD.
        #[arg(long, value_name = "K", conflicts_with_all = ["deployment", "watch"])]
        hosts: Option<usize>,
        /// With --hosts: the domain of each sensor, e.g. 0,0,0,1,1,1 (default round-robin).
        #[arg(long, value_name = "LIST", requires = "hosts")]
        placement: Option<String>,
        /// With --hosts: domain d listens on 127.0.0.1:PORT+d (default: free ports).
        #[arg(long, value_name = "PORT", requires = "hosts")]
        zenoh_port: Option<u16>,
        /// One domain of a multi-machine run: the deployment file (TOML, see
        /// ipc_config/deployment.toml); with --host.
        #[arg(long, value_name = "FILE", requires = "host", conflicts_with = "watch")]
        deployment: Option<PathBuf>,
        /// With --deployment: this machine's host name in the file.
        #[arg(long, value_name = "NAME", requires = "deployment")]
        host: Option<String>,
    },
    /// Watch a running launch live: a terminal view of its monitor service (progress, MSE,
    /// every sensor's error, hop latency, late ticks, lost samples). It never slows the run.
    Watch {
        /// The launch's output folder (it reads launch.json and config/iceoryx2.toml there; a
        /// launch about to start is waited for up to 10 s).
        #[arg(long, default_value = "out", conflicts_with = "prefix")]
        out: PathBuf,
        /// The launch's iceoryx2 prefix instead (dtl<pid>x<nonce>_, printed by launch and in
        /// launch.json), with the built-in iceoryx2 settings or --iox-config.
        #[arg(long)]
        prefix: Option<String>,
        /// With --prefix: the base iceoryx2 settings the launch was started with.
        #[arg(long, value_name = "FILE", requires = "prefix")]
        iox_config: Option<PathBuf>,
        /// Print every monitor sample as a JSON line instead of the view.
        #[arg(long, conflicts_with = "plain")]
        json: bool,
        /// Print a text frame of the view every --interval-ms instead of taking the terminal
        /// (the default when stdout is not a terminal).
        #[arg(long)]
        plain: bool,
        /// Redraw interval (the view) or frame interval (--plain), ms.
        #[arg(long, default_value_t = 1000)]
        interval_ms: u64,
        /// Stop after this many frames (--plain) or samples (--json); 0: until the run ends.
        #[arg(long, default_value_t = 0)]
        limit: u64,
        /// Give up after this many seconds without a sample.
        #[arg(long, default_value_t = 30.0)]
        timeout_s: f64,
    },
    /// Remove the shared memory of earlier launches that are no longer alive (their launcher and
    /// every node gone); live launches and other users' files are left alone.
    Clean {
        /// iceoryx2 settings (default: the built-in copy of ipc_config/iceoryx2.toml).
        #[arg(long, value_name = "FILE")]
        iox_config: Option<PathBuf>,
    },
    /// One process of a deployment (started by `launch`; also available as the programs
    /// supervisor, sensor-node and link-emulator).
    #[command(subcommand)]
    Role(RoleCmd),
    /// Every method (centralized KF, consensus with the scenario's gains, naive delays, delay-aware optimal gains, local KF, nonlinear TDOA EKF and consensus) on the same trials; writes compare.json and compare_mse.csv.
    Compare {
        #[command(flatten)]
        sc: ScenarioArgs,
        /// Iteration cap of the matrix-weight design of `consensus_matrix_weights` (0: leave
        /// the method out).
        #[arg(long, default_value_t = commands::gains::MATRIX_ITERATIONS)]
        matrix_iterations: usize,
        /// Output folder.
        #[arg(long, default_value = "out-compare")]
        out: PathBuf,
    },
    /// Link models: steady-state MSE against the drop probability and against the delay
    /// variation, for hold and on-arrival processing (links.json, links.csv, figures).
    Links {
        #[command(flatten)]
        sc: ScenarioArgs,
        /// Drop probabilities of the sweep.
        #[arg(long, value_delimiter = ',', default_value = "0,0.1,0.2,0.3,0.4,0.5")]
        drops: Vec<f64>,
        /// Output folder.
        #[arg(long, default_value = "out-links")]
        out: PathBuf,
    },
    /// Run the filter on recorded measurements (trial,step,sensor,neighbor,value) and write estimates.csv.
    Filter {
        #[command(flatten)]
        sc: ScenarioArgs,
        /// Recorded measurements CSV.
        #[arg(long, value_name = "FILE")]
        measurements: PathBuf,
        /// Output folder.
        #[arg(long, default_value = "out-filter")]
        out: PathBuf,
    },
}

/// The roles of a deployment.
#[derive(Subcommand)]
enum RoleCmd {
    /// Clock, truth, beacons, collection, output files.
    Supervisor {
        /// Output folder.
        #[arg(long)]
        out: PathBuf,
        #[command(flatten)]
        role: delaytrack::ipc::RoleArgs,
    },
    /// One sensor's filter.
    SensorNode {
        /// Sensor id (0-based).
        #[arg(long)]
        id: usize,
        #[command(flatten)]
        role: delaytrack::ipc::RoleArgs,
    },
    /// One delay line per directed link.
    LinkEmulator {
        #[command(flatten)]
        role: delaytrack::ipc::RoleArgs,
    },
    /// A domain's bridge to the other domains over Zenoh (multi-host runs, `zenoh` feature).
    Bridge {
        /// Where it writes bridge.json (its counts and the cross-domain hop).
        #[arg(long)]
        out: Option<PathBuf>,
        #[command(flatten)]
        role: delaytrack::ipc::RoleArgs,
    },
    /// The second process of `bench`'s ipc-floor ping-pong (started by bench).
    #[command(hide = true)]
    FloorPeer {
        #[arg(long, value_name = "FILE")]
        iox_config: PathBuf,
        #[arg(long, default_value = "estimate")]
        payload: String,
        #[arg(long)]
        cpu: Option<usize>,
        /// The measuring process (the peer stops when it is gone).
        #[arg(long)]
        parent: u32,
    },
}

fn run(cli: Cli) -> Result<(), CommandError> {
    let ui = Ui { quiet: cli.quiet };
    let cmd = cli.cmd.unwrap_or_else(|| Cmd::Launch {
        sc: ScenarioArgs {
            scenario: None,
            steps: None,
            trials: None,
            seed: None,
            delays: None,
            gain: None,
            faults: Vec::new(),
            fdi: None,
            variation: None,
            processing: None,
            drop: None,
        },
        mode: delaytrack::ipc::Mode::Lockstep,
        period_ms: 1.0,
        out: PathBuf::from("out"),
        timeout_s: 10.0,
        gains: None,
        iox_config: None,
        bin_dir: None,
        no_verify: false,
        watch: false,
        rt_priority: None,
        cpus: Vec::new(),
        spin_us: delaytrack::ipc::DEFAULT_SPIN_US,
        hosts: None,
        placement: None,
        zenoh_port: None,
        deployment: None,
        host: None,
    });
    match cmd {
        Cmd::Simulate { sc, out } => {
            let s = commands::load(sc.scenario.as_deref(), &sc.overrides())?;
            let r = commands::simulate(&s, &out, ui)?;
            println!(
                "scenario         {} ({} sensors, taubar {}, max delay {}, gains {})",
                r.scenario,
                s.n(),
                r.taubar,
                r.max_delay,
                r.gains_method
            );
            println!("trials x steps   {} x {}", r.trials, r.steps);
            println!(
                "steady-state MSE {:.6e} (+/- {:.2e}, 95%, last half of the steps)",
                r.steady_state_mse, r.steady_state_mse_ci95
            );
            println!("final MSE        {:.6e}", r.final_mse);
            println!("rho delay-free   {:.6}", r.rho_delay_free);
            println!(
                "rho augmented    {:.6} ({}; {})",
                r.rho_augmented,
                if r.stable { "stable" } else { "UNSTABLE" },
                r.rho_method
            );
            if let Some(l) = &r.links {
                println!(
                    "links            {} delays, drop {} ({}), {}: {}",
                    l.model.variation.as_str(),
                    l.model.drop,
                    l.model.drop_model.as_str(),
                    l.model.processing.as_str(),
                    l.note
                );
            }
            if let Some(f) = &r.fdi {
                println!(
                    "FDI              {} (window {}, p_fa {:e}, warm-up {} steps)",
                    if f.enabled { "on" } else { "off (compared)" },
                    f.window,
                    f.p_fa,
                    f.warmup
                );
                for x in &f.faults {
                    println!(
                        "fault            {} on sensor {} from step {} ({}): detected in {}/{} trials, delay mean {:.2}, max {}",
                        x.kind,
                        x.sensor,
                        x.start,
                        x.magnitude,
                        x.detected_trials,
                        x.trials,
                        x.detection_delay_mean,
                        x.detection_delay_max.map(|d| d.to_string()).unwrap_or_else(|| "-".into())
                    );
                }
                println!(
                    "false alarms     {:.3} per 1000 sensor-steps without faults ({} sensor-steps), {:.3} with the faults",
                    f.false_alarms_per_1000, f.sensor_steps_fault_free, f.false_alarms_per_1000_with_faults
                );
                println!(
                    "steady MSE       with FDI {:.4e}, without {:.4e}, fault-free {:.4e} (ratios {:.3}, {:.3})",
                    f.mse_with_fdi,
                    f.mse_without_fdi,
                    f.mse_fault_free,
                    f.ratio_with_fdi_to_fault_free,
                    f.ratio_without_fdi_to_fault_free
                );
            }
            println!("elapsed          {:.2} s; files in {}", r.elapsed_s, out.display());
        }
        Cmd::Analyze { sc, json, scan_max } => {
            let s = commands::load(sc.scenario.as_deref(), &sc.overrides())?;
            let (r, g) = commands::analyze_scenario(&s, scan_max, ui)?;
            let limit = commands::info_limit_mse(&s);
            // the factored prediction costs about N^2 x horizon: seconds at N = 100, many
            // minutes at N = 1000 (tests/design_limits.rs geo1000_factored_prediction)
            const PREDICT_MAX_SENSORS: usize = 300;
            let pred = if r.stable && s.n() <= PREDICT_MAX_SENSORS {
                commands::predicted_mse_scalable(&s, &g.K)
            } else {
                None
            };
            if json {
                let mut v = serde_json::to_value(&r).map_err(|e| CommandError::Failed(e.to_string()))?;
                if let Some(o) = v.as_object_mut() {
                    o.insert("info_limit_mse".into(), limit.into());
                    o.insert("predicted_mse".into(), pred.map(|(p, _)| p.mse).into());
                    o.insert(
                        "predicted_mse_ratio_to_info_limit".into(),
                        pred.zip(limit).map(|((p, _), l)| p.mse / l).into(),
                    );
                    o.insert("predicted_mse_horizon".into(), pred.map(|(p, _)| p.horizon).into());
                    o.insert("predicted_mse_tail_estimate".into(), pred.map(|(p, _)| p.tail_estimate).into());
                    o.insert("predicted_mse_seconds".into(), pred.map(|(_, t)| t).into());
                }
                println!("{}", serde_json::to_string_pretty(&v).map_err(|e| CommandError::Failed(e.to_string()))?);
            } else {
                println!("gains                      {}", g.record.method);
                println!(
                    "observable (W(x)F, Dbar_H)  {} (detectable {}, PBH margin {:.3e}, unobservable eigenvalues {:?})",
                    r.observable, r.detectable, r.observability.margin, r.observability.unobservable_eigenvalues
                );
                println!("rho(Fhat) delay-free       {:.6}", r.rho_delay_free);
                println!("rho augmented (actual)     {:.6}  (max delay {})", r.rho_augmented, r.max_delay);
                println!("rho augmented (all taubar) {:.6}  (taubar {})", r.rho_augmented_worst, r.taubar);
                let lhs: Vec<String> = r.theorem1.iter().map(|p| format!("{}:{:.4}", p.tau, p.lhs)).collect();
                println!("Theorem 1 lhs (tau:lhs)    {}", lhs.join(" "));
                match (r.max_uniform_delay, r.first_unstable_uniform_delay) {
                    (Some(d), None) => {
                        println!("max uniform delay          >= {d} (stable at every uniform delay 0..={d} scanned)")
                    }
                    (Some(d), Some(u)) => println!("max uniform delay          {d} (unstable at {u})"),
                    _ => println!("max uniform delay          none (unstable even without delay)"),
                }
                match limit {
                    Some(l) => println!("information limit MSE      {l:.6e} (best estimator on the delayed network)"),
                    None => println!("information limit MSE      - (needs the tdoa noise model)"),
                }
                match (pred, limit) {
                    (Some((p, t)), l) => println!(
                        "predicted MSE              {:.6e}{} (factored impulse response, {} steps, {} input columns instead of {}, tail estimate {:.1e} relative, {t:.1} s)",
                        p.mse,
                        l.map(|l| format!(", {:.3}x the information limit", p.mse / l)).unwrap_or_default(),
                        p.horizon,
                        p.columns,
                        p.columns_unfactored,
                        p.tail_estimate
                    ),
                    (None, _) => println!(
                        "predicted MSE              - (needs the tdoa noise model, a stable loop and N <= {PREDICT_MAX_SENSORS})"
                    ),
                }
                println!("verdict: {}", r.verdict);
                for note in &r.notes {
                    println!("note: {note}");
                }
            }
        }
        Cmd::Design { mut sc, method, alpha, weights, matrix_iterations, out } => {
            let matrix = match weights.as_str() {
                "scalar" => false,
                "matrix" if method == "optimal" => true,
                "matrix" => {
                    return Err(CommandError::Input(format!(
                        "--weights matrix designs the weights jointly with the optimal gain: use --method optimal, not {method}"
                    )))
                }
                w => return Err(CommandError::Input(format!("--weights: expected scalar or matrix, got {w}"))),
            };
            sc.gain = Some(method);
            let mut s = commands::load(sc.scenario.as_deref(), &sc.overrides())?;
            if alpha.is_some() {
                s.spec.gains.alpha = alpha;
            }
            let g = match matrix {
                true => commands::design_matrix_weights(&s, &out, ui, matrix_iterations)?,
                false => commands::design(&s, &out, ui)?,
            };
            println!("wrote {} gains for {} sensors to {}", g.method, g.gains.len(), out.display());
            for (k, v) in &g.info {
                if k != "delays" {
                    println!("  {k:<16} {v}");
                }
            }
        }
        Cmd::Bench { scaling: true, sizes, sc, json, .. } => {
            let dir = sc
                .scenario
                .as_deref()
                .and_then(|p| p.parent())
                .map(PathBuf::from)
                .unwrap_or_else(|| PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/ipc_config")));
            let rows = delaytrack::bench::bench_scaling(&dir, &sizes, sc.steps.unwrap_or(200))?;
            if json {
                println!("{}", serde_json::to_string_pretty(&rows).map_err(|e| CommandError::Failed(e.to_string()))?);
            } else {
                println!(
                    "{:>6} {:>7} {:>8} {:>10} {:>10} {:>8} {:>10} {:>9} {:>10} {:>12} {:>10} {:>12} {:>12}",
                    "N",
                    "links",
                    "order",
                    "design s",
                    "cert s",
                    "matvecs",
                    "dense s",
                    "|diff|",
                    "rho",
                    "pred. MSE",
                    "predict s",
                    "sim ms/step",
                    "gen ms/step"
                );
                let o = |v: Option<f64>, p: usize| v.map(|x| format!("{x:.p$e}")).unwrap_or_else(|| "-".into());
                for r in rows {
                    println!(
                        "{:>6} {:>7} {:>8} {:>10.3} {:>10.3} {:>8} {:>10} {:>9} {:>10.6} {:>12} {:>10} {:>12.3} {:>12.3}",
                        r.n_sensors,
                        r.links,
                        r.order,
                        r.design_local_s,
                        r.certificate_sparse_s,
                        r.certificate_matvecs,
                        r.certificate_dense_s.map(|x| format!("{x:.3}")).unwrap_or_else(|| "-".into()),
                        o(r.certificate_difference, 1),
                        r.rho_augmented,
                        o(r.predicted_mse, 4),
                        r.predict_s.map(|x| format!("{x:.2}")).unwrap_or_else(|| "-".into()),
                        r.simulate_step_ms,
                        r.generate_step_ms
                    );
                }
            }
        }
        Cmd::Bench {
            sc,
            reps,
            json,
            deployment: false,
            cases,
            ipc_rounds,
            deploy_steps,
            rt_seconds,
            periods_ms,
            rt_priority,
            cpus,
            spin_us,
            ..
        } if !cases.contains(&delaytrack::bench::Case::Figures) => {
            use delaytrack::bench::{case_row, run_cases, Case, CaseOptions};
            let cases = if cases.is_empty() {
                vec![Case::IpcFloor, Case::TimerFloor, Case::Deploy, Case::Realtime, Case::Simulate]
            } else {
                cases
            };
            if !(rt_seconds.is_finite() && rt_seconds > 0.0) {
                return Err(CommandError::Input(format!("--rt-seconds must be a number > 0, got {rt_seconds}")));
            }
            if let Some(p) = periods_ms.iter().find(|p| !(p.is_finite() && **p > 0.0)) {
                return Err(CommandError::Input(format!("--periods-ms: every period must be > 0, got {p}")));
            }
            if ipc_rounds == 0 || deploy_steps == 0 {
                return Err(CommandError::Input("--ipc-rounds and --deploy-steps must be > 0".into()));
            }
            let o = CaseOptions {
                scenario: sc.scenario.clone(),
                overrides: sc.overrides(),
                reps,
                ipc_rounds,
                deploy_steps,
                rt_seconds,
                periods_ms,
                rt_priority,
                cpus,
                spin_us,
            };
            run_cases(&cases, &o, ui, |v| {
                if json {
                    println!("{v}");
                } else {
                    println!("{}", case_row(&v));
                }
            })?;
        }
        Cmd::Bench { sc, reps, json, deployment, .. } => {
            let s = commands::load(sc.scenario.as_deref(), &sc.overrides())?;
            let mut figs = delaytrack::bench::bench_in_process(&s, reps, ui)?;
            if deployment {
                // the first figure of each list is its steps per second
                let dep = delaytrack::bench::bench_deployment(sc.scenario.as_deref(), &sc.overrides(), reps.min(3))?;
                let ratio = figs[0].value / dep[0].value;
                figs.extend(dep);
                figs.push(delaytrack::bench::Figure {
                    name: "in-process / deployment throughput".into(),
                    value: ratio,
                    unit: "x".into(),
                    repetitions: reps.min(3),
                });
            }
            if json {
                println!("{}", serde_json::to_string_pretty(&figs).map_err(|e| CommandError::Failed(e.to_string()))?);
            } else {
                println!(
                    "scenario {} ({} sensors, {} steps, max delay {}), median of {reps}",
                    s.name,
                    s.n(),
                    s.steps,
                    s.delays.max_delay()
                );
                for f in figs {
                    println!("  {:<62} {:>14.3} {}", f.name, f.value, f.unit);
                }
            }
        }
        Cmd::Paper { sc, out, scan_max, sensor, no_compare } => {
            let opts = delaytrack::report::PaperOptions {
                scenario: sc.scenario.clone(),
                overrides: sc.overrides(),
                scan_max,
                sensor,
                compare: !no_compare,
                ..Default::default()
            };
            let r = delaytrack::report::paper(&opts, &out, ui)?;
            println!(
                "{:>6} {:>16} {:>12} {:>12} {:>14}  verdict",
                "taubar", "steady MSE", "rho aug", "rho worst", "Thm 1 lhs"
            );
            for c in &r.cases {
                let a = &c.analysis;
                println!(
                    "{:>6} {:>16.4e} {:>12.6} {:>12.6} {:>14.6}  {}",
                    c.taubar,
                    c.summary.steady_state_mse,
                    a.rho_augmented,
                    a.rho_augmented_worst,
                    a.theorem1.last().map(|p| p.lhs).unwrap_or(f64::NAN),
                    if a.stable {
                        if a.agree {
                            "stable"
                        } else {
                            "stable; Theorem 1 disagrees on the worst case"
                        }
                    } else {
                        "UNSTABLE"
                    }
                );
            }
            println!("report: {}", out.join("report.md").display());
        }
        Cmd::Plot { dir, out, sensor } => {
            let out = out.unwrap_or_else(|| dir.join("figures"));
            let files = delaytrack::plot::plot_output_dir(&dir, &out, sensor)
                .map_err(|e| CommandError::Input(e.to_string()))?;
            for f in files {
                println!("wrote {}", f.display());
            }
        }
        Cmd::Launch {
            sc,
            mode,
            period_ms,
            out,
            timeout_s,
            gains,
            iox_config,
            bin_dir,
            no_verify,
            watch,
            rt_priority,
            cpus,
            spin_us,
            hosts,
            placement,
            zenoh_port,
            deployment,
            host,
        } => {
            use delaytrack::ipc::launch::{launch, LaunchOptions};
            let opts = LaunchOptions {
                scenario: sc.scenario.clone(),
                overrides: sc.overrides(),
                gains,
                iox_config,
                mode,
                period_ms,
                out: out.clone(),
                timeout_s,
                run_timeout_s: None,
                bin_dir,
                verify: !no_verify,
                quiet: cli.quiet,
                observer: watch.then(watch_hook),
                rt_priority,
                cpus,
                spin_us,
            };
            if let Some(k) = hosts {
                use delaytrack::ipc::multihost::{launch_hosts, HostsOptions};
                let h = HostsOptions { hosts: k, placement, port_base: zenoh_port };
                let r = launch_hosts(&opts, &h)?;
                print_hosts(&r);
                return Ok(());
            }
            if let (Some(deployment), Some(host)) = (deployment, host) {
                use delaytrack::ipc::launch::{launch_domain, DomainTarget};
                let r = launch_domain(&opts, &DomainTarget { deployment, host })?;
                print_domain(&r);
                return Ok(());
            }
            let r = launch(&opts)?;
            print_launch(&r);
        }
        Cmd::Watch { out, prefix, iox_config, json, plain, interval_ms, limit, timeout_s } => {
            use delaytrack::ipc::observer::{Target, FIND_TIMEOUT};
            use delaytrack::ui::watch::{stdout_is_terminal, watch, WatchEnd, WatchMode, WatchOptions};
            if !(timeout_s.is_finite() && timeout_s > 0.0) {
                return Err(CommandError::Input(format!("--timeout-s must be a number > 0, got {timeout_s}")));
            }
            delaytrack::ipc::lifecycle::install_stop_handler();
            let target = match &prefix {
                Some(p) => Target::from_prefix(p, iox_config.as_deref()),
                None => Target::from_out(&out, FIND_TIMEOUT),
            }?;
            let mode = if json {
                WatchMode::Json
            } else if plain || !stdout_is_terminal() {
                WatchMode::Plain
            } else {
                WatchMode::Tui
            };
            let o = WatchOptions {
                mode,
                interval: Duration::from_millis(interval_ms.max(10)),
                limit,
                idle_timeout: Duration::from_secs_f64(timeout_s),
                ..WatchOptions::default()
            };
            let stop = std::sync::atomic::AtomicBool::new(false);
            let (st, end) = watch(target, &o, &stop)?;
            if mode == WatchMode::Tui {
                // the final frame stays in the scrollback
                print!("{}", delaytrack::ui::watch::frame_text(&st, 100, 24));
            }
            match end {
                WatchEnd::LaunchGone => {
                    return Err(CommandError::Failed(format!(
                        "launch {} ended without finishing its run (failed or stopped)",
                        st.prefix
                    )))
                }
                WatchEnd::Stopped => {
                    if let Some(s) = delaytrack::ipc::lifecycle::stop_signal() {
                        return Err(CommandError::Exit { code: 128 + s, msg: format!("watch stopped by signal {s}") });
                    }
                }
                _ => {}
            }
        }
        Cmd::Clean { iox_config } => {
            use delaytrack::ipc::{cleanup, launch::base_config};
            let base = base_config(iox_config.as_deref())?;
            cleanup::check_root_safety(&cleanup::base_root(&base))?;
            let s = cleanup::sweep_stale(&base, None);
            println!("removed {} stale launch(es){}", s.cleaned.len(), list(&s.cleaned));
            println!("left {} live launch(es) alone{}", s.alive.len(), list(&s.alive));
            for f in &s.foreign {
                println!("not ours, left alone: {f}");
            }
            if !s.left.is_empty() {
                return Err(CommandError::Failed(format!("could not remove: {}", s.left.join(", "))));
            }
        }
        Cmd::Role(RoleCmd::FloorPeer { iox_config, payload, cpu, parent }) => {
            delaytrack::timing::run_floor_peer(&iox_config, &payload, cpu, parent)?;
        }
        Cmd::Role(r) => {
            use delaytrack::ipc::{link_emulator, sensor_node, supervisor, RoleArgs};
            // a role started in SCHED_FIFO (launch --rt-priority) takes no page fault in the run
            delaytrack::timing::lock_memory_if_realtime("role");
            let (role, result): (&RoleArgs, _) = match &r {
                RoleCmd::Supervisor { out, role } => (
                    role,
                    supervisor::run_supervisor(role, out).map(|s| {
                        eprintln!(
                            "supervisor: {} steps in {:.3} s ({:.0} steps/s)",
                            s.steps, s.wall_s, s.steps_per_second
                        )
                    }),
                ),
                RoleCmd::SensorNode { id, role } => (role, sensor_node::run_sensor_node(role, *id)),
                RoleCmd::LinkEmulator { role } => (role, link_emulator::run_link_emulator(role)),
                #[cfg(feature = "zenoh")]
                RoleCmd::Bridge { out, role } => (role, delaytrack::ipc::bridge::run_bridge(role, out.as_deref())),
                #[cfg(not(feature = "zenoh"))]
                RoleCmd::Bridge { role, .. } => (
                    role,
                    Err(delaytrack::ipc::IpcError::Input(
                        "bridge: this build has no Zenoh transport (build with --features zenoh)".into(),
                    )),
                ),
                RoleCmd::FloorPeer { .. } => unreachable!("handled above"),
            };
            role.after_exit(result.is_err());
            result?;
        }
        Cmd::Links { sc, drops, out } => {
            let s = commands::load(sc.scenario.as_deref(), &sc.overrides())?;
            let r = delaytrack::link_report::links(&s, &drops, &out, ui)?;
            println!(
                "scenario {} ({} sensors, taubar {}, gains {}, {} trials x {} steps, tau_min {})",
                r.scenario,
                s.n(),
                s.delays.taubar(),
                r.gains_method,
                r.trials,
                r.steps,
                r.tau_min
            );
            println!("fixed delays, no loss: steady-state MSE {:.4e}", r.fixed_mse);
            println!("hold certificate      rho_augmented with taubar_ij {:.6}", r.rho_hold);
            println!(
                "on-arrival (frozen)   rho at tau_min {:.6}, at taubar {:.6}, max of {} random patterns {:.6} (necessary only, not a certificate)",
                r.on_arrival.at_tau_min, r.on_arrival.at_taubar, r.on_arrival.random_patterns, r.on_arrival.random_max
            );
            println!(
                "{:>10} {:>11} {:>9} {:>6} {:>14} {:>11} {:>9}",
                "sweep", "processing", "variation", "drop", "steady MSE", "ci95", "x fixed"
            );
            for x in &r.rows {
                println!(
                    "{:>10} {:>11} {:>9} {:>6.2} {:>14.4e} {:>11.2e} {:>9.3}",
                    x.sweep,
                    x.processing,
                    x.variation,
                    x.drop,
                    x.steady_state_mse,
                    x.steady_state_mse_ci95,
                    x.ratio_to_fixed
                );
            }
            println!("files in         {}", out.display());
        }
        Cmd::Compare { sc, matrix_iterations, out } => {
            let s = commands::load(sc.scenario.as_deref(), &sc.overrides())?;
            let r = commands::compare::compare_with(&s, &out, ui, matrix_iterations)?;
            println!(
                "scenario {} ({} sensors, taubar {}, max delay {}, gains {}, {} trials x {} steps)",
                r.scenario,
                s.n(),
                r.taubar,
                r.max_delay,
                r.gains_method,
                r.trials,
                r.steps
            );
            let opt = |v: Option<f64>, p: usize| v.map(|x| format!("{x:.p$e}")).unwrap_or_else(|| "-".into());
            println!("information limit {} (best estimator on the delayed network)", opt(r.info_limit, 4));
            println!(
                "{:<26} {:>12} {:>10} {:>9} {:>9} {:>12} {:>10} {:>7} {:>9}",
                "method", "ss MSE", "+/- 95%", "x KF", "x limit", "predicted", "rho aug", "stable", "msg/step"
            );
            for m in &r.methods {
                let st = match m.stable {
                    Some(true) => "yes",
                    Some(false) => "NO",
                    None => "-",
                };
                println!(
                    "{:<26} {:>12.4e} {:>10.2e} {:>9.3} {:>9} {:>12} {:>10} {:>7} {:>9}",
                    m.method,
                    m.steady_state_mse,
                    m.steady_state_mse_ci95,
                    m.ratio_to_centralized_kf,
                    m.ratio_to_info_limit.map(|x| format!("{x:.3}")).unwrap_or_else(|| "-".into()),
                    opt(m.predicted_mse, 4),
                    m.rho_augmented.map(|x| format!("{x:.6}")).unwrap_or_else(|| "-".into()),
                    st,
                    m.messages_per_step.map(|x| x.to_string()).unwrap_or_else(|| "-".into())
                );
            }
            if let Some(t) = r.optimal_design_seconds {
                println!(
                    "optimal gain design time {t:.2} s (stopped by the {} rule)",
                    r.optimal_stopped_by.as_deref().unwrap_or("?")
                );
            }
            if let Some(stop) = &r.optimal_weights_stop {
                println!("optimal weights: stopped by the {stop} rule (see compare.json: optimal_weights)");
            }
            println!("elapsed {:.2} s; files in {}", r.elapsed_s, out.display());
        }
        Cmd::Filter { sc, measurements, out } => {
            let s = commands::load(sc.scenario.as_deref(), &sc.overrides())?;
            let p = commands::replay(&s, &measurements, &out, ui)?;
            println!("wrote {}", p.display());
        }
    }
    Ok(())
}

fn list(v: &[String]) -> String {
    if v.is_empty() {
        String::new()
    } else {
        format!(": {}", v.join(", "))
    }
}

/// `launch --watch`: the terminal view (or, without a terminal, a text frame every second) in a
/// thread of the launcher. Ctrl-C in the view stops the run as SIGINT would (raw mode turns it
/// into a key).
fn watch_hook() -> delaytrack::ipc::launch::ObserverHook {
    use delaytrack::ipc::observer::{Target, FIND_TIMEOUT};
    use delaytrack::ui::watch::{stdout_is_terminal, watch, WatchEnd, WatchMode, WatchOptions};
    delaytrack::ipc::launch::ObserverHook(std::sync::Arc::new(|out, done| {
        let tui = stdout_is_terminal();
        let o = WatchOptions {
            mode: if tui { WatchMode::Tui } else { WatchMode::Plain },
            interval: Duration::from_millis(if tui { 100 } else { 1000 }),
            ..WatchOptions::default()
        };
        let r = Target::from_out(&out, FIND_TIMEOUT).and_then(|t| watch(t, &o, &done));
        match r {
            Ok((_, WatchEnd::Interrupt)) => {
                // SAFETY: signalling this process.
                unsafe { libc::kill(libc::getpid(), libc::SIGINT) };
            }
            Ok(_) => {}
            Err(e) => eprintln!("warning: the live view ended: {e}"),
        }
    }))
}

/// The deployment summary a newcomer sees after `cargo run --release`.
/// `launch --hosts K`: the domains, the comparison and the cross-domain hop.
fn print_hosts(r: &delaytrack::ipc::multihost::HostsReport) {
    use std::io::Write;
    let mut o = std::io::stdout().lock();
    let j = &r.json;
    let s = &r.summary;
    let _ = writeln!(
        o,
        "deployment       {} sensors over {} domains (run {}), {} mode, {} steps, gains {}",
        s.n_sensors,
        j.domains.len(),
        j.run,
        s.mode.as_str(),
        s.steps,
        s.gains_method
    );
    for d in &j.domains {
        let _ = writeln!(
            o,
            "domain {:<9} sensors {:?}, zenoh {}, prefix {}, {}",
            d.host,
            d.sensors,
            d.endpoint,
            d.prefix.as_deref().unwrap_or("-"),
            d.status
        );
    }
    let _ = writeln!(o, "wall time        {:.3} s ({:.0} steps/s)", s.wall_s, s.steps_per_second);
    let e = &s.latency_us.estimate_to_emulator;
    let _ = writeln!(o, "in-host hop      sensor-node -> link emulator p50 {:.1} us, p99 {:.1} us", e.p50_us, e.p99_us);
    for b in &j.bridges {
        let c = &b["cross_domain_estimate_us"];
        let _ = writeln!(
            o,
            "cross-domain hop into {}: p50 {:.1} us, p99 {:.1} us ({} estimates)",
            b["host"].as_str().unwrap_or("?"),
            c["p50_us"].as_f64().unwrap_or(f64::NAN),
            c["p99_us"].as_f64().unwrap_or(f64::NAN),
            c["count"]
        );
        if let (Some(off), Some(rtt)) = (b["clock_offset_ns"].as_i64(), b["clock_rtt_ns"].as_u64()) {
            let _ = writeln!(
                o,
                "clock offset     of {} to the supervisor's domain {:.1} us (round trip {:.1} us)",
                b["host"].as_str().unwrap_or("?"),
                off as f64 / 1e3,
                rtt as f64 / 1e3
            );
        }
    }
    let _ = match &j.verification {
        Some(v) if v.identical => writeln!(o, "in-process run   identical, byte for byte"),
        Some(v) => writeln!(
            o,
            "in-process run   DIFFERENT: {}",
            v.files.iter().filter(|f| !f.identical).map(|f| f.file.as_str()).collect::<Vec<_>>().join(", ")
        ),
        None => writeln!(o, "in-process run   not compared (--no-verify)"),
    };
    let _ = writeln!(o, "files in         {} (each domain in {}/<host>)", r.out.display(), r.out.display());
}

/// `launch --deployment FILE --host NAME`: one domain; the full summary where the supervisor is.
fn print_domain(r: &delaytrack::ipc::launch::DomainReport) {
    match &r.summary {
        Some(s) => print_launch(&delaytrack::ipc::launch::LaunchReport {
            prefix: r.prefix.clone(),
            summary: s.clone(),
            out: r.out.clone(),
            children: r.children.clone(),
            verification: r.verification.clone(),
        }),
        None => {
            let names: Vec<String> = r.children.iter().map(|c| format!("{} [{}]", c.name, c.pid)).collect();
            println!("domain {} done (launch {}): {}", r.host, r.prefix, names.join(", "));
            println!("files in         {}", r.out.display());
        }
    }
}

fn print_launch(r: &delaytrack::ipc::launch::LaunchReport) {
    // a closed stdout (`| head`) loses the summary, never the run: the files are written
    use std::io::Write;
    let mut o = std::io::stdout().lock();
    let s = &r.summary;
    let f = |v: f64| if v.is_finite() { format!("{v:.1}") } else { "-".into() };
    let _ = writeln!(
        o,
        "deployment       {} sensors, {} mode, {} steps, gains {} (launch {})",
        s.n_sensors,
        s.mode.as_str(),
        s.steps,
        s.gains_method,
        r.prefix
    );
    let names: Vec<String> = r.children.iter().map(|c| format!("{} [{}]", c.name, c.pid)).collect();
    let _ = writeln!(o, "processes        {}: {}", r.children.len(), names.join(", "));
    let _ = writeln!(o, "wall time        {:.3} s ({:.0} steps/s)", s.wall_s, s.steps_per_second);
    let all = &s.latency_us.all;
    let _ = writeln!(
        o,
        "hop latency      p50 {} us, p99 {} us, max {} us ({} hops)",
        f(all.p50_us),
        f(all.p99_us),
        f(all.max_us),
        all.count
    );
    if let Some(l) = &s.release_lateness_us {
        let _ = writeln!(
            o,
            "release lateness p50 {} us, p99 {} us, max {} us; {} ticks late",
            f(l.p50_us),
            f(l.p99_us),
            f(l.max_us),
            s.ticks_late
        );
    }
    let _ = writeln!(
        o,
        "lost / reordered {} / {}; recovered wake-ups {}; interrupted waits {}",
        s.lost, s.out_of_order, s.recovered_wakeups, s.interrupted_waits
    );
    let _ = writeln!(o, "steady-state MSE {:.6e} (final {:.6e})", s.steady_state_mse, s.final_mse);
    let _ = match &r.verification {
        Some(v) if v.identical => writeln!(
            o,
            "in-process run   identical, byte for byte ({})",
            v.files.iter().map(|f| f.file.as_str()).collect::<Vec<_>>().join(", ")
        ),
        Some(v) => writeln!(
            o,
            "in-process run   DIFFERENT: {}",
            v.files.iter().filter(|f| !f.identical).map(|f| f.file.as_str()).collect::<Vec<_>>().join(", ")
        ),
        None => writeln!(o, "in-process run   not compared (--no-verify)"),
    };
    let _ = writeln!(o, "files in         {}", r.out.display());
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "warn".into()))
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()) && std::env::var_os("NO_COLOR").is_none())
        .init();
    let cli = Cli::parse();
    if !matches!(cli.cmd, None | Some(Cmd::Launch { .. } | Cmd::Watch { .. } | Cmd::Role(_))) {
        // `delaytrack simulate ... | head` ends quietly, as a C tool does; the deployment keeps
        // SIGPIPE ignored, so a closed stdout never kills a launcher before its clean-up
        // SAFETY: restoring the default disposition of a signal before any thread starts.
        unsafe { libc::signal(libc::SIGPIPE, libc::SIG_DFL) };
    }
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::from(e.exit_code().clamp(1, 255) as u8)
        }
    }
}
