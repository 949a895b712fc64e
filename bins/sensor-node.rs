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
    link_times: delaytrack::io::link_times::LinkTimesArgs,
    #[command(flatten)]
    role: RoleArgs,
}

fn main() -> ExitCode {
    delaytrack::ui::init_logging();
    let cli = Cli::parse();
    delaytrack::ui::role_main(env!("CARGO_BIN_NAME"), &cli.role, || {
        run_sensor_node(&cli.role, cli.id, cli.link_times.link_times.as_deref())
    })
}
