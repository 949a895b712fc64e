//! Terminal front ends: the command line ([`cli`]), the progress bars the commands draw
//! ([`progress::Ui`]), the live view of a launch ([`watch`]), and the text every command prints,
//! one module per command (each `fn` returns the text, so tests can read it): [`simulate`]
//! (also `filter`), [`analyze`] (also `design`), [`compare`] (also `links`), [`bench`],
//! [`paper`] (also `plot`), [`launch`] (also `clean` and the supervisor role).

pub mod analyze;
pub mod bench;
pub mod cli;
pub mod compare;
pub mod launch;
#[cfg(feature = "plot")]
pub mod paper;
pub mod simulate;
pub mod watch;

use std::io::Write as _;

/// The text written by `f` (writing to a `String` cannot fail).
pub(crate) fn text(f: impl FnOnce(&mut String) -> std::fmt::Result) -> String {
    let mut s = String::new();
    // a String never refuses a write: the only error `f` returns is its own, and it has none
    let _ = f(&mut s);
    s
}

/// A table cell: `v` with `p` decimals, `-` when absent.
pub(crate) fn fixed(v: Option<f64>, p: usize) -> String {
    v.map_or_else(|| "-".into(), |x| format!("{x:.p$}"))
}

/// A table cell: `v` in scientific notation with `p` decimals, `-` when absent.
pub(crate) fn sci(v: Option<f64>, p: usize) -> String {
    v.map_or_else(|| "-".into(), |x| format!("{x:.p$e}"))
}

/// A table cell: `v`, `-` when absent.
pub(crate) fn or_dash<T: std::fmt::Display>(v: Option<T>) -> String {
    v.map_or_else(|| "-".into(), |x| x.to_string())
}

/// `v` as pretty-printed JSON with a newline (`analyze --json`, `bench --json`).
pub fn pretty_json<T: serde::Serialize + ?Sized>(v: &T) -> Result<String, serde_json::Error> {
    Ok(format!("{}\n", serde_json::to_string_pretty(v)?))
}

/// Logging for every program of the project: to stderr, filtered by `RUST_LOG` (default
/// `warn`), in colour only on a terminal and without `NO_COLOR`. iceoryx2's own log (its
/// console logger) shows errors only, unless `IOX2_LOG_LEVEL` says otherwise: its warnings
/// about shared memory an ended launch removed (`The static storage was already removed ...`)
/// are no news to the user.
pub fn init_logging() {
    iceoryx2::prelude::set_log_level_from_env_or(iceoryx2::prelude::LogLevel::Error);
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "warn".into()))
        .with_writer(std::io::stderr)
        // a log line that cannot be written (a full disk) is lost, never a panic
        .log_internal_errors(false)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()) && std::env::var_os("NO_COLOR").is_none())
        .init();
}

/// The `main` of a role program (`supervisor`, `sensor-node`, `link-emulator`): logging, no page
/// fault in a SCHED_FIFO run, the role itself, the launcher told of a failure, and the exit code
/// of the role's error (its message on stderr).
pub fn role_main(
    name: &str,
    role: &crate::deploy::RoleArgs,
    run: impl FnOnce() -> Result<(), crate::deploy::IpcError>,
) -> std::process::ExitCode {
    // started in SCHED_FIFO (launch --rt-priority): no page fault in the run
    crate::deploy::sched::lock_memory_if_realtime(name);
    let result = run();
    role.after_exit(result.is_err());
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            // stderr may be a full disk or a closed pipe: the exit code still says it
            let _ = writeln!(std::io::stderr(), "error: {e}");
            std::process::ExitCode::from(e.exit_code().clamp(1, 255) as u8)
        }
    }
}

/// The message of a command's error, as `delaytrack` prints it after `error: `: the error, then
/// each cause its text does not already end with, up to the first [`CommandError`] or
/// [`IpcError`] (the library's errors name their causes themselves).
///
/// [`CommandError`]: crate::commands::CommandError
/// [`IpcError`]: crate::deploy::IpcError
pub fn error_message(e: &(dyn std::error::Error + 'static)) -> String {
    use crate::commands::CommandError;
    use crate::deploy::IpcError;
    let mut msg = e.to_string();
    let mut cur = e;
    while !(cur.is::<CommandError>() || cur.is::<IpcError>()) {
        let Some(next) = cur.source() else { break };
        let t = next.to_string();
        if !msg.ends_with(&t) {
            msg.push_str(": ");
            msg.push_str(&t);
        }
        cur = next;
    }
    msg
}

#[cfg(test)]
mod tests {
    use std::io::{Error, ErrorKind};
    use std::path::Path;

    use super::error_message;
    use crate::commands::{exit_code_of, CommandError};
    use crate::deploy::cleanup::Sweep;
    use crate::error::IoError;
    use crate::io::output::OutputError;
    use crate::run::scenario::ScenarioError;

    fn missing() -> Error {
        Error::new(ErrorKind::NotFound, "No such file or directory (os error 2)")
    }

    /// A library error prints as its own message (which names its cause) and keeps its exit
    /// code under the bin's `anyhow` context, which comes first.
    #[test]
    fn messages_and_exit_codes_through_context() {
        let read = CommandError::from(ScenarioError::Read(IoError::new("x.toml", missing())));
        assert_eq!(error_message(&read), "cannot read scenario x.toml: No such file or directory (os error 2)");
        assert_eq!(exit_code_of(&read), 2);
        let wrapped = anyhow::Error::new(read).context("loading the scenario");
        assert_eq!(
            error_message(wrapped.as_ref()),
            "loading the scenario: cannot read scenario x.toml: No such file or directory (os error 2)"
        );
        assert_eq!(exit_code_of(wrapped.as_ref()), 2);
        let write = CommandError::from(OutputError::io(Path::new("out/a.csv"), missing()));
        assert_eq!(error_message(&write), "out/a.csv: No such file or directory (os error 2)");
        assert_eq!(exit_code_of(&write), 1);
        // the cause of the I/O error is kept as its source
        let io = std::error::Error::source(&write).expect("source").downcast_ref::<Error>().expect("io::Error");
        assert_eq!(io.kind(), ErrorKind::NotFound);
        // an error outside the library: its causes are appended, exit code 1
        let other = anyhow::Error::new(missing()).context("writing the analysis as JSON");
        assert_eq!(
            error_message(other.as_ref()),
            "writing the analysis as JSON: No such file or directory (os error 2)"
        );
        assert_eq!(exit_code_of(other.as_ref()), 1);
    }

    #[test]
    fn clean_lists_what_it_removed_and_left() {
        let s = Sweep {
            cleaned: vec!["dtl1x2_".into(), "dtl3x4_".into()],
            alive: vec![],
            foreign: vec!["dtl5x6_".into()],
            left: vec![],
        };
        assert_eq!(
            super::launch::clean(&s),
            "removed 2 stale launch(es): dtl1x2_, dtl3x4_\nleft 0 live launch(es) alone\nnot ours, left alone: dtl5x6_\n"
        );
    }

    /// `delaytrack` without a subcommand is `launch` into `out/`; `simulate` is not a deployment.
    #[test]
    fn the_default_command_is_a_launch_into_out_launch() {
        use super::cli::{Cli, Cmd, LaunchArgs};
        use clap::Parser;
        let cli = Cli::try_parse_from(["delaytrack"]).expect("parses");
        assert!(cli.cmd.is_none() && Cmd::is_deployment(cli.cmd.as_ref()));
        // the bare command, `launch` and `watch` all use the same folder
        let out_of = |args: &[&str]| match Cli::try_parse_from(args).expect("parses").cmd {
            Some(Cmd::Launch { args: LaunchArgs { out, .. }, .. } | Cmd::Watch { out, .. }) => out,
            _ => panic!("not a launch or watch"),
        };
        match Cmd::default_launch() {
            Cmd::Launch { args: LaunchArgs { out, no_verify, hosts, .. }, .. } => {
                assert_eq!(out, Path::new("out-launch"));
                assert_eq!(out, out_of(&["delaytrack", "launch"]));
                assert_eq!(out, out_of(&["delaytrack", "watch"]));
                assert!(!no_verify && hosts.is_none());
            }
            _ => panic!("not a launch"),
        }
        let cli = Cli::try_parse_from(["delaytrack", "-q", "simulate", "--steps", "5"]).expect("parses");
        assert!(cli.quiet && !Cmd::is_deployment(cli.cmd.as_ref()));
        assert!(Cli::try_parse_from(["delaytrack", "simulate", "--steps", "x"]).is_err());
    }
}
