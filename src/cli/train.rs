//! `skydrop train`: its flags, handed to [`crate::train::run`].

use super::*;

/// `skydrop train`. Without --config or --resume, --task, --preset, --reward, --env, --hp and
/// --seed are required; flags override the config file's values.
#[derive(Debug, Clone, clap::Args)]
pub struct TrainArgs {
    /// Task to train.
    #[arg(long, value_enum)]
    pub task: Option<TaskArg>,
    /// Scenario preset.
    #[arg(long, value_enum)]
    pub preset: Option<PresetArg>,
    /// Reward: sparse, base (sparse + PBRS) or advice (base + advice penalty).
    #[arg(long, value_enum)]
    pub reward: Option<RewardArg>,
    /// Environment: offline (in-process) or link:CONN (a skydrop-sitl --lockstep), e.g. link:udpout:127.0.0.1:14550.
    #[arg(long)]
    pub env: Option<String>,
    /// Hyperparameters: paper (Table 1) or fast (docs/hp-fast.md).
    #[arg(long, value_enum)]
    pub hp: Option<HpSet>,
    /// Seed of the run's RNG (scenario seeds, noise, sampling, network init).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Planned episodes (the run's total; with --resume, the new total).
    #[arg(long)]
    pub episodes: Option<u64>,
    /// Also stop after the episode in which this many env steps are reached.
    #[arg(long)]
    pub total_steps: Option<u64>,
    /// Also stop after the episode in which the run's training wall time (over all
    /// resumes) reaches this many seconds (a wall-clock cap; 0: none).
    #[arg(long)]
    pub max_wall_s: Option<f64>,
    /// TOML configuration (train::TrainConfig; unknown fields are errors).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Run directory (default runs/{preset}-{task}__{reward}__{seed}__{unix_time}/).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Start from another run's networks (a run directory, its checkpoints/ or one checkpoint).
    #[arg(long)]
    pub init: Option<PathBuf>,
    /// Continue a run from its latest checkpoint (needs no other flag).
    #[arg(long)]
    pub resume: Option<PathBuf>,
    /// Checkpoint every this many episodes (0: only at the end and on Ctrl-C).
    #[arg(long)]
    pub checkpoint_every: Option<u64>,
    /// Environments stepped together (offline only).
    #[arg(long)]
    pub num_envs: Option<usize>,
    /// Threads of the update (default: the machine's cores). With 2 or more the two critics
    /// run on two threads; the run's results are the same bits at any N.
    #[arg(long, value_parser = clap::value_parser!(u64).range(1..=256))]
    pub threads: Option<u64>,
}

/// `skydrop train` (blocking; `stop` is set by Ctrl-C).
pub fn run_train(a: TrainArgs, stop: std::sync::Arc<std::sync::atomic::AtomicBool>) -> i32 {
    let threads = a.threads.map_or_else(
        || {
            std::thread::available_parallelism()
                .map(|n| n.get())
                .unwrap_or(1)
        },
        |n| n as usize,
    );
    crate::td3::set_update_threads(threads);
    let flags = TrainFlags {
        task: a.task.map(Into::into),
        preset: a.preset.map(Into::into),
        reward: a.reward.map(Into::into),
        env: a.env,
        hp: a.hp,
        seed: a.seed,
        episodes: a.episodes,
        total_steps: a.total_steps,
        max_wall_s: a.max_wall_s,
        config: a.config,
        out: a.out,
        init: a.init,
        resume: a.resume,
        checkpoint_every: a.checkpoint_every,
        num_envs: a.num_envs,
        command: std::env::args().collect::<Vec<_>>().join(" "),
    };
    report(
        crate::train::run(&flags, stop)
            .map(|_| 0)
            .map_err(|e| CliError::Coded {
                message: e.to_string(),
                code: e.exit_code(),
            }),
    )
}
