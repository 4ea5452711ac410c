//! # skydrop — policy autopilot companion for fixed-wing air delivery
//!
//! # Layout
//! - [`per`]: proportional prioritized replay (sum tree + min tree).
//! - [`td3`]: PER-TD3 networks (Tables 2-5), Adam, the update step.
pub mod adam;
pub mod expert;
pub mod mdp;
pub mod per;
pub mod telemetry;
pub mod td3;
