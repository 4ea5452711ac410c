//! The result files of docs/design.md "Commands and files": `result.json` of `fly`/`demo`
//! ([`FlightResult`]), the `eval --json` summary ([`EvalSummary`]) and `episodes.csv`
//! ([`EpisodeRow`], [`EpisodeCsvWriter`]).
//!
//! Field names are the contract: scripts and CI read these files, so the serde names here are
//! exactly docs/design.md's and the tests check them key by key. Optional values are written as
//! JSON `null` (never omitted) so that every key is always present, except
//! `real_impact_error_m`, which the summary only has for the `mission` task. JSON is written
//! atomically (temporary file + rename) so a reader never sees half a file. The statistics
//! (Wilson interval, numpy-style percentiles) are small pure functions, tested against values
//! computed by hand.

use std::collections::BTreeMap;
use std::fmt;
use std::fs::{self, File};
use std::io::{self, BufWriter, Read, Write};
use std::path::{Path, PathBuf};

use serde::{Deserialize, Deserializer, Serialize};
use sha2::{Digest, Sha256};
use skydrop_sitl::preset::Preset;

/// Why a result file could not be written.
#[derive(Debug, thiserror::Error)]
pub enum OutputError {
    /// Creating, writing or renaming the file failed.
    #[error("{path}: {source}")]
    Io {
        /// The file concerned.
        path: PathBuf,
        /// The underlying error.
        source: io::Error,
    },
    /// Serialising to JSON failed.
    #[error("{path}: encoding JSON: {source}")]
    Json {
        /// The file concerned.
        path: PathBuf,
        /// The underlying error.
        source: serde_json::Error,
    },
}

fn io_err(path: &Path) -> impl FnOnce(io::Error) -> OutputError + '_ {
    move |source| OutputError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// How a flight or an evaluation episode ended (`outcome` in `result.json`, the keys of
/// `failures` and the `outcome` column of `episodes.csv`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Outcome {
    /// Released, no breach, impact error within R_fine.
    Success,
    /// Entered a no-fly zone.
    Breach,
    /// Left the mission area.
    OutOfArea,
    /// Aiming failed: released outside R_fine, or flew beyond e_max of the target.
    Missed,
    /// Ran out of steps (a truncated episode counts as a failure).
    Timeout,
    /// The telemetry link went silent.
    LinkLost,
    /// The pilot or GCS took the vehicle out of GUIDED.
    PilotOverride,
    /// Stopped for any other reason (ctrl-c, a refused command).
    Aborted,
    /// The vehicle never ACCEPTED the release command (no answer, DENIED, FAILED,
    /// UNSUPPORTED) while the release was still useful.
    ReleaseFailed,
    /// The companion kept the payload: at the release the predicted P(hit) was below
    /// `--min-hit-probability` (result.json's `release_odds` says what it was).
    NoDrop,
}

impl Outcome {
    /// The contract's spelling, as serialised.
    pub fn as_str(self) -> &'static str {
        match self {
            Outcome::Success => "success",
            Outcome::Breach => "breach",
            Outcome::OutOfArea => "out_of_area",
            Outcome::Missed => "missed",
            Outcome::Timeout => "timeout",
            Outcome::LinkLost => "link_lost",
            Outcome::PilotOverride => "pilot_override",
            Outcome::Aborted => "aborted",
            Outcome::ReleaseFailed => "release_failed",
            Outcome::NoDrop => "no_drop",
        }
    }
}

impl fmt::Display for Outcome {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// Where `impact_error_m` came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ImpactSource {
    /// The vehicle reported the impact (NAMED_VALUE_FLOAT `IMPACT_ERR`).
    Vehicle,
    /// No report arrived: the companion's prediction at release.
    Predicted,
}

/// Which policy flew.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PolicyKind {
    /// A trained actor loaded from a safetensors file.
    Model,
    /// The hand-written expert controller.
    Expert,
    /// The hand-written tangent guide (with the expert's aiming).
    Tangent,
}

impl PolicyKind {
    /// Lower-case name, as in result.json and eval.json.
    pub fn name(self) -> &'static str {
        match self {
            PolicyKind::Model => "model",
            PolicyKind::Expert => "expert",
            PolicyKind::Tangent => "tangent",
        }
    }
}

/// The release point (`release` in `result.json`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Release {
    /// Latitude of the vehicle at release, degrees WGS84: where a GCS would put a pin.
    pub lat: f64,
    /// Longitude at release, degrees WGS84.
    pub lon: f64,
    /// Altitude above home at release, m: with the groundspeed it fixes the fall.
    pub alt_m: f64,
    /// Groundspeed at release, m/s.
    pub groundspeed_m_s: f64,
    /// Flight time at release, s since the policy took control.
    pub time_s: f64,
    /// Metres north of home at release (the companion's local frame): with the velocity and
    /// `alt_m` the whole release state, so the fall can be judged afterwards with any wind
    /// (against an autopilot that does not simulate the payload, such as ArduPlane SITL).
    #[serde(default)]
    pub n_m: f64,
    /// Metres east of home at release.
    #[serde(default)]
    pub e_m: f64,
    /// Ground velocity north at release, m/s.
    #[serde(default)]
    pub vn_m_s: f64,
    /// Ground velocity east at release, m/s.
    #[serde(default)]
    pub ve_m_s: f64,
    /// Ground velocity down at release, m/s (GLOBAL_POSITION_INT vz of the newest fix).
    #[serde(default)]
    pub vd_m_s: f64,
    /// Load factor at release, tan(roll) of the newest ATTITUDE (positive turning right).
    #[serde(default)]
    pub nz: f64,
    /// Wind the vehicle reported last before the release (WIND, gust included), blowing
    /// north, m/s (0 from an autopilot that sends no WIND).
    #[serde(default)]
    pub wind_n_m_s: f64,
    /// The reported wind, blowing east, m/s.
    #[serde(default)]
    pub wind_e_m_s: f64,
    /// The impact distribution predicted for this release (the contract's
    /// `release.predicted`; result.json's `release_odds` has the rest): null in files written
    /// before it.
    #[serde(default)]
    pub predicted: Option<ReleasePredicted>,
}

/// result.json's `release.predicted`: the odds of the release ([`crate::odds::DropOdds`]).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ReleasePredicted {
    /// Radius about the target holding half the impacts, m.
    pub cep50_m: f64,
    /// Radius holding 95 % of them, m.
    pub r95_m: f64,
    /// Probability of landing within R_fine.
    pub p_hit: f64,
    /// Mean impact point minus the target, north, m.
    pub offset_n_m: f64,
    /// Mean impact point minus the target, east, m.
    pub offset_e_m: f64,
}

impl From<crate::odds::DropOdds> for ReleasePredicted {
    fn from(o: crate::odds::DropOdds) -> Self {
        Self {
            cep50_m: o.cep50_m,
            r95_m: o.r95_m,
            p_hit: o.p_hit,
            offset_n_m: o.mean_offset_n_m,
            offset_e_m: o.mean_offset_e_m,
        }
    }
}

/// `result.json` of `fly` and `demo`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FlightResult {
    /// How the flight ended.
    pub outcome: Outcome,
    /// Released, no breach, and impact error <= R_fine: the one bit CI checks.
    pub success: bool,
    /// The best known impact error, m (the vehicle's report, else the prediction; null when
    /// not released).
    pub impact_error_m: Option<f64>,
    /// Which of the two `impact_error_m` is, so a predicted number is never mistaken for a
    /// measured one.
    pub impact_error_source: ImpactSource,
    /// The companion's predicted impact error at release, m (null when not released).
    pub predicted_impact_error_m: Option<f64>,
    /// The error the vehicle reported at ground contact, m (null if none arrived).
    pub reported_impact_error_m: Option<f64>,
    /// The preset the policy was flown with.
    pub preset: Preset,
    /// Trained model or expert.
    pub policy: PolicyKind,
    /// Path of the model flown (null for the expert).
    pub model: Option<String>,
    /// Scenario seed (demo; null for `fly`, whose scenario is the vehicle's).
    pub seed: Option<u64>,
    /// Time from taking control to the end of the flight, s.
    pub flight_time_s: f64,
    /// Where and how the payload was released (null if not released).
    pub release: Option<Release>,
    /// Closest approach to any threat's edge over the flight, m (negative inside one): the
    /// safety margin actually flown. Written as null, and read back as infinity, when there
    /// were no threats.
    #[serde(deserialize_with = "null_as_infinity")]
    pub min_threat_edge_m: f64,
    /// The impact predictor the companion flew with (`--impact-model`: `cached`, `live` or
    /// `live-mean`). Read as `cached` from a file written before the key existed.
    #[serde(default)]
    pub impact_model: crate::env::ImpactModel,
    /// The link latency: the setting (`--link-latency-ms auto|MS`), what TIMESYNC measured
    /// (one way: median, p95, samples) and what was compensated at the end, ms. A file written
    /// before it was measured holds the fixed ms it compensated (read as such; absent: 0).
    #[serde(default)]
    pub link_latency_ms: crate::latency::LatencyReport,
    /// The release lead (`--release-lead-ms`), ms.
    #[serde(default)]
    pub release_lead_ms: u32,
    /// The companion's own wind estimate at the end (the release, or the last fix): `n`, `e`
    /// (where the air moves to, m/s), `std_m_s` (1 sigma per axis), `airspeed_scale` (true /
    /// reported airspeed), `yaw_lag_s` (the heading's lag in turns); null when it had none,
    /// and in files written before it.
    #[serde(default)]
    pub wind_estimate: Option<WindEstimateOut>,
    /// The odds the companion predicted at the release ([`crate::odds`]): `p_hit`,
    /// `cep50_m`, `r95_m`, the mean offset and spread, the gust it estimated; null without a
    /// release, and in files written before it.
    #[serde(default)]
    pub release_odds: Option<crate::odds::DropOdds>,
    /// Every pass over the drop zone that came to a release decision, in order: its number,
    /// whether the payload was released on it and the odds predicted there
    /// (`--min-hit-probability` declines below its threshold; `--max-passes` bounds them);
    /// empty without a release decision, and in files written before it.
    #[serde(default)]
    pub passes: Vec<PassOut>,
    /// The drop height (`--drop-alt-min-m` / `--drop-alt-max-m`, the mission file's
    /// `drop_alt_min_m` / `drop_alt_max_m`): `min_m`, `max_m` (above home) and `chosen_m`,
    /// the height with the best predicted odds that the vehicle was sent to; null without a
    /// range, and in files written before it.
    #[serde(default)]
    pub drop_height: Option<DropHeightOut>,
}

/// result.json's `drop_height`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct DropHeightOut {
    /// The lowest height allowed, m above home.
    pub min_m: f64,
    /// The highest height allowed, m above home.
    pub max_m: f64,
    /// The height chosen, m above home (null: none chosen before the flight ended).
    pub chosen_m: Option<f64>,
}

/// One pass of result.json's `passes`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PassOut {
    /// The pass, from 1.
    pub pass: u32,
    /// The payload was released on it.
    pub released: bool,
    /// The predicted P(hit) (within R_fine) of the release (declined: as decided on).
    pub p_hit: f64,
    /// Its predicted CEP50, m.
    pub cep50_m: f64,
    /// Its predicted R95, m.
    pub r95_m: f64,
}

impl PassOut {
    /// Pass `pass`'s record from its odds.
    pub fn new(pass: u32, released: bool, o: &crate::odds::DropOdds) -> Self {
        Self {
            pass,
            released,
            p_hit: o.p_hit,
            cep50_m: o.cep50_m,
            r95_m: o.r95_m,
        }
    }
}

/// result.json's `wind_estimate`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct WindEstimateOut {
    /// Wind north, m/s (where the air moves to).
    pub n: f64,
    /// Wind east, m/s.
    pub e: f64,
    /// 1-sigma uncertainty per axis, m/s.
    pub std_m_s: f64,
    /// The pitot's scale found (true / reported airspeed).
    pub airspeed_scale: f64,
    /// How long the heading was found to lag the velocity in turns, s (0 in files written
    /// before it).
    #[serde(default)]
    pub yaw_lag_s: f64,
}

impl From<crate::wind::WindEstimate> for WindEstimateOut {
    fn from(w: crate::wind::WindEstimate) -> Self {
        Self {
            n: w.wind_ne[0] + 0.0,
            e: w.wind_ne[1] + 0.0,
            std_m_s: w.std_m_s,
            airspeed_scale: w.airspeed_scale,
            yaw_lag_s: w.yaw_lag_s,
        }
    }
}

/// serde_json writes non-finite floats as `null`; read that back as +infinity.
fn null_as_infinity<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::INFINITY))
}

impl FlightResult {
    /// Writes `result.json` atomically.
    pub fn write_json(&self, path: &Path) -> Result<(), OutputError> {
        write_json_atomic(path, self)
    }
}

/// Median and 95th percentile of a sample (null when empty).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct MedianP95 {
    /// 50th percentile.
    pub median: Option<f64>,
    /// 95th percentile.
    pub p95: Option<f64>,
}

impl MedianP95 {
    /// Of `values` (NaN skipped).
    pub fn of(values: &[f64]) -> Self {
        let mut v: Vec<f64> = values.iter().copied().filter(|x| !x.is_nan()).collect();
        v.sort_by(f64::total_cmp);
        Self {
            median: quantile_sorted(&v, 0.5),
            p95: quantile_sorted(&v, 0.95),
        }
    }
}

/// eval JSON's `real_impact_error_m`: median and p90 of the real impact errors, with their
/// CEP50 and R95 (the radii half and 95 % of the impacts land within; the same as the
/// top-level `real_impact_cep50_m` / `real_impact_r95_m`; null in files written before).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct RealImpactStats {
    /// 50th percentile.
    pub median: Option<f64>,
    /// 90th percentile.
    pub p90: Option<f64>,
    /// CEP50, m.
    #[serde(default)]
    pub cep50: Option<f64>,
    /// R95, m.
    #[serde(default)]
    pub r95: Option<f64>,
}

/// Median and 90th percentile of a sample (null when the sample is empty).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Percentiles {
    /// 50th percentile.
    pub median: Option<f64>,
    /// 90th percentile: the tail a user plans for.
    pub p90: Option<f64>,
}

/// Median and p90 of `values`, interpolated linearly as numpy's default (`method="linear"`);
/// NaNs are ignored. Both are None for an empty sample.
pub fn percentiles(values: &[f64]) -> Percentiles {
    let mut v: Vec<f64> = values.iter().copied().filter(|x| !x.is_nan()).collect();
    v.sort_by(f64::total_cmp);
    Percentiles {
        median: quantile_sorted(&v, 0.5),
        p90: quantile_sorted(&v, 0.9),
    }
}

fn quantile_sorted(v: &[f64], q: f64) -> Option<f64> {
    let last = v.len().checked_sub(1)?;
    let pos = q * last as f64;
    let lo = pos.floor() as usize;
    let hi = (lo + 1).min(last);
    let frac = pos - lo as f64;
    Some(v[lo] + (v[hi] - v[lo]) * frac)
}

/// Wilson score interval at z = 1.96 for `successes` out of `n`: well-behaved at 0 and n,
/// where the normal approximation collapses to a point. `[0, 1]` when `n` is 0.
pub fn wilson_ci95(successes: u64, n: u64) -> [f64; 2] {
    const Z: f64 = 1.96;
    if n == 0 {
        return [0.0, 1.0];
    }
    let n_f = n as f64;
    let p = successes.min(n) as f64 / n_f;
    let z2 = Z * Z;
    let denom = 1.0 + z2 / n_f;
    let centre = (p + z2 / (2.0 * n_f)) / denom;
    let half = Z * (p * (1.0 - p) / n_f + z2 / (4.0 * n_f * n_f)).sqrt() / denom;
    [(centre - half).max(0.0), (centre + half).min(1.0)]
}

/// Lower-case hex SHA-256 of a file's contents (the model's `model_sha256`).
pub fn sha256_file(path: &Path) -> io::Result<String> {
    let mut file = File::open(path)?;
    let mut hasher = Sha256::new();
    let mut buf = vec![0u8; 64 * 1024];
    loop {
        let n = file.read(&mut buf)?;
        if n == 0 {
            break;
        }
        hasher.update(&buf[..n]);
    }
    Ok(hasher
        .finalize()
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect())
}

/// What an evaluation was run on: the part of [`EvalSummary`] the episodes do not determine.
#[derive(Debug, Clone, PartialEq)]
pub struct EvalMeta {
    /// `guidance`, `aiming` or `mission`.
    pub task: String,
    /// The preset evaluated.
    pub preset: Preset,
    /// Trained model or expert.
    pub policy: PolicyKind,
    /// Model path(s) evaluated (null for the expert).
    pub model: Option<String>,
    /// SHA-256 of the model file, so a number can be tied to the exact weights.
    pub model_sha256: Option<String>,
    /// Scenario seed of episode 0; episode i flies seed_base + i.
    pub seed_base: u64,
    /// The companion's settings the episodes were flown with.
    pub companion: CompanionSettings,
    /// The offline simulator's conditions (None over a link, whose SITL has its own).
    pub sim: Option<skydrop_sitl::scenario::SimParams>,
}

/// What the companion flew with (`--impact-model`, `--link-latency-ms`, `--release-lead-ms`),
/// in an `eval` summary (its keys at the summary's top level). A file written before the keys
/// existed reads as `cached`, 0, 0.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct CompanionSettings {
    /// The impact predictor: `cached`, `live` or `live-mean`.
    pub impact_model: crate::env::ImpactModel,
    /// The link latency: the setting, what TIMESYNC measured over the episodes (the median
    /// of the episodes' medians and of their p95s) and the median compensated at their ends,
    /// ms. A file written before it was measured holds the fixed ms (read as such).
    pub link_latency_ms: crate::latency::LatencyReport,
    /// The release lead, ms.
    pub release_lead_ms: f64,
}

/// The `eval --json` summary.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalSummary {
    /// `guidance`, `aiming` or `mission`.
    pub task: String,
    /// The preset evaluated.
    pub preset: Preset,
    /// Trained model or expert.
    pub policy: PolicyKind,
    /// Model path(s) evaluated (null for the expert).
    pub model: Option<String>,
    /// SHA-256 of the model file (null for the expert), so the figure names its weights.
    pub model_sha256: Option<String>,
    /// Number of episodes flown.
    pub episodes: u64,
    /// Scenario seed of episode 0 (episode i flies seed_base + i): reproduces the run.
    pub seed_base: u64,
    /// Successes / episodes, a fraction in [0, 1].
    pub success_rate: f64,
    /// Wilson 95 % interval of the success rate: how much the figure can be trusted.
    pub success_ci95: [f64; 2],
    /// Count of each failure outcome; with the successes they sum to `episodes`.
    pub failures: BTreeMap<Outcome, u64>,
    /// Episode flight time, s.
    pub flight_time_s: Percentiles,
    /// Flight time of the successful episodes only, s: the time to deliver (a breach or a
    /// miss that ends a flight early is not speed).
    #[serde(default)]
    pub flight_time_success_s: Percentiles,
    /// Predicted impact error over the episodes that have one, m.
    pub predicted_impact_error_m: Percentiles,
    /// Impact error the SITL reported (task `mission` only), m: the figure that counts.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub real_impact_error_m: Option<RealImpactStats>,
    /// CEP50 of the real impacts about the target, m: the radius half of them land within
    /// (the median above; named as airdrop accuracy is quoted). Task `mission` only.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub real_impact_cep50_m: Option<f64>,
    /// R95 of the real impacts about the target, m: the radius 95 % land within.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub real_impact_r95_m: Option<f64>,
    /// At the releases, the error of the wind the impact predictor used against the true
    /// mean wind, m/s (offline only: absent over a link, where the truth is unknown).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub wind_error_at_release_m_s: Option<MedianP95>,
    /// Task `mission`: the predicted P(hit) of the releases in ten bins against the observed
    /// hit rate (a hit: the real impact within R_fine).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub hit_calibration: Option<crate::odds::Calibration>,
    /// The companion's settings flown: `impact_model`, `link_latency_ms`, `release_lead_ms`.
    #[serde(flatten)]
    pub companion: CompanionSettings,
    /// The offline simulator's conditions (`--wind`, `--wind-speed`, `--eta-turn`, `--tau-s`,
    /// `--gust-std`, `--gust-fall`, `--latency-ms`, as `[sim]` of a train config); null over a
    /// link, whose SITL has its own, and in a file written before the key existed.
    #[serde(default)]
    pub sim: Option<skydrop_sitl::scenario::SimParams>,
}

impl EvalSummary {
    /// Summarises `rows`; `real_impact_error_m` is filled for the `mission` task only.
    pub fn from_episodes(meta: EvalMeta, rows: &[EpisodeRow]) -> Self {
        let episodes = rows.len() as u64;
        let successes = rows.iter().filter(|r| r.success).count() as u64;
        let mut failures = BTreeMap::new();
        for r in rows.iter().filter(|r| !r.success) {
            *failures.entry(r.outcome).or_insert(0) += 1;
        }
        let flight: Vec<f64> = rows.iter().map(|r| r.flight_time_s).collect();
        let flight_success: Vec<f64> = rows
            .iter()
            .filter(|r| r.success)
            .map(|r| r.flight_time_s)
            .collect();
        let predicted: Vec<f64> = rows
            .iter()
            .filter_map(|r| r.predicted_impact_error_m)
            .collect();
        let wind: Vec<f64> = rows
            .iter()
            .filter_map(|r| r.wind_error_at_release_m_s)
            .collect();
        let wind_error = (!wind.is_empty()).then(|| MedianP95::of(&wind));
        let real_v: Vec<f64> = rows.iter().filter_map(|r| r.real_impact_error_m).collect();
        let mission = meta.task == "mission";
        let radii = MedianP95::of(&real_v);
        let real = mission.then(|| {
            let p = percentiles(&real_v);
            RealImpactStats {
                median: p.median,
                p90: p.p90,
                cep50: radii.median,
                r95: radii.p95,
            }
        });
        let r_fine = meta.preset.config().r_fine_m;
        let hit_calibration = mission.then(|| {
            crate::odds::Calibration::of(
                rows.iter()
                    .filter_map(|r| Some((r.predicted_p_hit?, r.real_impact_error_m? <= r_fine))),
            )
        });
        Self {
            task: meta.task,
            preset: meta.preset,
            policy: meta.policy,
            model: meta.model,
            model_sha256: meta.model_sha256,
            episodes,
            seed_base: meta.seed_base,
            success_rate: if episodes == 0 {
                0.0
            } else {
                successes as f64 / episodes as f64
            },
            success_ci95: wilson_ci95(successes, episodes),
            failures,
            flight_time_s: percentiles(&flight),
            flight_time_success_s: percentiles(&flight_success),
            predicted_impact_error_m: percentiles(&predicted),
            real_impact_error_m: real,
            real_impact_cep50_m: radii.median.filter(|_| mission),
            real_impact_r95_m: radii.p95.filter(|_| mission),
            wind_error_at_release_m_s: wind_error,
            hit_calibration,
            companion: meta.companion,
            sim: meta.sim,
        }
    }

    /// Writes the summary atomically.
    pub fn write_json(&self, path: &Path) -> Result<(), OutputError> {
        write_json_atomic(path, self)
    }
}

/// Serialises `value` as pretty JSON into `path` via [`write_atomic`].
pub fn write_json_atomic<T: Serialize + ?Sized>(path: &Path, value: &T) -> Result<(), OutputError> {
    let mut text = serde_json::to_string_pretty(value).map_err(|source| OutputError::Json {
        path: path.to_path_buf(),
        source,
    })?;
    text.push('\n');
    write_atomic(path, text.as_bytes())
}

/// Writes `bytes` into `path` via a temporary file in the same directory and a rename, so
/// readers see the old file or the new one, never a torn one.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), OutputError> {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "out".to_owned());
    let tmp = path.with_file_name(format!(".{name}.tmp{}", std::process::id()));
    let written = (|| {
        let mut f = File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()
    })();
    if let Err(e) = written {
        let _ = fs::remove_file(&tmp);
        return Err(io_err(&tmp)(e));
    }
    fs::rename(&tmp, path).map_err(|e| {
        let _ = fs::remove_file(&tmp);
        io_err(path)(e)
    })
}

/// One row of `episodes.csv` (the `csv` crate writes and reads it through serde: the header
/// is these field names, None an empty cell, floats in shortest round-trip form).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EpisodeRow {
    /// Episode index within the evaluation, from 0.
    pub episode: u64,
    /// Scenario seed flown (seed_base + episode), to replay one episode with `demo --seed`.
    pub seed: u64,
    /// How it ended.
    pub outcome: Outcome,
    /// The task's success condition held.
    pub success: bool,
    /// Decision steps taken.
    pub steps: u64,
    /// Episode duration, s of vehicle time.
    pub flight_time_s: f64,
    /// Predicted impact error at release, m (empty when there was no release or prediction).
    pub predicted_impact_error_m: Option<f64>,
    /// Impact error the simulator reported, m (empty if none).
    pub real_impact_error_m: Option<f64>,
    /// Closest approach to a threat's edge, m (`inf` without threats).
    pub min_threat_edge_m: f64,
    // The release state as the telemetry reported it (the numbers of `release` in `fly`'s
    // `result.json`), and the wind it reported: with them a miss can be told from a bad
    // release state (a hard turn, a gust) afterwards. All empty when there was no release.
    /// Metres north of home at release.
    #[serde(default)]
    pub release_n_m: Option<f64>,
    /// Metres east of home at release.
    #[serde(default)]
    pub release_e_m: Option<f64>,
    /// Height above home at release, m.
    #[serde(default)]
    pub release_alt_m: Option<f64>,
    /// Ground velocity north at release, m/s.
    #[serde(default)]
    pub release_vn_m_s: Option<f64>,
    /// Ground velocity east at release, m/s.
    #[serde(default)]
    pub release_ve_m_s: Option<f64>,
    /// Load factor at release, tan(roll) (signed: positive turning right).
    #[serde(default)]
    pub release_nz: Option<f64>,
    /// Wind the vehicle reported at release (WIND, gust included), blowing north, m/s.
    #[serde(default)]
    pub release_wind_n_m_s: Option<f64>,
    /// Wind the vehicle reported at release, blowing east, m/s.
    #[serde(default)]
    pub release_wind_e_m_s: Option<f64>,
    /// The reported impact minus the target, north, m (empty without a report).
    #[serde(default)]
    pub real_impact_n_m: Option<f64>,
    /// The reported impact minus the target, east, m.
    #[serde(default)]
    pub real_impact_e_m: Option<f64>,
    /// Vehicle time from the release to the impact report, s (empty without a report: an
    /// aiming-only evaluation predicts the impact and drops nothing).
    #[serde(default)]
    pub fall_time_s: Option<f64>,
    /// Median of the episode's TIMESYNC samples of the one-way link latency, ms (empty when
    /// none was measured: `--link-latency-ms` fixed, or a vehicle that does not answer).
    #[serde(default)]
    pub latency_measured_median_ms: Option<f64>,
    /// 95th percentile of the episode's latency samples, ms.
    #[serde(default)]
    pub latency_measured_p95_ms: Option<f64>,
    /// The link latency compensated at the episode's end, ms.
    #[serde(default)]
    pub latency_compensated_ms: f64,
    /// At the release, the distance between the wind the impact predictor used and the true
    /// mean wind, m/s (offline only, where the truth is known; empty without a release).
    #[serde(default)]
    pub wind_error_at_release_m_s: Option<f64>,
    /// The probability of a hit (within R_fine) the companion predicted at the release
    /// ([`crate::odds`]); empty without a release.
    #[serde(default)]
    pub predicted_p_hit: Option<f64>,
    /// The CEP50 it predicted at the release, m.
    #[serde(default)]
    pub predicted_cep50_m: Option<f64>,
    /// Passes over the drop zone begun (`--max-passes`; 0 when aiming was never reached).
    #[serde(default)]
    pub passes: u32,
}

/// Column names of `episodes.csv`, in order.
pub const EPISODE_CSV_COLUMNS: [&str; 27] = [
    "episode",
    "seed",
    "outcome",
    "success",
    "steps",
    "flight_time_s",
    "predicted_impact_error_m",
    "real_impact_error_m",
    "min_threat_edge_m",
    "release_n_m",
    "release_e_m",
    "release_alt_m",
    "release_vn_m_s",
    "release_ve_m_s",
    "release_nz",
    "release_wind_n_m_s",
    "release_wind_e_m_s",
    "real_impact_n_m",
    "real_impact_e_m",
    "fall_time_s",
    "latency_measured_median_ms",
    "latency_measured_p95_ms",
    "latency_compensated_ms",
    "wind_error_at_release_m_s",
    "predicted_p_hit",
    "predicted_cep50_m",
    "passes",
];

/// Streaming writer of `episodes.csv`: the header with the first row, then one row per
/// episode.
#[derive(Debug)]
pub struct EpisodeCsvWriter {
    /// The `csv` crate's writer over the buffered file.
    out: csv::Writer<BufWriter<File>>,
    /// Kept for error messages.
    path: PathBuf,
    /// Whether the header is out (the csv writer writes it with the first row).
    header: bool,
}

/// An error of the `csv` crate as an I/O error of `path`.
fn csv_err(path: &Path) -> impl FnOnce(csv::Error) -> OutputError + '_ {
    move |e| OutputError::Io {
        path: path.to_path_buf(),
        source: io::Error::other(e),
    }
}

impl EpisodeCsvWriter {
    /// Creates (or truncates) `path`; the header is written with the first row (or by
    /// [`EpisodeCsvWriter::flush`] when there is none).
    pub fn create(path: &Path) -> Result<Self, OutputError> {
        let file = File::create(path).map_err(io_err(path))?;
        Ok(Self {
            out: csv::Writer::from_writer(BufWriter::new(file)),
            path: path.to_path_buf(),
            header: false,
        })
    }

    /// Appends one row.
    pub fn write_row(&mut self, row: &EpisodeRow) -> Result<(), OutputError> {
        self.header = true;
        self.out.serialize(row).map_err(csv_err(&self.path))
    }

    /// Flushes buffered rows to the file (an empty evaluation still gets its header).
    pub fn flush(&mut self) -> Result<(), OutputError> {
        if !self.header {
            self.header = true;
            self.out
                .write_record(EPISODE_CSV_COLUMNS)
                .map_err(csv_err(&self.path))?;
        }
        self.out.flush().map_err(io_err(&self.path))
    }
}

/// Reads `episodes.csv` back.
pub fn read_episodes_csv(path: &Path) -> Result<Vec<EpisodeRow>, OutputError> {
    let mut r = csv::Reader::from_path(path).map_err(csv_err(path))?;
    r.deserialize()
        .collect::<Result<_, _>>()
        .map_err(csv_err(path))
}

/// Writes all of `rows` to `path` as `episodes.csv`.
pub fn write_episodes_csv(path: &Path, rows: &[EpisodeRow]) -> Result<(), OutputError> {
    let mut w = EpisodeCsvWriter::create(path)?;
    for r in rows {
        w.write_row(r)?;
    }
    w.flush()
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::Value;

    fn keys(v: &Value) -> Vec<String> {
        let mut k: Vec<String> = v
            .as_object()
            .expect("a JSON object")
            .keys()
            .cloned()
            .collect();
        k.sort();
        k
    }

    fn sorted(k: &[&str]) -> Vec<String> {
        let mut k: Vec<String> = k.iter().map(|s| s.to_string()).collect();
        k.sort();
        k
    }

    fn flight() -> FlightResult {
        FlightResult {
            outcome: Outcome::Success,
            success: true,
            impact_error_m: Some(4.25),
            impact_error_source: ImpactSource::Vehicle,
            predicted_impact_error_m: Some(3.5),
            reported_impact_error_m: Some(4.25),
            preset: Preset::Small,
            policy: PolicyKind::Model,
            model: Some("models/small-mission.safetensors".into()),
            seed: Some(7_000_123),
            flight_time_s: 212.5,
            release: Some(Release {
                lat: -35.36,
                lon: 149.17,
                alt_m: 150.0,
                groundspeed_m_s: 22.0,
                time_s: 200.0,
                n_m: 2950.0,
                e_m: 980.0,
                vn_m_s: 21.0,
                ve_m_s: 6.5,
                vd_m_s: -0.2,
                nz: 0.25,
                wind_n_m_s: -1.5,
                wind_e_m_s: 4.0,
                predicted: Some(ReleasePredicted {
                    cep50_m: 3.0,
                    r95_m: 7.5,
                    p_hit: 0.875,
                    offset_n_m: 1.0,
                    offset_e_m: -0.5,
                }),
            }),
            min_threat_edge_m: 84.0,
            impact_model: crate::env::ImpactModel::LiveMean,
            link_latency_ms: crate::latency::LatencyReport::of_samples(
                crate::latency::LinkLatency::Auto,
                &[140.0, 150.0, 160.0],
                150.0,
            ),
            release_lead_ms: 40,
            release_odds: None,
            passes: Vec::new(),
            drop_height: None,
            wind_estimate: Some(WindEstimateOut {
                n: 0.5,
                e: 4.75,
                std_m_s: 0.25,
                airspeed_scale: 1.0625,
                yaw_lag_s: 0.2,
            }),
        }
    }

    #[test]
    fn flight_result_has_exactly_the_contract_keys() {
        let v = serde_json::to_value(flight()).expect("serialise");
        assert_eq!(
            keys(&v),
            sorted(&[
                "outcome",
                "success",
                "impact_error_m",
                "impact_error_source",
                "predicted_impact_error_m",
                "reported_impact_error_m",
                "preset",
                "policy",
                "model",
                "seed",
                "flight_time_s",
                "release",
                "min_threat_edge_m",
                "impact_model",
                "link_latency_ms",
                "release_lead_ms",
                "wind_estimate",
                "release_odds",
                "passes",
                "drop_height",
            ])
        );
        assert_eq!(
            keys(&v["wind_estimate"]),
            sorted(&["n", "e", "std_m_s", "airspeed_scale", "yaw_lag_s"])
        );
        assert_eq!(
            keys(&v["release"]),
            sorted(&[
                "lat",
                "lon",
                "alt_m",
                "groundspeed_m_s",
                "time_s",
                "n_m",
                "e_m",
                "vn_m_s",
                "ve_m_s",
                "vd_m_s",
                "nz",
                "wind_n_m_s",
                "wind_e_m_s",
                "predicted"
            ])
        );
        assert_eq!(
            keys(&v["release"]["predicted"]),
            sorted(&["cep50_m", "r95_m", "p_hit", "offset_n_m", "offset_e_m"])
        );
        assert_eq!(v["outcome"], "success");
        assert_eq!(v["impact_error_source"], "vehicle");
        assert_eq!(v["preset"], "small");
        assert_eq!(v["policy"], "model");
        assert_eq!(v["impact_model"], "live-mean");
        assert_eq!(
            keys(&v["link_latency_ms"]),
            sorted(&[
                "setting",
                "measured_median",
                "measured_p95",
                "compensated",
                "samples"
            ])
        );
        assert_eq!(v["link_latency_ms"]["setting"], "auto");
        assert_eq!(v["link_latency_ms"]["measured_median"], 150.0);
        assert_eq!(v["link_latency_ms"]["compensated"], 150.0);
        assert_eq!(v["release_lead_ms"], 40);
        // A file written when the latency was a fixed number reads as that fixed number.
        let mut old = v.clone();
        old["link_latency_ms"] = serde_json::json!(100);
        let back: FlightResult = serde_json::from_value(old).expect("deserialise");
        assert_eq!(
            back.link_latency_ms.setting,
            crate::latency::LinkLatency::Fixed(100.0)
        );
        assert_eq!(back.link_latency_ms.compensated, 100.0);
    }

    #[test]
    fn flight_result_without_the_companion_settings_reads_as_the_defaults() {
        let mut v = serde_json::to_value(flight()).expect("serialise");
        let o = v.as_object_mut().expect("an object");
        for k in ["impact_model", "link_latency_ms", "release_lead_ms"] {
            o.remove(k);
        }
        let back: FlightResult = serde_json::from_value(v).expect("deserialise");
        assert_eq!(back.impact_model, crate::env::ImpactModel::Cached);
        assert_eq!(
            (back.link_latency_ms.compensated, back.release_lead_ms),
            (0.0, 0)
        );
        assert_eq!(
            back.link_latency_ms.setting,
            crate::latency::LinkLatency::Fixed(0.0)
        );
        assert_eq!(back.flight_time_s, 212.5);
    }

    #[test]
    fn flight_result_nulls_are_written_not_omitted() {
        let r = FlightResult {
            outcome: Outcome::LinkLost,
            success: false,
            impact_error_m: None,
            impact_error_source: ImpactSource::Predicted,
            predicted_impact_error_m: None,
            reported_impact_error_m: None,
            policy: PolicyKind::Expert,
            model: None,
            seed: None,
            release: None,
            min_threat_edge_m: f64::INFINITY,
            wind_estimate: None,
            release_odds: None,
            ..flight()
        };
        let v = serde_json::to_value(&r).expect("serialise");
        assert_eq!(keys(&v).len(), 20);
        for k in [
            "impact_error_m",
            "predicted_impact_error_m",
            "reported_impact_error_m",
            "model",
            "seed",
            "release",
            "wind_estimate",
            "release_odds",
            "drop_height",
            "min_threat_edge_m",
        ] {
            assert!(v[k].is_null(), "{k} should be null");
        }
        assert_eq!(v["passes"], serde_json::json!([]));
        assert_eq!(v["outcome"], "link_lost");
        assert_eq!(v["impact_error_source"], "predicted");
        let back: FlightResult = serde_json::from_value(v).expect("deserialise");
        assert_eq!(back, r);
    }

    #[test]
    fn outcome_spellings() {
        let all = [
            (Outcome::Success, "success"),
            (Outcome::Breach, "breach"),
            (Outcome::OutOfArea, "out_of_area"),
            (Outcome::Missed, "missed"),
            (Outcome::Timeout, "timeout"),
            (Outcome::LinkLost, "link_lost"),
            (Outcome::PilotOverride, "pilot_override"),
            (Outcome::Aborted, "aborted"),
            (Outcome::ReleaseFailed, "release_failed"),
            (Outcome::NoDrop, "no_drop"),
        ];
        for (o, s) in all {
            assert_eq!(serde_json::to_value(o).expect("ser"), s);
            assert_eq!(o.as_str(), s);
            let back: Outcome = serde_json::from_value(Value::from(s)).expect("de");
            assert_eq!(back, o);
        }
    }

    #[test]
    fn flight_result_write_json_round_trip() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("result.json");
        let r = flight();
        r.write_json(&path).expect("write");
        r.write_json(&path).expect("overwrite");
        let text = std::fs::read_to_string(&path).expect("read");
        let back: FlightResult = serde_json::from_str(&text).expect("parse");
        assert_eq!(back, r);
        let leftovers: Vec<_> = std::fs::read_dir(dir.path())
            .expect("list")
            .filter_map(Result::ok)
            .map(|e| e.file_name())
            .collect();
        assert_eq!(leftovers, vec![std::ffi::OsString::from("result.json")]);
    }

    fn row(i: u64, outcome: Outcome, t: f64, pred: Option<f64>, real: Option<f64>) -> EpisodeRow {
        EpisodeRow {
            episode: i,
            seed: 7_000_000 + i,
            outcome,
            success: outcome == Outcome::Success,
            steps: 400 + i,
            flight_time_s: t,
            predicted_impact_error_m: pred,
            real_impact_error_m: real,
            min_threat_edge_m: 120.5,
            release_n_m: pred.map(|_| 2950.0 + i as f64),
            release_e_m: pred.map(|_| -980.25),
            release_alt_m: pred.map(|_| 150.0),
            release_vn_m_s: pred.map(|_| 21.5),
            release_ve_m_s: pred.map(|_| -3.0),
            release_nz: pred.map(|_| -0.125),
            release_wind_n_m_s: pred.map(|_| 0.0),
            release_wind_e_m_s: pred.map(|_| 5.5),
            real_impact_n_m: real.map(|_| -1.25),
            real_impact_e_m: real.map(|x| x - 1.0),
            fall_time_s: real.map(|_| 5.5 + i as f64),
            latency_measured_median_ms: None,
            latency_measured_p95_ms: None,
            latency_compensated_ms: 0.0,
            wind_error_at_release_m_s: None,
            predicted_p_hit: None,
            predicted_cep50_m: None,
            passes: 0,
        }
    }

    fn rows() -> Vec<EpisodeRow> {
        vec![
            row(0, Outcome::Success, 100.0, Some(2.0), Some(3.0)),
            row(1, Outcome::Success, 110.0, Some(4.0), Some(5.0)),
            row(2, Outcome::Breach, 50.0, None, None),
            row(3, Outcome::Missed, 130.0, Some(40.0), Some(41.5)),
            row(4, Outcome::Breach, 60.0, None, None),
        ]
    }

    fn meta(task: &str) -> EvalMeta {
        EvalMeta {
            task: task.into(),
            preset: Preset::Small,
            policy: PolicyKind::Model,
            model: Some("a.safetensors".into()),
            model_sha256: Some("00".repeat(32)),
            seed_base: 7_000_000,
            companion: CompanionSettings {
                impact_model: crate::env::ImpactModel::Live,
                link_latency_ms: crate::latency::LatencyReport::of_samples(
                    crate::latency::LinkLatency::Fixed(150.0),
                    &[],
                    150.0,
                ),
                release_lead_ms: 0.0,
            },
            sim: Some(skydrop_sitl::scenario::SimParams {
                gust_std_m_s: 2.0,
                ..Default::default()
            }),
        }
    }

    #[test]
    fn eval_summary_keys_and_values() {
        let s = EvalSummary::from_episodes(meta("mission"), &rows());
        let v = serde_json::to_value(&s).expect("serialise");
        assert_eq!(
            keys(&v),
            sorted(&[
                "task",
                "preset",
                "policy",
                "model",
                "model_sha256",
                "episodes",
                "seed_base",
                "success_rate",
                "success_ci95",
                "failures",
                "flight_time_s",
                "flight_time_success_s",
                "predicted_impact_error_m",
                "real_impact_error_m",
                "real_impact_cep50_m",
                "real_impact_r95_m",
                "hit_calibration",
                "impact_model",
                "link_latency_ms",
                "release_lead_ms",
                "sim",
            ])
        );
        assert_eq!(keys(&v["flight_time_s"]), sorted(&["median", "p90"]));
        assert_eq!(
            keys(&v["real_impact_error_m"]),
            sorted(&["median", "p90", "cep50", "r95"])
        );
        assert_eq!(v["real_impact_error_m"]["cep50"], v["real_impact_cep50_m"]);
        assert_eq!(v["real_impact_error_m"]["r95"], v["real_impact_r95_m"]);
        // Real impacts [3, 5, 41.5]: CEP50 the median 5, R95 at 1.9 -> 5 + 0.9 * 36.5.
        assert_eq!(s.real_impact_cep50_m, Some(5.0));
        assert!((s.real_impact_r95_m.expect("r95") - 37.85).abs() < 1e-9);
        assert_eq!(v["impact_model"], "live");
        assert_eq!(v["link_latency_ms"]["setting"], 150.0);
        assert_eq!(v["link_latency_ms"]["compensated"], 150.0);
        assert_eq!(v["sim"]["gust_std_m_s"], 2.0);
        assert_eq!(v["sim"]["gust_fall"], "evolving");
        assert_eq!(v["failures"]["breach"], 2);
        assert_eq!(v["failures"]["missed"], 1);
        assert_eq!(s.episodes, 5);
        let failed: u64 = s.failures.values().sum();
        assert_eq!(failed + 2, s.episodes);
        assert!((s.success_rate - 0.4).abs() < 1e-12);
        assert_eq!(s.success_ci95, wilson_ci95(2, 5));
        // flight times sorted [50, 60, 100, 110, 130]: median 100, p90 at 3.6 -> 110 + 0.6*20.
        assert_eq!(s.flight_time_s.median, Some(100.0));
        assert!((s.flight_time_s.p90.expect("p90") - 122.0).abs() < 1e-9);
        // the two successes flew 100 and 110 s: median 105, p90 at 0.9 -> 109.
        assert_eq!(s.flight_time_success_s.median, Some(105.0));
        assert!((s.flight_time_success_s.p90.expect("p90") - 109.0).abs() < 1e-9);
        assert_eq!(s.predicted_impact_error_m.median, Some(4.0));
        assert_eq!(s.real_impact_error_m.and_then(|p| p.median), Some(5.0));
        let back: EvalSummary = serde_json::from_value(v).expect("deserialise");
        assert_eq!(back, s);

        let g = EvalSummary::from_episodes(meta("guidance"), &rows());
        let v = serde_json::to_value(&g).expect("serialise");
        assert!(v.get("real_impact_error_m").is_none());
        assert!(v.get("real_impact_r95_m").is_none());
        assert_eq!(keys(&v).len(), 17);
        let back: EvalSummary = serde_json::from_value(v).expect("deserialise");
        assert_eq!(back, g);

        // A summary written before the settings keys existed reads as the defaults.
        let mut v = serde_json::to_value(&s).expect("serialise");
        let o = v.as_object_mut().expect("an object");
        for k in ["impact_model", "link_latency_ms", "release_lead_ms", "sim"] {
            o.remove(k);
        }
        let old: EvalSummary = serde_json::from_value(v).expect("deserialise");
        assert_eq!(old.companion.impact_model, crate::env::ImpactModel::Cached);
        assert_eq!(
            (
                old.companion.link_latency_ms.compensated,
                old.companion.release_lead_ms
            ),
            (0.0, 0.0)
        );
        assert_eq!(old.sim, None);
        assert_eq!(old.success_rate, s.success_rate);
    }

    #[test]
    fn eval_summary_write_json_round_trip() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("eval.json");
        let s = EvalSummary::from_episodes(meta("aiming"), &rows());
        s.write_json(&path).expect("write");
        let text = std::fs::read_to_string(&path).expect("read");
        let back: EvalSummary = serde_json::from_str(&text).expect("parse");
        assert_eq!(back, s);
    }

    #[test]
    fn wilson_ci95_matches_hand_values() {
        // p = 0.95, z^2/n = 0.038416: centre = 0.969208 / 1.038416 = 0.933352,
        // half = 1.96 * sqrt(0.000475 + 0.00009604) / 1.038416 = 0.045104.
        let close =
            |a: [f64; 2], b: [f64; 2]| (a[0] - b[0]).abs() < 5e-5 && (a[1] - b[1]).abs() < 5e-5;
        assert!(
            close(wilson_ci95(95, 100), [0.8882, 0.9785]),
            "{:?}",
            wilson_ci95(95, 100)
        );
        // 50/100: centre 0.5, half = 1.96 * 0.0509514 / 1.038416 = 0.096170.
        assert!(close(wilson_ci95(50, 100), [0.4038, 0.5962]));
        // 0/10: hi = (z^2/n) / (1 + z^2/n) = 0.38416 / 1.38416 = 0.27754.
        assert!(close(wilson_ci95(0, 10), [0.0, 0.2775]));
        assert!(close(wilson_ci95(10, 10), [0.7225, 1.0]));
        assert_eq!(wilson_ci95(0, 0), [0.0, 1.0]);
    }

    #[test]
    fn percentiles_match_numpy_linear() {
        // numpy.percentile([1, 2, 3, 4], [50, 90]) == [2.5, 3.7]
        let p = percentiles(&[4.0, 1.0, 3.0, 2.0]);
        assert_eq!(p.median, Some(2.5));
        assert!((p.p90.expect("p90") - 3.7).abs() < 1e-12);
        // numpy.percentile([1, 2, 3], [50, 90]) == [2.0, 2.8]
        let p = percentiles(&[3.0, 1.0, 2.0, f64::NAN]);
        assert_eq!(p.median, Some(2.0));
        assert!((p.p90.expect("p90") - 2.8).abs() < 1e-12);
        let p = percentiles(&[7.0]);
        assert_eq!((p.median, p.p90), (Some(7.0), Some(7.0)));
        let p = percentiles(&[]);
        assert_eq!((p.median, p.p90), (None, None));
    }

    #[test]
    fn sha256_of_known_content() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("abc");
        std::fs::write(&path, b"abc").expect("write");
        assert_eq!(
            sha256_file(&path).expect("hash"),
            "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"
        );
        assert!(sha256_file(&dir.path().join("missing")).is_err());
    }

    #[test]
    fn episodes_csv_of_the_nine_column_form_reads_back_without_release_state() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("episodes.csv");
        std::fs::write(
            &path,
            "episode,seed,outcome,success,steps,flight_time_s,predicted_impact_error_m,\
             real_impact_error_m,min_threat_edge_m\n0,7000000,success,true,13,6.3,0.5,1.5,inf\n",
        )
        .expect("write");
        let rs = read_episodes_csv(&path).expect("read");
        assert_eq!(rs.len(), 1);
        assert_eq!(rs[0].real_impact_error_m, Some(1.5));
        assert!(rs[0].min_threat_edge_m.is_infinite());
        assert_eq!((rs[0].release_n_m, rs[0].release_nz), (None, None));
        assert_eq!(rs[0].fall_time_s, None);
    }

    #[test]
    fn episodes_csv_columns_and_round_trip() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("episodes.csv");
        let rs = rows();
        write_episodes_csv(&path, &rs).expect("write");
        let text = std::fs::read_to_string(&path).expect("read");
        let mut lines = text.lines();
        assert_eq!(
            lines.next(),
            Some(
                "episode,seed,outcome,success,steps,flight_time_s,\
                 predicted_impact_error_m,real_impact_error_m,min_threat_edge_m,\
                 release_n_m,release_e_m,release_alt_m,release_vn_m_s,release_ve_m_s,\
                 release_nz,release_wind_n_m_s,release_wind_e_m_s,real_impact_n_m,\
                 real_impact_e_m,fall_time_s,latency_measured_median_ms,\
                 latency_measured_p95_ms,latency_compensated_ms,wind_error_at_release_m_s,\
                 predicted_p_hit,predicted_cep50_m,passes"
            )
        );
        let parsed: Vec<Vec<&str>> = lines.map(|l| l.split(',').collect()).collect();
        assert_eq!(parsed.len(), rs.len());
        assert_eq!(
            parsed[2],
            [
                "2", "7000002", "breach", "false", "402", "50.0", "", "", "120.5", "", "", "", "",
                "", "", "", "", "", "", "", "", "", "0.0", "", "", "", "0"
            ]
        );
        assert_eq!(
            parsed[1][9..20],
            [
                "2951.0", "-980.25", "150.0", "21.5", "-3.0", "-0.125", "0.0", "5.5", "-1.25",
                "4.0", "6.5"
            ]
        );
        for (cells, r) in parsed.iter().zip(&rs) {
            assert_eq!(cells.len(), EPISODE_CSV_COLUMNS.len());
            let f = |s: &str| (!s.is_empty()).then(|| s.parse::<f64>().expect("float"));
            assert_eq!(cells[0].parse::<u64>().ok(), Some(r.episode));
            assert_eq!(cells[2], r.outcome.as_str());
            assert_eq!(cells[3].parse::<bool>().ok(), Some(r.success));
            assert_eq!(f(cells[5]), Some(r.flight_time_s));
            assert_eq!(f(cells[6]), r.predicted_impact_error_m);
            assert_eq!(f(cells[7]), r.real_impact_error_m);
            assert_eq!(f(cells[8]), Some(r.min_threat_edge_m));
            assert_eq!(f(cells[14]), r.release_nz);
            assert_eq!(f(cells[17]), r.real_impact_n_m);
            assert_eq!(f(cells[19]), r.fall_time_s);
        }
        assert_eq!(read_episodes_csv(&path).expect("read back"), rs);
        // No rows: the header alone.
        write_episodes_csv(&path, &[]).expect("write");
        assert_eq!(
            std::fs::read_to_string(&path)
                .expect("read")
                .lines()
                .count(),
            1
        );
    }
}
