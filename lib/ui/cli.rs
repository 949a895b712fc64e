//! The command line of `delaytrack` (clap): every subcommand and option. `bins/delaytrack.rs`
//! parses it and dispatches each [`Cmd`] to the library's command functions; tests can parse
//! argument lists with [`Cli::try_parse_from`](clap::Parser::try_parse_from).

use std::path::PathBuf;

use clap::{Args, Parser, Subcommand};

use crate::run::scenario::GainMethod;

pub use crate::deploy::launch::{LaunchArgs, DEFAULT_LAUNCH_OUT};

#[derive(Parser)]
#[command(name = "delaytrack", version, about = "Delay-tolerant distributed target tracking with linear TDOA over sensor networks", long_about = None)]
pub struct Cli {
    /// No progress bars (given before a command that shows them, or to the bare `delaytrack`;
    /// those commands also take it after their name).
    #[arg(long, short)]
    pub quiet: bool,
    #[command(subcommand)]
    /// Without a subcommand: `launch` the built-in paper scenario as separate processes
    /// (lock-step) into `out-launch/`, and compare with the in-process run.
    pub cmd: Option<Cmd>,
}

pub use crate::run::overrides::{GainArgs, ScenarioArgs, TrialsArgs};

/// The option of the commands that show progress bars (not `watch`, `clean`, `plot`, `smoke`,
/// the roles).
#[derive(Args, Clone, Copy, Debug, Default)]
pub struct ProgressArgs {
    /// No progress bars (they are hidden anyway when stderr is not a terminal).
    #[arg(long, short)]
    pub quiet: bool,
}

#[derive(Subcommand)]
pub enum Cmd {
    /// Monte Carlo simulation of the distributed filter; writes truth, estimates, measurements, MSE and a summary.
    Simulate {
        #[command(flatten)]
        sc: ScenarioArgs,
        #[command(flatten)]
        gain: GainArgs,
        #[command(flatten)]
        mc: TrialsArgs,
        #[command(flatten)]
        progress: ProgressArgs,
        /// Output folder.
        #[arg(long, default_value = "out")]
        out: PathBuf,
        #[command(flatten)]
        record: crate::io::record::RecordArgs,
        /// With --record: the trial recorded (0-based, below --trials).
        #[arg(long, value_name = "T", default_value_t = 0, requires = "record")]
        record_trial: u64,
    },
    /// Observability, spectral radii (delay-free, augmented, worst case), Theorem 1, largest stable uniform delay.
    Analyze {
        #[command(flatten)]
        sc: ScenarioArgs,
        #[command(flatten)]
        gain: GainArgs,
        #[command(flatten)]
        progress: ProgressArgs,
        /// Print one JSON object instead of text.
        #[arg(long)]
        json: bool,
        /// Scan uniform delays up to this bound.
        #[arg(long, default_value_t = 100)]
        scan_max: usize,
    },
    /// Design gains and write them to a gains file (read by a scenario's `file` gain method).
    Design {
        #[command(flatten)]
        sc: ScenarioArgs,
        #[command(flatten)]
        progress: ProgressArgs,
        /// Refused: `design` takes its method with `--method` (hidden, here for its message).
        #[arg(long, value_name = "METHOD", hide = true, value_parser = refuse_design_gain)]
        gain: Option<String>,
        /// Design method: lmi (needs the `lmi` feature), tuned, optimal, robust-optimal, local or
        /// information (delayed covariance intersection refined with matrix weights; near the
        /// information limit, see docs/gains.md).
        #[arg(long)]
        method: GainMethod,
        /// LMI decay bound alpha (default: best found by bisection).
        #[arg(long)]
        alpha: Option<f64>,
        /// Consensus weights: `scalar` (the scenario's, not written) or `matrix` (6 x 6 per link,
        /// designed jointly with the gains from the joint scalar optimum and written into the
        /// gains file; needs `--method optimal`).
        #[arg(long, value_enum, default_value_t = WeightsKind::Scalar)]
        weights: WeightsKind,
        /// Iteration cap of the matrix-weight design (`--weights matrix`).
        #[arg(long, default_value_t = crate::run::gains::MATRIX_ITERATIONS)]
        matrix_iterations: usize,
        /// Gains file to write.
        #[arg(long, default_value = "gains.json")]
        out: PathBuf,
    },
    /// Measure throughput and cost figures (median of repetitions, one run, so ratios are comparable).
    Bench {
        #[command(flatten)]
        args: BenchArgs,
        #[command(flatten)]
        progress: ProgressArgs,
    },
    /// Reproduce the paper's simulation section (taubar = 0, 8, 20): figures and report.md.
    Paper {
        #[command(flatten)]
        sc: ScenarioArgs,
        #[command(flatten)]
        gain: GainArgs,
        #[command(flatten)]
        mc: TrialsArgs,
        #[command(flatten)]
        progress: ProgressArgs,
        /// Output folder.
        #[arg(long, default_value = "out-paper")]
        out: PathBuf,
        /// Largest uniform delay in the stability figure.
        #[arg(long, default_value_t = 40)]
        scan_max: usize,
        /// Sensor whose state errors are drawn.
        #[arg(long, default_value_t = 0)]
        sensor: usize,
        /// Skip the baselines comparison.
        #[arg(long)]
        no_compare: bool,
    },
    /// Draw the figures (PNG and SVG) of an output folder written by simulate, filter or launch.
    Plot {
        /// Output folder to read.
        dir: PathBuf,
        /// Where to write the figures (default: DIR/figures).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Sensor whose state errors are drawn.
        #[arg(long, default_value_t = 0)]
        sensor: usize,
    },
    /// Run the deployment: supervisor, link emulator and one sensor-node process per sensor over iceoryx2 shared memory (trial 0).
    Launch {
        #[command(flatten)]
        args: LaunchArgs,
        #[command(flatten)]
        progress: ProgressArgs,
    },
    /// Watch a running launch live: a terminal view of its monitor service (progress, MSE,
    /// every sensor's error, hop latency, late ticks, lost samples). It never slows the run.
    Watch {
        /// The launch's output folder (it reads launch.json and config/iceoryx2.toml there; a
        /// launch about to start is waited for up to 10 s).
        #[arg(long, default_value = DEFAULT_LAUNCH_OUT, conflicts_with = "prefix")]
        out: PathBuf,
        /// The launch's iceoryx2 prefix instead (dtl<pid>x<nonce>_, printed by launch and in
        /// launch.json), with the built-in iceoryx2 settings or --iox-config.
        #[arg(long)]
        prefix: Option<String>,
        /// With --prefix: the base iceoryx2 settings the launch was started with.
        #[arg(long, value_name = "FILE", requires = "prefix")]
        iox_config: Option<PathBuf>,
        /// Print every monitor sample as a JSON line instead of the view.
        #[arg(long, conflicts_with_all = ["plain", "foxglove"])]
        json: bool,
        /// Print a text frame of the view every --interval-ms instead of taking the terminal
        /// (the default when stdout is not a terminal).
        #[arg(long, conflicts_with = "foxglove")]
        plain: bool,
        #[command(flatten)]
        foxglove: crate::deploy::foxglove_addr::FoxgloveArgs,
        /// Redraw interval (the view) or frame interval (--plain), ms.
        #[arg(long, default_value_t = 1000)]
        interval_ms: u64,
        /// Stop after this many frames (--plain) or samples (--json); 0: until the run ends.
        #[arg(long, default_value_t = 0)]
        limit: u64,
        /// Give up after this many seconds without a sample.
        #[arg(long, default_value_t = 30.0)]
        timeout_s: f64,
    },
    /// Remove the shared memory of earlier launches that are no longer alive (their launcher and
    /// every node gone); live launches and other users' files are left alone.
    Clean {
        /// iceoryx2 settings (default: the built-in copy of ipc_config/iceoryx2.toml).
        #[arg(long, value_name = "FILE")]
        iox_config: Option<PathBuf>,
    },
    /// The deployment's smoke test for CI: lock-step and real-time launches compared with the
    /// in-process run, the Python observer, a killed sensor-node; exit 0 only when all hold.
    Smoke {
        /// Where the launches write (one folder per check).
        #[arg(long, default_value = "out-smoke")]
        out: PathBuf,
        /// Start the roles from this folder's programs (as `launch --bin-dir`).
        #[arg(long, value_name = "DIR")]
        bin_dir: Option<PathBuf>,
        /// A missing Python client (iceoryx2 bindings) fails the smoke test instead of skipping
        /// its check (also with DELAYTRACK_REQUIRE_PYTHON=1).
        #[arg(long)]
        require_python: bool,
        /// Print the verdict as one JSON object on stdout.
        #[arg(long)]
        json: bool,
    },
    /// One process of a deployment (started by `launch`; also available as the programs
    /// supervisor, sensor-node and link-emulator).
    #[command(subcommand)]
    Role(RoleCmd),
    /// Every method (centralized KF, consensus with the scenario's gains, naive delays, delay-aware optimal gains, local KF, nonlinear TDOA EKF and consensus) on the same trials; writes compare.json and compare_mse.csv.
    Compare {
        #[command(flatten)]
        sc: ScenarioArgs,
        #[command(flatten)]
        gain: GainArgs,
        #[command(flatten)]
        mc: TrialsArgs,
        #[command(flatten)]
        progress: ProgressArgs,
        /// Iteration cap of the matrix-weight design of `consensus_matrix_weights` (0: leave
        /// the method out).
        #[arg(long, default_value_t = crate::run::gains::MATRIX_ITERATIONS)]
        matrix_iterations: usize,
        /// Bound the design time: the delay-aware designs (optimal gain, joint weights) stop
        /// after a few iterations and the matrix weights are left out; compare.json says so.
        #[arg(long)]
        quick: bool,
        /// Leave out the delay-aware designs (consensus_optimal, consensus_optimal_weights,
        /// consensus_matrix_weights): the scenario's gains, the baselines and the peers only,
        /// so that geo100 or geo1000 compares in minutes; compare.json says so.
        #[arg(long, conflicts_with_all = ["quick", "matrix_iterations"])]
        skip_designs: bool,
        #[command(flatten)]
        peer: crate::run::overrides::PeerRoundsArgs,
        /// Output folder.
        #[arg(long, default_value = "out-compare")]
        out: PathBuf,
    },
    /// Link models: steady-state MSE against the drop probability and against the delay
    /// variation, for hold and on-arrival processing (links.json, links.csv, figures).
    Links {
        #[command(flatten)]
        sc: ScenarioArgs,
        #[command(flatten)]
        gain: GainArgs,
        #[command(flatten)]
        mc: TrialsArgs,
        #[command(flatten)]
        progress: ProgressArgs,
        /// Drop probabilities of the sweep.
        #[arg(long, value_delimiter = ',', default_value = "0,0.1,0.2,0.3,0.4,0.5")]
        drops: Vec<f64>,
        /// Output folder.
        #[arg(long, default_value = "out-links")]
        out: PathBuf,
    },
    /// Run the filter on recorded measurements (trial,step,sensor,neighbor,value) and write estimates.csv.
    Filter {
        #[command(flatten)]
        sc: ScenarioArgs,
        #[command(flatten)]
        gain: GainArgs,
        #[command(flatten)]
        progress: ProgressArgs,
        /// Recorded measurements CSV.
        #[arg(long, value_name = "FILE")]
        measurements: PathBuf,
        /// Output folder.
        #[arg(long, default_value = "out-filter")]
        out: PathBuf,
    },
}

/// The options of `delaytrack bench`.
#[derive(Args, Clone, Debug)]
pub struct BenchArgs {
    #[command(flatten)]
    pub sc: ScenarioArgs,
    #[command(flatten)]
    pub gain: GainArgs,
    /// Repetitions per figure.
    #[arg(long, default_value_t = 5)]
    pub reps: usize,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
    /// Also run the lock-step deployment (one process per sensor) and report its throughput.
    #[arg(long)]
    pub deployment: bool,
    /// With --deployment: the lock-step deployment over K domains on this machine (Zenoh over
    /// 127.0.0.1, `zenoh` feature): the cross-domain hop (p50, p99) beside the in-host
    /// iceoryx2 hop, and a Zenoh ping-pong floor of the same payload (case `hosts`).
    #[arg(long, value_name = "K", requires = "deployment", value_parser = clap::value_parser!(u64).range(2..=64))]
    pub hosts: Option<u64>,
    /// Instead: how design (local gains), certificate (sparse and dense radius) and simulation
    /// cost grow with N = 6, 20, 100, 1000 (geo scenarios of ipc_config/, same density).
    #[arg(long)]
    pub scaling: bool,
    /// Sizes for --scaling.
    #[arg(long, value_delimiter = ',', default_value = "6,20,100,1000")]
    pub sizes: Vec<usize>,
    /// Cases to run (comma-separated; default all but figures): ipc-floor, timer-floor,
    /// deploy, realtime, simulate, figures (the older in-process table).
    #[arg(long = "case", value_enum, value_delimiter = ',')]
    pub cases: Vec<crate::commands::bench::Case>,
    /// Round trips of each ipc-floor ping-pong.
    #[arg(long, default_value_t = 5000)]
    pub ipc_rounds: u64,
    /// Steps of the deploy case (lock-step).
    #[arg(long, default_value_t = 20000)]
    pub deploy_steps: u64,
    /// Length of each real-time run and each timer-floor measurement, seconds.
    #[arg(long, default_value_t = 3.0)]
    pub rt_seconds: f64,
    /// Periods of the realtime and timer-floor cases, ms.
    #[arg(long, value_delimiter = ',', default_value = "10,1,0.5")]
    pub periods_ms: Vec<f64>,
    /// SCHED_FIFO priority of the timer floor and of every role of the deployment cases.
    #[arg(long, value_name = "N", value_parser = clap::value_parser!(i32).range(1..=99))]
    pub rt_priority: Option<i32>,
    /// CPU affinity of the deployment cases' roles (as launch --cpus).
    #[arg(long = "cpus", value_name = "[ROLE=]LIST")]
    pub cpus: Vec<String>,
    /// Spin window of the emulator's real-time release, us (as launch --spin-us).
    #[arg(long, default_value_t = crate::deploy::DEFAULT_SPIN_US)]
    pub spin_us: u64,
    /// Every wait of every process of the deployment cases gives up after this many seconds
    /// (as launch --timeout-s; a 64-sensor start-up on a loaded 2-core machine can need more).
    #[arg(long, default_value_t = 10.0)]
    pub timeout_s: f64,
}

/// The roles of a deployment.
#[derive(Subcommand)]
pub enum RoleCmd {
    /// Clock, truth, beacons, collection, output files.
    Supervisor {
        /// Output folder.
        #[arg(long)]
        out: PathBuf,
        #[command(flatten)]
        record: crate::io::record::RecordArgs,
        #[command(flatten)]
        role: crate::deploy::RoleArgs,
    },
    /// One sensor's filter.
    SensorNode {
        /// Sensor id (0-based).
        #[arg(long)]
        id: usize,
        #[command(flatten)]
        link_times: crate::io::link_times::LinkTimesArgs,
        #[command(flatten)]
        role: crate::deploy::RoleArgs,
    },
    /// One delay line per directed link.
    LinkEmulator {
        #[command(flatten)]
        role: crate::deploy::RoleArgs,
    },
    /// A domain's bridge to the other domains over Zenoh (multi-host runs, `zenoh` feature).
    Bridge {
        /// Where it writes bridge.json (its counts and the cross-domain hop).
        #[arg(long)]
        out: Option<PathBuf>,
        #[command(flatten)]
        role: crate::deploy::RoleArgs,
    },
    /// The second process of `bench --hosts`'s Zenoh ping-pong (started by bench; `zenoh` feature).
    #[command(hide = true)]
    ZenohFloorPeer {
        /// The floor's run name (its key expressions).
        #[arg(long)]
        run: String,
        /// The two floor ports on 127.0.0.1: the measuring process's, then this one's.
        #[arg(long, value_name = "P0,P1", value_delimiter = ',')]
        ports: Vec<u16>,
        /// Message size.
        #[arg(long)]
        bytes: usize,
        /// The measuring process (the peer stops when it is gone).
        #[arg(long)]
        parent: u32,
    },
    /// The second process of `bench`'s ipc-floor ping-pong (started by bench).
    #[command(hide = true)]
    FloorPeer {
        #[arg(long, value_name = "FILE")]
        iox_config: PathBuf,
        #[arg(long, default_value = "estimate")]
        payload: String,
        #[arg(long)]
        cpu: Option<usize>,
        /// The measuring process (the peer stops when it is gone).
        #[arg(long)]
        parent: u32,
    },
}

impl Cmd {
    /// What `delaytrack` without a subcommand runs: `launch` of the built-in scenario into
    /// [`DEFAULT_LAUNCH_OUT`]
    /// (lock-step, compared with the in-process run).
    pub fn default_launch() -> Cmd {
        Cmd::Launch { args: LaunchArgs::default(), progress: ProgressArgs::default() }
    }

    /// The progress option of a command that shows progress bars; `None` for the others.
    pub fn progress(&self) -> Option<ProgressArgs> {
        match self {
            Cmd::Simulate { progress, .. }
            | Cmd::Analyze { progress, .. }
            | Cmd::Design { progress, .. }
            | Cmd::Bench { progress, .. }
            | Cmd::Paper { progress, .. }
            | Cmd::Launch { progress, .. }
            | Cmd::Compare { progress, .. }
            | Cmd::Links { progress, .. }
            | Cmd::Filter { progress, .. } => Some(*progress),
            Cmd::Plot { .. } | Cmd::Watch { .. } | Cmd::Clean { .. } | Cmd::Smoke { .. } | Cmd::Role(_) => None,
        }
    }

    /// Whether the command runs or is part of a deployment (launch, watch, a role): those keep
    /// SIGPIPE ignored, so that a closed stdout never kills a launcher before its clean-up.
    pub fn is_deployment(cmd: Option<&Cmd>) -> bool {
        matches!(cmd, None | Some(Cmd::Launch { .. } | Cmd::Watch { .. } | Cmd::Role(_) | Cmd::Smoke { .. }))
    }

    /// The name of a long command, which writes a progress line every few seconds without a
    /// terminal ([`crate::run::progress::Ui::heartbeat`]); `None` for the others.
    pub fn long_name(&self) -> Option<&'static str> {
        Some(match self {
            Cmd::Simulate { .. } => "simulate",
            Cmd::Compare { .. } => "compare",
            Cmd::Paper { .. } => "paper",
            Cmd::Analyze { .. } => "analyze",
            Cmd::Design { .. } => "design",
            Cmd::Launch { .. } => "launch",
            Cmd::Links { .. } => "links",
            Cmd::Bench { .. } => "bench",
            Cmd::Filter { .. } => "filter",
            _ => return None,
        })
    }
}

/// `design --gain`: the method of `design` is `--method`; `--gain` (the method a command runs)
/// is refused with that.
fn refuse_design_gain(v: &str) -> Result<String, String> {
    Err(format!(
        "design takes the method it designs with --method (--method {v}); --gain is the method other commands run"
    ))
}

/// The consensus weights `design` writes (`--weights`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum WeightsKind {
    /// The scenario's scalar weights (not written into the gains file).
    Scalar,
    /// A 6 x 6 weight per link, designed with the gains.
    Matrix,
}
