//! A real peer in the suite: `tests/peers/sitl_peer.py` (pymavlink, as MAVProxy and QGC users
//! drive ArduPlane SITL) against the built `skydrop-sitl` binary on free loopback ports.
//!
//! The interpreter is `$SKYDROP_PYTHON`, else `.venv/bin/python` at the workspace root, which
//! `scripts/test.sh` creates with pymavlink. A missing interpreter or pymavlink fails the
//! test (it is never skipped).

use std::net::{TcpListener, TcpStream, UdpSocket};
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

struct Kill(Child);

impl Drop for Kill {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn free_tcp_port() -> u16 {
    TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

fn free_udp_port() -> u16 {
    UdpSocket::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// Runs `tests/peers/<script>` against a real-time `skydrop-sitl` started with `args`.
fn peer_against_the_binary(script: &str, args: &[&str]) {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..");
    let python = std::env::var_os("SKYDROP_PYTHON")
        .map(PathBuf::from)
        .unwrap_or_else(|| root.join(".venv/bin/python"));
    let probe = Command::new(&python)
        .args(["-c", "import pymavlink"])
        .output();
    match probe {
        Ok(o) if o.status.success() => {}
        Ok(o) => panic!(
            "pymavlink is not importable with {} ({}): run scripts/test.sh, which creates the venv",
            python.display(),
            String::from_utf8_lossy(&o.stderr).trim()
        ),
        Err(e) => panic!(
            "no Python interpreter at {} ({e}): run scripts/test.sh, which creates the venv",
            python.display()
        ),
    }
    let port = free_tcp_port();
    let out = free_udp_port();
    let child = Command::new(env!("CARGO_BIN_EXE_skydrop-sitl"))
        .args(["--preset", "small", "--seed", "5"])
        .args(args)
        .args([
            "--tcp",
            &format!("127.0.0.1:{port}"),
            "--out",
            &format!("udp:127.0.0.1:{out}"),
        ])
        .env("RUST_LOG", "warn")
        .stdout(Stdio::null())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("start skydrop-sitl");
    let _guard = Kill(child);
    let t0 = Instant::now();
    while TcpStream::connect(("127.0.0.1", port)).is_err() {
        assert!(
            t0.elapsed() < Duration::from_secs(10),
            "skydrop-sitl did not listen on {port}"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    let st = Command::new(&python)
        .arg(root.join("tests/peers").join(script))
        .arg(format!("tcp:127.0.0.1:{port}"))
        .env("MAVLINK20", "1")
        .env("MAVLINK_DIALECT", "ardupilotmega")
        .status()
        .unwrap_or_else(|e| panic!("run {script}: {e}"));
    assert!(st.success(), "tests/peers/{script} failed ({st})");
}

#[test]
fn pymavlink_peer_against_the_binary() {
    peer_against_the_binary("sitl_peer.py", &["--speedup", "1"]);
}

/// The PX4 personality as a MAVSDK / QGC user meets it (tests/peers/px4_peer.py), sped up
/// 4x so the offboard-loss failsafe (1 s of vehicle time) comes quickly.
#[test]
fn pymavlink_peer_against_the_px4_personality() {
    peer_against_the_binary("px4_peer.py", &["--speedup", "4", "--personality", "px4"]);
}
