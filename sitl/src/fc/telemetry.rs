//! Telemetry: the messages the vehicle streams, their rates on the vehicle clock, the burst.
//!
//! Default rates with nothing requested (ArduPlane streams about 1-4 Hz per link): HEARTBEAT,
//! SYS_STATUS, WIND, FENCE_STATUS, MISSION_CURRENT 1 Hz; GPS_RAW_INT 2 Hz;
//! GLOBAL_POSITION_INT, ATTITUDE, VFR_HUD 4 Hz; HOME_POSITION 0.2 Hz. REQUEST_DATA_STREAM
//! sets a group's rate (ArduPilot's grouping: EXTENDED_STATUS = SYS_STATUS, GPS_RAW_INT,
//! MISSION_CURRENT, FENCE_STATUS; POSITION = GLOBAL_POSITION_INT; EXTRA1 = ATTITUDE; EXTRA2 =
//! VFR_HUD; EXTRA3 = WIND; ALL = all of them); SET_MESSAGE_INTERVAL sets one message's.
//! Intervals below one substep stream every substep.
//!
//! What they report comes from the sensor model (SIM_SENSORS, [`crate::sensors`]): with 0 the
//! truth; with 1 WIND is the wind estimate, VFR_HUD's airspeed the scaled noisy one, and the
//! position and velocity of GLOBAL_POSITION_INT and GPS_RAW_INT (VFR_HUD's groundspeed, from
//! the same velocity) carry the GPS errors. Heading, attitude and altitude stay true. Every
//! reading is of the instant the message describes (SIM_LATENCY_MS and jitter old).

// ArduPlane still speaks the superseded messages (SET_MODE, REQUEST_DATA_STREAM, MISSION_ITEM,
// MISSION_REQUEST, ...) and GCSs still send them, so this vehicle must too.
#![allow(deprecated)]

use super::{FlightController, Mode};
use crate::geo::{self, units, Ned};
use mavlink::dialects::ardupilotmega::{
    FenceBreach, FenceMitigate, GpsFixType, MavAutopilot, MavDataStream, MavMessage, MavModeFlag,
    MavProtocolCapability, MavState, MavSysStatusSensor, MavSysStatusSensorExtended, MavType,
    MissionState, ATTITUDE_DATA, AUTOPILOT_VERSION_DATA, FENCE_STATUS_DATA,
    GLOBAL_POSITION_INT_DATA, GPS_GLOBAL_ORIGIN_DATA, GPS_RAW_INT_DATA, HEARTBEAT_DATA,
    HOME_POSITION_DATA, MISSION_CURRENT_DATA, SYS_STATUS_DATA, VFR_HUD_DATA, WIND_COV_DATA,
    WIND_DATA,
};

/// Message ids of the burst, in burst order.
pub const BURST_IDS: [u32; 8] = [0, 1, 24, 33, 30, 74, 168, 162];

/// Every streamed message id (the burst's, then MISSION_CURRENT and HOME_POSITION).
const STREAMED: [u32; 10] = [0, 1, 24, 33, 30, 74, 168, 162, 42, 242];
/// Default intervals, ms, in `STREAMED` order.
const DEFAULT_MS: [u32; 10] = [1000, 1000, 500, 250, 250, 250, 1000, 1000, 1000, 5000];

/// Per-message stream intervals and due times on the vehicle clock.
#[derive(Debug, Clone, PartialEq)]
pub struct Streams {
    /// Interval per `STREAMED` entry, ms (0 = off).
    interval_ms: [u32; 10],
    /// Next due time per entry, ms.
    due_ms: [u64; 10],
    /// Earliest due time over all entries (u64::MAX when all are off).
    earliest: u64,
}

impl Default for Streams {
    fn default() -> Self {
        Self::new()
    }
}

impl Streams {
    /// ArduPlane-like defaults, all due at once.
    pub fn new() -> Self {
        let mut s = Self {
            interval_ms: DEFAULT_MS,
            due_ms: [0; 10],
            earliest: 0,
        };
        s.recompute();
        s
    }

    fn recompute(&mut self) {
        self.earliest = (0..STREAMED.len())
            .filter(|&i| self.interval_ms[i] > 0)
            .map(|i| self.due_ms[i])
            .min()
            .unwrap_or(u64::MAX);
    }

    /// Earliest due time, ms.
    pub fn earliest(&self) -> u64 {
        self.earliest
    }

    /// True when `id` can be streamed.
    pub fn streams(id: u32) -> bool {
        STREAMED.contains(&id)
    }

    /// Sets `id`'s interval: `None` = default, `Some(0)` = off. False if not streamable.
    pub fn set_interval(&mut self, id: u32, interval_ms: Option<u32>, now_ms: u64) -> bool {
        let Some(i) = STREAMED.iter().position(|&m| m == id) else {
            return false;
        };
        self.interval_ms[i] = interval_ms.unwrap_or(DEFAULT_MS[i]);
        self.due_ms[i] = now_ms;
        self.recompute();
        true
    }

    /// Interval of `id` in ms (0 off), if streamable.
    pub fn interval(&self, id: u32) -> Option<u32> {
        STREAMED
            .iter()
            .position(|&m| m == id)
            .map(|i| self.interval_ms[i])
    }

    /// REQUEST_DATA_STREAM: `rate_hz` 0 or `start` false stops the group.
    pub fn request_stream(
        &mut self,
        stream: MavDataStream,
        rate_hz: u16,
        start: bool,
        now_ms: u64,
    ) {
        let ids: &[u32] = match stream {
            MavDataStream::MAV_DATA_STREAM_ALL => &[1, 24, 42, 162, 33, 30, 74, 168],
            MavDataStream::MAV_DATA_STREAM_EXTENDED_STATUS => &[1, 24, 42, 162],
            MavDataStream::MAV_DATA_STREAM_POSITION => &[33],
            MavDataStream::MAV_DATA_STREAM_EXTRA1 => &[30],
            MavDataStream::MAV_DATA_STREAM_EXTRA2 => &[74],
            MavDataStream::MAV_DATA_STREAM_EXTRA3 => &[168],
            _ => &[],
        };
        let ms = if start && rate_hz > 0 {
            (1000 / rate_hz as u32).max(1)
        } else {
            0
        };
        for &id in ids {
            self.set_interval(id, Some(ms), now_ms);
        }
    }

    /// Pushes the ids due at `now_ms` into `due` and schedules their next time.
    #[allow(clippy::needless_range_loop)] // three arrays indexed in step
    fn take_due(&mut self, now_ms: u64, due: &mut [u32; 10]) -> usize {
        let mut n = 0;
        for i in 0..STREAMED.len() {
            let iv = self.interval_ms[i] as u64;
            if iv == 0 || self.due_ms[i] > now_ms {
                continue;
            }
            due[n] = STREAMED[i];
            n += 1;
            self.due_ms[i] += iv;
            if self.due_ms[i] <= now_ms {
                self.due_ms[i] = now_ms + iv;
            }
        }
        self.recompute();
        n
    }
}

/// `x` plus a sensor error, untouched when there is none (the truth stays the truth to the
/// bit, -0.0 included).
fn with_error(x: f64, err: f64) -> f64 {
    if err == 0.0 {
        x
    } else {
        x + err
    }
}

impl FlightController {
    pub(super) fn emit_streams(&mut self, now_ms: u64, out: &mut Vec<super::Outgoing>) {
        let mut due = [0u32; 10];
        let n = self.streams.take_due(now_ms, &mut due);
        self.age_telemetry();
        for &id in &due[..n] {
            // PX4 streams WIND_COV in WIND's slot, and no FENCE_STATUS.
            let id = match (self.is_px4(), id) {
                (true, 168) => 231,
                (_, id) => id,
            };
            if let Some(msg) = self.message(id) {
                out.push(super::Outgoing {
                    msg,
                    to: super::Dest::All,
                });
            }
        }
    }

    /// Appends the lockstep telemetry burst: one of each of [`BURST_IDS`], in that order
    /// (with SIM_LAT_JITTER, all describing the one state whose age this burst draws).
    pub fn burst(&mut self, out: &mut Vec<super::Outgoing>) {
        self.age_telemetry();
        out.push(super::Outgoing {
            msg: self.heartbeat(),
            to: super::Dest::All,
        });
        out.push(super::Outgoing {
            msg: self.sys_status(),
            to: super::Dest::All,
        });
        out.push(super::Outgoing {
            msg: self.gps_raw_int(),
            to: super::Dest::All,
        });
        out.push(super::Outgoing {
            msg: self.global_position_int(),
            to: super::Dest::All,
        });
        out.push(super::Outgoing {
            msg: self.attitude(),
            to: super::Dest::All,
        });
        out.push(super::Outgoing {
            msg: self.vfr_hud(),
            to: super::Dest::All,
        });
        if self.cfg.personality == super::Personality::Px4 {
            out.push(super::Outgoing {
                msg: self.wind_cov(),
                to: super::Dest::All,
            });
        } else {
            out.push(super::Outgoing {
                msg: self.wind(),
                to: super::Dest::All,
            });
            out.push(super::Outgoing {
                msg: self.fence_status(),
                to: super::Dest::All,
            });
        }
    }

    /// The message `id` as the vehicle would send it now, if it can produce it
    /// (streamed messages, HOME_POSITION, GPS_GLOBAL_ORIGIN, AUTOPILOT_VERSION).
    pub fn message(&self, id: u32) -> Option<MavMessage> {
        Some(match id {
            0 => self.heartbeat(),
            1 => self.sys_status(),
            24 => self.gps_raw_int(),
            33 => self.global_position_int(),
            30 => self.attitude(),
            74 => self.vfr_hud(),
            168 if !self.is_px4() => self.wind(),
            162 if !self.is_px4() => self.fence_status(),
            231 if self.is_px4() => self.wind_cov(),
            42 => self.mission_current_msg(),
            242 => self.home_position(),
            49 => MavMessage::GPS_GLOBAL_ORIGIN(GPS_GLOBAL_ORIGIN_DATA {
                latitude: units::deg_to_e7(self.origin.geo.lat_deg),
                longitude: units::deg_to_e7(self.origin.geo.lon_deg),
                altitude: units::m_to_mm(self.origin.geo.alt_m),
                time_usec: self.time_ms() * 1000,
            }),
            148 => self.autopilot_version(),
            _ => return None,
        })
    }

    /// HEARTBEAT as ArduPlane (or, with the PX4 personality, PX4) sends it.
    pub fn heartbeat(&self) -> MavMessage {
        let px4 = self.cfg.personality == super::Personality::Px4;
        let base = match (px4, self.armed) {
            (false, true) => 217,
            (false, false) => 81,
            (true, true) => 157,
            (true, false) => 29,
        };
        MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: self.custom_mode_of(self.mode),
            mavtype: MavType::MAV_TYPE_FIXED_WING,
            autopilot: if px4 {
                MavAutopilot::MAV_AUTOPILOT_PX4
            } else {
                MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA
            },
            base_mode: MavModeFlag::from_bits_retain(base),
            system_status: if self.armed {
                MavState::MAV_STATE_ACTIVE
            } else {
                MavState::MAV_STATE_STANDBY
            },
            mavlink_version: 3,
        })
    }

    fn sys_status(&self) -> MavMessage {
        // As ArduPlane: the GEOFENCE bit (0x100000) is present and enabled with a fence, and
        // healthy unless inside a zone (MAVProxy's fence module reads "fence breach" from it).
        let s = MavSysStatusSensor::from_bits_retain(0x0020_002F | 0x0000_1C00 | 0x0010_0000);
        let health = if self.fence.inside.is_some() {
            MavSysStatusSensor::from_bits_retain(s.bits() & !0x0010_0000)
        } else {
            s
        };
        MavMessage::SYS_STATUS(SYS_STATUS_DATA {
            onboard_control_sensors_present: s,
            onboard_control_sensors_enabled: s,
            onboard_control_sensors_health: health,
            load: 100,
            voltage_battery: 12_600,
            current_battery: 1000,
            drop_rate_comm: 0,
            errors_comm: 0,
            errors_count1: 0,
            errors_count2: 0,
            errors_count3: 0,
            errors_count4: 0,
            battery_remaining: 100,
            onboard_control_sensors_present_extended: MavSysStatusSensorExtended::empty(),
            onboard_control_sensors_enabled_extended: MavSysStatusSensorExtended::empty(),
            onboard_control_sensors_health_extended: MavSysStatusSensorExtended::empty(),
        })
    }

    // Position, velocity and attitude describe `seen()`: the state SIM_LATENCY_MS ago (plus
    // the emission's SIM_LAT_JITTER draw; now without latency), stamped with the time they
    // are sent, as a radio's delay looks to the receiver; the sensor readings are of that
    // instant too.

    /// The GPS position: the seen state plus the GPS error of that instant.
    fn position(&self) -> geo::Geodetic {
        let seen = self.seen();
        let (s, err) = (seen.state, seen.sensed.gps_pos_err_ne_m);
        self.origin.to_geodetic(Ned {
            n: with_error(s.n, err[0]),
            e: with_error(s.e, err[1]),
            d: -s.h,
        })
    }

    /// The GPS ground velocity: the seen state's in its true wind plus the GPS error.
    fn seen_ground_velocity(&self) -> [f64; 2] {
        let s = self.seen();
        let v = s.state.ground_velocity(s.wind);
        let err = s.sensed.gps_vel_err_ne_m_s;
        [with_error(v[0], err[0]), with_error(v[1], err[1])]
    }

    fn gps_raw_int(&self) -> MavMessage {
        let g = self.position();
        let v = self.seen_ground_velocity();
        MavMessage::GPS_RAW_INT(GPS_RAW_INT_DATA {
            time_usec: self.time_ms() * 1000,
            lat: units::deg_to_e7(g.lat_deg),
            lon: units::deg_to_e7(g.lon_deg),
            alt: units::m_to_mm(g.alt_m),
            eph: 121,
            epv: 200,
            vel: (v[0].hypot(v[1]) * 100.0).round().clamp(0.0, 65534.0) as u16,
            cog: units::rad_to_cdeg_heading(v[1].atan2(v[0])),
            fix_type: GpsFixType::GPS_FIX_TYPE_3D_FIX,
            satellites_visible: 10,
            alt_ellipsoid: units::m_to_mm(g.alt_m),
            h_acc: 300,
            v_acc: 500,
            vel_acc: 100,
            hdg_acc: 0,
            yaw: 0,
        })
    }

    fn global_position_int(&self) -> MavMessage {
        let g = self.position();
        let v = self.seen_ground_velocity();
        let s = self.seen().state;
        MavMessage::GLOBAL_POSITION_INT(GLOBAL_POSITION_INT_DATA {
            time_boot_ms: self.time_boot_ms(),
            lat: units::deg_to_e7(g.lat_deg),
            lon: units::deg_to_e7(g.lon_deg),
            alt: units::m_to_mm(g.alt_m),
            relative_alt: units::m_to_mm(s.h),
            vx: units::m_s_to_cm_s(v[0]),
            vy: units::m_s_to_cm_s(v[1]),
            vz: units::m_s_to_cm_s(-self.seen().climb_m_s),
            hdg: units::rad_to_cdeg_heading(s.psi),
        })
    }

    fn attitude(&self) -> MavMessage {
        let s = self.seen().state;
        MavMessage::ATTITUDE(ATTITUDE_DATA {
            time_boot_ms: self.time_boot_ms(),
            roll: s.roll() as f32,
            pitch: 0.0,
            yaw: geo::wrap_pi(s.psi) as f32,
            rollspeed: 0.0,
            pitchspeed: 0.0,
            yawspeed: s.turn_rate(self.integrator.airframe.eta_turn) as f32,
        })
    }

    fn vfr_hud(&self) -> MavMessage {
        let v = self.seen_ground_velocity();
        let seen = self.seen();
        let s = seen.state;
        MavMessage::VFR_HUD(VFR_HUD_DATA {
            airspeed: seen.sensed.airspeed_m_s as f32,
            groundspeed: v[0].hypot(v[1]) as f32,
            alt: (self.origin.geo.alt_m + s.h) as f32,
            climb: seen.climb_m_s as f32,
            heading: (units::rad_to_cdeg_heading(s.psi) / 100) as i16,
            throttle: if self.armed { 60 } else { 0 },
        })
    }

    fn wind(&self) -> MavMessage {
        // The wind of the moment as the rest of the telemetry, L ms old: the truth (mean and
        // gust), or the estimate of that instant.
        let (speed, dir) = super::params::wind_speed_dir(self.seen().sensed.wind_ne_m_s);
        MavMessage::WIND(WIND_DATA {
            direction: dir as f32,
            speed: speed as f32,
            speed_z: 0.0,
        })
    }

    /// The stream slot a requested message id sets (SET_MESSAGE_INTERVAL): PX4's WIND_COV
    /// is WIND's slot, and PX4 has no WIND or FENCE_STATUS stream.
    pub(super) fn stream_slot(&self, id: u32) -> Option<u32> {
        match (self.is_px4(), id) {
            (true, 231) => Some(168),
            (true, 168 | 162) => None,
            (_, id) => Some(id),
        }
    }

    fn is_px4(&self) -> bool {
        self.cfg.personality == super::Personality::Px4
    }

    /// PX4's wind estimate: where the air moves to (NED), of the same instant as WIND's.
    fn wind_cov(&self) -> MavMessage {
        let w = self.seen().sensed.wind_ne_m_s;
        MavMessage::WIND_COV(WIND_COV_DATA {
            time_usec: self.time_ms() * 1000,
            wind_x: w[0] as f32,
            wind_y: w[1] as f32,
            wind_z: 0.0,
            var_horiz: 0.1,
            var_vert: 0.1,
            wind_alt: f32::NAN,
            horiz_accuracy: 0.0,
            vert_accuracy: 0.0,
        })
    }

    pub(super) fn fence_status(&self) -> MavMessage {
        MavMessage::FENCE_STATUS(FENCE_STATUS_DATA {
            breach_time: self.fence.breach_time_ms,
            breach_count: self.fence.breach_count,
            breach_status: self.fence.inside.is_some() as u8,
            breach_type: if self.fence.breach_count > 0 {
                FenceBreach::FENCE_BREACH_BOUNDARY
            } else {
                FenceBreach::FENCE_BREACH_NONE
            },
            breach_mitigation: FenceMitigate::FENCE_MITIGATE_NONE,
        })
    }

    pub(super) fn mission_current_msg(&self) -> MavMessage {
        let total = self
            .mission
            .items(mavlink::dialects::ardupilotmega::MavMissionType::MAV_MISSION_TYPE_MISSION)
            .len() as u16;
        let state = if total <= 1 {
            MissionState::MISSION_STATE_NO_MISSION
        } else if self.mode == Mode::Auto && self.nav.auto_done {
            MissionState::MISSION_STATE_COMPLETE
        } else if self.mode == Mode::Auto {
            MissionState::MISSION_STATE_ACTIVE
        } else {
            MissionState::MISSION_STATE_NOT_STARTED
        };
        MavMessage::MISSION_CURRENT(MISSION_CURRENT_DATA {
            seq: self.nav.mission_current,
            total,
            mission_state: state,
            mission_mode: (self.mode == Mode::Auto) as u8,
            mission_id: 0,
            fence_id: 0,
            rally_points_id: 0,
        })
    }

    fn home_position(&self) -> MavMessage {
        MavMessage::HOME_POSITION(HOME_POSITION_DATA {
            latitude: units::deg_to_e7(self.origin.geo.lat_deg),
            longitude: units::deg_to_e7(self.origin.geo.lon_deg),
            altitude: units::m_to_mm(self.origin.geo.alt_m),
            x: 0.0,
            y: 0.0,
            z: 0.0,
            q: [1.0, 0.0, 0.0, 0.0],
            approach_x: 0.0,
            approach_y: 0.0,
            approach_z: 0.0,
            time_usec: self.time_ms() * 1000,
        })
    }

    fn autopilot_version(&self) -> MavMessage {
        let caps = MavProtocolCapability::MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
            | MavProtocolCapability::MAV_PROTOCOL_CAPABILITY_MISSION_INT
            | MavProtocolCapability::MAV_PROTOCOL_CAPABILITY_COMMAND_INT
            | MavProtocolCapability::MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
            | MavProtocolCapability::MAV_PROTOCOL_CAPABILITY_MAVLINK2
            | MavProtocolCapability::MAV_PROTOCOL_CAPABILITY_MISSION_FENCE
            | MavProtocolCapability::MAV_PROTOCOL_CAPABILITY_MISSION_RALLY
            | MavProtocolCapability::MAV_PROTOCOL_CAPABILITY_GRIPPER
            | if self.is_px4() {
                MavProtocolCapability::MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
            } else {
                MavProtocolCapability::MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
            };
        MavMessage::AUTOPILOT_VERSION(AUTOPILOT_VERSION_DATA {
            capabilities: caps,
            uid: 0x5359_4452_4f50, // "SKYDROP"-ish, stable
            // ArduPlane 4.6.0 official: major << 24 | minor << 16 | patch << 8 | type (255).
            flight_sw_version: (4 << 24) | (6 << 16) | 255,
            middleware_sw_version: 0,
            os_sw_version: 0,
            board_version: 0,
            vendor_id: 0,
            product_id: 0,
            flight_custom_version: *b"skydrop\0",
            middleware_custom_version: [0; 8],
            os_custom_version: [0; 8],
            uid2: [0; 18],
        })
    }
}
