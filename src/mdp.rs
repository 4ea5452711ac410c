//! The MDP of paper 2.1 over telemetry-derived state: observations (Eq. 10-11), their fixed
//! normalisation, rewards (Eq. 13, 18-28, docs/design.md's deviations) and terminations (Eq. 3, 6).
//!
//! One implementation for the companion (`fly`), the offline environment and the link
//! environment: everything here is a pure function of a [`Kinematics`] (what telemetry says
//! the vehicle is doing) and a [`MissionGeom`] (what the mission and fence downloads said),
//! never of simulator internals.

use serde::{Deserialize, Serialize};
use skydrop_sitl::dynamics::{AircraftState, Airframe, Integrator};
use skydrop_sitl::geo::wrap_pi;
use skydrop_sitl::payload::{predict_impact, FallSummary};
use skydrop_sitl::preset::{Preset, PresetConfig};
use skydrop_sitl::sensor::{self, SectorReading, Threat};
use std::f64::consts::PI;

/// Which task a policy flies.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Hash)]
#[serde(rename_all = "lowercase")]
pub enum Task {
    /// Long-distance guidance past the threats into R_tgt.
    Guidance,
    /// Near-end aiming and release.
    Aiming,
}

impl Task {
    /// Lower-case name.
    pub fn name(self) -> &'static str {
        match self {
            Task::Guidance => "guidance",
            Task::Aiming => "aiming",
        }
    }
}

/// The observation layouts a model card may name.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum ObsSpec {
    /// Guidance, Eq. 10 (11 values).
    #[serde(rename = "eq10")]
    Eq10,
    /// Guidance, Eq. 10 plus each reported threat's angular half-width seen from the
    /// aircraft, `asin(R / d_centre)` (pi/2 inside, 0 for an empty sector): 14 values.
    /// Eq. 10's edge distance and centre bearing alone do not say how wide a threat is.
    #[serde(rename = "eq10+width")]
    Eq10Width,
    /// Aiming, Eq. 11 (7 values).
    #[serde(rename = "eq11")]
    Eq11,
    /// Aiming, Eq. 11 plus the predicted impact error's along/cross-track parts (9 values).
    #[serde(rename = "eq11+impact")]
    Eq11Impact,
    /// Aiming, `eq11+impact` plus the same two parts at the precision scale,
    /// `tanh(part / R_fine)` (11 values): a metre is 0.1 there, where the linear parts
    /// (scale e_max) make it 0.002, too fine a step for a network to aim by.
    #[serde(rename = "eq11+impact+fine")]
    Eq11ImpactFine,
}

impl ObsSpec {
    /// Number of values.
    pub fn dim(self) -> usize {
        match self {
            ObsSpec::Eq10 => 11,
            ObsSpec::Eq10Width => 14,
            ObsSpec::Eq11 => 7,
            ObsSpec::Eq11Impact => 9,
            ObsSpec::Eq11ImpactFine => 11,
        }
    }
    /// The spec's name as written in model cards.
    pub fn name(self) -> &'static str {
        match self {
            ObsSpec::Eq10 => "eq10",
            ObsSpec::Eq10Width => "eq10+width",
            ObsSpec::Eq11 => "eq11",
            ObsSpec::Eq11Impact => "eq11+impact",
            ObsSpec::Eq11ImpactFine => "eq11+impact+fine",
        }
    }
    /// The task the spec belongs to.
    pub fn task(self) -> Task {
        match self {
            ObsSpec::Eq10 | ObsSpec::Eq10Width => Task::Guidance,
            ObsSpec::Eq11 | ObsSpec::Eq11Impact | ObsSpec::Eq11ImpactFine => Task::Aiming,
        }
    }
    /// Value names in order.
    pub fn names(self) -> Vec<&'static str> {
        match self {
            ObsSpec::Eq10 => vec![
                "v",
                "h",
                "n_z",
                "d_los",
                "phi_los",
                "d_front",
                "phi_front",
                "d_left",
                "phi_left",
                "d_right",
                "phi_right",
            ],
            ObsSpec::Eq10Width => {
                let mut n = ObsSpec::Eq10.names();
                n.extend(["w_front", "w_left", "w_right"]);
                n
            }
            ObsSpec::Eq11 => vec![
                "v",
                "h",
                "n_z",
                "d_los",
                "phi_los",
                "theta_los",
                "a_payload",
            ],
            ObsSpec::Eq11Impact => vec![
                "v",
                "h",
                "n_z",
                "d_los",
                "phi_los",
                "theta_los",
                "a_payload",
                "impact_along",
                "impact_cross",
            ],
            ObsSpec::Eq11ImpactFine => {
                let mut n = ObsSpec::Eq11Impact.names();
                n.extend(["impact_along_fine", "impact_cross_fine"]);
                n
            }
        }
    }
    /// The fixed scales (value / scale is about in [-1, 1]) for `preset`.
    pub fn scales(self, preset: &PresetConfig) -> Vec<f64> {
        let v = preset.airspeed_m_s[1];
        let h = preset.alt_m[1];
        let nz = preset.nz_max;
        let a = a_payload_scale(preset.preset);
        let e = preset.e_max_factor * a;
        match self {
            ObsSpec::Eq10 => {
                let ds = preset.d_sensor_m;
                vec![
                    v,
                    h,
                    nz,
                    preset.start_dist_m[1],
                    PI,
                    ds,
                    PI / 2.0,
                    ds,
                    PI / 2.0,
                    ds,
                    PI / 2.0,
                ]
            }
            ObsSpec::Eq10Width => {
                let mut s = ObsSpec::Eq10.scales(preset);
                s.extend([PI / 2.0; 3]);
                s
            }
            ObsSpec::Eq11 => vec![v, h, nz, e, PI, PI / 2.0, a],
            ObsSpec::Eq11Impact => vec![v, h, nz, e, PI, PI / 2.0, a, e, e],
            ObsSpec::Eq11ImpactFine => {
                let mut s = ObsSpec::Eq11Impact.scales(preset);
                s.extend([preset.r_fine_m; 2]);
                s
            }
        }
    }
}

/// Scale of a_payload in observations: the preset's largest a_payload, rounded (docs/design.md's
/// table: about 1.4 km for `paper`, 171 m for `small`). Fixed numbers, so cards stay valid.
pub fn a_payload_scale(p: Preset) -> f64 {
    match p {
        Preset::Paper => 1400.0,
        Preset::Small => 175.0,
    }
}

/// What telemetry says the vehicle is doing, in local NED around home.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Kinematics {
    /// Metres north of home.
    pub n: f64,
    /// Metres east of home.
    pub e: f64,
    /// Ground velocity north, m/s.
    pub vn: f64,
    /// Ground velocity east, m/s.
    pub ve: f64,
    /// Height above home, m (relative_alt).
    pub h: f64,
    /// Achieved load factor, tan(roll).
    pub nz: f64,
    /// Vehicle clock, ms (time_boot_ms).
    pub time_ms: u64,
}

impl Kinematics {
    /// What the vehicle in state `s` in the wind `wind_ne` reports at `time_ms`.
    pub fn of_state(s: &AircraftState, wind_ne: [f64; 2], time_ms: u64) -> Self {
        let v = s.ground_velocity(wind_ne);
        Kinematics {
            n: s.n,
            e: s.e,
            vn: v[0],
            ve: v[1],
            h: s.h,
            nz: s.nz,
            time_ms,
        }
    }

    /// The aircraft state these kinematics describe in the wind `wind_ne` (heading and air
    /// speed from the air velocity, ground velocity - wind).
    pub fn air_state(&self, wind_ne: [f64; 2]) -> AircraftState {
        let air = [self.vn - wind_ne[0], self.ve - wind_ne[1]];
        AircraftState {
            n: self.n,
            e: self.e,
            h: self.h,
            psi: air[1].atan2(air[0]),
            nz: self.nz,
            airspeed: air[0].hypot(air[1]),
        }
    }

    /// Groundspeed v, m/s.
    pub fn groundspeed(&self) -> f64 {
        self.vn.hypot(self.ve)
    }
    /// Course over ground, rad.
    pub fn course(&self) -> f64 {
        self.ve.atan2(self.vn)
    }
}

/// The mission as downloaded from the vehicle plus the preset's numbers.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MissionGeom {
    /// Drop target (N, E), m.
    pub target: [f64; 2],
    /// Threats from the fence.
    pub threats: Vec<Threat>,
    /// Centre of the mission area (N, E).
    pub area_centre: [f64; 2],
    /// Half side of the mission area, m.
    pub area_half_m: f64,
    /// Still-air fall of this episode's airspeed and height (cached).
    pub fall: FallSummary,
    /// R_tgt, m.
    pub r_tgt_m: f64,
    /// e_max, m.
    pub e_max_m: f64,
    /// R_fine, m.
    pub r_fine_m: f64,
    /// d_sensor, m.
    pub d_sensor_m: f64,
    /// Mean wind estimate (N, E), m/s.
    pub wind_ne: [f64; 2],
    /// Initial d_los of the guidance episode (d_max of Phi_d).
    pub d_los0_m: f64,
    /// The falls [`MissionGeom::follow`] integrated, on its grid of air speeds and heights.
    #[serde(skip)]
    pub fall_grid: FallGrid,
    /// The drop height chosen (m above home, [`crate::mission::Mission::drop_height`]):
    /// while the vehicle climbs or sinks to it, [`MissionGeom::follow`] predicts the fall from
    /// there, not from the height it passes through.
    #[serde(default)]
    pub drop_h_m: Option<f64>,
}

/// Still-air falls integrated at the nodes of a grid, every [`FALL_GRID_AIR_M_S`] of air
/// speed and [`FALL_GRID_HEIGHT_M`] of height, and the fall between them interpolated
/// bilinearly ([`MissionGeom::follow`]). A gust swings the air speed by about its std on
/// every fix, and integrating the fall on every fix made 200 paper missions in a 2 m/s gust
/// take 24.8 s with `live-mean` against 2.0 s cached; from the grid they take 2.5 s. The
/// interpolation errs by under 1 cm in range and 0.1 ms in time over both presets' air
/// speeds (with 6 m/s of gust either side) and heights (the tests). Not part of the
/// geometry's value: it compares equal and is not serialised.
#[derive(Debug, Clone, Default)]
pub struct FallGrid {
    nodes: Vec<([i64; 2], FallSummary)>,
}

impl PartialEq for FallGrid {
    fn eq(&self, _: &Self) -> bool {
        true
    }
}

/// The air-speed step of [`FallGrid`], m/s.
pub const FALL_GRID_AIR_M_S: f64 = 1.0;
/// The height step of [`FallGrid`], m.
pub const FALL_GRID_HEIGHT_M: f64 = 2.0;
/// [`FallGrid`] forgets its nodes when it holds more than this many (a long climb).
const FALL_GRID_MAX_NODES: usize = 512;

impl FallGrid {
    /// The still-air fall at air speed `air` (m/s) and height `h` (m), both finite and
    /// non-negative: the bilinear interpolation of the four nodes around it.
    pub fn fall(
        &mut self,
        air: f64,
        h: f64,
        preset: &PresetConfig,
        home_alt_amsl_m: f64,
    ) -> FallSummary {
        let (x, y) = (air / FALL_GRID_AIR_M_S, h / FALL_GRID_HEIGHT_M);
        let (i, j) = (x.floor(), y.floor());
        let (fx, fy) = (x - i, y - j);
        let (i, j) = (i as i64, j as i64);
        let mut node = |di: i64, dj: i64| self.node([i + di, j + dj], preset, home_alt_amsl_m);
        let (f00, f10, f01, f11) = (node(0, 0), node(1, 0), node(0, 1), node(1, 1));
        let lerp2 = |a: f64, b: f64, c: f64, d: f64| {
            (a * (1.0 - fx) + b * fx) * (1.0 - fy) + (c * (1.0 - fx) + d * fx) * fy
        };
        FallSummary {
            range_m: lerp2(f00.range_m, f10.range_m, f01.range_m, f11.range_m),
            fall_time_s: lerp2(
                f00.fall_time_s,
                f10.fall_time_s,
                f01.fall_time_s,
                f11.fall_time_s,
            ),
        }
    }

    fn node(&mut self, at: [i64; 2], preset: &PresetConfig, home_alt_amsl_m: f64) -> FallSummary {
        if let Some((_, f)) = self.nodes.iter().find(|(k, _)| *k == at) {
            return *f;
        }
        if self.nodes.len() >= FALL_GRID_MAX_NODES {
            self.nodes.clear();
        }
        let f = skydrop_sitl::payload::still_air_fall(
            at[0] as f64 * FALL_GRID_AIR_M_S,
            at[1] as f64 * FALL_GRID_HEIGHT_M,
            &preset.payload,
            home_alt_amsl_m,
        );
        self.nodes.push((at, f));
        f
    }
}

/// The time constant of the mean-wind filter (`--impact-model live-mean`), s: long against
/// a gust's correlation time (SIM_GUST_TAU, 5 s by default), so that once settled the
/// filter's error from a 2 m/s gust is about 2 x sqrt(5 / 605) = 0.18 m/s per axis (0.55 m/s
/// at 60 s, which over a 36 s fall is as much miss as the gust it filters out), and about a
/// paper mission long.
pub const WIND_MEAN_TAU_S: f64 = 600.0;

/// The mean wind a companion can know: the reported WIND through a first-order low-pass
/// filter with time constant `tau_s`, in vehicle time. The first sample is the mean; a sample
/// not newer than the last one, or not finite, is ignored.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MeanWind {
    /// Time constant, s.
    pub tau_s: f64,
    mean: Option<[f64; 2]>,
    last_ms: u64,
}

impl MeanWind {
    /// An empty filter.
    pub fn new(tau_s: f64) -> Self {
        Self {
            tau_s,
            mean: None,
            last_ms: 0,
        }
    }

    /// Folds in the WIND `wind_ne` reported at `time_ms`; returns the mean.
    pub fn update(&mut self, wind_ne: [f64; 2], time_ms: u64) -> Option<[f64; 2]> {
        if !(wind_ne[0].is_finite() && wind_ne[1].is_finite()) {
            return self.mean;
        }
        match self.mean {
            None => {
                self.mean = Some(wind_ne);
                self.last_ms = time_ms;
            }
            Some(m) if time_ms > self.last_ms => {
                let dt = (time_ms - self.last_ms) as f64 / 1000.0;
                let a = if self.tau_s > 0.0 {
                    1.0 - (-dt / self.tau_s).exp()
                } else {
                    1.0
                };
                self.mean = Some([
                    m[0] + a * (wind_ne[0] - m[0]),
                    m[1] + a * (wind_ne[1] - m[1]),
                ]);
                self.last_ms = time_ms;
            }
            Some(_) => {}
        }
        self.mean
    }

    /// The mean so far (None before the first sample).
    pub fn mean(&self) -> Option<[f64; 2]> {
        self.mean
    }
}

impl MissionGeom {
    /// Builds the geometry from the pieces the companion knows.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        cfg: &PresetConfig,
        target: [f64; 2],
        threats: Vec<Threat>,
        start: [f64; 2],
        area_half_m: f64,
        fall: FallSummary,
        wind_ne: [f64; 2],
    ) -> Self {
        Self {
            target,
            threats,
            area_centre: [(start[0] + target[0]) / 2.0, (start[1] + target[1]) / 2.0],
            area_half_m,
            fall,
            r_tgt_m: cfg.r_tgt_factor * fall.range_m,
            e_max_m: cfg.e_max_factor * fall.range_m,
            r_fine_m: cfg.r_fine_m,
            d_sensor_m: cfg.d_sensor_m,
            wind_ne,
            d_los0_m: (target[0] - start[0]).hypot(target[1] - start[1]),
            fall_grid: FallGrid::default(),
            drop_h_m: None,
        }
    }
    /// From a SITL scenario (offline env, tests): the same numbers a download would give.
    pub fn from_scenario(cfg: &PresetConfig, s: &skydrop_sitl::scenario::Scenario) -> Self {
        let mut g = Self::new(
            cfg,
            s.target,
            s.threats.clone(),
            [s.start.n, s.start.e],
            s.area_half_m,
            s.fall,
            s.wind_ne_m_s,
        );
        g.area_centre = s.area_centre;
        g
    }

    /// `fly --impact-model live`: the episode constants follow the vehicle at fix `k`: the
    /// wind becomes `wind_ne` (the newest WIND) and the still-air fall is recomputed for the
    /// air speed |v - wind| and the height now (an autopilot's VFR_HUD airspeed may read
    /// below the true airspeed, its early wind estimate be off, its height and speed vary).
    /// For a light-drag
    /// payload the predicted impact then stays near release + v t_fall whatever the wind
    /// estimate's error, where a cached fall adds (its airspeed's error) x t_fall. The fall
    /// comes from [`FallGrid`]: integrated at grid nodes, interpolated between them.
    pub fn follow(
        &mut self,
        k: &Kinematics,
        wind_ne: [f64; 2],
        preset: &PresetConfig,
        home_alt_amsl_m: f64,
    ) {
        let air = (k.vn - wind_ne[0]).hypot(k.ve - wind_ne[1]);
        if !(air.is_finite() && k.h.is_finite() && k.h > 0.0) {
            return;
        }
        self.wind_ne = wind_ne;
        let h = match self.drop_h_m {
            Some(d) if (k.h - d).abs() > crate::mission::height_tolerance_m(d) => d,
            _ => k.h,
        };
        self.fall = self.fall_grid.fall(air, h, preset, home_alt_amsl_m);
    }

    /// The fall of another drop height (or air speed): R_tgt and e_max follow its throw, as
    /// a scenario drawn at that height would have them.
    pub fn set_fall(&mut self, cfg: &PresetConfig, fall: FallSummary) {
        self.fall = fall;
        self.r_tgt_m = cfg.r_tgt_factor * fall.range_m;
        self.e_max_m = cfg.e_max_factor * fall.range_m;
    }

    /// a_payload, m.
    pub fn a_payload(&self) -> f64 {
        self.fall.range_m
    }
}

/// Everything derived from one telemetry state that observations, rewards and terminations use.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Derived {
    /// Distance to the target, m.
    pub d_los: f64,
    /// Bearing to the target minus course, (-pi, pi].
    pub phi_los: f64,
    /// Sensor readings (front, left, right).
    pub sectors: [SectorReading; 3],
    /// Predicted impact point (N, E).
    pub impact: [f64; 2],
    /// Predicted impact error |X_tgt - X_payload|, m.
    pub impact_err: f64,
    /// Along-track part of X_tgt - X_payload, m (positive: the target is still ahead).
    pub impact_along: f64,
    /// Cross-track part of X_tgt - X_payload, m (positive: target to the right).
    pub impact_cross: f64,
    /// Least distance to any threat's edge, m (negative inside).
    pub min_edge: f64,
    /// Index of a threat containing the vehicle.
    pub inside_threat: Option<usize>,
}

/// Derives the shared quantities of one state.
pub fn derive(k: &Kinematics, m: &MissionGeom) -> Derived {
    let course = k.course();
    let dn = m.target[0] - k.n;
    let de = m.target[1] - k.e;
    let d_los = dn.hypot(de);
    let phi_los = wrap_pi(de.atan2(dn) - course);
    let sectors = sensor::sense([k.n, k.e], course, &m.threats, m.d_sensor_m);
    let impact = predict_impact([k.n, k.e], [k.vn, k.ve], m.wind_ne, &m.fall);
    let w = [m.target[0] - impact[0], m.target[1] - impact[1]];
    let (s, c) = course.sin_cos();
    let p = [k.n, k.e];
    let min_edge = m
        .threats
        .iter()
        .map(|t| t.edge_distance(p))
        .fold(f64::INFINITY, f64::min);
    let inside = sensor::inside_threat(&m.threats, p);
    Derived {
        d_los,
        phi_los,
        sectors,
        impact,
        impact_err: w[0].hypot(w[1]),
        impact_along: w[0] * c + w[1] * s,
        impact_cross: -w[0] * s + w[1] * c,
        min_edge,
        inside_threat: inside,
    }
}

/// Angular half-width of a sector's threat seen from the aircraft, `asin(R / d_centre)`
/// (rad): pi/2 on or inside its edge, 0 for an empty sector.
pub fn half_width(s: &SectorReading, m: &MissionGeom) -> f64 {
    match s.threat.and_then(|i| m.threats.get(i)) {
        Some(t) if s.centre_dist_m > t.radius_m => (t.radius_m / s.centre_dist_m).asin(),
        Some(_) => PI / 2.0,
        None => 0.0,
    }
}

/// The normalised observation of `spec` (f32, as the actor takes it).
pub fn observation(
    spec: ObsSpec,
    scales: &[f64],
    k: &Kinematics,
    m: &MissionGeom,
    d: &Derived,
    out: &mut Vec<f32>,
) {
    out.clear();
    let v = k.groundspeed();
    match spec {
        ObsSpec::Eq10 | ObsSpec::Eq10Width => {
            let raw = [
                v,
                k.h,
                k.nz,
                d.d_los,
                d.phi_los,
                d.sectors[0].edge_dist_m,
                d.sectors[0].bearing_rad,
                d.sectors[1].edge_dist_m,
                d.sectors[1].bearing_rad,
                d.sectors[2].edge_dist_m,
                d.sectors[2].bearing_rad,
            ];
            out.extend(raw.iter().zip(scales).map(|(x, s)| (x / s) as f32));
            if spec == ObsSpec::Eq10Width {
                out.extend(
                    d.sectors
                        .iter()
                        .zip(&scales[raw.len()..])
                        .map(|(r, s)| (half_width(r, m) / s) as f32),
                );
            }
        }
        ObsSpec::Eq11 | ObsSpec::Eq11Impact | ObsSpec::Eq11ImpactFine => {
            let theta = (k.h / d.d_los.max(1e-6)).atan();
            let raw = [
                v,
                k.h,
                k.nz,
                d.d_los,
                d.phi_los,
                theta,
                m.a_payload(),
                d.impact_along,
                d.impact_cross,
            ];
            let linear = spec.dim().min(raw.len());
            out.extend(
                raw[..linear]
                    .iter()
                    .zip(scales)
                    .map(|(x, s)| (x / s) as f32),
            );
            if spec == ObsSpec::Eq11ImpactFine {
                out.extend(
                    raw[raw.len() - 2..]
                        .iter()
                        .zip(&scales[linear..])
                        .map(|(x, s)| (x / s).tanh() as f32),
                );
            }
        }
    }
}

/// How an episode (or a task) ended: the one outcome type of flights, episodes and
/// evaluations (terminations use `success`, `breach`, `out_of_area`, `missed`, `timeout`).
pub use crate::output::Outcome;

/// The commanded N_z of a normalised action (Eq. 12): `N_z max * a`, `a` clamped to [-1, 1],
/// a non-finite action wings level. Actions are f32, as every learner's are; the companion
/// rounds its policy's N_z through [`nz_action`] too, so a flight and an env episode command
/// bit-identical N_z.
pub fn action_nz(action: f32, nz_max: f64) -> f64 {
    if action.is_finite() {
        action.clamp(-1.0, 1.0) as f64 * nz_max
    } else {
        0.0
    }
}

/// The normalised (f32) action of a commanded N_z: the inverse of [`action_nz`].
pub fn nz_action(nz: f64, nz_max: f64) -> f32 {
    (nz / nz_max) as f32
}

/// Terminal condition of a state (Eq. 3 for guidance, Eq. 6 for aiming), release excluded
/// (see [`find_release`]). Truncation is the caller's step count.
pub fn terminal(task: Task, k: &Kinematics, m: &MissionGeom, d: &Derived) -> Option<Outcome> {
    match task {
        Task::Guidance => {
            if d.inside_threat.is_some() {
                Some(Outcome::Breach)
            } else if d.d_los <= m.r_tgt_m {
                Some(Outcome::Success)
            } else if sensor::area_edge_distance(m.area_centre, m.area_half_m, [k.n, k.e]) < 0.0 {
                Some(Outcome::OutOfArea)
            } else {
                None
            }
        }
        Task::Aiming => {
            if d.d_los > m.e_max_m {
                Some(Outcome::Missed)
            } else {
                None
            }
        }
    }
}

/// Which reward.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RewardKind {
    /// Eq. 13 only.
    Sparse,
    /// Sparse + PBRS (Eq. 18).
    Base,
    /// Base + the advice penalty lambda_adv (R_dagger - 1).
    Advice,
}

/// Reward parameters.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RewardParams {
    /// Which reward.
    pub kind: RewardKind,
    /// Discount used in F = gamma Phi(s') - Phi(s); must equal the learner's gamma.
    pub gamma: f64,
    /// Scale of Phi.
    pub potential_scale: f64,
    /// lambda_adv.
    pub lambda_adv: f64,
    /// Aiming precision weight w (our deviation from the paper, whose sparse reward pays the
    /// same for any release within R_fine): a success released with impact error e earns
    /// w (1 - e / R_fine) more. 0 (the default) is the paper's reward.
    pub precision: f64,
    /// Which impact error the precision bonus pays for.
    pub precision_error: PrecisionError,
}

/// The impact error a precision bonus is computed from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PrecisionError {
    /// The companion's prediction at the release instant (what it aimed at).
    #[default]
    Predicted,
    /// The payload's real impact, reported by the SITL after the fall: the release acts
    /// on the true state (latency, gusts and the airframe included), so the bonus pays for
    /// where the payload lands. The step that releases also waits for the impact.
    Real,
}

impl Default for RewardParams {
    fn default() -> Self {
        Self {
            kind: RewardKind::Advice,
            gamma: 0.99,
            potential_scale: 1.0,
            lambda_adv: 0.01,
            precision: 0.0,
            precision_error: PrecisionError::Predicted,
        }
    }
}

/// The aiming precision bonus of a release with impact error `err_m` (predicted or real, as
/// [`RewardParams::precision_error`] says) ([`RewardParams::precision`]): w (1 - e / R_fine),
/// 0 at the R_fine edge and beyond, w on the target. It is added to a success's reward
/// whatever the reward kind.
pub fn precision_bonus(p: &RewardParams, m: &MissionGeom, err_m: f64) -> f64 {
    if p.precision == 0.0 {
        return 0.0;
    }
    p.precision * (1.0 - err_m / m.r_fine_m).clamp(0.0, 1.0)
}

/// The potential Phi(s) (Eq. 20-23 guidance, Eq. 26-27 aiming), before potential_scale.
pub fn potential(task: Task, m: &MissionGeom, d: &Derived) -> f64 {
    let phi_phi = (PI - d.phi_los.abs()) / PI;
    match task {
        Task::Guidance => {
            let span = (m.d_los0_m - m.r_tgt_m).max(1.0);
            let phi_d = (m.d_los0_m - d.d_los) / span;
            let mut phi_thr = 0.0;
            for s in &d.sectors {
                if let Some(i) = s.threat {
                    let r = m.threats[i].radius_m;
                    // Deviation (docs/design.md): a penalty, growing as the centre gets closer.
                    phi_thr -= (m.d_sensor_m - s.centre_dist_m) / (m.d_sensor_m - r).max(1.0);
                }
            }
            phi_d + phi_phi + phi_thr
        }
        Task::Aiming => {
            let dmax = m.e_max_m + m.a_payload();
            (dmax - d.impact_err) / dmax + phi_phi
        }
    }
}

/// The advice R_dagger in [0, 1] for the transition d -> d2.
pub fn advice(task: Task, d: &Derived, d2: &Derived) -> f64 {
    match task {
        Task::Guidance => {
            let a = if d2.d_los <= d.d_los { 0.5 } else { 0.0 };
            let b = if sensor::seen_count(&d2.sectors) <= sensor::seen_count(&d.sectors) {
                0.5
            } else {
                0.0
            };
            a + b
        }
        Task::Aiming => {
            if d2.impact_err <= d.impact_err {
                1.0
            } else {
                0.0
            }
        }
    }
}

/// The reward of the transition d -> d2 that ended with `end` (None: not terminal; Some(Timeout)
/// is a truncation: Phi(s') is kept, no sparse term).
pub fn reward(
    p: &RewardParams,
    task: Task,
    m: &MissionGeom,
    d: &Derived,
    d2: &Derived,
    end: Option<Outcome>,
) -> f64 {
    let sparse = match end {
        Some(Outcome::Success) => 1.0,
        Some(Outcome::Timeout) | None => 0.0,
        Some(_) => -1.0,
    };
    if p.kind == RewardKind::Sparse {
        return sparse;
    }
    let terminated = matches!(end, Some(o) if o != Outcome::Timeout);
    let phi2 = if terminated {
        0.0
    } else {
        potential(task, m, d2)
    };
    let f = p.potential_scale * (p.gamma * phi2 - potential(task, m, d));
    let mut r = sparse + f;
    if p.kind == RewardKind::Advice {
        r += p.lambda_adv * (advice(task, d, d2) - 1.0);
    }
    r
}

/// Finds the release instant inside one decision period: propagates the last telemetry under
/// the commanded N_z with the companion's model airframe at the physics rate, following the
/// predicted impact error; the payload is released at the error's minimum once it is
/// <= R_fine (the predicted impact point's closest approach to the target). Returns
/// `Some((substep, predicted_error))` when the release falls at substep `0..substeps`
/// (0 = now), None when the error is still shrinking at the period's end or above R_fine.
/// Once past the minimum with the error still <= R_fine, that is "now".
pub fn find_release(
    k: &Kinematics,
    m: &MissionGeom,
    nz_cmd: f64,
    airframe: &Airframe,
    substeps: u32,
) -> Option<(u32, f64)> {
    let mut s = k.air_state(m.wind_ne);
    let it = Integrator::new(*airframe, skydrop_sitl::preset::timing::PHYSICS_DT);
    let err_of = |s: &AircraftState| {
        let v = s.ground_velocity(m.wind_ne);
        let p = predict_impact([s.n, s.e], v, m.wind_ne, &m.fall);
        (m.target[0] - p[0]).hypot(m.target[1] - p[1])
    };
    let mut cur = err_of(&s);
    for j in 0..substeps {
        it.step(&mut s, nz_cmd, m.wind_ne);
        let next = err_of(&s);
        if cur <= m.r_fine_m && next > cur {
            return Some((j, cur));
        }
        cur = next;
    }
    None
}

/// The state `steps` physics steps after `k`, flown with the companion's model airframe under
/// the N_z `nz_at(j)` at step `j`, in the wind `wind_ne` (height held; the clock kept at
/// `k`'s). Over a latent link this is where the vehicle will be when a command sent now acts:
/// the telemetry is the link's latency old, the commands still in flight are known, and what
/// is sent now acts one latency late.
pub fn propagate(
    k: &Kinematics,
    wind_ne: [f64; 2],
    nz_at: impl Fn(u32) -> f64,
    airframe: &Airframe,
    steps: u32,
) -> Kinematics {
    if steps == 0 {
        return *k;
    }
    let mut s = k.air_state(wind_ne);
    let it = Integrator::new(*airframe, skydrop_sitl::preset::timing::PHYSICS_DT);
    for j in 0..steps {
        it.step(&mut s, nz_at(j), wind_ne);
    }
    Kinematics::of_state(&s, wind_ne, k.time_ms)
}

/// The companion's model of the airframe: ideal turn (eta 1) and the preset's lag.
pub fn model_airframe(cfg: &PresetConfig) -> Airframe {
    Airframe {
        eta_turn: 1.0,
        tau_s: cfg.tau_s,
        nz_limit: cfg.nz_max,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use skydrop_sitl::payload::FallSummary;

    fn geom() -> MissionGeom {
        let cfg = PresetConfig::small();
        MissionGeom::new(
            &cfg,
            [3000.0, 0.0],
            vec![Threat {
                n: 1400.0,
                e: 100.0,
                radius_m: 200.0,
            }],
            [0.0, 0.0],
            3000.0,
            FallSummary {
                range_m: 100.0,
                fall_time_s: 5.0,
            },
            [0.0, 0.0],
        )
    }

    fn north(n: f64, e: f64) -> Kinematics {
        Kinematics {
            n,
            e,
            vn: 20.0,
            ve: 0.0,
            h: 150.0,
            nz: 0.0,
            time_ms: 0,
        }
    }

    #[test]
    fn propagation_flies_the_model_airframe_by_hand() {
        let af = model_airframe(&PresetConfig::small());
        let k = Kinematics {
            n: 5.0,
            e: -3.0,
            vn: 20.0,
            ve: 0.0,
            h: 150.0,
            nz: 0.0,
            time_ms: 700,
        };
        assert_eq!(propagate(&k, [0.0; 2], |_| 1.0, &af, 0), k);
        // Wings level for 10 steps of 20 ms: 4 m north. In a 3 m/s wind east the air
        // velocity is (20, -3) m/s, flown on: the ground track stays north.
        let p = propagate(&k, [0.0, 3.0], |_| 0.0, &af, 10);
        assert!(
            (p.n - 9.0).abs() < 1e-9 && (p.e + 3.0).abs() < 1e-9,
            "{p:?}"
        );
        assert!((p.vn - 20.0).abs() < 1e-9 && p.ve.abs() < 1e-9);
        assert_eq!((p.h, p.time_ms), (150.0, 700));
        // A turn command: the achieved N_z lags toward it (first order, tau 0.7 s) and the
        // track bends right (east).
        let p = propagate(&k, [0.0; 2], |_| 1.0, &af, 10);
        let lag = 1.0 - (-0.2f64 / 0.7).exp();
        assert!((p.nz - lag).abs() < 1e-9, "{} vs {lag}", p.nz);
        assert!(p.ve > 0.0 && p.e > k.e && (p.vn.hypot(p.ve) - 20.0).abs() < 1e-9);
    }

    #[test]
    fn derived_quantities_by_hand() {
        let m = geom();
        let k = north(0.0, 0.0);
        let d = derive(&k, &m);
        assert!((d.d_los - 3000.0).abs() < 1e-9);
        assert!(d.phi_los.abs() < 1e-12);
        // Impact 100 m ahead: error 2900 m, all along-track.
        assert!((d.impact_err - 2900.0).abs() < 1e-9 && (d.impact_along - 2900.0).abs() < 1e-9);
        assert!(d.impact_cross.abs() < 1e-9);
        // The threat at (1400, 100) is 1403.6 m away at bearing atan(100/1400) = 4.09 deg: front.
        assert_eq!(d.sectors[0].threat, Some(0));
        assert!((d.sectors[0].edge_dist_m - (1400f64.hypot(100.0) - 200.0)).abs() < 1e-9);
        assert!((d.min_edge - 1203.57).abs() < 0.01);
    }

    #[test]
    fn observations_are_normalised_in_order() {
        let cfg = PresetConfig::small();
        let m = geom();
        let k = north(0.0, 0.0);
        let d = derive(&k, &m);
        let mut o = Vec::new();
        let sc = ObsSpec::Eq10.scales(&cfg);
        observation(ObsSpec::Eq10, &sc, &k, &m, &d, &mut o);
        assert_eq!(o.len(), 11);
        assert!((o[0] - 20.0 / 28.0).abs() < 1e-6);
        assert!((o[1] - 0.5).abs() < 1e-6);
        assert!((o[3] - 0.75).abs() < 1e-6);
        // Left and right empty: d_sensor / d_sensor = 1, phi 0.
        assert_eq!((o[7], o[8], o[9], o[10]), (1.0, 0.0, 1.0, 0.0));
        let sc = ObsSpec::Eq11Impact.scales(&cfg);
        observation(ObsSpec::Eq11Impact, &sc, &k, &m, &d, &mut o);
        assert_eq!(o.len(), 9);
        // theta_los = atan(150/3000) = 0.04996 rad, / (pi/2).
        assert!((o[5] as f64 - 0.049958 / (PI / 2.0)).abs() < 1e-5);
        // Flying north, 110 m short of the target and 4 m east of it: the payload lands
        // 100 m ahead, so X_tgt - X_payload is 10 m along and the target 4 m to the left
        // (cross = -4 m). Fine parts: tanh(10 / 10), tanh(-4 / 10).
        let k = north(2890.0, 4.0);
        let d = derive(&k, &m);
        let sc = ObsSpec::Eq11ImpactFine.scales(&cfg);
        assert_eq!(sc[9..], [10.0, 10.0]);
        observation(ObsSpec::Eq11ImpactFine, &sc, &k, &m, &d, &mut o);
        assert_eq!(o.len(), 11);
        let e = sc[7];
        assert!((o[7] as f64 - 10.0 / e).abs() < 1e-6 && (o[8] as f64 + 4.0 / e).abs() < 1e-6);
        assert!((o[9] as f64 - 1f64.tanh()).abs() < 1e-6);
        assert!((o[10] as f64 - (-0.4f64).tanh()).abs() < 1e-6);
        assert_eq!(
            ObsSpec::Eq11ImpactFine.names()[9..],
            ["impact_along_fine", "impact_cross_fine"]
        );
    }

    #[test]
    fn eq10_width_appends_each_threats_half_width() {
        let cfg = PresetConfig::small();
        let m = geom();
        let k = north(0.0, 0.0);
        let d = derive(&k, &m);
        let (mut a, mut b) = (Vec::new(), Vec::new());
        observation(
            ObsSpec::Eq10,
            &ObsSpec::Eq10.scales(&cfg),
            &k,
            &m,
            &d,
            &mut a,
        );
        let sc = ObsSpec::Eq10Width.scales(&cfg);
        observation(ObsSpec::Eq10Width, &sc, &k, &m, &d, &mut b);
        assert_eq!(b.len(), 14);
        assert_eq!(ObsSpec::Eq10Width.names().len(), 14);
        assert_eq!(&b[..11], &a[..]);
        // Front: radius 200 m seen from 1403.57 m: asin(0.142494) = 0.142983 rad, / (pi/2).
        assert!(
            (b[11] as f64 - 0.142983 / (PI / 2.0)).abs() < 1e-5,
            "{}",
            b[11]
        );
        // Left and right empty.
        assert_eq!((b[12], b[13]), (0.0, 0.0));
        // From inside the threat: pi/2, so 1.
        let r = derive(&north(1350.0, 100.0), &m).sectors[0];
        assert!(r.threat.is_some() && r.centre_dist_m < 200.0);
        assert_eq!(half_width(&r, &m), PI / 2.0);
    }

    #[test]
    fn terminations() {
        let m = geom();
        let inside = north(1400.0, 100.0);
        assert_eq!(
            terminal(Task::Guidance, &inside, &m, &derive(&inside, &m)),
            Some(Outcome::Breach)
        );
        let near = north(2850.0, 0.0); // 150 m from target < R_tgt = 200
        assert_eq!(
            terminal(Task::Guidance, &near, &m, &derive(&near, &m)),
            Some(Outcome::Success)
        );
        let out = north(-10.0, 3100.0);
        assert_eq!(
            terminal(Task::Guidance, &out, &m, &derive(&out, &m)),
            Some(Outcome::OutOfArea)
        );
        let far = north(2700.0, 0.0); // 300 m > e_max = 250
        assert_eq!(
            terminal(Task::Aiming, &far, &m, &derive(&far, &m)),
            Some(Outcome::Missed)
        );
        let ok = north(2800.0, 0.0);
        assert_eq!(terminal(Task::Aiming, &ok, &m, &derive(&ok, &m)), None);
    }

    #[test]
    fn rewards_by_hand() {
        let m = geom();
        let k1 = north(0.0, 0.0);
        let k2 = north(10.0, 0.0);
        let (d1, d2) = (derive(&k1, &m), derive(&k2, &m));
        let sparse = RewardParams {
            kind: RewardKind::Sparse,
            ..Default::default()
        };
        assert_eq!(reward(&sparse, Task::Guidance, &m, &d1, &d2, None), 0.0);
        assert_eq!(
            reward(&sparse, Task::Guidance, &m, &d1, &d2, Some(Outcome::Breach)),
            -1.0
        );
        assert_eq!(
            reward(
                &sparse,
                Task::Guidance,
                &m,
                &d1,
                &d2,
                Some(Outcome::Success)
            ),
            1.0
        );
        assert_eq!(
            reward(
                &sparse,
                Task::Guidance,
                &m,
                &d1,
                &d2,
                Some(Outcome::Timeout)
            ),
            0.0
        );
        // Phi at k1: Phi_d = 0, Phi_phi = 1, and the threat is seen (centre 1403.6 m away):
        // Phi_thr = -(1500 - 1403.57)/(1500 - 200).
        let dc1 = 1400f64.hypot(100.0);
        let phi1 = 1.0 - (1500.0 - dc1) / 1300.0;
        assert!((potential(Task::Guidance, &m, &d1) - phi1).abs() < 1e-12);
        // At k2 the centre is 1393.6 m away.
        let dc = 1390f64.hypot(100.0);
        let phi2 = 10.0 / 2800.0 + 1.0 - (1500.0 - dc) / 1300.0;
        assert!((potential(Task::Guidance, &m, &d2) - phi2).abs() < 1e-12);
        let base = RewardParams {
            kind: RewardKind::Base,
            ..Default::default()
        };
        let r = reward(&base, Task::Guidance, &m, &d1, &d2, None);
        assert!((r - (0.99 * phi2 - phi1)).abs() < 1e-12);
        // Terminal: Phi(s') = 0.
        let r = reward(&base, Task::Guidance, &m, &d1, &d2, Some(Outcome::Breach));
        assert!((r - (-1.0 - phi1)).abs() < 1e-12);
        // Advice: d_los shrank and the seen count held: R_dagger = 1, no penalty.
        let adv = RewardParams::default();
        let r = reward(&adv, Task::Guidance, &m, &d1, &d2, None);
        assert!((r - (0.99 * phi2 - phi1)).abs() < 1e-12);
        // Flying away (d_los grows): R_dagger = 0.5, penalty 0.01 * -0.5.
        let r = reward(&adv, Task::Guidance, &m, &d2, &d1, None);
        assert!((r - (0.99 * phi1 - phi2 - 0.005)).abs() < 1e-12);
    }

    #[test]
    fn precision_pays_for_the_aim_inside_r_fine() {
        let m = geom();
        assert_eq!(m.r_fine_m, 10.0);
        let off = RewardParams::default();
        assert_eq!(precision_bonus(&off, &m, 0.5), 0.0);
        let p = RewardParams {
            precision: 2.0,
            ..Default::default()
        };
        // w (1 - e / R_fine): 2 on the target, 2 * (1 - 2.5 / 10) = 1.5 at 2.5 m, 0 at R_fine.
        assert_eq!(precision_bonus(&p, &m, 0.0), 2.0);
        assert!((precision_bonus(&p, &m, 2.5) - 1.5).abs() < 1e-12);
        assert_eq!(precision_bonus(&p, &m, 10.0), 0.0);
        assert_eq!(precision_bonus(&p, &m, 12.0), 0.0);
    }

    #[test]
    fn a_live_geometry_follows_the_air_speed_height_and_wind() {
        let cfg = PresetConfig::small();
        let exact =
            |a: f64, h: f64| skydrop_sitl::payload::still_air_fall(a, h, &cfg.payload, 584.0);
        let mut m = geom();
        // On a grid node (22 m/s, 140 m) the fall is the integrated one, bit for bit.
        let k = Kinematics {
            vn: 22.0,
            ve: 2.0,
            h: 140.0,
            ..north(1000.0, 0.0)
        };
        m.follow(&k, [0.0, 2.0], &cfg, 584.0);
        assert_eq!(m.wind_ne, [0.0, 2.0]);
        assert_eq!(m.fall, exact(22.0, 140.0));
        assert!(m.fall.range_m > 100.0 && m.fall.range_m < 22.1 * m.fall.fall_time_s);
        // A 0.5 m/s gust from the west moves the ground velocity and the wind alike: the wind
        // follows, the air speed is the same, so is the fall.
        m.follow(&Kinematics { ve: 2.5, ..k }, [0.0, 2.5], &cfg, 584.0);
        assert_eq!((m.wind_ne, m.fall), ([0.0, 2.5], exact(22.0, 140.0)));
        // Between nodes, 22.3 m/s from 138.9 m: the interpolation of the four around it,
        // within a centimetre of the integrated fall and between the nodes' ranges.
        let k2 = Kinematics {
            vn: 22.3,
            h: 138.9,
            ..k
        };
        m.follow(&k2, [0.0, 2.0], &cfg, 584.0);
        let want = exact(22.3, 138.9);
        assert!(
            (m.fall.range_m - want.range_m).abs() < 0.01,
            "{:?} {:?}",
            m.fall,
            want
        );
        assert!((m.fall.fall_time_s - want.fall_time_s).abs() < 1e-3);
        assert!(m.fall.range_m > exact(22.0, 138.0).range_m);
        assert!(m.fall.range_m < exact(23.0, 140.0).range_m);
        // The same fix gives the same fall whatever came before (the grid has no history).
        let mut fresh = geom();
        fresh.follow(&k2, [0.0, 2.0], &cfg, 584.0);
        assert_eq!(fresh.fall, m.fall);
        // A fix on the ground or with no speed leaves the constants alone.
        let before = m.clone();
        m.follow(&Kinematics { h: 0.0, ..k }, [5.0, 5.0], &cfg, 584.0);
        m.follow(&Kinematics { vn: f64::NAN, ..k }, [5.0, 5.0], &cfg, 584.0);
        assert_eq!(m.wind_ne, before.wind_ne);
        assert_eq!(m.fall, before.fall);
    }

    #[test]
    fn the_fall_grid_interpolates_within_2_cm_over_both_envelopes() {
        // Air speeds from the preset's least less a 6 m/s gust to its most plus one, heights
        // over its whole band, off the nodes: the bilinear fall against the integrated one.
        for cfg in [PresetConfig::paper(), PresetConfig::small()] {
            let mut grid = FallGrid::default();
            let (a0, a1) = (cfg.airspeed_m_s[0] - 6.0, cfg.airspeed_m_s[1] + 6.0);
            let (h0, h1) = (cfg.alt_m[0], cfg.alt_m[1]);
            let mut worst = [0.0f64; 2];
            for i in 0..=12 {
                for j in 0..=12 {
                    let a = a0 + (a1 - a0) * (i as f64 + 0.37) / 13.0;
                    let h = h0 + (h1 - h0) * (j as f64 + 0.61) / 13.0;
                    let got = grid.fall(a, h, &cfg, 584.0);
                    let want = skydrop_sitl::payload::still_air_fall(a, h, &cfg.payload, 584.0);
                    worst[0] = worst[0].max((got.range_m - want.range_m).abs());
                    worst[1] = worst[1].max((got.fall_time_s - want.fall_time_s).abs());
                }
            }
            assert!(worst[0] < 0.02 && worst[1] < 2e-4, "{worst:?}");
            // Far apart points: every one integrated its own nodes, and none was lost.
            assert!(grid.nodes.len() <= FALL_GRID_MAX_NODES);
        }
        // A node is integrated once: the same cell again adds none.
        let cfg = PresetConfig::small();
        let mut grid = FallGrid::default();
        grid.fall(22.4, 141.0, &cfg, 584.0);
        assert_eq!(grid.nodes.len(), 4);
        grid.fall(22.9, 141.9, &cfg, 584.0);
        assert_eq!(grid.nodes.len(), 4);
        grid.fall(23.1, 141.9, &cfg, 584.0);
        assert_eq!(grid.nodes.len(), 6);
    }

    #[test]
    fn the_mean_wind_is_a_first_order_low_pass_in_vehicle_time() {
        let mut w = MeanWind::new(60.0);
        assert_eq!(w.mean(), None);
        // The first sample is the mean.
        assert_eq!(w.update([0.0, -15.0], 1000), Some([0.0, -15.0]));
        // 6 s later a 2 m/s gust on each axis moves it by (1 - e^-0.1) = 0.09516 of the step.
        let m = w.update([2.0, -13.0], 7000).expect("mean");
        let a = 1.0 - (-0.1f64).exp();
        assert!((a - 0.095_163).abs() < 1e-6);
        assert!((m[0] - 2.0 * a).abs() < 1e-12 && (m[1] - (-15.0 + 2.0 * a)).abs() < 1e-12);
        // A sample not newer, or not finite, changes nothing.
        assert_eq!(w.update([9.0, 9.0], 7000), Some(m));
        assert_eq!(w.update([9.0, 9.0], 3000), Some(m));
        assert_eq!(w.update([f64::NAN, 0.0], 9000), Some(m));
        // A steady wind stays put, and a step is followed with the time constant: after one
        // tau 1 - e^-1 = 63.2 % of the way, in one step or in 600 small ones.
        let mut one = MeanWind::new(60.0);
        one.update([0.0, 0.0], 0);
        let mut many = one;
        assert_eq!(one.update([0.0, 0.0], 30_000), Some([0.0, 0.0]));
        one.update([10.0, 0.0], 90_000);
        many.update([0.0, 0.0], 30_000);
        for i in 1..=600 {
            many.update([10.0, 0.0], 30_000 + 100 * i);
        }
        let (o, n) = (one.mean().expect("o")[0], many.mean().expect("n")[0]);
        assert!((o - 6.3212).abs() < 1e-3 && (n - o).abs() < 1e-9, "{o} {n}");
        // Time constant 0: the newest WIND.
        let mut raw = MeanWind::new(0.0);
        raw.update([1.0, 1.0], 0);
        assert_eq!(raw.update([3.0, -2.0], 100), Some([3.0, -2.0]));
    }

    #[test]
    fn pbrs_telescopes_over_an_episode() {
        // Sum_t gamma^t F_t = gamma^T Phi(s_T) - Phi(s_0), with Phi(s_T) = 0 when terminated.
        let m = geom();
        let p = RewardParams {
            kind: RewardKind::Base,
            ..Default::default()
        };
        let states: Vec<Derived> = (0..30)
            .map(|i| derive(&north(50.0 * i as f64, 3.0 * i as f64), &m))
            .collect();
        for end in [Some(Outcome::Timeout), Some(Outcome::Breach)] {
            let t = states.len() - 1;
            let mut sum = 0.0;
            for i in 0..t {
                let e = if i == t - 1 { end } else { None };
                let r = reward(&p, Task::Guidance, &m, &states[i], &states[i + 1], e);
                let sparse = match e {
                    Some(Outcome::Breach) => -1.0,
                    _ => 0.0,
                };
                sum += 0.99f64.powi(i as i32) * (r - sparse);
            }
            let phi_t = if end == Some(Outcome::Timeout) {
                potential(Task::Guidance, &m, &states[t])
            } else {
                0.0
            };
            let expect = 0.99f64.powi(t as i32) * phi_t - potential(Task::Guidance, &m, &states[0]);
            assert!((sum - expect).abs() < 1e-9, "{end:?}: {sum} vs {expect}");
        }
    }

    #[test]
    fn release_at_closest_approach() {
        let cfg = PresetConfig::small();
        let m = geom();
        // Flying north along the target line: the impact point (100 m ahead) crosses the target
        // when n = 2900. Start at n = 2890 (error 10 m, shrinking at 20 m/s -> 0 after 0.5 s).
        let k = north(2890.0, 0.0);
        let af = model_airframe(&cfg);
        let r = find_release(&k, &m, 0.0, &af, 25);
        // The error falls to ~0 at t = 0.5 s (substep 25): not yet released in this period.
        assert!(r.is_none(), "{r:?}");
        let k2 = north(2900.2, 0.0);
        let r = find_release(&k2, &m, 0.0, &af, 25);
        assert_eq!(r.map(|x| x.0), Some(0));
        // Offset 3 m to the side: closest approach 3 m at n = 2900.
        let k3 = north(2895.0, 3.0);
        let (j, err) = find_release(&k3, &m, 0.0, &af, 25).expect("release");
        assert!((12..=13).contains(&j), "{j}");
        assert!((err - 3.0).abs() < 0.1, "{err}");
    }
}
