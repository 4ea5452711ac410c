//! # skydrop — policy autopilot companion for fixed-wing air delivery
//!
//! # Layout
//! Companion (flies a mission over any MAVLink link):
//! - [`link`]: connection strings (udpin/udpout/tcp/tcpin/serial), the session (receive and
//!   heartbeat tasks, tlog, command/ack helpers).
//! - [`latency`]: the link latency measured by TIMESYNC round trips (`--link-latency-ms auto`).
//! - [`wind`]: the companion's own wind estimate (wind triangle fused with WIND).
//! - [`autopilot`]: what differs between ArduPilot and PX4 (modes, OFFBOARD, wind message).
//! - [`telemetry`]: vehicle state in local NED from what the autopilot sends.
//! - [`mission`]: the mission written once (download, geometry, decision marks, lockstep step
//!   plan, simulator commands, impact deadline, verdict), driven by the fly loop and the envs.
//! - [`odds`]: the odds of a drop (predicted impact distribution, P(hit), calibration).
//! - [`mdp`]: observations (Eq. 10-11), rewards (Eq. 13, 18-28), terminations, the release instant.
//! - [`policy`]: model cards, the learned actor, the expert behind one trait.
//! - [`shipped`]: where the shipped models are (beside the executable, else built in).
//! - [`expert`]: the hand-written baseline (pursuit + potential field, analytic aiming).
//! - [`companion`]: the fly loop (pre-flight, GUIDED, decisions, release, failsafes).
//! - [`demo`]: the in-process lockstep SITL of `skydrop demo`.
//! - [`output`]: flight.tlog, result.json / eval JSON / episodes.csv, and the PNG figures.
//! - [`cli`]: the `skydrop` command line, one module per command, one error type.
//!
//! Trainer:
//! - [`env`]: gym-like training environments (offline flight controller, lockstep link).
//! - [`train`]: `skydrop train`, the PER-TD3 loop, run directory, checkpoints, hp sets.
//! - [`eval`]: `skydrop eval`, Monte Carlo evaluation on tasks and full missions.
//! - [`per`]: proportional prioritized replay (sum tree + min tree).
//! - [`td3`]: PER-TD3 networks (Tables 2-5), the hand-written backward, checkpoints.
//! - [`adam`]: Adam with weight decay 0 and checkpointable moments.
pub mod adam;
pub mod autopilot;
pub mod cli;
pub mod companion;
pub mod demo;
pub mod env;
pub mod envelope;
pub mod eval;
pub mod expert;
pub mod latency;
pub mod link;
pub mod mdp;
pub mod mission;
pub mod odds;
pub mod output;
pub mod per;
pub mod policy;
pub mod shipped;
pub mod td3;
pub mod telemetry;
pub mod train;
pub mod wind;
