//! `delaytrack`: delay-tolerant distributed target tracking. A thin front end: it parses the
//! arguments ([`delaytrack::ui::cli`]), calls the library's command functions, prints the text
//! the library renders ([`delaytrack::ui`]), and maps errors to exit codes in one place
//! ([`commands::exit_code_of`]: 2 for bad input, 1 for failures; the deployment adds 128 +
//! signal when stopped by SIGINT/SIGTERM/SIGHUP and 124 for a timed-out role).

use std::io::Write;
use std::process::ExitCode;

use anyhow::{bail, Context};
use clap::Parser;
use delaytrack::commands::{self, Ui};
use delaytrack::deploy::launch::LaunchOptions;
use delaytrack::run::scenario::{GainMethod, Overrides};
use delaytrack::ui::{self, cli::Cli, cli::Cmd, cli::RoleCmd, cli::WeightsKind};

fn run(cli: Cli) -> anyhow::Result<()> {
    let quiet = cli.quiet;
    // the progress bars (none with --quiet or without a terminal)
    let bars = Ui { quiet };
    match cli.cmd.unwrap_or_else(Cmd::default_launch) {
        Cmd::Simulate { sc, out } => {
            let _held = hold(&out)?;
            let s = commands::load(sc.scenario.as_deref(), &sc.overrides())?;
            let r = commands::simulate(&s, &out, bars)?;
            print!("{}", ui::simulate::simulate(&r, s.n(), &out));
        }
        Cmd::Analyze { sc, json, scan_max } => {
            let s = commands::load(sc.scenario.as_deref(), &sc.overrides())?;
            let a = commands::analyze::analyze_all(&s, scan_max, bars)?;
            if json {
                print!("{}", ui::analyze::analyze_json(&a).context("writing the analysis as JSON")?);
            } else {
                print!("{}", ui::analyze::analyze(&a));
            }
        }
        Cmd::Design { mut sc, method, alpha, weights, matrix_iterations, out } => {
            if weights == WeightsKind::Matrix && method != GainMethod::Optimal {
                return Err(commands::CommandError::Input(format!(
                    "--weights matrix designs the weights jointly with the optimal gain: use --method optimal, not {}",
                    method.as_str()
                ))
                .into());
            }
            sc.gain = Some(method);
            let s = commands::load(sc.scenario.as_deref(), &Overrides { alpha, ..sc.overrides() })?;
            let g = match weights {
                WeightsKind::Matrix => commands::design_matrix_weights(&s, &out, bars, matrix_iterations)?,
                WeightsKind::Scalar => commands::design(&s, &out, bars)?,
            };
            print!("{}", ui::analyze::design(&g, &out));
        }
        Cmd::Bench { scaling: true, sizes, sc, json, .. } => {
            let dir = delaytrack::commands::bench::scaling_dir(sc.scenario.as_deref());
            let rows = delaytrack::commands::bench::bench_scaling(&dir, &sizes, sc.steps.unwrap_or(200))?;
            if json {
                print!("{}", ui::pretty_json(&rows).context("writing the scaling rows as JSON")?);
            } else {
                print!("{}", ui::bench::scaling(&rows));
            }
        }
        Cmd::Bench {
            sc,
            reps,
            json,
            deployment,
            hosts,
            cases,
            ipc_rounds,
            deploy_steps,
            rt_seconds,
            periods_ms,
            rt_priority,
            cpus,
            spin_us,
            ..
        } if (!deployment || hosts.is_some()) && !cases.contains(&delaytrack::commands::bench::Case::Figures) => {
            use delaytrack::commands::bench::{run_cases, Case, CaseOptions, DEFAULT_CASES};
            // --deployment --hosts K: the hosts case (and any case named with --case)
            let cases = match (hosts, cases.is_empty()) {
                (Some(_), _) => cases.into_iter().chain([Case::Hosts]).collect(),
                (None, true) => DEFAULT_CASES.to_vec(),
                (None, false) => cases,
            };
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
                hosts: hosts.unwrap_or(0) as usize,
            };
            o.check()?;
            run_cases(&cases, &o, bars, |v| print!("{}", ui::bench::case(&v, json)))?;
        }
        Cmd::Bench { sc, reps, json, deployment, .. } => {
            let s = commands::load(sc.scenario.as_deref(), &sc.overrides())?;
            let figs = delaytrack::commands::bench::bench_figures(
                &s,
                sc.scenario.as_deref(),
                &sc.overrides(),
                reps,
                deployment,
                bars,
            )?;
            if json {
                print!("{}", ui::pretty_json(&figs).context("writing the figures as JSON")?);
            } else {
                print!("{}", ui::bench::figures(&s, &figs, reps));
            }
        }
        #[cfg(feature = "plot")]
        Cmd::Paper { sc, out, scan_max, sensor, no_compare } => {
            let _held = hold(&out)?;
            let opts = delaytrack::commands::paper::PaperOptions {
                scenario: sc.scenario.clone(),
                overrides: sc.overrides(),
                scan_max,
                sensor,
                compare: !no_compare,
                ..Default::default()
            };
            let r = delaytrack::commands::paper::paper(&opts, &out, bars)?;
            print!("{}", ui::paper::paper(&r, &out));
        }
        #[cfg(feature = "plot")]
        Cmd::Plot { dir, out, sensor } => {
            let out = out.unwrap_or_else(|| dir.join("figures"));
            let _held = hold(&out)?;
            let files =
                delaytrack::io::plot::plot_output_dir(&dir, &out, sensor).map_err(commands::CommandError::Plot)?;
            print!("{}", ui::paper::wrote(&files));
        }
        #[cfg(not(feature = "plot"))]
        Cmd::Paper { .. } | Cmd::Plot { .. } => return Err(commands::no_plot().into()),
        Cmd::Launch {
            sc,
            mode,
            period_ms,
            out,
            timeout_s,
            max_late_ticks,
            json,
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
            let _held = hold(&out)?;
            let opts = LaunchOptions {
                scenario: sc.scenario.clone(),
                overrides: sc.overrides(),
                gains,
                iox_config,
                mode,
                period_ms,
                out,
                timeout_s,
                run_timeout_s: None,
                bin_dir,
                verify: !no_verify,
                quiet,
                observer: watch.then(ui::watch::launch_hook),
                rt_priority,
                cpus,
                spin_us,
                max_late: max_late_ticks,
            };
            let launched = if let Some(k) = hosts {
                use delaytrack::deploy::multihost::{launch_hosts, HostsOptions};
                launch_hosts(&opts, &HostsOptions { hosts: k, placement, port_base: zenoh_port }).map(|r| {
                    (ui::launch::hosts(&r), Some(ui::launch::hosts_json(&r)), r.verdict.clone(), r.json.run.clone())
                })
            } else if let (Some(deployment), Some(host)) = (deployment, host) {
                use delaytrack::deploy::launch::{launch_domain, DomainTarget};
                launch_domain(&opts, &DomainTarget { deployment, host })
                    .map(|r| (ui::launch::domain(&r), None, r.verdict.clone(), r.prefix.clone()))
            } else {
                delaytrack::deploy::launch::launch(&opts).map(|r| {
                    (ui::launch::launch(&r), Some(ui::launch::launch_json(&r)), r.verdict.clone(), r.prefix.clone())
                })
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
            verdict.into_result(&prefix)?;
        }
        Cmd::Watch { out, prefix, iox_config, json, plain, interval_ms, limit, timeout_s } => {
            let c = ui::watch::WatchCommand { out, prefix, iox_config, json, plain, interval_ms, limit, timeout_s };
            ui::watch::watch_command(&c)?;
        }
        Cmd::Smoke { out, bin_dir, require_python, json } => {
            let _held = hold(&out)?;
            let require_python =
                require_python || std::env::var_os("DELAYTRACK_REQUIRE_PYTHON").is_some_and(|v| v == "1");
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
        }
        Cmd::Clean { iox_config } => {
            use delaytrack::deploy::{cleanup, launch::base_config};
            let base = base_config(iox_config.as_deref())?;
            cleanup::check_root_safety(&cleanup::base_root(&base))?;
            let s = cleanup::sweep_stale(&base, None);
            print!("{}", ui::launch::clean(&s));
            if !s.left.is_empty() {
                bail!("could not remove: {}", s.left.join(", "));
            }
        }
        Cmd::Role(RoleCmd::FloorPeer { iox_config, payload, cpu, parent }) => {
            delaytrack::deploy::floor::run_floor_peer(&iox_config, &payload, cpu, parent)?;
        }
        #[cfg(feature = "zenoh")]
        Cmd::Role(RoleCmd::ZenohFloorPeer { run, ports, bytes, parent }) => {
            let ports: [u16; 2] = ports.try_into().map_err(|p: Vec<u16>| {
                delaytrack::deploy::IpcError::Input(format!("--ports: two ports, got {}", p.len()))
            })?;
            delaytrack::deploy::zenoh_floor::run_zenoh_floor_peer(&run, ports, bytes, parent)?;
        }
        #[cfg(not(feature = "zenoh"))]
        Cmd::Role(RoleCmd::ZenohFloorPeer { .. }) => return Err(delaytrack::commands::bench::no_zenoh().into()),
        Cmd::Role(r) => {
            use delaytrack::deploy::{link_emulator, sensor_node, supervisor, RoleArgs};
            // a role started in SCHED_FIFO (launch --rt-priority) takes no page fault in the run
            delaytrack::deploy::sched::lock_memory_if_realtime("role");
            let (role, result): (&RoleArgs, _) = match &r {
                RoleCmd::Supervisor { out, role } => {
                    (role, supervisor::run_supervisor(role, out).map(|s| eprint!("{}", ui::launch::supervisor(&s))))
                }
                RoleCmd::SensorNode { id, role } => (role, sensor_node::run_sensor_node(role, *id)),
                RoleCmd::LinkEmulator { role } => (role, link_emulator::run_link_emulator(role)),
                #[cfg(feature = "zenoh")]
                RoleCmd::Bridge { out, role } => (role, delaytrack::deploy::bridge::run_bridge(role, out.as_deref())),
                #[cfg(not(feature = "zenoh"))]
                RoleCmd::Bridge { role, .. } => (
                    role,
                    Err(delaytrack::deploy::IpcError::Input(
                        "bridge: this build has no Zenoh transport (build with --features zenoh)".into(),
                    )),
                ),
                RoleCmd::FloorPeer { .. } | RoleCmd::ZenohFloorPeer { .. } => unreachable!("handled above"),
            };
            role.after_exit(result.is_err());
            result?;
        }
        Cmd::Links { sc, drops, out } => {
            let _held = hold(&out)?;
            let s = commands::load(sc.scenario.as_deref(), &sc.overrides())?;
            let r = delaytrack::commands::links::links(&s, &drops, &out, bars)?;
            print!("{}", ui::compare::links(&r, s.n(), s.system.delays.taubar(), &out));
        }
        Cmd::Compare { sc, matrix_iterations, out } => {
            let _held = hold(&out)?;
            let s = commands::load(sc.scenario.as_deref(), &sc.overrides())?;
            let r = commands::compare::compare_with(&s, &out, bars, matrix_iterations)?;
            print!("{}", ui::compare::compare(&r, s.n(), &out));
        }
        Cmd::Filter { sc, measurements, out } => {
            let _held = hold(&out)?;
            let s = commands::load(sc.scenario.as_deref(), &sc.overrides())?;
            let p = commands::replay(&s, &measurements, &out, bars)?;
            print!("{}", ui::simulate::filter(&p));
        }
    }
    Ok(())
}

/// Takes the output folder `out` for the life of the command: a second command into a folder a
/// live run holds is refused (exit 2) naming the run's pid.
fn hold(out: &std::path::Path) -> Result<delaytrack::io::output::OutLock, commands::CommandError> {
    Ok(delaytrack::io::output::OutLock::acquire(out)?)
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "warn".into()))
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()) && std::env::var_os("NO_COLOR").is_none())
        .init();
    let cli = Cli::parse();
    if !Cmd::is_deployment(cli.cmd.as_ref()) {
        // `delaytrack simulate ... | head` ends quietly, as a C tool does; the deployment keeps
        // SIGPIPE ignored, so a closed stdout never kills a launcher before its clean-up
        // SAFETY: restoring the default disposition of a signal before any thread starts.
        unsafe { libc::signal(libc::SIGPIPE, libc::SIG_DFL) };
    }
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {}", ui::error_message(e.as_ref()));
            ExitCode::from(commands::exit_code_of(e.as_ref()).clamp(1, 255) as u8)
        }
    }
}
