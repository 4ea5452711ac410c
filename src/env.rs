//! Gym-like training environments: `reset(seed) -> obs`, `step(action) -> reward, terminated,
//! truncated, outcome`, for task guidance or aiming and preset paper or small.
//!
//! One episode driver, [`Env`], over a [`Port`] to a vehicle that speaks MAVLink:
//! - [`MemPort`] (`offline`): the SITL's [`FlightController`] in lockstep behind an in-memory
//!   message queue (no socket, no serialization);
//! - [`SocketPort`] (`link:CONN`): a `skydrop-sitl --lockstep` over UDP or TCP.
//!
//! Both run the companion's telemetry -> observation -> reward/termination code on what the
//! vehicle sends, reset with the seeded MAV_CMD_USER_1, download mission and fence with the
//! companion's [`Download`], and release mid-period with MAV_CMD_USER_2 exactly as `fly`
//! does; so the same seed and actions give bit-identical observations, rewards and flags.

use crate::autopilot::Autopilot;
use crate::companion::{path_setpoint, setpoint, SetpointForm};
use crate::latency::{Clock, LatencyEstimator, LinkLatency};
use crate::link::Conn;
use crate::mdp::{
    self, derive, Derived, Kinematics, MissionGeom, ObsSpec, Outcome, RewardParams, Task,
};
use crate::mission::{
    self, cmd_id, command_long, Download, Failsafes, Mission, Next, Rules, StepPlan,
    DOWNLOAD_TRIES, MAV_CMD_USER_2,
};
use crate::telemetry::{ImpactReport, Telemetry};
use crate::wind::WindEstimator;
use mavlink::dialects::ardupilotmega::*;
use mavlink::MavHeader;
use skydrop_sitl::fc::{FcConfig, FlightController, Outgoing, Personality};
use skydrop_sitl::preset::{Preset, PresetConfig};
use skydrop_sitl::scenario::{SimParams, StartKind};
use std::collections::VecDeque;
use std::io::Write;
use std::time::{Duration, Instant};

/// Errors of an environment (a dead link, a vehicle that does not answer).
#[derive(Debug, thiserror::Error)]
pub enum EnvError {
    /// The socket failed.
    #[error("link: {0}")]
    Io(#[from] std::io::Error),
    /// The connection string is not one the link env supports.
    #[error("link env: {0}")]
    Conn(String),
    /// The vehicle did not answer in time.
    #[error("the vehicle stopped answering: {0}")]
    Timeout(String),
    /// The vehicle answered, but not usefully.
    #[error("vehicle: {0}")]
    Vehicle(String),
}

/// How the learner talks to the vehicle.
pub trait Port {
    /// Sends one message to the vehicle.
    fn send(&mut self, m: &MavMessage) -> Result<(), EnvError>;
    /// The next message from the vehicle, waiting at most `wait`; None when nothing came
    /// (an in-memory vehicle never makes anyone wait: None means nothing more is queued).
    fn recv(&mut self, wait: Duration) -> Result<Option<MavMessage>, EnvError>;
    /// A message already received, without waiting.
    fn try_recv(&mut self) -> Option<MavMessage>;
    /// The vehicle's true mean wind (N, E), where the simulator is in reach (offline); None
    /// over a link.
    fn true_mean_wind(&self) -> Option<[f64; 2]> {
        None
    }
}

const OWN: MavHeader = MavHeader {
    system_id: 255,
    component_id: 190,
    sequence: 0,
};

/// The flight controller behind an in-memory queue.
pub struct MemPort {
    /// The simulated vehicle.
    pub fc: FlightController,
    /// Reused output buffer of the controller.
    out: Vec<Outgoing>,
    /// What the vehicle sent, not yet read.
    queue: VecDeque<MavMessage>,
}

impl MemPort {
    /// A lockstep vehicle of `preset` with simulator parameters `sim`, as ArduPlane.
    pub fn new(preset: &PresetConfig, sim: &SimParams) -> Self {
        Self::with_personality(preset, sim, Personality::ArduPlane)
    }

    /// [`MemPort::new`] presenting itself as `personality`.
    pub fn with_personality(
        preset: &PresetConfig,
        sim: &SimParams,
        personality: Personality,
    ) -> Self {
        let mut cfg = FcConfig::new(preset.preset);
        cfg.preset = preset.clone();
        cfg.sim = sim.clone();
        cfg.lockstep = true;
        cfg.personality = personality;
        let sc = cfg.generate(0, StartKind::Guidance);
        Self {
            fc: FlightController::new(cfg, sc),
            out: Vec::with_capacity(32),
            queue: VecDeque::with_capacity(64),
        }
    }
}

impl Port for MemPort {
    fn send(&mut self, m: &MavMessage) -> Result<(), EnvError> {
        self.out.clear();
        self.fc.handle(OWN, m, &mut self.out);
        self.queue.extend(self.out.drain(..).map(|o| o.msg));
        Ok(())
    }
    fn recv(&mut self, _wait: Duration) -> Result<Option<MavMessage>, EnvError> {
        Ok(self.queue.pop_front())
    }
    fn try_recv(&mut self) -> Option<MavMessage> {
        self.queue.pop_front()
    }
    fn true_mean_wind(&self) -> Option<[f64; 2]> {
        Some(self.fc.mean_wind_ne())
    }
}

enum Sock {
    /// A UDP socket and the peer to answer (udpin: the first sender).
    Udp(std::net::UdpSocket, Option<std::net::SocketAddr>),
    /// A TCP stream: the `mavlink` crate's framing reads it (a frame split across reads, or
    /// several in one, is reassembled), a clone of the stream writes.
    Tcp {
        reader: mavlink::MavlinkReader<std::net::TcpStream>,
        writer: std::net::TcpStream,
    },
}

/// A lockstep SITL over a socket (`link:udpout:HOST:PORT`, `link:udpin:ADDR:PORT`,
/// `link:tcp:HOST:PORT`).
pub struct SocketPort {
    sock: Sock,
    /// Parsed messages not yet read.
    queue: VecDeque<MavMessage>,
    /// Outgoing sequence number.
    seq: u8,
    /// Receive buffer (UDP datagrams).
    buf: Vec<u8>,
    /// SET_ATTITUDE_TARGET frames written to the socket (proof that it really goes over it).
    pub setpoints_sent: u64,
}

impl SocketPort {
    /// Connects to a lockstep SITL.
    pub fn connect(conn: &str) -> Result<Self, EnvError> {
        let c = Conn::parse(conn).map_err(|e| EnvError::Conn(e.to_string()))?;
        let sock = match c {
            Conn::UdpOut(a) => {
                let s = std::net::UdpSocket::bind("0.0.0.0:0")?;
                s.connect(&a)?;
                Sock::Udp(s, None)
            }
            Conn::UdpIn(a) => Sock::Udp(std::net::UdpSocket::bind(&a)?, None),
            Conn::TcpOut(a) => {
                let s = std::net::TcpStream::connect(&a)?;
                s.set_nodelay(true)?;
                let writer = s.try_clone()?;
                Sock::Tcp {
                    reader: mavlink::MavlinkReader::new(s),
                    writer,
                }
            }
            other => {
                return Err(EnvError::Conn(format!(
                    "{other:?}: use udpout:, udpin: or tcp:"
                )))
            }
        };
        Ok(Self {
            sock,
            queue: VecDeque::new(),
            seq: 0,
            buf: vec![0u8; 65536],
            setpoints_sent: 0,
        })
    }
}

fn timed_out(e: &std::io::Error) -> bool {
    matches!(
        e.kind(),
        std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
    )
}

impl Port for SocketPort {
    fn send(&mut self, m: &MavMessage) -> Result<(), EnvError> {
        let h = MavHeader {
            sequence: self.seq,
            ..OWN
        };
        self.seq = self.seq.wrapping_add(1);
        let mut v = Vec::with_capacity(64);
        let _ = mavlink::write_v2_msg(&mut v, h, m);
        if matches!(m, MavMessage::SET_ATTITUDE_TARGET(_)) {
            self.setpoints_sent += 1;
        }
        match &mut self.sock {
            Sock::Udp(s, peer) => {
                match peer {
                    Some(p) => s.send_to(&v, *p)?,
                    None => s.send(&v)?,
                };
            }
            Sock::Tcp { writer, .. } => writer.write_all(&v)?,
        }
        Ok(())
    }

    fn recv(&mut self, wait: Duration) -> Result<Option<MavMessage>, EnvError> {
        let deadline = Instant::now() + wait;
        while self.queue.is_empty() {
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return Ok(None);
            }
            match &mut self.sock {
                Sock::Udp(s, peer) => {
                    s.set_read_timeout(Some(left))?;
                    let n = match s.recv_from(&mut self.buf) {
                        Ok((n, from)) => {
                            if peer.is_none() && s.peer_addr().is_err() {
                                *peer = Some(from);
                            }
                            n
                        }
                        Err(e) if timed_out(&e) => return Ok(None),
                        // ECONNREFUSED on loopback while the SITL is down: keep waiting.
                        Err(e) if e.kind() == std::io::ErrorKind::ConnectionRefused => {
                            std::thread::sleep(left.min(Duration::from_millis(50)));
                            continue;
                        }
                        Err(e) => return Err(e.into()),
                    };
                    // A datagram holds whole frames.
                    let mut r = mavlink::MavlinkReader::new(&self.buf[..n]);
                    loop {
                        match r.read_any_message::<MavMessage>() {
                            Ok((_, m)) => self.queue.push_back(m),
                            Err(mavlink::error::MessageReadError::Io(_)) => break,
                            Err(_) => {}
                        }
                    }
                }
                Sock::Tcp { reader, writer } => {
                    writer.set_read_timeout(Some(left))?;
                    // The reader keeps a partial frame across a timed-out read.
                    match reader.read_any_message::<MavMessage>() {
                        Ok((_, m)) => self.queue.push_back(m),
                        Err(mavlink::error::MessageReadError::Io(e)) if timed_out(&e) => {
                            return Ok(None)
                        }
                        Err(mavlink::error::MessageReadError::Io(e))
                            if e.kind() == std::io::ErrorKind::UnexpectedEof =>
                        {
                            return Err(EnvError::Timeout("the TCP connection closed".into()))
                        }
                        Err(mavlink::error::MessageReadError::Io(e)) => return Err(e.into()),
                        // A bad CRC or an unknown message: skipped, as the SITL does.
                        Err(_) => {}
                    }
                }
            }
        }
        Ok(self.queue.pop_front())
    }

    fn try_recv(&mut self) -> Option<MavMessage> {
        self.queue.pop_front()
    }
}

/// The companion's impact predictor (`--impact-model`; `train`'s `impact_model`).
#[derive(
    Debug,
    Clone,
    Copy,
    PartialEq,
    Eq,
    Default,
    serde::Serialize,
    serde::Deserialize,
    clap::ValueEnum,
)]
#[serde(rename_all = "lowercase")]
pub enum ImpactModel {
    /// The fall and wind read once at the start (as training and eval).
    #[default]
    Cached,
    /// The fall recomputed on every fix from the air speed and height, the newest wind.
    Live,
    /// As `live`, but in the mean wind: the reported WIND low-pass filtered
    /// ([`mdp::MeanWind`], time constant [`mdp::WIND_MEAN_TAU_S`]), for a gust that goes
    /// on through the fall (`--gust-fall evolving`; a real one) rather than one held.
    #[serde(rename = "live-mean")]
    LiveMean,
    /// As `live`, in the companion's own mean-wind estimate ([`crate::wind::WindEstimator`]:
    /// the wind triangle from the ground velocity, heading and airspeed, fused with WIND): a
    /// WIND that starts wrong and converges, as a real autopilot's does, does not hold it.
    Estimated,
}

impl ImpactModel {
    /// The wind the geometry follows ([`MissionGeom::follow`]) given the newest WIND, the
    /// mean of the WINDs so far and the companion's estimate; None for `cached`, which follows
    /// nothing.
    pub fn follow_wind(
        self,
        newest: [f64; 2],
        mean: &mdp::MeanWind,
        est: &WindEstimator,
    ) -> Option<[f64; 2]> {
        match self {
            ImpactModel::Cached => None,
            ImpactModel::Live => Some(newest),
            ImpactModel::LiveMean => Some(mean.mean().unwrap_or(newest)),
            ImpactModel::Estimated => Some(est.estimate().map_or(newest, |e| e.wind_ne)),
        }
    }
}

/// Configuration of an environment.
#[derive(Debug, Clone)]
pub struct EnvConfig {
    /// Preset numbers.
    pub preset: PresetConfig,
    /// Simulator parameters (offline only; a link SITL has its own).
    pub sim: SimParams,
    /// The task the episodes train.
    pub task: Task,
    /// Reward.
    pub reward: RewardParams,
    /// Observation layout.
    pub obs_spec: ObsSpec,
    /// The flight's failsafes (an evaluated mission flies with `fly`'s); None for training:
    /// the MDP's terminations only.
    pub failsafes: Option<Failsafes>,
    /// Release this many ms before the predicted instant (`fly --release-lead-ms`).
    pub release_lead_ms: f64,
    /// The link latency the companion compensates (`fly --link-latency-ms`; `Fixed(0)` =
    /// none, as training uses): observations, rewards and the release are of the state
    /// predicted for when the action acts ([`Mission::seen`]). `Auto` measures it as `fly`
    /// does: a TIMESYNC with every step, on the vehicle's clock (the env advances it).
    pub link_latency: LinkLatency,
    /// The impact predictor (`fly --impact-model`): `live` follows the vehicle, on every
    /// fix the wind becomes the newest WIND (mean and gust) and the still-air fall is
    /// recomputed ([`MissionGeom::follow`]); `live-mean` the same in the filtered mean wind;
    /// `cached`: both read once at the reset.
    pub impact_model: ImpactModel,
    /// The autopilot the offline vehicle presents itself as (a link SITL has its own): the
    /// env flies PX4 as `fly` does (OFFBOARD entered with a setpoint, path setpoints,
    /// WIND_COV, the gripper's IN_PROGRESS).
    pub personality: Personality,
    /// `--min-hit-probability`: at the release instant, a predicted P(hit) below this keeps
    /// the payload and ends the episode `no_drop` (0: every release is made).
    pub min_hit_probability: f64,
    /// `--max-passes`: a declined release goes round for another pass while passes are left
    /// ([`Mission::go_around`]; a mission episode only: the go-around is flown by guidance).
    pub max_passes: u32,
    /// `drop_alt_min_m` / `drop_alt_max_m` (above home, m): guidance picks the drop height
    /// with the best odds in this range and commands it (ArduPlane:
    /// MAV_CMD_GUIDED_CHANGE_ALTITUDE; PX4: the path setpoints' altitude), aiming waits until
    /// the vehicle is there ([`Mission::drop_height`]); None = the height flown.
    pub drop_alt: crate::mission::DropAlt,
}

impl EnvConfig {
    /// The default observation spec of a task (eq10 guidance, eq11 aiming).
    pub fn new(preset: Preset, task: Task, reward: RewardParams) -> Self {
        Self {
            preset: preset.config(),
            sim: SimParams::default(),
            task,
            reward,
            obs_spec: if task == Task::Guidance {
                ObsSpec::Eq10
            } else {
                ObsSpec::Eq11
            },
            failsafes: None,
            release_lead_ms: 0.0,
            link_latency: LinkLatency::Fixed(0.0),
            impact_model: ImpactModel::Cached,
            personality: Personality::ArduPlane,
            min_hit_probability: 0.0,
            max_passes: 1,
            drop_alt: Default::default(),
        }
    }
}

/// The result of one step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepOut {
    /// Reward of the transition.
    pub reward: f64,
    /// A terminal state (success or failure): no bootstrapping.
    pub terminated: bool,
    /// The step limit T: bootstrap through it.
    pub truncated: bool,
    /// How the episode ended, when it did.
    pub outcome: Option<Outcome>,
    /// Aiming: the predicted impact error at release.
    pub release_err: Option<f64>,
    /// Aiming with a precision bonus on the real impact: the SITL's impact report of this
    /// release (None: not released, or no report came).
    pub impact: Option<ImpactReport>,
}

/// How long the learner waits for the vehicle before calling the link dead.
pub const LINK_WAIT: Duration = Duration::from_secs(3);

/// The episode driver over any [`Port`].
pub struct Env<P: Port> {
    /// The vehicle.
    pub port: P,
    /// Configuration.
    pub cfg: EnvConfig,
    /// Telemetry of the current episode.
    pub tel: Telemetry,
    /// The mission of the current episode (geometry, task, decisions, clock): the machine
    /// `fly` flies with.
    mission: Option<Mission>,
    /// Kinematics of the current state.
    k: Kinematics,
    /// The telemetry's kinematics (`k` is the state predicted from it under a compensated
    /// link latency, else the same).
    k_tel: Kinematics,
    /// Derived quantities of the current state.
    d: Option<Derived>,
    /// Observation scales of the spec.
    scales: Vec<f64>,
    /// Current observation.
    obs: Vec<f32>,
    /// The vehicle's (sysid, compid).
    target: (u8, u8),
    /// Episode over.
    done: bool,
    /// The episode's payload is released and its fall waited for (the precision bonus on
    /// the real impact): the report, so [`Env::release_and_wait`] does not release twice.
    fallen: Option<Option<ImpactReport>>,
    /// The episode's mean wind (`impact_model` live-mean), from the reset on.
    wind_mean: mdp::MeanWind,
    /// The episode's link latency measurement (`link_latency` auto).
    latency: LatencyEstimator,
    /// The episode's wind estimate (`impact_model` estimated; kept for every model, so eval
    /// can report its error).
    wind_est: WindEstimator,
    /// The altitude PX4 path setpoints hold, m AMSL (the reset's).
    hold_alt_amsl_m: f64,
    /// The episode's WIND samples (the drop's odds).
    wind_samples: crate::odds::WindSamples,
    /// The odds predicted at the episode's release.
    release_odds: Option<crate::odds::DropOdds>,
    /// The odds of the releases declined this episode, one per pass.
    declined: Vec<crate::odds::DropOdds>,
}

/// The offline environment.
pub type OfflineEnv = Env<MemPort>;
/// The link environment.
pub type LinkEnv = Env<SocketPort>;

impl OfflineEnv {
    /// An offline environment: the flight controller behind an in-memory queue.
    pub fn offline(cfg: EnvConfig) -> Self {
        let port = MemPort::with_personality(&cfg.preset, &cfg.sim, cfg.personality);
        Env::new(port, cfg)
    }
}

impl LinkEnv {
    /// A link environment against a lockstep SITL at `conn`.
    pub fn link(conn: &str, cfg: EnvConfig) -> Result<Self, EnvError> {
        Ok(Env::new(SocketPort::connect(conn)?, cfg))
    }
}

impl<P: Port> Env<P> {
    /// Wraps a port.
    pub fn new(port: P, cfg: EnvConfig) -> Self {
        let scales = cfg.obs_spec.scales(&cfg.preset);
        Self {
            port,
            cfg,
            tel: Telemetry::default(),
            mission: None,
            k: Kinematics::default(),
            k_tel: Kinematics::default(),
            d: None,
            scales,
            obs: Vec::with_capacity(16),
            target: (1, 1),
            done: true,
            fallen: None,
            wind_mean: mdp::MeanWind::new(mdp::WIND_MEAN_TAU_S),
            latency: LatencyEstimator::new(Clock::Vehicle, 1, OWN.system_id as u8),
            wind_est: WindEstimator::new(),
            hold_alt_amsl_m: 0.0,
            wind_samples: crate::odds::WindSamples::new(),
            release_odds: None,
            declined: Vec::new(),
        }
    }

    /// The odds predicted at this episode's release ([`crate::odds`]), once released.
    pub fn release_odds(&self) -> Option<crate::odds::DropOdds> {
        self.release_odds
    }

    /// The odds of the releases declined this episode (`--min-hit-probability`), one per
    /// pass, oldest first.
    pub fn declined_odds(&self) -> &[crate::odds::DropOdds] {
        &self.declined
    }

    /// The ground's height AMSL (home's; 0 before HOME_POSITION).
    fn ground_amsl_m(&self) -> f64 {
        self.tel.home.map_or(0.0, |h| h.geo.alt_m)
    }

    /// Passes over the drop zone begun this episode.
    pub fn passes(&self) -> u32 {
        self.mission.as_ref().map_or(0, |m| m.passes)
    }

    /// The observation dimension.
    pub fn obs_dim(&self) -> usize {
        self.cfg.obs_spec.dim()
    }

    /// The current observation.
    pub fn obs(&self) -> &[f32] {
        &self.obs
    }

    /// The current kinematics: the state the next action acts from (the telemetry's, or
    /// under a compensated link latency the one predicted from it).
    pub fn kinematics(&self) -> &Kinematics {
        &self.k
    }

    /// The current kinematics as the telemetry reported them (where the vehicle was).
    pub fn telemetry_kinematics(&self) -> &Kinematics {
        &self.k_tel
    }

    /// The wind the vehicle reported last (WIND, gust included), north and east, m/s.
    pub fn telemetry_wind(&self) -> [f64; 2] {
        self.tel.wind_ne
    }

    /// The vehicle clock of the newest telemetry, ms (None before any arrived).
    pub fn telemetry_time_ms(&self) -> Option<u64> {
        self.tel.time_ms()
    }

    /// The nearest threat edge of the state the telemetry reported, m (what a flight's
    /// `min_threat_edge_m` is made of); None before a reset.
    pub fn telemetry_min_edge(&self) -> Option<f64> {
        let d = self.d.as_ref()?;
        if self.k_tel == self.k {
            return Some(d.min_edge);
        }
        Some(derive(&self.k_tel, &self.mission.as_ref()?.geom).min_edge)
    }

    /// The current derived quantities.
    pub fn derived(&self) -> Option<&Derived> {
        self.d.as_ref()
    }

    /// The mission geometry of the current episode.
    pub fn geom(&self) -> Option<&MissionGeom> {
        self.mission.as_ref().map(|m| &m.geom)
    }

    /// The task being flown (a mission hands over guidance -> aiming).
    pub fn task(&self) -> Task {
        self.mission.as_ref().map_or(self.cfg.task, |m| m.task)
    }

    /// Decisions taken in the current task.
    pub fn steps(&self) -> u32 {
        self.mission.as_ref().map_or(0, |m| m.steps)
    }

    fn recv(&mut self) -> Result<MavMessage, EnvError> {
        match self.port.recv(LINK_WAIT)? {
            Some(m) => {
                self.take(&m);
                Ok(m)
            }
            None => Err(EnvError::Timeout("no message".into())),
        }
    }

    /// What a message from the vehicle tells: telemetry, or a TIMESYNC reply.
    fn take(&mut self, m: &MavMessage) {
        if let MavMessage::TIMESYNC(t) = m {
            self.latency.on_timesync(self.target.0, t, 0);
        }
        self.tel.update(m);
    }

    /// The true mean wind now, where the simulator is in reach (offline).
    pub fn true_mean_wind(&self) -> Option<[f64; 2]> {
        self.port.true_mean_wind()
    }

    /// The companion's wind estimate now.
    pub fn wind_estimate(&self) -> Option<crate::wind::WindEstimate> {
        self.wind_est.estimate()
    }

    /// The episode's TIMESYNC samples of the link latency, ms (`link_latency` auto).
    pub fn latency_samples(&self) -> &[f64] {
        self.latency.samples()
    }

    /// The link latency compensated now, ms.
    pub fn compensated_latency_ms(&self) -> f64 {
        self.mission
            .as_ref()
            .map_or(0.0, |m| m.rules.link_latency_ms)
    }

    /// Sends a command and waits for its ack (3 tries on a link).
    fn command(&mut self, cmd: MavCmd, p: [f32; 3]) -> Result<MavResult, EnvError> {
        self.command_msg(command_long(self.target, cmd, p))
    }

    /// The drop height `h_m` above home (ground `ground_amsl_m`) commanded: ArduPlane's
    /// MAV_CMD_GUIDED_CHANGE_ALTITUDE (refused: an error), PX4's path setpoints' altitude.
    fn command_height(&mut self, h_m: f64, ground_amsl_m: f64) -> Result<(), EnvError> {
        if self.tel.autopilot == Autopilot::Px4 {
            self.hold_alt_amsl_m = ground_amsl_m + h_m;
            return Ok(());
        }
        let r = self.command_msg(mission::change_altitude(self.target, h_m))?;
        if r != MavResult::MAV_RESULT_ACCEPTED {
            return Err(EnvError::Vehicle(format!(
                "GUIDED_CHANGE_ALTITUDE to {h_m:.0} m refused: {r:?}"
            )));
        }
        Ok(())
    }

    /// Sends a COMMAND_LONG or COMMAND_INT and waits for its ack (3 tries on a link).
    fn command_msg(&mut self, m: MavMessage) -> Result<MavResult, EnvError> {
        let cmd = match &m {
            MavMessage::COMMAND_LONG(c) => c.command,
            MavMessage::COMMAND_INT(c) => c.command,
            _ => return Err(EnvError::Vehicle("not a command".into())),
        };
        for _ in 0..3 {
            self.port.send(&m)?;
            loop {
                match self.recv() {
                    Ok(MavMessage::COMMAND_ACK(a)) if a.command == cmd => return Ok(a.result),
                    Ok(_) => {}
                    Err(EnvError::Timeout(_)) => break,
                    Err(e) => return Err(e),
                }
            }
        }
        Err(EnvError::Timeout(format!("no COMMAND_ACK for {cmd:?}")))
    }

    /// Reads until the burst of a new vehicle time (GLOBAL_POSITION_INT and ATTITUDE of the
    /// same time_boot_ms, after `before`), then whatever is already queued.
    fn wait_burst(&mut self, before: Option<u64>) -> Result<(), EnvError> {
        loop {
            self.recv()?;
            if self.tel.burst_complete(before) {
                break;
            }
        }
        while let Some(m) = self.port.try_recv() {
            self.take(&m);
        }
        Ok(())
    }

    fn download(&mut self, ty: MavMissionType) -> Result<Vec<MISSION_ITEM_INT_DATA>, EnvError> {
        let mut d = Download::new(ty, self.target);
        while !d.done() {
            let mut ok = false;
            for _ in 0..DOWNLOAD_TRIES {
                self.port.send(&d.request())?;
                loop {
                    match self.recv() {
                        Ok(m) if d.on(&m) => {
                            ok = true;
                            break;
                        }
                        Ok(_) => {}
                        Err(EnvError::Timeout(_)) => break,
                        Err(e) => return Err(e),
                    }
                }
                if ok {
                    break;
                }
            }
            if !ok {
                return Err(EnvError::Timeout(d.waiting_for()));
            }
        }
        self.port.send(&d.ack())?;
        Ok(d.items)
    }

    /// Starts the episode of `seed` (guidance or aiming start per the task) and returns its
    /// first observation.
    pub fn reset(&mut self, seed: u32) -> Result<&[f32], EnvError> {
        self.mission = None;
        self.fallen = None;
        let task = self.cfg.task;
        // Keep home across episodes (it never moves); start the rest afresh.
        let home = self.tel.home;
        self.tel = Telemetry {
            home,
            ..Telemetry::default()
        };
        let r = self.command_msg(mission::reset(self.target, seed, task == Task::Aiming))?;
        if r != MavResult::MAV_RESULT_ACCEPTED {
            return Err(EnvError::Vehicle(format!(
                "reset refused: {r:?} (is it a skydrop-sitl --lockstep?)"
            )));
        }
        // The burst after the ack: forget any fix read before it.
        self.tel.fix = None;
        self.tel.roll_time_ms = None;
        self.tel.wind_time_ms = None;
        self.wait_burst(None)?;
        if self.tel.home.is_none() {
            self.command(MavCmd::MAV_CMD_REQUEST_MESSAGE, [242.0, 0.0, 0.0])?;
            while self.tel.home.is_none() {
                self.recv()?;
            }
        }
        let items = self.download(MavMissionType::MAV_MISSION_TYPE_MISSION)?;
        let fence = self.download(MavMissionType::MAV_MISSION_TYPE_FENCE)?;
        let ap = self.tel.autopilot_seen.unwrap_or_default();
        self.tel.autopilot = ap;
        if ap == Autopilot::Px4 {
            // As `fly`: OFFBOARD only with a setpoint stream, so one wings-level path
            // setpoint first, acting without advancing (MAV_CMD_USER_2 k = 0).
            self.command(cmd_id(MAV_CMD_USER_2), [0.0, 1.0, 0.0])?;
            self.hold_alt_amsl_m = self.tel.fix.map_or(0.0, |f| f64::from(f.alt_mm) / 1000.0);
            let k = self
                .tel
                .kinematics()
                .ok_or_else(|| EnvError::Vehicle("no position".into()))?;
            let sp = self.setpoint_msg(&k, 0.0);
            self.port.send(&sp)?;
            self.wait_burst_at()?;
        }
        let p = ap.set_mode_params(ap.commanding_mode());
        let r = self.command(MavCmd::MAV_CMD_DO_SET_MODE, [p[0], p[1], p[2]])?;
        if r != MavResult::MAV_RESULT_ACCEPTED {
            return Err(EnvError::Vehicle(format!(
                "{} refused: {r:?}",
                ap.mode_name(ap.commanding_mode())
            )));
        }
        let home = self
            .tel
            .home
            .ok_or_else(|| EnvError::Vehicle("no HOME_POSITION".into()))?;
        let tgt = mission::target_item(&items, None)
            .ok_or_else(|| EnvError::Vehicle("the mission has no target".into()))?;
        let target = mission::item_ned(&home, tgt);
        let threats = mission::threats(&home, &fence);
        let k = self
            .tel
            .kinematics()
            .ok_or_else(|| EnvError::Vehicle("no position".into()))?;
        let geom = mission::geometry(
            &self.cfg.preset,
            &home,
            target,
            threats,
            &k,
            self.tel.airspeed,
            self.tel.wind_ne,
        );
        let mut rules = Rules::episode(&self.cfg.preset);
        rules.failsafes = self.cfg.failsafes;
        rules.release_lead_ms = self.cfg.release_lead_ms;
        rules.max_passes = self.cfg.max_passes.max(1);
        rules.drop_alt = self.cfg.drop_alt;
        self.latency = LatencyEstimator::new(Clock::Vehicle, self.target.0, OWN.system_id as u8);
        rules.link_latency_ms = self.cfg.link_latency.compensate_ms(&self.latency, 1.0);
        let mut m = Mission::new(geom, rules, Some(task), &k);
        self.wind_mean = mdp::MeanWind::new(mdp::WIND_MEAN_TAU_S);
        self.wind_est = WindEstimator::new();
        self.wind_samples = crate::odds::WindSamples::new();
        self.release_odds = None;
        self.declined.clear();
        self.follow(&mut m.geom, &k);
        self.k_tel = k;
        let k = m.seen(&k);
        let d = derive(&k, &m.geom);
        self.set_derived(k, &m.geom, d);
        self.mission = Some(m);
        self.done = false;
        Ok(&self.obs)
    }

    /// `impact_model` live: the geometry follows the fix `k` and the newest WIND (or
    /// live-mean: the mean of the WINDs so far), as `fly`'s does.
    fn follow(&mut self, g: &mut MissionGeom, k: &Kinematics) {
        if let Some(t) = self.tel.wind_time_ms {
            self.wind_mean.update(self.tel.wind_ne, t);
            self.wind_samples.push(t, self.tel.wind_ne);
        }
        self.wind_est.update(
            k.time_ms,
            [k.vn, k.ve],
            self.tel.yaw,
            self.tel.airspeed,
            self.tel.wind_time_ms.map(|_| self.tel.wind_ne),
        );
        let wind =
            self.cfg
                .impact_model
                .follow_wind(self.tel.wind_ne, &self.wind_mean, &self.wind_est);
        if let (Some(wind), Some(home)) = (wind, self.tel.home) {
            g.follow(k, wind, &self.cfg.preset, home.geo.alt_m);
        }
    }

    fn set_derived(&mut self, k: Kinematics, g: &MissionGeom, d: Derived) {
        mdp::observation(self.cfg.obs_spec, &self.scales, &k, g, &d, &mut self.obs);
        self.d = Some(d);
        self.k = k;
    }

    /// The observation layout from the next reset (or hand-over) on.
    pub fn set_obs_spec(&mut self, spec: ObsSpec) {
        self.cfg.obs_spec = spec;
        self.scales = spec.scales(&self.cfg.preset);
    }

    /// A mission's hand-over to aiming after guidance succeeded: the episode goes on in
    /// aiming, observed with `spec`.
    pub fn hand_over(&mut self, spec: ObsSpec) -> Result<&[f32], EnvError> {
        self.set_obs_spec(spec);
        let Some(mut m) = self.mission.take() else {
            return Err(EnvError::Vehicle("hand-over before reset".into()));
        };
        m.hand_over();
        let (k, d) = (self.k, derive(&self.k, &m.geom));
        self.set_derived(k, &m.geom, d);
        self.mission = Some(m);
        self.done = false;
        Ok(&self.obs)
    }

    /// One decision: the normalised action in [-1, 1] (N_z = N_z max * action).
    pub fn step(&mut self, action: f32) -> Result<StepOut, EnvError> {
        // The mission is moved out for the step (not cloned: it holds the threat list) and
        // always put back, also when the vehicle fails.
        let (Some(mut m), Some(d)) = (self.mission.take(), self.d) else {
            return Err(EnvError::Vehicle("step before reset".into()));
        };
        let r = self.step_in(action, &mut m, d);
        self.mission = Some(m);
        let mut out = r?;
        let p = self.cfg.reward;
        if out.release_err.is_some()
            && p.precision != 0.0
            && p.precision_error == mdp::PrecisionError::Real
        {
            let rep = self.release_and_wait()?;
            self.fallen = Some(rep);
            out.impact = rep;
            if let (Some(r), Some(g)) = (rep, self.geom()) {
                out.reward += mdp::precision_bonus(&p, g, r.err_m);
            }
        }
        Ok(out)
    }

    fn step_in(&mut self, action: f32, m: &mut Mission, d: Derived) -> Result<StepOut, EnvError> {
        if self.done {
            return Err(EnvError::Vehicle("step after the episode ended".into()));
        }
        let k = self.k;
        let nz = m.act(action, k.time_ms);
        let sp = self.setpoint_msg(&k, nz);
        let before = self.tel.time_ms();
        let mut end = None;
        let mut release_err = None;
        if self.cfg.link_latency.measures() {
            // As `fly` in lockstep: one round trip per step, stamped on the vehicle's clock.
            let now_ns = before.map_or(0, |t| t as i64 * 1_000_000);
            let req = self.latency.request(now_ns, self.target.1);
            self.port.send(&req)?;
        }
        let mut plan = m.plan(&k);
        if let (StepPlan::Release { substeps, .. }, true) =
            (plan, self.cfg.min_hit_probability > 0.0)
        {
            // `--min-hit-probability` decides on the odds of the state the payload will leave
            // from as the companion's model predicts it (over a latent link, where the vehicle
            // is when it acts), as `fly` does.
            let at = m.release_state(&k, substeps);
            let odds = crate::odds::of_release(
                &self.wind_samples,
                &at,
                &m.geom,
                &self.cfg.preset.payload,
                self.ground_amsl_m(),
            );
            if odds.p_hit < self.cfg.min_hit_probability {
                self.release_odds = Some(odds);
                self.declined.push(odds);
                // No blind drop: keep the payload and fly the period out; go round for another
                // pass when one is left (`--max-passes`), else end `no_drop`.
                if !m.go_around() {
                    end = Some(Outcome::NoDrop);
                }
                plan = StepPlan::Full;
            }
        }
        match plan {
            StepPlan::Release {
                substeps,
                predicted_err,
            } => {
                if substeps > 0 {
                    self.command_msg(mission::advance(self.target, substeps, true))?;
                    self.port.send(&sp)?;
                    self.wait_burst(before)?;
                }
                end = Some(Outcome::Success);
                release_err = Some(predicted_err);
            }
            StepPlan::Full => {
                self.port.send(&sp)?;
                self.wait_burst(before)?;
            }
        }
        self.k_tel = self
            .tel
            .kinematics()
            .ok_or_else(|| EnvError::Vehicle("no position".into()))?;
        let kt = self.k_tel;
        self.follow(&mut m.geom, &kt);
        if let Some(home) = self.tel.home {
            if let Some(h) =
                m.drop_height(&kt, &self.wind_samples, &self.cfg.preset, home.geo.alt_m)
            {
                self.command_height(h, home.geo.alt_m)?;
            }
        }
        m.rules.link_latency_ms = self.cfg.link_latency.compensate_ms(&self.latency, 1.0);
        let k2 = m.seen(&self.k_tel);
        if release_err.is_some() {
            // The odds reported for a release made: of the release state the telemetry shows
            // right after it (over a latent link, brought to when the release acted).
            self.release_odds = Some(crate::odds::of_release(
                &self.wind_samples,
                &k2,
                &m.geom,
                &self.cfg.preset.payload,
                self.ground_amsl_m(),
            ));
        }
        let d2 = derive(&k2, &m.geom);
        let mut truncated = false;
        if end.is_none() {
            // The decision state after a full period is on the next mark: Decide, or an end.
            match m.on_fix(&k2, &d2, self.tel.breach) {
                Next::Terminal(o) | Next::Failsafe(o, _) => end = Some(o),
                Next::Truncated => truncated = true,
                Next::Decide(_) | Next::Hold => {}
            }
        }
        let reward_end = if truncated {
            Some(Outcome::Timeout)
        } else {
            end
        };
        let mut reward = mdp::reward(&self.cfg.reward, m.task, &m.geom, &d, &d2, reward_end);
        if let Some(e) = release_err {
            if self.cfg.reward.precision_error == mdp::PrecisionError::Predicted {
                reward += mdp::precision_bonus(&self.cfg.reward, &m.geom, e);
            }
        }
        self.set_derived(k2, &m.geom, d2);
        let terminated = end.is_some();
        self.done = terminated || truncated;
        Ok(StepOut {
            reward,
            terminated,
            truncated,
            outcome: reward_end,
            release_err,
            impact: None,
        })
    }

    /// Full missions: releases the payload now (DO_GRIPPER) and steps the lockstep vehicle
    /// until it reports the impact (at most fall time + 5 s of vehicle time).
    pub fn release_and_wait(&mut self) -> Result<Option<ImpactReport>, EnvError> {
        if let Some(rep) = self.fallen {
            // Released and waited for by the step (the precision bonus on the real impact).
            return Ok(rep);
        }
        let r = self.command(MavCmd::MAV_CMD_DO_GRIPPER, [1.0, 0.0, 0.0])?;
        // PX4's payload deliverer: IN_PROGRESS as the payload leaves.
        if r != MavResult::MAV_RESULT_ACCEPTED && r != MavResult::MAV_RESULT_IN_PROGRESS {
            return Err(EnvError::Vehicle(format!("DO_GRIPPER refused: {r:?}")));
        }
        let fall_s = self.geom().map_or(60.0, |g| g.fall.fall_time_s);
        let limit = mission::impact_deadline_ms(self.k.time_ms, fall_s);
        self.tel.impact = None;
        loop {
            if let Some(r) = self.tel.impact.filter(|r| r.have == [true; 3]) {
                return Ok(Some(r));
            }
            if self.tel.time_ms().unwrap_or(0) >= limit {
                return Ok(None);
            }
            let before = self.tel.time_ms();
            let m = mission::advance(
                self.target,
                skydrop_sitl::preset::timing::SUBSTEPS_PER_DECISION,
                false,
            );
            self.port.send(&m)?;
            self.wait_burst(before)?;
        }
    }

    /// The turn setpoint for `nz` from state `k`: ArduPlane's bank, PX4's path (as `fly`).
    fn setpoint_msg(&self, k: &Kinematics, nz: f64) -> MavMessage {
        match (self.tel.autopilot, self.tel.home) {
            (Autopilot::Px4, Some(home)) => path_setpoint(
                self.target,
                &home,
                k,
                self.hold_alt_amsl_m,
                nz,
                k.time_ms as u32,
            ),
            _ => setpoint(
                self.target,
                SetpointForm::Bank,
                nz,
                k.groundspeed(),
                k.time_ms as u32,
            ),
        }
    }

    /// Waits for a burst that ends with the wind message, of any time (a setpoint that did
    /// not advance the vehicle).
    fn wait_burst_at(&mut self) -> Result<(), EnvError> {
        let wind = self.tel.autopilot.wind_message_id();
        loop {
            let m = self.recv()?;
            if mavlink::Message::message_id(&m) == wind {
                return Ok(());
            }
        }
    }

    /// The vehicle reported a fence breach in this episode.
    pub fn breached(&self) -> bool {
        self.tel.breach
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn offline_episodes_run_and_are_deterministic() {
        let cfg = EnvConfig::new(Preset::Small, Task::Guidance, RewardParams::default());
        let mut a = OfflineEnv::offline(cfg.clone());
        let mut b = OfflineEnv::offline(cfg);
        let o1 = a.reset(5).expect("reset").to_vec();
        let o2 = b.reset(5).expect("reset").to_vec();
        assert_eq!(o1, o2);
        assert_eq!(o1.len(), 11);
        for i in 0..50 {
            let act = ((i as f32) * 0.1).sin();
            let s1 = a.step(act).expect("step");
            let s2 = b.step(act).expect("step");
            assert_eq!(s1, s2);
            assert_eq!(a.obs(), b.obs());
            if s1.terminated || s1.truncated {
                break;
            }
        }
    }

    #[test]
    fn aiming_with_the_expert_releases_within_r_fine() {
        let cfg = EnvConfig::new(Preset::Small, Task::Aiming, RewardParams::default());
        let mut env = OfflineEnv::offline(cfg);
        let ok = (0..20u32)
            .filter_map(|seed| expert_release(&mut env, seed))
            .filter(|s| s.release_err.is_some_and(|e| e <= 10.0))
            .count();
        assert!(ok >= 18, "{ok}/20");
    }

    /// Flies one aiming episode of `seed` with the expert; returns the releasing step.
    fn expert_release(env: &mut OfflineEnv, seed: u32) -> Option<StepOut> {
        env.reset(seed).expect("reset");
        loop {
            let (k, g, d) = (
                *env.kinematics(),
                env.geom().cloned().expect("geom"),
                *env.derived().expect("d"),
            );
            let nz = crate::expert::command(Task::Aiming, &k, &g, &d, 1.0);
            let s = env.step(nz as f32).expect("step");
            if s.terminated || s.truncated {
                return (s.outcome == Some(Outcome::Success)).then_some(s);
            }
        }
    }

    #[test]
    fn the_precision_bonus_pays_for_the_predicted_or_the_real_impact() {
        let sparse = RewardParams {
            kind: mdp::RewardKind::Sparse,
            ..Default::default()
        };
        let with = |precision, precision_error| RewardParams {
            precision,
            precision_error,
            ..sparse
        };
        let mut plain = OfflineEnv::offline(EnvConfig::new(Preset::Small, Task::Aiming, sparse));
        let mut pred = OfflineEnv::offline(EnvConfig::new(
            Preset::Small,
            Task::Aiming,
            with(2.0, mdp::PrecisionError::Predicted),
        ));
        let mut real = OfflineEnv::offline(EnvConfig::new(
            Preset::Small,
            Task::Aiming,
            with(2.0, mdp::PrecisionError::Real),
        ));
        let mut checked = 0;
        for seed in 0..6u32 {
            let (Some(a), Some(b), Some(c)) = (
                expert_release(&mut plain, seed),
                expert_release(&mut pred, seed),
                expert_release(&mut real, seed),
            ) else {
                continue;
            };
            // The same flight in all three: only the reward of the release differs.
            assert_eq!(a.release_err, b.release_err);
            assert_eq!(a.release_err, c.release_err);
            assert_eq!(a.reward, 1.0);
            let e = b.release_err.expect("released");
            assert!((b.reward - (1.0 + 2.0 * (1.0 - e / 10.0))).abs() < 1e-9);
            // Real: the step waited for the SITL's impact report and paid for it.
            assert!(a.impact.is_none() && b.impact.is_none());
            let rep = c.impact.expect("the SITL reported the impact");
            let bonus = 2.0 * (1.0 - rep.err_m / 10.0).clamp(0.0, 1.0);
            assert!((c.reward - (1.0 + bonus)).abs() < 1e-9, "{c:?}");
            assert!(
                rep.err_m < 10.0,
                "a calm expert release lands within R_fine"
            );
            // A later release_and_wait (the mission's) returns that report, releasing nothing.
            assert_eq!(real.release_and_wait().expect("report"), Some(rep));
            checked += 1;
        }
        assert!(checked >= 4, "{checked}/6 episodes released in all three");
    }
}
