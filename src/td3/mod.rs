//! PER-TD3 (paper 2.2, Algorithm 1, Tables 1-5): networks, the update step, checkpoints.
//!
//! Reads top to bottom like CleanRL's `td3_continuous_action.py`: hyperparameters
//! ([`Td3Config`]), network shapes ([`NetShape`]), the networks (an actor in the normalised
//! [-1, 1] action space and a pair of critics), then [`Td3::update`]: clipped double Q with
//! target policy smoothing (Eq. 14, 16-17), an IS-weighted MSE (Eq. 34-35), soft target
//! updates after every critic update (Eq. 15) and a delayed actor update every
//! `policy_delay`-th critic update. The environment loop, the replay buffer
//! ([`crate::per`]) and exploration scheduling belong to the trainer.
//!
//! # Layout
//! This file: errors, hyperparameters, shapes, then [`Td3`] (act, explore, TD targets, the
//! update, checkpoints), top to bottom. Beside it: `net` (layers, the stacked critic pair, the
//! hand-written backward), `kernels` (fused in-place ops, weighted MSE), `infer` (the batch-1
//! f32 MLP), `actor` (the actor alone, its safetensors files, averaging).
//!
//! # Public API
//! ```text
//! Td3Config::paper() / paper_aiming() / default()     Table 1 + Tables 2-3 / 4-5
//! NetShape::new(&cfg, obs_dim, action_dim) -> NetShape; shape.actor_layers() -> Vec<usize>
//! Td3::new(cfg, shape, seed) -> Result<Td3>
//! td3.act(&[f32]) -> Result<Vec<f32>>                 deterministic, batch 1 (f32 path)
//! td3.act_batch(&[f32], n) -> Result<Vec<f32>>        deterministic, candle
//! td3.explore(&[f32], &mut rng) -> Result<Vec<f32>>   act + N(0, sigma), clamped (Eq. 36)
//! td3.td_targets(&batch, &mut rng) -> Result<Vec<f32>>
//! td3.update(&batch, &mut rng) -> Result<UpdateStats>
//! td3.save_actor(path) / Actor::load(path, shape) -> Result<Actor>; actor.forward(&[f32])
//! td3.save_checkpoint(dir) / Td3::load_checkpoint(dir, cfg, shape) -> Result<Td3>
//! td3.load_networks(dir)  (transfer: networks only, fresh optimisers)
//! ```
//!
//! # Implementation notes (why it looks the way it does)
//! - The two critics (and the two target critics) are one stacked network: every weight is
//!   `[2, out, in]`, so one batched matmul evaluates both critics. Actor weights are
//!   `[1, out, in]` internally and saved as `[out, in]` (PyTorch's `nn.Linear` layout).
//! - The backward pass is written by hand (tested against candle autograd): candle's
//!   autograd computes every input gradient and accumulates each into a fresh zero tensor,
//!   about twice the work. Bias + activation and the activation derivatives are fused
//!   in-place ops, tanh is a vectorisable rational approximation, and Adam and the soft
//!   updates run in place: the only allocations left are matmul outputs.
//! - Parameters are plain tensors (not `Var`s), so no autograd graph is recorded. They are
//!   updated in place, so a parameter tensor must never share storage with another tensor
//!   (targets are made with `Tensor::copy`, never `clone`).
//! - Linear layers are initialised like PyTorch's default (weights and biases uniform in
//!   `+-1/sqrt(fan_in)`) from a seeded ChaCha8 stream: the same seed gives the same networks,
//!   and a deep tanh actor does not start saturated (candle_nn's Kaiming init is 2.4x wider).
//! - Batch-1 inference ([`Td3::act`], [`Actor::forward`]) uses [`ActorF32`], a plain f32 MLP
//!   with AVX2/FMA dispatch at run time, checked against the candle path to 1e-5.

use crate::adam::{f32_slice, f32_slice_mut, Adam, AdamConfig, AdamError};
use crate::per::Batch;
use candle_core::{CpuStorage, DType, Device, InplaceOp1, InplaceOp2, Layout, Storage, Tensor};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::cell::RefCell;
use std::collections::HashMap;
use std::path::{Path, PathBuf};

mod actor;
mod heap;
mod infer;
mod kernels;
mod net;
mod pair;

use actor::*;
pub use actor::{average_actors, Actor};
use heap::keep_heap;
pub use infer::ActorF32;
use kernels::*;
pub use kernels::{fast_tanh, gaussian};
use net::*;
use pair::pmm;
#[cfg(test)]
pub(crate) use pair::TEST_THREADS;
pub(crate) use pair::{join2, SPLIT_ELEMS};
pub use pair::{set_update_threads, update_threads};

/// Errors of the TD3 networks and their files.
#[derive(Debug, thiserror::Error)]
pub enum Td3Error {
    /// A tensor operation failed.
    #[error("candle: {0}")]
    Candle(#[from] candle_core::Error),
    /// The optimiser refused a step or a saved state.
    #[error("optimiser: {0}")]
    Adam(#[from] AdamError),
    /// Reading or writing a file failed.
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    /// A file is not valid safetensors.
    #[error("{}: not a valid safetensors file: {source}", path.display())]
    Format {
        path: PathBuf,
        source: candle_core::Error,
    },
    /// A tensor the network shape needs is absent from the file.
    #[error("{}: missing tensor `{name}` (file made for another network shape?)", path.display())]
    Missing { path: PathBuf, name: String },
    /// A tensor has another shape than the model card's network needs.
    #[error("{}: tensor `{name}` has shape {got:?}, the network shape needs {expected:?}", path.display())]
    Shape {
        path: PathBuf,
        name: String,
        expected: Vec<usize>,
        got: Vec<usize>,
    },
    /// A tensor is not f32.
    #[error("{}: tensor `{name}` has dtype {got:?}, expected f32", path.display())]
    DType {
        path: PathBuf,
        name: String,
        got: DType,
    },
    /// The file has tensors this network shape does not have (e.g. more layers).
    #[error("{}: unexpected tensors {names:?} (file made for another network shape?)", path.display())]
    Unexpected { path: PathBuf, names: Vec<String> },
    /// An input slice has the wrong length.
    #[error("{what} has length {got}, expected {expected}")]
    Dim {
        what: &'static str,
        expected: usize,
        got: usize,
    },
    /// A network shape or hyperparameter is out of range.
    #[error("invalid configuration: {0}")]
    Config(String),
}

/// Result alias of this module.
pub type Result<T> = std::result::Result<T, Td3Error>;

// ---------------------------------------------------------------------------------------
// Hyperparameters
// ---------------------------------------------------------------------------------------

/// TD3 hyperparameters. `Default` is [`Td3Config::paper`] (Table 1, guidance networks).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Td3Config {
    /// Discount factor gamma; the paper gives none, 0.99 as CleanRL.
    pub gamma: f64,
    /// Soft update coefficient tau of every target network (Eq. 15, Table 1).
    pub tau: f64,
    /// Adam learning rate eta of actor and critics (Table 1).
    pub learning_rate: f64,
    /// Adam first-moment decay (PyTorch default).
    pub adam_beta1: f64,
    /// Adam second-moment decay (PyTorch default).
    pub adam_beta2: f64,
    /// Adam epsilon (PyTorch default).
    pub adam_eps: f64,
    /// Minibatch size k of a critic update (Table 1).
    pub batch_size: usize,
    /// Replay capacity N in transitions (Table 1).
    pub buffer_size: usize,
    /// Env steps between critic updates, K (Table 1).
    pub train_every: usize,
    /// Env steps collected before the first update (a minibatch must be drawable).
    pub learning_starts: usize,
    /// Critic updates per actor + actor-target update, N_delayed (Table 1).
    pub policy_delay: u64,
    /// Critic updates before the first actor update (0: Algorithm 1, from the first): the
    /// critics first learn the values of a behaviour-cloned actor before it follows them.
    pub actor_starts: u64,
    /// Weight of the expert anchor in the actor loss (0: off, Algorithm 1). When positive the
    /// actor minimises `-mean Q1(s, pi(s)) / mean |Q1| + bc_anchor * mean |pi(s) - a_E(s)|^2`
    /// with `a_E` the expert's action stored with each transition: TD3+BC (Fujimoto and Gu
    /// 2021) with the expert's labels in place of the dataset's actions (their alpha 2.5 is
    /// `bc_anchor` 0.4). The Q term is scale-free, so the weight means the same on any reward.
    pub bc_anchor: f64,
    /// Std of the target policy smoothing noise sigma~ (Eq. 17), in [-1, 1] action units.
    pub policy_noise: f64,
    /// Clip c of the target policy smoothing noise (Eq. 17).
    pub noise_clip: f64,
    /// Std of the Gaussian exploration noise sigma (Eq. 36), in [-1, 1] action units.
    pub exploration_noise: f64,
    /// PER priority exponent alpha (Eq. 30, Table 1).
    pub per_alpha: f64,
    /// Initial PER IS exponent beta0, annealed to 1 over the run (Table 1).
    pub per_beta0: f64,
    /// Width of the actor's input layer (Tables 3/5: 64, tanh).
    pub actor_input: usize,
    /// Width of each actor hidden layer (Tables 3/5: 256, tanh).
    pub actor_hidden_width: usize,
    /// Number of actor hidden layers (8 guidance, 4 aiming).
    pub actor_hidden_layers: usize,
    /// Width of each of the critic's state and action input layers (Tables 2/4: 128, ReLU).
    pub critic_input: usize,
    /// Width of each critic hidden layer (Tables 2/4: 256, ReLU).
    pub critic_hidden_width: usize,
    /// Number of critic hidden layers (8 guidance, 4 aiming).
    pub critic_hidden_layers: usize,
}

impl Td3Config {
    /// Table 1 with the guidance networks of Tables 2-3 (8 hidden layers).
    pub fn paper() -> Self {
        Td3Config {
            gamma: 0.99,
            tau: 0.01,
            learning_rate: 1e-3,
            adam_beta1: 0.9,
            adam_beta2: 0.999,
            adam_eps: 1e-8,
            batch_size: 128,
            buffer_size: 100_000,
            train_every: 100,
            learning_starts: 128,
            policy_delay: 10,
            actor_starts: 0,
            bc_anchor: 0.0,
            policy_noise: 0.2,
            noise_clip: 0.5,
            exploration_noise: 0.1,
            per_alpha: 0.5,
            per_beta0: 0.4,
            actor_input: 64,
            actor_hidden_width: 256,
            actor_hidden_layers: 8,
            critic_input: 128,
            critic_hidden_width: 256,
            critic_hidden_layers: 8,
        }
    }

    /// Table 1 with the aiming networks of Tables 4-5 (4 hidden layers).
    pub fn paper_aiming() -> Self {
        Td3Config {
            actor_hidden_layers: 4,
            critic_hidden_layers: 4,
            ..Self::paper()
        }
    }

    fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(Td3Error::Config(m));
        if !(self.tau > 0.0 && self.tau <= 1.0) {
            return bad(format!("tau {} must be in (0, 1]", self.tau));
        }
        if !(0.0..=1.0).contains(&self.gamma) {
            return bad(format!("gamma {} must be in [0, 1]", self.gamma));
        }
        if !(self.learning_rate > 0.0 && self.learning_rate.is_finite()) {
            return bad(format!("learning_rate {}", self.learning_rate));
        }
        if !(self.bc_anchor >= 0.0 && self.bc_anchor.is_finite()) {
            return bad(format!("bc_anchor {} must be >= 0", self.bc_anchor));
        }
        if self.policy_delay == 0 || self.batch_size == 0 {
            return bad("policy_delay and batch_size must be positive".into());
        }
        if !(self.policy_noise >= 0.0 && self.noise_clip >= 0.0 && self.exploration_noise >= 0.0) {
            return bad("noise scales must be >= 0".into());
        }
        Ok(())
    }
}

impl Default for Td3Config {
    fn default() -> Self {
        Self::paper()
    }
}

/// The layer sizes of the actor and critics, as saved in a model card.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NetShape {
    /// Observation length (11 guidance, 7 or 9 aiming).
    pub obs_dim: usize,
    /// Action length (1: the commanded N_z).
    pub action_dim: usize,
    /// Actor input layer width (tanh).
    pub actor_input: usize,
    /// Actor hidden layer widths (tanh), after the input layer.
    pub actor_hidden: Vec<usize>,
    /// Width of each critic input layer (state and action, ReLU, concatenated).
    pub critic_input: usize,
    /// Critic hidden layer widths (ReLU), after the concatenation.
    pub critic_hidden: Vec<usize>,
}

impl NetShape {
    /// The shape the hyperparameters describe for a task's observation and action sizes.
    pub fn new(cfg: &Td3Config, obs_dim: usize, action_dim: usize) -> Self {
        NetShape {
            obs_dim,
            action_dim,
            actor_input: cfg.actor_input,
            actor_hidden: vec![cfg.actor_hidden_width; cfg.actor_hidden_layers],
            critic_input: cfg.critic_input,
            critic_hidden: vec![cfg.critic_hidden_width; cfg.critic_hidden_layers],
        }
    }

    /// Actor layer widths from input to output, e.g. `[11, 64, 256 x 8, 1]` (model card).
    pub fn actor_layers(&self) -> Vec<usize> {
        let mut v = vec![self.obs_dim, self.actor_input];
        v.extend(&self.actor_hidden);
        v.push(self.action_dim);
        v
    }

    fn validate(&self) -> Result<()> {
        if self.obs_dim == 0
            || self.action_dim == 0
            || self.actor_input == 0
            || self.critic_input == 0
            || self.actor_hidden.contains(&0)
            || self.critic_hidden.contains(&0)
        {
            return Err(Td3Error::Config(format!(
                "every layer width must be positive: {self:?}"
            )));
        }
        Ok(())
    }
}

// ---------------------------------------------------------------------------------------
// TD3
// ---------------------------------------------------------------------------------------

/// What one [`Td3::update`] measured (CleanRL's metric names).
#[derive(Debug, Clone, PartialEq)]
pub struct UpdateStats {
    /// `losses/qf1_loss`: IS-weighted MSE of critic 1, `mean(w (Q1 - y)^2)`.
    pub qf1_loss: f32,
    /// `losses/qf2_loss`: the same for critic 2.
    pub qf2_loss: f32,
    /// `losses/qf1_values`: mean Q1(s, a) over the batch.
    pub qf1_values: f32,
    /// `losses/actor_loss`: `-mean Q1(s, pi(s))`, when this update ran the actor.
    pub actor_loss: Option<f32>,
    /// `|delta_j| = |y_j - min(Q1, Q2)(s_j, a_j)|` per sample (Eq. 32), for the priorities.
    pub td_abs: Vec<f32>,
    /// Critic updates so far, this one included.
    pub critic_updates: u64,
}

/// The PER-TD3 learner: actor, two critics, their targets and both optimisers.
#[derive(Debug)]
pub struct Td3 {
    /// Hyperparameters.
    cfg: Td3Config,
    /// Layer sizes.
    shape: NetShape,
    /// Online actor pi_phi.
    actor: Actor,
    /// Target actor pi'.
    actor_target: Net,
    /// Online critics Q1, Q2 (stacked).
    critic: Net,
    /// Target critics Q1', Q2' (stacked).
    critic_target: Net,
    /// Adam over the actor's parameters; its step count = actor updates.
    actor_opt: Adam,
    /// Adam over both critics' parameters; its step count = critic updates (delay schedule).
    critic_opt: Adam,
}

/// File names inside a checkpoint directory.
const CKPT_FILES: [&str; 6] = [
    "actor.safetensors",
    "actor_target.safetensors",
    "critic.safetensors",
    "critic_target.safetensors",
    "adam_actor.safetensors",
    "adam_critic.safetensors",
];

impl Td3 {
    /// Fresh networks from `seed` (targets start as copies of the online networks).
    pub fn new(cfg: Td3Config, shape: NetShape, seed: u64) -> Result<Self> {
        keep_heap();
        cfg.validate()?;
        shape.validate()?;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let actor_net = Net::actor(&shape, &mut rng)?;
        let critic = Net::critic_pair(&shape, &mut rng)?;
        let actor_target = actor_net.deep_copy()?;
        let critic_target = critic.deep_copy()?;
        let actor_opt = actor_net.adam(&cfg);
        let critic_opt = critic.adam(&cfg);
        Ok(Td3 {
            actor: Actor::from_net(shape.clone(), actor_net)?,
            cfg,
            shape,
            actor_target,
            critic,
            critic_target,
            actor_opt,
            critic_opt,
        })
    }

    /// Hyperparameters.
    pub fn config(&self) -> &Td3Config {
        &self.cfg
    }

    /// Layer sizes.
    pub fn shape(&self) -> &NetShape {
        &self.shape
    }

    /// The online actor.
    pub fn actor(&self) -> &Actor {
        &self.actor
    }

    /// Critic updates done (also the critic optimiser's step count).
    pub fn critic_updates(&self) -> u64 {
        self.critic_opt.steps()
    }

    /// Actor updates done.
    pub fn actor_updates(&self) -> u64 {
        self.actor_opt.steps()
    }

    /// Deterministic action `pi(obs)` in [-1, 1] (batch 1, f32 path).
    pub fn act(&self, obs: &[f32]) -> Result<Vec<f32>> {
        self.actor.forward(obs)
    }

    /// Deterministic actions for `n` row-major observations (candle).
    pub fn act_batch(&self, obs: &[f32], n: usize) -> Result<Vec<f32>> {
        self.actor.forward_batch(obs, n)
    }

    /// Exploration action `clamp(pi(obs) + N(0, sigma), -1, 1)` (Eq. 36).
    pub fn explore(&self, obs: &[f32], rng: &mut impl Rng) -> Result<Vec<f32>> {
        let mut a = self.act(obs)?;
        let sigma = self.cfg.exploration_noise;
        for x in &mut a {
            *x = (f64::from(*x) + sigma * gaussian(rng)).clamp(-1.0, 1.0) as f32;
        }
        Ok(a)
    }

    fn check_batch(&self, batch: &Batch) -> Result<usize> {
        let b = batch.len();
        let (o, a) = (self.shape.obs_dim, self.shape.action_dim);
        let checks: [(&'static str, usize, usize); 6] = [
            ("batch obs", batch.obs.len(), b * o),
            ("batch next_obs", batch.next_obs.len(), b * o),
            ("batch actions", batch.actions.len(), b * a),
            ("batch weights", batch.weights.len(), b),
            ("batch terminated", batch.terminated.len(), b),
            ("batch indices", batch.indices.len(), b),
        ];
        for (what, got, expected) in checks {
            expect_len(what, got, expected)?;
        }
        if b == 0 {
            return Err(Td3Error::Dim {
                what: "batch",
                expected: 1,
                got: 0,
            });
        }
        Ok(b)
    }

    /// `x` repeated for both critics: `[2, B, d]`.
    fn pair_input(x: &[f32], b: usize, d: usize) -> Result<Tensor> {
        let mut v = Vec::with_capacity(2 * x.len());
        v.extend_from_slice(x);
        v.extend_from_slice(x);
        Ok(Tensor::from_vec(v, (2, b, d), &Device::Cpu)?)
    }

    /// The clipped double-Q targets `y = r + gamma (1 - terminated) min(Q1', Q2')(s', a~)`
    /// with `a~ = clamp(pi'(s') + clamp(N(0, sigma~), -c, c), -1, 1)` (Eq. 14, 16-17), the
    /// noise drawn per sample and action dimension from `rng`.
    pub fn td_targets(&self, batch: &Batch, rng: &mut impl Rng) -> Result<Vec<f32>> {
        let b = self.check_batch(batch)?;
        let (o, a) = (self.shape.obs_dim, self.shape.action_dim);
        let s2 = Self::pair_input(&batch.next_obs, b, o)?;
        let (next_pi, _) = self
            .actor_target
            .forward_seq(&s2.narrow(0, 0, 1)?, 1, false)?;
        let mut next_a = host(&next_pi)?;
        let (sigma, clip) = (self.cfg.policy_noise, self.cfg.noise_clip);
        for x in &mut next_a {
            let noise = (sigma * gaussian(rng)).clamp(-clip, clip);
            *x = (f64::from(*x) + noise).clamp(-1.0, 1.0) as f32;
        }
        let a2 = Self::pair_input(&next_a, b, a)?;
        let (q_next, _) = self.critic_target.critic_forward(2, &s2, &a2, false)?;
        let q_next = host(&q_next)?;
        let gamma = self.cfg.gamma;
        Ok((0..b)
            .map(|j| {
                let min_q = f64::from(q_next[j].min(q_next[b + j]));
                let not_done = 1.0 - f64::from(batch.terminated[j]);
                (f64::from(batch.rewards[j]) + gamma * not_done * min_q) as f32
            })
            .collect())
    }

    /// One critic update (and, every `policy_delay`-th time, an actor update) on `batch`.
    pub fn update(&mut self, batch: &Batch, rng: &mut impl Rng) -> Result<UpdateStats> {
        let b = self.check_batch(batch)?;
        let (o, a) = (self.shape.obs_dim, self.shape.action_dim);

        // Critics: IS-weighted MSE of both critics against the shared target y.
        let y = self.td_targets(batch, rng)?;
        let s = Self::pair_input(&batch.obs, b, o)?;
        let act = Self::pair_input(&batch.actions, b, a)?;
        let (q, hs) = self.critic.critic_forward(2, &s, &act, true)?;
        let q = host(&q)?;
        let (mut l1, mut l2, mut q1_sum) = (0.0f64, 0.0f64, 0.0f64);
        let mut gq = vec![0.0f32; 2 * b];
        let mut td_abs = Vec::with_capacity(b);
        let inv_b = 1.0 / b as f64;
        for j in 0..b {
            let w = f64::from(batch.weights[j]);
            let (q1, q2, yj) = (f64::from(q[j]), f64::from(q[b + j]), f64::from(y[j]));
            l1 += w * (q1 - yj).powi(2);
            l2 += w * (q2 - yj).powi(2);
            q1_sum += q1;
            // d/dq of mean(w (q - y)^2).
            gq[j] = (2.0 * w * (q1 - yj) * inv_b) as f32;
            gq[b + j] = (2.0 * w * (q2 - yj) * inv_b) as f32;
            td_abs.push((yj - q1.min(q2)).abs() as f32);
        }
        let gq = Tensor::from_vec(gq, (2, b, 1), &Device::Cpu)?;
        let (grads, _) = self.critic.critic_backward(2, &hs, gq, true, false)?;
        drop(hs);
        self.critic_opt.step(&self.critic.params(), &grads)?;
        drop(grads);
        self.critic_target
            .soft_update_from(&self.critic, self.cfg.tau)?;

        // Delayed actor: maximise Q1(s, pi(s)), then the actor target.
        let critic_updates = self.critic_opt.steps();
        let actor_loss = if critic_updates > self.cfg.actor_starts
            && critic_updates.is_multiple_of(self.cfg.policy_delay)
        {
            Some(self.update_actor(
                &s.narrow(0, 0, 1)?,
                b,
                &batch.expert_actions,
                &batch.anchor_weights,
            )?)
        } else {
            None
        };
        Ok(UpdateStats {
            qf1_loss: (l1 * inv_b) as f32,
            qf2_loss: (l2 * inv_b) as f32,
            qf1_values: (q1_sum * inv_b) as f32,
            actor_loss,
            td_abs,
            critic_updates,
        })
    }

    /// Actor step on `-mean Q1(s, pi(s))` for `s: [1, B, obs]` (plus the expert anchor when
    /// `bc_anchor` > 0, `expert` then `[B, A]` row-major, each sample's term scaled by
    /// `anchor_weights`, `[B]` or empty for 1); returns the loss.
    fn update_actor(
        &mut self,
        s: &Tensor,
        b: usize,
        expert: &[f32],
        anchor_weights: &[f32],
    ) -> Result<f32> {
        let net = &self.actor.net;
        let (pi, acts) = net.forward_seq(s, 1, true)?;
        let (q1, hs) = self.critic.critic_forward(1, s, &pi, true)?;
        let q1 = host(&q1)?;
        let q_mean = q1.iter().map(|&x| f64::from(x)).sum::<f64>() / b as f64;
        let anchor = self.cfg.bc_anchor;
        // Scale of the Q term: 1 (Algorithm 1), or 1 / mean |Q1| (TD3+BC, not differentiated).
        let lambda = if anchor > 0.0 {
            let mean_abs = q1.iter().map(|&x| f64::from(x).abs()).sum::<f64>() / b as f64;
            1.0 / mean_abs.max(1e-6)
        } else {
            1.0
        };
        let gq = Tensor::from_vec(
            vec![(-lambda / b as f64) as f32; b],
            (1, b, 1),
            &Device::Cpu,
        )?;
        let (_, ga) = self.critic.critic_backward(1, &hs, gq, false, true)?;
        let mut ga = ga.ok_or_else(|| Td3Error::Config("no action gradient".into()))?;
        let mut loss = -lambda * q_mean;
        if anchor > 0.0 {
            let a = self.shape.action_dim;
            expect_len("expert actions of the anchor", expert.len(), b * a)?;
            if !anchor_weights.is_empty() {
                expect_len("anchor weights", anchor_weights.len(), b)?;
            }
            let (bc_loss, g) =
                weighted_mse_per_sample(&host(&pi)?, expert, b, a, anchor, anchor_weights)?;
            loss += bc_loss;
            ga = (ga + g)?;
        }
        let grads = net.actor_backward(&acts, ga)?;
        drop(acts);
        self.actor_opt.step(&net.params(), &grads)?;
        self.actor_target
            .soft_update_from(&self.actor.net, self.cfg.tau)?;
        self.actor.fast.refresh(&self.actor.net)?;
        Ok(loss as f32)
    }

    /// One behaviour-cloning step of the actor: Adam on `mean_j |pi(s_j) - a_j|^2` (summed
    /// over action dimensions) for `obs` `[B, obs]` and `target` `[B, A]` row-major; returns
    /// the loss before the step. The actor target is left alone ([`Self::sync_actor_target`]).
    pub fn bc_step(&mut self, obs: &[f32], target: &[f32]) -> Result<f32> {
        let (o, a) = (self.shape.obs_dim, self.shape.action_dim);
        let b = target.len() / a;
        if b == 0 || target.len() != b * a || obs.len() != b * o {
            return Err(Td3Error::Dim {
                what: "behaviour-cloning batch",
                expected: b.max(1) * o,
                got: obs.len(),
            });
        }
        let net = &self.actor.net;
        let s = Tensor::from_vec(obs.to_vec(), (1, b, o), &Device::Cpu)?;
        let (pi, acts) = net.forward_seq(&s, 1, true)?;
        let (loss, g) = weighted_mse(&host(&pi)?, target, b, a, 1.0)?;
        let grads = net.actor_backward(&acts, g)?;
        drop(acts);
        self.actor_opt.step(&net.params(), &grads)?;
        self.actor.fast.refresh(&self.actor.net)?;
        Ok(loss as f32)
    }

    /// Copies the online actor into the actor target (after behaviour cloning).
    pub fn sync_actor_target(&mut self) -> Result<()> {
        self.actor_target.soft_update_from(&self.actor.net, 1.0)
    }

    /// Writes the online actor (`actor.l<i>.weight` `[out, in]`, `.bias` `[out]`).
    pub fn save_actor(&self, path: impl AsRef<Path>) -> Result<()> {
        self.actor.save(path)
    }

    /// Writes all six networks and both optimiser states into `dir` (created if missing).
    pub fn save_checkpoint(&self, dir: impl AsRef<Path>) -> Result<()> {
        let dir = dir.as_ref();
        std::fs::create_dir_all(dir).map_err(|source| Td3Error::Io {
            path: dir.into(),
            source,
        })?;
        let contents = [
            self.actor.net.tensors(true)?,
            self.actor_target.tensors(true)?,
            self.critic.tensors(false)?,
            self.critic_target.tensors(false)?,
            self.actor_opt.state_tensors()?,
            self.critic_opt.state_tensors()?,
        ];
        for (file, tensors) in CKPT_FILES.iter().zip(&contents) {
            write_safetensors(&dir.join(file), tensors)?;
        }
        Ok(())
    }

    /// Loads only the four networks of a checkpoint (transfer, `--init`): fresh optimisers.
    pub fn load_networks(&mut self, dir: impl AsRef<Path>) -> Result<()> {
        self.load_networks_widening(dir, false)
    }

    /// [`Self::load_networks`]; with `widen`, a checkpoint whose observation is a prefix of
    /// this one's: the state inputs it lacks start with zero weights (actor and critic), so
    /// the loaded networks compute exactly what they computed before.
    pub fn load_networks_widening(&mut self, dir: impl AsRef<Path>, widen: bool) -> Result<()> {
        let dir = dir.as_ref();
        let p = |i: usize| dir.join(CKPT_FILES[i]);
        self.actor
            .net
            .load_tensors_widening(&p(0), read_safetensors(&p(0))?, true, widen)?;
        self.actor_target
            .load_tensors_widening(&p(1), read_safetensors(&p(1))?, true, widen)?;
        self.critic
            .load_tensors_widening(&p(2), read_safetensors(&p(2))?, false, widen)?;
        self.critic_target
            .load_tensors_widening(&p(3), read_safetensors(&p(3))?, false, widen)?;
        self.actor.fast.refresh(&self.actor.net)?;
        Ok(())
    }

    /// Restores a [`Self::save_checkpoint`] exactly (networks, moments, step counts).
    pub fn load_checkpoint(dir: impl AsRef<Path>, cfg: Td3Config, shape: NetShape) -> Result<Self> {
        let dir = dir.as_ref();
        let mut td3 = Td3::new(cfg, shape, 0)?;
        td3.load_networks(dir)?;
        for (i, opt) in [(4, &mut td3.actor_opt), (5, &mut td3.critic_opt)] {
            let path = dir.join(CKPT_FILES[i]);
            opt.load_state(&read_safetensors(&path)?)
                .map_err(|e| match e {
                    AdamError::Mismatch(m) => Td3Error::Config(format!("{}: {m}", path.display())),
                    other => Td3Error::Adam(other),
                })?;
        }
        Ok(td3)
    }
}

#[cfg(test)]
mod tests {
    use super::infer::*;
    use super::*;
    use candle_core::Var;

    fn tiny_shape() -> NetShape {
        NetShape {
            obs_dim: 3,
            action_dim: 2,
            actor_input: 4,
            actor_hidden: vec![5],
            critic_input: 3,
            critic_hidden: vec![6, 4],
        }
    }

    fn random_batch(shape: &NetShape, b: usize, seed: u64) -> Batch {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut v = |n: usize, lo: f32, hi: f32| -> Vec<f32> {
            (0..n).map(|_| rng.random_range(lo..hi)).collect()
        };
        Batch {
            indices: (0..b).collect(),
            weights: v(b, 0.2, 1.0),
            obs: v(b * shape.obs_dim, -1.0, 1.0),
            actions: v(b * shape.action_dim, -1.0, 1.0),
            expert_actions: v(b * shape.action_dim, -0.5, 0.5),
            anchor_weights: Vec::new(),
            rewards: v(b, -1.0, 1.0),
            next_obs: v(b * shape.obs_dim, -1.0, 1.0),
            terminated: (0..b).map(|j| if j % 3 == 0 { 1.0 } else { 0.0 }).collect(),
        }
    }

    fn set(layer: &mut Layer, w: &[f32], b: &[f32]) {
        let (wd, bd) = (layer.w.shape().clone(), layer.b.shape().clone());
        layer.w = Tensor::from_slice(w, wd, &Device::Cpu).unwrap();
        layer.b = Tensor::from_slice(b, bd, &Device::Cpu).unwrap();
    }

    fn values(net: &Net) -> Vec<Vec<f32>> {
        net.params().iter().map(|t| host(t).unwrap()).collect()
    }

    #[test]
    fn fast_tanh_is_accurate() {
        let mut max_err = 0.0f32;
        for i in -20_000..=20_000 {
            let x = i as f32 * 5e-4;
            max_err = max_err.max((fast_tanh(x) - x.tanh()).abs());
        }
        assert!(max_err < 1e-6, "max error {max_err}");
        assert_eq!(fast_tanh(100.0), 1.0);
        assert_eq!(fast_tanh(-100.0), -1.0);
    }

    #[test]
    fn td_target_tiny_hand_example() {
        // obs 1, action 1, no hidden layers. Target actor: l0 w 0.5 (tanh), l1 w 1 (tanh):
        //   pi'(s' = 1) = tanh(tanh(0.5)) = tanh(0.4621172) = 0.4318082.
        // Target critics: relu(s), relu(a) concatenated, out weights [1, 1] (Q1') and [2, 2] (Q2'):
        //   Q1' = 1 + 0.4318082 = 1.4318082, Q2' = 2.8636164, min = Q1'.
        // r = 0.5, gamma 0.99, no noise: y = 0.5 + 0.99 * 1.4318082 = 1.9174901;
        // terminated: y = r = 0.5 (no bootstrap); truncated bootstraps like the first.
        let cfg = Td3Config {
            policy_noise: 0.0,
            ..Td3Config::paper()
        };
        let shape = NetShape {
            obs_dim: 1,
            action_dim: 1,
            actor_input: 1,
            actor_hidden: vec![],
            critic_input: 1,
            critic_hidden: vec![],
        };
        let mut td3 = Td3::new(cfg, shape, 0).unwrap();
        set(&mut td3.actor_target.layers[0], &[0.5], &[0.0]);
        set(&mut td3.actor_target.layers[1], &[1.0], &[0.0]);
        let ct = &mut td3.critic_target.layers;
        set(&mut ct[0], &[1.0, 1.0], &[0.0, 0.0]);
        set(&mut ct[1], &[1.0, 1.0], &[0.0, 0.0]);
        set(&mut ct[2], &[1.0, 1.0, 2.0, 2.0], &[0.0, 0.0]);
        let batch = Batch {
            indices: vec![0, 1],
            weights: vec![1.0, 1.0],
            obs: vec![0.0, 0.0],
            actions: vec![0.0, 0.0],
            expert_actions: vec![0.0, 0.0],
            anchor_weights: Vec::new(),
            rewards: vec![0.5, 0.5],
            next_obs: vec![1.0, 1.0],
            terminated: vec![0.0, 1.0],
        };
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let y = td3.td_targets(&batch, &mut rng).unwrap();
        assert!((y[0] - 1.917_490_1).abs() < 1e-5, "{y:?}");
        assert_eq!(y[1], 0.5);

        // Smoothing noise: sigma 100 with clip 0.5 gives +-0.5 (almost surely), so
        // a~ = 0.9318082 (Q1' = 1.9318082, y = 2.4124901) or -0.0681918 (relu 0: Q1' = 1,
        // y = 1.49); a~ is clamped to [-1, 1] before the critic.
        td3.cfg.policy_noise = 100.0;
        let (mut hi, mut lo) = (0, 0);
        for _ in 0..50 {
            let y = td3.td_targets(&batch, &mut rng).unwrap();
            if (y[0] - 2.412_490_1).abs() < 1e-5 {
                hi += 1;
            } else if (y[0] - 1.49).abs() < 1e-5 {
                lo += 1;
            } else {
                panic!("unexpected target {}", y[0]);
            }
            assert_eq!(y[1], 0.5);
        }
        assert!(hi > 5 && lo > 5);
    }

    #[test]
    fn soft_update_arithmetic() {
        let shape = tiny_shape();
        let td3 = Td3::new(Td3Config::paper(), shape, 1).unwrap();
        let target = td3.critic.deep_copy().unwrap();
        for l in &target.layers {
            l.w.inplace_op2(&l.w.zeros_like().unwrap(), &SoftUpdate(1.0))
                .unwrap();
        }
        let online = td3.critic.deep_copy().unwrap();
        for l in &online.layers {
            l.w.inplace_op2(&l.w.ones_like().unwrap(), &SoftUpdate(1.0))
                .unwrap();
        }
        // target 0, online 1, tau 0.01: 0.01, then 0.01 + 0.01 * (1 - 0.01) = 0.0199.
        target.soft_update_from(&online, 0.01).unwrap();
        assert!(host(&target.layers[0].w)
            .unwrap()
            .iter()
            .all(|&x| (x - 0.01).abs() < 1e-7));
        target.soft_update_from(&online, 0.01).unwrap();
        assert!(host(&target.layers[3].w)
            .unwrap()
            .iter()
            .all(|&x| (x - 0.0199).abs() < 1e-7));
        // Biases blend too: b_t' = 0.0199 * b_o + 0.9801 * b_t with b_t = b_o.
        let bt = host(&target.layers[0].b).unwrap();
        let bo = host(&online.layers[0].b).unwrap();
        assert!(bt.iter().zip(&bo).all(|(t, o)| (t - o).abs() < 1e-6));
        // A target whose names differ is refused.
        let actor = Net::actor(&tiny_shape(), &mut ChaCha8Rng::seed_from_u64(0)).unwrap();
        assert!(target.soft_update_from(&actor, 0.01).is_err());
    }

    #[test]
    fn actor_updated_exactly_every_policy_delay_critic_updates() {
        let shape = tiny_shape();
        let cfg = Td3Config {
            policy_delay: 10,
            ..Td3Config::paper()
        };
        let mut td3 = Td3::new(cfg, shape.clone(), 2).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for u in 1..=25u64 {
            let before = values(&td3.actor.net);
            let target_before = values(&td3.actor_target);
            let critic_target_before = values(&td3.critic_target);
            let stats = td3.update(&random_batch(&shape, 8, u), &mut rng).unwrap();
            let changed = values(&td3.actor.net) != before;
            assert_eq!(stats.critic_updates, u);
            assert_eq!(stats.actor_loss.is_some(), u % 10 == 0, "update {u}");
            assert_eq!(changed, u % 10 == 0, "update {u}");
            assert_eq!(values(&td3.actor_target) != target_before, u % 10 == 0);
            assert_ne!(values(&td3.critic_target), critic_target_before);
            assert_eq!(stats.td_abs.len(), 8);
        }
        assert_eq!(td3.actor_updates(), 2);
        assert_eq!(td3.critic_updates(), 25);
    }

    /// The same losses written with candle ops, differentiated by candle's autograd.
    fn autograd_critic_grads(
        net: &Net,
        s: &Tensor,
        a: &Tensor,
        y: &Tensor,
        w: &Tensor,
    ) -> Vec<Vec<f32>> {
        let vars: Vec<Var> = net
            .params()
            .iter()
            .map(|t| Var::from_tensor(t).unwrap())
            .collect();
        let lin = |x: &Tensor, i: usize| {
            x.matmul(&vars[2 * i].t().unwrap())
                .unwrap()
                .broadcast_add(&vars[2 * i + 1].unsqueeze(1).unwrap())
                .unwrap()
        };
        let zs = lin(s, 0).relu().unwrap();
        let za = lin(a, 1).relu().unwrap();
        let mut h = Tensor::cat(&[&zs, &za], 2).unwrap();
        let nl = net.layers.len();
        for i in 2..nl - 1 {
            h = lin(&h, i).relu().unwrap();
        }
        let q = lin(&h, nl - 1); // [2, B, 1]
                                 // Loss = mean(w (q1 - y)^2) + mean(w (q2 - y)^2).
        let loss = q
            .broadcast_sub(y)
            .unwrap()
            .sqr()
            .unwrap()
            .broadcast_mul(w)
            .unwrap()
            .mean(1)
            .unwrap()
            .sum_all()
            .unwrap();
        let grads = loss.backward().unwrap();
        vars.iter()
            .map(|v| host(grads.get(v).unwrap()).unwrap())
            .collect()
    }

    fn assert_close(a: &[Vec<f32>], b: &[Vec<f32>], tol: f32) {
        assert_eq!(a.len(), b.len());
        for (i, (x, y)) in a.iter().zip(b).enumerate() {
            assert_eq!(x.len(), y.len(), "param {i}");
            for (p, q) in x.iter().zip(y) {
                assert!(
                    (p - q).abs() <= tol * (1.0 + q.abs()),
                    "param {i}: {p} vs {q}"
                );
            }
        }
    }

    #[test]
    fn hand_backward_matches_candle_autograd() {
        let shape = tiny_shape();
        let td3 = Td3::new(Td3Config::paper(), shape.clone(), 4).unwrap();
        let b = 6;
        let batch = random_batch(&shape, b, 9);
        let s = Td3::pair_input(&batch.obs, b, 3).unwrap();
        let a = Td3::pair_input(&batch.actions, b, 2).unwrap();
        let y: Vec<f32> = batch.rewards.clone();
        let w = &batch.weights;

        // Critic weights.
        let (q, hs) = td3.critic.critic_forward(2, &s, &a, true).unwrap();
        let q = host(&q).unwrap();
        let mut gq = vec![0.0f32; 2 * b];
        for c in 0..2 {
            for j in 0..b {
                gq[c * b + j] = 2.0 * w[j] * (q[c * b + j] - y[j]) / b as f32;
            }
        }
        let gq = Tensor::from_vec(gq, (2, b, 1), &Device::Cpu).unwrap();
        let (grads, _) = td3.critic.critic_backward(2, &hs, gq, true, false).unwrap();
        let hand: Vec<Vec<f32>> = grads.iter().map(|g| host(g).unwrap()).collect();
        let yt = Tensor::from_slice(&y, (1, b, 1), &Device::Cpu).unwrap();
        let wt = Tensor::from_slice(w, (1, b, 1), &Device::Cpu).unwrap();
        let auto = autograd_critic_grads(&td3.critic, &s, &a, &yt, &wt);
        assert_close(&hand, &auto, 1e-5);

        // Actor weights through Q1 (critic frozen): loss = -mean Q1(s, pi(s)).
        let s1 = s.narrow(0, 0, 1).unwrap();
        let net = &td3.actor.net;
        let (pi, acts) = net.forward_seq(&s1, 1, true).unwrap();
        let (_, hs) = td3.critic.critic_forward(1, &s1, &pi, true).unwrap();
        let gq = Tensor::from_vec(vec![-1.0f32 / b as f32; b], (1, b, 1), &Device::Cpu).unwrap();
        let (_, ga) = td3.critic.critic_backward(1, &hs, gq, false, true).unwrap();
        let grads = net.actor_backward(&acts, ga.unwrap()).unwrap();
        let hand: Vec<Vec<f32>> = grads.iter().map(|g| host(g).unwrap()).collect();

        let avars: Vec<Var> = net
            .params()
            .iter()
            .map(|t| Var::from_tensor(t).unwrap())
            .collect();
        let lin = |x: &Tensor, w: &Tensor, b: &Tensor| {
            x.matmul(&w.t().unwrap())
                .unwrap()
                .broadcast_add(&b.unsqueeze(1).unwrap())
                .unwrap()
        };
        let mut h = s1.clone();
        for i in 0..net.layers.len() {
            h = lin(&h, &avars[2 * i], &avars[2 * i + 1]).tanh().unwrap();
        }
        let cp: Vec<Tensor> = td3
            .critic
            .params()
            .iter()
            .map(|t| t.narrow(0, 0, 1).unwrap().detach())
            .collect();
        let zs = lin(&s1, &cp[0], &cp[1]).relu().unwrap();
        let za = lin(&h, &cp[2], &cp[3]).relu().unwrap();
        let mut x = Tensor::cat(&[&zs, &za], 2).unwrap();
        let nl = td3.critic.layers.len();
        for i in 2..nl - 1 {
            x = lin(&x, &cp[2 * i], &cp[2 * i + 1]).relu().unwrap();
        }
        let q1 = lin(&x, &cp[2 * nl - 2], &cp[2 * nl - 1]);
        let loss = q1.mean_all().unwrap().neg().unwrap();
        let g = loss.backward().unwrap();
        let auto: Vec<Vec<f32>> = avars
            .iter()
            .map(|v| host(g.get(v).unwrap()).unwrap())
            .collect();
        assert_close(&hand, &auto, 1e-5);
    }

    #[test]
    fn same_seed_same_networks_and_pytorch_init_bounds() {
        let shape = NetShape::new(&Td3Config::paper(), 11, 1);
        let a = Td3::new(Td3Config::paper(), shape.clone(), 7).unwrap();
        let b = Td3::new(Td3Config::paper(), shape.clone(), 7).unwrap();
        let c = Td3::new(Td3Config::paper(), shape, 8).unwrap();
        assert_eq!(values(&a.critic), values(&b.critic));
        assert_eq!(values(&a.actor.net), values(&b.actor.net));
        assert_ne!(values(&a.actor.net), values(&c.actor.net));
        // Hidden actor layer: fan_in 256, bound 1/16; uniform std = bound / sqrt 3 = 0.0361.
        let w = host(&a.actor.net.layers[3].w).unwrap();
        assert!(w.iter().all(|x| x.abs() <= 1.0 / 16.0));
        let std = (w.iter().map(|x| x * x).sum::<f32>() / w.len() as f32).sqrt();
        assert!((std - 0.0361).abs() < 0.001, "{std}");
        assert_eq!(
            a.shape().actor_layers(),
            [11, 64, 256, 256, 256, 256, 256, 256, 256, 256, 1]
        );
    }

    #[test]
    fn packed_kernels_agree() {
        // 70 outputs = 2 packed blocks + 6 rest rows; 13 inputs (odd, exercises the tail).
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let layer = Layer::new("l".into(), 1, 13, 70, Act::Tanh, &mut rng).unwrap();
        let mut d = DenseF32::default();
        d.refresh(&layer, &mut Vec::new()).unwrap();
        let x: Vec<f32> = (0..13).map(|i| (i as f32 * 0.7).cos()).collect();
        let w = host(&layer.w).unwrap();
        let b = host(&layer.b).unwrap();
        let mut y = vec![0.0; 70];
        d.forward(&x, &mut y);
        let mut portable = vec![0.0; 64];
        packed_portable(&d.packed, 13, &x, &mut portable);
        for j in 0..70 {
            let z: f32 = (0..13).map(|i| w[j * 13 + i] * x[i]).sum::<f32>() + b[j];
            assert!((y[j] - z.tanh()).abs() < 1e-6, "row {j}");
            if j < 64 {
                assert!((fast_tanh(portable[j] + b[j]) - z.tanh()).abs() < 1e-6);
            }
        }
    }

    #[test]
    fn f32_actor_matches_candle() {
        let shape = NetShape::new(&Td3Config::paper(), 11, 1);
        let td3 = Td3::new(Td3Config::paper(), shape, 5).unwrap();
        let batch = random_batch(td3.shape(), 16, 1);
        let candle = td3.act_batch(&batch.obs, 16).unwrap();
        for (obs, &c) in batch.obs.chunks_exact(11).zip(&candle) {
            let fast = td3.act(obs).unwrap();
            assert!((fast[0] - c).abs() < 1e-5, "{} vs {c}", fast[0]);
        }
        assert!(td3.act(&[0.0; 3]).is_err());
        assert!(td3.act_batch(&[0.0; 3], 2).is_err());
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let e = td3.explore(&batch.obs[..11], &mut rng).unwrap();
        assert!(e[0].abs() <= 1.0);
    }

    /// A tiny-shape learner after 12 updates on random batches (fixed seeds).
    fn trained_12_updates(shape: &NetShape) -> Td3 {
        let mut td3 = Td3::new(Td3Config::paper(), shape.clone(), 11).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        for u in 0..12 {
            td3.update(&random_batch(shape, 8, u), &mut rng).unwrap();
        }
        td3
    }

    #[test]
    fn split_elementwise_kernels_match_a_plain_loop() {
        // Sizes past SPLIT_ELEMS (two halves, on two threads at 2), odd rows per copy, so the
        // halves meet inside a copy: bias + activation and the soft update against a plain loop.
        let _lock = pair::TEST_THREADS.lock().unwrap_or_else(|e| e.into_inner());
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let (c, rows, out) = (2usize, 101usize, 96usize);
        let mut v =
            |n: usize| -> Vec<f32> { (0..n).map(|_| rng.random_range(-3.0..3.0)).collect() };
        let (z0, b, o) = (v(c * rows * out), v(c * out), v(c * rows * out));
        for threads in [1, 2] {
            set_update_threads(threads);
            for act in [Act::Relu, Act::Tanh, Act::Linear] {
                let z = Tensor::from_slice(&z0, (c, rows, out), &Device::Cpu).unwrap();
                let bt = Tensor::from_slice(&b, (c, out), &Device::Cpu).unwrap();
                z.inplace_op2(&bt, &BiasAct(act)).unwrap();
                let got = host(&z).unwrap();
                for (i, &g) in got.iter().enumerate() {
                    let (copy, col) = (i / (rows * out), i % out);
                    let mut want = [z0[i] + b[copy * out + col]];
                    apply_act(act, &mut want);
                    assert_eq!(g.to_bits(), want[0].to_bits(), "{act:?} element {i}");
                }
            }
            let t = Tensor::from_slice(&z0, z0.len(), &Device::Cpu).unwrap();
            let on = Tensor::from_slice(&o, o.len(), &Device::Cpu).unwrap();
            t.inplace_op2(&on, &SoftUpdate(0.005)).unwrap();
            let got = host(&t).unwrap();
            for (i, &g) in got.iter().enumerate() {
                assert_eq!(
                    g.to_bits(),
                    (0.005 * o[i] + (1.0 - 0.005) * z0[i]).to_bits()
                );
            }
        }
        set_update_threads(1);
    }

    #[test]
    fn updates_give_the_same_bits_at_one_and_two_threads() {
        // Wide enough that every split runs: pair gemms, a single network's rows (batch 128),
        // and the elementwise kernels (Adam, soft update, bias + activation: >= 8192 elements).
        let shape = NetShape {
            obs_dim: 11,
            action_dim: 1,
            actor_input: 64,
            actor_hidden: vec![128, 128],
            critic_input: 64,
            critic_hidden: vec![128, 128],
        };
        let _lock = pair::TEST_THREADS.lock().unwrap_or_else(|e| e.into_inner());
        let mut runs = Vec::new();
        for threads in [1, 2] {
            set_update_threads(threads);
            let cfg = Td3Config {
                policy_delay: 2,
                ..Td3Config::paper()
            };
            let mut td3 = Td3::new(cfg, shape.clone(), 5).unwrap();
            let mut rng = ChaCha8Rng::seed_from_u64(8);
            let stats: Vec<UpdateStats> = (0..6)
                .map(|u| td3.update(&random_batch(&shape, 128, u), &mut rng).unwrap())
                .collect();
            let nets = [&td3.actor_target, &td3.critic, &td3.critic_target].map(values);
            runs.push((stats, nets, td3.act(&[0.1; 11]).unwrap()));
        }
        set_update_threads(1);
        assert_eq!(runs[0], runs[1]);
    }

    #[test]
    fn save_load_round_trip_and_resume_is_exact() {
        let shape = tiny_shape();
        let dir = tempfile::tempdir().unwrap();
        let mut td3 = trained_12_updates(&shape);
        let actor_path = dir.path().join("actor.safetensors");
        td3.save_actor(&actor_path).unwrap();
        let actor = Actor::load(&actor_path, &shape).unwrap();
        let obs = [0.3f32, -0.2, 0.9];
        assert_eq!(actor.forward(&obs).unwrap(), td3.act(&obs).unwrap());
        assert_eq!(
            actor.forward_batch(&obs, 1).unwrap(),
            td3.act_batch(&obs, 1).unwrap()
        );

        let ckpt = dir.path().join("ckpt");
        td3.save_checkpoint(&ckpt).unwrap();
        let mut resumed = Td3::load_checkpoint(&ckpt, Td3Config::paper(), shape.clone()).unwrap();
        assert_eq!(resumed.critic_updates(), 12);
        assert_eq!(resumed.actor_updates(), 1);
        // The same next 10 updates (actor at 20) from the same RNG state: identical results.
        let mut r1 = ChaCha8Rng::seed_from_u64(99);
        let mut r2 = ChaCha8Rng::seed_from_u64(99);
        for u in 12..22 {
            let batch = random_batch(&shape, 8, u);
            let s1 = td3.update(&batch, &mut r1).unwrap();
            let s2 = resumed.update(&batch, &mut r2).unwrap();
            assert_eq!(s1, s2);
        }
        assert_eq!(values(&td3.critic_target), values(&resumed.critic_target));
        assert_eq!(td3.act(&obs).unwrap(), resumed.act(&obs).unwrap());
    }

    #[test]
    fn mismatched_shapes_and_bad_files_are_clear_errors() {
        let shape = tiny_shape();
        let dir = tempfile::tempdir().unwrap();
        let td3 = Td3::new(Td3Config::paper(), shape.clone(), 0).unwrap();
        let path = dir.path().join("actor.safetensors");
        td3.save_actor(&path).unwrap();

        let wider = NetShape {
            obs_dim: 4,
            ..shape.clone()
        };
        match Actor::load(&path, &wider) {
            Err(Td3Error::Shape {
                name,
                expected,
                got,
                ..
            }) => {
                assert_eq!(name, "actor.l0.weight");
                assert_eq!(expected, [4, 4]);
                assert_eq!(got, [4, 3]);
            }
            other => panic!("expected a shape error, got {other:?}"),
        }
        let deeper = NetShape {
            actor_hidden: vec![5, 5],
            ..shape.clone()
        };
        assert!(matches!(
            Actor::load(&path, &deeper),
            Err(Td3Error::Shape { .. } | Td3Error::Missing { .. })
        ));
        let shallower = NetShape {
            actor_hidden: vec![],
            actor_input: 5,
            ..shape.clone()
        };
        assert!(Actor::load(&path, &shallower).is_err());
        let err = Actor::load(dir.path().join("missing.safetensors"), &shape).unwrap_err();
        assert!(matches!(err, Td3Error::Io { .. }), "{err}");
        std::fs::write(
            dir.path().join("junk.safetensors"),
            b"not safetensors at all",
        )
        .unwrap();
        assert!(matches!(
            Actor::load(dir.path().join("junk.safetensors"), &shape),
            Err(Td3Error::Format { .. })
        ));
        let ckpt = dir.path().join("ckpt");
        td3.save_checkpoint(&ckpt).unwrap();
        let other = NetShape {
            critic_hidden: vec![6, 5],
            ..shape.clone()
        };
        assert!(Td3::load_checkpoint(&ckpt, Td3Config::paper(), other).is_err());
        let err = Td3::new(
            Td3Config::paper(),
            NetShape {
                obs_dim: 0,
                ..shape
            },
            0,
        )
        .unwrap_err();
        assert!(matches!(err, Td3Error::Config(_)));
    }

    #[test]
    fn critics_learn_a_constant_target() {
        // Sanity of the whole update: with gamma 0 the target is r = 0.5; the loss must fall.
        let shape = tiny_shape();
        let cfg = Td3Config {
            gamma: 0.0,
            ..Td3Config::paper()
        };
        let mut td3 = Td3::new(cfg, shape.clone(), 3).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let mut batch = random_batch(&shape, 32, 0);
        batch.rewards = vec![0.5; 32];
        let first = td3.update(&batch, &mut rng).unwrap();
        let mut last = first.clone();
        for _ in 0..300 {
            last = td3.update(&batch, &mut rng).unwrap();
        }
        assert!(
            last.qf1_loss < 0.2 * first.qf1_loss,
            "{first:?} -> {last:?}"
        );
        assert!(last.qf2_loss < 0.01 * first.qf2_loss);
    }

    #[test]
    fn widening_init_keeps_what_the_networks_compute() {
        let shape = tiny_shape();
        let dir = tempfile::tempdir().unwrap();
        let td3 = trained_12_updates(&shape);
        let ckpt = dir.path().join("ckpt");
        td3.save_checkpoint(&ckpt).unwrap();
        let wide = NetShape {
            obs_dim: shape.obs_dim + 2,
            ..shape.clone()
        };
        let mut w = Td3::new(Td3Config::paper(), wide.clone(), 3).unwrap();
        // Without widening the narrower checkpoint is a shape error.
        assert!(matches!(
            w.load_networks(&ckpt),
            Err(Td3Error::Shape { .. })
        ));
        w.load_networks_widening(&ckpt, true).unwrap();
        // Any values in the two new inputs: the same actions and the same TD targets.
        let b = random_batch(&shape, 8, 40);
        let bw = random_batch(&wide, 8, 41);
        let pad = |narrow: &[f32], widev: &[f32]| -> Vec<f32> {
            narrow
                .chunks(shape.obs_dim)
                .zip(widev.chunks(wide.obs_dim))
                .flat_map(|(n, x)| {
                    n.iter()
                        .chain(&x[shape.obs_dim..])
                        .copied()
                        .collect::<Vec<_>>()
                })
                .collect()
        };
        let wb = Batch {
            obs: pad(&b.obs, &bw.obs),
            next_obs: pad(&b.next_obs, &bw.next_obs),
            ..b.clone()
        };
        assert_eq!(
            td3.act_batch(&b.obs, 8).unwrap(),
            w.act_batch(&wb.obs, 8).unwrap()
        );
        let mut r1 = ChaCha8Rng::seed_from_u64(5);
        let mut r2 = ChaCha8Rng::seed_from_u64(5);
        let (t1, t2) = (
            td3.td_targets(&b, &mut r1).unwrap(),
            w.td_targets(&wb, &mut r2).unwrap(),
        );
        for (x, y) in t1.iter().zip(&t2) {
            assert!((x - y).abs() < 1e-6, "{x} vs {y}");
        }
        // A wider checkpoint cannot be narrowed.
        let wc = dir.path().join("wide");
        w.save_checkpoint(&wc).unwrap();
        let mut n = Td3::new(Td3Config::paper(), shape.clone(), 3).unwrap();
        assert!(n.load_networks_widening(&wc, true).is_err());
    }

    #[test]
    fn behaviour_cloning_fits_a_mapping_and_actor_starts_holds_the_actor() {
        let shape = tiny_shape();
        let mut td3 = Td3::new(Td3Config::paper(), shape.clone(), 5).unwrap();
        let batch = random_batch(&shape, 32, 1);
        let (o, a) = (shape.obs_dim, shape.action_dim);
        // Target a_k = 0.5 sin(obs_k): the loss must fall well below its start.
        let target: Vec<f32> = (0..32 * a)
            .map(|i| 0.5 * batch.obs[(i / a) * o + i % a].sin())
            .collect();
        let first = td3.bc_step(&batch.obs, &target).unwrap();
        let mut last = first;
        for _ in 0..400 {
            last = td3.bc_step(&batch.obs, &target).unwrap();
        }
        assert!(last < 0.1 * first, "{first} -> {last}");
        // The loss is the mean squared error of the actor as it is.
        let pi = td3.act_batch(&batch.obs, 32).unwrap();
        let mse: f32 = pi
            .iter()
            .zip(&target)
            .map(|(p, t)| (p - t).powi(2))
            .sum::<f32>()
            / 32.0;
        let again = td3.bc_step(&batch.obs, &target).unwrap();
        assert!((again - mse).abs() < 1e-5, "{again} vs {mse}");
        // The target actor moves only when synchronised.
        assert_ne!(values(&td3.actor_target), values(&td3.actor.net));
        td3.sync_actor_target().unwrap();
        assert_eq!(values(&td3.actor_target), values(&td3.actor.net));
        // Mismatched lengths are errors, not panics.
        assert!(td3.bc_step(&batch.obs[1..], &target).is_err());
        assert!(td3.bc_step(&[], &[]).is_err());

        // actor_starts: no actor update during the first N critic updates, then every delay.
        let cfg = Td3Config {
            policy_delay: 2,
            actor_starts: 6,
            ..Td3Config::paper()
        };
        let mut td3 = Td3::new(cfg, shape.clone(), 2).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let ran: Vec<u64> = (1..=10u64)
            .filter_map(|u| {
                let st = td3.update(&random_batch(&shape, 8, u), &mut rng).unwrap();
                st.actor_loss.map(|_| st.critic_updates)
            })
            .collect();
        assert_eq!(ran, vec![8, 10]);
    }

    #[test]
    fn expert_anchor_pulls_the_actor_to_the_expert_and_reports_its_loss() {
        let shape = tiny_shape();
        let cfg = Td3Config {
            policy_delay: 1,
            bc_anchor: 20.0,
            ..Td3Config::paper()
        };
        let mut td3 = Td3::new(cfg, shape.clone(), 4).unwrap();
        let mut batch = random_batch(&shape, 32, 2);
        let (o, a) = (shape.obs_dim, shape.action_dim);
        batch.expert_actions = (0..32 * a)
            .map(|i| 0.5 * batch.obs[(i / a) * o + i % a].sin())
            .collect();
        let mse = |td3: &Td3| -> f64 {
            let pi = td3.act_batch(&batch.obs, 32).unwrap();
            pi.iter()
                .zip(&batch.expert_actions)
                .map(|(&p, &e)| f64::from(p - e).powi(2))
                .sum::<f64>()
                / 32.0
        };
        // The actor step's loss is -mean Q1 / mean |Q1| + bc_anchor * mse, before the step.
        let s = Tensor::from_vec(batch.obs.clone(), (1, 32, o), &Device::Cpu).unwrap();
        let pi = td3.actor.net.forward_seq(&s, 1, false).unwrap().0;
        let q1 = host(&td3.critic.critic_forward(1, &s, &pi, false).unwrap().0).unwrap();
        let mean = q1.iter().map(|&x| f64::from(x)).sum::<f64>() / 32.0;
        let mean_abs = q1.iter().map(|&x| f64::from(x).abs()).sum::<f64>() / 32.0;
        let first = mse(&td3);
        let expected = -mean / mean_abs + 20.0 * first;
        let got = td3
            .update_actor(&s, 32, &batch.expert_actions, &[])
            .unwrap();
        assert!(
            (f64::from(got) - expected).abs() < 1e-4 * expected.abs().max(1.0),
            "loss {got} vs {expected}"
        );
        // Updates (critic, then the anchored actor) bring the actor to the expert's labels.
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        for _ in 0..400 {
            td3.update(&batch, &mut rng).unwrap();
        }
        let last = mse(&td3);
        assert!(last < 0.2 * first, "mse {first} -> {last}");
        // An anchored update without expert actions is an error, not a panic.
        let mut bare = batch.clone();
        bare.expert_actions.clear();
        assert!(td3.update(&bare, &mut rng).is_err());
        // A negative weight is refused.
        let bad = Td3Config {
            bc_anchor: -1.0,
            ..Td3Config::paper()
        };
        assert!(Td3::new(bad, shape, 0).is_err());
    }

    #[test]
    fn anchor_weights_scale_each_samples_anchor_term() {
        // pi = [0.5, -0.2, 0.1], labels [0.0, 0.1, 0.3], weight 2, b 3, per-sample [1, 0, 0.5]:
        // loss 2 * (0.25 + 0 + 0.5 * 0.04) / 3, gradient 2 * 2 * w_j d_j / 3.
        let (loss, g) = super::kernels::weighted_mse_per_sample(
            &[0.5, -0.2, 0.1],
            &[0.0, 0.1, 0.3],
            3,
            1,
            2.0,
            &[1.0, 0.0, 0.5],
        )
        .unwrap();
        assert!((loss - 2.0 * 0.27 / 3.0).abs() < 1e-6, "{loss}");
        let g = host(&g).unwrap();
        let want = [4.0 * 0.5 / 3.0, 0.0, 4.0 * 0.5 * -0.2 / 3.0];
        for (got, want) in g.iter().zip(want) {
            assert!((f64::from(*got) - want).abs() < 1e-6, "{g:?}");
        }
        // Empty weights are all 1; a batch with the wrong number of weights is an error.
        let (plain, _) = super::kernels::weighted_mse(&[0.5], &[0.0], 1, 1, 2.0).unwrap();
        assert!((plain - 0.5).abs() < 1e-9);
        let shape = tiny_shape();
        let cfg = Td3Config {
            policy_delay: 1,
            bc_anchor: 1.0,
            ..Td3Config::paper()
        };
        let mut td3 = Td3::new(cfg, shape.clone(), 4).unwrap();
        let mut batch = random_batch(&shape, 8, 2);
        batch.expert_actions = vec![0.0; 8 * shape.action_dim];
        batch.anchor_weights = vec![1.0; 3];
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        assert!(td3.update(&batch, &mut rng).is_err());
        batch.anchor_weights = vec![0.5; 8];
        assert!(td3.update(&batch, &mut rng).is_ok());
    }
}
