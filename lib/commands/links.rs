//! `delaytrack links`: the filter under link models ([`crate::run::link_model`]), hold against
//! on-arrival, over the drop probability and over the delay variation.
//!
//! Every configuration runs on the same trials (the same truth and measurement noise, the same
//! per-link delay and drop streams: a drop at probability `p` is also a drop at every `p' > p`),
//! so the differences between rows are not Monte Carlo noise of the inputs.
//!
//! Analysis. `hold` without loss is the fixed-delay filter with the delays `taubar_ij`, so the
//! augmented spectral radius with `taubar_ij` certifies it (docs/design.md §4). `on-arrival`
//! without loss uses at step `k` a sample of lag `k - 1 - s* in [tau_min_ij, taubar_ij]` on each
//! link, a switched delay system. Reported for it: the augmented radius of frozen patterns (every
//! link at `tau_min_ij`, every link at `taubar_ij`, and random patterns in between). Each frozen
//! pattern being stable is *necessary* for the switched system, not sufficient: this is not a
//! certificate, and the Monte Carlo MSE is the evidence. With drops neither rule has a bounded lag
//! (a run of losses grows it), so neither is certified; the MSE is Monte Carlo only.

use std::path::Path;

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use crate::commands::{resolve_gains, CommandError, Ui};
use crate::io::output;
use crate::math::analysis::ClosedLoop;
use crate::math::filter::DelayCompensation;
use crate::math::network::Delays;
use crate::math::seeds::{derive_seed, PURPOSE_LINK_DELAY};
use crate::run::link_model::{Processing, Variation};
use crate::run::scenario::Scenario;
use crate::run::simulation::ci95;
use crate::run::simulation::{
    make_filters, mse_per_step, run_trial_filters, steady_state_start, tail_mean, TrialInputs,
};

/// The default drop probabilities of the sweep.
pub const DROPS: [f64; 6] = [0.0, 0.1, 0.2, 0.3, 0.4, 0.5];
/// Random frozen delay patterns in the on-arrival analysis.
pub const FROZEN_PATTERNS: usize = 8;

/// One configuration's Monte Carlo result.
#[derive(Debug, Clone, Serialize)]
pub struct LinksRow {
    /// `drop` (the sweep over the drop probability) or `variation`.
    pub sweep: String,
    pub processing: String,
    pub variation: String,
    pub drop: f64,
    pub steady_state_mse: f64,
    pub steady_state_mse_ci95: f64,
    /// Ratio to the fixed-delay filter (variation `fixed`, no drops) on the same trials.
    pub ratio_to_fixed: f64,
}

/// `links.csv`: one [`LinksRow`], the reals in round-trip form.
#[derive(Debug, Clone, Serialize)]
pub struct LinksCsvRow<'a> {
    pub sweep: &'a str,
    pub processing: &'a str,
    pub variation: &'a str,
    pub drop: output::Real,
    pub steady_state_mse: output::Real,
    /// Empty where there is no interval (one trial).
    pub steady_state_mse_ci95: Option<output::Real>,
    pub ratio_to_fixed: output::Real,
}

impl output::CsvRow for LinksCsvRow<'_> {
    const HEADER: &'static str =
        "sweep,processing,variation,drop,steady_state_mse,steady_state_mse_ci95,ratio_to_fixed";
}

/// The on-arrival analysis: augmented radii of frozen delay patterns (necessary only).
#[derive(Debug, Clone, Serialize)]
pub struct FrozenRadii {
    pub at_tau_min: f64,
    pub at_taubar: f64,
    pub random_max: f64,
    pub random_patterns: usize,
    pub max: f64,
    pub kind: String,
}

/// `links.json`.
#[derive(Debug, Clone, Serialize)]
pub struct LinksReport {
    pub scenario: String,
    pub gains_method: String,
    pub trials: u64,
    pub steps: u64,
    pub tau_min: usize,
    /// The variation of the drop sweep (the scenario's, or `uniform` when it is `fixed`).
    pub drop_sweep_variation: String,
    /// The drop probability of the variation sweep (the scenario's).
    pub variation_sweep_drop: f64,
    pub fixed_mse: f64,
    /// The certificate of `hold` without loss: the augmented radius with `taubar_ij`.
    pub rho_hold: f64,
    pub on_arrival: FrozenRadii,
    pub rows: Vec<LinksRow>,
}

/// The augmented radii of frozen patterns in `[tau_min_ij, taubar_ij]` ([`FrozenRadii`]).
pub fn frozen_radii(sc: &Scenario, cl: &ClosedLoop, patterns: usize) -> Result<FrozenRadii, CommandError> {
    use rayon::prelude::*;
    let n = sc.n();
    let pattern = |pick: &mut dyn FnMut(usize, usize) -> usize| -> Result<Delays, CommandError> {
        let mut m = vec![vec![0i64; n]; n];
        for i in 0..n {
            for &j in sc.system.graph.neighbors(i) {
                m[i][j] = pick(i, j) as i64;
            }
        }
        Delays::new(&sc.system.graph, &m, sc.system.delays.taubar()).map_err(|e| CommandError::Failed(e.to_string()))
    };
    // the patterns drawn in order (the same draws as one pattern at a time), their radii in
    // parallel (each independent; collected in order: the same numbers on any thread count)
    let mut all = vec![
        pattern(&mut |i, j| sc.links.tau_min(&sc.system.delays, i, j))?,
        pattern(&mut |i, j| sc.system.delays.tau(i, j))?,
    ];
    let mut rng = ChaCha8Rng::seed_from_u64(derive_seed(sc.seed, PURPOSE_LINK_DELAY, u64::MAX));
    for _ in 0..patterns {
        all.push(pattern(&mut |i, j| {
            rng.random_range(sc.links.tau_min(&sc.system.delays, i, j)..=sc.system.delays.tau(i, j))
        })?);
    }
    let rho: Vec<f64> = all.par_iter().map(|d| cl.rho_augmented(d)).collect::<Result<_, _>>()?;
    let (at_tau_min, at_taubar) = (rho[0], rho[1]);
    let random_max = rho[2..].iter().copied().fold(f64::NAN, |m, r| if m.is_nan() { r } else { m.max(r) });
    Ok(FrozenRadii {
        at_tau_min,
        at_taubar,
        random_max,
        random_patterns: patterns,
        max: at_tau_min.max(at_taubar).max(if random_max.is_nan() { 0.0 } else { random_max }),
        kind: "frozen delay patterns in [tau_min_ij, taubar_ij]: a necessary condition for the switched on-arrival loop, not a certificate".into(),
    })
}

/// `delaytrack links`: MSE against the drop probability and against the variation, for hold
/// and on-arrival; writes `links.json`, `links.csv` and the figures `links_mse_vs_drop` and
/// `links_mse_vs_variation` (PNG and SVG) into `out`.
pub fn links(sc: &Scenario, drops: &[f64], out: &Path, ui: Ui) -> Result<LinksReport, CommandError> {
    check_drops(drops)?;
    let gains = resolve_gains(sc, ui)?;
    links_with(sc, &gains, drops, out, ui)
}

/// `--drops`: probabilities in `[0, 1)`.
fn check_drops(drops: &[f64]) -> Result<(), CommandError> {
    match drops.iter().find(|d| !(0.0..1.0).contains(*d)) {
        Some(d) => Err(CommandError::Input(format!("--drops: a probability in [0, 1), got {d:?}"))),
        None => Ok(()),
    }
}

/// [`links`] with the scenario's gains already resolved (`compare` has them: no second design).
pub fn links_with(
    sc: &Scenario,
    gains: &crate::math::gain::ResolvedGains,
    drops: &[f64],
    out: &Path,
    ui: Ui,
) -> Result<LinksReport, CommandError> {
    check_drops(drops)?;
    std::fs::create_dir_all(out).map_err(|e| crate::io::output::OutputError::io(out, e))?;
    if gains.W.is_some() {
        tracing::warn!(
            "the gains file carries matrix consensus weights; this analysis uses the scenario's scalar weights"
        );
    }
    let K = &gains.K;
    let cl = sc.system.closed_loop(K.clone())?;
    let rho_hold = cl.rho_augmented(&sc.system.delays)?;
    let on_arrival = frozen_radii(sc, &cl, FROZEN_PATTERNS)?;

    let sweep_var = if sc.links.variation == Variation::Fixed { Variation::Uniform } else { sc.links.variation };
    // (sweep, processing, variation, drop); the first is the fixed-delay reference
    let mut configs = vec![("fixed", Processing::Hold, Variation::Fixed, 0.0)];
    for p in [Processing::Hold, Processing::OnArrival] {
        for &d in drops {
            configs.push(("drop", p, sweep_var, d));
        }
        for v in [Variation::Fixed, Variation::Uniform, Variation::Bursty] {
            configs.push(("variation", p, v, sc.links.drop));
        }
    }
    let scenarios: Vec<Scenario> = configs
        .iter()
        .map(|&(_, p, v, d)| {
            let mut s = sc.clone();
            s.links.processing = p;
            s.links.variation = v;
            s.links.drop = d;
            s
        })
        .collect();
    let ss = steady_state_start(sc.steps);
    let mut per_trial = vec![Vec::with_capacity(sc.trials as usize); configs.len()];
    let pb = ui.bar(sc.trials, "link models: trials");
    // trials in parallel (rayon), results kept in trial order: the same bytes as a sequential run
    let run_one = |trial: u64| -> Result<Vec<f64>, CommandError> {
        let inputs = TrialInputs::generate(sc, trial);
        use rayon::prelude::*;
        // the configurations in parallel too (one trial on geo1000 is 19 runs of minutes in
        // all); collected in order, so the same numbers
        scenarios
            .par_iter()
            .map(|s| {
                let mut f = make_filters(s, K, DelayCompensation::Exact);
                let (xhat, _) = run_trial_filters(s, trial, &mut f, &inputs.y)?;
                Ok(tail_mean(&mse_per_step(&inputs.truth, &xhat), ss))
            })
            .collect()
    };
    let done: Vec<Vec<f64>> = {
        use rayon::prelude::*;
        (0..sc.trials).into_par_iter().map(run_one).collect::<Result<_, CommandError>>()?
    };
    for row in done {
        for (c, v) in row.into_iter().enumerate() {
            per_trial[c].push(v);
        }
        pb.inc(1);
    }
    pb.finish_and_clear();
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    let fixed_mse = mean(&per_trial[0]);
    let rows: Vec<LinksRow> = configs
        .iter()
        .zip(&per_trial)
        .skip(1)
        .map(|(&(sweep, p, v, d), m)| LinksRow {
            sweep: sweep.into(),
            processing: p.as_str().into(),
            variation: v.as_str().into(),
            drop: d,
            steady_state_mse: mean(m),
            steady_state_mse_ci95: ci95(m),
            ratio_to_fixed: mean(m) / fixed_mse,
        })
        .collect();

    let path = out.join("links.csv");
    let mut csv = output::CsvWriter::for_rows::<LinksCsvRow>(&path)?;
    for r in &rows {
        csv.write(&LinksCsvRow {
            sweep: &r.sweep,
            processing: &r.processing,
            variation: &r.variation,
            drop: output::Real(r.drop),
            steady_state_mse: output::Real(r.steady_state_mse),
            steady_state_mse_ci95: r.steady_state_mse_ci95.is_finite().then_some(output::Real(r.steady_state_mse_ci95)),
            ratio_to_fixed: output::Real(r.ratio_to_fixed),
        })?;
    }
    csv.finish()?;
    #[cfg(feature = "plot")]
    draw_figures(out, sc, sweep_var, fixed_mse, &rows)?;
    let report = LinksReport {
        scenario: sc.name.clone(),
        gains_method: gains.record.method.clone(),
        trials: sc.trials,
        steps: sc.steps,
        tau_min: sc.links.tau_min,
        drop_sweep_variation: sweep_var.as_str().into(),
        variation_sweep_drop: sc.links.drop,
        fixed_mse,
        rho_hold,
        on_arrival,
        rows,
    };
    output::write_json(&out.join("links.json"), &report)?;
    Ok(report)
}

/// The two figures of `compare --links` (`links_mse_vs_drop`, `links_mse_vs_variation`), drawn
/// from the rows of `links.csv`.
#[cfg(feature = "plot")]
fn draw_figures(
    out: &Path,
    sc: &Scenario,
    sweep_var: Variation,
    fixed_mse: f64,
    rows: &[LinksRow],
) -> Result<(), CommandError> {
    use crate::io::plot::{category_chart, line_chart, Series};
    // each processing rule with its 95% intervals; `x` of a row given its rule's place (0, 1)
    let series = |sweep: &str, x: &dyn Fn(&LinksRow, usize) -> f64| -> Vec<Series> {
        ["hold", "on-arrival"]
            .iter()
            .enumerate()
            .map(|(i, p)| {
                let r: Vec<&LinksRow> = rows.iter().filter(|r| r.sweep == sweep && r.processing == *p).collect();
                Series::new(*p, r.iter().map(|r| x(r, i)).collect(), r.iter().map(|r| r.steady_state_mse).collect())
                    .with_intervals(r.iter().map(|r| r.steady_state_mse_ci95).collect())
            })
            .collect()
    };
    let plot = |e: crate::io::plot::PlotError| CommandError::Failed(e.to_string());
    line_chart(
        out,
        "links_mse_vs_drop",
        &format!(
            "Steady-state MSE against the drop probability\n{} delays, tau_min {}, {} trials x {} steps",
            sweep_var.as_str(),
            sc.links.tau_min,
            sc.trials,
            sc.steps
        ),
        "drop probability",
        "steady-state MSE (whiskers: 95% intervals over the trials)",
        &series("drop", &|r, _| r.drop),
        true,
        Some((fixed_mse, "fixed delays, no loss")),
    )
    .map_err(plot)?;
    let names = ["fixed", "uniform", "bursty"];
    let bars: Vec<Series> = series("variation", &|r, i| {
        let at = names.iter().position(|n| *n == r.variation).unwrap_or(names.len() - 1);
        at as f64 + if i == 0 { -0.2 } else { 0.2 }
    })
    .into_iter()
    .map(Series::as_bars)
    .collect();
    category_chart(
        out,
        "links_mse_vs_variation",
        &format!(
            "Steady-state MSE against the delay variation, with 95% intervals\ndrop {}, {} trials x {} steps",
            sc.links.drop, sc.trials, sc.steps
        ),
        "delay variation of every link",
        "steady-state MSE",
        &names,
        &bars,
        false,
    )
    .map_err(plot)?;
    Ok(())
}
