//! Env steps per second on one core (issue 4, section 7):
//! - `pure`: the decision step without any messaging: 25 physics substeps of
//!   `skydrop_sitl::dynamics::Integrator`, `mdp::derive` (sensor, impact prediction with the
//!   cached a_payload) and `mdp::reward` (bar: >= 1,000,000 steps/s);
//! - `offline`: `OfflineEnv::step` as training uses it (flight controller, MAVLink messages
//!   in memory, companion telemetry, observation, reward; bar: >= 100,000 steps/s);
//! - `link`: `LinkEnv::step` against an in-process lockstep SITL over loopback UDP.
//!
//! `cargo bench --bench env_steps` (release profile). Each figure is the median of 5 runs.

use skydrop::env::{EnvConfig, LinkEnv, OfflineEnv};
use skydrop::mdp::{self, Kinematics, MissionGeom, RewardParams, Task};
use skydrop_sitl::dynamics::{AircraftState, Integrator};
use skydrop_sitl::fc::FcConfig;
use skydrop_sitl::preset::{timing, Preset};
use skydrop_sitl::scenario::{SimParams, StartKind};
use std::hint::black_box;
use std::time::Instant;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

/// Steps/s of the pure path over `n` decisions.
fn pure(preset: Preset, n: u64) -> f64 {
    let cfg = preset.config();
    let fc = FcConfig::new(preset);
    let sc = fc.generate(12345, StartKind::Guidance);
    let geom = MissionGeom::from_scenario(&cfg, &sc);
    let it = Integrator::new(mdp::model_airframe(&cfg), timing::PHYSICS_DT);
    let reward = RewardParams::default();
    let fresh = || AircraftState {
        n: sc.start.n,
        e: sc.start.e,
        h: sc.alt_m,
        psi: sc.start.psi,
        nz: 0.0,
        airspeed: sc.airspeed_m_s,
    };
    let kin = |s: &AircraftState| Kinematics::of_state(s, geom.wind_ne, 0);
    let mut s = fresh();
    let mut d = mdp::derive(&kin(&s), &geom);
    let mut acc = 0.0;
    let t = Instant::now();
    for i in 0..n {
        let nz = cfg.nz_max * (0.5 * ((i % 97) as f64 * 0.07).sin());
        for _ in 0..25 {
            it.step(&mut s, nz, geom.wind_ne);
        }
        let k = kin(&s);
        let d2 = mdp::derive(&k, &geom);
        let end = mdp::terminal(Task::Guidance, &k, &geom, &d2);
        acc += mdp::reward(&reward, Task::Guidance, &geom, &d, &d2, end);
        d = d2;
        if end.is_some() || i % 1000 == 999 {
            s = fresh();
            d = mdp::derive(&kin(&s), &geom);
        }
    }
    black_box(acc);
    n as f64 / t.elapsed().as_secs_f64()
}

/// Steps/s of an env over `n` steps (resets excluded from the timing).
fn env_rate(mut step: impl FnMut(u32, f32) -> bool, mut reset: impl FnMut(u32), n: u64) -> f64 {
    let mut seed = 1u32;
    reset(seed);
    let mut busy = 0.0;
    let mut i = 0u64;
    while i < n {
        let t = Instant::now();
        let mut done = false;
        while !done && i < n {
            let a = 0.5 * ((i % 89) as f32 * 0.11).sin();
            done = step(seed, a);
            i += 1;
        }
        busy += t.elapsed().as_secs_f64();
        if done {
            seed += 1;
            reset(seed);
        }
    }
    n as f64 / busy
}

fn main() {
    for preset in [Preset::Small, Preset::Paper] {
        let r: Vec<f64> = (0..5).map(|_| pure(preset, 1_000_000)).collect();
        println!(
            "pure path ({preset}):        {:>12.0} steps/s (bar 1,000,000)",
            median(r)
        );
    }
    for preset in [Preset::Small, Preset::Paper] {
        for task in [Task::Guidance, Task::Aiming] {
            let cfg = EnvConfig::new(preset, task, RewardParams::default());
            let r: Vec<f64> = (0..5)
                .map(|_| {
                    let env = std::cell::RefCell::new(OfflineEnv::offline(cfg.clone()));
                    env_rate(
                        |_, a| {
                            env.borrow_mut()
                                .step(a)
                                .map(|s| s.terminated || s.truncated)
                                .unwrap_or(true)
                        },
                        |s| {
                            let _ = env.borrow_mut().reset(s);
                        },
                        200_000,
                    )
                })
                .collect();
            println!(
                "offline env ({preset} {}): {:>12.0} steps/s (bar 100,000)",
                task.name(),
                median(r)
            );
        }
    }
    let rt = match tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()
    {
        Ok(rt) => rt,
        Err(e) => {
            eprintln!("no runtime: {e}");
            return;
        }
    };
    let sitl = match rt.block_on(skydrop::demo::start_sitl(
        Preset::Small,
        SimParams::default(),
        0,
    )) {
        Ok(s) => s,
        Err(e) => {
            eprintln!("no SITL: {e}");
            return;
        }
    };
    let cfg = EnvConfig::new(Preset::Small, Task::Guidance, RewardParams::default());
    match LinkEnv::link(&sitl.conn, cfg) {
        Ok(env) => {
            let env = std::cell::RefCell::new(env);
            let r: Vec<f64> = (0..5)
                .map(|_| {
                    env_rate(
                        |_, a| {
                            env.borrow_mut()
                                .step(a)
                                .map(|s| s.terminated || s.truncated)
                                .unwrap_or(true)
                        },
                        |s| {
                            let _ = env.borrow_mut().reset(s);
                        },
                        5_000,
                    )
                })
                .collect();
            println!(
                "link env (small guidance, loopback UDP, lockstep SITL): {:>8.0} steps/s",
                median(r)
            );
        }
        Err(e) => eprintln!("link env: {e}"),
    }
    rt.block_on(sitl.stop());
}
