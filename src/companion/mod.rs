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
//!
//! Layout: this file holds the flight's configuration, errors and report, the setpoint, and
//! the pre-flight ([`fly`], [`fly_until`]); `transfer` the mission/fence download and upload;
//! `flight` the decision loop, the release and the report. What a flight decides that is not
//! I/O is [`crate::mission`]'s, shared with the envs.

#![allow(deprecated)] // MISSION_REQUEST and REQUEST_DATA_STREAM: ArduPilot still uses both.

pub use crate::autopilot::Autopilot;
use crate::link::{LinkError, Session};
use crate::mdp::{derive, Kinematics, MissionGeom, Task};
use crate::mission::{self, Download, Failsafes, Mission, Next, Rules, StepPlan};
use crate::output::result::{
    FlightResult, ImpactSource, Outcome as ResultOutcome, PolicyKind, Release,
};
use crate::policy::TaskPolicy;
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

mod flight;
mod transfer;

pub use flight::RELEASE_TRIES;
use flight::*;
use transfer::*;
pub use transfer::{download, upload};

pub use crate::mission::{cmd_id, MAV_CMD_USER_1, MAV_CMD_USER_2};

/// How the turn command is sent.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SetpointForm {
    /// Coordinated-turn bank atan(N_z), SET_ATTITUDE_TARGET type_mask 254 (ArduPlane).
    Bank,
    /// Body yaw rate g N_z / V (type_mask 128|64|2|1).
    YawRate,
    /// PX4's fixed-wing offboard path: SET_POSITION_TARGET_GLOBAL_INT through the vehicle's
    /// own (latency-predicted) position along its ground velocity at the held altitude, with
    /// the coordinated turn's lateral acceleration g N_z across it (PX4 reads it as the path's
    /// curvature; its altitude and airspeed control stay in charge). See [`path_setpoint`].
    Path,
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
    /// Turn setpoint form; None = the autopilot's ([`Autopilot::default_setpoint`]).
    pub setpoint: Option<SetpointForm>,
    /// The autopilot family; None = as its HEARTBEAT says (`--autopilot auto`).
    pub autopilot: Option<Autopilot>,
    /// Release method.
    pub release: ReleaseMethod,
    /// Release this much earlier than the predicted instant (latency), ms.
    pub release_lead_ms: u32,
    /// The link's one-way latency to compensate (telemetry this old, commands acting this
    /// late): the policies decide, and the release is timed, from the state predicted for when
    /// a command sent now acts. `Auto` measures it by TIMESYNC all flight long; `Fixed(0)` =
    /// none.
    pub link_latency: crate::latency::LinkLatency,
    /// The impact predictor: `live` follows the vehicle (the fall recomputed on every fix
    /// from the air speed |v - wind| and the height, the wind from the newest WIND);
    /// `live-mean` the same in the mean wind (WIND low-pass filtered, [`crate::mdp::MeanWind`]);
    /// `cached`: the episode constants read at the start, as the envs and training use.
    pub impact_model: crate::env::ImpactModel,
    /// Before the mission, watch the vehicle this long (s of vehicle time) for the wind
    /// estimate, or until its heading has swept two full turns (a loitering autopilot's
    /// circles show the pitot's scale apart from the wind); 0 = start at once. Real time only
    /// (a lockstep vehicle does not fly until stepped).
    pub wind_observe_s: f64,
    /// `--min-hit-probability`: at the release instant, a predicted P(hit) below this keeps
    /// the payload and ends the flight `no_drop` ([`crate::odds`]); 0 = always release.
    pub min_hit_probability: f64,
    /// `--max-passes`: a release declined on a pass before this one goes round for another
    /// ([`crate::mission::Mission::go_around`]).
    pub max_passes: u32,
    /// `--drop-alt-min-m` / `--drop-alt-max-m` (or the mission file's `drop_alt_min_m` /
    /// `drop_alt_max_m`): the drop heights allowed ([`crate::mission::DropAlt`]).
    pub drop_alt: crate::mission::DropAlt,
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

impl FlyConfig {
    /// The defaults of `skydrop fly` for `preset`: the expert, the first waypoint after home,
    /// no upload, bank setpoints, the gripper, no margins, 30 s link timeout, status lines.
    pub fn new(preset: PresetConfig) -> Self {
        Self {
            preset,
            policy: PolicyKind::Expert,
            model_desc: None,
            target_seq: None,
            upload: None,
            no_mode_change: false,
            setpoint: None,
            autopilot: None,
            release: ReleaseMethod::Gripper,
            release_lead_ms: 0,
            link_latency: crate::latency::LinkLatency::Auto,
            impact_model: crate::env::ImpactModel::LiveMean,
            wind_observe_s: 0.0,
            min_hit_probability: 0.0,
            max_passes: 1,
            drop_alt: crate::mission::DropAlt {
                min_m: None,
                max_m: None,
            },
            threat_margin_m: 0.0,
            area_margin_m: 0.0,
            link_timeout: Duration::from_secs(30),
            seed: None,
            status: true,
        }
    }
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
    /// The wind estimate `--wind-observe-s` found before the mission (None without it).
    pub wind_observed: Option<crate::wind::WindEstimate>,
}

/// The turn setpoint for `nz` at groundspeed `v`: bank atan(N_z) (type_mask 254) or the
/// yaw rate g N_z / V. ([`SetpointForm::Path`] needs the position: [`path_setpoint`]; given
/// here it is sent as the bank.)
pub fn setpoint(target: (u8, u8), form: SetpointForm, nz: f64, v: f64, time_ms: u32) -> MavMessage {
    let (q, mask, rate) = match form {
        SetpointForm::Bank | SetpointForm::Path => {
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

/// PX4's path setpoint for `nz` from state `k` (NED about `home`), holding `alt_amsl_m`:
/// SET_POSITION_TARGET_GLOBAL_INT (MAV_FRAME_GLOBAL_INT, yaw and yaw rate ignored) through
/// `k`'s position along its ground velocity, with the lateral acceleration g N_z across it.
///
/// PX4 turns the acceleration normal to the velocity into the path's curvature
/// a / |v|^2 = g N_z / V^2, a turn rate of g N_z / V, the coordinated turn's. At the PX4 this
/// was measured against (main @ 02e73e3b) it takes the acceleration's side with the opposite
/// sign (FixedWingModeManager: direction = -v x a): an acceleration to the right turns it
/// left (EXPERIMENTS.md section 11). So the acceleration is sent mirrored: to the left for a
/// right turn (N_z > 0), which PX4 flies as a right turn.
pub fn path_setpoint(
    target: (u8, u8),
    home: &Origin,
    k: &Kinematics,
    alt_amsl_m: f64,
    nz: f64,
    time_ms: u32,
) -> MavMessage {
    let g = home.to_geodetic(Ned {
        n: k.n,
        e: k.e,
        d: -k.h,
    });
    let v = k.vn.hypot(k.ve).max(1.0);
    let a = G0 * nz;
    // The unit vector left of the velocity, (ve, -vn) / v: PX4 mirrors it into a right turn.
    let (afx, afy) = (a * k.ve / v, -a * k.vn / v);
    MavMessage::SET_POSITION_TARGET_GLOBAL_INT(SET_POSITION_TARGET_GLOBAL_INT_DATA {
        time_boot_ms: time_ms,
        lat_int: units::deg_to_e7(g.lat_deg),
        lon_int: units::deg_to_e7(g.lon_deg),
        alt: alt_amsl_m as f32,
        vx: k.vn as f32,
        vy: k.ve as f32,
        vz: 0.0,
        afx: afx as f32,
        afy: afy as f32,
        afz: 0.0,
        yaw: 0.0,
        yaw_rate: 0.0,
        type_mask: PositionTargetTypemask::from_bits_retain(1024 | 2048),
        target_system: target.0,
        target_component: target.1,
        coordinate_frame: MavFrame::MAV_FRAME_GLOBAL_INT,
    })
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
    let autopilot = cfg.autopilot.or(s.tel.autopilot_seen).unwrap_or_default();
    s.tel.autopilot = autopilot;
    if cfg.status {
        eprintln!(
            "autopilot: {autopilot} ({})",
            if cfg.autopilot.is_some() {
                "--autopilot"
            } else {
                "from its HEARTBEAT"
            }
        );
    }
    interrupted()?;
    let lockstep = match lockstep {
        Some(l) => l,
        None => s.param("SIM_LOCKSTEP").await.is_some_and(|v| v > 0.5),
    };
    // Streams: GLOBAL_POSITION_INT, ATTITUDE and VFR_HUD at 10 Hz (the wind triangle pairs
    // each fix's velocity with its heading and airspeed: a 2 Hz airspeed is stale by up to
    // half a second, 0.5 m/s of triangle in a speed change), the rest at 2 Hz.
    let mut interval_ok = true;
    for (id, us) in [
        (33u32, 100_000f32),
        (30, 100_000.0),
        (74, 100_000.0),
        (autopilot.wind_message_id(), 500_000.0),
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

    if lockstep {
        // The companion advances the vehicle: its clock is the vehicle's.
        s.set_lockstep_clock();
    }
    // Pre-flight: a fresh fix, armed, airborne, telemetry rate (and in real time the latency).
    let want_fix = s.tel.fixes + 1;
    // Vehicle ms per wall ms over the pre-flight (a sped-up SITL's speedup; 1 in lockstep).
    let mut pre_rate = 1.0;
    if lockstep {
        // Nothing streams until the vehicle is stepped: ask for the fix, the attitude, and the
        // airspeed and wind the episode constants come from (as the envs read them from the
        // reset's burst), each answered right after its ack.
        for id in [33u32, 30, 74, autopilot.wind_message_id()] {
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
        // Meanwhile the link latency: a TIMESYNC round trip every 200 ms (wall).
        let wall0 = Instant::now();
        let mut asked = Instant::now() - Duration::from_secs(1);
        while s.tel.time_ms().unwrap_or(t0) < t0 + 2000 {
            if cfg.link_latency.measures() && asked.elapsed() >= Duration::from_millis(200) {
                asked = Instant::now();
                s.timesync().await;
            }
            s.next(Duration::from_millis(200)).await;
            if wall.elapsed() > Duration::from_secs(10) {
                break;
            }
        }
        if cfg.link_latency.measures() {
            // The last replies of a slow link.
            let until = Instant::now() + Duration::from_millis(600);
            while s.latency.samples().len() < s.latency.requests() as usize
                && Instant::now() < until
            {
                s.next(until.saturating_duration_since(Instant::now()))
                    .await;
            }
        }
        let dt = s.tel.time_ms().unwrap_or(t0).saturating_sub(t0) as f64 / 1000.0;
        let dw = wall0.elapsed().as_secs_f64();
        if dt > 0.0 && dw > 0.0 {
            pre_rate = (dt / dw).clamp(0.01, 1000.0);
        }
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

    // The wind estimate from the pre-flight on (a real-time vehicle may be watched loitering).
    let (wind_est, wind_observed) = if lockstep || cfg.wind_observe_s <= 0.0 {
        (crate::wind::WindEstimator::new(), None)
    } else {
        let e = observe_wind(&mut s, cfg, &stop).await?;
        let found = e.estimate();
        (e, found)
    };
    interrupted()?;
    let k = s
        .tel
        .kinematics()
        .ok_or_else(|| FlyError::Preflight("no position".into()))?;

    if cfg.status {
        let now = cfg.link_latency.compensate_ms(&s.latency, pre_rate);
        let r = crate::latency::LatencyReport::of(cfg.link_latency, &s.latency, now, pre_rate);
        if lockstep && cfg.link_latency.measures() {
            eprintln!("link latency: measured by TIMESYNC from the first step (lockstep)");
        } else {
            eprintln!("{}", r.line());
        }
    }
    if cfg.link_latency.measures() && !lockstep && s.latency.unanswered() {
        eprintln!("{}", crate::latency::UNANSWERED_WARNING);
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

    let commanding = autopilot.mode_name(autopilot.commanding_mode());
    if !cfg.no_mode_change {
        let mut f = Flight::new(s, cfg, lockstep, home, geom, stop.clone());
        f.wind_est = wind_est;
        f.wind_observed = wind_observed;
        if !f.enter_commanding().await {
            return Err(FlyError::Preflight(format!(
                "the vehicle refused {commanding}"
            )));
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
        let wall = Instant::now();
        while !f.s.tel.guided() && wall.elapsed() < Duration::from_secs(3) {
            // PX4 leaves OFFBOARD without a setpoint stream: keep it going meanwhile.
            f.keep_setpoint_fresh().await;
            f.s.next(Duration::from_millis(100)).await;
        }
        if !f.s.tel.guided() {
            return Err(FlyError::Preflight(format!(
                "the vehicle did not enter {commanding}"
            )));
        }
        return finish(f, guidance, aiming).await;
    }
    // --no-mode-change: the operator puts the vehicle in GUIDED (PX4: OFFBOARD, which it
    // offers only while setpoints stream: wings level meanwhile).
    let mut f = Flight::new(s, cfg, lockstep, home, geom, stop.clone());
    f.wind_est = wind_est;
    f.wind_observed = wind_observed;
    let wall = Instant::now();
    while !f.s.tel.guided() {
        if wall.elapsed() > Duration::from_secs(60) {
            return Err(FlyError::Preflight(format!(
                "--no-mode-change: the vehicle never entered {commanding}"
            )));
        }
        f.keep_setpoint_fresh().await;
        f.s.next(Duration::from_millis(100)).await;
    }
    finish(f, guidance, aiming).await
}

/// `--wind-observe-s`: folds every fix of the next `cfg.wind_observe_s` seconds of vehicle
/// time into a wind estimator while the vehicle flies as it was (ArduPlane in GUIDED
/// loiters), ending early once the heading has swept two full turns. Says what it found.
async fn observe_wind(
    s: &mut Session,
    cfg: &FlyConfig,
    stop: &AtomicBool,
) -> Result<crate::wind::WindEstimator, FlyError> {
    let mut est = crate::wind::WindEstimator::new();
    let Some(t0) = s.tel.time_ms() else {
        return Ok(est);
    };
    let until = t0 + (cfg.wind_observe_s * 1000.0) as u64;
    let wall = Instant::now();
    let wall_max = Duration::from_secs_f64(cfg.wind_observe_s.min(600.0) + 30.0);
    let mut last_fix = 0u64;
    let (mut swept, mut last_yaw) = (0.0f64, None::<f64>);
    while s.tel.time_ms().unwrap_or(t0) < until && swept < 4.0 * std::f64::consts::PI {
        if stop.load(Ordering::SeqCst) {
            return Err(FlyError::Interrupted);
        }
        if wall.elapsed() > wall_max {
            break;
        }
        s.next(Duration::from_millis(200)).await;
        let tel = &s.tel;
        if tel.fixes == last_fix {
            continue;
        }
        last_fix = tel.fixes;
        let (Some(k), Some(t)) = (tel.kinematics(), tel.time_ms()) else {
            continue;
        };
        if let (Some(y), Some(y0)) = (tel.yaw, last_yaw) {
            swept += skydrop_sitl::geo::wrap_pi(y - y0).abs();
        }
        last_yaw = tel.yaw.or(last_yaw);
        est.update(
            t,
            [k.vn, k.ve],
            tel.yaw,
            tel.airspeed,
            tel.wind_time_ms.map(|_| tel.wind_ne),
        );
    }
    if cfg.status {
        let secs = s.tel.time_ms().unwrap_or(t0).saturating_sub(t0) as f64 / 1000.0;
        match est.estimate() {
            Some(e) => eprintln!(
                "wind observed for {secs:.0} s ({:.0} deg of heading): ({:.2}, {:.2}) N,E m/s \
                 +- {:.2}, pitot scale {:.3}, heading lag {:.2} s",
                swept.to_degrees(),
                e.wind_ne[0],
                e.wind_ne[1],
                e.std_m_s,
                e.airspeed_scale,
                e.yaw_lag_s
            ),
            None => eprintln!("wind observed for {secs:.0} s: no estimate (no telemetry)"),
        }
    }
    Ok(est)
}
