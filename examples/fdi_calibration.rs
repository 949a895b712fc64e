#![allow(non_snake_case)]
//! FDI calibration, sensor by sensor, on the fault-free loop without isolation: each sensor's
//! innovations are tested by a [`Detector`] that never acts on the filter (so no sensor's
//! alarm changes any prior). Prints, per sensor, the sample innovation covariances against the
//! predicted ones (in the metric of the prediction), the whitened and raw windowed statistics'
//! exceedance and upcrossing rates against the budget, and the detector's onsets.
//!
//! `cargo run --release --example fdi_calibration -- TRIALS STEPS [p_fa]` (paper.toml; the seed
//! 99 of the issue, or `SEED=n`). The figures of docs/fdi.md (Calibration) come from it.

use delaytrack::math::fdi::{Detector, FdiSetup};
use delaytrack::math::filter::DelayCompensation;
use delaytrack::math::prediction::MsePredictor;
use delaytrack::run::scenario::{Overrides, Scenario};
use delaytrack::run::simulation::{make_filters_with, TrialInputs};
use nalgebra::{DMatrix, SymmetricEigen};
use rayon::prelude::*;

const LAGS: usize = 5;
const FROM: usize = 1000;

#[derive(Clone, Default)]
struct Acc {
    /// sum of iota(k) iota(k-d)^T, d = 0..LAGS, and of e(k) e(k-d)^T
    raw: Vec<DMatrix<f64>>,
    white: Vec<DMatrix<f64>>,
    n: u64,
    /// whitened window: sum, sum of squares, exceedances, upcrossings; the same for the raw
    /// (level) window against its own threshold; the detector's onsets
    w_sum: f64,
    w_sq: f64,
    w_over: u64,
    w_up: u64,
    l_over: u64,
    l_up: u64,
    onsets: u64,
    tested: u64,
}

fn add(a: &mut Acc, b: &Acc) {
    for (x, y) in a.raw.iter_mut().zip(&b.raw) {
        *x += y;
    }
    for (x, y) in a.white.iter_mut().zip(&b.white) {
        *x += y;
    }
    a.n += b.n;
    a.w_sum += b.w_sum;
    a.w_sq += b.w_sq;
    a.w_over += b.w_over;
    a.w_up += b.w_up;
    a.l_over += b.l_over;
    a.l_up += b.l_up;
    a.onsets += b.onsets;
    a.tested += b.tested;
}

/// The eigenvalues of `P^-1/2 X P^-1/2` (1 where the sample `X` matches the prediction `P`).
fn rel_eigs(X: &DMatrix<f64>, P: &DMatrix<f64>) -> Vec<f64> {
    let L = P.clone().cholesky().unwrap().l();
    let Li = L.try_inverse().unwrap();
    let M = &Li * X * Li.transpose();
    let M = (&M + M.transpose()) * 0.5;
    let mut e: Vec<f64> = SymmetricEigen::new(M).eigenvalues.iter().cloned().collect();
    e.sort_by(f64::total_cmp);
    e
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let trials: u64 = args.get(1).map_or(20, |s| s.parse().unwrap());
    let steps: u64 = args.get(2).map_or(5000, |s| s.parse().unwrap());
    let ov = Overrides {
        steps: Some(steps),
        seed: Some(std::env::var("SEED").map_or(99, |v| v.parse().unwrap())),
        fdi: Some(true),
        ..Default::default()
    };
    let mut sc = Scenario::load(None, &ov).unwrap();
    if let Some(p) = args.get(3) {
        sc.fdi.p_fa = p.parse().unwrap();
    }
    let K = sc.read_gains_file().unwrap().K;
    let setup = FdiSetup::new(&sc.system, &sc.fdi, &K).unwrap();
    let raw_pred = MsePredictor::new(&sc.system).unwrap().innovation_covariances(&K, LAGS + sc.fdi.whiten).unwrap();
    let n = sc.n();
    let L = sc.fdi.window;
    let accs: Vec<Vec<Acc>> = (0..trials)
        .into_par_iter()
        .map(|trial| {
            let inputs = TrialInputs::generate(&sc, trial);
            let mut f = make_filters_with(&sc, &K, DelayCompensation::Exact, None);
            let mut det: Vec<Detector> = setup.tests.iter().map(|t| Detector::new(t.clone())).collect();
            let neighbors: Vec<Vec<usize>> = f.iter().map(|x| x.neighbors().collect()).collect();
            let mut acc: Vec<Acc> = (0..n)
                .map(|i| {
                    let m = sc.system.H[i].nrows();
                    Acc {
                        raw: vec![DMatrix::zeros(m, m); LAGS + 1],
                        white: vec![DMatrix::zeros(m, m); LAGS + 1],
                        ..Default::default()
                    }
                })
                .collect();
            let mut hist: Vec<Vec<DMatrix<f64>>> = vec![Vec::new(); n];
            let mut ehist: Vec<Vec<DMatrix<f64>>> = vec![Vec::new(); n];
            let mut wn: Vec<Vec<f64>> = vec![Vec::new(); n];
            let mut ln: Vec<Vec<f64>> = vec![Vec::new(); n];
            let mut prev_flag = vec![false; n];
            for (k0, yk) in inputs.y.iter().enumerate() {
                let k = k0 as u64 + 1;
                let xk: Vec<_> = f.iter_mut().zip(yk).map(|(s, y)| s.step(y).unwrap()).collect();
                for (j, nb) in neighbors.iter().enumerate() {
                    for &i in nb {
                        f[i].deliver(j, k0 as i64 + 1, xk[j]).unwrap();
                    }
                }
                for i in 0..n {
                    let iota = f[i].innovation().clone();
                    let t = &setup.tests[i];
                    let st = det[i].update(k, &iota, false);
                    if k > sc.fdi.warmup {
                        acc[i].tested += 1;
                        acc[i].onsets += (st.flagged && !prev_flag[i]) as u64;
                    }
                    prev_flag[i] = st.flagged;
                    hist[i].push(iota.clone());
                    let p = t.predictor.len();
                    let h = &hist[i];
                    let kk = h.len() - 1;
                    if kk < p {
                        ehist[i].push(iota.clone());
                        continue;
                    }
                    let mut e = iota.clone();
                    for (l, A) in t.predictor.iter().enumerate() {
                        e -= A * &h[kk - 1 - l];
                    }
                    ehist[i].push(e.clone());
                    wn[i].push((e.transpose() * &t.S_inv * &e)[0]);
                    let lt = t.level.as_ref().unwrap();
                    ln[i].push((iota.transpose() * &lt.S_inv * &iota)[0]);
                    if kk < FROM {
                        continue;
                    }
                    let a = &mut acc[i];
                    a.n += 1;
                    for d in 0..=LAGS {
                        a.raw[d] += &h[kk] * h[kk - d].transpose();
                        a.white[d] += &ehist[i][kk] * ehist[i][kk - d].transpose();
                    }
                    let w = &wn[i];
                    let z = w.len();
                    let tk: f64 = w[z - L..].iter().sum();
                    let tp: f64 = w[z - L - 1..z - 1].iter().sum();
                    a.w_sum += tk;
                    a.w_sq += tk * tk;
                    a.w_over += (tk > t.threshold) as u64;
                    a.w_up += (tk > t.threshold && tp <= t.threshold) as u64;
                    let lw = &ln[i];
                    let lk: f64 = lw[z - L..].iter().sum();
                    let lp: f64 = lw[z - L - 1..z - 1].iter().sum();
                    a.l_over += (lk > lt.threshold) as u64;
                    a.l_up += (lk > lt.threshold && lp <= lt.threshold) as u64;
                }
            }
            acc
        })
        .collect();
    let mut tot = accs[0].clone();
    for a in &accs[1..] {
        for (x, y) in tot.iter_mut().zip(a) {
            add(x, y);
        }
    }
    let p = sc.fdi.p_fa;
    println!("trials {trials}, steps {steps}, p_fa {p}, window {L}, whiten {}", sc.fdi.whiten);
    for (i, a) in tot.iter().enumerate() {
        let t = &setup.tests[i];
        let nf = a.n as f64;
        let S = &a.raw[0] / nf;
        let Ce0 = t.S_inv.clone().try_inverse().unwrap();
        let Se = &a.white[0] / nf;
        let m = S.nrows() as f64;
        let Sinv = raw_pred[i][0].clone().try_inverse().unwrap();
        let lag = |X: &DMatrix<f64>| (&Sinv * X).trace() / m;
        let raw_l: Vec<String> =
            (1..=LAGS).map(|d| format!("{:.3}/{:.3}", lag(&(&a.raw[d] / nf)), lag(&raw_pred[i][d]))).collect();
        let wl: Vec<String> =
            (1..=LAGS).map(|d| format!("{:+.4}", (&t.S_inv * (&a.white[d] / nf)).trace() / m)).collect();
        let mean = a.w_sum / nf;
        let var = a.w_sq / nf - mean * mean;
        println!(
            "sensor {i}: S eig(sample/pred) {:.4?}; C(d) tr(S^-1 C)/m sample/pred {raw_l:?}",
            rel_eigs(&S, &raw_pred[i][0])
        );
        println!(
            "   e: C_e(0) eig {:.4?}, lags tr(Se^-1 Ce(d))/m {wl:?}; window mean {mean:.3} var {var:.3}",
            rel_eigs(&Se, &Ce0)
        );
        println!(
            "   whitened over {:.2}x, up {:.2}x; level over {:.2}x, up {:.2}x; detector onsets {} ({:.2}x of {:.1})",
            a.w_over as f64 / nf / p,
            a.w_up as f64 / nf / p,
            a.l_over as f64 / nf / p,
            a.l_up as f64 / nf / p,
            a.onsets,
            a.onsets as f64 / a.tested as f64 / p,
            a.tested as f64 * p
        );
    }
}
