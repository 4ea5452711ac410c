//! Command-line front end: `skydrop demo|fly|train|eval|plot` (docs/design.md "Commands and files").
//!
//! Exit codes of `fly` and `demo`: 0 success, 1 flown but failed, 2 usage error, 3 could not be
//! flown (no link, no target, bad model).

use crate::companion::{self, FlightReport, FlyConfig, ReleaseMethod, SetpointForm};
use crate::eval::{EvalConfig, EvalTask, PolicySource};
use crate::expert::{Guide, TANGENT_MARGIN_TURN_RADII};
use crate::link::{parse_key, Conn, Session};
use crate::mdp::{RewardKind, Task};
use crate::output::{plot_trajectory, FlightResult, PolicyKind, TlogWriter, TrajectoryPlot};
use crate::policy::{default_model_path, ExpertPolicy, ModelPolicy, TaskPolicy};
use crate::train::{HpSet, TrainFlags};
use clap::{Parser, Subcommand, ValueEnum};
use skydrop_sitl::geo::Ned;
use skydrop_sitl::preset::{Preset, PresetConfig};
use skydrop_sitl::scenario::{ScenarioFile, SimParams};
use std::path::{Path, PathBuf};
use std::time::Duration;

/// Exit code: the mission was flown but failed.
pub const EXIT_FAILED: i32 = 1;
/// Exit code: usage error.
pub const EXIT_USAGE: i32 = 2;
/// Exit code: the mission could not be flown.
pub const EXIT_CANNOT_FLY: i32 = 3;

/// skydrop: a policy autopilot companion for fixed-wing air delivery.
#[derive(Debug, Parser)]
#[command(name = "skydrop", version, about, long_about = None)]
pub struct Cli {
    /// What to do.
    #[command(subcommand)]
    pub cmd: Command,
}

/// Which policy flies.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum PolicyArg {
    /// The trained actors (models/<preset>-<task>.safetensors by default).
    Model,
    /// The hand-written expert baseline.
    Expert,
    /// The hand-written tangent guide (the training teacher), with the expert's aiming.
    Tangent,
}

/// Setpoint form.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum SetpointArg {
    /// Coordinated-turn bank, SET_ATTITUDE_TARGET type_mask 254 (ArduPlane).
    Bank,
    /// Body yaw rate (PX4 style).
    YawRate,
}

/// Subcommands.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Fly one mission against the built-in SITL in lockstep over loopback UDP (ends by itself).
    Demo(DemoArgs),
    /// Fly the mission over a MAVLink link (built-in SITL, ArduPlane SITL, a telemetry radio).
    Fly(FlyArgs),
    /// Train a PER-TD3 policy for one task (offline or over a lockstep SITL link).
    Train(TrainArgs),
    /// Monte Carlo evaluation of a policy on one task or on full missions.
    Eval(EvalArgs),
    /// Draw the figures of a run directory (training curves) or an eval directory (Monte Carlo).
    Plot(PlotArgs),
    /// Average saved actors of one task parameter by parameter (stochastic weight averaging,
    /// e.g. a run's `actors/` snapshots) into one model with its card.
    Average(AverageArgs),
}

/// Task names of `train`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum TaskArg {
    /// Long-distance guidance past the threats into R_tgt.
    Guidance,
    /// Near-end aiming and release.
    Aiming,
}

impl From<TaskArg> for Task {
    fn from(t: TaskArg) -> Self {
        match t {
            TaskArg::Guidance => Task::Guidance,
            TaskArg::Aiming => Task::Aiming,
        }
    }
}

/// Reward names.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum RewardArg {
    /// Eq. 13 only: +1 success, -1 failure.
    Sparse,
    /// Sparse + potential-based shaping (Eq. 18).
    Base,
    /// Base + the advice penalty.
    Advice,
}

impl From<RewardArg> for RewardKind {
    fn from(r: RewardArg) -> Self {
        match r {
            RewardArg::Sparse => RewardKind::Sparse,
            RewardArg::Base => RewardKind::Base,
            RewardArg::Advice => RewardKind::Advice,
        }
    }
}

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
}

/// Which policy `eval` flies when no model is given.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum EvalPolicyArg {
    /// The models given, or the shipped models/<preset>-<task>.safetensors.
    Model,
    /// The hand-written expert baseline.
    Expert,
    /// The hand-written tangent guide (the training teacher), with the expert's aiming.
    Tangent,
}

/// `skydrop eval`.
#[derive(Debug, Clone, clap::Args)]
pub struct EvalArgs {
    /// What to evaluate: one task from its own start, or full missions.
    #[arg(long, value_enum)]
    pub task: EvalTask,
    /// Scenario preset.
    #[arg(long, value_enum, default_value = "paper")]
    pub preset: PresetArg,
    /// The model (guidance/aiming; for mission, the guidance model, the aiming one named with
    /// `guidance` replaced by `aiming`).
    #[arg(long, conflicts_with_all = ["guidance_model", "aiming_model"])]
    pub model: Option<PathBuf>,
    /// Guidance model of a mission.
    #[arg(long, requires = "aiming_model")]
    pub guidance_model: Option<PathBuf>,
    /// Aiming model of a mission.
    #[arg(long, requires = "guidance_model")]
    pub aiming_model: Option<PathBuf>,
    /// expert: the baseline; model (default): the models given or the shipped ones.
    #[arg(long, value_enum)]
    pub policy: Option<EvalPolicyArg>,
    /// Episodes (episode i flies scenario seed seed-base + i).
    #[arg(long)]
    pub episodes: u64,
    /// Scenario seed of episode 0 (7,000,000 and up are never used by training).
    #[arg(long)]
    pub seed_base: u64,
    /// Environment: offline, or link:CONN (a skydrop-sitl --lockstep).
    #[arg(long, default_value = "offline")]
    pub env: String,
    /// Write the eval JSON here.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Output directory: episodes.csv, eval.json, tracks.json, monte_carlo.png.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Worker threads of the offline env (default: the cores, at most 2 used well here).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Offline env: the airframe's turn efficiency (1 = the ideal coordinated turn;
    /// ArduPlane's measures 0.74).
    #[arg(long)]
    pub eta_turn: Option<f64>,
    /// Offline env: constant wind N,E in m/s (the air's velocity, where it blows to).
    #[arg(long, value_parser = parse_wind_arg, allow_hyphen_values = true)]
    pub wind: Option<[f64; 2]>,
    /// --policy tangent: the margin round every threat, in turn radii at N_z max (default 1).
    #[arg(long)]
    pub tangent_margin: Option<f64>,
}

/// `skydrop plot`.
#[derive(Debug, Clone, clap::Args)]
pub struct PlotArgs {
    /// A run directory (metrics.csv -> training_curves.png) or an eval directory
    /// (tracks.json -> monte_carlo.png); several run directories: one comparison figure
    /// (--out) with a curve per run, runs that differ only in a trailing `-sN` (seed) sharing
    /// a colour.
    #[arg(required = true, num_args = 1..)]
    pub dirs: Vec<PathBuf>,
    /// The comparison figure of several run directories.
    #[arg(long, default_value = "training_comparison.png")]
    pub out: PathBuf,
    /// Title of the comparison figure.
    #[arg(long)]
    pub title: Option<String>,
}

/// `skydrop average`.
#[derive(Debug, Clone, clap::Args)]
pub struct AverageArgs {
    /// Actors to average (safetensors, each with its card): same task, preset, observation
    /// and layers.
    #[arg(required = true, num_args = 1..)]
    pub models: Vec<PathBuf>,
    /// The averaged model (its card is written next to it, `.json`).
    #[arg(long)]
    pub out: PathBuf,
}

/// `skydrop average`: the parameter-wise mean of `models` into `out`, with a card copied from
/// the last model whose `training` also says what was averaged (`averaged`: paths and
/// sha256) and how (`average_command`); its `evaluation` is dropped.
pub fn run_average(a: AverageArgs) -> i32 {
    report(average(&a).map_err(CliError::Usage).map(|()| {
        eprintln!(
            "wrote {} ({} actors averaged)",
            a.out.display(),
            a.models.len()
        );
        0
    }))
}

fn average(a: &AverageArgs) -> Result<(), String> {
    use crate::policy::ModelCard;
    let mut cards = Vec::with_capacity(a.models.len());
    for m in &a.models {
        let cp = ModelCard::path_for(m);
        cards.push(ModelCard::load(&cp).map_err(|e| e.to_string())?);
    }
    let last = cards.last().ok_or("nothing to average")?.clone();
    for (m, c) in a.models.iter().zip(&cards) {
        if c.task != last.task
            || c.preset != last.preset
            || c.obs.spec != last.obs.spec
            || c.actor_layers != last.actor_layers
        {
            return Err(format!(
                "{}: {} {} {} {:?} differs from the last model's {} {} {} {:?}",
                m.display(),
                c.preset,
                c.task.name(),
                c.obs.spec.name(),
                c.actor_layers,
                last.preset,
                last.task.name(),
                last.obs.spec.name(),
                last.actor_layers
            ));
        }
    }
    if ModelCard::path_for(&a.out) == a.out || a.models.contains(&a.out) {
        return Err(format!(
            "--out {}: give a new .safetensors path",
            a.out.display()
        ));
    }
    let mut averaged = Vec::with_capacity(a.models.len());
    for m in &a.models {
        let sha = crate::output::sha256_file(m).map_err(|e| format!("{}: {e}", m.display()))?;
        averaged.push(serde_json::json!({"path": m.display().to_string(), "sha256": sha}));
    }
    crate::td3::average_actors(&a.models, &last.net_shape(), &a.out).map_err(|e| e.to_string())?;
    let mut card = last;
    card.evaluation = None;
    if !card.training.is_object() {
        card.training = serde_json::json!({});
    }
    if let Some(t) = card.training.as_object_mut() {
        t.insert("averaged".into(), serde_json::Value::Array(averaged));
        t.insert(
            "average_command".into(),
            std::env::args().collect::<Vec<_>>().join(" ").into(),
        );
    }
    let text = serde_json::to_string_pretty(&card).map_err(|e| e.to_string())?;
    let cp = ModelCard::path_for(&a.out);
    std::fs::write(&cp, text + "\n").map_err(|e| format!("{}: {e}", cp.display()))
}

/// The group of a run directory in a comparison: its name without a trailing `-sN`/`__N`.
pub fn run_group(dir: &std::path::Path) -> String {
    let name = dir
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| dir.display().to_string());
    for sep in ["-s", "__"] {
        if let Some(i) = name.rfind(sep) {
            let tail = &name[i + sep.len()..];
            if !tail.is_empty() && tail.bytes().all(|b| b.is_ascii_digit()) {
                return name[..i].to_string();
            }
        }
    }
    name
}

/// Policy selection shared by demo and fly.
#[derive(Debug, Clone, clap::Args)]
pub struct PolicyArgs {
    /// Scenario preset.
    #[arg(long, value_enum, default_value = "paper")]
    pub preset: PresetArg,
    /// Policy: the shipped model of the preset when it exists, else the expert.
    #[arg(long, value_enum)]
    pub policy: Option<PolicyArg>,
    /// Guidance model (safetensors; its card is the same path with .json). The aiming model
    /// is the same name with `guidance` replaced by `aiming`.
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Output directory: result.json, trajectory.png, flight.tlog.
    #[arg(long)]
    pub out: Option<PathBuf>,
}

/// Preset names.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum PresetArg {
    /// The paper's airframe and 100 km scenarios.
    Paper,
    /// ArduPlane-class airframe, 6 km scenarios.
    Small,
}

impl From<PresetArg> for Preset {
    fn from(p: PresetArg) -> Self {
        match p {
            PresetArg::Paper => Preset::Paper,
            PresetArg::Small => Preset::Small,
        }
    }
}

/// `skydrop demo`.
#[derive(Debug, Clone, clap::Args)]
pub struct DemoArgs {
    /// Policy and outputs.
    #[command(flatten)]
    pub p: PolicyArgs,
    /// Scenario seed (the same seed gives the same scenario in skydrop-sitl, train and eval).
    #[arg(long, default_value_t = 0)]
    pub seed: u32,
}

/// `skydrop fly`.
#[derive(Debug, Clone, clap::Args)]
pub struct FlyArgs {
    /// Connection: udpin:ADDR:PORT, udpout:HOST:PORT, tcpin:ADDR:PORT, tcp:HOST:PORT, serial:PATH:BAUD.
    #[arg(long)]
    pub connect: String,
    /// Policy and outputs.
    #[command(flatten)]
    pub p: PolicyArgs,
    /// Mission item to use as the target (default: the first NAV_WAYPOINT with seq >= 1).
    #[arg(long)]
    pub target_seq: Option<u16>,
    /// Upload this scenario's target and threats (TOML, as skydrop-sitl --scenario) first.
    #[arg(long)]
    pub mission: Option<PathBuf>,
    /// Never change the vehicle's mode (the operator selects GUIDED).
    #[arg(long)]
    pub no_mode_change: bool,
    /// Turn setpoint form.
    #[arg(long, value_enum, default_value = "bank")]
    pub setpoint: SetpointArg,
    /// Release: `gripper` (MAV_CMD_DO_GRIPPER) or `servo:N:PWM` (MAV_CMD_DO_SET_SERVO).
    #[arg(long, default_value = "gripper", value_parser = parse_release)]
    pub release: ReleaseMethod,
    /// Release this many ms before the predicted instant (link and gripper latency).
    #[arg(long, default_value_t = 0)]
    pub release_lead_ms: u32,
    /// Own MAVLink system id.
    #[arg(long, default_value_t = 255)]
    pub sysid: u8,
    /// Own MAVLink component id (191 = onboard computer).
    #[arg(long, default_value_t = 191)]
    pub compid: u8,
    /// MAVLink 2 signing key (64 hex digits): outgoing frames signed, signatures required.
    #[arg(long, value_parser = parse_key_arg)]
    pub signing_key: Option<[u8; 32]>,
    /// Abort (RTL) when closer than this to a threat's edge, m.
    #[arg(long, default_value_t = 0.0)]
    pub threat_margin: f64,
    /// Abort (RTL) when closer than this to the mission area's edge, m.
    #[arg(long, default_value_t = 0.0)]
    pub area_margin: f64,
    /// Give up with link_lost after this many seconds without the autopilot.
    #[arg(long, default_value_t = 30.0)]
    pub link_timeout: f64,
}

fn parse_release(s: &str) -> Result<ReleaseMethod, String> {
    if s == "gripper" {
        return Ok(ReleaseMethod::Gripper);
    }
    let parts: Vec<&str> = s.split(':').collect();
    if parts.len() == 3 && parts[0] == "servo" {
        let ch = parts[1]
            .parse::<u16>()
            .map_err(|_| format!("servo channel `{}` is not a number", parts[1]))?;
        let pwm = parts[2]
            .parse::<u16>()
            .map_err(|_| format!("PWM `{}` is not a number", parts[2]))?;
        return Ok(ReleaseMethod::Servo(ch, pwm));
    }
    Err(format!("`{s}`: expected gripper or servo:N:PWM"))
}

fn parse_wind_arg(s: &str) -> Result<[f64; 2], String> {
    let v: Vec<&str> = s.split(',').collect();
    match v.as_slice() {
        [n, e] => match (n.trim().parse::<f64>(), e.trim().parse::<f64>()) {
            (Ok(n), Ok(e)) if n.is_finite() && e.is_finite() => Ok([n, e]),
            _ => Err(format!("`{s}`: expected N,E in m/s, e.g. 0,5")),
        },
        _ => Err(format!("`{s}`: expected N,E in m/s, e.g. 0,5")),
    }
}

fn parse_key_arg(s: &str) -> Result<[u8; 32], String> {
    parse_key(s).map_err(|e| e.to_string())
}

/// The two task policies of a mission and how to describe them.
pub struct Policies {
    /// Guidance policy.
    pub guidance: Box<dyn TaskPolicy>,
    /// Aiming policy.
    pub aiming: Box<dyn TaskPolicy>,
    /// Model or expert.
    pub kind: PolicyKind,
    /// Model paths, for result.json.
    pub desc: Option<String>,
}

/// Loads the policies the flags ask for; Err is a message for exit code 3.
pub fn load_policies(p: &PolicyArgs, cfg: &PresetConfig) -> Result<Policies, String> {
    let preset: Preset = p.preset.into();
    let (g_path, a_path) = match &p.model {
        Some(m) => {
            let name = m.file_name().and_then(|n| n.to_str()).unwrap_or_default();
            let a = if name.contains("guidance") {
                m.with_file_name(name.replace("guidance", "aiming"))
            } else {
                default_model_path(preset, Task::Aiming)
            };
            (m.clone(), a)
        }
        None => (
            default_model_path(preset, Task::Guidance),
            default_model_path(preset, Task::Aiming),
        ),
    };
    let want_model = match p.policy {
        Some(PolicyArg::Model) => true,
        Some(PolicyArg::Expert | PolicyArg::Tangent) => false,
        None => p.model.is_some() || (g_path.exists() && a_path.exists()),
    };
    if want_model {
        let g = ModelPolicy::load(&g_path, cfg, Task::Guidance).map_err(|e| e.to_string())?;
        let a = ModelPolicy::load(&a_path, cfg, Task::Aiming).map_err(|e| e.to_string())?;
        eprintln!("policy: model {} + {}", g_path.display(), a_path.display());
        Ok(Policies {
            guidance: Box::new(g),
            aiming: Box::new(a),
            kind: PolicyKind::Model,
            desc: Some(format!("{},{}", g_path.display(), a_path.display())),
        })
    } else {
        let (guide, kind) = if p.policy == Some(PolicyArg::Tangent) {
            (Guide::Tangent, PolicyKind::Tangent)
        } else {
            (Guide::Expert, PolicyKind::Expert)
        };
        if p.policy.is_none() {
            let missing: Vec<String> = [&g_path, &a_path]
                .iter()
                .filter(|p| !p.exists())
                .map(|p| p.display().to_string())
                .collect();
            eprintln!(
                "policy: expert (no trained pair for preset {preset}: {} absent)",
                missing.join(" and ")
            );
        } else {
            eprintln!("policy: {}", guide.name());
        }
        Ok(Policies {
            guidance: Box::new(ExpertPolicy {
                task: Task::Guidance,
                nz_max: cfg.nz_max,
                guide,
                tangent_margin: TANGENT_MARGIN_TURN_RADII,
            }),
            aiming: Box::new(ExpertPolicy {
                task: Task::Aiming,
                nz_max: cfg.nz_max,
                guide,
                tangent_margin: TANGENT_MARGIN_TURN_RADII,
            }),
            kind,
            desc: None,
        })
    }
}

/// Writes result.json and trajectory.png into `dir`.
pub fn write_outputs(dir: &Path, r: &FlightReport) -> anyhow::Result<()> {
    use anyhow::Context;
    r.result
        .write_json(&dir.join("result.json"))
        .context("writing result.json")?;
    if let Some(g) = &r.geom {
        let plot = TrajectoryPlot {
            title: format!(
                "skydrop {} — {} ({})",
                r.result.preset,
                r.result.outcome,
                r.result.policy.name()
            ),
            info: vec![
                format!("flight time {:.1} s", r.result.flight_time_s),
                match r.result.impact_error_m {
                    Some(e) => {
                        format!("impact error {e:.1} m ({:?})", r.result.impact_error_source)
                            .to_lowercase()
                    }
                    None => "not released".into(),
                },
            ],
            threats: g.threats.clone(),
            influence_m: 0.0,
            d_sensor_m: g.d_sensor_m,
            start: r.track.first().map(|t| [t.n, t.e]).unwrap_or([0.0, 0.0]),
            target: g.target,
            r_tgt_m: g.r_tgt_m,
            r_fine_m: g.r_fine_m,
            track: r.track.clone(),
            release: r.release_ne,
            payload_path: r.payload_path.iter().map(|p| [p[0], p[1]]).collect(),
            impact: r.impact_ne,
        };
        plot_trajectory(&dir.join("trajectory.png"), &plot).context("writing trajectory.png")?;
    }
    Ok(())
}

/// Prints the final summary.
pub fn summary(r: &FlightResult) {
    let f = |v: Option<f64>| v.map(|x| format!("{x:.1} m")).unwrap_or_else(|| "-".into());
    eprintln!(
        "outcome: {} (success: {})  flight time {:.1} s  predicted impact error {}  reported {}",
        r.outcome,
        r.success,
        r.flight_time_s,
        f(r.predicted_impact_error_m),
        f(r.reported_impact_error_m)
    );
}

fn exit_for(r: &FlightResult) -> i32 {
    if r.success {
        0
    } else {
        EXIT_FAILED
    }
}

fn fly_config(p: &PolicyArgs, pol: &Policies, cfg: PresetConfig) -> FlyConfig {
    let _ = p;
    FlyConfig {
        preset: cfg,
        policy: pol.kind,
        model_desc: pol.desc.clone(),
        target_seq: None,
        upload: None,
        no_mode_change: false,
        setpoint: SetpointForm::Bank,
        release: ReleaseMethod::Gripper,
        release_lead_ms: 0,
        threat_margin_m: 0.0,
        area_margin_m: 0.0,
        link_timeout: Duration::from_secs(30),
        seed: None,
        status: true,
    }
}

fn prepare_out(dir: &Option<PathBuf>) -> Result<Option<TlogWriter>, String> {
    match dir {
        Some(d) => {
            std::fs::create_dir_all(d)
                .map_err(|e| format!("cannot create {}: {e}", d.display()))?;
            TlogWriter::create(d.join("flight.tlog"))
                .map(Some)
                .map_err(|e| format!("cannot create flight.tlog: {e}"))
        }
        None => Ok(None),
    }
}

/// Why a command stopped, with its exit code: every command returns one of these, and
/// [`report`] prints it once (`error: ...`) and turns it into the process's exit code.
#[derive(Debug, thiserror::Error)]
pub enum CliError {
    /// A bad flag value or combination, a malformed file the user named (exit 2).
    #[error("{0}")]
    Usage(String),
    /// The command could not run: no link, no target, a bad model, an unwritable output
    /// (exit 3).
    #[error("{0}")]
    CannotRun(String),
    /// A library error that knows its own exit code (train, eval).
    #[error("{message}")]
    Coded {
        /// The message.
        message: String,
        /// The exit code.
        code: i32,
    },
}

impl CliError {
    /// A usage error (exit 2) from anything printable.
    pub fn usage(e: impl std::fmt::Display) -> Self {
        CliError::Usage(e.to_string())
    }

    /// A could-not-run error (exit 3) from anything printable.
    pub fn cannot(e: impl std::fmt::Display) -> Self {
        CliError::CannotRun(e.to_string())
    }

    /// The process exit code.
    pub fn exit_code(&self) -> i32 {
        match self {
            CliError::Usage(_) => EXIT_USAGE,
            CliError::CannotRun(_) => EXIT_CANNOT_FLY,
            CliError::Coded { code, .. } => *code,
        }
    }
}

/// Prints a command's error once and returns the exit code.
pub fn report(r: Result<i32, CliError>) -> i32 {
    r.unwrap_or_else(|e| {
        eprintln!("error: {e}");
        e.exit_code()
    })
}

/// `skydrop fly`.
pub async fn run_fly(a: FlyArgs) -> i32 {
    report(fly(a).await)
}

async fn fly(a: FlyArgs) -> Result<i32, CliError> {
    let conn = Conn::parse(&a.connect).map_err(CliError::usage)?;
    let preset: Preset = a.p.preset.into();
    let cfg = preset.config();
    let upload = match &a.mission {
        Some(path) => {
            let f = ScenarioFile::load(path).map_err(CliError::usage)?;
            Some((
                Ned {
                    n: f.target.n,
                    e: f.target.e,
                    d: -f.alt_m,
                },
                f.threats.clone(),
            ))
        }
        None => None,
    };
    let mut pol = load_policies(&a.p, &cfg).map_err(CliError::cannot)?;
    let tlog = prepare_out(&a.p.out).map_err(CliError::cannot)?;
    let mut fc = fly_config(&a.p, &pol, cfg);
    fc.target_seq = a.target_seq;
    fc.upload = upload;
    fc.no_mode_change = a.no_mode_change;
    fc.setpoint = if a.setpoint == SetpointArg::Bank {
        SetpointForm::Bank
    } else {
        SetpointForm::YawRate
    };
    fc.release = a.release;
    fc.release_lead_ms = a.release_lead_ms;
    fc.threat_margin_m = a.threat_margin;
    fc.area_margin_m = a.area_margin;
    fc.link_timeout = Duration::from_secs_f64(a.link_timeout.max(1.0));
    let s = Session::open(&conn, a.sysid, a.compid, a.signing_key, tlog)
        .await
        .map_err(CliError::cannot)?;
    // Ctrl-C ends the flight `aborted`: the vehicle goes to LOITER and result.json is written.
    let rep = companion::fly_until(
        s,
        &fc,
        None,
        pol.guidance.as_mut(),
        pol.aiming.as_mut(),
        async {
            let _ = tokio::signal::ctrl_c().await;
        },
    )
    .await;
    finish(rep, &a.p.out)
}

/// A flight's report: the summary, the outputs, the exit code (0 success, 1 failed).
fn finish(
    rep: Result<FlightReport, companion::FlyError>,
    out: &Option<PathBuf>,
) -> Result<i32, CliError> {
    let r = rep.map_err(CliError::cannot)?;
    summary(&r.result);
    if let Some(d) = out {
        // The flight happened: a failed write is reported but does not change its verdict.
        if let Err(e) = write_outputs(d, &r) {
            eprintln!("error: {e:#}");
        }
    }
    Ok(exit_for(&r.result))
}

/// `skydrop demo`: SITL in-process, lockstep over loopback UDP.
pub async fn run_demo(a: DemoArgs) -> i32 {
    report(demo(a).await)
}

async fn demo(a: DemoArgs) -> Result<i32, CliError> {
    let preset: Preset = a.p.preset.into();
    let cfg = preset.config();
    let mut pol = load_policies(&a.p, &cfg).map_err(CliError::cannot)?;
    let tlog = prepare_out(&a.p.out).map_err(CliError::cannot)?;
    let sitl = crate::demo::start_sitl(preset, SimParams::default(), a.seed)
        .await
        .map_err(|e| CliError::cannot(format!("cannot start the SITL: {e:#}")))?;
    eprintln!(
        "demo: preset {preset}, seed {}, SITL in lockstep at {}",
        a.seed, sitl.conn
    );
    let mut fc = fly_config(&a.p, &pol, cfg);
    fc.seed = Some(a.seed as u64);
    let conn = Conn::parse(&sitl.conn).map_err(CliError::cannot)?;
    let s = Session::open(&conn, 255, 191, None, tlog)
        .await
        .map_err(CliError::cannot)?;
    let rep = companion::fly(
        s,
        &fc,
        Some(true),
        pol.guidance.as_mut(),
        pol.aiming.as_mut(),
    )
    .await;
    sitl.stop().await;
    finish(rep, &a.p.out)
}

/// `skydrop train` (blocking; `stop` is set by Ctrl-C).
pub fn run_train(a: TrainArgs, stop: std::sync::Arc<std::sync::atomic::AtomicBool>) -> i32 {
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

fn eval_source(a: &EvalArgs, preset: Preset) -> Result<PolicySource, CliError> {
    let usage = |m: &str| Err(CliError::usage(m));
    let have_model = a.model.is_some() || a.guidance_model.is_some();
    match a.tangent_margin {
        Some(_) if a.policy != Some(EvalPolicyArg::Tangent) => {
            return usage("--tangent-margin is for --policy tangent");
        }
        Some(t) if !(t > 0.0 && t.is_finite()) => {
            return usage(&format!("--tangent-margin {t} must be > 0"));
        }
        _ => {}
    }
    let guide = match a.policy {
        Some(EvalPolicyArg::Expert) => Some(Guide::Expert),
        Some(EvalPolicyArg::Tangent) => Some(Guide::Tangent),
        _ => None,
    };
    if let Some(guide) = guide {
        if have_model {
            return usage(&format!("--policy {} takes no model", guide.name()));
        }
        return Ok(PolicySource::Expert(guide));
    }
    match (a.task, &a.model, &a.guidance_model, &a.aiming_model) {
        (EvalTask::Mission, None, Some(g), Some(m)) => Ok(PolicySource::Pair(g.clone(), m.clone())),
        (_, None, Some(_), _) => {
            usage("--guidance-model/--aiming-model are for --task mission; one task takes --model")
        }
        (EvalTask::Mission, Some(m), _, _) => {
            let name = m.file_name().and_then(|n| n.to_str()).unwrap_or_default();
            if !name.contains("guidance") {
                return usage("--task mission with --model needs a file named *guidance* (the aiming model is the same name with aiming); or give --guidance-model and --aiming-model");
            }
            Ok(PolicySource::Pair(
                m.clone(),
                m.with_file_name(name.replace("guidance", "aiming")),
            ))
        }
        (_, Some(m), _, _) => Ok(PolicySource::Model(m.clone())),
        (t, None, None, _) => {
            let (g, am) = (
                default_model_path(preset, Task::Guidance),
                default_model_path(preset, Task::Aiming),
            );
            let need: Vec<&PathBuf> = match t {
                EvalTask::Mission => vec![&g, &am],
                EvalTask::Guidance => vec![&g],
                EvalTask::Aiming => vec![&am],
            };
            let missing: Vec<String> = need
                .iter()
                .filter(|p| !p.exists() || !crate::eval::card_exists(p))
                .map(|p| p.display().to_string())
                .collect();
            if !missing.is_empty() {
                return Err(CliError::cannot(format!("no model given and the shipped model(s) {} are absent (give --model / --guidance-model --aiming-model, or --policy expert)", missing.join(", "))));
            }
            Ok(match t {
                EvalTask::Mission => PolicySource::Pair(g, am),
                EvalTask::Guidance => PolicySource::Model(g),
                EvalTask::Aiming => PolicySource::Model(am),
            })
        }
    }
}

/// `skydrop eval` (blocking).
pub fn run_eval(a: EvalArgs) -> i32 {
    report(eval(a))
}

fn eval(a: EvalArgs) -> Result<i32, CliError> {
    let preset: Preset = a.preset.into();
    let policy = eval_source(&a, preset)?;
    let link = match crate::train::EnvKind::parse(&a.env).map_err(CliError::usage)? {
        crate::train::EnvKind::Offline => None,
        crate::train::EnvKind::Link(c) => Some(c),
    };
    if link.is_some() && (a.eta_turn.is_some() || a.wind.is_some()) {
        return Err(CliError::usage("--eta-turn and --wind set the offline env; a link SITL has its own (SIM_ETA_TURN, SIM_WIND_N/E)"));
    }
    if a.eta_turn.is_some_and(|e| !(e.is_finite() && e > 0.0)) {
        return Err(CliError::usage("--eta-turn must be a positive number"));
    }
    let threads = a.threads.unwrap_or_else(|| {
        std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(1)
            .min(2)
    });
    let c = EvalConfig {
        task: a.task,
        preset,
        policy,
        episodes: a.episodes,
        seed_base: a.seed_base,
        link,
        threads,
        tracks: 50,
        tangent_margin: a.tangent_margin.unwrap_or(TANGENT_MARGIN_TURN_RADII),
        sim: skydrop_sitl::scenario::SimParams {
            eta_turn: a.eta_turn.unwrap_or(1.0),
            wind_ne_m_s: a.wind.unwrap_or([0.0, 0.0]),
            ..Default::default()
        },
    };
    let r = crate::eval::evaluate(&c).map_err(|e| CliError::Coded {
        message: e.to_string(),
        code: e.exit_code(),
    })?;
    print!("{}", crate::eval::table(&r.summary, r.wall_s));
    if let Some(j) = &a.json {
        r.summary.write_json(j).map_err(CliError::cannot)?;
    }
    if let Some(d) = &a.out {
        crate::eval::write_outputs(d, &r).map_err(CliError::cannot)?;
    }
    Ok(0)
}

/// `skydrop plot RUN_DIR|EVAL_DIR`.
pub fn run_plot(a: PlotArgs) -> i32 {
    report(plot(a))
}

fn plot(a: PlotArgs) -> Result<i32, CliError> {
    if a.dirs.len() > 1 {
        let mut runs = Vec::with_capacity(a.dirs.len());
        for d in &a.dirs {
            let rows = crate::output::read_metrics_csv(&d.join("metrics.csv"))
                .map_err(CliError::cannot)?;
            runs.push(crate::output::ComparedRun {
                group: run_group(d),
                rows,
            });
        }
        let title = a.title.clone().unwrap_or_else(|| "training".into());
        crate::output::plot_training_comparison(&a.out, &title, &runs).map_err(CliError::cannot)?;
        eprintln!("wrote {} ({} runs)", a.out.display(), runs.len());
        return Ok(0);
    }
    let dir = &a.dirs[0];
    let metrics = dir.join("metrics.csv");
    let tracks = dir.join("tracks.json");
    let mut drew = false;
    if metrics.is_file() {
        let png = dir.join("training_curves.png");
        crate::output::plot_training_curves(&png, &metrics).map_err(CliError::cannot)?;
        eprintln!("wrote {}", png.display());
        drew = true;
    }
    if tracks.is_file() {
        let t: crate::eval::TracksFile = std::fs::read_to_string(&tracks)
            .map_err(|e| e.to_string())
            .and_then(|s| serde_json::from_str(&s).map_err(|e| e.to_string()))
            .map_err(|e| CliError::cannot(format!("{}: {e}", tracks.display())))?;
        let png = dir.join("monte_carlo.png");
        crate::output::plot_monte_carlo(&png, &t.plot()).map_err(CliError::cannot)?;
        eprintln!("wrote {}", png.display());
        drew = true;
    }
    if !drew {
        return Err(CliError::usage(format!(
            "{} is neither a run directory (metrics.csv) nor an eval directory (tracks.json)",
            dir.display()
        )));
    }
    Ok(0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn run_groups_drop_the_seed() {
        let g = |s: &str| run_group(std::path::Path::new(s));
        assert_eq!(
            g("runs/ablation/small-aiming-base-fast-s12"),
            "small-aiming-base-fast"
        );
        assert_eq!(
            g("runs/small-guidance__advice__3"),
            "small-guidance__advice"
        );
        assert_eq!(g("runs/x-s"), "x-s");
        assert_eq!(g("runs/plain"), "plain");
    }
}
