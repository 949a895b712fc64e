//! The tracking system in the paper's letters: the target model (`F`, `Q`; eq. 1-2), the
//! sensors and their measurement matrices (`H_i`, `Dbar_i = H_i^T H_i`, `sigma_r`; eq. 5-7), and
//! the network (graph, consensus weights `W`, delays `tau_ij`; section II-C).
//!
//! This is what the mathematics takes ([`crate::math::prediction`], [`crate::math::gain`],
//! [`crate::math::analysis`], [`crate::math::info_limit`], [`crate::math::baselines`], [`crate::math::fdi`]): plain
//! resolved values, no file, no path, no override. [`crate::run::scenario`] resolves a scenario file
//! into a `System` (and the run around it: steps, trials, seeds, faults, links).

use nalgebra::{DMatrix, Matrix6, Vector6};

use crate::math::analysis::{AnalysisError, ClosedLoop};
use crate::math::measurement::{NoiseModel, TdoaMeasurement};
use crate::math::model::{MotionModel, Ncv};
use crate::math::network::{Delays, Graph};

/// Matrix weights per sensor, in the order of
/// [`crate::math::prediction::MsePredictor::links_of`] (self first).
pub type MatrixWeights = Vec<Vec<Matrix6<f64>>>;

/// The target, the sensors and the network of one tracking problem.
#[derive(Debug, Clone)]
pub struct System {
    /// The target's motion model (eq. 1): `T` and `sigma_q`.
    pub model: Ncv,
    /// Standard deviation of the measurement noise (eq. 6).
    pub sigma_r: f64,
    /// How the measurement noise enters (`tdoa`: on each difference; `range`: on each range).
    pub noise_model: NoiseModel,
    /// Sensor positions `p_i`.
    pub positions: Vec<[f64; 3]>,
    /// The sensor graph: `N_i`, the neighbours of each sensor.
    pub graph: Graph,
    /// Scalar consensus weights `W` (`N x N`, rows summing to 1).
    pub W: DMatrix<f64>,
    /// Matrix consensus weights `W_ij` the filters run instead of `W` (per sensor: `W_ii`, then
    /// the neighbours in graph order), from a gains file that carries them; `None`: the scalar
    /// weights `W`.
    pub matrix_weights: Option<MatrixWeights>,
    /// Per-link delays `tau_ij` and their bound `taubar`.
    pub delays: Delays,
    /// The target's initial state `x_0`.
    pub x_0: Vector6<f64>,
    /// Every sensor's initial estimate `xhat_0`.
    pub xhat_0: Vector6<f64>,
    /// `H_i` per sensor (eq. 7).
    pub H: Vec<DMatrix<f64>>,
    /// `Dbar_i = H_i^T H_i` per sensor.
    pub Dbar: Vec<Matrix6<f64>>,
}

impl System {
    /// Number of sensors `N`.
    pub fn n(&self) -> usize {
        self.graph.n()
    }

    /// `F` of the target model (eq. 2).
    pub fn F(&self) -> Matrix6<f64> {
        self.model.F()
    }

    /// The closed loop of this network (`W`, `F`, `Dbar`) with the gains `K` ([`ClosedLoop`]).
    pub fn closed_loop(&self, K: Vec<Matrix6<f64>>) -> Result<ClosedLoop, AnalysisError> {
        ClosedLoop::new(self.W.clone(), self.F(), self.Dbar.clone(), K)
    }

    /// The measurement model (eq. 5-6).
    pub fn measurement(&self) -> TdoaMeasurement {
        TdoaMeasurement::new(self.positions.clone(), self.graph.clone(), self.sigma_r, self.noise_model)
    }

    /// The same delays with every link at `taubar` (the worst case of docs/design.md §4).
    pub fn worst_case_delays(&self) -> Delays {
        Delays::constant(&self.graph, self.delays.taubar(), self.delays.taubar())
            .expect("taubar is within its own bound")
    }
}
