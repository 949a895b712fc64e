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
    let result = run_supervisor(&cli.role, &cli.out);
    cli.role.after_exit(result.is_err());
    match result {
        Ok(s) => {
            eprint!("{}", delaytrack::ui::launch::supervisor(&s));
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::from(e.exit_code().clamp(1, 255) as u8)
        }
    }
}
