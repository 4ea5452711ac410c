//! Transport-free tests of the PX4 personality ([`super::px4`]): messages in, messages out.

// PX4 takes SET_POSITION_TARGET_GLOBAL_INT in MAV_FRAME_GLOBAL_INT (5), which the dialect
// marks superseded by MAV_FRAME_GLOBAL (0); PX4 main @ 02e73e3b rejects 0.
#![allow(deprecated)]

use super::tests::{cmd, GCS};
use super::*;
use mavlink::dialects::ardupilotmega::{
    MavParamType, MavResult, PositionTargetTypemask, PARAM_REQUEST_READ_DATA, PARAM_SET_DATA,
    SET_POSITION_TARGET_GLOBAL_INT_DATA,
};

const OFFBOARD: u32 = 6 << 16;
const HOLD: u32 = (4 << 16) | (3 << 24);
const RTL: u32 = (4 << 16) | (5 << 24);

fn px4(lockstep: bool) -> FlightController {
    let mut cfg = FcConfig::new(Preset::Small);
    cfg.lockstep = lockstep;
    cfg.personality = Personality::Px4;
    let s = cfg.generate(11, StartKind::Guidance);
    FlightController::new(cfg, s)
}

fn set_mode(f: &mut FlightController, main: f32, sub: f32) -> MavResult {
    cmd(
        f,
        MavCmd::MAV_CMD_DO_SET_MODE,
        [1.0, main, sub, 0.0, 0.0, 0.0, 0.0],
    )
    .0
}

/// A path setpoint from the vehicle's state with lateral acceleration `a` (m/s^2) to the
/// LEFT of the velocity (PX4 flies it as a right turn).
fn path(f: &mut FlightController, a_left: f64, out: &mut Vec<Outgoing>) {
    let v = f.ground_velocity();
    let s = v[0].hypot(v[1]);
    let g = f.origin().to_geodetic(crate::geo::Ned {
        n: f.state().n,
        e: f.state().e,
        d: -f.state().h,
    });
    f.handle(
        GCS,
        &MavMessage::SET_POSITION_TARGET_GLOBAL_INT(SET_POSITION_TARGET_GLOBAL_INT_DATA {
            lat_int: crate::geo::units::deg_to_e7(g.lat_deg),
            lon_int: crate::geo::units::deg_to_e7(g.lon_deg),
            alt: g.alt_m as f32,
            vx: v[0] as f32,
            vy: v[1] as f32,
            afx: (a_left * v[1] / s) as f32,
            afy: (-a_left * v[0] / s) as f32,
            type_mask: PositionTargetTypemask::from_bits_retain(1024 | 2048),
            target_system: 1,
            target_component: 1,
            coordinate_frame: MavFrame::MAV_FRAME_GLOBAL_INT,
            ..Default::default()
        }),
        out,
    );
}

fn heartbeat_of(f: &FlightController) -> mavlink::dialects::ardupilotmega::HEARTBEAT_DATA {
    match f.heartbeat() {
        MavMessage::HEARTBEAT(h) => h,
        _ => unreachable!(),
    }
}

#[test]
fn presents_itself_as_px4_in_hold() {
    let f = px4(false);
    let h = heartbeat_of(&f);
    assert_eq!(
        h.autopilot,
        mavlink::dialects::ardupilotmega::MavAutopilot::MAV_AUTOPILOT_PX4
    );
    assert_eq!(h.custom_mode, HOLD);
    assert_eq!(h.base_mode.bits(), 157);
    assert_eq!(Mode::Loiter.px4_custom_mode(), 50_593_792);
    assert_eq!(Mode::from_px4(6, 0), Some(Mode::Guided));
    assert_eq!(Mode::from_px4(3, 0), None, "POSCTL is flown on sticks");
    assert!(px4::is_manual(3) && !px4::is_manual(6));
}

#[test]
fn offboard_only_with_a_setpoint_stream_and_it_fails_safe_without() {
    let mut f = px4(false);
    // No setpoint yet: PX4's commander refuses the switch.
    assert_eq!(
        set_mode(&mut f, 6.0, 0.0),
        MavResult::MAV_RESULT_TEMPORARILY_REJECTED
    );
    assert_eq!(f.mode(), Mode::Loiter);
    // POSCTL without RC: accepted, not entered; an unknown main mode: refused.
    assert_eq!(set_mode(&mut f, 3.0, 0.0), MavResult::MAV_RESULT_ACCEPTED);
    assert_eq!(f.mode(), Mode::Loiter);
    assert_eq!(
        set_mode(&mut f, 9.0, 0.0),
        MavResult::MAV_RESULT_TEMPORARILY_REJECTED
    );
    let mut out = Vec::new();
    path(&mut f, 0.0, &mut out);
    assert_eq!(set_mode(&mut f, 6.0, 0.0), MavResult::MAV_RESULT_ACCEPTED);
    assert_eq!(heartbeat_of(&f).custom_mode, OFFBOARD);
    // Streamed at 10 Hz for 3 s: it stays in OFFBOARD.
    for _ in 0..30 {
        path(&mut f, 0.0, &mut out);
        f.advance(5, &mut out);
    }
    assert_eq!(f.mode(), Mode::Guided);
    // The stream stops: COM_OF_LOSS_T (1 s) later it returns (AUTO.RTL), and says so.
    out.clear();
    f.advance(45, &mut out);
    assert_eq!(
        f.mode(),
        Mode::Guided,
        "0.9 s without a setpoint is within 1 s"
    );
    f.advance(10, &mut out);
    assert_eq!(f.mode(), Mode::Rtl);
    assert_eq!(heartbeat_of(&f).custom_mode, RTL);
    assert!(out
        .iter()
        .any(|o| matches!(&o.msg, MavMessage::STATUSTEXT(t)
        if t.text.to_str().unwrap_or("").contains("offboard signal lost"))));
    // COM_OF_LOSS_T is a parameter: at 3 s the same gap keeps OFFBOARD.
    f.handle(
        GCS,
        &MavMessage::PARAM_SET(PARAM_SET_DATA {
            param_value: 3.0,
            target_system: 1,
            target_component: 1,
            param_id: "COM_OF_LOSS_T".into(),
            param_type: MavParamType::MAV_PARAM_TYPE_REAL32,
        }),
        &mut out,
    );
    path(&mut f, 0.0, &mut out);
    assert_eq!(set_mode(&mut f, 6.0, 0.0), MavResult::MAV_RESULT_ACCEPTED);
    f.advance(100, &mut out);
    assert_eq!(f.mode(), Mode::Guided);
}

#[test]
fn a_path_setpoint_turns_by_its_curvature_on_px4s_side() {
    let mut f = px4(false);
    let mut out = Vec::new();
    path(&mut f, 0.0, &mut out);
    set_mode(&mut f, 6.0, 0.0);
    // g * 0.5 to the left of the velocity: PX4 reads -(v x a) and turns right, N_z 0.5
    // (curvature a / V^2 flown at the ground speed V).
    let a = crate::atmosphere::G0 * 0.5;
    let psi0 = f.state().psi;
    for _ in 0..60 {
        path(&mut f, a, &mut out);
        f.advance(5, &mut out);
    }
    assert!(
        (f.state().nz - 0.5).abs() < 0.01,
        "achieved N_z {}",
        f.state().nz
    );
    assert!(
        geo::wrap_pi(f.state().psi - psi0) > 0.3,
        "turned right (clockwise)"
    );
    // To the right: a left turn.
    for _ in 0..60 {
        path(&mut f, -a, &mut out);
        f.advance(5, &mut out);
    }
    assert!((f.state().nz + 0.5).abs() < 0.01, "N_z {}", f.state().nz);
}

#[test]
fn wind_cov_replaces_wind_and_its_interval_is_settable() {
    let mut f = px4(true);
    let mut out = Vec::new();
    f.burst(&mut out);
    assert!(out.iter().any(|o| matches!(o.msg, MavMessage::WIND_COV(_))));
    assert!(!out.iter().any(|o| matches!(o.msg, MavMessage::WIND(_))));
    assert!(!out
        .iter()
        .any(|o| matches!(o.msg, MavMessage::FENCE_STATUS(_))));
    let w = f.wind_ne();
    let got = out
        .iter()
        .find_map(|o| match &o.msg {
            MavMessage::WIND_COV(c) => Some([c.wind_x as f64, c.wind_y as f64]),
            _ => None,
        })
        .unwrap();
    assert!((got[0] - w[0]).abs() < 1e-4 && (got[1] - w[1]).abs() < 1e-4);
    let p = |id: f32| [id, 100_000.0, 0.0, 0.0, 0.0, 0.0, 0.0];
    assert_eq!(
        cmd(&mut f, MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL, p(231.0)).0,
        MavResult::MAV_RESULT_ACCEPTED
    );
    assert_eq!(
        cmd(&mut f, MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL, p(168.0)).0,
        MavResult::MAV_RESULT_FAILED
    );
}

#[test]
fn integer_parameters_travel_as_their_bytes() {
    let mut f = px4(false);
    let mut out = Vec::new();
    f.handle(
        GCS,
        &MavMessage::PARAM_REQUEST_READ(PARAM_REQUEST_READ_DATA {
            param_index: -1,
            target_system: 1,
            target_component: 1,
            param_id: "SIM_LOCKSTEP".into(),
        }),
        &mut out,
    );
    let v = out
        .iter()
        .find_map(|o| match &o.msg {
            MavMessage::PARAM_VALUE(p) => Some(p.clone()),
            _ => None,
        })
        .expect("SIM_LOCKSTEP answered");
    assert_ne!(v.param_type, MavParamType::MAV_PARAM_TYPE_REAL32);
    assert_eq!(v.param_value.to_bits(), 0, "0 as an int32's bytes");
    // A PARAM_SET of an integer parameter carries its bytes: SIM_DROP_SERVO = 9.
    out.clear();
    f.handle(
        GCS,
        &MavMessage::PARAM_SET(PARAM_SET_DATA {
            param_value: f32::from_bits(9),
            target_system: 1,
            target_component: 1,
            param_id: "SIM_DROP_SERVO".into(),
            param_type: MavParamType::MAV_PARAM_TYPE_INT32,
        }),
        &mut out,
    );
    assert_eq!(f.params().value("SIM_DROP_SERVO"), 9.0);
    let echo = out
        .iter()
        .find_map(|o| match &o.msg {
            MavMessage::PARAM_VALUE(p) => Some(p.param_value.to_bits()),
            _ => None,
        })
        .unwrap();
    assert_eq!(echo, 9);
    // Floats stay floats; COM_OF_LOSS_T is PX4's 1 s.
    assert_eq!(f.params().value("COM_OF_LOSS_T"), 1.0);
}

#[test]
fn the_gripper_answers_in_progress_then_accepted_a_second_later() {
    let mut f = px4(false);
    let (r, _) = cmd(
        &mut f,
        MavCmd::MAV_CMD_DO_GRIPPER,
        [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
    );
    assert_eq!(r, MavResult::MAV_RESULT_IN_PROGRESS);
    assert!(!f.payload_loaded(), "the payload leaves at once");
    let mut out = Vec::new();
    f.advance(45, &mut out);
    let acked = |out: &[Outgoing]| {
        out.iter().any(|o| matches!(&o.msg, MavMessage::COMMAND_ACK(a)
            if a.command == MavCmd::MAV_CMD_DO_GRIPPER && a.result == MavResult::MAV_RESULT_ACCEPTED))
    };
    assert!(!acked(&out));
    f.advance(10, &mut out);
    assert!(acked(&out));
}

#[test]
fn lockstep_path_setpoints_step_and_a_zero_advance_is_one_shot() {
    let mut f = px4(true);
    let t0 = f.time_ms();
    let mut out = Vec::new();
    path(&mut f, 0.0, &mut out);
    assert_eq!(f.time_ms(), t0 + 500, "one decision period");
    assert!(out.iter().any(|o| matches!(o.msg, MavMessage::WIND_COV(_))));
    // MAV_CMD_USER_2 k = 0, one shot: the next setpoint acts without advancing.
    assert_eq!(
        cmd(&mut f, CMD_ADVANCE, [0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0]).0,
        MavResult::MAV_RESULT_ACCEPTED
    );
    path(&mut f, 0.0, &mut out);
    assert_eq!(f.time_ms(), t0 + 500);
    assert_eq!(set_mode(&mut f, 6.0, 0.0), MavResult::MAV_RESULT_ACCEPTED);
    // k = 0 advancing now is meaningless: DENIED.
    assert_eq!(
        cmd(&mut f, CMD_ADVANCE, [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]).0,
        MavResult::MAV_RESULT_DENIED
    );
}
