//! Companion vs the built-in SITL over loopback: full missions, failsafes, CLI errors.

use skydrop::companion::{fly, FlyConfig, ReleaseMethod, SetpointForm};
use skydrop::link::{Conn, Session};
use skydrop::mdp::{Derived, Kinematics, MissionGeom, Task};
use skydrop::output::{Outcome, PolicyKind};
use skydrop::policy::{ExpertPolicy, PolicyOutput, TaskPolicy};
use skydrop_sitl::preset::{Preset, PresetConfig};
use skydrop_sitl::scenario::SimParams;
use std::time::Duration;

fn cfg(preset: PresetConfig, seed: u64) -> FlyConfig {
    FlyConfig {
        preset,
        policy: PolicyKind::Expert,
        model_desc: None,
        target_seq: None,
        upload: None,
        no_mode_change: false,
        setpoint: SetpointForm::Bank,
        release: ReleaseMethod::Gripper,
        release_lead_ms: 0,
        threat_margin_m: 0.0,
        area_margin_m: 0.0,
        link_timeout: Duration::from_secs(5),
        seed: Some(seed),
        status: false,
    }
}

async fn demo_flight(preset: Preset, seed: u32) -> skydrop::companion::FlightReport {
    let sitl = skydrop::demo::start_sitl(preset, SimParams::default(), seed).await.expect("sitl");
    let conn = Conn::parse(&sitl.conn).expect("conn");
    let s = Session::open(&conn, 255, 191, None, None).await.expect("open");
    let pc = preset.config();
    let mut g = ExpertPolicy { task: Task::Guidance, nz_max: pc.nz_max };
    let mut a = ExpertPolicy { task: Task::Aiming, nz_max: pc.nz_max };
    let r = fly(s, &cfg(pc, seed as u64), Some(true), &mut g, &mut a).await.expect("flown");
    sitl.stop().await;
    r
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn expert_missions_succeed_on_both_presets_judged_by_the_sitl_impact() {
    for preset in [Preset::Small, Preset::Paper] {
        for seed in [1u32, 2, 3] {
            let r = demo_flight(preset, seed).await;
            let res = &r.result;
            assert!(res.reported_impact_error_m.is_some(), "{preset:?} seed {seed}: no impact report: {res:?}");
            assert!(res.success, "{preset:?} seed {seed}: {res:?}");
            assert!(res.reported_impact_error_m.unwrap_or(1e9) <= preset.config().r_fine_m);
        }
    }
}

/// A policy whose output is NaN: the companion must send wings level and keep flying.
struct NanPolicy;
impl TaskPolicy for NanPolicy {
    fn command(&mut self, _: &Kinematics, _: &MissionGeom, _: &Derived) -> PolicyOutput {
        skydrop::policy::sanitize(f64::NAN, 1.0)
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_nan_policy_flies_wings_level_until_the_step_limit() {
    let sitl = skydrop::demo::start_sitl(Preset::Small, SimParams::default(), 5).await.expect("sitl");
    let s = Session::open(&Conn::parse(&sitl.conn).unwrap(), 255, 191, None, None).await.expect("open");
    let mut pc = Preset::Small.config();
    pc.max_steps = 40;
    let mut g = NanPolicy;
    let mut a = NanPolicy;
    let r = fly(s, &cfg(pc, 5), Some(true), &mut g, &mut a).await.expect("flown");
    sitl.stop().await;
    assert!(!r.result.success);
    assert_eq!(r.result.outcome, Outcome::Timeout, "{:?}", r.result);
    // 40 decisions were sent, all wings level (the track is straight).
    let t = &r.track;
    let (a0, b0) = (t[0], t[t.len() - 1]);
    let mid = t[t.len() / 2];
    let cross = ((b0.n - a0.n) * (mid.e - a0.e) - (b0.e - a0.e) * (mid.n - a0.n)).abs() / (b0.n - a0.n).hypot(b0.e - a0.e);
    assert!(cross < 1.0, "track not straight: {cross} m off");
}
