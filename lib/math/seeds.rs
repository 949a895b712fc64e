//! Seeds: every random stream of delaytrack is drawn from its own generator, seeded by
//! [`derive_seed`] from a base seed, a purpose and an index, so that one stream never shifts
//! another (docs/conventions.md, "Seeds"). The purposes are listed here, once.
//!
//! The scenario's own seeds (`sensors.seed`, `delays.seed`, `target.seed`) fix the problem; the
//! run's seed (`seed`, `--seed`) with the trial number as index fixes each Monte Carlo trial.

/// Random sensor positions (`sensors.kind = "random-box"`, index 0).
pub const PURPOSE_SENSOR_POSITIONS: u64 = 1;
/// Random link delays (`delays.kind = "uniform-random"`, index 0).
pub const PURPOSE_DELAYS: u64 = 2;
/// A random target start (`target.kind = "random-box"`, index 0).
pub const PURPOSE_TARGET_START: u64 = 3;
/// The target path of a trial (process noise).
pub const PURPOSE_TRUTH: u64 = 10;
/// The measurement noise of a trial.
pub const PURPOSE_NOISE: u64 = 11;
/// The nonlinear TDOA measurement noise of a trial (the nonlinear baselines).
pub const PURPOSE_NONLINEAR_NOISE: u64 = 12;
/// The per-sample link delays of a trial (`[links] variation`).
pub const PURPOSE_LINK_DELAY: u64 = 20;
/// The per-sample packet drops of a trial (`[links] drop`).
pub const PURPOSE_LINK_DROP: u64 = 21;

/// A 64-bit mix (the splitmix64 finaliser) of `seed`, `purpose` and `index`: independent seeds
/// per purpose and trial.
pub fn derive_seed(seed: u64, purpose: u64, index: u64) -> u64 {
    let mut z = seed ^ purpose.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ index.wrapping_mul(0xD1B5_4A32_D192_ED03);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}
