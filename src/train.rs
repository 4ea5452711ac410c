//! `skydrop train`: the PER-TD3 trainer (paper Algorithm 1), read top to bottom like
//! CleanRL's `td3_continuous_action.py`: the configuration ([`TrainConfig`], one doc line per
//! field, TOML with defaults and unknown fields rejected), the hyperparameter sets
//! ([`hp_fast`]), the run directory and its files, then the loop ([`run`]).
//!
//! The loop: every env step picks an action (warm-up policy before `learning_starts`, then
//! the actor plus Gaussian noise sigma, Eq. 36), steps the environment and keeps the
//! transition in the episode's own buffer; every `train_every` (K) env steps one critic
//! update of a PER minibatch of `batch_size` (k), the actor every `policy_delay`-th critic
//! update ([`Td3::update`] does the delay), beta annealed from beta0 to 1 over the planned
//! episodes. A finished episode's transitions go into the replay buffer at its end, so an
//! episode whose env step failed (a dead link) is dropped whole, never half-stored. Only a real
//! terminal state is stored `terminated`; a truncated episode bootstraps (CleanRL).
//!
//! Run directory (docs/design.md "Commands and files"): `config.toml` (resolved), `metrics.csv`
//! (one flushed row per finished episode), `checkpoints/epNNNNNNNN/` (the six networks and
//! both Adam states, `replay.bin`, `state.json` with the counters and the RNG), written into
//! a temporary directory and renamed, and on finish `actor.safetensors` + `actor.json`.
//! `--resume` restores a checkpoint exactly: a resumed run continues as the uninterrupted run
//! would have from that checkpoint (the same episodes, actions and updates).

use crate::env::{EnvConfig, EnvError, LinkEnv, OfflineEnv, StepOut};
use crate::expert::{self, Guide};
use crate::mdp::{ObsSpec, Outcome, RewardKind, RewardParams, Task};
use crate::per::{annealed_beta, Batch, PerError, PrioritizedReplay};
use crate::policy::{ActionCard, ModelCard, ObsCard};
use crate::td3::{NetShape, Td3, Td3Config, Td3Error, UpdateStats};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use skydrop_sitl::preset::Preset;
use skydrop_sitl::scenario::SimParams;
use std::collections::VecDeque;
use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Instant;

// ---------------------------------------------------------------------------------------
// Configuration
// ---------------------------------------------------------------------------------------

/// Which hyperparameter set the `td3` table starts from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum HpSet {
    /// Table 1 exactly, Tables 2-3 (guidance) or 4-5 (aiming) networks.
    Paper,
    /// Tuned for wall-clock on a 2-core machine: see docs/hp-fast.md.
    Fast,
}

impl HpSet {
    /// Lower-case name.
    pub fn name(self) -> &'static str {
        match self {
            HpSet::Paper => "paper",
            HpSet::Fast => "fast",
        }
    }
}

/// What picks the actions before learning starts (`td3.learning_starts` env steps).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum WarmupPolicy {
    /// Uniform in [-1, 1] (CleanRL).
    Random,
    /// The expert baseline plus the exploration noise: the buffer starts with successes.
    Expert,
    /// The (untrained) actor plus the exploration noise (Algorithm 1 as printed).
    Actor,
}

/// The trainer's configuration: `--config FILE.toml`, overridden by flags, saved resolved as
/// `config.toml` in the run directory. Scalars first, then the tables (TOML order).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainConfig {
    /// Task trained: `guidance` or `aiming`.
    pub task: Task,
    /// Scenario preset: `paper` or `small`.
    pub preset: Preset,
    /// Environment: `offline` (in-process flight controller) or `link:CONN` (a lockstep SITL).
    pub env: String,
    /// Hyperparameter set the `td3` table was resolved from (`paper` or `fast`).
    pub hp: HpSet,
    /// Seed of the run's RNG: scenario seeds (< 7,000,000), noise, sampling, network init.
    pub seed: u64,
    /// Planned episodes M, the run's total (beta anneals over them).
    pub episodes: u64,
    /// Also stop after the episode in which this many env steps are reached (0: no limit).
    pub total_steps: u64,
    /// Also stop after the episode in which the training wall time (over all resumes)
    /// reaches this many seconds: the wall-clock cap of a benchmark run (0: none).
    pub max_wall_s: f64,
    /// Checkpoint every this many finished episodes (0: only at the end and on Ctrl-C).
    pub checkpoint_every: u64,
    /// At every checkpoint also keep the actor and its card as
    /// `actors/epNNNNNNNN.safetensors` (checkpoints keep only the two newest), for choosing
    /// a model by a validation evaluation.
    pub keep_actors: bool,
    /// Environments stepped together (offline only; 1 = the paper's single env).
    pub num_envs: usize,
    /// Policy of the warm-up steps before `td3.learning_starts`.
    pub warmup: WarmupPolicy,
    /// Behaviour-cloning minibatch steps of the actor on the warm-up's (expert + noise)
    /// actions, run once when learning starts, before the first TD3 update; the actor target
    /// is then set to the cloned actor (0: none, Algorithm 1). Needs `warmup = "expert"`.
    pub bc_updates: u64,
    /// The hand-written law behind `warmup = "expert"`, `bc_updates` and `td3.bc_anchor`:
    /// `expert` (the potential-field baseline) or `tangent` (the tangent guide; guidance only).
    pub teacher: Guide,
    /// The tangent teacher's margin round every threat, turn radii at N_z max (default 1).
    pub tangent_margin: f64,
    /// Observation spec (`eq10` guidance; `eq11` or `eq11+impact` aiming); default by task.
    pub obs_spec: Option<ObsSpec>,
    /// Start from this run's (or checkpoint directory's) networks: the paper's transfer.
    pub init: Option<PathBuf>,
    /// Reward: `kind` (sparse, base, advice), `potential_scale`, `lambda_adv`; its `gamma`
    /// is always the learner's `td3.gamma`.
    pub reward: RewardParams,
    /// Simulator parameters of the offline env (eta_turn / tau and their per-episode
    /// randomisation ranges, wind, gusts); a link SITL has its own.
    pub sim: SimParams,
    /// TD3 hyperparameters, resolved from `hp` and the task; file values override.
    pub td3: Td3Config,
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            task: Task::Guidance,
            preset: Preset::Paper,
            env: "offline".into(),
            hp: HpSet::Paper,
            seed: 0,
            episodes: 1000,
            total_steps: 0,
            max_wall_s: 0.0,
            checkpoint_every: 50,
            keep_actors: false,
            num_envs: 1,
            warmup: WarmupPolicy::Random,
            bc_updates: 0,
            teacher: Guide::Expert,
            tangent_margin: expert::TANGENT_MARGIN_TURN_RADII,
            obs_spec: None,
            init: None,
            reward: RewardParams::default(),
            sim: SimParams::default(),
            td3: Td3Config::paper(),
        }
    }
}

/// The `td3` table of hp `paper`: Table 1 with the task's networks (Tables 2-3 or 4-5).
pub fn hp_paper(task: Task) -> Td3Config {
    match task {
        Task::Guidance => Td3Config::paper(),
        Task::Aiming => Td3Config::paper_aiming(),
    }
}

/// The `td3` table of hp `fast`: what trained to the paper's success soonest in wall-clock on
/// the 2-core machine (measurements in docs/hp-fast.md). Deviations from Table 1, and why:
/// - networks 2 hidden layers of 128 (actor input 64, critic inputs 64) instead of 8 / 4 of
///   256: an update costs about a tenth, and the low-dimensional tasks do not need the depth;
/// - `train_every` K = 2 instead of 100: with updates that cheap, more of them per env step
///   learn in fewer episodes (Table 1's K = 100 does ~5 updates in a small-preset episode);
/// - `policy_delay` 2 instead of 10 (TD3's original value): the actor moves 5x more often;
/// - `tau` 0.005 (TD3's) instead of 0.01: steadier targets at 50x the update rate;
/// - `learning_rate` 3e-4 instead of 1e-3: the usual TD3 / CleanRL rate, steadier at this update
///   rate;
/// - `buffer_size` 200,000 instead of 100,000: room for more episodes at the same memory;
/// - `learning_starts` 2,000 instead of 128, with the expert as the warm-up policy (set in
///   [`TrainConfig`]'s resolution): the buffer starts with successful approaches, so the sparse
///   terminal reward is seen from the first update, and a 4-episode run stays short.
///
/// Guidance only (small-preset measurements in docs/hp-fast.md, "Guidance: gamma"):
/// - `gamma` 0.998 instead of 0.99: a small guidance episode is ~300 decisions (paper ~1600),
///   and at 0.99 the +1 of reaching R_tgt is worth 0.99^300 = 0.05 from the start; seed 11 never
///   learned at 0.99 (400 episodes of 1000-step circling) and reached 0.96 at 0.998.
///
/// Aiming only (small-preset measurements in docs/hp-fast.md, "Aiming"):
/// - `gamma` 0.95 instead of 0.99: a flown aiming episode is ~11 decisions, so a horizon of ~20
///   is enough, and the critic's values (about -Phi(s) under PBRS, the +-1 of a release or a
///   miss on top) settle faster through the 1000-step circling timeouts of the first learned
///   actors;
/// - `learning_starts` 10,000 instead of 2,000: 2,000 steps are only ~13 expert episodes, two
///   of them the expert's own 1000-step timeouts; 10,000 holds ~100 expert approaches.
///
/// Together they shorten the post-warm-up dip: success(100) >= 0.8 by episode 250-300 instead
/// of 350-400, 400 episodes in 65-84 s instead of 105-131 s (the old set does recover by 400).
pub fn hp_fast(task: Task) -> Td3Config {
    let common = Td3Config {
        tau: 0.005,
        learning_rate: 3e-4,
        batch_size: 128,
        buffer_size: 200_000,
        train_every: 2,
        learning_starts: 2_000,
        policy_delay: 2,
        actor_input: 64,
        actor_hidden_width: 128,
        actor_hidden_layers: 2,
        critic_input: 64,
        critic_hidden_width: 128,
        critic_hidden_layers: 2,
        ..Td3Config::paper()
    };
    match task {
        Task::Guidance => Td3Config {
            gamma: 0.998,
            ..common
        },
        Task::Aiming => Td3Config {
            gamma: 0.95,
            learning_starts: 10_000,
            ..common
        },
    }
}

/// The trainer's environment string, parsed.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum EnvKind {
    /// The in-process flight controller.
    Offline,
    /// A lockstep SITL at this connection string.
    Link(String),
}

impl EnvKind {
    /// Parses `offline` or `link:CONN`.
    pub fn parse(s: &str) -> Result<Self, String> {
        if s == "offline" {
            Ok(EnvKind::Offline)
        } else if let Some(c) = s.strip_prefix("link:") {
            crate::link::Conn::parse(c).map_err(|e| format!("env `{s}`: {e}"))?;
            Ok(EnvKind::Link(c.to_string()))
        } else {
            Err(format!(
                "env `{s}`: expected offline or link:CONN (e.g. link:udpout:127.0.0.1:14550)"
            ))
        }
    }
}

/// Flags of `skydrop train` that override the file (None: not given).
#[derive(Debug, Clone, Default)]
pub struct TrainFlags {
    /// `--task`.
    pub task: Option<Task>,
    /// `--preset`.
    pub preset: Option<Preset>,
    /// `--reward`.
    pub reward: Option<RewardKind>,
    /// `--env`.
    pub env: Option<String>,
    /// `--hp`.
    pub hp: Option<HpSet>,
    /// `--seed`.
    pub seed: Option<u64>,
    /// `--episodes`.
    pub episodes: Option<u64>,
    /// `--total-steps`.
    pub total_steps: Option<u64>,
    /// `--max-wall-s`.
    pub max_wall_s: Option<f64>,
    /// `--config FILE.toml`.
    pub config: Option<PathBuf>,
    /// `--out DIR` (the run directory itself).
    pub out: Option<PathBuf>,
    /// `--init CHECKPOINT`.
    pub init: Option<PathBuf>,
    /// `--resume RUN_DIR`.
    pub resume: Option<PathBuf>,
    /// `--checkpoint-every EPISODES`.
    pub checkpoint_every: Option<u64>,
    /// `--num-envs N`.
    pub num_envs: Option<usize>,
    /// The command line, for the model card.
    pub command: String,
}

/// Errors of the trainer, by the exit code they map to.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// Bad flags or configuration (exit 2).
    #[error("{0}")]
    Usage(String),
    /// A checkpoint that cannot be used: corrupt, or of another run (exit 3).
    #[error("checkpoint {}: {message}", path.display())]
    Checkpoint {
        /// The checkpoint directory.
        path: PathBuf,
        /// What is wrong with it.
        message: String,
    },
    /// The environment failed for good (exit 3).
    #[error("{0}")]
    Env(String),
    /// Files, networks or the buffer failed (exit 3).
    #[error("{0}")]
    Io(String),
}

impl TrainError {
    /// The process exit code.
    pub fn exit_code(&self) -> i32 {
        match self {
            TrainError::Usage(_) => 2,
            _ => 3,
        }
    }
}

fn io(what: impl std::fmt::Display) -> impl FnOnce(std::io::Error) -> TrainError {
    move |e| TrainError::Io(format!("{what}: {e}"))
}

fn td3_err(e: Td3Error) -> TrainError {
    TrainError::Io(format!("networks: {e}"))
}

fn per_err(e: PerError) -> TrainError {
    TrainError::Io(format!("replay buffer: {e}"))
}

impl TrainConfig {
    /// Parses a TOML text, naming any unknown or mistyped field, and resolves the `td3`
    /// table over the base of `hp` (after `flags`) and the task.
    pub fn resolve(text: &str, origin: &str, flags: &TrainFlags) -> Result<Self, TrainError> {
        let table: toml::Table =
            toml::from_str(text).map_err(|e| TrainError::Usage(format!("{origin}: {e}")))?;
        let mut cfg: TrainConfig =
            toml::from_str(text).map_err(|e| TrainError::Usage(format!("{origin}: {e}")))?;
        if let Some(v) = flags.task {
            cfg.task = v;
        }
        if let Some(v) = flags.preset {
            cfg.preset = v;
        }
        if let Some(v) = flags.reward {
            cfg.reward.kind = v;
        }
        if let Some(v) = &flags.env {
            cfg.env = v.clone();
        }
        if let Some(v) = flags.hp {
            cfg.hp = v;
        }
        if let Some(v) = flags.seed {
            cfg.seed = v;
        }
        if let Some(v) = flags.episodes {
            cfg.episodes = v;
        }
        if let Some(v) = flags.total_steps {
            cfg.total_steps = v;
        }
        if let Some(v) = flags.max_wall_s {
            cfg.max_wall_s = v;
        }
        if let Some(v) = flags.checkpoint_every {
            cfg.checkpoint_every = v;
        }
        if let Some(v) = flags.num_envs {
            cfg.num_envs = v;
        }
        if let Some(v) = &flags.init {
            cfg.init = Some(v.clone());
        }
        // td3: the hp set's table for the task, then the file's td3 keys over it.
        let base = match cfg.hp {
            HpSet::Paper => hp_paper(cfg.task),
            HpSet::Fast => hp_fast(cfg.task),
        };
        let mut td3 =
            toml::Table::try_from(&base).map_err(|e| TrainError::Usage(format!("td3: {e}")))?;
        if let Some(toml::Value::Table(t)) = table.get("td3") {
            for (k, v) in t {
                td3.insert(k.clone(), v.clone());
            }
        }
        cfg.td3 = toml::Value::Table(td3)
            .try_into()
            .map_err(|e| TrainError::Usage(format!("{origin}: td3: {e}")))?;
        // The warm-up of hp fast is the expert unless the file chose one.
        if cfg.hp == HpSet::Fast && !table.contains_key("warmup") {
            cfg.warmup = WarmupPolicy::Expert;
        }
        let reward_gamma = table
            .get("reward")
            .and_then(|r| r.get("gamma"))
            .and_then(|g| g.as_float());
        if let Some(g) = reward_gamma {
            if (g - cfg.td3.gamma).abs() > 1e-12 {
                return Err(TrainError::Usage(format!("{origin}: reward.gamma {g} differs from td3.gamma {} (PBRS needs the learner's gamma)", cfg.td3.gamma)));
            }
        }
        cfg.reward.gamma = cfg.td3.gamma;
        let spec = cfg.obs_spec.unwrap_or(if cfg.task == Task::Guidance {
            ObsSpec::Eq10
        } else {
            ObsSpec::Eq11
        });
        if spec.task() != cfg.task {
            return Err(TrainError::Usage(format!(
                "obs_spec {} is not a {} observation",
                spec.name(),
                cfg.task.name()
            )));
        }
        cfg.obs_spec = Some(spec);
        cfg.validate()?;
        Ok(cfg)
    }

    fn validate(&self) -> Result<(), TrainError> {
        let bad = |m: String| Err(TrainError::Usage(m));
        let kind = EnvKind::parse(&self.env).map_err(TrainError::Usage)?;
        if self.num_envs == 0 || self.num_envs > 64 {
            return bad(format!("num_envs {} must be in 1..=64", self.num_envs));
        }
        if matches!(kind, EnvKind::Link(_)) && self.num_envs != 1 {
            return bad("num_envs > 1 needs the offline env (one link is one vehicle)".into());
        }
        if self.bc_updates > 0 && self.warmup != WarmupPolicy::Expert {
            return bad(format!(
                "bc_updates {} needs warmup = \"expert\" (behaviour cloning imitates the warm-up's actions)",
                self.bc_updates
            ));
        }
        if self.teacher == Guide::Tangent && self.task != Task::Guidance {
            return bad(
                "teacher = \"tangent\" is a guidance law; aiming's teacher is the expert".into(),
            );
        }
        if !(self.tangent_margin > 0.0 && self.tangent_margin.is_finite()) {
            return bad(format!(
                "tangent_margin {} must be > 0",
                self.tangent_margin
            ));
        }
        if !(self.max_wall_s >= 0.0 && self.max_wall_s.is_finite()) {
            return bad(format!("max_wall_s {} must be >= 0", self.max_wall_s));
        }
        if self.td3.train_every == 0 {
            return bad("td3.train_every must be positive".into());
        }
        if self.td3.buffer_size < self.td3.batch_size {
            return bad(format!(
                "td3.buffer_size {} is smaller than td3.batch_size {}",
                self.td3.buffer_size, self.td3.batch_size
            ));
        }
        for (name, r) in [
            ("sim.eta_turn_range", self.sim.eta_turn_range),
            ("sim.tau_range", self.sim.tau_range),
        ] {
            if let Some([lo, hi]) = r {
                if !(lo > 0.0 && lo <= hi && hi.is_finite()) {
                    return bad(format!("{name} [{lo}, {hi}] must be 0 < lo <= hi"));
                }
            }
        }
        Ok(())
    }

    /// The observation spec (resolved).
    pub fn spec(&self) -> ObsSpec {
        self.obs_spec.unwrap_or(if self.task == Task::Guidance {
            ObsSpec::Eq10
        } else {
            ObsSpec::Eq11
        })
    }

    /// The networks' shape.
    pub fn shape(&self) -> NetShape {
        NetShape::new(&self.td3, self.spec().dim(), 1)
    }

    /// The environment configuration.
    pub fn env_config(&self) -> EnvConfig {
        let mut c = EnvConfig::new(self.preset, self.task, self.reward);
        c.sim = self.sim.clone();
        c.obs_spec = self.spec();
        c
    }

    /// The resolved config as TOML.
    pub fn to_toml(&self) -> Result<String, TrainError> {
        toml::to_string(self).map_err(|e| TrainError::Io(format!("config.toml: {e}")))
    }
}

// ---------------------------------------------------------------------------------------
// Run directory: metrics.csv and checkpoints
// ---------------------------------------------------------------------------------------

/// The columns of `metrics.csv`, in order (docs/design.md).
pub const METRICS_COLUMNS: [&str; 11] = [
    "global_step",
    "episode",
    "charts/episodic_return",
    "charts/episodic_length",
    "charts/success_rate_100",
    "charts/SPS",
    "losses/qf1_loss",
    "losses/qf2_loss",
    "losses/actor_loss",
    "losses/qf1_values",
    "wall_s",
];

/// The latest losses (CleanRL logs the last update's values).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct LastLosses {
    /// `losses/qf1_loss`.
    pub qf1: Option<f32>,
    /// `losses/qf2_loss`.
    pub qf2: Option<f32>,
    /// `losses/actor_loss` of the last actor update.
    pub actor: Option<f32>,
    /// `losses/qf1_values`.
    pub qf1_values: Option<f32>,
}

impl LastLosses {
    fn record(&mut self, s: &UpdateStats) {
        self.qf1 = Some(s.qf1_loss);
        self.qf2 = Some(s.qf2_loss);
        self.qf1_values = Some(s.qf1_values);
        if let Some(a) = s.actor_loss {
            self.actor = Some(a);
        }
    }
}

/// The counters and RNG of a checkpoint (`state.json`).
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Progress {
    /// Format version.
    pub version: u32,
    /// Task of the run (a checkpoint of another task is refused).
    pub task: Task,
    /// Preset of the run.
    pub preset: Preset,
    /// Observation spec of the run.
    pub obs_spec: ObsSpec,
    /// Network shape of the run.
    pub shape: NetShape,
    /// Episodes finished.
    pub episode: u64,
    /// Env steps taken.
    pub global_step: u64,
    /// Training wall time so far, s (over all resumes).
    pub wall_s: f64,
    /// Outcomes of the last (at most) 100 episodes, for `charts/success_rate_100`.
    pub recent: VecDeque<bool>,
    /// Last logged losses.
    pub losses: LastLosses,
    /// Whether the behaviour-cloning start (`bc_updates`) has run.
    #[serde(default)]
    pub bc_done: bool,
    /// The run RNG.
    pub rng: ChaCha8Rng,
}

const PROGRESS_VERSION: u32 = 1;

/// One row of `metrics.csv`, written by the `csv` crate through serde (the column names
/// are [`METRICS_COLUMNS`]; an empty loss cell before learning starts).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MetricsLine {
    /// Env steps so far.
    pub global_step: u64,
    /// Episodes finished.
    pub episode: u64,
    /// Return of the episode.
    #[serde(rename = "charts/episodic_return")]
    pub episodic_return: f64,
    /// Steps of the episode.
    #[serde(rename = "charts/episodic_length")]
    pub episodic_length: u64,
    /// Success rate over the last 100 episodes.
    #[serde(rename = "charts/success_rate_100")]
    pub success_rate_100: f64,
    /// Env steps per second of this session.
    #[serde(rename = "charts/SPS")]
    pub sps: u64,
    /// Last critic 1 loss.
    #[serde(rename = "losses/qf1_loss")]
    pub qf1_loss: Option<f32>,
    /// Last critic 2 loss.
    #[serde(rename = "losses/qf2_loss")]
    pub qf2_loss: Option<f32>,
    /// Last actor loss.
    #[serde(rename = "losses/actor_loss")]
    pub actor_loss: Option<f32>,
    /// Last mean Q1 of the batch.
    #[serde(rename = "losses/qf1_values")]
    pub qf1_values: Option<f32>,
    /// Training wall time so far, s (ms resolution).
    pub wall_s: f64,
}

fn csv_io(path: &Path) -> impl FnOnce(csv::Error) -> TrainError + '_ {
    move |e| TrainError::Io(format!("{}: {e}", path.display()))
}

/// Cuts `metrics.csv` back to the rows of episodes <= `episode` (atomically; a torn last
/// row of a killed run is dropped).
fn cut_metrics(path: &Path, episode: u64) -> Result<(), TrainError> {
    let kept = match fs::File::open(path) {
        Ok(f) => {
            let mut r = csv::ReaderBuilder::new().flexible(true).from_reader(f);
            let h = r.headers().map_err(csv_io(path))?.clone();
            if !h.is_empty() && h.iter().ne(METRICS_COLUMNS) {
                return Err(TrainError::Io(format!(
                    "{}: unexpected header `{}`",
                    path.display(),
                    h.iter().collect::<Vec<_>>().join(",")
                )));
            }
            let mut kept = Vec::new();
            for rec in r.records() {
                // A torn last line: too few cells, or an unreadable one.
                let Ok(rec) = rec else { continue };
                let ep = rec.get(1).and_then(|s| s.parse::<u64>().ok());
                if rec.len() == METRICS_COLUMNS.len() && ep.is_some_and(|e| e <= episode) {
                    kept.push(rec);
                }
            }
            kept
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Vec::new(),
        Err(e) => return Err(io(path.display())(e)),
    };
    let tmp = path.with_extension("csv.tmp");
    let mut w = csv::Writer::from_path(&tmp).map_err(csv_io(&tmp))?;
    w.write_record(METRICS_COLUMNS).map_err(csv_io(&tmp))?;
    for rec in &kept {
        w.write_record(rec).map_err(csv_io(&tmp))?;
    }
    w.flush().map_err(io(tmp.display()))?;
    drop(w);
    fs::rename(&tmp, path).map_err(io(path.display()))
}

/// Appends rows to `metrics.csv`, flushing each.
struct MetricsWriter {
    /// The `csv` crate's writer (the header only into a new file).
    out: csv::Writer<fs::File>,
}

impl MetricsWriter {
    fn open(path: &Path) -> Result<Self, TrainError> {
        let new = !path.exists();
        let file = fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(path)
            .map_err(io(path.display()))?;
        let mut out = csv::WriterBuilder::new()
            .has_headers(false)
            .from_writer(file);
        if new {
            out.write_record(METRICS_COLUMNS).map_err(csv_io(path))?;
            out.flush().map_err(io(path.display()))?;
        }
        Ok(Self { out })
    }

    #[allow(clippy::too_many_arguments)]
    fn row(
        &mut self,
        global_step: u64,
        episode: u64,
        ret: f64,
        len: u64,
        sr: f64,
        sps: u64,
        l: &LastLosses,
        wall_s: f64,
    ) -> Result<(), TrainError> {
        let line = MetricsLine {
            global_step,
            episode,
            episodic_return: ret,
            episodic_length: len,
            success_rate_100: sr,
            sps,
            qf1_loss: l.qf1,
            qf2_loss: l.qf2,
            actor_loss: l.actor,
            qf1_values: l.qf1_values,
            wall_s: (wall_s * 1000.0).round() / 1000.0,
        };
        self.out
            .serialize(line)
            .map_err(|e| TrainError::Io(format!("metrics.csv: {e}")))?;
        self.out.flush().map_err(io("metrics.csv"))
    }
}

/// The newest complete checkpoint directory of a run (`checkpoints/epNNNNNNNN`).
pub fn latest_checkpoint(run_or_ckpts: &Path) -> Option<PathBuf> {
    let dir = if run_or_ckpts.join("checkpoints").is_dir() {
        run_or_ckpts.join("checkpoints")
    } else {
        run_or_ckpts.to_path_buf()
    };
    let mut best: Option<(u64, PathBuf)> = None;
    for e in fs::read_dir(&dir).ok()?.flatten() {
        let name = e.file_name();
        let Some(n) = name
            .to_str()
            .and_then(|s| s.strip_prefix("ep"))
            .and_then(|s| s.parse::<u64>().ok())
        else {
            continue;
        };
        if best.as_ref().is_none_or(|(b, _)| n > *b) {
            best = Some((n, e.path()));
        }
    }
    best.map(|(_, p)| p)
}

/// Resolves `--init`: a run directory, its `checkpoints/` or one checkpoint directory.
pub fn init_dir(p: &Path) -> Result<PathBuf, TrainError> {
    if p.join("state.json").is_file() || p.join("critic.safetensors").is_file() {
        return Ok(p.to_path_buf());
    }
    latest_checkpoint(p).ok_or_else(|| TrainError::Checkpoint { path: p.into(), message: "no checkpoint there (expected a run directory, its checkpoints/ or a checkpoint directory)".into() })
}

/// For `--init` from checkpoint `dir`: None when its observation is `spec` (or it has no
/// `state.json`), `Some(its spec)` when that is a proper prefix of `spec` (the networks are
/// widened with zero weights for the new inputs); an error for any other observation.
fn init_widens(dir: &Path, spec: ObsSpec) -> Result<Option<ObsSpec>, TrainError> {
    let path = dir.join("state.json");
    if !path.is_file() {
        return Ok(None);
    }
    let bad = |m: String| TrainError::Checkpoint {
        path: dir.into(),
        message: format!("--init: {m}"),
    };
    let text = fs::read_to_string(&path).map_err(|e| bad(format!("state.json: {e}")))?;
    let v: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| bad(format!("state.json is corrupt: {e}")))?;
    let Some(got) = v.get("obs_spec") else {
        return Ok(None);
    };
    let from: ObsSpec = serde_json::from_value(got.clone())
        .map_err(|e| bad(format!("state.json obs_spec: {e}")))?;
    if from == spec {
        return Ok(None);
    }
    let (a, b) = (from.names(), spec.names());
    if a.len() < b.len() && b.starts_with(&a) {
        Ok(Some(from))
    } else {
        Err(bad(format!(
            "the checkpoint observes {}, the configuration {} (only an observation extended at its end can be widened)",
            from.name(),
            spec.name()
        )))
    }
}

fn save_checkpoint(
    run: &Path,
    td3: &Td3,
    replay: &PrioritizedReplay,
    progress: &Progress,
) -> Result<PathBuf, TrainError> {
    let ckpts = run.join("checkpoints");
    fs::create_dir_all(&ckpts).map_err(io(ckpts.display()))?;
    let tmp = ckpts.join(format!(
        ".tmp-ep{:08}-{}",
        progress.episode,
        std::process::id()
    ));
    if tmp.exists() {
        fs::remove_dir_all(&tmp).map_err(io(tmp.display()))?;
    }
    td3.save_checkpoint(&tmp).map_err(td3_err)?;
    replay.save(tmp.join("replay.bin")).map_err(per_err)?;
    let state = serde_json::to_string_pretty(progress)
        .map_err(|e| TrainError::Io(format!("state.json: {e}")))?;
    let sp = tmp.join("state.json");
    (|| -> std::io::Result<()> {
        let mut f = fs::File::create(&sp)?;
        f.write_all(state.as_bytes())?;
        f.sync_all()
    })()
    .map_err(io(sp.display()))?;
    let dst = ckpts.join(format!("ep{:08}", progress.episode));
    if dst.exists() {
        let old = ckpts.join(format!(
            ".old-ep{:08}-{}",
            progress.episode,
            std::process::id()
        ));
        fs::rename(&dst, &old).map_err(io(dst.display()))?;
        let _ = fs::remove_dir_all(&old);
    }
    fs::rename(&tmp, &dst).map_err(io(dst.display()))?;
    // Keep the two newest.
    let mut eps: Vec<(u64, PathBuf)> = fs::read_dir(&ckpts)
        .map_err(io(ckpts.display()))?
        .flatten()
        .filter_map(|e| {
            e.file_name()
                .to_str()
                .and_then(|s| s.strip_prefix("ep"))
                .and_then(|s| s.parse::<u64>().ok())
                .map(|n| (n, e.path()))
        })
        .collect();
    eps.sort();
    if eps.len() > 2 {
        for (_, p) in &eps[..eps.len() - 2] {
            let _ = fs::remove_dir_all(p);
        }
    }
    Ok(dst)
}

fn load_checkpoint(
    dir: &Path,
    cfg: &TrainConfig,
) -> Result<(Td3, PrioritizedReplay, Progress), TrainError> {
    let bad = |m: String| TrainError::Checkpoint {
        path: dir.into(),
        message: m,
    };
    let text =
        fs::read_to_string(dir.join("state.json")).map_err(|e| bad(format!("state.json: {e}")))?;
    let p: Progress =
        serde_json::from_str(&text).map_err(|e| bad(format!("state.json is corrupt: {e}")))?;
    if p.version != PROGRESS_VERSION {
        return Err(bad(format!(
            "state.json version {} (this build reads {PROGRESS_VERSION})",
            p.version
        )));
    }
    let shape = cfg.shape();
    if p.task != cfg.task || p.preset != cfg.preset || p.obs_spec != cfg.spec() {
        return Err(bad(format!(
            "made for {} {} {}, the configuration says {} {} {}",
            p.preset,
            p.task.name(),
            p.obs_spec.name(),
            cfg.preset,
            cfg.task.name(),
            cfg.spec().name()
        )));
    }
    if p.shape != shape {
        return Err(bad(format!(
            "network shape {:?} differs from the configuration's {:?}",
            p.shape, shape
        )));
    }
    let td3 = Td3::load_checkpoint(dir, cfg.td3.clone(), shape).map_err(|e| bad(e.to_string()))?;
    let replay = PrioritizedReplay::load(dir.join("replay.bin"))
        .map_err(|e| bad(format!("replay.bin: {e}")))?;
    if replay.obs_dim() != cfg.spec().dim() || replay.action_dim() != 1 {
        return Err(bad(format!(
            "replay.bin holds obs {} / action {}, the run needs {} / 1",
            replay.obs_dim(),
            replay.action_dim(),
            cfg.spec().dim()
        )));
    }
    if cfg.td3.bc_anchor > 0.0 && !replay.has_expert_actions() {
        return Err(bad(format!(
            "replay.bin was written before the buffer recorded the expert's actions (format 1); td3.bc_anchor = {} needs them: resume with bc_anchor = 0, or start a new run",
            cfg.td3.bc_anchor
        )));
    }
    Ok((td3, replay, p))
}

fn machine() -> serde_json::Value {
    let cpu = fs::read_to_string("/proc/cpuinfo").ok().and_then(|t| {
        t.lines()
            .find(|l| l.starts_with("model name"))
            .and_then(|l| l.split(':').nth(1))
            .map(|s| s.trim().to_string())
    });
    let cores = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1);
    serde_json::json!({ "cpu": cpu, "cores": cores })
}

fn git_commit() -> Option<String> {
    let o = std::process::Command::new("git")
        .args(["rev-parse", "HEAD"])
        .stderr(std::process::Stdio::null())
        .output()
        .ok()?;
    o.status
        .success()
        .then(|| String::from_utf8_lossy(&o.stdout).trim().to_string())
        .filter(|s| !s.is_empty())
}

fn write_model(
    run: &Path,
    cfg: &TrainConfig,
    td3: &Td3,
    p: &Progress,
    command: &str,
) -> Result<(), TrainError> {
    write_model_at(&run.join("actor.safetensors"), cfg, td3, p, command)
}

/// The online actor and its card at `path` (`.json` beside it).
fn write_model_at(
    path: &Path,
    cfg: &TrainConfig,
    td3: &Td3,
    p: &Progress,
    command: &str,
) -> Result<(), TrainError> {
    td3.save_actor(path).map_err(td3_err)?;
    let spec = cfg.spec();
    let preset = cfg.preset.config();
    let mut training = serde_json::json!({
        "command": command,
        "seed": cfg.seed,
        "env": cfg.env,
        "env_steps": p.global_step,
        "episodes": p.episode,
        "updates": td3.critic_updates(),
        "actor_updates": td3.actor_updates(),
        "wall_time_s": p.wall_s,
        "machine": machine(),
    });
    if cfg.max_wall_s > 0.0 {
        training["max_wall_s"] = serde_json::json!(cfg.max_wall_s);
        training["hit_wall_cap"] =
            serde_json::json!(p.wall_s >= cfg.max_wall_s && p.episode < cfg.episodes);
    }
    if let Some(c) = git_commit() {
        training["commit"] = serde_json::Value::String(c);
    }
    let mut hp =
        serde_json::to_value(&cfg.td3).map_err(|e| TrainError::Io(format!("actor.json: {e}")))?;
    hp["name"] = serde_json::Value::String(cfg.hp.name().into());
    let card = ModelCard {
        task: cfg.task,
        preset: cfg.preset,
        obs: ObsCard {
            spec,
            names: spec.names().iter().map(|s| s.to_string()).collect(),
            scales: spec.scales(&preset),
        },
        action: ActionCard {
            name: "n_z".into(),
            scale: preset.nz_max,
        },
        actor_layers: td3.shape().actor_layers(),
        activation: "tanh".into(),
        reward: Some(reward_name(cfg.reward.kind).into()),
        hp,
        training,
        evaluation: None,
    };
    crate::output::write_json_atomic(&ModelCard::path_for(path), &card)
        .map_err(|e| TrainError::Io(e.to_string()))
}

/// Lower-case reward name.
pub fn reward_name(k: RewardKind) -> &'static str {
    match k {
        RewardKind::Sparse => "sparse",
        RewardKind::Base => "base",
        RewardKind::Advice => "advice",
    }
}

// ---------------------------------------------------------------------------------------
// Environments
// ---------------------------------------------------------------------------------------

/// One training environment: offline or over a link (which can reconnect).
enum TrainEnv {
    Offline(Box<OfflineEnv>),
    Link(Box<LinkEnv>, String),
}

impl TrainEnv {
    fn new(kind: &EnvKind, cfg: EnvConfig) -> Result<Self, EnvError> {
        Ok(match kind {
            EnvKind::Offline => TrainEnv::Offline(Box::new(OfflineEnv::offline(cfg))),
            EnvKind::Link(c) => TrainEnv::Link(Box::new(LinkEnv::link(c, cfg)?), c.clone()),
        })
    }
    fn reset(&mut self, seed: u32) -> Result<(), EnvError> {
        match self {
            TrainEnv::Offline(e) => e.reset(seed).map(|_| ()),
            TrainEnv::Link(e, _) => e.reset(seed).map(|_| ()),
        }
    }
    fn step(&mut self, a: f32) -> Result<StepOut, EnvError> {
        match self {
            TrainEnv::Offline(e) => e.step(a),
            TrainEnv::Link(e, _) => e.step(a),
        }
    }
    fn obs(&self) -> &[f32] {
        match self {
            TrainEnv::Offline(e) => e.obs(),
            TrainEnv::Link(e, _) => e.obs(),
        }
    }
    /// The teacher's normalised action for the current state.
    fn teacher(&self, guide: Guide, tangent_margin: f64) -> f32 {
        let (task, nz_max, k, g, d) = match self {
            TrainEnv::Offline(e) => (
                e.task,
                e.cfg.preset.nz_max,
                *e.kinematics(),
                e.geom.as_ref(),
                e.derived(),
            ),
            TrainEnv::Link(e, _) => (
                e.task,
                e.cfg.preset.nz_max,
                *e.kinematics(),
                e.geom.as_ref(),
                e.derived(),
            ),
        };
        match (g, d) {
            (Some(g), Some(d)) => crate::mdp::nz_action(
                expert::command_with(guide, tangent_margin, task, &k, g, d, nz_max),
                nz_max,
            ),
            _ => 0.0,
        }
    }
    /// A link env opens a fresh socket to the same SITL.
    fn reconnect(&mut self) -> Result<(), EnvError> {
        if let TrainEnv::Link(e, c) = self {
            let cfg = e.cfg.clone();
            **e = LinkEnv::link(c, cfg)?;
        }
        Ok(())
    }
}

/// The transitions of one episode, stored in the replay buffer when it ends.
#[derive(Default)]
struct EpisodeBuf {
    obs: Vec<f32>,
    actions: Vec<f32>,
    /// The expert's action in each state (the anchor of `td3.bc_anchor`).
    expert: Vec<f32>,
    rewards: Vec<f32>,
    next_obs: Vec<f32>,
    terminated: Vec<bool>,
    ret: f64,
}

impl EpisodeBuf {
    fn clear(&mut self) {
        self.obs.clear();
        self.actions.clear();
        self.expert.clear();
        self.rewards.clear();
        self.next_obs.clear();
        self.terminated.clear();
        self.ret = 0.0;
    }
    fn len(&self) -> usize {
        self.rewards.len()
    }
    fn store(&self, replay: &mut PrioritizedReplay) -> Result<(), PerError> {
        let o = replay.obs_dim();
        for j in 0..self.len() {
            let slot = replay.push(
                &self.obs[j * o..(j + 1) * o],
                &self.actions[j..j + 1],
                self.rewards[j],
                &self.next_obs[j * o..(j + 1) * o],
                self.terminated[j],
            )?;
            replay.set_expert(slot, &self.expert[j..j + 1])?;
        }
        Ok(())
    }
}

fn scenario_seed(rng: &mut ChaCha8Rng) -> u32 {
    rng.random_range(0..7_000_000u32)
}

// ---------------------------------------------------------------------------------------
// The loop
// ---------------------------------------------------------------------------------------

/// What a finished (or stopped) run reports.
#[derive(Debug, Clone)]
pub struct TrainSummary {
    /// The run directory.
    pub run_dir: PathBuf,
    /// Episodes finished.
    pub episodes: u64,
    /// Env steps taken.
    pub global_step: u64,
    /// Critic updates.
    pub updates: u64,
    /// Success rate of the last 100 episodes.
    pub success_rate_100: f64,
    /// Stopped by Ctrl-C (checkpointed, not finished).
    pub interrupted: bool,
}

fn unix_time() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0)
}

/// Resolves flags + file into the run's configuration and directory.
pub fn prepare(flags: &TrainFlags) -> Result<(TrainConfig, PathBuf, bool), TrainError> {
    if let Some(run) = &flags.resume {
        if flags.out.is_some() {
            return Err(TrainError::Usage(
                "--resume RUN_DIR is the run directory: drop --out".into(),
            ));
        }
        let p = run.join("config.toml");
        let text = fs::read_to_string(&p).map_err(|e| {
            TrainError::Usage(format!(
                "--resume {}: cannot read config.toml: {e}",
                run.display()
            ))
        })?;
        let cfg = TrainConfig::resolve(&text, &p.display().to_string(), flags)?;
        return Ok((cfg, run.clone(), true));
    }
    let (text, origin) = match &flags.config {
        Some(p) => (
            fs::read_to_string(p)
                .map_err(|e| TrainError::Usage(format!("--config {}: {e}", p.display())))?,
            p.display().to_string(),
        ),
        None => {
            let missing: Vec<&str> = [
                ("--task", flags.task.is_none()),
                ("--preset", flags.preset.is_none()),
                ("--reward", flags.reward.is_none()),
                ("--env", flags.env.is_none()),
                ("--hp", flags.hp.is_none()),
                ("--seed", flags.seed.is_none()),
            ]
            .iter()
            .filter(|(_, m)| *m)
            .map(|(f, _)| *f)
            .collect();
            if !missing.is_empty() {
                return Err(TrainError::Usage(format!(
                    "missing {} (give them, or --config FILE.toml, or --resume RUN_DIR)",
                    missing.join(", ")
                )));
            }
            (String::new(), "flags".to_string())
        }
    };
    let cfg = TrainConfig::resolve(&text, &origin, flags)?;
    let dir = match &flags.out {
        Some(d) => d.clone(),
        None => PathBuf::from("runs").join(format!(
            "{}-{}__{}__{}__{}",
            cfg.preset,
            cfg.task.name(),
            reward_name(cfg.reward.kind),
            cfg.seed,
            unix_time()
        )),
    };
    if dir.join("metrics.csv").exists() || dir.join("checkpoints").exists() {
        return Err(TrainError::Usage(format!(
            "{} already holds a run: continue it with --resume {0}, or choose another --out",
            dir.display()
        )));
    }
    Ok((cfg, dir, false))
}

/// Runs `skydrop train` until the planned episodes (or steps) are done, or `stop` is set
/// (Ctrl-C: checkpoint and return).
pub fn run(flags: &TrainFlags, stop: Arc<AtomicBool>) -> Result<TrainSummary, TrainError> {
    let (cfg, run_dir, resuming) = prepare(flags)?;
    fs::create_dir_all(&run_dir).map_err(io(run_dir.display()))?;
    let env_kind = EnvKind::parse(&cfg.env).map_err(TrainError::Usage)?;
    let shape = cfg.shape();
    let spec = cfg.spec();
    let o = spec.dim();
    let command = if flags.command.is_empty() {
        "skydrop train".to_string()
    } else {
        flags.command.clone()
    };

    // Learner, replay buffer and counters: from the checkpoint, or fresh.
    let (mut td3, mut replay, mut p) = if resuming {
        let ck = latest_checkpoint(&run_dir).ok_or_else(|| TrainError::Checkpoint {
            path: run_dir.join("checkpoints"),
            message: "no checkpoint to resume from (the run stopped before its first checkpoint)"
                .into(),
        })?;
        let (t, r, p) = load_checkpoint(&ck, &cfg)?;
        cut_metrics(&run_dir.join("metrics.csv"), p.episode)?;
        eprintln!(
            "resume: {} at episode {}, step {}",
            ck.display(),
            p.episode,
            p.global_step
        );
        (t, r, p)
    } else {
        let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
        let net_seed: u64 = rng.random();
        let mut t = Td3::new(cfg.td3.clone(), shape.clone(), net_seed)
            .map_err(|e| TrainError::Usage(format!("td3: {e}")))?;
        if let Some(init) = &cfg.init {
            let d = init_dir(init)?;
            let widen = init_widens(&d, spec)?;
            t.load_networks_widening(&d, widen.is_some())
                .map_err(|e| TrainError::Checkpoint {
                    path: d.clone(),
                    message: format!("--init: {e}"),
                })?;
            eprintln!("init: networks from {}", d.display());
            if let Some(from) = widen {
                eprintln!(
                    "init: observation {} -> {}: the {} new inputs start with zero weights",
                    from.name(),
                    spec.name(),
                    spec.dim() - from.dim()
                );
            }
        }
        let r = PrioritizedReplay::new(cfg.td3.buffer_size, o, 1, cfg.td3.per_alpha)
            .map_err(per_err)?;
        let p = Progress {
            version: PROGRESS_VERSION,
            task: cfg.task,
            preset: cfg.preset,
            obs_spec: spec,
            shape: shape.clone(),
            episode: 0,
            global_step: 0,
            wall_s: 0.0,
            recent: VecDeque::new(),
            losses: LastLosses::default(),
            bc_done: false,
            rng,
        };
        (t, r, p)
    };
    let cfg_text = cfg.to_toml()?;
    let cfg_tmp = run_dir.join(".config.toml.tmp");
    fs::write(&cfg_tmp, &cfg_text).map_err(io(cfg_tmp.display()))?;
    fs::rename(&cfg_tmp, run_dir.join("config.toml")).map_err(io("config.toml"))?;

    let capped = |p: &Progress| cfg.max_wall_s > 0.0 && p.wall_s >= cfg.max_wall_s;
    let done = |p: &Progress| {
        p.episode >= cfg.episodes
            || (cfg.total_steps > 0 && p.global_step >= cfg.total_steps)
            || capped(p)
    };
    let summary = |p: &Progress, td3: &Td3, interrupted: bool| TrainSummary {
        run_dir: run_dir.clone(),
        episodes: p.episode,
        global_step: p.global_step,
        updates: td3.critic_updates(),
        success_rate_100: success_rate(&p.recent),
        interrupted,
    };
    if done(&p) {
        eprintln!(
            "train: {} already has {} episodes ({} steps): nothing to do",
            run_dir.display(),
            p.episode,
            p.global_step
        );
        if !run_dir.join("actor.safetensors").exists() {
            write_model(&run_dir, &cfg, &td3, &p, &command)?;
        }
        return Ok(summary(&p, &td3, false));
    }
    eprintln!(
        "train: {} {} reward {} hp {} env {} seed {} -> {}\n  td3: {:?}",
        cfg.preset,
        cfg.task.name(),
        reward_name(cfg.reward.kind),
        cfg.hp.name(),
        cfg.env,
        cfg.seed,
        run_dir.display(),
        cfg.td3
    );
    let mut metrics = MetricsWriter::open(&run_dir.join("metrics.csv"))?;

    // Environments, each on its first episode.
    let env_cfg = cfg.env_config();
    let mut envs = Vec::with_capacity(cfg.num_envs);
    for _ in 0..cfg.num_envs {
        let mut e = TrainEnv::new(&env_kind, env_cfg.clone())
            .map_err(|e| TrainError::Env(format!("{}: {e}", cfg.env)))?;
        let s = scenario_seed(&mut p.rng);
        e.reset(s)
            .map_err(|e| TrainError::Env(format!("{}: reset: {e}", cfg.env)))?;
        envs.push(e);
    }
    let mut bufs: Vec<EpisodeBuf> = (0..cfg.num_envs).map(|_| EpisodeBuf::default()).collect();

    let bar = indicatif::ProgressBar::new(cfg.episodes);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{elapsed_precise} [{bar:30}] {pos}/{len} episodes  {msg}",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar())
        .progress_chars("=> "),
    );
    bar.set_position(p.episode);
    let t_start = Instant::now();
    let wall0 = p.wall_s;
    let (step0, upd0) = (p.global_step, td3.critic_updates());
    let mut batch = Batch::default();
    let mut action = [0.0f32; 1];
    let mut last_ckpt_episode = p.episode;
    let mut interrupted = false;

    // total_steps is checked when an episode ends (it stops after that episode).
    'outer: while p.episode < cfg.episodes {
        for i in 0..envs.len() {
            if stop.load(Ordering::Relaxed) {
                interrupted = true;
                break 'outer;
            }
            // Action: warm-up policy, then the actor plus exploration noise (Eq. 36).
            let obs = envs[i].obs();
            let expert_action = envs[i].teacher(cfg.teacher, cfg.tangent_margin);
            action[0] = if (p.global_step as usize) < cfg.td3.learning_starts {
                match cfg.warmup {
                    WarmupPolicy::Random => p.rng.random_range(-1.0f32..=1.0),
                    WarmupPolicy::Expert => {
                        let a = f64::from(expert_action)
                            + cfg.td3.exploration_noise * crate::td3::gaussian(&mut p.rng);
                        a.clamp(-1.0, 1.0) as f32
                    }
                    WarmupPolicy::Actor => td3.explore(obs, &mut p.rng).map_err(td3_err)?[0],
                }
            } else {
                td3.explore(obs, &mut p.rng).map_err(td3_err)?[0]
            };
            let b = &mut bufs[i];
            b.obs.extend_from_slice(envs[i].obs());
            let out = match envs[i].step(action[0]) {
                Ok(s) => s,
                Err(e) => {
                    // A dead link: drop the episode, reconnect, or checkpoint and stop.
                    eprintln!("train: env step failed ({e}): episode dropped");
                    b.clear();
                    if let Err(e2) = reconnect(&mut envs[i], &mut p.rng) {
                        p.wall_s = wall0 + t_start.elapsed().as_secs_f64();
                        let ck = save_checkpoint(&run_dir, &td3, &replay, &p)?;
                        bar.abandon();
                        return Err(TrainError::Env(format!(
                            "{}: the vehicle stopped answering ({e2}); checkpointed at episode {} ({}); continue with `skydrop train --resume {}`",
                            cfg.env,
                            p.episode,
                            ck.display(),
                            run_dir.display()
                        )));
                    }
                    continue;
                }
            };
            p.global_step += 1;
            b.actions.push(action[0]);
            b.expert.push(expert_action);
            b.rewards.push(out.reward as f32);
            b.next_obs.extend_from_slice(envs[i].obs());
            b.terminated.push(out.terminated);
            b.ret += out.reward;

            // Algorithm 1: one critic update every K env steps (the actor every N_delayed-th).
            if p.global_step as usize >= cfg.td3.learning_starts
                && replay.len() >= cfg.td3.batch_size
                && p.global_step.is_multiple_of(cfg.td3.train_every as u64)
            {
                let beta = annealed_beta(
                    cfg.td3.per_beta0,
                    p.episode as f64 / cfg.episodes.max(1) as f64,
                );
                if cfg.bc_updates > 0 && !p.bc_done {
                    // Behaviour cloning on the warm-up's transitions (all of them expert +
                    // noise: the mean of the noisy actions is the expert's).
                    let mut first = None;
                    let mut last = 0.0;
                    for _ in 0..cfg.bc_updates {
                        replay
                            .sample_into(cfg.td3.batch_size, beta, &mut p.rng, &mut batch)
                            .map_err(per_err)?;
                        last = td3.bc_step(&batch.obs, &batch.actions).map_err(td3_err)?;
                        first.get_or_insert(last);
                    }
                    td3.sync_actor_target().map_err(td3_err)?;
                    p.bc_done = true;
                    let msg = format!(
                        "behaviour cloning: {} steps on {} warm-up transitions, loss {:.4} -> {last:.4}",
                        cfg.bc_updates,
                        replay.len(),
                        first.unwrap_or(last)
                    );
                    if bar.is_hidden() {
                        eprintln!("{msg}");
                    } else {
                        bar.println(msg);
                    }
                }
                replay
                    .sample_into(cfg.td3.batch_size, beta, &mut p.rng, &mut batch)
                    .map_err(per_err)?;
                let st = td3.update(&batch, &mut p.rng).map_err(td3_err)?;
                replay
                    .update_priorities(&batch.indices, &st.td_abs)
                    .map_err(per_err)?;
                p.losses.record(&st);
            }

            if out.terminated || out.truncated {
                b.store(&mut replay).map_err(per_err)?;
                let (ret, len) = (b.ret, b.len() as u64);
                b.clear();
                p.episode += 1;
                p.recent.push_back(out.outcome == Some(Outcome::Success));
                if p.recent.len() > 100 {
                    p.recent.pop_front();
                }
                let el = t_start.elapsed().as_secs_f64();
                p.wall_s = wall0 + el;
                let sps = ((p.global_step - step0) as f64 / el.max(1e-9)) as u64;
                let ups = (td3.critic_updates() - upd0) as f64 / el.max(1e-9);
                let sr = success_rate(&p.recent);
                metrics.row(
                    p.global_step,
                    p.episode,
                    ret,
                    len,
                    sr,
                    sps,
                    &p.losses,
                    p.wall_s,
                )?;
                bar.set_position(p.episode);
                bar.set_message(format!(
                    "{sps} steps/s  {ups:.1} updates/s  success(100) {:.0}%",
                    100.0 * sr
                ));
                if cfg.checkpoint_every > 0
                    && p.episode.is_multiple_of(cfg.checkpoint_every)
                    && !done(&p)
                {
                    save_checkpoint(&run_dir, &td3, &replay, &p)?;
                    last_ckpt_episode = p.episode;
                    if cfg.keep_actors {
                        let dir = run_dir.join("actors");
                        fs::create_dir_all(&dir).map_err(io(dir.display()))?;
                        let f = dir.join(format!("ep{:08}.safetensors", p.episode));
                        write_model_at(&f, &cfg, &td3, &p, &command)?;
                    }
                    if bar.is_hidden() {
                        eprintln!("episode {}/{}  step {}  {sps} steps/s  {ups:.1} updates/s  success(100) {:.0}%", p.episode, cfg.episodes, p.global_step, 100.0 * sr);
                    }
                }
                if done(&p) {
                    break 'outer;
                }
                let s = scenario_seed(&mut p.rng);
                if let Err(e) = envs[i].reset(s) {
                    eprintln!("train: reset failed ({e})");
                    if let Err(e2) = reconnect(&mut envs[i], &mut p.rng) {
                        let ck = save_checkpoint(&run_dir, &td3, &replay, &p)?;
                        bar.abandon();
                        return Err(TrainError::Env(format!(
                            "{}: the vehicle stopped answering ({e2}); checkpointed at episode {} ({}); continue with `skydrop train --resume {}`",
                            cfg.env,
                            p.episode,
                            ck.display(),
                            run_dir.display()
                        )));
                    }
                }
            }
        }
    }
    bar.finish_and_clear();
    p.wall_s = wall0 + t_start.elapsed().as_secs_f64();
    if interrupted {
        // Episodes in progress are dropped: the checkpoint holds finished episodes only.
        let ck = save_checkpoint(&run_dir, &td3, &replay, &p)?;
        eprintln!("train: interrupted at episode {}; checkpoint {}; continue with `skydrop train --resume {}`", p.episode, ck.display(), run_dir.display());
        return Ok(summary(&p, &td3, true));
    }
    if last_ckpt_episode != p.episode || latest_checkpoint(&run_dir).is_none() {
        save_checkpoint(&run_dir, &td3, &replay, &p)?;
    }
    write_model(&run_dir, &cfg, &td3, &p, &command)?;
    eprintln!(
        "train: done{}: {} episodes, {} steps, {} updates, {:.1} s, success(100) {:.0}%; model {}",
        if capped(&p) && p.episode < cfg.episodes {
            " (wall-clock cap reached)"
        } else {
            ""
        },
        p.episode,
        p.global_step,
        td3.critic_updates(),
        p.wall_s,
        100.0 * success_rate(&p.recent),
        run_dir.join("actor.safetensors").display()
    );
    Ok(summary(&p, &td3, false))
}

/// A failed env: reconnect (link) and start a new episode, three tries.
fn reconnect(env: &mut TrainEnv, rng: &mut ChaCha8Rng) -> Result<(), EnvError> {
    let mut last = None;
    for attempt in 0..3 {
        if attempt > 0 {
            std::thread::sleep(std::time::Duration::from_millis(500));
        }
        match env.reconnect().and_then(|_| env.reset(scenario_seed(rng))) {
            Ok(()) => return Ok(()),
            Err(e) => last = Some(e),
        }
    }
    Err(last.unwrap_or_else(|| EnvError::Timeout("reconnect".into())))
}

fn success_rate(recent: &VecDeque<bool>) -> f64 {
    if recent.is_empty() {
        0.0
    } else {
        recent.iter().filter(|&&s| s).count() as f64 / recent.len() as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn init_widens_only_an_observation_extended_at_its_end() {
        let d = tempfile::tempdir().expect("tmp");
        // No state.json (a bare network directory): load as it is.
        assert_eq!(init_widens(d.path(), ObsSpec::Eq10Width).unwrap(), None);
        let state = |spec: &str| {
            fs::write(
                d.path().join("state.json"),
                format!("{{\"version\": 1, \"obs_spec\": \"{spec}\"}}"),
            )
            .unwrap()
        };
        state("eq10");
        assert_eq!(init_widens(d.path(), ObsSpec::Eq10).unwrap(), None);
        assert_eq!(
            init_widens(d.path(), ObsSpec::Eq10Width).unwrap(),
            Some(ObsSpec::Eq10)
        );
        state("eq10+width");
        let e = init_widens(d.path(), ObsSpec::Eq10)
            .unwrap_err()
            .to_string();
        assert!(e.contains("eq10+width") && e.contains("widened"), "{e}");
        state("eq11");
        assert!(init_widens(d.path(), ObsSpec::Eq10Width).is_err());
        // eq11 -> eq11+impact is a prefix too.
        assert_eq!(
            init_widens(d.path(), ObsSpec::Eq11Impact).unwrap(),
            Some(ObsSpec::Eq11)
        );
        state("eq99");
        assert!(init_widens(d.path(), ObsSpec::Eq10).is_err());
        fs::write(d.path().join("state.json"), "{not json").unwrap();
        assert!(init_widens(d.path(), ObsSpec::Eq10).is_err());
    }

    #[test]
    fn unknown_fields_are_named() {
        let e = resolve_err("episodez = 3\n");
        assert!(e.contains("episodez"), "{e}");
        let e = resolve_err("[td3]\nbatchsize = 3\n");
        assert!(e.contains("batchsize"), "{e}");
        let e = resolve_err("[reward]\nkind = \"dense\"\n");
        assert!(e.contains("dense"), "{e}");
    }

    /// A config file's text resolved with no flags.
    fn resolve(text: &str) -> Result<TrainConfig, TrainError> {
        TrainConfig::resolve(text, "f", &TrainFlags::default())
    }

    /// The error message of a config file that must not resolve.
    fn resolve_err(text: &str) -> String {
        resolve(text).unwrap_err().to_string()
    }

    #[test]
    fn the_teacher_is_read_round_trips_and_is_guidance_only() {
        let c = resolve("teacher = \"tangent\"\n").expect("resolves");
        assert_eq!(c.teacher, Guide::Tangent);
        assert_eq!(c.tangent_margin, 1.0);
        let back = resolve(&c.to_toml().expect("toml")).expect("re-reads");
        assert_eq!(back.teacher, Guide::Tangent);
        assert_eq!(resolve("").expect("resolves").teacher, Guide::Expert);
        let e = resolve_err("task = \"aiming\"\nteacher = \"tangent\"\n");
        assert!(e.contains("teacher"), "{e}");
        let c = resolve("teacher = \"tangent\"\ntangent_margin = 2.0\n").expect("resolves");
        assert_eq!(c.tangent_margin, 2.0);
        let e = resolve_err("tangent_margin = -1.0\n");
        assert!(e.contains("tangent_margin"), "{e}");
        let e = resolve_err("teacher = \"oracle\"\n");
        assert!(e.contains("oracle"), "{e}");
    }

    #[test]
    fn hp_resolution_and_round_trip() {
        let flags = TrainFlags {
            hp: Some(HpSet::Fast),
            task: Some(Task::Aiming),
            ..Default::default()
        };
        let c = TrainConfig::resolve("[td3]\nbatch_size = 16\n", "f", &flags).expect("resolves");
        assert_eq!(c.td3.batch_size, 16);
        assert_eq!(c.td3.train_every, hp_fast(Task::Aiming).train_every);
        assert_eq!(c.warmup, WarmupPolicy::Expert);
        assert_eq!(c.obs_spec, Some(ObsSpec::Eq11));
        // Aiming's own gamma and warm-up (docs/hp-fast.md); PBRS follows the learner's gamma.
        assert_eq!(c.td3.gamma, 0.95);
        assert_eq!(c.td3.learning_starts, 10_000);
        assert_eq!(c.reward.gamma, 0.95);
        let g = hp_fast(Task::Guidance);
        assert_eq!((g.gamma, g.learning_starts), (0.998, 2_000));
        assert_eq!(
            Td3Config {
                gamma: 0.998,
                learning_starts: 2_000,
                ..hp_fast(Task::Aiming)
            },
            g
        );
        let back = TrainConfig::resolve(&c.to_toml().expect("toml"), "c", &TrainFlags::default())
            .expect("re-reads");
        assert_eq!(back, c);
        let p = TrainConfig::resolve("task = \"aiming\"\n", "f", &TrainFlags::default())
            .expect("resolves");
        assert_eq!(p.td3, Td3Config::paper_aiming());
    }

    #[test]
    fn metrics_cut_keeps_rows_up_to_the_checkpoint() {
        let d = tempfile::tempdir().expect("tmp");
        let m = d.path().join("metrics.csv");
        fs::write(
            &m,
            format!(
                "{}\n10,1,0,10,0,1,,,,,0.1\n20,2,0,10,0,1,,,,,0.2\n30,3,0,1",
                METRICS_COLUMNS.join(",")
            ),
        )
        .expect("write");
        cut_metrics(&m, 1).expect("cut");
        let t = fs::read_to_string(&m).expect("read");
        assert_eq!(t.lines().count(), 2, "{t}");
        assert!(t.ends_with("10,1,0,10,0,1,,,,,0.1\n"));
        // The writer appends to it, and the rows read back through serde.
        let mut w = MetricsWriter::open(&m).expect("open");
        let l = LastLosses {
            qf1: Some(0.25),
            ..LastLosses::default()
        };
        w.row(30, 2, -1.5, 20, 0.5, 100, &l, 1.23456).expect("row");
        let rows: Vec<MetricsLine> = csv::Reader::from_path(&m)
            .expect("read")
            .deserialize()
            .collect::<Result<_, _>>()
            .expect("rows");
        assert_eq!(rows.len(), 2);
        assert_eq!(rows[1].qf1_loss, Some(0.25));
        assert_eq!(rows[1].actor_loss, None);
        assert_eq!(rows[1].wall_s, 1.235);
    }
}
