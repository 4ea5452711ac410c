//! What a flight or an evaluation leaves behind: the telemetry log, the result files and the
//! figures.
//!
//! Everything here is a sink: the companion, the evaluator and the trainer hand over plain
//! values and these modules turn them into the files docs/design.md ("Commands and files") fixes:
//! `flight.tlog` ([`tlog`], the MAVProxy/pymavlink format, so the usual log tools open it),
//! `result.json`, the `eval --json` summary and `episodes.csv` ([`result`], with exactly the
//! contract's keys and columns), and `trajectory.png`, Monte Carlo and training-curve figures
//! ([`plot`], rendered with a bundled font so no system font library is needed).

pub mod plot;
pub mod result;
pub mod tlog;

pub use plot::{
    plot_envelope, plot_monte_carlo, plot_training_comparison, plot_training_curves,
    plot_trajectory, read_metrics_csv, render_trajectory_rgb, ComparedRun, MetricsRow,
    MonteCarloEpisode, MonteCarloPlot, PlotError, TrackPoint, TrajectoryPlot,
};
pub use result::{
    percentiles, read_episodes_csv, sha256_file, wilson_ci95, write_atomic, write_episodes_csv,
    write_json_atomic, CompanionSettings, DropHeightOut, EpisodeCsvWriter, EpisodeRow, EvalMeta,
    EvalSummary, FlightResult, ImpactSource, Outcome, OutputError, PassOut, Percentiles,
    PolicyKind, Release,
};
pub use tlog::{unix_us, TlogError, TlogReader, TlogRecord, TlogWriter};
