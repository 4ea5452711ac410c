//! One flight after the pre-flight: the decision loop (guidance, hand-over, aiming), the
//! lockstep step and mid-period release, the real-time release on the vehicle clock, the
//! release retries, the failsafes, then the wait for the impact report and the report.

use super::*;
use crate::mdp::{MeanWind, WIND_MEAN_TAU_S};

pub(crate) struct Flight<'a> {
    pub(crate) s: Session,
    pub(crate) cfg: &'a FlyConfig,
    pub(crate) lockstep: bool,
    pub(crate) home: Origin,
    pub(crate) geom: MissionGeom,
    pub(crate) track: Vec<TrackPoint>,
    pub(crate) min_edge: f64,
    pub(crate) start_ms: u64,
    pub(crate) last_status: Instant,
    /// (wall, vehicle ms) when commanding started, for the clock rate.
    pub(crate) clock0: Option<(Instant, u64)>,
    /// Set when the shutdown future completed (Ctrl-C): end `aborted`, vehicle to LOITER.
    pub(crate) stop: Arc<AtomicBool>,
    /// The link latency compensated at the newest fix, ms (result.json).
    pub(crate) compensated_ms: f64,
    /// The companion's wind estimate at the newest fix (result.json).
    pub(crate) wind_estimate: Option<crate::wind::WindEstimate>,
    /// The companion's own wind estimator, from the pre-flight on.
    pub(crate) wind_est: crate::wind::WindEstimator,
    /// What `--wind-observe-s` found before the mission.
    pub(crate) wind_observed: Option<crate::wind::WindEstimate>,
    /// The autopilot family flown.
    pub(crate) autopilot: Autopilot,
    /// The turn setpoint form sent.
    pub(crate) form: SetpointForm,
    /// The altitude path setpoints hold, m AMSL (the height at the pre-flight).
    pub(crate) hold_alt_amsl_m: f64,
    /// Fix count when a setpoint was last streamed ([`Flight::keep_setpoint_fresh`]).
    pub(crate) streamed_fix: u64,
    /// The flight's WIND samples (the drop's odds).
    pub(crate) wind_samples: crate::odds::WindSamples,
    /// The drop heights allowed and the one chosen (`--drop-alt-min-m` /
    /// `--drop-alt-max-m`), m above home.
    pub(crate) drop_h_m: Option<f64>,
    pub(crate) drop_range: Option<[f64; 2]>,
    /// The odds of the releases declined (`--min-hit-probability`), one per pass.
    pub(crate) declined_odds: Vec<crate::odds::DropOdds>,
}

/// Release tries before the flight ends `release_failed` (fewer once the release is no
/// longer useful).
pub const RELEASE_TRIES: u8 = 5;

/// A release declined (`--min-hit-probability`).
pub(crate) enum Declined {
    /// A pass is left: the mission goes round.
    GoAround,
    /// The last pass: the flight ends `no_drop`.
    NoDrop,
}

/// What ended the flight before or at the release.
pub(crate) enum End {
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

impl<'a> Flight<'a> {
    /// A flight over `s` from the state the pre-flight left (commanding not started).
    pub(crate) fn new(
        s: Session,
        cfg: &'a FlyConfig,
        lockstep: bool,
        home: Origin,
        geom: MissionGeom,
        stop: Arc<AtomicBool>,
    ) -> Self {
        Self {
            cfg,
            lockstep,
            home,
            geom,
            track: vec![],
            min_edge: f64::INFINITY,
            start_ms: 0,
            last_status: Instant::now(),
            clock0: None,
            stop,
            compensated_ms: 0.0,
            wind_estimate: None,
            wind_est: crate::wind::WindEstimator::new(),
            wind_observed: None,
            autopilot: s.tel.autopilot,
            form: cfg
                .setpoint
                .unwrap_or_else(|| s.tel.autopilot.default_setpoint()),
            hold_alt_amsl_m: s.tel.fix.map_or_else(
                || home.geo.alt_m + s.tel.kinematics().map_or(0.0, |k| k.h),
                |f| f64::from(f.alt_mm) / 1000.0,
            ),
            streamed_fix: 0,
            wind_samples: crate::odds::WindSamples::new(),
            declined_odds: Vec::new(),
            drop_h_m: None,
            drop_range: None,
            s,
        }
    }
}

impl Flight<'_> {
    pub(crate) fn kin(&self) -> Option<Kinematics> {
        self.s.tel.kinematics()
    }

    /// The link latency to compensate at fix `k`, ms of vehicle time (`--link-latency-ms`:
    /// fixed, or measured: wall round trips scaled by the clock rate of a sped-up SITL).
    pub(crate) fn latency_ms(&mut self, k: &Kinematics) -> f64 {
        let rate = if self.lockstep {
            1.0
        } else {
            self.clock_rate(k)
        };
        self.compensated_ms = self.cfg.link_latency.compensate_ms(&self.s.latency, rate);
        self.compensated_ms
    }

    /// Vehicle ms per wall ms, measured since commanding started (1 for a real vehicle,
    /// SIM_SPEEDUP for a sped-up SITL).
    pub(crate) fn clock_rate(&mut self, k: &Kinematics) -> f64 {
        let (w0, t0) = *self.clock0.get_or_insert((Instant::now(), k.time_ms));
        let dw = w0.elapsed().as_secs_f64() * 1000.0;
        let dv = k.time_ms.saturating_sub(t0) as f64;
        if dw > 500.0 && dv > 0.0 {
            (dv / dw).clamp(0.01, 1000.0)
        } else {
            1.0
        }
    }

    pub(crate) fn status(&mut self, task: Task, k: &Kinematics, nz: f64, d_los: f64, edge: f64) {
        if self.cfg.status && self.last_status.elapsed() >= Duration::from_secs(1) {
            self.last_status = Instant::now();
            eprintln!(
                "[{:7.1} s] {:8} d_tgt {:8.0} m  threat edge {:7.0} m  N_z {:+.2}  mode {}",
                k.time_ms.saturating_sub(self.start_ms) as f64 / 1000.0,
                task.name(),
                d_los,
                edge,
                nz,
                self.s.tel.mode_name()
            );
        }
    }

    /// Lockstep: sends `m` (which advances the SITL) and waits for the whole burst of the new
    /// time (GLOBAL_POSITION_INT, ATTITUDE and WIND of it). False if none came in 3 s.
    pub(crate) async fn step(&mut self, m: &MavMessage) -> bool {
        let before = self.s.tel.time_ms().unwrap_or(0);
        self.s.send(m).await;
        let deadline = Instant::now() + Duration::from_secs(3);
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return false;
            }
            self.s.next(left).await;
            if self.s.tel.burst_complete(Some(before)) {
                return true;
            }
        }
    }

    /// Waits in real time for the next fix; handles link loss. Err = give up.
    /// `mark_ms`: the next decision mark; fixes queued before it are read in order up to the
    /// first one at or after it, so the decision falls on that fix.
    pub(crate) async fn next_fix(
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

    pub(crate) async fn set_mode(&mut self, m: u32) -> bool {
        matches!(
            self.s
                .command(
                    MavCmd::MAV_CMD_DO_SET_MODE,
                    self.autopilot.set_mode_params(m)
                )
                .await,
            Ok(MavResult::MAV_RESULT_ACCEPTED)
        )
    }

    /// The turn setpoint for `nz` from state `k` in the flight's form.
    pub(crate) fn setpoint_for(&self, k: &Kinematics, nz: f64) -> MavMessage {
        match self.form {
            SetpointForm::Path => path_setpoint(
                self.s.target,
                &self.home,
                k,
                self.hold_alt_amsl_m,
                nz,
                k.time_ms as u32,
            ),
            f => setpoint(self.s.target, f, nz, k.groundspeed(), k.time_ms as u32),
        }
    }

    /// Switches to the commanding mode. PX4 enters OFFBOARD only with a setpoint stream
    /// running: wings-level setpoints go first, each 100 ms for 1 s of wall time in real time;
    /// a lockstep vehicle gets one (MAV_CMD_USER_2 k = 0 first: it acts without advancing).
    pub(crate) async fn enter_commanding(&mut self) -> bool {
        if self.autopilot.streams_setpoints() {
            if self.lockstep {
                let _ = self
                    .s
                    .command(cmd_id(MAV_CMD_USER_2), [0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0])
                    .await;
                if let Some(k) = self.kin() {
                    // It answers with a burst of the same time (its wind message ends it).
                    let sp = self.setpoint_for(&k, 0.0);
                    self.s.send(&sp).await;
                    let wind = self.autopilot.wind_message_id();
                    self.s
                        .wait_for(Duration::from_secs(3), |m| {
                            mavlink::Message::message_id(m) == wind
                        })
                        .await;
                }
            } else {
                let until = Instant::now() + Duration::from_secs(1);
                while Instant::now() < until {
                    if let Some(k) = self.kin() {
                        let sp = self.setpoint_for(&k, 0.0);
                        self.s.send(&sp).await;
                    }
                    let next = Instant::now() + Duration::from_millis(100);
                    while Instant::now() < next {
                        self.s
                            .next(next.saturating_duration_since(Instant::now()))
                            .await;
                    }
                }
            }
        }
        self.set_mode(self.autopilot.commanding_mode()).await
    }

    /// An autopilot that needs a setpoint stream (PX4) gets a wings-level one from the newest
    /// fix, once per fix (real time only: a lockstep vehicle's setpoints are its steps).
    pub(crate) async fn keep_setpoint_fresh(&mut self) {
        if !self.autopilot.streams_setpoints() || self.lockstep {
            return;
        }
        if self.s.tel.fixes == self.streamed_fix {
            return;
        }
        self.streamed_fix = self.s.tel.fixes;
        if let Some(k) = self.kin() {
            let sp = self.setpoint_for(&k, 0.0);
            self.s.send(&sp).await;
        }
    }

    /// Sends the release and retries while it is still useful (`m` says a release from the
    /// newest fix would still land within R_fine; a lockstep vehicle does not move meanwhile),
    /// at most [`RELEASE_TRIES`] times. Released once the vehicle ACCEPTED it (in the newest
    /// state, else `k`), ReleaseFailed with the last answer otherwise; `predicted_err` is the
    /// prediction at the release instant.
    pub(crate) async fn release(&mut self, m: &Mission, k: Kinematics, predicted_err: f64) -> End {
        let (cmd, p) = self.release_command();
        // A lockstep vehicle is frozen meanwhile. A real one acks within a radio round trip:
        // wait that (twice the link latency compensated) and 250 ms of vehicle time more (a
        // sped-up SITL answers on loopback at once), so the tries fit in the time the release
        // stays useful and a slow radio's ack is not taken for a lost command (a retry would
        // record the release state a retry late).
        let wait = match self.kin() {
            Some(k) if !self.lockstep => {
                let rate = self.clock_rate(&k);
                let round_trip_s = 2.0 * self.compensated_ms / 1000.0;
                Duration::from_secs_f64(((0.25 + round_trip_s) / rate).max(0.02))
            }
            _ => Duration::from_secs(1),
        };
        let mut last = None;
        for attempt in 0..RELEASE_TRIES {
            last = self.s.command_once(cmd, p, attempt, wait).await;
            // PX4's payload deliverer answers IN_PROGRESS as it opens the gripper, ACCEPTED
            // once its PD_GRIPPER_TO has passed: the payload left at the first.
            if matches!(
                last,
                Some(MavResult::MAV_RESULT_ACCEPTED | MavResult::MAV_RESULT_IN_PROGRESS)
            ) {
                return End::Released {
                    k: self.kin().unwrap_or(k),
                    predicted_err,
                };
            }
            eprintln!(
                "warning: release command (try {}) answered {}",
                attempt + 1,
                last.map_or("nothing".to_string(), |r| format!("{r:?}"))
            );
            if !self.kin().is_some_and(|k| m.release_useful(&k)) {
                break;
            }
        }
        End::ReleaseFailed {
            predicted_err,
            why: last.map_or("no answer".to_string(), |r| format!("{r:?}")),
        }
    }

    /// The drop height `h_m` above home commanded (ArduPlane: MAV_CMD_GUIDED_CHANGE_ALTITUDE
    /// as COMMAND_INT; PX4: the path setpoints' altitude from now on); false when the vehicle
    /// refused it or never answered (the mission then drops from where it is).
    pub(crate) async fn command_height(&mut self, h_m: f64, k: &Kinematics) -> bool {
        let from = k.h;
        if self.autopilot == crate::autopilot::Autopilot::Px4 {
            self.hold_alt_amsl_m = self.home.geo.alt_m + h_m;
            eprintln!("drop height: {h_m:.0} m (from {from:.0} m; the path setpoints' altitude)");
            return true;
        }
        let msg = crate::mission::change_altitude(self.s.target, h_m);
        match self.s.command_int(&msg).await {
            Ok(MavResult::MAV_RESULT_ACCEPTED) => {
                eprintln!("drop height: {h_m:.0} m (from {from:.0} m; GUIDED_CHANGE_ALTITUDE)");
                true
            }
            Ok(r) => {
                eprintln!(
                    "warning: GUIDED_CHANGE_ALTITUDE to {h_m:.0} m refused ({r:?}): dropping from \
                     {from:.0} m"
                );
                false
            }
            Err(e) => {
                eprintln!(
                    "warning: GUIDED_CHANGE_ALTITUDE to {h_m:.0} m: {e}: dropping from {from:.0} m"
                );
                false
            }
        }
    }

    /// The odds of a release from state `k` under geometry `g` (the flight's WIND, the
    /// preset's payload falling to home's ground).
    fn odds_of(&self, k: &Kinematics, g: &crate::mdp::MissionGeom) -> crate::odds::DropOdds {
        crate::odds::of_release(
            &self.wind_samples,
            k,
            g,
            &self.cfg.preset.payload,
            self.home.geo.alt_m,
        )
    }

    /// `--min-hit-probability`: whether the release planned `substeps` physics steps after
    /// the decision state `k` is declined (its odds then kept for result.json), and if so,
    /// whether the mission goes round for another pass (`--max-passes`) or ends `no_drop`.
    pub(crate) fn declines(
        &mut self,
        k: &Kinematics,
        m: &mut Mission,
        substeps: u32,
    ) -> Option<Declined> {
        let min = self.cfg.min_hit_probability;
        if min <= 0.0 {
            return None;
        }
        let odds = self.odds_of(&m.release_state(k, substeps), &m.geom);
        if odds.p_hit >= min {
            return None;
        }
        self.declined_odds.push(odds);
        let pass = m.passes;
        let around = m.go_around();
        eprintln!(
            "pass {pass} of {}: predicted P(hit) {:.2} < --min-hit-probability {min} (CEP50 \
             {:.1} m, gust {:.1} m/s): {}",
            m.rules.max_passes,
            odds.p_hit,
            odds.cep50_m,
            odds.gust_std_m_s,
            if around {
                "no drop, going round"
            } else {
                "the payload is kept"
            }
        );
        Some(if around {
            Declined::GoAround
        } else {
            Declined::NoDrop
        })
    }

    pub(crate) fn release_command(&self) -> (MavCmd, [f32; 7]) {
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

    /// Guidance then aiming until release or failure: the [`Mission`] machine decides at
    /// every fix; this loop does the I/O (telemetry in, setpoints, steps and the release out)
    /// and keeps the clocks.
    pub(crate) async fn run(
        &mut self,
        guidance: &mut dyn TaskPolicy,
        aiming: &mut dyn TaskPolicy,
    ) -> End {
        let Some(k0) = self.kin() else {
            return End::Failed(ResultOutcome::Aborted);
        };
        self.start_ms = k0.time_ms;
        self.clock0 = Some((Instant::now(), k0.time_ms));
        let failsafes = Failsafes {
            threat_margin_m: self.cfg.threat_margin_m,
            area_margin_m: self.cfg.area_margin_m,
        };
        let mut rules = Rules::flight(&self.cfg.preset, failsafes);
        rules.release_lead_ms = self.cfg.release_lead_ms as f64;
        rules.link_latency_ms = self.latency_ms(&k0);
        rules.max_passes = self.cfg.max_passes.max(1);
        rules.drop_alt = self.cfg.drop_alt;
        let mut m = Mission::new(self.geom.clone(), rules, None, &k0);
        self.drop_range = m.drop_range;
        // Pre-flight already warned of a real-time vehicle that does not answer.
        let mut warned = !self.lockstep && self.s.latency.unanswered();
        let mut lost: Option<Instant> = None;
        // The mean wind from the flight's start (`--impact-model live-mean`).
        let mut wind_mean = MeanWind::new(WIND_MEAN_TAU_S);
        // The companion's own estimate (`--impact-model estimated`).
        let mut wind_est = std::mem::take(&mut self.wind_est);
        loop {
            if self.stop.load(Ordering::SeqCst) {
                eprintln!("interrupted: flight aborted");
                return End::Failed(ResultOutcome::Aborted);
            }
            let Some(k) = self.kin() else {
                return End::Failed(ResultOutcome::Aborted);
            };
            if let Some(t) = self.s.tel.wind_time_ms {
                wind_mean.update(self.s.tel.wind_ne, t);
                self.wind_samples.push(t, self.s.tel.wind_ne);
            }
            m.rules.link_latency_ms = self.latency_ms(&k);
            if !warned && self.cfg.link_latency.measures() && self.s.latency.unanswered() {
                warned = true;
                eprintln!("{}", crate::latency::UNANSWERED_WARNING);
            }
            let tel = &self.s.tel;
            wind_est.update(
                k.time_ms,
                [k.vn, k.ve],
                tel.yaw,
                tel.airspeed,
                tel.wind_time_ms.map(|_| tel.wind_ne),
            );
            self.wind_estimate = wind_est.estimate();
            if let Some(wind) =
                self.cfg
                    .impact_model
                    .follow_wind(self.s.tel.wind_ne, &wind_mean, &wind_est)
            {
                m.geom
                    .follow(&k, wind, &self.cfg.preset, self.home.geo.alt_m);
                self.geom.wind_ne = m.geom.wind_ne;
                self.geom.fall = m.geom.fall;
            }
            let ground = self.home.geo.alt_m;
            if let Some(h) = m.drop_height(&k, &self.wind_samples, &self.cfg.preset, ground) {
                if !self.command_height(h, &k).await {
                    let air = (k.vn - m.geom.wind_ne[0]).hypot(k.ve - m.geom.wind_ne[1]);
                    m.hold_height(k.h, air, &self.cfg.preset, ground);
                }
                self.geom.fall = m.geom.fall;
                self.geom.r_tgt_m = m.geom.r_tgt_m;
                self.geom.e_max_m = m.geom.e_max_m;
                self.drop_h_m = m.drop_h_m;
            }
            self.track.push(TrackPoint {
                n: k.n,
                e: k.e,
                aiming: m.task == Task::Aiming,
            });
            // Over a latent link (--link-latency-ms) the decisions are of the state the next
            // command acts from; the track stays what the telemetry said.
            let seen = m.seen(&k);
            let d = derive(&seen, &m.geom);
            let edge = if seen == k {
                d.min_edge
            } else {
                derive(&k, &m.geom).min_edge
            };
            self.min_edge = self.min_edge.min(edge);
            let k = seen;
            let decide = match m.on_fix(&k, &d, self.s.tel.breach) {
                Next::Hold => false,
                Next::Decide(task) => {
                    let out = if task == Task::Guidance {
                        guidance.command(&k, &m.geom, &d)
                    } else {
                        aiming.command(&k, &m.geom, &d)
                    };
                    if out.replaced {
                        eprintln!("warning: policy output non-finite or out of range: wings level");
                    }
                    m.act(m.action(out.nz), k.time_ms);
                    true
                }
                Next::Terminal(o) => return End::Failed(o),
                Next::Truncated => return End::Failed(ResultOutcome::Timeout),
                Next::Failsafe(o, why) => {
                    eprintln!("abort: {why}");
                    return End::Failed(o);
                }
            };
            self.status(m.task, &k, m.nz, d.d_los, d.min_edge);
            let sp = self.setpoint_for(&k, m.nz);
            if self.cfg.link_latency.measures() && (self.lockstep || decide) && lost.is_none() {
                // One round trip per decision (in lockstep, per step: the env's cadence).
                self.s.timesync().await;
            }
            if self.lockstep {
                // One decision period per step; a release inside it advances only to its substep.
                let plan = m.plan(&k);
                let release = if let StepPlan::Release { substeps: j, .. } = plan {
                    match self.declines(&k, &mut m, j) {
                        Some(Declined::NoDrop) => return End::Failed(ResultOutcome::NoDrop),
                        Some(Declined::GoAround) => None,
                        None => Some(j),
                    }
                } else {
                    None
                };
                if let Some(j) = release {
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
                    let StepPlan::Release { predicted_err, .. } = plan else {
                        unreachable!("a release is planned");
                    };
                    return self.release(&m, k, predicted_err).await;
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
                // PX4 streams the setpoint at every fix (its path point moves with the
                // vehicle; OFFBOARD fails safe without a stream); ArduPlane gets one per
                // decision.
                if (decide || self.autopilot.streams_setpoints()) && lost.is_none() {
                    self.s.send(&sp).await;
                }
                // Aiming: follow the predicted error until the next fix (~100 ms) at the physics
                // rate, and time the release on the vehicle clock (wall = vehicle / rate).
                let mut ahead = m.release_ahead(&k, 10);
                if let Some((vehicle_ms, _)) = ahead {
                    let steps = (vehicle_ms / f64::from(timing::PHYSICS_DT_MS)).round() as u32;
                    match self.declines(&k, &mut m, steps) {
                        Some(Declined::NoDrop) => return End::Failed(ResultOutcome::NoDrop),
                        Some(Declined::GoAround) => ahead = None,
                        None => {}
                    }
                }
                if let Some((vehicle_ms, err)) = ahead {
                    let rate = self.clock_rate(&k);
                    if vehicle_ms > 0.0 {
                        tokio::time::sleep(Duration::from_secs_f64(vehicle_ms / 1000.0 / rate))
                            .await;
                    }
                    return self.release(&m, k, err).await;
                }
                if let Err(o) = self.next_fix(&mut lost, m.mark_ms()).await {
                    return End::Failed(o);
                }
            }
        }
    }
}

pub(crate) async fn finish(
    mut f: Flight<'_>,
    guidance: &mut dyn TaskPolicy,
    aiming: &mut dyn TaskPolicy,
) -> Result<FlightReport, FlyError> {
    let end = f.run(guidance, aiming).await;
    // Vehicle ms per companion ms, for the latency samples (wall round trips in real time).
    let latency_rate = match f.kin() {
        Some(k) if !f.lockstep => f.clock_rate(&k),
        _ => 1.0,
    };
    let cfg = f.cfg;
    let mut release = None;
    let mut release_ne = None;
    let mut payload_path = Vec::new();
    let mut predicted = None;
    let mut release_odds = None;
    let outcome;
    let mut end_ms = f.kin().map(|k| k.time_ms).unwrap_or(f.start_ms);
    match end {
        End::Released { k, predicted_err } => {
            predicted = Some(predicted_err);
            // The odds reported: of the release state the telemetry showed at the ACK.
            let odds = f.odds_of(&k, &f.geom);
            if cfg.status {
                eprintln!(
                    "released: P(hit) {:.2}, predicted CEP50 {:.1} m, R95 {:.1} m (gust {:.1} m/s, {:.0} s)",
                    odds.p_hit, odds.cep50_m, odds.r95_m, odds.gust_std_m_s, odds.gust_tau_s
                );
            }
            release_odds = Some(odds);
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
                n_m: k.n,
                e_m: k.e,
                vn_m_s: k.vn,
                ve_m_s: k.ve,
                vd_m_s: f.s.tel.fix.map_or(0.0, |x| f64::from(x.vz) / 100.0),
                nz: k.nz,
                wind_n_m_s: f.s.tel.wind_ne[0] + 0.0, // -0 (calm) as 0
                wind_e_m_s: f.s.tel.wind_ne[1] + 0.0,
                predicted: Some(odds.into()),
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
                // Keep the vehicle's last setpoint fresh while the payload falls (GUID_TIMEOUT;
                // PX4: the stream, every fix).
                if !f.lockstep && f.s.tel.guided() {
                    if f.autopilot.streams_setpoints() {
                        f.keep_setpoint_fresh().await;
                    } else if wall.elapsed().as_millis() % 1000 < 200 {
                        let sp = setpoint(f.s.target, f.form, 0.0, 20.0, now as u32);
                        f.s.send(&sp).await;
                    }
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
            f.autopilot.loiter_mode()
        } else {
            f.autopilot.rtl_mode()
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
    let mut passes: Vec<_> = (f.declined_odds.iter().enumerate())
        .map(|(i, o)| crate::output::PassOut::new(i as u32 + 1, false, o))
        .collect();
    if let Some(o) = &release_odds {
        passes.push(crate::output::PassOut::new(
            passes.len() as u32 + 1,
            true,
            o,
        ));
    }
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
        impact_model: cfg.impact_model,
        link_latency_ms: crate::latency::LatencyReport::of(
            cfg.link_latency,
            &f.s.latency,
            f.compensated_ms,
            latency_rate,
        ),
        release_lead_ms: cfg.release_lead_ms,
        wind_estimate: f.wind_estimate.map(Into::into),
        release_odds: release_odds.or(f.declined_odds.last().copied()),
        passes,
        drop_height: f.drop_range.map(|r| crate::output::DropHeightOut {
            min_m: r[0],
            max_m: r[1],
            chosen_m: f.drop_h_m,
        }),
    };
    Ok(FlightReport {
        result,
        track: std::mem::take(&mut f.track),
        geom: Some(f.geom.clone()),
        release_ne,
        payload_path,
        impact_ne,
        setpoints_sent: f.s.sent_setpoints,
        wind_observed: f.wind_observed,
    })
}
