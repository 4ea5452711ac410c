//! The run directory: `metrics.csv`, the checkpoints (`checkpoints/epNNNNNNNN/`, written into
//! a temporary directory and renamed), the resume cut, and the finished model with its card.

use super::*;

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
    pub(crate) fn record(&mut self, s: &UpdateStats) {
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

pub(crate) const PROGRESS_VERSION: u32 = 1;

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

pub(crate) fn csv_io(path: &Path) -> impl FnOnce(csv::Error) -> TrainError + '_ {
    move |e| TrainError::Io(format!("{}: {e}", path.display()))
}

/// Cuts `metrics.csv` back to the rows of episodes <= `episode` (atomically; a torn last
/// row of a killed run is dropped).
pub(crate) fn cut_metrics(path: &Path, episode: u64) -> Result<(), TrainError> {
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
pub(crate) struct MetricsWriter {
    /// The `csv` crate's writer (the header only into a new file).
    pub(crate) out: csv::Writer<fs::File>,
}

impl MetricsWriter {
    pub(crate) fn open(path: &Path) -> Result<Self, TrainError> {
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
    pub(crate) fn row(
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
pub(crate) fn init_widens(dir: &Path, spec: ObsSpec) -> Result<Option<ObsSpec>, TrainError> {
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

pub(crate) fn save_checkpoint(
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

pub(crate) fn load_checkpoint(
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

pub(crate) fn machine() -> serde_json::Value {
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

pub(crate) fn git_commit() -> Option<String> {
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

pub(crate) fn write_model(
    run: &Path,
    cfg: &TrainConfig,
    td3: &Td3,
    p: &Progress,
    command: &str,
) -> Result<(), TrainError> {
    write_model_at(&run.join("actor.safetensors"), cfg, td3, p, command)
}

/// The online actor and its card at `path` (`.json` beside it).
pub(crate) fn write_model_at(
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
        "threads": crate::td3::update_threads(),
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
