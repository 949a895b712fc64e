//! The scenario flags, written once, in three parts flattened (`#[command(flatten)]`) into the
//! commands that use them: [`ScenarioArgs`] (`--scenario`, `--steps`, `--seed`, `--delays`,
//! `--fault`, ...) into every command that runs a scenario and every deployment role;
//! [`GainArgs`] (`--gain`, `--gains FILE`, `--allow-unstable`) into every command that runs
//! gains (not `design`, which makes them, nor a role, which runs the launcher's);
//! [`TrialsArgs`] (`--trials`) into the Monte Carlo commands. [`ScenarioArgs::overrides_with`]
//! is the one conversion into [`Overrides`] and [`ScenarioArgs::to_args`] the one conversion
//! back into arguments (the launcher hands them to its roles and domain launchers that way).

use std::path::PathBuf;

use clap::Args;

use crate::math::baselines::peers::{PeerKind, PeerRun};
use crate::run::link_model::{Processing, Variation};
use crate::run::scenario::{parse_on_off, DelaySpec, GainMethod, Overrides};

/// Options shared by every command that runs a scenario (and every deployment role).
#[derive(Args, Clone, Debug, Default)]
pub struct ScenarioArgs {
    /// Scenario TOML file (default: the built-in paper scenario, ipc_config/paper.toml).
    #[arg(long, value_name = "FILE")]
    pub scenario: Option<PathBuf>,
    /// Number of time steps (overrides the scenario).
    #[arg(long)]
    pub steps: Option<u64>,
    /// Seed of the truth and measurement noise (overrides the scenario).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Override every link's delay: constant:D, zero, uniform:TAUBAR[:SEED].
    #[arg(long, value_name = "SPEC")]
    pub delays: Option<DelaySpec>,
    /// Inject a fault: KIND:SENSOR:START[:END]:MAGNITUDE, KIND = bias (offset, m^2), stuck (value
    /// frozen) or noise (variance factor); e.g. bias:2:400:2.5. Repeatable.
    #[arg(long = "fault", value_name = "SPEC")]
    pub faults: Vec<String>,
    /// Local fault detection and isolation: on or off (overrides the scenario's [fdi] enabled).
    #[arg(long, value_name = "on|off", value_parser = parse_on_off)]
    pub fdi: Option<bool>,
    /// Per-sample delay of every link: fixed (at its delay), uniform (on [links.tau_min, its
    /// delay]) or bursty (a good/bad Markov chain); overrides the scenario's [links].
    #[arg(long, value_name = "fixed|uniform|bursty")]
    pub variation: Option<Variation>,
    /// What a receiver uses at step k: hold (the sample of stamp k-1-tau, the paper's rule) or
    /// on-arrival (the freshest that has arrived, compensated by F^(k-s)).
    #[arg(long, value_name = "hold|on-arrival")]
    pub processing: Option<Processing>,
    /// Probability that a sample is lost on its link, in [0, 1).
    #[arg(long, value_name = "P")]
    pub drop: Option<f64>,
}

/// The gain options of every command that runs gains.
#[derive(Args, Clone, Debug, Default)]
pub struct GainArgs {
    /// Override the gain method: lmi, tuned, file, optimal, robust-optimal, local.
    #[arg(long, value_name = "METHOD")]
    pub gain: Option<GainMethod>,
    /// Run the gains of this gains file (written by `delaytrack design`) instead of the
    /// scenario's (the `file` method with this path, relative to the current folder).
    #[arg(long, value_name = "FILE", conflicts_with = "gain")]
    pub gains: Option<PathBuf>,
    /// Run a gains file whose closed loop is not stable (spectral radius >= 1 for the
    /// scenario's delays); refused otherwise.
    #[arg(long)]
    pub allow_unstable: bool,
}

/// The Monte Carlo option of the commands that run several trials.
#[derive(Args, Clone, Debug, Default)]
pub struct TrialsArgs {
    /// Number of Monte Carlo trials (overrides the scenario).
    #[arg(long)]
    pub trials: Option<u64>,
}

/// `--peer-rounds L`: the consensus rounds a step of the iterating peers (`compare`, `launch`
/// and its roles).
#[derive(Args, Clone, Copy, Debug)]
pub struct PeerRoundsArgs {
    /// Consensus rounds per step of the peers `icf` and `hcmci` (one message per link and
    /// round; `kcf` has one).
    #[arg(long, value_name = "L", default_value_t = crate::math::baselines::peers::kind::DEFAULT_ROUNDS, value_parser = parse_peer_rounds)]
    pub peer_rounds: usize,
}

impl Default for PeerRoundsArgs {
    fn default() -> Self {
        PeerRoundsArgs { peer_rounds: crate::math::baselines::peers::kind::DEFAULT_ROUNDS }
    }
}

/// Parses `--peer-rounds`: a whole number >= 1.
fn parse_peer_rounds(s: &str) -> Result<usize, String> {
    match s.parse::<usize>() {
        Ok(0) => Err("the peers need at least 1 consensus round a step, got 0".into()),
        Ok(l) => Ok(l),
        Err(_) => Err(format!("`{s}` is not a whole number of rounds >= 1")),
    }
}

/// `--peer KIND` (with `--peer-rounds`): every sensor-node of a launch runs a distributed
/// filter of the literature instead of the consensus filter (`launch` and its roles).
#[derive(Args, Clone, Copy, Debug, Default)]
pub struct PeerArgs {
    /// Run every sensor-node as this distributed filter of the literature instead of the
    /// consensus filter: kcf (Kalman-consensus), icf (information-weighted consensus) or hcmci
    /// (hybrid consensus on measurements and information), with the project's delays; the
    /// in-process comparison runs the same peer (`tdoa` noise, fixed delays, no FDI).
    #[arg(long, value_name = "kcf|icf|hcmci")]
    pub peer: Option<PeerKind>,
    #[command(flatten)]
    pub rounds: PeerRoundsArgs,
}

impl PeerArgs {
    /// The peer to run, if any.
    pub fn run(&self) -> Option<PeerRun> {
        self.peer.map(|k| PeerRun::new(k, self.rounds.peer_rounds))
    }

    /// The command-line form (nothing without `--peer`).
    pub fn to_args(&self) -> Vec<String> {
        match self.peer {
            Some(k) => {
                vec!["--peer".into(), k.as_str().into(), "--peer-rounds".into(), self.rounds.peer_rounds.to_string()]
            }
            None => Vec::new(),
        }
    }
}

impl ScenarioArgs {
    /// The overrides these flags make to the scenario file, with no gain flags and the
    /// scenario's trials (a deployment role, `design`).
    pub fn overrides(&self) -> Overrides {
        self.overrides_with(&GainArgs::default(), None)
    }

    /// The overrides these flags, the gain flags `g` and `--trials` make to the scenario file.
    pub fn overrides_with(&self, g: &GainArgs, trials: Option<u64>) -> Overrides {
        Overrides {
            steps: self.steps,
            trials,
            seed: self.seed,
            delays: self.delays.clone(),
            gain: g.gain,
            gains_file: g.gains.clone(),
            allow_unstable: g.allow_unstable,
            alpha: None,
            faults: self.faults.clone(),
            fdi: self.fdi,
            variation: self.variation,
            processing: self.processing,
            drop: self.drop,
        }
    }

    /// The command-line form of these flags: parsed again they give the same `ScenarioArgs`. A
    /// `--delays` override with no text form ([`DelaySpec::to_override`]; only a scenario file
    /// can say it) is left out: callers that hand it on check it first
    /// (`crate::deploy::delays_arg`).
    pub fn to_args(&self) -> Vec<String> {
        let mut a: Vec<String> = Vec::new();
        let mut opt = |k: &str, v: Option<String>| {
            if let Some(v) = v {
                a.extend([k.to_string(), v]);
            }
        };
        opt("--scenario", self.scenario.as_ref().map(|s| s.display().to_string()));
        opt("--steps", self.steps.map(|v| v.to_string()));
        opt("--seed", self.seed.map(|v| v.to_string()));
        opt("--delays", self.delays.as_ref().and_then(DelaySpec::to_override));
        for f in &self.faults {
            opt("--fault", Some(f.clone()));
        }
        opt("--fdi", self.fdi.map(|on| if on { "on" } else { "off" }.to_string()));
        opt("--variation", self.variation.map(|v| v.as_str().to_string()));
        opt("--processing", self.processing.map(|p| p.as_str().to_string()));
        // `{:?}` is the shortest form that parses back to the same f64
        opt("--drop", self.drop.map(|d| format!("{d:?}")));
        a
    }
}

#[cfg(test)]
mod tests {
    use clap::Parser;

    use super::ScenarioArgs;

    #[derive(Parser)]
    struct P {
        #[command(flatten)]
        sc: ScenarioArgs,
    }

    fn parse(args: &[String]) -> ScenarioArgs {
        P::try_parse_from(std::iter::once("p".to_string()).chain(args.iter().cloned())).expect("parses").sc
    }

    /// Every flag, set and unset, survives parse -> `to_args` -> parse.
    #[test]
    fn every_flag_round_trips_through_to_args() {
        let flags: [&[&str]; 10] = [
            &["--scenario", "ipc_config/paper.toml"],
            &["--steps", "17"],
            &["--seed", "99"],
            &["--delays", "uniform:4:7"],
            &["--fault", "bias:2:400:2.5", "--fault", "stuck:0:10:20:1"],
            &["--fdi", "off"],
            &["--variation", "bursty"],
            &["--processing", "on-arrival"],
            &["--drop", "0.1"],
            &[],
        ];
        let all: Vec<String> = flags.iter().flat_map(|f| f.iter().map(|s| s.to_string())).collect();
        for args in flags.iter().map(|f| f.iter().map(|s| s.to_string()).collect::<Vec<_>>()).chain([all]) {
            let a = parse(&args);
            let back = a.to_args();
            assert_eq!(back, args, "to_args writes the flags as given");
            assert_eq!(format!("{:?}", parse(&back)), format!("{a:?}"), "{args:?}");
        }
        // unset: nothing written, nothing overridden
        let none = parse(&[]);
        assert!(none.to_args().is_empty());
        assert_eq!(format!("{:?}", none.overrides()), format!("{:?}", crate::run::scenario::Overrides::default()));
    }
}
