//! The `local` gain: each sensor designs its own `K_i` from its own geometry `H_i^T H_i` and the
//! delays of its incoming links, with no global computation (O(N) in all), for networks where the
//! tuned and optimal designs (each evaluation a global closed loop) do not scale.
//!
//! Sensor `i` uses the tuned family's shape `K_i = [[a_i I3, 0], [b_i I3, 0]] / lambda_max(M_i)`
//! (`M_i` the position block of `H_i^T H_i`, docs/design.md §4) and chooses `(a_i, b_i)` on its
//! *consensus proxy*: the closed loop of eq. (12)-(13) as sensor `i` sees it when every neighbour
//! carries its own error, `e_j = e_i`,
//!
//! ```text
//! e(k) = (I - K_i H_i^T H_i) sum_r c_r F^(r+1) e(k-1-r),   c_r = sum_{j in N_i u {i}, tau_ij = r} w_ij
//! ```
//!
//! (`tau_ii = 0`, `sum_r c_r = 1`). In the eigenbasis of `M_i` (eigenvalues `mu_1..3`) this splits
//! into three 2-state delay systems, one per direction, with position gain `g a_i` and velocity gain
//! `g b_i`, `g = mu / lambda_max(M_i)`, each a companion matrix of order `2 (max_r + 1) <= 2 (taubar+1)`.
//! `(a_i, b_i)` minimises the largest spectral radius over the directions the sensor sees
//! (`g > G_MIN`), by a log-grid scan and a compass search, as the tuned design does globally.
//! Directions a sensor cannot see are left to its neighbours through the consensus. The proxy is
//! not a certificate: the design is certified afterwards by the spectral radius of the whole
//! delayed closed loop ([`crate::math::analysis::ClosedLoop::rho_augmented`], sparse for large N).

use faer::Mat;
use nalgebra::{Complex, DMatrix, Matrix2, Matrix6, SymmetricEigen};

use crate::math::analysis::ClosedLoop;
use crate::math::gain::{GainError, GainsFile, ResolvedGains};
use crate::math::network::{Delays, Graph};
use crate::math::system::System;

/// Directions with a relative geometry gain below this are not designed for.
pub const G_MIN: f64 = 1e-3;

/// One sensor's local design.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LocalSensor {
    pub a: f64,
    pub b: f64,
    /// Largest proxy spectral radius over the sensor's directions.
    pub proxy_rho: f64,
}

/// The local gains of every sensor.
#[derive(Debug, Clone)]
pub struct LocalDesign {
    pub K: Vec<Matrix6<f64>>,
    pub sensors: Vec<LocalSensor>,
}

/// Spectral radius of the 2-state delay system `x(k) = (I - [ga; gb][1 0]) sum_r c_r F2^(r+1) x(k-1-r)`
/// (`F2 = [[1, T], [0, 1]]`) through its companion matrix.
pub fn proxy_radius(c: &[f64], T: f64, ga: f64, gb: f64) -> f64 {
    let L = c.len();
    let n = 2 * L;
    let IK = Matrix2::new(1.0 - ga, 0.0, -gb, 1.0);
    let mut A = Mat::<f64>::zeros(n, n);
    for (r, &cr) in c.iter().enumerate() {
        if cr == 0.0 {
            continue;
        }
        let P = Matrix2::new(1.0, (r + 1) as f64 * T, 0.0, 1.0);
        let B = IK * P * cr;
        for a in 0..2 {
            for b in 0..2 {
                A[(a, 2 * r + b)] = B[(a, b)];
            }
        }
    }
    for s in 1..L {
        A[(2 * s, 2 * (s - 1))] = 1.0;
        A[(2 * s + 1, 2 * (s - 1) + 1)] = 1.0;
    }
    match A.eigenvalues() {
        Ok(ev) => ev.iter().map(|z| z.re.hypot(z.im)).fold(0.0, f64::max),
        Err(_) => f64::INFINITY,
    }
}

/// [`proxy_radius`] from the scalar characteristic polynomial: with `s0(u) = sum_r c_r u^(r+1)`
/// and `s1(u) = T sum_r (r+1) c_r u^(r+1)` (`u = 1/z`), `det(I - (I - k e1^T) sum_r c_r F2^(r+1) z^-(r+1))`
/// is `p(u) = (1 - s0)(1 - (1 - ga) s0) + gb s1`, so the non-zero eigenvalues are the roots of the
/// monic `q(z) = z^D p(1/z)`, found by the Aberth-Ehrlich iteration (`O(D^2)` per sweep instead of
/// the `O(D^3)` eigen-solve; the eigen-solve is the fallback when it does not settle).
pub fn proxy_radius_fast(c: &[f64], T: f64, ga: f64, gb: f64) -> f64 {
    proxy_radius_warm(c, T, ga, gb, &mut Vec::new())
}

/// [`proxy_radius_fast`] started from `roots` (the roots of a nearby evaluation, when of the same
/// degree), which it replaces by the new roots.
pub fn proxy_radius_warm(c: &[f64], T: f64, ga: f64, gb: f64, roots: &mut Vec<Complex<f64>>) -> f64 {
    let L = c.len();
    let mut p = vec![0.0; 2 * L + 1];
    p[0] = 1.0;
    for (r, &cr) in c.iter().enumerate() {
        p[r + 1] += -(2.0 - ga) * cr + gb * T * (r + 1) as f64 * cr;
        for (q, &cq) in c.iter().enumerate() {
            p[r + q + 2] += (1.0 - ga) * cr * cq;
        }
    }
    let scale = p.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    while p.len() > 1 && p[p.len() - 1].abs() <= 1e-14 * scale {
        p.pop();
    }
    let D = p.len() - 1;
    if D == 0 {
        return 0.0;
    }
    // q(z) = sum_k p[k] z^(D-k): Horner over p in order gives q and q'
    let eval = |z: Complex<f64>| {
        let (mut q, mut dq) = (Complex::new(p[0], 0.0), Complex::new(0.0, 0.0));
        for &pk in &p[1..] {
            dq = dq * z + q;
            q = q * z + pk;
        }
        (q, dq)
    };
    // Fujiwara's bound on the root moduli
    let bound = (1..=D).map(|k| (p[k].abs() / if k == D { 2.0 } else { 1.0 }).powf(1.0 / k as f64)).fold(0.0, f64::max);
    let R = (2.0 * bound).max(1e-3);
    let mut z: Vec<Complex<f64>> = if roots.len() == D && roots.iter().all(|v| v.re.is_finite() && v.im.is_finite()) {
        // nudge coincident starts apart (Aberth needs distinct points)
        roots.iter().enumerate().map(|(k, v)| v + Complex::from_polar(1e-9 * R, k as f64)).collect()
    } else {
        (0..D).map(|k| Complex::from_polar(R, std::f64::consts::TAU * k as f64 / D as f64 + 0.4)).collect()
    };
    for _ in 0..200 {
        let mut moved = 0.0f64;
        for k in 0..D {
            let (q, dq) = eval(z[k]);
            if q.norm() == 0.0 {
                continue;
            }
            let ratio = q / dq;
            let s: Complex<f64> = (0..D).filter(|&j| j != k).map(|j| (z[k] - z[j]).inv()).sum();
            let w = ratio / (Complex::new(1.0, 0.0) - ratio * s);
            if !w.re.is_finite() || !w.im.is_finite() {
                return proxy_radius(c, T, ga, gb);
            }
            z[k] -= w;
            moved = moved.max(w.norm() / z[k].norm().max(1e-300));
        }
        if moved < 1e-10 {
            let rho = z.iter().map(|v| v.norm()).fold(0.0, f64::max);
            *roots = z;
            return rho;
        }
    }
    roots.clear();
    proxy_radius(c, T, ga, gb)
}

/// Sensor `i`'s delay profile `c_r` (module docs), trailing zeros removed.
pub fn delay_profile(W: &DMatrix<f64>, g: &Graph, delays: &Delays, i: usize) -> Vec<f64> {
    let mut c = vec![0.0; delays.max_delay() + 1];
    c[0] = W[(i, i)];
    for &j in g.neighbors(i) {
        c[delays.tau(i, j)] += W[(i, j)];
    }
    while c.len() > 1 && c[c.len() - 1] == 0.0 {
        c.pop();
    }
    c
}

/// Designs one sensor from its geometry `Dbar_i = H_i^T H_i` and delay profile.
pub fn design_sensor(Dbar_i: &Matrix6<f64>, c: &[f64], T: f64) -> LocalSensor {
    let M = Dbar_i.fixed_view::<3, 3>(0, 0).into_owned();
    let mu = SymmetricEigen::new(M).eigenvalues;
    let lmax = mu.max().max(f64::MIN_POSITIVE);
    let mut gs: Vec<f64> = mu.iter().map(|m| m / lmax).filter(|&g| g > G_MIN).collect();
    // the proxy radius is largest at the extreme directions (it falls with g while the correction
    // is too weak and rises once the delayed correction over-shoots), so the middle one is skipped;
    // the certificate of the whole loop covers every direction
    gs.sort_by(|a, b| a.total_cmp(b));
    if gs.len() == 3 {
        gs.remove(1);
    }
    let mut warm: Vec<Vec<Complex<f64>>> = vec![Vec::new(); gs.len()];
    let mut cost = |la: f64, lb: f64| -> f64 {
        let (a, b) = (la.exp(), lb.exp());
        gs.iter().zip(warm.iter_mut()).map(|(g, w)| proxy_radius_warm(c, T, g * a, g * b, w)).fold(0.0, f64::max)
    };
    // log grid a in [0.01, 1.5], b in [0.002, 2] (b is a velocity gain: per step of T)
    let (a0, a1, b0, b1) = (0.01f64.ln(), 1.5f64.ln(), 0.002f64.ln(), 2.0f64.ln());
    let mut best = (f64::INFINITY, 0.0, 0.0);
    for s in 0..4 {
        for t in 0..4 {
            // serpentine order: each grid point next to the last (warm starts)
            let t = if s % 2 == 0 { t } else { 3 - t };
            let (la, lb) = (a0 + s as f64 * (a1 - a0) / 3.0, b0 + t as f64 * (b1 - b0) / 3.0);
            let r = cost(la, lb);
            if r < best.0 {
                best = (r, la, lb);
            }
        }
    }
    let mut step = 0.5 * (a1 - a0) / 3.0;
    while step > 0.04 {
        let (r0, la, lb) = best;
        for (da, db) in [(step, 0.0), (-step, 0.0), (0.0, step), (0.0, -step)] {
            let r = cost(la + da, lb + db);
            if r < best.0 {
                best = (r, la + da, lb + db);
            }
        }
        if best.0 >= r0 {
            step *= 0.5;
        }
    }
    LocalSensor { a: best.1.exp(), b: best.2.exp(), proxy_rho: best.0 }
}

/// `K_i(a_i, b_i)` of the module docs.
pub fn gain_of(Dbar_i: &Matrix6<f64>, a: f64, b: f64) -> Matrix6<f64> {
    crate::math::gain::tuned::family(std::slice::from_ref(Dbar_i), a, b)[0]
}

/// Every sensor's local design (each from its own data only).
pub fn design(W: &DMatrix<f64>, g: &Graph, delays: &Delays, Dbar: &[Matrix6<f64>], T: f64) -> LocalDesign {
    // each sensor alone: split the sensors over two threads (the target machine has 2 cores)
    let one = |i: usize| design_sensor(&Dbar[i], &delay_profile(W, g, delays, i), T);
    let n = g.n();
    let half = n / 2;
    let sensors: Vec<LocalSensor> = std::thread::scope(|s| {
        let h = s.spawn(|| (half..n).map(one).collect::<Vec<_>>());
        let mut v: Vec<LocalSensor> = (0..half).map(one).collect();
        v.extend(h.join().expect("local design thread"));
        v
    });
    let K = sensors.iter().zip(Dbar).map(|(s, D)| gain_of(D, s.a, s.b)).collect();
    LocalDesign { K, sensors }
}

/// A fingerprint of what a certificate certifies: `W`, `F`, `Dbar`, the delays and the gains.
pub fn certificate_key(sys: &System, K: &[Matrix6<f64>]) -> String {
    use std::hash::{Hash, Hasher};
    let mut h = std::collections::hash_map::DefaultHasher::new();
    for v in sys
        .W
        .iter()
        .chain(sys.F().iter())
        .chain(sys.Dbar.iter().flat_map(|d| d.iter()))
        .chain(K.iter().flat_map(|k| k.iter()))
    {
        v.to_bits().hash(&mut h);
    }
    sys.delays.matrix().hash(&mut h);
    format!("{:016x}", h.finish())
}

/// The augmented radius recorded by [`resolve`] when it certifies exactly this scenario and these
/// gains (so `simulate` does not solve it twice).
pub fn cached_rho(sys: &System, g: &ResolvedGains) -> Option<f64> {
    let info = &g.record.info;
    (g.record.method == "local" && info.get("certificate_key")?.as_str()? == certificate_key(sys, &g.K))
        .then(|| info.get("rho_augmented")?.as_f64())
        .flatten()
}

/// The scenario's local gains with their certificate: the spectral radius of the whole delayed
/// closed loop for the scenario's delays (dense, or Krylov-Schur on the sparse step operator for
/// large N). If the proxy design is not certified, every `(a_i, b_i)` is halved, up to three times
/// (`info.shrink` records the factor kept); a design still uncertified is returned with
/// `certified_stable = false` and a warning.
pub fn resolve(sys: &System) -> Result<ResolvedGains, GainError> {
    let t0 = std::time::Instant::now();
    let d = design(&sys.W, &sys.graph, &sys.delays, &sys.Dbar, sys.model.T);
    let design_seconds = t0.elapsed().as_secs_f64();
    let t1 = std::time::Instant::now();
    let certify = |K: &[Matrix6<f64>]| -> Result<(f64, bool, usize), GainError> {
        let cl = ClosedLoop::new(sys.W.clone(), sys.F(), sys.Dbar.clone(), K.to_vec())?;
        Ok((cl.rho_augmented(&sys.delays)?, cl.dense_for(&sys.delays), cl.minimal_order(&sys.delays)))
    };
    let mut shrink = 1.0;
    let mut K = d.K.clone();
    let (mut rho, dense, order) = certify(&K)?;
    let mut tries = 0;
    while rho >= 1.0 && tries < 3 {
        shrink *= 0.5;
        K = d.sensors.iter().zip(&sys.Dbar).map(|(s, D)| gain_of(D, shrink * s.a, shrink * s.b)).collect();
        rho = certify(&K)?.0;
        tries += 1;
    }
    if rho >= 1.0 {
        tracing::warn!("local gains are not certified stable: augmented spectral radius {rho} >= 1");
    }
    let certificate_seconds = t1.elapsed().as_secs_f64();
    let mut info = serde_json::Map::new();
    let fold = |f: fn(&LocalSensor) -> f64, init: f64, op: fn(f64, f64) -> f64| d.sensors.iter().map(f).fold(init, op);
    info.insert("rho_augmented".into(), rho.into());
    info.insert("certified_stable".into(), (rho < 1.0).into());
    info.insert(
        "certificate".into(),
        if dense {
            format!("dense eigen-solve of the minimal realisation (order {order})")
        } else {
            format!("Krylov-Schur on the block-sparse step operator (order {order})")
        }
        .into(),
    );
    info.insert("shrink".into(), shrink.into());
    info.insert("certificate_key".into(), certificate_key(sys, &K).into());
    info.insert("proxy_rho_max".into(), fold(|s| s.proxy_rho, 0.0, f64::max).into());
    info.insert("a_range".into(), vec![fold(|s| s.a, f64::INFINITY, f64::min), fold(|s| s.a, 0.0, f64::max)].into());
    info.insert("b_range".into(), vec![fold(|s| s.b, f64::INFINITY, f64::min), fold(|s| s.b, 0.0, f64::max)].into());
    info.insert("design_seconds".into(), design_seconds.into());
    info.insert("certificate_seconds".into(), certificate_seconds.into());
    Ok(ResolvedGains::scalar(GainsFile::new("local", info, &sys.positions, &K), K))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::math::linalg::spectral_radius;
    use crate::run::scenario::{Overrides, Scenario};

    /// The proxy radius of a sensor (by the companion eigen-solve and by the Aberth roots of its
    /// scalar characteristic polynomial) whose neighbours all share its error equals the dense spectral
    /// radius of the 6-state delay system it stands for, `(I - K D) sum_r c_r F^(r+1) e(k-1-r)`:
    /// a network of one sensor with a self-loop profile, checked on the paper's sensor 0 and
    /// several delay profiles.
    #[test]
    fn proxy_radius_equals_the_six_state_delay_system() {
        let sc = Scenario::load(None, &Overrides::default()).unwrap();
        let F = sc.system.F();
        for c in [vec![1.0], vec![0.5, 0.0, 0.25, 0.25], vec![0.3, 0.2, 0.0, 0.0, 0.0, 0.5]] {
            for (a, b) in [(0.3, 0.2), (0.8, 1.0), (1.4, 0.01)] {
                let K = gain_of(&sc.system.Dbar[0], a, b);
                let IKD = Matrix6::identity() - K * sc.system.Dbar[0];
                let L = c.len();
                let mut A = DMatrix::zeros(6 * L, 6 * L);
                for (r, cr) in c.iter().enumerate() {
                    let B = IKD * crate::math::model::mat_pow(&F, r + 1) * *cr;
                    A.view_mut((0, 6 * r), (6, 6)).copy_from(&B);
                }
                for s in 1..L {
                    A.view_mut((6 * s, 6 * (s - 1)), (6, 6)).fill_with_identity();
                }
                let want = spectral_radius(&A).unwrap();
                for m in SymmetricEigen::new(sc.system.Dbar[0].fixed_view::<3, 3>(0, 0).into_owned()).eigenvalues.iter()
                {
                    let g = m / SymmetricEigen::new(sc.system.Dbar[0].fixed_view::<3, 3>(0, 0).into_owned())
                        .eigenvalues
                        .max();
                    let (slow, fast) = (
                        proxy_radius(&c, sc.system.model.T, g * a, g * b),
                        proxy_radius_fast(&c, sc.system.model.T, g * a, g * b),
                    );
                    assert!((slow - fast).abs() < 1e-7, "{c:?} g {g}: companion {slow} vs Aberth {fast}");
                }
                let M = sc.system.Dbar[0].fixed_view::<3, 3>(0, 0).into_owned();
                let mu = SymmetricEigen::new(M).eigenvalues;
                let got = mu
                    .iter()
                    .map(|m| proxy_radius(&c, sc.system.model.T, m / mu.max() * a, m / mu.max() * b))
                    .fold(0.0, f64::max);
                // 1e-7: a direction the sensor cannot see keeps F's defective eigenvalue 1, which
                // an eigen-solve resolves only to about sqrt(machine epsilon)
                assert!((got - want).abs() < 1e-7, "{c:?} ({a}, {b}): {got} vs {want}");
            }
        }
    }

    /// The local design stabilises the paper's 6-sensor network with its default heterogeneous
    /// delays (taubar 20), certified by the dense augmented radius, and every sensor's proxy is
    /// stable on the directions it sees.
    #[test]
    fn local_gain_is_stable_on_the_paper_network() {
        let sc = Scenario::load(None, &Overrides::default()).unwrap();
        let d = design(&sc.system.W, &sc.system.graph, &sc.system.delays, &sc.system.Dbar, sc.system.model.T);
        let cl = ClosedLoop::new(sc.system.W.clone(), sc.system.F(), sc.system.Dbar.clone(), d.K.clone()).unwrap();
        let rho = cl.rho_augmented_dense(&sc.system.delays).unwrap();
        assert!(rho < 1.0, "rho {rho}");
        assert!(d.sensors.iter().all(|s| s.proxy_rho < 1.0), "{:?}", d.sensors);
    }
}
