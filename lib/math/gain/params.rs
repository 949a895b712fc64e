//! The gain part of the optimisers' parameter vectors ([`super::optimal`], [`super::weights`],
//! [`super::matrix_weights`]): per sensor `i`, the first [`GAIN_COLS`] columns of `K_i`, row by
//! row, times `lambda_max(H_i^T H_i)` ([`geometry_scale`]) so that they are O(1). `H_i^T H_i`
//! has zero velocity rows and columns, so the last 3 columns of `K_i` never act and are not
//! parameters. Entry `(r, c)` of `K_i` is parameter `PER_SENSOR i + GAIN_COLS r + c`; whatever an
//! optimiser packs after the gains (consensus weights) starts at [`GainParams::len`].

use nalgebra::Matrix6;

use crate::math::prediction::geometry_scale;

/// Rows of `K_i` that are parameters (all of them).
pub const GAIN_ROWS: usize = 6;
/// Columns of `K_i` that are parameters (the position columns).
pub const GAIN_COLS: usize = 3;
/// Parameters per sensor.
pub const PER_SENSOR: usize = GAIN_ROWS * GAIN_COLS;

/// The packing of `K = blockdiag(K_i)` for the sensors of one system.
#[derive(Debug, Clone)]
pub(crate) struct GainParams {
    /// `lambda_max(H_i^T H_i)` per sensor.
    scale: Vec<f64>,
}

impl GainParams {
    /// The packing for the sensors whose `H_i^T H_i` are `Dbar`.
    pub(crate) fn new(Dbar: &[Matrix6<f64>]) -> Self {
        GainParams { scale: Dbar.iter().map(geometry_scale).collect() }
    }

    /// Number of sensors.
    pub(crate) fn n(&self) -> usize {
        self.scale.len()
    }

    /// Number of gain parameters, `PER_SENSOR N`.
    pub(crate) fn len(&self) -> usize {
        PER_SENSOR * self.n()
    }

    /// The gains of the parameters `th[..len()]`.
    pub(crate) fn unpack(&self, th: &[f64]) -> Vec<Matrix6<f64>> {
        self.scale
            .iter()
            .enumerate()
            .map(|(i, &s)| {
                let mut K = Matrix6::zeros();
                for r in 0..GAIN_ROWS {
                    for c in 0..GAIN_COLS {
                        K[(r, c)] = th[PER_SENSOR * i + GAIN_COLS * r + c] / s;
                    }
                }
                K
            })
            .collect()
    }

    /// Writes the parameters of the gains `K` into `th[..len()]`.
    pub(crate) fn pack_into(&self, K: &[Matrix6<f64>], th: &mut [f64]) {
        self.each(|i, r, c, at| th[at] = K[i][(r, c)] * self.scale[i]);
    }

    /// Writes the gradient with respect to the parameters into `g[..len()]`, from the gradient
    /// `gK` with respect to the gains (the chain rule through the scale).
    pub(crate) fn gradient_into(&self, gK: &[Matrix6<f64>], g: &mut [f64]) {
        self.each(|i, r, c, at| g[at] = gK[i][(r, c)] / self.scale[i]);
    }

    /// `f(sensor, row, column, parameter index)` for every parameter, in order.
    fn each(&self, mut f: impl FnMut(usize, usize, usize, usize)) {
        for i in 0..self.n() {
            for r in 0..GAIN_ROWS {
                for c in 0..GAIN_COLS {
                    f(i, r, c, PER_SENSOR * i + GAIN_COLS * r + c);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Packing then unpacking gives the gains back (their last 3 columns zero, not parameters),
    /// each parameter lands where the layout says, and the gradient is divided by the scale.
    #[test]
    fn pack_and_unpack_are_inverse_and_follow_the_layout() {
        let Dbar: Vec<Matrix6<f64>> = (0..3)
            .map(|i| Matrix6::from_fn(|r, c| if r == c && r < 3 { 1.0 + i as f64 + r as f64 } else { 0.0 }))
            .collect();
        let p = GainParams::new(&Dbar);
        assert_eq!(p.len(), 3 * 18);
        let K: Vec<Matrix6<f64>> = (0..3)
            .map(|i| {
                Matrix6::from_fn(|r, c| if c < GAIN_COLS { 0.25 * (i * 36 + r * 6 + c) as f64 - 3.0 } else { 0.0 })
            })
            .collect();
        let mut th = vec![0.0; p.len()];
        p.pack_into(&K, &mut th);
        // K_1 (row 4, column 2); its scale lambda_max(diag(2, 3, 4)) = 4
        assert_eq!(th[PER_SENSOR + GAIN_COLS * 4 + 2], K[1][(4, 2)] * 4.0);
        assert_eq!(p.unpack(&th), K);
        let mut g = vec![0.0; p.len()];
        p.gradient_into(&K, &mut g);
        assert_eq!(g[PER_SENSOR * 2 + 1], K[2][(0, 1)] / 5.0);
    }
}
