//! Linear TDOA measurements (paper eq. 5-7) and their noise models (docs/design.md §1).
//!
//! For each neighbour `j` of sensor `i`,
//! `h_ij = 1/2(||p - p_i||^2 - ||p - p_j||^2) = (p_j - p_i)^T p + 1/2(||p_i||^2 - ||p_j||^2)`.
//! The known bias is removed, so the measurement row is `H_ij = (p_j - p_i, 0, 0, 0)`: `H_i` is
//! time-invariant and independent of the target.

use nalgebra::{DMatrix, Matrix6, Vector6};
use rand::Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

use crate::math::network::Graph;

/// How measurement noise enters.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum NoiseModel {
    /// The paper's: `y_i = H_i x + nu_i`, `nu_i ~ N(0, sigma_r^2 I)`.
    Tdoa,
    /// Physical: each sensor's range `r_i = ||p - p_i|| + n_i`, `n_i ~ N(0, sigma_r^2)`, and
    /// `y_ij = 1/2(r_i^2 - r_j^2) - bias`; the noise is correlated and state dependent.
    Range,
}

impl NoiseModel {
    /// The name used in scenario files.
    pub fn as_str(&self) -> &'static str {
        match self {
            NoiseModel::Tdoa => "tdoa",
            NoiseModel::Range => "range",
        }
    }
}

fn sq(v: &[f64; 3]) -> f64 {
    v[0] * v[0] + v[1] * v[1] + v[2] * v[2]
}

fn sub(a: &[f64; 3], b: &[f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

/// Eq. (5): `h_ij = 1/2(||p - p_i||^2 - ||p - p_j||^2)`, the squared-range difference.
pub fn tdoa_squared(p: &[f64; 3], p_i: &[f64; 3], p_j: &[f64; 3]) -> f64 {
    0.5 * (sq(&sub(p, p_i)) - sq(&sub(p, p_j)))
}

/// The known bias of eq. (6): `1/2(||p_i||^2 - ||p_j||^2)`, so that
/// `h_ij = (p_j - p_i)^T p + bias`.
pub fn tdoa_bias(p_i: &[f64; 3], p_j: &[f64; 3]) -> f64 {
    0.5 * (sq(p_i) - sq(p_j))
}

/// Eq. (7): the measurement row `H_ij = (p_j - p_i, 0, 0, 0)`.
pub fn H_row(p_i: &[f64; 3], p_j: &[f64; 3]) -> [f64; 6] {
    let d = sub(p_j, p_i);
    [d[0], d[1], d[2], 0.0, 0.0, 0.0]
}

/// `H_i` (|N_i| x 6): one row of eq. (7) per neighbour, in the order of `g.neighbors(i)`.
pub fn H_matrix(positions: &[[f64; 3]], g: &Graph, i: usize) -> DMatrix<f64> {
    let nb = g.neighbors(i);
    DMatrix::from_fn(nb.len(), 6, |r, c| H_row(&positions[i], &positions[nb[r]])[c])
}

/// `H_i^T H_i`, the block of `Dbar_H = blockdiag(H_i^T H_i)` (section III).
pub fn Dbar_block(H: &DMatrix<f64>) -> Matrix6<f64> {
    let M = H.transpose() * H;
    Matrix6::from_fn(|r, c| M[(r, c)])
}

/// The measurement side of a scenario: sensor positions, graph, noise.
#[derive(Debug, Clone)]
pub struct TdoaMeasurement {
    positions: Vec<[f64; 3]>,
    graph: Graph,
    sigma_r: f64,
    noise: NoiseModel,
    bias: Vec<Vec<f64>>,
}

impl TdoaMeasurement {
    pub fn new(positions: Vec<[f64; 3]>, graph: Graph, sigma_r: f64, noise: NoiseModel) -> Self {
        let bias = (0..graph.n())
            .map(|i| graph.neighbors(i).iter().map(|&j| tdoa_bias(&positions[i], &positions[j])).collect())
            .collect();
        TdoaMeasurement { positions, graph, sigma_r, noise, bias }
    }

    /// Draws every sensor's bias-free measurement vector `y_i` (neighbour order) for the target
    /// state `x`. Draw order (for reproducibility): `tdoa` draws `nu_ij` for `i` ascending, then
    /// `j` in neighbour order; `range` draws `n_i` for `i` ascending.
    pub fn measure<R: Rng + ?Sized>(&self, x: &Vector6<f64>, rng: &mut R) -> Vec<Vec<f64>> {
        let p = [x[0], x[1], x[2]];
        let n = self.graph.n();
        match self.noise {
            NoiseModel::Tdoa => (0..n)
                .map(|i| {
                    self.graph
                        .neighbors(i)
                        .iter()
                        .enumerate()
                        .map(|(r, &j)| {
                            let nu: f64 = StandardNormal.sample(rng);
                            tdoa_squared(&p, &self.positions[i], &self.positions[j]) - self.bias[i][r]
                                + self.sigma_r * nu
                        })
                        .collect()
                })
                .collect(),
            NoiseModel::Range => {
                let ranges: Vec<f64> = (0..n)
                    .map(|i| {
                        let e: f64 = StandardNormal.sample(rng);
                        crate::math::network::distance(&p, &self.positions[i]) + self.sigma_r * e
                    })
                    .collect();
                (0..n)
                    .map(|i| {
                        self.graph
                            .neighbors(i)
                            .iter()
                            .enumerate()
                            .map(|(r, &j)| 0.5 * (ranges[i] * ranges[i] - ranges[j] * ranges[j]) - self.bias[i][r])
                            .collect()
                    })
                    .collect()
            }
        }
    }

    pub fn positions(&self) -> &[[f64; 3]] {
        &self.positions
    }

    pub fn graph(&self) -> &Graph {
        &self.graph
    }

    pub fn sigma_r(&self) -> f64 {
        self.sigma_r
    }

    pub fn noise_model(&self) -> NoiseModel {
        self.noise
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use rand_distr::Uniform;

    /// Eq. (5) equals eq. (6) (linear part plus the known bias) for random points.
    #[test]
    fn eq5_equals_eq6_plus_bias() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let u = Uniform::new(-50.0, 50.0).unwrap();
        for _ in 0..1000 {
            let mut pt = || [u.sample(&mut rng), u.sample(&mut rng), u.sample(&mut rng)];
            let (p, pi, pj) = (pt(), pt(), pt());
            let h = H_row(&pi, &pj);
            let lin = h[0] * p[0] + h[1] * p[1] + h[2] * p[2];
            let lhs = tdoa_squared(&p, &pi, &pj);
            let rhs = lin + tdoa_bias(&pi, &pj);
            assert!((lhs - rhs).abs() <= 1e-9 * (1.0 + lhs.abs()), "{lhs} vs {rhs}");
        }
    }

    /// With zero noise, both noise models give exactly H_i x (up to rounding).
    #[test]
    fn noise_free_measurement_is_linear() {
        let pos = vec![[0.0, 0.0, 0.0], [4.0, 1.0, 0.5], [1.0, 5.0, 2.0], [2.0, 2.0, 6.0]];
        let g = Graph::cycle(4).unwrap();
        let x = Vector6::new(3.0, -1.0, 2.0, 0.1, 0.2, 0.3);
        for nm in [NoiseModel::Tdoa, NoiseModel::Range] {
            let m = TdoaMeasurement::new(pos.clone(), g.clone(), 0.0, nm);
            let y = m.measure(&x, &mut ChaCha8Rng::seed_from_u64(1));
            for i in 0..4 {
                let Hx = H_matrix(&pos, &g, i) * x;
                for r in 0..y[i].len() {
                    assert!((y[i][r] - Hx[r]).abs() < 1e-10);
                }
            }
        }
    }

    /// The tdoa noise has the stated variance (sample variance within 5% over 40000 draws).
    #[test]
    fn tdoa_noise_variance() {
        let pos = vec![[0.0, 0.0, 0.0], [4.0, 1.0, 0.5], [1.0, 5.0, 2.0]];
        let g = Graph::complete(3).unwrap();
        let m = TdoaMeasurement::new(pos.clone(), g.clone(), 0.5, NoiseModel::Tdoa);
        let x = Vector6::new(1.0, 1.0, 1.0, 0.0, 0.0, 0.0);
        let Hx = H_matrix(&pos, &g, 0) * x;
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let mut s2 = 0.0;
        let n = 20000;
        for _ in 0..n {
            let y = m.measure(&x, &mut rng);
            s2 += (y[0][0] - Hx[0]).powi(2) + (y[0][1] - Hx[1]).powi(2);
        }
        let var = s2 / (2 * n) as f64;
        assert!((var / 0.25 - 1.0).abs() < 0.05, "variance {var}");
    }
}
