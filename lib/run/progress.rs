//! Progress of the long commands, through [`Ui`]: bars on a terminal (indicatif); without a
//! terminal, a progress line on stderr at a steady interval ([`Ui::heartbeat`]: what the command
//! is doing, how far, the time elapsed); nothing with `--quiet`.
//!
//! Every bar and spinner made through [`Ui`] (drawn or not) is registered; the heartbeat names
//! the newest one still running. `DELAYTRACK_PROGRESS_INTERVAL_MS` sets the interval (default
//! [`HEARTBEAT_INTERVAL`]).

use std::io::{IsTerminal, Write};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle, WeakProgressBar};

/// Interval of the progress lines without a terminal.
pub const HEARTBEAT_INTERVAL: Duration = Duration::from_secs(5);

/// The environment variable that sets the interval of the progress lines, in milliseconds.
pub const INTERVAL_ENV: &str = "DELAYTRACK_PROGRESS_INTERVAL_MS";

/// The bars and spinners made through [`Ui`], oldest first (dropped ones are pruned).
static ACTIVE: Mutex<Vec<WeakProgressBar>> = Mutex::new(Vec::new());

/// The last [`Ui::note`]: what the heartbeat names while no bar runs.
static LAST_NOTE: Mutex<Option<String>> = Mutex::new(None);

/// A stop request for the long in-process runs ([`request_stop`]), read between blocks of steps.
static STOP_REQUESTED: AtomicBool = AtomicBool::new(false);

/// Asks the long in-process runs of this process to stop at their next block of steps: the
/// launcher's stop handler calls it, so a stop signal during its comparison with the in-process
/// run ends that run too. Async-signal-safe (one atomic store).
pub fn request_stop() {
    STOP_REQUESTED.store(true, Ordering::SeqCst);
}

/// Whether [`request_stop`] was called.
pub fn stop_requested() -> bool {
    STOP_REQUESTED.load(Ordering::Relaxed)
}

/// Terminal presentation: progress bars on a terminal, progress lines without one
/// ([`Ui::heartbeat`]), nothing with `--quiet`.
#[derive(Debug, Clone, Copy)]
pub struct Ui {
    pub quiet: bool,
}

/// Whether the bars are drawn: stderr is a terminal and no `--quiet`.
fn drawn(ui: &Ui) -> bool {
    !ui.quiet && std::io::stderr().is_terminal()
}

/// Registers `pb` for the heartbeat and returns it.
fn register(pb: ProgressBar) -> ProgressBar {
    let mut a = ACTIVE.lock().unwrap_or_else(|e| e.into_inner());
    a.retain(|w| w.upgrade().is_some_and(|p| !p.is_finished()));
    a.push(pb.downgrade());
    pb
}

impl Ui {
    /// A bar of `len` steps named `msg`: drawn on a terminal, else hidden (still counted for
    /// the heartbeat).
    pub fn bar(&self, len: u64, msg: &str) -> ProgressBar {
        if !drawn(self) {
            let pb = ProgressBar::with_draw_target(Some(len), ProgressDrawTarget::hidden());
            pb.set_message(msg.to_string());
            return register(pb);
        }
        let pb = ProgressBar::new(len);
        pb.set_style(
            ProgressStyle::with_template("{msg:>28} [{bar:40}] {pos}/{len} {elapsed_precise} eta {eta}")
                .unwrap_or_else(|_| ProgressStyle::default_bar())
                .progress_chars("=> "),
        );
        pb.set_message(msg.to_string());
        register(pb)
    }

    /// A spinner named `msg` (its message may change): drawn on a terminal, else hidden.
    pub fn spinner(&self, msg: &str) -> ProgressBar {
        if !drawn(self) {
            return self.phase(msg);
        }
        let pb = ProgressBar::new_spinner();
        pb.set_message(msg.to_string());
        pb.enable_steady_tick(Duration::from_millis(120));
        register(pb)
    }

    /// A phase named `msg` that is never drawn (a live view owns the terminal), only named by
    /// the heartbeat while it runs (until it is finished or dropped).
    pub fn phase(&self, msg: &str) -> ProgressBar {
        let pb = ProgressBar::with_draw_target(None, ProgressDrawTarget::hidden());
        pb.set_message(msg.to_string());
        register(pb)
    }

    /// One line on stderr without a terminal (a terminal shows the bars instead), none with
    /// `--quiet`: `delaytrack {msg}` (`msg` starts with the command's name). The heartbeat names
    /// it while no bar runs.
    pub fn note(&self, msg: &str) {
        *LAST_NOTE.lock().unwrap_or_else(|e| e.into_inner()) = Some(msg.to_string());
        if !self.quiet && !std::io::stderr().is_terminal() {
            let _ = writeln!(std::io::stderr().lock(), "delaytrack {msg}");
        }
    }

    /// Without a terminal and without `--quiet`: a thread that writes a progress line every
    /// interval until the returned guard is dropped,
    /// `delaytrack {command}: {the newest running bar or spinner}, {elapsed} elapsed`.
    pub fn heartbeat(&self, command: &str) -> Heartbeat {
        if self.quiet || std::io::stderr().is_terminal() {
            return Heartbeat { stop: None };
        }
        let interval = std::env::var(INTERVAL_ENV)
            .ok()
            .and_then(|v| v.parse::<u64>().ok())
            .filter(|&ms| ms > 0)
            .map_or(HEARTBEAT_INTERVAL, Duration::from_millis);
        let stop = Arc::new(AtomicBool::new(false));
        let (flag, command, t0) = (stop.clone(), command.to_string(), Instant::now());
        let thread = std::thread::spawn(move || {
            let mut next = interval;
            while !flag.load(Ordering::Relaxed) {
                std::thread::sleep(Duration::from_millis(20).min(interval));
                let elapsed = t0.elapsed();
                if elapsed >= next {
                    next += interval;
                    let line = format!("delaytrack {command}: {}, {} elapsed", status(), clock(elapsed));
                    let _ = writeln!(std::io::stderr().lock(), "{line}");
                }
            }
        });
        Heartbeat { stop: Some((stop, thread)) }
    }
}

/// The newest running bar or spinner: `{message} {pos}/{len}` (a bar) or `{message}`; when none
/// runs, the last [`Ui::note`], else `working`.
fn status() -> String {
    let s = status_of(&ACTIVE.lock().unwrap_or_else(|e| e.into_inner()));
    match (s.as_str(), LAST_NOTE.lock().unwrap_or_else(|e| e.into_inner()).as_ref()) {
        // the note without its command's name (the line starts with it)
        ("working", Some(note)) => note.split_once(": ").map_or(note.as_str(), |(_, n)| n).to_string(),
        _ => s,
    }
}

/// [`status`] of the bars `a`, oldest first.
fn status_of(a: &[WeakProgressBar]) -> String {
    a.iter().rev().filter_map(WeakProgressBar::upgrade).find(|p| !p.is_finished()).map_or_else(
        || "working".to_string(),
        |p| match p.length() {
            Some(len) => format!("{} {}/{len}", p.message(), p.position()),
            None => p.message(),
        },
    )
}

/// `d` as `12 s` or `6 min 02 s`.
fn clock(d: Duration) -> String {
    let s = d.as_secs();
    if s < 60 {
        format!("{s} s")
    } else {
        format!("{} min {:02} s", s / 60, s % 60)
    }
}

/// The heartbeat's thread ([`Ui::heartbeat`]): stopped and joined when dropped.
pub struct Heartbeat {
    stop: Option<(Arc<AtomicBool>, std::thread::JoinHandle<()>)>,
}

impl Drop for Heartbeat {
    fn drop(&mut self) {
        if let Some((flag, thread)) = self.stop.take() {
            flag.store(true, Ordering::Relaxed);
            let _ = thread.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_status_names_the_newest_running_bar_with_its_position() {
        let ui = Ui { quiet: true };
        let outer = ui.bar(10, "outer");
        outer.inc(3);
        let inner = ui.phase("inner");
        let bars = [outer.downgrade(), inner.downgrade()];
        assert_eq!(status_of(&bars), "inner");
        inner.finish_and_clear();
        assert_eq!(status_of(&bars), "outer 3/10");
        drop(outer);
        assert_eq!(status_of(&bars), "working");
    }

    #[test]
    fn the_clock_shows_minutes_past_one_minute() {
        assert_eq!(clock(Duration::from_secs(12)), "12 s");
        assert_eq!(clock(Duration::from_secs(362)), "6 min 02 s");
    }
}
