//! `skydrop average`: the parameter-wise mean of saved actors, with a card saying what was
//! averaged.

use super::*;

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
    if let Some(dir) = a.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| format!("--out {}: {e}", dir.display()))?;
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
