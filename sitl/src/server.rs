//! The MAVLink server: owns the sockets and wall time around one [`FlightController`].
//!
//! Endpoints mirror ArduPilot SITL: TCP listeners (default 5760; several clients at once, each
//! gets the streams and its own replies), UDP "out" sockets (default to 127.0.0.1:14550) that
//! send to their destination whether or not anyone listens and obey whatever comes back on the
//! same socket, and UDP "in" sockets that answer every address that has spoken to them (each
//! such peer gets the streams from then on). Every UDP source address is a link of its own.
//! Replies (acks, params, mission protocol) go to the link the request came from; streams and
//! events to every link; mission retries and TIMESYNC answers delayed by SIM_LATENCY_MS to the
//! link where that GCS was last heard. No send or
//! receive error is fatal (ECONNREFUSED on loopback, a vanished client); garbage, truncated
//! frames, bad CRCs and unknown message ids are skipped by the framing layer.
//!
//! One task owns the flight controller, every UDP socket and the link table, so a lockstep
//! round trip is: datagram in -> parse -> `handle` (advance + burst) -> serialise every frame
//! for the link into one buffer -> one datagram out (split at frame boundaries above
//! [`MAX_DATAGRAM`] bytes). TCP clients each have a reader task (frames to the core over a
//! channel) and a writer task (bounded queue; a client that cannot keep up loses frames, it
//! never stalls the others).
//!
//! Pacing: in real time a 20 ms wall tick runs as many 20 ms substeps as
//! `SIM_SPEEDUP * wall time elapsed / 20 ms` calls for (fractional speed-ups accumulate; at
//! most [`MAX_SUBSTEPS_PER_TICK`] per tick, beyond which the vehicle clock falls behind instead
//! of bursting). Streams and HEARTBEAT then follow the vehicle clock, as in ArduPilot SITL. In
//! lockstep nothing advances on its own; HEARTBEAT goes out once a second of wall time.
//!
//! Signing (`signing_key`): outgoing frames are signed (link id 0), incoming unsigned or
//! badly signed frames are dropped, as ArduPilot does once a key is set.

use crate::fc::{Dest, FcConfig, FlightController, Outgoing};
use crate::frame::{self, Decoded, UnknownCommand};
use crate::scenario::Scenario;
use mavlink::dialects::ardupilotmega::MavMessage;
use mavlink::error::MessageReadError;
use mavlink::{AsyncMavlinkReader, MavHeader, MavlinkReader, SigningConfig, SigningData};
use std::collections::HashMap;
use std::future::{poll_fn, Future};
use std::net::SocketAddr;
use std::sync::Arc;
use std::task::Poll;
use std::time::{Duration, Instant};
use tokio::io::{AsyncWriteExt, ReadBuf};
use tokio::net::{TcpListener, TcpStream, UdpSocket};
use tokio::sync::mpsc;

/// Largest datagram the server sends; bigger output is split at frame boundaries.
pub const MAX_DATAGRAM: usize = 1400;
/// Most substeps one real-time tick runs.
pub const MAX_SUBSTEPS_PER_TICK: u64 = 200_000;
/// Distinct peers remembered per UDP socket (the oldest is forgotten beyond this).
pub const MAX_UDP_PEERS: usize = 32;
/// Frames queued per TCP client before new ones are dropped.
const TCP_QUEUE: usize = 4096;

/// What the server binds and flies.
#[derive(Debug, Clone)]
pub struct ServerConfig {
    /// The flight controller's configuration (lockstep, speed-up, preset, home, sim).
    pub fc: FcConfig,
    /// The first episode.
    pub scenario: Scenario,
    /// TCP listen addresses (port 0 for an OS-assigned port).
    pub tcp: Vec<SocketAddr>,
    /// UDP destinations streamed to (`--out udp:HOST:PORT`).
    pub out: Vec<SocketAddr>,
    /// UDP listen addresses (`--udpin`).
    pub udpin: Vec<SocketAddr>,
    /// MAVLink 2 signing secret.
    pub signing_key: Option<[u8; 32]>,
    /// Wall-clock HEARTBEAT period in lockstep.
    pub heartbeat_period: Duration,
}

impl ServerConfig {
    /// ArduPilot SITL's endpoints (TCP 0.0.0.0:5760, UDP out 127.0.0.1:14550), no signing.
    pub fn new(fc: FcConfig, scenario: Scenario) -> Self {
        Self {
            fc,
            scenario,
            tcp: vec![SocketAddr::from(([0, 0, 0, 0], 5760))],
            out: vec![SocketAddr::from(([127, 0, 0, 1], 14550))],
            udpin: Vec::new(),
            signing_key: None,
            heartbeat_period: Duration::from_secs(1),
        }
    }
}

/// The addresses actually bound (OS-assigned ports resolved).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct BoundAddrs {
    /// TCP listeners, in `ServerConfig::tcp` order.
    pub tcp: Vec<SocketAddr>,
    /// Local address of each UDP out socket, in `ServerConfig::out` order.
    pub out_local: Vec<SocketAddr>,
    /// UDP in sockets, in `ServerConfig::udpin` order.
    pub udpin: Vec<SocketAddr>,
}

/// Server errors (only binding can fail; nothing after start is fatal).
#[derive(Debug, thiserror::Error)]
pub enum ServerError {
    /// A socket could not be bound.
    #[error("cannot bind {kind} {addr}: {source}")]
    Bind {
        /// tcp, udp out or udp in.
        kind: &'static str,
        /// The address.
        addr: SocketAddr,
        /// Why.
        source: std::io::Error,
    },
}

/// Parses a 64-hex-digit signing key.
pub fn parse_signing_key(hex: &str) -> Result<[u8; 32], String> {
    let h = hex.trim();
    if h.len() != 64 {
        return Err(format!(
            "signing key must be 64 hex digits (32 bytes), got {} characters",
            h.len()
        ));
    }
    let mut k = [0u8; 32];
    for (i, b) in k.iter_mut().enumerate() {
        *b = u8::from_str_radix(&h[2 * i..2 * i + 2], 16)
            .map_err(|_| format!("signing key: '{}' is not hex", &h[2 * i..2 * i + 2]))?;
    }
    Ok(k)
}

/// Where a link's frames go.
#[derive(Debug)]
enum LinkKind {
    /// A UDP peer: socket index and address.
    Udp { sock: usize, addr: SocketAddr },
    /// A TCP client's writer queue.
    Tcp { tx: mpsc::Sender<Vec<u8>> },
}

/// One MAVLink link (a TCP client or a UDP peer address).
#[derive(Debug)]
struct Link {
    /// Stable id (TCP reader tasks and the route table refer to it).
    id: u64,
    /// Transport.
    kind: LinkKind,
    /// MAVLink sequence number of this link's next frame.
    seq: u8,
    /// Order of creation among UDP peers (to forget the oldest).
    born: u64,
}

/// Events from the TCP tasks to the core.
enum Event {
    /// A client connected.
    Accepted(TcpStream, SocketAddr),
    /// A frame from a TCP client.
    Msg(u64, MavHeader, Box<MavMessage>),
    /// A command id outside the dialect from a TCP client.
    Unknown(u64, MavHeader, UnknownCommand),
    /// A TCP client went away.
    Closed(u64),
}

/// The task-local state: the controller, the link table and the output buffers.
struct Core {
    /// The vehicle.
    fc: FlightController,
    /// Live links.
    links: Vec<Link>,
    /// Next link id.
    next_id: u64,
    /// (sysid, compid) -> link last heard on.
    routes: HashMap<(u32, u8), u64>,
    /// Signing state (outgoing signatures, incoming checks).
    signing: Option<Arc<SigningData>>,
    /// Reused output list.
    out: Vec<Outgoing>,
    /// Unknown command ids to answer UNSUPPORTED on the link being answered (raw frames).
    unknown: Vec<(MavHeader, UnknownCommand)>,
    /// Reused serialisation buffer.
    buf: Vec<u8>,
}

/// A bound server, ready to [`Server::run`].
pub struct Server {
    /// Controller and links.
    core: Core,
    /// UDP sockets: out sockets first, then in sockets.
    socks: Vec<UdpSocket>,
    /// TCP listeners.
    listeners: Vec<TcpListener>,
    /// What was bound.
    addrs: BoundAddrs,
    /// Lockstep (no pacing tick; wall-clock heartbeat).
    lockstep: bool,
    /// Wall heartbeat period in lockstep.
    heartbeat_period: Duration,
}

impl Server {
    /// Binds every endpoint of `cfg`.
    pub async fn bind(cfg: ServerConfig) -> Result<Self, ServerError> {
        let mut listeners = Vec::new();
        let mut addrs = BoundAddrs {
            tcp: Vec::new(),
            out_local: Vec::new(),
            udpin: Vec::new(),
        };
        for &a in &cfg.tcp {
            let l = TcpListener::bind(a)
                .await
                .map_err(|source| ServerError::Bind {
                    kind: "tcp",
                    addr: a,
                    source,
                })?;
            addrs.tcp.push(l.local_addr().unwrap_or(a));
            listeners.push(l);
        }
        let mut socks = Vec::new();
        let mut links = Vec::new();
        let mut next_id = 0;
        for &dest in &cfg.out {
            let local: SocketAddr = if dest.ip().is_loopback() {
                SocketAddr::new(dest.ip(), 0)
            } else if dest.is_ipv4() {
                SocketAddr::from(([0, 0, 0, 0], 0))
            } else {
                "[::]:0".parse().expect("literal")
            };
            let s = UdpSocket::bind(local)
                .await
                .map_err(|source| ServerError::Bind {
                    kind: "udp out",
                    addr: dest,
                    source,
                })?;
            addrs.out_local.push(s.local_addr().unwrap_or(local));
            links.push(Link {
                id: next_id,
                kind: LinkKind::Udp {
                    sock: socks.len(),
                    addr: dest,
                },
                seq: 0,
                born: next_id,
            });
            next_id += 1;
            socks.push(s);
        }
        for &a in &cfg.udpin {
            let s = UdpSocket::bind(a)
                .await
                .map_err(|source| ServerError::Bind {
                    kind: "udp in",
                    addr: a,
                    source,
                })?;
            addrs.udpin.push(s.local_addr().unwrap_or(a));
            socks.push(s);
        }
        let signing = cfg.signing_key.map(|k| {
            Arc::new(SigningData::from_config(SigningConfig::new(
                k, 0, true, false,
            )))
        });
        let lockstep = cfg.fc.lockstep;
        Ok(Self {
            core: Core {
                fc: FlightController::new(cfg.fc, cfg.scenario),
                links,
                next_id,
                routes: HashMap::new(),
                signing,
                out: Vec::with_capacity(64),
                unknown: Vec::new(),
                buf: Vec::with_capacity(4096),
            },
            socks,
            listeners,
            addrs,
            lockstep,
            heartbeat_period: cfg.heartbeat_period,
        })
    }

    /// The bound addresses.
    pub fn addrs(&self) -> &BoundAddrs {
        &self.addrs
    }

    /// The flight controller (before `run`).
    pub fn fc(&self) -> &FlightController {
        &self.core.fc
    }

    /// Serves until `shutdown` completes.
    pub async fn run(self, shutdown: impl Future<Output = ()>) -> Result<(), ServerError> {
        let Server {
            mut core,
            socks,
            listeners,
            lockstep,
            heartbeat_period,
            ..
        } = self;
        let (ev_tx, mut ev_rx) = mpsc::channel::<Event>(1024);
        let mut tasks = tokio::task::JoinSet::new();
        for l in listeners {
            let tx = ev_tx.clone();
            tasks.spawn(async move {
                loop {
                    match l.accept().await {
                        Ok((s, a)) => {
                            if tx.send(Event::Accepted(s, a)).await.is_err() {
                                return;
                            }
                        }
                        Err(e) => {
                            tracing::warn!("tcp accept: {e}");
                            tokio::time::sleep(Duration::from_millis(50)).await;
                        }
                    }
                }
            });
        }
        tokio::pin!(shutdown);
        let mut tick = tokio::time::interval(Duration::from_millis(
            crate::preset::timing::PHYSICS_DT_MS as u64,
        ));
        tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        let mut hb = tokio::time::interval(heartbeat_period);
        hb.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        let mut pace = Pace::new(&core.fc);
        let mut rbuf = vec![0u8; 65_536];
        loop {
            tokio::select! {
                biased;
                _ = &mut shutdown => break,
                (i, n, addr) = recv_any(&socks, &mut rbuf) => {
                    core.datagram(&socks, i, addr, &rbuf[..n]);
                }
                Some(ev) = ev_rx.recv() => match ev {
                    Event::Accepted(s, a) => core.accept(s, a, &ev_tx, &mut tasks),
                    Event::Msg(link, h, m) => {
                        core.routes.insert((h.system_id, h.component_id), link);
                        core.out.clear();
                        core.fc.handle(h, &m, &mut core.out);
                        core.dispatch(&socks, Some(link));
                    }
                    Event::Unknown(link, h, c) => {
                        core.routes.insert((h.system_id, h.component_id), link);
                        core.out.clear();
                        core.unknown_command(h, c);
                        core.dispatch(&socks, Some(link));
                    }
                    Event::Closed(link) => core.links.retain(|l| l.id != link),
                },
                _ = tick.tick(), if !lockstep => {
                    let n = pace.due(&core.fc);
                    if n > 0 {
                        core.out.clear();
                        core.fc.advance(n as u32, &mut core.out);
                        core.dispatch(&socks, None);
                    }
                }
                _ = hb.tick(), if lockstep => {
                    core.out.clear();
                    let m = core.fc.heartbeat();
                    core.out.push(Outgoing { msg: m, to: Dest::All });
                    core.dispatch(&socks, None);
                }
            }
        }
        tasks.abort_all();
        Ok(())
    }
}

/// Binds `cfg` and serves until `shutdown` completes.
pub async fn run(cfg: ServerConfig, shutdown: impl Future<Output = ()>) -> Result<(), ServerError> {
    Server::bind(cfg).await?.run(shutdown).await
}

/// Real-time pacing: substeps due from wall time and SIM_SPEEDUP.
struct Pace {
    /// Wall time of the last rebase.
    t0: Instant,
    /// Vehicle substeps at the last rebase.
    s0: u64,
    /// Speed-up since the last rebase.
    speedup: f64,
}

impl Pace {
    fn new(fc: &FlightController) -> Self {
        Self {
            t0: Instant::now(),
            s0: fc.substeps(),
            speedup: fc.speedup(),
        }
    }

    fn due(&mut self, fc: &FlightController) -> u64 {
        let now = Instant::now();
        if fc.speedup() != self.speedup {
            *self = Self::new(fc);
            return 0;
        }
        let dt = crate::preset::timing::PHYSICS_DT;
        let target = self.s0
            + (now.duration_since(self.t0).as_secs_f64() * self.speedup / dt).floor() as u64;
        let n = target.saturating_sub(fc.substeps());
        if n > MAX_SUBSTEPS_PER_TICK {
            // Too far behind (a stalled machine): run one tick's worth and fall behind.
            self.t0 = now;
            self.s0 = fc.substeps() + MAX_SUBSTEPS_PER_TICK;
            return MAX_SUBSTEPS_PER_TICK;
        }
        n
    }
}

/// Waits for a datagram on any socket: (socket index, length, source).
async fn recv_any(socks: &[UdpSocket], buf: &mut [u8]) -> (usize, usize, SocketAddr) {
    poll_fn(|cx| {
        for (i, s) in socks.iter().enumerate() {
            // Errors (ICMP port unreachable reported as ECONNREFUSED, ...) are transient.
            for _ in 0..16 {
                let mut rb = ReadBuf::new(&mut *buf);
                match s.poll_recv_from(cx, &mut rb) {
                    Poll::Ready(Ok(addr)) => return Poll::Ready((i, rb.filled().len(), addr)),
                    Poll::Ready(Err(e)) => tracing::trace!("udp recv: {e}"),
                    Poll::Pending => break,
                }
            }
        }
        Poll::Pending
    })
    .await
}

impl Core {
    fn accept(
        &mut self,
        s: TcpStream,
        addr: SocketAddr,
        ev_tx: &mpsc::Sender<Event>,
        tasks: &mut tokio::task::JoinSet<()>,
    ) {
        let _ = s.set_nodelay(true);
        let id = self.next_id;
        self.next_id += 1;
        tracing::info!("tcp client {addr} connected (link {id})");
        let (rd, mut wr) = s.into_split();
        let (tx, mut rx) = mpsc::channel::<Vec<u8>>(TCP_QUEUE);
        tasks.spawn(async move {
            while let Some(b) = rx.recv().await {
                if wr.write_all(&b).await.is_err() {
                    break;
                }
            }
        });
        let ev = ev_tx.clone();
        let signing = self.signing.clone();
        tasks.spawn(async move {
            let mut r = AsyncMavlinkReader::new(rd);
            loop {
                let e = match r
                    .read_any_raw_message_signed::<MavMessage>(signing.as_deref())
                    .await
                {
                    Ok(raw) => match frame::decode(&raw) {
                        Decoded::Msg(h, m) => Event::Msg(id, h, m),
                        Decoded::UnknownCommand(h, c) => Event::Unknown(id, h, c),
                        Decoded::Skip => continue,
                    },
                    Err(MessageReadError::Parse(_)) => continue,
                    Err(MessageReadError::Io(_)) => break,
                };
                if ev.send(e).await.is_err() {
                    return;
                }
            }
            tracing::info!("tcp client {addr} gone (link {id})");
            let _ = ev.send(Event::Closed(id)).await;
        });
        self.links.push(Link {
            id,
            kind: LinkKind::Tcp { tx },
            seq: 0,
            born: id,
        });
    }

    /// The link of UDP peer `addr` on socket `sock`, created on first contact.
    fn udp_link(&mut self, sock: usize, addr: SocketAddr) -> u64 {
        if let Some(l) = self.links.iter().find(
            |l| matches!(l.kind, LinkKind::Udp { sock: s, addr: a } if s == sock && a == addr),
        ) {
            return l.id;
        }
        let peers: Vec<(u64, u64)> = self
            .links
            .iter()
            .filter(|l| matches!(l.kind, LinkKind::Udp { sock: s, .. } if s == sock))
            .map(|l| (l.born, l.id))
            .collect();
        if peers.len() >= MAX_UDP_PEERS {
            if let Some(&(_, oldest)) = peers.iter().min() {
                self.links.retain(|l| l.id != oldest);
            }
        }
        let id = self.next_id;
        self.next_id += 1;
        tracing::info!("udp peer {addr} (link {id})");
        self.links.push(Link {
            id,
            kind: LinkKind::Udp { sock, addr },
            seq: 0,
            born: id,
        });
        id
    }

    fn datagram(&mut self, socks: &[UdpSocket], sock: usize, addr: SocketAddr, data: &[u8]) {
        let mut reader = MavlinkReader::with_capacity(0, data);
        let mut link = None;
        self.out.clear();
        loop {
            match reader.read_any_raw_message_signed::<MavMessage>(self.signing.as_deref()) {
                Ok(raw) => {
                    let d = frame::decode(&raw);
                    if matches!(d, Decoded::Skip) {
                        continue;
                    }
                    let h = frame::header(&raw);
                    let id = *link.get_or_insert_with(|| self.udp_link(sock, addr));
                    self.routes.insert((h.system_id, h.component_id), id);
                    match d {
                        Decoded::Msg(h, m) => self.fc.handle(h, &m, &mut self.out),
                        Decoded::UnknownCommand(h, c) => self.unknown_command(h, c),
                        Decoded::Skip => {}
                    }
                }
                Err(MessageReadError::Parse(_)) => continue,
                Err(MessageReadError::Io(_)) => break,
            }
        }
        if link.is_some() || !self.out.is_empty() {
            self.dispatch(socks, link);
        }
    }

    /// Queues COMMAND_ACK UNSUPPORTED for a command id outside the dialect addressed to this
    /// vehicle (ArduPilot answers every command it does not implement).
    fn unknown_command(&mut self, from: MavHeader, c: UnknownCommand) {
        let (sys, comp) = c.target;
        if (sys == 0 || sys == self.fc.system_id()) && (comp == 0 || comp == self.fc.component_id())
        {
            self.unknown.push((from, c));
        }
    }

    /// Sends `self.out` (and the raw acks of `self.unknown`) to their destinations; `from` is
    /// the link being answered.
    fn dispatch(&mut self, socks: &[UdpSocket], from: Option<u64>) {
        if self.out.is_empty() && self.unknown.is_empty() {
            return;
        }
        let sysid = self.fc.system_id() as u32;
        let compid = self.fc.component_id();
        let mut dead = Vec::new();
        for link in self.links.iter_mut() {
            self.buf.clear();
            let mut chunk_start = 0;
            for o in &self.out {
                let wanted = match o.to {
                    Dest::All => true,
                    Dest::Reply => from == Some(link.id),
                    Dest::Sys {
                        system_id,
                        component_id,
                    } => match self.routes.get(&(system_id, component_id)) {
                        Some(&l) => l == link.id,
                        None => true,
                    },
                };
                if !wanted {
                    continue;
                }
                let before = self.buf.len();
                let header = MavHeader {
                    system_id: sysid,
                    component_id: compid,
                    sequence: link.seq,
                };
                if mavlink::write_v2_msg_signed(
                    &mut self.buf,
                    header,
                    &o.msg,
                    self.signing.as_deref(),
                )
                .is_err()
                {
                    self.buf.truncate(before);
                    continue;
                }
                link.seq = link.seq.wrapping_add(1);
                if let LinkKind::Udp { sock, addr } = link.kind {
                    if self.buf.len() - chunk_start > MAX_DATAGRAM && before > chunk_start {
                        let _ = socks[sock].try_send_to(&self.buf[chunk_start..before], addr);
                        chunk_start = before;
                    }
                }
            }
            if from == Some(link.id) {
                for (h, c) in &self.unknown {
                    let header = MavHeader {
                        system_id: sysid,
                        component_id: compid,
                        sequence: link.seq,
                    };
                    link.seq = link.seq.wrapping_add(1);
                    self.buf.extend_from_slice(&frame::command_ack_frame(
                        header,
                        c.command,
                        mavlink::dialects::ardupilotmega::MavResult::MAV_RESULT_UNSUPPORTED,
                        (h.system_id as u8, h.component_id),
                        self.signing.as_deref(),
                    ));
                }
            }
            if self.buf.len() == chunk_start {
                continue;
            }
            match &link.kind {
                LinkKind::Udp { sock, addr } => {
                    if let Err(e) = socks[*sock].try_send_to(&self.buf[chunk_start..], *addr) {
                        tracing::trace!("udp send to {addr}: {e}");
                    }
                }
                LinkKind::Tcp { tx } => match tx.try_send(self.buf.clone()) {
                    Ok(()) => {}
                    Err(mpsc::error::TrySendError::Full(_)) => {
                        tracing::debug!("tcp link {} slow: frames dropped", link.id)
                    }
                    Err(mpsc::error::TrySendError::Closed(_)) => dead.push(link.id),
                },
            }
        }
        self.unknown.clear();
        if !dead.is_empty() {
            self.links.retain(|l| !dead.contains(&l.id));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn signing_keys_parse() {
        let k = parse_signing_key(&"0f".repeat(32)).expect("valid");
        assert_eq!(k, [0x0f; 32]);
        assert!(parse_signing_key("abc").is_err());
        assert!(parse_signing_key(&"zz".repeat(32)).is_err());
    }
}
