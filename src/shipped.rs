//! The shipped models, found wherever the binary runs from.
//!
//! `demo`, `fly` and `eval` fly `models/<preset>-<task>.safetensors` (+ `.json` card) by
//! default. They are looked up, in order: in `$SKYDROP_MODELS` when set (and only there); in a
//! `models/` folder beside the executable or up to three folders above it (a checkout's
//! `target/release/skydrop` finds the checkout's `models/`; an install prefix's
//! `share/skydrop/models` too); else the copy built into the binary (`include_bytes!`, about
//! 0.5 MB) is written once to a cache folder named by its content hash and used from there, so
//! an installed `skydrop` flies its shipped models from any working directory. `--model`
//! always overrides.

use crate::mdp::Task;
use sha2::{Digest, Sha256};
use skydrop_sitl::preset::Preset;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

/// One shipped model: its file stem and the bytes of its weights and card.
struct Builtin {
    /// `<preset>-<task>`.
    stem: &'static str,
    /// The safetensors file.
    weights: &'static [u8],
    /// The model card (JSON).
    card: &'static [u8],
}

macro_rules! builtin {
    ($stem:literal) => {
        Builtin {
            stem: $stem,
            weights: include_bytes!(concat!(
                env!("CARGO_MANIFEST_DIR"),
                "/models/",
                $stem,
                ".safetensors"
            )),
            card: include_bytes!(concat!(
                env!("CARGO_MANIFEST_DIR"),
                "/models/",
                $stem,
                ".json"
            )),
        }
    };
}

/// The models built into this binary (the ones `models/` held when it was built).
const BUILTIN: [Builtin; 4] = [
    builtin!("small-guidance"),
    builtin!("small-aiming"),
    builtin!("paper-guidance"),
    builtin!("paper-aiming"),
];

/// The file name of a preset's and task's model.
pub fn file_name(preset: Preset, task: Task) -> String {
    format!("{}-{}.safetensors", preset.name(), task.name())
}

/// Where the default model of `preset` and `task` is (see the module doc for the order). The
/// path may not exist (`$SKYDROP_MODELS` without it, or no cache folder could be written):
/// callers report it as absent.
pub fn model_path(preset: Preset, task: Task) -> PathBuf {
    let name = file_name(preset, task);
    if let Some(root) = std::env::var_os("SKYDROP_MODELS") {
        return PathBuf::from(root).join(name);
    }
    if let Some(p) = beside_executable(&name) {
        return p;
    }
    match builtin_dir() {
        Some(d) => d.join(name),
        None => PathBuf::from("models").join(name),
    }
}

/// `models/<name>` (with its card) beside the executable or up to three folders above it.
fn beside_executable(name: &str) -> Option<PathBuf> {
    let exe = std::env::current_exe().ok()?;
    let exe = exe.canonicalize().unwrap_or(exe);
    for dir in exe.ancestors().skip(1).take(4) {
        for models in [dir.join("models"), dir.join("share/skydrop/models")] {
            let p = models.join(name);
            if p.is_file() && p.with_extension("json").is_file() {
                return Some(p);
            }
        }
    }
    None
}

/// The cache folder holding the built-in models (written on first use), if it can be had.
fn builtin_dir() -> Option<PathBuf> {
    static DIR: OnceLock<Option<PathBuf>> = OnceLock::new();
    DIR.get_or_init(|| {
        let mut h = Sha256::new();
        for b in &BUILTIN {
            h.update(b.weights);
            h.update(b.card);
        }
        let tag: String = h.finalize()[..6]
            .iter()
            .map(|b| format!("{b:02x}"))
            .collect();
        let roots = [
            std::env::var_os("XDG_CACHE_HOME").map(PathBuf::from),
            std::env::var_os("HOME").map(|h| PathBuf::from(h).join(".cache")),
            Some(std::env::temp_dir()),
        ];
        roots
            .into_iter()
            .flatten()
            .map(|r| r.join("skydrop").join(format!("models-{tag}")))
            .find(|d| write_builtin(d).is_ok())
    })
    .clone()
}

/// Writes the built-in models into `dir` (each file through a temporary name and a rename,
/// so concurrent runs and a run killed mid-write never leave a torn file).
fn write_builtin(dir: &Path) -> std::io::Result<()> {
    std::fs::create_dir_all(dir)?;
    for b in &BUILTIN {
        for (ext, bytes) in [("safetensors", b.weights), ("json", b.card)] {
            let p = dir.join(format!("{}.{ext}", b.stem));
            if std::fs::read(&p).is_ok_and(|have| have == bytes) {
                continue;
            }
            let tmp = dir.join(format!(".{}.{ext}.{}", b.stem, std::process::id()));
            std::fs::write(&tmp, bytes)?;
            std::fs::rename(&tmp, &p)?;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_builtin_copy_is_the_shipped_files() {
        let dir = tempfile::tempdir().expect("tmp");
        write_builtin(dir.path()).expect("write");
        let models = Path::new(env!("CARGO_MANIFEST_DIR")).join("models");
        for b in &BUILTIN {
            for ext in ["safetensors", "json"] {
                let f = format!("{}.{ext}", b.stem);
                assert_eq!(
                    std::fs::read(dir.path().join(&f)).expect("written"),
                    std::fs::read(models.join(&f)).expect("shipped"),
                    "{f}"
                );
            }
        }
        // Written again over a torn file: repaired.
        std::fs::write(dir.path().join("small-aiming.json"), b"{").expect("tear");
        write_builtin(dir.path()).expect("rewrite");
        assert_eq!(
            std::fs::read(dir.path().join("small-aiming.json")).expect("read"),
            std::fs::read(models.join("small-aiming.json")).expect("shipped")
        );
    }
}
