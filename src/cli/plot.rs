//! `skydrop plot`: training curves of a run, Monte Carlo tracks of an evaluation, or a
//! comparison of several runs grouped by name.

use super::*;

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
