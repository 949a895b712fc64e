//! Tests: every figure renders to a decodable, non-blank PNG of the fixed size and to an SVG;
//! bad input gives errors, not panics. Rendered figures stay in
//! `$TMPDIR/delaytrack-plot-tests/<test>/` for a look.

use std::io::Write;
use std::path::{Path, PathBuf};

use super::*;

/// A fresh, empty output folder for one test.
fn out_dir(test: &str) -> PathBuf {
    let d = std::env::temp_dir().join("delaytrack-plot-tests").join(test);
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Decodes the PNG, checks its size and that it is not blank.
fn check_png(path: &Path) {
    let decoder = png::Decoder::new(std::fs::File::open(path).unwrap());
    let mut reader = decoder.read_info().unwrap();
    let mut buf = vec![0; reader.output_buffer_size()];
    let info = reader.next_frame(&mut buf).unwrap();
    assert_eq!((info.width, info.height), (WIDTH, HEIGHT), "{}", path.display());
    let px = info.color_type.samples();
    let pixels = &buf[..info.buffer_size()];
    let total = pixels.len() / px;
    let inked = pixels.chunks(px).filter(|p| p[..3].iter().any(|&c| c < 250)).count();
    assert!(inked > total / 100, "{}: only {inked} of {total} pixels are not white", path.display());
    // The background is white: the corners are.
    assert!(pixels[..3].iter().all(|&c| c == 255), "{}", path.display());
}

fn check_files(files: &[PathBuf], dir: &Path, name: &str) {
    let png = dir.join(format!("{name}.png"));
    let svg = dir.join(format!("{name}.svg"));
    assert!(files.contains(&png), "{files:?} lacks {}", png.display());
    assert!(files.contains(&svg), "{files:?} lacks {}", svg.display());
    check_png(&png);
    let text = std::fs::read_to_string(&svg).unwrap();
    assert!(text.contains("<svg"), "{}", svg.display());
    assert!(text.contains("<text"), "{} has no text", svg.display());
}

/// Deterministic xorshift generator with Gaussian draws (Box-Muller).
struct Rng(u64);

impl Rng {
    fn uniform(&mut self) -> f64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        (self.0 >> 11) as f64 / (1u64 << 53) as f64
    }
    fn normal(&mut self) -> f64 {
        let u = self.uniform().max(1e-300);
        let v = self.uniform();
        (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
    }
}

/// Test scenario: 6 sensors on a cycle, a random-walk NCV truth, noisy estimates whose error
/// decays from the initial guess to a noise floor.
struct Synthetic {
    positions: Vec<[f64; 3]>,
    edges: Vec<[usize; 2]>,
    delays: Vec<Vec<usize>>,
    trials: usize,
    steps: usize,
    truth: Vec<Vec<[f64; 6]>>,
    estimates: Vec<Vec<Vec<[f64; 6]>>>,
}

impl Synthetic {
    fn new(seed: u64) -> Self {
        let mut rng = Rng(seed);
        let n = 6;
        let (trials, steps, t) = (3, 200, 0.1);
        let positions: Vec<[f64; 3]> = (0..n).map(|_| std::array::from_fn(|_| 10.0 * rng.uniform())).collect();
        let edges: Vec<[usize; 2]> = (0..n)
            .map(|i| {
                let j = (i + 1) % n;
                [i.min(j), i.max(j)]
            })
            .collect();
        let mut delays = vec![vec![0; n]; n];
        for e in &edges {
            delays[e[0]][e[1]] = (rng.uniform() * 21.0) as usize;
            delays[e[1]][e[0]] = (rng.uniform() * 21.0) as usize;
        }
        let mut truth = Vec::new();
        let mut estimates = Vec::new();
        for _ in 0..trials {
            let mut x = [5.0, 5.0, 5.0, 0.3, -0.2, 0.1];
            let mut tr = Vec::new();
            let mut est = vec![Vec::new(); n];
            for k in 0..=steps {
                tr.push(x);
                for e in est.iter_mut() {
                    let decay = (-(k as f64) / 25.0).exp();
                    e.push(std::array::from_fn(|s| {
                        x[s] - (if s < 3 { 3.0 } else { 0.5 }) * decay - 0.05 * rng.normal()
                    }));
                }
                let q: [f64; 3] = std::array::from_fn(|_| 0.5 * rng.normal());
                for a in 0..3 {
                    x[a] += t * x[a + 3] + 0.5 * t * t * q[a];
                    x[a + 3] += t * q[a];
                }
            }
            truth.push(tr);
            estimates.push(est);
        }
        Synthetic { positions, edges, delays, trials, steps, truth, estimates }
    }

    fn mse(&self) -> Vec<f64> {
        (0..=self.steps)
            .map(|k| {
                let mut sum = 0.0;
                let mut cnt = 0.0;
                for (tr, est) in self.truth.iter().zip(&self.estimates) {
                    for e in est {
                        for s in 0..6 {
                            sum += (tr[k][s] - e[k][s]).powi(2);
                            cnt += 1.0;
                        }
                    }
                }
                sum / cnt
            })
            .collect()
    }

    /// Writes the simulator's output files into `dir`.
    fn write(&self, dir: &Path) {
        let n = self.positions.len();
        let json = serde_json::json!({
            "T": 0.1, "sigma_q": 0.5, "sigma_r": 0.05, "noise_model": "tdoa",
            "positions": self.positions, "edges": self.edges,
            "weights": vec![vec![1.0 / 3.0; n]; n], "delays": self.delays, "taubar": 20,
            "xhat_0": vec![0.0; 6], "gains": vec![vec![vec![0.0; 6]; 6]; n],
            "steps": self.steps, "trials": self.trials, "seed": 7,
        });
        std::fs::write(dir.join("scenario.json"), serde_json::to_string_pretty(&json).unwrap()).unwrap();
        let mut truth = std::fs::File::create(dir.join("truth.csv")).unwrap();
        let mut est = std::fs::File::create(dir.join("estimates.csv")).unwrap();
        writeln!(truth, "trial,step,px,py,pz,vx,vy,vz").unwrap();
        writeln!(est, "trial,step,sensor,px,py,pz,vx,vy,vz").unwrap();
        let row = |x: &[f64; 6]| x.map(|v| v.to_string()).join(",");
        for t in 0..self.trials {
            for k in 0..=self.steps {
                writeln!(truth, "{t},{k},{}", row(&self.truth[t][k])).unwrap();
                for i in 0..n {
                    writeln!(est, "{t},{k},{i},{}", row(&self.estimates[t][i][k])).unwrap();
                }
            }
        }
        let mse = self.mse();
        let mut f = std::fs::File::create(dir.join("mse.csv")).unwrap();
        writeln!(f, "step,mse").unwrap();
        for (k, m) in mse.iter().enumerate() {
            writeln!(f, "{k},{m}").unwrap();
        }
        let mut f = std::fs::File::create(dir.join("compare_mse.csv")).unwrap();
        writeln!(f, "step,linear_tdoa,nonlinear_tdoa,centralized_kf").unwrap();
        for (k, m) in mse.iter().enumerate() {
            writeln!(f, "{k},{m},{},{}", m * 4.0 + 0.01, m * 0.5).unwrap();
        }
    }
}

#[test]
fn line_chart_log_and_reference() {
    let dir = out_dir("line_chart");
    let syn = Synthetic::new(1);
    let x: Vec<f64> = (0..=syn.steps).map(|k| k as f64).collect();
    let mse = syn.mse();
    let series = vec![
        Series::new("max delay 0 steps", x.clone(), mse.iter().map(|m| m * 0.5).collect()),
        Series::new("max delay 8 steps", x.clone(), mse.clone()),
        Series::new("max delay 20 steps", x.clone(), mse.iter().map(|m| m * 2.0).collect()),
    ];
    let files = line_chart(
        &dir,
        "mse_log",
        "MC mean squared error for three max delays\nN = 6, σq = 0.5, σr = 0.05",
        "step k",
        "mean squared error [m², (m/s)²]",
        &series,
        true,
        Some((0.01, "noise floor")),
    )
    .unwrap();
    check_files(&files, &dir, "mse_log");

    let lin = vec![Series::new("sin", x.clone(), x.iter().map(|v| (v / 20.0).sin()).collect())];
    let files = line_chart(&dir, "lin", "Linear", "t [s]", "y [m]", &lin, false, None).unwrap();
    check_files(&files, &dir, "lin");
}

#[test]
fn state_errors_six_panels() {
    let dir = out_dir("state_errors");
    let syn = Synthetic::new(2);
    let steps: Vec<f64> = (0..=syn.steps).map(|k| k as f64).collect();
    let errors: Vec<[f64; 6]> =
        syn.truth[0].iter().zip(&syn.estimates[0][1]).map(|(x, e)| std::array::from_fn(|s| x[s] - e[s])).collect();
    let files = state_errors(&dir, "state_errors", "Estimation error at sensor 1", &steps, &errors).unwrap();
    check_files(&files, &dir, "state_errors");
}

#[test]
fn path_3d_with_sensors_and_links() {
    let dir = out_dir("path_3d");
    let syn = Synthetic::new(3);
    let path: Vec<[f64; 3]> = syn.truth[0].iter().map(|x| [x[0], x[1], x[2]]).collect();
    let files = path_3d(&dir, "path_3d", "Target path, sensors and links", &syn.positions, &syn.edges, &path).unwrap();
    check_files(&files, &dir, "path_3d");
}

#[test]
fn network_graph_positions_and_circle() {
    let dir = out_dir("network");
    let syn = Synthetic::new(4);
    let files =
        network_graph(&dir, "network", "Sensor network and link delays", &syn.positions, &syn.edges, &syn.delays)
            .unwrap();
    check_files(&files, &dir, "network");
    // Each undirected edge is labelled once, "delay j->i / delay i->j" (one number if equal).
    let svg = std::fs::read_to_string(dir.join("network.svg")).unwrap();
    for e in &syn.edges {
        let (a, b) = (syn.delays[e[0]][e[1]], syn.delays[e[1]][e[0]]);
        let label = if a == b { format!("\n{a}\n</text>") } else { format!("{a} / {b}") };
        assert!(svg.contains(&label), "missing delay label {label}");
    }
    let files = network_graph_with_layout(
        &dir,
        "network_circle",
        "Sensor network (circular layout)",
        &syn.positions,
        &[[0, 1], [1, 0], [1, 2], [2, 3], [3, 4], [4, 5], [5, 0], [0, 3], [2, 2]],
        &syn.delays,
        GraphLayout::Circular,
    )
    .unwrap();
    check_files(&files, &dir, "network_circle");
}

/// Delay labels of a network whose links run close (a fan of nearly parallel links from one
/// sensor, a bundle of parallel links a few pixels apart, links crossing them, one lone link):
/// no two placed label boxes overlap, none covers a sensor, each sits on or right beside its
/// own link, the lone link keeps its label at its midpoint, and most links keep a label.
#[test]
fn label_placement_of_close_links_has_no_overlaps() {
    use super::spatial::{boxes_overlap, centred_box, place_labels, segment_crosses, PixelSegment};
    let mut nodes: Vec<(f64, f64)> = vec![(100.0, 400.0)];
    let mut segs: Vec<PixelSegment> = Vec::new();
    // fan: 8 links from node 0, 3 degrees apart
    for k in 0..8 {
        let a = (k as f64 * 3.0 - 10.0).to_radians();
        let q = (100.0 + 500.0 * a.cos(), 400.0 - 500.0 * a.sin());
        nodes.push(q);
        segs.push((nodes[0], q));
    }
    // bundle: 6 parallel links 9 px apart
    for k in 0..6 {
        let (p, q) = ((150.0, 600.0 + 9.0 * k as f64), (650.0, 640.0 + 9.0 * k as f64));
        nodes.extend([p, q]);
        segs.push((p, q));
    }
    // crossing links
    for k in 0..4 {
        let (p, q) = ((250.0 + 80.0 * k as f64, 250.0), (330.0 + 60.0 * k as f64, 720.0));
        nodes.extend([p, q]);
        segs.push((p, q));
    }
    // a lone link far away
    let lone = segs.len();
    nodes.extend([(900.0, 100.0), (900.0, 500.0)]);
    segs.push(((900.0, 100.0), (900.0, 500.0)));
    let sizes: Vec<(f64, f64)> = (0..segs.len()).map(|e| (if e % 3 == 0 { 62.0 } else { 30.0 }, 26.0)).collect();
    let placed = place_labels(&segs, &sizes, &nodes, 20.0);
    assert_eq!(placed.len(), segs.len());
    let boxes: Vec<Option<(f64, f64, f64, f64)>> =
        placed.iter().zip(&sizes).map(|(c, &s)| c.map(|c| centred_box(c, s))).collect();
    for (e, b) in boxes.iter().enumerate() {
        let Some(b) = *b else { continue };
        for (f, o) in boxes.iter().enumerate().skip(e + 1) {
            if let Some(o) = *o {
                assert!(!boxes_overlap(b, o), "labels {e} and {f} overlap: {b:?} {o:?}");
            }
        }
        for &(x, y) in &nodes {
            assert!(!boxes_overlap(b, (x - 20.0, y - 20.0, x + 20.0, y + 20.0)), "label {e} covers sensor at {x},{y}");
        }
        // on its own link, or within a few pixels of it
        let (p, q) = segs[e];
        assert!(
            segment_crosses(p, q, (b.0 - 3.0, b.1 - 3.0, b.2 + 3.0, b.3 + 3.0)),
            "label {e} is off its link: {b:?}"
        );
    }
    assert_eq!(placed[lone], Some((900.0, 300.0)));
    let kept = placed.iter().filter(|c| c.is_some()).count();
    assert!(kept * 4 >= segs.len() * 3, "only {kept} of {} links labelled", segs.len());
}

#[test]
fn stability_vs_delay_curves() {
    let dir = out_dir("stability");
    let delays: Vec<f64> = (0..=30).map(f64::from).collect();
    let rho: Vec<f64> = delays.iter().map(|d| 0.95 + 0.0015 * d).collect();
    let thm: Vec<f64> = delays.iter().map(|d| 0.9 + 0.006 * d).collect();
    let files =
        stability_vs_delay(&dir, "stability", "Spectral radius against a uniform delay", &delays, &rho, &thm).unwrap();
    check_files(&files, &dir, "stability");
}

#[test]
fn output_dir_draws_every_figure() {
    let sim = out_dir("sim_output");
    Synthetic::new(5).write(&sim);
    let out = sim.join("figures");
    let files = plot_output_dir(&sim, &out, 1).unwrap();
    for name in ["mse", "compare_mse", "path_3d", "state_errors_sensor1", "network"] {
        check_files(&files, &out, name);
    }
    assert_eq!(files.len(), 10);
}

#[test]
fn output_dir_with_only_mse() {
    let sim = out_dir("only_mse");
    std::fs::write(sim.join("mse.csv"), "step,mse\n0,1.5\n1,0.5\n\n2,0.25\r\n").unwrap();
    let files = plot_output_dir(&sim, &sim, 0).unwrap();
    assert_eq!(files.len(), 2);
    check_files(&files, &sim, "mse");
}

#[test]
fn bad_inputs_are_errors_not_panics() {
    let sim = out_dir("bad_inputs");
    // Nothing there.
    match plot_output_dir(&sim, &sim, 0) {
        Err(PlotError::Io(crate::error::IoError { source, .. })) => {
            assert_eq!(source.kind(), std::io::ErrorKind::NotFound)
        }
        other => panic!("{other:?}"),
    }
    match plot_output_dir(&sim.join("missing"), &sim, 0) {
        Err(PlotError::Io(_)) => {}
        other => panic!("{other:?}"),
    }
    // A bad number on line 3.
    std::fs::write(sim.join("mse.csv"), "step,mse\n0,1\n1,abc\n").unwrap();
    match plot_output_dir(&sim, &sim, 0) {
        Err(PlotError::Parse { file, line, msg }) => {
            assert!(file.ends_with("mse.csv"));
            assert_eq!(line, 3);
            assert!(msg.contains("mse"), "{msg}");
        }
        other => panic!("{other:?}"),
    }
    // Wrong field count, missing column, bad JSON.
    std::fs::write(sim.join("mse.csv"), "step,mse\n0,1,2\n").unwrap();
    assert!(matches!(plot_output_dir(&sim, &sim, 0), Err(PlotError::Parse { line: 2, .. })));
    std::fs::write(sim.join("mse.csv"), "step,error\n0,1\n").unwrap();
    assert!(matches!(plot_output_dir(&sim, &sim, 0), Err(PlotError::Parse { line: 1, .. })));
    std::fs::remove_file(sim.join("mse.csv")).unwrap();
    std::fs::write(sim.join("scenario.json"), "{\n \"positions\": [[1, 2]]\n}").unwrap();
    assert!(matches!(plot_output_dir(&sim, &sim, 0), Err(PlotError::Parse { line: 2, .. })));
    // Asking for a sensor that is not there.
    let sim2 = out_dir("bad_sensor");
    Synthetic::new(6).write(&sim2);
    match plot_output_dir(&sim2, &sim2, 42) {
        Err(PlotError::Parse { msg, .. }) => assert!(msg.contains("42"), "{msg}"),
        other => panic!("{other:?}"),
    }
    // Degenerate data still draws.
    let dir = out_dir("degenerate");
    let nan = vec![Series::new("nan", vec![f64::NAN, 1.0], vec![1.0, f64::NAN])];
    line_chart(&dir, "empty", "Empty", "x", "y", &nan, true, None).unwrap();
    line_chart(&dir, "none", "None", "x", "y", &[], false, Some((1.0, "one"))).unwrap();
    let flat = vec![Series::new("flat", vec![3.0; 4], vec![-2.0, 0.0, 0.0, 5.0])];
    line_chart(&dir, "flat", "Flat", "x", "y", &flat, true, None).unwrap();
    state_errors(&dir, "no_errors", "None", &[], &[]).unwrap();
    path_3d(&dir, "no_path", "None", &[], &[[0, 9]], &[]).unwrap();
    network_graph(&dir, "no_net", "None", &[], &[], &[]).unwrap();
    network_graph(&dir, "bad_net", "Bad", &[[1.0; 3]; 3], &[[0, 7], [1, 2]], &[]).unwrap();
    stability_vs_delay(&dir, "no_stab", "None", &[0.0], &[f64::NAN], &[]).unwrap();
    assert!(line_chart(&dir, "a/b", "x", "x", "y", &[], false, None).is_err());
}

#[test]
fn tick_labels() {
    use super::style::{lin_axis, lin_label, log_axis, log_label};
    assert_eq!(log_label(1e-3), "10⁻³");
    assert_eq!(log_label(1.0), "10⁰");
    assert_eq!(log_label(0.2), "0.2");
    let a = log_axis(3e-4, 2.0);
    assert_eq!(a.ticks.first().copied(), Some(1e-4));
    assert_eq!(a.range.end, 10.0);
    let a = lin_axis(0.0, 200.0, 0.0, 8);
    assert_eq!(a.step, 50.0);
    assert_eq!(lin_label(0.30000000000000004, 0.1), "0.3");
    assert_eq!(lin_label(-1e-17, 0.5), "0.0");
    assert_eq!(lin_label(150.0, 50.0), "150");
    assert_eq!(lin_label(-0.5, 0.5), "−0.5");
}

/// A link is named as behind a sensor exactly when its line passes within the disc radius of
/// a sensor that is not one of its ends (distances worked by hand: 5 px and 12 px).
#[test]
fn links_behind_a_sensor_are_found_by_their_distance_to_its_disc() {
    use super::spatial::{links_behind_sensors, PixelSegment};
    // sensors 0 and 1 at the ends of a horizontal link; sensor 2 5 px above its middle,
    // sensor 3 12 px below it, sensor 4 past its end
    let discs = [(0.0, 0.0), (100.0, 0.0), (50.0, -5.0), (50.0, 12.0), (130.0, 0.0)];
    let edges = [(0, 1)];
    let segs: [PixelSegment; 1] = [(discs[0], discs[1])];
    assert_eq!(links_behind_sensors(&edges, &segs, &discs, 10.0), vec![(0, 1, 2)]);
    assert_eq!(links_behind_sensors(&edges, &segs, &discs, 13.0), vec![(0, 1, 2), (0, 1, 3)]);
    assert!(links_behind_sensors(&edges, &segs, &discs, 4.0).is_empty());
}
