//! The trainer's configuration: [`TrainConfig`] (TOML, one doc line per field, defaults,
//! unknown fields rejected), the hyperparameter sets ([`hp_paper`], [`hp_fast`]), the env kind,
//! the command-line flags and the trainer's errors.

use super::*;
use skydrop_sitl::envelope::MAX_LATENCY_MS;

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
    /// The link latency the companion compensates, ms (as `fly --link-latency-ms`; 0: none):
    /// observations, rewards and the release are of the state predicted for when an action
    /// acts. A fixed value: set it to `sim.latency_ms` when that is fixed.
    pub link_latency_ms: f64,
    /// The impact predictor (`cached` or `live`, as `fly --impact-model`).
    pub impact_model: ImpactModel,
    /// Aiming starts (offline): the largest |phi_los| on the R_tgt circle, deg (default: the
    /// preset's, 60; up to 180, an aircraft flying away from the target: a go-around).
    pub aim_phi_los_max_deg: Option<f64>,
    /// The expert anchor (`td3.bc_anchor`) holds in full only in states with |phi_los| at most
    /// this, deg (default: in every state). Past it, as after a missed pass, the expert's
    /// pursuit circles at N_z max; there the anchor is `anchor_outside` times as strong.
    pub anchor_phi_los_max_deg: Option<f64>,
    /// The anchor's weight past `anchor_phi_los_max_deg`, as a fraction of `td3.bc_anchor`, in
    /// [0, 1] (default 0: no anchor there).
    pub anchor_outside: f64,
    /// The offline vehicle's autopilot, `ardupilot` (the default) or `px4`: the env flies it
    /// as `fly` does (a link SITL has its own `--personality`).
    pub personality: skydrop_sitl::fc::Personality,
    /// Reward: `kind` (sparse, base, advice), `potential_scale`, `lambda_adv`, `precision`; its `gamma`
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
            link_latency_ms: 0.0,
            impact_model: ImpactModel::Cached,
            aim_phi_los_max_deg: None,
            anchor_phi_los_max_deg: None,
            anchor_outside: 0.0,
            personality: Default::default(),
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

pub(crate) fn io(what: impl std::fmt::Display) -> impl FnOnce(std::io::Error) -> TrainError {
    move |e| TrainError::Io(format!("{what}: {e}"))
}

pub(crate) fn td3_err(e: Td3Error) -> TrainError {
    TrainError::Io(format!("networks: {e}"))
}

pub(crate) fn per_err(e: PerError) -> TrainError {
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

    pub(crate) fn validate(&self) -> Result<(), TrainError> {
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
        if !(0.0..=MAX_LATENCY_MS).contains(&self.link_latency_ms) {
            return bad(format!(
                "link_latency_ms {} must be in [0, {MAX_LATENCY_MS}]",
                self.link_latency_ms
            ));
        }
        if !(0.0..=1.0).contains(&self.anchor_outside) {
            return bad(format!(
                "anchor_outside {} must be in [0, 1]",
                self.anchor_outside
            ));
        }
        // The two angle keys: (0, 180] deg.
        let half_turn = |v: f64| v > 0.0 && v <= 180.0;
        if let Some(v) = self.anchor_phi_los_max_deg {
            if !half_turn(v) {
                return bad(format!("anchor_phi_los_max_deg {v} must be in (0, 180]"));
            }
            if self.td3.bc_anchor <= 0.0 {
                return bad(format!(
                    "anchor_phi_los_max_deg {v} bounds the expert anchor, but td3.bc_anchor is 0"
                ));
            }
        }
        if let Some(v) = self.aim_phi_los_max_deg {
            if !half_turn(v) {
                return bad(format!("aim_phi_los_max_deg {v} must be in (0, 180]"));
            }
            if self.env != "offline" {
                return bad(format!(
                    "aim_phi_los_max_deg is of the offline env's scenarios; env {} generates its own",
                    self.env
                ));
            }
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
        c.link_latency = crate::latency::LinkLatency::Fixed(self.link_latency_ms);
        c.impact_model = self.impact_model;
        c.personality = self.personality;
        if let Some(v) = self.aim_phi_los_max_deg {
            c.preset.aim_phi_los_max_deg = v;
        }
        c
    }

    /// The resolved config as TOML.
    pub fn to_toml(&self) -> Result<String, TrainError> {
        toml::to_string(self).map_err(|e| TrainError::Io(format!("config.toml: {e}")))
    }
}
