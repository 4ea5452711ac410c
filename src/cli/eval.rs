//! `skydrop eval`: its flags, the policy source they name, the evaluation and its outputs.

use super::*;
use skydrop_sitl::envelope::EnvelopeArgs;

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
    /// The offline env's flight envelope (a link SITL has its own SIM_* parameters).
    #[command(flatten)]
    pub envelope: EnvelopeArgs,
    /// Release this many ms before the predicted instant (as `fly`: link and gripper latency).
    #[arg(long, default_value_t = 0)]
    pub release_lead_ms: u32,
    /// The link latency to compensate (as `fly --link-latency-ms`): `auto` (the default)
    /// measures it by TIMESYNC in every episode, MS fixes it, 0 turns compensation off; the
    /// policies decide, and the release is timed, from the state predicted for when a
    /// command acts.
    #[arg(long, value_name = "auto|MS", default_value = "auto", value_parser = crate::latency::LinkLatency::parse)]
    pub link_latency_ms: crate::latency::LinkLatency,
    /// Impact predictor (as `fly --impact-model`): `live-mean` (the default) recomputes the
    /// fall on every fix in the WIND low-pass filtered (600 s); `estimated` does so in the
    /// companion's own mean-wind estimate (the wind triangle fused with WIND); `live` in the
    /// newest WIND (the gust of the moment included); `cached` reads the wind and the fall
    /// once at the start.
    #[arg(long, value_enum, default_value_t = ImpactModelArg::LiveMean)]
    pub impact_model: ImpactModelArg,
    /// --policy tangent: the margin round every threat, in turn radii at N_z max (default 1).
    #[arg(long)]
    pub tangent_margin: Option<f64>,
    /// The offline vehicle's autopilot: `ardupilot` (ArduPlane, the default) or `px4` (flown
    /// as `fly` flies PX4: OFFBOARD, path setpoints, WIND_COV). A `--link` SITL has its own
    /// (`skydrop-sitl --personality`).
    #[arg(long, value_enum, default_value = "ardupilot")]
    pub personality: crate::cli::AutopilotFamilyArg,
    #[command(flatten)]
    pub drop: crate::cli::DropArgs,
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
    if link.is_some() && a.envelope.any() {
        return Err(CliError::usage("--wind, --wind-speed, --eta-turn, --gust-std, --gust-fall, --latency-ms and --latency-jitter-ms set the offline env; a link SITL has its own (SIM_WIND_N/E, SIM_WSPD_MIN/MAX, SIM_ETA_TURN, SIM_GUST_STD, SIM_GUST_FALL, SIM_LATENCY_MS, SIM_LAT_JITTER)"));
    }
    let mut sim = skydrop_sitl::scenario::SimParams::default();
    a.envelope.apply(&mut sim);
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
        sim,
        release_lead_ms: a.release_lead_ms as f64,
        link_latency: a.link_latency_ms,
        impact_model: a.impact_model,
        personality: match a.personality {
            crate::cli::AutopilotFamilyArg::Ardupilot => skydrop_sitl::fc::Personality::ArduPlane,
            crate::cli::AutopilotFamilyArg::Px4 => skydrop_sitl::fc::Personality::Px4,
        },
        min_hit_probability: a.drop.min_hit_probability,
        max_passes: a.drop.max_passes,
        drop_alt: a.drop.drop_alt.drop_alt()?,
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
