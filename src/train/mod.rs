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
//! # Layout
//! `config` (configuration, hp sets, flags, errors), `rundir` (metrics.csv, checkpoints,
//! the model and its card), `envs` (the envs the loop steps, the episode buffer), and here the
//! loop ([`run`]).
//!
//! Run directory (docs/design.md "Commands and files"): `config.toml` (resolved), `metrics.csv`
//! (one flushed row per finished episode), `checkpoints/epNNNNNNNN/` (the six networks and
//! both Adam states, `replay.bin`, `state.json` with the counters and the RNG), written into
//! a temporary directory and renamed, and on finish `actor.safetensors` + `actor.json`.
//! `--resume` restores a checkpoint exactly: a resumed run continues as the uninterrupted run
//! would have from that checkpoint (the same episodes, actions and updates).

use crate::env::{EnvConfig, EnvError, ImpactModel, LinkEnv, OfflineEnv, StepOut};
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

mod config;
mod envs;
mod rundir;

pub use config::*;
use envs::*;
pub use rundir::*;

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
        "train: {} {} reward {} hp {} env {} seed {} threads {} -> {}\n  td3: {:?}",
        cfg.preset,
        cfg.task.name(),
        reward_name(cfg.reward.kind),
        cfg.hp.name(),
        cfg.env,
        cfg.seed,
        crate::td3::update_threads(),
        run_dir.display(),
        cfg.td3
    );
    let metrics = MetricsWriter::open(&run_dir.join("metrics.csv"))?;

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
    let mut log = Log {
        metrics,
        bar,
        t_start: Instant::now(),
        wall0: p.wall_s,
        step0: p.global_step,
        upd0: td3.critic_updates(),
        run_dir: run_dir.clone(),
        command: command.clone(),
    };
    let mut batch = Batch::default();
    let anchor = AnchorBound::of(&cfg);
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
            // Act: warm-up policy, then the actor plus exploration noise (Eq. 36).
            let expert_action = envs[i].teacher(cfg.teacher, cfg.tangent_margin);
            action[0] = act(&cfg, &td3, &mut p, envs[i].obs(), expert_action)?;
            let b = &mut bufs[i];
            b.obs.extend_from_slice(envs[i].obs());
            let out = match envs[i].step(action[0]) {
                Ok(s) => s,
                Err(e) => {
                    // A dead link: drop the episode, reconnect, or checkpoint and stop.
                    eprintln!("train: env step failed ({e}): episode dropped");
                    b.clear();
                    if let Err(e2) = reconnect(&mut envs[i], &mut p.rng) {
                        return Err(link_dead(&cfg, &td3, &replay, &mut p, &log, e2));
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

            // Learn: Algorithm 1, one critic update every K env steps (the actor every
            // N_delayed-th), after the behaviour-cloning start when configured.
            learn(
                &cfg,
                anchor.as_ref(),
                &mut td3,
                &mut replay,
                &mut p,
                &mut batch,
                &log.bar,
            )?;

            if out.terminated || out.truncated {
                // End of episode: store it, log it, checkpoint on schedule.
                let success = out.outcome == Some(Outcome::Success);
                if end_episode(&cfg, &td3, &mut replay, &mut p, b, success, &mut log, &done)? {
                    last_ckpt_episode = p.episode;
                }
                if done(&p) {
                    break 'outer;
                }
                let s = scenario_seed(&mut p.rng);
                if let Err(e) = envs[i].reset(s) {
                    eprintln!("train: reset failed ({e})");
                    if let Err(e2) = reconnect(&mut envs[i], &mut p.rng) {
                        return Err(link_dead(&cfg, &td3, &replay, &mut p, &log, e2));
                    }
                }
            }
        }
    }
    log.bar.finish_and_clear();
    p.wall_s = log.wall0 + log.t_start.elapsed().as_secs_f64();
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

/// The loop's logging: `metrics.csv`, the progress bar, this session's clock, and where the
/// checkpoints and kept actors go.
struct Log {
    /// Appends one row per finished episode.
    metrics: MetricsWriter,
    /// Episodes done / planned, with the rates.
    bar: indicatif::ProgressBar,
    /// When this session's loop started (SPS and updates/s are per session).
    t_start: Instant,
    /// Training wall time before this session (resumes add to it).
    wall0: f64,
    /// Env steps before this session.
    step0: u64,
    /// Critic updates before this session.
    upd0: u64,
    /// The run directory.
    run_dir: PathBuf,
    /// The command line, for the kept actors' cards.
    command: String,
}

/// The end of an episode: its transitions into the replay buffer (whole), the counters and
/// the success window, one `metrics.csv` row, the bar, and every `checkpoint_every` episodes
/// (unless the run is `done`) a checkpoint and the kept actor. True when it checkpointed.
#[allow(clippy::too_many_arguments)]
fn end_episode(
    cfg: &TrainConfig,
    td3: &Td3,
    replay: &mut PrioritizedReplay,
    p: &mut Progress,
    b: &mut EpisodeBuf,
    success: bool,
    log: &mut Log,
    done: &dyn Fn(&Progress) -> bool,
) -> Result<bool, TrainError> {
    b.store(replay).map_err(per_err)?;
    let (ret, len) = (b.ret, b.len() as u64);
    b.clear();
    p.episode += 1;
    p.recent.push_back(success);
    if p.recent.len() > 100 {
        p.recent.pop_front();
    }
    let el = log.t_start.elapsed().as_secs_f64();
    p.wall_s = log.wall0 + el;
    let sps = ((p.global_step - log.step0) as f64 / el.max(1e-9)) as u64;
    let ups = (td3.critic_updates() - log.upd0) as f64 / el.max(1e-9);
    let sr = success_rate(&p.recent);
    log.metrics.row(
        p.global_step,
        p.episode,
        ret,
        len,
        sr,
        sps,
        &p.losses,
        p.wall_s,
    )?;
    log.bar.set_position(p.episode);
    log.bar.set_message(format!(
        "{sps} steps/s  {ups:.1} updates/s  success(100) {:.0}%",
        100.0 * sr
    ));
    if cfg.checkpoint_every == 0 || !p.episode.is_multiple_of(cfg.checkpoint_every) || done(p) {
        return Ok(false);
    }
    save_checkpoint(&log.run_dir, td3, replay, p)?;
    if cfg.keep_actors {
        let dir = log.run_dir.join("actors");
        fs::create_dir_all(&dir).map_err(io(dir.display()))?;
        let f = dir.join(format!("ep{:08}.safetensors", p.episode));
        write_model_at(&f, cfg, td3, p, &log.command)?;
    }
    if log.bar.is_hidden() {
        eprintln!(
            "episode {}/{}  step {}  {sps} steps/s  {ups:.1} updates/s  success(100) {:.0}%",
            p.episode,
            cfg.episodes,
            p.global_step,
            100.0 * sr
        );
    }
    Ok(true)
}

/// The vehicle stopped answering and reconnecting failed: checkpoint what is finished and
/// stop with the error that says how to continue (`--resume`).
fn link_dead(
    cfg: &TrainConfig,
    td3: &Td3,
    replay: &PrioritizedReplay,
    p: &mut Progress,
    log: &Log,
    e: EnvError,
) -> TrainError {
    p.wall_s = log.wall0 + log.t_start.elapsed().as_secs_f64();
    log.bar.abandon();
    match save_checkpoint(&log.run_dir, td3, replay, p) {
        Ok(ck) => TrainError::Env(format!(
            "{}: the vehicle stopped answering ({e}); checkpointed at episode {} ({}); continue with `skydrop train --resume {}`",
            cfg.env,
            p.episode,
            ck.display(),
            log.run_dir.display()
        )),
        Err(ck) => ck,
    }
}

/// `anchor_phi_los_max_deg` resolved once against the observation: where phi_los sits in it
/// (index and scale), the bound in radians and the anchor's factor past it.
#[derive(Debug, Clone, Copy)]
struct AnchorBound {
    idx: usize,
    scale: f64,
    max_rad: f64,
    outside: f32,
}

impl AnchorBound {
    /// None without a bound (or, never for the shipped specs, without phi_los observed).
    fn of(cfg: &TrainConfig) -> Option<Self> {
        let max_deg = cfg.anchor_phi_los_max_deg?;
        let spec = cfg.spec();
        let idx = spec.names().iter().position(|&n| n == "phi_los")?;
        let scale = *spec.scales(&cfg.env_config().preset).get(idx)?;
        Some(AnchorBound {
            idx,
            scale,
            max_rad: max_deg.to_radians(),
            outside: cfg.anchor_outside as f32,
        })
    }

    /// The anchor's factor on each sample of `batch` (`anchor_weights`): 1 where the state's
    /// |phi_los| is at most the bound, `outside` past it.
    fn fill(&self, batch: &mut Batch, obs_dim: usize) {
        batch.anchor_weights.clear();
        batch
            .anchor_weights
            .extend(batch.obs.chunks_exact(obs_dim).map(|o| {
                if (f64::from(o[self.idx]) * self.scale).abs() > self.max_rad {
                    self.outside
                } else {
                    1.0
                }
            }));
    }
}

/// One env step's action: the warm-up policy before `learning_starts` (random, the teacher
/// plus noise, or the actor), then the actor plus Gaussian exploration noise (Eq. 36).
fn act(
    cfg: &TrainConfig,
    td3: &Td3,
    p: &mut Progress,
    obs: &[f32],
    expert_action: f32,
) -> Result<f32, TrainError> {
    Ok(if (p.global_step as usize) < cfg.td3.learning_starts {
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
    })
}

/// After an env step: one critic update of a PER minibatch every `train_every` (K) steps once
/// learning has started (the actor every `policy_delay`-th, inside [`Td3::update`]), preceded
/// once by the behaviour-cloning start when `bc_updates` > 0; priorities updated from the TD
/// errors, beta annealed over the planned episodes.
fn learn(
    cfg: &TrainConfig,
    anchor: Option<&AnchorBound>,
    td3: &mut Td3,
    replay: &mut PrioritizedReplay,
    p: &mut Progress,
    batch: &mut Batch,
    bar: &indicatif::ProgressBar,
) -> Result<(), TrainError> {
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
                    .sample_into(cfg.td3.batch_size, beta, &mut p.rng, batch)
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
            .sample_into(cfg.td3.batch_size, beta, &mut p.rng, batch)
            .map_err(per_err)?;
        if let Some(a) = anchor {
            a.fill(batch, replay.obs_dim());
        }
        let st = td3.update(batch, &mut p.rng).map_err(td3_err)?;
        replay
            .update_priorities(&batch.indices, &st.td_abs)
            .map_err(per_err)?;
        p.losses.record(&st);
    }
    Ok(())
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
    fn the_companion_settings_reach_the_env_and_are_checked() {
        use crate::latency::LinkLatency;
        let c = resolve(
            "link_latency_ms = 150.0\nimpact_model = \"live\"\n[sim]\nlatency_ms = 150.0\n",
        )
        .expect("resolves");
        let e = c.env_config();
        assert_eq!(
            (e.link_latency, e.impact_model),
            (LinkLatency::Fixed(150.0), ImpactModel::Live)
        );
        // Saved and read back (the run's config.toml) it is the same configuration.
        let again = resolve(&c.to_toml().expect("toml")).expect("resolves");
        assert_eq!(again, c);
        let d = resolve("").expect("resolves").env_config();
        assert_eq!(
            (d.link_latency, d.impact_model),
            (LinkLatency::Fixed(0.0), ImpactModel::Cached)
        );
        let m = resolve("impact_model = \"live-mean\"\n").expect("resolves");
        assert_eq!(m.env_config().impact_model, ImpactModel::LiveMean);
        assert!(resolve_err("impact_model = \"psychic\"\n").contains("psychic"));
        let e = resolve_err("link_latency_ms = -1.0\n");
        assert!(e.contains("link_latency_ms"), "{e}");
    }

    #[test]
    fn the_offline_vehicle_may_be_px4() {
        use skydrop_sitl::fc::Personality;
        let c = resolve("personality = \"px4\"\n").expect("resolves");
        assert_eq!(c.env_config().personality, Personality::Px4);
        let again = resolve(&c.to_toml().expect("toml")).expect("resolves");
        assert_eq!(again, c);
        assert_eq!(
            resolve("").expect("resolves").env_config().personality,
            Personality::ArduPlane
        );
        assert!(resolve_err("personality = \"inav\"\n").contains("inav"));
        // A few PX4 episodes train as ArduPlane's do.
        let mut env = crate::env::OfflineEnv::offline(c.env_config());
        env.reset(3).expect("reset");
        let out = env.step(0.0).expect("step");
        assert!(out.reward.is_finite());
    }

    #[test]
    fn wider_aiming_starts_reach_the_offline_scenarios_and_are_checked() {
        use skydrop_sitl::scenario::{generate, SimParams, StartKind};
        let c = resolve("task = \"aiming\"\naim_phi_los_max_deg = 180.0\n").expect("resolves");
        let again = resolve(&c.to_toml().expect("toml")).expect("resolves");
        assert_eq!(again, c);
        let preset = c.env_config().preset;
        assert_eq!(preset.aim_phi_los_max_deg, 180.0);
        // Some starts now fly away from the target; the default keeps them within 60 deg.
        let phi_max = |p: &skydrop_sitl::preset::PresetConfig| {
            (0..500)
                .map(|seed| {
                    let s = generate(p, &SimParams::default(), seed, StartKind::Aiming, 584.0);
                    let los = (s.target[1] - s.start.e).atan2(s.target[0] - s.start.n);
                    skydrop_sitl::geo::wrap_pi(los - s.start.psi)
                        .abs()
                        .to_degrees()
                })
                .fold(0.0, f64::max)
        };
        assert!(phi_max(&preset) > 150.0);
        let default = resolve("task = \"aiming\"\n")
            .expect("resolves")
            .env_config()
            .preset;
        assert!(phi_max(&default) <= 60.0 + 1e-9);
        for bad in ["0.0", "181.0", "nan"] {
            let e = resolve_err(&format!("aim_phi_los_max_deg = {bad}\n"));
            assert!(e.contains("aim_phi_los_max_deg"), "{e}");
        }
        let e = resolve_err("env = \"link:udpout:127.0.0.1:1\"\naim_phi_los_max_deg = 90.0\n");
        assert!(e.contains("offline"), "{e}");
    }

    #[test]
    fn the_anchor_can_be_bounded_to_states_near_the_line_of_sight() {
        let c = resolve(
            "task = \"aiming\"\nhp = \"fast\"\nanchor_phi_los_max_deg = 90.0\nanchor_outside = 0.25\n[td3]\nbc_anchor = 0.4\n",
        )
        .expect("resolves");
        assert_eq!(
            (c.anchor_phi_los_max_deg, c.anchor_outside),
            (Some(90.0), 0.25)
        );
        let again = resolve(&c.to_toml().expect("toml")).expect("resolves");
        assert_eq!(again, c);
        // phi_los is the fifth value of the aiming observation, scaled by pi.
        let bound = AnchorBound::of(&c).expect("phi_los observed");
        let (idx, scale) = (bound.idx, bound.scale);
        assert_eq!(idx, 4);
        assert!((scale - std::f64::consts::PI).abs() < 1e-12, "{scale}");
        let obs_dim = c.spec().dim();
        // Three states at phi_los 80, -100 and 170 deg: 1, then 0.25 twice.
        let mut batch = Batch::default();
        for deg in [80.0f64, -100.0, 170.0] {
            let mut o = vec![0.0f32; obs_dim];
            o[idx] = (deg.to_radians() / scale) as f32;
            batch.obs.extend(o);
        }
        bound.fill(&mut batch, obs_dim);
        assert_eq!(batch.anchor_weights, vec![1.0, 0.25, 0.25]);
        let wider = AnchorBound {
            max_rad: 175f64.to_radians(),
            outside: 0.0,
            ..bound
        };
        wider.fill(&mut batch, obs_dim);
        assert_eq!(batch.anchor_weights, vec![1.0, 1.0, 1.0]);
        for bad in ["0.0", "181.0", "nan"] {
            let e = resolve_err(&format!(
                "anchor_phi_los_max_deg = {bad}\n[td3]\nbc_anchor = 0.4\n"
            ));
            assert!(e.contains("anchor_phi_los_max_deg"), "{e}");
        }
        for bad in ["-0.1", "1.5", "nan"] {
            let e = resolve_err(&format!("anchor_outside = {bad}\n"));
            assert!(e.contains("anchor_outside"), "{e}");
        }
        // Without an anchor there is nothing to bound.
        let e = resolve_err("anchor_phi_los_max_deg = 90.0\n[td3]\nbc_anchor = 0.0\n");
        assert!(e.contains("bc_anchor"), "{e}");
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
