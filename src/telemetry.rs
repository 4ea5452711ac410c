//! Vehicle state from MAVLink telemetry, in the local NED frame around home.
//!
//! Fed every message the link receives; [`Telemetry::kinematics`] gives the MDP's view
//! (docs/design.md's quantities: groundspeed and course from GLOBAL_POSITION_INT vx/vy, h =
//! relative_alt, N_z = tan(ATTITUDE.roll)). Pure: no clock, no socket.

use crate::mdp::Kinematics;
use mavlink::dialects::ardupilotmega::MavMessage;
use skydrop_sitl::geo::{units, Geodetic, Origin};

/// ArduPlane custom mode numbers: the SITL's [`skydrop_sitl::Mode`] table, as plain numbers
/// for a vehicle of any kind.
pub mod mode {
    use skydrop_sitl::Mode;
    /// MANUAL.
    pub const MANUAL: u32 = Mode::Manual.custom_mode();
    /// CIRCLE.
    pub const CIRCLE: u32 = Mode::Circle.custom_mode();
    /// FBWA.
    pub const FBWA: u32 = Mode::Fbwa.custom_mode();
    /// AUTO.
    pub const AUTO: u32 = Mode::Auto.custom_mode();
    /// RTL.
    pub const RTL: u32 = Mode::Rtl.custom_mode();
    /// LOITER.
    pub const LOITER: u32 = Mode::Loiter.custom_mode();
    /// GUIDED.
    pub const GUIDED: u32 = Mode::Guided.custom_mode();
    /// ArduPlane's INITIALISING (the vehicle is booting; not flown by the SITL).
    pub const INITIALISING: u32 = 16;
    /// Name of a mode number.
    pub fn name(m: u32) -> &'static str {
        match (Mode::from_custom(m), m) {
            (Some(x), _) => x.name(),
            (None, INITIALISING) => "INITIALISING",
            _ => "OTHER",
        }
    }
}

/// The vehicle's impact report (NAMED_VALUE_FLOAT IMPACT_ERR / IMPACT_N / IMPACT_E).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ImpactReport {
    /// Distance from the target, m.
    pub err_m: f64,
    /// Impact minus target, north, m.
    pub n_m: f64,
    /// Impact minus target, east, m.
    pub e_m: f64,
    /// Which of the three values have arrived (err, n, e).
    pub have: [bool; 3],
}

/// Last GLOBAL_POSITION_INT, in MAVLink units.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Fix {
    /// Vehicle clock, ms, as sent (wraps after 49.7 days).
    pub time_boot_ms: u32,
    /// The same clock unwrapped ([`Telemetry::unwrap_ms`]).
    pub time_ms: u64,
    /// Latitude, degE7.
    pub lat: i32,
    /// Longitude, degE7.
    pub lon: i32,
    /// Altitude AMSL, mm.
    pub alt_mm: i32,
    /// Height above home, mm.
    pub relative_alt_mm: i32,
    /// Ground velocity north, cm/s.
    pub vx: i16,
    /// Ground velocity east, cm/s.
    pub vy: i16,
    /// Ground velocity down, cm/s.
    pub vz: i16,
}

/// Everything the companion knows about the vehicle.
#[derive(Debug, Clone, Default)]
pub struct Telemetry {
    /// Home (from HOME_POSITION, or set from the mission's seq 0): the local frame's origin.
    pub home: Option<Origin>,
    /// Last position fix.
    pub fix: Option<Fix>,
    /// Number of GLOBAL_POSITION_INT received (for the rate check).
    pub fixes: u64,
    /// Roll, rad (ATTITUDE).
    pub roll: f64,
    /// Heading (yaw), rad, from ATTITUDE: with the airspeed, the wind triangle's air vector.
    pub yaw: Option<f64>,
    /// Vehicle clock of the last ATTITUDE, ms, unwrapped (lockstep waits for a whole burst).
    pub roll_time_ms: Option<u64>,
    /// The newest time_boot_ms seen and its unwrapped value ([`Telemetry::unwrap_ms`]).
    pub clock: Option<(u32, u64)>,
    /// Airspeed, m/s (VFR_HUD).
    pub airspeed: Option<f64>,
    /// Wind, where the air moves to (N, E) m/s, from WIND (which gives where it comes from).
    pub wind_ne: [f64; 2],
    /// The fix time (unwrapped, ms) current when the last WIND arrived: a lockstep burst sends
    /// WIND after the fix, so a burst is whole once it equals the fix's time.
    pub wind_time_ms: Option<u64>,
    /// Last HEARTBEAT custom mode.
    pub custom_mode: Option<u32>,
    /// The autopilot family flown (how its modes read); set by the companion from
    /// `autopilot_seen` or `--autopilot`.
    pub autopilot: crate::autopilot::Autopilot,
    /// The family the autopilot's HEARTBEAT names (its `autopilot` field), once heard.
    pub autopilot_seen: Option<crate::autopilot::Autopilot>,
    /// Armed flag of the last HEARTBEAT.
    pub armed: bool,
    /// HEARTBEATs received from the autopilot.
    pub heartbeats: u64,
    /// The vehicle reported a fence breach (FENCE_STATUS breach_status != 0).
    pub breach: bool,
    /// Impact report, once any part arrived.
    pub impact: Option<ImpactReport>,
    /// STATUSTEXTs received (text only).
    pub texts: Vec<String>,
}

impl Telemetry {
    /// Updates from one message of the autopilot.
    pub fn update(&mut self, msg: &MavMessage) {
        match msg {
            MavMessage::HEARTBEAT(h) => {
                self.custom_mode = Some(h.custom_mode);
                self.armed = h.base_mode.bits() & 128 != 0;
                self.autopilot_seen = Some(crate::autopilot::Autopilot::of_heartbeat(h.autopilot));
                self.heartbeats += 1;
            }
            MavMessage::GLOBAL_POSITION_INT(g) => {
                let time_ms = self.unwrap_ms(g.time_boot_ms);
                self.fix = Some(Fix {
                    time_boot_ms: g.time_boot_ms,
                    time_ms,
                    lat: g.lat,
                    lon: g.lon,
                    alt_mm: g.alt,
                    relative_alt_mm: g.relative_alt,
                    vx: g.vx,
                    vy: g.vy,
                    vz: g.vz,
                });
                self.fixes += 1;
            }
            MavMessage::ATTITUDE(a) if a.roll.is_finite() => {
                self.roll = a.roll as f64;
                self.roll_time_ms = Some(self.unwrap_ms(a.time_boot_ms));
                if a.yaw.is_finite() {
                    self.yaw = Some(a.yaw as f64);
                }
            }
            MavMessage::VFR_HUD(v) if v.airspeed.is_finite() => {
                self.airspeed = Some(v.airspeed as f64);
            }
            MavMessage::WIND(w) => {
                if w.direction.is_finite() && w.speed.is_finite() {
                    let from = (w.direction as f64).to_radians();
                    let sp = w.speed as f64;
                    self.wind_ne = [-sp * from.cos(), -sp * from.sin()];
                }
                self.wind_time_ms = self.time_ms();
            }
            // PX4's wind estimate: wind_x / wind_y are where the air moves to (NED), m/s.
            MavMessage::WIND_COV(w) => {
                if w.wind_x.is_finite() && w.wind_y.is_finite() {
                    self.wind_ne = [w.wind_x as f64, w.wind_y as f64];
                }
                self.wind_time_ms = self.time_ms();
            }
            MavMessage::HOME_POSITION(h) => {
                self.home = Some(Origin::new(Geodetic {
                    lat_deg: units::e7_to_deg(h.latitude),
                    lon_deg: units::e7_to_deg(h.longitude),
                    alt_m: units::mm_to_m(h.altitude),
                }));
            }
            MavMessage::FENCE_STATUS(f) if f.breach_status != 0 => {
                self.breach = true;
            }
            MavMessage::NAMED_VALUE_FLOAT(n) => {
                let name: String = n
                    .name
                    .iter()
                    .take_while(|c| **c != 0)
                    .map(|c| *c as char)
                    .collect();
                let idx = match name.as_str() {
                    "IMPACT_ERR" => 0,
                    "IMPACT_N" => 1,
                    "IMPACT_E" => 2,
                    _ => return,
                };
                if !n.value.is_finite() {
                    return;
                }
                let r = self.impact.get_or_insert_with(ImpactReport::default);
                match idx {
                    0 => r.err_m = n.value as f64,
                    1 => r.n_m = n.value as f64,
                    _ => r.e_m = n.value as f64,
                }
                r.have[idx] = true;
            }
            MavMessage::STATUSTEXT(s) => {
                let t: String = s
                    .text
                    .iter()
                    .take_while(|c| **c != 0)
                    .map(|c| *c as char)
                    .collect();
                self.texts.push(t);
            }
            _ => {}
        }
    }

    /// The MDP's view of the vehicle, once home and a fix are known.
    pub fn kinematics(&self) -> Option<Kinematics> {
        let home = self.home?;
        let f = self.fix?;
        let p = home.to_ned(Geodetic {
            lat_deg: units::e7_to_deg(f.lat),
            lon_deg: units::e7_to_deg(f.lon),
            alt_m: units::mm_to_m(f.alt_mm),
        });
        Some(Kinematics {
            n: p.n,
            e: p.e,
            vn: units::cm_s_to_m_s(f.vx),
            ve: units::cm_s_to_m_s(f.vy),
            h: units::mm_to_m(f.relative_alt_mm),
            nz: self.roll.tan(),
            time_ms: f.time_ms,
        })
    }

    /// Vehicle clock of the last fix, ms, unwrapped.
    pub fn time_ms(&self) -> Option<u64> {
        self.fix.map(|f| f.time_ms)
    }

    /// A lockstep burst newer than the fix at `before` is whole: its fix, the ATTITUDE and the
    /// WIND sent after them are of one vehicle time (the burst's order: the fix, ATTITUDE,
    /// VFR_HUD, WIND).
    pub fn burst_complete(&self, before: Option<u64>) -> bool {
        match self.time_ms() {
            Some(f) => {
                self.roll_time_ms == Some(f)
                    && self.wind_time_ms == Some(f)
                    && before.is_none_or(|b| f > b)
            }
            None => false,
        }
    }

    /// MAVLink's time_boot_ms (u32 ms, wrapping after 49.7 days) as a u64 clock that keeps
    /// counting across the wrap: a sample less than 2^31 ms after the newest one seen is
    /// after it (serial-number arithmetic), otherwise before it (a late, reordered message:
    /// its time is returned, the newest is kept; a vehicle that rebooted looks like this until
    /// its clock passes the old one, so the companion sees no new time and times out).
    pub fn unwrap_ms(&mut self, raw: u32) -> u64 {
        let (r0, t0) = *self.clock.get_or_insert((raw, u64::from(raw)));
        let d = i64::from(raw.wrapping_sub(r0) as i32);
        let t = (t0 as i64 + d).max(0) as u64;
        if d > 0 {
            self.clock = Some((raw, t));
        }
        t
    }

    /// True when the vehicle is in the mode the companion commands in (ArduPilot's GUIDED,
    /// PX4's OFFBOARD).
    pub fn guided(&self) -> bool {
        self.custom_mode
            .is_some_and(|m| self.autopilot.is_commanding(m))
    }

    /// The name of the vehicle's current mode.
    pub fn mode_name(&self) -> &'static str {
        self.custom_mode
            .map_or("UNKNOWN", |m| self.autopilot.mode_name(m))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mavlink::dialects::ardupilotmega::*;

    #[test]
    fn wind_from_north_blows_south() {
        let mut t = Telemetry::default();
        t.update(&MavMessage::WIND(WIND_DATA {
            direction: 0.0,
            speed: 5.0,
            speed_z: 0.0,
        }));
        assert!((t.wind_ne[0] + 5.0).abs() < 1e-9 && t.wind_ne[1].abs() < 1e-6);
    }

    #[test]
    fn a_burst_is_whole_once_its_attitude_and_wind_arrived() {
        let mut t = Telemetry::default();
        let fix = |ms: u32| {
            MavMessage::GLOBAL_POSITION_INT(GLOBAL_POSITION_INT_DATA {
                time_boot_ms: ms,
                ..Default::default()
            })
        };
        let att = |ms: u32| {
            MavMessage::ATTITUDE(ATTITUDE_DATA {
                time_boot_ms: ms,
                ..Default::default()
            })
        };
        let wind = |speed: f32| {
            MavMessage::WIND(WIND_DATA {
                direction: 90.0,
                speed,
                speed_z: 0.0,
            })
        };
        assert!(!t.burst_complete(None));
        t.update(&fix(500));
        t.update(&att(500));
        // The fix and ATTITUDE alone: the WIND of the burst is still to come.
        assert!(!t.burst_complete(None));
        t.update(&wind(3.0));
        assert!(t.burst_complete(None) && t.burst_complete(Some(0)));
        assert!(!t.burst_complete(Some(500)));
        // The next burst: a WIND read before its fix belongs to the old one; a bad WIND still
        // ends a burst (the wind is kept).
        t.update(&fix(1000));
        t.update(&att(1000));
        assert!(!t.burst_complete(Some(500)));
        t.update(&wind(f32::NAN));
        assert!(t.burst_complete(Some(500)));
        assert!((t.wind_ne[1] + 3.0).abs() < 1e-6);
    }

    #[test]
    fn kinematics_from_a_fix() {
        let mut t = Telemetry::default();
        let o = Origin::default();
        t.home = Some(o);
        let g = o.to_geodetic(skydrop_sitl::geo::Ned {
            n: 1000.0,
            e: -500.0,
            d: -150.0,
        });
        t.update(&MavMessage::GLOBAL_POSITION_INT(GLOBAL_POSITION_INT_DATA {
            time_boot_ms: 1234,
            lat: units::deg_to_e7(g.lat_deg),
            lon: units::deg_to_e7(g.lon_deg),
            alt: units::m_to_mm(g.alt_m),
            relative_alt: 150_000,
            vx: 2000,
            vy: -1000,
            vz: 0,
            hdg: 0,
        }));
        t.update(&MavMessage::ATTITUDE(ATTITUDE_DATA {
            roll: 0.5,
            ..Default::default()
        }));
        let k = t.kinematics().expect("kinematics");
        assert!((k.n - 1000.0).abs() < 0.01 && (k.e + 500.0).abs() < 0.01);
        assert!((k.vn - 20.0).abs() < 1e-9 && (k.ve + 10.0).abs() < 1e-9);
        assert!((k.h - 150.0).abs() < 1e-9);
        assert!((k.nz - 0.5f64.tan()).abs() < 1e-6);
        assert_eq!(k.time_ms, 1234);
    }

    #[test]
    fn impact_report_assembles_and_ignores_nan() {
        let mut t = Telemetry::default();
        let mk = |name: &str, v: f32| {
            let mut n = [0u8; 10];
            n[..name.len()].copy_from_slice(name.as_bytes());
            MavMessage::NAMED_VALUE_FLOAT(NAMED_VALUE_FLOAT_DATA {
                time_boot_ms: 0,
                value: v,
                name: n.into(),
            })
        };
        t.update(&mk("IMPACT_ERR", 3.5));
        t.update(&mk("IMPACT_N", f32::NAN));
        t.update(&mk("IMPACT_E", -1.0));
        let r = t.impact.expect("report");
        assert_eq!(r.have, [true, false, true]);
        assert!((r.err_m - 3.5).abs() < 1e-6);
    }

    #[test]
    fn the_vehicle_clock_keeps_counting_across_the_u32_wrap() {
        let mut t = Telemetry::default();
        let near = u32::MAX - 10;
        assert_eq!(t.unwrap_ms(near), u64::from(near));
        // 16 ms later the u32 has wrapped to 5.
        assert_eq!(t.unwrap_ms(5), u64::from(near) + 16);
        assert_eq!(t.unwrap_ms(105), u64::from(near) + 116);
        // A late message from before the wrap is before, and leaves the newest alone.
        assert_eq!(t.unwrap_ms(u32::MAX - 2), u64::from(near) + 8);
        assert_eq!(t.unwrap_ms(106), u64::from(near) + 117);
        // A clock that restarted (a reboot) reads as far in the past, never as a panic.
        let mut r = Telemetry::default();
        assert_eq!(r.unwrap_ms(5_000), 5_000);
        assert_eq!(r.unwrap_ms(20), 20);
        assert_eq!(r.unwrap_ms(6_000), 6_000);
        let mut z = Telemetry::default();
        z.unwrap_ms(100);
        assert_eq!(z.unwrap_ms(u32::MAX), 0);
    }
}
