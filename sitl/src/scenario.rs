//! Seeded scenario generator for both presets, and scenarios loaded from TOML files.
//!
//! A scenario is everything an episode needs that does not change during it: airspeed and
//! height, start pose, target, threats, the mission area, the cached still-air fall of the
//! payload (a_payload, fall time), R_tgt, e_max, the airframe and the wind. Home (the origin
//! of the local frame) is the guidance start, as a vehicle takes off from home.
//!
//! Draws come from ChaCha8 streams of the one seed, so adding a draw to one concern never
//! changes another: stream 0 geometry, 1 airframe, 2 wind, 3 the aiming start, 5 the gust
//! strength and 6 the latency (each drawn only when its range is set). Gusts (drawn during
//! the episode by the flight controller) use stream 4; the link latency's jitter
//! (SIM_LAT_JITTER, drawn per message by the flight controller, only when it is set) streams
//! 7 (setpoints and releases), 8 (telemetry emissions) and 9 (TIMESYNC, both ways); the
//! realistic sensor model's noises (SIM_SENSORS 1, see [`crate::sensors`]) stream 10.

use crate::dynamics::Airframe;
use crate::payload::{self, FallSummary};
use crate::preset::{Preset, PresetConfig};
use crate::sensor::Threat;
use crate::sensors::SensorModel;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::f64::consts::{PI, TAU};
use std::path::Path;

/// RNG stream of the in-episode gusts (see the module doc).
pub const GUST_STREAM: u64 = 4;
/// RNG streams of the per-message latency jitter, one per kind of traffic so that one never
/// shifts another's draws (a telemetry rate or a TIMESYNC does not move the commands'
/// delays): setpoints and releases, telemetry emissions, TIMESYNC (see the module doc).
pub const JITTER_STREAMS: [u64; 3] = [7, 8, 9];
/// RNG stream of the realistic sensor model's noises (nothing is drawn from it with
/// [`SensorModel::Truth`] or with every noise at 0).
pub const SENSOR_STREAM: u64 = 10;

/// Which task an episode starts: the long-distance guidance, or aiming from the R_tgt circle.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum StartKind {
    /// Start at home, 60-90 km (paper) from the target.
    #[default]
    Guidance,
    /// Start on the R_tgt circle with the target within |phi_los| <= 60 deg of the course.
    Aiming,
}

/// The air a released payload falls through (SIM_GUST_FALL).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum GustFall {
    /// The wind of the release instant, its gust included, for the whole fall (0; the
    /// default until 2026-12-22, and what the envelopes before then were flown with).
    Held,
    /// The mean wind plus the gust going on as the same Gauss-Markov process, the gust the
    /// aircraft flies through after the release (1; the default): over a fall much longer
    /// than the gust's correlation time the gust's drift averages down, as in real air.
    #[default]
    Evolving,
}

impl GustFall {
    /// The SIM_GUST_FALL value.
    pub fn param(self) -> f64 {
        match self {
            GustFall::Held => 0.0,
            GustFall::Evolving => 1.0,
        }
    }

    /// The flag's value: `held` or `evolving`.
    pub fn as_str(self) -> &'static str {
        match self {
            GustFall::Held => "held",
            GustFall::Evolving => "evolving",
        }
    }

    /// From a SIM_GUST_FALL value (anything but 1 is held).
    pub fn from_param(v: f64) -> Self {
        if v == 1.0 {
            GustFall::Evolving
        } else {
            GustFall::Held
        }
    }
}

/// Simulator parameters for sim-to-real: airframe, wind, gusts and their randomisation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SimParams {
    /// Turn efficiency when not randomised (1 = the ideal coordinated turn).
    pub eta_turn: f64,
    /// If set, eta_turn is drawn per episode from U[lo, hi].
    pub eta_turn_range: Option<[f64; 2]>,
    /// Inner-loop lag, s; None = the preset's tau.
    pub tau_s: Option<f64>,
    /// If set, tau is drawn per episode from U[lo, hi].
    pub tau_range: Option<[f64; 2]>,
    /// Constant wind, NED m/s, the velocity of the air (where it blows to).
    pub wind_ne_m_s: [f64; 2],
    /// If set, the wind speed is drawn per episode from U[lo, hi] with a uniform direction
    /// (replacing `wind_ne_m_s`).
    pub wind_speed_range: Option<[f64; 2]>,
    /// Standard deviation of the gusts (first-order Gauss-Markov per axis), m/s; 0 = none.
    pub gust_std_m_s: f64,
    /// Correlation time of the gusts, s.
    pub gust_tau_s: f64,
    /// If set, the gust standard deviation is drawn per episode from U[lo, hi] (replacing
    /// `gust_std_m_s`).
    pub gust_std_range: Option<[f64; 2]>,
    /// The air a released payload falls through: `held` (the release instant's wind) or
    /// `evolving` (the gust goes on during the fall).
    pub gust_fall: GustFall,
    /// Link latency, ms of vehicle time (SIM_LATENCY_MS): setpoints and releases act this
    /// long after they arrive, and telemetry describes the state this long before it is
    /// sent, as over a telemetry radio. Applied in whole 20 ms physics steps (rounded).
    pub latency_ms: f64,
    /// If set, the latency is drawn per episode from U[lo, hi] ms (replacing `latency_ms`).
    pub latency_range_ms: Option<[f64; 2]>,
    /// Link latency jitter J, ms (SIM_LAT_JITTER): every message waits the latency plus its
    /// own draw from U[0, J] (whole physics steps, order kept), and every telemetry emission
    /// describes a state that much older, as over a radio whose delay varies; 0 = a fixed
    /// delay (nothing drawn, so episodes are as without it).
    pub latency_jitter_ms: f64,
    /// What the telemetry reports (SIM_SENSORS): `truth`, the exact state, wind and airspeed
    /// (the default, nothing drawn), or `realistic`, an ArduPlane-like estimate (see
    /// [`crate::sensors`]): WIND a wind estimate converging from `wind_est_start_ne_m_s`,
    /// VFR_HUD a scaled noisy airspeed, the GPS with its errors. Physics and the payload
    /// always fly the truth.
    pub sensors: SensorModel,
    /// Where the realistic wind estimate starts each episode, (N, E) m/s of air velocity
    /// (SIM_WEST_N0, SIM_WEST_E0; ArduPlane SITL's WIND right after its take-off to the
    /// north: (1.3, 0.0), whatever the wind).
    pub wind_est_start_ne_m_s: [f64; 2],
    /// The wind estimate's time constant in straight flight, s (SIM_WEST_TAU): its error
    /// decays as exp(-t / tau), (1 + K_TURN |N_z| / N_z max) times faster in a turn
    /// (ArduPlane SITL's WIND goes from (1.3, 0) to within 0.6 m/s of a 5 m/s wind in the
    /// first 5 s of a turning start: 10 s, 3.3 s at the bank limit).
    pub wind_est_tau_s: f64,
    /// Standard deviation of the reported wind's noise per axis, m/s (SIM_WEST_NOISE;
    /// Gauss-Markov, correlation time 10 s).
    pub wind_est_noise_m_s: f64,
    /// The bias the realistic wind estimate settles to, as a fraction of the true airspeed
    /// along the heading (SIM_WEST_HBIAS): it converges to the true wind plus this times the
    /// air velocity. ArduPlane's WIND settles about 0.8 m/s along the heading at 23.6 m/s in
    /// calm air (its own airspeed is low): 0.033.
    pub wind_est_heading_bias: f64,
    /// Reported airspeed over the true airspeed (SIM_ARSPD_SCALE; ArduPlane SITL's VFR_HUD
    /// reads 1 / 1.068 of the true airspeed at its field's height: 0.936).
    pub airspeed_scale: f64,
    /// Standard deviation of the reported airspeed's noise, m/s (SIM_ARSPD_NOISE;
    /// Gauss-Markov, 2 s).
    pub airspeed_noise_m_s: f64,
    /// Standard deviation of the GPS position error per axis N, E, m (SIM_GPS_NOISE;
    /// Gauss-Markov, 20 s; 0 = none, as ArduPlane SITL's default GPS).
    pub gps_noise_m: f64,
    /// Standard deviation of the GPS velocity error per axis N, E, m/s (SIM_GPS_VNOISE;
    /// Gauss-Markov, 2 s; 0 = none).
    pub gps_vel_noise_m_s: f64,
    /// Weather that changes (SIM_WSHIFT_EN, SIM_WSHIFT_N/E): if set, the mean wind moves
    /// linearly from `wind_ne_m_s` (the episode's, drawn or fixed) to this (N, E) m/s, from
    /// episode time `wind_shift_at_s` over `wind_shift_over_s`. Weather, not a sensor: the
    /// aircraft, the payload's fall and WIND (true or estimated) all follow it.
    pub wind_shift_ne_m_s: Option<[f64; 2]>,
    /// When the wind shift begins, s after the episode's start (SIM_WSHIFT_AT).
    pub wind_shift_at_s: f64,
    /// How long the wind shift takes, s (SIM_WSHIFT_T; 0 = a step).
    pub wind_shift_over_s: f64,
}

/// A change of the mean wind during an episode (see [`SimParams::wind_shift_ne_m_s`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WindShift {
    /// The mean wind it ends at, (N, E) m/s.
    pub to_ne_m_s: [f64; 2],
    /// When it begins, s of episode time.
    pub at_s: f64,
    /// How long it takes, s (0 = a step).
    pub over_s: f64,
}

impl WindShift {
    /// The mean wind at episode time `t_s` of a shift starting from `from`: `from` until
    /// `at_s`, linear to `to_ne_m_s` over `over_s`, then `to_ne_m_s` (both ends exactly).
    pub fn mean_at(&self, from: [f64; 2], t_s: f64) -> [f64; 2] {
        let f = if self.over_s > 0.0 {
            (t_s - self.at_s) / self.over_s
        } else if t_s >= self.at_s {
            1.0
        } else {
            0.0
        };
        if f <= 0.0 {
            from
        } else if f >= 1.0 {
            self.to_ne_m_s
        } else {
            let to = self.to_ne_m_s;
            [
                from[0] + f * (to[0] - from[0]),
                from[1] + f * (to[1] - from[1]),
            ]
        }
    }
}

impl SimParams {
    /// The wind shift, if set (a non-finite or negative time is 0).
    pub fn wind_shift(&self) -> Option<WindShift> {
        let time = |v: f64| if v.is_finite() { v.max(0.0) } else { 0.0 };
        self.wind_shift_ne_m_s
            .filter(|w| w.iter().all(|v| v.is_finite()))
            .map(|to| WindShift {
                to_ne_m_s: to,
                at_s: time(self.wind_shift_at_s),
                over_s: time(self.wind_shift_over_s),
            })
    }
}

impl Default for SimParams {
    fn default() -> Self {
        Self {
            eta_turn: 1.0,
            eta_turn_range: None,
            tau_s: None,
            tau_range: None,
            wind_ne_m_s: [0.0, 0.0],
            wind_speed_range: None,
            gust_std_m_s: 0.0,
            gust_tau_s: 5.0,
            gust_std_range: None,
            gust_fall: GustFall::Evolving,
            latency_ms: 0.0,
            latency_range_ms: None,
            latency_jitter_ms: 0.0,
            sensors: SensorModel::Truth,
            wind_est_start_ne_m_s: [1.3, 0.0],
            wind_est_tau_s: 10.0,
            wind_est_noise_m_s: 0.2,
            wind_est_heading_bias: 0.033,
            airspeed_scale: 0.936,
            airspeed_noise_m_s: 0.3,
            gps_noise_m: 0.0,
            gps_vel_noise_m_s: 0.0,
            wind_shift_ne_m_s: None,
            wind_shift_at_s: 60.0,
            wind_shift_over_s: 30.0,
        }
    }
}

/// Where and how the aircraft starts.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct StartPose {
    /// Metres north of the origin.
    pub n: f64,
    /// Metres east of the origin.
    pub e: f64,
    /// Heading, rad from north.
    pub psi: f64,
}

/// One episode's fixed world.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Scenario {
    /// The seed it was drawn from (0 for files without one).
    pub seed: u64,
    /// The preset whose numbers were used.
    pub preset: Preset,
    /// Guidance or aiming start.
    pub kind: StartKind,
    /// True airspeed, m/s.
    pub airspeed_m_s: f64,
    /// Height above the origin, m.
    pub alt_m: f64,
    /// The start pose.
    pub start: StartPose,
    /// Drop target (N, E), m.
    pub target: [f64; 2],
    /// No-fly zones.
    pub threats: Vec<Threat>,
    /// Centre of the square mission area (N, E), m.
    pub area_centre: [f64; 2],
    /// Half the side of the mission area, m.
    pub area_half_m: f64,
    /// Still-air fall of a level release at this airspeed and height (a_payload, fall time).
    pub fall: FallSummary,
    /// Radius of the adjustment area around the target, R_tgt = 2 a_payload.
    pub r_tgt_m: f64,
    /// Aiming failure distance e_max = 2.5 a_payload.
    pub e_max_m: f64,
    /// Airframe (drawn when randomised).
    pub airframe: Airframe,
    /// Mean wind, NED m/s (where the air moves to).
    pub wind_ne_m_s: [f64; 2],
    /// Gust standard deviation per axis, m/s (drawn when randomised).
    #[serde(default)]
    pub gust_std_m_s: f64,
    /// Link latency, ms (drawn when randomised).
    #[serde(default)]
    pub latency_ms: f64,
}

/// Errors from scenario files.
#[derive(Debug, thiserror::Error)]
pub enum ScenarioError {
    /// The file could not be read.
    #[error("cannot read scenario file {path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// Why.
        source: std::io::Error,
    },
    /// The TOML did not parse or has unknown/missing fields.
    #[error("scenario file {path}: {message}")]
    Parse {
        /// The file.
        path: String,
        /// The parser's message (names the field).
        message: String,
    },
    /// A field has a value that makes no scenario.
    #[error("scenario file {path}: field `{field}`: {message}")]
    Invalid {
        /// The file.
        path: String,
        /// The offending field.
        field: String,
        /// What is wrong with it.
        message: String,
    },
}

/// Two independent standard normal draws from `rng` (Box-Muller: one pair of uniforms,
/// `sqrt(-2 ln u1) * (cos, sin)(2 pi u2)`), the one normal sampler of the workspace (the
/// trainer's exploration noise takes the first, the SITL's gusts both). Kept rather than
/// `rand_distr`'s ziggurat: every seeded stream (the shipped models' training runs, gusts)
/// reproduces as it was drawn.
pub fn normal_pair(rng: &mut impl rand::Rng) -> (f64, f64) {
    let u1: f64 = 1.0 - rng.random::<f64>(); // (0, 1]
    let u2: f64 = rng.random();
    let r = (-2.0 * u1.ln()).sqrt();
    let (s, c) = (std::f64::consts::TAU * u2).sin_cos();
    (r * c, r * s)
}

fn uniform(rng: &mut ChaCha8Rng, r: [f64; 2]) -> f64 {
    if r[1] > r[0] {
        rng.random_range(r[0]..r[1])
    } else {
        r[0]
    }
}

fn stream(seed: u64, s: u64) -> ChaCha8Rng {
    let mut r = ChaCha8Rng::seed_from_u64(seed);
    r.set_stream(s);
    r
}

/// Distance from `p` to the segment a-b.
pub fn dist_to_segment(p: [f64; 2], a: [f64; 2], b: [f64; 2]) -> f64 {
    let ab = [b[0] - a[0], b[1] - a[1]];
    let ap = [p[0] - a[0], p[1] - a[1]];
    let l2 = ab[0] * ab[0] + ab[1] * ab[1];
    let t = if l2 > 0.0 {
        ((ap[0] * ab[0] + ap[1] * ab[1]) / l2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    (p[0] - a[0] - t * ab[0]).hypot(p[1] - a[1] - t * ab[1])
}

fn dist(a: [f64; 2], b: [f64; 2]) -> f64 {
    (a[0] - b[0]).hypot(a[1] - b[1])
}

/// Checks a threat against the placement rules given the already-placed ones.
fn placement_ok(
    t: &Threat,
    start: [f64; 2],
    target: [f64; 2],
    centre: [f64; 2],
    half: f64,
    cfg: &PresetConfig,
    placed: &[Threat],
) -> bool {
    let c = [t.n, t.e];
    dist(c, start) - t.radius_m >= cfg.threat_clear_start_m
        && dist(c, target) - t.radius_m >= cfg.threat_clear_target_m
        && (t.n - centre[0]).abs() + t.radius_m <= half
        && (t.e - centre[1]).abs() + t.radius_m <= half
        && placed
            .iter()
            .all(|o| dist(c, [o.n, o.e]) - t.radius_m - o.radius_m >= cfg.threat_clear_each_m)
}

fn airframe_for(cfg: &PresetConfig, sim: &SimParams, seed: u64) -> Airframe {
    let mut rng = stream(seed, 1);
    let eta_turn = match sim.eta_turn_range {
        Some(r) => uniform(&mut rng, r),
        None => sim.eta_turn,
    };
    let tau_s = match sim.tau_range {
        Some(r) => uniform(&mut rng, r),
        None => sim.tau_s.unwrap_or(cfg.tau_s),
    };
    Airframe {
        eta_turn,
        tau_s,
        nz_limit: cfg.nz_max,
    }
}

fn wind_for(sim: &SimParams, seed: u64) -> [f64; 2] {
    match sim.wind_speed_range {
        Some(r) => {
            let mut rng = stream(seed, 2);
            let sp = uniform(&mut rng, r);
            let dir = rng.random_range(0.0..TAU);
            [sp * dir.cos(), sp * dir.sin()]
        }
        None => sim.wind_ne_m_s,
    }
}

/// The gust strength and the latency of episode `seed`: drawn from streams 5 and 6 when
/// their ranges are set, else the fixed values.
fn envelope_for(sim: &SimParams, seed: u64) -> (f64, f64) {
    let gust = match sim.gust_std_range {
        Some(r) => uniform(&mut stream(seed, 5), r),
        None => sim.gust_std_m_s,
    };
    let latency = match sim.latency_range_ms {
        Some(r) => uniform(&mut stream(seed, 6), r),
        None => sim.latency_ms,
    };
    (gust.max(0.0), latency.max(0.0))
}

/// Generates the scenario of `seed` for `cfg`. Deterministic: the same inputs give the same
/// scenario bit for bit.
pub fn generate(
    cfg: &PresetConfig,
    sim: &SimParams,
    seed: u64,
    kind: StartKind,
    origin_alt_m: f64,
) -> Scenario {
    let mut rng = stream(seed, 0);
    let airspeed = uniform(&mut rng, cfg.airspeed_m_s);
    let alt = uniform(&mut rng, cfg.alt_m);
    let start = [0.0, 0.0];
    let range = uniform(&mut rng, cfg.start_dist_m);
    let bearing = rng.random_range(0.0..TAU);
    let target = [range * bearing.cos(), range * bearing.sin()];
    let psi0 = crate::geo::wrap_2pi(bearing + rng.random_range(-PI..PI));
    let centre = [target[0] / 2.0, target[1] / 2.0];
    let half = cfg.area_m / 2.0;
    let count =
        rng.random_range(cfg.threat_count[0]..=cfg.threat_count[1].max(cfg.threat_count[0]));

    let mut threats: Vec<Threat> = Vec::with_capacity(count as usize);
    // The threat crossed by the start->target line (centre within 0.5 R of it). The segment
    // is long against the clearances, so a handful of tries always suffices; the bound only
    // guards against a hand-edited preset that cannot be satisfied.
    for _ in 0..10_000 {
        let r = uniform(&mut rng, cfg.threat_radius_m);
        let t = rng.random_range(0.0..1.0);
        let off = rng.random_range(-0.5..0.5) * r;
        let (ux, uy) = (target[0] / range, target[1] / range);
        let th = Threat {
            n: t * target[0] - uy * off,
            e: t * target[1] + ux * off,
            radius_m: r,
        };
        if placement_ok(&th, start, target, centre, half, cfg, &threats) {
            threats.push(th);
            break;
        }
    }
    let mut tries = 0;
    while threats.len() < count as usize && tries < 100_000 {
        tries += 1;
        let r = uniform(&mut rng, cfg.threat_radius_m);
        let th = Threat {
            n: centre[0] + rng.random_range(-half..half),
            e: centre[1] + rng.random_range(-half..half),
            radius_m: r,
        };
        if placement_ok(&th, start, target, centre, half, cfg, &threats) {
            threats.push(th);
        }
    }

    let fall = payload::still_air_fall(airspeed, alt, &cfg.payload, origin_alt_m);
    let r_tgt = cfg.r_tgt_factor * fall.range_m;
    let mut start_pose = StartPose {
        n: start[0],
        e: start[1],
        psi: psi0,
    };
    if kind == StartKind::Aiming {
        let mut ar = stream(seed, 3);
        let theta = ar.random_range(0.0..TAU);
        let phi = ar.random_range(0.0..=cfg.aim_phi_los_max_deg).to_radians()
            * if ar.random_bool(0.5) { 1.0 } else { -1.0 };
        let n = target[0] + r_tgt * theta.cos();
        let e = target[1] + r_tgt * theta.sin();
        let los = crate::geo::wrap_2pi(theta + PI);
        start_pose = StartPose {
            n,
            e,
            psi: crate::geo::wrap_2pi(los - phi),
        };
    }
    let (gust, latency) = envelope_for(sim, seed);
    Scenario {
        seed,
        preset: cfg.preset,
        kind,
        airspeed_m_s: airspeed,
        alt_m: alt,
        start: start_pose,
        target,
        threats,
        area_centre: centre,
        area_half_m: half,
        fall,
        r_tgt_m: r_tgt,
        e_max_m: cfg.e_max_factor * fall.range_m,
        airframe: airframe_for(cfg, sim, seed),
        wind_ne_m_s: wind_for(sim, seed),
        gust_std_m_s: gust,
        latency_ms: latency,
    }
}

/// A scenario as written by hand in TOML (NED metres around home).
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScenarioFile {
    /// Preset whose other numbers apply (nz_max, payload, sensor, ...).
    pub preset: Preset,
    /// True airspeed, m/s.
    pub airspeed_m_s: f64,
    /// Height above home, m.
    pub alt_m: f64,
    /// Start pose.
    pub start: FileStart,
    /// Drop target.
    pub target: FilePoint,
    /// No-fly zones (may be empty).
    #[serde(default)]
    pub threats: Vec<Threat>,
    /// Mean wind (N, E) m/s, overriding the simulator's.
    #[serde(default)]
    pub wind_ne_m_s: Option<[f64; 2]>,
    /// The lowest height above home the payload may be dropped from, m (read by
    /// `skydrop fly --mission`; the simulator flies the height it is commanded).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub drop_alt_min_m: Option<f64>,
    /// The highest drop height above home, m (as `drop_alt_min_m`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub drop_alt_max_m: Option<f64>,
}

/// Start pose in a scenario file.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FileStart {
    /// Metres north of home.
    pub n: f64,
    /// Metres east of home.
    pub e: f64,
    /// Heading, degrees from north.
    pub course_deg: f64,
}

/// A point in a scenario file.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FilePoint {
    /// Metres north of home.
    pub n: f64,
    /// Metres east of home.
    pub e: f64,
}

impl ScenarioFile {
    /// The file of a scenario (what `skydrop-sitl --write-scenario` writes): its airspeed,
    /// height, start pose, target and threats; the wind is left to the simulator.
    pub fn of_scenario(s: &Scenario) -> Self {
        Self {
            preset: s.preset,
            airspeed_m_s: s.airspeed_m_s,
            alt_m: s.alt_m,
            start: FileStart {
                n: s.start.n,
                e: s.start.e,
                course_deg: s.start.psi.to_degrees(),
            },
            target: FilePoint {
                n: s.target[0],
                e: s.target[1],
            },
            threats: s.threats.clone(),
            wind_ne_m_s: None,
            drop_alt_min_m: None,
            drop_alt_max_m: None,
        }
    }

    /// Parses and checks a scenario file's text; `path` only names it in errors.
    pub fn parse(text: &str, path: &str) -> Result<Self, ScenarioError> {
        let f: ScenarioFile = toml::from_str(text).map_err(|e| ScenarioError::Parse {
            path: path.to_string(),
            message: e.to_string().trim().replace('\n', " "),
        })?;
        f.validate(path)?;
        Ok(f)
    }

    /// Reads, parses and checks a scenario file.
    pub fn load(path: &Path) -> Result<Self, ScenarioError> {
        let p = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|source| ScenarioError::Io {
            path: p.clone(),
            source,
        })?;
        Self::parse(&text, &p)
    }

    fn validate(&self, path: &str) -> Result<(), ScenarioError> {
        let bad = |field: &str, message: &str| ScenarioError::Invalid {
            path: path.to_string(),
            field: field.to_string(),
            message: message.to_string(),
        };
        let finite = |v: f64, field: &str| {
            if v.is_finite() {
                Ok(())
            } else {
                Err(bad(field, "must be a finite number"))
            }
        };
        finite(self.airspeed_m_s, "airspeed_m_s")?;
        finite(self.alt_m, "alt_m")?;
        if self.airspeed_m_s <= 0.0 {
            return Err(bad("airspeed_m_s", "must be > 0"));
        }
        if self.alt_m <= 0.0 {
            return Err(bad("alt_m", "must be > 0 (height above home)"));
        }
        finite(self.start.n, "start.n")?;
        finite(self.start.e, "start.e")?;
        finite(self.start.course_deg, "start.course_deg")?;
        finite(self.target.n, "target.n")?;
        finite(self.target.e, "target.e")?;
        if let Some(w) = self.wind_ne_m_s {
            finite(w[0], "wind_ne_m_s")?;
            finite(w[1], "wind_ne_m_s")?;
        }
        for (field, v) in [
            ("drop_alt_min_m", self.drop_alt_min_m),
            ("drop_alt_max_m", self.drop_alt_max_m),
        ] {
            if let Some(v) = v {
                finite(v, field)?;
                if v <= 0.0 {
                    return Err(bad(field, "must be > 0 (height above home)"));
                }
            }
        }
        if let (Some(lo), Some(hi)) = (self.drop_alt_min_m, self.drop_alt_max_m) {
            if lo > hi {
                return Err(bad("drop_alt_min_m", "must not be above drop_alt_max_m"));
            }
        }
        for (i, t) in self.threats.iter().enumerate() {
            finite(t.n, &format!("threats[{i}].n"))?;
            finite(t.e, &format!("threats[{i}].e"))?;
            finite(t.radius_m, &format!("threats[{i}].radius_m"))?;
            if t.radius_m <= 0.0 {
                return Err(bad(&format!("threats[{i}].radius_m"), "must be > 0"));
            }
            if dist([t.n, t.e], [self.start.n, self.start.e]) <= t.radius_m {
                return Err(bad(
                    &format!("threats[{i}]"),
                    "the start is inside this threat",
                ));
            }
            if dist([t.n, t.e], [self.target.n, self.target.e]) <= t.radius_m {
                return Err(bad(
                    &format!("threats[{i}]"),
                    "the target is inside this threat",
                ));
            }
        }
        if dist([self.start.n, self.start.e], [self.target.n, self.target.e]) < 1.0 {
            return Err(bad("target", "coincides with the start"));
        }
        Ok(())
    }

    /// The scenario this file describes, with the preset's derived quantities.
    pub fn to_scenario(&self, cfg: &PresetConfig, sim: &SimParams, origin_alt_m: f64) -> Scenario {
        let fall =
            payload::still_air_fall(self.airspeed_m_s, self.alt_m, &cfg.payload, origin_alt_m);
        let start = [self.start.n, self.start.e];
        let target = [self.target.n, self.target.e];
        let centre = [(start[0] + target[0]) / 2.0, (start[1] + target[1]) / 2.0];
        // The area must hold start, target and every threat.
        let mut half = cfg.area_m / 2.0;
        for p in [start, target] {
            half = half
                .max((p[0] - centre[0]).abs() + 1.0)
                .max((p[1] - centre[1]).abs() + 1.0);
        }
        let (gust, latency) = envelope_for(sim, 0);
        Scenario {
            seed: 0,
            preset: cfg.preset,
            kind: StartKind::Guidance,
            airspeed_m_s: self.airspeed_m_s,
            alt_m: self.alt_m,
            start: StartPose {
                n: start[0],
                e: start[1],
                psi: crate::geo::wrap_2pi(self.start.course_deg.to_radians()),
            },
            target,
            threats: self.threats.clone(),
            area_centre: centre,
            area_half_m: half,
            fall,
            r_tgt_m: cfg.r_tgt_factor * fall.range_m,
            e_max_m: cfg.e_max_factor * fall.range_m,
            airframe: airframe_for(cfg, sim, 0),
            wind_ne_m_s: self.wind_ne_m_s.unwrap_or_else(|| wind_for(sim, 0)),
            gust_std_m_s: gust,
            latency_ms: latency,
        }
    }
}

impl Scenario {
    /// True when (n, e) is inside the square mission area.
    pub fn in_area(&self, n: f64, e: f64) -> bool {
        crate::sensor::area_edge_distance(self.area_centre, self.area_half_m, [n, e]) >= 0.0
    }
    /// Index of a threat containing (n, e), if any.
    pub fn inside_threat(&self, n: f64, e: f64) -> Option<usize> {
        crate::sensor::inside_threat(&self.threats, [n, e])
    }
    /// a_payload, m.
    pub fn a_payload(&self) -> f64 {
        self.fall.range_m
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn check_rules(cfg: &PresetConfig, s: &Scenario) {
        let start = [s.start.n, s.start.e];
        let range = dist(start, s.target);
        assert!(
            range >= cfg.start_dist_m[0] && range <= cfg.start_dist_m[1],
            "seed {}: range {range}",
            s.seed
        );
        let n = s.threats.len() as u32;
        assert!(
            n >= cfg.threat_count[0] && n <= cfg.threat_count[1],
            "seed {}: {n} threats",
            s.seed
        );
        assert!(
            s.threats
                .iter()
                .any(|t| dist_to_segment([t.n, t.e], start, s.target) <= 0.5 * t.radius_m),
            "seed {}: no threat crosses the line",
            s.seed
        );
        for (i, t) in s.threats.iter().enumerate() {
            assert!(t.radius_m >= cfg.threat_radius_m[0] && t.radius_m <= cfg.threat_radius_m[1]);
            assert!(
                dist([t.n, t.e], start) - t.radius_m >= cfg.threat_clear_start_m,
                "seed {}",
                s.seed
            );
            assert!(
                dist([t.n, t.e], s.target) - t.radius_m >= cfg.threat_clear_target_m,
                "seed {}",
                s.seed
            );
            for o in &s.threats[i + 1..] {
                assert!(
                    dist([t.n, t.e], [o.n, o.e]) - t.radius_m - o.radius_m
                        >= cfg.threat_clear_each_m,
                    "seed {}",
                    s.seed
                );
            }
            assert!(s.in_area(t.n, t.e));
        }
        assert!(s.airspeed_m_s >= cfg.airspeed_m_s[0] && s.airspeed_m_s <= cfg.airspeed_m_s[1]);
        assert!(s.alt_m >= cfg.alt_m[0] && s.alt_m <= cfg.alt_m[1]);
        assert!(s.in_area(s.start.n, s.start.e) && s.in_area(s.target[0], s.target[1]));
        assert!((s.r_tgt_m - 2.0 * s.a_payload()).abs() < 1e-9);
    }

    #[test]
    fn every_placement_rule_holds_over_10000_seeds_per_preset() {
        for p in [Preset::Paper, Preset::Small] {
            let cfg = p.config();
            let sim = SimParams::default();
            for seed in 0..10_000u64 {
                let s = generate(&cfg, &sim, seed, StartKind::Guidance, 584.0);
                check_rules(&cfg, &s);
            }
        }
    }

    #[test]
    fn same_seed_same_scenario_and_seeds_differ() {
        let cfg = PresetConfig::small();
        let sim = SimParams::default();
        let a = generate(&cfg, &sim, 42, StartKind::Guidance, 584.0);
        let b = generate(&cfg, &sim, 42, StartKind::Guidance, 584.0);
        assert_eq!(a, b);
        let c = generate(&cfg, &sim, 43, StartKind::Guidance, 584.0);
        assert_ne!(a.target, c.target);
    }

    #[test]
    fn aiming_start_is_on_the_r_tgt_circle_within_60_deg() {
        let cfg = PresetConfig::paper();
        let sim = SimParams::default();
        for seed in 0..2000 {
            let s = generate(&cfg, &sim, seed, StartKind::Aiming, 584.0);
            let d = dist([s.start.n, s.start.e], s.target);
            assert!((d - s.r_tgt_m).abs() < 1e-6);
            let los = (s.target[1] - s.start.e).atan2(s.target[0] - s.start.n);
            let phi = crate::geo::wrap_pi(los - s.start.psi);
            assert!(phi.abs() <= 60f64.to_radians() + 1e-9);
            // Same geometry as the guidance episode of the same seed.
            let g = generate(&cfg, &sim, seed, StartKind::Guidance, 584.0);
            assert_eq!(g.threats, s.threats);
        }
    }

    #[test]
    fn randomised_airframe_does_not_move_the_geometry() {
        let cfg = PresetConfig::small();
        let plain = generate(&cfg, &SimParams::default(), 7, StartKind::Guidance, 584.0);
        let sim = SimParams {
            eta_turn_range: Some([0.6, 1.0]),
            tau_range: Some([0.5, 0.9]),
            ..Default::default()
        };
        let r = generate(&cfg, &sim, 7, StartKind::Guidance, 584.0);
        assert_eq!(plain.threats, r.threats);
        assert!(r.airframe.eta_turn >= 0.6 && r.airframe.eta_turn < 1.0);
        assert!(r.airframe.tau_s >= 0.5 && r.airframe.tau_s < 0.9);
    }

    #[test]
    fn a_file_loads_and_bad_files_name_the_field() {
        let good = r#"
preset = "small"
airspeed_m_s = 22.0
alt_m = 150.0
start = { n = 0.0, e = 0.0, course_deg = 45.0 }
target = { n = 3000.0, e = 1000.0 }
[[threats]]
n = 1500.0
e = 500.0
radius_m = 200.0
"#;
        let f = ScenarioFile::parse(good, "good.toml").expect("parses");
        let s = f.to_scenario(&PresetConfig::small(), &SimParams::default(), 584.0);
        assert_eq!(s.threats.len(), 1);
        assert!((s.start.psi - 45f64.to_radians()).abs() < 1e-12);

        let e = ScenarioFile::parse(
            &good.replace("radius_m = 200.0", "radius_m = -1.0"),
            "x.toml",
        )
        .unwrap_err();
        assert!(e.to_string().contains("threats[0].radius_m"), "{e}");
        let e = ScenarioFile::parse(&good.replace("alt_m = 150.0\n", ""), "x.toml").unwrap_err();
        assert!(e.to_string().contains("alt_m"), "{e}");
        let e = ScenarioFile::parse(&good.replace("alt_m", "altitude"), "x.toml").unwrap_err();
        assert!(e.to_string().contains("altitude"), "{e}");
        let e = ScenarioFile::parse(
            &good
                .replace("n = 1500.0", "n = 3000.0")
                .replace("e = 500.0", "e = 1000.0"),
            "x.toml",
        )
        .unwrap_err();
        assert!(e.to_string().contains("target is inside"), "{e}");
        let e = ScenarioFile::parse(
            &good.replace("preset = \"small\"", "preset = \"huge\""),
            "x.toml",
        )
        .unwrap_err();
        assert!(
            e.to_string().contains("huge") || e.to_string().contains("preset"),
            "{e}"
        );
        // The drop heights, for `skydrop fly --mission`: optional, checked, not written when
        // absent.
        assert_eq!((f.drop_alt_min_m, f.drop_alt_max_m), (None, None));
        let with = good.replace("alt_m = 150.0\n", "alt_m = 150.0\ndrop_alt_min_m = 80.0\n");
        let f = ScenarioFile::parse(&with, "x.toml").expect("parses");
        assert_eq!((f.drop_alt_min_m, f.drop_alt_max_m), (Some(80.0), None));
        let e = ScenarioFile::parse(
            &with.replace(
                "drop_alt_min_m = 80.0",
                "drop_alt_min_m = 80.0\ndrop_alt_max_m = 60.0",
            ),
            "x.toml",
        )
        .unwrap_err();
        assert!(e.to_string().contains("drop_alt_min_m"), "{e}");
        let e = ScenarioFile::parse(&with.replace("= 80.0", "= -5.0"), "x.toml").unwrap_err();
        assert!(e.to_string().contains("drop_alt_min_m"), "{e}");
        let text = toml::to_string(&ScenarioFile::of_scenario(&s)).expect("writes");
        assert!(!text.contains("drop_alt"), "{text}");
    }
}

#[cfg(test)]
mod gust_fall_tests {
    use super::*;

    #[test]
    fn gust_fall_reads_from_sim_tables_and_params() {
        #[derive(Deserialize)]
        struct T {
            sim: SimParams,
        }
        let t: T =
            toml::from_str("[sim]\ngust_std_m_s = 2.0\ngust_fall = \"evolving\"\n").expect("parse");
        assert_eq!(t.sim.gust_fall, GustFall::Evolving);
        let t: T = toml::from_str("[sim]\ngust_std_m_s = 2.0\n").expect("parse");
        assert_eq!(
            t.sim.gust_fall,
            GustFall::Evolving,
            "absent: the default, evolving"
        );
        let t: T = toml::from_str("[sim]\ngust_fall = \"held\"\n").expect("parse");
        assert_eq!(t.sim.gust_fall, GustFall::Held);
        let e = toml::from_str::<T>("[sim]\ngust_fall = \"sideways\"\n")
            .err()
            .expect("refused")
            .to_string();
        assert!(e.contains("held") && e.contains("evolving"), "{e}");
        for f in [GustFall::Held, GustFall::Evolving] {
            assert_eq!(GustFall::from_param(f.param()), f);
        }
        assert_eq!(GustFall::from_param(0.4), GustFall::Held);
    }
}
