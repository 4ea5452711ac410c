//! `skydrop envelope`: full missions over a grid of flight conditions for the shipped (or
//! given) learned pair, the expert and the tangent guide ([`crate::envelope`]).

use super::*;
use crate::envelope::{self, CellLatency, CellMs, EnvelopeConfig, EnvelopePolicy, Grid};

/// A policy of the envelope.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum EnvelopePolicyArg {
    /// The learned pair (the shipped models, or --model).
    Learned,
    /// The hand-written expert.
    Expert,
    /// The tangent guide with the expert's aiming.
    Tangent,
}

/// `skydrop envelope`.
#[derive(Debug, Clone, clap::Args)]
pub struct EnvelopeRunArgs {
    /// Scenario preset.
    #[arg(long, value_enum, default_value = "paper")]
    pub preset: PresetArg,
    /// Missions per cell and policy (the same seeds in every cell).
    #[arg(long, default_value_t = 100)]
    pub episodes: u64,
    /// Scenario seed of mission 0 (7,000,000 and up are never used by training).
    #[arg(long, default_value_t = 7_000_000)]
    pub seed_base: u64,
    /// The grid (TOML: wind_speed_m_s, wind_from_deg, gust_std_m_s, latency_ms, eta_turn,
    /// each a list); default: the preset's documented grid (72 cells).
    #[arg(long, value_name = "FILE.toml")]
    pub grid: Option<PathBuf>,
    /// Which policies, in column order.
    #[arg(
        long,
        value_enum,
        value_delimiter = ',',
        default_value = "learned,expert,tangent"
    )]
    pub policies: Vec<EnvelopePolicyArg>,
    /// Guidance model of the learned pair (the aiming model is the same name with `aiming`);
    /// default: the preset's shipped pair.
    #[arg(long, conflicts_with_all = ["guidance_model", "aiming_model"])]
    pub model: Option<PathBuf>,
    /// Guidance model of the learned pair, any file name (default: the shipped one).
    #[arg(long)]
    pub guidance_model: Option<PathBuf>,
    /// Aiming model of the learned pair, any file name (default: the shipped one).
    #[arg(long)]
    pub aiming_model: Option<PathBuf>,
    /// Output directory: envelope.csv, envelope.md, envelope.png (default
    /// runs/envelope-<preset>).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Worker threads of each evaluation (default: the cores, at most 2 used well here).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Release this many ms before the predicted instant in every cell (as `fly`'s), or
    /// `auto`: twice each cell's latency (telemetry L old and a release acting L late put an
    /// unled release 2 L late; L in the SITL's whole 20 ms steps).
    #[arg(long, value_name = "MS|auto", default_value = "0", value_parser = CellMs::parse)]
    pub release_lead_ms: CellMs,
    /// The link latency the companion compensates in every cell (as `fly`'s): `auto` (the
    /// default) measures it by TIMESYNC in every mission, `cell` tells it each cell's latency
    /// (what `auto` meant before the companion measured it), MS fixes it, 0 turns it off.
    #[arg(long, value_name = "auto|cell|MS", default_value = "auto", value_parser = CellLatency::parse)]
    pub link_latency_ms: CellLatency,
    /// Impact predictor (as `fly --impact-model`): `live-mean` (the default) recomputes the
    /// fall on every fix in the WIND low-pass filtered (600 s); `estimated` does so in the
    /// companion's own mean-wind estimate (the wind triangle fused with WIND); `live` in the
    /// newest WIND (the gust of the moment included); `cached` reads the wind and the fall
    /// once at the start.
    #[arg(long, value_enum, default_value_t = ImpactModelArg::LiveMean)]
    pub impact_model: ImpactModelArg,
    /// The air a released payload falls through in every cell (SIM_GUST_FALL): `evolving`,
    /// the gust going on (the default), or `held`, the release instant's wind and gust for
    /// the whole fall.
    #[arg(
        long,
        value_enum,
        value_name = "held|evolving",
        default_value = "evolving"
    )]
    pub gust_fall: skydrop_sitl::scenario::GustFall,
    /// The SITL's sensors in every cell (SIM_SENSORS): `truth` (exact telemetry, the
    /// default) or `realistic` (WIND an estimate that starts wrong and converges, the airspeed
    /// 3 % low with noise).
    #[arg(long, value_enum, default_value = "truth")]
    pub sensors: skydrop_sitl::sensors::SensorModel,
    #[command(flatten)]
    pub drop: crate::cli::DropArgs,
}

/// `skydrop envelope` (blocking).
pub fn run_envelope(a: EnvelopeRunArgs) -> i32 {
    report(run(a))
}

fn learned_pair(a: &EnvelopeRunArgs, preset: Preset) -> Result<EnvelopePolicy, CliError> {
    let (g, am) = match &a.model {
        Some(m) => {
            let name = m.file_name().and_then(|n| n.to_str()).unwrap_or_default();
            if !name.contains("guidance") {
                return Err(CliError::usage(
                    "--model names the guidance model: a file named *guidance* (the aiming model is the same name with aiming)",
                ));
            }
            (
                m.clone(),
                m.with_file_name(name.replace("guidance", "aiming")),
            )
        }
        None => (
            a.guidance_model
                .clone()
                .unwrap_or_else(|| default_model_path(preset, Task::Guidance)),
            a.aiming_model
                .clone()
                .unwrap_or_else(|| default_model_path(preset, Task::Aiming)),
        ),
    };
    let missing: Vec<String> = [&g, &am]
        .iter()
        .filter(|p| !p.exists() || !crate::eval::card_exists(p))
        .map(|p| p.display().to_string())
        .collect();
    if !missing.is_empty() {
        return Err(CliError::cannot(format!(
            "the learned pair's model(s) {} are absent (give --model or --guidance-model / --aiming-model, or leave `learned` out of --policies)",
            missing.join(", ")
        )));
    }
    Ok(EnvelopePolicy::learned(&g, &am))
}

fn run(a: EnvelopeRunArgs) -> Result<i32, CliError> {
    let preset: Preset = a.preset.into();
    if a.episodes == 0 {
        return Err(CliError::usage("--episodes must be at least 1"));
    }
    if a.policies.is_empty() {
        return Err(CliError::usage("--policies: name at least one"));
    }
    let any_model = a.model.is_some() || a.guidance_model.is_some() || a.aiming_model.is_some();
    if any_model && !a.policies.contains(&EnvelopePolicyArg::Learned) {
        return Err(CliError::usage(
            "--model, --guidance-model and --aiming-model are for the `learned` policy",
        ));
    }
    let grid = match &a.grid {
        Some(p) => Grid::load(p).map_err(CliError::usage)?,
        None => Grid::default_for(preset),
    };
    let mut policies = Vec::new();
    for p in &a.policies {
        let pol = match p {
            EnvelopePolicyArg::Learned => learned_pair(&a, preset)?,
            EnvelopePolicyArg::Expert => EnvelopePolicy::guide(Guide::Expert),
            EnvelopePolicyArg::Tangent => EnvelopePolicy::guide(Guide::Tangent),
        };
        if !policies.contains(&pol) {
            policies.push(pol);
        }
    }
    let threads = a.threads.unwrap_or_else(|| {
        std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(1)
            .min(2)
    });
    let out = a
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from(format!("runs/envelope-{preset}")));
    let c = EnvelopeConfig {
        preset,
        policies,
        grid,
        episodes: a.episodes,
        seed_base: a.seed_base,
        threads,
        release_lead: a.release_lead_ms,
        link_latency: a.link_latency_ms,
        impact_model: a.impact_model,
        gust_fall: a.gust_fall,
        sensors: a.sensors,
        min_hit_probability: a.drop.min_hit_probability,
        max_passes: a.drop.max_passes,
        drop_alt: a.drop.drop_alt.drop_alt()?,
    };
    let cells = c.grid.cells().len();
    eprintln!(
        "envelope: preset {preset}, {cells} cells x {} policies x {} missions (seeds {}..)",
        c.policies.len(),
        c.episodes,
        c.seed_base
    );
    let t0 = std::time::Instant::now();
    let (rows, calibration) = envelope::run_calibrated(&c, |i, n, r| {
        let c = r.cell();
        eprintln!(
            "[{i:>4}/{n}] {:<8} {:<12} {:<24} success {:.3}  impact {}",
            r.policy,
            c.wind_label(),
            c.rest_label(),
            r.success_rate,
            r.real_impact_median_m
                .map_or("-".to_string(), |m| format!("{m:.2} m"))
        );
    })
    .map_err(|e| CliError::Coded {
        message: e.to_string(),
        code: e.exit_code(),
    })?;
    let mut files = envelope::write_outputs(&out, preset, &rows).map_err(CliError::cannot)?;
    let cal_path = out.join("calibration.csv");
    envelope::write_calibration(&cal_path, &calibration).map_err(CliError::cannot)?;
    files.push(cal_path);
    for (name, cal) in &calibration {
        eprintln!(
            "{name}: predicted P(hit) against the hit rate, all cells\n{}",
            cal.lines()
        );
    }
    print!(
        "{}",
        envelope::markdown(preset, preset.config().r_fine_m, &rows)
    );
    eprintln!(
        "envelope: {} rows in {:.1} s; wrote {}",
        rows.len(),
        t0.elapsed().as_secs_f64(),
        files
            .iter()
            .map(|p| p.display().to_string())
            .collect::<Vec<_>>()
            .join(", ")
    );
    Ok(0)
}
