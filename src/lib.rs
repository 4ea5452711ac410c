//! # skydrop — policy autopilot companion for fixed-wing air delivery
//!
//! # Layout
//! - [`env`]: gym-like training environments (offline flight controller, lockstep link).
//! - [`train`]: `skydrop train`, the PER-TD3 loop, run directory, checkpoints, hp sets.
//! - [`eval`]: `skydrop eval`, Monte Carlo evaluation on tasks and full missions.
//! - [`output`]: flight.tlog, result.json / eval JSON / episodes.csv, and the PNG figures.
//! - [`per`]: proportional prioritized replay (sum tree + min tree).
//! - [`td3`]: PER-TD3 networks (Tables 2-5), Adam, the update step.
pub mod adam;
pub mod cli;
pub mod companion;
pub mod demo;
pub mod env;
pub mod eval;
pub mod expert;
pub mod link;
pub mod mdp;
pub mod mission;
pub mod output;
pub mod per;
pub mod policy;
pub mod telemetry;
pub mod td3;
pub mod train;
