//! `delaytrack`: delay-tolerant distributed target tracking. A thin front end: it parses the
//! arguments, calls the library's command functions, prints a short summary, and maps errors to
//! exit codes (2 for bad input, 1 for failures).

use std::path::PathBuf;
use std::process::ExitCode;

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
    /// Without a subcommand: `simulate` on the built-in paper scenario into `out/`.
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
    /// Override the gain method: lmi, tuned, file, optimal, robust-optimal.
    #[arg(long, value_name = "METHOD")]
    gain: Option<String>,
}

impl ScenarioArgs {
    fn overrides(&self) -> Overrides {
        Overrides {
            steps: self.steps,
            trials: self.trials,
            seed: self.seed,
            delays: self.delays.clone(),
            gain: self.gain.clone(),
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
        /// Design method: lmi (needs the `lmi` feature) or tuned.
        #[arg(long)]
        method: String,
        /// LMI decay bound alpha (default: best found by bisection).
        #[arg(long)]
        alpha: Option<f64>,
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
    },
    /// Every method (centralized KF, consensus with the scenario's gains, naive delays, delay-aware optimal gains, local KF, nonlinear TDOA EKF and consensus) on the same trials; writes compare.json and compare_mse.csv.
    Compare {
        #[command(flatten)]
        sc: ScenarioArgs,
        /// Output folder.
        #[arg(long, default_value = "out-compare")]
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

fn run(cli: Cli) -> Result<(), CommandError> {
    let ui = Ui { quiet: cli.quiet };
    let cmd = cli.cmd.unwrap_or_else(|| Cmd::Simulate {
        sc: ScenarioArgs { scenario: None, steps: None, trials: None, seed: None, delays: None, gain: None },
        out: PathBuf::from("out"),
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
            println!("rho augmented    {:.6} ({})", r.rho_augmented, if r.stable { "stable" } else { "UNSTABLE" });
            println!("elapsed          {:.2} s; files in {}", r.elapsed_s, out.display());
        }
        Cmd::Analyze { sc, json, scan_max } => {
            let s = commands::load(sc.scenario.as_deref(), &sc.overrides())?;
            let (r, g) = commands::analyze_scenario(&s, scan_max, ui)?;
            let limit = commands::info_limit_mse(&s);
            if json {
                let mut v = serde_json::to_value(&r).map_err(|e| CommandError::Failed(e.to_string()))?;
                if let Some(o) = v.as_object_mut() {
                    o.insert("info_limit_mse".into(), limit.into());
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
                println!("verdict: {}", r.verdict);
            }
        }
        Cmd::Design { mut sc, method, alpha, out } => {
            sc.gain = Some(method);
            let mut s = commands::load(sc.scenario.as_deref(), &sc.overrides())?;
            if alpha.is_some() {
                s.spec.gains.alpha = alpha;
            }
            let g = commands::design(&s, &out, ui)?;
            println!("wrote {} gains for {} sensors to {}", g.method, g.gains.len(), out.display());
            for (k, v) in &g.info {
                if k != "delays" {
                    println!("  {k:<16} {v}");
                }
            }
        }
        Cmd::Bench { sc, reps, json, deployment } => {
            let s = commands::load(sc.scenario.as_deref(), &sc.overrides())?;
            let mut figs = delaytrack::bench::bench_in_process(&s, reps, ui)?;
            if deployment {
                figs.extend(delaytrack::bench::bench_deployment(sc.scenario.as_deref(), &sc.overrides(), reps.min(3))?);
                let ratio = figs[0].value / figs[figs.len() - 3].value;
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
        Cmd::Launch { sc, mode, period_ms, out, timeout_s, gains, iox_config } => {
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
                bin_dir: None,
                quiet: cli.quiet,
            };
            let r = launch(&opts).map_err(|e| match e.exit_code() {
                2 => CommandError::Input(e.to_string()),
                _ => CommandError::Failed(e.to_string()),
            })?;
            let s = &r.summary;
            let f = |v: &serde_json::Value| v.as_f64().map(|x| format!("{x:.1}")).unwrap_or_else(|| "-".into());
            println!(
                "launch           {} ({} mode, {} sensors, {} steps)",
                r.prefix,
                s["mode"].as_str().unwrap_or("?"),
                s["n_sensors"],
                s["steps"]
            );
            println!(
                "wall time        {:.3} s ({:.0} steps/s)",
                s["wall_s"].as_f64().unwrap_or(f64::NAN),
                s["steps_per_second"].as_f64().unwrap_or(f64::NAN)
            );
            let all = &s["latency_us"]["all"];
            println!(
                "hop latency      p50 {} us, p99 {} us, max {} us",
                f(&all["p50_us"]),
                f(&all["p99_us"]),
                f(&all["max_us"])
            );
            if let Some(l) = s.get("release_lateness_us").filter(|l| !l.is_null()) {
                println!(
                    "release lateness p50 {} us, p99 {} us, max {} us",
                    f(&l["p50_us"]),
                    f(&l["p99_us"]),
                    f(&l["max_us"])
                );
            }
            println!("lost / reordered {} / {}", s["lost"], s["out_of_order"]);
            println!(
                "steady-state MSE {:.6e}; files in {}",
                s["steady_state_mse"].as_f64().unwrap_or(f64::NAN),
                r.out.display()
            );
        }
        Cmd::Compare { sc, out } => {
            let s = commands::load(sc.scenario.as_deref(), &sc.overrides())?;
            let r = commands::compare(&s, &out, ui)?;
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

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "warn".into()))
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::from(e.exit_code() as u8)
        }
    }
}
