//! The SITL over real loopback sockets, with the `mavlink` crate as the peer (OS-assigned
//! ports). Lockstep keeps the flying tests fast and deterministic; the real-time tests only
//! wait for a heartbeat.

#![allow(deprecated)]

use mavlink::dialects::ardupilotmega::*;
use mavlink::error::MessageReadError;
use mavlink::{AsyncMavConnection, MavHeader, MavlinkReader, SigningConfig, SigningData};
use skydrop_sitl::fc::{roll_quaternion, FcConfig, BURST_IDS, CMD_ADVANCE, CMD_RESET};
use skydrop_sitl::geo::{units, Geodetic, Origin};
use skydrop_sitl::payload::{self, FallState};
use skydrop_sitl::preset::Preset;
use skydrop_sitl::scenario::StartKind;
use skydrop_sitl::server::{BoundAddrs, Server, ServerConfig};
use std::net::SocketAddr;
use std::time::Duration;
use tokio::net::UdpSocket;
use tokio::sync::oneshot;

const SEED: u32 = 5;

fn lockstep_config() -> ServerConfig {
    let mut fc = FcConfig::new(Preset::Small);
    fc.lockstep = true;
    let sc = fc.generate(SEED as u64, StartKind::Guidance);
    let mut cfg = ServerConfig::new(fc, sc);
    cfg.tcp = vec![];
    cfg.out = vec![];
    cfg.udpin = vec!["127.0.0.1:0".parse().unwrap()];
    cfg
}

/// Starts a server; it stops when the returned sender is dropped.
async fn start(cfg: ServerConfig) -> (BoundAddrs, oneshot::Sender<()>) {
    let server = Server::bind(cfg).await.expect("bind");
    let addrs = server.addrs().clone();
    let (tx, rx) = oneshot::channel::<()>();
    tokio::spawn(server.run(async {
        let _ = rx.await;
    }));
    (addrs, tx)
}

/// A GCS over UDP (udpout to the SITL's udpin).
struct Client {
    sock: UdpSocket,
    to: SocketAddr,
    seq: u8,
    sign: Option<SigningData>,
    verify: Option<SigningData>,
}

/// A spawned binary, killed and reaped when the test ends (also when it fails).
struct KillOnDrop(std::process::Child);

impl Drop for KillOnDrop {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

impl Client {
    async fn new(to: SocketAddr) -> Self {
        Self {
            sock: UdpSocket::bind("127.0.0.1:0").await.unwrap(),
            to,
            seq: 0,
            sign: None,
            verify: None,
        }
    }

    async fn send(&mut self, m: &MavMessage) {
        let mut buf = Vec::new();
        let h = MavHeader {
            system_id: 255,
            component_id: 190,
            sequence: self.seq,
        };
        self.seq = self.seq.wrapping_add(1);
        mavlink::write_v2_msg_signed(&mut buf, h, m, self.sign.as_ref()).unwrap();
        self.sock.send_to(&buf, self.to).await.unwrap();
    }

    async fn datagram(&mut self, t: Duration) -> Option<Vec<MavMessage>> {
        let mut buf = vec![0u8; 65536];
        let (n, _) = tokio::time::timeout(t, self.sock.recv_from(&mut buf))
            .await
            .ok()?
            .ok()?;
        let mut r = MavlinkReader::with_capacity(0, &buf[..n]);
        let mut v = Vec::new();
        loop {
            match r.read_any_message_signed::<MavMessage>(self.verify.as_ref()) {
                Ok((_, m)) => v.push(m),
                Err(MessageReadError::Parse(_)) => continue,
                Err(MessageReadError::Io(_)) => break,
            }
        }
        Some(v)
    }

    /// Scans incoming messages until `f` returns Some, for at most `t`.
    async fn until<T>(
        &mut self,
        t: Duration,
        mut f: impl FnMut(&MavMessage) -> Option<T>,
    ) -> Option<T> {
        let end = tokio::time::Instant::now() + t;
        loop {
            let left = end.saturating_duration_since(tokio::time::Instant::now());
            if left.is_zero() {
                return None;
            }
            for m in self.datagram(left).await? {
                if let Some(x) = f(&m) {
                    return Some(x);
                }
            }
        }
    }

    /// Sends a COMMAND_LONG; returns the ack's result and every message of its datagram.
    async fn cmd(&mut self, c: MavCmd, p: [f32; 7]) -> (MavResult, Vec<MavMessage>) {
        self.send(&MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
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
        }))
        .await;
        let end = tokio::time::Instant::now() + Duration::from_secs(3);
        loop {
            let left = end.saturating_duration_since(tokio::time::Instant::now());
            let d = self.datagram(left).await.expect("command acked");
            if let Some(r) = d.iter().find_map(|m| match m {
                MavMessage::COMMAND_ACK(a) if a.command == c => Some(a.result),
                _ => None,
            }) {
                return (r, d);
            }
        }
    }

    /// Sends `msg` and returns the datagram holding the burst it causes.
    async fn exchange(&mut self, msg: &MavMessage) -> Vec<MavMessage> {
        self.send(msg).await;
        loop {
            let d = self.datagram(Duration::from_secs(3)).await.expect("burst");
            if d.iter()
                .any(|m| matches!(m, MavMessage::GLOBAL_POSITION_INT(_)))
            {
                return d;
            }
        }
    }

    /// One lockstep decision at bank `roll_deg` (type_mask 254).
    async fn step(&mut self, roll_deg: f64) -> Vec<MavMessage> {
        self.exchange(&MavMessage::SET_ATTITUDE_TARGET(SET_ATTITUDE_TARGET_DATA {
            q: roll_quaternion(roll_deg.to_radians()),
            type_mask: AttitudeTargetTypemask::from_bits_retain(254),
            target_system: 1,
            target_component: 1,
            ..Default::default()
        }))
        .await
    }

    /// MAV_CMD_USER_2 advance by k substeps; returns the burst datagram.
    async fn advance(&mut self, k: u32) -> Vec<MavMessage> {
        let (r, d) = self
            .cmd(CMD_ADVANCE, [k as f32, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
            .await;
        assert_eq!(r, MavResult::MAV_RESULT_ACCEPTED);
        d
    }

    async fn reset(&mut self, seed: u32, aiming: bool) -> Vec<MavMessage> {
        let p = [
            (seed & 0xffff) as f32,
            (seed >> 16) as f32,
            aiming as u8 as f32,
            0.0,
            0.0,
            0.0,
            0.0,
        ];
        let (r, d) = self.cmd(CMD_RESET, p).await;
        assert_eq!(r, MavResult::MAV_RESULT_ACCEPTED);
        d
    }

    async fn set_mode(&mut self, mode: u32) {
        let (r, _) = self
            .cmd(
                MavCmd::MAV_CMD_DO_SET_MODE,
                [1.0, mode as f32, 0.0, 0.0, 0.0, 0.0, 0.0],
            )
            .await;
        assert_eq!(r, MavResult::MAV_RESULT_ACCEPTED);
    }

    async fn heartbeat(&mut self) -> HEARTBEAT_DATA {
        let (_, d) = self.cmd(MavCmd::MAV_CMD_REQUEST_MESSAGE, [0.0; 7]).await;
        d.into_iter()
            .find_map(|m| match m {
                MavMessage::HEARTBEAT(h) => Some(h),
                _ => None,
            })
            .expect("requested heartbeat in the same datagram")
    }

    async fn set_param(&mut self, name: &str, v: f32) {
        self.send(&MavMessage::PARAM_SET(PARAM_SET_DATA {
            param_value: v,
            target_system: 1,
            target_component: 1,
            param_id: name.into(),
            param_type: MavParamType::MAV_PARAM_TYPE_REAL32,
        }))
        .await;
        let got = self
            .until(Duration::from_secs(2), |m| match m {
                MavMessage::PARAM_VALUE(p) if p.param_id.to_str().unwrap_or("") == name => {
                    Some(p.param_value)
                }
                _ => None,
            })
            .await;
        assert_eq!(got, Some(v), "{name}");
    }

    async fn download(&mut self, ty: MavMissionType) -> Vec<MISSION_ITEM_INT_DATA> {
        self.send(&MavMessage::MISSION_REQUEST_LIST(
            MISSION_REQUEST_LIST_DATA {
                target_system: 1,
                target_component: 1,
                mission_type: ty,
            },
        ))
        .await;
        let n = self
            .until(Duration::from_secs(2), |m| match m {
                MavMessage::MISSION_COUNT(c) if c.mission_type == ty => Some(c.count),
                _ => None,
            })
            .await
            .expect("MISSION_COUNT");
        let mut items = Vec::new();
        for seq in 0..n {
            self.send(&MavMessage::MISSION_REQUEST_INT(MISSION_REQUEST_INT_DATA {
                seq,
                target_system: 1,
                target_component: 1,
                mission_type: ty,
            }))
            .await;
            let it = self
                .until(Duration::from_secs(2), |m| match m {
                    MavMessage::MISSION_ITEM_INT(i) if i.seq == seq => Some(i.clone()),
                    _ => None,
                })
                .await
                .expect("MISSION_ITEM_INT");
            items.push(it);
        }
        self.send(&MavMessage::MISSION_ACK(MISSION_ACK_DATA {
            target_system: 1,
            target_component: 1,
            mavtype: MavMissionResult::MAV_MISSION_ACCEPTED,
            mission_type: ty,
            opaque_id: 0,
        }))
        .await;
        items
    }
}

fn gpi(d: &[MavMessage]) -> GLOBAL_POSITION_INT_DATA {
    d.iter()
        .find_map(|m| match m {
            MavMessage::GLOBAL_POSITION_INT(g) => Some(g.clone()),
            _ => None,
        })
        .expect("GLOBAL_POSITION_INT in the burst")
}

fn ned(o: &Origin, lat: i32, lon: i32) -> [f64; 2] {
    let p = o.to_ned(Geodetic {
        lat_deg: units::e7_to_deg(lat),
        lon_deg: units::e7_to_deg(lon),
        alt_m: o.geo.alt_m,
    });
    [p.n, p.e]
}

fn texts(d: &[MavMessage]) -> String {
    d.iter()
        .filter_map(|m| match m {
            MavMessage::STATUSTEXT(t) => Some(t.text.to_str().unwrap_or("").to_string()),
            _ => None,
        })
        .collect::<Vec<_>>()
        .join("")
}

fn strip_time(m: &MavMessage) -> MavMessage {
    let mut m = m.clone();
    match &mut m {
        MavMessage::GPS_RAW_INT(g) => g.time_usec = 0,
        MavMessage::GLOBAL_POSITION_INT(g) => g.time_boot_ms = 0,
        MavMessage::ATTITUDE(a) => a.time_boot_ms = 0,
        MavMessage::FENCE_STATUS(f) => f.breach_time = 0,
        _ => {}
    }
    m
}

#[tokio::test]
async fn heartbeat_within_2s_and_two_tcp_clients_are_both_served() {
    let mut cfg = lockstep_config();
    cfg.fc.lockstep = false;
    cfg.tcp = vec!["127.0.0.1:0".parse().unwrap()];
    let (a, _stop) = start(cfg).await;
    let addr = format!("tcpout:{}", a.tcp[0]);
    let c1 = mavlink::connect_async::<MavMessage>(&addr)
        .await
        .expect("client 1");
    let c2 = mavlink::connect_async::<MavMessage>(&addr)
        .await
        .expect("client 2");
    for c in [&c1, &c2] {
        let hb = tokio::time::timeout(Duration::from_secs(2), async {
            loop {
                if let Ok((h, MavMessage::HEARTBEAT(hb))) = c.recv().await {
                    return (h, hb);
                }
            }
        })
        .await
        .expect("heartbeat within 2 s");
        assert_eq!((hb.0.system_id, hb.0.component_id), (1, 1));
        assert_eq!(hb.1.mavtype, MavType::MAV_TYPE_FIXED_WING);
        assert_eq!(hb.1.autopilot, MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA);
        assert_eq!((hb.1.custom_mode, hb.1.base_mode.bits()), (12, 217));
    }
    // Each asks for a different parameter and gets its own answer.
    for (c, name) in [(&c1, "WP_RADIUS"), (&c2, "GUID_TIMEOUT")] {
        let h = MavHeader {
            system_id: 255,
            component_id: 190,
            sequence: 0,
        };
        c.send(
            &h,
            &MavMessage::PARAM_REQUEST_READ(PARAM_REQUEST_READ_DATA {
                param_index: -1,
                target_system: 1,
                target_component: 1,
                param_id: name.into(),
            }),
        )
        .await
        .unwrap();
    }
    for (c, name, v) in [(&c1, "WP_RADIUS", 30.0), (&c2, "GUID_TIMEOUT", 3.0)] {
        let got = tokio::time::timeout(Duration::from_secs(2), async {
            loop {
                if let Ok((_, MavMessage::PARAM_VALUE(p))) = c.recv().await {
                    return p;
                }
            }
        })
        .await
        .expect("PARAM_VALUE");
        assert_eq!((got.param_id.to_str().unwrap(), got.param_value), (name, v));
    }
}

#[tokio::test]
async fn set_mode_guided_and_arming_are_acked_and_reflected_in_heartbeat() {
    let (a, _stop) = start(lockstep_config()).await;
    let mut c = Client::new(a.udpin[0]).await;
    assert_eq!(c.heartbeat().await.custom_mode, 12);
    c.set_mode(15).await;
    let hb = c.heartbeat().await;
    assert_eq!((hb.custom_mode, hb.base_mode.bits()), (15, 217));
    let (r, _) = c
        .cmd(
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            [0.0, 21196.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        )
        .await;
    assert_eq!(r, MavResult::MAV_RESULT_ACCEPTED);
    assert_eq!(c.heartbeat().await.base_mode.bits(), 81);
    let (r, _) = c
        .cmd(
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        )
        .await;
    assert_eq!(r, MavResult::MAV_RESULT_ACCEPTED);
    let hb = c.heartbeat().await;
    assert_eq!((hb.custom_mode, hb.base_mode.bits()), (15, 217));
    // Unknown mode numbers fail; NaN is denied; USER_2 with k = 0 is denied.
    let (r, _) = c
        .cmd(
            MavCmd::MAV_CMD_DO_SET_MODE,
            [1.0, 99.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        )
        .await;
    assert_eq!(r, MavResult::MAV_RESULT_FAILED);
    let (r, _) = c
        .cmd(
            MavCmd::MAV_CMD_DO_SET_MODE,
            [1.0, f32::NAN, 0.0, 0.0, 0.0, 0.0, 0.0],
        )
        .await;
    assert_eq!(r, MavResult::MAV_RESULT_DENIED);
    let (r, _) = c.cmd(CMD_ADVANCE, [0.0; 7]).await;
    assert_eq!(r, MavResult::MAV_RESULT_DENIED);
}

#[tokio::test]
async fn lockstep_n_setpoints_are_n_steps_of_500_ms() {
    let (a, _stop) = start(lockstep_config()).await;
    let mut c = Client::new(a.udpin[0]).await;
    c.set_mode(15).await;
    let t0 = gpi(&c.advance(1).await).time_boot_ms;
    for k in 1..=20u32 {
        let d = c.step(10.0).await;
        let ids: Vec<u32> = d.iter().map(mavlink::Message::message_id).collect();
        assert_eq!(ids, BURST_IDS.to_vec(), "exactly one burst per setpoint");
        assert_eq!(gpi(&d).time_boot_ms, t0 + 500 * k);
    }
}

#[tokio::test]
async fn two_resets_with_the_same_seed_give_identical_telemetry() {
    let (a, _stop) = start(lockstep_config()).await;
    let mut c = Client::new(a.udpin[0]).await;
    let mut runs = Vec::new();
    for _ in 0..2 {
        let d = c.reset(424_242, false).await;
        assert!(texts(&d).contains("Episode reset: seed 424242"));
        let mut seen: Vec<MavMessage> = d
            .iter()
            .filter(|m| !matches!(m, MavMessage::STATUSTEXT(_) | MavMessage::COMMAND_ACK(_)))
            .map(strip_time)
            .collect();
        c.set_mode(15).await;
        for k in 0..40 {
            let roll = ((k * 13) % 60) as f64 - 30.0;
            seen.extend(c.step(roll).await.iter().map(strip_time));
        }
        runs.push(seen);
    }
    assert_eq!(runs[0].len(), 8 * 41);
    assert_eq!(runs[0], runs[1]);
}

#[tokio::test]
async fn a_held_bank_turns_at_eta_g_tan_bank_over_v() {
    let (a, _stop) = start(lockstep_config()).await;
    let mut c = Client::new(a.udpin[0]).await;
    c.set_param("SIM_ETA_TURN", 0.74).await;
    c.reset(SEED, false).await;
    c.set_mode(15).await;
    let bank = 30.0f64;
    for _ in 0..10 {
        c.step(bank).await; // 5 s = 7 tau: the lag has settled
    }
    let course = |d: &[MavMessage]| {
        let g = gpi(d);
        (g.vy as f64).atan2(g.vx as f64)
    };
    let d0 = c.step(bank).await;
    let v = d0
        .iter()
        .find_map(|m| match m {
            MavMessage::VFR_HUD(h) => Some(h.airspeed as f64),
            _ => None,
        })
        .unwrap();
    let mut total = 0.0;
    let mut last = course(&d0);
    for _ in 0..8 {
        let c1 = course(&c.step(bank).await);
        total += skydrop_sitl::geo::wrap_pi(c1 - last);
        last = c1;
    }
    let rate = total / 4.0;
    let expect = 0.74 * 9.80665 * bank.to_radians().tan() / v;
    assert!((rate / expect - 1.0).abs() < 0.02, "{rate} vs {expect}");
}

#[tokio::test]
async fn guided_setpoint_times_out_to_a_loiter_about_the_guided_point() {
    let (a, _stop) = start(lockstep_config()).await;
    let mut c = Client::new(a.udpin[0]).await;
    c.set_mode(15).await;
    let o = Origin::default();
    for _ in 0..4 {
        c.step(0.0).await; // roll out of the loiter
    }
    let d = c.step(0.0).await; // straight and level; the last setpoint, at t0 - 0.5 s
    let p0 = gpi(&d);
    c.advance(100).await; // 2.5 s after the setpoint: still straight
    let d = c.advance(25).await; // 3.0 s after it: dropped at the last substep
    let p3 = gpi(&d);
    let a0 = ned(&o, p0.lat, p0.lon);
    let a3 = ned(&o, p3.lat, p3.lon);
    let v = (p0.vx as f64).hypot(p0.vy as f64) / 100.0;
    let run = (a3[0] - a0[0]).hypot(a3[1] - a0[1]);
    assert!(
        (run - 2.5 * v).abs() < 0.5,
        "straight until the timeout: {run} vs {}",
        2.5 * v
    );
    let r = skydrop_sitl::fc::default_loiter_radius(&Preset::Small.config());
    let mut far: f64 = 0.0;
    let mut banked = false;
    for _ in 0..240 {
        let d = c.advance(25).await;
        let g = gpi(&d);
        let p = ned(&o, g.lat, g.lon);
        far = far.max((p[0] - a3[0]).hypot(p[1] - a3[1]));
        banked |= d
            .iter()
            .any(|m| matches!(m, MavMessage::ATTITUDE(at) if at.roll.abs() > 0.2));
    }
    assert!(banked, "circling after the timeout");
    assert!(far < 2.5 * r, "stays about the guided point: {far} m");
}

#[tokio::test]
async fn gripper_release_reports_the_modelled_impact_not_before_the_fall_time() {
    let (a, _stop) = start(lockstep_config()).await;
    let mut c = Client::new(a.udpin[0]).await;
    c.set_mode(15).await;
    let o = Origin::default();
    let mission = c.download(MavMissionType::MAV_MISSION_TYPE_MISSION).await;
    assert_eq!(mission.len(), 2);
    assert_eq!(mission[1].command, MavCmd::MAV_CMD_NAV_WAYPOINT);
    let tgt = ned(&o, mission[1].x, mission[1].y);
    let d = c.step(0.0).await;
    let g = gpi(&d);
    let p = ned(&o, g.lat, g.lon);
    let h = g.relative_alt as f64 / 1000.0;
    let expect = payload::fall(
        FallState {
            pos: [p[0], p[1], -h],
            vel: [g.vx as f64 / 100.0, g.vy as f64 / 100.0, 0.0],
        },
        [0.0, 0.0],
        &Preset::Small.config().payload,
        o.geo.alt_m,
        None,
    );
    let (r, d) = c
        .cmd(
            MavCmd::MAV_CMD_DO_GRIPPER,
            [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        )
        .await;
    assert_eq!(r, MavResult::MAV_RESULT_ACCEPTED);
    assert_eq!(texts(&d), "Gripper load releasingGripper load released");
    let t_rel = g.time_boot_ms as f64;
    let fall_ms = expect.fall_time_s * 1000.0;
    let mut prev_t = t_rel;
    for _ in 0..1000 {
        let d = c.advance(1).await;
        let t = gpi(&d).time_boot_ms as f64;
        let txt = texts(&d);
        if txt.contains("impact") {
            assert!(t - t_rel >= fall_ms, "not before the fall time");
            assert!(prev_t - t_rel < fall_ms, "at ground contact");
            let nv = |name: &str| {
                d.iter()
                    .find_map(|m| match m {
                        MavMessage::NAMED_VALUE_FLOAT(n) if n.name.to_str().unwrap() == name => {
                            Some(n.value as f64)
                        }
                        _ => None,
                    })
                    .unwrap()
            };
            let (en, ee) = (expect.n - tgt[0], expect.e - tgt[1]);
            assert!(
                (nv("IMPACT_N") - en).abs() < 1.0 && (nv("IMPACT_E") - ee).abs() < 1.0,
                "{} {} vs {en} {ee}",
                nv("IMPACT_N"),
                nv("IMPACT_E")
            );
            assert!((nv("IMPACT_ERR") - en.hypot(ee)).abs() < 1.0);
            assert!(
                txt.starts_with(&format!(
                    "Payload impact: {:.1} m from target",
                    nv("IMPACT_ERR")
                )),
                "{txt}"
            );
            return;
        }
        prev_t = t;
    }
    panic!("no impact report");
}

#[tokio::test]
async fn auto_reaches_the_target_and_rtl_loiters_near_home() {
    let (a, _stop) = start(lockstep_config()).await;
    let mut c = Client::new(a.udpin[0]).await;
    let o = Origin::default();
    let m = c.download(MavMissionType::MAV_MISSION_TYPE_MISSION).await;
    let tgt = ned(&o, m[1].x, m[1].y);
    c.set_mode(10).await;
    let mut best = f64::INFINITY;
    let mut reached = false;
    for _ in 0..800 {
        let d = c.advance(25).await;
        let g = gpi(&d);
        let p = ned(&o, g.lat, g.lon);
        best = best.min((p[0] - tgt[0]).hypot(p[1] - tgt[1]));
        reached |= d
            .iter()
            .any(|m| matches!(m, MavMessage::MISSION_ITEM_REACHED(r) if r.seq == 1));
        if reached && best < 50.0 {
            break;
        }
    }
    assert!(
        best < 50.0 && reached,
        "closest {best} m, reached {reached}"
    );
    // RTL from an aiming start (near the target, km from home).
    c.reset(SEED, true).await;
    c.set_mode(11).await;
    c.advance(350 * 50).await;
    let mut worst: f64 = 0.0;
    for _ in 0..120 {
        let g = gpi(&c.advance(25).await);
        let p = ned(&o, g.lat, g.lon);
        worst = worst.max(p[0].hypot(p[1]));
    }
    assert!(worst < 200.0, "RTL loiter within 200 m of home: {worst}");
}

#[tokio::test]
async fn fence_download_matches_the_threats_and_an_upload_round_trips_verbatim() {
    let (a, _stop) = start(lockstep_config()).await;
    let mut c = Client::new(a.udpin[0]).await;
    let o = Origin::default();
    let fence = c.download(MavMissionType::MAV_MISSION_TYPE_FENCE).await;
    let sc = FcConfig::new(Preset::Small).generate(SEED as u64, StartKind::Guidance);
    assert_eq!(fence.len(), sc.threats.len());
    for (it, t) in fence.iter().zip(&sc.threats) {
        assert_eq!(it.command, MavCmd::MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION);
        assert_eq!((it.frame, it.z), (MavFrame::MAV_FRAME_GLOBAL, 0.0));
        let p = ned(&o, it.x, it.y);
        assert!((p[0] - t.n).hypot(p[1] - t.e) < 1.0);
        assert_eq!(it.param1, t.radius_m as f32);
    }
    // Upload two zones the way ArduPlane asks for them (MISSION_REQUEST), answer with INT items.
    let ty = MavMissionType::MAV_MISSION_TYPE_FENCE;
    let mk = |seq: u16, dn: i32, r: f32| MISSION_ITEM_INT_DATA {
        param1: r,
        x: -353_632_610 + dn,
        y: 1_491_652_300,
        seq,
        command: MavCmd::MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION,
        target_system: 1,
        target_component: 1,
        frame: MavFrame::MAV_FRAME_GLOBAL,
        mission_type: ty,
        ..Default::default()
    };
    let up = vec![mk(0, 20_000, 123.5), mk(1, -40_000, 250.25)];
    c.send(&MavMessage::MISSION_COUNT(MISSION_COUNT_DATA {
        count: 2,
        target_system: 1,
        target_component: 1,
        mission_type: ty,
        opaque_id: 0,
    }))
    .await;
    let mut done = false;
    for _ in 0..10 {
        let d = c
            .datagram(Duration::from_secs(2))
            .await
            .expect("request or ack");
        for m in d {
            match m {
                MavMessage::MISSION_REQUEST(r) => {
                    c.send(&MavMessage::MISSION_ITEM_INT(up[r.seq as usize].clone()))
                        .await
                }
                MavMessage::MISSION_REQUEST_INT(r) => {
                    c.send(&MavMessage::MISSION_ITEM_INT(up[r.seq as usize].clone()))
                        .await
                }
                MavMessage::MISSION_ACK(a) => {
                    assert_eq!(a.mavtype, MavMissionResult::MAV_MISSION_ACCEPTED);
                    done = true;
                }
                _ => {}
            }
        }
        if done {
            break;
        }
    }
    assert!(done, "upload acked");
    let back = c.download(ty).await;
    assert_eq!(back.len(), 2);
    for (b, u) in back.iter().zip(&up) {
        let mut b = b.clone();
        b.target_system = u.target_system;
        b.target_component = u.target_component;
        assert_eq!(&b, u);
    }
}

#[tokio::test]
async fn garbage_never_stalls_the_server() {
    let (a, _stop) = start(lockstep_config()).await;
    let mut c = Client::new(a.udpin[0]).await;
    let mut x: u64 = 0x9E37_79B9_7F4A_7C15;
    let mut rnd = move || {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        x
    };
    // A valid frame to truncate and corrupt.
    let mut good = Vec::new();
    mavlink::write_v2_msg(
        &mut good,
        MavHeader::default(),
        &MavMessage::PARAM_REQUEST_READ(PARAM_REQUEST_READ_DATA {
            param_index: 0,
            target_system: 1,
            target_component: 1,
            param_id: "".into(),
        }),
    )
    .unwrap();
    for i in 0..10_000u32 {
        let mut d: Vec<u8> = match i % 4 {
            0 => (0..(rnd() % 300) as usize).map(|_| rnd() as u8).collect(),
            1 => {
                let mut v = vec![0xFD];
                v.extend((0..(rnd() % 280) as usize).map(|_| rnd() as u8));
                v
            }
            2 => good[..(rnd() as usize % good.len())].to_vec(),
            _ => {
                let mut v = good.clone();
                let k = 10 + rnd() as usize % (v.len() - 10);
                v[k] ^= 0x5A; // bad CRC (or a bad payload byte)
                v[5] = (rnd() % 250) as u8 + 1; // unknown or mismatched message id
                v
            }
        };
        if d.is_empty() {
            d.push(0);
        }
        c.sock.send_to(&d, c.to).await.unwrap();
        if i % 200 == 0 {
            tokio::time::sleep(Duration::from_millis(1)).await;
        }
    }
    let mut ok = false;
    for _ in 0..3 {
        c.send(&MavMessage::PARAM_REQUEST_READ(PARAM_REQUEST_READ_DATA {
            param_index: -1,
            target_system: 1,
            target_component: 1,
            param_id: "ROLL_LIMIT_DEG".into(),
        }))
        .await;
        if c.until(Duration::from_secs(2), |m| match m {
            MavMessage::PARAM_VALUE(p) if p.param_id.to_str().unwrap() == "ROLL_LIMIT_DEG" => {
                Some(p.param_value)
            }
            _ => None,
        })
        .await
            == Some(45.0)
        {
            ok = true;
            break;
        }
    }
    assert!(
        ok,
        "PARAM_REQUEST_READ answered after 10,000 garbage datagrams"
    );
}

#[tokio::test]
async fn with_signing_unsigned_commands_are_ignored_and_signed_ones_obeyed() {
    let key = [7u8; 32];
    let mut cfg = lockstep_config();
    cfg.signing_key = Some(key);
    let (a, _stop) = start(cfg).await;
    let mut plain = Client::new(a.udpin[0]).await;
    plain
        .send(&MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
            param1: 1.0,
            param2: 15.0,
            command: MavCmd::MAV_CMD_DO_SET_MODE,
            target_system: 1,
            target_component: 1,
            ..Default::default()
        }))
        .await;
    assert!(
        plain.datagram(Duration::from_millis(700)).await.is_none(),
        "an unsigned command gets nothing back"
    );
    let mut signed = Client::new(a.udpin[0]).await;
    signed.sign = Some(SigningData::from_config(SigningConfig::new(
        key, 1, true, false,
    )));
    signed.verify = Some(SigningData::from_config(SigningConfig::new(
        key, 1, false, false,
    )));
    // Signed replies pass the verifying reader (unsigned ones would be dropped by it).
    assert_eq!(
        signed.heartbeat().await.custom_mode,
        12,
        "still LOITER: the unsigned command was ignored"
    );
    signed.set_mode(15).await;
    assert_eq!(signed.heartbeat().await.custom_mode, 15);
}

/// A COMMAND_LONG (msg 76, CRC_EXTRA 152) or COMMAND_INT (75, 158) frame for a command id the
/// dialect cannot hold: serialised by the crate with a placeholder id, the real id patched in
/// at payload bytes 28..30 and the CRC recomputed.
fn raw_command_frame(int: bool, command: u16) -> Vec<u8> {
    let h = MavHeader {
        system_id: 255,
        component_id: 190,
        sequence: 0,
    };
    let m = if int {
        MavMessage::COMMAND_INT(COMMAND_INT_DATA {
            command: MavCmd::MAV_CMD_USER_1,
            target_system: 1,
            target_component: 1,
            ..Default::default()
        })
    } else {
        MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
            command: MavCmd::MAV_CMD_USER_1,
            target_system: 1,
            target_component: 1,
            ..Default::default()
        })
    };
    let mut raw = mavlink::MAVLinkV2MessageRaw::new();
    raw.serialize_message(h, &m);
    let len = raw.payload_length() as usize;
    let b = raw.as_mut_slice();
    b[10 + 28..10 + 30].copy_from_slice(&command.to_le_bytes());
    let crc = mavlink::calculate_crc(&b[1..10 + len], if int { 158 } else { 152 });
    b[10 + len..12 + len].copy_from_slice(&crc.to_le_bytes());
    raw.raw_bytes().to_vec()
}

/// The (command, result) of every COMMAND_ACK in `bytes`, read raw (the id may be outside the
/// dialect).
fn raw_acks(bytes: &[u8]) -> Vec<(u16, u8)> {
    let mut r = MavlinkReader::with_capacity(0, bytes);
    let mut v = Vec::new();
    loop {
        match r.read_any_raw_message_signed::<MavMessage>(None) {
            Ok(raw) if raw.message_id() == 77 => {
                let p = raw.payload();
                v.push((
                    u16::from_le_bytes([p[0], p[1]]),
                    p.get(2).copied().unwrap_or(0),
                ));
            }
            Ok(_) | Err(MessageReadError::Parse(_)) => continue,
            Err(MessageReadError::Io(_)) => break,
        }
    }
    v
}

#[tokio::test]
async fn an_unknown_command_id_is_answered_unsupported_over_udp_and_tcp() {
    let mut cfg = lockstep_config();
    cfg.tcp = vec!["127.0.0.1:0".parse().unwrap()];
    let (addrs, _stop) = start(cfg).await;
    // UDP: COMMAND_LONG and COMMAND_INT 31999 each get COMMAND_ACK 31999 UNSUPPORTED (3), as
    // ArduPlane answers.
    let sock = UdpSocket::bind("127.0.0.1:0").await.unwrap();
    for int in [false, true] {
        sock.send_to(&raw_command_frame(int, 31999), addrs.udpin[0])
            .await
            .unwrap();
        let mut got = Vec::new();
        let end = tokio::time::Instant::now() + Duration::from_secs(3);
        while got.is_empty() && tokio::time::Instant::now() < end {
            let mut buf = vec![0u8; 65536];
            if let Ok(Ok((n, _))) =
                tokio::time::timeout(Duration::from_millis(500), sock.recv_from(&mut buf)).await
            {
                got = raw_acks(&buf[..n]);
            }
        }
        assert_eq!(
            got,
            vec![(31999, 3)],
            "COMMAND_{}",
            if int { "INT" } else { "LONG" }
        );
    }
    // TCP, the frame split in two writes.
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let mut tcp = tokio::net::TcpStream::connect(addrs.tcp[0]).await.unwrap();
    let f = raw_command_frame(false, 31999);
    tcp.write_all(&f[..7]).await.unwrap();
    tokio::time::sleep(Duration::from_millis(50)).await;
    tcp.write_all(&f[7..]).await.unwrap();
    let mut all = Vec::new();
    let end = tokio::time::Instant::now() + Duration::from_secs(3);
    while tokio::time::Instant::now() < end {
        let mut buf = vec![0u8; 4096];
        if let Ok(Ok(n)) =
            tokio::time::timeout(Duration::from_millis(300), tcp.read(&mut buf)).await
        {
            all.extend_from_slice(&buf[..n]);
            if raw_acks(&all).contains(&(31999, 3)) {
                break;
            }
        }
    }
    assert!(raw_acks(&all).contains(&(31999, 3)), "no ack over TCP");
    // A command addressed to another system is not answered.
    let mut other = raw_command_frame(false, 31999);
    other[10 + 30] = 42;
    let len = other[1] as usize;
    let crc = mavlink::calculate_crc(&other[1..10 + len], 152);
    other[10 + len..12 + len].copy_from_slice(&crc.to_le_bytes());
    sock.send_to(&other, addrs.udpin[0]).await.unwrap();
    let mut buf = vec![0u8; 65536];
    if let Ok(Ok((n, _))) =
        tokio::time::timeout(Duration::from_millis(500), sock.recv_from(&mut buf)).await
    {
        assert!(
            raw_acks(&buf[..n]).is_empty(),
            "answered a command for system 42"
        );
    }
}

/// The skydrop-sitl binary in lockstep on a free loopback UDP port with `args` (TCP on port 0:
/// the default 5760 may be held by another test): the guard that kills it, and a client.
async fn lockstep_binary(args: &[&str]) -> (KillOnDrop, Client) {
    let port = {
        let s = std::net::UdpSocket::bind("127.0.0.1:0").expect("bind");
        s.local_addr().expect("addr").port()
    };
    let child = std::process::Command::new(env!("CARGO_BIN_EXE_skydrop-sitl"))
        .args(["--preset", "small", "--lockstep", "--udpin"])
        .arg(format!("127.0.0.1:{port}"))
        .args(["--tcp", "127.0.0.1:0"])
        .args(args)
        .env("RUST_LOG", "warn")
        .stdout(std::process::Stdio::null())
        .spawn()
        .expect("start skydrop-sitl");
    let c = Client::new(format!("127.0.0.1:{port}").parse().unwrap()).await;
    (KillOnDrop(child), c)
}

/// `skydrop-sitl`'s envelope flags reach the vehicle: its SIM_* parameters say so.
#[tokio::test]
async fn the_binarys_envelope_flags_set_the_sim_parameters() {
    let (_guard, mut c) = lockstep_binary(&[
        "--latency-ms",
        "100",
        "--gust-std",
        "0.5",
        "--eta-turn",
        "0.8",
        "--wind-speed",
        "3,6",
    ])
    .await;
    let mut got = Vec::new();
    for name in [
        "SIM_LATENCY_MS",
        "SIM_GUST_STD",
        "SIM_ETA_TURN",
        "SIM_WSPD_MIN",
        "SIM_WSPD_MAX",
    ] {
        got.push(c.param_retrying(name).await.expect(name));
    }
    assert_eq!(got, vec![100.0, 0.5, 0.8, 3.0, 6.0]);
}

impl Client {
    /// Reads parameter `name`, asking again until it answers (a binary that may still be
    /// binding): its value, or None after 50 tries of 200 ms.
    async fn param_retrying(&mut self, name: &str) -> Option<f32> {
        let ask = MavMessage::PARAM_REQUEST_READ(PARAM_REQUEST_READ_DATA {
            param_index: -1,
            target_system: 1,
            target_component: 1,
            param_id: name.into(),
        });
        for _ in 0..50 {
            self.send(&ask).await;
            let v = self
                .until(Duration::from_millis(200), |m| match m {
                    MavMessage::PARAM_VALUE(p) if p.param_id.to_str().unwrap_or("") == name => {
                        Some(p.param_value)
                    }
                    _ => None,
                })
                .await;
            if v.is_some() {
                return v;
            }
        }
        None
    }

    /// Sends a TIMESYNC request (tc1 = 0) carrying `ts1`.
    async fn timesync(&mut self, ts1: i64) {
        self.send(&MavMessage::TIMESYNC(TIMESYNC_DATA {
            tc1: 0,
            ts1,
            target_system: 0,
            target_component: 0,
        }))
        .await;
    }
}

fn timesync_in(d: &[MavMessage]) -> Option<TIMESYNC_DATA> {
    d.iter().find_map(|m| match m {
        MavMessage::TIMESYNC(t) => Some(t.clone()),
        _ => None,
    })
}

/// MAVLink FTP over UDP: a GCS's `@PARAM/param.pck` open is NAKed FileNotFound at once (a
/// lockstep vehicle, not stepped: the answer does not wait for the vehicle's time), addressed
/// to the requester; a request for another system is not answered.
#[tokio::test]
async fn an_ftp_request_is_naked_at_once_so_a_gcs_falls_back_to_the_parameter_protocol() {
    let (addrs, _stop) = start(lockstep_config()).await;
    let mut c = Client::new(addrs.udpin[0]).await;
    let ftp = |target_system: u8, seq: u16| {
        let mut payload = [0u8; 251];
        payload[..2].copy_from_slice(&seq.to_le_bytes());
        payload[3] = skydrop_sitl::fc::ftp::op::OPEN_FILE_RO;
        let path = b"@PARAM/param.pck";
        payload[4] = path.len() as u8;
        payload[12..12 + path.len()].copy_from_slice(path);
        MavMessage::FILE_TRANSFER_PROTOCOL(FILE_TRANSFER_PROTOCOL_DATA {
            target_network: 0,
            target_system,
            target_component: 0,
            payload,
        })
    };
    let answer = |m: &MavMessage| match m {
        MavMessage::FILE_TRANSFER_PROTOCOL(f) => Some(f.clone()),
        _ => None,
    };
    c.send(&ftp(42, 9)).await;
    assert!(
        c.until(Duration::from_millis(300), answer).await.is_none(),
        "another system's request"
    );
    c.send(&ftp(1, 9)).await;
    let f = c
        .until(Duration::from_secs(1), answer)
        .await
        .expect("an FTP answer");
    assert_eq!((f.target_system, f.target_component), (255, 190));
    assert_eq!(u16::from_le_bytes([f.payload[0], f.payload[1]]), 10);
    assert_eq!(f.payload[3], skydrop_sitl::fc::ftp::op::NAK);
    assert_eq!(f.payload[5], skydrop_sitl::fc::ftp::op::OPEN_FILE_RO);
    assert_eq!(f.payload[12], skydrop_sitl::fc::ftp::err::FILE_NOT_FOUND);
}

/// TIMESYNC over UDP as ArduPilot answers it: ts1 echoed, tc1 = the vehicle time in ns, the
/// requester as target; with SIM_LATENCY_MS the answer comes 2 L later, from the stepping.
#[tokio::test]
async fn a_timesync_request_over_udp_is_answered_with_ts1_echoed() {
    let (addrs, _stop) = start(lockstep_config()).await;
    let mut c = Client::new(addrs.udpin[0]).await;
    c.advance(5).await; // vehicle time 100 ms
    c.timesync(0x0123_4567_89ab_cdef).await;
    let t = c
        .until(Duration::from_secs(2), |m| match m {
            MavMessage::TIMESYNC(t) => Some(t.clone()),
            _ => None,
        })
        .await
        .expect("TIMESYNC answered");
    assert_eq!(t.ts1, 0x0123_4567_89ab_cdef);
    assert_eq!(t.tc1, 100_000_000, "5 substeps of 20 ms, in ns");
    assert_eq!((t.target_system, t.target_component), (255, 190));

    // L = 100 ms: processed 5 substeps after arrival, sent 5 after that, by the advance
    // that reaches it (routed to where the requester was last heard).
    let mut cfg = lockstep_config();
    cfg.fc.sim.latency_ms = 100.0;
    cfg.scenario = cfg.fc.generate(SEED as u64, StartKind::Guidance);
    let (addrs, _stop) = start(cfg).await;
    let mut c = Client::new(addrs.udpin[0]).await;
    c.advance(3).await; // 60 ms
    c.timesync(77).await;
    let d = c.advance(9).await;
    assert_eq!(timesync_in(&d), None, "not before 2 L");
    let d = c.advance(1).await;
    let t = timesync_in(&d).expect("answered at 2 L");
    assert_eq!((t.ts1, t.tc1), (77, 160_000_000));
    assert_eq!((t.target_system, t.target_component), (255, 190));
}

/// `skydrop-sitl --latency-jitter-ms J` sets SIM_LAT_JITTER.
#[tokio::test]
async fn the_binarys_jitter_flag_sets_sim_lat_jitter() {
    let (_guard, mut c) =
        lockstep_binary(&["--latency-ms", "100", "--latency-jitter-ms", "40"]).await;
    let v = c.param_retrying("SIM_LAT_JITTER").await;
    assert_eq!(v, Some(40.0));
}

/// The air velocity (N, E) of the WIND in `d` (MAVLink's WIND says where it blows from).
fn wind_in(d: &[MavMessage]) -> [f64; 2] {
    let w = d
        .iter()
        .find_map(|m| match m {
            MavMessage::WIND(w) => Some(w.clone()),
            _ => None,
        })
        .expect("WIND in the burst");
    skydrop_sitl::fc::params::wind_ne_from(w.speed as f64, w.direction as f64)
}

/// A realistic SITL (SIM_SENSORS 1) over UDP: its WIND starts at the configured estimate and
/// converges to the true wind as ArduPlane's does; VFR_HUD's airspeed reads 3% low.
#[tokio::test]
async fn a_realistic_sitls_wind_starts_wrong_and_converges_to_the_truth() {
    let mut cfg = lockstep_config();
    cfg.fc.sim.wind_ne_m_s = [0.0, 5.0];
    cfg.fc.sim.sensors = skydrop_sitl::sensors::SensorModel::Realistic;
    cfg.fc.sim.wind_est_start_ne_m_s = [1.3, 0.0];
    cfg.fc.sim.wind_est_noise_m_s = 0.0;
    cfg.fc.sim.airspeed_noise_m_s = 0.0;
    // The numbers of the hand computation below (the defaults are ArduPlane's: tau 10 s, a
    // 0.033 heading bias, the airspeed 0.936 x).
    cfg.fc.sim.wind_est_tau_s = 60.0;
    cfg.fc.sim.wind_est_heading_bias = 0.0;
    cfg.fc.sim.airspeed_scale = 0.97;
    cfg.scenario = cfg.fc.generate(SEED as u64, StartKind::Guidance);
    let v = cfg.scenario.airspeed_m_s;
    let (a, _stop) = start(cfg).await;
    let mut c = Client::new(a.udpin[0]).await;
    c.set_mode(5).await; // FBWA: wings level, straight flight
    let d = c.advance(1).await;
    let w = wind_in(&d);
    assert!((w[0] - 1.3).abs() < 0.01 && w[1].abs() < 0.01, "{w:?}");
    let hud = |d: &[MavMessage]| {
        d.iter()
            .find_map(|m| match m {
                MavMessage::VFR_HUD(h) => Some(h.airspeed as f64),
                _ => None,
            })
            .expect("VFR_HUD in the burst")
    };
    assert!((hud(&d) - 0.97 * v).abs() < 1e-3, "{} vs {v}", hud(&d));
    // One tau (60 s) of straight flight: e^-1 of the start's error is left,
    // (1.3 e^-1, 5 (1 - e^-1)) = (0.478, 3.161).
    let w = wind_in(&c.advance(2999).await);
    assert!(
        (w[0] - 0.478).abs() < 0.01 && (w[1] - 3.161).abs() < 0.01,
        "{w:?}"
    );
    // Ten tau: there.
    let w = wind_in(&c.advance(27_000).await);
    assert!(w[0].abs() < 0.01 && (w[1] - 5.0).abs() < 0.01, "{w:?}");
}

/// `skydrop-sitl`'s sensor and wind-shift flags reach the vehicle's SIM_* parameters.
#[tokio::test]
async fn the_binarys_sensor_and_wind_shift_flags_set_their_parameters() {
    let (_guard, mut c) = lockstep_binary(&[
        "--sensors",
        "realistic",
        "--wind-est-start",
        "1.5,-0.5",
        "--wind-est-tau",
        "45",
        "--wind-shift",
        "-2,3",
        "--wind-shift-at",
        "20",
        "--wind-shift-over",
        "10",
    ])
    .await;
    let mut got = Vec::new();
    for name in [
        "SIM_SENSORS",
        "SIM_WEST_N0",
        "SIM_WEST_E0",
        "SIM_WEST_TAU",
        "SIM_WSHIFT_EN",
        "SIM_WSHIFT_N",
        "SIM_WSHIFT_E",
        "SIM_WSHIFT_AT",
        "SIM_WSHIFT_T",
    ] {
        got.push(c.param_retrying(name).await.expect(name));
    }
    assert_eq!(got, vec![1.0, 1.5, -0.5, 45.0, 1.0, -2.0, 3.0, 20.0, 10.0]);
}
