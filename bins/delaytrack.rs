//! `delaytrack`: delay-tolerant distributed target tracking. A thin front end: it parses the
//! arguments ([`delaytrack::ui::cli`]), calls the library's command functions, prints the text
//! the library renders ([`delaytrack::ui`]), and maps errors to exit codes in one place
//! ([`commands::exit_code_of`]: 2 for bad input, 1 for failures; the deployment adds 128 +
//! signal when stopped by SIGINT/SIGTERM/SIGHUP and 124 for a timed-out role).

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{bail, Context};
use clap::Parser;
use delaytrack::commands::{self, Ui};
use delaytrack::run::overrides::{GainArgs, ScenarioArgs};
use delaytrack::run::scenario::{GainMethod, Overrides};
use delaytrack::ui;
use delaytrack::ui::cli::{BenchArgs, Cli, Cmd, LaunchArgs, RoleCmd, WeightsKind};

/// Runs one command: each arm calls the command's function.
fn run(cmd: Cmd, quiet: bool) -> anyhow::Result<()> {
    // the progress bars on a terminal; without one, a progress line every few seconds from
    // the long commands; nothing with --quiet
    let bars = Ui { quiet };
    let _heartbeat = cmd.long_name().map(|name| bars.heartbeat(name));
    match cmd {
        Cmd::Simulate { sc, gain, mc, out, record, record_trial, .. } => {
            let record = record.record.map(|p| (p, record_trial));
            simulate(&sc.overrides_with(&gain, mc.trials), &sc, &out, record, bars)
        }
        Cmd::Analyze { sc, gain, json, scan_max, .. } => analyze(&sc, &gain, json, scan_max, bars),
        Cmd::Design { sc, method, alpha, weights, matrix_iterations, out, .. } => {
            design(sc, method, alpha, weights, matrix_iterations, &out, bars)
        }
        Cmd::Bench { args, .. } => bench(args, bars),
        #[cfg(feature = "plot")]
        Cmd::Paper { sc, gain, mc, out, scan_max, sensor, no_compare, .. } => {
            paper(&sc, sc.overrides_with(&gain, mc.trials), &out, scan_max, sensor, no_compare, bars)
        }
        #[cfg(feature = "plot")]
        Cmd::Plot { dir, out, sensor } => plot(&dir, out, sensor),
        #[cfg(not(feature = "plot"))]
        Cmd::Paper { .. } | Cmd::Plot { .. } => Err(commands::no_plot().into()),
        Cmd::Launch { args, .. } => launch(args, quiet),
        Cmd::Watch { out, prefix, iox_config, json, plain, interval_ms, limit, timeout_s, foxglove } => {
            let foxglove = foxglove.foxglove;
            let c = ui::watch::WatchCommand {
                out,
                prefix,
                iox_config,
                json,
                plain,
                interval_ms,
                limit,
                timeout_s,
                foxglove,
            };
            Ok(ui::watch::watch_command(&c)?)
        }
        Cmd::Smoke { out, bin_dir, require_python, json } => smoke(out, bin_dir, require_python, json),
        Cmd::Clean { iox_config } => clean(iox_config.as_deref()),
        Cmd::Role(r) => role(r),
        Cmd::Links { sc, gain, mc, drops, out, .. } => {
            links(&sc, &sc.overrides_with(&gain, mc.trials), &drops, &out, bars)
        }
        Cmd::Compare { sc, gain, mc, matrix_iterations, quick, skip_designs, peer, out, .. } => {
            let matrix_iterations = if quick { commands::compare::QUICK_MATRIX_ITERATIONS } else { matrix_iterations };
            let o = commands::compare::CompareOptions {
                matrix_iterations,
                quick,
                peer_rounds: peer.peer_rounds,
                skip_designs,
            };
            compare(&sc, &sc.overrides_with(&gain, mc.trials), &o, &out, bars)
        }
        Cmd::Filter { sc, gain, measurements, out, .. } => filter(&sc, &gain, &measurements, &out, bars),
    }
}

fn simulate(
    ov: &Overrides,
    sc: &ScenarioArgs,
    out: &Path,
    record: Option<(PathBuf, u64)>,
    bars: Ui,
) -> anyhow::Result<()> {
    let _held = hold(out)?;
    let s = commands::load(sc.scenario.as_deref(), ov)?;
    let record = record.as_ref().map(|(p, t)| (p.as_path(), *t));
    let r = commands::simulate::simulate_recorded(&s, out, record, bars)?;
    print!("{}", ui::simulate::simulate(&r, s.n(), out));
    if let Some((path, trial)) = record {
        println!("recording        trial {trial} in {}", path.display());
    }
    Ok(())
}

fn analyze(sc: &ScenarioArgs, gain: &GainArgs, json: bool, scan_max: usize, bars: Ui) -> anyhow::Result<()> {
    let s = commands::load(sc.scenario.as_deref(), &sc.overrides_with(gain, None))?;
    let a = commands::analyze::analyze_all(&s, scan_max, bars)?;
    if json {
        print!("{}", ui::analyze::analyze_json(&a).context("writing the analysis as JSON")?);
    } else {
        print!("{}", ui::analyze::analyze(&a));
    }
    Ok(())
}

fn design(
    sc: ScenarioArgs,
    method: GainMethod,
    alpha: Option<f64>,
    weights: WeightsKind,
    matrix_iterations: usize,
    out: &Path,
    bars: Ui,
) -> anyhow::Result<()> {
    if weights == WeightsKind::Matrix && method != GainMethod::Optimal {
        return Err(commands::CommandError::Input(format!(
            "--weights matrix designs the weights jointly with the optimal gain: use --method optimal, not {}",
            method.as_str()
        ))
        .into());
    }
    let s = commands::load(sc.scenario.as_deref(), &Overrides { alpha, gain: Some(method), ..sc.overrides() })?;
    let g = match weights {
        WeightsKind::Matrix => commands::design_matrix_weights(&s, out, bars, matrix_iterations)?,
        WeightsKind::Scalar => commands::design(&s, out, bars)?,
    };
    print!("{}", ui::analyze::design(&g, out));
    Ok(())
}

/// `bench`: `--scaling`; the cases (the default, `--case`, `--deployment --hosts K`); or the
/// figures (`--case figures`, `--deployment` alone).
fn bench(b: BenchArgs, bars: Ui) -> anyhow::Result<()> {
    use delaytrack::commands::bench::{self, run_cases, Case, CaseOptions, DEFAULT_CASES};
    if b.scaling {
        let dir = bench::scaling_dir(b.sc.scenario.as_deref());
        let rows = bench::bench_scaling(&dir, &b.sizes, b.sc.steps.unwrap_or(200))?;
        if b.json {
            print!("{}", ui::pretty_json(&rows).context("writing the scaling rows as JSON")?);
        } else {
            print!("{}", ui::bench::scaling(&rows));
        }
    } else if (!b.deployment || b.hosts.is_some()) && !b.cases.contains(&Case::Figures) {
        // --deployment --hosts K: the hosts case (and any case named with --case)
        let cases = match (b.hosts, b.cases.is_empty()) {
            (Some(_), _) => b.cases.into_iter().chain([Case::Hosts]).collect(),
            (None, true) => DEFAULT_CASES.to_vec(),
            (None, false) => b.cases,
        };
        let o = CaseOptions {
            sc: b.sc,
            gain: b.gain,
            reps: b.reps,
            ipc_rounds: b.ipc_rounds,
            deploy_steps: b.deploy_steps,
            rt_seconds: b.rt_seconds,
            periods_ms: b.periods_ms,
            rt_priority: b.rt_priority,
            cpus: b.cpus,
            spin_us: b.spin_us,
            timeout_s: b.timeout_s,
            hosts: b.hosts.unwrap_or(0) as usize,
        };
        o.check()?;
        let json = b.json;
        run_cases(&cases, &o, bars, |v| print!("{}", ui::bench::case(&v, json)))?;
    } else {
        let s = commands::load(b.sc.scenario.as_deref(), &b.sc.overrides_with(&b.gain, None))?;
        let figs = bench::bench_figures(&s, &b.sc, &b.gain, b.reps, b.deployment, bars)?;
        if b.json {
            print!("{}", ui::pretty_json(&figs).context("writing the figures as JSON")?);
        } else {
            print!("{}", ui::bench::figures(&s, &figs, b.reps));
        }
    }
    Ok(())
}

#[cfg(feature = "plot")]
fn paper(
    sc: &ScenarioArgs,
    overrides: Overrides,
    out: &Path,
    scan_max: usize,
    sensor: usize,
    no_compare: bool,
    bars: Ui,
) -> anyhow::Result<()> {
    let _held = hold(out)?;
    let opts = delaytrack::commands::paper::PaperOptions {
        scenario: sc.scenario.clone(),
        overrides,
        scan_max,
        sensor,
        compare: !no_compare,
        ..Default::default()
    };
    let r = delaytrack::commands::paper::paper(&opts, out, bars)?;
    print!("{}", ui::paper::paper(&r, out));
    Ok(())
}

#[cfg(feature = "plot")]
fn plot(dir: &Path, out: Option<PathBuf>, sensor: usize) -> anyhow::Result<()> {
    let out = out.unwrap_or_else(|| dir.join("figures"));
    let _held = hold(&out)?;
    let files = delaytrack::io::plot::plot_output_dir(dir, &out, sensor).map_err(commands::CommandError::Plot)?;
    print!("{}", ui::paper::wrote(&files));
    Ok(())
}

/// `launch` (also the bare `delaytrack`): one host, `--hosts K` domains on this machine, or one
/// domain of a multi-machine run (`--deployment`, `--host`).
fn launch(args: LaunchArgs, quiet: bool) -> anyhow::Result<()> {
    use delaytrack::deploy::launch::{launch, launch_domain, DomainTarget};
    use delaytrack::deploy::multihost::{launch_hosts, HostsOptions};
    let _held = hold(&args.out)?;
    let json = args.json;
    let observer = match &args.foxglove.foxglove {
        Some(addr) => Some(ui::watch::foxglove_hook(addr.clone())),
        None => args.watch.then(ui::watch::launch_hook),
    };
    let opts = commands::launch::options(args, quiet, observer);
    let a = &opts.args;
    let launched = if let Some(k) = a.hosts {
        launch_hosts(&opts, &HostsOptions { hosts: k, placement: a.placement.clone(), port_base: a.zenoh_port })
            .map(|r| (ui::launch::hosts(&r), Some(ui::launch::hosts_json(&r)), r.verdict.clone(), r.json.run.clone()))
    } else if let (Some(deployment), Some(host)) = (a.deployment.clone(), a.host.clone()) {
        launch_domain(&opts, &DomainTarget { deployment, host })
            .map(|r| (ui::launch::domain(&r), None, r.verdict.clone(), r.prefix.clone()))
    } else {
        launch(&opts)
            .map(|r| (ui::launch::launch(&r), Some(ui::launch::launch_json(&r)), r.verdict.clone(), r.prefix.clone()))
    };
    // a closed stdout (`| head`) loses the summary, never the run: the files are written
    let (text, summary, verdict, prefix) = match launched {
        Ok(r) => r,
        Err(e) => {
            if json {
                let v = ui::launch::launch_failed_json(&e.to_string(), e.exit_code());
                let _ = writeln!(std::io::stdout().lock(), "{v}");
            }
            return Err(e.into());
        }
    };
    let text = match (json, summary) {
        (true, Some(v)) => format!("{v}\n"),
        _ => text,
    };
    let _ = std::io::stdout().lock().write_all(text.as_bytes());
    Ok(verdict.into_result(&prefix)?)
}

fn smoke(out: PathBuf, bin_dir: Option<PathBuf>, require_python: bool, json: bool) -> anyhow::Result<()> {
    let _held = hold(&out)?;
    let require_python = require_python || std::env::var_os("DELAYTRACK_REQUIRE_PYTHON").is_some_and(|v| v == "1");
    let o = commands::smoke::SmokeOptions { out, bin_dir, require_python, exe: None };
    let r = commands::smoke::smoke(&o)?;
    if json {
        println!("{}", serde_json::to_string(&r).context("writing the smoke verdict as JSON")?);
    } else {
        print!("{}", ui::launch::smoke(&r));
    }
    if !r.ok {
        let failed: Vec<&str> = r.checks.iter().filter(|c| c.result == "fail").map(|c| c.name).collect();
        bail!("smoke test failed: {}", failed.join(", "));
    }
    Ok(())
}

fn clean(iox_config: Option<&Path>) -> anyhow::Result<()> {
    let s = commands::clean::clean(iox_config)?;
    print!("{}", ui::launch::clean(&s));
    if !s.left.is_empty() {
        bail!("could not remove: {}", s.left.join(", "));
    }
    Ok(())
}

/// `delaytrack role ...`: one process of a deployment (and bench's ping-pong peers).
fn role(r: RoleCmd) -> anyhow::Result<()> {
    use delaytrack::deploy::{link_emulator, sensor_node, supervisor, IpcError, RoleArgs};
    match &r {
        RoleCmd::FloorPeer { iox_config, payload, cpu, parent } => {
            return Ok(delaytrack::deploy::floor::run_floor_peer(iox_config, payload, *cpu, *parent)?);
        }
        #[cfg(feature = "zenoh")]
        RoleCmd::ZenohFloorPeer { run, ports, bytes, parent } => {
            let ports: [u16; 2] = ports
                .clone()
                .try_into()
                .map_err(|p: Vec<u16>| IpcError::Input(format!("--ports: two ports, got {}", p.len())))?;
            return Ok(delaytrack::deploy::zenoh_floor::run_zenoh_floor_peer(run, ports, *bytes, *parent)?);
        }
        #[cfg(not(feature = "zenoh"))]
        RoleCmd::ZenohFloorPeer { .. } => return Err(commands::bench::no_zenoh().into()),
        _ => {}
    }
    // a role started in SCHED_FIFO (launch --rt-priority) takes no page fault in the run
    delaytrack::deploy::sched::lock_memory_if_realtime("role");
    let (role, result): (&RoleArgs, _) = match &r {
        RoleCmd::Supervisor { out, record, role } => {
            let r = supervisor::run_supervisor(role, out, record.record.as_deref());
            (role, r.map(|s| drop(write!(std::io::stderr(), "{}", ui::launch::supervisor(&s)))))
        }
        RoleCmd::SensorNode { id, link_times, role } => {
            (role, sensor_node::run_sensor_node(role, *id, link_times.link_times.as_deref()))
        }
        RoleCmd::LinkEmulator { role } => (role, link_emulator::run_link_emulator(role)),
        #[cfg(feature = "zenoh")]
        RoleCmd::Bridge { out, role } => (role, delaytrack::deploy::bridge::run_bridge(role, out.as_deref())),
        #[cfg(not(feature = "zenoh"))]
        RoleCmd::Bridge { role, .. } => (role, Err(IpcError::no_zenoh("bridge"))),
        RoleCmd::FloorPeer { .. } | RoleCmd::ZenohFloorPeer { .. } => unreachable!("handled above"),
    };
    role.after_exit(result.is_err());
    Ok(result?)
}

fn links(sc: &ScenarioArgs, ov: &Overrides, drops: &[f64], out: &Path, bars: Ui) -> anyhow::Result<()> {
    let _held = hold(out)?;
    let s = commands::load(sc.scenario.as_deref(), ov)?;
    let r = delaytrack::commands::links::links(&s, drops, out, bars)?;
    print!("{}", ui::compare::links(&r, s.n(), s.system.delays.taubar(), out));
    Ok(())
}

fn compare(
    sc: &ScenarioArgs,
    ov: &Overrides,
    o: &commands::compare::CompareOptions,
    out: &Path,
    bars: Ui,
) -> anyhow::Result<()> {
    let _held = hold(out)?;
    let s = commands::load(sc.scenario.as_deref(), ov)?;
    let r = commands::compare::compare_opts(&s, out, bars, o)?;
    print!("{}", ui::compare::compare(&r, s.n(), out));
    Ok(())
}

fn filter(sc: &ScenarioArgs, gain: &GainArgs, measurements: &Path, out: &Path, bars: Ui) -> anyhow::Result<()> {
    let _held = hold(out)?;
    let s = commands::load(sc.scenario.as_deref(), &sc.overrides_with(gain, None))?;
    let p = commands::replay(&s, measurements, out, bars)?;
    print!("{}", ui::simulate::filter(&p));
    Ok(())
}

/// Takes the output folder `out` for the life of the command: a second command into a folder a
/// live run holds is refused (exit 2) naming the run's pid.
fn hold(out: &Path) -> Result<delaytrack::io::output::OutLock, commands::CommandError> {
    Ok(delaytrack::io::output::OutLock::acquire(out)?)
}

fn main() -> ExitCode {
    ui::init_logging();
    let cli = Cli::parse();
    if !Cmd::is_deployment(cli.cmd.as_ref()) {
        // `delaytrack simulate ... | head` ends quietly, as a C tool does; the deployment keeps
        // SIGPIPE ignored, so a closed stdout never kills a launcher before its clean-up
        // SAFETY: restoring the default disposition of a signal before any thread starts.
        unsafe { libc::signal(libc::SIGPIPE, libc::SIG_DFL) };
    }
    let cmd = cli.cmd.unwrap_or_else(Cmd::default_launch);
    let quiet = match cmd.progress() {
        Some(p) => Ok(cli.quiet || p.quiet),
        None if cli.quiet => Err(anyhow::Error::new(commands::CommandError::Input(
            "--quiet: this command shows no progress bars (only the commands that run a scenario take --quiet)".into(),
        ))),
        None => Ok(false),
    };
    match quiet.and_then(|quiet| run(cmd, quiet)) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            // stderr may be a full disk or a closed pipe: the exit code still says it
            let _ = writeln!(std::io::stderr(), "error: {}", ui::error_message(e.as_ref()));
            ExitCode::from(commands::exit_code_of(e.as_ref()).clamp(1, 255) as u8)
        }
    }
}
