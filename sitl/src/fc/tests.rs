//! Transport-free tests of the flight controller: messages in, messages out.

#![allow(deprecated)]

use super::*;
use mavlink::dialects::ardupilotmega::{
    AttitudeTargetTypemask, MavResult, COMMAND_LONG_DATA, PARAM_SET_DATA, SET_ATTITUDE_TARGET_DATA,
    SET_MODE_DATA,
};

pub(super) const GCS: MavHeader = MavHeader {
    system_id: 255,
    component_id: 190,
    sequence: 0,
};

fn fc(lockstep: bool) -> FlightController {
    let mut cfg = FcConfig::new(Preset::Small);
    cfg.lockstep = lockstep;
    let s = cfg.generate(11, StartKind::Guidance);
    FlightController::new(cfg, s)
}

/// Sends COMMAND_LONG `c` from the GCS; its result and everything the vehicle sent.
pub(super) fn cmd(f: &mut FlightController, c: MavCmd, p: [f32; 7]) -> (MavResult, Vec<Outgoing>) {
    let mut out = Vec::new();
    f.handle(
        GCS,
        &MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
            param1: p[0],
            param2: p[1],
            param3: p[2],
            param4: p[3],
            param5: p[4],
            param6: p[5],
            param7: p[6],
            command: c,
            target_system: 1,
            target_component: 1,
            confirmation: 0,
        }),
        &mut out,
    );
    let r = out
        .iter()
        .find_map(|o| match &o.msg {
            MavMessage::COMMAND_ACK(a) if a.command == c => Some(a.result),
            _ => None,
        })
        .expect("every command is acked");
    (r, out)
}

fn p2(a: f32, b: f32) -> [f32; 7] {
    [a, b, 0.0, 0.0, 0.0, 0.0, 0.0]
}

fn bank(f: &mut FlightController, roll_deg: f64, out: &mut Vec<Outgoing>) {
    f.handle(
        GCS,
        &MavMessage::SET_ATTITUDE_TARGET(SET_ATTITUDE_TARGET_DATA {
            q: roll_quaternion(roll_deg.to_radians()),
            type_mask: AttitudeTargetTypemask::from_bits_retain(254),
            target_system: 1,
            target_component: 1,
            ..Default::default()
        }),
        out,
    );
}

fn texts(out: &[Outgoing]) -> Vec<String> {
    out.iter()
        .filter_map(|o| match &o.msg {
            MavMessage::STATUSTEXT(t) => Some(t.text.to_str().unwrap_or("").to_string()),
            _ => None,
        })
        .collect()
}

#[test]
fn starts_airborne_armed_loitering_as_arduplane() {
    let f = fc(false);
    match f.heartbeat() {
        MavMessage::HEARTBEAT(h) => {
            assert_eq!(h.custom_mode, 12);
            assert_eq!(h.base_mode.bits(), 217);
            assert_eq!(h.mavtype as u32, 1);
            assert_eq!(h.autopilot as u32, 3);
        }
        m => panic!("{m:?}"),
    }
    assert_eq!(f.state().h, f.scenario().alt_m);
    assert!(f.payload_loaded());
}

#[test]
fn mode_commands_and_their_results() {
    let mut f = fc(false);
    assert_eq!(
        cmd(&mut f, MavCmd::MAV_CMD_DO_SET_MODE, p2(1.0, 15.0)).0,
        MavResult::MAV_RESULT_ACCEPTED
    );
    assert_eq!(f.mode(), Mode::Guided);
    assert_eq!(
        cmd(&mut f, MavCmd::MAV_CMD_DO_SET_MODE, p2(1.0, 3.0)).0,
        MavResult::MAV_RESULT_FAILED
    );
    assert_eq!(
        cmd(&mut f, MavCmd::MAV_CMD_DO_SET_MODE, p2(1.0, f32::NAN)).0,
        MavResult::MAV_RESULT_DENIED
    );
    assert_eq!(
        cmd(&mut f, MavCmd::MAV_CMD_DO_SET_MODE, p2(0.0, 12.0)).0,
        MavResult::MAV_RESULT_DENIED
    );
    assert_eq!(f.mode(), Mode::Guided);
    // The legacy SET_MODE message is acked as DO_SET_MODE.
    let mut out = Vec::new();
    f.handle(
        GCS,
        &MavMessage::SET_MODE(SET_MODE_DATA {
            custom_mode: 11,
            target_system: 1,
            base_mode: mavlink::dialects::ardupilotmega::MavModeFlag::from_bits_retain(1),
        }),
        &mut out,
    );
    assert_eq!(f.mode(), Mode::Rtl);
    assert!(out.iter().any(|o| matches!(&o.msg, MavMessage::COMMAND_ACK(a) if a.command == MavCmd::MAV_CMD_DO_SET_MODE && a.result == MavResult::MAV_RESULT_ACCEPTED)));
    // Arming: unforced disarm in flight fails, forced works, arm again.
    assert_eq!(
        cmd(&mut f, MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, p2(0.0, 0.0)).0,
        MavResult::MAV_RESULT_FAILED
    );
    assert_eq!(
        cmd(
            &mut f,
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            p2(0.0, 21196.0)
        )
        .0,
        MavResult::MAV_RESULT_ACCEPTED
    );
    assert!(!f.armed());
    assert_eq!(
        cmd(
            &mut f,
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            p2(f32::NAN, 0.0)
        )
        .0,
        MavResult::MAV_RESULT_DENIED
    );
    assert_eq!(
        cmd(&mut f, MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, p2(1.0, 0.0)).0,
        MavResult::MAV_RESULT_ACCEPTED
    );
    assert!(f.armed());
    // Unknown to this vehicle.
    assert_eq!(
        cmd(&mut f, MavCmd::MAV_CMD_DO_SET_HOME, p2(0.0, 0.0)).0,
        MavResult::MAV_RESULT_UNSUPPORTED
    );
    // Messages for another system are not ours.
    let mut out = Vec::new();
    f.handle(
        GCS,
        &MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
            command: MavCmd::MAV_CMD_DO_SET_MODE,
            param1: 1.0,
            param2: 15.0,
            target_system: 7,
            ..Default::default()
        }),
        &mut out,
    );
    assert!(out.is_empty());
    assert_eq!(f.mode(), Mode::Rtl);
}

#[test]
fn guided_bank_is_clamped_and_times_out_to_the_guided_point() {
    let mut f = fc(false);
    let mut out = Vec::new();
    // Outside GUIDED a setpoint is ignored silently.
    bank(&mut f, 30.0, &mut out);
    assert!(out.is_empty());
    cmd(&mut f, MavCmd::MAV_CMD_DO_SET_MODE, p2(1.0, 15.0));
    bank(&mut f, 80.0, &mut out);
    assert!(out.is_empty(), "never acknowledged");
    f.advance(150, &mut out); // 3 s = 4.3 tau
    assert!(
        (f.state().nz - 1.0).abs() < 0.02,
        "clamped to tan(45 deg): {}",
        f.state().nz
    );
    bank(&mut f, -30.0, &mut out);
    f.advance(149, &mut out); // 2.98 s: still held
    let held = 30f64.to_radians().tan();
    assert!((f.state().nz + held).abs() < 0.03, "{}", f.state().nz);
    f.advance(2, &mut out); // past GUID_TIMEOUT: loiter about here
    let p = [f.state().n, f.state().e];
    let r = default_loiter_radius(&f.config().preset);
    let mut max_d: f64 = 0.0;
    for _ in 0..3000 {
        f.advance(1, &mut out);
        max_d = max_d.max((f.state().n - p[0]).hypot(f.state().e - p[1]));
    }
    assert!(max_d < 2.5 * r, "stays near the guided point: {max_d}");
    assert_eq!(f.mode(), Mode::Guided);
}

/// Sends COMMAND_INT MAV_CMD_GUIDED_CHANGE_ALTITUDE (`z` in `frame`, `rate` m/s); its result.
fn change_alt(f: &mut FlightController, frame: MavFrame, z: f32, rate: f32) -> MavResult {
    let mut out = Vec::new();
    f.handle(
        GCS,
        &MavMessage::COMMAND_INT(mavlink::dialects::ardupilotmega::COMMAND_INT_DATA {
            param3: rate,
            z,
            command: MavCmd::MAV_CMD_GUIDED_CHANGE_ALTITUDE,
            frame,
            target_system: 1,
            target_component: 1,
            ..Default::default()
        }),
        &mut out,
    );
    out.iter()
        .find_map(|o| match &o.msg {
            MavMessage::COMMAND_ACK(a) if a.command == MavCmd::MAV_CMD_GUIDED_CHANGE_ALTITUDE => {
                Some(a.result)
            }
            _ => None,
        })
        .expect("acked")
}

#[test]
fn guided_change_altitude_climbs_and_sinks_at_the_preset_rates() {
    use mavlink::dialects::ardupilotmega::MavFrame::*;
    let mut f = fc(false);
    let h0 = f.state().h;
    // GUIDED only, as ArduPlane; 0 and -1 are refused.
    assert_eq!(
        change_alt(&mut f, MAV_FRAME_GLOBAL_RELATIVE_ALT, 100.0, 0.0),
        MavResult::MAV_RESULT_FAILED
    );
    cmd(&mut f, MavCmd::MAV_CMD_DO_SET_MODE, p2(1.0, 15.0));
    for z in [0.0, -1.0, f32::NAN] {
        assert_eq!(
            change_alt(&mut f, MAV_FRAME_GLOBAL_RELATIVE_ALT, z, 0.0),
            MavResult::MAV_RESULT_DENIED
        );
    }
    assert_eq!(
        change_alt(&mut f, MAV_FRAME_LOCAL_NED, 50.0, 0.0),
        MavResult::MAV_RESULT_DENIED
    );
    let v = f.config().preset.vertical();
    // 60 m down above home: at the sink limit while far, then the first-order approach.
    let target = h0 - 60.0;
    assert_eq!(
        change_alt(
            &mut f,
            MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
            target as f32,
            0.0
        ),
        MavResult::MAV_RESULT_ACCEPTED
    );
    let mut out = Vec::new();
    f.advance(50, &mut out); // 1 s
    assert!(
        (f.state().h - (h0 - v.sink_max_m_s)).abs() < 1e-6,
        "{}",
        f.state().h
    );
    f.advance(50 * 60, &mut out);
    assert!((f.state().h - target).abs() < 0.05, "{}", f.state().h);
    // AMSL, at a rate asked for: ArduPlane's crawl, a 30th of it (3 m/s asked: 0.1 m/s).
    let amsl = f.config().home.alt_m + h0;
    assert_eq!(
        change_alt(&mut f, MAV_FRAME_GLOBAL, amsl as f32, 3.0),
        MavResult::MAV_RESULT_ACCEPTED
    );
    let before = f.state().h;
    f.advance(50, &mut out);
    assert!((f.state().h - before - 0.1).abs() < 1e-6);
    // At the limit (rate 0): the telemetry says it, GLOBAL_POSITION_INT vz (down) and
    // VFR_HUD climb.
    change_alt(&mut f, MAV_FRAME_GLOBAL, amsl as f32, 0.0);
    f.advance(1, &mut out);
    let mut out = Vec::new();
    f.burst(&mut out);
    for o in &out {
        match &o.msg {
            MavMessage::GLOBAL_POSITION_INT(g) => assert_eq!(g.vz, -500),
            MavMessage::VFR_HUD(h) => assert!((h.climb - 5.0).abs() < 1e-6),
            _ => {}
        }
    }
    // COMMAND_LONG as ArduPilot runs it: a COMMAND_INT above home, z = param7.
    let (r, _) = cmd(
        &mut f,
        MavCmd::MAV_CMD_GUIDED_CHANGE_ALTITUDE,
        [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, (h0 + 10.0) as f32],
    );
    assert_eq!(r, MavResult::MAV_RESULT_ACCEPTED);
    f.advance(50 * 30, &mut out);
    assert!((f.state().h - h0 - 10.0).abs() < 0.05, "{}", f.state().h);
    // Out of GUIDED the height is held.
    cmd(&mut f, MavCmd::MAV_CMD_DO_SET_MODE, p2(1.0, 12.0));
    let held = f.state().h;
    f.advance(100, &mut out);
    assert_eq!(f.state().h, held);
}

#[test]
fn yaw_rate_form_and_change_heading() {
    let mut f = fc(false);
    cmd(&mut f, MavCmd::MAV_CMD_DO_SET_MODE, p2(1.0, 15.0));
    let v = f.state().airspeed;
    let mut out = Vec::new();
    f.handle(
        GCS,
        &MavMessage::SET_ATTITUDE_TARGET(SET_ATTITUDE_TARGET_DATA {
            body_yaw_rate: 0.1,
            type_mask: AttitudeTargetTypemask::from_bits_retain(0b1100_0011),
            ..Default::default()
        }),
        &mut out,
    );
    f.advance(140, &mut out);
    assert!((f.state().nz - 0.1 * v / crate::atmosphere::G0).abs() < 0.01);
    assert_eq!(
        cmd(
            &mut f,
            MavCmd::MAV_CMD_GUIDED_CHANGE_HEADING,
            [0.0, 400.0, 0.0, 0.0, 0.0, 0.0, 0.0]
        )
        .0,
        MavResult::MAV_RESULT_DENIED
    );
    assert_eq!(
        cmd(
            &mut f,
            MavCmd::MAV_CMD_GUIDED_CHANGE_HEADING,
            [0.0, 90.0, 5.0, 0.0, 0.0, 0.0, 0.0]
        )
        .0,
        MavResult::MAV_RESULT_ACCEPTED
    );
    f.advance(3000, &mut out);
    let gv = f.ground_velocity();
    let course = gv[1].atan2(gv[0]).to_degrees();
    assert!((course - 90.0).abs() < 1.0, "{course}");
    cmd(&mut f, MavCmd::MAV_CMD_DO_SET_MODE, p2(1.0, 12.0));
    assert_eq!(
        cmd(
            &mut f,
            MavCmd::MAV_CMD_GUIDED_CHANGE_HEADING,
            [0.0, 90.0, 5.0, 0.0, 0.0, 0.0, 0.0]
        )
        .0,
        MavResult::MAV_RESULT_FAILED
    );
}

#[test]
fn params_set_read_only_and_wind() {
    let mut f = fc(false);
    let mut out = Vec::new();
    let set = |f: &mut FlightController, name: &str, v: f32, out: &mut Vec<Outgoing>| {
        out.clear();
        f.handle(
            GCS,
            &MavMessage::PARAM_SET(PARAM_SET_DATA {
                param_value: v,
                target_system: 1,
                target_component: 1,
                param_id: name.into(),
                param_type: mavlink::dialects::ardupilotmega::MavParamType::MAV_PARAM_TYPE_REAL32,
            }),
            out,
        );
    };
    set(&mut f, "SIM_WIND_E", 5.0, &mut out);
    assert!(matches!(&out[0].msg, MavMessage::PARAM_VALUE(p) if p.param_value == 5.0));
    assert_eq!(f.wind_ne(), [0.0, 5.0]);
    assert_eq!(f.params().value("SIM_WIND_DIR"), 270.0);
    match f.message(168) {
        Some(MavMessage::WIND(w)) => {
            assert!((w.direction - 270.0).abs() < 1e-3 && (w.speed - 5.0).abs() < 1e-6)
        }
        m => panic!("{m:?}"),
    }
    set(&mut f, "SIM_SEED", 99.0, &mut out);
    assert!(matches!(&out[0].msg, MavMessage::PARAM_VALUE(p) if p.param_value == 11.0));
    set(&mut f, "GUID_TIMEOUT", f32::NAN, &mut out);
    assert!(matches!(&out[0].msg, MavMessage::PARAM_VALUE(p) if p.param_value == 3.0));
    set(&mut f, "NO_SUCH_PARAM", 1.0, &mut out);
    assert!(out.is_empty());
    // The wind set now is the next reset's wind too.
    cmd(&mut f, CMD_RESET, [12.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
    assert_eq!(f.scenario().wind_ne_m_s, [0.0, 5.0]);
}

#[test]
fn lockstep_setpoints_step_one_decision_and_burst() {
    let mut f = fc(true);
    let mut out = Vec::new();
    let t0 = f.time_ms();
    f.advance(10, &mut out);
    assert!(out.is_empty(), "no streams in lockstep");
    bank(&mut f, 10.0, &mut out); // LOITER: ignored as a setpoint, still a step
    assert_eq!(f.time_ms(), t0 + 200 + 500);
    let ids: Vec<u32> = out
        .iter()
        .map(|o| mavlink::Message::message_id(&o.msg))
        .collect();
    assert_eq!(ids, BURST_IDS.to_vec());
    out.clear();
    assert_eq!(
        cmd(&mut f, CMD_ADVANCE, p2(0.0, 0.0)).0,
        MavResult::MAV_RESULT_DENIED
    );
    assert_eq!(
        cmd(&mut f, CMD_ADVANCE, p2(2.5, 0.0)).0,
        MavResult::MAV_RESULT_DENIED
    );
    assert_eq!(
        cmd(&mut f, CMD_ADVANCE, p2(f32::NAN, 0.0)).0,
        MavResult::MAV_RESULT_DENIED
    );
    let (r, o) = cmd(&mut f, CMD_ADVANCE, p2(7.0, 1.0));
    assert_eq!((r, o.len()), (MavResult::MAV_RESULT_ACCEPTED, 1));
    let t1 = f.time_ms();
    bank(&mut f, 0.0, &mut out);
    assert_eq!(f.time_ms(), t1 + 140, "one-shot k");
    bank(&mut f, 0.0, &mut out);
    assert_eq!(f.time_ms(), t1 + 640);
    let (r, o) = cmd(&mut f, CMD_ADVANCE, p2(3.0, 0.0));
    assert_eq!(r, MavResult::MAV_RESULT_ACCEPTED);
    assert_eq!(o.len(), 1 + BURST_IDS.len(), "ack then burst");
    assert!(matches!(o[0].msg, MavMessage::COMMAND_ACK(_)));
    // Real time refuses USER_2.
    let mut rt = fc(false);
    assert_eq!(
        cmd(&mut rt, CMD_ADVANCE, p2(3.0, 0.0)).0,
        MavResult::MAV_RESULT_TEMPORARILY_REJECTED
    );
}

#[test]
fn resets_are_deterministic_and_keep_the_clock() {
    let run = |f: &mut FlightController| {
        let (r, o) = cmd(f, CMD_RESET, [1234.0, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0]);
        assert_eq!(r, MavResult::MAV_RESULT_ACCEPTED);
        assert!(
            texts(&o).iter().any(|t| t.contains("seed 66770")),
            "{:?}",
            texts(&o)
        );
        cmd(f, MavCmd::MAV_CMD_DO_SET_MODE, p2(1.0, 15.0));
        let mut out = Vec::new();
        for k in 0..40 {
            bank(f, (k as f64 * 7.0) % 40.0 - 20.0, &mut out);
        }
        f.burst(&mut out);
        (*f.state(), out.pop())
    };
    let mut a = fc(true);
    let mut b = fc(true);
    let ra = run(&mut a);
    let t = a.time_ms();
    let ra2 = run(&mut a);
    assert!(a.time_ms() > t);
    let rb = run(&mut b);
    assert_eq!(ra.0, ra2.0);
    assert_eq!(ra.0, rb.0);
    assert_eq!(a.scenario().seed, 66770);
    assert_eq!(a.scenario().kind, StartKind::Aiming);
    assert_eq!(
        cmd(&mut a, CMD_RESET, [70000.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]).0,
        MavResult::MAV_RESULT_DENIED
    );
    assert_eq!(
        cmd(&mut a, CMD_RESET, [1.0, 0.0, 2.0, 0.0, 0.0, 0.0, 0.0]).0,
        MavResult::MAV_RESULT_DENIED
    );
}

#[test]
fn gripper_release_reports_the_modelled_impact_at_ground_contact() {
    let mut f = fc(true);
    let mut out = Vec::new();
    f.advance(3, &mut out);
    let s = *f.state();
    let v = f.ground_velocity();
    let expect = payload::fall(
        FallState {
            pos: [s.n, s.e, -s.h],
            vel: [v[0], v[1], 0.0],
        },
        f.wind_ne(),
        &f.config().preset.payload,
        f.config().home.alt_m,
        None,
    );
    let t_rel = f.time_ms();
    let (r, o) = cmd(&mut f, MavCmd::MAV_CMD_DO_GRIPPER, p2(1.0, 0.0));
    assert_eq!(r, MavResult::MAV_RESULT_ACCEPTED);
    assert_eq!(
        texts(&o),
        vec!["Gripper load releasing", "Gripper load released"]
    );
    assert!(!f.payload_loaded());
    let mut reported = None;
    for _ in 0..100_000 {
        out.clear();
        f.advance(1, &mut out);
        if texts(&out).iter().any(|t| t.contains("impact")) {
            reported = Some(f.time_ms());
            break;
        }
    }
    let t = reported.expect("impact reported");
    let fall_ms = expect.fall_time_s * 1000.0;
    assert!((t - t_rel) as f64 >= fall_ms && ((t - t_rel) as f64) < fall_ms + 20.0);
    let imp = *f.impact().expect("recorded");
    assert!((imp.n - expect.n).abs() < 1e-9 && (imp.e - expect.e).abs() < 1e-9);
    let tg = f.target();
    assert!((imp.err_n - (expect.n - tg[0])).abs() < 1e-9);
    let txt = texts(&out).concat();
    assert_eq!(
        txt,
        format!(
            "Payload impact: {:.1} m from target ({:.1} N, {:.1} E)",
            imp.err_m, imp.err_n, imp.err_e
        )
    );
    let names: Vec<String> = out
        .iter()
        .filter_map(|o| match &o.msg {
            MavMessage::NAMED_VALUE_FLOAT(n) => Some(n.name.to_str().unwrap_or("").to_string()),
            _ => None,
        })
        .collect();
    assert_eq!(names, vec!["IMPACT_ERR", "IMPACT_N", "IMPACT_E"]);
    // Grab reloads; NaN is denied.
    assert_eq!(
        cmd(&mut f, MavCmd::MAV_CMD_DO_GRIPPER, p2(1.0, f32::NAN)).0,
        MavResult::MAV_RESULT_DENIED
    );
    cmd(&mut f, MavCmd::MAV_CMD_DO_GRIPPER, p2(1.0, 1.0));
    assert!(f.payload_loaded());
    // DO_SET_SERVO on SIM_DROP_SERVO at SIM_DROP_PWM releases too.
    let (_, o) = cmd(&mut f, MavCmd::MAV_CMD_DO_SET_SERVO, p2(9.0, 1100.0));
    assert!(texts(&o).contains(&"Gripper load released".to_string()));
    assert_eq!(f.payloads_falling(), 1);
}

#[test]
fn entering_a_threat_is_a_reported_breach_and_the_vehicle_keeps_flying() {
    let mut f = fc(false);
    let t = f.threats()[0];
    cmd(&mut f, MavCmd::MAV_CMD_DO_SET_MODE, p2(1.0, 15.0));
    // Point the aircraft at the threat and hold the heading.
    let brg = (t.e - f.state().e)
        .atan2(t.n - f.state().n)
        .to_degrees()
        .rem_euclid(360.0);
    cmd(
        &mut f,
        MavCmd::MAV_CMD_GUIDED_CHANGE_HEADING,
        [1.0, brg as f32, 0.0, 0.0, 0.0, 0.0, 0.0],
    );
    let mut out = Vec::new();
    let mut saw = false;
    for _ in 0..30_000 {
        out.clear();
        f.advance(1, &mut out);
        if texts(&out)
            .iter()
            .any(|s| s.starts_with("Fence breach: exclusion zone"))
        {
            saw = true;
            assert!(out.iter().any(|o| matches!(&o.msg, MavMessage::FENCE_STATUS(s) if s.breach_status == 1 && s.breach_count == 1)));
            break;
        }
    }
    assert!(saw && f.breached());
    assert_eq!(f.mode(), Mode::Guided);
}

#[test]
fn streams_follow_the_vehicle_clock_and_requested_rates() {
    let mut f = fc(false);
    let mut out = Vec::new();
    f.advance(49, &mut out); // 20..980 ms
    let count = |out: &[Outgoing], id: u32| {
        out.iter()
            .filter(|o| mavlink::Message::message_id(&o.msg) == id)
            .count()
    };
    assert_eq!(count(&out, 33), 4, "GLOBAL_POSITION_INT at 4 Hz");
    assert_eq!(count(&out, 0), 1, "HEARTBEAT at 1 Hz");
    assert_eq!(
        cmd(
            &mut f,
            MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
            p2(33.0, 50_000.0)
        )
        .0,
        MavResult::MAV_RESULT_ACCEPTED
    );
    assert_eq!(
        cmd(&mut f, MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL, p2(30.0, -1.0)).0,
        MavResult::MAV_RESULT_ACCEPTED
    );
    assert_eq!(
        cmd(
            &mut f,
            MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
            p2(33.0, f32::NAN)
        )
        .0,
        MavResult::MAV_RESULT_DENIED
    );
    assert_eq!(
        cmd(
            &mut f,
            MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
            p2(9999.0, 1000.0)
        )
        .0,
        MavResult::MAV_RESULT_FAILED
    );
    out.clear();
    f.advance(49, &mut out);
    assert_eq!(count(&out, 33), 20, "20 Hz");
    assert_eq!(count(&out, 30), 0, "ATTITUDE off");
    let (r, o) = cmd(&mut f, MavCmd::MAV_CMD_REQUEST_MESSAGE, p2(242.0, 0.0));
    assert_eq!(r, MavResult::MAV_RESULT_ACCEPTED);
    assert!(matches!(
        o.last().map(|x| &x.msg),
        Some(MavMessage::HOME_POSITION(_))
    ));
    assert_eq!(
        cmd(&mut f, MavCmd::MAV_CMD_REQUEST_MESSAGE, p2(f32::NAN, 0.0)).0,
        MavResult::MAV_RESULT_DENIED
    );
}

#[test]
fn auto_flies_to_the_target_and_rtl_comes_home() {
    let mut f = fc(false);
    cmd(&mut f, MavCmd::MAV_CMD_DO_SET_MODE, p2(1.0, 10.0));
    let tg = f.target();
    let mut best = f64::INFINITY;
    let mut out = Vec::new();
    for _ in 0..(400 * 50) {
        out.clear();
        f.advance(1, &mut out);
        best = best.min((f.state().n - tg[0]).hypot(f.state().e - tg[1]));
    }
    assert!(best < 50.0, "closest approach {best}");
    cmd(&mut f, MavCmd::MAV_CMD_DO_SET_MODE, p2(1.0, 11.0));
    f.advance(300 * 50, &mut out);
    let mut worst: f64 = 0.0;
    for _ in 0..(60 * 50) {
        f.advance(1, &mut out);
        worst = worst.max(f.state().n.hypot(f.state().e));
    }
    assert!(worst < 200.0, "RTL loiter within 200 m of home: {worst}");
}

#[test]
fn latency_delays_setpoints_and_releases_and_ages_the_telemetry() {
    // 100 ms = 5 physics steps.
    let mut cfg = FcConfig::new(Preset::Small);
    cfg.sim.latency_ms = 100.0;
    let s = cfg.generate(11, StartKind::Guidance);
    let mut f = FlightController::new(cfg.clone(), s.clone());
    let mut out = Vec::new();
    assert_eq!(f.latency_ms(), 100);
    assert_eq!(f.params().value("SIM_LATENCY_MS"), 100.0);
    // The same vehicle without latency, for the truth.
    let mut cfg0 = cfg.clone();
    cfg0.sim.latency_ms = 0.0;
    let mut g = FlightController::new(cfg0, s);
    for v in [&mut f, &mut g] {
        cmd(v, MavCmd::MAV_CMD_DO_SET_MODE, p2(1.0, 15.0));
        v.advance(10, &mut Vec::new());
    }
    assert_eq!(f.state(), g.state());
    // A 30 degree left bank arrives at t: for 5 steps the latency vehicle flies on as the one
    // that never got it, then turns.
    bank(&mut f, -30.0, &mut out);
    f.advance(5, &mut out);
    g.advance(5, &mut out);
    assert_eq!(f.state(), g.state(), "the setpoint acts only after 100 ms");
    f.advance(1, &mut out);
    g.advance(1, &mut out);
    assert!(
        f.state().nz < g.state().nz,
        "{:?} {:?}",
        f.state(),
        g.state()
    );
    // Telemetry describes the state 100 ms ago, stamped with the time it is sent.
    let before = *f.state();
    let t_sent = f.time_boot_ms();
    f.advance(5, &mut out);
    match f.message(33) {
        Some(MavMessage::GLOBAL_POSITION_INT(p)) => {
            let seen = f.origin().to_ned(geo::Geodetic {
                lat_deg: geo::units::e7_to_deg(p.lat),
                lon_deg: geo::units::e7_to_deg(p.lon),
                alt_m: f.origin().geo.alt_m,
            });
            assert!((seen.n - before.n).abs() < 0.02 && (seen.e - before.e).abs() < 0.02);
            assert!((seen.n - f.state().n).abs() + (seen.e - f.state().e).abs() > 1.5);
            assert_eq!(p.time_boot_ms, t_sent + 100);
        }
        m => panic!("{m:?}"),
    }
    match f.message(30) {
        Some(MavMessage::ATTITUDE(a)) => assert_eq!(a.roll, before.roll() as f32),
        m => panic!("{m:?}"),
    }
    // A release is acked at once and acts 100 ms later, with the state then.
    let (r, o) = cmd(&mut f, MavCmd::MAV_CMD_DO_GRIPPER, p2(1.0, 0.0));
    assert_eq!(r, MavResult::MAV_RESULT_ACCEPTED);
    assert_eq!(texts(&o), vec!["Gripper load releasing"]);
    assert!(f.payload_loaded());
    out.clear();
    f.advance(5, &mut out);
    assert!(f.payload_loaded(), "still on board at +80 ms");
    f.advance(1, &mut out);
    assert!(!f.payload_loaded());
    assert!(texts(&out).contains(&"Gripper load released".to_string()));
}

#[test]
fn gust_strength_and_latency_ranges_are_drawn_per_seed() {
    let mut cfg = FcConfig::new(Preset::Small);
    cfg.sim.gust_std_range = Some([0.0, 2.0]);
    cfg.sim.latency_range_ms = Some([0.0, 150.0]);
    let a = cfg.generate(5, StartKind::Guidance);
    let b = cfg.generate(6, StartKind::Guidance);
    assert_eq!(a, cfg.generate(5, StartKind::Guidance));
    assert!(a.gust_std_m_s != b.gust_std_m_s && a.latency_ms != b.latency_ms);
    assert!((0.0..2.0).contains(&a.gust_std_m_s) && (0.0..150.0).contains(&a.latency_ms));
    // The ranges draw from their own streams: the rest of the scenario is unchanged.
    let plain = FcConfig::new(Preset::Small).generate(5, StartKind::Guidance);
    assert_eq!(
        (a.target, a.threats.clone(), a.wind_ne_m_s),
        (plain.target, plain.threats, plain.wind_ne_m_s)
    );
    let f = FlightController::new(cfg, a.clone());
    assert_eq!(
        f.params().value("SIM_GUST_STD") as f32,
        a.gust_std_m_s as f32
    );
    assert_eq!(f.latency_ms(), (a.latency_ms / 20.0).round() as u64 * 20);
}

#[test]
fn an_evolving_gust_fall_drifts_in_the_gust_the_aircraft_flies_through() {
    let gusty = || {
        let mut cfg = FcConfig::new(Preset::Small);
        cfg.lockstep = true;
        cfg.sim.gust_std_m_s = 2.0;
        let s = cfg.generate(11, StartKind::Guidance);
        FlightController::new(cfg, s)
    };
    let (mut held, mut evolving) = (gusty(), gusty());
    // Evolving is the default; SIM_GUST_FALL 0 holds the release instant's gust.
    assert_eq!(evolving.params().value("SIM_GUST_FALL"), 1.0);
    let mut out = Vec::new();
    held.handle(
        GCS,
        &MavMessage::PARAM_SET(PARAM_SET_DATA {
            param_value: 0.0,
            target_system: 1,
            target_component: 1,
            param_id: "SIM_GUST_FALL".into(),
            param_type: mavlink::dialects::ardupilotmega::MavParamType::MAV_PARAM_TYPE_INT8,
        }),
        &mut out,
    );
    assert!(matches!(&out[0].msg, MavMessage::PARAM_VALUE(p) if p.param_value == 0.0));
    assert_eq!(evolving.params().value("SIM_GUST_FALL"), 1.0);
    assert_eq!(held.params().value("SIM_GUST_FALL"), 0.0);
    for f in [&mut held, &mut evolving] {
        f.advance(400, &mut out);
    }
    assert_eq!(held.state(), evolving.state());
    let (s, v) = (*held.state(), held.ground_velocity());
    let release = FallState {
        pos: [s.n, s.e, -s.h],
        vel: [v[0], v[1], 0.0],
    };
    let (payload, alt) = (held.config().preset.payload, held.config().home.alt_m);
    for f in [&mut held, &mut evolving] {
        assert_eq!(
            cmd(f, MavCmd::MAV_CMD_DO_GRIPPER, p2(1.0, 0.0)).0,
            MavResult::MAV_RESULT_ACCEPTED
        );
    }
    // The wind the aircraft meets, substep by substep, until both payloads are down.
    let mut series = vec![held.wind_ne()];
    for _ in 0..100_000 {
        held.advance(1, &mut out);
        evolving.advance(1, &mut out);
        series.push(held.wind_ne());
        if held.impact().is_some() && evolving.impact().is_some() {
            break;
        }
    }
    let (h, e) = (
        *held.impact().expect("held"),
        *evolving.impact().expect("evolving"),
    );
    let still = payload::fall(release, series[0], &payload, alt, None);
    assert!((h.n - still.n).abs() < 1e-9 && (h.e - still.e).abs() < 1e-9);
    let dt = timing::PHYSICS_DT;
    let moving = payload::fall_in(
        release,
        |t| series[((t + 1e-9) / dt).floor() as usize],
        &payload,
        alt,
        None,
    );
    assert!((e.n - moving.n).abs() < 1e-9 && (e.e - moving.e).abs() < 1e-9);
    // A gust of some 2 m/s changes over the fall: the two impacts differ.
    assert!((h.n - e.n).hypot(h.e - e.e) > 0.1, "{h:?} {e:?}");
}

// ----- TIMESYNC and the latency's jitter -----

/// A vehicle with SIM_LATENCY_MS `latency_ms` and SIM_LAT_JITTER `jitter_ms` (seed 11).
fn latent(latency_ms: f64, jitter_ms: f64, lockstep: bool) -> FlightController {
    let mut cfg = FcConfig::new(Preset::Small);
    cfg.lockstep = lockstep;
    cfg.sim.latency_ms = latency_ms;
    cfg.sim.latency_jitter_ms = jitter_ms;
    let s = cfg.generate(11, StartKind::Guidance);
    FlightController::new(cfg, s)
}

fn timesync(f: &mut FlightController, tc1: i64, ts1: i64, out: &mut Vec<Outgoing>) {
    f.handle(
        GCS,
        &MavMessage::TIMESYNC(TIMESYNC_DATA {
            tc1,
            ts1,
            target_system: 0,
            target_component: 0,
        }),
        out,
    );
}

fn timesyncs(out: &[Outgoing]) -> Vec<(TIMESYNC_DATA, Dest)> {
    out.iter()
        .filter_map(|o| match &o.msg {
            MavMessage::TIMESYNC(t) => Some((t.clone(), o.to)),
            _ => None,
        })
        .collect()
}

fn set_param(f: &mut FlightController, name: &str, v: f32) -> Vec<Outgoing> {
    let mut out = Vec::new();
    f.handle(
        GCS,
        &MavMessage::PARAM_SET(PARAM_SET_DATA {
            param_value: v,
            target_system: 1,
            target_component: 1,
            param_id: name.into(),
            param_type: mavlink::dialects::ardupilotmega::MavParamType::MAV_PARAM_TYPE_REAL32,
        }),
        &mut out,
    );
    out
}

#[test]
fn a_timesync_request_is_answered_at_once_without_latency() {
    for lockstep in [false, true] {
        let mut f = fc(lockstep);
        let mut out = Vec::new();
        // At vehicle time 0 the answer says 1 ns: tc1 = 0 would read as a request.
        timesync(&mut f, 0, 5, &mut out);
        assert_eq!(timesyncs(&out)[0].0.tc1, 1);
        f.advance(7, &mut Vec::new());
        out.clear();
        timesync(&mut f, 0, 123_456_789_012, &mut out);
        // 7 substeps of 20 ms = 140 ms = 140_000_000 ns since boot; the requester's ids from
        // its header (GCS 255/190).
        let want = TIMESYNC_DATA {
            tc1: 140_000_000,
            ts1: 123_456_789_012,
            target_system: 255,
            target_component: 190,
        };
        assert_eq!(
            out,
            vec![Outgoing {
                msg: MavMessage::TIMESYNC(want),
                to: Dest::Reply
            }]
        );
        // Someone's answer (tc1 != 0) is not a request: ignored silently.
        out.clear();
        timesync(&mut f, 140_000_000, 99, &mut out);
        assert!(out.is_empty());
        // A request for another system is not ours.
        f.handle(
            GCS,
            &MavMessage::TIMESYNC(TIMESYNC_DATA {
                target_system: 7,
                ..Default::default()
            }),
            &mut out,
        );
        assert!(out.is_empty());
    }
}

#[test]
fn a_timesync_request_waits_out_the_latency_up_and_down() {
    // L = 100 ms = 5 substeps.
    let mut f = latent(100.0, 0.0, true);
    let mut out = Vec::new();
    f.advance(3, &mut out);
    let arrival_ns = f.time_ms() as i64 * 1_000_000; // 60 ms
    timesync(&mut f, 0, 42, &mut out);
    assert!(out.is_empty(), "nothing goes out on arrival");
    f.advance(9, &mut out);
    assert!(timesyncs(&out).is_empty(), "not before 2L = 10 substeps");
    f.advance(1, &mut out);
    let got = timesyncs(&out);
    assert_eq!(got.len(), 1);
    let (t, to) = got[0].clone();
    // Processed at 60 + 100 = 160 ms, answered at 260 ms.
    assert_eq!(t.tc1 - arrival_ns, 100_000_000);
    assert_eq!(t.tc1, 160_000_000);
    assert_eq!((t.ts1, t.target_system, t.target_component), (42, 255, 190));
    assert_eq!(
        to,
        Dest::Sys {
            system_id: 255,
            component_id: 190
        },
        "by then the link answered may be another"
    );
    // A lockstep decision carries the answer, before its burst.
    out.clear();
    timesync(&mut f, 0, 43, &mut out);
    bank(&mut f, 0.0, &mut out);
    let ids: Vec<u32> = out
        .iter()
        .map(|o| mavlink::Message::message_id(&o.msg))
        .collect();
    assert_eq!(ids[0], 111);
    assert_eq!(ids[1..], BURST_IDS);
    // Someone's answer never gets one.
    out.clear();
    timesync(&mut f, 7, 44, &mut out);
    f.advance(20, &mut out);
    assert!(timesyncs(&out).is_empty());
    // A reset, or a latency change, drops what waits.
    timesync(&mut f, 0, 45, &mut out);
    assert_eq!(
        cmd(&mut f, CMD_RESET, [11.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]).0,
        MavResult::MAV_RESULT_ACCEPTED
    );
    out.clear();
    f.advance(20, &mut out);
    assert!(timesyncs(&out).is_empty(), "{:?}", timesyncs(&out));
    timesync(&mut f, 0, 46, &mut out);
    set_param(&mut f, "SIM_LATENCY_MS", 200.0);
    f.advance(40, &mut out);
    assert!(timesyncs(&out).is_empty(), "{:?}", timesyncs(&out));
    // And the new latency holds: 2 x 200 ms = 20 substeps.
    timesync(&mut f, 0, 47, &mut out);
    f.advance(19, &mut out);
    assert!(timesyncs(&out).is_empty());
    f.advance(1, &mut out);
    assert_eq!(timesyncs(&out)[0].0.ts1, 47);
}

/// The delay, in substeps, of each of `n` GUIDED setpoints sent one per substep.
fn setpoint_delays(f: &mut FlightController, n: usize) -> Vec<u64> {
    cmd(f, MavCmd::MAV_CMD_DO_SET_MODE, p2(1.0, 15.0));
    let mut delays = Vec::new();
    let mut last_due = 0;
    for k in 0..n {
        let now = f.substeps();
        bank(f, (k % 7) as f64 * 5.0 - 15.0, &mut Vec::new());
        let due = f.latency.setpoints.back().expect("waiting").0;
        assert!(
            due >= last_due,
            "setpoint {k} would act before an earlier one"
        );
        last_due = due;
        delays.push(due - now);
        f.advance(1, &mut Vec::new());
    }
    delays
}

#[test]
fn jitter_delays_setpoints_within_l_to_l_plus_j_in_order_and_per_seed() {
    // L = 100 ms = 5 substeps, J = 60 ms: j = round(U[0, 60] / 20) in 0..=3 substeps
    // (P = 1/6, 1/3, 1/3, 1/6), so delays of 5..=8 substeps = 100..=160 ms.
    let mut f = latent(100.0, 60.0, false);
    let d = setpoint_delays(&mut f, 200);
    assert!(d.iter().all(|&k| (5..=8).contains(&k)), "{d:?}");
    for k in 5..=8 {
        assert!(d.contains(&k), "delay {k} never drawn in 200: {d:?}");
    }
    // The same seed draws the same, from the vehicle's start or a reset to it.
    assert_eq!(setpoint_delays(&mut latent(100.0, 60.0, false), 200), d);
    cmd(&mut f, CMD_RESET, [11.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
    assert_eq!(setpoint_delays(&mut f, 200), d);
    cmd(&mut f, CMD_RESET, [12.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
    assert_ne!(setpoint_delays(&mut f, 200), d, "another seed, other draws");
    // A release is never ahead of a setpoint that arrived before it.
    let now = f.substeps();
    bank(&mut f, 10.0, &mut Vec::new());
    let sp_due = f.latency.setpoints.back().expect("waiting").0;
    cmd(&mut f, MavCmd::MAV_CMD_DO_GRIPPER, p2(1.0, 0.0));
    let rel = f.latency.release_at.expect("scheduled");
    assert!(rel >= sp_due && rel <= now + 8, "{now} {sp_due} {rel}");

    // J = 0: every delay is L and nothing is drawn.
    let mut g = latent(100.0, 0.0, false);
    assert_eq!(setpoint_delays(&mut g, 200), vec![5; 200]);
    let (_, o) = cmd(&mut g, MavCmd::MAV_CMD_DO_GRIPPER, p2(1.0, 0.0));
    assert_eq!(texts(&o), vec!["Gripper load releasing"]);
    timesync(&mut g, 0, 1, &mut Vec::new());
    g.advance(50, &mut Vec::new());
    g.burst(&mut Vec::new());
    for rng in &g.latency.rngs {
        assert_eq!(rng.get_word_pos(), 0, "no draw without jitter");
    }
}

#[test]
fn jitter_alone_delays_the_release_and_its_announcement() {
    // L = 0, J = 60 ms: the release waits 0..=3 substeps and is announced when it acts.
    let mut f = latent(0.0, 60.0, false);
    let now = f.substeps();
    let (_, o) = cmd(&mut f, MavCmd::MAV_CMD_DO_GRIPPER, p2(1.0, 0.0));
    assert_eq!(texts(&o), vec!["Gripper load releasing"]);
    let due = f.latency.release_at.expect("scheduled");
    assert!((now..=now + 3).contains(&due));
    let mut out = Vec::new();
    f.advance(4, &mut out);
    assert!(!f.payload_loaded());
    assert!(texts(&out).contains(&"Gripper load released".to_string()));
}

#[test]
fn jitter_delays_timesync_both_ways_and_keeps_the_answers_in_order() {
    let mut f = latent(100.0, 60.0, false);
    let mut arrivals = Vec::new();
    let mut answers = Vec::new(); // (answer, substep it went out)
    for k in 0..120 {
        let mut out = Vec::new();
        if k < 50 {
            arrivals.push(f.substeps() as i64);
            timesync(&mut f, 0, k, &mut out);
        }
        f.advance(1, &mut out);
        for (t, _) in timesyncs(&out) {
            answers.push((t, f.substeps() as i64));
        }
    }
    assert_eq!(answers.len(), 50);
    let ns = |substeps: i64| substeps * 20_000_000;
    let mut ups = std::collections::BTreeSet::new();
    for (i, (t, sent)) in answers.iter().enumerate() {
        assert_eq!(t.ts1, i as i64, "answers in request order");
        // Up and down each L + U[0, J]: 100..=160 ms.
        let up = t.tc1 - ns(arrivals[i]);
        let down = ns(*sent) - t.tc1;
        assert!((100_000_000..=160_000_000).contains(&up), "{i}: up {up}");
        assert!(
            (100_000_000..=160_000_000).contains(&down),
            "{i}: down {down}"
        );
        ups.insert(up);
    }
    assert!(ups.len() > 1, "the uplink delay varies: {ups:?}");
}

#[test]
fn jitter_ages_each_burst_by_l_to_l_plus_j_and_never_goes_back() {
    let mut f = latent(100.0, 60.0, true);
    cmd(&mut f, MavCmd::MAV_CMD_DO_SET_MODE, p2(1.0, 15.0));
    bank(&mut f, 20.0, &mut Vec::new()); // turning: every substep's position differs
    let mut track = Vec::new(); // (substep, n, e)
    let mut last = 0;
    let mut ages = std::collections::BTreeSet::new();
    for k in 0..200 {
        f.advance(1, &mut Vec::new());
        track.push((f.substeps(), f.state().n, f.state().e));
        let mut out = Vec::new();
        f.burst(&mut out);
        if k < 8 {
            continue; // the first L + J after the setpoint: history still short of them
        }
        let p = out
            .iter()
            .find_map(|o| match &o.msg {
                MavMessage::GLOBAL_POSITION_INT(p) => Some(p.clone()),
                _ => None,
            })
            .expect("in the burst");
        let seen = f.origin().to_ned(geo::Geodetic {
            lat_deg: geo::units::e7_to_deg(p.lat),
            lon_deg: geo::units::e7_to_deg(p.lon),
            alt_m: f.origin().geo.alt_m,
        });
        let at = track
            .iter()
            .find(|&&(_, n, e)| (n - seen.n).abs() < 0.03 && (e - seen.e).abs() < 0.03)
            .map(|t| t.0)
            .expect("describes a past state");
        let age = f.substeps() - at;
        assert!((5..=8).contains(&age), "burst {k}: age {age} substeps");
        assert!(at >= last, "burst {k} went back from {last} to {at}");
        last = at;
        ages.insert(age);
    }
    assert!(ages.len() >= 3, "ages {ages:?}");
}

#[test]
fn sim_lat_jitter_is_a_parameter_refusing_negative_nan_and_too_large() {
    let mut f = fc(false);
    let value = |out: &[Outgoing]| match &out[0].msg {
        MavMessage::PARAM_VALUE(p) => {
            (p.param_id.to_str().unwrap_or("").to_string(), p.param_value)
        }
        m => panic!("{m:?}"),
    };
    assert_eq!(f.latency_jitter_ms(), 0.0);
    let out = set_param(&mut f, "SIM_LAT_JITTER", 60.0);
    assert_eq!(value(&out), ("SIM_LAT_JITTER".to_string(), 60.0));
    assert_eq!(out[0].to, Dest::All);
    assert_eq!(f.latency_jitter_ms(), 60.0);
    assert_eq!(f.sim_params().latency_jitter_ms, 60.0);
    // Refused, with the value held echoed to the sender: negative, NaN, above SIM_LATENCY_MS's
    // bound of 5000 ms.
    for bad in [-5.0, f32::NAN, f32::NEG_INFINITY, 5000.5] {
        let out = set_param(&mut f, "SIM_LAT_JITTER", bad);
        assert_eq!(value(&out).1, 60.0, "{bad}");
        assert_eq!(out[0].to, Dest::Reply);
        assert_eq!(f.latency_jitter_ms(), 60.0);
    }
    assert_eq!(
        value(&set_param(&mut f, "SIM_LAT_JITTER", 5000.0)).1,
        5000.0
    );
    // A latency change keeps the jitter; a reset keeps both (they are the next episode's too).
    set_param(&mut f, "SIM_LATENCY_MS", 40.0);
    assert_eq!((f.latency_ms(), f.latency_jitter_ms()), (40, 5000.0));
    cmd(&mut f, CMD_RESET, [12.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
    assert_eq!((f.latency_ms(), f.latency_jitter_ms()), (40, 5000.0));
    // Listed by PARAM_REQUEST_LIST.
    let mut out = Vec::new();
    f.handle(
        GCS,
        &MavMessage::PARAM_REQUEST_LIST(
            mavlink::dialects::ardupilotmega::PARAM_REQUEST_LIST_DATA {
                target_system: 1,
                target_component: 1,
            },
        ),
        &mut out,
    );
    assert!(out.iter().any(|o| matches!(&o.msg,
        MavMessage::PARAM_VALUE(p) if p.param_id.to_str().unwrap_or("") == "SIM_LAT_JITTER"
            && p.param_value == 5000.0)));
}

// ----- the sensor model and the wind shift -----

/// A small-preset vehicle of seed 11 in a 5 m/s wind from 270 with `sim` changed by `edit`.
fn sensing(lockstep: bool, edit: impl FnOnce(&mut SimParams)) -> FlightController {
    let mut cfg = FcConfig::new(Preset::Small);
    cfg.lockstep = lockstep;
    cfg.sim.wind_ne_m_s = [0.0, 5.0];
    // The numbers these tests were computed with (the sensor model before its ArduPlane
    // calibration): an estimate from (0, 0) with tau 60 s and no heading bias, the airspeed
    // 0.97 x the truth.
    cfg.sim.wind_est_start_ne_m_s = [0.0, 0.0];
    cfg.sim.wind_est_tau_s = 60.0;
    cfg.sim.wind_est_heading_bias = 0.0;
    cfg.sim.airspeed_scale = 0.97;
    edit(&mut cfg.sim);
    let s = cfg.generate(11, StartKind::Guidance);
    FlightController::new(cfg, s)
}

/// The air velocity (N, E) WIND reports now.
fn reported_wind(f: &FlightController) -> [f64; 2] {
    match f.message(168) {
        Some(MavMessage::WIND(w)) => params::wind_ne_from(w.speed as f64, w.direction as f64),
        m => panic!("{m:?}"),
    }
}

/// VFR_HUD's airspeed now.
fn reported_airspeed(f: &FlightController) -> f64 {
    match f.message(74) {
        Some(MavMessage::VFR_HUD(h)) => h.airspeed as f64,
        m => panic!("{m:?}"),
    }
}

fn close(a: [f64; 2], b: [f64; 2], tol: f64) -> bool {
    (a[0] - b[0]).hypot(a[1] - b[1]) <= tol
}

#[test]
fn realistic_wind_starts_at_the_configured_start_and_approaches_the_truth() {
    let quiet = |straight: bool| {
        let mut f = sensing(true, |s| {
            s.sensors = SensorModel::Realistic;
            s.wind_est_start_ne_m_s = [1.3, 0.0];
            s.wind_est_noise_m_s = 0.0;
        });
        if straight {
            // FBWA without RC input: wings level, N_z stays 0.
            cmd(&mut f, MavCmd::MAV_CMD_DO_SET_MODE, p2(1.0, 5.0));
        }
        f
    };
    let mut f = quiet(true);
    assert_eq!(f.sensor_model(), SensorModel::Realistic);
    assert_eq!(f.wind_ne(), [0.0, 5.0], "the truth");
    assert!(
        close(reported_wind(&f), [1.3, 0.0], 1e-5),
        "{:?}",
        reported_wind(&f)
    );
    // One tau (60 s) of straight flight: the error is e^-1 of the start's:
    // (1.3 e^-1, 5 (1 - e^-1)) = (0.478243, 3.160603).
    f.advance(3000, &mut Vec::new());
    let w = f.wind_estimate_ne();
    assert!(
        close(w, [0.478_243_273_522_875, 3.160_602_794_142_788], 1e-9),
        "{w:?}"
    );
    assert!(close(reported_wind(&f), w, 1e-5));
    assert_eq!(f.wind_ne(), [0.0, 5.0]);
    // Loitering (turning) it gets there sooner.
    let mut turning = quiet(false);
    turning.advance(3000, &mut Vec::new());
    let err = |w: [f64; 2]| w[0].hypot(w[1] - 5.0);
    assert!(
        err(turning.wind_estimate_ne()) < 0.8 * err(w),
        "{:?} vs {w:?}",
        turning.wind_estimate_ne()
    );
    // With the default noise (0.2 m/s per axis, 10 s) the report wanders about a converged
    // estimate.
    let mut noisy = sensing(true, |s| {
        s.sensors = SensorModel::Realistic;
        s.wind_est_start_ne_m_s = [1.3, 0.0];
    });
    noisy.advance(30_000, &mut Vec::new());
    let r = reported_wind(&noisy);
    assert!(close(noisy.wind_estimate_ne(), [0.0, 5.0], 0.01));
    assert!(
        close(r, [0.0, 5.0], 1.0) && !close(r, [0.0, 5.0], 1e-4),
        "{r:?}"
    );
}

#[test]
fn realistic_airspeed_reads_about_0_97_of_the_truth_and_the_gps_is_exact_by_default() {
    let mut f = sensing(true, |s| s.sensors = SensorModel::Realistic);
    let mut truth = sensing(true, |_| {});
    let v = f.state().airspeed;
    let mut sum = 0.0;
    for _ in 0..600 {
        f.advance(50, &mut Vec::new());
        truth.advance(50, &mut Vec::new());
        let a = reported_airspeed(&f);
        assert!((a - 0.97 * v).abs() < 1.5, "{a} vs {v}");
        sum += a;
        // No GPS noise by default (as ArduPlane SITL): position, velocity, attitude and
        // heading as the truth's.
        for id in [24, 33, 30] {
            assert_eq!(f.message(id), truth.message(id), "{id}");
        }
        assert_eq!(reported_airspeed(&truth), v as f32 as f64);
    }
    let mean = sum / 600.0;
    assert!((mean / v - 0.97).abs() < 0.005, "{mean} vs {v}");

    // GPS noise moves the reported position and velocity, never the heading or the truth.
    let mut g = sensing(true, |s| {
        s.sensors = SensorModel::Realistic;
        s.gps_noise_m = 3.0;
        s.gps_vel_noise_m_s = 0.5;
    });
    let mut t = sensing(true, |_| {});
    let (mut moved, mut n) = (0.0, 0);
    for _ in 0..200 {
        g.advance(50, &mut Vec::new());
        t.advance(50, &mut Vec::new());
        assert_eq!(g.state(), t.state(), "physics flies the truth");
        let (Some(MavMessage::GLOBAL_POSITION_INT(a)), Some(MavMessage::GLOBAL_POSITION_INT(b))) =
            (g.message(33), t.message(33))
        else {
            panic!("GLOBAL_POSITION_INT");
        };
        assert_eq!(
            (a.hdg, a.alt, a.relative_alt),
            (b.hdg, b.alt, b.relative_alt)
        );
        let (pa, pb) = (
            f.origin().to_ned(geo::Geodetic {
                lat_deg: geo::units::e7_to_deg(a.lat),
                lon_deg: geo::units::e7_to_deg(a.lon),
                alt_m: 0.0,
            }),
            f.origin().to_ned(geo::Geodetic {
                lat_deg: geo::units::e7_to_deg(b.lat),
                lon_deg: geo::units::e7_to_deg(b.lon),
                alt_m: 0.0,
            }),
        );
        let d = (pa.n - pb.n).hypot(pa.e - pb.e);
        assert!(d < 20.0, "{d}");
        moved += d;
        n += 1;
        assert!(((a.vx - b.vx) as f64).abs() < 300.0, "cm/s");
    }
    // The mean of |error| of a 2-D normal of 3 m per axis is 3 sqrt(pi / 2) = 3.76 m.
    let mean = moved / n as f64;
    assert!(mean > 1.0 && mean < 8.0, "{mean}");
}

#[test]
fn truth_telemetry_is_the_truth_whatever_the_sensor_numbers_and_draws_nothing() {
    let fly = |edit: fn(&mut SimParams)| {
        let mut f = sensing(true, |s| {
            s.gust_std_m_s = 2.0;
            s.latency_ms = 100.0;
            s.latency_jitter_ms = 40.0;
            edit(s);
        });
        let mut out = Vec::new();
        cmd(&mut f, MavCmd::MAV_CMD_DO_SET_MODE, p2(1.0, 15.0));
        for k in 0..120 {
            bank(&mut f, ((k * 11) % 50) as f64 - 25.0, &mut out);
        }
        (f, out)
    };
    let (plain, a) = fly(|_| {});
    let (odd, b) = fly(|s| {
        s.sensors = SensorModel::Truth;
        s.wind_est_start_ne_m_s = [9.0, -9.0];
        s.wind_est_tau_s = 1.0;
        s.wind_est_noise_m_s = 5.0;
        s.airspeed_scale = 0.5;
        s.airspeed_noise_m_s = 5.0;
        s.gps_noise_m = 10.0;
        s.gps_vel_noise_m_s = 2.0;
    });
    assert_eq!(a, b, "the sensor numbers do nothing with SIM_SENSORS 0");
    let mut fresh = ChaCha8Rng::seed_from_u64(11);
    fresh.set_stream(scenario::SENSOR_STREAM);
    assert_eq!(odd.sensor_rng, fresh, "nothing drawn");
    // What the bursts said: the true airspeed, the true wind of the instant described.
    let seen = plain.seen();
    assert_eq!(
        reported_airspeed(&plain),
        plain.state().airspeed as f32 as f64
    );
    let (spd, dir) = params::wind_speed_dir(seen.wind);
    match plain.message(168) {
        Some(MavMessage::WIND(w)) => assert_eq!((w.speed, w.direction), (spd as f32, dir as f32)),
        m => panic!("{m:?}"),
    }
    assert_eq!(
        plain.sensor_reading(),
        Reading::truth(plain.wind_ne(), plain.state().airspeed)
    );
    assert_eq!(plain.wind_estimate_ne(), plain.wind_ne());
}

#[test]
fn a_delayed_emission_reports_the_readings_of_the_instant_it_describes() {
    let edit = |s: &mut SimParams| {
        s.sensors = SensorModel::Realistic;
        s.gps_noise_m = 2.0;
        s.gust_std_m_s = 1.0;
    };
    // 200 ms = 10 substeps; in LOITER nothing waits for the link, so both fly alike.
    let mut late = sensing(true, |s| {
        edit(s);
        s.latency_ms = 200.0;
    });
    let mut now = sensing(true, edit);
    let mut past = Vec::new();
    for k in 0..400 {
        past.push((now.message(168), now.message(33), now.message(74)));
        if k >= 10 {
            let (w, p, h) = &past[k - 10];
            assert_eq!(&late.message(168), w, "WIND at {k}");
            let (
                Some(MavMessage::GLOBAL_POSITION_INT(a)),
                Some(MavMessage::GLOBAL_POSITION_INT(b)),
            ) = (late.message(33), p.clone())
            else {
                panic!("GLOBAL_POSITION_INT");
            };
            assert_eq!(
                (a.lat, a.lon, a.vx, a.vy),
                (b.lat, b.lon, b.vx, b.vy),
                "at {k}"
            );
            assert_eq!(&late.message(74), h, "VFR_HUD at {k}");
        }
        late.advance(1, &mut Vec::new());
        now.advance(1, &mut Vec::new());
    }
}

#[test]
fn a_wind_shift_moves_the_mean_linearly_and_the_estimate_follows() {
    let mut f = sensing(true, |s| {
        s.wind_shift_ne_m_s = Some([4.0, -3.0]);
        s.wind_shift_at_s = 2.0;
        s.wind_shift_over_s = 4.0;
    });
    assert_eq!(f.mean_wind_ne(), [0.0, 5.0]);
    f.advance(100, &mut Vec::new()); // 2 s: the shift begins
    assert_eq!(f.mean_wind_ne(), [0.0, 5.0]);
    f.advance(50, &mut Vec::new()); // 3 s: a quarter of the way, (1, 3)
    assert!(
        close(f.mean_wind_ne(), [1.0, 3.0], 1e-12),
        "{:?}",
        f.mean_wind_ne()
    );
    f.advance(50, &mut Vec::new()); // 4 s: half way, (2, 1)
    assert!(close(f.mean_wind_ne(), [2.0, 1.0], 1e-12));
    assert!(
        close(reported_wind(&f), [2.0, 1.0], 1e-5),
        "WIND: the truth"
    );
    assert_eq!(f.wind_ne(), f.mean_wind_ne(), "no gust");
    f.advance(100, &mut Vec::new()); // 6 s: there
    assert_eq!(f.mean_wind_ne(), [4.0, -3.0]);
    f.advance(500, &mut Vec::new());
    assert_eq!(f.mean_wind_ne(), [4.0, -3.0]);
    // The SIM_WIND_* parameters keep the wind the episode started in.
    assert_eq!(f.params().value("SIM_WIND_E"), 5.0);
    // A reset starts the shift again from episode time 0.
    cmd(&mut f, CMD_RESET, [11.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
    assert_eq!(f.mean_wind_ne(), [0.0, 5.0]);
    f.advance(200, &mut Vec::new());
    assert!(close(f.mean_wind_ne(), [2.0, 1.0], 1e-12));

    // The realistic estimate follows the weather: 5 tau after the shift it is there.
    let mut r = sensing(true, |s| {
        s.sensors = SensorModel::Realistic;
        s.wind_est_tau_s = 20.0;
        s.wind_est_start_ne_m_s = [0.0, 5.0];
        s.wind_shift_ne_m_s = Some([4.0, -3.0]);
        s.wind_shift_at_s = 100.0;
        s.wind_shift_over_s = 0.0;
    });
    r.advance(4999, &mut Vec::new()); // 99.98 s: still the old wind
    assert!(close(r.wind_estimate_ne(), [0.0, 5.0], 1e-9));
    assert_eq!(r.mean_wind_ne(), [0.0, 5.0]);
    r.advance(1, &mut Vec::new()); // 100 s: the step
    assert_eq!(r.mean_wind_ne(), [4.0, -3.0]);
    r.advance(5000, &mut Vec::new());
    assert!(
        close(r.wind_estimate_ne(), [4.0, -3.0], 0.1),
        "{:?}",
        r.wind_estimate_ne()
    );
}

#[test]
fn a_payload_falls_in_the_shifted_mean_of_each_instant() {
    for (gust, fall) in [
        (0.0, GustFall::Evolving),
        (1.0, GustFall::Evolving),
        (1.0, GustFall::Held),
    ] {
        let make = |shift: bool| {
            sensing(true, |s| {
                s.gust_std_m_s = gust;
                s.gust_fall = fall;
                if shift {
                    s.wind_shift_ne_m_s = Some([8.0, -5.0]);
                    s.wind_shift_at_s = 2.0;
                    s.wind_shift_over_s = 2.0;
                }
            })
        };
        let (mut f, mut calm) = (make(true), make(false));
        let mut out = Vec::new();
        f.advance(50, &mut out); // release at 1 s, before the shift
        calm.advance(50, &mut out);
        let (s, v) = (*f.state(), f.ground_velocity());
        let release = FallState {
            pos: [s.n, s.e, -s.h],
            vel: [v[0], v[1], 0.0],
        };
        let gust_at_release = [
            f.wind_ne()[0] - f.mean_wind_ne()[0],
            f.wind_ne()[1] - f.mean_wind_ne()[1],
        ];
        for v in [&mut f, &mut calm] {
            assert_eq!(
                cmd(v, MavCmd::MAV_CMD_DO_GRIPPER, p2(1.0, 0.0)).0,
                MavResult::MAV_RESULT_ACCEPTED
            );
        }
        // The air the aircraft meets, substep by substep, until the payload is down.
        let (mut wind, mut mean) = (vec![f.wind_ne()], vec![f.mean_wind_ne()]);
        while f.impact().is_none() {
            f.advance(1, &mut out);
            calm.advance(1, &mut out);
            wind.push(f.wind_ne());
            mean.push(f.mean_wind_ne());
            assert!(wind.len() < 100_000);
        }
        while calm.impact().is_none() {
            calm.advance(1, &mut out);
        }
        let (payload, alt) = (f.config().preset.payload, f.config().home.alt_m);
        let dt = timing::PHYSICS_DT;
        let k = |t: f64| ((t + 1e-9) / dt).floor() as usize;
        let expect = payload::fall_in(
            release,
            |t| match fall {
                GustFall::Evolving => wind[k(t)],
                GustFall::Held => [
                    mean[k(t)][0] + gust_at_release[0],
                    mean[k(t)][1] + gust_at_release[1],
                ],
            },
            &payload,
            alt,
            None,
        );
        let got = *f.impact().expect("landed");
        assert!(
            (got.n - expect.n).abs() < 1e-9 && (got.e - expect.e).abs() < 1e-9,
            "{gust} {fall:?}: {got:?} vs {expect:?}"
        );
        // The fall spans the shift: the payload lands well away from the unshifted one.
        assert!(got.fall_time_s > 3.0, "{}", got.fall_time_s);
        let c = *calm.impact().expect("calm landed");
        assert!((got.n - c.n).hypot(got.e - c.e) > 5.0, "{got:?} vs {c:?}");
    }
}

#[test]
fn sensor_and_wind_shift_parameters_act_as_documented() {
    let mut f = fc(false);
    let value = |out: &[Outgoing]| match &out[0].msg {
        MavMessage::PARAM_VALUE(p) => p.param_value,
        m => panic!("{m:?}"),
    };
    set_param(&mut f, "SIM_WIND_E", 5.0);
    // The estimator's start acts when it (re)starts: here at the switch to realistic.
    set_param(&mut f, "SIM_WEST_N0", 2.0);
    set_param(&mut f, "SIM_WEST_E0", -1.0);
    set_param(&mut f, "SIM_WEST_NOISE", 0.0);
    set_param(&mut f, "SIM_WEST_HBIAS", 0.0);
    assert_eq!(f.sensor_model(), SensorModel::Truth);
    assert!(close(reported_wind(&f), [0.0, 5.0], 1e-5));
    assert_eq!(
        value(&set_param(&mut f, "SIM_SENSORS", 2.0)),
        0.0,
        "refused"
    );
    assert_eq!(value(&set_param(&mut f, "SIM_SENSORS", 1.0)), 1.0);
    assert_eq!(f.sensor_model(), SensorModel::Realistic);
    assert_eq!(f.sim_params().sensors, SensorModel::Realistic);
    assert!(
        close(reported_wind(&f), [2.0, -1.0], 1e-5),
        "{:?}",
        reported_wind(&f)
    );
    // Time constant and scale act at once on the running estimator.
    assert_eq!(
        value(&set_param(&mut f, "SIM_WEST_TAU", 0.0)),
        10.0,
        "refused"
    );
    set_param(&mut f, "SIM_WEST_TAU", 30.0);
    set_param(&mut f, "SIM_ARSPD_NOISE", 0.0);
    set_param(&mut f, "SIM_ARSPD_SCALE", 0.9);
    assert_eq!(f.sensors.config().wind_est_tau_s, 30.0);
    assert_eq!(f.sim_params().wind_est_tau_s, 30.0);
    let v = f.state().airspeed;
    assert!((reported_airspeed(&f) - 0.9 * v).abs() < 1e-4);
    // A reset keeps the model and starts the estimate again at SIM_WEST_N0/E0.
    f.advance(500, &mut Vec::new());
    assert!(!close(reported_wind(&f), [2.0, -1.0], 0.1));
    cmd(&mut f, CMD_RESET, [12.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
    assert_eq!(f.sensor_model(), SensorModel::Realistic);
    assert!(close(reported_wind(&f), [2.0, -1.0], 1e-5));
    set_param(&mut f, "SIM_SENSORS", 0.0);
    assert!(
        close(reported_wind(&f), [0.0, 5.0], 1e-5),
        "the truth again"
    );

    // The wind shift: a step at episode time 0 (AT 0, T 0) is in force as soon as enabled.
    set_param(&mut f, "SIM_WSHIFT_N", 4.0);
    set_param(&mut f, "SIM_WSHIFT_E", -3.0);
    set_param(&mut f, "SIM_WSHIFT_AT", 0.0);
    set_param(&mut f, "SIM_WSHIFT_T", 0.0);
    assert_eq!(f.mean_wind_ne(), [0.0, 5.0], "not enabled");
    assert_eq!(
        value(&set_param(&mut f, "SIM_WSHIFT_EN", 2.0)),
        0.0,
        "refused"
    );
    set_param(&mut f, "SIM_WSHIFT_EN", 1.0);
    assert_eq!(f.mean_wind_ne(), [4.0, -3.0]);
    assert_eq!(f.sim_params().wind_shift_ne_m_s, Some([4.0, -3.0]));
    assert_eq!(
        (
            f.sim_params().wind_shift_at_s,
            f.sim_params().wind_shift_over_s
        ),
        (0.0, 0.0)
    );
    f.advance(10, &mut Vec::new());
    assert_eq!(f.wind_ne(), [4.0, -3.0]);
    // SIM_WIND_* moves the shift's start; disabling returns to it at once.
    set_param(&mut f, "SIM_WIND_N", 1.0);
    assert_eq!(f.mean_wind_ne(), [4.0, -3.0]);
    set_param(&mut f, "SIM_WSHIFT_EN", 0.0);
    assert_eq!(f.mean_wind_ne(), [1.0, 5.0]);
    assert_eq!(f.sim_params().wind_shift_ne_m_s, None);
    // Every one of them is listed.
    let mut out = Vec::new();
    f.handle(
        GCS,
        &MavMessage::PARAM_REQUEST_LIST(
            mavlink::dialects::ardupilotmega::PARAM_REQUEST_LIST_DATA {
                target_system: 1,
                target_component: 1,
            },
        ),
        &mut out,
    );
    let names: Vec<String> = out
        .iter()
        .filter_map(|o| match &o.msg {
            MavMessage::PARAM_VALUE(p) => Some(p.param_id.to_str().unwrap_or("").to_string()),
            _ => None,
        })
        .collect();
    for n in [
        "SIM_SENSORS",
        "SIM_WEST_N0",
        "SIM_WEST_E0",
        "SIM_WEST_TAU",
        "SIM_WEST_NOISE",
        "SIM_ARSPD_SCALE",
        "SIM_ARSPD_NOISE",
        "SIM_GPS_NOISE",
        "SIM_GPS_VNOISE",
        "SIM_WSHIFT_EN",
        "SIM_WSHIFT_N",
        "SIM_WSHIFT_E",
        "SIM_WSHIFT_AT",
        "SIM_WSHIFT_T",
    ] {
        assert!(names.iter().any(|x| x == n), "{n} not listed");
    }
}

#[test]
fn the_sim_table_reads_the_sensor_and_shift_fields_and_defaults_them() {
    #[derive(serde::Deserialize)]
    struct T {
        sim: SimParams,
    }
    let t: T = toml::from_str(
        "[sim]\nsensors = \"realistic\"\nwind_est_start_ne_m_s = [1.3, 0.0]\n\
         wind_shift_ne_m_s = [2.0, -2.0]\nwind_shift_at_s = 10.0\n",
    )
    .expect("parse");
    assert_eq!(t.sim.sensors, SensorModel::Realistic);
    assert_eq!(t.sim.wind_est_start_ne_m_s, [1.3, 0.0]);
    assert_eq!(t.sim.wind_est_tau_s, 10.0);
    assert_eq!(
        t.sim.wind_shift(),
        Some(scenario::WindShift {
            to_ne_m_s: [2.0, -2.0],
            at_s: 10.0,
            over_s: 30.0
        })
    );
    let d: T = toml::from_str("[sim]\n").expect("parse");
    assert_eq!(d.sim, SimParams::default());
    assert_eq!(d.sim.sensors, SensorModel::Truth);
    assert_eq!(d.sim.airspeed_scale, 0.936);
    assert_eq!(d.sim.wind_est_heading_bias, 0.033);
    assert!(toml::from_str::<T>("[sim]\nsensors = \"exact\"\n").is_err());
    assert!(toml::from_str::<T>("[sim]\nsensor = \"truth\"\n").is_err());
    // A resolved config round-trips.
    let text = toml::to_string(&t.sim).expect("serialise");
    assert_eq!(toml::from_str::<SimParams>(&text).expect("back"), t.sim);
}
