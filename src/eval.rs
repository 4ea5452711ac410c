//! `skydrop eval`: Monte Carlo evaluation of a policy (a model or the expert) on one task or
//! on full missions.
//!
//! Episode `i` flies scenario seed `seed_base + i`. `guidance` and `aiming` start from their
//! own starts; success is the task's success termination, a truncated episode is a failure.
//! `mission` flies guidance from the guidance start, hands over to aiming on entering R_tgt
//! (the same episode: [`crate::env::Env::hand_over`]), releases for real (DO_GRIPPER) when
//! the aiming policy's predicted error reaches its minimum within R_fine, steps the lockstep
//! vehicle until it reports the impact, and succeeds iff released, no fence breach, and the
//! reported impact error <= R_fine (as `fly`). A mission flies with `fly`'s failsafes at their
//! defaults (no margins): a breach, or leaving the mission area, ends it in aiming too.
//!
//! The offline env splits the episodes over two std threads (each with its own env and
//! policies), interleaved, so both cores work; a link env is one vehicle, one thread.
//! Outputs: the eval JSON ([`EvalSummary`]), printed as a table too; under `--out`:
//! `episodes.csv`, `eval.json`, `tracks.json` (the first episodes' tracks, so `skydrop plot`
//! can redraw) and `monte_carlo.png`.

use crate::env::{Env, EnvConfig, EnvError, LinkEnv, OfflineEnv, Port};
use crate::expert::Guide;
use crate::mdp::{self, Kinematics, ObsSpec, RewardParams, Task};
use crate::output::{
    self, plot_monte_carlo, CompanionSettings, EpisodeRow, EvalMeta, EvalSummary,
    MonteCarloEpisode, MonteCarloPlot, PolicyKind,
};
use crate::policy::{ExpertPolicy, ModelCard, ModelPolicy, TaskPolicy};
use serde::{Deserialize, Serialize};
use skydrop_sitl::preset::{Preset, PresetConfig};
use skydrop_sitl::sensor::Threat;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// What `eval` evaluates.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum EvalTask {
    /// Guidance alone, from the guidance start.
    Guidance,
    /// Aiming alone, from the aiming start.
    Aiming,
    /// Guidance, hand-over, aiming, real release and the SITL's impact report.
    Mission,
}

impl EvalTask {
    /// Lower-case name.
    pub fn name(self) -> &'static str {
        match self {
            EvalTask::Guidance => "guidance",
            EvalTask::Aiming => "aiming",
            EvalTask::Mission => "mission",
        }
    }
}

/// Where the policies come from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum PolicySource {
    /// A hand-written law: the expert baseline, or the tangent guide.
    Expert(Guide),
    /// One model (guidance/aiming tasks).
    Model(PathBuf),
    /// A guidance and an aiming model (missions).
    Pair(PathBuf, PathBuf),
}

/// An evaluation's settings.
#[derive(Debug, Clone)]
pub struct EvalConfig {
    /// What is evaluated.
    pub task: EvalTask,
    /// Preset.
    pub preset: Preset,
    /// Policies.
    pub policy: PolicySource,
    /// Episodes.
    pub episodes: u64,
    /// Seed of episode 0.
    pub seed_base: u64,
    /// `None` offline, else the link connection string.
    pub link: Option<String>,
    /// Worker threads for the offline env.
    pub threads: usize,
    /// Episodes whose tracks are kept for the figure.
    pub tracks: usize,
    /// The tangent guide's margin, turn radii (`--policy tangent`).
    pub tangent_margin: f64,
    /// Simulator parameters of the offline env (e.g. eta_turn 0.74 for ArduPlane's airframe,
    /// a wind); a link SITL has its own.
    pub sim: skydrop_sitl::scenario::SimParams,
    /// Release this many ms before the predicted instant (`--release-lead-ms`, as `fly`).
    pub release_lead_ms: f64,
    /// The link latency the companion compensates (`--link-latency-ms auto|MS`, as `fly`).
    pub link_latency: crate::latency::LinkLatency,
    /// The impact predictor (`--impact-model`, as `fly`).
    pub impact_model: crate::env::ImpactModel,
    /// The autopilot the offline vehicle presents itself as (`--personality`); a link
    /// SITL has its own.
    pub personality: skydrop_sitl::fc::Personality,
    /// `--min-hit-probability` (0: always release).
    pub min_hit_probability: f64,
    /// `--max-passes` (`--task mission`: a declined release goes round while passes are
    /// left; 1 = the first pass only).
    pub max_passes: u32,
    /// `--drop-alt-min-m` / `--drop-alt-max-m` (`--task mission`): the drop heights allowed.
    pub drop_alt: crate::mission::DropAlt,
}

/// Errors of an evaluation (all exit 3 but [`EvalError::Usage`]).
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    /// Bad flags (exit 2).
    #[error("{0}")]
    Usage(String),
    /// A model could not be loaded or is missing (exit 3).
    #[error("{0}")]
    Model(String),
    /// The environment failed (exit 3).
    #[error("{0}")]
    Env(String),
    /// Writing the outputs failed (exit 3).
    #[error("{0}")]
    Output(String),
}

impl EvalError {
    /// Process exit code.
    pub fn exit_code(&self) -> i32 {
        match self {
            EvalError::Usage(_) => 2,
            _ => 3,
        }
    }
}

/// One episode's track for the Monte Carlo figure (`tracks.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrackRecord {
    /// Episode index.
    pub episode: u64,
    /// Threats of the scenario.
    pub threats: Vec<Threat>,
    /// Target (N, E).
    pub target: [f64; 2],
    /// R_tgt, m.
    pub r_tgt_m: f64,
    /// Track points (N, E).
    pub track: Vec<[f64; 2]>,
    /// Success.
    pub success: bool,
    /// Impact point (N, E): reported (mission) or predicted at release (aiming).
    pub impact: Option<[f64; 2]>,
}

/// `tracks.json`: what `skydrop plot EVAL_DIR` redraws.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TracksFile {
    /// Figure title.
    pub title: String,
    /// Episodes.
    pub episodes: Vec<TrackRecord>,
    /// Draw every episode relative to its own target (aiming: the tracks are a few hundred
    /// metres long, all targets on one point), without the threats.
    #[serde(default)]
    pub relative: bool,
}

impl TracksFile {
    /// The figure.
    pub fn plot(&self) -> MonteCarloPlot {
        let rel = |e: &TrackRecord, q: [f64; 2]| {
            if self.relative {
                [q[0] - e.target[0], q[1] - e.target[1]]
            } else {
                q
            }
        };
        MonteCarloPlot {
            title: if self.relative {
                format!("{} (target-relative)", self.title)
            } else {
                self.title.clone()
            },
            episodes: self
                .episodes
                .iter()
                .map(|e| MonteCarloEpisode {
                    threats: if self.relative {
                        Vec::new()
                    } else {
                        e.threats.clone()
                    },
                    target: rel(e, e.target),
                    r_tgt_m: e.r_tgt_m,
                    track: e.track.iter().map(|&q| rel(e, q)).collect(),
                    success: e.success,
                    impact: e.impact.map(|q| rel(e, q)),
                })
                .collect(),
        }
    }
}

/// An evaluation's results.
#[derive(Debug, Clone)]
pub struct EvalResult {
    /// The summary (the eval JSON).
    pub summary: EvalSummary,
    /// Per-episode rows, in episode order.
    pub rows: Vec<EpisodeRow>,
    /// The kept tracks.
    pub tracks: TracksFile,
    /// Wall time, s.
    pub wall_s: f64,
}

/// The two slots' policies of one worker.
struct Policies {
    guidance: Option<Box<dyn TaskPolicy>>,
    aiming: Option<Box<dyn TaskPolicy>>,
    /// Observation spec of the aiming slot (the hand-over's).
    aiming_spec: ObsSpec,
}

fn load_model(
    path: &Path,
    cfg: &PresetConfig,
    task: Task,
) -> Result<(Box<dyn TaskPolicy>, ObsSpec), EvalError> {
    if !path.exists() {
        return Err(EvalError::Model(format!(
            "model {} does not exist",
            path.display()
        )));
    }
    let m = ModelPolicy::load(path, cfg, task).map_err(|e| EvalError::Model(e.to_string()))?;
    let spec = m.card.obs.spec;
    Ok((Box::new(m), spec))
}

fn policies(c: &EvalConfig, cfg: &PresetConfig) -> Result<Policies, EvalError> {
    let expert = |task, guide| -> Box<dyn TaskPolicy> {
        Box::new(ExpertPolicy {
            task,
            nz_max: cfg.nz_max,
            guide,
            tangent_margin: c.tangent_margin,
        })
    };
    Ok(match (&c.policy, c.task) {
        (PolicySource::Expert(g), t) => Policies {
            guidance: (t != EvalTask::Aiming).then(|| expert(Task::Guidance, *g)),
            aiming: (t != EvalTask::Guidance).then(|| expert(Task::Aiming, *g)),
            aiming_spec: ObsSpec::Eq11,
        },
        (PolicySource::Model(p), EvalTask::Guidance) => Policies {
            guidance: Some(load_model(p, cfg, Task::Guidance)?.0),
            aiming: None,
            aiming_spec: ObsSpec::Eq11,
        },
        (PolicySource::Model(p), EvalTask::Aiming) => {
            let (a, spec) = load_model(p, cfg, Task::Aiming)?;
            Policies {
                guidance: None,
                aiming: Some(a),
                aiming_spec: spec,
            }
        }
        (PolicySource::Pair(g, a), EvalTask::Mission) => {
            let (g, _) = load_model(g, cfg, Task::Guidance)?;
            let (a, spec) = load_model(a, cfg, Task::Aiming)?;
            Policies {
                guidance: Some(g),
                aiming: Some(a),
                aiming_spec: spec,
            }
        }
        (PolicySource::Model(_), EvalTask::Mission) | (PolicySource::Pair(..), _) => {
            return Err(EvalError::Usage(
                "a mission takes --guidance-model and --aiming-model; one task takes --model"
                    .into(),
            ));
        }
    })
}

/// The result of one episode.
struct Episode {
    row: EpisodeRow,
    track: Option<TrackRecord>,
    /// TIMESYNC samples of the episode.
    latency_samples: u64,
}

fn fly_episode<P: Port>(
    env: &mut Env<P>,
    c: &EvalConfig,
    pol: &mut Policies,
    i: u64,
    keep_track: bool,
) -> Result<Episode, EnvError> {
    let seed = c.seed_base + i;
    let first = if c.task == EvalTask::Aiming {
        Task::Aiming
    } else {
        Task::Guidance
    };
    env.cfg.task = first;
    env.set_obs_spec(if first == Task::Guidance {
        ObsSpec::Eq10
    } else {
        pol.aiming_spec
    });
    env.reset(seed as u32)?;
    let nz_max = env.cfg.preset.nz_max;
    let t0 = env.kinematics().time_ms;
    let mut track = Vec::new();
    let mut min_edge = f64::INFINITY;
    let mut steps = 0u64;
    // The release state (telemetry kinematics, reported wind) and the fall time.
    let mut release: Option<(Kinematics, [f64; 2])> = None;
    let mut fall_time_s = None;
    let mut reported = None;
    let mut wind_error = None;
    let (outcome, predicted, real, impact) = loop {
        let (k, d) = (
            *env.kinematics(),
            *env.derived()
                .ok_or_else(|| EnvError::Vehicle("no state".into()))?,
        );
        let seen = *env.telemetry_kinematics();
        min_edge = min_edge.min(env.telemetry_min_edge().unwrap_or(d.min_edge));
        if keep_track {
            track.push([seen.n, seen.e]);
        }
        let g = env
            .geom()
            .ok_or_else(|| EnvError::Vehicle("no geometry".into()))?;
        let slot = if env.task() == Task::Guidance {
            pol.guidance.as_mut()
        } else {
            pol.aiming.as_mut()
        };
        let p = slot.ok_or_else(|| EnvError::Vehicle("no policy for the task".into()))?;
        let cmd = p.command(&k, g, &d);
        let s = env.step(mdp::nz_action(cmd.nz, nz_max))?;
        steps += 1;
        if !(s.terminated || s.truncated) {
            continue;
        }
        let out = s.outcome.unwrap_or(mdp::Outcome::Timeout);
        if s.release_err.is_some() {
            release = Some((*env.telemetry_kinematics(), env.telemetry_wind()));
            if let (Some(t), Some(g)) = (env.true_mean_wind(), env.geom()) {
                wind_error = Some((g.wind_ne[0] - t[0]).hypot(g.wind_ne[1] - t[1]));
            }
        }
        if let Some(e) = env.telemetry_min_edge() {
            min_edge = min_edge.min(e);
        }
        match (c.task, env.task(), out) {
            (EvalTask::Mission, Task::Guidance, mdp::Outcome::Success) => {
                env.hand_over(pol.aiming_spec)?;
                continue;
            }
            (EvalTask::Mission, Task::Aiming, mdp::Outcome::Success) => {
                let rep = env.release_and_wait()?;
                if let (Some(_), Some((kr, _)), Some(t)) = (rep, release, env.telemetry_time_ms()) {
                    fall_time_s = Some(t.saturating_sub(kr.time_ms) as f64 / 1000.0);
                }
                reported = rep.map(|r| [r.n_m, r.e_m]);
                let g = env
                    .geom()
                    .ok_or_else(|| EnvError::Vehicle("no geometry".into()))?;
                let real = rep.map(|r| r.err_m);
                let impact = rep.map(|r| [g.target[0] + r.n_m, g.target[1] + r.e_m]);
                // The verdict of `fly`: released (a skydrop-sitl always accepts), no breach,
                // the impact the SITL reports within R_fine (no report: no success, the
                // prediction does not stand in for it here).
                let (o, _, _) = crate::mission::verdict(
                    output::Outcome::Success,
                    true,
                    env.breached(),
                    real,
                    None,
                    g.r_fine_m,
                );
                break (o, s.release_err, real, impact);
            }
            (_, Task::Aiming, mdp::Outcome::Success) => {
                let impact = env.derived().map(|d| d.impact);
                break (output::Outcome::Success, s.release_err, None, impact);
            }
            _ => break (out, None, None, None),
        }
    };
    let k = *env.telemetry_kinematics();
    if keep_track {
        track.push([k.n, k.e]);
    }
    let success = outcome == output::Outcome::Success;
    let lat = crate::latency::LatencyReport::of_samples(
        c.link_latency,
        env.latency_samples(),
        env.compensated_latency_ms(),
    );
    let flight_time_s = k.time_ms.saturating_sub(t0) as f64 / 1000.0;
    let row = EpisodeRow {
        episode: i,
        seed,
        outcome,
        success,
        steps,
        flight_time_s,
        predicted_impact_error_m: predicted,
        real_impact_error_m: real,
        min_threat_edge_m: min_edge,
        release_n_m: release.map(|(k, _)| k.n),
        release_e_m: release.map(|(k, _)| k.e),
        release_alt_m: release.map(|(k, _)| k.h),
        release_vn_m_s: release.map(|(k, _)| k.vn),
        release_ve_m_s: release.map(|(k, _)| k.ve),
        release_nz: release.map(|(k, _)| k.nz),
        release_wind_n_m_s: release.map(|(_, w)| w[0] + 0.0), // -0 (calm) as 0
        release_wind_e_m_s: release.map(|(_, w)| w[1] + 0.0),
        real_impact_n_m: reported.map(|r| r[0]),
        real_impact_e_m: reported.map(|r| r[1]),
        fall_time_s,
        latency_measured_median_ms: lat.measured_median,
        latency_measured_p95_ms: lat.measured_p95,
        latency_compensated_ms: lat.compensated,
        wind_error_at_release_m_s: wind_error,
        // A release's odds, or those of a release declined (`no_drop`).
        predicted_p_hit: env.release_odds().map(|o| o.p_hit),
        predicted_cep50_m: env.release_odds().map(|o| o.cep50_m),
        passes: env.passes(),
    };
    let track = keep_track.then(|| {
        let g = env.geom();
        TrackRecord {
            episode: i,
            threats: g.map(|g| g.threats.clone()).unwrap_or_default(),
            target: g.map(|g| g.target).unwrap_or_default(),
            r_tgt_m: g.map(|g| g.r_tgt_m).unwrap_or_default(),
            track,
            success,
            impact,
        }
    });
    Ok(Episode {
        row,
        track,
        latency_samples: lat.samples,
    })
}

fn env_config(c: &EvalConfig) -> EnvConfig {
    let task = if c.task == EvalTask::Aiming {
        Task::Aiming
    } else {
        Task::Guidance
    };
    let mut e = EnvConfig::new(c.preset, task, RewardParams::default());
    e.sim = c.sim.clone();
    e.release_lead_ms = c.release_lead_ms;
    e.link_latency = c.link_latency;
    e.impact_model = c.impact_model;
    e.personality = c.personality;
    e.min_hit_probability = c.min_hit_probability;
    if c.task == EvalTask::Mission {
        e.max_passes = c.max_passes;
        e.drop_alt = c.drop_alt;
        e.failsafes = Some(crate::mission::Failsafes {
            threat_margin_m: 0.0,
            area_margin_m: 0.0,
        });
    }
    e
}

/// Runs episodes `i = start, start + stride, ...` on one env.
fn worker<P: Port>(
    env: &mut Env<P>,
    c: &EvalConfig,
    start: u64,
    stride: u64,
) -> Result<Vec<Episode>, EvalError> {
    let cfg = c.preset.config();
    let mut pol = policies(c, &cfg)?;
    let mut out = Vec::new();
    let mut i = start;
    while i < c.episodes {
        let ep = fly_episode(env, c, &mut pol, i, (i as usize) < c.tracks)
            .map_err(|e| EvalError::Env(format!("episode {i} (seed {}): {e}", c.seed_base + i)))?;
        out.push(ep);
        i += stride;
    }
    Ok(out)
}

/// Describes the policy for the summary: kind, model path(s), sha256.
fn describe(p: &PolicySource) -> (PolicyKind, Option<String>, Option<String>) {
    let sha = |p: &Path| output::sha256_file(p).ok();
    match p {
        PolicySource::Expert(Guide::Expert) => (PolicyKind::Expert, None, None),
        PolicySource::Expert(Guide::Tangent) => (PolicyKind::Tangent, None, None),
        PolicySource::Model(m) => (PolicyKind::Model, Some(m.display().to_string()), sha(m)),
        PolicySource::Pair(g, a) => {
            let s = match (sha(g), sha(a)) {
                (Some(x), Some(y)) => Some(format!("{x},{y}")),
                _ => None,
            };
            (
                PolicyKind::Model,
                Some(format!("{},{}", g.display(), a.display())),
                s,
            )
        }
    }
}

/// Runs the evaluation.
pub fn evaluate(c: &EvalConfig) -> Result<EvalResult, EvalError> {
    if c.episodes == 0 {
        return Err(EvalError::Usage("--episodes must be at least 1".into()));
    }
    if c.seed_base + c.episodes > u32::MAX as u64 {
        return Err(EvalError::Usage(
            "--seed-base + --episodes must stay below 2^32 (scenario seeds are 32-bit)".into(),
        ));
    }
    // Load once up front so a bad model is one clear error, not one per thread.
    policies(c, &c.preset.config())?;
    let t0 = Instant::now();
    let mut eps: Vec<Episode> = match &c.link {
        None => {
            let n = c.threads.clamp(1, 16).min(c.episodes as usize) as u64;
            let results: Vec<Result<Vec<Episode>, EvalError>> = std::thread::scope(|s| {
                let hs: Vec<_> = (0..n)
                    .map(|t| {
                        s.spawn(move || {
                            let mut env = OfflineEnv::offline(env_config(c));
                            worker(&mut env, c, t, n)
                        })
                    })
                    .collect();
                hs.into_iter()
                    .map(|h| {
                        h.join().unwrap_or_else(|_| {
                            Err(EvalError::Env("an evaluation thread panicked".into()))
                        })
                    })
                    .collect()
            });
            let mut all = Vec::new();
            for r in results {
                all.extend(r?);
            }
            all
        }
        Some(conn) => {
            let mut env = LinkEnv::link(conn, env_config(c))
                .map_err(|e| EvalError::Env(format!("{conn}: {e}")))?;
            worker(&mut env, c, 0, 1)?
        }
    };
    eps.sort_by_key(|e| e.row.episode);
    let wall_s = t0.elapsed().as_secs_f64();
    let (kind, model, model_sha256) = describe(&c.policy);
    let meta = EvalMeta {
        task: c.task.name().into(),
        preset: c.preset,
        policy: kind,
        model,
        model_sha256,
        seed_base: c.seed_base,
        companion: CompanionSettings {
            impact_model: c.impact_model,
            link_latency_ms: crate::latency::LatencyReport::of_episodes(
                c.link_latency,
                eps.iter().map(|e| {
                    let r = &e.row;
                    (
                        r.latency_measured_median_ms,
                        r.latency_measured_p95_ms,
                        r.latency_compensated_ms,
                        e.latency_samples,
                    )
                }),
            ),
            release_lead_ms: c.release_lead_ms,
        },
        sim: c.link.is_none().then(|| c.sim.clone()),
    };
    let rows: Vec<EpisodeRow> = eps.iter().map(|e| e.row).collect();
    let summary = EvalSummary::from_episodes(meta, &rows);
    let title = format!(
        "{} {} — {} — {} episodes, success {:.1}%",
        c.preset,
        c.task.name(),
        kind.name(),
        c.episodes,
        100.0 * summary.success_rate
    );
    let tracks = TracksFile {
        title,
        episodes: eps.into_iter().filter_map(|e| e.track).collect(),
        relative: c.task == EvalTask::Aiming,
    };
    Ok(EvalResult {
        summary,
        rows,
        tracks,
        wall_s,
    })
}

/// Writes `episodes.csv`, `eval.json`, `tracks.json` and `monte_carlo.png` into `dir`.
pub fn write_outputs(dir: &Path, r: &EvalResult) -> Result<(), EvalError> {
    let e = |m: String| EvalError::Output(m);
    std::fs::create_dir_all(dir).map_err(|x| e(format!("{}: {x}", dir.display())))?;
    output::write_episodes_csv(&dir.join("episodes.csv"), &r.rows).map_err(|x| e(x.to_string()))?;
    r.summary
        .write_json(&dir.join("eval.json"))
        .map_err(|x| e(x.to_string()))?;
    output::write_json_atomic(&dir.join("tracks.json"), &r.tracks).map_err(|x| e(x.to_string()))?;
    plot_monte_carlo(&dir.join("monte_carlo.png"), &r.tracks.plot()).map_err(|x| e(x.to_string()))
}

/// The summary as a table.
pub fn table(s: &EvalSummary, wall_s: f64) -> String {
    let p = |x: Option<f64>| x.map(|v| format!("{v:.2}")).unwrap_or_else(|| "-".into());
    let mut t = String::new();
    t.push_str(&format!("{:<26} {}\n", "task", s.task));
    t.push_str(&format!("{:<26} {}\n", "preset", s.preset));
    t.push_str(&format!("{:<26} {}\n", "policy", s.policy.name()));
    if let Some(m) = &s.model {
        t.push_str(&format!("{:<26} {}\n", "model", m));
    }
    t.push_str(&format!(
        "{:<26} {} (seeds {}..{})\n",
        "episodes",
        s.episodes,
        s.seed_base,
        s.seed_base + s.episodes.saturating_sub(1)
    ));
    t.push_str(&format!(
        "{:<26} {:.4} [{:.4}, {:.4}] (95% Wilson)\n",
        "success_rate", s.success_rate, s.success_ci95[0], s.success_ci95[1]
    ));
    for (k, v) in &s.failures {
        t.push_str(&format!("{:<26} {}\n", format!("failures.{k}"), v));
    }
    t.push_str(&format!(
        "{:<26} median {}  p90 {}\n",
        "flight_time_s",
        p(s.flight_time_s.median),
        p(s.flight_time_s.p90)
    ));
    t.push_str(&format!(
        "{:<26} median {}  p90 {}\n",
        "flight_time_success_s",
        p(s.flight_time_success_s.median),
        p(s.flight_time_success_s.p90)
    ));
    t.push_str(&format!(
        "{:<26} median {}  p90 {}\n",
        "predicted_impact_error_m",
        p(s.predicted_impact_error_m.median),
        p(s.predicted_impact_error_m.p90)
    ));
    if let Some(r) = &s.real_impact_error_m {
        t.push_str(&format!(
            "{:<26} median {}  p90 {}\n",
            "real_impact_error_m",
            p(r.median),
            p(r.p90)
        ));
    }
    if let (Some(c), Some(r)) = (s.real_impact_cep50_m, s.real_impact_r95_m) {
        t.push_str(&format!(
            "{:<26} CEP50 {}  R95 {}\n",
            "real_impact_dispersion",
            p(Some(c)),
            p(Some(r))
        ));
    }
    if let Some(c) = &s.hit_calibration {
        if c.bins.iter().any(|b| b.count > 0) {
            t.push_str("hit_calibration            predicted P(hit) against the hit rate\n");
            t.push_str(&c.lines());
        }
    }
    if let Some(w) = &s.wind_error_at_release_m_s {
        t.push_str(&format!(
            "{:<26} median {}  p95 {}\n",
            "wind_error_at_release",
            p(w.median),
            p(w.p95)
        ));
    }
    let l = &s.companion.link_latency_ms;
    if let Some(m) = l.measured_median {
        t.push_str(&format!(
            "{:<26} measured {:.0} ms (p95 {:.0}), compensated {:.0} ms\n",
            "link_latency",
            m,
            l.measured_p95.unwrap_or(m),
            l.compensated
        ));
    }
    t.push_str(&format!("{:<26} {:.1} s\n", "wall time", wall_s));
    t
}

/// The card of a model path exists (for `mission` without models: the shipped pair).
pub fn card_exists(p: &Path) -> bool {
    ModelCard::path_for(p).exists()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn target_relative_tracks_shift_every_episode_to_its_target() {
        let rec = TrackRecord {
            episode: 0,
            threats: vec![Threat {
                n: 500.0,
                e: 0.0,
                radius_m: 100.0,
            }],
            target: [1000.0, -200.0],
            r_tgt_m: 150.0,
            track: vec![[850.0, -200.0], [990.0, -190.0]],
            success: true,
            impact: Some([1001.0, -201.0]),
        };
        let mut f = TracksFile {
            title: "t".into(),
            episodes: vec![rec],
            relative: false,
        };
        let abs = f.plot();
        assert_eq!(abs.episodes[0].target, [1000.0, -200.0]);
        assert_eq!(abs.episodes[0].threats.len(), 1);
        f.relative = true;
        let rel = f.plot();
        let e = &rel.episodes[0];
        assert_eq!(e.target, [0.0, 0.0]);
        assert_eq!(e.track, vec![[-150.0, 0.0], [-10.0, 10.0]]);
        assert_eq!(e.impact, Some([1.0, -1.0]));
        assert!(e.threats.is_empty());
        assert!(rel.title.contains("target-relative"));
        // Files written before the field existed read as absolute.
        let old: TracksFile = serde_json::from_str(r#"{"title": "t", "episodes": []}"#).unwrap();
        assert!(!old.relative);
    }
}
