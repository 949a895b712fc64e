//! `supervisor`: owns the clock and the truth of a deployment (started by `delaytrack launch`).

use std::path::PathBuf;
use std::process::ExitCode;

use clap::Parser;
use delaytrack::deploy::{supervisor::run_supervisor, RoleArgs};

/// Publishes each step's beacon, collects every estimate, writes the results.
#[derive(Parser)]
#[command(name = "supervisor", version)]
struct Cli {
    /// Output folder (the files of `delaytrack simulate` for trial 0, plus summary.json).
    #[arg(long)]
    out: PathBuf,
    #[command(flatten)]
    record: delaytrack::io::record::RecordArgs,
    #[command(flatten)]
    role: RoleArgs,
}

fn main() -> ExitCode {
    delaytrack::ui::init_logging();
    let cli = Cli::parse();
    delaytrack::ui::role_main(env!("CARGO_BIN_NAME"), &cli.role, || {
        run_supervisor(&cli.role, &cli.out, cli.record.record.as_deref()).map(|s| {
            drop(std::io::Write::write_all(&mut std::io::stderr(), delaytrack::ui::launch::supervisor(&s).as_bytes()))
        })
    })
}
