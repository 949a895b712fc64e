//! `sensor-node --id i`: one sensor's filter of a deployment (started by `delaytrack launch`).

use std::process::ExitCode;

use clap::Parser;
use delaytrack::ipc::{sensor_node::run_sensor_node, RoleArgs};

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
    let cli = Cli::parse();
    match run_sensor_node(&cli.role, cli.id) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::from(e.exit_code().clamp(1, 255) as u8)
        }
    }
}
