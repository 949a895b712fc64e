//! `delaytrack paper`: the paper's simulation section (section IV, Fig. 3) in one command. Runs
//! the 6-sensor cycle at taubar = 0, 8, 20 with the same seeds, draws the figures and writes a
//! `report.md` that embeds them with the numbers.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use serde::Serialize;

use crate::commands::{resolve_gains, simulate_with_trial0, CommandError, SimulationSummary, Ui};
use crate::io::output;
use crate::io::plot::{self, PlotError, Series};
use crate::math::analysis::{analyze, AnalysisReport};
use crate::math::network::Delays;
use crate::run::scenario::{Overrides, Scenario};

/// What `paper` found for one taubar.
#[derive(Debug, Clone, Serialize)]
pub struct PaperCase {
    pub taubar: usize,
    pub summary: SimulationSummary,
    pub analysis: AnalysisReport,
    /// The information limit of this taubar's delays ([`crate::math::info_limit`]).
    pub info_limit_mse: Option<f64>,
    /// The centralised KF's steady-state MSE (DARE), the delay-free floor.
    pub centralized_kf_mse: Option<f64>,
}

/// The whole reproduction.
#[derive(Debug, Clone, Serialize)]
pub struct PaperReport {
    pub cases: Vec<PaperCase>,
    /// Uniform delay, augmented radius, Theorem 1's lhs (the stability figure).
    pub uniform_scan: Vec<(usize, f64, f64)>,
    /// Every method on the same runs at the largest taubar.
    pub compare: Option<crate::commands::CompareReport>,
    pub figures: Vec<PathBuf>,
}

fn plot_err(e: PlotError) -> CommandError {
    CommandError::Failed(format!("drawing a figure: {e}"))
}

/// Options of `paper`.
#[derive(Debug, Clone)]
pub struct PaperOptions {
    pub scenario: Option<PathBuf>,
    pub overrides: Overrides,
    pub taubars: Vec<usize>,
    /// Largest uniform delay in the stability figure.
    pub scan_max: usize,
    /// Sensor whose state errors are drawn (the paper shows its "sensor 1", our 0).
    pub sensor: usize,
    /// Also run every baseline (`compare`) at the largest taubar.
    pub compare: bool,
}

impl Default for PaperOptions {
    fn default() -> Self {
        PaperOptions {
            scenario: None,
            overrides: Overrides::default(),
            taubars: vec![0, 8, 20],
            scan_max: 40,
            sensor: 0,
            compare: true,
        }
    }
}

/// Runs the reproduction into `out`.
pub fn paper(opts: &PaperOptions, out: &Path, ui: Ui) -> Result<PaperReport, CommandError> {
    let fig = out.join("figures");
    std::fs::create_dir_all(&fig).map_err(|e| output::OutputError::io(&fig, e))?;
    let base = Scenario::load(opts.scenario.as_deref(), &opts.overrides)?;
    let delay_seed = match &base.delay_spec {
        crate::run::scenario::DelaySpec::UniformRandom { seed, .. } => *seed,
        _ => 3,
    };
    let gains = resolve_gains(&base, ui)?;
    let (cases, mut mse_series, limit_series, last) = run_cases(opts, out, &gains, delay_seed, ui)?;
    let (sc, run) = last.ok_or_else(|| CommandError::Input("no taubar given".into()))?;
    mse_series.extend(limit_series);
    let mut figures = Vec::new();
    let sub = subtitle(&sc);
    figures.extend(
        plot::line_chart(
            &fig,
            "mse_vs_step",
            &format!("MSE of the distributed filter for each max delay\n{sub}"),
            "step k",
            "MSE (all sensors and states) [m², (m/s)²]",
            &mse_series,
            true,
            None,
        )
        .map_err(plot_err)?,
    );
    let s = opts.sensor.min(sc.n() - 1);
    let trial0 = run.trial0.as_ref().ok_or_else(|| CommandError::Input("the paper's run has no trial 0".into()))?;
    let errs: Vec<[f64; 6]> =
        trial0.inputs.truth.iter().zip(&trial0.xhat).map(|(x, xs)| std::array::from_fn(|a| x[a] - xs[s][a])).collect();
    let steps: Vec<f64> = (0..errs.len()).map(|k| k as f64).collect();
    let tbl = sc.system.delays.taubar();
    figures.extend(
        plot::state_errors(
            &fig,
            "state_errors",
            &format!("State errors of sensor {s}, max delay {tbl} (trial 0)\n{sub}"),
            &steps,
            &errs,
        )
        .map_err(plot_err)?,
    );
    let truth: Vec<[f64; 3]> = trial0.inputs.truth.iter().map(|x| [x[0], x[1], x[2]]).collect();
    figures.extend(
        plot::path_3d(
            &fig,
            "path_3d",
            &format!("Target path (trial 0), sensors and links\n{sub}"),
            &sc.system.positions,
            sc.system.graph.edges(),
            &truth,
        )
        .map_err(plot_err)?,
    );
    figures.extend(
        plot::network_graph(
            &fig,
            "network",
            &format!(
                "Network with link delays (steps), max delay {tbl} (x-y projection)\nlabel on edge i-j (i < j): delay j->i / delay i->j"
            ),
            &sc.system.positions,
            sc.system.graph.edges(),
            sc.system.delays.matrix(),
        )
        .map_err(plot_err)?,
    );
    let (uniform_scan, stability) = uniform_scan(opts, &sc, &gains, &fig, ui)?;
    figures.extend(stability);
    let compare = if opts.compare {
        // every method on the same runs at the largest taubar (the compare_mse.csv chart)
        let cmp_dir = out.join(format!("compare_taubar_{tbl:02}"));
        let r = crate::commands::compare(&sc, &cmp_dir, ui)?;
        let csv = cmp_dir.join("compare_mse.csv");
        let (header, rows) = crate::io::output::read_table(&csv)?;
        let series: Vec<Series> = (1..header.len())
            .map(|c| {
                let y = rows.iter().map(|r| r.get(c).copied().unwrap_or(f64::NAN)).collect();
                Series::new(&header[c], rows.iter().map(|r| r[0]).collect(), y)
            })
            .collect();
        let title = format!("Every method on the same runs, max delay {tbl}\n{sub}; dashed: the information limit");
        let limit = r.info_limit.map(|l| (l, "information limit"));
        let ylab = "MSE (all sensors and states) [m², (m/s)²]";
        figures.extend(
            plot::line_chart(&fig, "compare_mse", &title, "step k", ylab, &series, true, limit).map_err(plot_err)?,
        );
        // the link-model figures compare drew into its folder
        for name in ["links_mse_vs_drop", "links_mse_vs_variation"] {
            for ext in ["png", "svg"] {
                let (from, to) = (cmp_dir.join(format!("{name}.{ext}")), fig.join(format!("{name}.{ext}")));
                std::fs::copy(&from, &to)
                    .map_err(|e| CommandError::Failed(format!("{} -> {}: {e}", from.display(), to.display())))?;
                figures.push(to);
            }
        }
        Some(r)
    } else {
        None
    };
    let rep = PaperReport { cases, uniform_scan, compare, figures };
    output::write_json(&out.join("paper.json"), &rep)?;
    let md = out.join("report.md");
    std::fs::write(&md, report_markdown(&rep, &gains.record.method, out))
        .map_err(|e| output::OutputError::io(&md, e))?;
    Ok(rep)
}

/// A Monte Carlo mean with its 95% half-width `ci`; one trial gives none (`ci` NaN).
fn pm(mean: f64, ci: f64) -> String {
    if ci.is_finite() {
        format!("{mean:.4e} ± {ci:.1e}")
    } else {
        format!("{mean:.4e} (one trial, no interval)")
    }
}

fn report_markdown(rep: &PaperReport, method: &str, out: &Path) -> String {
    let mut m = String::new();
    let _ = writeln!(m, "# delaytrack: the paper's simulation section, reproduced\n");
    let _ = writeln!(
        m,
        "6 sensors on a cycle, linear TDOA, heterogeneous random link delays with max delay taubar, {method} gains, Monte Carlo MSE averaged over sensors, states and trials (steady state: mean over the last half of the steps).\n"
    );
    let _ = writeln!(m, "| taubar | max delay | steady-state MSE | information limit | ratio to limit | centralized KF | ratio to KF | final MSE | rho(Fhat) | rho augmented | rho all links at taubar | Theorem 1 lhs at taubar | verdict |");
    let _ = writeln!(m, "|---|---|---|---|---|---|---|---|---|---|---|---|---|");
    let o4 = |v: Option<f64>| v.map(|v| format!("{v:.4e}")).unwrap_or_else(|| "-".into());
    let o3 = |v: Option<f64>| v.map(|v| format!("{v:.3}")).unwrap_or_else(|| "-".into());
    for c in &rep.cases {
        let a = &c.analysis;
        let lhs = a.theorem1.last().map(|p| p.lhs).unwrap_or(f64::NAN);
        let v = if a.stable && a.stable_worst_case {
            "stable (also worst case)"
        } else if a.stable {
            "stable; worst case UNSTABLE"
        } else {
            "UNSTABLE"
        };
        let agree = if a.agree { "" } else { "; Theorem 1 disagrees" };
        let _ = writeln!(
            m,
            "| {} | {} | {} | {} | {} | {} | {} | {:.4e} | {:.6} | {:.6} | {:.6} | {:.6} | {v}{agree} |",
            c.taubar,
            a.max_delay,
            pm(c.summary.steady_state_mse, c.summary.steady_state_mse_ci95),
            o4(c.info_limit_mse),
            o3(c.info_limit_mse.map(|l| c.summary.steady_state_mse / l)),
            o4(c.centralized_kf_mse),
            o3(c.centralized_kf_mse.map(|l| c.summary.steady_state_mse / l)),
            c.summary.final_mse,
            a.rho_delay_free,
            a.rho_augmented,
            a.rho_augmented_worst,
            lhs
        );
    }
    let _ = writeln!(m, "\nVerdicts:\n");
    for c in &rep.cases {
        let _ = writeln!(m, "- taubar = {}: {}", c.taubar, c.analysis.verdict);
    }
    if let Some(first) = rep.uniform_scan.iter().find(|p| p.1 >= 1.0) {
        let _ = writeln!(
            m,
            "\nWith the same delay on every link the augmented closed loop first loses stability at delay {} (radius {:.6}); Theorem 1's left-hand side there is {:.6}.",
            first.0, first.1, first.2
        );
    } else if let Some(l) = rep.uniform_scan.last() {
        let _ = writeln!(m, "\nWith the same delay on every link the augmented closed loop stays stable up to the largest delay scanned, {} (radius {:.6}).", l.0, l.1);
    }
    if let Some(c) = &rep.compare {
        compare_markdown(&mut m, c);
    }
    if let Some(l) = rep.compare.as_ref().and_then(|c| c.links.as_ref()) {
        links_markdown(&mut m, l);
    }
    figures_markdown(&mut m, &rep.figures, out);
    m
}

/// The figures section of `report.md`: each PNG of `figures` (paths under `out`) with a link to
/// its SVG.
fn figures_markdown(m: &mut String, figures: &[std::path::PathBuf], out: &Path) {
    let _ = writeln!(m, "\n## Figures\n");
    for f in figures.iter().filter(|f| f.extension().is_some_and(|e| e == "png")) {
        let rel = f.strip_prefix(out).unwrap_or(f);
        let name = rel.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
        let _ = writeln!(
            m,
            "### {name}\n\n![{name}]({})\n\n(vector: [{}]({}))\n",
            rel.display(),
            rel.with_extension("svg").display(),
            rel.with_extension("svg").display()
        );
    }
}

/// The cases of `paper`: one simulation and analysis per max delay of `opts.taubars` with the
/// gains `gains`; their MSE series, their information-limit lines, and the last case's scenario
/// and run.
#[allow(clippy::type_complexity)]
fn run_cases(
    opts: &PaperOptions,
    out: &Path,
    gains: &crate::math::gain::ResolvedGains,
    delay_seed: u64,
    ui: Ui,
) -> Result<(Vec<PaperCase>, Vec<Series>, Vec<Series>, Option<(Scenario, crate::commands::SimulationRun)>), CommandError>
{
    let mut cases = Vec::new();
    let mut mse_series = Vec::new();
    let mut limit_series = Vec::new();
    let mut last = None;
    for &tb in &opts.taubars {
        let ov = Overrides {
            delays: Some(crate::run::scenario::DelaySpec::UniformRandom { taubar: tb, seed: delay_seed }),
            ..opts.overrides.clone()
        };
        let sc = Scenario::load(opts.scenario.as_deref(), &ov)?;
        let run = simulate_with_trial0(&sc, gains.clone(), &out.join(format!("taubar_{tb:02}")), ui)?;
        let cl = sc.system.closed_loop(gains.K.clone())?;
        let analysis = analyze(&cl, &sc.system.delays, &sc.system.worst_case_delays(), opts.scan_max, |_| {})?;
        let steps: Vec<f64> = (0..run.mse.len()).map(|k| k as f64).collect();
        mse_series.push(Series::new(
            format!("max delay {tb} (rho {:.4})", analysis.rho_augmented),
            steps,
            run.mse.clone(),
        ));
        let info_limit_mse = crate::commands::info_limit_mse(&sc);
        let centralized_kf_mse = crate::math::baselines::centralized_kf::CentralizedKf::new(&sc.system)
            .riccati()
            .and_then(|r| r.ok())
            .map(|r| r.mse);
        if let Some(l) = info_limit_mse {
            let n = run.mse.len();
            // dashed, in the colour of its delay's curve
            limit_series.push(
                Series::new(format!("information limit, max delay {tb}"), vec![0.0, (n - 1) as f64], vec![l, l])
                    .colored(mse_series.len() - 1)
                    .dashed(),
            );
        }
        cases.push(PaperCase {
            taubar: tb,
            summary: run.summary.clone(),
            analysis,
            info_limit_mse,
            centralized_kf_mse,
        });
        last = Some((sc, run));
    }
    Ok((cases, mse_series, limit_series, last))
}

/// The spectral radius and Theorem 1's left-hand side against a uniform delay `0..=scan_max` on
/// every link, and their figure `stability_vs_delay`.
#[allow(clippy::type_complexity)]
fn uniform_scan(
    opts: &PaperOptions,
    sc: &Scenario,
    gains: &crate::math::gain::ResolvedGains,
    fig: &Path,
    ui: Ui,
) -> Result<(Vec<(usize, f64, f64)>, Vec<std::path::PathBuf>), CommandError> {
    // spectral radius against a uniform delay on every link
    let cl = sc.system.closed_loop(gains.K.clone())?;
    let pb = ui.bar(opts.scan_max as u64 + 1, "uniform-delay radius");
    let mut uniform_scan = Vec::new();
    for d in 0..=opts.scan_max {
        let delays = Delays::constant(&sc.system.graph, d, d).map_err(crate::run::scenario::ScenarioError::from)?;
        uniform_scan.push((d, cl.rho_augmented(&delays)?, cl.theorem1_lhs(d)?));
        pb.inc(1);
    }
    pb.finish_and_clear();
    let xs: Vec<f64> = uniform_scan.iter().map(|p| p.0 as f64).collect();
    let ra: Vec<f64> = uniform_scan.iter().map(|p| p.1).collect();
    let th: Vec<f64> = uniform_scan.iter().map(|p| p.2).collect();
    let figures = plot::stability_vs_delay(
        fig,
        "stability_vs_delay",
        &format!("Spectral radius against a uniform delay on every link ({} gains)", gains.record.method),
        &xs,
        &ra,
        &th,
    )
    .map_err(plot_err)?;
    Ok((uniform_scan, figures))
}

/// The every-method section of `report.md` (`compare` at the largest max delay).
fn compare_markdown(m: &mut String, c: &crate::commands::CompareReport) {
    let o4 = |v: Option<f64>| v.map(|v| format!("{v:.4e}")).unwrap_or_else(|| "-".into());
    let o3 = |v: Option<f64>| v.map(|v| format!("{v:.3}")).unwrap_or_else(|| "-".into());
    let _ = writeln!(m, "\n## Every method on the same runs (max delay {})\n", c.taubar);
    let _ = writeln!(
        m,
        "Information limit (the best estimator at each sensor from the data the delayed network can deliver): {}.\n",
        o4(c.info_limit)
    );
    let _ = writeln!(
        m,
        "| method | steady-state MSE | ratio to centralized KF | ratio to information limit | predicted MSE | rho augmented | stable | messages / step |"
    );
    let _ = writeln!(m, "|---|---|---|---|---|---|---|---|");
    for x in &c.methods {
        if let Some(why) = &x.skipped {
            let _ = writeln!(m, "| {} | skipped: {why} | - | - | - | - | - | - |", x.method);
            continue;
        }
        let o = |v: Option<f64>| v.map(|v| format!("{v:.4e}")).unwrap_or_else(|| "-".into());
        let st = match x.stable {
            Some(true) => "yes",
            Some(false) => "no",
            None => "-",
        };
        let _ = writeln!(
            m,
            "| {} | {:.4e} | {:.3} | {} | {} | {} | {st} | {} |",
            x.method,
            x.steady_state_mse,
            x.ratio_to_centralized_kf,
            o3(x.ratio_to_info_limit),
            o(x.predicted_mse),
            o(x.rho_augmented),
            x.messages_per_step.map(|v| v.to_string()).unwrap_or_else(|| "-".into())
        );
    }
}

/// The link-model section of `report.md` (the sweep `compare` ran).
fn links_markdown(m: &mut String, l: &crate::commands::links::LinksReport) {
    let _ = writeln!(m, "\n## Links as they are: varying delays, lost packets, hold or on-arrival\n");
    let _ = writeln!(
        m,
        "Same trials; fixed delays taubar_ij without loss: {:.4e}. Hold is certified without loss by the augmented radius with taubar_ij ({:.6}); for on-arrival only frozen delay patterns are checked ({:.6} at tau_min, {:.6} at taubar, at most {:.6} over {} random patterns: {}).\n",
        l.fixed_mse, l.rho_hold, l.on_arrival.at_tau_min, l.on_arrival.at_taubar, l.on_arrival.random_max,
        l.on_arrival.random_patterns, l.on_arrival.kind
    );
    let _ = writeln!(m, "| sweep | processing | variation | drop | steady-state MSE | ratio to fixed |");
    let _ = writeln!(m, "|---|---|---|---|---|---|");
    for r in &l.rows {
        let _ = writeln!(
            m,
            "| {} | {} | {} | {} | {} | {:.3} |",
            r.sweep,
            r.processing,
            r.variation,
            r.drop,
            pm(r.steady_state_mse, r.steady_state_mse_ci95),
            r.ratio_to_fixed
        );
    }
}

/// The subtitle of the paper's figures: the scenario's facts.
fn subtitle(sc: &Scenario) -> String {
    format!(
        "N = {} sensors, cycle, T = {} s, sigma_q = {}, sigma_r = {}, {} MC trials",
        sc.n(),
        sc.system.model.T,
        sc.system.model.sigma_q,
        sc.system.sigma_r,
        sc.trials
    )
}
