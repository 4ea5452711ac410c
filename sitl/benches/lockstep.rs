//! Lockstep round trips per second over loopback UDP from a `mavlink` client: one
//! SET_ATTITUDE_TARGET out (type_mask 254), the full telemetry burst back (one datagram,
//! every frame parsed). The server runs on its own thread (tokio current-thread runtime), the
//! client is a blocking socket on this one.
//!
//! `cargo bench -p skydrop-sitl --bench lockstep` prints the median of 5 runs of 2 s.

use mavlink::dialects::ardupilotmega::*;
use mavlink::error::MessageReadError;
use mavlink::{MavHeader, MavlinkReader};
use skydrop_sitl::fc::{roll_quaternion, FcConfig};
use skydrop_sitl::preset::Preset;
use skydrop_sitl::scenario::StartKind;
use skydrop_sitl::server::{Server, ServerConfig};
use std::net::UdpSocket;
use std::time::{Duration, Instant};

fn main() {
    let mut fc = FcConfig::new(Preset::Small);
    fc.lockstep = true;
    let sc = fc.generate(1, StartKind::Guidance);
    let mut cfg = ServerConfig::new(fc, sc);
    cfg.tcp = vec![];
    cfg.out = vec![];
    cfg.udpin = vec!["127.0.0.1:0".parse().unwrap()];
    let (atx, arx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .unwrap();
        rt.block_on(async move {
            let s = Server::bind(cfg).await.unwrap();
            atx.send(s.addrs().udpin[0]).unwrap();
            s.run(std::future::pending()).await.unwrap();
        });
    });
    let server = arx.recv().unwrap();
    let sock = UdpSocket::bind("127.0.0.1:0").unwrap();
    sock.set_read_timeout(Some(Duration::from_secs(2))).unwrap();
    let mut frame = Vec::new();
    let mut seq = 0u8;
    let mut buf = vec![0u8; 65536];
    let mut round_trip = |roll: f64| -> usize {
        frame.clear();
        let h = MavHeader {
            system_id: 255,
            component_id: 190,
            sequence: seq,
        };
        seq = seq.wrapping_add(1);
        let m = MavMessage::SET_ATTITUDE_TARGET(SET_ATTITUDE_TARGET_DATA {
            q: roll_quaternion(roll),
            type_mask: AttitudeTargetTypemask::from_bits_retain(254),
            target_system: 1,
            target_component: 1,
            ..Default::default()
        });
        mavlink::write_v2_msg(&mut frame, h, &m).unwrap();
        sock.send_to(&frame, server).unwrap();
        loop {
            let (n, _) = sock.recv_from(&mut buf).expect("burst within 2 s");
            let mut r = MavlinkReader::with_capacity(0, &buf[..n]);
            let mut got = 0;
            let mut burst = false;
            loop {
                match r.read_any_message::<MavMessage>() {
                    Ok((_, MavMessage::GLOBAL_POSITION_INT(_))) => {
                        burst = true;
                        got += 1
                    }
                    Ok(_) => got += 1,
                    Err(MessageReadError::Parse(_)) => continue,
                    Err(MessageReadError::Io(_)) => break,
                }
            }
            if burst {
                return got;
            }
        }
    };
    for _ in 0..2000 {
        round_trip(0.2);
    }
    let mut runs = Vec::new();
    let mut frames = 0;
    for _ in 0..5 {
        let t = Instant::now();
        let mut n = 0u64;
        while t.elapsed() < Duration::from_secs(2) {
            frames = round_trip(if n.is_multiple_of(2) { 0.2 } else { -0.2 });
            n += 1;
        }
        runs.push(n as f64 / t.elapsed().as_secs_f64());
    }
    runs.sort_by(|a, b| a.partial_cmp(b).unwrap());
    println!(
        "lockstep UDP round trips (setpoint out, {frames}-frame burst back): median {:.0}/s (min {:.0}, max {:.0}, 5 runs of 2 s)",
        runs[2], runs[0], runs[4]
    );
}
