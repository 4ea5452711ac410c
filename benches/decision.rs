//! Decision latency of the companion: from a GLOBAL_POSITION_INT frame's bytes received to the
//! SET_ATTITUDE_TARGET frame's bytes sent on a loopback UDP socket, with the Table 2/3
//! guidance actor (11 -> 64 -> 256 x 8 -> 1, tanh), and the actor forward alone (batch 1).
//!
//! Run: `cargo bench --bench decision` (RAYON_NUM_THREADS=1 is set for candle).

use mavlink::dialects::ardupilotmega::*;
use mavlink::MavHeader;
use skydrop::companion::{setpoint, SetpointForm};
use skydrop::mdp::{derive, observation, MissionGeom, ObsSpec, Task};
use skydrop::policy::{ActionCard, ModelCard, ModelPolicy, ObsCard, TaskPolicy};
use skydrop::td3::{Actor, NetShape, Td3Config};
use skydrop::telemetry::Telemetry;
use skydrop_sitl::geo::{units, Ned, Origin};
use skydrop_sitl::preset::{Preset, PresetConfig};
use skydrop_sitl::scenario::{generate, SimParams, StartKind};
use std::time::Instant;

fn pct(v: &mut [f64], p: f64) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[((v.len() - 1) as f64 * p).round() as usize]
}

fn main() {
    std::env::set_var("RAYON_NUM_THREADS", "1");
    let cfg = PresetConfig::paper();
    let shape = NetShape::new(&Td3Config::paper(), 11, 1);
    let dir = std::env::temp_dir().join(format!("skydrop-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("tmp dir");
    let model = dir.join("paper-guidance.safetensors");
    Actor::new(shape.clone(), 7)
        .expect("actor")
        .save(&model)
        .expect("save");
    let spec = ObsSpec::Eq10;
    let card = ModelCard {
        task: Task::Guidance,
        preset: Preset::Paper,
        obs: ObsCard {
            spec,
            names: spec.names().iter().map(|s| s.to_string()).collect(),
            scales: spec.scales(&cfg),
        },
        action: ActionCard {
            name: "n_z".into(),
            scale: cfg.nz_max,
        },
        actor_layers: shape.actor_layers(),
        activation: "tanh".into(),
        reward: None,
        hp: serde_json::Value::Null,
        training: serde_json::Value::Null,
        evaluation: None,
    };
    std::fs::write(
        ModelCard::path_for(&model),
        serde_json::to_string(&card).expect("json"),
    )
    .expect("card");
    let mut policy = ModelPolicy::load(&model, &cfg, Task::Guidance).expect("load");

    let sc = generate(
        &cfg,
        &SimParams::default(),
        7_000_000,
        StartKind::Guidance,
        584.0,
    );
    let geom = MissionGeom::from_scenario(&cfg, &sc);
    let origin = Origin::default();
    let mut tel = Telemetry {
        home: Some(origin),
        ..Default::default()
    };
    let rx = std::net::UdpSocket::bind("127.0.0.1:0").expect("bind");
    let tx = std::net::UdpSocket::bind("127.0.0.1:0").expect("bind");
    tx.connect(rx.local_addr().expect("addr")).expect("connect");

    // Frames of a vehicle flying east at 100 m/s, 30 km out.
    let frames: Vec<Vec<u8>> = (0..1000)
        .map(|i| {
            let g = origin.to_geodetic(Ned {
                n: 1000.0,
                e: 100.0 * i as f64 * 0.1,
                d: -3000.0,
            });
            let m = MavMessage::GLOBAL_POSITION_INT(GLOBAL_POSITION_INT_DATA {
                time_boot_ms: i * 100,
                lat: units::deg_to_e7(g.lat_deg),
                lon: units::deg_to_e7(g.lon_deg),
                alt: units::m_to_mm(g.alt_m),
                relative_alt: 3_000_000,
                vx: 0,
                vy: 10_000,
                vz: 0,
                hdg: 9000,
            });
            let mut v = Vec::new();
            mavlink::write_v2_msg(
                &mut v,
                MavHeader {
                    system_id: 1,
                    component_id: 1,
                    sequence: 0,
                },
                &m,
            )
            .expect("ser");
            v
        })
        .collect();
    let mut lat = Vec::with_capacity(20_000);
    let mut obs = Vec::new();
    let mut out = Vec::with_capacity(64);
    let mut sink = [0u8; 512];
    for rep in 0..20 {
        for f in &frames {
            let t0 = Instant::now();
            let mut r = mavlink::MavlinkReader::new(&f[..]);
            if let Ok((_, m)) = r.read_any_message::<MavMessage>() {
                tel.update(&m);
            }
            let k = tel.kinematics().expect("kinematics");
            let d = derive(&k, &geom);
            let cmd = policy.command(&k, &geom, &d);
            let sp = setpoint(
                (1, 1),
                SetpointForm::Bank,
                cmd.nz,
                k.groundspeed(),
                k.time_ms as u32,
            );
            out.clear();
            mavlink::write_v2_msg(
                &mut out,
                MavHeader {
                    system_id: 255,
                    component_id: 191,
                    sequence: 0,
                },
                &sp,
            )
            .expect("ser");
            tx.send(&out).expect("send");
            let dt = t0.elapsed().as_secs_f64() * 1e6;
            if rep > 0 {
                lat.push(dt);
            }
            let _ = rx.recv(&mut sink);
        }
    }
    let (med, p99) = (pct(&mut lat, 0.5), pct(&mut lat, 0.99));
    println!("decision latency (GLOBAL_POSITION_INT bytes in -> SET_ATTITUDE_TARGET bytes sent), Table 2/3 guidance actor: median {med:.1} us, p99 {p99:.1} us over {} decisions", lat.len());

    // The actor forward alone, batch 1.
    let k = tel.kinematics().expect("kinematics");
    let d = derive(&k, &geom);
    observation(spec, &spec.scales(&cfg), &k, &geom, &d, &mut obs);
    let actor = Actor::load(&model, &shape).expect("load");
    let mut fwd = Vec::new();
    for _ in 0..20_000 {
        let t0 = Instant::now();
        let a = actor.forward(&obs).expect("forward");
        fwd.push(t0.elapsed().as_secs_f64() * 1e6);
        std::hint::black_box(a);
    }
    println!(
        "actor forward (batch 1, f32 path): median {:.1} us, p99 {:.1} us",
        pct(&mut fwd, 0.5),
        pct(&mut fwd, 0.99)
    );
    let _ = std::fs::remove_dir_all(&dir);
}
