//! # skydrop-sitl — a fixed-wing SITL that speaks MAVLink like ArduPlane
//!
//! # Layout
//! - [`geo`]: WGS84 <-> local NED, MAVLink integer units.
//! - [`atmosphere`]: ISA density.
//! - [`payload`]: ballistic fall with drag and wind; the impact predictor.
//! - [`dynamics`]: 3-DOF coordinated-turn point mass with the N_z lag.
//! - [`sensor`]: the three-sector threat sensor (Eq. 1-2).
//! - [`preset`]: the `paper` and `small` presets and the shared timing.
//! - [`scenario`]: seeded scenario generator and TOML scenario files.
//!
//! Everything above is pure: no sockets, clocks or global state.
pub mod atmosphere;
pub mod dynamics;
pub mod geo;
pub mod payload;
pub mod preset;
pub mod scenario;
pub mod sensor;
