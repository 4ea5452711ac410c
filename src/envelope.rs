//! `skydrop envelope`: full missions over a grid of flight conditions (wind speed x
//! direction, gusts, latency, turn efficiency) for several policies, on the same seeds in
//! every cell, so a reader sees where each policy works.
//!
//! A cell is one combination of the grid's values ([`Grid`]); a wind speed of 0 is one cell
//! whatever the directions. Each (cell, policy) is a `skydrop eval --task mission` of the
//! same `episodes` seeds from `seed_base`. Outputs: `envelope.csv` (a row per cell and
//! policy), `envelope.md` (the table, with the bar of the learned policy against the expert
//! per cell) and `envelope.png` (a panel per policy: success as colour, median real impact
//! error as text, per cell).

use crate::env::ImpactModel;
use crate::eval::{evaluate, EvalConfig, EvalError, EvalTask, PolicySource};
use crate::expert::{Guide, TANGENT_MARGIN_TURN_RADII};
use crate::latency::LinkLatency;
use crate::output::{self, EpisodeRow, Outcome};
use serde::{Deserialize, Serialize};
use skydrop_sitl::envelope::MAX_LATENCY_MS;
use skydrop_sitl::fc::params::wind_ne_from;
use skydrop_sitl::preset::Preset;
use skydrop_sitl::scenario::{GustFall, SimParams};
use std::path::{Path, PathBuf};

/// The grid: every combination of the values is a cell (`--grid FILE.toml` has these five
/// keys, each a non-empty list).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Grid {
    /// Mean wind speeds, m/s (0 is one calm cell).
    pub wind_speed_m_s: Vec<f64>,
    /// Directions the wind blows FROM, degrees (as SIM_WIND_DIR).
    pub wind_from_deg: Vec<f64>,
    /// Gust standard deviations per axis, m/s (SIM_GUST_STD).
    pub gust_std_m_s: Vec<f64>,
    /// Link latencies, ms (SIM_LATENCY_MS).
    pub latency_ms: Vec<f64>,
    /// Turn efficiencies (SIM_ETA_TURN).
    pub eta_turn: Vec<f64>,
    /// Latency jitters, ms (SIM_LAT_JITTER: each message's delay is the latency plus a draw
    /// from U[0, J]); absent in a grid file: [0], no jitter.
    #[serde(default = "no_jitter")]
    pub latency_jitter_ms: Vec<f64>,
    /// How far the realistic WIND estimate starts from the true mean wind, m/s, short of it
    /// along the wind (`--sensors realistic` only): an autopilot that has not yet seen the
    /// wind. Absent or empty: the sensor model's own start in every cell (SIM_WEST_N0/E0).
    #[serde(default)]
    pub wind_est_start_error_m_s: Vec<f64>,
    /// A mid-flight shift of the mean wind, m/s (0 = none): the mean wind moves by this much
    /// at right angles to it (clockwise; east in calm air) from 60 s into the flight over
    /// 30 s (SIM_WSHIFT_*). Absent: [0].
    #[serde(default = "no_shift")]
    pub wind_shift_m_s: Vec<f64>,
}

/// A grid file without `wind_shift_m_s`: no shift.
fn no_shift() -> Vec<f64> {
    vec![0.0]
}

/// A grid file without `latency_jitter_ms`: no jitter.
fn no_jitter() -> Vec<f64> {
    vec![0.0]
}

impl Grid {
    /// The documented default of a preset: wind 0 / half / the envelope's top (15 m/s paper,
    /// 8 m/s small) from the four quarters, gusts 0 and the top (2 m/s paper, 1 m/s small),
    /// latency 0 and 150 ms, eta_turn 0.6 and 1.0: 9 x 2 x 2 x 2 = 72 cells.
    pub fn default_for(preset: Preset) -> Self {
        let (wind, gust) = match preset {
            Preset::Paper => (15.0, 2.0),
            Preset::Small => (8.0, 1.0),
        };
        Self {
            wind_speed_m_s: vec![0.0, wind / 2.0, wind],
            wind_from_deg: vec![0.0, 90.0, 180.0, 270.0],
            gust_std_m_s: vec![0.0, gust],
            latency_ms: vec![0.0, 150.0],
            eta_turn: vec![0.6, 1.0],
            latency_jitter_ms: no_jitter(),
            wind_est_start_error_m_s: Vec::new(),
            wind_shift_m_s: no_shift(),
        }
    }

    /// Reads and checks a grid file.
    pub fn load(path: &Path) -> Result<Self, String> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| format!("cannot read grid file {}: {e}", path.display()))?;
        let g: Grid = toml::from_str(&text)
            .map_err(|e| format!("grid file {}: {}", path.display(), e.message()))?;
        g.check()
            .map_err(|e| format!("grid file {}: {e}", path.display()))?;
        Ok(g)
    }

    /// Every list non-empty, every value finite and in its range.
    pub fn check(&self) -> Result<(), String> {
        let lists: [(&str, &Vec<f64>, f64, f64); 6] = [
            ("wind_speed_m_s", &self.wind_speed_m_s, 0.0, 100.0),
            ("wind_from_deg", &self.wind_from_deg, 0.0, 360.0),
            ("gust_std_m_s", &self.gust_std_m_s, 0.0, 50.0),
            ("latency_ms", &self.latency_ms, 0.0, MAX_LATENCY_MS),
            ("eta_turn", &self.eta_turn, 0.05, 2.0),
            (
                "latency_jitter_ms",
                &self.latency_jitter_ms,
                0.0,
                MAX_LATENCY_MS,
            ),
        ];
        let optional = [("wind_est_start_error_m_s", &self.wind_est_start_error_m_s)];
        let shift = [("wind_shift_m_s", &self.wind_shift_m_s, 0.0, 100.0)];
        for (name, v) in optional {
            if let Some(x) = v
                .iter()
                .find(|x| !(x.is_finite() && (0.0..=100.0).contains(*x)))
            {
                return Err(format!("field `{name}`: {x} is outside [0, 100]"));
            }
        }
        for (name, v, lo, hi) in lists.into_iter().chain(shift) {
            if v.is_empty() {
                return Err(format!("field `{name}`: give at least one value"));
            }
            if let Some(x) = v
                .iter()
                .find(|x| !(x.is_finite() && (lo..=hi).contains(*x)))
            {
                return Err(format!("field `{name}`: {x} is outside [{lo}, {hi}]"));
            }
        }
        Ok(())
    }

    /// The cells, in order: eta_turn, latency, jitter, the WIND estimate's start error, the
    /// wind shift, gust, then the wind (calm first).
    pub fn cells(&self) -> Vec<Cell> {
        let starts: Vec<Option<f64>> = if self.wind_est_start_error_m_s.is_empty() {
            vec![None]
        } else {
            self.wind_est_start_error_m_s
                .iter()
                .map(|&e| Some(e))
                .collect()
        };
        let mut winds: Vec<(f64, f64)> = Vec::new();
        for &s in &self.wind_speed_m_s {
            for &d in &self.wind_from_deg {
                let w = if s == 0.0 { (0.0, 0.0) } else { (s, d) };
                if !winds.contains(&w) {
                    winds.push(w);
                }
            }
        }
        let mut out = Vec::new();
        for &eta in &self.eta_turn {
            for &lat in &self.latency_ms {
                for &jit in &self.latency_jitter_ms {
                    for &start in &starts {
                        for &shift in &self.wind_shift_m_s {
                            for &gust in &self.gust_std_m_s {
                                for &(s, d) in &winds {
                                    out.push(Cell {
                                        wind_speed_m_s: s,
                                        wind_from_deg: d,
                                        gust_std_m_s: gust,
                                        latency_ms: lat,
                                        eta_turn: eta,
                                        latency_jitter_ms: jit,
                                        wind_est_start_error_m_s: start,
                                        wind_shift_m_s: shift,
                                    });
                                }
                            }
                        }
                    }
                }
            }
        }
        out
    }
}

/// One flight condition.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Cell {
    /// Mean wind speed, m/s.
    pub wind_speed_m_s: f64,
    /// Direction the wind blows from, degrees.
    pub wind_from_deg: f64,
    /// Gust standard deviation, m/s.
    pub gust_std_m_s: f64,
    /// Link latency, ms.
    pub latency_ms: f64,
    /// Turn efficiency.
    pub eta_turn: f64,
    /// Latency jitter, ms.
    #[serde(default)]
    pub latency_jitter_ms: f64,
    /// The realistic WIND estimate's start error, m/s (None: the sensor model's own start).
    #[serde(default)]
    pub wind_est_start_error_m_s: Option<f64>,
    /// The mid-flight wind shift, m/s (0: none).
    #[serde(default)]
    pub wind_shift_m_s: f64,
}

impl Cell {
    /// The simulator parameters of the cell.
    pub fn sim(&self) -> SimParams {
        let wind = wind_ne_from(self.wind_speed_m_s, self.wind_from_deg);
        // The wind's direction of travel, north in calm air.
        let s = wind[0].hypot(wind[1]);
        let u = if s > 0.0 {
            [wind[0] / s, wind[1] / s]
        } else {
            [1.0, 0.0]
        };
        let d = SimParams::default();
        SimParams {
            eta_turn: self.eta_turn,
            wind_ne_m_s: wind,
            gust_std_m_s: self.gust_std_m_s,
            latency_ms: self.latency_ms,
            latency_jitter_ms: self.latency_jitter_ms,
            wind_est_start_ne_m_s: match self.wind_est_start_error_m_s {
                Some(e) => [wind[0] - e * u[0], wind[1] - e * u[1]],
                None => d.wind_est_start_ne_m_s,
            },
            // Clockwise at right angles to the wind: (N, E) -> (-E, N).
            wind_shift_ne_m_s: (self.wind_shift_m_s > 0.0).then(|| {
                let x = self.wind_shift_m_s;
                [wind[0] - x * u[1], wind[1] + x * u[0]]
            }),
            ..d
        }
    }

    /// The wind as text: `calm` or `8 from 90`.
    pub fn wind_label(&self) -> String {
        if self.wind_speed_m_s == 0.0 {
            "calm".into()
        } else {
            format!("{} from {}", self.wind_speed_m_s, self.wind_from_deg)
        }
    }

    /// The rest of the condition as text: `gust 1, 150 ms, eta 0.6` (`150+40 ms` with a
    /// jitter).
    pub fn rest_label(&self) -> String {
        let jitter = if self.latency_jitter_ms > 0.0 {
            format!("+{}", self.latency_jitter_ms)
        } else {
            String::new()
        };
        let start = self
            .wind_est_start_error_m_s
            .map(|e| format!(", WIND starts {e} off"))
            .unwrap_or_default();
        let shift = if self.wind_shift_m_s > 0.0 {
            format!(", shift {}", self.wind_shift_m_s)
        } else {
            String::new()
        };
        format!(
            "gust {}, {}{jitter} ms, eta {}{start}{shift}",
            self.gust_std_m_s, self.latency_ms, self.eta_turn
        )
    }
}

/// A policy of the envelope.
#[derive(Debug, Clone, PartialEq)]
pub struct EnvelopePolicy {
    /// Its name in the outputs (`learned`, `expert`, `tangent`).
    pub name: String,
    /// What flies.
    pub source: PolicySource,
}

impl EnvelopePolicy {
    /// The learned pair of guidance model `g` (aiming = the same name with `aiming`).
    pub fn learned(guidance: &Path, aiming: &Path) -> Self {
        Self {
            name: "learned".into(),
            source: PolicySource::Pair(guidance.to_path_buf(), aiming.to_path_buf()),
        }
    }

    /// A hand-written law.
    pub fn guide(g: Guide) -> Self {
        Self {
            name: g.name().into(),
            source: PolicySource::Expert(g),
        }
    }
}

/// An envelope run's settings.
#[derive(Debug, Clone)]
pub struct EnvelopeConfig {
    /// Preset.
    pub preset: Preset,
    /// The policies, in column order.
    pub policies: Vec<EnvelopePolicy>,
    /// The grid.
    pub grid: Grid,
    /// Missions per (cell, policy).
    pub episodes: u64,
    /// Seed of mission 0 in every cell.
    pub seed_base: u64,
    /// Worker threads of each evaluation.
    pub threads: usize,
    /// The companion's release lead in every cell (`auto`: twice the cell's latency).
    pub release_lead: CellMs,
    /// The link latency the companion compensates in every cell: measured (`auto`), the
    /// cell's told (`cell`), or fixed.
    pub link_latency: CellLatency,
    /// The companion's impact predictor in every cell (`--impact-model`).
    pub impact_model: ImpactModel,
    /// The air a payload falls through in every cell (`--gust-fall`).
    pub gust_fall: GustFall,
    /// The SITL's sensor model in every cell (`--sensors`).
    pub sensors: skydrop_sitl::sensors::SensorModel,
    /// `--min-hit-probability` in every cell (0: always release).
    pub min_hit_probability: f64,
    /// `--max-passes` in every cell.
    pub max_passes: u32,
    /// `--drop-alt-min-m` / `--drop-alt-max-m` in every cell.
    pub drop_alt: crate::mission::DropAlt,
}

/// A per-cell setting of the companion given as fixed ms or `auto` (derived from the cell's
/// latency): `--release-lead-ms` and `--link-latency-ms`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum CellMs {
    /// The same value in every cell, ms (0: none, the default).
    Fixed(f64),
    /// Set from each cell's latency, as a user sets `fly` up from the link's measured latency:
    /// a release lead of twice it (telemetry L old and a release acting L late put an unled
    /// release 2 L late), a compensated link latency of it.
    Auto,
}

impl CellMs {
    /// The value in a cell, `auto_ms` being what `auto` reads there.
    pub fn ms(self, auto_ms: f64) -> f64 {
        match self {
            CellMs::Fixed(ms) => ms,
            CellMs::Auto => auto_ms,
        }
    }

    /// Parses `auto` or a whole number of ms.
    pub fn parse(s: &str) -> Result<Self, String> {
        if s.trim().eq_ignore_ascii_case("auto") {
            return Ok(CellMs::Auto);
        }
        match s.trim().parse::<u32>() {
            Ok(ms) => Ok(CellMs::Fixed(ms as f64)),
            Err(_) => Err(format!(
                "`{s}`: `auto` (from each cell's latency) or whole ms (0 and up)"
            )),
        }
    }
}

/// `--link-latency-ms` of `envelope`: what the companion compensates in each cell.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum CellLatency {
    /// Measured by TIMESYNC in every mission, as `fly` measures a real link (`auto`, the
    /// default): nothing is told.
    Measured,
    /// Told each cell's SIM_LATENCY_MS (`cell`; what `auto` meant before the companion
    /// measured the latency itself, so the envelopes run before then re-fly as they ran).
    Cell,
    /// The same in every cell, ms (0: no compensation).
    Fixed(f64),
}

impl CellLatency {
    /// Parses `auto`, `cell` or whole ms.
    pub fn parse(s: &str) -> Result<Self, String> {
        let t = s.trim();
        if t.eq_ignore_ascii_case("cell") {
            return Ok(CellLatency::Cell);
        }
        match CellMs::parse(t) {
            Ok(CellMs::Auto) => Ok(CellLatency::Measured),
            Ok(CellMs::Fixed(ms)) => Ok(CellLatency::Fixed(ms)),
            Err(_) => Err(format!(
                "`{s}`: `auto` (measured by TIMESYNC), `cell` (each cell's latency, told) or \
                 whole ms (0 and up)"
            )),
        }
    }

    /// The companion's setting in a cell of `latency_ms`.
    pub fn setting(self, latency_ms: f64) -> LinkLatency {
        match self {
            CellLatency::Measured => LinkLatency::Auto,
            CellLatency::Cell => LinkLatency::Fixed(latency_ms),
            CellLatency::Fixed(ms) => LinkLatency::Fixed(ms),
        }
    }
}

/// `--release-lead-ms auto` in a cell of `latency_ms`: twice the latency the SITL flies
/// (SIM_LATENCY_MS in whole 20 ms steps, rounded: 150 ms is 160).
pub fn auto_release_lead_ms(latency_ms: f64) -> f64 {
    let dt = skydrop_sitl::preset::timing::PHYSICS_DT_MS as f64;
    2.0 * (latency_ms.max(0.0) / dt).round() * dt
}

/// One (cell, policy) result: a row of `envelope.csv`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EnvelopeRow {
    /// Cell index (the order of [`Grid::cells`]).
    pub cell: usize,
    /// Mean wind speed, m/s.
    pub wind_speed_m_s: f64,
    /// Direction the wind blows from, degrees.
    pub wind_from_deg: f64,
    /// Gust standard deviation, m/s.
    pub gust_std_m_s: f64,
    /// Link latency, ms.
    pub latency_ms: f64,
    /// Turn efficiency.
    pub eta_turn: f64,
    /// Policy name.
    pub policy: String,
    /// Missions flown.
    pub episodes: u64,
    /// Seed of mission 0.
    pub seed_base: u64,
    /// Successes / missions.
    pub success_rate: f64,
    /// Wilson 95 % interval, low end.
    pub success_ci_lo: f64,
    /// Wilson 95 % interval, high end.
    pub success_ci_hi: f64,
    /// Median real (SITL-reported) impact error over the released missions, m.
    pub real_impact_median_m: Option<f64>,
    /// 90th percentile of the real impact error, m.
    pub real_impact_p90_m: Option<f64>,
    /// Median flight time (to the release, or the end), s.
    pub flight_time_median_s: Option<f64>,
    /// Missions ended `timeout`.
    pub timeouts: u64,
    /// Missions ended `breach`.
    pub breaches: u64,
    /// Missions ended `missed` (released outside R_fine, or beyond e_max).
    pub missed: u64,
    /// Missions ended `out_of_area`.
    pub out_of_area: u64,
    /// Other failures.
    pub other_failures: u64,
    /// The companion's release lead in this cell, ms (absent in files written before it: 0).
    #[serde(default)]
    pub release_lead_ms: f64,
    /// The link latency the companion compensated in this cell, ms (measured: the median over
    /// the missions at their ends; absent in files written before it: 0).
    #[serde(default)]
    pub link_latency_ms: f64,
    /// The companion's impact predictor in this cell, `cached`, `live` or `live-mean`
    /// (absent in files written before it: `cached`).
    #[serde(default)]
    pub impact_model: ImpactModel,
    /// Median flight time of the successful missions, s: the time to deliver, which the bar
    /// compares (a breach that ends a flight early is not speed; absent in files written
    /// before it: empty).
    #[serde(default)]
    pub flight_time_success_median_s: Option<f64>,
    /// Missions (seeds) this policy and the expert both flew to success in this cell (the
    /// expert's own row: empty).
    #[serde(default)]
    pub paired_missions: Option<u64>,
    /// This policy's median flight time over those missions, s.
    #[serde(default)]
    pub flight_time_paired_median_s: Option<f64>,
    /// The expert's median flight time over the same missions, s: the bar compares the two.
    #[serde(default)]
    pub expert_flight_time_paired_median_s: Option<f64>,
    /// The air a payload fell through in this cell, `held` or `evolving` (SIM_GUST_FALL;
    /// absent in files written before it: `held`, the default of then).
    #[serde(default = "held_before_the_column")]
    pub gust_fall: GustFall,
    /// The setting: `auto` (measured by TIMESYNC) or the fixed ms (absent in files written
    /// before the companion measured it: empty, a fixed value).
    #[serde(default)]
    pub link_latency_setting: String,
    /// Measured one-way link latency, the median over the missions' medians, ms (empty when
    /// not measured).
    #[serde(default)]
    pub link_latency_measured_ms: Option<f64>,
    /// Latency jitter of the cell, ms (SIM_LAT_JITTER; absent in files written before it: 0).
    #[serde(default)]
    pub latency_jitter_ms: f64,
    /// Median error of the wind the impact predictor used at the releases against the true
    /// mean wind, m/s (empty in files written before it).
    #[serde(default)]
    pub wind_error_median_m_s: Option<f64>,
    /// Its 95th percentile, m/s.
    #[serde(default)]
    pub wind_error_p95_m_s: Option<f64>,
    /// The SITL's sensor model in this cell (`truth` or `realistic`; absent in files written
    /// before it: `truth`).
    #[serde(default)]
    pub sensors: skydrop_sitl::sensors::SensorModel,
    /// The realistic WIND's start error of the cell, m/s (empty: the sensor model's own
    /// start, and in files written before it).
    #[serde(default)]
    pub wind_est_start_error_m_s: Option<f64>,
    /// The cell's mid-flight wind shift, m/s (absent in files written before it: 0).
    #[serde(default)]
    pub wind_shift_m_s: f64,
    /// R95 of the real impacts about the target, m: the radius 95 % land within (CEP50 is
    /// `real_impact_median_m`; empty in files written before it).
    #[serde(default)]
    pub real_impact_r95_m: Option<f64>,
    /// Missions that kept the payload (`no_drop`: `--min-hit-probability`; 0 in files
    /// written before the column).
    #[serde(default)]
    pub no_drops: u64,
    /// Payloads released (with a real impact; empty in files written before the column).
    #[serde(default)]
    pub releases: Option<u64>,
    /// Of them, those within R_fine of the target.
    #[serde(default)]
    pub release_hits: Option<u64>,
}

/// An envelope.csv written before its `gust_fall` column was flown with the held gust.
fn held_before_the_column() -> GustFall {
    GustFall::Held
}

/// Over the seeds both `mine` and `expert` flew to success: how many, and each one's median
/// flight time there (the same missions, so neither median gains from failures that end a
/// flight early, nor from a policy's extra successes being the long ones).
pub fn paired_flight_times(
    mine: &[EpisodeRow],
    expert: &[EpisodeRow],
) -> (u64, Option<f64>, Option<f64>) {
    let theirs: std::collections::HashMap<u64, f64> = expert
        .iter()
        .filter(|r| r.success)
        .map(|r| (r.seed, r.flight_time_s))
        .collect();
    let (a, b): (Vec<f64>, Vec<f64>) = mine
        .iter()
        .filter(|r| r.success)
        .filter_map(|r| theirs.get(&r.seed).map(|&t| (r.flight_time_s, t)))
        .unzip();
    (
        a.len() as u64,
        output::percentiles(&a).median,
        output::percentiles(&b).median,
    )
}

impl EnvelopeRow {
    /// The cell of the row.
    pub fn cell(&self) -> Cell {
        Cell {
            wind_speed_m_s: self.wind_speed_m_s,
            wind_from_deg: self.wind_from_deg,
            gust_std_m_s: self.gust_std_m_s,
            latency_ms: self.latency_ms,
            eta_turn: self.eta_turn,
            latency_jitter_ms: self.latency_jitter_ms,
            wind_est_start_error_m_s: self.wind_est_start_error_m_s,
            wind_shift_m_s: self.wind_shift_m_s,
        }
    }
}

/// Flies the envelope; `progress` is told each (cell, policy) row as it is done.
pub fn run(
    c: &EnvelopeConfig,
    progress: impl FnMut(usize, usize, &EnvelopeRow),
) -> Result<Vec<EnvelopeRow>, EvalError> {
    run_calibrated(c, progress).map(|(rows, _)| rows)
}

/// Per policy (its name), the calibration of its releases' predicted P(hit).
pub type PolicyCalibration = Vec<(String, crate::odds::Calibration)>;

/// [`run`], and per policy the calibration of the predicted P(hit) over all its releases in
/// all cells ([`crate::odds::Calibration`]).
pub fn run_calibrated(
    c: &EnvelopeConfig,
    mut progress: impl FnMut(usize, usize, &EnvelopeRow),
) -> Result<(Vec<EnvelopeRow>, PolicyCalibration), EvalError> {
    let r_fine = c.preset.config().r_fine_m;
    let mut pairs: Vec<Vec<(f64, bool)>> = vec![Vec::new(); c.policies.len()];
    let cells = c.grid.cells();
    let total = cells.len() * c.policies.len();
    let mut rows = Vec::with_capacity(total);
    for (i, cell) in cells.iter().enumerate() {
        let lead_ms = c.release_lead.ms(auto_release_lead_ms(cell.latency_ms));
        let link = c.link_latency.setting(cell.latency_ms);
        let first = rows.len();
        let mut episodes: Vec<Vec<EpisodeRow>> = Vec::with_capacity(c.policies.len());
        for p in &c.policies {
            let e = evaluate(&EvalConfig {
                task: EvalTask::Mission,
                preset: c.preset,
                policy: p.source.clone(),
                episodes: c.episodes,
                seed_base: c.seed_base,
                link: None,
                threads: c.threads,
                tracks: 0,
                tangent_margin: TANGENT_MARGIN_TURN_RADII,
                sim: SimParams {
                    gust_fall: c.gust_fall,
                    sensors: c.sensors,
                    ..cell.sim()
                },
                release_lead_ms: lead_ms,
                link_latency: link,
                impact_model: c.impact_model,
                personality: Default::default(),
                min_hit_probability: c.min_hit_probability,
                max_passes: c.max_passes,
                drop_alt: c.drop_alt,
            })?;
            let s = &e.summary;
            let count = |o: Outcome| s.failures.get(&o).copied().unwrap_or(0);
            let named = count(Outcome::Timeout)
                + count(Outcome::Breach)
                + count(Outcome::Missed)
                + count(Outcome::OutOfArea)
                + count(Outcome::NoDrop);
            let failed: u64 = s.failures.values().sum();
            let real = s.real_impact_error_m.as_ref();
            let released: Vec<f64> = e
                .rows
                .iter()
                .filter_map(|r| r.real_impact_error_m)
                .collect();
            let row = EnvelopeRow {
                cell: i,
                wind_speed_m_s: cell.wind_speed_m_s,
                wind_from_deg: cell.wind_from_deg,
                gust_std_m_s: cell.gust_std_m_s,
                latency_ms: cell.latency_ms,
                eta_turn: cell.eta_turn,
                policy: p.name.clone(),
                episodes: s.episodes,
                seed_base: s.seed_base,
                success_rate: s.success_rate,
                success_ci_lo: s.success_ci95[0],
                success_ci_hi: s.success_ci95[1],
                real_impact_median_m: real.and_then(|p| p.median),
                real_impact_p90_m: real.and_then(|p| p.p90),
                flight_time_median_s: s.flight_time_s.median,
                flight_time_success_median_s: s.flight_time_success_s.median,
                timeouts: count(Outcome::Timeout),
                breaches: count(Outcome::Breach),
                missed: count(Outcome::Missed),
                out_of_area: count(Outcome::OutOfArea),
                other_failures: failed - named,
                release_lead_ms: lead_ms,
                link_latency_ms: s.companion.link_latency_ms.compensated,
                link_latency_setting: link.to_string(),
                link_latency_measured_ms: s.companion.link_latency_ms.measured_median,
                latency_jitter_ms: cell.latency_jitter_ms,
                wind_error_median_m_s: s.wind_error_at_release_m_s.and_then(|w| w.median),
                wind_error_p95_m_s: s.wind_error_at_release_m_s.and_then(|w| w.p95),
                sensors: c.sensors,
                wind_est_start_error_m_s: cell.wind_est_start_error_m_s,
                wind_shift_m_s: cell.wind_shift_m_s,
                real_impact_r95_m: s.real_impact_r95_m,
                no_drops: count(Outcome::NoDrop),
                releases: Some(released.len() as u64),
                release_hits: Some(released.iter().filter(|&&x| x <= r_fine).count() as u64),
                impact_model: c.impact_model,
                gust_fall: c.gust_fall,
                paired_missions: None,
                flight_time_paired_median_s: None,
                expert_flight_time_paired_median_s: None,
            };
            progress(rows.len() + 1, total, &row);
            rows.push(row);
            let k = episodes.len();
            pairs[k].extend(
                e.rows
                    .iter()
                    .filter_map(|r| Some((r.predicted_p_hit?, r.real_impact_error_m? <= r_fine))),
            );
            episodes.push(e.rows);
        }
        if let Some(x) = c.policies.iter().position(|p| p.name == "expert") {
            for (k, p) in c.policies.iter().enumerate() {
                if k != x {
                    let (n, mine, theirs) = paired_flight_times(&episodes[k], &episodes[x]);
                    let r = &mut rows[first + k];
                    debug_assert_eq!(r.policy, p.name);
                    r.paired_missions = Some(n);
                    r.flight_time_paired_median_s = mine;
                    r.expert_flight_time_paired_median_s = theirs;
                }
            }
        }
    }
    let cal = c
        .policies
        .iter()
        .zip(pairs)
        .map(|(p, v)| (p.name.clone(), crate::odds::Calibration::of(v)))
        .collect();
    Ok((rows, cal))
}

/// Writes `calibration.csv`: per policy and bin of predicted P(hit), the releases, the mean
/// prediction and the observed hit rate (through tmp + rename).
pub fn write_calibration(
    path: &Path,
    cal: &[(String, crate::odds::Calibration)],
) -> Result<(), String> {
    let mut t = String::from("policy,p_lo,p_hi,releases,predicted,observed\n");
    for (name, c) in cal {
        for b in &c.bins {
            t.push_str(&format!(
                "{name},{:.1},{:.1},{},{:.4},{:.4}\n",
                b.p_lo, b.p_hi, b.count, b.predicted, b.observed
            ));
        }
    }
    let tmp = path.with_extension("csv.tmp");
    std::fs::write(&tmp, t).map_err(|e| format!("cannot write {}: {e}", tmp.display()))?;
    std::fs::rename(&tmp, path).map_err(|e| format!("cannot write {}: {e}", path.display()))
}

/// The bar of issue 15 for a learned row against the expert's in the same cell: success >=
/// the expert's - 1 point and >= 0.97 where the expert reaches 0.98; median real impact
/// error <= max(2 x the expert's, R_fine / 10); the median flight time at or below the
/// expert's, on the missions both flew to success (not judged where there are none: each
/// one's own successes are a biased pair, see EXPERIMENTS). In a file written before the
/// paired columns: on each one's successful missions, not judged where there are none.
pub fn meets_bar(learned: &EnvelopeRow, expert: &EnvelopeRow, r_fine_m: f64) -> bool {
    let s_ok = learned.success_rate >= expert.success_rate - 0.01
        && (expert.success_rate < 0.98 || learned.success_rate >= 0.97);
    let i_ok = match (learned.real_impact_median_m, expert.real_impact_median_m) {
        (Some(l), Some(e)) => l <= (2.0 * e).max(r_fine_m / 10.0),
        (Some(l), None) => l <= r_fine_m / 10.0,
        (None, None) => true,
        (None, Some(_)) => false,
    };
    let times = if learned.paired_missions.is_some() {
        (
            learned.flight_time_paired_median_s,
            learned.expert_flight_time_paired_median_s,
        )
    } else {
        (
            learned.flight_time_success_median_s,
            expert.flight_time_success_median_s,
        )
    };
    let t_ok = match times {
        (Some(l), Some(e)) => l <= e,
        _ => true,
    };
    s_ok && i_ok && t_ok
}

/// Writes `envelope.csv` (through tmp + rename).
pub fn write_csv(path: &Path, rows: &[EnvelopeRow]) -> Result<(), String> {
    let mut w = csv::Writer::from_writer(Vec::new());
    for r in rows {
        w.serialize(r)
            .map_err(|e| format!("{}: {e}", path.display()))?;
    }
    let bytes = w
        .into_inner()
        .map_err(|e| format!("{}: {e}", path.display()))?;
    output::write_atomic(path, &bytes).map_err(|e| e.to_string())
}

/// Reads an `envelope.csv` back (`skydrop plot` and the README table).
pub fn read_csv(path: &Path) -> Result<Vec<EnvelopeRow>, String> {
    let mut r = csv::Reader::from_path(path).map_err(|e| format!("{}: {e}", path.display()))?;
    r.deserialize()
        .enumerate()
        .map(|(i, row)| row.map_err(|e| format!("{}:{}: {e}", path.display(), i + 2)))
        .collect()
}

/// The markdown's line on one per-cell companion setting, when any row flew it: `get` reads it
/// from a row, `auto` is its `auto` value in a row, `flag` its flag; `all_auto` and `fixed`
/// phrase it (`fixed` is given the ms).
fn setting_note(
    rows: &[EnvelopeRow],
    get: impl Fn(&EnvelopeRow) -> f64,
    auto: impl Fn(&EnvelopeRow) -> f64,
    flag: &str,
    all_auto: &str,
    fixed: impl Fn(f64) -> String,
) -> Option<String> {
    if rows.iter().all(|r| get(r) == 0.0) {
        return None;
    }
    if rows.iter().all(|r| (get(r) - auto(r)).abs() < 1e-9) {
        return Some(format!("{all_auto} (`{flag} auto`).\n"));
    }
    let first = get(&rows[0]);
    if rows.iter().all(|r| get(r) == first) {
        return Some(format!("{} (`{flag} {first}`).\n", fixed(first)));
    }
    Some(format!(
        "The companion's `{flag}` differs between cells (envelope.csv's `{}`).\n",
        flag.trim_start_matches('-').replace('-', "_")
    ))
}

/// The markdown's lines on the release lead and the compensated link latency, when any row
/// flew them.
fn companion_notes(rows: &[EnvelopeRow]) -> String {
    let lead = setting_note(
        rows,
        |r| r.release_lead_ms,
        |r| auto_release_lead_ms(r.latency_ms),
        "--release-lead-ms",
        "The companion releases twice each cell's latency early",
        |ms| format!("The companion releases {ms} ms early in every cell"),
    );
    let measured = (!rows.is_empty() && rows.iter().all(|r| r.link_latency_setting == "auto"))
        .then(|| {
            "The companion measures the link latency by TIMESYNC in every mission and \
             compensates what it measures (`--link-latency-ms auto`): envelope.csv's \
             `link_latency_measured_ms`.\n"
                .to_string()
        });
    let link = setting_note(
        rows,
        |r| r.link_latency_ms,
        |r| r.latency_ms,
        "--link-latency-ms",
        "The companion compensates each cell's latency: it decides, and times the release, \
         from the state predicted for when a command acts",
        |ms| format!("The companion compensates a {ms} ms link latency in every cell"),
    );
    let impact = match rows.first().map(|r| r.impact_model) {
        Some(m) if rows.iter().any(|r| r.impact_model != m) => Some(
            "The companion's `--impact-model` differs between cells (envelope.csv's \
             `impact_model`).\n"
                .to_string(),
        ),
        Some(ImpactModel::Live) => Some(
            "The impact predictor follows the vehicle: on every fix the newest WIND (the mean \
             wind and the gust of the moment) and the fall recomputed (`--impact-model live`).\n"
                .to_string(),
        ),
        Some(ImpactModel::LiveMean) => Some(format!(
            "The impact predictor follows the vehicle in the mean wind: on every fix the WIND \
             low-pass filtered ({:.0} s) and the fall recomputed (`--impact-model live-mean`).\n",
            crate::mdp::WIND_MEAN_TAU_S
        )),
        Some(ImpactModel::Estimated) => Some(
            "The impact predictor follows the vehicle in the companion's own mean-wind \
             estimate: a Kalman filter of the wind triangle (ground velocity, heading, airspeed, \
             the pitot scale and the heading lag found) fused with WIND, the wind's memory \
             300 s, 20 s while it shifts, and the fall recomputed (`--impact-model estimated`).\n"
                .to_string(),
        ),
        Some(ImpactModel::Cached) | None => None,
    };
    let fall = flag_note(
        rows,
        |r| r.gust_fall == GustFall::Evolving,
        "A released payload falls through the gust as it goes on (`--gust-fall evolving`), \
         not the release instant's gust held for the whole fall.\n",
        "`--gust-fall` differs between cells (envelope.csv's `gust_fall`).\n",
    );
    let link = measured.or(link);
    lead.into_iter()
        .chain(link)
        .chain(impact)
        .chain(fall)
        .collect()
}

/// The note of a setting that is on or off per row: `all` when every row has it on, `mixed`
/// when some do, none when no row does.
fn flag_note(
    rows: &[EnvelopeRow],
    on: impl Fn(&EnvelopeRow) -> bool,
    all: &str,
    mixed: &str,
) -> Option<String> {
    match rows.iter().filter(|r| on(r)).count() {
        0 => None,
        n if n == rows.len() => Some(all.to_string()),
        _ => Some(mixed.to_string()),
    }
}

fn fmt_cell(r: Option<&EnvelopeRow>) -> String {
    match r {
        Some(r) => {
            let mut e = format!(
                "{:.3} · {}",
                r.success_rate,
                r.real_impact_median_m
                    .map_or("-".to_string(), |m| format!("{m:.1} m"))
            );
            if let Some(r95) = r.real_impact_r95_m {
                e.push_str(&format!(" (R95 {r95:.1})"));
            }
            if let Some(t) = r.flight_time_success_median_s {
                e.push_str(&format!(" · {t:.1} s"));
            }
            e
        }
        None => "-".into(),
    }
}

/// `envelope.md`: per cell, each policy's success and median real impact error, and whether
/// the learned policy meets the bar against the expert there.
pub fn markdown(preset: Preset, r_fine_m: f64, rows: &[EnvelopeRow]) -> String {
    let mut policies: Vec<&str> = Vec::new();
    for r in rows {
        if !policies.contains(&r.policy.as_str()) {
            policies.push(&r.policy);
        }
    }
    let ncell = rows.iter().map(|r| r.cell + 1).max().unwrap_or(0);
    let (episodes, seed) = rows.first().map_or((0, 0), |r| (r.episodes, r.seed_base));
    let find = |cell: usize, p: &str| rows.iter().find(|r| r.cell == cell && r.policy == p);
    let bar = policies.contains(&"learned") && policies.contains(&"expert");
    let mut t = format!(
        "Full missions, preset {preset}, {episodes} per cell and policy (seeds {seed}..{}), \
         the same seeds in every cell. Each entry: success rate · median real impact error \
         (CEP50; R95: the radius 95 % land within) · median flight time of the successful \
         missions.\n",
        seed + episodes.saturating_sub(1)
    );
    t.push_str(&companion_notes(rows));
    if bar {
        t.push_str(&format!(
            "`bar`: learned success >= expert - 0.01 (and >= 0.97 where the expert reaches \
             0.98), learned median impact <= max(2 x expert, R_fine / 10 = {:.1} m), and \
             learned median flight time <= expert's on the missions both delivered \
             (`both delivered`: how many, learned / expert median flight time; not judged \
             where none).\n",
            r_fine_m / 10.0
        ));
    }
    t.push('\n');
    // The WIND start error and the wind shift get columns when some cell has them.
    let starts = rows.iter().any(|r| r.wind_est_start_error_m_s.is_some());
    let shifts = rows.iter().any(|r| r.wind_shift_m_s > 0.0);
    t.push_str("| wind m/s | gust m/s | latency ms | eta_turn |");
    if starts {
        t.push_str(" WIND start error m/s |");
    }
    if shifts {
        t.push_str(" wind shift m/s |");
    }
    for p in &policies {
        t.push_str(&format!(" {p} |"));
    }
    if bar {
        t.push_str(" both delivered | bar |");
    }
    t.push_str("\n|---|---|---|---|");
    for on in [starts, shifts] {
        if on {
            t.push_str("---|");
        }
    }
    for _ in &policies {
        t.push_str("---|");
    }
    if bar {
        t.push_str("---|---|");
    }
    t.push('\n');
    let mut met = 0;
    for cell in 0..ncell {
        let Some(c) = rows.iter().find(|r| r.cell == cell).map(|r| r.cell()) else {
            continue;
        };
        // A jittered latency reads `150+40` (the delay drawn in [150, 190] ms).
        let latency = if c.latency_jitter_ms > 0.0 {
            format!("{}+{}", c.latency_ms, c.latency_jitter_ms)
        } else {
            c.latency_ms.to_string()
        };
        t.push_str(&format!(
            "| {} | {} | {} | {} |",
            c.wind_label(),
            c.gust_std_m_s,
            latency,
            c.eta_turn
        ));
        if starts {
            let e = c.wind_est_start_error_m_s;
            t.push_str(&format!(
                " {} |",
                e.map_or("-".to_string(), |e| e.to_string())
            ));
        }
        if shifts {
            t.push_str(&format!(" {} |", c.wind_shift_m_s));
        }
        for p in &policies {
            t.push_str(&format!(" {} |", fmt_cell(find(cell, p))));
        }
        if bar {
            let paired = find(cell, "learned").and_then(|l| {
                let n = l.paired_missions?;
                Some(
                    match (
                        l.flight_time_paired_median_s,
                        l.expert_flight_time_paired_median_s,
                    ) {
                        (Some(a), Some(b)) => format!("{n} · {a:.1} / {b:.1} s"),
                        _ => n.to_string(),
                    },
                )
            });
            t.push_str(&format!(" {} |", paired.as_deref().unwrap_or("-")));
            let ok = match (find(cell, "learned"), find(cell, "expert")) {
                (Some(l), Some(e)) => meets_bar(l, e, r_fine_m),
                _ => false,
            };
            met += ok as usize;
            t.push_str(if ok { " yes |" } else { " no |" });
        }
        t.push('\n');
    }
    t.push('\n');
    for p in &policies {
        let mine: Vec<&EnvelopeRow> = rows.iter().filter(|r| r.policy == *p).collect();
        let worst = mine
            .iter()
            .min_by(|a, b| a.success_rate.total_cmp(&b.success_rate));
        if let Some(w) = worst {
            t.push_str(&format!(
                "- {p}: lowest success {:.3} ({}, {}).\n",
                w.success_rate,
                w.cell().wind_label(),
                w.cell().rest_label()
            ));
        }
    }
    if bar {
        t.push_str(&format!(
            "- learned meets the bar in {met} of {ncell} cells.\n"
        ));
    }
    t
}

/// The outputs of an envelope run in `dir`: `envelope.csv`, `envelope.md`, `envelope.png`.
pub fn write_outputs(
    dir: &Path,
    preset: Preset,
    rows: &[EnvelopeRow],
) -> Result<Vec<PathBuf>, String> {
    std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    let csv = dir.join("envelope.csv");
    write_csv(&csv, rows)?;
    let md = dir.join("envelope.md");
    let r_fine = preset.config().r_fine_m;
    output::write_atomic(&md, markdown(preset, r_fine, rows).as_bytes())
        .map_err(|e| e.to_string())?;
    let png = dir.join("envelope.png");
    output::plot_envelope(&png, &format!("{preset} envelope"), rows).map_err(|e| e.to_string())?;
    Ok(vec![csv, md, png])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_calm_wind_is_one_cell_and_the_order_is_documented() {
        let g = Grid::default_for(Preset::Small);
        let cells = g.cells();
        assert_eq!(cells.len(), 72);
        assert_eq!(cells[0].wind_label(), "calm");
        assert_eq!(cells[1].wind_label(), "4 from 0");
        assert_eq!(cells[0].rest_label(), "gust 0, 0 ms, eta 0.6");
        assert_eq!(
            cells.last().map(|c| c.rest_label()).as_deref(),
            Some("gust 1, 150 ms, eta 1")
        );
        // A wind from the north blows to the south.
        let w = cells[1].sim().wind_ne_m_s;
        assert!((w[0] + 4.0).abs() < 1e-9 && w[1].abs() < 1e-9, "{w:?}");
    }

    #[test]
    fn the_wind_estimate_start_and_the_shift_are_axes() {
        // A grid file written before the axes: one cell per old cell, the model's own start,
        // no shift.
        let old: Grid = toml::from_str(
            "wind_speed_m_s = [8]\nwind_from_deg = [270]\ngust_std_m_s = [0]\n\
             latency_ms = [0]\neta_turn = [1]\n",
        )
        .expect("parse");
        assert_eq!(old.cells().len(), 1);
        let c = old.cells()[0];
        assert_eq!((c.wind_est_start_error_m_s, c.wind_shift_m_s), (None, 0.0));
        assert_eq!(
            c.sim().wind_est_start_ne_m_s,
            SimParams::default().wind_est_start_ne_m_s
        );
        assert_eq!(c.sim().wind_shift_ne_m_s, None);
        // 8 m/s from 270 blows east (0, 8): a start 3 m/s short along it is (0, 5), a 4 m/s
        // shift clockwise at right angles moves the mean to (-4, 8).
        let g = Grid {
            wind_est_start_error_m_s: vec![0.0, 3.0],
            wind_shift_m_s: vec![0.0, 4.0],
            ..old
        };
        let cells = g.cells();
        assert_eq!(cells.len(), 4);
        let c = cells[3];
        assert_eq!(
            (c.wind_est_start_error_m_s, c.wind_shift_m_s),
            (Some(3.0), 4.0)
        );
        let sim = c.sim();
        let s = sim.wind_est_start_ne_m_s;
        assert!(s[0].abs() < 1e-9 && (s[1] - 5.0).abs() < 1e-9, "{s:?}");
        let w = sim.wind_shift_ne_m_s.expect("a shift");
        assert!(
            (w[0] + 4.0).abs() < 1e-9 && (w[1] - 8.0).abs() < 1e-9,
            "{w:?}"
        );
        assert_eq!(
            c.rest_label(),
            "gust 0, 0 ms, eta 1, WIND starts 3 off, shift 4"
        );
        // A start error of 0 is a WIND right from the start.
        assert_eq!(
            cells[0].sim().wind_est_start_ne_m_s,
            cells[0].sim().wind_ne_m_s
        );
        // The rows carry them, the markdown shows them, a bad value names its field.
        let mut r = row("learned", 1.0, Some(0.5));
        r.wind_est_start_error_m_s = Some(3.0);
        r.wind_shift_m_s = 4.0;
        let md = markdown(Preset::Small, 10.0, std::slice::from_ref(&r));
        assert!(
            md.contains("| WIND start error m/s | wind shift m/s |"),
            "{md}"
        );
        assert!(md.contains("| 3 | 4 |"), "{md}");
        let mut bad = g.clone();
        bad.wind_shift_m_s = vec![-1.0];
        assert!(bad.check().unwrap_err().contains("wind_shift_m_s"));
        bad.wind_shift_m_s = vec![];
        assert!(bad.check().unwrap_err().contains("wind_shift_m_s"));
        let mut bad = g;
        bad.wind_est_start_error_m_s = vec![f64::NAN];
        assert!(bad
            .check()
            .unwrap_err()
            .contains("wind_est_start_error_m_s"));
    }

    #[test]
    fn bad_grids_name_the_field() {
        let mut g = Grid::default_for(Preset::Paper);
        g.latency_ms.clear();
        assert!(g.check().unwrap_err().contains("latency_ms"));
        let mut g = Grid::default_for(Preset::Paper);
        g.eta_turn.push(f64::NAN);
        assert!(g.check().unwrap_err().contains("eta_turn"));
        let dir = tempfile::tempdir().expect("tmp");
        let p = dir.path().join("g.toml");
        std::fs::write(
            &p,
            "wind_speed_m_s = [0]\nwind_from_deg = [0]\ngust_std_m_s = [0]\neta_turn = [1]\n",
        )
        .expect("write");
        assert!(Grid::load(&p).unwrap_err().contains("latency_ms"));
        std::fs::write(&p, "wind_speed_m_s = [0]\nwind_from_deg = [0]\ngust_std_m_s = [0]\nlatency_ms = [0]\neta_turn = [1]\nwindspeed = [3]\n").expect("write");
        assert!(Grid::load(&p).unwrap_err().contains("windspeed"));
    }

    fn row(policy: &str, success: f64, impact: Option<f64>) -> EnvelopeRow {
        EnvelopeRow {
            cell: 0,
            wind_speed_m_s: 0.0,
            wind_from_deg: 0.0,
            gust_std_m_s: 0.0,
            latency_ms: 0.0,
            eta_turn: 1.0,
            policy: policy.into(),
            episodes: 100,
            seed_base: 7_000_000,
            success_rate: success,
            success_ci_lo: 0.0,
            success_ci_hi: 1.0,
            real_impact_median_m: impact,
            real_impact_p90_m: impact,
            flight_time_median_s: Some(100.0),
            flight_time_success_median_s: Some(100.0),
            paired_missions: None,
            flight_time_paired_median_s: None,
            expert_flight_time_paired_median_s: None,
            timeouts: 0,
            breaches: 0,
            missed: 0,
            out_of_area: 0,
            other_failures: 0,
            release_lead_ms: 0.0,
            link_latency_ms: 0.0,
            link_latency_setting: String::new(),
            link_latency_measured_ms: None,
            latency_jitter_ms: 0.0,
            wind_error_median_m_s: None,
            wind_error_p95_m_s: None,
            sensors: Default::default(),
            wind_est_start_error_m_s: None,
            wind_shift_m_s: 0.0,
            real_impact_r95_m: None,
            no_drops: 0,
            releases: None,
            release_hits: None,
            impact_model: ImpactModel::Cached,
            gust_fall: GustFall::Held,
        }
    }

    #[test]
    fn the_release_lead_is_fixed_or_twice_the_latency() {
        assert_eq!(CellMs::parse("auto"), Ok(CellMs::Auto));
        assert_eq!(CellMs::parse("AUTO"), Ok(CellMs::Auto));
        assert_eq!(CellMs::parse("120"), Ok(CellMs::Fixed(120.0)));
        for bad in ["", "-5", "1.5", "soon"] {
            let e = CellMs::parse(bad).unwrap_err();
            assert!(e.contains("auto") && e.contains(bad), "{e}");
        }
        assert_eq!(CellMs::Auto.ms(300.0), 300.0);
        assert_eq!(CellMs::Fixed(40.0).ms(300.0), 40.0);
        // The markdown says which lead flew.
        let mut a = row("learned", 1.0, Some(0.5));
        a.latency_ms = 150.0;
        // Twice the latency flown: 150 ms runs as 8 steps of 20 ms.
        assert_eq!(auto_release_lead_ms(150.0), 320.0);
        assert_eq!(auto_release_lead_ms(100.0), 200.0);
        assert_eq!(auto_release_lead_ms(0.0), 0.0);
        a.release_lead_ms = 320.0;
        assert!(markdown(Preset::Small, 10.0, std::slice::from_ref(&a))
            .contains("twice each cell's latency early (`--release-lead-ms auto`)"));
        a.release_lead_ms = 40.0;
        assert!(markdown(Preset::Small, 10.0, std::slice::from_ref(&a))
            .contains("40 ms early in every cell"));
        assert!(!markdown(Preset::Small, 10.0, &[row("learned", 1.0, None)]).contains("early"));
        // And which link latency it compensated.
        a.link_latency_ms = 150.0;
        let md = markdown(Preset::Small, 10.0, std::slice::from_ref(&a));
        assert!(md.contains("40 ms early") && md.contains("compensates each cell's latency"));
        assert!(md.contains("(`--link-latency-ms auto`)"), "{md}");
        a.link_latency_ms = 100.0;
        assert!(markdown(Preset::Small, 10.0, std::slice::from_ref(&a))
            .contains("a 100 ms link latency in every cell (`--link-latency-ms 100`)"));
        let mut b = a.clone();
        b.link_latency_ms = 60.0;
        assert!(
            markdown(Preset::Small, 10.0, &[a.clone(), b.clone()]).contains(
                "`--link-latency-ms` differs between cells (envelope.csv's `link_latency_ms`)"
            )
        );
        // And which impact predictor.
        assert!(!markdown(Preset::Small, 10.0, std::slice::from_ref(&a)).contains("impact-model"));
        a.impact_model = ImpactModel::Live;
        assert!(markdown(Preset::Small, 10.0, std::slice::from_ref(&a))
            .contains("(`--impact-model live`)"));
        assert!(markdown(Preset::Small, 10.0, &[a.clone(), b])
            .contains("`--impact-model` differs between cells"));
        a.impact_model = ImpactModel::LiveMean;
        assert!(markdown(Preset::Small, 10.0, std::slice::from_ref(&a))
            .contains("filtered (600 s) and the fall recomputed (`--impact-model live-mean`)"));
    }

    #[test]
    fn a_csv_written_before_the_release_lead_reads_as_no_lead() {
        let dir = tempfile::tempdir().expect("tmp");
        let p = dir.path().join("envelope.csv");
        // Empty where a missing column reads as empty, so every stage reads back the same.
        let mut rows = vec![row("expert", 1.0, Some(0.25))];
        rows[0].flight_time_success_median_s = None;
        write_csv(&p, &rows).expect("write");
        let text = std::fs::read_to_string(&p).expect("read");
        // Without the paired and the success flight time columns, then the impact model, the
        // link latency and the release lead columns too.
        let mut old = text.clone();
        for gone in [
            "release_hits",
            "releases",
            "no_drops",
            "real_impact_r95_m",
            "wind_shift_m_s",
            "wind_est_start_error_m_s",
            "sensors",
            "wind_error_p95_m_s",
            "wind_error_median_m_s",
            "latency_jitter_ms",
            "link_latency_measured_ms",
            "link_latency_setting",
            "gust_fall",
            "expert_flight_time_paired_median_s",
            "flight_time_paired_median_s",
            "paired_missions",
            "flight_time_success_median_s",
            "impact_model",
            "link_latency_ms",
            "release_lead_ms",
        ] {
            old = old
                .lines()
                .map(|l| l.rsplit_once(',').expect("a comma").0.to_string() + "\n")
                .collect();
            assert!(old.starts_with("cell,") && !old.contains(gone), "{old}");
            std::fs::write(&p, &old).expect("write");
            assert_eq!(read_csv(&p).expect("read"), rows);
        }
    }

    #[test]
    fn the_bar_is_success_within_a_point_and_an_aim_twice_the_experts() {
        let e = row("expert", 0.99, Some(0.5));
        // R_fine 10 m: the impact allowance is max(1.0, 1.0) m.
        assert!(meets_bar(&row("learned", 0.98, Some(0.9)), &e, 10.0));
        assert!(!meets_bar(&row("learned", 0.979, Some(0.9)), &e, 10.0));
        assert!(!meets_bar(&row("learned", 1.0, Some(1.1)), &e, 10.0));
        // Where the expert is at 0.98 or more, 0.97 is the floor.
        let e2 = row("expert", 0.975, Some(3.0));
        assert!(meets_bar(&row("learned", 0.966, Some(6.0)), &e2, 10.0));
        let md = markdown(
            Preset::Small,
            10.0,
            &[row("learned", 0.98, Some(0.9)), e.clone()],
        );
        assert!(
            md.contains(
                "| calm | 0 | 0 | 1 | 0.980 · 0.9 m · 100.0 s | 0.990 · 0.5 m · 100.0 s | - | yes |"
            ),
            "{md}"
        );
        assert!(md.contains("learned meets the bar in 1 of 1 cells"));
        // Slower to deliver than the expert misses it; without the column it is not judged.
        let mut slow = row("learned", 1.0, Some(0.4));
        slow.flight_time_success_median_s = Some(100.5);
        assert!(!meets_bar(&slow, &e, 10.0));
        slow.flight_time_success_median_s = None;
        assert!(meets_bar(&slow, &e, 10.0));
        // Faster overall because its failures end early is not faster to deliver.
        slow.flight_time_success_median_s = Some(101.0);
        slow.flight_time_median_s = Some(90.0);
        assert!(!meets_bar(&slow, &e, 10.0));
        // The missions both delivered decide where they are known: slower on its own
        // successes (its extra ones the long ones) but faster on the same missions meets it.
        slow.paired_missions = Some(95);
        slow.flight_time_paired_median_s = Some(99.0);
        slow.expert_flight_time_paired_median_s = Some(99.5);
        assert!(meets_bar(&slow, &e, 10.0));
        slow.flight_time_paired_median_s = Some(99.6);
        assert!(!meets_bar(&slow, &e, 10.0));
        let md = markdown(Preset::Small, 10.0, &[slow.clone(), e.clone()]);
        assert!(md.contains("| 95 · 99.6 / 99.5 s | no |"), "{md}");
        // No mission both delivered: flight time is not judged, not judged on each one's own
        // successes either (slower there, it still meets the bar).
        slow.paired_missions = Some(0);
        slow.flight_time_paired_median_s = None;
        slow.expert_flight_time_paired_median_s = None;
        assert!(meets_bar(&slow, &e, 10.0));
        let md = markdown(Preset::Small, 10.0, &[slow, e.clone()]);
        assert!(md.contains("| 0 | yes |"), "{md}");
    }

    fn ep(seed: u64, success: bool, t: f64) -> EpisodeRow {
        EpisodeRow {
            episode: seed,
            seed,
            outcome: if success {
                Outcome::Success
            } else {
                Outcome::Breach
            },
            success,
            steps: 1,
            flight_time_s: t,
            predicted_impact_error_m: None,
            real_impact_error_m: None,
            min_threat_edge_m: f64::INFINITY,
            release_n_m: None,
            release_e_m: None,
            release_alt_m: None,
            release_vn_m_s: None,
            release_ve_m_s: None,
            release_nz: None,
            release_wind_n_m_s: None,
            release_wind_e_m_s: None,
            real_impact_n_m: None,
            real_impact_e_m: None,
            fall_time_s: None,
            latency_measured_median_ms: None,
            latency_measured_p95_ms: None,
            latency_compensated_ms: 0.0,
            wind_error_at_release_m_s: None,
            predicted_p_hit: None,
            predicted_cep50_m: None,
            passes: 1,
        }
    }

    #[test]
    fn paired_flight_times_take_the_missions_both_delivered() {
        // Seed 1: only the learned delivers (a long flight); seed 3: only the expert (its
        // breach-free but slow one); seeds 0, 2, 4 both: learned 100, 102, 104 against 110,
        // 108, 112.
        let mine = [
            ep(0, true, 100.0),
            ep(1, true, 300.0),
            ep(2, true, 102.0),
            ep(3, false, 20.0),
            ep(4, true, 104.0),
        ];
        let theirs = [
            ep(4, true, 112.0),
            ep(3, true, 250.0),
            ep(2, true, 108.0),
            ep(1, false, 30.0),
            ep(0, true, 110.0),
        ];
        assert_eq!(
            paired_flight_times(&mine, &theirs),
            (3, Some(102.0), Some(110.0))
        );
        assert_eq!(paired_flight_times(&mine, &[]), (0, None, None));
    }

    #[test]
    fn the_csv_round_trips() {
        let dir = tempfile::tempdir().expect("tmp");
        let p = dir.path().join("envelope.csv");
        let mut rows = vec![row("learned", 0.5, None), row("expert", 1.0, Some(0.25))];
        rows[0].paired_missions = Some(3);
        rows[0].flight_time_paired_median_s = Some(102.0);
        rows[0].expert_flight_time_paired_median_s = Some(110.0);
        rows[0].impact_model = ImpactModel::LiveMean;
        rows[1].impact_model = ImpactModel::Live;
        write_csv(&p, &rows).expect("write");
        let text = std::fs::read_to_string(&p).expect("read");
        assert!(
            text.contains(",live-mean,") && text.contains(",live,"),
            "{text}"
        );
        assert_eq!(read_csv(&p).expect("read"), rows);
    }
}
