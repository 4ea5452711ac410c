//! The autopilots the companion flies, and what differs between them: the commanding mode and
//! how to enter it, the mode numbers, the wind message, the default setpoint form, and how
//! integer parameters travel (docs/design.md "MAVLink personality").
//!
//! - ArduPilot (ArduPlane): HEARTBEAT autopilot ARDUPILOTMEGA (3); plain custom mode numbers
//!   (GUIDED 15, LOITER 12, RTL 11); MAV_CMD_DO_SET_MODE param2 = the number; WIND (168);
//!   SET_ATTITUDE_TARGET bank setpoints; parameters as floats (C cast).
//! - PX4: HEARTBEAT autopilot PX4 (12); custom_mode = main mode << 16 | sub mode << 24
//!   (OFFBOARD = main 6, AUTO.LOITER = 4/3, AUTO.RTL = 4/5); MAV_CMD_DO_SET_MODE param2 = main,
//!   param3 = sub; OFFBOARD is entered only with a setpoint stream running (>= 2 Hz, and it
//!   fails safe when the stream stops for COM_OF_LOSS_T); WIND_COV (231); path setpoints
//!   (SET_POSITION_TARGET_GLOBAL_INT position + velocity + acceleration, which keeps PX4's own
//!   altitude and airspeed control); integer parameters as their raw bytes in PARAM_VALUE's
//!   float.

use mavlink::dialects::ardupilotmega::{MavAutopilot, MavParamType};

/// An autopilot family.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Autopilot {
    /// ArduPilot (ArduPlane; the built-in SITL's default personality).
    #[default]
    Ardupilot,
    /// PX4 (fixed-wing, OFFBOARD).
    Px4,
}

/// PX4's main and sub modes (px4_custom_mode.h).
pub mod px4 {
    /// Main mode MANUAL.
    pub const MAIN_MANUAL: u8 = 1;
    /// Main mode ALTCTL.
    pub const MAIN_ALTCTL: u8 = 2;
    /// Main mode POSCTL.
    pub const MAIN_POSCTL: u8 = 3;
    /// Main mode AUTO.
    pub const MAIN_AUTO: u8 = 4;
    /// Main mode ACRO.
    pub const MAIN_ACRO: u8 = 5;
    /// Main mode OFFBOARD.
    pub const MAIN_OFFBOARD: u8 = 6;
    /// Main mode STABILIZED.
    pub const MAIN_STABILIZED: u8 = 7;
    /// AUTO sub mode READY.
    pub const AUTO_READY: u8 = 1;
    /// AUTO sub mode TAKEOFF.
    pub const AUTO_TAKEOFF: u8 = 2;
    /// AUTO sub mode LOITER (PX4's "Hold").
    pub const AUTO_LOITER: u8 = 3;
    /// AUTO sub mode MISSION.
    pub const AUTO_MISSION: u8 = 4;
    /// AUTO sub mode RTL.
    pub const AUTO_RTL: u8 = 5;
    /// AUTO sub mode LAND.
    pub const AUTO_LAND: u8 = 6;

    /// HEARTBEAT custom_mode of a main and sub mode.
    pub const fn custom_mode(main: u8, sub: u8) -> u32 {
        ((main as u32) << 16) | ((sub as u32) << 24)
    }

    /// (main, sub) of a HEARTBEAT custom_mode.
    pub const fn split(custom: u32) -> (u8, u8) {
        ((custom >> 16) as u8, (custom >> 24) as u8)
    }

    /// The mode's name as QGroundControl and pymavlink spell it.
    pub fn name(custom: u32) -> &'static str {
        match split(custom) {
            (MAIN_MANUAL, _) => "MANUAL",
            (MAIN_ALTCTL, _) => "ALTCTL",
            (MAIN_POSCTL, _) => "POSCTL",
            (MAIN_AUTO, AUTO_READY) => "AUTO.READY",
            (MAIN_AUTO, AUTO_TAKEOFF) => "AUTO.TAKEOFF",
            (MAIN_AUTO, AUTO_LOITER) => "AUTO.LOITER",
            (MAIN_AUTO, AUTO_MISSION) => "AUTO.MISSION",
            (MAIN_AUTO, AUTO_RTL) => "AUTO.RTL",
            (MAIN_AUTO, AUTO_LAND) => "AUTO.LAND",
            (MAIN_AUTO, _) => "AUTO",
            (MAIN_ACRO, _) => "ACRO",
            (MAIN_OFFBOARD, _) => "OFFBOARD",
            (MAIN_STABILIZED, _) => "STABILIZED",
            _ => "OTHER",
        }
    }
}

impl Autopilot {
    /// The family a HEARTBEAT's `autopilot` field names: PX4 for MAV_AUTOPILOT_PX4, ArduPilot
    /// for everything else (ArduPilot, and the generic autopilots that speak its dialect).
    pub fn of_heartbeat(a: MavAutopilot) -> Self {
        if a == MavAutopilot::MAV_AUTOPILOT_PX4 {
            Autopilot::Px4
        } else {
            Autopilot::Ardupilot
        }
    }

    /// Its name in messages and result.json.
    pub fn name(self) -> &'static str {
        match self {
            Autopilot::Ardupilot => "ArduPilot",
            Autopilot::Px4 => "PX4",
        }
    }

    /// The mode the companion commands in: GUIDED / OFFBOARD.
    pub fn commanding_mode(self) -> u32 {
        match self {
            Autopilot::Ardupilot => crate::telemetry::mode::GUIDED,
            Autopilot::Px4 => px4::custom_mode(px4::MAIN_OFFBOARD, 0),
        }
    }

    /// Loiter where it is: LOITER / AUTO.LOITER (Hold).
    pub fn loiter_mode(self) -> u32 {
        match self {
            Autopilot::Ardupilot => crate::telemetry::mode::LOITER,
            Autopilot::Px4 => px4::custom_mode(px4::MAIN_AUTO, px4::AUTO_LOITER),
        }
    }

    /// Return home: RTL / AUTO.RTL.
    pub fn rtl_mode(self) -> u32 {
        match self {
            Autopilot::Ardupilot => crate::telemetry::mode::RTL,
            Autopilot::Px4 => px4::custom_mode(px4::MAIN_AUTO, px4::AUTO_RTL),
        }
    }

    /// Whether `custom` (a HEARTBEAT custom_mode) is the commanding mode. PX4's OFFBOARD has
    /// no sub mode: only the main mode counts.
    pub fn is_commanding(self, custom: u32) -> bool {
        match self {
            Autopilot::Ardupilot => custom == crate::telemetry::mode::GUIDED,
            Autopilot::Px4 => px4::split(custom).0 == px4::MAIN_OFFBOARD,
        }
    }

    /// The name of a HEARTBEAT custom_mode.
    pub fn mode_name(self, custom: u32) -> &'static str {
        match self {
            Autopilot::Ardupilot => crate::telemetry::mode::name(custom),
            Autopilot::Px4 => px4::name(custom),
        }
    }

    /// MAV_CMD_DO_SET_MODE's parameters for `custom`: base mode CUSTOM_MODE_ENABLED, then the
    /// number (ArduPilot) or the main and sub mode (PX4).
    pub fn set_mode_params(self, custom: u32) -> [f32; 7] {
        match self {
            Autopilot::Ardupilot => [1.0, custom as f32, 0.0, 0.0, 0.0, 0.0, 0.0],
            Autopilot::Px4 => {
                let (main, sub) = px4::split(custom);
                [1.0, main as f32, sub as f32, 0.0, 0.0, 0.0, 0.0]
            }
        }
    }

    /// The id of the message that carries its wind estimate: WIND (168) / WIND_COV (231).
    pub fn wind_message_id(self) -> u32 {
        match self {
            Autopilot::Ardupilot => 168,
            Autopilot::Px4 => 231,
        }
    }

    /// The turn setpoint that suits it: the coordinated-turn bank (ArduPlane's GUIDED attitude
    /// target) or PX4's path setpoint (EXPERIMENTS.md section 11 measures why).
    pub fn default_setpoint(self) -> crate::companion::SetpointForm {
        match self {
            Autopilot::Ardupilot => crate::companion::SetpointForm::Bank,
            Autopilot::Px4 => crate::companion::SetpointForm::Path,
        }
    }

    /// Whether it streams setpoints continuously in the commanding mode (PX4's OFFBOARD falls
    /// back after COM_OF_LOSS_T without one; ArduPlane holds the last for GUID_TIMEOUT).
    pub fn streams_setpoints(self) -> bool {
        self == Autopilot::Px4
    }

    /// A PARAM_VALUE's value as a number: PX4 puts an integer parameter's raw bytes into the
    /// float field (MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE); ArduPilot casts it.
    pub fn param_number(self, value: f32, ty: MavParamType) -> f64 {
        use MavParamType::*;
        if self == Autopilot::Px4 {
            let b = value.to_bits();
            match ty {
                MAV_PARAM_TYPE_INT32 => return b as i32 as f64,
                MAV_PARAM_TYPE_UINT32 => return b as f64,
                MAV_PARAM_TYPE_INT16 => return b as u16 as i16 as f64,
                MAV_PARAM_TYPE_UINT16 => return (b as u16) as f64,
                MAV_PARAM_TYPE_INT8 => return b as u8 as i8 as f64,
                MAV_PARAM_TYPE_UINT8 => return (b as u8) as f64,
                _ => {}
            }
        }
        value as f64
    }
}

impl std::fmt::Display for Autopilot {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn px4_custom_modes_pack_main_and_sub() {
        // QGroundControl's numbers: OFFBOARD 393216, AUTO.LOITER 50593792, AUTO.RTL 84148224.
        assert_eq!(Autopilot::Px4.commanding_mode(), 393_216);
        assert_eq!(Autopilot::Px4.loiter_mode(), 50_593_792);
        assert_eq!(Autopilot::Px4.rtl_mode(), 84_148_224);
        assert_eq!(px4::name(50_593_792), "AUTO.LOITER");
        assert_eq!(
            Autopilot::Px4.set_mode_params(84_148_224)[..3],
            [1.0, 4.0, 5.0]
        );
        assert!(Autopilot::Px4.is_commanding(393_216));
        assert!(!Autopilot::Px4.is_commanding(50_593_792));
        assert!(!Autopilot::Ardupilot.is_commanding(393_216));
        assert_eq!(Autopilot::Ardupilot.set_mode_params(15)[..2], [1.0, 15.0]);
    }

    #[test]
    fn px4_integer_parameters_are_their_bytes() {
        let one = f32::from_bits(1);
        assert_eq!(
            Autopilot::Px4.param_number(one, MavParamType::MAV_PARAM_TYPE_INT32),
            1.0
        );
        let minus = f32::from_bits((-3i32) as u32);
        assert_eq!(
            Autopilot::Px4.param_number(minus, MavParamType::MAV_PARAM_TYPE_INT32),
            -3.0
        );
        assert_eq!(
            Autopilot::Px4.param_number(1.5, MavParamType::MAV_PARAM_TYPE_REAL32),
            1.5
        );
        // ArduPilot casts: 1 is 1.0.
        assert_eq!(
            Autopilot::Ardupilot.param_number(1.0, MavParamType::MAV_PARAM_TYPE_INT8),
            1.0
        );
    }

    #[test]
    fn detected_from_the_heartbeat() {
        assert_eq!(
            Autopilot::of_heartbeat(MavAutopilot::MAV_AUTOPILOT_PX4),
            Autopilot::Px4
        );
        assert_eq!(
            Autopilot::of_heartbeat(MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA),
            Autopilot::Ardupilot
        );
    }
}
