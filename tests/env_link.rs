//! The offline env and the link env against an in-process lockstep SITL give bit-identical
//! observations, rewards and flags for the same seeds and actions, and the link env really
//! goes over the socket: a counting UDP relay sits between them, and once the SITL is
//! stopped, stepping fails.

use skydrop::env::{EnvConfig, LinkEnv, OfflineEnv};
use skydrop::mdp::{RewardParams, Task};
use skydrop_sitl::preset::Preset;
use skydrop_sitl::scenario::SimParams;
use std::net::{SocketAddr, UdpSocket};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

/// MAVLink id of SET_ATTITUDE_TARGET.
const SET_ATTITUDE_TARGET: u32 = 82;

/// A UDP relay client <-> SITL that counts the SET_ATTITUDE_TARGET frames the client sends.
struct Relay {
    addr: SocketAddr,
    setpoints: Arc<AtomicU64>,
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Relay {
    fn start(sitl: SocketAddr) -> Relay {
        let sock = UdpSocket::bind("127.0.0.1:0").expect("bind relay");
        sock.set_read_timeout(Some(Duration::from_millis(20)))
            .expect("timeout");
        let addr = sock.local_addr().expect("addr");
        let setpoints = Arc::new(AtomicU64::new(0));
        let stop = Arc::new(AtomicBool::new(false));
        let (sp, st) = (setpoints.clone(), stop.clone());
        let thread = std::thread::spawn(move || {
            let mut buf = [0u8; 65536];
            let mut client: Option<SocketAddr> = None;
            while !st.load(Ordering::Relaxed) {
                let Ok((n, from)) = sock.recv_from(&mut buf) else {
                    continue;
                };
                if from == sitl {
                    if let Some(c) = client {
                        let _ = sock.send_to(&buf[..n], c);
                    }
                } else {
                    client = Some(from);
                    sp.fetch_add(
                        count_frames(&buf[..n], SET_ATTITUDE_TARGET),
                        Ordering::Relaxed,
                    );
                    let _ = sock.send_to(&buf[..n], sitl);
                }
            }
        });
        Relay {
            addr,
            setpoints,
            stop,
            thread: Some(thread),
        }
    }
}

impl Drop for Relay {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// Counts MAVLink 2 frames of message `id` in a datagram (header: 0xFD, len, incompat,
/// compat, seq, sysid, compid, msgid[3]; then payload, CRC[2], signature[13] if signed).
fn count_frames(mut b: &[u8], id: u32) -> u64 {
    let mut n = 0;
    while b.len() >= 12 && b[0] == 0xFD {
        let len = b[1] as usize;
        let signed = b[2] & 1 == 1;
        let msgid = u32::from(b[7]) | u32::from(b[8]) << 8 | u32::from(b[9]) << 16;
        if msgid == id {
            n += 1;
        }
        let total = 10 + len + 2 + if signed { 13 } else { 0 };
        if total > b.len() {
            break;
        }
        b = &b[total..];
    }
    n
}

#[test]
fn offline_and_link_are_bit_identical_and_the_link_is_real() {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()
        .expect("runtime");
    let sitl = rt
        .block_on(skydrop::demo::start_sitl(
            Preset::Small,
            SimParams::default(),
            0,
        ))
        .expect("sitl");
    let sitl_addr: SocketAddr = sitl
        .conn
        .strip_prefix("udpout:")
        .expect("udpout")
        .parse()
        .expect("addr");
    let relay = Relay::start(sitl_addr);
    let mut steps_total = 0u64;
    let mut sent = 0u64;
    for task in [Task::Guidance, Task::Aiming] {
        let cfg = EnvConfig::new(Preset::Small, task, RewardParams::default());
        let mut off = OfflineEnv::offline(cfg.clone());
        let mut link = LinkEnv::link(&format!("udpout:{}", relay.addr), cfg).expect("link env");
        for seed in [3u32, 11, 4242] {
            let o1 = off.reset(seed).expect("offline reset").to_vec();
            let o2 = link.reset(seed).expect("link reset").to_vec();
            assert_eq!(o1, o2, "{task:?} seed {seed}: first observation");
            // A fixed action sequence, long enough for aiming episodes to end (release).
            for i in 0..150u32 {
                let a = (0.7 * (i as f32 * 0.13).sin()).clamp(-1.0, 1.0);
                let s1 = off.step(a).expect("offline step");
                let s2 = link.step(a).expect("link step");
                steps_total += 1;
                assert_eq!(s1, s2, "{task:?} seed {seed} step {i}");
                assert_eq!(off.obs(), link.obs(), "{task:?} seed {seed} step {i}");
                assert_eq!(s1.reward.to_bits(), s2.reward.to_bits());
                if s1.terminated || s1.truncated {
                    break;
                }
            }
        }
        sent += link.port.setpoints_sent;
    }
    // Every step sent one setpoint, and every one crossed the relay.
    std::thread::sleep(Duration::from_millis(50));
    assert_eq!(sent, steps_total);
    assert_eq!(relay.setpoints.load(Ordering::Relaxed), steps_total);
    assert!(steps_total > 100);

    // Stop the SITL mid-episode: the link env must fail, not carry on.
    let cfg = EnvConfig::new(Preset::Small, Task::Guidance, RewardParams::default());
    let mut link = LinkEnv::link(&format!("udpout:{}", relay.addr), cfg).expect("link env");
    link.reset(5).expect("reset");
    link.step(0.1).expect("step while the SITL runs");
    rt.block_on(sitl.stop());
    assert!(
        link.step(0.1).is_err(),
        "stepping after the SITL stopped must fail"
    );
    drop(relay);
}

/// A TCP proxy client <-> SITL that re-cuts the byte stream both ways into pieces of 1-40
/// bytes (seeded), each written on its own with a pause, so frames arrive split anywhere.
fn chopping_proxy(sitl: SocketAddr) -> SocketAddr {
    let l = std::net::TcpListener::bind("127.0.0.1:0").expect("bind proxy");
    let addr = l.local_addr().expect("addr");
    std::thread::spawn(move || {
        let Ok((client, _)) = l.accept() else { return };
        let Ok(server) = std::net::TcpStream::connect(sitl) else {
            return;
        };
        let _ = client.set_nodelay(true);
        let _ = server.set_nodelay(true);
        let pipe = |mut from: std::net::TcpStream, mut to: std::net::TcpStream, seed: u32| {
            std::thread::spawn(move || {
                use std::io::{Read, Write};
                let mut x = seed;
                let mut buf = [0u8; 4096];
                while let Ok(n) = from.read(&mut buf) {
                    if n == 0 {
                        break;
                    }
                    let mut rest = &buf[..n];
                    while !rest.is_empty() {
                        x ^= x << 13;
                        x ^= x >> 17;
                        x ^= x << 5;
                        let k = (1 + x % 40) as usize;
                        let (piece, r) = rest.split_at(k.min(rest.len()));
                        if to.write_all(piece).is_err() {
                            return;
                        }
                        std::thread::sleep(Duration::from_micros(50));
                        rest = r;
                    }
                }
            })
        };
        let (c2, s2) = (
            client.try_clone().expect("clone"),
            server.try_clone().expect("clone"),
        );
        pipe(client, s2, 0x9e37_79b9);
        pipe(server, c2, 0x85eb_ca6b);
    });
    addr
}

#[test]
fn the_link_env_over_tcp_equals_offline_whatever_the_segmentation() {
    // A link env that loses a split frame waits for it forever: fail after 90 s instead.
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        tcp_equals_offline();
        let _ = tx.send(());
    });
    match rx.recv_timeout(Duration::from_secs(90)) {
        Ok(()) => {}
        Err(std::sync::mpsc::RecvTimeoutError::Timeout) => {
            panic!("the link env over the chopping TCP proxy did not finish in 90 s")
        }
        Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => {
            panic!("the link env over the chopping TCP proxy failed (see above)")
        }
    }
}

/// Flies episode `seed` in both envs with a fixed action sequence (at most `steps`): the same
/// first observation, then the same step results and observations to the end.
fn same_episode(off: &mut OfflineEnv, link: &mut LinkEnv, seed: u32, steps: u32, what: &str) {
    let o1 = off.reset(seed).expect("offline reset").to_vec();
    let o2 = link.reset(seed).expect("link reset").to_vec();
    assert_eq!(o1, o2, "{what} seed {seed}: first observation");
    for i in 0..steps {
        let a = (0.7 * (i as f32 * 0.13).sin()).clamp(-1.0, 1.0);
        let s1 = off.step(a).expect("offline step");
        let s2 = link.step(a).expect("link step");
        assert_eq!(s1, s2, "{what} seed {seed} step {i}");
        assert_eq!(off.obs(), link.obs(), "{what} seed {seed} step {i}");
        if s1.terminated || s1.truncated {
            break;
        }
    }
}

fn tcp_equals_offline() {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()
        .expect("runtime");
    let mut fc = skydrop_sitl::FcConfig::new(Preset::Small);
    fc.lockstep = true;
    let sc = fc.generate(0, skydrop_sitl::scenario::StartKind::Guidance);
    let mut c = skydrop_sitl::ServerConfig::new(fc, sc);
    c.tcp = vec!["127.0.0.1:0".parse().unwrap()];
    c.out = vec![];
    c.udpin = vec![];
    let server = rt
        .block_on(skydrop_sitl::Server::bind(c))
        .expect("bind sitl");
    let tcp = server.addrs().tcp[0];
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let srv = rt.spawn(server.run(async {
        let _ = stop_rx.await;
    }));
    let proxy = chopping_proxy(tcp);
    for task in [Task::Guidance, Task::Aiming] {
        let cfg = EnvConfig::new(Preset::Small, task, RewardParams::default());
        let mut off = OfflineEnv::offline(cfg.clone());
        let mut link = if task == Task::Guidance {
            LinkEnv::link(&format!("tcp:{proxy}"), cfg).expect("link env")
        } else {
            // The proxy serves one client: a second env gets its own proxy.
            LinkEnv::link(&format!("tcp:{}", chopping_proxy(tcp)), cfg).expect("link env")
        };
        for seed in [3u32, 11] {
            same_episode(&mut off, &mut link, seed, 120, &format!("{task:?}"));
        }
    }
    let _ = stop_tx.send(());
    let _ = rt.block_on(srv);
}

/// In gusts, with latency and a worse airframe, the link env (a lockstep SITL with those
/// SIM_* values) still equals the offline env bit for bit.
#[test]
fn the_envelope_is_the_same_offline_and_over_the_link() {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()
        .expect("runtime");
    let sim = SimParams {
        eta_turn: 0.8,
        wind_ne_m_s: [2.0, -3.0],
        gust_std_m_s: 1.0,
        latency_ms: 100.0,
        ..SimParams::default()
    };
    let sitl = rt
        .block_on(skydrop::demo::start_sitl(Preset::Small, sim.clone(), 0))
        .expect("sitl");
    for task in [Task::Guidance, Task::Aiming] {
        let mut cfg = EnvConfig::new(Preset::Small, task, RewardParams::default());
        cfg.sim = sim.clone();
        let mut off = OfflineEnv::offline(cfg.clone());
        let mut link = LinkEnv::link(&sitl.conn, cfg).expect("link env");
        for seed in [3u32, 4242] {
            same_episode(&mut off, &mut link, seed, 150, &format!("{task:?}"));
            assert_eq!(off.port.fc.latency_ms(), 100);
        }
    }
    rt.block_on(sitl.stop());
}
