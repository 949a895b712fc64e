//! `link-emulator`: the per-link delay lines of a deployment (started by `delaytrack launch`).

use std::process::ExitCode;

use clap::Parser;
use delaytrack::ipc::{link_emulator::run_link_emulator, RoleArgs};

/// Holds every estimate for its link delay, then releases it to the receiving sensor-node.
#[derive(Parser)]
#[command(name = "link-emulator", version)]
struct Cli {
    #[command(flatten)]
    role: RoleArgs,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match run_link_emulator(&cli.role) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::from(e.exit_code().clamp(1, 255) as u8)
        }
    }
}
