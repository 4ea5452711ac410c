//! The MAVLink link of the companion: connection strings users know, and a session that owns
//! the connection (receive task, 1 Hz heartbeat task, tlog, request/ack helpers with retries).
//!
//! Connection strings (MAVProxy / pymavlink spelling): `udpin:ADDR:PORT` (listen),
//! `udpout:HOST:PORT` (send first), `udp:ADDR:PORT` (= udpin, as pymavlink), `tcpin:ADDR:PORT`,
//! `tcp:HOST:PORT` / `tcpout:HOST:PORT` (connect), `serial:PATH:BAUD`.

use crate::latency::{Clock, LatencyEstimator};
use crate::output::tlog::TlogWriter;
use crate::telemetry::Telemetry;
use mavlink::dialects::ardupilotmega::*;
use mavlink::{AsyncMavConnection, MavHeader, SigningConfig, SigningData};
use std::net::{SocketAddr, ToSocketAddrs};
use std::sync::atomic::{AtomicU8, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};
use tokio::sync::mpsc;

/// Errors of connection strings and the link.
#[derive(Debug, thiserror::Error)]
pub enum LinkError {
    /// The connection string is malformed.
    #[error("bad connection string `{0}`: {1}")]
    BadConn(String, String),
    /// Connecting failed.
    #[error("cannot open {0}: {1}")]
    Open(String, std::io::Error),
    /// A signing key is not 64 hex digits.
    #[error("bad signing key: {0}")]
    BadKey(String),
    /// Nothing heard from the vehicle.
    #[error("no autopilot heartbeat on {0} within {1:?}")]
    NoHeartbeat(String, Duration),
    /// A request went unanswered.
    #[error("{0}: no answer after {1} tries")]
    NoAnswer(String, u32),
}

/// A parsed connection string.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Conn {
    /// Listen for UDP datagrams and answer the sender.
    UdpIn(String),
    /// Send UDP datagrams to a host (speaks first).
    UdpOut(String),
    /// Listen for one TCP client.
    TcpIn(String),
    /// Connect to a TCP server.
    TcpOut(String),
    /// A serial port at a baud rate.
    Serial(String, u32),
}

fn host_port(orig: &str, rest: &str) -> Result<String, LinkError> {
    let (host, port) = rest
        .rsplit_once(':')
        .ok_or_else(|| LinkError::BadConn(orig.into(), "expected HOST:PORT".into()))?;
    if host.is_empty() {
        return Err(LinkError::BadConn(orig.into(), "empty host".into()));
    }
    let p: u16 = port.parse().map_err(|_| {
        LinkError::BadConn(
            orig.into(),
            format!("port `{port}` is not a number in 0..65535"),
        )
    })?;
    let addr = format!("{host}:{p}");
    if addr.to_socket_addrs().is_err() {
        return Err(LinkError::BadConn(
            orig.into(),
            format!("cannot resolve `{host}`"),
        ));
    }
    Ok(addr)
}

impl Conn {
    /// Parses a connection string.
    pub fn parse(s: &str) -> Result<Self, LinkError> {
        let (proto, rest) = s.split_once(':').ok_or_else(|| {
            LinkError::BadConn(
                s.into(),
                "expected PROTOCOL:... (udpin:, udpout:, tcpin:, tcp:, serial:)".into(),
            )
        })?;
        Ok(match proto {
            "udpin" | "udp" => Conn::UdpIn(host_port(s, rest)?),
            "udpout" => Conn::UdpOut(host_port(s, rest)?),
            "tcpin" => Conn::TcpIn(host_port(s, rest)?),
            "tcp" | "tcpout" => Conn::TcpOut(host_port(s, rest)?),
            "serial" => {
                let (path, baud) = rest.rsplit_once(':').ok_or_else(|| {
                    LinkError::BadConn(s.into(), "expected serial:PATH:BAUD".into())
                })?;
                let b: u32 = baud.parse().map_err(|_| {
                    LinkError::BadConn(s.into(), format!("baud `{baud}` is not a number"))
                })?;
                if path.is_empty() || b == 0 {
                    return Err(LinkError::BadConn(
                        s.into(),
                        "expected serial:PATH:BAUD".into(),
                    ));
                }
                Conn::Serial(path.into(), b)
            }
            other => {
                return Err(LinkError::BadConn(
                    s.into(),
                    format!("unknown protocol `{other}`"),
                ))
            }
        })
    }

    /// The address in the `mavlink` crate's spelling.
    pub fn mavlink_address(&self) -> String {
        match self {
            Conn::UdpIn(a) => format!("udpin:{a}"),
            Conn::UdpOut(a) => format!("udpout:{a}"),
            Conn::TcpIn(a) => format!("tcpin:{a}"),
            Conn::TcpOut(a) => format!("tcpout:{a}"),
            Conn::Serial(p, b) => format!("serial:{p}:{b}"),
        }
    }
}

/// Parses a 32-byte signing key given as 64 hex digits (the SITL's parser: one spelling of
/// a key for both ends of a link).
pub fn parse_key(hex: &str) -> Result<[u8; 32], LinkError> {
    skydrop_sitl::server::parse_signing_key(hex).map_err(LinkError::BadKey)
}

/// Serializes a message as a MAVLink 2 frame (for the tlog).
pub fn frame_bytes(h: &MavHeader, m: &MavMessage) -> Vec<u8> {
    let mut v = Vec::with_capacity(64);
    let _ = mavlink::write_v2_msg(&mut v, *h, m);
    v
}

fn unix_us() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_micros() as u64)
        .unwrap_or(0)
}

type Connection = mavlink::AsyncConnection<MavMessage>;

/// The companion's own UDP transport. The `mavlink` crate's `udpin` answers whoever sent the
/// last datagram, so one foreign or garbage datagram takes the link away from the autopilot.
/// This one talks to the address the autopilot's HEARTBEAT comes from (`udpin`: learned from
/// the first autopilot HEARTBEAT, re-learned only when that autopilot's own HEARTBEAT arrives
/// from a new address) or to the fixed address of `udpout`.
struct UdpLink {
    /// The bound socket.
    sock: tokio::net::UdpSocket,
    /// Where frames go (None: udpin before the autopilot was heard).
    peer: std::sync::Mutex<Option<SocketAddr>>,
    /// `udpout`: the destination never changes.
    fixed: bool,
    /// MAVLink 2 signing (outgoing signatures, incoming checks).
    signing: Option<SigningData>,
}

impl UdpLink {
    fn peer(&self) -> Option<SocketAddr> {
        *self.peer.lock().unwrap_or_else(|e| e.into_inner())
    }

    fn set_peer(&self, a: SocketAddr) {
        *self.peer.lock().unwrap_or_else(|e| e.into_inner()) = Some(a);
    }

    async fn send(&self, h: MavHeader, m: &MavMessage) {
        let Some(to) = self.peer() else { return };
        let mut v = Vec::with_capacity(64);
        if mavlink::write_v2_msg_signed(&mut v, h, m, self.signing.as_ref()).is_ok() {
            // Errors (ECONNREFUSED while nobody listens) are the link-loss failsafe's business.
            let _ = self.sock.send_to(&v, to).await;
        }
    }
}

/// How frames reach the vehicle.
enum Transport {
    /// The `mavlink` crate's connection (TCP, serial).
    Mav(Arc<Connection>),
    /// Our UDP (udpin, udpout).
    Udp(Arc<UdpLink>),
}

impl Transport {
    async fn send(&self, h: MavHeader, m: &MavMessage) {
        match self {
            Transport::Mav(c) => {
                let _ = c.send(&h, m).await;
            }
            Transport::Udp(u) => u.send(h, m).await,
        }
    }

    fn clone_ref(&self) -> Transport {
        match self {
            Transport::Mav(c) => Transport::Mav(c.clone()),
            Transport::Udp(u) => Transport::Udp(u.clone()),
        }
    }
}

/// True for a HEARTBEAT of an autopilot (not a GCS, not an onboard controller like us).
pub fn is_autopilot_heartbeat(m: &MavMessage) -> bool {
    matches!(m, MavMessage::HEARTBEAT(hb)
        if hb.autopilot != MavAutopilot::MAV_AUTOPILOT_INVALID && hb.mavtype != MavType::MAV_TYPE_GCS)
}

/// Which frames the receive task passes on: before the autopilot is known only autopilot
/// heartbeats, then only the autopilot's system (a barrage of foreign frames never fills the
/// queue the flight reads).
#[derive(Debug, Default)]
pub struct Gate {
    /// The autopilot's (sysid, compid), once heard.
    pub target: Option<(u8, u8)>,
}

impl Gate {
    /// Whether a frame from `h` is the autopilot's; learns the autopilot from its first
    /// HEARTBEAT.
    pub fn pass(&mut self, h: &MavHeader, m: &MavMessage) -> bool {
        let from = (h.system_id as u8, h.component_id);
        match self.target {
            None if is_autopilot_heartbeat(m) => {
                self.target = Some(from);
                true
            }
            None => false,
            Some(t) => h.system_id as u8 == t.0,
        }
    }
}

/// An open link to one autopilot.
pub struct Session {
    /// The connection, shared with the receive and heartbeat tasks.
    conn: Transport,
    /// Messages from the receive task.
    /// Messages from the receive task, with the instant each arrived (TIMESYNC round trips).
    rx: mpsc::Receiver<(MavHeader, MavMessage, Instant)>,
    /// What we know of the vehicle.
    pub tel: Telemetry,
    /// Our own header (sysid, compid); the sequence lives in `seq`.
    own: MavHeader,
    /// Outgoing sequence number, shared with the heartbeat task.
    seq: Arc<AtomicU8>,
    /// The autopilot's (sysid, compid), once heard.
    pub target: (u8, u8),
    /// Telemetry log, if `--out` was given.
    tlog: Option<TlogWriter>,
    /// Wall time of the last autopilot HEARTBEAT (link-loss detection is on wall time).
    pub last_heartbeat: Instant,
    /// Frames sent, by message id (tests and diagnostics).
    pub sent_setpoints: u64,
    /// Background tasks to stop on drop.
    tasks: Vec<tokio::task::JoinHandle<()>>,
    /// The link latency from TIMESYNC round trips ([`Session::timesync`] sends, [`Session::next`]
    /// reads the replies).
    pub latency: LatencyEstimator,
    /// The origin of the companion's own clock (TIMESYNC ts1 on a real-time link).
    epoch: Instant,
}

impl Drop for Session {
    fn drop(&mut self) {
        for t in &self.tasks {
            t.abort();
        }
        if let Some(t) = self.tlog.as_mut() {
            let _ = t.flush();
        }
    }
}

impl Session {
    /// Opens the link, starts the receive and heartbeat tasks.
    pub async fn open(
        conn: &Conn,
        sysid: u8,
        compid: u8,
        key: Option<[u8; 32]>,
        tlog: Option<TlogWriter>,
    ) -> Result<Self, LinkError> {
        let addr = conn.mavlink_address();
        let (tx, rx) = mpsc::channel(4096);
        let (transport, recv) = match conn {
            Conn::UdpIn(a) | Conn::UdpOut(a) => {
                let fixed = matches!(conn, Conn::UdpOut(_));
                let (bind, peer) = if fixed {
                    let to = a
                        .to_socket_addrs()
                        .map_err(|e| LinkError::Open(addr.clone(), e))?
                        .next()
                        .ok_or_else(|| {
                            LinkError::BadConn(addr.clone(), "resolves to no address".into())
                        })?;
                    let any = if to.is_ipv6() { "[::]:0" } else { "0.0.0.0:0" };
                    (any.to_string(), Some(to))
                } else {
                    (a.clone(), None)
                };
                let sock = tokio::net::UdpSocket::bind(&bind)
                    .await
                    .map_err(|e| LinkError::Open(addr.clone(), e))?;
                let u = Arc::new(UdpLink {
                    sock,
                    peer: std::sync::Mutex::new(peer),
                    fixed,
                    signing: key
                        .map(|k| SigningData::from_config(SigningConfig::new(k, 0, true, false))),
                });
                let ru = u.clone();
                let recv = tokio::spawn(async move {
                    let mut gate = Gate::default();
                    let mut buf = vec![0u8; 65_536];
                    loop {
                        let (n, from) = match ru.sock.recv_from(&mut buf).await {
                            Ok(x) => x,
                            // ICMP port unreachable (ECONNREFUSED) and the like are transient.
                            Err(_) => {
                                tokio::time::sleep(Duration::from_millis(5)).await;
                                continue;
                            }
                        };
                        let mut r = mavlink::MavlinkReader::with_capacity(0, &buf[..n]);
                        loop {
                            match r.read_any_message_signed::<MavMessage>(ru.signing.as_ref()) {
                                Ok((h, m)) => {
                                    if !gate.pass(&h, &m) {
                                        continue;
                                    }
                                    // Follow the autopilot (and only it) to a new address.
                                    if !ru.fixed
                                        && is_autopilot_heartbeat(&m)
                                        && Some((h.system_id as u8, h.component_id)) == gate.target
                                        && ru.peer() != Some(from)
                                    {
                                        ru.set_peer(from);
                                    }
                                    if tx.send((h, m, Instant::now())).await.is_err() {
                                        return;
                                    }
                                }
                                Err(mavlink::error::MessageReadError::Parse(_)) => continue,
                                Err(mavlink::error::MessageReadError::Io(_)) => break,
                            }
                        }
                    }
                });
                (Transport::Udp(u), recv)
            }
            _ => {
                let mut c = mavlink::connect_async::<MavMessage>(&addr)
                    .await
                    .map_err(|e| LinkError::Open(addr.clone(), e))?;
                c.set_protocol_version(mavlink::MavlinkVersion::V2);
                if let Some(k) = key {
                    c.setup_signing(Some(SigningConfig::new(k, 0, true, false)));
                }
                let conn = Arc::new(c);
                let rc = conn.clone();
                let recv = tokio::spawn(async move {
                    let mut gate = Gate::default();
                    loop {
                        match rc.recv().await {
                            Ok((h, m)) => {
                                if !gate.pass(&h, &m) {
                                    continue;
                                }
                                if tx.send((h, m, Instant::now())).await.is_err() {
                                    break;
                                }
                            }
                            Err(mavlink::error::MessageReadError::Io(e))
                                if e.kind() == std::io::ErrorKind::UnexpectedEof =>
                            {
                                // TCP peer closed: keep the task alive but idle, the link-loss
                                // failsafe notices the silence.
                                tokio::time::sleep(Duration::from_millis(200)).await;
                            }
                            Err(_) => tokio::task::yield_now().await,
                        }
                    }
                });
                (Transport::Mav(conn), recv)
            }
        };
        let seq = Arc::new(AtomicU8::new(0));
        let own = MavHeader {
            system_id: sysid as u32,
            component_id: compid,
            sequence: 0,
        };
        let hc = transport.clone_ref();
        let hseq = seq.clone();
        let hb = tokio::spawn(async move {
            let mut iv = tokio::time::interval(Duration::from_secs(1));
            loop {
                iv.tick().await;
                let h = MavHeader {
                    sequence: hseq.fetch_add(1, Ordering::Relaxed),
                    ..own
                };
                hc.send(h, &heartbeat()).await;
            }
        });
        Ok(Self {
            conn: transport,
            rx,
            tel: Telemetry::default(),
            own,
            seq,
            target: (1, 1),
            tlog,
            last_heartbeat: Instant::now(),
            sent_setpoints: 0,
            tasks: vec![recv, hb],
            latency: LatencyEstimator::new(Clock::Wall, 1, sysid),
            epoch: Instant::now(),
        })
    }

    /// Sends a message to the vehicle (and logs it).
    pub async fn send(&mut self, m: &MavMessage) {
        let h = MavHeader {
            sequence: self.seq.fetch_add(1, Ordering::Relaxed),
            ..self.own
        };
        if let Some(t) = self.tlog.as_mut() {
            let _ = t.write_frame(unix_us(), &frame_bytes(&h, m));
        }
        if matches!(
            m,
            MavMessage::SET_ATTITUDE_TARGET(_) | MavMessage::SET_POSITION_TARGET_GLOBAL_INT(_)
        ) {
            self.sent_setpoints += 1;
        }
        // A send error (no peer yet on udpin, a closed TCP socket) is the link-loss
        // failsafe's business, never fatal here.
        self.conn.send(h, m).await;
    }

    /// Receives the next message from the autopilot within `wait`, updating telemetry.
    pub async fn next(&mut self, wait: Duration) -> Option<MavMessage> {
        let deadline = tokio::time::Instant::now() + wait;
        loop {
            let (h, m, at) = tokio::time::timeout_at(deadline, self.rx.recv())
                .await
                .ok()??;
            if let Some(t) = self.tlog.as_mut() {
                let _ = t.write_frame(unix_us(), &frame_bytes(&h, &m));
            }
            // Only the autopilot we fly (the first one heard) counts; GCS heartbeats do not
            // (the receive task's [`Gate`] already dropped other systems).
            if let MavMessage::HEARTBEAT(_) = &m {
                if !is_autopilot_heartbeat(&m) {
                    continue;
                }
                if self.tel.heartbeats == 0 {
                    self.target = (h.system_id as u8, h.component_id);
                    self.latency.set_target(self.target.0);
                }
                if (h.system_id as u8, h.component_id) != self.target {
                    continue;
                }
                self.last_heartbeat = Instant::now();
            } else if self.tel.heartbeats > 0 && h.system_id as u8 != self.target.0 {
                continue;
            }
            if let MavMessage::TIMESYNC(t) = &m {
                let now_ns = self.clock_ns(at);
                self.latency.on_timesync(h.system_id as u8, t, now_ns);
            }
            self.tel.update(&m);
            return Some(m);
        }
    }

    /// The companion's clock at `at`, ns: wall time since the session opened, or on a
    /// lockstep vehicle ([`Clock::Vehicle`]) the vehicle time of the newest telemetry.
    fn clock_ns(&self, at: Instant) -> i64 {
        match self.latency.clock() {
            Clock::Wall => i64::try_from(at.saturating_duration_since(self.epoch).as_nanos())
                .unwrap_or(i64::MAX),
            Clock::Vehicle => {
                i64::try_from(self.tel.time_ms().unwrap_or(0)).unwrap_or(i64::MAX / 1_000_000)
                    * 1_000_000
            }
        }
    }

    /// Stamps the TIMESYNC requests with the vehicle's clock (a lockstep SITL the companion
    /// advances) instead of the wall's.
    pub fn set_lockstep_clock(&mut self) {
        self.latency =
            LatencyEstimator::new(Clock::Vehicle, self.target.0, self.own.system_id as u8);
    }

    /// Sends one TIMESYNC request (the latency measurement).
    pub async fn timesync(&mut self) {
        let now = self.clock_ns(Instant::now());
        let m = self.latency.request(now, self.target.1);
        self.send(&m).await;
    }

    /// Whether messages are queued (received, not yet read).
    pub fn queued(&self) -> bool {
        !self.rx.is_empty()
    }

    /// Waits up to `wait` for the first autopilot heartbeat.
    pub async fn wait_heartbeat(&mut self, wait: Duration, what: &str) -> Result<(), LinkError> {
        let deadline = Instant::now() + wait;
        while self.tel.heartbeats == 0 {
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return Err(LinkError::NoHeartbeat(what.into(), wait));
            }
            self.next(left).await;
        }
        Ok(())
    }

    /// Sends COMMAND_LONG and waits for its COMMAND_ACK (3 tries, 1 s each).
    pub async fn command(&mut self, cmd: MavCmd, p: [f32; 7]) -> Result<MavResult, LinkError> {
        for attempt in 0..3u8 {
            if let Some(r) = self
                .command_once(cmd, p, attempt, Duration::from_secs(1))
                .await
            {
                return Ok(r);
            }
        }
        Err(LinkError::NoAnswer(format!("{cmd:?}"), 3))
    }

    /// Sends a COMMAND_INT (or any command message) and waits for its COMMAND_ACK: up to 3
    /// tries, 1 s each.
    pub async fn command_int(&mut self, m: &MavMessage) -> Result<MavResult, LinkError> {
        let cmd = match m {
            MavMessage::COMMAND_INT(c) => c.command,
            MavMessage::COMMAND_LONG(c) => c.command,
            _ => return Err(LinkError::NoAnswer("not a command".into(), 0)),
        };
        for _ in 0..3u8 {
            self.send(m).await;
            let ack = self
                .wait_for(
                    Duration::from_secs(1),
                    |x| matches!(x, MavMessage::COMMAND_ACK(a) if a.command == cmd),
                )
                .await;
            if let Some(MavMessage::COMMAND_ACK(a)) = ack {
                return Ok(a.result);
            }
        }
        Err(LinkError::NoAnswer(format!("{cmd:?}"), 3))
    }

    /// Sends COMMAND_LONG once (`confirmation` = the try number) and waits up to `wait` for
    /// its COMMAND_ACK; telemetry keeps updating meanwhile.
    pub async fn command_once(
        &mut self,
        cmd: MavCmd,
        p: [f32; 7],
        confirmation: u8,
        wait: Duration,
    ) -> Option<MavResult> {
        let m = MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
            param1: p[0],
            param2: p[1],
            param3: p[2],
            param4: p[3],
            param5: p[4],
            param6: p[5],
            param7: p[6],
            command: cmd,
            target_system: self.target.0,
            target_component: self.target.1,
            confirmation,
        });
        self.send(&m).await;
        let deadline = Instant::now() + wait;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return None;
            }
            if let Some(MavMessage::COMMAND_ACK(a)) = self.next(left).await {
                if a.command == cmd {
                    return Some(a.result);
                }
            }
        }
    }

    /// Waits up to `wait` for a message matching `pred`.
    pub async fn wait_for(
        &mut self,
        wait: Duration,
        mut pred: impl FnMut(&MavMessage) -> bool,
    ) -> Option<MavMessage> {
        let deadline = Instant::now() + wait;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return None;
            }
            if let Some(m) = self.next(left).await {
                if pred(&m) {
                    return Some(m);
                }
            }
        }
    }

    /// Reads one parameter by name (1.5 s), None if the vehicle has no such parameter.
    pub async fn param(&mut self, name: &str) -> Option<f32> {
        let mut id = [0u8; 16];
        for (d, s) in id.iter_mut().zip(name.bytes()) {
            *d = s;
        }
        let m = MavMessage::PARAM_REQUEST_READ(PARAM_REQUEST_READ_DATA {
            param_index: -1,
            target_system: self.target.0,
            target_component: self.target.1,
            param_id: id.into(),
        });
        self.send(&m).await;
        let want = name.to_string();
        match self
            .wait_for(Duration::from_millis(1500), |m| {
                matches!(m, MavMessage::PARAM_VALUE(p) if p.param_id.iter().take_while(|c| **c != 0).map(|c| *c as char).collect::<String>() == want)
            })
            .await
        {
            Some(MavMessage::PARAM_VALUE(p)) => {
                Some(self.tel.autopilot.param_number(p.param_value, p.param_type) as f32)
            }
            _ => None,
        }
    }

    /// Flushes the tlog.
    pub fn flush(&mut self) {
        if let Some(t) = self.tlog.as_mut() {
            let _ = t.flush();
        }
    }
}

/// The companion's HEARTBEAT (an onboard controller, not an autopilot).
pub fn heartbeat() -> MavMessage {
    MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        custom_mode: 0,
        mavtype: MavType::MAV_TYPE_ONBOARD_CONTROLLER,
        autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
        base_mode: MavModeFlag::empty(),
        system_status: MavState::MAV_STATE_ACTIVE,
        mavlink_version: 3,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn connection_strings() {
        assert_eq!(
            Conn::parse("udpin:0.0.0.0:14550").unwrap(),
            Conn::UdpIn("0.0.0.0:14550".into())
        );
        assert_eq!(
            Conn::parse("udp:127.0.0.1:14550").unwrap(),
            Conn::UdpIn("127.0.0.1:14550".into())
        );
        assert_eq!(
            Conn::parse("udpout:127.0.0.1:14551").unwrap(),
            Conn::UdpOut("127.0.0.1:14551".into())
        );
        assert_eq!(
            Conn::parse("tcp:127.0.0.1:5760").unwrap(),
            Conn::TcpOut("127.0.0.1:5760".into())
        );
        assert_eq!(
            Conn::parse("tcpout:localhost:5760")
                .unwrap()
                .mavlink_address(),
            "tcpout:localhost:5760"
        );
        assert_eq!(
            Conn::parse("tcpin:0.0.0.0:5762").unwrap(),
            Conn::TcpIn("0.0.0.0:5762".into())
        );
        assert_eq!(
            Conn::parse("serial:/dev/ttyUSB0:57600").unwrap(),
            Conn::Serial("/dev/ttyUSB0".into(), 57600)
        );
        for bad in [
            "",
            "udpin",
            "udpin:",
            "udpin:0.0.0.0",
            "udpin:0.0.0.0:99999",
            "foo:1.2.3.4:5",
            "tcp::5760",
            "serial:/dev/ttyUSB0",
            "serial:/dev/ttyUSB0:fast",
        ] {
            let e = Conn::parse(bad);
            assert!(e.is_err(), "{bad} should fail");
            assert!(e.unwrap_err().to_string().contains("bad connection string"));
        }
    }

    #[test]
    fn signing_keys() {
        let k = parse_key(&"0f".repeat(32)).unwrap();
        assert_eq!(k, [0x0f; 32]);
        assert!(parse_key("abc").is_err());
        assert!(parse_key(&"zz".repeat(32)).is_err());
    }
}
