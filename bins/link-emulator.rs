//! `link-emulator`: the per-link delay lines of a deployment (started by `delaytrack launch`).

use std::process::ExitCode;

use clap::Parser;
use delaytrack::deploy::{link_emulator::run_link_emulator, RoleArgs};

/// Holds every estimate for its link delay, then releases it to the receiving sensor-node.
#[derive(Parser)]
#[command(name = "link-emulator", version)]
struct Cli {
    #[command(flatten)]
    role: RoleArgs,
}

fn main() -> ExitCode {
    delaytrack::ui::init_logging();
    let cli = Cli::parse();
    delaytrack::ui::role_main(env!("CARGO_BIN_NAME"), &cli.role, || run_link_emulator(&cli.role))
}
