//! The environments the loop steps (offline or over a lockstep link) and the episode buffer
//! (a finished episode enters the replay buffer whole).

use super::*;

/// One training environment: offline or over a link (which can reconnect).
pub(crate) enum TrainEnv {
    Offline(Box<OfflineEnv>),
    Link(Box<LinkEnv>, String),
}

impl TrainEnv {
    pub(crate) fn new(kind: &EnvKind, cfg: EnvConfig) -> Result<Self, EnvError> {
        Ok(match kind {
            EnvKind::Offline => TrainEnv::Offline(Box::new(OfflineEnv::offline(cfg))),
            EnvKind::Link(c) => TrainEnv::Link(Box::new(LinkEnv::link(c, cfg)?), c.clone()),
        })
    }
    pub(crate) fn reset(&mut self, seed: u32) -> Result<(), EnvError> {
        match self {
            TrainEnv::Offline(e) => e.reset(seed).map(|_| ()),
            TrainEnv::Link(e, _) => e.reset(seed).map(|_| ()),
        }
    }
    pub(crate) fn step(&mut self, a: f32) -> Result<StepOut, EnvError> {
        match self {
            TrainEnv::Offline(e) => e.step(a),
            TrainEnv::Link(e, _) => e.step(a),
        }
    }
    pub(crate) fn obs(&self) -> &[f32] {
        match self {
            TrainEnv::Offline(e) => e.obs(),
            TrainEnv::Link(e, _) => e.obs(),
        }
    }
    /// The teacher's normalised action for the current state.
    pub(crate) fn teacher(&self, guide: Guide, tangent_margin: f64) -> f32 {
        let (task, nz_max, k, g, d) = match self {
            TrainEnv::Offline(e) => (
                e.task(),
                e.cfg.preset.nz_max,
                *e.kinematics(),
                e.geom(),
                e.derived(),
            ),
            TrainEnv::Link(e, _) => (
                e.task(),
                e.cfg.preset.nz_max,
                *e.kinematics(),
                e.geom(),
                e.derived(),
            ),
        };
        match (g, d) {
            (Some(g), Some(d)) => crate::mdp::nz_action(
                expert::command_with(guide, tangent_margin, task, &k, g, d, nz_max),
                nz_max,
            ),
            _ => 0.0,
        }
    }
    /// A link env opens a fresh socket to the same SITL.
    pub(crate) fn reconnect(&mut self) -> Result<(), EnvError> {
        if let TrainEnv::Link(e, c) = self {
            let cfg = e.cfg.clone();
            **e = LinkEnv::link(c, cfg)?;
        }
        Ok(())
    }
}

/// The transitions of one episode, stored in the replay buffer when it ends.
#[derive(Default)]
pub(crate) struct EpisodeBuf {
    pub(crate) obs: Vec<f32>,
    pub(crate) actions: Vec<f32>,
    /// The expert's action in each state (the anchor of `td3.bc_anchor`).
    pub(crate) expert: Vec<f32>,
    pub(crate) rewards: Vec<f32>,
    pub(crate) next_obs: Vec<f32>,
    pub(crate) terminated: Vec<bool>,
    pub(crate) ret: f64,
}

impl EpisodeBuf {
    pub(crate) fn clear(&mut self) {
        self.obs.clear();
        self.actions.clear();
        self.expert.clear();
        self.rewards.clear();
        self.next_obs.clear();
        self.terminated.clear();
        self.ret = 0.0;
    }
    pub(crate) fn len(&self) -> usize {
        self.rewards.len()
    }
    pub(crate) fn store(&self, replay: &mut PrioritizedReplay) -> Result<(), PerError> {
        let o = replay.obs_dim();
        for j in 0..self.len() {
            let slot = replay.push(
                &self.obs[j * o..(j + 1) * o],
                &self.actions[j..j + 1],
                self.rewards[j],
                &self.next_obs[j * o..(j + 1) * o],
                self.terminated[j],
            )?;
            replay.set_expert(slot, &self.expert[j..j + 1])?;
        }
        Ok(())
    }
}

pub(crate) fn scenario_seed(rng: &mut ChaCha8Rng) -> u32 {
    rng.random_range(0..7_000_000u32)
}
