//! Transport-free tests of the flight controller: messages in, messages out.

#![allow(deprecated)]

use super::*;
use mavlink::dialects::ardupilotmega::{
    AttitudeTargetTypemask, MavResult, COMMAND_LONG_DATA, PARAM_SET_DATA, SET_ATTITUDE_TARGET_DATA,
    SET_MODE_DATA,
};

const GCS: MavHeader = MavHeader {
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

fn cmd(f: &mut FlightController, c: MavCmd, p: [f32; 7]) -> (MavResult, Vec<Outgoing>) {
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
