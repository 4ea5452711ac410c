//! # skydrop — policy autopilot companion for fixed-wing air delivery
//!
//! # Layout
//! - [`per`]: proportional prioritized replay (sum tree + min tree).
//! - [`td3`]: PER-TD3 networks (Tables 2-5), Adam, the update step.
pub mod adam;
pub mod per;
pub mod td3;
