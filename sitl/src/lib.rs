//! # skydrop-sitl — a fixed-wing SITL that speaks MAVLink like ArduPlane
//!
//! # Layout
//! - [`geo`]: WGS84 <-> local NED, MAVLink integer units.
//! - [`atmosphere`]: ISA density.
//! - [`payload`]: ballistic fall with drag and wind; the impact predictor.
//! - [`dynamics`]: 3-DOF coordinated-turn point mass with the N_z lag.
//! - [`sensor`]: the three-sector threat sensor (Eq. 1-2).
//! - [`sensors`]: the telemetry's sensor model: truth, or ArduPlane-like estimates (a
//!   converging wind estimate, scaled noisy airspeed, GPS noise).
//! - [`preset`]: the `paper` and `small` presets and the shared timing.
//! - [`scenario`]: seeded scenario generator and TOML scenario files.
//! - [`fc`]: the flight controller (ArduPlane personality, modes, params, mission protocol,
//!   payload, TIMESYNC, link latency and jitter, lockstep commands): MAVLink messages in and
//!   out, transport- and clock-free.
//! - [`frame`]: raw frames the typed dialect cannot hold (COMMAND_ACK for unknown command ids).
//! - [`server`]: tokio server owning the sockets (TCP, UDP out, UDP in, signing, real-time
//!   pacing or lockstep) around one [`FlightController`].
//!
//! Everything above `fc` is pure: no sockets, clocks or global state. `fc` is a state machine
//! over the vehicle clock; only `server` touches sockets and wall time.
pub mod atmosphere;
pub mod dynamics;
pub mod envelope;
pub mod fc;
pub mod frame;
pub mod geo;
pub mod payload;
pub mod preset;
pub mod scenario;
pub mod sensor;
pub mod sensors;
pub mod server;

pub use fc::{Dest, FcConfig, FlightController, Mode, Outgoing};
pub use server::{BoundAddrs, Server, ServerConfig};
