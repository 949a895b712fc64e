//! `delaytrack watch`: a live terminal view of a running launch (ratatui over crossterm).
//!
//! It attaches an [`Observer`] to the launch's monitor service and draws, per sample batch: the
//! progress of the run, the MSE of the latest steps as a sparkline (log scale), every sensor's
//! error, the hop latency, late ticks and lost samples. The view reads through the monitor's safe
//! overflow, so it never slows the run; on a slow terminal it skips steps (counted as "lost to
//! overflow", which concerns only the view).
//!
//! [`draw`] is the frame as a pure function of a [`WatchState`], so a test renders it into
//! ratatui's `TestBackend` and reads the text; [`frame_text`] does the same for `--plain`
//! output (a capture of the view, one frame per interval, for logs and terminals without a
//! screen).

use std::io::Write;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

#[cfg(feature = "tui")]
use ratatui::backend::TestBackend;
#[cfg(feature = "tui")]
use ratatui::crossterm::event::{self, Event, KeyCode, KeyEventKind, KeyModifiers};
#[cfg(feature = "tui")]
use ratatui::layout::{Constraint, Direction, Layout, Rect};
#[cfg(feature = "tui")]
use ratatui::style::{Color, Modifier, Style};
#[cfg(feature = "tui")]
use ratatui::text::{Line, Span};
#[cfg(feature = "tui")]
use ratatui::widgets::{Block, Borders, Gauge, Paragraph, Row, Sparkline, Table};
#[cfg(feature = "tui")]
use ratatui::{Frame, Terminal};

use crate::deploy::observer::{sample_json, Observer, Target, WatchState};
#[cfg(feature = "tui")]
use crate::deploy::payload::{MonitorKind, MonitorSensor, FDI_ISOLATED};
use crate::deploy::IpcError;

/// How the samples are shown.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WatchMode {
    /// The live terminal view (needs a terminal).
    Tui,
    /// One text frame every `interval` on stdout (a capture of the view).
    Plain,
    /// Every sample as a JSON line on stdout.
    Json,
}

/// What `watch` does.
#[derive(Debug, Clone)]
pub struct WatchOptions {
    pub mode: WatchMode,
    /// Frames of `Plain` mode, and the redraw interval of `Tui`.
    pub interval: Duration,
    /// Stop after this many frames (`Plain`) or samples (`Json`); 0: until the run ends.
    pub limit: u64,
    /// Give up after this long without a sample (the launch is stuck or gone).
    pub idle_timeout: Duration,
    /// Width and height of a `Plain` frame.
    pub size: (u16, u16),
}

impl Default for WatchOptions {
    fn default() -> Self {
        WatchOptions {
            mode: WatchMode::Tui,
            interval: Duration::from_millis(100),
            limit: 0,
            idle_timeout: Duration::from_secs(30),
            size: (100, 24),
        }
    }
}

/// Why the view ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WatchEnd {
    /// The run's `End` sample came.
    RunEnded,
    /// The launcher is gone without an `End` sample (the run failed or was stopped).
    LaunchGone,
    /// The user quit the view (q, Esc).
    Quit,
    /// The user pressed Ctrl-C in the view (raw mode turns it into a key).
    Interrupt,
    /// `limit` frames or samples were shown.
    Limit,
    /// `stop` asked for it.
    Stopped,
}

/// Runs the view on `target` until the run ends, the user quits, `limit` is reached or `stop`
/// returns true. Returns the final state and why it ended.
pub fn watch(target: Target, o: &WatchOptions, stop: &AtomicBool) -> Result<(WatchState, WatchEnd), IpcError> {
    if !cfg!(feature = "tui") && o.mode != WatchMode::Json {
        return Err(no_tui());
    }
    let name = format!("watch{}", std::process::id());
    let obs = Observer::attach(target, &name)?;
    let mut st = WatchState::new(&obs.target.prefix);
    match o.mode {
        #[cfg(feature = "tui")]
        WatchMode::Tui => run_tui(&obs, &mut st, o, stop).map(|e| (st, e)),
        #[cfg(not(feature = "tui"))]
        WatchMode::Tui => Err(no_tui()),
        WatchMode::Plain | WatchMode::Json => run_lines(&obs, &mut st, o, stop).map(|e| (st, e)),
    }
}

/// Waits up to `wait` for samples and folds them into `st`; returns them.
fn pump(
    obs: &Observer,
    st: &mut WatchState,
    wait: Duration,
    idle: &mut Instant,
    o: &WatchOptions,
) -> Result<Vec<crate::deploy::payload::MonitorSample>, IpcError> {
    let batch = obs.next(wait)?;
    if batch.is_empty() {
        if !obs.target.alive() {
            st.gone = true;
        } else if idle.elapsed() > o.idle_timeout {
            return Err(IpcError::Timeout {
                role: "watch".into(),
                secs: o.idle_timeout.as_secs_f64(),
                what: format!("monitor samples of launch {}", obs.target.prefix),
            });
        }
    } else {
        *idle = Instant::now();
    }
    for m in &batch {
        st.on_sample(m);
    }
    Ok(batch)
}

fn run_lines(obs: &Observer, st: &mut WatchState, o: &WatchOptions, stop: &AtomicBool) -> Result<WatchEnd, IpcError> {
    let mut out = std::io::stdout().lock();
    let mut idle = Instant::now();
    let mut shown = 0u64;
    let mut next_frame = Instant::now() + o.interval;
    let io = |e: std::io::Error| IpcError::io(std::path::Path::new("stdout"), e);
    loop {
        if stop.load(Ordering::SeqCst) || crate::deploy::lifecycle::stop_signal().is_some() {
            return Ok(WatchEnd::Stopped);
        }
        let batch = pump(obs, st, Duration::from_millis(50), &mut idle, o)?;
        if o.mode == WatchMode::Json {
            for m in &batch {
                writeln!(out, "{}", sample_json(m)).map_err(io)?;
                shown += 1;
                if o.limit > 0 && shown >= o.limit {
                    return Ok(WatchEnd::Limit);
                }
            }
        } else if Instant::now() >= next_frame || st.ended || st.gone {
            #[cfg(feature = "tui")]
            if st.last.is_some() {
                writeln!(out, "{}", frame_text(st, o.size.0, o.size.1)).map_err(io)?;
                shown += 1;
            }
            next_frame = Instant::now() + o.interval;
            if o.limit > 0 && shown >= o.limit {
                return Ok(WatchEnd::Limit);
            }
        }
        out.flush().map_err(io)?;
        if st.ended {
            return Ok(WatchEnd::RunEnded);
        }
        if st.gone {
            return Ok(WatchEnd::LaunchGone);
        }
    }
}

#[cfg(feature = "tui")]
fn run_tui(obs: &Observer, st: &mut WatchState, o: &WatchOptions, stop: &AtomicBool) -> Result<WatchEnd, IpcError> {
    let mut term = ratatui::try_init().map_err(|e| IpcError::io(std::path::Path::new("the terminal"), e))?;
    let r = (|| {
        let mut idle = Instant::now();
        let mut drawn = Instant::now() - o.interval;
        loop {
            if stop.load(Ordering::SeqCst) {
                return Ok(WatchEnd::Stopped);
            }
            pump(obs, st, Duration::from_millis(20), &mut idle, o)?;
            if drawn.elapsed() >= o.interval || st.ended || st.gone {
                term.draw(|f| draw(f, st)).map_err(|e| IpcError::io(std::path::Path::new("the terminal"), e))?;
                drawn = Instant::now();
            }
            if st.ended {
                // leave the final frame up for a moment
                std::thread::sleep(Duration::from_millis(800));
                return Ok(WatchEnd::RunEnded);
            }
            if st.gone {
                return Ok(WatchEnd::LaunchGone);
            }
            while event::poll(Duration::ZERO).unwrap_or(false) {
                if let Ok(Event::Key(k)) = event::read() {
                    if k.kind != KeyEventKind::Press {
                        continue;
                    }
                    match k.code {
                        KeyCode::Char('c') if k.modifiers.contains(KeyModifiers::CONTROL) => {
                            return Ok(WatchEnd::Interrupt)
                        }
                        KeyCode::Char('q') | KeyCode::Esc => return Ok(WatchEnd::Quit),
                        _ => {}
                    }
                }
            }
        }
    })();
    ratatui::restore();
    r
}

#[cfg(feature = "tui")]
/// The frame of `st`, rendered into a `width` x `height` text (what `--plain` prints).
pub fn frame_text(st: &WatchState, width: u16, height: u16) -> String {
    let mut t = Terminal::new(TestBackend::new(width, height)).expect("the test backend cannot fail");
    t.draw(|f| draw(f, st)).expect("the test backend cannot fail");
    let buf = t.backend().buffer();
    let mut s = String::new();
    for y in 0..buf.area.height {
        let line: String = (0..buf.area.width).map(|x| buf[(x, y)].symbol()).collect();
        s.push_str(line.trim_end());
        s.push('\n');
    }
    s
}

#[cfg(feature = "tui")]
fn si(v: f64) -> String {
    if !v.is_finite() {
        "-".into()
    } else {
        format!("{v:.3e}")
    }
}

#[cfg(feature = "tui")]
fn us(v: f64) -> String {
    if !v.is_finite() {
        "-".into()
    } else if v >= 1000.0 {
        format!("{:.2} ms", v / 1000.0)
    } else {
        format!("{v:.1} us")
    }
}

#[cfg(feature = "tui")]
/// Draws the view of `st` (the whole frame).
pub fn draw(f: &mut Frame, st: &WatchState) {
    let area = f.area();
    let Some(last) = &st.last else {
        let p = Paragraph::new(format!("launch {}: waiting for the first step ...", st.prefix))
            .block(Block::default().borders(Borders::ALL).title(" delaytrack watch "));
        f.render_widget(p, area);
        return;
    };
    let m = &last.head;
    let ended = MonitorKind::try_from(m.kind) == Ok(MonitorKind::End);
    // one line more for an external sensor-node's score
    let counters = if crate::deploy::observer::external_line(m).is_some() { 6 } else { 5 };
    let rows = Layout::default()
        .direction(Direction::Vertical)
        .constraints([Constraint::Length(3), Constraint::Length(3), Constraint::Min(6), Constraint::Length(counters)])
        .split(area);
    draw_progress(f, st, m, ended, rows[0]);
    draw_mse(f, st, m, rows[1]);
    draw_sensors(f, m, &last.sensors, rows[2]);
    draw_counters(f, st, m, ended, rows[3]);
}

#[cfg(feature = "tui")]
/// The header: the launch, its mode and state, and the run's progress as a gauge.
fn draw_progress(f: &mut Frame, st: &WatchState, m: &crate::deploy::payload::Monitor, ended: bool, area: Rect) {
    let mode = match st.period_ms() {
        Some(p) => format!("real time, period {p} ms"),
        None => "lock-step".into(),
    };
    let state = if ended {
        "finished"
    } else if st.gone {
        "launch gone"
    } else {
        "running"
    };
    let title = format!(" delaytrack watch - launch {} - {mode} - {state} ", st.prefix);
    let ratio = if m.steps > 0 { (m.step as f64 / m.steps as f64).clamp(0.0, 1.0) } else { 0.0 };
    let g = Gauge::default()
        .block(Block::default().borders(Borders::ALL).title(title))
        .gauge_style(Style::default().fg(if ended { Color::Green } else { Color::Cyan }))
        .ratio(ratio)
        .label(format!("step {}/{}  {:.2} s  {:.0} steps/s", m.step, m.steps, m.elapsed_s, st.steps_per_second()));
    f.render_widget(g, area);
}

#[cfg(feature = "tui")]
/// The MSE of the latest step and the mean of the last ones, and a sparkline of the last steps
/// that fit (log10).
fn draw_mse(f: &mut Frame, st: &WatchState, m: &crate::deploy::payload::Monitor, area: Rect) {
    let recent: Vec<f64> = st.mse.iter().rev().take(100).map(|&(_, v)| v).collect();
    let mean = recent.iter().sum::<f64>() / recent.len().max(1) as f64;
    let mse_title = format!(
        " MSE(k) {}, mean of the last {} {}  (log scale, {} steps) ",
        si(m.mse),
        recent.len(),
        si(mean),
        st.mse.len()
    );
    let w = area.width.saturating_sub(2) as usize;
    let tail: Vec<f64> = st.mse.iter().rev().take(w).rev().map(|&(_, v)| v).collect();
    let (lo, hi) = tail
        .iter()
        .filter(|v| **v > 0.0 && v.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| (a.min(v.log10()), b.max(v.log10())));
    let data: Vec<u64> =
        tail.iter()
            .map(|v| {
                if *v > 0.0 && v.is_finite() && hi > lo {
                    (1.0 + 99.0 * (v.log10() - lo) / (hi - lo)) as u64
                } else {
                    1
                }
            })
            .collect();
    let spark = Sparkline::default()
        .block(Block::default().borders(Borders::ALL).title(mse_title))
        .data(&data)
        .max(100)
        .style(Style::default().fg(Color::Yellow));
    f.render_widget(spark, area);
}

#[cfg(feature = "tui")]
/// Every sensor's error (the rows that fit, isolated ones marked) and the target's state.
fn draw_sensors(f: &mut Frame, m: &crate::deploy::payload::Monitor, sensors: &[MonitorSensor], area: Rect) {
    let n = (m.n_sensors as usize).min(sensors.len());
    let cols = Layout::default()
        .direction(Direction::Horizontal)
        .constraints([Constraint::Percentage(60), Constraint::Percentage(40)])
        .split(area);
    let max_err = sensors[..n].iter().map(|e| e.sq_err).fold(0.0f64, f64::max);
    let bar_w = cols[0].width.saturating_sub(34) as usize;
    let visible = cols[0].height.saturating_sub(3) as usize;
    let mut table_rows: Vec<Row> = (0..n.min(visible))
        .map(|i| {
            let e = sensors[i].sq_err;
            let len = if max_err > 0.0 { ((e / max_err) * bar_w as f64).round() as usize } else { 0 };
            let (err, norm) = (si(e), format!("{:.3}", (6.0 * e).sqrt()));
            if sensors[i].fdi == FDI_ISOLATED {
                // its own measurement is isolated by fault detection
                Row::new(vec![format!("sensor {i}"), err, norm, "ISOLATED (FDI)".into()])
                    .style(Style::default().fg(Color::Red))
            } else {
                Row::new(vec![format!("sensor {i}"), err, norm, "#".repeat(len.min(bar_w))])
            }
        })
        .collect();
    if n > visible && visible > 0 {
        table_rows.pop();
        table_rows.push(Row::new(vec![
            format!("... {} more", n - visible + 1),
            String::new(),
            String::new(),
            String::new(),
        ]));
    }
    let table = Table::new(
        table_rows,
        [Constraint::Length(10), Constraint::Length(10), Constraint::Length(8), Constraint::Min(4)],
    )
    .header(Row::new(vec!["", "sq. error", "|e| m", ""]).style(Style::default().add_modifier(Modifier::BOLD)))
    .block(Block::default().borders(Borders::ALL).title(format!(" step {}: error per sensor ", m.step)));
    f.render_widget(table, cols[0]);

    let truth = Paragraph::new(vec![
        Line::from(format!("p ({:.3}, {:.3}, {:.3})", m.truth[0], m.truth[1], m.truth[2])),
        Line::from(format!("v ({:.3}, {:.3}, {:.3})", m.truth[3], m.truth[4], m.truth[5])),
    ])
    .block(Block::default().borders(Borders::ALL).title(" target x(k) "));
    f.render_widget(truth, cols[1]);
}

#[cfg(feature = "tui")]
/// The hop latency, late ticks, lost samples and the view's own counters.
fn draw_counters(f: &mut Frame, st: &WatchState, m: &crate::deploy::payload::Monitor, ended: bool, area: Rect) {
    let hop = if ended { "every hop" } else { "sensor -> supervisor" };
    let late = if st.period_ms().is_some() { m.ticks_late.to_string() } else { "- (lock-step)".into() };
    let mut lines = vec![
        Line::from(vec![
            Span::styled("hop latency ", Style::default().add_modifier(Modifier::BOLD)),
            Span::raw(format!(
                "({hop}) p50 {}  p99 {}  max {}  ({} hops)",
                us(m.hop_p50_us),
                us(m.hop_p99_us),
                us(m.hop_max_us),
                m.hop_count
            )),
        ]),
        Line::from(format!(
            "late ticks {late}   lost {}  reordered {}   recovered wake-ups {}   interrupted waits {}",
            m.lost, m.out_of_order, m.recovered, m.interrupted
        )),
        Line::from(format!(
            "view: {} samples, {} steps skipped by the view (monitor overflow){}",
            st.received,
            st.lost_to_overflow,
            if ended && m.lateness_max_us > 0.0 {
                format!("   release lateness p99 {} max {}", us(m.lateness_p99_us), us(m.lateness_max_us))
            } else {
                String::new()
            }
        )),
    ];
    if !ended {
        lines[2].spans.push(Span::styled("   q: quit", Style::default().fg(Color::DarkGray)));
    }
    if let Some(x) = crate::deploy::observer::external_line(m) {
        lines.push(Line::from(x));
    }
    let p = Paragraph::new(lines).block(Block::default().borders(Borders::ALL).title(" timing and counters "));
    f.render_widget(p, area);
}

/// The size of a text frame (`--plain`, the final frame of the view): the terminal's on one
/// (stdout), else `$COLUMNS` (default 80) by 24 rows; at least 40 x 16.
pub fn frame_size() -> (u16, u16) {
    #[cfg(feature = "tui")]
    if stdout_is_terminal() {
        if let Ok((w, h)) = ratatui::crossterm::terminal::size() {
            return (w.max(40), h.clamp(16, 24));
        }
    }
    let w = std::env::var("COLUMNS").ok().and_then(|c| c.trim().parse::<u16>().ok()).unwrap_or(80);
    (w.max(40), 24)
}

/// What `watch` says in a build without the `tui` feature, except with `--json`.
pub fn no_tui() -> IpcError {
    IpcError::Input("this build has no terminal view (build with --features tui; --json works)".into())
}

/// Whether stdout is a terminal the view can take.
pub fn stdout_is_terminal() -> bool {
    use std::io::IsTerminal;
    std::io::stdout().is_terminal()
}

/// The options of `delaytrack watch` (the command line's, [`super::cli::Cmd::Watch`]).
#[derive(Debug, Clone)]
pub struct WatchCommand {
    /// The launch's output folder (unless `prefix`).
    pub out: std::path::PathBuf,
    /// The launch's iceoryx2 prefix instead, with the base settings `iox_config`.
    pub prefix: Option<String>,
    pub iox_config: Option<std::path::PathBuf>,
    pub json: bool,
    pub plain: bool,
    pub interval_ms: u64,
    pub limit: u64,
    pub timeout_s: f64,
    /// `--foxglove ADDR`: serve the live Foxglove view instead of showing the terminal one.
    pub foxglove: Option<String>,
}

/// `delaytrack watch`: finds the launch, shows it until the run ends (or `limit`), leaves the
/// final frame of the view in the scrollback. A launch that ends without finishing its run is a
/// failure; a stop by a signal exits with 128 + the signal.
pub fn watch_command(c: &WatchCommand) -> Result<(), crate::commands::CommandError> {
    use crate::commands::CommandError;
    use crate::deploy::observer::FIND_TIMEOUT;
    if !(c.timeout_s.is_finite() && c.timeout_s > 0.0) {
        return Err(CommandError::Input(format!("--timeout-s must be a number > 0, got {}", c.timeout_s)));
    }
    crate::deploy::lifecycle::install_stop_handler();
    let target = match &c.prefix {
        Some(p) => Target::from_prefix(p, c.iox_config.as_deref()),
        None => Target::from_out(&c.out, FIND_TIMEOUT),
    }?;
    if let Some(addr) = &c.foxglove {
        return foxglove_watch(target, addr, c.timeout_s);
    }
    let mode = if c.json {
        WatchMode::Json
    } else if c.plain || !stdout_is_terminal() {
        WatchMode::Plain
    } else {
        WatchMode::Tui
    };
    let o = WatchOptions {
        mode,
        interval: Duration::from_millis(c.interval_ms.max(10)),
        limit: c.limit,
        idle_timeout: Duration::from_secs_f64(c.timeout_s),
        size: frame_size(),
    };
    let stop = AtomicBool::new(false);
    let (st, end) = watch(target, &o, &stop)?;
    #[cfg(feature = "tui")]
    if mode == WatchMode::Tui {
        // the final frame stays in the scrollback, as wide as the terminal
        let (w, h) = frame_size();
        print!("{}", frame_text(&st, w, h));
    }
    match end {
        WatchEnd::LaunchGone => Err(CommandError::Failed(format!(
            "launch {} ended without finishing its run (failed or stopped)",
            st.prefix
        ))),
        WatchEnd::Stopped => match crate::deploy::lifecycle::stop_signal() {
            Some(s) => Err(CommandError::Exit { code: 128 + s, msg: format!("watch stopped by signal {s}") }),
            None => Ok(()),
        },
        _ => Ok(()),
    }
}

/// `launch --watch`: the terminal view (or, without a terminal, a text frame every second) in a
/// thread of the launcher. Ctrl-C in the view stops the run as SIGINT would (raw mode turns it
/// into a key).
pub fn launch_hook() -> crate::deploy::launch::ObserverHook {
    use crate::deploy::observer::FIND_TIMEOUT;
    crate::deploy::launch::ObserverHook(std::sync::Arc::new(|out, done| {
        let tui = stdout_is_terminal();
        let o = WatchOptions {
            mode: if tui { WatchMode::Tui } else { WatchMode::Plain },
            interval: Duration::from_millis(if tui { 100 } else { 1000 }),
            size: frame_size(),
            ..WatchOptions::default()
        };
        let r = Target::from_out(&out, FIND_TIMEOUT).and_then(|t| watch(t, &o, &done));
        match r {
            Ok((_, WatchEnd::Interrupt)) => {
                // SAFETY: signalling this process.
                unsafe { libc::kill(libc::getpid(), libc::SIGINT) };
            }
            Ok(_) => {}
            Err(e) => eprintln!("warning: the live view ended: {e}"),
        }
    }))
}

/// `watch --foxglove ADDR`: serves the launch live in Foxglove until its run ends.
fn foxglove_watch(target: Target, addr: &str, timeout_s: f64) -> Result<(), crate::commands::CommandError> {
    use crate::commands::CommandError;
    use crate::deploy::live::{serve, LiveEnd};
    let prefix = target.prefix.clone();
    let r = serve(target, addr, &AtomicBool::new(false), Duration::from_secs_f64(timeout_s))?;
    println!("foxglove         served {} steps of launch {prefix}", r.served);
    match r.end {
        LiveEnd::Ended => Ok(()),
        LiveEnd::LaunchGone => {
            Err(CommandError::Failed(format!("launch {prefix} ended without finishing its run (failed or stopped)")))
        }
        LiveEnd::Stopped => match crate::deploy::lifecycle::stop_signal() {
            Some(s) => Err(CommandError::Exit { code: 128 + s, msg: format!("watch stopped by signal {s}") }),
            None => Ok(()),
        },
    }
}

/// The observer of `launch --foxglove ADDR`: the live Foxglove view beside the children.
pub fn foxglove_hook(addr: String) -> crate::deploy::launch::ObserverHook {
    use crate::deploy::observer::FIND_TIMEOUT;
    crate::deploy::launch::ObserverHook(std::sync::Arc::new(move |out, done| {
        let idle = Duration::from_secs(30);
        let r = Target::from_out(&out, FIND_TIMEOUT).and_then(|t| crate::deploy::live::serve(t, &addr, &done, idle));
        if let Err(e) = r {
            eprintln!("warning: the Foxglove view ended: {e}");
        }
    }))
}
