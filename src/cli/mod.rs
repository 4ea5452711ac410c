//! Command-line front end: `skydrop demo|fly|train|eval|envelope|plot|average` (docs/design.md
//! "Commands and files").
//!
//! This module holds the clap tree, the flags the commands share and [`CliError`] (every
//! command returns one; [`report`] prints it once and gives the exit code). One module per
//! command: [`fly`] (`fly` and `demo`), [`train`], [`eval`], [`envelope`], [`plot`],
//! [`average`].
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

pub mod average;
pub mod envelope;
pub mod eval;
pub mod fly;
pub mod plot;
pub mod train;

pub use average::{run_average, AverageArgs};
pub use envelope::{run_envelope, EnvelopeRunArgs};
pub use eval::{run_eval, EvalArgs, EvalPolicyArg};
pub use fly::{
    load_policies, run_demo, run_fly, summary, write_outputs, DemoArgs, FlyArgs, Policies,
};
pub use plot::{run_group, run_plot, PlotArgs};
pub use train::{run_train, TrainArgs};

/// Exit code: the mission was flown but failed.
pub const EXIT_FAILED: i32 = 1;
/// `fly` / `demo`: the payload was kept (`no_drop`: the odds stayed below
/// `--min-hit-probability`).
pub const EXIT_NO_DROP: i32 = 4;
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
    /// The autopilot's: `bank` on ArduPilot, `path` on PX4.
    Auto,
    /// Coordinated-turn bank, SET_ATTITUDE_TARGET type_mask 254 (ArduPlane).
    Bank,
    /// Body yaw rate g N_z / V, SET_ATTITUDE_TARGET type_mask 128|64|2|1.
    YawRate,
    /// PX4 fixed-wing offboard path: SET_POSITION_TARGET_GLOBAL_INT position + velocity +
    /// the turn's lateral acceleration (PX4's altitude and airspeed control stay in charge).
    Path,
}

/// `eval --personality`: the offline vehicle's autopilot.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum AutopilotFamilyArg {
    /// ArduPlane.
    Ardupilot,
    /// PX4 fixed-wing.
    Px4,
}

/// `fly --autopilot`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum AutopilotArg {
    /// As the vehicle's HEARTBEAT says (its `autopilot` field).
    Auto,
    /// ArduPilot (ArduPlane): GUIDED, WIND, bank setpoints.
    Ardupilot,
    /// PX4: OFFBOARD (entered with a setpoint stream running), WIND_COV, path setpoints.
    Px4,
}

/// `fly`, `eval`, `envelope --impact-model` (and `train`'s `impact_model`).
pub use crate::env::ImpactModel as ImpactModelArg;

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
    /// Full missions over a grid of flight conditions (wind, gusts, latency, eta_turn) for
    /// the learned pair, the expert and the tangent guide: envelope.csv, .md, .png.
    Envelope(EnvelopeRunArgs),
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
    #[command(flatten)]
    pub drop: DropArgs,
}

/// The drop decisions, alike on fly, demo, eval and envelope: `--min-hit-probability`,
/// `--max-passes`, `--drop-alt-min-m` / `--drop-alt-max-m`.
#[derive(Debug, Clone, Copy, clap::Args)]
pub struct DropArgs {
    /// No blind drops: at the release instant, keep the payload when the predicted P(hit)
    /// (within R_fine) is below P; the flight ends `no_drop` (exit code 4). 0, the default,
    /// always releases (docs/design.md says why).
    #[arg(long, value_name = "P", default_value_t = 0.0, value_parser = parse_probability)]
    pub min_hit_probability: f64,
    /// With --min-hit-probability: passes over the drop zone before the flight ends
    /// `no_drop`; a release declined on an earlier pass goes round (guidance flies out of
    /// R_tgt and back) for another (eval: `--task mission`).
    #[arg(long, value_name = "N", default_value_t = DEFAULT_MAX_PASSES, value_parser = parse_passes)]
    pub max_passes: u32,
    #[command(flatten)]
    pub drop_alt: DropAltArgs,
}

/// `--drop-alt-min-m` / `--drop-alt-max-m` (fly, demo, eval, envelope).
#[derive(Debug, Clone, Copy, clap::Args)]
pub struct DropAltArgs {
    /// The lowest height above home the payload may be dropped from (m; the mission file's
    /// `drop_alt_min_m`): in guidance the companion picks the height in the range with the
    /// best predicted P(hit), climbs or sinks to it (ArduPlane: GUIDED_CHANGE_ALTITUDE; PX4:
    /// the path setpoint's altitude) and aims from there. Not given: the start height.
    #[arg(
        long = "drop-alt-min-m",
        value_name = "M",
        allow_negative_numbers = true
    )]
    pub min_m: Option<f64>,
    /// The highest drop height above home (m; `drop_alt_max_m`). Not given: the start height.
    #[arg(
        long = "drop-alt-max-m",
        value_name = "M",
        allow_negative_numbers = true
    )]
    pub max_m: Option<f64>,
}

impl DropAltArgs {
    /// The range, checked (a usage error otherwise).
    pub fn drop_alt(&self) -> Result<crate::mission::DropAlt, CliError> {
        crate::mission::DropAlt {
            min_m: self.min_m,
            max_m: self.max_m,
        }
        .checked()
        .map_err(CliError::Usage)
    }
}

/// `--max-passes`' default (docs/design.md says why).
pub const DEFAULT_MAX_PASSES: u32 = 3;

/// A pass count: a whole number from 1.
pub fn parse_passes(s: &str) -> Result<u32, String> {
    match s.parse::<u32>() {
        Ok(n) if n >= 1 => Ok(n),
        _ => Err(format!("`{s}` is not a pass count (a whole number from 1)")),
    }
}

/// A probability in [0, 1].
pub fn parse_probability(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(p) if (0.0..=1.0).contains(&p) => Ok(p),
        _ => Err(format!("`{s}`: expected a probability in [0, 1]")),
    }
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

fn parse_key_arg(s: &str) -> Result<[u8; 32], String> {
    parse_key(s).map_err(|e| e.to_string())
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
