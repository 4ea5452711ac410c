//! The companion against skydrop-sitl's PX4 personality over loopback: the autopilot found
//! from its HEARTBEAT, OFFBOARD entered with a setpoint stream, path setpoints, WIND_COV, the
//! gripper's IN_PROGRESS, the pilot's mode change (issue 38).

use mavlink::dialects::ardupilotmega::*;
use mavlink::{AsyncMavConnection, MavHeader};
use skydrop::companion::{fly, Autopilot, FlyConfig};
use skydrop::link::{Conn, Session};
use skydrop::mdp::Task;
use skydrop::output::Outcome;
use skydrop::policy::ExpertPolicy;
use skydrop_sitl::fc::{FcConfig, Personality};
use skydrop_sitl::preset::Preset;
use skydrop_sitl::scenario::StartKind;
use skydrop_sitl::server::{Server, ServerConfig};
use std::time::Duration;

/// A PX4-personality SITL (small preset, `seed`): lockstep, or real time at `speedup`.
async fn px4_sitl(
    seed: u64,
    lockstep: bool,
    speedup: f64,
) -> (Server, std::net::SocketAddr, std::net::SocketAddr) {
    let mut fc = FcConfig::new(Preset::Small);
    fc.personality = Personality::Px4;
    fc.lockstep = lockstep;
    fc.speedup = speedup;
    let sc = fc.generate(seed, StartKind::Guidance);
    let mut c = ServerConfig::new(fc, sc);
    c.tcp = vec!["127.0.0.1:0".parse().unwrap()];
    c.out = vec![];
    c.udpin = vec!["127.0.0.1:0".parse().unwrap()];
    let s = Server::bind(c).await.expect("bind");
    let (udp, tcp) = (s.addrs().udpin[0], s.addrs().tcp[0]);
    (s, udp, tcp)
}

fn spawn(
    server: Server,
) -> (
    tokio::sync::oneshot::Sender<()>,
    tokio::task::JoinHandle<Result<(), skydrop_sitl::server::ServerError>>,
) {
    let (tx, rx) = tokio::sync::oneshot::channel::<()>();
    let h = tokio::spawn(server.run(async {
        let _ = rx.await;
    }));
    (tx, h)
}

async fn open(addr: std::net::SocketAddr) -> Session {
    let conn = Conn::parse(&format!("udpout:{addr}")).expect("conn");
    Session::open(&conn, 255, 191, None, None)
        .await
        .expect("open")
}

fn config(seed: u64) -> FlyConfig {
    FlyConfig {
        link_timeout: Duration::from_secs(5),
        seed: Some(seed),
        status: false,
        ..FlyConfig::new(Preset::Small.config())
    }
}

fn experts() -> (ExpertPolicy, ExpertPolicy) {
    let nz = Preset::Small.config().nz_max;
    (
        ExpertPolicy::expert(Task::Guidance, nz),
        ExpertPolicy::expert(Task::Aiming, nz),
    )
}

/// Lockstep, nothing told: the companion finds PX4 from the HEARTBEAT and the lockstep from
/// SIM_LOCKSTEP (an integer parameter PX4-style, its bytes in the float), enters OFFBOARD
/// (one setpoint first, MAV_CMD_USER_2 k = 0), flies path setpoints, releases on the
/// gripper's IN_PROGRESS and the vehicle reports the impact.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_companion_flies_a_px4_vehicle_in_lockstep_found_from_its_heartbeat() {
    let (server, udp, _) = px4_sitl(6, true, 1.0).await;
    let (stop, srv) = spawn(server);
    let (mut g, mut a) = experts();
    let r = fly(open(udp).await, &config(6), None, &mut g, &mut a)
        .await
        .expect("flown");
    let _ = stop.send(());
    let _ = srv.await;
    assert!(r.result.success, "{:?}", r.result);
    let err = r
        .result
        .reported_impact_error_m
        .expect("the vehicle's report");
    assert!(err < 10.0, "{err}");
    assert!(r.result.release.is_some());
}

/// Real time x10: the OFFBOARD entry waits for the stream; path setpoints go at every fix
/// (10 Hz of vehicle time: far more than the 2 Hz of one per decision), and the mission ends
/// with the vehicle in AUTO.LOITER. Flying the same vehicle as ArduPilot (`--autopilot
/// ardupilot`) cannot enter its commanding mode: PX4 does not know GUIDED's number.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_real_time_px4_mission_streams_path_setpoints_and_ends_in_hold() {
    let (server, udp, tcp) = px4_sitl(2, false, 10.0).await;
    let (stop, srv) = spawn(server);
    let (mut g, mut a) = experts();
    let r = tokio::time::timeout(
        Duration::from_secs(90),
        fly(open(udp).await, &config(2), None, &mut g, &mut a),
    )
    .await
    .expect("in time")
    .expect("flown");
    assert!(r.result.success, "{:?}", r.result);
    assert!(r.result.reported_impact_error_m.is_some());
    let per_s = r.setpoints_sent as f64 / r.result.flight_time_s;
    assert!(per_s > 6.0, "{per_s:.1} setpoints per vehicle second");
    // A GCS sees AUTO.LOITER after the release.
    let gcs = mavlink::connect_async::<MavMessage>(&format!("tcpout:{tcp}"))
        .await
        .expect("gcs");
    let mut hold = false;
    let t0 = std::time::Instant::now();
    while t0.elapsed() < Duration::from_secs(5) && !hold {
        if let Ok(Ok((_, MavMessage::HEARTBEAT(hb)))) =
            tokio::time::timeout(Duration::from_secs(2), gcs.recv()).await
        {
            hold = hb.autopilot == MavAutopilot::MAV_AUTOPILOT_PX4
                && hb.custom_mode == Autopilot::Px4.loiter_mode();
        }
    }
    assert!(hold, "the vehicle is not in AUTO.LOITER after the mission");
    // Told it is ArduPilot, the companion asks for GUIDED (15), which PX4 refuses.
    let mut c = config(2);
    c.autopilot = Some(Autopilot::Ardupilot);
    let (mut g, mut a) = experts();
    let e = fly(open(udp).await, &c, None, &mut g, &mut a)
        .await
        .expect_err("no GUIDED on PX4");
    assert!(e.to_string().contains("GUIDED"), "{e}");
    let _ = stop.send(());
    let _ = srv.await;
}

/// The pilot (a GCS on TCP) switches the PX4 vehicle to AUTO.LOITER mid-flight: the flight
/// ends pilot_override, exactly as on ArduPlane.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_pilot_switching_px4_to_hold_is_a_pilot_override() {
    let (server, udp, tcp) = px4_sitl(12, false, 10.0).await;
    let (stop, srv) = spawn(server);
    let flight = tokio::spawn(async move {
        let (mut g, mut a) = experts();
        fly(open(udp).await, &config(12), Some(false), &mut g, &mut a).await
    });
    let gcs = mavlink::connect_async::<MavMessage>(&format!("tcpout:{tcp}"))
        .await
        .expect("gcs");
    // Wait for OFFBOARD, then a few seconds of vehicle time.
    let t0 = std::time::Instant::now();
    loop {
        assert!(t0.elapsed() < Duration::from_secs(30), "never in OFFBOARD");
        if let Ok(Ok((_, MavMessage::HEARTBEAT(hb)))) =
            tokio::time::timeout(Duration::from_secs(2), gcs.recv()).await
        {
            if hb.custom_mode == Autopilot::Px4.commanding_mode() {
                break;
            }
        }
    }
    tokio::time::sleep(Duration::from_millis(500)).await;
    let h = MavHeader {
        system_id: 250,
        component_id: 190,
        sequence: 0,
    };
    let cmd = MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
        param1: 1.0,
        param2: 4.0,
        param3: 3.0,
        command: MavCmd::MAV_CMD_DO_SET_MODE,
        target_system: 1,
        target_component: 1,
        ..Default::default()
    });
    gcs.send(&h, &cmd).await.expect("send");
    let r = tokio::time::timeout(Duration::from_secs(20), flight)
        .await
        .expect("ends")
        .expect("join")
        .expect("flown");
    assert_eq!(r.result.outcome, Outcome::PilotOverride, "{:?}", r.result);
    let _ = stop.send(());
    let _ = srv.await;
}

/// The offline env as PX4 (`eval --personality px4`) and `fly` against a lockstep PX4 SITL
/// are one flight, to the bit, as they are with ArduPlane (tests/one_flight.rs).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_offline_px4_mission_and_the_px4_flight_are_the_same_flight() {
    use skydrop::eval::{evaluate, EvalConfig, EvalTask, PolicySource};
    use skydrop::expert::Guide;
    let seed = 7_000_011u64;
    let (server, udp, _) = px4_sitl(seed, true, 1.0).await;
    let (stop, srv) = spawn(server);
    let (mut g, mut a) = experts();
    let r = fly(open(udp).await, &config(seed), Some(true), &mut g, &mut a)
        .await
        .expect("flown");
    let _ = stop.send(());
    let _ = srv.await;
    let c = config(seed);
    let e = evaluate(&EvalConfig {
        task: EvalTask::Mission,
        preset: Preset::Small,
        policy: PolicySource::Expert(Guide::Expert),
        episodes: 1,
        seed_base: seed,
        link: None,
        threads: 1,
        tracks: 1,
        tangent_margin: 1.0,
        sim: Default::default(),
        release_lead_ms: 0.0,
        link_latency: c.link_latency,
        impact_model: c.impact_model,
        personality: Personality::Px4,
        min_hit_probability: 0.0,
        max_passes: 1,
        drop_alt: Default::default(),
    })
    .expect("evaluated");
    let row = &e.rows[0];
    let track = &e.tracks.episodes[0].track;
    assert_eq!(r.track.len() + 1, track.len());
    for (i, (p, q)) in r.track.iter().zip(track).enumerate() {
        assert!(p.n == q[0] && p.e == q[1], "step {i}: {p:?} vs {q:?}");
    }
    assert_eq!(r.result.reported_impact_error_m, row.real_impact_error_m);
    assert_eq!(r.result.flight_time_s, row.flight_time_s);
    assert_eq!(r.result.outcome, row.outcome);
    assert!(r.result.success);
}
