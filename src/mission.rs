//! The mission, written once. Everything a flight decides that is not I/O lives here, as
//! transport- and clock-free functions over plain structs, driven by the companion's fly
//! loop (async, over any link, real time or lockstep) and by the envs / eval (sync, in memory
//! or over a lockstep link), so a flight and an env episode of the same seed are the same
//! flight to the bit:
//! - [`Download`]: the mission protocol's download side (with [`DOWNLOAD_TRIES`] /
//!   [`DOWNLOAD_WAIT`]);
//! - [`target_item`], [`threats`], [`geometry`]: the episode's geometry from the downloaded
//!   mission and fence and the vehicle's first state;
//! - [`next_mark`]: the decision clock (one decision per 500 ms of vehicle time);
//! - [`standing`]: the termination check (terminal condition, else the step limit);
//! - [`advance`], [`reset`]: the simulator's MAV_CMD_USER_* commands;
//! - [`impact_deadline_ms`], [`verdict`]: the wait for the impact report and the judgement;
//! - [`Mission`]: the state machine that puts these together, fix by fix: (state, vehicle
//!   clock) in, [`Next`] out (hold, decide for a task, end), and the decision's N_z, the
//!   lockstep step plan or the real-time release instant. It does no I/O and reads no clock
//!   of its own: the drivers feed it the fixes they receive and do what it says.

use crate::mdp::{self, derive, find_release, terminal, Derived, Kinematics, MissionGeom, Task};
use crate::output::Outcome;
use mavlink::dialects::ardupilotmega::*;
use skydrop_sitl::dynamics::Airframe;
use skydrop_sitl::geo::{units, Geodetic, Origin};
use skydrop_sitl::payload;
use skydrop_sitl::preset::{timing, PresetConfig};
use skydrop_sitl::sensor::{self, Threat};
use std::collections::VecDeque;
use std::time::Duration;

/// Requests per step of a download before it fails.
pub const DOWNLOAD_TRIES: u32 = 5;
/// Wait for the answer to one download request.
pub const DOWNLOAD_WAIT: Duration = Duration::from_secs(1);

/// One download of all items of a mission type (MISSION_REQUEST_LIST, MISSION_COUNT, then
/// MISSION_REQUEST_INT / MISSION_ITEM_INT per item, then MISSION_ACK).
#[derive(Debug, Clone)]
pub struct Download {
    /// Which list (mission, fence, rally).
    pub ty: MavMissionType,
    /// The vehicle (sysid, compid).
    target: (u8, u8),
    /// Item count, once MISSION_COUNT arrived.
    count: Option<u16>,
    /// Items received so far, in order.
    pub items: Vec<MISSION_ITEM_INT_DATA>,
}

impl Download {
    /// A new download of `ty` from `target`.
    pub fn new(ty: MavMissionType, target: (u8, u8)) -> Self {
        Self {
            ty,
            target,
            count: None,
            items: Vec::new(),
        }
    }

    /// The request to send now (and to resend after a timeout).
    pub fn request(&self) -> MavMessage {
        let (s, c) = self.target;
        match self.count {
            None => MavMessage::MISSION_REQUEST_LIST(MISSION_REQUEST_LIST_DATA {
                target_system: s,
                target_component: c,
                mission_type: self.ty,
            }),
            Some(_) => MavMessage::MISSION_REQUEST_INT(MISSION_REQUEST_INT_DATA {
                seq: self.items.len() as u16,
                target_system: s,
                target_component: c,
                mission_type: self.ty,
            }),
        }
    }

    /// Feeds a received message; true when it advanced the transfer.
    pub fn on(&mut self, m: &MavMessage) -> bool {
        match m {
            MavMessage::MISSION_COUNT(c) if c.mission_type == self.ty && self.count.is_none() => {
                self.count = Some(c.count);
                true
            }
            MavMessage::MISSION_ITEM_INT(i)
                if i.mission_type == self.ty
                    && self.count.is_some()
                    && i.seq as usize == self.items.len() =>
            {
                self.items.push(i.clone());
                true
            }
            _ => false,
        }
    }

    /// True once every item arrived.
    pub fn done(&self) -> bool {
        self.count.is_some_and(|c| self.items.len() >= c as usize)
    }

    /// The final MISSION_ACK.
    pub fn ack(&self) -> MavMessage {
        MavMessage::MISSION_ACK(MISSION_ACK_DATA {
            target_system: self.target.0,
            target_component: self.target.1,
            mavtype: MavMissionResult::MAV_MISSION_ACCEPTED,
            mission_type: self.ty,
            opaque_id: 0,
        })
    }

    /// What the transfer is waiting for (for error messages).
    pub fn waiting_for(&self) -> String {
        match self.count {
            None => format!("MISSION_COUNT for {:?}", self.ty),
            Some(_) => format!("{:?} item {}", self.ty, self.items.len()),
        }
    }
}

/// The drop target: mission item `seq` when given, else the first NAV_WAYPOINT with
/// seq >= 1 (seq 0 is home, as in ArduPilot).
pub fn target_item(
    mission: &[MISSION_ITEM_INT_DATA],
    seq: Option<u16>,
) -> Option<&MISSION_ITEM_INT_DATA> {
    match seq {
        Some(n) => mission.iter().find(|i| i.seq == n),
        None => mission
            .iter()
            .find(|i| i.seq >= 1 && i.command == MavCmd::MAV_CMD_NAV_WAYPOINT),
    }
}

/// Local NED (at home's altitude) of a mission item's lat/lon.
pub fn item_ned(home: &Origin, i: &MISSION_ITEM_INT_DATA) -> [f64; 2] {
    let p = home.to_ned(Geodetic {
        lat_deg: units::e7_to_deg(i.x),
        lon_deg: units::e7_to_deg(i.y),
        alt_m: home.geo.alt_m,
    });
    [p.n, p.e]
}

/// The threats of a fence: its circle exclusions with a finite positive radius (param1).
pub fn threats(home: &Origin, fence: &[MISSION_ITEM_INT_DATA]) -> Vec<Threat> {
    fence
        .iter()
        .filter(|i| {
            i.command == MavCmd::MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION
                && i.param1.is_finite()
                && i.param1 > 0.0
        })
        .map(|i| {
            let [n, e] = item_ned(home, i);
            Threat {
                n,
                e,
                radius_m: i.param1 as f64,
            }
        })
        .collect()
}

/// The episode's geometry from the target, the threats and the vehicle's first state `k`:
/// the fall is cached for the airspeed (VFR_HUD, else groundspeed less the wind) and height,
/// and the mission area (the preset's square) is centred between the start and the target,
/// the start being the vehicle when it begins outside R_tgt (guidance), else home (an aiming
/// start).
pub fn geometry(
    preset: &PresetConfig,
    home: &Origin,
    target: [f64; 2],
    threats: Vec<Threat>,
    k: &Kinematics,
    airspeed: Option<f64>,
    wind_ne: [f64; 2],
) -> MissionGeom {
    let air = airspeed.unwrap_or_else(|| (k.vn - wind_ne[0]).hypot(k.ve - wind_ne[1]));
    let fall = payload::still_air_fall(air, k.h, &preset.payload, home.geo.alt_m);
    let at_home = MissionGeom::new(
        preset,
        target,
        threats,
        [0.0, 0.0],
        preset.area_m / 2.0,
        fall,
        wind_ne,
    );
    if k.n.hypot(k.e) > 1.0 && derive(k, &at_home).d_los > at_home.r_tgt_m {
        MissionGeom {
            area_centre: [(k.n + target[0]) / 2.0, (k.e + target[1]) / 2.0],
            d_los0_m: (target[0] - k.n).hypot(target[1] - k.e),
            ..at_home
        }
    } else {
        at_home
    }
}

/// The decision period in vehicle milliseconds.
pub const DECISION_MS: u64 = (timing::DECISION_PERIOD * 1000.0) as u64;

/// The next decision mark after a decision at vehicle time `now_ms` for the mark `mark_ms`:
/// marks fall every `period_ms` from the first decision, and a decision is taken at the first
/// fix at or after each mark; marks already passed without a fix are skipped, so the cadence
/// never drifts by the fix interval.
pub fn next_mark(mark_ms: u64, now_ms: u64, period_ms: u64) -> u64 {
    let next = mark_ms + period_ms;
    if next > now_ms {
        next
    } else {
        // Skip the marks missed (a lost fix, a stalled link): the first one after `now_ms`.
        next + (now_ms - next) / period_ms * period_ms + period_ms
    }
}

/// How an episode stands at a decision state.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Standing {
    /// Neither terminal nor out of steps: decide.
    Running,
    /// The task's terminal condition (Eq. 3, 6); `Success` in guidance is the hand-over to
    /// aiming (aiming's success is the release, [`Mission::plan`] / [`Mission::release_ahead`]).
    Terminal(Outcome),
    /// `max_steps` decisions taken: a time limit, not a terminal state (the TD target
    /// bootstraps; a flight ends `timeout`).
    Truncated,
}

/// How the episode of `task` stands in state `k` after `steps` decisions: the one
/// termination check of the fly loop (before each decision) and the envs (after each step).
pub fn standing(
    task: Task,
    steps: u32,
    max_steps: u32,
    k: &Kinematics,
    geom: &MissionGeom,
    d: &Derived,
) -> Standing {
    match terminal(task, k, geom, d) {
        Some(o) => Standing::Terminal(o),
        None if steps >= max_steps => Standing::Truncated,
        None => Standing::Running,
    }
}

/// One lockstep decision.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum StepPlan {
    /// Send the setpoint: the vehicle flies one decision period under it.
    Full,
    /// Release inside this period: advance `substeps` (0 = now) under the setpoint, then
    /// release; `predicted_err` is the predicted impact error at that substep.
    Release { substeps: u32, predicted_err: f64 },
}

/// Simulator command: reset an episode from a seed (skydrop-sitl).
pub const MAV_CMD_USER_1: u32 = 31010;
/// Simulator command: advance a lockstep SITL by param1 substeps (skydrop-sitl).
pub const MAV_CMD_USER_2: u32 = 31011;

/// A MavCmd from its number (the MAV_CMD_USER_* ones).
pub fn cmd_id(n: u32) -> MavCmd {
    num_traits::FromPrimitive::from_u32(n).unwrap_or(MavCmd::MAV_CMD_USER_1)
}

/// A COMMAND_LONG to `target` (params 4-7 zero).
pub fn command_long(target: (u8, u8), cmd: MavCmd, p: [f32; 3]) -> MavMessage {
    MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
        param1: p[0],
        param2: p[1],
        param3: p[2],
        command: cmd,
        target_system: target.0,
        target_component: target.1,
        ..Default::default()
    })
}

/// ArduPlane's MAV_CMD_GUIDED_CHANGE_ALTITUDE to `target`: climb or sink to `h_m` above home
/// at the vehicle's own rate (COMMAND_INT, MAV_FRAME_GLOBAL_RELATIVE_ALT: ArduPlane reads
/// it only as COMMAND_INT, and only in GUIDED).
pub fn change_altitude(target: (u8, u8), h_m: f64) -> MavMessage {
    MavMessage::COMMAND_INT(COMMAND_INT_DATA {
        z: h_m as f32,
        command: MavCmd::MAV_CMD_GUIDED_CHANGE_ALTITUDE,
        frame: MavFrame::MAV_FRAME_GLOBAL_RELATIVE_ALT,
        target_system: target.0,
        target_component: target.1,
        ..Default::default()
    })
}

/// How close to the drop height the vehicle must be before aiming begins, m: 2 m plus
/// 0.5 % of the height (PX4 SIH holds its path setpoint's altitude within about 2 m; within the
/// tolerance the live predictors take the fall from the height the vehicle is at).
pub fn height_tolerance_m(h_m: f64) -> f64 {
    2.0 + 0.005 * h_m.abs()
}

/// How often, in vehicle ms, guidance weighs the drop height again (as the gust estimate
/// grows).
pub const DROP_HEIGHT_EVERY_MS: u64 = 30_000;

/// MAV_CMD_USER_2: advance a lockstep SITL by `substeps` (one burst after), or with
/// `next_setpoint_only` set, make the next SET_ATTITUDE_TARGET advance only `substeps`.
pub fn advance(target: (u8, u8), substeps: u32, next_setpoint_only: bool) -> MavMessage {
    command_long(
        target,
        cmd_id(MAV_CMD_USER_2),
        [
            substeps as f32,
            if next_setpoint_only { 1.0 } else { 0.0 },
            0.0,
        ],
    )
}

/// MAV_CMD_USER_1: reset the episode of a 32-bit seed, carried exactly (param1 = low 16 bits,
/// param2 = high 16 bits; param3 1 = an aiming start).
pub fn reset(target: (u8, u8), seed: u32, aiming: bool) -> MavMessage {
    command_long(
        target,
        cmd_id(MAV_CMD_USER_1),
        [
            (seed & 0xffff) as f32,
            (seed >> 16) as f32,
            if aiming { 1.0 } else { 0.0 },
        ],
    )
}

/// Vehicle time by which the impact report must have come after a release at `release_ms`:
/// the fall time + 5 s.
pub fn impact_deadline_ms(release_ms: u64, fall_time_s: f64) -> u64 {
    release_ms + (fall_time_s * 1000.0) as u64 + 5000
}

/// The verdict of a mission: success = the release ACCEPTED by the vehicle, no breach, and the
/// impact error (the vehicle's report when there is one, else the prediction) <= R_fine.
/// `ended` is how the flight ended otherwise (`Success` when it released). Returns the
/// outcome, the success flag and the impact error used.
pub fn verdict(
    ended: Outcome,
    released: bool,
    breach: bool,
    reported_m: Option<f64>,
    predicted_m: Option<f64>,
    r_fine_m: f64,
) -> (Outcome, bool, Option<f64>) {
    let impact = reported_m.or(predicted_m);
    let success = released && !breach && impact.is_some_and(|e| e <= r_fine_m);
    let outcome = match ended {
        Outcome::Success if breach => Outcome::Breach,
        Outcome::Success if !success => Outcome::Missed,
        o => o,
    };
    (outcome, success, impact)
}

/// The flight's own protections, checked at every fix (not part of the MDP the learner is
/// trained on): a breach the vehicle reports or the companion sees, and the margins to the
/// threats and the mission area's edge.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Failsafes {
    /// Abort when closer than this to a threat's edge (m; 0 = at the edge).
    pub threat_margin_m: f64,
    /// Abort when closer than this to the mission area's edge (m).
    pub area_margin_m: f64,
}

/// The rules one mission is flown by.
#[derive(Debug, Clone)]
pub struct Rules {
    /// Decisions per task before a timeout (T).
    pub max_steps: u32,
    /// N_z max of the preset (action 1 = N_z max).
    pub nz_max: f64,
    /// The companion's model airframe (release propagation).
    pub airframe: Airframe,
    /// A flight hands over from guidance to aiming; a training episode of guidance ends at
    /// its terminal state instead.
    pub hand_over: bool,
    /// The flight's failsafes; None for a training episode (the MDP's terminations only).
    pub failsafes: Option<Failsafes>,
    /// Send the release this many ms of vehicle time before the predicted instant (the
    /// link's and the release mechanism's latency); 0 = at the instant.
    pub release_lead_ms: f64,
    /// The link's latency as the companion knows it, ms (one way; whole physics steps): the
    /// telemetry is this old and what is sent acts this late. The policies then decide, and the
    /// release is timed, from the state predicted for when a command sent now acts
    /// ([`Mission::seen`]); 0 = none (decide on the telemetry as it comes).
    pub link_latency_ms: f64,
    /// Passes over the drop zone a mission may make (`--max-passes`): a release declined
    /// (`--min-hit-probability`) on a pass before the last goes round for another
    /// ([`Mission::go_around`]); 1 = the first pass only.
    pub max_passes: u32,
    /// The heights the payload may be dropped from: guidance picks the one with the best
    /// odds ([`Mission::drop_height`]) and aiming waits until the vehicle is there.
    pub drop_alt: DropAlt,
}

/// `drop_alt_min_m` / `drop_alt_max_m`: the drop heights allowed, m above home. A bound not
/// given is the height the mission starts at (so neither = that height only, today's drop;
/// only a floor = from it up to the start height or the floor itself if higher).
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct DropAlt {
    /// Lowest drop height, m above home.
    pub min_m: Option<f64>,
    /// Highest drop height, m above home.
    pub max_m: Option<f64>,
}

impl DropAlt {
    /// The range for a mission that starts at height `h0` (None: neither bound given).
    pub fn range(&self, h0: f64) -> Option<[f64; 2]> {
        match (self.min_m, self.max_m) {
            (None, None) => None,
            (Some(lo), None) => Some([lo, h0.max(lo)]),
            (None, Some(hi)) => Some([h0.min(hi), hi]),
            (Some(lo), Some(hi)) => Some([lo.min(hi), hi.max(lo)]),
        }
    }

    /// The bounds checked: finite, positive, min <= max.
    pub fn checked(self) -> Result<Self, String> {
        for (name, v) in [
            ("drop_alt_min_m", self.min_m),
            ("drop_alt_max_m", self.max_m),
        ] {
            if let Some(v) = v {
                if !(v.is_finite() && v > 0.0) {
                    return Err(format!(
                        "{name} must be a height above home in m (> 0), not {v}"
                    ));
                }
            }
        }
        if let (Some(lo), Some(hi)) = (self.min_m, self.max_m) {
            if lo > hi {
                return Err(format!("drop_alt_min_m {lo} is above drop_alt_max_m {hi}"));
            }
        }
        Ok(self)
    }
}

impl Rules {
    /// The rules of `preset`: one task, no failsafes (a training episode).
    pub fn episode(preset: &PresetConfig) -> Self {
        Self {
            max_steps: preset.max_steps,
            nz_max: preset.nz_max,
            airframe: mdp::model_airframe(preset),
            hand_over: false,
            failsafes: None,
            release_lead_ms: 0.0,
            link_latency_ms: 0.0,
            max_passes: 1,
            drop_alt: DropAlt::default(),
        }
    }

    /// The rules of a whole flight of `preset`: hand-over and failsafes.
    pub fn flight(preset: &PresetConfig, failsafes: Failsafes) -> Self {
        Self {
            hand_over: true,
            failsafes: Some(failsafes),
            ..Self::episode(preset)
        }
    }
}

/// What the mission says to do at a fix.
#[derive(Debug, Clone, PartialEq)]
pub enum Next {
    /// Before the next decision mark: keep flying the last setpoint.
    Hold,
    /// A decision mark: the policy of this task commands N_z ([`Mission::act`]).
    Decide(Task),
    /// The task's terminal condition ([`standing`]).
    Terminal(Outcome),
    /// The step limit: a timeout (the TD target bootstraps through it).
    Truncated,
    /// A failsafe ended the flight, with what tripped it.
    Failsafe(Outcome, String),
}

/// How many recent commands a mission keeps (3.2 s of decisions: longer than any link
/// latency it compensates).
const SENT_KEPT: usize = 32;

/// Whole physics steps of `ms` (rounded; 0 for a negative or non-finite value).
fn steps_of(ms: f64) -> u32 {
    if ms.is_finite() && ms > 0.0 {
        (ms / timing::PHYSICS_DT_MS as f64).round().min(1e5) as u32
    } else {
        0
    }
}

/// One mission as a state machine over the fixes it is fed: the task, the decisions taken,
/// the decision clock and the N_z being flown. The fly loop and the envs drive it alike.
#[derive(Debug, Clone)]
pub struct Mission {
    /// The episode's geometry.
    pub geom: MissionGeom,
    /// The rules.
    pub rules: Rules,
    /// The task being flown.
    pub task: Task,
    /// Decisions taken in the current task.
    pub steps: u32,
    /// Passes over the drop zone begun (1 from the first hand-over to aiming; 0 before).
    pub passes: u32,
    /// A go-around's outbound leg: flown wings level until the vehicle has left R_tgt;
    /// guidance then brings it back and hands over.
    leaving: bool,
    /// The drop heights allowed (`rules.drop_alt` at the start height), low to high.
    pub drop_range: Option<[f64; 2]>,
    /// The drop height chosen (above home, m), once [`Mission::drop_height`] chose one.
    pub drop_h_m: Option<f64>,
    /// When guidance weighs the drop height next (vehicle ms).
    next_height_ms: u64,
    /// The N_z being flown (the last decision's).
    pub nz: f64,
    /// The next decision mark (vehicle ms).
    mark_ms: u64,
    /// The recent commands as (vehicle ms sent, N_z), oldest first: over a latent link the
    /// vehicle is still flying them when the next decision is taken.
    sent: VecDeque<(u64, f64)>,
}

impl Mission {
    /// A mission over `geom` from the state `k` (the first decision is due at once):
    /// `task` when given, else aiming when `k` is already inside R_tgt, guidance otherwise.
    pub fn new(geom: MissionGeom, rules: Rules, task: Option<Task>, k: &Kinematics) -> Self {
        let task = task.unwrap_or_else(|| {
            if derive(k, &geom).d_los <= geom.r_tgt_m {
                Task::Aiming
            } else {
                Task::Guidance
            }
        });
        let drop_range = rules.drop_alt.range(k.h);
        Self {
            geom,
            rules,
            task,
            steps: 0,
            passes: u32::from(task == Task::Aiming),
            leaving: false,
            drop_range,
            drop_h_m: None,
            next_height_ms: 0,
            nz: 0.0,
            mark_ms: k.time_ms,
            sent: VecDeque::new(),
        }
    }

    /// The hand-over to aiming (the same episode goes on, its step count afresh).
    pub fn hand_over(&mut self) {
        self.task = Task::Aiming;
        self.steps = 0;
        self.passes += 1;
    }

    /// A release declined on this pass: when a pass is left (`rules.max_passes`), go round:
    /// the guidance task (its step count afresh) flies out of R_tgt and back in, and hands over to
    /// aiming for the next pass: the outbound leg wings level ([`Mission::act`]). False on the
    /// last pass (the mission then ends `no_drop`).
    pub fn go_around(&mut self) -> bool {
        if self.task != Task::Aiming || self.passes >= self.rules.max_passes {
            return false;
        }
        self.task = Task::Guidance;
        self.steps = 0;
        self.leaving = true;
        true
    }

    /// One fix `k` (with `d` = derive(k)): the failsafes, then at a decision mark the
    /// termination check and the hand-over. `vehicle_breach`: the vehicle reported a fence
    /// breach.
    pub fn on_fix(&mut self, k: &Kinematics, d: &Derived, vehicle_breach: bool) -> Next {
        if let Some(f) = self.rules.failsafes {
            if vehicle_breach || d.inside_threat.is_some() {
                return Next::Failsafe(Outcome::Breach, "inside a no-fly zone".into());
            }
            if d.min_edge < f.threat_margin_m {
                return Next::Failsafe(
                    Outcome::Aborted,
                    format!(
                        "{:.0} m from a threat edge (margin {} m)",
                        d.min_edge, f.threat_margin_m
                    ),
                );
            }
            let g = &self.geom;
            let to_edge = sensor::area_edge_distance(g.area_centre, g.area_half_m, [k.n, k.e]);
            if to_edge < 0.0 {
                return Next::Failsafe(Outcome::OutOfArea, "out of the mission area".into());
            }
            if to_edge < f.area_margin_m {
                return Next::Failsafe(
                    Outcome::Aborted,
                    format!(
                        "{to_edge:.0} m from the mission area's edge (margin {} m)",
                        f.area_margin_m
                    ),
                );
            }
        }
        if k.time_ms < self.mark_ms {
            return Next::Hold;
        }
        if self.leaving && d.d_los > self.geom.r_tgt_m {
            self.leaving = false;
        }
        let off_height = self
            .drop_h_m
            .is_some_and(|h| (k.h - h).abs() > height_tolerance_m(h));
        let max = self.rules.max_steps;
        match standing(self.task, self.steps, max, k, &self.geom, d) {
            // A go-around's outbound leg inside R_tgt, or not yet at the drop height: guidance
            // flies on (to its step limit). Off the height the vehicle goes round as after a
            // declined pass (a run-in from R_tgt when it comes back, not an aim begun deep
            // inside it wherever the height was reached).
            Standing::Terminal(Outcome::Success)
                if self.task == Task::Guidance && (self.leaving || off_height) =>
            {
                if off_height {
                    self.leaving = true;
                }
                if self.steps >= max {
                    Next::Truncated
                } else {
                    Next::Decide(self.task)
                }
            }
            Standing::Terminal(Outcome::Success)
                if self.task == Task::Guidance && self.rules.hand_over =>
            {
                self.hand_over();
                Next::Decide(Task::Aiming)
            }
            Standing::Running => Next::Decide(self.task),
            Standing::Terminal(o) => Next::Terminal(o),
            Standing::Truncated => Next::Truncated,
        }
    }

    /// `rules.drop_alt`: in guidance, every [`DROP_HEIGHT_EVERY_MS`] of vehicle time from
    /// the first fix, the drop height with the best odds under the flight's WIND `samples`
    /// ([`crate::odds::best_drop_height`], at the air speed `k` shows); the geometry's fall,
    /// R_tgt and e_max become that height's. Returns the height when the choice is new (the
    /// driver then commands it), None otherwise.
    pub fn drop_height(
        &mut self,
        k: &Kinematics,
        samples: &crate::odds::WindSamples,
        preset: &PresetConfig,
        ground_amsl_m: f64,
    ) -> Option<f64> {
        let range = self.drop_range?;
        if self.task != Task::Guidance || k.time_ms < self.next_height_ms {
            return None;
        }
        self.next_height_ms = k.time_ms + DROP_HEIGHT_EVERY_MS;
        let w = self.geom.wind_ne;
        let air = (k.vn - w[0]).hypot(k.ve - w[1]);
        if !(air.is_finite() && air > 1.0) {
            return None;
        }
        let grid = &mut self.geom.fall_grid;
        let (h, _) = crate::odds::best_drop_height(
            samples,
            w,
            air,
            range,
            self.drop_h_m.unwrap_or(k.h),
            |h| grid.fall(air, h, preset, ground_amsl_m),
            self.geom.r_fine_m,
        );
        if (self.drop_h_m.unwrap_or(k.h) - h).abs() < 0.5 {
            // Where it is (or was sent): nothing to command.
            self.drop_h_m.get_or_insert(h);
            return None;
        }
        self.drop_h_m = Some(h);
        self.geom.drop_h_m = Some(h);
        let fall = self.geom.fall_grid.fall(air, h, preset, ground_amsl_m);
        self.geom.set_fall(preset, fall);
        Some(h)
    }

    /// A drop height the vehicle refused: the mission drops from `h_m` (where it is) instead.
    pub fn hold_height(
        &mut self,
        h_m: f64,
        air_m_s: f64,
        preset: &PresetConfig,
        ground_amsl_m: f64,
    ) {
        self.drop_range = Some([h_m, h_m]);
        self.drop_h_m = Some(h_m);
        self.geom.drop_h_m = Some(h_m);
        let fall = payload::still_air_fall(air_m_s, h_m, &preset.payload, ground_amsl_m);
        self.geom.set_fall(preset, fall);
    }

    /// The decision at vehicle time `now_ms`: the normalised action in [-1, 1] (f32, as
    /// every env steps with); returns the N_z to fly until the next one.
    pub fn act(&mut self, action: f32, now_ms: u64) -> f64 {
        // A go-around's outbound leg is flown wings level (the guidance policies are trained
        // from outside R_tgt in; inside it they circle the target), straight out of R_tgt:
        // the threats are placed clear of the target by more than R_tgt
        // (`threat_clear_target_m`), the mission area's edge further still.
        self.nz = if self.leaving {
            0.0
        } else {
            mdp::action_nz(action, self.rules.nz_max)
        };
        if self.sent.len() == SENT_KEPT {
            self.sent.pop_front();
        }
        self.sent.push_back((now_ms, self.nz));
        self.steps += 1;
        self.mark_ms = next_mark(self.mark_ms, now_ms, DECISION_MS);
        self.nz
    }

    /// The next decision mark (vehicle ms).
    pub fn mark_ms(&self) -> u64 {
        self.mark_ms
    }

    /// The normalised action of a policy's N_z command.
    pub fn action(&self, nz: f64) -> f32 {
        mdp::nz_action(nz, self.rules.nz_max)
    }

    /// The link latency in whole physics steps (as SIM_LATENCY_MS rounds it).
    pub fn link_latency_steps(&self) -> u32 {
        steps_of(self.rules.link_latency_ms)
    }

    /// The state a decision at `k` acts from: with a link latency L, `k` propagated 2L (the
    /// telemetry is L old and a command sent now acts L late) under the commands sent from 2L
    /// ago on (physics step `j` flies the last one sent at or before `now - 2L + j`; before the
    /// first one sent, the N_z `k` reports). Without a latency, `k` itself.
    pub fn seen(&self, k: &Kinematics) -> Kinematics {
        let steps = 2 * self.link_latency_steps();
        if steps == 0 {
            return *k;
        }
        let dt = u64::from(timing::PHYSICS_DT_MS);
        let from = k.time_ms.checked_sub(u64::from(steps) * dt);
        let nz_at = |j: u32| {
            from.map(|t| t + u64::from(j) * dt)
                .and_then(|t| self.sent.iter().rev().find(|(ms, _)| *ms <= t))
                .map_or(k.nz, |&(_, nz)| nz)
        };
        mdp::propagate(k, self.geom.wind_ne, nz_at, &self.rules.airframe, steps)
    }

    /// The state the payload leaves from when the release planned `substeps` physics steps
    /// after `k` (the decision state) is sent: `k` flown on under the N_z being flown by the
    /// companion's model, through the release lead too ([`Mission::plan`],
    /// [`Mission::release_ahead`]). The drop's odds are of this state.
    pub fn release_state(&self, k: &Kinematics, substeps: u32) -> Kinematics {
        let nz = self.nz;
        mdp::propagate(
            k,
            self.geom.wind_ne,
            |_| nz,
            &self.rules.airframe,
            substeps + self.lead_steps(),
        )
    }

    /// The release lead in whole physics steps.
    fn lead_steps(&self) -> u32 {
        steps_of(self.rules.release_lead_ms)
    }

    /// In aiming, the release within the next `window` physics steps from `k` under the N_z
    /// being flown, as (physics steps from now to send it, predicted impact error). With a
    /// release lead the instant is looked for that much further ahead and sent that much
    /// earlier (at once when the lead reaches past now).
    fn release_within(&self, k: &Kinematics, window: u32) -> Option<(u32, f64)> {
        if self.task != Task::Aiming {
            return None;
        }
        let lead = self.lead_steps();
        let af = &self.rules.airframe;
        find_release(k, &self.geom, self.nz, af, window + lead)
            .map(|(j, err)| (j.saturating_sub(lead), err))
    }

    /// Lockstep: the plan of the decision period from `k` under the N_z being flown.
    pub fn plan(&self, k: &Kinematics) -> StepPlan {
        match self.release_within(k, timing::SUBSTEPS_PER_DECISION) {
            Some((substeps, predicted_err)) => StepPlan::Release {
                substeps,
                predicted_err,
            },
            None => StepPlan::Full,
        }
    }

    /// Real time: the release found within the next `substeps` physics steps (about one fix
    /// interval), as (vehicle ms to wait before sending it; predicted impact error).
    pub fn release_ahead(&self, k: &Kinematics, substeps: u32) -> Option<(f64, f64)> {
        self.release_within(k, substeps)
            .map(|(j, err)| ((j * timing::PHYSICS_DT_MS) as f64, err))
    }

    /// A release from `k` would still land within R_fine (worth retrying).
    pub fn release_useful(&self, k: &Kinematics) -> bool {
        derive(k, &self.geom).impact_err <= self.geom.r_fine_m
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The tests' mission: target 3 km north of the start, no threats, a 6 km area,
    /// a_payload 100 m (R_tgt 200 m, e_max 250 m).
    fn north_3km(cfg: &PresetConfig) -> MissionGeom {
        let fall = payload::FallSummary {
            range_m: 100.0,
            fall_time_s: 5.0,
        };
        MissionGeom::new(
            cfg,
            [3000.0, 0.0],
            vec![],
            [0.0, 0.0],
            3000.0,
            fall,
            [0.0; 2],
        )
    }

    const NO_MARGINS: Failsafes = Failsafes {
        threat_margin_m: 0.0,
        area_margin_m: 0.0,
    };

    #[test]
    fn a_two_item_download() {
        let ty = MavMissionType::MAV_MISSION_TYPE_FENCE;
        let mut d = Download::new(ty, (1, 1));
        assert!(matches!(d.request(), MavMessage::MISSION_REQUEST_LIST(_)));
        assert!(!d.on(&MavMessage::MISSION_COUNT(MISSION_COUNT_DATA {
            count: 2,
            mission_type: MavMissionType::MAV_MISSION_TYPE_MISSION,
            ..Default::default()
        })));
        assert!(d.on(&MavMessage::MISSION_COUNT(MISSION_COUNT_DATA {
            count: 2,
            mission_type: ty,
            ..Default::default()
        })));
        let item = |seq| {
            MavMessage::MISSION_ITEM_INT(MISSION_ITEM_INT_DATA {
                seq,
                mission_type: ty,
                ..Default::default()
            })
        };
        assert!(!d.on(&item(1)), "out of order");
        assert!(d.on(&item(0)));
        assert!(matches!(d.request(), MavMessage::MISSION_REQUEST_INT(r) if r.seq == 1));
        assert!(!d.on(&item(0)), "duplicate");
        assert!(d.on(&item(1)));
        assert!(d.done());
    }

    #[test]
    fn decision_marks_every_500_ms_skipping_missed_ones() {
        // A fix on the mark: the next mark is 500 ms on.
        assert_eq!(next_mark(1000, 1000, 500), 1500);
        // A fix 60 ms after the mark (fixes every 120 ms): the cadence stays on the marks.
        assert_eq!(next_mark(1500, 1560, 500), 2000);
        // A fix exactly on the next mark, or past several: the first mark after it.
        assert_eq!(next_mark(1000, 1500, 500), 2000);
        assert_eq!(next_mark(1000, 2730, 500), 3000);
    }

    #[test]
    fn verdicts() {
        let v =
            |ended, released, breach, rep, pred| verdict(ended, released, breach, rep, pred, 10.0);
        assert_eq!(
            v(Outcome::Success, true, false, Some(3.0), Some(1.0)),
            (Outcome::Success, true, Some(3.0))
        );
        // The vehicle's report wins over the prediction.
        assert_eq!(
            v(Outcome::Success, true, false, Some(12.0), Some(1.0)),
            (Outcome::Missed, false, Some(12.0))
        );
        // No report (ArduPlane): the prediction.
        assert_eq!(
            v(Outcome::Success, true, false, None, Some(1.0)),
            (Outcome::Success, true, Some(1.0))
        );
        assert_eq!(
            v(Outcome::Success, true, true, Some(1.0), None).0,
            Outcome::Breach
        );
        // Never released: never a success, whatever the prediction.
        assert_eq!(
            v(Outcome::ReleaseFailed, false, false, None, Some(1.0)),
            (Outcome::ReleaseFailed, false, Some(1.0))
        );
        assert_eq!(
            v(Outcome::Timeout, false, false, None, None),
            (Outcome::Timeout, false, None)
        );
    }

    #[test]
    fn the_fence_gives_finite_positive_circles_only() {
        let home = Origin::default();
        let circle = |r: f32| MISSION_ITEM_INT_DATA {
            command: MavCmd::MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION,
            param1: r,
            x: home_e7(home.geo.lat_deg) + 1000,
            y: home_e7(home.geo.lon_deg),
            ..Default::default()
        };
        let t = threats(
            &home,
            &[
                circle(150.0),
                circle(f32::NAN),
                circle(f32::INFINITY),
                circle(0.0),
                circle(-5.0),
            ],
        );
        assert_eq!(t.len(), 1);
        assert_eq!(t[0].radius_m, 150.0);
        // 1000e-7 degrees of latitude north of home: about 11.1 m.
        assert!(
            (t[0].n - 11.1).abs() < 0.1 && t[0].e.abs() < 1e-6,
            "{:?}",
            t[0]
        );
    }

    fn home_e7(deg: f64) -> i32 {
        units::deg_to_e7(deg)
    }

    #[test]
    fn the_target_is_the_first_waypoint_after_home_or_the_named_seq() {
        let wp = |seq, command| MISSION_ITEM_INT_DATA {
            seq,
            command,
            ..Default::default()
        };
        let m = [
            wp(0, MavCmd::MAV_CMD_NAV_WAYPOINT),
            wp(1, MavCmd::MAV_CMD_NAV_LOITER_UNLIM),
            wp(2, MavCmd::MAV_CMD_NAV_WAYPOINT),
        ];
        assert_eq!(target_item(&m, None).map(|i| i.seq), Some(2));
        assert_eq!(target_item(&m, Some(1)).map(|i| i.seq), Some(1));
        assert!(target_item(&m, Some(7)).is_none());
        assert!(target_item(&m[..2], None).is_none());
    }

    #[test]
    fn standing_is_the_terminal_condition_then_the_step_limit() {
        let cfg = PresetConfig::small();
        // Target 3 km north; R_tgt = 2 a_payload = 200 m; e_max = 250 m.
        let g = north_3km(&cfg);
        let at = |n: f64| Kinematics {
            n,
            vn: 20.0,
            h: 100.0,
            ..Default::default()
        };
        let st = |task, steps, n| standing(task, steps, 10, &at(n), &g, &derive(&at(n), &g));
        assert_eq!(st(Task::Guidance, 3, 0.0), Standing::Running);
        assert_eq!(st(Task::Guidance, 10, 0.0), Standing::Truncated);
        // Inside R_tgt: the hand-over, even on the last step.
        assert_eq!(
            st(Task::Guidance, 10, 2850.0),
            Standing::Terminal(Outcome::Success)
        );
        // Aiming: beyond e_max is a miss; inside it only the release ends the episode.
        assert_eq!(st(Task::Aiming, 2, 2850.0), Standing::Running);
        assert_eq!(
            st(Task::Aiming, 2, 2000.0),
            Standing::Terminal(Outcome::Missed)
        );
    }

    #[test]
    fn the_machine_holds_between_marks_hands_over_and_trips_failsafes() {
        let cfg = PresetConfig::small();
        let fall = payload::FallSummary {
            range_m: 100.0,
            fall_time_s: 5.0,
        };
        // Target 3 km north (R_tgt 200 m), a threat of 100 m radius 1 km east, area 6 km.
        let threat = Threat {
            n: 0.0,
            e: 1000.0,
            radius_m: 100.0,
        };
        let g = MissionGeom::new(
            &cfg,
            [3000.0, 0.0],
            vec![threat],
            [0.0, 0.0],
            3000.0,
            fall,
            [0.0; 2],
        );
        let at = |n: f64, e: f64, t: u64| Kinematics {
            n,
            e,
            vn: 20.0,
            h: 100.0,
            time_ms: t,
            ..Default::default()
        };
        let margins = Failsafes {
            threat_margin_m: 0.0,
            area_margin_m: 0.0,
        };
        let mut m = Mission::new(
            g.clone(),
            Rules::flight(&cfg, margins),
            None,
            &at(0.0, 0.0, 0),
        );
        let fix = |m: &mut Mission, k: Kinematics| m.on_fix(&k, &derive(&k, &m.geom), false);
        assert_eq!(m.task, Task::Guidance);
        assert_eq!(fix(&mut m, at(0.0, 0.0, 0)), Next::Decide(Task::Guidance));
        // Full N_z through the f32 action; the next mark 500 ms on.
        assert_eq!(m.act(m.action(cfg.nz_max), 0), cfg.nz_max);
        assert_eq!((m.steps, m.mark_ms()), (1, 500));
        assert_eq!(fix(&mut m, at(10.0, 0.0, 120)), Next::Hold);
        assert_eq!(
            fix(&mut m, at(20.0, 0.0, 540)),
            Next::Decide(Task::Guidance)
        );
        m.act(0.0, 540);
        assert_eq!(m.mark_ms(), 1000);
        // Inside R_tgt at a mark: the hand-over, the step count afresh.
        assert_eq!(
            fix(&mut m, at(2850.0, 0.0, 1000)),
            Next::Decide(Task::Aiming)
        );
        assert_eq!((m.task, m.steps), (Task::Aiming, 0));
        // Failsafes trip at any fix, marks or not: a reported breach, a threat, the area.
        let k = at(2850.0, 0.0, 1100);
        assert!(matches!(
            m.on_fix(&k, &derive(&k, &m.geom), true),
            Next::Failsafe(Outcome::Breach, _)
        ));
        assert!(matches!(
            fix(&mut m, at(0.0, 1000.0, 1100)),
            Next::Failsafe(Outcome::Breach, _)
        ));
        assert!(matches!(
            fix(&mut m, at(0.0, 3100.0, 1100)),
            Next::Failsafe(Outcome::OutOfArea, _)
        ));
        // A training episode (no failsafes, no hand-over): guidance ends at R_tgt, and the
        // step limit truncates.
        let mut e = Mission::new(
            g,
            Rules::episode(&cfg),
            Some(Task::Guidance),
            &at(0.0, 0.0, 0),
        );
        assert_eq!(
            fix(&mut e, at(2850.0, 0.0, 0)),
            Next::Terminal(Outcome::Success)
        );
        e.steps = cfg.max_steps;
        assert_eq!(fix(&mut e, at(0.0, 0.0, 0)), Next::Truncated);
        assert_eq!(
            fix(&mut e, at(0.0, 3100.0, 0)),
            Next::Terminal(Outcome::OutOfArea)
        );
    }

    #[test]
    fn a_declined_pass_goes_round_out_of_r_tgt_and_back_until_the_last() {
        let cfg = PresetConfig::small();
        // Target 3 km north, R_tgt 200 m.
        let g = north_3km(&cfg);
        let at = |n: f64, t: u64| Kinematics {
            n,
            vn: 20.0,
            h: 100.0,
            time_ms: t,
            ..Default::default()
        };
        let margins = NO_MARGINS;
        let mut rules = Rules::flight(&cfg, margins);
        rules.max_passes = 2;
        let mut m = Mission::new(g, rules, None, &at(0.0, 0));
        let fix = |m: &mut Mission, k: Kinematics| m.on_fix(&k, &derive(&k, &m.geom), false);
        assert_eq!(m.passes, 0);
        // Not in aiming: nothing to go round from.
        assert!(!m.go_around());
        assert_eq!(fix(&mut m, at(2850.0, 0)), Next::Decide(Task::Aiming));
        assert_eq!(m.passes, 1);
        m.act(0.5, 0);
        // Pass 1 declined: guidance, its steps afresh, flown wings level whatever it asks.
        assert!(m.go_around());
        assert_eq!((m.task, m.steps), (Task::Guidance, 0));
        assert_eq!(fix(&mut m, at(2900.0, 500)), Next::Decide(Task::Guidance));
        assert_eq!(m.act(1.0, 500), 0.0);
        // Out of R_tgt (200 m beyond the target): guidance's own N_z again ...
        assert_eq!(fix(&mut m, at(3250.0, 1000)), Next::Decide(Task::Guidance));
        assert_eq!(m.act(1.0, 1000), cfg.nz_max);
        // ... and back in: the hand-over to pass 2, the last one.
        assert_eq!(fix(&mut m, at(3100.0, 1500)), Next::Decide(Task::Aiming));
        assert_eq!((m.task, m.passes), (Task::Aiming, 2));
        assert!(!m.go_around());
        assert_eq!(m.task, Task::Aiming);
        // An outbound leg that never leaves R_tgt ends at the step limit.
        let mut rules = Rules::flight(&cfg, margins);
        rules.max_passes = 3;
        let g = m.geom.clone();
        let mut m = Mission::new(g, rules, Some(Task::Aiming), &at(2850.0, 0));
        assert!(m.go_around());
        m.steps = cfg.max_steps;
        assert_eq!(fix(&mut m, at(2900.0, 0)), Next::Truncated);
    }

    #[test]
    fn a_drop_range_is_resolved_against_the_start_height_and_checked() {
        let r = |lo, hi| DropAlt {
            min_m: lo,
            max_m: hi,
        };
        assert_eq!(r(None, None).range(200.0), None);
        assert_eq!(r(Some(80.0), None).range(200.0), Some([80.0, 200.0]));
        assert_eq!(r(Some(250.0), None).range(200.0), Some([250.0, 250.0]));
        assert_eq!(r(None, Some(150.0)).range(200.0), Some([150.0, 150.0]));
        assert_eq!(r(None, Some(300.0)).range(200.0), Some([200.0, 300.0]));
        assert_eq!(r(Some(80.0), Some(90.0)).range(200.0), Some([80.0, 90.0]));
        assert!(r(Some(90.0), Some(80.0)).checked().is_err());
        assert!(r(Some(0.0), None).checked().is_err());
        assert!(r(None, Some(f64::NAN)).checked().is_err());
        assert!(r(Some(80.0), Some(80.0)).checked().is_ok());
    }

    #[test]
    fn aiming_waits_for_the_drop_height_and_the_geometry_is_that_heights() {
        let cfg = PresetConfig::small();
        let fall = payload::still_air_fall(22.0, 200.0, &cfg.payload, 0.0);
        let geom = || {
            let mut g = north_3km(&cfg);
            g.set_fall(&cfg, fall);
            g
        };
        let g = geom();
        let at = |n: f64, h: f64, t: u64| Kinematics {
            n,
            vn: 22.0,
            h,
            time_ms: t,
            ..Default::default()
        };
        let margins = NO_MARGINS;
        let mut rules = Rules::flight(&cfg, margins);
        rules.drop_alt = DropAlt {
            min_m: Some(80.0),
            max_m: Some(80.0),
        };
        let mut m = Mission::new(g, rules, None, &at(0.0, 200.0, 0));
        assert_eq!(m.drop_range, Some([80.0, 80.0]));
        let samples = crate::odds::WindSamples::new();
        // The first fix chooses (the range's one height), and the geometry becomes its fall's.
        assert_eq!(
            m.drop_height(&at(0.0, 200.0, 0), &samples, &cfg, 0.0),
            Some(80.0)
        );
        let low = payload::still_air_fall(22.0, 80.0, &cfg.payload, 0.0);
        assert!(
            (m.geom.fall.range_m - low.range_m).abs() < 0.05,
            "{:?}",
            m.geom.fall
        );
        assert!((m.geom.r_tgt_m - cfg.r_tgt_factor * m.geom.fall.range_m).abs() < 1e-9);
        assert!(m.geom.r_tgt_m < 2.0 * fall.range_m);
        // Not again until 30 s on, and then nothing new.
        assert_eq!(
            m.drop_height(&at(0.0, 150.0, 1000), &samples, &cfg, 0.0),
            None
        );
        assert_eq!(
            m.drop_height(&at(0.0, 100.0, 30_000), &samples, &cfg, 0.0),
            None
        );
        let fix = |m: &mut Mission, k: Kinematics| m.on_fix(&k, &derive(&k, &m.geom), false);
        // Inside R_tgt 20 m above the drop height: guidance flies on, going round (wings level
        // out of R_tgt) ...
        let inside = 3000.0 - 0.5 * m.geom.r_tgt_m;
        assert_eq!(
            fix(&mut m, at(inside, 100.0, 0)),
            Next::Decide(Task::Guidance)
        );
        assert_eq!(m.act(1.0, 0), 0.0);
        assert_eq!(
            fix(&mut m, at(inside, 82.3, 500)),
            Next::Decide(Task::Guidance)
        );
        m.act(1.0, 500);
        let outside = 3000.0 + 1.1 * m.geom.r_tgt_m;
        assert_eq!(
            fix(&mut m, at(outside, 82.3, 1000)),
            Next::Decide(Task::Guidance)
        );
        assert_eq!(m.act(1.0, 1000), cfg.nz_max);
        // ... and back in within the tolerance (2 m + 0.5 %): the hand-over.
        assert!(height_tolerance_m(80.0) > 2.3);
        assert_eq!(
            fix(&mut m, at(inside, 82.3, 1500)),
            Next::Decide(Task::Aiming)
        );
        // No range: no choice, no wait.
        let g = geom();
        let mut m = Mission::new(g, Rules::flight(&cfg, margins), None, &at(0.0, 200.0, 0));
        assert_eq!(m.drop_height(&at(0.0, 200.0, 0), &samples, &cfg, 0.0), None);
        let inside = 3000.0 - 0.5 * m.geom.r_tgt_m;
        assert_eq!(
            fix(&mut m, at(inside, 100.0, 0)),
            Next::Decide(Task::Aiming)
        );
    }

    #[test]
    fn a_compensated_latency_sees_the_state_a_command_acts_from() {
        let cfg = PresetConfig::small();
        let fall = payload::FallSummary {
            range_m: 100.0,
            fall_time_s: 5.0,
        };
        let wind = [1.0, -2.0];
        let g = MissionGeom::new(&cfg, [3000.0, 0.0], vec![], [0.0, 0.0], 3000.0, fall, wind);
        let k = |t| Kinematics {
            n: 10.0,
            vn: 20.0,
            ve: 1.0,
            h: 100.0,
            nz: 0.2,
            time_ms: t,
            ..Default::default()
        };
        let mut rules = Rules::episode(&cfg);
        let mut m = Mission::new(g.clone(), rules.clone(), Some(Task::Aiming), &k(0));
        // No latency: the telemetry itself.
        assert_eq!(m.seen(&k(0)), k(0));
        // 100 ms (5 physics steps) each way: 10 steps ahead, each flying the command sent
        // 200 ms before it; before any, the N_z the telemetry reports.
        rules.link_latency_ms = 100.0;
        m = Mission::new(g.clone(), rules, Some(Task::Aiming), &k(0));
        assert_eq!(m.link_latency_steps(), 5);
        let af = m.rules.airframe;
        let ahead = |nz_at: &dyn Fn(u32) -> f64, t| mdp::propagate(&k(t), wind, nz_at, &af, 10);
        assert_eq!(m.seen(&k(0)), ahead(&|_| 0.2, 0));
        m.act(m.action(0.5), 0);
        m.act(m.action(-0.5), 100);
        let seen = m.seen(&k(200));
        // Steps 0-4 (from 0 ms) fly the command of 0 ms, steps 5-9 the one of 100 ms.
        assert_eq!(seen, ahead(&|j| if j < 5 { 0.5 } else { -0.5 }, 200));
        assert_ne!(seen, ahead(&|_| -0.5, 200));
        assert_eq!(seen.time_ms, 200, "the clock is the telemetry's");
        // 400 ms on, only the newer command is in flight.
        assert_eq!(m.seen(&k(400)), ahead(&|_| -0.5, 400));
    }
}
