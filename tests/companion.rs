//! Companion vs the built-in SITL over loopback: full missions, failsafes, CLI errors.

use skydrop::companion::{fly, FlyConfig, ReleaseMethod, SetpointForm};
use skydrop::link::{Conn, Session};
use skydrop::mdp::{Derived, Kinematics, MissionGeom, Task};
use skydrop::output::Outcome;
use skydrop::policy::{ExpertPolicy, PolicyOutput, TaskPolicy};
use skydrop_sitl::preset::{Preset, PresetConfig};
use skydrop_sitl::scenario::SimParams;
use std::time::Duration;

fn cfg(preset: PresetConfig, seed: u64) -> FlyConfig {
    FlyConfig {
        link_timeout: Duration::from_secs(5),
        seed: Some(seed),
        status: false,
        ..FlyConfig::new(preset)
    }
}

/// The expert pair of a preset.
fn experts(pc: &PresetConfig) -> (ExpertPolicy, ExpertPolicy) {
    (
        ExpertPolicy::expert(Task::Guidance, pc.nz_max),
        ExpertPolicy::expert(Task::Aiming, pc.nz_max),
    )
}

/// A companion session speaking first to `addr` over UDP.
async fn open(addr: impl std::fmt::Display) -> Session {
    let conn = Conn::parse(&format!("udpout:{addr}")).expect("conn");
    Session::open(&conn, 255, 191, None, None)
        .await
        .expect("open")
}

/// Runs a bound server until the returned sender fires.
fn spawn(
    server: skydrop_sitl::server::Server,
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

async fn demo_flight(preset: Preset, seed: u32) -> skydrop::companion::FlightReport {
    let c = cfg(preset.config(), seed as u64);
    expert_flight(SimParams::default(), seed, &c).await
}

/// The experts fly `c` against the demo's lockstep SITL with `sim`, scenario `seed`.
async fn expert_flight(
    sim: SimParams,
    seed: u32,
    c: &FlyConfig,
) -> skydrop::companion::FlightReport {
    let sitl = skydrop::demo::start_sitl(c.preset.preset, sim, seed)
        .await
        .expect("sitl");
    let conn = Conn::parse(&sitl.conn).expect("conn");
    let s = Session::open(&conn, 255, 191, None, None)
        .await
        .expect("open");
    let (mut g, mut a) = experts(&c.preset);
    let r = fly(s, c, Some(true), &mut g, &mut a).await.expect("flown");
    sitl.stop().await;
    r
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn expert_missions_succeed_on_both_presets_judged_by_the_sitl_impact() {
    for preset in [Preset::Small, Preset::Paper] {
        for seed in [1u32, 2, 3] {
            let r = demo_flight(preset, seed).await;
            let res = &r.result;
            assert!(
                res.reported_impact_error_m.is_some(),
                "{preset:?} seed {seed}: no impact report: {res:?}"
            );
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
    let sitl = skydrop::demo::start_sitl(Preset::Small, SimParams::default(), 5)
        .await
        .expect("sitl");
    let s = Session::open(&Conn::parse(&sitl.conn).unwrap(), 255, 191, None, None)
        .await
        .expect("open");
    let mut pc = Preset::Small.config();
    pc.max_steps = 40;
    let mut g = NanPolicy;
    let mut a = NanPolicy;
    let r = fly(s, &cfg(pc, 5), Some(true), &mut g, &mut a)
        .await
        .expect("flown");
    sitl.stop().await;
    assert!(!r.result.success);
    assert_eq!(r.result.outcome, Outcome::Timeout, "{:?}", r.result);
    // 40 decisions were sent, all wings level (the track is straight).
    let t = &r.track;
    let (a0, b0) = (t[0], t[t.len() - 1]);
    let mid = t[t.len() / 2];
    let cross = ((b0.n - a0.n) * (mid.e - a0.e) - (b0.e - a0.e) * (mid.n - a0.n)).abs()
        / (b0.n - a0.n).hypot(b0.e - a0.e);
    assert!(cross < 1.0, "track not straight: {cross} m off");
}

use mavlink::dialects::ardupilotmega::*;
use mavlink::{AsyncMavConnection, MavHeader};
use skydrop_sitl::fc::FcConfig;
use skydrop_sitl::scenario::StartKind;
use skydrop_sitl::server::{Server, ServerConfig};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;

/// A real-time SITL (sped up) with a UDP port and a TCP port on loopback.
async fn realtime_sitl(
    seed: u64,
    speedup: f64,
) -> (Server, std::net::SocketAddr, std::net::SocketAddr) {
    let mut fc = FcConfig::new(Preset::Small);
    fc.speedup = speedup;
    let sc = fc.generate(seed, StartKind::Guidance);
    let mut c = ServerConfig::new(fc, sc);
    c.tcp = vec!["127.0.0.1:0".parse().unwrap()];
    c.out = vec![];
    c.udpin = vec!["127.0.0.1:0".parse().unwrap()];
    let s = Server::bind(c).await.expect("bind");
    let udp = s.addrs().udpin[0];
    let tcp = s.addrs().tcp[0];
    (s, udp, tcp)
}

/// A UDP relay between the companion and the SITL that counts SET_ATTITUDE_TARGET frames
/// crossing it and can cut the vehicle side (the SITL "killed").
async fn relay(
    to: std::net::SocketAddr,
    count: Arc<AtomicU64>,
    cut: Arc<AtomicBool>,
) -> std::net::SocketAddr {
    let front = tokio::net::UdpSocket::bind("127.0.0.1:0").await.unwrap();
    let back = tokio::net::UdpSocket::bind("127.0.0.1:0").await.unwrap();
    back.connect(to).await.unwrap();
    let addr = front.local_addr().unwrap();
    let front = Arc::new(front);
    let back = Arc::new(back);
    let peer: Arc<tokio::sync::Mutex<Option<std::net::SocketAddr>>> = Default::default();
    let (f, b, p, c2) = (front.clone(), back.clone(), peer.clone(), cut.clone());
    tokio::spawn(async move {
        let mut buf = vec![0u8; 65536];
        while let Ok((n, from)) = f.recv_from(&mut buf).await {
            *p.lock().await = Some(from);
            let mut r = mavlink::MavlinkReader::new(&buf[..n]);
            while let Ok((_, m)) = r.read_any_message::<MavMessage>() {
                if matches!(m, MavMessage::SET_ATTITUDE_TARGET(_)) {
                    count.fetch_add(1, Ordering::SeqCst);
                }
            }
            if !c2.load(Ordering::SeqCst) {
                let _ = b.send(&buf[..n]).await;
            }
        }
    });
    tokio::spawn(async move {
        let mut buf = vec![0u8; 65536];
        while let Ok(n) = back.recv(&mut buf).await {
            if cut.load(Ordering::SeqCst) {
                continue;
            }
            if let Some(to) = *peer.lock().await {
                let _ = front.send_to(&buf[..n], to).await;
            }
        }
    });
    addr
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sitl_killed_mid_flight_stops_commanding_and_ends_link_lost() {
    let (server, udp, _tcp) = realtime_sitl(11, 10.0).await;
    let (stop_tx, srv) = spawn(server);
    let count = Arc::new(AtomicU64::new(0));
    let cut = Arc::new(AtomicBool::new(false));
    let front = relay(udp, count.clone(), cut.clone()).await;
    let s = open(front).await;
    let pc = Preset::Small.config();
    let flight = tokio::spawn(async move {
        let (mut g, mut a) = experts(&pc);
        let c = cfg(pc.clone(), 11);
        fly(s, &c, Some(false), &mut g, &mut a).await
    });
    // Let it fly: wait until setpoints flow.
    let t0 = std::time::Instant::now();
    while count.load(Ordering::SeqCst) < 20 {
        assert!(
            t0.elapsed() < Duration::from_secs(30),
            "no setpoints after 30 s"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    // Kill the vehicle: stop the SITL and cut the relay.
    cut.store(true, Ordering::SeqCst);
    let _ = stop_tx.send(());
    let _ = srv.await;
    tokio::time::sleep(Duration::from_millis(500)).await;
    let after_kill = count.load(Ordering::SeqCst);
    tokio::time::sleep(Duration::from_secs(4)).await;
    assert_eq!(
        count.load(Ordering::SeqCst),
        after_kill,
        "setpoints kept flowing to a dead vehicle"
    );
    let r = tokio::time::timeout(Duration::from_secs(20), flight)
        .await
        .expect("the flight must end")
        .expect("join")
        .expect("flown");
    assert_eq!(r.result.outcome, Outcome::LinkLost, "{:?}", r.result);
    assert!(!r.result.success);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_second_client_switching_to_loiter_is_a_pilot_override() {
    let (server, udp, tcp) = realtime_sitl(12, 10.0).await;
    let (stop_tx, srv) = spawn(server);
    let count = Arc::new(AtomicU64::new(0));
    let front = relay(udp, count.clone(), Arc::new(AtomicBool::new(false))).await;
    let s = open(front).await;
    let pc = Preset::Small.config();
    let flight = tokio::spawn(async move {
        let (mut g, mut a) = experts(&pc);
        fly(s, &cfg(pc.clone(), 12), Some(false), &mut g, &mut a).await
    });
    let t0 = std::time::Instant::now();
    while count.load(Ordering::SeqCst) < 20 {
        assert!(
            t0.elapsed() < Duration::from_secs(30),
            "no setpoints after 30 s"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    // The pilot (a GCS on TCP) selects LOITER.
    let gcs = mavlink::connect_async::<MavMessage>(&format!("tcpout:{tcp}"))
        .await
        .expect("gcs");
    let h = MavHeader {
        system_id: 250,
        component_id: 190,
        sequence: 0,
    };
    let cmd = MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
        param1: 1.0,
        param2: 12.0,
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
    // The companion stopped commanding and never switched back: the vehicle stays in LOITER.
    // (A setpoint already on its way through the relay when the flight ended is not "kept
    // flowing": count from 300 ms later.)
    tokio::time::sleep(Duration::from_millis(300)).await;
    let n = count.load(Ordering::SeqCst);
    tokio::time::sleep(Duration::from_secs(2)).await;
    assert_eq!(count.load(Ordering::SeqCst), n);
    let mut loiter = false;
    let t1 = std::time::Instant::now();
    while t1.elapsed() < Duration::from_secs(5) {
        if let Ok(Ok((_, MavMessage::HEARTBEAT(hb)))) =
            tokio::time::timeout(Duration::from_secs(2), gcs.recv()).await
        {
            if hb.autopilot == MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA {
                loiter = hb.custom_mode == 12;
                break;
            }
        }
    }
    assert!(loiter, "the vehicle is not in LOITER after the override");
    let _ = stop_tx.send(());
    let _ = srv.await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_real_time_sped_up_mission_releases_on_the_vehicle_clock() {
    let sp: f64 = std::env::var("SPD")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(10.0);
    let (server, udp, _tcp) = realtime_sitl(2, sp).await;
    let (stop_tx, srv) = spawn(server);
    let s = open(udp).await;
    let pc = Preset::Small.config();
    let (mut g, mut a) = experts(&pc);
    let r = tokio::time::timeout(
        Duration::from_secs(90),
        fly(s, &cfg(pc.clone(), 2), None, &mut g, &mut a),
    )
    .await
    .expect("in time")
    .expect("flown");
    let _ = stop_tx.send(());
    let _ = srv.await;
    assert!(r.result.reported_impact_error_m.is_some(), "{:?}", r.result);
    assert!(r.result.success, "{:?}", r.result);
}

/// `--wind-observe-s` against a real-time SITL with ArduPlane-like sensors (WIND biased along
/// the heading, the pitot 0.936 of the truth): watching the loiter the vehicle starts in (two
/// circles) finds the pitot's scale and the wind before the mission, and the estimate at the
/// release is close to both.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn watching_the_loiter_first_finds_the_pitot_scale_and_the_wind() {
    let mut fc = FcConfig::new(Preset::Small);
    fc.speedup = 10.0;
    fc.sim.wind_ne_m_s = [0.0, 5.0];
    fc.sim.sensors = skydrop_sitl::sensors::SensorModel::Realistic;
    let sc = fc.generate(3, StartKind::Guidance);
    let mut c = ServerConfig::new(fc, sc);
    c.out = vec![];
    c.udpin = vec!["127.0.0.1:0".parse().unwrap()];
    let server = Server::bind(c).await.expect("bind");
    let udp = server.addrs().udpin[0];
    let (stop_tx, srv) = spawn(server);
    let s = open(udp).await;
    let pc = Preset::Small.config();
    let (mut g, mut a) = experts(&pc);
    let fc = FlyConfig {
        wind_observe_s: 60.0,
        impact_model: skydrop::env::ImpactModel::Estimated,
        ..cfg(pc.clone(), 3)
    };
    let r = tokio::time::timeout(Duration::from_secs(90), fly(s, &fc, None, &mut g, &mut a))
        .await
        .expect("in time")
        .expect("flown");
    let _ = stop_tx.send(());
    let _ = srv.await;
    // Before the mission (the loiter's turns), and at the release.
    let o = r.wind_observed.expect("an observation");
    assert!((o.airspeed_scale - 1.0 / 0.936).abs() < 0.01, "{o:?}");
    assert!(o.wind_ne[0].hypot(o.wind_ne[1] - 5.0) < 0.3, "{o:?}");
    let w = r.result.wind_estimate.expect("an estimate");
    assert!((w.airspeed_scale - 1.0 / 0.936).abs() < 0.01, "{w:?}");
    assert!(w.n.hypot(w.e - 5.0) < 0.3, "{w:?}");
    assert!(r.result.success, "{:?}", r.result);
}

/// A lockstep SITL on a UDP port, optionally signing.
async fn lockstep_sitl(
    preset: Preset,
    seed: u64,
    key: Option<[u8; 32]>,
) -> (Server, std::net::SocketAddr) {
    let mut fc = FcConfig::new(preset);
    fc.lockstep = true;
    let sc = fc.generate(seed, StartKind::Guidance);
    let mut c = ServerConfig::new(fc, sc);
    c.tcp = vec![];
    c.out = vec![];
    c.udpin = vec!["127.0.0.1:0".parse().unwrap()];
    c.signing_key = key;
    let s = Server::bind(c).await.expect("bind");
    let a = s.addrs().udpin[0];
    (s, a)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn yaw_rate_setpoints_and_servo_release_fly_a_mission() {
    let (server, udp) = lockstep_sitl(Preset::Small, 6, None).await;
    let (stop_tx, srv) = spawn(server);
    let s = open(udp).await;
    let pc = Preset::Small.config();
    let mut c = cfg(pc.clone(), 6);
    c.setpoint = Some(SetpointForm::YawRate);
    c.release = ReleaseMethod::Servo(9, 1100);
    let (mut g, mut a) = experts(&pc);
    let r = fly(s, &c, None, &mut g, &mut a).await.expect("flown");
    let _ = stop_tx.send(());
    let _ = srv.await;
    assert!(r.result.success, "{:?}", r.result);
    assert!(r.result.reported_impact_error_m.is_some());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn signing_flies_with_the_key_and_not_without() {
    let key = [7u8; 32];
    let (server, udp) = lockstep_sitl(Preset::Small, 8, Some(key)).await;
    let (stop_tx, srv) = spawn(server);
    let pc = Preset::Small.config();
    let mut c = cfg(pc.clone(), 8);
    c.preset.max_steps = 20;
    // Without the key the vehicle's signed frames are refused: no heartbeat, not flown.
    let s = Session::open(
        &Conn::parse(&format!("udpout:{udp}")).unwrap(),
        255,
        191,
        Some([9u8; 32]),
        None,
    )
    .await
    .expect("open");
    let (mut g, mut a) = experts(&pc);
    let e = fly(s, &c, Some(true), &mut g, &mut a).await;
    assert!(e.is_err(), "flew with the wrong key");
    // With the key: flown (20 steps, then the step limit).
    let s = Session::open(
        &Conn::parse(&format!("udpout:{udp}")).unwrap(),
        255,
        191,
        Some(key),
        None,
    )
    .await
    .expect("open");
    let r = fly(s, &c, Some(true), &mut g, &mut a)
        .await
        .expect("flown with the key");
    assert_eq!(r.result.outcome, Outcome::Timeout, "{:?}", r.result);
    assert!(r.setpoints_sent >= 20);
    let _ = stop_tx.send(());
    let _ = srv.await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_uploaded_mission_replaces_the_vehicles_target_and_threats() {
    let (server, udp) = lockstep_sitl(Preset::Small, 9, None).await;
    let (stop_tx, srv) = spawn(server);
    let pc = Preset::Small.config();
    let mut c = cfg(pc.clone(), 9);
    let target = skydrop_sitl::geo::Ned {
        n: -2500.0,
        e: 1500.0,
        d: -150.0,
    };
    let threats = vec![skydrop_sitl::sensor::Threat {
        n: -1250.0,
        e: 750.0,
        radius_m: 150.0,
    }];
    c.upload = Some((target, threats.clone()));
    let s = open(udp).await;
    let (mut g, mut a) = experts(&pc);
    let r = fly(s, &c, Some(true), &mut g, &mut a).await.expect("flown");
    let _ = stop_tx.send(());
    let _ = srv.await;
    let geom = r.geom.expect("geom");
    assert!(
        (geom.target[0] - target.n).abs() < 0.05 && (geom.target[1] - target.e).abs() < 0.05,
        "{:?}",
        geom.target
    );
    assert_eq!(geom.threats.len(), 1);
    assert!((geom.threats[0].n - threats[0].n).abs() < 0.05 && geom.threats[0].radius_m == 150.0);
    assert!(r.result.success, "{:?}", r.result);
}

/// A UDP relay like [`relay`] that records every message the companion sends and drops the
/// companion's datagrams that `drop` matches (a lossy radio that loses exactly those).
async fn lossy_relay(
    to: std::net::SocketAddr,
    drop: fn(&MavMessage) -> bool,
    seen: Arc<std::sync::Mutex<Vec<MavMessage>>>,
) -> std::net::SocketAddr {
    let front = Arc::new(tokio::net::UdpSocket::bind("127.0.0.1:0").await.unwrap());
    let back = Arc::new(tokio::net::UdpSocket::bind("127.0.0.1:0").await.unwrap());
    back.connect(to).await.unwrap();
    let addr = front.local_addr().unwrap();
    let peer: Arc<tokio::sync::Mutex<Option<std::net::SocketAddr>>> = Default::default();
    let (f, b, p) = (front.clone(), back.clone(), peer.clone());
    tokio::spawn(async move {
        let mut buf = vec![0u8; 65536];
        while let Ok((n, from)) = f.recv_from(&mut buf).await {
            *p.lock().await = Some(from);
            let mut r = mavlink::MavlinkReader::new(&buf[..n]);
            let mut dropped = false;
            while let Ok((_, m)) = r.read_any_message::<MavMessage>() {
                dropped |= drop(&m);
                seen.lock().unwrap().push(m);
            }
            if !dropped {
                let _ = b.send(&buf[..n]).await;
            }
        }
    });
    tokio::spawn(async move {
        let mut buf = vec![0u8; 65536];
        while let Ok(n) = back.recv(&mut buf).await {
            if let Some(to) = *peer.lock().await {
                let _ = front.send_to(&buf[..n], to).await;
            }
        }
    });
    addr
}

fn is_gripper(m: &MavMessage) -> bool {
    matches!(m, MavMessage::COMMAND_LONG(c) if c.command == MavCmd::MAV_CMD_DO_GRIPPER)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_release_the_vehicle_never_accepts_ends_release_failed() {
    // Real time (sped up) and lockstep: the relay loses every DO_GRIPPER, so the vehicle never
    // releases; the flight must not report a success from the predicted impact.
    for lockstep in [false, true] {
        let (server, udp) = if lockstep {
            lockstep_sitl(Preset::Small, 2, None).await
        } else {
            let (s, u, _) = realtime_sitl(2, 10.0).await;
            (s, u)
        };
        let (stop_tx, srv) = spawn(server);
        let seen = Arc::new(std::sync::Mutex::new(Vec::new()));
        let front = lossy_relay(udp, is_gripper, seen.clone()).await;
        let s = open(front).await;
        let pc = Preset::Small.config();
        let (mut g, mut a) = experts(&pc);
        let r = tokio::time::timeout(
            Duration::from_secs(120),
            fly(s, &cfg(pc.clone(), 2), Some(lockstep), &mut g, &mut a),
        )
        .await
        .expect("in time")
        .expect("flown");
        let _ = stop_tx.send(());
        let _ = srv.await;
        let res = &r.result;
        assert_eq!(
            res.outcome,
            Outcome::ReleaseFailed,
            "lockstep {lockstep}: {res:?}"
        );
        assert!(!res.success);
        assert!(res.release.is_none() && res.reported_impact_error_m.is_none());
        // It was retried (each try is a new COMMAND_LONG), within the try budget.
        let tries = seen
            .lock()
            .unwrap()
            .iter()
            .filter(|m| is_gripper(m))
            .count();
        assert!(
            tries >= 2 && tries <= skydrop::companion::RELEASE_TRIES as usize,
            "lockstep {lockstep}: {tries} release tries"
        );
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn decisions_fall_every_500_ms_of_vehicle_time_in_real_time() {
    let (server, udp, _tcp) = realtime_sitl(3, 10.0).await;
    let (stop_tx, srv) = spawn(server);
    let seen = Arc::new(std::sync::Mutex::new(Vec::new()));
    let front = lossy_relay(udp, |_| false, seen.clone()).await;
    let s = open(front).await;
    let pc = Preset::Small.config();
    let (mut g, mut a) = experts(&pc);
    let r = tokio::time::timeout(
        Duration::from_secs(120),
        fly(s, &cfg(pc.clone(), 3), Some(false), &mut g, &mut a),
    )
    .await
    .expect("in time")
    .expect("flown");
    let _ = stop_tx.send(());
    let _ = srv.await;
    assert!(r.result.success, "{:?}", r.result);
    // The setpoints of the decisions carry the deciding fix's time_boot_ms (the keep-alive
    // setpoints after the release are left out).
    let times: Vec<u32> = seen
        .lock()
        .unwrap()
        .iter()
        .take_while(|m| !is_gripper(m))
        .filter_map(|m| match m {
            MavMessage::SET_ATTITUDE_TARGET(s) => Some(s.time_boot_ms),
            _ => None,
        })
        .collect();
    assert!(times.len() > 100, "{} decisions", times.len());
    let iv: Vec<u32> = times.windows(2).map(|w| w[1] - w[0]).collect();
    let on_time = iv.iter().filter(|&&d| d == 500).count();
    let mean = iv.iter().map(|&d| d as f64).sum::<f64>() / iv.len() as f64;
    // Fixes come every 100 ms, on the marks: every interval is 500 ms but for a fix lost on
    // loopback now and then (which moves one decision to the next fix, never the cadence).
    assert!(
        on_time as f64 >= 0.95 * iv.len() as f64 && (mean - 500.0).abs() < 5.0,
        "{on_time} of {} intervals at 500 ms, mean {mean:.1} ms: {iv:?}",
        iv.len()
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_barrage_of_garbage_and_foreign_frames_on_udpin_cannot_take_the_link() {
    // The companion listens (udpin) and a real-time SITL (x10) streams to it (its UDP out, as
    // ArduPilot SITL's 14550); a hostile sender floods the companion's port with garbage and with
    // another system's MAVLink, including autopilot HEARTBEATs and DENIED acks.
    let port = {
        let s = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
        s.local_addr().unwrap().port()
    };
    let listen: std::net::SocketAddr = format!("127.0.0.1:{port}").parse().unwrap();
    let mut fc = FcConfig::new(Preset::Small);
    fc.speedup = 10.0;
    let sc = fc.generate(4, StartKind::Guidance);
    let mut c = ServerConfig::new(fc, sc);
    c.tcp = vec![];
    c.udpin = vec![];
    c.out = vec![listen];
    let server = Server::bind(c).await.expect("bind");
    let (stop_tx, srv) = spawn(server);
    let s = Session::open(&Conn::UdpIn(listen.to_string()), 255, 191, None, None)
        .await
        .expect("open");
    let done = Arc::new(AtomicBool::new(false));
    let sent = Arc::new(AtomicU64::new(0));
    let (d2, s2) = (done.clone(), sent.clone());
    let flood = tokio::spawn(async move {
        // Start once the companion has heard its vehicle (the first autopilot heard is the one
        // it flies), then flood at about 8,000 datagrams/s until the flight ends (at most
        // 400,000).
        tokio::time::sleep(Duration::from_millis(1500)).await;
        let sock = tokio::net::UdpSocket::bind("127.0.0.1:0").await.unwrap();
        let h = MavHeader {
            system_id: 77,
            component_id: 1,
            sequence: 0,
        };
        let foreign = [
            MavMessage::HEARTBEAT(HEARTBEAT_DATA {
                custom_mode: 12,
                mavtype: MavType::MAV_TYPE_FIXED_WING,
                autopilot: MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
                ..Default::default()
            }),
            MavMessage::COMMAND_ACK(COMMAND_ACK_DATA {
                command: MavCmd::MAV_CMD_DO_GRIPPER,
                result: MavResult::MAV_RESULT_DENIED,
                ..Default::default()
            }),
            MavMessage::GLOBAL_POSITION_INT(GLOBAL_POSITION_INT_DATA {
                relative_alt: 5_000,
                ..Default::default()
            }),
        ];
        let frames: Vec<Vec<u8>> = foreign
            .iter()
            .map(|m| {
                let mut v = Vec::new();
                mavlink::write_v2_msg(&mut v, h, m).unwrap();
                v
            })
            .collect();
        let mut x = 0x2545_f491_u32;
        let mut i = 0u64;
        while !d2.load(Ordering::SeqCst) && i < 400_000 {
            let d: Vec<u8> = if i.is_multiple_of(2) {
                frames[(i / 2 % 3) as usize].clone()
            } else {
                // xorshift garbage, sometimes starting with a MAVLink 2 magic byte.
                (0..(i % 64 + 1))
                    .map(|j| {
                        x ^= x << 13;
                        x ^= x >> 17;
                        x ^= x << 5;
                        if j == 0 && i.is_multiple_of(3) {
                            0xFD
                        } else {
                            x as u8
                        }
                    })
                    .collect()
            };
            let _ = sock.send_to(&d, listen).await;
            i += 1;
            s2.store(i, Ordering::SeqCst);
            if i.is_multiple_of(16) {
                tokio::time::sleep(Duration::from_millis(2)).await;
            }
        }
    });
    let pc = Preset::Small.config();
    let (mut g, mut a) = experts(&pc);
    let r = tokio::time::timeout(
        Duration::from_secs(120),
        fly(s, &cfg(pc.clone(), 4), Some(false), &mut g, &mut a),
    )
    .await
    .expect("in time")
    .expect("flown");
    done.store(true, Ordering::SeqCst);
    let _ = flood.await;
    let _ = stop_tx.send(());
    let _ = srv.await;
    let n = sent.load(Ordering::SeqCst);
    assert!(n > 1000, "only {n} hostile datagrams were sent");
    let res = &r.result;
    assert!(res.success, "{res:?}");
    assert_eq!(
        res.impact_error_source,
        skydrop::output::result::ImpactSource::Vehicle,
        "{res:?}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn ctrl_c_ends_fly_aborted_with_result_json_and_the_vehicle_in_loiter() {
    let (server, udp, tcp) = realtime_sitl(13, 5.0).await;
    let (stop_tx, srv) = spawn(server);
    let out = tempfile::tempdir().expect("tmp");
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_skydrop"))
        .args([
            "fly",
            "--connect",
            &format!("udpout:{udp}"),
            "--preset",
            "small",
        ])
        .args(["--policy", "expert", "--out"])
        .arg(out.path())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("fly");
    // A GCS on TCP watches the mode; interrupt once the companion has the vehicle in GUIDED.
    let gcs = mavlink::connect_async::<MavMessage>(&format!("tcpout:{tcp}"))
        .await
        .expect("gcs");
    let mode = |want: u32| {
        let gcs = &gcs;
        async move {
            let t = std::time::Instant::now();
            while t.elapsed() < Duration::from_secs(20) {
                if let Ok(Ok((_, MavMessage::HEARTBEAT(hb)))) =
                    tokio::time::timeout(Duration::from_secs(2), gcs.recv()).await
                {
                    if hb.autopilot == MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA
                        && hb.custom_mode == want
                    {
                        return true;
                    }
                }
            }
            false
        }
    };
    assert!(mode(15).await, "never in GUIDED");
    tokio::time::sleep(Duration::from_millis(1500)).await;
    // SIGINT, as Ctrl-C sends it (bash's builtin kill: no procps needed).
    let st = std::process::Command::new("bash")
        .args(["-c", &format!("kill -INT {}", child.id())])
        .status()
        .expect("kill");
    assert!(st.success());
    let t = std::time::Instant::now();
    let code = loop {
        if let Some(s) = child.try_wait().expect("wait") {
            break s.code();
        }
        assert!(
            t.elapsed() < Duration::from_secs(20),
            "fly did not exit after Ctrl-C"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    let mut err = String::new();
    use std::io::Read;
    let _ = child.stderr.take().map(|mut e| e.read_to_string(&mut err));
    assert_eq!(code, Some(1), "{err}");
    let r: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(out.path().join("result.json")).expect("result.json"),
    )
    .expect("json");
    assert_eq!(r["outcome"], "aborted", "{r}");
    assert_eq!(r["success"], false);
    assert!(mode(12).await, "the vehicle is not in LOITER after Ctrl-C");
    let _ = stop_tx.send(());
    let _ = srv.await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_release_state_in_result_json_judges_the_impact_the_sitl_reports() {
    // In a 5 m/s cross wind, with the live impact predictor: the release state written to
    // result.json (position, ground velocity, height) fed to the SITL's own ballistic model
    // lands where the SITL says the payload landed. This is how flights against ArduPlane,
    // which drops nothing, are judged (scripts/arduplane_flights.py).
    let sim = SimParams {
        wind_ne_m_s: [0.0, 5.0],
        ..SimParams::default()
    };
    let pc = Preset::Small.config();
    let mut c = cfg(pc.clone(), 4);
    c.impact_model = skydrop::env::ImpactModel::Live;
    let r = expert_flight(sim, 4, &c).await;
    assert!(r.result.success, "{:?}", r.result);
    let rel = r.result.release.expect("released");
    assert_eq!(
        (rel.n_m, rel.e_m),
        r.release_ne.map(|p| (p[0], p[1])).unwrap()
    );
    assert!((rel.groundspeed_m_s - rel.vn_m_s.hypot(rel.ve_m_s)).abs() < 1e-9);
    assert_eq!(rel.vd_m_s, 0.0, "skydrop-sitl flies level");
    let home = skydrop_sitl::FcConfig::new(Preset::Small).home;
    let imp = skydrop_sitl::payload::fall(
        skydrop_sitl::payload::FallState {
            pos: [rel.n_m, rel.e_m, -rel.alt_m],
            vel: [rel.vn_m_s, rel.ve_m_s, rel.vd_m_s],
        },
        [0.0, 5.0],
        &pc.payload,
        home.alt_m,
        None,
    );
    let rep = r.impact_ne.expect("the SITL reported the impact");
    let miss = (imp.n - rep[0]).hypot(imp.e - rep[1]);
    assert!(
        miss < 0.5,
        "judged {imp:?} vs reported {rep:?}: {miss} m apart"
    );
}

/// A UDP relay between the companion and a lockstep SITL that meddles with TIMESYNC: every
/// reply from the vehicle comes twice, followed by a forged reply from another system, one
/// with a ts1 never sent, one addressed to another GCS and a vehicle-initiated request; and
/// after `jump_after` replies it sets SIM_LATENCY_MS to `jump_ms` (a latency that jumps
/// mid-flight).
async fn meddling_relay(
    to: std::net::SocketAddr,
    jump_after: u64,
    jump_ms: f32,
) -> std::net::SocketAddr {
    let front = Arc::new(tokio::net::UdpSocket::bind("127.0.0.1:0").await.unwrap());
    let back = Arc::new(tokio::net::UdpSocket::bind("127.0.0.1:0").await.unwrap());
    back.connect(to).await.unwrap();
    let addr = front.local_addr().unwrap();
    let peer: Arc<tokio::sync::Mutex<Option<std::net::SocketAddr>>> = Default::default();
    let (f, b, p) = (front.clone(), back.clone(), peer.clone());
    tokio::spawn(async move {
        let mut buf = vec![0u8; 65536];
        while let Ok((n, from)) = f.recv_from(&mut buf).await {
            *p.lock().await = Some(from);
            let _ = b.send(&buf[..n]).await;
        }
    });
    tokio::spawn(async move {
        let mut buf = vec![0u8; 65536];
        let mut replies = 0u64;
        let frame = |sys: u8, m: &MavMessage| {
            let h = MavHeader {
                system_id: sys as u32,
                component_id: 1,
                sequence: 0,
            };
            skydrop::link::frame_bytes(&h, m)
        };
        while let Ok(n) = back.recv(&mut buf).await {
            let Some(to) = *peer.lock().await else {
                continue;
            };
            let _ = front.send_to(&buf[..n], to).await;
            let mut r = mavlink::MavlinkReader::new(&buf[..n]);
            while let Ok((h, m)) = r.read_any_message::<MavMessage>() {
                let MavMessage::TIMESYNC(t) = m else {
                    continue;
                };
                replies += 1;
                let sys = h.system_id as u8;
                let forged = |tc1: i64, ts1: i64, target_system: u8| {
                    MavMessage::TIMESYNC(TIMESYNC_DATA {
                        tc1,
                        ts1,
                        target_system,
                        target_component: 0,
                    })
                };
                for bytes in [
                    buf[..n].to_vec(),
                    frame(42, &forged(t.tc1 + 900_000_000, t.ts1, 0)),
                    frame(sys, &forged(t.tc1, t.ts1 + 7, 0)),
                    frame(sys, &forged(t.tc1 + 900_000_000, t.ts1, 200)),
                    frame(sys, &forged(0, t.tc1, 0)),
                ] {
                    let _ = front.send_to(&bytes, to).await;
                }
                if replies == jump_after {
                    let mut id = [0u8; 16];
                    id[..14].copy_from_slice(b"SIM_LATENCY_MS");
                    let set = MavMessage::PARAM_SET(PARAM_SET_DATA {
                        param_value: jump_ms,
                        target_system: sys,
                        target_component: 1,
                        param_id: id.into(),
                        param_type: MavParamType::MAV_PARAM_TYPE_REAL32,
                    });
                    let _ = back.send(&frame(250, &set)).await;
                }
            }
        }
    });
    addr
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_measured_latency_ignores_meddling_and_follows_a_jump() {
    let (server, udp) = lockstep_sitl(Preset::Small, 4, None).await;
    let (stop_tx, srv) = spawn(server);
    // 60 ms from the start; after 40 replies (20 s of decisions) the link slows to 120 ms.
    {
        let mut c = mavlink::connect_async::<MavMessage>(&format!("udpout:{udp}"))
            .await
            .expect("param client");
        c.set_protocol_version(mavlink::MavlinkVersion::V2);
        let mut id = [0u8; 16];
        id[..14].copy_from_slice(b"SIM_LATENCY_MS");
        let h = MavHeader {
            system_id: 250,
            component_id: 1,
            sequence: 0,
        };
        let set = MavMessage::PARAM_SET(PARAM_SET_DATA {
            param_value: 60.0,
            target_system: 1,
            target_component: 1,
            param_id: id.into(),
            param_type: MavParamType::MAV_PARAM_TYPE_REAL32,
        });
        c.send(&h, &set).await.expect("send");
        let got = tokio::time::timeout(Duration::from_secs(5), async {
            loop {
                if let Ok((_, MavMessage::PARAM_VALUE(v))) = c.recv().await {
                    if v.param_value == 60.0 {
                        break;
                    }
                }
            }
        })
        .await;
        assert!(got.is_ok(), "SIM_LATENCY_MS not set");
    }
    let front = meddling_relay(udp, 40, 120.0).await;
    let s = open(front).await;
    let pc = Preset::Small.config();
    let (mut g, mut a) = experts(&pc);
    let r = tokio::time::timeout(
        Duration::from_secs(120),
        fly(s, &cfg(pc.clone(), 4), Some(true), &mut g, &mut a),
    )
    .await
    .expect("in time")
    .expect("flown");
    let _ = stop_tx.send(());
    let _ = srv.await;
    let lat = r.result.link_latency_ms;
    // Only the vehicle's own answers counted (uplink on the vehicle clock, whole 20 ms steps):
    // 60 ms for the first 40, then 120 ms, which the estimate followed to the release.
    assert_eq!(lat.setting, skydrop::latency::LinkLatency::Auto);
    assert!(lat.samples > 60, "{lat:?}");
    assert_eq!(lat.compensated, 120.0, "{lat:?}");
    assert!(
        matches!(lat.measured_median, Some(m) if m == 60.0 || m == 120.0),
        "{lat:?}"
    );
    assert_eq!(lat.measured_p95, Some(120.0), "{lat:?}");
    assert!(r.result.reported_impact_error_m.is_some(), "{:?}", r.result);
}
