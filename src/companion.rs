//! The companion: flies guidance -> aiming -> release over any MAVLink link.
//!
//! Sequence: heartbeat discovery, stream requests (SET_MESSAGE_INTERVAL, falling back to
//! REQUEST_DATA_STREAM), mission and fence download (or `--mission` upload first), pre-flight
//! checks (target, armed, airborne, telemetry rate), GUIDED, then one decision per 500 ms of
//! vehicle time: the policy's N_z as a coordinated-turn bank in SET_ATTITUDE_TARGET
//! (type_mask 254) or as a yaw rate. In aiming, the release instant is followed at the physics
//! rate ([`crate::mdp::find_release`]); against a lockstep SITL the companion advances it to
//! that substep (MAV_CMD_USER_2), in real time it times the release on the vehicle clock.
//! After the release it waits for the vehicle's impact report (fall time + 5 s of vehicle
//! time), switches to LOITER and returns the report. Failsafes: link loss (3 s without an
//! autopilot HEARTBEAT: stop commanding; resume if GUIDED when it returns; give up after
//! `link_timeout`), pilot override (out of GUIDED: stop at once, never switch back),
//! non-finite policy output (wings level), threat and area margins (abort to RTL).

#![allow(deprecated)] // MISSION_REQUEST and REQUEST_DATA_STREAM: ArduPilot still uses both.

use crate::link::{LinkError, Session};
use crate::mdp::{
    self, derive, find_release, model_airframe, terminal, Kinematics, MissionGeom, Outcome, Task,
};
use crate::mission::{self, Download, StepPlan};
use crate::output::result::{
    FlightResult, ImpactSource, Outcome as ResultOutcome, PolicyKind, Release,
};
use crate::policy::TaskPolicy;
use crate::telemetry::mode;
use mavlink::dialects::ardupilotmega::*;
use skydrop_sitl::atmosphere::G0;
use skydrop_sitl::geo::{units, Geodetic, Ned, Origin};
use skydrop_sitl::payload::{self, FallState};
use skydrop_sitl::preset::{timing, PresetConfig};
use skydrop_sitl::sensor::Threat;
use std::future::Future;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

pub use crate::mission::{cmd_id, MAV_CMD_USER_1, MAV_CMD_USER_2};

/// How the turn command is sent.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SetpointForm {
    /// Coordinated-turn bank atan(N_z), SET_ATTITUDE_TARGET type_mask 254 (ArduPlane).
    Bank,
    /// Body yaw rate g N_z / V (type_mask 128|64|2|1, PX4 style).
    YawRate,
}

/// How the payload is released.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ReleaseMethod {
    /// MAV_CMD_DO_GRIPPER p2 = 0.
    Gripper,
    /// MAV_CMD_DO_SET_SERVO channel, PWM.
    Servo(u16, u16),
}

/// Errors that mean the mission could not be flown (exit code 3).
#[derive(Debug, thiserror::Error)]
pub enum FlyError {
    /// The link failed before flying.
    #[error(transparent)]
    Link(#[from] LinkError),
    /// A pre-flight check failed.
    #[error("pre-flight check failed: {0}")]
    Preflight(String),
    /// The mission/fence transfer failed.
    #[error("mission transfer failed: {0}")]
    Mission(String),
    /// Interrupted (Ctrl-C) before the flight began: nothing was commanded.
    #[error("interrupted before the flight began")]
    Interrupted,
}

/// Options of one flight.
#[derive(Debug, Clone)]
pub struct FlyConfig {
    /// The preset's numbers (N_z max, R_fine, d_sensor, T ...).
    pub preset: PresetConfig,
    /// Model or expert (result.json).
    pub policy: PolicyKind,
    /// Model path(s) for result.json.
    pub model_desc: Option<String>,
    /// Target = this mission seq (default: first NAV_WAYPOINT with seq >= 1).
    pub target_seq: Option<u16>,
    /// Target and threats to upload first, as a GCS would.
    pub upload: Option<(Ned, Vec<Threat>)>,
    /// Never change the vehicle's mode.
    pub no_mode_change: bool,
    /// Turn setpoint form.
    pub setpoint: SetpointForm,
    /// Release method.
    pub release: ReleaseMethod,
    /// Release this much earlier than the predicted instant (latency), ms.
    pub release_lead_ms: u32,
    /// Abort when closer than this to a threat's edge, m.
    pub threat_margin_m: f64,
    /// Abort when closer than this to the mission area's edge, m (outside: out_of_area).
    pub area_margin_m: f64,
    /// Give up with link_lost after this long without the autopilot.
    pub link_timeout: Duration,
    /// Scenario seed, for result.json (demo).
    pub seed: Option<u64>,
    /// Print the status line each second.
    pub status: bool,
}

pub use crate::output::TrackPoint;

/// Everything a flight produced.
#[derive(Debug, Clone)]
pub struct FlightReport {
    /// result.json.
    pub result: FlightResult,
    /// The flown track.
    pub track: Vec<TrackPoint>,
    /// Mission geometry as downloaded.
    pub geom: Option<MissionGeom>,
    /// Release point (N, E).
    pub release_ne: Option<[f64; 2]>,
    /// Predicted payload path from the release (N, E, D).
    pub payload_path: Vec<[f64; 3]>,
    /// Reported impact point (N, E), if any.
    pub impact_ne: Option<[f64; 2]>,
    /// Setpoints sent.
    pub setpoints_sent: u64,
}

#[allow(clippy::too_many_arguments)]
fn mission_item_int(
    seq: u16,
    cmd: MavCmd,
    frame: MavFrame,
    lat: i32,
    lon: i32,
    z: f32,
    p1: f32,
    mission_type: MavMissionType,
    target: (u8, u8),
) -> MISSION_ITEM_INT_DATA {
    MISSION_ITEM_INT_DATA {
        param1: p1,
        param2: 0.0,
        param3: 0.0,
        param4: 0.0,
        x: lat,
        y: lon,
        z,
        seq,
        command: cmd,
        target_system: target.0,
        target_component: target.1,
        frame,
        current: 0,
        autocontinue: 1,
        mission_type,
    }
}

/// Downloads all items of one mission type with the shared [`Download`] machine (5 tries
/// of 1 s per request).
pub async fn download(
    s: &mut Session,
    mission_type: MavMissionType,
) -> Result<Vec<MISSION_ITEM_INT_DATA>, FlyError> {
    let mut d = Download::new(mission_type, s.target);
    while !d.done() {
        let mut ok = false;
        for _ in 0..mission::DOWNLOAD_TRIES {
            s.send(&d.request()).await;
            if s.wait_for(mission::DOWNLOAD_WAIT, |m| d.on(m))
                .await
                .is_some()
            {
                ok = true;
                break;
            }
        }
        if !ok {
            return Err(FlyError::Mission(format!(
                "no {} after {} tries",
                d.waiting_for(),
                mission::DOWNLOAD_TRIES
            )));
        }
    }
    s.send(&d.ack()).await;
    Ok(d.items)
}

/// Uploads items of one mission type (MISSION_COUNT, answer each request, wait for the ACK).
pub async fn upload(
    s: &mut Session,
    mission_type: MavMissionType,
    items: &[MISSION_ITEM_INT_DATA],
) -> Result<(), FlyError> {
    let t = s.target;
    let count = MavMessage::MISSION_COUNT(MISSION_COUNT_DATA {
        count: items.len() as u16,
        target_system: t.0,
        target_component: t.1,
        mission_type,
        opaque_id: 0,
    });
    s.send(&count).await;
    let deadline = Instant::now() + Duration::from_secs(10);
    let mut last = Instant::now();
    while Instant::now() < deadline {
        match s.next(Duration::from_millis(500)).await {
            Some(MavMessage::MISSION_REQUEST_INT(r)) if r.mission_type == mission_type => {
                if let Some(i) = items.get(r.seq as usize) {
                    s.send(&MavMessage::MISSION_ITEM_INT(i.clone())).await;
                }
                last = Instant::now();
            }
            Some(MavMessage::MISSION_REQUEST(r)) if r.mission_type == mission_type => {
                if let Some(i) = items.get(r.seq as usize) {
                    s.send(&MavMessage::MISSION_ITEM_INT(i.clone())).await;
                }
                last = Instant::now();
            }
            Some(MavMessage::MISSION_ACK(a)) if a.mission_type == mission_type => {
                return if a.mavtype == MavMissionResult::MAV_MISSION_ACCEPTED {
                    Ok(())
                } else {
                    Err(FlyError::Mission(format!(
                        "{mission_type:?} upload refused: {:?}",
                        a.mavtype
                    )))
                };
            }
            _ => {
                if last.elapsed() > Duration::from_millis(1500) {
                    s.send(&count).await;
                    last = Instant::now();
                }
            }
        }
    }
    Err(FlyError::Mission(format!(
        "{mission_type:?} upload timed out"
    )))
}

fn setpoint_msg(s: &Session, form: SetpointForm, nz: f64, v: f64, time_ms: u32) -> MavMessage {
    setpoint(s.target, form, nz, v, time_ms)
}

/// The turn setpoint for `nz` at groundspeed `v`: bank atan(N_z) (type_mask 254) or the
/// yaw rate g N_z / V.
pub fn setpoint(target: (u8, u8), form: SetpointForm, nz: f64, v: f64, time_ms: u32) -> MavMessage {
    let (q, mask, rate) = match form {
        SetpointForm::Bank => {
            // The attitude of a pure roll by the coordinated-turn bank, MAVLink order [w, x, y, z].
            let q = nalgebra::UnitQuaternion::from_euler_angles(nz.atan(), 0.0, 0.0);
            ([q.w as f32, q.i as f32, q.j as f32, q.k as f32], 254u8, 0.0)
        }
        SetpointForm::YawRate => (
            [1.0, 0.0, 0.0, 0.0],
            128 | 64 | 2 | 1,
            (G0 * nz / v.max(1.0)) as f32,
        ),
    };
    MavMessage::SET_ATTITUDE_TARGET(SET_ATTITUDE_TARGET_DATA {
        time_boot_ms: time_ms,
        q,
        body_roll_rate: 0.0,
        body_pitch_rate: 0.0,
        body_yaw_rate: rate,
        thrust: 0.0,
        target_system: target.0,
        target_component: target.1,
        type_mask: AttitudeTargetTypemask::from_bits_retain(mask),
        ..Default::default()
    })
}

struct Flight<'a> {
    s: Session,
    cfg: &'a FlyConfig,
    lockstep: bool,
    home: Origin,
    geom: MissionGeom,
    track: Vec<TrackPoint>,
    min_edge: f64,
    start_ms: u64,
    last_status: Instant,
    /// (wall, vehicle ms) when commanding started, for the clock rate.
    clock0: Option<(Instant, u64)>,
    /// Set when the shutdown future completed (Ctrl-C): end `aborted`, vehicle to LOITER.
    stop: Arc<AtomicBool>,
}

/// Release tries before the flight ends `release_failed` (fewer once the release is no
/// longer useful).
pub const RELEASE_TRIES: u8 = 5;

/// What ended the flight before or at the release.
enum End {
    /// The vehicle ACCEPTED the release in state `k`.
    Released {
        k: Kinematics,
        predicted_err: f64,
    },
    /// The vehicle never ACCEPTED the release; `why` is its last answer.
    ReleaseFailed {
        predicted_err: f64,
        why: String,
    },
    Failed(ResultOutcome),
}

impl Flight<'_> {
    fn kin(&self) -> Option<Kinematics> {
        self.s.tel.kinematics()
    }

    /// Vehicle ms per wall ms, measured since commanding started (1 for a real vehicle,
    /// SIM_SPEEDUP for a sped-up SITL).
    fn clock_rate(&mut self, k: &Kinematics) -> f64 {
        let (w0, t0) = *self.clock0.get_or_insert((Instant::now(), k.time_ms));
        let dw = w0.elapsed().as_secs_f64() * 1000.0;
        let dv = k.time_ms.saturating_sub(t0) as f64;
        if dw > 500.0 && dv > 0.0 {
            (dv / dw).clamp(0.01, 1000.0)
        } else {
            1.0
        }
    }

    fn status(&mut self, task: Task, k: &Kinematics, nz: f64, d_los: f64, edge: f64) {
        if self.cfg.status && self.last_status.elapsed() >= Duration::from_secs(1) {
            self.last_status = Instant::now();
            eprintln!(
                "[{:7.1} s] {:8} d_tgt {:8.0} m  threat edge {:7.0} m  N_z {:+.2}  mode {}",
                k.time_ms.saturating_sub(self.start_ms) as f64 / 1000.0,
                task.name(),
                d_los,
                edge,
                nz,
                mode::name(self.s.tel.custom_mode.unwrap_or(99))
            );
        }
    }

    /// Lockstep: sends `m` (which advances the SITL) and waits for the whole burst of the new
    /// time (GLOBAL_POSITION_INT and ATTITUDE stamped with it). False if none came in 3 s.
    async fn step(&mut self, m: &MavMessage) -> bool {
        let before = self.s.tel.time_ms().unwrap_or(0);
        self.s.send(m).await;
        let deadline = Instant::now() + Duration::from_secs(3);
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return false;
            }
            self.s.next(left).await;
            let t = &self.s.tel;
            if let (Some(f), Some(r)) = (t.time_ms(), t.roll_time_ms) {
                if f > before && r == f {
                    return true;
                }
            }
        }
    }

    /// Waits in real time for the next fix; handles link loss. Err = give up.
    /// `mark_ms`: the next decision mark; fixes queued before it are read in order up to the
    /// first one at or after it, so the decision falls on that fix.
    async fn next_fix(
        &mut self,
        lost_since: &mut Option<Instant>,
        mark_ms: u64,
    ) -> Result<(), ResultOutcome> {
        let before = self.s.tel.fixes;
        loop {
            self.s.next(Duration::from_millis(200)).await;
            if self.s.last_heartbeat.elapsed() > Duration::from_secs(3) {
                if lost_since.is_none() {
                    eprintln!("link lost: no autopilot heartbeat for 3 s; commanding stopped");
                    *lost_since = Some(Instant::now());
                }
                if lost_since.is_some_and(|t| t.elapsed() > self.cfg.link_timeout) {
                    return Err(ResultOutcome::LinkLost);
                }
                continue;
            }
            if lost_since.take().is_some() {
                eprintln!("link back");
            }
            if !self.cfg.no_mode_change && !self.s.tel.guided() && self.s.tel.custom_mode.is_some()
            {
                return Err(ResultOutcome::PilotOverride);
            }
            if self.s.tel.fixes > before {
                // A sped-up vehicle may have queued several fixes: catch up to the newest, but
                // stop at the first fix at or after the decision mark.
                while self.s.queued() && self.s.tel.time_ms().is_some_and(|t| t < mark_ms) {
                    self.s.next(Duration::from_millis(1)).await;
                }
                return Ok(());
            }
        }
    }

    async fn set_mode(&mut self, m: u32) -> bool {
        matches!(
            self.s
                .command(
                    MavCmd::MAV_CMD_DO_SET_MODE,
                    [1.0, m as f32, 0.0, 0.0, 0.0, 0.0, 0.0]
                )
                .await,
            Ok(MavResult::MAV_RESULT_ACCEPTED)
        )
    }

    /// Sends the release and retries while it is still useful (the predicted impact error
    /// from the newest fix still <= R_fine; a lockstep vehicle does not move meanwhile), at
    /// most [`RELEASE_TRIES`] times. Ok once the vehicle ACCEPTED it; Err with the last
    /// answer otherwise.
    async fn release(&mut self) -> Result<(), String> {
        let (cmd, p) = self.release_command();
        // A lockstep vehicle is frozen meanwhile. A real one acks within a radio round trip:
        // wait 250 ms of vehicle time (a sped-up SITL answers on loopback at once), so the
        // tries fit in the time the release stays useful.
        let wait = match self.kin() {
            Some(k) if !self.lockstep => {
                let rate = self.clock_rate(&k);
                Duration::from_secs_f64((0.25 / rate).max(0.02))
            }
            _ => Duration::from_secs(1),
        };
        let mut last = None;
        for attempt in 0..RELEASE_TRIES {
            last = self.s.command_once(cmd, p, attempt, wait).await;
            if last == Some(MavResult::MAV_RESULT_ACCEPTED) {
                return Ok(());
            }
            eprintln!(
                "warning: release command (try {}) answered {}",
                attempt + 1,
                last.map_or("nothing".to_string(), |r| format!("{r:?}"))
            );
            let useful = self
                .kin()
                .is_some_and(|k| derive(&k, &self.geom).impact_err <= self.geom.r_fine_m);
            if !useful {
                break;
            }
        }
        Err(last.map_or("no answer".to_string(), |r| format!("{r:?}")))
    }

    fn release_command(&self) -> (MavCmd, [f32; 7]) {
        match self.cfg.release {
            ReleaseMethod::Gripper => (
                MavCmd::MAV_CMD_DO_GRIPPER,
                [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
            ),
            ReleaseMethod::Servo(ch, pwm) => (
                MavCmd::MAV_CMD_DO_SET_SERVO,
                [ch as f32, pwm as f32, 0.0, 0.0, 0.0, 0.0, 0.0],
            ),
        }
    }

    /// Guidance then aiming until release or failure.
    async fn run(&mut self, guidance: &mut dyn TaskPolicy, aiming: &mut dyn TaskPolicy) -> End {
        let Some(k0) = self.kin() else {
            return End::Failed(ResultOutcome::Aborted);
        };
        self.start_ms = k0.time_ms;
        self.clock0 = Some((Instant::now(), k0.time_ms));
        let mut task = if derive(&k0, &self.geom).d_los <= self.geom.r_tgt_m {
            Task::Aiming
        } else {
            Task::Guidance
        };
        let mut steps = 0u32;
        let af = model_airframe(&self.cfg.preset);
        let mut next_decision_ms = k0.time_ms;
        let mut nz = 0.0;
        let mut lost: Option<Instant> = None;
        loop {
            if self.stop.load(Ordering::SeqCst) {
                eprintln!("interrupted: flight aborted");
                return End::Failed(ResultOutcome::Aborted);
            }
            let Some(k) = self.kin() else {
                return End::Failed(ResultOutcome::Aborted);
            };
            let d = derive(&k, &self.geom);
            self.min_edge = self.min_edge.min(d.min_edge);
            self.track.push(TrackPoint {
                n: k.n,
                e: k.e,
                aiming: task == Task::Aiming,
            });
            // Failsafes and terminations, from telemetry.
            if self.s.tel.breach || d.inside_threat.is_some() {
                return End::Failed(ResultOutcome::Breach);
            }
            if d.min_edge < self.cfg.threat_margin_m {
                eprintln!(
                    "abort: {:.0} m from a threat edge (margin {} m)",
                    d.min_edge, self.cfg.threat_margin_m
                );
                return End::Failed(ResultOutcome::Aborted);
            }
            let to_edge = skydrop_sitl::sensor::area_edge_distance(
                self.geom.area_centre,
                self.geom.area_half_m,
                [k.n, k.e],
            );
            if to_edge < 0.0 {
                return End::Failed(ResultOutcome::OutOfArea);
            }
            if to_edge < self.cfg.area_margin_m {
                eprintln!(
                    "abort: {to_edge:.0} m from the mission area's edge (margin {} m)",
                    self.cfg.area_margin_m
                );
                return End::Failed(ResultOutcome::Aborted);
            }
            let decide = k.time_ms >= next_decision_ms;
            if decide {
                match terminal(task, &k, &self.geom, &d) {
                    Some(Outcome::Success) if task == Task::Guidance => {
                        task = Task::Aiming;
                        steps = 0;
                    }
                    // Aiming's success is the release, found below at the physics rate.
                    Some(Outcome::Success) | None => {}
                    Some(o) => return End::Failed(o),
                }
                if steps >= self.cfg.preset.max_steps {
                    return End::Failed(ResultOutcome::Timeout);
                }
                let out = if task == Task::Guidance {
                    guidance.command(&k, &self.geom, &d)
                } else {
                    aiming.command(&k, &self.geom, &d)
                };
                if out.replaced {
                    eprintln!("warning: policy output non-finite or out of range: wings level");
                }
                // Through the f32 action every env steps with: the same N_z to the bit.
                let nz_max = self.cfg.preset.nz_max;
                nz = mdp::action_nz(mdp::nz_action(out.nz, nz_max), nz_max);
                steps += 1;
                next_decision_ms =
                    mission::next_mark(next_decision_ms, k.time_ms, mission::DECISION_MS);
            }
            self.status(task, &k, nz, d.d_los, d.min_edge);
            let v = k.groundspeed();
            if self.lockstep {
                // One decision period per step; a release inside it advances only to its substep.
                let plan = mission::plan_step(task, &k, &self.geom, nz, &af);
                let sp = setpoint_msg(&self.s, self.cfg.setpoint, nz, v, k.time_ms as u32);
                if let StepPlan::Release {
                    substeps: j,
                    predicted_err: err,
                } = plan
                {
                    if j > 0 {
                        let _ = self
                            .s
                            .command(
                                cmd_id(MAV_CMD_USER_2),
                                [j as f32, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0],
                            )
                            .await;
                        if !self.step(&sp).await {
                            return End::Failed(ResultOutcome::LinkLost);
                        }
                    }
                    let accepted = self.release().await;
                    let k = self.kin().unwrap_or(k);
                    return match accepted {
                        Ok(()) => End::Released {
                            k,
                            predicted_err: err,
                        },
                        Err(why) => End::ReleaseFailed {
                            predicted_err: err,
                            why,
                        },
                    };
                }
                if !self.step(&sp).await {
                    // The burst never came: wait for the vehicle to come back, then re-step.
                    let t0 = Instant::now();
                    eprintln!("link lost: no telemetry for 3 s; commanding stopped");
                    loop {
                        if t0.elapsed() > self.cfg.link_timeout {
                            return End::Failed(ResultOutcome::LinkLost);
                        }
                        self.s.next(Duration::from_millis(500)).await;
                        if self.s.last_heartbeat.elapsed() < Duration::from_secs(2) {
                            if !self.s.tel.guided() && !self.cfg.no_mode_change {
                                return End::Failed(ResultOutcome::PilotOverride);
                            }
                            if self.step(&sp).await {
                                break;
                            }
                        }
                    }
                }
                if !self.cfg.no_mode_change
                    && self.s.tel.custom_mode.is_some()
                    && !self.s.tel.guided()
                {
                    return End::Failed(ResultOutcome::PilotOverride);
                }
            } else {
                if decide && lost.is_none() {
                    let sp = setpoint_msg(&self.s, self.cfg.setpoint, nz, v, k.time_ms as u32);
                    self.s.send(&sp).await;
                }
                if task == Task::Aiming {
                    // Follow the predicted error until the next fix (~100 ms) at the physics
                    // rate, and time the release on the vehicle clock (wall = vehicle / rate).
                    if let Some((j, err)) = find_release(&k, &self.geom, nz, &af, 10) {
                        let lead = self.cfg.release_lead_ms as f64;
                        let vehicle_ms = (j as f64 * timing::PHYSICS_DT_MS as f64 - lead).max(0.0);
                        let rate = self.clock_rate(&k);
                        if vehicle_ms > 0.0 {
                            tokio::time::sleep(Duration::from_secs_f64(vehicle_ms / 1000.0 / rate))
                                .await;
                        }
                        let accepted = self.release().await;
                        let kr = self.kin().unwrap_or(k);
                        return match accepted {
                            Ok(()) => End::Released {
                                k: kr,
                                predicted_err: err,
                            },
                            Err(why) => End::ReleaseFailed {
                                predicted_err: err,
                                why,
                            },
                        };
                    }
                }
                if let Err(o) = self.next_fix(&mut lost, next_decision_ms).await {
                    return End::Failed(o);
                }
            }
        }
    }
}

/// Flies one mission over an open session. `lockstep`: the vehicle is a lockstep SITL.
pub async fn fly(
    s: Session,
    cfg: &FlyConfig,
    lockstep: Option<bool>,
    guidance: &mut dyn TaskPolicy,
    aiming: &mut dyn TaskPolicy,
) -> Result<FlightReport, FlyError> {
    fly_until(s, cfg, lockstep, guidance, aiming, std::future::pending()).await
}

/// [`fly`] until `shutdown` completes (the binary passes Ctrl-C): then the flight ends
/// `aborted` at once, the vehicle is switched to LOITER (unless `--no-mode-change`) and the
/// report is returned as for any other end. Before the flight (pre-flight checks) it is
/// [`FlyError::Interrupted`].
pub async fn fly_until(
    s: Session,
    cfg: &FlyConfig,
    lockstep: Option<bool>,
    guidance: &mut dyn TaskPolicy,
    aiming: &mut dyn TaskPolicy,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<FlightReport, FlyError> {
    let stop = Arc::new(AtomicBool::new(false));
    let st = stop.clone();
    let watcher = tokio::spawn(async move {
        shutdown.await;
        st.store(true, Ordering::SeqCst);
    });
    let r = fly_inner(s, cfg, lockstep, guidance, aiming, stop).await;
    watcher.abort();
    r
}

async fn fly_inner(
    mut s: Session,
    cfg: &FlyConfig,
    lockstep: Option<bool>,
    guidance: &mut dyn TaskPolicy,
    aiming: &mut dyn TaskPolicy,
    stop: Arc<AtomicBool>,
) -> Result<FlightReport, FlyError> {
    let interrupted = || -> Result<(), FlyError> {
        if stop.load(Ordering::SeqCst) {
            Err(FlyError::Interrupted)
        } else {
            Ok(())
        }
    };
    s.wait_heartbeat(Duration::from_secs(10), "the link")
        .await?;
    interrupted()?;
    let lockstep = match lockstep {
        Some(l) => l,
        None => s.param("SIM_LOCKSTEP").await.is_some_and(|v| v > 0.5),
    };
    // Streams: GLOBAL_POSITION_INT and ATTITUDE at 10 Hz, the rest at 2 Hz.
    let mut interval_ok = true;
    for (id, us) in [
        (33u32, 100_000f32),
        (30, 100_000.0),
        (74, 500_000.0),
        (168, 500_000.0),
        (242, 1_000_000.0),
    ] {
        match s
            .command(
                MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
                [id as f32, us, 0.0, 0.0, 0.0, 0.0, 0.0],
            )
            .await
        {
            Ok(MavResult::MAV_RESULT_ACCEPTED) => {}
            _ => interval_ok = false,
        }
    }
    if !interval_ok {
        let t = s.target;
        s.send(&MavMessage::REQUEST_DATA_STREAM(REQUEST_DATA_STREAM_DATA {
            req_message_rate: 10,
            target_system: t.0,
            target_component: t.1,
            req_stream_id: MavDataStream::MAV_DATA_STREAM_ALL,
            start_stop: 1,
        }))
        .await;
    }
    let _ = s
        .command(
            MavCmd::MAV_CMD_REQUEST_MESSAGE,
            [242.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        )
        .await;

    if let Some((target, threats)) = &cfg.upload {
        upload_mission(&mut s, target, threats).await?;
    }
    interrupted()?;
    let mission = download(&mut s, MavMissionType::MAV_MISSION_TYPE_MISSION).await?;
    let fence = download(&mut s, MavMissionType::MAV_MISSION_TYPE_FENCE).await?;
    interrupted()?;
    // Home: HOME_POSITION, else the mission's seq 0.
    if s.tel.home.is_none() {
        if let Some(h) = mission.first() {
            s.tel.home = Some(Origin::new(Geodetic {
                lat_deg: units::e7_to_deg(h.x),
                lon_deg: units::e7_to_deg(h.y),
                alt_m: h.z as f64,
            }));
        }
    }
    let home = s.tel.home.ok_or_else(|| {
        FlyError::Preflight("no home position (HOME_POSITION or mission seq 0)".into())
    })?;
    let tgt = mission::target_item(&mission, cfg.target_seq).ok_or_else(|| {
        FlyError::Preflight(match cfg.target_seq {
            Some(n) => format!("no mission item seq {n} to use as the target"),
            None => "no target: the mission has no NAV_WAYPOINT with seq >= 1".into(),
        })
    })?;
    let target = mission::item_ned(&home, tgt);
    let threats = mission::threats(&home, &fence);

    // Pre-flight: a fresh fix, armed, airborne, telemetry rate.
    let want_fix = s.tel.fixes + 1;
    if lockstep {
        // Nothing streams until the vehicle is stepped: ask for the fix, the attitude, and the
        // airspeed and wind the episode constants come from (as the envs read them from the
        // reset's burst), each answered right after its ack.
        for id in [33u32, 30, 74, 168] {
            let asked = s
                .command(
                    MavCmd::MAV_CMD_REQUEST_MESSAGE,
                    [id as f32, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
                )
                .await;
            if matches!(asked, Ok(MavResult::MAV_RESULT_ACCEPTED)) {
                s.wait_for(Duration::from_secs(2), |m| {
                    mavlink::Message::message_id(m) == id
                })
                .await;
            }
        }
        if s.tel.fixes < want_fix {
            return Err(FlyError::Preflight(
                "the lockstep vehicle sent no telemetry when asked".into(),
            ));
        }
    } else {
        // Count fixes over 2 s of vehicle time (at most 10 s of wall time).
        let wall = Instant::now();
        let (f0, t0) = loop {
            s.next(Duration::from_millis(200)).await;
            if let Some(t) = s.tel.time_ms() {
                break (s.tel.fixes, t);
            }
            if wall.elapsed() > Duration::from_secs(10) {
                return Err(FlyError::Preflight(
                    "no GLOBAL_POSITION_INT from the vehicle".into(),
                ));
            }
        };
        while s.tel.time_ms().unwrap_or(t0) < t0 + 2000 {
            s.next(Duration::from_millis(200)).await;
            if wall.elapsed() > Duration::from_secs(10) {
                break;
            }
        }
        let dt = s.tel.time_ms().unwrap_or(t0).saturating_sub(t0) as f64 / 1000.0;
        let rate = if dt > 0.0 {
            (s.tel.fixes - f0) as f64 / dt
        } else {
            0.0
        };
        if rate < 8.0 {
            return Err(FlyError::Preflight(format!(
                "GLOBAL_POSITION_INT at {rate:.1} Hz, need >= 10 Hz (requested)"
            )));
        }
    }
    interrupted()?;
    if !s.tel.armed {
        return Err(FlyError::Preflight("the vehicle is not armed".into()));
    }
    let k = s
        .tel
        .kinematics()
        .ok_or_else(|| FlyError::Preflight("no position".into()))?;
    if k.h < 10.0 || k.groundspeed() < 5.0 {
        return Err(FlyError::Preflight(format!(
            "the vehicle is not airborne (h {:.1} m, groundspeed {:.1} m/s)",
            k.h,
            k.groundspeed()
        )));
    }

    // Episode constants (airspeed, height, wind) and the mission area, as the envs read them.
    let geom = mission::geometry(
        &cfg.preset,
        &home,
        target,
        threats,
        &k,
        s.tel.airspeed,
        s.tel.wind_ne,
    );

    if !cfg.no_mode_change {
        let mut f = Flight {
            s,
            cfg,
            lockstep,
            home,
            geom: geom.clone(),
            track: vec![],
            min_edge: f64::INFINITY,
            start_ms: 0,
            last_status: Instant::now(),
            clock0: None,
            stop: stop.clone(),
        };
        if !f.set_mode(mode::GUIDED).await {
            return Err(FlyError::Preflight("the vehicle refused GUIDED".into()));
        }
        if lockstep {
            // A lockstep vehicle's HEARTBEAT comes once a wall second: ask for one now.
            let _ =
                f.s.command(
                    MavCmd::MAV_CMD_REQUEST_MESSAGE,
                    [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
                )
                .await;
        }
        f.s.wait_for(
            Duration::from_secs(3),
            |m| matches!(m, MavMessage::HEARTBEAT(h) if h.custom_mode == mode::GUIDED),
        )
        .await;
        if !f.s.tel.guided() {
            return Err(FlyError::Preflight(
                "the vehicle did not enter GUIDED".into(),
            ));
        }
        return finish(f, guidance, aiming).await;
    }
    // --no-mode-change: the operator puts the vehicle in GUIDED.
    let wall = Instant::now();
    while !s.tel.guided() {
        if wall.elapsed() > Duration::from_secs(60) {
            return Err(FlyError::Preflight(
                "--no-mode-change: the vehicle never entered GUIDED".into(),
            ));
        }
        s.next(Duration::from_millis(500)).await;
    }
    let f = Flight {
        s,
        cfg,
        lockstep,
        home,
        geom,
        track: vec![],
        min_edge: f64::INFINITY,
        start_ms: 0,
        last_status: Instant::now(),
        clock0: None,
        stop: stop.clone(),
    };
    finish(f, guidance, aiming).await
}

async fn upload_mission(s: &mut Session, target: &Ned, threats: &[Threat]) -> Result<(), FlyError> {
    let home = s.tel.home.unwrap_or_default();
    let t = s.target;
    let hg = home.geo;
    let tg = home.to_geodetic(*target);
    let mi = MavMissionType::MAV_MISSION_TYPE_MISSION;
    let items = vec![
        mission_item_int(
            0,
            MavCmd::MAV_CMD_NAV_WAYPOINT,
            MavFrame::MAV_FRAME_GLOBAL,
            units::deg_to_e7(hg.lat_deg),
            units::deg_to_e7(hg.lon_deg),
            hg.alt_m as f32,
            0.0,
            mi,
            t,
        ),
        mission_item_int(
            1,
            MavCmd::MAV_CMD_NAV_WAYPOINT,
            MavFrame::MAV_FRAME_GLOBAL_RELATIVE_ALT,
            units::deg_to_e7(tg.lat_deg),
            units::deg_to_e7(tg.lon_deg),
            (-target.d) as f32,
            0.0,
            mi,
            t,
        ),
    ];
    upload(s, mi, &items).await?;
    let fe = MavMissionType::MAV_MISSION_TYPE_FENCE;
    let items: Vec<_> = threats
        .iter()
        .enumerate()
        .map(|(i, th)| {
            let g = home.to_geodetic(Ned {
                n: th.n,
                e: th.e,
                d: 0.0,
            });
            mission_item_int(
                i as u16,
                MavCmd::MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION,
                MavFrame::MAV_FRAME_GLOBAL,
                units::deg_to_e7(g.lat_deg),
                units::deg_to_e7(g.lon_deg),
                0.0,
                th.radius_m as f32,
                fe,
                t,
            )
        })
        .collect();
    upload(s, fe, &items).await
}

async fn finish(
    mut f: Flight<'_>,
    guidance: &mut dyn TaskPolicy,
    aiming: &mut dyn TaskPolicy,
) -> Result<FlightReport, FlyError> {
    let end = f.run(guidance, aiming).await;
    let cfg = f.cfg;
    let mut release = None;
    let mut release_ne = None;
    let mut payload_path = Vec::new();
    let mut predicted = None;
    let outcome;
    let mut end_ms = f.kin().map(|k| k.time_ms).unwrap_or(f.start_ms);
    match end {
        End::Released { k, predicted_err } => {
            predicted = Some(predicted_err);
            release_ne = Some([k.n, k.e]);
            let g = f.home.to_geodetic(Ned {
                n: k.n,
                e: k.e,
                d: -k.h,
            });
            release = Some(Release {
                lat: g.lat_deg,
                lon: g.lon_deg,
                alt_m: k.h,
                groundspeed_m_s: k.groundspeed(),
                time_s: k.time_ms.saturating_sub(f.start_ms) as f64 / 1000.0,
            });
            let imp = payload::fall(
                FallState {
                    pos: [k.n, k.e, -k.h],
                    vel: [k.vn, k.ve, 0.0],
                },
                f.geom.wind_ne,
                &cfg.preset.payload,
                f.home.geo.alt_m,
                Some(&mut payload_path),
            );
            // Wait for the vehicle's impact report: fall time + 5 s of vehicle time.
            let limit = mission::impact_deadline_ms(k.time_ms, imp.fall_time_s);
            let wall = Instant::now();
            loop {
                if f.s.tel.impact.is_some_and(|r| r.have[0]) || f.stop.load(Ordering::SeqCst) {
                    break;
                }
                let now = f.s.tel.time_ms().unwrap_or(0);
                if now >= limit
                    || wall.elapsed()
                        > Duration::from_secs(((imp.fall_time_s + 5.0) * 3.0 + 10.0) as u64)
                {
                    break;
                }
                if f.lockstep {
                    let adv = mission::advance(f.s.target, timing::SUBSTEPS_PER_DECISION, false);
                    if !f.step(&adv).await {
                        break;
                    }
                } else {
                    f.s.next(Duration::from_millis(200)).await;
                }
                // Keep the vehicle's last setpoint fresh while the payload falls (GUID_TIMEOUT).
                if !f.lockstep && f.s.tel.guided() && wall.elapsed().as_millis() % 1000 < 200 {
                    let sp = setpoint_msg(&f.s, cfg.setpoint, 0.0, 20.0, now as u32);
                    f.s.send(&sp).await;
                }
            }
            // Give the remaining impact values a moment to arrive (same burst).
            let _ = f.s.wait_for(Duration::from_millis(300), |_| false).await;
            // flight_time_s counts to the release, as eval does (not to the impact).
            end_ms = k.time_ms;
            outcome = ResultOutcome::Success; // refined below by the impact error
        }
        End::ReleaseFailed { predicted_err, why } => {
            eprintln!("release failed: the vehicle never accepted the release ({why})");
            predicted = Some(predicted_err);
            outcome = ResultOutcome::ReleaseFailed;
        }
        End::Failed(o) => outcome = o,
    }
    let reported = f.s.tel.impact.filter(|r| r.have[0]).map(|r| r.err_m);
    let impact_ne =
        f.s.tel
            .impact
            .filter(|r| r.have[1] && r.have[2])
            .map(|r| [f.geom.target[0] + r.n_m, f.geom.target[1] + r.e_m]);
    // Abort or finish: LOITER (after a release) / RTL (after an abort), unless told not to.
    if !cfg.no_mode_change
        && outcome != ResultOutcome::PilotOverride
        && outcome != ResultOutcome::LinkLost
    {
        // After a release, or when the operator interrupted: LOITER where it is. After an
        // abort by a failsafe: RTL.
        let m = if release.is_some() || f.stop.load(Ordering::SeqCst) {
            mode::LOITER
        } else {
            mode::RTL
        };
        f.set_mode(m).await;
    }
    f.s.flush();
    let (outcome, success, impact_error) = mission::verdict(
        outcome,
        release.is_some(),
        f.s.tel.breach,
        reported,
        predicted,
        cfg.preset.r_fine_m,
    );
    let result = FlightResult {
        outcome,
        success,
        impact_error_m: impact_error,
        impact_error_source: if reported.is_some() {
            ImpactSource::Vehicle
        } else {
            ImpactSource::Predicted
        },
        predicted_impact_error_m: predicted,
        reported_impact_error_m: reported,
        preset: cfg.preset.preset,
        policy: cfg.policy,
        model: cfg.model_desc.clone(),
        seed: cfg.seed,
        flight_time_s: end_ms.saturating_sub(f.start_ms) as f64 / 1000.0,
        release,
        min_threat_edge_m: f.min_edge,
    };
    Ok(FlightReport {
        result,
        track: std::mem::take(&mut f.track),
        geom: Some(f.geom.clone()),
        release_ne,
        payload_path,
        impact_ne,
        setpoints_sent: f.s.sent_setpoints,
    })
}
