//! `sensor-node --id i`: one sensor's filter of a deployment (started by `delaytrack launch`).

use std::process::ExitCode;

use clap::Parser;
use delaytrack::deploy::{sensor_node::run_sensor_node, RoleArgs};

/// Waits for its beacon and the neighbour estimates due, steps the filter, publishes its estimate.
#[derive(Parser)]
#[command(name = "sensor-node", version)]
struct Cli {
    /// Sensor id (0-based).
    #[arg(long)]
    id: usize,
    #[command(flatten)]
    role: RoleArgs,
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "warn".into()))
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()) && std::env::var_os("NO_COLOR").is_none())
        .init();
    let cli = Cli::parse();
    // started in SCHED_FIFO (launch --rt-priority): no page fault in the run
    delaytrack::deploy::sched::lock_memory_if_realtime(env!("CARGO_BIN_NAME"));
    let result = run_sensor_node(&cli.role, cli.id);
    cli.role.after_exit(result.is_err());
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::from(e.exit_code().clamp(1, 255) as u8)
        }
    }
}
