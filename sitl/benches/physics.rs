//! Physics substeps per second on one core: `Integrator::step` alone, and
//! `FlightController::advance` with streams idle (lockstep) in GUIDED holding a bank, and in
//! LOITER (the circling autopilot runs every substep).
//!
//! `cargo bench -p skydrop-sitl --bench physics` prints the median of 7 runs.

use mavlink::dialects::ardupilotmega::*;
use mavlink::MavHeader;
use skydrop_sitl::dynamics::{AircraftState, Airframe, Integrator};
use skydrop_sitl::fc::{roll_quaternion, FcConfig, FlightController};
use skydrop_sitl::preset::Preset;
use skydrop_sitl::scenario::StartKind;
use std::hint::black_box;
use std::time::Instant;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    v[v.len() / 2]
}

fn report(name: &str, runs: Vec<f64>) {
    let lo = runs.iter().cloned().fold(f64::INFINITY, f64::min);
    let hi = runs.iter().cloned().fold(0.0, f64::max);
    println!(
        "{name:<44} median {:>6.2} M substeps/s  (min {:.2}, max {:.2}, {} runs)",
        median(runs) / 1e6,
        lo / 1e6,
        hi / 1e6,
        7
    );
}

fn fc(mode: u32) -> FlightController {
    let mut cfg = FcConfig::new(Preset::Small);
    cfg.lockstep = true;
    let s = cfg.generate(1, StartKind::Guidance);
    let mut f = FlightController::new(cfg, s);
    let h = MavHeader {
        system_id: 255,
        component_id: 190,
        sequence: 0,
    };
    let mut out = Vec::new();
    let cmd = |f: &mut FlightController, out: &mut Vec<_>| {
        f.handle(
            h,
            &MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
                param1: 1.0,
                param2: mode as f32,
                command: MavCmd::MAV_CMD_DO_SET_MODE,
                ..Default::default()
            }),
            out,
        )
    };
    cmd(&mut f, &mut out);
    f.handle(
        h,
        &MavMessage::PARAM_SET(PARAM_SET_DATA {
            param_value: 0.0,
            param_id: "GUID_TIMEOUT".into(),
            param_type: MavParamType::MAV_PARAM_TYPE_REAL32,
            ..Default::default()
        }),
        &mut out,
    );
    f.handle(
        h,
        &MavMessage::SET_ATTITUDE_TARGET(SET_ATTITUDE_TARGET_DATA {
            q: roll_quaternion(0.3),
            type_mask: AttitudeTargetTypemask::from_bits_retain(254),
            ..Default::default()
        }),
        &mut out,
    );
    f
}

fn main() {
    const N: u64 = 20_000_000;
    let it = Integrator::new(
        Airframe {
            eta_turn: 1.0,
            tau_s: 0.7,
            nz_limit: 1.0,
        },
        0.02,
    );
    let mut runs = Vec::new();
    for _ in 0..7 {
        let mut s = AircraftState {
            airspeed: 22.0,
            ..Default::default()
        };
        let t = Instant::now();
        for i in 0..N {
            it.step(
                black_box(&mut s),
                black_box(if i & 1024 == 0 { 0.5 } else { -0.5 }),
                black_box([1.0, 2.0]),
            );
        }
        black_box(s);
        runs.push(N as f64 / t.elapsed().as_secs_f64());
    }
    report("Integrator::step", runs);

    for (name, mode) in [
        ("FlightController::advance, GUIDED bank held", 15),
        ("FlightController::advance, LOITER autopilot", 12),
    ] {
        let mut runs = Vec::new();
        let mut f = fc(mode);
        let mut out = Vec::with_capacity(64);
        for _ in 0..7 {
            let t = Instant::now();
            let n = 4_000_000u32;
            for _ in 0..(n / 1000) {
                out.clear();
                f.advance(1000, &mut out);
            }
            black_box(&out);
            runs.push(n as f64 / t.elapsed().as_secs_f64());
        }
        report(name, runs);
    }

    // One offline decision: 25 substeps + the burst, as the in-process trainer drives it.
    let mut f = fc(15);
    let mut out = Vec::with_capacity(64);
    let mut runs = Vec::new();
    for _ in 0..7 {
        let t = Instant::now();
        let n = 200_000;
        for _ in 0..n {
            out.clear();
            f.advance(25, &mut out);
            f.burst(&mut out);
        }
        black_box(&out);
        runs.push(n as f64 / t.elapsed().as_secs_f64());
    }
    runs.sort_by(|a, b| a.partial_cmp(b).unwrap());
    println!(
        "{:<44} median {:>6.0} k decisions/s (advance(25) + burst)",
        "offline decision",
        runs[3] / 1e3
    );
}
