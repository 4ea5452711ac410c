//! Policies that fly a task: the learned actor (safetensors + model card) and the expert.
//!
//! A model is always loaded with its card (same path, `.json`); the card must match the
//! preset, the task, the observation spec, its scales and the action scale, or loading fails
//! with an error naming the mismatch. A model never silently falls back to the expert.

use crate::expert;
use crate::mdp::{observation, Derived, Kinematics, MissionGeom, ObsSpec, Task};
use crate::td3::{Actor, NetShape};
use serde::{Deserialize, Serialize};
use skydrop_sitl::preset::{Preset, PresetConfig};
use std::path::{Path, PathBuf};

/// Errors loading a model.
#[derive(Debug, thiserror::Error)]
pub enum PolicyError {
    /// The card could not be read or parsed.
    #[error("model card {path}: {message}")]
    Card {
        /// The card's path.
        path: PathBuf,
        /// What went wrong.
        message: String,
    },
    /// The card does not match what this flight needs.
    #[error("model card {path} does not match: {message}")]
    Mismatch {
        /// The card's path.
        path: PathBuf,
        /// The mismatch, naming the field.
        message: String,
    },
    /// The weights could not be loaded into the card's network.
    #[error("model {path}: {message}")]
    Weights {
        /// The safetensors path.
        path: PathBuf,
        /// Why.
        message: String,
    },
}

/// Observation part of a model card.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ObsCard {
    /// The spec (`eq10`, `eq10+width`, `eq11`, `eq11+impact`, `eq11+impact+fine`).
    pub spec: ObsSpec,
    /// Value names in order.
    pub names: Vec<String>,
    /// Scales each value is divided by.
    pub scales: Vec<f64>,
}

/// Action part of a model card.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ActionCard {
    /// Name of the action (`n_z`).
    pub name: String,
    /// Commanded N_z = scale * actor output.
    pub scale: f64,
}

/// The model card (JSON beside the safetensors), docs/design.md's keys.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelCard {
    /// Task the actor flies.
    pub task: Task,
    /// Preset it was trained on.
    pub preset: Preset,
    /// Observation spec, names, scales.
    pub obs: ObsCard,
    /// Action name and scale.
    pub action: ActionCard,
    /// Actor layer widths from input to output.
    pub actor_layers: Vec<usize>,
    /// Hidden activation: `tanh` (skydrop's actors: tanh after every layer) or `relu` (ReLU
    /// hidden layers and a tanh output, as Stable-Baselines3's TD3 and SAC actors).
    pub activation: String,
    /// Reward it was trained with.
    #[serde(default)]
    pub reward: Option<String>,
    /// Hyperparameter set name (or the resolved values).
    #[serde(default)]
    pub hp: serde_json::Value,
    /// How it was trained (command, seed, commit, env steps, updates, wall time, machine).
    #[serde(default)]
    pub training: serde_json::Value,
    /// The eval JSON, if evaluated.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub evaluation: Option<serde_json::Value>,
}

impl ModelCard {
    /// The card path of a model path (same path, `.json`).
    pub fn path_for(model: &Path) -> PathBuf {
        model.with_extension("json")
    }

    /// Reads a card.
    pub fn load(path: &Path) -> Result<Self, PolicyError> {
        let text = std::fs::read_to_string(path).map_err(|e| PolicyError::Card {
            path: path.into(),
            message: e.to_string(),
        })?;
        serde_json::from_str(&text).map_err(|e| PolicyError::Card {
            path: path.into(),
            message: e.to_string(),
        })
    }

    /// Checks the card against the flight's preset and task.
    pub fn check(&self, path: &Path, preset: &PresetConfig, task: Task) -> Result<(), PolicyError> {
        let bad = |m: String| {
            Err(PolicyError::Mismatch {
                path: path.into(),
                message: m,
            })
        };
        if self.task != task {
            return bad(format!(
                "task is {} but this slot flies {}",
                self.task.name(),
                task.name()
            ));
        }
        if self.preset != preset.preset {
            return bad(format!(
                "preset is {} but the flight is {}",
                self.preset, preset.preset
            ));
        }
        if self.obs.spec.task() != task {
            return bad(format!(
                "obs.spec {} is not a {} observation",
                self.obs.spec.name(),
                task.name()
            ));
        }
        let dim = self.obs.spec.dim();
        if self.actor_layers.len() < 3 || self.actor_layers[0] != dim {
            return bad(format!(
                "actor_layers {:?} do not take the {dim} values of obs.spec {}",
                self.actor_layers,
                self.obs.spec.name()
            ));
        }
        if self.actor_layers.last() != Some(&1) {
            return bad(format!(
                "actor_layers {:?} must end in 1 output (n_z)",
                self.actor_layers
            ));
        }
        if self.obs.names.len() != dim
            || self
                .obs
                .names
                .iter()
                .zip(self.obs.spec.names())
                .any(|(a, b)| a != b)
        {
            return bad(format!(
                "obs.names {:?} differ from {:?}",
                self.obs.names,
                self.obs.spec.names()
            ));
        }
        let want = self.obs.spec.scales(preset);
        if self.obs.scales.len() != want.len()
            || self
                .obs
                .scales
                .iter()
                .zip(&want)
                .any(|(a, b)| (a - b).abs() > 1e-9 * b.abs().max(1.0))
        {
            return bad(format!(
                "obs.scales {:?} differ from this build's {:?}",
                self.obs.scales, want
            ));
        }
        if (self.action.scale - preset.nz_max).abs() > 1e-9 {
            return bad(format!(
                "action.scale {} differs from the preset's N_z max {}",
                self.action.scale, preset.nz_max
            ));
        }
        if self.activation != "tanh" && self.activation != "relu" {
            return bad(format!(
                "activation `{}` is not supported (tanh, or relu hidden layers with a tanh output)",
                self.activation
            ));
        }
        Ok(())
    }

    /// The actor's network shape (critic widths are irrelevant to flying).
    pub fn net_shape(&self) -> NetShape {
        let l = &self.actor_layers;
        NetShape {
            obs_dim: l[0],
            action_dim: l[l.len() - 1],
            actor_input: l[1],
            actor_hidden: l[2..l.len() - 1].to_vec(),
            critic_input: 128,
            critic_hidden: vec![256],
        }
    }
}

/// What flies one task.
pub trait TaskPolicy: Send {
    /// Commanded N_z (physical) for the state; must be finite.
    fn command(&mut self, k: &Kinematics, m: &MissionGeom, d: &Derived) -> PolicyOutput;
}

/// A command and whether it had to be replaced.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PolicyOutput {
    /// Commanded N_z.
    pub nz: f64,
    /// Set when the raw output was non-finite or out of range and wings level was sent.
    pub replaced: bool,
}

/// A hand-written law (the expert, or the tangent guide) for one task.
pub struct ExpertPolicy {
    /// Which task.
    pub task: Task,
    /// N_z max of the preset.
    pub nz_max: f64,
    /// Which guidance law.
    pub guide: expert::Guide,
    /// The tangent guide's margin, turn radii.
    pub tangent_margin: f64,
}

impl ExpertPolicy {
    /// The potential-field expert for one task.
    pub fn expert(task: Task, nz_max: f64) -> Self {
        ExpertPolicy {
            task,
            nz_max,
            guide: expert::Guide::Expert,
            tangent_margin: expert::TANGENT_MARGIN_TURN_RADII,
        }
    }
}

impl TaskPolicy for ExpertPolicy {
    fn command(&mut self, k: &Kinematics, m: &MissionGeom, d: &Derived) -> PolicyOutput {
        sanitize(
            expert::command_with(
                self.guide,
                self.tangent_margin,
                self.task,
                k,
                m,
                d,
                self.nz_max,
            ) / self.nz_max,
            self.nz_max,
        )
    }
}

/// Maps a normalised action to N_z; non-finite or out-of-range -> wings level.
pub fn sanitize(a: f64, nz_max: f64) -> PolicyOutput {
    if a.is_finite() && a.abs() <= 1.0 + 1e-6 {
        PolicyOutput {
            nz: a.clamp(-1.0, 1.0) * nz_max,
            replaced: false,
        }
    } else {
        PolicyOutput {
            nz: 0.0,
            replaced: true,
        }
    }
}

/// A learned actor with its card.
pub struct ModelPolicy {
    /// The card it was loaded with.
    pub card: ModelCard,
    /// The actor.
    actor: Actor,
    /// Reused observation buffer.
    obs: Vec<f32>,
}

impl ModelPolicy {
    /// Loads `model` (safetensors) and its card, checking the card against preset and task.
    pub fn load(model: &Path, preset: &PresetConfig, task: Task) -> Result<Self, PolicyError> {
        let card_path = ModelCard::path_for(model);
        let card = ModelCard::load(&card_path)?;
        card.check(&card_path, preset, task)?;
        let actor =
            Actor::load_with_hidden(model, &card.net_shape(), &card.activation).map_err(|e| {
                PolicyError::Weights {
                    path: model.into(),
                    message: e.to_string(),
                }
            })?;
        Ok(Self {
            card,
            actor,
            obs: Vec::with_capacity(16),
        })
    }
}

impl TaskPolicy for ModelPolicy {
    fn command(&mut self, k: &Kinematics, m: &MissionGeom, d: &Derived) -> PolicyOutput {
        observation(
            self.card.obs.spec,
            &self.card.obs.scales,
            k,
            m,
            d,
            &mut self.obs,
        );
        let a = match self.actor.forward(&self.obs) {
            Ok(v) => v.first().copied().map(f64::from).unwrap_or(f64::NAN),
            Err(_) => f64::NAN,
        };
        sanitize(a, self.card.action.scale)
    }
}

/// The default model path of a preset and task: the shipped
/// `models/<preset>-<task>.safetensors`, found wherever the binary runs from
/// ([`crate::shipped`]).
pub fn default_model_path(preset: Preset, task: Task) -> PathBuf {
    crate::shipped::model_path(preset, task)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn card() -> ModelCard {
        let cfg = PresetConfig::small();
        ModelCard {
            task: Task::Guidance,
            preset: Preset::Small,
            obs: ObsCard {
                spec: ObsSpec::Eq10,
                names: ObsSpec::Eq10
                    .names()
                    .iter()
                    .map(|s| s.to_string())
                    .collect(),
                scales: ObsSpec::Eq10.scales(&cfg),
            },
            action: ActionCard {
                name: "n_z".into(),
                scale: cfg.nz_max,
            },
            actor_layers: vec![11, 8, 8, 1],
            activation: "tanh".into(),
            reward: Some("advice".into()),
            hp: serde_json::Value::Null,
            training: serde_json::Value::Null,
            evaluation: None,
        }
    }

    #[test]
    fn card_checks_name_the_mismatch() {
        let cfg = PresetConfig::small();
        let p = Path::new("m.json");
        assert!(card().check(p, &cfg, Task::Guidance).is_ok());
        let e = card()
            .check(p, &PresetConfig::paper(), Task::Guidance)
            .unwrap_err()
            .to_string();
        assert!(e.contains("preset"), "{e}");
        let e = card().check(p, &cfg, Task::Aiming).unwrap_err().to_string();
        assert!(e.contains("task"), "{e}");
        let mut c = card();
        c.actor_layers[0] = 9;
        let e = c.check(p, &cfg, Task::Guidance).unwrap_err().to_string();
        assert!(e.contains("actor_layers"), "{e}");
        let mut c = card();
        c.obs.scales[3] = 1.0;
        let e = c.check(p, &cfg, Task::Guidance).unwrap_err().to_string();
        assert!(e.contains("obs.scales"), "{e}");
    }

    #[test]
    fn model_round_trip_and_wrong_dimension() {
        let dir = tempfile::tempdir().expect("tempdir");
        let cfg = PresetConfig::small();
        let c = card();
        let actor = Actor::new(c.net_shape(), 1).expect("actor");
        let path = dir.path().join("small-guidance.safetensors");
        actor.save(&path).expect("save");
        std::fs::write(
            ModelCard::path_for(&path),
            serde_json::to_string(&c).expect("json"),
        )
        .expect("write");
        let mut p = ModelPolicy::load(&path, &cfg, Task::Guidance).expect("loads");
        let m = MissionGeom::new(
            &cfg,
            [3000.0, 0.0],
            vec![],
            [0.0, 0.0],
            3000.0,
            skydrop_sitl::payload::FallSummary {
                range_m: 100.0,
                fall_time_s: 5.0,
            },
            [0.0; 2],
        );
        let k = Kinematics {
            vn: 20.0,
            h: 100.0,
            ..Default::default()
        };
        let d = crate::mdp::derive(&k, &m);
        let out = p.command(&k, &m, &d);
        assert!(out.nz.is_finite() && out.nz.abs() <= 1.0 && !out.replaced);
        // A card claiming another hidden width than the weights: a clear error.
        let mut c2 = c.clone();
        c2.actor_layers = vec![11, 16, 8, 1];
        std::fs::write(
            ModelCard::path_for(&path),
            serde_json::to_string(&c2).expect("json"),
        )
        .expect("write");
        let e = ModelPolicy::load(&path, &cfg, Task::Guidance)
            .err()
            .expect("must fail")
            .to_string();
        assert!(e.contains("shape") || e.contains("tensor"), "{e}");
    }

    #[test]
    fn nan_and_out_of_range_become_wings_level() {
        assert_eq!(
            sanitize(f64::NAN, 2.0),
            PolicyOutput {
                nz: 0.0,
                replaced: true
            }
        );
        assert_eq!(
            sanitize(1.5, 2.0),
            PolicyOutput {
                nz: 0.0,
                replaced: true
            }
        );
        assert_eq!(
            sanitize(-0.5, 2.0),
            PolicyOutput {
                nz: -1.0,
                replaced: false
            }
        );
    }
}
