//! The flight controller: MAVLink messages in, MAVLink messages out, physics on a vehicle clock.
//!
//! [`FlightController`] is transport-free and clock-free. A server (or the offline training
//! environment, through an in-memory queue) feeds it every received message with
//! [`FlightController::handle`] and advances the vehicle clock with
//! [`FlightController::advance`] in 20 ms physics substeps; both append what the vehicle
//! sends to an [`Outgoing`] list the caller owns and reuses. [`FlightController::burst`]
//! appends one of each streamed message (the lockstep telemetry burst).
//!
//! It presents itself as ArduPlane (docs/design.md "MAVLink personality"): HEARTBEAT type
//! FIXED_WING, autopilot ARDUPILOTMEGA, base_mode 81 disarmed / 217 armed, ArduPlane's custom
//! mode numbers, and what each mode does on a plane with no RC input:
//! MANUAL / FBWA hold wings level; LOITER and CIRCLE circle (radius WP_LOITER_RAD, positive =
//! clockwise) about the point where they were entered; RTL flies home and circles it; AUTO flies
//! the mission's NAV_WAYPOINTs in turn (pursuit, accepted within WP_RADIUS or on passing) and
//! circles the last; GUIDED obeys SET_ATTITUDE_TARGET (roll of the quaternion when ArduPlane's
//! mask rule selects it, e.g. type_mask 254; body_yaw_rate r, as N_z = r V / g, when bit 128 is
//! set and bit 4 clear), clamped to ROLL_LIMIT_DEG, dropped GUID_TIMEOUT after the last one;
//! MAV_CMD_GUIDED_CHANGE_HEADING holds a course or heading; otherwise GUIDED circles the guided
//! point (where GUIDED was entered, or where the last setpoint timed out).
//!
//! # Lockstep control (no real autopilot has these; numbers fixed for every client)
//! - `MAV_CMD_USER_1` (31010), reset the episode: param1 = low 16 bits of the 32-bit seed,
//!   param2 = high 16 bits (each an integer 0..=65535 carried exactly as a float), param3 =
//!   0 guidance start / 1 aiming start. Regenerates the scenario with [`scenario::generate`]
//!   (the preset, the current SIM_* values and the home of [`FcConfig`]), serves its mission
//!   and fence, puts the vehicle at the start pose in LOITER, armed, payload loaded, fence
//!   counters cleared, then sends COMMAND_ACK ACCEPTED (in lockstep followed by one burst).
//!   The vehicle clock stays monotonic. Bad parameters: DENIED.
//! - `MAV_CMD_USER_2` (31011), advance (lockstep only; in real time TEMPORARILY_REJECTED):
//!   param1 = k substeps of 20 ms, an integer in 1..=1_000_000 (else DENIED). param2 = 0:
//!   advance k substeps now, then COMMAND_ACK ACCEPTED, then one burst. param2 = 1: the next
//!   SET_ATTITUDE_TARGET advances k substeps instead of one decision period (one shot), ACK.
//! - In lockstep every SET_ATTITUDE_TARGET addressed to the vehicle (applied as a setpoint in
//!   GUIDED, ignored as one elsewhere) advances one decision period (25 substeps) and is
//!   answered with one burst; nothing is streamed on the vehicle clock (the burst replaces the
//!   streams); events (STATUSTEXT, FENCE_STATUS on breach, impact reports, mission requests)
//!   are sent at the substep they happen, before the burst.
//!
//! The burst is, in this order: HEARTBEAT, SYS_STATUS, GPS_RAW_INT, GLOBAL_POSITION_INT,
//! ATTITUDE, VFR_HUD, WIND, FENCE_STATUS.
//!
//! # Link latency (SIM_LATENCY_MS L, SIM_LAT_JITTER J)
//! The link's delay is modelled inside the vehicle, in whole 20 ms physics steps: a setpoint,
//! a release or a TIMESYNC request that arrives at substep s acts at s + L + j, j drawn from
//! U[0, J] per message (streams [`scenario::JITTER_STREAMS`] of the episode seed, one per
//! kind of traffic; nothing drawn when J = 0), never before one that arrived earlier; each
//! telemetry emission (a burst, the streams due at a substep) describes the state L + j
//! earlier, never an older one than the emission before it. A reset or a change of either
//! parameter drops what was waiting.
//!
//! # Sensors and changing weather (SIM_SENSORS, SIM_WEST_*, SIM_ARSPD_*, SIM_GPS_*, SIM_WSHIFT_*)
//! With SIM_SENSORS 0 (the default) the telemetry reports the truth and nothing is drawn.
//! With 1 an [`Estimator`] steps every substep on the true wind and the achieved N_z (draws
//! from stream [`scenario::SENSOR_STREAM`] of the episode seed): WIND reports its wind
//! estimate, VFR_HUD its airspeed, GLOBAL_POSITION_INT / GPS_RAW_INT the position and
//! velocity with its GPS errors; each reading is kept in the latency's history beside the
//! state, so a delayed emission reports the readings of the instant it describes. Physics,
//! the fence, the payload and [`FlightController::wind_ne`] stay the truth. A reset (or a
//! switch of SIM_SENSORS) starts the estimator afresh at SIM_WEST_N0/E0. With a wind shift
//! (SIM_WSHIFT_EN 1) the mean wind of a substep is the shift's at the episode time the
//! substep ends, and a released payload falls in the mean of each instant of its fall
//! (with the gust held or evolving as SIM_GUST_FALL says).
//!
//! # TIMESYNC (as ArduPilot answers it)
//! A TIMESYNC with tc1 = 0 is a request: the answer is a TIMESYNC with tc1 = the vehicle time
//! in ns when the request is processed (arrival + the uplink delay; 1 at vehicle time 0, as
//! 0 would read as a request), ts1 echoed and target_system / target_component = the
//! requester's header ids, sent the downlink delay later: at once from `handle` without
//! latency, else from [`FlightController::advance`] at the end of the substep it is due
//! (in lockstep before the burst, as events are). Without jitter a request arriving at s is
//! answered at s + 2L with tc1 = s + L. A TIMESYNC with tc1 != 0 is someone's answer and is
//! ignored.

mod commands;
pub mod ftp;
pub mod mission;
pub mod params;
mod telemetry;

use crate::dynamics::{AircraftState, Airframe, Integrator};
use crate::geo::{self, Geodetic, Origin};
use crate::payload::{self, FallState, Impact};
use crate::preset::{timing, Preset, PresetConfig};
use crate::scenario::{self, GustFall, Scenario, SimParams, StartKind, WindShift};
use crate::sensor::Threat;
use crate::sensors::{Estimator, Reading, SensorConfig, SensorModel};
use mavlink::dialects::ardupilotmega::{
    MavCmd, MavFrame, MavMessage, MavMissionType, MavSeverity, MISSION_ITEM_INT_DATA,
    MISSION_ITEM_REACHED_DATA, NAMED_VALUE_FLOAT_DATA, STATUSTEXT_DATA, TIMESYNC_DATA,
};
use mavlink::MavHeader;
use mission::MissionProtocol;
use params::{ParamDefaults, Params};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::f64::consts::FRAC_PI_2;
pub use telemetry::{Streams, BURST_IDS};

/// `MAV_CMD_USER_1`: reset the episode (see the module doc).
pub const CMD_RESET: MavCmd = MavCmd::MAV_CMD_USER_1;
/// `MAV_CMD_USER_2`: advance a lockstep vehicle (see the module doc).
pub const CMD_ADVANCE: MavCmd = MavCmd::MAV_CMD_USER_2;
/// Largest k of one `MAV_CMD_USER_2`.
pub const MAX_ADVANCE_SUBSTEPS: u32 = 1_000_000;

/// Where an outgoing message goes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Dest {
    /// Every link (streams, events).
    All,
    /// The link the message being handled came from (acks, params, mission replies).
    Reply,
    /// Wherever this GCS was last heard (mission retries sent from `advance`).
    Sys {
        /// The GCS's system id.
        system_id: u32,
        /// The GCS's component id.
        component_id: u8,
    },
}

/// A message the vehicle sends.
#[derive(Debug, Clone, PartialEq)]
pub struct Outgoing {
    /// The message.
    pub msg: MavMessage,
    /// Its destination.
    pub to: Dest,
}

/// ArduPlane flight modes this vehicle flies (custom_mode numbers as ArduPlane's).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    /// 0: wings level (no RC input).
    Manual,
    /// 1: circle about the entry point.
    Circle,
    /// 5: wings level (no RC input).
    Fbwa,
    /// 10: fly the mission.
    Auto,
    /// 11: return home and circle it.
    Rtl,
    /// 12: circle about the entry point.
    Loiter,
    /// 15: obey setpoints, else circle the guided point.
    Guided,
}

impl Mode {
    /// ArduPlane custom_mode number.
    pub const fn custom_mode(self) -> u32 {
        match self {
            Mode::Manual => 0,
            Mode::Circle => 1,
            Mode::Fbwa => 5,
            Mode::Auto => 10,
            Mode::Rtl => 11,
            Mode::Loiter => 12,
            Mode::Guided => 15,
        }
    }
    /// The mode of an ArduPlane custom_mode number, if flown here.
    pub fn from_custom(n: u32) -> Option<Self> {
        Some(match n {
            0 => Mode::Manual,
            1 => Mode::Circle,
            5 => Mode::Fbwa,
            10 => Mode::Auto,
            11 => Mode::Rtl,
            12 => Mode::Loiter,
            15 => Mode::Guided,
            _ => return None,
        })
    }
    /// ArduPlane's name (as MAVProxy and pymavlink spell it).
    pub fn name(self) -> &'static str {
        match self {
            Mode::Manual => "MANUAL",
            Mode::Circle => "CIRCLE",
            Mode::Fbwa => "FBWA",
            Mode::Auto => "AUTO",
            Mode::Rtl => "RTL",
            Mode::Loiter => "LOITER",
            Mode::Guided => "GUIDED",
        }
    }
}

/// Which autopilot the vehicle presents itself as (`skydrop-sitl --personality`; in a train
/// config `personality = "ardupilot" | "px4"`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
pub enum Personality {
    /// ArduPlane (the default): see the module doc.
    #[default]
    #[serde(rename = "ardupilot")]
    ArduPlane,
    /// PX4 fixed-wing: see [`px4`].
    #[serde(rename = "px4")]
    Px4,
}

/// PX4's side of the vehicle (`--personality px4`), as PX4 main @ 02e73e3b answers it
/// (EXPERIMENTS.md section 11 compares the two item by item):
/// - HEARTBEAT autopilot PX4 (12), base_mode 29 disarmed / 157 armed (CUSTOM_MODE_ENABLED,
///   STABILIZE, GUIDED, AUTO; SAFETY_ARMED), custom_mode = main << 16 | sub << 24:
///   LOITER flies as AUTO.LOITER (4/3, PX4's Hold), RTL as AUTO.RTL (4/5), AUTO as
///   AUTO.MISSION (4/4), GUIDED as OFFBOARD (6).
/// - MAV_CMD_DO_SET_MODE param2 = main, param3 = sub (SET_MODE: the packed custom_mode).
///   The manual modes (MANUAL, ALTCTL, POSCTL, ACRO, STABILIZED) are ACCEPTED and not
///   entered: without RC PX4 keeps the pilot's intention and its navigation state stays where
///   it was (measured on PX4 SITL). Unknown modes: TEMPORARILY_REJECTED, as PX4's commander
///   answers a refused switch; so is OFFBOARD unless a setpoint stream runs (the last
///   setpoint, any kind, arrived within COM_OF_LOSS_T, PX4's default 1 s).
/// - In OFFBOARD: SET_POSITION_TARGET_GLOBAL_INT with velocity and acceleration flies PX4's
///   path: curvature = side * |a_n| / |v|^2 with PX4's side, -(v x a_n) (an acceleration to
///   the right turns it left, as measured on PX4), as N_z = curvature * V_ground^2 / g;
///   position only: circle the point; SET_ATTITUDE_TARGET: the quaternion's roll. No
///   setpoint for COM_OF_LOSS_T: the failsafe, AUTO.RTL (COM_OBL_RC_ACT 0, Position mode,
///   falls back to Return without RC, as PX4 SITL does), with a STATUSTEXT.
/// - WIND_COV (231) instead of WIND, in the streams and the burst; no FENCE_STATUS
///   (PX4 streams none).
/// - Integer parameters travel as their raw bytes in PARAM_VALUE's float (PX4's
///   PARAM_ENCODE_BYTEWISE), both ways; COM_OF_LOSS_T is added to the table.
/// - MAV_CMD_DO_GRIPPER release: COMMAND_ACK IN_PROGRESS at once (the payload leaves), then
///   ACCEPTED after PD_GRIPPER_TO (1 s), as PX4's payload deliverer.
/// - In lockstep a SET_POSITION_TARGET_GLOBAL_INT steps the vehicle as SET_ATTITUDE_TARGET
///   does.
pub mod px4 {
    /// Main mode MANUAL.
    pub const MAIN_MANUAL: u8 = 1;
    /// Main mode AUTO.
    pub const MAIN_AUTO: u8 = 4;
    /// Main mode OFFBOARD.
    pub const MAIN_OFFBOARD: u8 = 6;
    /// Main mode STABILIZED.
    pub const MAIN_STABILIZED: u8 = 7;
    /// AUTO sub mode LOITER.
    pub const AUTO_LOITER: u8 = 3;
    /// AUTO sub mode MISSION.
    pub const AUTO_MISSION: u8 = 4;
    /// AUTO sub mode RTL.
    pub const AUTO_RTL: u8 = 5;
    /// How long PX4's payload deliverer holds its gripper ack (PD_GRIPPER_TO), ms.
    pub const GRIPPER_ACK_MS: u64 = 1000;

    /// The packed custom_mode.
    pub const fn custom_mode(main: u8, sub: u8) -> u32 {
        ((main as u32) << 16) | ((sub as u32) << 24)
    }

    /// MANUAL, ALTCTL, POSCTL, ACRO, STABILIZED: modes flown on a pilot's sticks.
    pub const fn is_manual(main: u8) -> bool {
        matches!(main, 1 | 2 | 3 | 5 | 7)
    }
}

impl Mode {
    /// PX4's custom_mode for this mode ([`px4`]).
    pub const fn px4_custom_mode(self) -> u32 {
        match self {
            Mode::Manual => px4::custom_mode(px4::MAIN_MANUAL, 0),
            Mode::Fbwa => px4::custom_mode(px4::MAIN_STABILIZED, 0),
            Mode::Circle | Mode::Loiter => px4::custom_mode(px4::MAIN_AUTO, px4::AUTO_LOITER),
            Mode::Auto => px4::custom_mode(px4::MAIN_AUTO, px4::AUTO_MISSION),
            Mode::Rtl => px4::custom_mode(px4::MAIN_AUTO, px4::AUTO_RTL),
            Mode::Guided => px4::custom_mode(px4::MAIN_OFFBOARD, 0),
        }
    }

    /// The mode PX4's (main, sub) selects here, if it can be flown without a pilot's sticks
    /// (the manual modes are [`px4::is_manual`]).
    pub fn from_px4(main: u8, sub: u8) -> Option<Self> {
        match (main, sub) {
            (px4::MAIN_AUTO, px4::AUTO_LOITER) => Some(Mode::Loiter),
            (px4::MAIN_AUTO, px4::AUTO_RTL) => Some(Mode::Rtl),
            (px4::MAIN_AUTO, 0) | (px4::MAIN_AUTO, px4::AUTO_MISSION) => Some(Mode::Auto),
            (px4::MAIN_OFFBOARD, _) => Some(Mode::Guided),
            _ => None,
        }
    }

    /// PX4's name (as QGroundControl and pymavlink spell it).
    pub fn px4_name(self) -> &'static str {
        match self {
            Mode::Manual => "MANUAL",
            Mode::Fbwa => "STABILIZED",
            Mode::Circle | Mode::Loiter => "AUTO.LOITER",
            Mode::Auto => "AUTO.MISSION",
            Mode::Rtl => "AUTO.RTL",
            Mode::Guided => "OFFBOARD",
        }
    }
}

/// Everything a flight controller is built from.
#[derive(Debug, Clone, PartialEq)]
pub struct FcConfig {
    /// The preset's numbers (episode generation on reset, N_z max, payload).
    pub preset: PresetConfig,
    /// Simulator parameters (SIM_* defaults; changed live by PARAM_SET).
    pub sim: SimParams,
    /// Home = origin of the local frame (ground level, flat terrain).
    pub home: Geodetic,
    /// Lockstep: physics only advances on setpoints / MAV_CMD_USER_2, one burst per step.
    pub lockstep: bool,
    /// Real-time speed-up (SIM_SPEEDUP; the server paces with it).
    pub speedup: f64,
    /// MAVLink system id of the vehicle.
    pub system_id: u8,
    /// MAVLink component id of the autopilot.
    pub component_id: u8,
    /// The autopilot it presents itself as.
    pub personality: Personality,
}

impl FcConfig {
    /// docs/design.md's defaults for `preset`: CMAC home, real time at speed-up 1, sysid 1 comp 1.
    pub fn new(preset: Preset) -> Self {
        Self {
            preset: preset.config(),
            sim: SimParams::default(),
            home: Origin::CMAC,
            lockstep: false,
            speedup: 1.0,
            system_id: 1,
            component_id: 1,
            personality: Personality::ArduPlane,
        }
    }

    /// The scenario of `seed` under this configuration (what MAV_CMD_USER_1 regenerates).
    pub fn generate(&self, seed: u64, kind: StartKind) -> Scenario {
        scenario::generate(&self.preset, &self.sim, seed, kind, self.home.alt_m)
    }
}

/// A payload impact, as reported.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImpactReport {
    /// Impact point, m north of home.
    pub n: f64,
    /// Impact point, m east of home.
    pub e: f64,
    /// Impact minus target, north, m.
    pub err_n: f64,
    /// Impact minus target, east, m.
    pub err_e: f64,
    /// Horizontal distance from the target, m.
    pub err_m: f64,
    /// Vehicle time of the release, ms.
    pub release_ms: u64,
    /// Vehicle time of the report (first substep at or after ground contact), ms.
    pub report_ms: u64,
    /// Fall time from the ballistic model, s.
    pub fall_time_s: f64,
}

/// A payload in the air.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Fall {
    /// Where and when it lands (payload::fall at release).
    impact: Impact,
    /// Vehicle time of the release, ms.
    release_ms: u64,
}

/// A navigation target from the mission list.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Waypoint {
    /// Mission sequence number.
    seq: u16,
    /// m north of home.
    n: f64,
    /// m east of home.
    e: f64,
    /// A loiter command: circle it and stop there.
    loiter: bool,
}

/// A GUIDED attitude setpoint.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Setpoint {
    /// Commanded N_z (already clamped to ROLL_LIMIT_DEG).
    nz: f64,
    /// Vehicle time it arrived, ms.
    at_ms: u64,
}

/// A height to climb or sink to.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct AltTarget {
    /// Height above the origin, m.
    pub(crate) h_m: f64,
    /// The vertical speed asked for, m/s (infinite: the vehicle's own limits).
    pub(crate) rate_m_s: f64,
}

/// A GUIDED_CHANGE_HEADING hold.
#[derive(Debug, Clone, Copy, PartialEq)]
struct HeadingHold {
    /// Wanted direction, rad from north.
    target: f64,
    /// Track the course over ground (true) or the heading (false).
    course: bool,
    /// |N_z| cap from the command's max lateral acceleration.
    nz_cap: f64,
}

/// Mean wind, its shift and gusts (SIM_WIND_*, SIM_WSHIFT_*, SIM_GUST_*).
#[derive(Debug, Clone)]
struct WindState {
    /// Mean wind (N, E), m/s, of the last substep: `base`, or on its way to the shift's.
    mean: [f64; 2],
    /// The episode's mean wind before any shift (the scenario's, or SIM_WIND_* set since).
    base: [f64; 2],
    /// The mean wind's change during the episode, if any (SIM_WSHIFT_*).
    shift: Option<WindShift>,
    /// Substep count at which the episode started (episode time 0 of the shift).
    start: u64,
    /// Current gust (N, E), m/s.
    gust: [f64; 2],
    /// Gust Gauss-Markov decay per substep.
    gust_a: f64,
    /// Gust innovation scale per substep.
    gust_b: f64,
    /// Gust draws (stream scenario::GUST_STREAM of the seed).
    rng: ChaCha8Rng,
    /// This episode's gust standard deviation, m/s.
    std: f64,
}

/// The link latency (SIM_LATENCY_MS) and its jitter (SIM_LAT_JITTER), in whole physics
/// steps: what arrived waits, and the telemetry reads the past.
#[derive(Debug, Clone)]
struct Latency {
    /// The latency in substeps (0 = none: without jitter everything acts and is reported at
    /// once).
    substeps: u64,
    /// The jitter J, ms: each message's delay gains a draw from U[0, J] (0 = none, nothing
    /// drawn, so a vehicle without jitter flies as it always has).
    jitter_ms: f64,
    /// Jitter draws, one stream per [`Traffic`] (scenario::JITTER_STREAMS of the episode seed).
    rngs: [ChaCha8Rng; 3],
    /// Substep at which the last message up the link acts: a later one never acts earlier
    /// (a radio link delivers in order).
    uplink_due: u64,
    /// Substep at which the last TIMESYNC answer goes down the link (the same ordering).
    downlink_due: u64,
    /// Setpoints that arrived, with the substep count at which they act.
    setpoints: std::collections::VecDeque<(u64, Setpoint)>,
    /// A release that arrived, with the substep count at which it acts.
    release_at: Option<u64>,
    /// TIMESYNC answers waiting for their downlink delay, in sending order.
    timesyncs: std::collections::VecDeque<TimesyncReply>,
    /// The recent past (substep count, what the telemetry would describe then: state, wind,
    /// sensor readings), oldest first. Without jitter its front is what the telemetry
    /// describes; with jitter it reaches back L + J.
    history: std::collections::VecDeque<(u64, Seen)>,
    /// With jitter, the substep whose state the telemetry describes (drawn per emission,
    /// never moving back).
    seen_at: u64,
}

/// What a jitter draw delays (the index of its RNG stream).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Traffic {
    /// Setpoints and releases.
    Commands = 0,
    /// Telemetry emissions (bursts, the streams due at a substep).
    Telemetry = 1,
    /// TIMESYNC requests and answers.
    Timesync = 2,
}

/// A TIMESYNC answer on its way down a latency link.
#[derive(Debug, Clone, PartialEq)]
struct TimesyncReply {
    /// Substep count at which it is sent.
    send_at: u64,
    /// The answer (tc1 already the time it was processed).
    data: TIMESYNC_DATA,
    /// The requester (its link may not be the one being answered by then).
    to: Dest,
}

impl Latency {
    /// No latency, no jitter, nothing waiting.
    fn new() -> Self {
        Self {
            substeps: 0,
            jitter_ms: 0.0,
            rngs: std::array::from_fn(|_| ChaCha8Rng::seed_from_u64(0)),
            uplink_due: 0,
            downlink_due: 0,
            setpoints: Default::default(),
            release_at: None,
            timesyncs: Default::default(),
            history: Default::default(),
            seen_at: 0,
        }
    }

    /// True when anything waits or the telemetry reads the past.
    fn active(&self) -> bool {
        self.substeps > 0 || self.jitter_ms > 0.0
    }

    /// The largest jitter a draw gives, in substeps.
    fn max_jitter_substeps(&self) -> u64 {
        (self.jitter_ms / timing::PHYSICS_DT_MS as f64).round() as u64
    }

    /// Restarts the jitter draws for the episode of `seed`.
    fn seed(&mut self, seed: u64) {
        for (rng, stream) in self.rngs.iter_mut().zip(scenario::JITTER_STREAMS) {
            *rng = ChaCha8Rng::seed_from_u64(seed);
            rng.set_stream(stream);
        }
    }

    /// One message's delay: the latency plus a jitter draw from `t`'s stream, in whole
    /// substeps (no draw without jitter).
    fn delay(&mut self, t: Traffic) -> u64 {
        if self.jitter_ms <= 0.0 {
            return self.substeps;
        }
        let j = self.rngs[t as usize].random_range(0.0..=self.jitter_ms);
        self.substeps + (j / timing::PHYSICS_DT_MS as f64).round() as u64
    }

    /// The substep at which a message arriving up the link at `now` acts (in arrival order).
    fn uplink(&mut self, now: u64, t: Traffic) -> u64 {
        let due = (now + self.delay(t)).max(self.uplink_due);
        self.uplink_due = due;
        due
    }

    /// The substep at which a message the vehicle sends at `now` leaves the SITL, its
    /// downlink delay spent (in sending order).
    fn downlink(&mut self, now: u64, t: Traffic) -> u64 {
        let due = (now + self.delay(t)).max(self.downlink_due);
        self.downlink_due = due;
        due
    }
}

/// What the telemetry describes: the vehicle's state (now, or `SIM_LATENCY_MS` ago), the
/// wind it flew in and what its sensors read then.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Seen {
    /// The true state.
    pub(crate) state: AircraftState,
    /// The true wind (mean and gust): with the state, the true ground velocity.
    pub(crate) wind: [f64; 2],
    /// The sensors' readings of that instant (the truth with SIM_SENSORS 0).
    pub(crate) sensed: Reading,
    /// The vertical speed, m/s up.
    pub(crate) climb_m_s: f64,
}

/// Where the vehicle is told to go: GUIDED setpoints, LOITER / CIRCLE centres, AUTO progress.
#[derive(Debug, Clone)]
struct Navigation {
    /// Centre of LOITER / CIRCLE.
    loiter_centre: [f64; 2],
    /// Centre GUIDED circles without a setpoint.
    guided_point: [f64; 2],
    /// Current GUIDED attitude setpoint.
    setpoint: Option<Setpoint>,
    /// Current GUIDED heading hold.
    heading: Option<HeadingHold>,
    /// The height GUIDED climbs or sinks to (MAV_CMD_GUIDED_CHANGE_ALTITUDE, PX4's path
    /// setpoint altitude); None holds the height.
    alt_target: Option<AltTarget>,
    /// MISSION_CURRENT seq.
    mission_current: u16,
    /// AUTO has reached its last waypoint (circles it).
    auto_done: bool,
    /// Distance to the AUTO waypoint at the last substep (passing detection).
    prev_wp_dist: f64,
    /// Navigation targets from the mission list.
    waypoints: Vec<Waypoint>,
}

/// The fence: exclusion zones from the fence list and the breach state (report-only).
#[derive(Debug, Clone)]
struct FenceState {
    /// FENCE_ENABLE.
    enable: bool,
    /// Exclusion zones used for breach detection.
    threats: Vec<Threat>,
    /// Fence seq of each entry of `threats` (names the zone in the breach text).
    seq: Vec<u16>,
    /// Index into `threats` of the zone the vehicle is in.
    inside: Option<usize>,
    /// FENCE_STATUS breach_count.
    breach_count: u16,
    /// FENCE_STATUS breach_time (time_boot_ms of the last breach).
    breach_time_ms: u32,
    /// Mission failed by a breach this episode.
    breached: bool,
}

/// The payload: on board, falling, landed.
#[derive(Debug, Clone)]
struct PayloadState {
    /// A payload is on board.
    loaded: bool,
    /// Payloads in the air.
    falls: Vec<Fall>,
    /// The last impact of this episode.
    impact: Option<ImpactReport>,
}

/// The transport-free, clock-free ArduPlane-like flight controller.
#[derive(Debug, Clone)]
pub struct FlightController {
    /// Construction inputs (SIM values in `sim` follow PARAM_SET).
    cfg: FcConfig,
    /// Live simulator parameters used for the next reset.
    sim: SimParams,
    /// Local frame around home.
    origin: Origin,
    /// The episode's fixed world.
    scenario: Scenario,
    /// Aircraft state in local NED.
    state: AircraftState,
    /// Vertical speed, m/s up (a height change, [`FlightController::step_height`]).
    climb_m_s: f64,
    /// Physics at 20 ms.
    integrator: Integrator,
    /// Substeps since boot (the vehicle clock).
    substeps: u64,
    /// Flight mode.
    mode: Mode,
    /// Armed flag (reported in base_mode).
    armed: bool,
    /// Parameter table.
    params: Params,
    /// tan(ROLL_LIMIT_DEG).
    nz_limit: f64,
    /// GUID_TIMEOUT in ms (0 = never).
    guid_timeout_ms: u64,
    /// WP_LOITER_RAD, m (signed: positive clockwise).
    loiter_rad: f64,
    /// WP_RADIUS, m.
    wp_radius: f64,
    /// Course-loop gain, 1/s (0.5 / tau: about 0.7 damping against the N_z lag).
    k_course: f64,
    /// Mean wind and gusts.
    wind: WindState,
    /// GUIDED / LOITER / AUTO navigation state.
    nav: Navigation,
    /// Mission/fence/rally store and upload state machine.
    mission: MissionProtocol,
    /// Drop target (N, E): the first NAV_WAYPOINT with seq >= 1, else the scenario's.
    target: [f64; 2],
    /// Fence (exclusion zones) and breach state.
    fence: FenceState,
    /// The payload on board and in the air.
    payload: PayloadState,
    /// Stream rates and due times.
    streams: Streams,
    /// One-shot substep count for the next lockstep SET_ATTITUDE_TARGET.
    pending_advance: Option<u32>,
    /// The link latency and what waits for it.
    latency: Latency,
    /// The episode's sensor model and estimator state (SIM_SENSORS, SIM_WEST_*, ...).
    sensors: Estimator,
    /// The estimator's noise draws (stream scenario::SENSOR_STREAM of the episode seed;
    /// untouched with SIM_SENSORS 0).
    sensor_rng: ChaCha8Rng,
    /// Id of the last chunked STATUSTEXT.
    text_id: u16,
    /// PX4: vehicle time (ms) the last setpoint of any kind arrived (the OFFBOARD signal).
    offboard_seen_ms: Option<u64>,
    /// PX4: COM_OF_LOSS_T, ms.
    of_loss_ms: u64,
    /// PX4: the gripper's final COMMAND_ACKs, (due vehicle ms, requester).
    gripper_acks: Vec<(u64, MavHeader)>,
}

/// Default WP_LOITER_RAD: 1.5 times the tightest turn of the preset's fastest airframe, rounded
/// up to 10 m (120 m small, 1110 m paper): every episode's airframe can fly it.
pub fn default_loiter_radius(p: &PresetConfig) -> f64 {
    let v = p.airspeed_m_s[1];
    let r = 1.5 * v * v / (crate::atmosphere::G0 * p.nz_max.max(0.1));
    (r / 10.0).ceil() * 10.0
}

/// Default WP_RADIUS: 30 m on the small preset (ArduPlane-class), 200 m on the paper's.
pub fn default_wp_radius(p: &PresetConfig) -> f64 {
    if p.airspeed_m_s[1] > 60.0 {
        200.0
    } else {
        30.0
    }
}

/// The mission list of a scenario: seq 0 home (frame GLOBAL, AMSL), seq 1 the target
/// (NAV_WAYPOINT, frame GLOBAL_RELATIVE_ALT, at the scenario height).
pub fn mission_items(origin: &Origin, s: &Scenario) -> Vec<MISSION_ITEM_INT_DATA> {
    let home = origin.geo;
    let tgt = origin.to_geodetic(geo::Ned {
        n: s.target[0],
        e: s.target[1],
        d: 0.0,
    });
    let item = |seq, lat, lon, z, frame| MISSION_ITEM_INT_DATA {
        seq,
        x: geo::units::deg_to_e7(lat),
        y: geo::units::deg_to_e7(lon),
        z: z as f32,
        command: MavCmd::MAV_CMD_NAV_WAYPOINT,
        frame,
        autocontinue: 1,
        mission_type: MavMissionType::MAV_MISSION_TYPE_MISSION,
        ..Default::default()
    };
    vec![
        item(
            0,
            home.lat_deg,
            home.lon_deg,
            home.alt_m,
            MavFrame::MAV_FRAME_GLOBAL,
        ),
        item(
            1,
            tgt.lat_deg,
            tgt.lon_deg,
            s.alt_m,
            MavFrame::MAV_FRAME_GLOBAL_RELATIVE_ALT,
        ),
    ]
}

/// The fence list of a scenario: one NAV_FENCE_CIRCLE_EXCLUSION per threat (frame 0, z = 0,
/// param1 = radius).
pub fn fence_items(origin: &Origin, s: &Scenario) -> Vec<MISSION_ITEM_INT_DATA> {
    s.threats
        .iter()
        .enumerate()
        .map(|(i, t)| {
            let g = origin.to_geodetic(geo::Ned {
                n: t.n,
                e: t.e,
                d: 0.0,
            });
            MISSION_ITEM_INT_DATA {
                seq: i as u16,
                param1: t.radius_m as f32,
                x: geo::units::deg_to_e7(g.lat_deg),
                y: geo::units::deg_to_e7(g.lon_deg),
                z: 0.0,
                command: MavCmd::MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION,
                frame: MavFrame::MAV_FRAME_GLOBAL,
                mission_type: MavMissionType::MAV_MISSION_TYPE_FENCE,
                ..Default::default()
            }
        })
        .collect()
}

/// A STATUSTEXT message (text up to 50 bytes; see [`push_statustext`] for longer ones).
pub fn statustext(severity: MavSeverity, text: &str) -> MavMessage {
    MavMessage::STATUSTEXT(STATUSTEXT_DATA {
        severity,
        text: text.into(),
        id: 0,
        chunk_seq: 0,
    })
}

/// Appends `text` as STATUSTEXT for every link: one message when it fits in 50 bytes, else
/// MAVLink 2 chunks (same non-zero `id`, `chunk_seq` 0, 1, ..., the last chunk shorter than
/// 50 bytes, an empty one added if needed) as ArduPilot sends long texts.
pub fn push_statustext(
    out: &mut Vec<Outgoing>,
    severity: MavSeverity,
    text: &str,
    next_id: &mut u16,
) {
    let b = text.as_bytes();
    if b.len() <= 50 {
        out.push(Outgoing {
            msg: statustext(severity, text),
            to: Dest::All,
        });
        return;
    }
    *next_id = next_id.wrapping_add(1).max(1);
    let mut seq = 0u8;
    let mut k = 0;
    loop {
        let end = (k + 50).min(b.len());
        let mut data = [0u8; 50];
        data[..end - k].copy_from_slice(&b[k..end]);
        out.push(Outgoing {
            msg: MavMessage::STATUSTEXT(STATUSTEXT_DATA {
                severity,
                text: mavlink::types::CharArray::new(data),
                id: *next_id,
                chunk_seq: seq,
            }),
            to: Dest::All,
        });
        if end - k < 50 {
            break;
        }
        k = end;
        seq = seq.wrapping_add(1);
    }
}

fn range_opt(lo: f64, hi: f64) -> Option<[f64; 2]> {
    if hi > 0.0 && hi >= lo {
        Some([lo, hi])
    } else {
        None
    }
}

/// One 20 ms step of the Gauss-Markov gust: decay `a`, innovation scale `b`, two independent
/// normals, one per axis (the aircraft's gust, and a falling payload's run ahead of it).
fn gust_step(gust: [f64; 2], a: f64, b: f64, rng: &mut ChaCha8Rng) -> [f64; 2] {
    let (x, y) = crate::scenario::normal_pair(rng);
    [a * gust[0] + b * x, a * gust[1] + b * y]
}

impl FlightController {
    /// A vehicle flying `scenario` (airborne, armed, LOITER at the start pose).
    pub fn new(cfg: FcConfig, scenario: Scenario) -> Self {
        let origin = Origin::new(cfg.home);
        let sim = cfg.sim.clone();
        let nz_limit = cfg.preset.nz_max;
        let d = ParamDefaults {
            roll_limit_deg: cfg.preset.roll_limit_deg(),
            loiter_rad_m: default_loiter_radius(&cfg.preset),
            wp_radius_m: default_wp_radius(&cfg.preset),
            airspeed_m_s: scenario.airspeed_m_s,
            wind_ne: scenario.wind_ne_m_s,
            wind_speed_range: sim.wind_speed_range.unwrap_or([0.0, 0.0]),
            gust_std: scenario.gust_std_m_s,
            gust_tau: sim.gust_tau_s,
            gust_range: sim.gust_std_range.unwrap_or([0.0, 0.0]),
            gust_fall: sim.gust_fall.param(),
            latency_ms: scenario.latency_ms,
            latency_range: sim.latency_range_ms.unwrap_or([0.0, 0.0]),
            latency_jitter_ms: sim.latency_jitter_ms,
            sensors: sim.sensors.param(),
            wind_est_start: sim.wind_est_start_ne_m_s,
            wind_est_tau: sim.wind_est_tau_s,
            wind_est_noise: sim.wind_est_noise_m_s,
            wind_est_heading_bias: sim.wind_est_heading_bias,
            airspeed_scale: sim.airspeed_scale,
            airspeed_noise: sim.airspeed_noise_m_s,
            gps_noise: sim.gps_noise_m,
            gps_vel_noise: sim.gps_vel_noise_m_s,
            wind_shift: sim.wind_shift_ne_m_s,
            wind_shift_at: sim.wind_shift_at_s,
            wind_shift_over: sim.wind_shift_over_s,
            eta_turn: scenario.airframe.eta_turn,
            eta_range: sim.eta_turn_range.unwrap_or([0.0, 0.0]),
            tau: scenario.airframe.tau_s,
            tau_range: sim.tau_range.unwrap_or([0.0, 0.0]),
            speedup: cfg.speedup,
            seed: scenario.seed,
            lockstep: cfg.lockstep,
            preset: match cfg.preset.preset {
                Preset::Paper => 0,
                Preset::Small => 1,
            },
            sysid: cfg.system_id,
        };
        let mut params = Params::new(&d);
        if cfg.personality == Personality::Px4 {
            params.add_px4();
        }
        let mut fc = Self {
            mission: MissionProtocol::new(
                mission_items(&origin, &scenario),
                fence_items(&origin, &scenario),
            ),
            climb_m_s: 0.0,
            integrator: Integrator::new(scenario.airframe, timing::PHYSICS_DT),
            state: AircraftState::default(),
            substeps: 0,
            mode: Mode::Loiter,
            armed: true,
            nz_limit,
            guid_timeout_ms: 3000,
            loiter_rad: d.loiter_rad_m,
            wp_radius: d.wp_radius_m,
            k_course: 1.0,
            wind: WindState {
                mean: scenario.wind_ne_m_s,
                base: scenario.wind_ne_m_s,
                shift: None,
                start: 0,
                gust: [0.0; 2],
                gust_a: 1.0,
                gust_b: 0.0,
                rng: ChaCha8Rng::seed_from_u64(0),
                std: 0.0,
            },
            nav: Navigation {
                loiter_centre: [0.0; 2],
                guided_point: [0.0; 2],
                setpoint: None,
                heading: None,
                alt_target: None,
                mission_current: 1,
                auto_done: false,
                prev_wp_dist: f64::INFINITY,
                waypoints: Vec::new(),
            },
            target: scenario.target,
            fence: FenceState {
                enable: true,
                threats: Vec::new(),
                seq: Vec::new(),
                inside: None,
                breach_count: 0,
                breach_time_ms: 0,
                breached: false,
            },
            payload: PayloadState {
                loaded: true,
                falls: Vec::new(),
                impact: None,
            },
            streams: Streams::new(),
            pending_advance: None,
            latency: Latency::new(),
            sensors: Estimator::new(SensorConfig::default(), &mut ChaCha8Rng::seed_from_u64(0)),
            sensor_rng: ChaCha8Rng::seed_from_u64(0),
            text_id: 0,
            offboard_seen_ms: None,
            of_loss_ms: 1000,
            gripper_acks: Vec::new(),
            params,
            origin,
            sim,
            cfg,
            scenario,
        };
        fc.start_episode();
        fc
    }

    /// Puts the vehicle at the scenario's start (shared by `new` and resets).
    fn start_episode(&mut self) {
        let s = &self.scenario;
        self.state = AircraftState {
            n: s.start.n,
            e: s.start.e,
            h: s.alt_m,
            psi: s.start.psi,
            nz: 0.0,
            airspeed: s.airspeed_m_s,
        };
        self.wind.mean = s.wind_ne_m_s;
        self.wind.base = s.wind_ne_m_s;
        self.wind.shift = self.sim.wind_shift();
        self.wind.start = self.substeps;
        self.wind.gust = [0.0; 2];
        let mut rng = ChaCha8Rng::seed_from_u64(s.seed);
        rng.set_stream(scenario::GUST_STREAM);
        self.wind.rng = rng;
        self.latency.seed(s.seed);
        self.mode = Mode::Loiter;
        self.armed = true;
        self.nav.loiter_centre = [s.start.n, s.start.e];
        self.nav.guided_point = self.nav.loiter_centre;
        self.nav.setpoint = None;
        self.nav.heading = None;
        self.nav.alt_target = None;
        self.climb_m_s = 0.0;
        self.nav.mission_current = 1;
        self.nav.auto_done = false;
        self.nav.prev_wp_dist = f64::INFINITY;
        self.fence.inside = None;
        self.fence.breach_count = 0;
        self.fence.breach_time_ms = 0;
        self.fence.breached = false;
        self.payload.loaded = true;
        self.payload.falls.clear();
        self.payload.impact = None;
        self.pending_advance = None;
        self.wind.std = s.gust_std_m_s;
        let latency_ms = s.latency_ms;
        self.params.put("SIM_GUST_STD", self.wind.std);
        let af = s.airframe;
        let seed = s.seed;
        let airspeed = s.airspeed_m_s;
        let wind = s.wind_ne_m_s;
        self.params.put("AIRSPEED_CRUISE", airspeed);
        self.params.put("SIM_SEED", seed as f64);
        self.params.put("SIM_ETA_TURN", af.eta_turn);
        self.params.put("SIM_TAU", af.tau_s);
        self.put_wind_params(wind);
        self.rebuild_airframe(af);
        self.refresh_gust();
        self.refresh_mean();
        self.restart_sensors();
        // After the wind and the sensors: the telemetry's past starts with their readings.
        self.set_latency(latency_ms, self.sim.latency_jitter_ms);
        self.refresh_mission();
        self.refresh_fence();
        // An episode's first decision must not see a breach already inside (the start is
        // clear of every generated threat; an uploaded fence may not be).
        self.fence.inside = self.threat_at(self.state.n, self.state.e);
    }

    fn put_wind_params(&mut self, w: [f64; 2]) {
        let (spd, dir) = params::wind_speed_dir(w);
        self.params.put("SIM_WIND_N", w[0]);
        self.params.put("SIM_WIND_E", w[1]);
        self.params.put("SIM_WIND_SPD", spd);
        self.params.put("SIM_WIND_DIR", dir);
    }

    fn rebuild_airframe(&mut self, af: Airframe) {
        let af = Airframe {
            nz_limit: self.nz_limit,
            ..af
        };
        self.integrator = Integrator::new(af, timing::PHYSICS_DT);
        self.k_course = 0.5 / af.tau_s.max(0.1);
    }

    /// Sets the link latency and its jitter (ms; non-finite or negative = 0; the latency in
    /// whole physics steps, rounded) and forgets what waited under the old ones; the
    /// telemetry's past starts now.
    pub(crate) fn set_latency(&mut self, ms: f64, jitter_ms: f64) {
        let clean = |v: f64| if v.is_finite() { v.max(0.0) } else { 0.0 };
        let (ms, jitter_ms) = (clean(ms), clean(jitter_ms));
        self.params.put("SIM_LATENCY_MS", ms);
        self.params.put("SIM_LAT_JITTER", jitter_ms);
        let now = (self.substeps, self.seen_now());
        let l = &mut self.latency;
        l.substeps = (ms / timing::PHYSICS_DT_MS as f64).round() as u64;
        l.jitter_ms = jitter_ms;
        l.uplink_due = 0;
        l.downlink_due = 0;
        l.setpoints.clear();
        l.release_at = None;
        l.timesyncs.clear();
        l.history.clear();
        l.history.push_back(now);
        l.seen_at = now.0;
    }

    /// The link latency in ms of vehicle time (whole physics steps).
    pub fn latency_ms(&self) -> u64 {
        self.latency.substeps * timing::PHYSICS_DT_MS as u64
    }

    /// The link latency's jitter J in ms (SIM_LAT_JITTER; each delay draws from U[0, J]).
    pub fn latency_jitter_ms(&self) -> f64 {
        self.latency.jitter_ms
    }

    /// What the telemetry describes now: the state `SIM_LATENCY_MS` ago (with jitter, the
    /// one the last emission drew; the oldest kept right after a reset), or the present
    /// without latency.
    pub(crate) fn seen(&self) -> Seen {
        let h = &self.latency.history;
        let entry = if self.latency.jitter_ms > 0.0 {
            let newer = h.partition_point(|e| e.0 <= self.latency.seen_at);
            h.get(newer.saturating_sub(1))
        } else if self.latency.substeps > 0 {
            h.front()
        } else {
            None
        };
        match entry {
            Some(&(_, seen)) => seen,
            None => self.seen_now(),
        }
    }

    /// What the telemetry would describe without latency: the state, wind and readings now.
    fn seen_now(&self) -> Seen {
        let wind = self.wind_ne();
        Seen {
            state: self.state,
            wind,
            sensed: self.sensors.reading(wind, self.state.airspeed),
            climb_m_s: self.climb_m_s,
        }
    }

    /// Draws the age of what the next telemetry emission describes (with jitter only):
    /// L + U[0, J], but never a state older than the last emission's.
    pub(crate) fn age_telemetry(&mut self) {
        if self.latency.jitter_ms <= 0.0 {
            return;
        }
        let at = self
            .substeps
            .saturating_sub(self.latency.delay(Traffic::Telemetry));
        self.latency.seen_at = self.latency.seen_at.max(at);
    }

    /// A GUIDED setpoint that arrived now: it acts after the link's delay.
    pub(crate) fn arrive_setpoint(&mut self, nz: f64) {
        if !self.latency.active() {
            self.nav.setpoint = Some(Setpoint {
                nz,
                at_ms: self.time_ms(),
            });
            self.nav.heading = None;
        } else {
            let due = self.latency.uplink(self.substeps, Traffic::Commands);
            let at_ms = due * timing::PHYSICS_DT_MS as u64;
            self.latency
                .setpoints
                .push_back((due, Setpoint { nz, at_ms }));
        }
    }

    /// A release that arrived now: at once without latency (true if a payload left), else
    /// scheduled (true if one is on board).
    pub(crate) fn arrive_release(&mut self) -> bool {
        if !self.latency.active() {
            self.release_payload()
        } else {
            if self.latency.release_at.is_none() {
                self.latency.release_at =
                    Some(self.latency.uplink(self.substeps, Traffic::Commands));
            }
            self.payload.loaded
        }
    }

    /// A TIMESYNC request (tc1 = 0) that arrived now from `from`: answered at once without
    /// latency, else processed after the uplink delay and sent after the downlink delay.
    pub(crate) fn arrive_timesync(&mut self, from: MavHeader, ts1: i64, out: &mut Vec<Outgoing>) {
        // tc1 = 0 would read as a request (at vehicle time 0, before the first step): 1 ns.
        let answer = |at: u64| TIMESYNC_DATA {
            tc1: ((at * timing::PHYSICS_DT_MS as u64 * 1_000_000) as i64).max(1),
            ts1,
            target_system: from.system_id as u8,
            target_component: from.component_id,
        };
        if !self.latency.active() {
            out.push(Outgoing {
                msg: MavMessage::TIMESYNC(answer(self.substeps)),
                to: Dest::Reply,
            });
            return;
        }
        let processed = self.latency.uplink(self.substeps, Traffic::Timesync);
        let send_at = self.latency.downlink(processed, Traffic::Timesync);
        if send_at <= self.substeps {
            // No delay drawn either way: nothing waits ahead of it (the queue is in order).
            out.push(Outgoing {
                msg: MavMessage::TIMESYNC(answer(processed)),
                to: Dest::Reply,
            });
            return;
        }
        self.latency.timesyncs.push_back(TimesyncReply {
            send_at,
            data: answer(processed),
            to: Dest::Sys {
                system_id: from.system_id,
                component_id: from.component_id,
            },
        });
    }

    /// Sends the TIMESYNC answers whose downlink delay is over (at the end of a substep).
    fn send_due_timesyncs(&mut self, out: &mut Vec<Outgoing>) {
        let now = self.substeps;
        let q = &mut self.latency.timesyncs;
        while let Some(r) = q.pop_front() {
            if r.send_at > now {
                q.push_front(r);
                break;
            }
            out.push(Outgoing {
                msg: MavMessage::TIMESYNC(r.data),
                to: r.to,
            });
        }
    }

    /// Applies what has waited out the latency (at the start of a substep).
    fn apply_arrived(&mut self, out: &mut Vec<Outgoing>) {
        while let Some(&(due, sp)) = self.latency.setpoints.front() {
            if due > self.substeps {
                break;
            }
            self.latency.setpoints.pop_front();
            if self.mode == Mode::Guided {
                self.nav.setpoint = Some(sp);
                self.nav.heading = None;
            }
        }
        if self
            .latency
            .release_at
            .is_some_and(|due| due <= self.substeps)
        {
            self.latency.release_at = None;
            if self.release_payload() {
                out.push(Outgoing {
                    msg: statustext(MavSeverity::MAV_SEVERITY_INFO, "Gripper load released"),
                    to: Dest::All,
                });
            }
        }
    }

    /// Keeps the telemetry's past: at the front the newest state at or before `now - latency`
    /// (with jitter `now - latency - J`, or the state last described if newer: what an
    /// emission may still describe).
    fn remember(&mut self) {
        let now = self.seen_now();
        let l = &mut self.latency;
        l.history.push_back((self.substeps, now));
        let mut oldest = self.substeps.saturating_sub(l.substeps);
        if l.jitter_ms > 0.0 {
            oldest = oldest
                .saturating_sub(l.max_jitter_substeps())
                .max(l.seen_at);
        }
        let h = &mut l.history;
        while h.len() > 1 && h[1].0 <= oldest {
            h.pop_front();
        }
    }

    fn refresh_gust(&mut self) {
        let std = self.wind.std.max(0.0);
        if std > 0.0 {
            let a = (-timing::PHYSICS_DT / self.sim.gust_tau_s.max(0.1)).exp();
            self.wind.gust_a = a;
            self.wind.gust_b = std * (1.0 - a * a).sqrt();
        } else {
            self.wind.gust_a = 1.0;
            self.wind.gust_b = 0.0;
            self.wind.gust = [0.0; 2];
        }
    }

    /// Rebuilds waypoints and the target from the MISSION list.
    fn refresh_mission(&mut self) {
        self.nav.waypoints.clear();
        let mut target = None;
        for it in self.mission.items(MavMissionType::MAV_MISSION_TYPE_MISSION) {
            if it.seq == 0 || !mission::is_global(it.frame) || (it.x == 0 && it.y == 0) {
                continue;
            }
            let loiter = match it.command {
                MavCmd::MAV_CMD_NAV_WAYPOINT => false,
                MavCmd::MAV_CMD_NAV_LOITER_UNLIM
                | MavCmd::MAV_CMD_NAV_LOITER_TURNS
                | MavCmd::MAV_CMD_NAV_LOITER_TIME
                | MavCmd::MAV_CMD_NAV_LOITER_TO_ALT => true,
                _ => continue,
            };
            let p = self.origin.to_ned(Geodetic {
                lat_deg: geo::units::e7_to_deg(it.x),
                lon_deg: geo::units::e7_to_deg(it.y),
                alt_m: self.origin.geo.alt_m,
            });
            if !loiter && target.is_none() {
                target = Some([p.n, p.e]);
            }
            self.nav.waypoints.push(Waypoint {
                seq: it.seq,
                n: p.n,
                e: p.e,
                loiter,
            });
        }
        self.target = target.unwrap_or(self.scenario.target);
    }

    /// Rebuilds the exclusion zones from the FENCE list.
    fn refresh_fence(&mut self) {
        self.fence.threats.clear();
        self.fence.seq.clear();
        for it in self.mission.items(MavMissionType::MAV_MISSION_TYPE_FENCE) {
            if it.command != MavCmd::MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION {
                continue;
            }
            let p = self.origin.to_ned(Geodetic {
                lat_deg: geo::units::e7_to_deg(it.x),
                lon_deg: geo::units::e7_to_deg(it.y),
                alt_m: self.origin.geo.alt_m,
            });
            self.fence.threats.push(Threat {
                n: p.n,
                e: p.e,
                radius_m: it.param1 as f64,
            });
            self.fence.seq.push(it.seq);
        }
        // The generated threats exactly (the fence items carry them quantised to degE7).
        if self.fence.threats.len() == self.scenario.threats.len()
            && self
                .fence
                .threats
                .iter()
                .zip(&self.scenario.threats)
                .all(|(a, b)| {
                    (a.n - b.n).abs() < 0.05
                        && (a.e - b.e).abs() < 0.05
                        && a.radius_m == b.radius_m as f32 as f64
                })
        {
            self.fence.threats.clone_from(&self.scenario.threats);
        }
        self.fence.inside = None;
    }

    /// Regenerates the episode of `seed` (see the module doc) and announces it.
    pub fn reset(&mut self, seed: u32, kind: StartKind, out: &mut Vec<Outgoing>) {
        let sc = scenario::generate(
            &self.cfg.preset,
            &self.sim,
            seed as u64,
            kind,
            self.cfg.home.alt_m,
        );
        self.load_scenario(sc);
        let k = match kind {
            StartKind::Guidance => "guidance",
            StartKind::Aiming => "aiming",
        };
        out.push(Outgoing {
            msg: statustext(
                MavSeverity::MAV_SEVERITY_INFO,
                &format!("Episode reset: seed {seed} ({k})"),
            ),
            to: Dest::All,
        });
    }

    /// Flies `scenario` from its start (serves its mission and fence), keeping the clock.
    pub fn load_scenario(&mut self, scenario: Scenario) {
        self.mission.replace(
            mission_items(&self.origin, &scenario),
            fence_items(&self.origin, &scenario),
        );
        self.scenario = scenario;
        self.start_episode();
    }

    // ----- accessors -----

    /// Vehicle clock, ms since boot.
    pub fn time_ms(&self) -> u64 {
        self.substeps * timing::PHYSICS_DT_MS as u64
    }
    /// Vehicle clock as MAVLink's time_boot_ms.
    pub fn time_boot_ms(&self) -> u32 {
        self.time_ms() as u32
    }
    /// Substeps since boot.
    pub fn substeps(&self) -> u64 {
        self.substeps
    }
    /// Aircraft state.
    pub fn state(&self) -> &AircraftState {
        &self.state
    }
    /// The episode's scenario (as generated or loaded; uploads do not change it).
    pub fn scenario(&self) -> &Scenario {
        &self.scenario
    }
    /// The configuration the controller was built with.
    pub fn config(&self) -> &FcConfig {
        &self.cfg
    }
    /// Live simulator parameters (used by the next reset).
    pub fn sim_params(&self) -> &SimParams {
        &self.sim
    }
    /// The local frame.
    pub fn origin(&self) -> &Origin {
        &self.origin
    }
    /// Flight mode.
    pub fn mode(&self) -> Mode {
        self.mode
    }
    /// Armed flag.
    pub fn armed(&self) -> bool {
        self.armed
    }
    /// A payload is on board.
    pub fn payload_loaded(&self) -> bool {
        self.payload.loaded
    }
    /// Payloads released and not yet on the ground.
    pub fn payloads_falling(&self) -> usize {
        self.payload.falls.len()
    }
    /// The last impact of this episode.
    pub fn impact(&self) -> Option<&ImpactReport> {
        self.payload.impact.as_ref()
    }
    /// The vehicle entered an exclusion zone this episode.
    pub fn breached(&self) -> bool {
        self.fence.breached
    }
    /// FENCE_STATUS breach_count this episode.
    pub fn breach_count(&self) -> u16 {
        self.fence.breach_count
    }
    /// Exclusion zones in force (generated or uploaded).
    pub fn threats(&self) -> &[Threat] {
        &self.fence.threats
    }
    /// Drop target (N, E).
    pub fn target(&self) -> [f64; 2] {
        self.target
    }
    /// Wind now (mean + gust), air velocity N, E.
    pub fn wind_ne(&self) -> [f64; 2] {
        [
            self.wind.mean[0] + self.wind.gust[0],
            self.wind.mean[1] + self.wind.gust[1],
        ]
    }
    /// The mean wind now (the episode's, or on its way along SIM_WSHIFT_*), air velocity
    /// N, E: [`FlightController::wind_ne`] without the gust.
    pub fn mean_wind_ne(&self) -> [f64; 2] {
        self.wind.mean
    }
    /// The sensor model (SIM_SENSORS).
    pub fn sensor_model(&self) -> SensorModel {
        self.sensors.model()
    }
    /// What the sensors read now, without latency: the wind WIND would report (the estimate
    /// plus its noise with SIM_SENSORS 1; the true [`FlightController::wind_ne`] with 0), the
    /// airspeed of VFR_HUD and the GPS errors. Telemetry describes these SIM_LATENCY_MS ago.
    pub fn sensor_reading(&self) -> Reading {
        self.seen_now().sensed
    }
    /// The wind estimate now, before its reporting noise, air velocity N, E (SIM_SENSORS 1;
    /// with 0, the true [`FlightController::wind_ne`], which WIND then reports).
    pub fn wind_estimate_ne(&self) -> [f64; 2] {
        match self.sensors.model() {
            SensorModel::Truth => self.wind_ne(),
            SensorModel::Realistic => self.sensors.wind_estimate(),
        }
    }
    /// Ground velocity (N, E).
    pub fn ground_velocity(&self) -> [f64; 2] {
        self.state.ground_velocity(self.wind_ne())
    }
    /// Lockstep vehicle.
    pub fn lockstep(&self) -> bool {
        self.cfg.lockstep
    }
    /// SIM_SPEEDUP (the server's real-time pacing).
    pub fn speedup(&self) -> f64 {
        self.params.value("SIM_SPEEDUP")
    }
    /// The parameter table.
    pub fn params(&self) -> &Params {
        &self.params
    }
    /// The mission/fence/rally store.
    pub fn mission(&self) -> &MissionProtocol {
        &self.mission
    }
    /// MAVLink system id.
    pub fn system_id(&self) -> u8 {
        self.cfg.system_id
    }
    /// MAVLink component id.
    pub fn component_id(&self) -> u8 {
        self.cfg.component_id
    }

    // ----- physics and autopilot -----

    /// Advances the vehicle clock by `substeps` physics steps of 20 ms: autopilot, physics,
    /// fence, payload, mission retries, and (not in lockstep) the streams that fall due.
    pub fn advance(&mut self, substeps: u32, out: &mut Vec<Outgoing>) {
        for _ in 0..substeps {
            if self.latency.active() {
                self.apply_arrived(out);
            }
            let nz_cmd = self.nz_command(out);
            if self.wind.gust_b > 0.0 {
                self.step_gust();
            }
            if self.wind.shift.is_some() {
                // The mean of the instant this substep ends (as the gust just drawn).
                self.wind.mean = self.mean_wind_at(self.substeps + 1);
            }
            let wind = self.wind_ne();
            self.integrator.step(&mut self.state, nz_cmd, wind);
            self.step_height();
            self.substeps += 1;
            if self.sensors.model() != SensorModel::Truth {
                let s = &self.state;
                let air = [s.airspeed * s.psi.cos(), s.airspeed * s.psi.sin()];
                self.sensors.step(
                    timing::PHYSICS_DT,
                    wind,
                    air,
                    self.state.nz,
                    self.cfg.preset.nz_max,
                    &mut self.sensor_rng,
                );
            }
            if self.latency.active() {
                self.remember();
                if !self.latency.timesyncs.is_empty() {
                    self.send_due_timesyncs(out);
                }
            }
            if self.fence.enable && !self.fence.threats.is_empty() {
                self.check_fence(out);
            }
            if !self.payload.falls.is_empty() {
                self.check_impacts(out);
            }
            self.send_due_gripper_acks(out);
            let now = self.time_ms();
            if let Some(d) = self.mission.next_deadline_ms() {
                if now >= d {
                    self.mission.tick(now, out);
                }
            }
            if !self.cfg.lockstep && now >= self.streams.earliest() {
                self.emit_streams(now, out);
            }
        }
    }

    /// One physics step of the height: toward the target height (GUIDED only, else held) at
    /// the preset's [`crate::preset::Vertical`] rates.
    fn step_height(&mut self) {
        let target = self.nav.alt_target.filter(|_| self.mode == Mode::Guided);
        self.climb_m_s = match target {
            Some(t) => {
                let v = self.cfg.preset.vertical();
                let err = t.h_m - self.state.h;
                let up = v.climb_max_m_s.min(t.rate_m_s);
                let down = v.sink_max_m_s.min(t.rate_m_s);
                if err.abs() < 0.005 {
                    // Held (a target at the height it has: no creep from float rounding).
                    0.0
                } else {
                    (err / v.tau_s.max(timing::PHYSICS_DT)).clamp(-down, up)
                }
            }
            None => 0.0,
        };
        self.state.h += self.climb_m_s * timing::PHYSICS_DT;
    }

    /// The mean wind at substep count `substep` (the shift's, else the base).
    fn mean_wind_at(&self, substep: u64) -> [f64; 2] {
        let w = &self.wind;
        match w.shift {
            Some(sh) => {
                let t = substep.saturating_sub(w.start) as f64 * timing::PHYSICS_DT;
                sh.mean_at(w.base, t)
            }
            None => w.base,
        }
    }

    /// Sets the mean wind of now from the base and the shift (after either changed).
    pub(crate) fn refresh_mean(&mut self) {
        self.wind.mean = self.mean_wind_at(self.substeps);
    }

    /// A new estimator for the episode (SIM_SENSORS and SIM_WEST_* as they are now): the
    /// wind estimate at its start, the noise draws from the start of stream
    /// scenario::SENSOR_STREAM of the episode seed.
    pub(crate) fn restart_sensors(&mut self) {
        let mut rng = ChaCha8Rng::seed_from_u64(self.scenario.seed);
        rng.set_stream(scenario::SENSOR_STREAM);
        self.sensors = Estimator::new(SensorConfig::of(&self.sim), &mut rng);
        self.sensor_rng = rng;
    }

    fn step_gust(&mut self) {
        let w = &mut self.wind;
        w.gust = gust_step(w.gust, w.gust_a, w.gust_b, &mut w.rng);
    }

    fn threat_at(&self, n: f64, e: f64) -> Option<usize> {
        crate::sensor::inside_threat(&self.fence.threats, [n, e])
    }

    fn check_fence(&mut self, out: &mut Vec<Outgoing>) {
        let now_in = self.threat_at(self.state.n, self.state.e);
        if let Some(i) = now_in.filter(|_| now_in != self.fence.inside) {
            self.fence.breach_count = self.fence.breach_count.wrapping_add(1);
            self.fence.breach_time_ms = self.time_boot_ms();
            self.fence.breached = true;
            out.push(Outgoing {
                msg: statustext(
                    MavSeverity::MAV_SEVERITY_CRITICAL,
                    &format!("Fence breach: exclusion zone {}", self.fence.seq[i]),
                ),
                to: Dest::All,
            });
            self.fence.inside = now_in;
            out.push(Outgoing {
                msg: self.fence_status(),
                to: Dest::All,
            });
        } else if now_in.is_none() && self.fence.inside.is_some() {
            self.fence.inside = None;
        }
    }

    fn check_impacts(&mut self, out: &mut Vec<Outgoing>) {
        let now = self.time_ms();
        let mut k = 0;
        while k < self.payload.falls.len() {
            let f = self.payload.falls[k];
            let due = f.release_ms as f64 + f.impact.fall_time_s * 1000.0;
            if (now as f64) < due {
                k += 1;
                continue;
            }
            self.payload.falls.swap_remove(k);
            let err_n = f.impact.n - self.target[0];
            let err_e = f.impact.e - self.target[1];
            let rep = ImpactReport {
                n: f.impact.n,
                e: f.impact.e,
                err_n,
                err_e,
                err_m: err_n.hypot(err_e),
                release_ms: f.release_ms,
                report_ms: now,
                fall_time_s: f.impact.fall_time_s,
            };
            self.payload.impact = Some(rep);
            let text = format!(
                "Payload impact: {:.1} m from target ({:.1} N, {:.1} E)",
                rep.err_m, err_n, err_e
            );
            push_statustext(
                out,
                MavSeverity::MAV_SEVERITY_INFO,
                &text,
                &mut self.text_id,
            );
            let tb = self.time_boot_ms();
            for (name, v) in [
                ("IMPACT_ERR", rep.err_m),
                ("IMPACT_N", err_n),
                ("IMPACT_E", err_e),
            ] {
                out.push(Outgoing {
                    msg: MavMessage::NAMED_VALUE_FLOAT(NAMED_VALUE_FLOAT_DATA {
                        time_boot_ms: tb,
                        value: v as f32,
                        name: name.into(),
                    }),
                    to: Dest::All,
                });
            }
        }
    }

    /// Releases the payload now with the vehicle's full 3-D ground velocity; false if none.
    fn release_payload(&mut self) -> bool {
        if !self.payload.loaded {
            return false;
        }
        self.payload.loaded = false;
        let wind = self.wind_ne();
        let v = self.state.ground_velocity(wind);
        let release = FallState {
            pos: [self.state.n, self.state.e, -self.state.h],
            vel: [v[0], v[1], -self.climb_m_s],
        };
        let (payload, alt) = (&self.cfg.preset.payload, self.cfg.home.alt_m);
        let evolving = self.sim.gust_fall == GustFall::Evolving && self.wind.gust_b > 0.0;
        let impact = if evolving || self.wind.shift.is_some() {
            // The air the aircraft will fly through: the mean of each instant (on its shift,
            // if any) and, evolving, the gust as the same process and draws, run ahead on a
            // copy of the stream; held, the release instant's gust throughout.
            let (mut rng, mut gust, mut steps) = (self.wind.rng.clone(), self.wind.gust, 0u64);
            let (a, b) = (self.wind.gust_a, self.wind.gust_b);
            let (base, shift) = (self.wind.base, self.wind.shift);
            let (mean_now, elapsed) = (
                self.wind.mean,
                self.substeps.saturating_sub(self.wind.start),
            );
            let wind_at = |t: f64| {
                while ((steps + 1) as f64) * timing::PHYSICS_DT <= t + 1e-9 {
                    if evolving {
                        gust = gust_step(gust, a, b, &mut rng);
                    }
                    steps += 1;
                }
                let mean = match shift {
                    // Episode time as the aircraft's substeps count it (the same rounding).
                    Some(sh) => sh.mean_at(base, (elapsed + steps) as f64 * timing::PHYSICS_DT),
                    None => mean_now,
                };
                [mean[0] + gust[0], mean[1] + gust[1]]
            };
            payload::fall_in(release, wind_at, payload, alt, None)
        } else {
            payload::fall(release, wind, payload, alt, None)
        };
        self.payload.falls.push(Fall {
            impact,
            release_ms: self.time_ms(),
        });
        true
    }

    fn course(&self) -> f64 {
        let v = self.ground_velocity();
        v[1].atan2(v[0])
    }

    /// N_z that turns the course (or heading) towards `want` at the course-loop gain.
    fn steer(&self, want: f64, current: f64, ff_rate: f64) -> f64 {
        let err = geo::wrap_pi(want - current);
        let rate = self.k_course * err + ff_rate;
        (rate * self.state.airspeed / crate::atmosphere::G0).clamp(-self.nz_limit, self.nz_limit)
    }

    /// Circles `c` at the signed radius `r` (positive clockwise) with a vector field.
    fn loiter_nz(&self, c: [f64; 2], r: f64) -> f64 {
        let dir = if r < 0.0 { -1.0 } else { 1.0 };
        let rad = r.abs().max(1.0);
        let dn = self.state.n - c[0];
        let de = self.state.e - c[1];
        let d = dn.hypot(de);
        let out_bearing = de.atan2(dn);
        let err = (d - rad) / rad;
        let want = out_bearing + dir * (FRAC_PI_2 + (2.0 * err).atan());
        let gs = self.ground_velocity();
        let ff = if err.abs() < 1.0 {
            dir * gs[0].hypot(gs[1]) / rad * (1.0 - err.abs())
        } else {
            0.0
        };
        self.steer(want, self.course(), ff)
    }

    fn nz_command(&mut self, out: &mut Vec<Outgoing>) -> f64 {
        match self.mode {
            Mode::Manual | Mode::Fbwa => 0.0,
            Mode::Loiter | Mode::Circle => self.loiter_nz(self.nav.loiter_centre, self.loiter_rad),
            Mode::Rtl => self.loiter_nz([0.0, 0.0], self.loiter_rad),
            Mode::Guided => {
                if self.cfg.personality == Personality::Px4 && !self.offboard_signal() {
                    // PX4's offboard-loss failsafe: COM_OBL_RC_ACT 0 (Position mode) falls
                    // back to Return without a pilot's sticks (measured on PX4 SITL).
                    out.push(Outgoing {
                        msg: statustext(
                            MavSeverity::MAV_SEVERITY_WARNING,
                            "Failsafe activated: offboard signal lost, returning",
                        ),
                        to: Dest::All,
                    });
                    self.set_mode(Mode::Rtl, out);
                    return self.loiter_nz([0.0, 0.0], self.loiter_rad);
                }
                if let Some(sp) = self.nav.setpoint {
                    let now = self.time_ms();
                    if self.guid_timeout_ms == 0 || now < sp.at_ms + self.guid_timeout_ms {
                        return sp.nz;
                    }
                    self.nav.setpoint = None;
                    self.nav.guided_point = [self.state.n, self.state.e];
                }
                if let Some(h) = self.nav.heading {
                    let cur = if h.course {
                        self.course()
                    } else {
                        self.state.psi
                    };
                    let cap = h.nz_cap.min(self.nz_limit);
                    return self.steer(h.target, cur, 0.0).clamp(-cap, cap);
                }
                self.loiter_nz(self.nav.guided_point, self.loiter_rad)
            }
            Mode::Auto => self.auto_nz(out),
        }
    }

    fn auto_nz(&mut self, out: &mut Vec<Outgoing>) -> f64 {
        let Some(k) = self
            .nav
            .waypoints
            .iter()
            .position(|w| w.seq >= self.nav.mission_current)
        else {
            // Nothing (left) to fly: circle where AUTO ran out.
            let c = self
                .nav
                .waypoints
                .last()
                .map_or(self.nav.loiter_centre, |w| [w.n, w.e]);
            return self.loiter_nz(c, self.loiter_rad);
        };
        let w = self.nav.waypoints[k];
        if self.nav.auto_done || w.loiter {
            return self.loiter_nz([w.n, w.e], self.loiter_rad);
        }
        let dn = w.n - self.state.n;
        let de = w.e - self.state.e;
        let d = dn.hypot(de);
        let v = self.state.airspeed;
        let turn_r = v * v / (crate::atmosphere::G0 * self.nz_limit.max(0.05));
        let passed = d < 2.0 * turn_r && d > self.nav.prev_wp_dist;
        if d < self.wp_radius || passed {
            out.push(Outgoing {
                msg: MavMessage::MISSION_ITEM_REACHED(MISSION_ITEM_REACHED_DATA { seq: w.seq }),
                to: Dest::All,
            });
            out.push(Outgoing {
                msg: statustext(
                    MavSeverity::MAV_SEVERITY_INFO,
                    &format!("Reached waypoint #{} dist {:.0}m", w.seq, d),
                ),
                to: Dest::All,
            });
            self.nav.prev_wp_dist = f64::INFINITY;
            match self.nav.waypoints.get(k + 1) {
                Some(nx) => {
                    self.nav.mission_current = nx.seq;
                }
                None => {
                    self.nav.auto_done = true;
                    return self.loiter_nz([w.n, w.e], self.loiter_rad);
                }
            }
            out.push(Outgoing {
                msg: self.mission_current_msg(),
                to: Dest::All,
            });
            return 0.0;
        }
        self.nav.prev_wp_dist = d;
        self.steer(de.atan2(dn), self.course(), 0.0)
    }

    /// Switches mode (what entering each mode does) and announces it.
    fn set_mode(&mut self, m: Mode, out: &mut Vec<Outgoing>) {
        let here = [self.state.n, self.state.e];
        match m {
            Mode::Loiter | Mode::Circle => self.nav.loiter_centre = here,
            Mode::Guided => {
                self.nav.guided_point = here;
                self.nav.setpoint = None;
                self.nav.heading = None;
            }
            Mode::Auto => {
                self.nav.auto_done = false;
                self.nav.prev_wp_dist = f64::INFINITY;
            }
            _ => {}
        }
        if m != Mode::Guided {
            self.nav.setpoint = None;
            self.nav.heading = None;
        }
        if m != Mode::Guided || self.mode != Mode::Guided {
            self.latency.setpoints.clear();
        }
        let changed = m != self.mode;
        self.mode = m;
        if changed && self.cfg.personality == Personality::ArduPlane {
            out.push(Outgoing {
                msg: statustext(
                    MavSeverity::MAV_SEVERITY_INFO,
                    &format!("Mode {}", m.name()),
                ),
                to: Dest::All,
            });
        }
    }

    /// PX4: a setpoint arrived within COM_OF_LOSS_T (the OFFBOARD signal is present).
    pub(crate) fn offboard_signal(&self) -> bool {
        self.offboard_seen_ms
            .is_some_and(|t| self.time_ms() <= t + self.of_loss_ms)
    }

    /// The personality's custom_mode of `m`.
    pub fn custom_mode_of(&self, m: Mode) -> u32 {
        match self.cfg.personality {
            Personality::ArduPlane => m.custom_mode(),
            Personality::Px4 => m.px4_custom_mode(),
        }
    }

    /// PX4: the gripper acks now due (ACCEPTED after PD_GRIPPER_TO).
    fn send_due_gripper_acks(&mut self, out: &mut Vec<Outgoing>) {
        if self.gripper_acks.is_empty() {
            return;
        }
        let now = self.time_ms();
        let (due, wait): (Vec<_>, Vec<_>) =
            self.gripper_acks.drain(..).partition(|(t, _)| *t <= now);
        self.gripper_acks = wait;
        for (_, from) in due {
            out.push(Outgoing {
                msg: MavMessage::COMMAND_ACK(mavlink::dialects::ardupilotmega::COMMAND_ACK_DATA {
                    command: MavCmd::MAV_CMD_DO_GRIPPER,
                    result: mavlink::dialects::ardupilotmega::MavResult::MAV_RESULT_ACCEPTED,
                    progress: 0,
                    result_param2: 0,
                    target_system: from.system_id as u8,
                    target_component: from.component_id,
                }),
                to: Dest::Sys {
                    system_id: from.system_id,
                    component_id: from.component_id,
                },
            });
        }
    }

    /// Dispatches one received message (see the module doc for what each does).
    pub fn handle(&mut self, from: MavHeader, msg: &MavMessage, out: &mut Vec<Outgoing>) {
        if let Some(t) = mavlink::Message::target_system_id(msg) {
            if t != 0 && t != self.cfg.system_id {
                return;
            }
        }
        if let Some(c) = mavlink::Message::target_component_id(msg) {
            if c != 0 && c != self.cfg.component_id {
                return;
            }
        }
        self.dispatch(from, msg, out);
    }
}

/// Roll (rad) of a MAVLink quaternion [w, x, y, z].
pub fn quaternion_roll(q: [f32; 4]) -> f64 {
    let [w, x, y, z] = q.map(|v| v as f64);
    (2.0 * (w * x + y * z)).atan2(1.0 - 2.0 * (x * x + y * y))
}

/// The quaternion of a pure roll (what the companion sends for bank `roll` rad).
pub fn roll_quaternion(roll: f64) -> [f32; 4] {
    let (s, c) = (0.5 * roll).sin_cos();
    [c as f32, s as f32, 0.0, 0.0]
}

#[cfg(test)]
mod tests;
#[cfg(test)]
mod tests_px4;
