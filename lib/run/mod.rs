//! A run around the mathematics: the scenario file and its resolution into a
//! [`crate::math::system::System`], injected faults, link models, the gains a scenario asks for,
//! and the in-process Monte Carlo simulator with its progress display.

pub mod fault;
pub mod gains;
pub mod limits;
pub mod link_model;
pub mod overrides;
pub mod progress;
pub mod scenario;
pub mod simulation;
