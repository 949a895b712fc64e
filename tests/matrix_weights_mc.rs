//! The matrix-weight predicted MSE ([`MsePredictor::predict_matrix`]) against
//! a Monte Carlo run of the estimator it describes, written out here independently of the
//! predictor: eq. (12)-(13) with a `6 x 6` weight per link (rows summing to `I`),
//!
//! ```text
//! prior_i(k) = sum_j W_ij F^(tau_ij+1) xhat_j(k-1-tau_ij)       (self: tau = 0)
//! xhat_i(k)  = prior_i(k) + K_i H_i^T (y_i(k) - H_i prior_i(k)),  y_i = H_i x_k + sigma_r nu_i
//! ```
//!
//! on the truth `x_{k+1} = F x_k + G q_k`, `q ~ N(0, sigma_q^2 I)`.
#![allow(non_snake_case)]

use delaytrack::math::gain::tuned;
use delaytrack::math::model::MotionModel;
use delaytrack::math::prediction::MsePredictor;
use delaytrack::run::scenario::{Overrides, Scenario};
use nalgebra::{DVector, Matrix6, Vector3, Vector6};

#[path = "common/matrix_weights.rs"]
mod common;

/// xorshift64* with Box-Muller normals (a fixed, dependency-free stream).
struct Rng(u64, Option<f64>);

impl Rng {
    fn uniform(&mut self) -> f64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        ((self.0.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 11) as f64 + 0.5) / (1u64 << 53) as f64
    }
    fn normal(&mut self) -> f64 {
        if let Some(z) = self.1.take() {
            return z;
        }
        let (u, v) = (self.uniform(), self.uniform());
        let r = (-2.0 * u.ln()).sqrt();
        self.1 = Some(r * (std::f64::consts::TAU * v).sin());
        r * (std::f64::consts::TAU * v).cos()
    }
}

/// With non-scalar weights (velocity-to-position and cross-axis entries on every link, rows
/// still summing to `I`), the Monte Carlo MSE over 400 000 steps lies within 3.5 batch-mean
/// standard errors of the prediction (and within 5% of it).
#[test]
fn matrix_weight_prediction_matches_monte_carlo() {
    let sc = Scenario::load(None, &Overrides { delays: Some("uniform:3:9".parse().unwrap()), ..Default::default() })
        .unwrap();
    let n = sc.n();
    let K = tuned::family(&sc.system.Dbar, 0.3, 0.2);
    let p = MsePredictor::new(&sc.system).unwrap();
    let W = common::perturbed(&p, 1.0);
    let pred = p.predict_matrix(&K, &W).unwrap().mse;
    let links: Vec<Vec<(usize, usize)>> = (0..n).map(|i| p.links_of(i)).collect();
    let model = sc.system.model;
    let (F, G) = (model.F(), model.G());
    let taumax = sc.system.delays.max_delay();
    let L = taumax + 2;
    let pows: Vec<Matrix6<f64>> =
        std::iter::successors(Some(Matrix6::identity()), |P| Some(F * P)).take(taumax + 2).collect();
    let mut rng = Rng(0x9E37_79B9_7F4A_7C15, None);
    let mut x = Vector6::zeros();
    let mut hist = vec![vec![Vector6::<f64>::zeros(); n]; L];
    let (burn, batches, per) = (5_000usize, 40usize, 10_000usize);
    let mut means = Vec::with_capacity(batches);
    let mut acc = 0.0;
    for k in 1..=burn + batches * per {
        let q = Vector3::new(rng.normal(), rng.normal(), rng.normal()) * sc.system.model.sigma_q;
        x = F * x + G * q;
        let mut now = vec![Vector6::zeros(); n];
        for (i, out) in now.iter_mut().enumerate() {
            let mut prior = Vector6::zeros();
            for ((j, tau), Wl) in links[i].iter().zip(&W[i]) {
                let past = if k > tau + 1 { hist[(k - 1 - tau) % L][*j] } else { Vector6::zeros() };
                prior += Wl * pows[tau + 1] * past;
            }
            let H = &sc.system.H[i];
            let nu = DVector::from_fn(H.nrows(), |_, _| rng.normal() * sc.system.sigma_r);
            let y = H * DVector::from_column_slice(x.as_slice()) + nu;
            let innov = y - H * DVector::from_column_slice(prior.as_slice());
            let corr = H.transpose() * innov;
            *out = prior + K[i] * Vector6::from_column_slice(corr.as_slice());
        }
        if k > burn {
            acc += now.iter().map(|e| (x - e).norm_squared()).sum::<f64>() / (6.0 * n as f64);
            if (k - burn) % per == 0 {
                means.push(acc / per as f64);
                acc = 0.0;
            }
        }
        hist[k % L] = now;
    }
    let m = means.iter().sum::<f64>() / batches as f64;
    let se = (means.iter().map(|v| (v - m).powi(2)).sum::<f64>() / (batches as f64 - 1.0) / batches as f64).sqrt();
    println!("matrix weights: Monte Carlo {m:.6e} +- {se:.1e}, predicted {pred:.6e}");
    assert!((m - pred).abs() <= 3.5 * se, "Monte Carlo {m} +- {se} vs predicted {pred}");
    assert!((m / pred - 1.0).abs() < 0.05);
}
