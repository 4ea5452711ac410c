//! # skydrop — policy autopilot companion for fixed-wing air delivery
//!
//! # Layout
//! - [`output`]: flight.tlog, result.json / eval JSON / episodes.csv, and the PNG figures.
//! - [`per`]: proportional prioritized replay (sum tree + min tree).
//! - [`td3`]: PER-TD3 networks (Tables 2-5), Adam, the update step.
pub mod adam;
pub mod cli;
pub mod companion;
pub mod demo;
pub mod env;
pub mod expert;
pub mod link;
pub mod mdp;
pub mod mission;
pub mod output;
pub mod per;
pub mod policy;
pub mod telemetry;
pub mod td3;
