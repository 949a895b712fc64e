//! The mathematics: the target's motion, the sensor network, the measurements, one sensor's
//! delay-aware consensus filter, the gains and weights and their design, the predicted MSE, the
//! stability certificates, the information limit, the baselines and the fault detector. Nothing
//! here knows of scenario files, processes, shared memory or terminals; every function takes a
//! [`system::System`] (or its parts) and returns numbers.

pub mod analysis;
pub mod baselines;
pub mod fdi;
pub mod filter;
pub mod gain;
pub mod info_limit;
pub mod krylov;
pub mod linalg;
pub mod measurement;
pub mod model;
pub mod network;
pub mod prediction;
pub mod quadratic_forms;
pub mod seeds;
pub mod system;
