//! Message and command handlers: COMMAND_LONG / COMMAND_INT (each answered with COMMAND_ACK
//! carrying the result ArduPlane would give), SET_MODE, SET_ATTITUDE_TARGET, TIMESYNC,
//! parameters, REQUEST_DATA_STREAM and the mission protocol.
//!
//! Results: a command this vehicle does not implement is UNSUPPORTED; NaN or out-of-range
//! parameters are DENIED; a valid request the vehicle cannot honour now is FAILED (unknown
//! mode number, GUIDED_CHANGE_HEADING outside GUIDED, disarming in flight without force,
//! a message it cannot send); MAV_CMD_USER_2 in real time is TEMPORARILY_REJECTED.

// ArduPlane still speaks the superseded messages (SET_MODE, REQUEST_DATA_STREAM, MISSION_ITEM,
// MISSION_REQUEST, ...) and GCSs still send them, so this vehicle must too.
#![allow(deprecated)]

use super::mission::Change;
use super::params::{self, SetOutcome};
use super::{
    range_opt, statustext, Dest, FlightController, HeadingHold, Mode, Outgoing, Personality,
    MAX_ADVANCE_SUBSTEPS,
};
use crate::atmosphere::G0;
use crate::preset::timing;
use crate::scenario::{GustFall, StartKind};
use crate::sensors::{SensorConfig, SensorModel};
use mavlink::dialects::ardupilotmega::{
    MavCmd, MavFrame, MavMessage, MavMissionType, MavResult, MavSeverity, COMMAND_ACK_DATA,
    MESSAGE_INTERVAL_DATA, PARAM_VALUE_DATA, SET_ATTITUDE_TARGET_DATA,
    SET_POSITION_TARGET_GLOBAL_INT_DATA,
};
use mavlink::MavHeader;

/// ArduPilot's magic force value for COMPONENT_ARM_DISARM param2.
const FORCE_DISARM: f32 = 21196.0;

/// What follows the COMMAND_ACK.
enum Post {
    /// Nothing.
    None,
    /// One telemetry burst (lockstep reset and advance).
    Burst,
    /// A message for the requester.
    Reply(Box<MavMessage>),
}

fn int_in(v: f32, lo: f64, hi: f64) -> Option<u32> {
    let v = v as f64;
    (v.is_finite() && v.fract() == 0.0 && v >= lo && v <= hi).then_some(v as u32)
}

impl FlightController {
    pub(super) fn dispatch(&mut self, from: MavHeader, msg: &MavMessage, out: &mut Vec<Outgoing>) {
        match msg {
            MavMessage::SET_ATTITUDE_TARGET(m) => {
                self.offboard_heard();
                if self.mode == Mode::Guided {
                    self.apply_attitude_target(m);
                }
                self.setpoint_step(out);
            }
            MavMessage::SET_POSITION_TARGET_GLOBAL_INT(m) if self.is_px4_vehicle() => {
                self.offboard_heard();
                if self.mode == Mode::Guided {
                    self.apply_position_target(m);
                }
                self.setpoint_step(out);
            }
            // tc1 != 0 is an answer to someone's request: ArduPilot ignores it silently.
            MavMessage::TIMESYNC(t) if t.tc1 == 0 => self.arrive_timesync(from, t.ts1, out),
            // ArduPilot runs a COMMAND_LONG GUIDED_CHANGE_ALTITUDE as a COMMAND_INT in
            // MAV_FRAME_GLOBAL_RELATIVE_ALT with z = param7 (GCS_Common.cpp).
            MavMessage::COMMAND_LONG(c)
                if c.command == MavCmd::MAV_CMD_GUIDED_CHANGE_ALTITUDE
                    && !self.is_px4_vehicle() =>
            {
                let r = self.change_altitude(
                    MavFrame::MAV_FRAME_GLOBAL_RELATIVE_ALT,
                    c.param7,
                    c.param3,
                );
                self.ack(from, c.command, r, out);
            }
            MavMessage::COMMAND_LONG(c) => {
                let p = [
                    c.param1, c.param2, c.param3, c.param4, c.param5, c.param6, c.param7,
                ];
                self.command(from, c.command, p, out);
            }
            MavMessage::COMMAND_INT(c)
                if c.command == MavCmd::MAV_CMD_GUIDED_CHANGE_ALTITUDE
                    && !self.is_px4_vehicle() =>
            {
                let r = self.change_altitude(c.frame, c.z, c.param3);
                self.ack(from, c.command, r, out);
            }
            MavMessage::COMMAND_INT(c) => {
                let p = [
                    c.param1, c.param2, c.param3, c.param4, c.x as f32, c.y as f32, c.z,
                ];
                self.command(from, c.command, p, out);
            }
            MavMessage::SET_MODE(m) => {
                let r = if self.is_px4_vehicle() {
                    let c = m.custom_mode;
                    self.set_mode_px4(
                        m.base_mode.bits() as f32,
                        ((c >> 16) & 0xFF) as f32,
                        (c >> 24) as f32,
                        out,
                    )
                } else {
                    self.set_mode_common(m.base_mode.bits() as f32, m.custom_mode as f32, out)
                };
                self.ack(from, MavCmd::MAV_CMD_DO_SET_MODE, r, out);
            }
            MavMessage::PARAM_REQUEST_LIST(_) => {
                for i in 0..self.params.len() {
                    out.push(Outgoing {
                        msg: self.param_value(i),
                        to: Dest::Reply,
                    });
                }
            }
            MavMessage::PARAM_REQUEST_READ(m) => {
                let idx = if m.param_index >= 0 {
                    Some(m.param_index as usize).filter(|&i| i < self.params.len())
                } else {
                    self.params.index_of(m.param_id.to_str().unwrap_or(""))
                };
                if let Some(i) = idx {
                    out.push(Outgoing {
                        msg: self.param_value(i),
                        to: Dest::Reply,
                    });
                }
            }
            MavMessage::PARAM_SET(m) => {
                let name = m.param_id.to_str().unwrap_or("").to_string();
                let value = self.param_from_wire(&name, m.param_value);
                match self.params.set(&name, value) {
                    SetOutcome::Changed(i) => {
                        self.apply_param(&name);
                        out.push(Outgoing {
                            msg: self.param_value(i),
                            to: Dest::All,
                        });
                    }
                    SetOutcome::Unchanged(i) => out.push(Outgoing {
                        msg: self.param_value(i),
                        to: Dest::Reply,
                    }),
                    SetOutcome::Unknown => {}
                }
            }
            MavMessage::FILE_TRANSFER_PROTOCOL(m) => {
                // No file system: answered at once (a GCS falls back to the parameter
                // protocol without waiting out its FTP time-outs).
                if let Some(payload) = super::ftp::reply(&m.payload) {
                    out.push(Outgoing {
                        msg: MavMessage::FILE_TRANSFER_PROTOCOL(
                            mavlink::dialects::ardupilotmega::FILE_TRANSFER_PROTOCOL_DATA {
                                target_network: 0,
                                target_system: from.system_id as u8,
                                target_component: from.component_id,
                                payload,
                            },
                        ),
                        to: Dest::Reply,
                    });
                }
            }
            MavMessage::REQUEST_DATA_STREAM(m) => {
                let now = self.time_ms();
                self.streams.request_stream(
                    m.req_stream_id,
                    m.req_message_rate,
                    m.start_stop != 0,
                    now,
                );
            }
            MavMessage::MISSION_SET_CURRENT(m) => {
                self.set_mission_current(m.seq);
                out.push(Outgoing {
                    msg: self.mission_current_msg(),
                    to: Dest::All,
                });
            }
            MavMessage::MISSION_REQUEST_LIST(_)
            | MavMessage::MISSION_REQUEST_INT(_)
            | MavMessage::MISSION_REQUEST(_)
            | MavMessage::MISSION_COUNT(_)
            | MavMessage::MISSION_WRITE_PARTIAL_LIST(_)
            | MavMessage::MISSION_ITEM_INT(_)
            | MavMessage::MISSION_ITEM(_)
            | MavMessage::MISSION_CLEAR_ALL(_) => {
                let now = self.time_ms();
                if let Change::Replaced(ty) = self.mission.handle(from, msg, now, out) {
                    self.mission_changed(ty);
                }
            }
            _ => {}
        }
    }

    fn mission_changed(&mut self, ty: MavMissionType) {
        let all = ty == MavMissionType::MAV_MISSION_TYPE_ALL;
        if all || ty == MavMissionType::MAV_MISSION_TYPE_MISSION {
            self.refresh_mission();
            self.nav.mission_current = 1;
            self.nav.auto_done = false;
            self.nav.prev_wp_dist = f64::INFINITY;
        }
        if all || ty == MavMissionType::MAV_MISSION_TYPE_FENCE {
            self.refresh_fence();
        }
    }

    fn set_mission_current(&mut self, seq: u16) -> bool {
        let n = self
            .mission
            .items(MavMissionType::MAV_MISSION_TYPE_MISSION)
            .len();
        if (seq as usize) < n {
            self.nav.mission_current = seq.max(1);
            self.nav.auto_done = false;
            self.nav.prev_wp_dist = f64::INFINITY;
            true
        } else {
            false
        }
    }

    fn apply_attitude_target(&mut self, m: &SET_ATTITUDE_TARGET_DATA) {
        let mask = m.type_mask.bits();
        // ArduPlane's rule: invert the mask; the quaternion's roll is used when the attitude
        // or the roll rate is not ignored (type_mask 254 is "roll only").
        let used = !mask & 0b1000_0111;
        let lim = self.nz_limit;
        let nz = if used & 0b1000_0001 != 0 {
            let roll = super::quaternion_roll(m.q);
            if !roll.is_finite() {
                return;
            }
            let rl = lim.atan();
            roll.clamp(-rl, rl).tan()
        } else if mask & 128 != 0 && mask & 4 == 0 {
            let r = m.body_yaw_rate as f64;
            if !r.is_finite() {
                return;
            }
            (r * self.state.airspeed / G0).clamp(-lim, lim)
        } else {
            return;
        };
        self.arrive_setpoint(nz);
    }

    /// ArduPlane's MAV_CMD_GUIDED_CHANGE_ALTITUDE (COMMAND_INT only): GUIDED only (else
    /// FAILED); `z` the altitude in `frame` (AMSL or above home; terrain frames read as above
    /// home over the flat SITL ground), 0 and -1 DENIED as ArduPlane does; `rate` (param3) 0
    /// climbs or sinks at the vehicle's limits, and a rate asked for moves it at about a 30th
    /// of it, as ArduPlane 4.7 SITL does (its interim target steps rate x 0.1 s, which TECS's
    /// filter mostly absorbs: 2 m/s gave 0.06, docs/results/arduplane/alt-change-probe.txt).
    fn change_altitude(&mut self, frame: MavFrame, z: f32, rate: f32) -> MavResult {
        use MavFrame::*;
        if self.mode != Mode::Guided {
            return MavResult::MAV_RESULT_FAILED;
        }
        if !(z.is_finite() && rate.is_finite()) || z == 0.0 || z == -1.0 {
            return MavResult::MAV_RESULT_DENIED;
        }
        let h = match frame {
            MAV_FRAME_GLOBAL | MAV_FRAME_GLOBAL_INT => f64::from(z) - self.origin.geo.alt_m,
            MAV_FRAME_GLOBAL_RELATIVE_ALT
            | MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
            | MAV_FRAME_GLOBAL_TERRAIN_ALT
            | MAV_FRAME_GLOBAL_TERRAIN_ALT_INT => f64::from(z),
            _ => return MavResult::MAV_RESULT_DENIED,
        };
        self.nav.alt_target = Some(super::AltTarget {
            h_m: h,
            rate_m_s: if rate == 0.0 {
                f64::INFINITY
            } else {
                f64::from(rate.abs()) / 30.0
            },
        });
        MavResult::MAV_RESULT_ACCEPTED
    }

    /// Lockstep: a setpoint advances one decision period (or the one-shot
    /// `MAV_CMD_USER_2` count) and is answered with a burst.
    fn setpoint_step(&mut self, out: &mut Vec<Outgoing>) {
        if self.cfg.lockstep {
            let k = self
                .pending_advance
                .take()
                .unwrap_or(timing::SUBSTEPS_PER_DECISION);
            self.advance(k, out);
            self.burst(out);
        }
    }

    fn is_px4_vehicle(&self) -> bool {
        self.cfg.personality == Personality::Px4
    }

    /// PX4: any setpoint message keeps the OFFBOARD signal alive (as its
    /// offboard_control_mode), on the vehicle's clock after the link's delay.
    fn offboard_heard(&mut self) {
        if self.is_px4_vehicle() {
            self.offboard_seen_ms = Some(self.time_ms() + self.latency_ms());
        }
    }

    /// PX4's fixed-wing offboard path (see [`super::px4`]): velocity and acceleration give
    /// the curvature, flown as N_z = curvature V_ground^2 / g; position alone: circle it.
    fn apply_position_target(&mut self, m: &SET_POSITION_TARGET_GLOBAL_INT_DATA) {
        let mask = m.type_mask.bits();
        let pos_used = mask & 0b111 == 0;
        let vel_used = mask & 0b111_000 == 0;
        let acc_used = mask & 0b111_000_000 == 0 && mask & 512 == 0;
        let (vx, vy) = (m.vx as f64, m.vy as f64);
        let (ax, ay) = (m.afx as f64, m.afy as f64);
        if mask & 0b100 == 0 && m.alt.is_finite() {
            // The path's altitude: PX4's TECS climbs or sinks to it.
            let h = match m.coordinate_frame {
                MavFrame::MAV_FRAME_GLOBAL | MavFrame::MAV_FRAME_GLOBAL_INT => {
                    f64::from(m.alt) - self.origin.geo.alt_m
                }
                _ => f64::from(m.alt),
            };
            self.nav.alt_target = Some(super::AltTarget {
                h_m: h,
                rate_m_s: f64::INFINITY,
            });
        }
        if vel_used && acc_used {
            if ![vx, vy, ax, ay].iter().all(|x| x.is_finite()) {
                return;
            }
            let v2 = vx * vx + vy * vy;
            if v2 < 1e-6 {
                return;
            }
            // The acceleration's part normal to the velocity, and PX4's side of it.
            let along = (ax * vx + ay * vy) / v2;
            let (nx, ny) = (ax - along * vx, ay - along * vy);
            let an = nx.hypot(ny);
            let side = if an > 1e-9 {
                -(vx * ny - vy * nx).signum()
            } else {
                0.0
            };
            let curvature = side * an / v2;
            let g = self.ground_velocity();
            let vg2 = g[0] * g[0] + g[1] * g[1];
            let lim = self.nz_limit;
            self.arrive_setpoint((curvature * vg2 / G0).clamp(-lim, lim));
        } else if pos_used && m.lat_int != 0 {
            let p = self.origin.to_ned(crate::geo::Geodetic {
                lat_deg: crate::geo::units::e7_to_deg(m.lat_int),
                lon_deg: crate::geo::units::e7_to_deg(m.lon_int),
                alt_m: self.origin.geo.alt_m,
            });
            self.nav.setpoint = None;
            self.nav.heading = None;
            self.nav.guided_point = [p.n, p.e];
        }
    }

    /// A PARAM_SET's value as a number: PX4 sends an integer parameter's raw bytes.
    fn param_from_wire(&self, name: &str, v: f32) -> f32 {
        match self.params.index_of(name).and_then(|i| self.params.get(i)) {
            Some(p) if self.is_px4_vehicle() && p.ty != mavlink::dialects::ardupilotmega::MavParamType::MAV_PARAM_TYPE_REAL32 => v.to_bits() as i32 as f32,
            _ => v,
        }
    }

    fn param_value(&self, i: usize) -> MavMessage {
        let p = self.params.get(i).expect("index from the table");
        let value = if self.is_px4_vehicle()
            && p.ty != mavlink::dialects::ardupilotmega::MavParamType::MAV_PARAM_TYPE_REAL32
        {
            f32::from_bits(p.value as i32 as u32)
        } else {
            p.value
        };
        MavMessage::PARAM_VALUE(PARAM_VALUE_DATA {
            param_value: value,
            param_count: self.params.len() as u16,
            param_index: i as u16,
            param_id: p.name.into(),
            param_type: p.ty,
        })
    }

    fn apply_param(&mut self, name: &str) {
        let v = self.params.value(name);
        match name {
            "ROLL_LIMIT_DEG" => {
                self.nz_limit = v.to_radians().tan();
                self.rebuild_airframe(self.integrator.airframe);
            }
            "GUID_TIMEOUT" => self.guid_timeout_ms = (v * 1000.0).round() as u64,
            "COM_OF_LOSS_T" => self.of_loss_ms = (v * 1000.0).round() as u64,
            "WP_LOITER_RAD" => self.loiter_rad = v,
            "WP_RADIUS" => self.wp_radius = v,
            "FENCE_ENABLE" => self.fence.enable = v != 0.0,
            "SIM_WIND_N" | "SIM_WIND_E" => {
                let w = [
                    self.params.value("SIM_WIND_N"),
                    self.params.value("SIM_WIND_E"),
                ];
                self.set_mean_wind(w);
            }
            "SIM_WIND_SPD" | "SIM_WIND_DIR" => {
                let w = params::wind_ne_from(
                    self.params.value("SIM_WIND_SPD"),
                    self.params.value("SIM_WIND_DIR"),
                );
                self.set_mean_wind(w);
            }
            "SIM_WSPD_MIN" | "SIM_WSPD_MAX" => {
                self.sim.wind_speed_range = range_opt(
                    self.params.value("SIM_WSPD_MIN"),
                    self.params.value("SIM_WSPD_MAX"),
                );
            }
            "SIM_GUST_STD" => {
                self.sim.gust_std_m_s = v;
                self.wind.std = v;
                self.refresh_gust();
            }
            "SIM_GUST_MIN" | "SIM_GUST_MAX" => {
                self.sim.gust_std_range = range_opt(
                    self.params.value("SIM_GUST_MIN"),
                    self.params.value("SIM_GUST_MAX"),
                );
            }
            "SIM_LATENCY_MS" => {
                self.sim.latency_ms = v;
                self.set_latency(v, self.latency.jitter_ms);
            }
            "SIM_LAT_JITTER" => {
                self.sim.latency_jitter_ms = v;
                self.set_latency(self.params.value("SIM_LATENCY_MS"), v);
            }
            "SIM_LAT_MIN" | "SIM_LAT_MAX" => {
                self.sim.latency_range_ms = range_opt(
                    self.params.value("SIM_LAT_MIN"),
                    self.params.value("SIM_LAT_MAX"),
                );
            }
            "SIM_GUST_FALL" => self.sim.gust_fall = GustFall::from_param(v),
            "SIM_GUST_TAU" => {
                self.sim.gust_tau_s = v;
                self.refresh_gust();
            }
            "SIM_ETA_TURN" => {
                self.sim.eta_turn = v;
                let mut af = self.integrator.airframe;
                af.eta_turn = v;
                self.rebuild_airframe(af);
            }
            "SIM_ETA_MIN" | "SIM_ETA_MAX" => {
                self.sim.eta_turn_range = range_opt(
                    self.params.value("SIM_ETA_MIN"),
                    self.params.value("SIM_ETA_MAX"),
                );
            }
            "SIM_TAU" => {
                self.sim.tau_s = Some(v);
                let mut af = self.integrator.airframe;
                af.tau_s = v;
                self.rebuild_airframe(af);
            }
            "SIM_TAU_MIN" | "SIM_TAU_MAX" => {
                self.sim.tau_range = range_opt(
                    self.params.value("SIM_TAU_MIN"),
                    self.params.value("SIM_TAU_MAX"),
                );
            }
            "SIM_WSHIFT_EN" | "SIM_WSHIFT_N" | "SIM_WSHIFT_E" | "SIM_WSHIFT_AT"
            | "SIM_WSHIFT_T" => {
                let on = self.params.value("SIM_WSHIFT_EN") == 1.0;
                self.sim.wind_shift_ne_m_s = on.then(|| {
                    [
                        self.params.value("SIM_WSHIFT_N"),
                        self.params.value("SIM_WSHIFT_E"),
                    ]
                });
                self.sim.wind_shift_at_s = self.params.value("SIM_WSHIFT_AT");
                self.sim.wind_shift_over_s = self.params.value("SIM_WSHIFT_T");
                self.wind.shift = self.sim.wind_shift();
                self.refresh_mean();
            }
            "SIM_SENSORS" => {
                let m = SensorModel::from_param(v);
                if m != self.sensors.model() {
                    self.sim.sensors = m;
                    self.restart_sensors();
                }
            }
            "SIM_WEST_N0" | "SIM_WEST_E0" => {
                // The start of the next estimator (reset or SIM_SENSORS switch).
                self.sim.wind_est_start_ne_m_s = [
                    self.params.value("SIM_WEST_N0"),
                    self.params.value("SIM_WEST_E0"),
                ];
            }
            "SIM_WEST_TAU" | "SIM_WEST_NOISE" | "SIM_WEST_HBIAS" | "SIM_ARSPD_SCALE"
            | "SIM_ARSPD_NOISE" | "SIM_GPS_NOISE" | "SIM_GPS_VNOISE" => {
                match name {
                    "SIM_WEST_TAU" => self.sim.wind_est_tau_s = v,
                    "SIM_WEST_HBIAS" => self.sim.wind_est_heading_bias = v,
                    "SIM_WEST_NOISE" => self.sim.wind_est_noise_m_s = v,
                    "SIM_ARSPD_SCALE" => self.sim.airspeed_scale = v,
                    "SIM_ARSPD_NOISE" => self.sim.airspeed_noise_m_s = v,
                    "SIM_GPS_NOISE" => self.sim.gps_noise_m = v,
                    _ => self.sim.gps_vel_noise_m_s = v,
                }
                self.sensors.reconfigure(SensorConfig::of(&self.sim));
            }
            _ => {}
        }
    }

    fn set_mean_wind(&mut self, w: [f64; 2]) {
        self.wind.base = w;
        self.refresh_mean();
        self.sim.wind_ne_m_s = w;
        self.put_wind_params(w);
    }

    fn ack(&self, from: MavHeader, command: MavCmd, result: MavResult, out: &mut Vec<Outgoing>) {
        out.push(Outgoing {
            msg: MavMessage::COMMAND_ACK(COMMAND_ACK_DATA {
                command,
                result,
                progress: 0,
                result_param2: 0,
                target_system: from.system_id as u8,
                target_component: from.component_id,
            }),
            to: Dest::Reply,
        });
    }

    fn set_mode_common(&mut self, base: f32, custom: f32, out: &mut Vec<Outgoing>) -> MavResult {
        let Some(base) = int_in(base, 0.0, 255.0) else {
            return MavResult::MAV_RESULT_DENIED;
        };
        if base & 1 == 0 {
            return MavResult::MAV_RESULT_DENIED;
        }
        let Some(custom) = int_in(custom, 0.0, u32::MAX as f64) else {
            return MavResult::MAV_RESULT_DENIED;
        };
        match Mode::from_custom(custom) {
            Some(m) => {
                self.set_mode(m, out);
                MavResult::MAV_RESULT_ACCEPTED
            }
            None => MavResult::MAV_RESULT_FAILED,
        }
    }

    /// PX4's DO_SET_MODE (base, main, sub): see [`super::px4`].
    fn set_mode_px4(
        &mut self,
        base: f32,
        main: f32,
        sub: f32,
        out: &mut Vec<Outgoing>,
    ) -> MavResult {
        let (Some(base), Some(main), Some(sub)) = (
            int_in(base, 0.0, 255.0),
            int_in(main, 0.0, 255.0),
            int_in(sub, 0.0, 255.0),
        ) else {
            return MavResult::MAV_RESULT_DENIED;
        };
        if base & 1 == 0 {
            return MavResult::MAV_RESULT_TEMPORARILY_REJECTED;
        }
        if super::px4::is_manual(main as u8) {
            // No sticks: the intention is kept, the vehicle flies on as it was.
            return MavResult::MAV_RESULT_ACCEPTED;
        }
        match Mode::from_px4(main as u8, sub as u8) {
            Some(Mode::Guided) if !self.offboard_signal() => {
                self.text_warn("Switching to Offboard is currently not available", out);
                MavResult::MAV_RESULT_TEMPORARILY_REJECTED
            }
            Some(m) => {
                self.set_mode(m, out);
                MavResult::MAV_RESULT_ACCEPTED
            }
            None => MavResult::MAV_RESULT_TEMPORARILY_REJECTED,
        }
    }

    fn text_warn(&self, s: &str, out: &mut Vec<Outgoing>) {
        out.push(Outgoing {
            msg: statustext(MavSeverity::MAV_SEVERITY_WARNING, s),
            to: Dest::All,
        });
    }

    fn text(&self, s: &str, out: &mut Vec<Outgoing>) {
        out.push(Outgoing {
            msg: statustext(MavSeverity::MAV_SEVERITY_INFO, s),
            to: Dest::All,
        });
    }

    fn gripper(&mut self, release: bool, out: &mut Vec<Outgoing>) {
        if release {
            self.text("Gripper load releasing", out);
            // With SIM_LATENCY_MS / SIM_LAT_JITTER the release acts (and is announced) after
            // the link's delay.
            self.arrive_release();
            if !self.latency.active() {
                self.text("Gripper load released", out);
            }
        } else {
            self.text("Gripper load grabbing", out);
            self.payload.loaded = true;
            self.text("Gripper load grabbed", out);
        }
    }

    fn command(&mut self, from: MavHeader, cmd: MavCmd, p: [f32; 7], out: &mut Vec<Outgoing>) {
        let (mut result, post) = self.command_result(cmd, p, out);
        if self.is_px4_vehicle()
            && cmd == MavCmd::MAV_CMD_DO_GRIPPER
            && result == MavResult::MAV_RESULT_ACCEPTED
        {
            // PX4's payload deliverer: IN_PROGRESS now, ACCEPTED after PD_GRIPPER_TO.
            result = MavResult::MAV_RESULT_IN_PROGRESS;
            self.gripper_acks
                .push((self.time_ms() + super::px4::GRIPPER_ACK_MS, from));
        }
        self.ack(from, cmd, result, out);
        match post {
            Post::None => {}
            Post::Burst => self.burst(out),
            Post::Reply(msg) => out.push(Outgoing {
                msg: *msg,
                to: Dest::Reply,
            }),
        }
    }

    fn command_result(
        &mut self,
        cmd: MavCmd,
        p: [f32; 7],
        out: &mut Vec<Outgoing>,
    ) -> (MavResult, Post) {
        use MavResult::*;
        let r = match cmd {
            MavCmd::MAV_CMD_DO_SET_MODE if self.is_px4_vehicle() => {
                self.set_mode_px4(p[0], p[1], p[2], out)
            }
            MavCmd::MAV_CMD_DO_SET_MODE => self.set_mode_common(p[0], p[1], out),
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM => {
                if !p[0].is_finite() {
                    MAV_RESULT_DENIED
                } else if p[0] == 1.0 {
                    if !self.armed {
                        self.armed = true;
                        self.text("Throttle armed", out);
                    }
                    MAV_RESULT_ACCEPTED
                } else if p[0] == 0.0 {
                    if !self.armed {
                        MAV_RESULT_ACCEPTED
                    } else if p[1] == FORCE_DISARM {
                        self.armed = false;
                        self.text("Throttle disarmed", out);
                        MAV_RESULT_ACCEPTED
                    } else {
                        // A flying plane refuses an unforced disarm.
                        MAV_RESULT_FAILED
                    }
                } else {
                    MAV_RESULT_UNSUPPORTED
                }
            }
            MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL => {
                let Some(id) = int_in(p[0], 0.0, 16_777_215.0) else {
                    return (MAV_RESULT_DENIED, Post::None);
                };
                let us = p[1] as f64;
                let iv = if !us.is_finite() || us < -1.0 {
                    return (MAV_RESULT_DENIED, Post::None);
                } else if us == -1.0 {
                    Some(0)
                } else if us == 0.0 {
                    None
                } else {
                    Some(((us / 1000.0).round() as u32).max(1))
                };
                let now = self.time_ms();
                let Some(id) = self.stream_slot(id) else {
                    return (MAV_RESULT_FAILED, Post::None);
                };
                if self.streams.set_interval(id, iv, now) {
                    MAV_RESULT_ACCEPTED
                } else {
                    MAV_RESULT_FAILED
                }
            }
            MavCmd::MAV_CMD_GET_MESSAGE_INTERVAL => {
                let Some(id) = int_in(p[0], 0.0, 65_535.0) else {
                    return (MAV_RESULT_DENIED, Post::None);
                };
                let interval_us = match self.stream_slot(id).and_then(|i| self.streams.interval(i))
                {
                    Some(0) => -1,
                    Some(ms) => ms as i32 * 1000,
                    None => 0,
                };
                return (
                    MAV_RESULT_ACCEPTED,
                    Post::Reply(Box::new(MavMessage::MESSAGE_INTERVAL(
                        MESSAGE_INTERVAL_DATA {
                            interval_us,
                            message_id: id as u16,
                        },
                    ))),
                );
            }
            MavCmd::MAV_CMD_REQUEST_MESSAGE => {
                let Some(id) = int_in(p[0], 0.0, 16_777_215.0) else {
                    return (MAV_RESULT_DENIED, Post::None);
                };
                return match self.message(id) {
                    Some(m) => (MAV_RESULT_ACCEPTED, Post::Reply(Box::new(m))),
                    None => (MAV_RESULT_FAILED, Post::None),
                };
            }
            MavCmd::MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES => {
                return (
                    MAV_RESULT_ACCEPTED,
                    Post::Reply(Box::new(self.message(148).expect("known id"))),
                );
            }
            MavCmd::MAV_CMD_GET_HOME_POSITION => {
                return (
                    MAV_RESULT_ACCEPTED,
                    Post::Reply(Box::new(self.message(242).expect("known id"))),
                );
            }
            MavCmd::MAV_CMD_DO_GRIPPER => {
                if !p[1].is_finite() {
                    MAV_RESULT_DENIED
                } else if p[1] == 0.0 {
                    self.gripper(true, out);
                    MAV_RESULT_ACCEPTED
                } else if p[1] == 1.0 {
                    self.gripper(false, out);
                    MAV_RESULT_ACCEPTED
                } else {
                    MAV_RESULT_FAILED
                }
            }
            MavCmd::MAV_CMD_DO_SET_SERVO => {
                let (Some(ch), Some(pwm)) =
                    (int_in(p[0], 1.0, 32.0), int_in(p[1].round(), 0.0, 3000.0))
                else {
                    return (MAV_RESULT_DENIED, Post::None);
                };
                let drop_ch = self.params.value("SIM_DROP_SERVO") as u32;
                if drop_ch != 0 && ch == drop_ch {
                    let pwm = pwm as f64;
                    if (pwm - self.params.value("SIM_DROP_PWM")).abs() <= 50.0 {
                        self.gripper(true, out);
                    } else if (pwm - self.params.value("SIM_GRAB_PWM")).abs() <= 50.0 {
                        self.gripper(false, out);
                    }
                }
                MAV_RESULT_ACCEPTED
            }
            MavCmd::MAV_CMD_GUIDED_CHANGE_HEADING => {
                if !(p[0].is_finite() && p[1].is_finite() && p[2].is_finite()) {
                    MAV_RESULT_DENIED
                } else if self.mode != Mode::Guided {
                    MAV_RESULT_FAILED
                } else if p[0] == 2.0 {
                    self.nav.heading = None;
                    MAV_RESULT_ACCEPTED
                } else if (p[0] == 0.0 || p[0] == 1.0)
                    && (0.0..360.0).contains(&p[1])
                    && p[2] >= 0.0
                {
                    self.nav.heading = Some(HeadingHold {
                        target: (p[1] as f64).to_radians(),
                        course: p[0] == 0.0,
                        nz_cap: if p[2] > 0.0 {
                            p[2] as f64 / G0
                        } else {
                            f64::INFINITY
                        },
                    });
                    self.nav.setpoint = None;
                    MAV_RESULT_ACCEPTED
                } else {
                    MAV_RESULT_DENIED
                }
            }
            MavCmd::MAV_CMD_MISSION_START => {
                self.set_mission_current(1);
                self.set_mode(Mode::Auto, out);
                MAV_RESULT_ACCEPTED
            }
            MavCmd::MAV_CMD_DO_SET_MISSION_CURRENT => match int_in(p[0], 0.0, 65_535.0) {
                Some(seq) if self.set_mission_current(seq as u16) => {
                    out.push(Outgoing {
                        msg: self.mission_current_msg(),
                        to: Dest::All,
                    });
                    MAV_RESULT_ACCEPTED
                }
                _ => MAV_RESULT_DENIED,
            },
            MavCmd::MAV_CMD_NAV_RETURN_TO_LAUNCH => {
                self.set_mode(Mode::Rtl, out);
                MAV_RESULT_ACCEPTED
            }
            MavCmd::MAV_CMD_NAV_LOITER_UNLIM => {
                self.set_mode(Mode::Loiter, out);
                MAV_RESULT_ACCEPTED
            }
            MavCmd::MAV_CMD_USER_1 => {
                let (Some(lo), Some(hi)) =
                    (int_in(p[0], 0.0, 65_535.0), int_in(p[1], 0.0, 65_535.0))
                else {
                    return (MAV_RESULT_DENIED, Post::None);
                };
                let kind = match int_in(p[2], 0.0, 1.0) {
                    Some(0) => StartKind::Guidance,
                    Some(_) => StartKind::Aiming,
                    None => return (MAV_RESULT_DENIED, Post::None),
                };
                self.reset(lo | (hi << 16), kind, out);
                let post = if self.cfg.lockstep {
                    Post::Burst
                } else {
                    Post::None
                };
                return (MAV_RESULT_ACCEPTED, post);
            }
            MavCmd::MAV_CMD_USER_2 => {
                if !self.cfg.lockstep {
                    return (MAV_RESULT_TEMPORARILY_REJECTED, Post::None);
                }
                let (Some(k), Some(mode)) = (
                    int_in(p[0], 0.0, MAX_ADVANCE_SUBSTEPS as f64),
                    int_in(p[1], 0.0, 1.0),
                ) else {
                    return (MAV_RESULT_DENIED, Post::None);
                };
                // k = 0 only as a one shot: the next setpoint acts without advancing.
                if k == 0 && mode == 0 {
                    return (MAV_RESULT_DENIED, Post::None);
                }
                if mode == 1 {
                    self.pending_advance = Some(k);
                    return (MAV_RESULT_ACCEPTED, Post::None);
                }
                self.advance(k, out);
                return (MAV_RESULT_ACCEPTED, Post::Burst);
            }
            _ => MAV_RESULT_UNSUPPORTED,
        };
        (r, Post::None)
    }
}
