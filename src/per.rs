//! Proportional prioritized experience replay (paper Eq. 30-35).
//!
//! A ring buffer of transitions `(s, a, r, s', terminated)` of fixed dimensions, plus two
//! binary trees over the stored priorities `p_i^alpha`: a sum tree (stratified sampling by
//! prefix sums, `P(i) = p_i^alpha / sum_k p_k^alpha`, Eq. 30) and a min tree (the buffer-wide
//! `min_i P(i)` of the normalised importance-sampling weights, Eq. 35). Both trees are padded
//! to the next power of two with neutral leaves (0 for the sum, +inf for the min), so any
//! capacity works and padded or empty slots are never sampled. Trees are `f64` and every
//! parent is recomputed from its children on update, so sums do not drift over a long run.
//!
//! Only `terminated` stops bootstrapping: a transition cut by the time limit is stored with
//! its real final observation and `terminated = false` (CleanRL's convention).
//!
//! The whole buffer serialises to bytes ([`PrioritizedReplay::to_bytes`]) for checkpoints: a
//! magic + version header, little-endian arrays, and an FNV-1a checksum; corrupt or truncated
//! input is rejected with a [`PerError`], never a panic.

use rand::Rng;
use std::path::Path;

/// Added to `|delta|` so that no transition ever gets probability zero (Eq. 31).
pub const PRIORITY_EPS: f64 = 1e-6;

/// The priority (before the `alpha` exponent) of the first transitions (Schaul et al.).
pub const INITIAL_MAX_PRIORITY: f64 = 1.0;

const MAGIC: &[u8; 8] = b"SKYPER\0\0";
const VERSION: u32 = 2;
/// The previous format (no expert actions); still read, its expert actions read as 0.
const VERSION_1: u32 = 1;

/// Errors of the replay buffer (bad arguments and checkpoint decoding).
#[derive(Debug, thiserror::Error)]
pub enum PerError {
    /// A slice passed to `push` does not have the buffer's dimension.
    #[error("{what} has length {got}, expected {expected}")]
    Dim {
        what: &'static str,
        expected: usize,
        got: usize,
    },
    /// A constructor argument is out of range.
    #[error("invalid replay configuration: {0}")]
    Config(String),
    /// Sampling needs at least one stored transition.
    #[error("cannot sample from an empty replay buffer")]
    Empty,
    /// A priority update named a slot that holds no transition.
    #[error("priority update for slot {index}, but only {len} slots are filled")]
    BadIndex { index: usize, len: usize },
    /// The bytes do not start with the replay magic: not a replay checkpoint.
    #[error("not a skydrop replay buffer (bad magic)")]
    BadMagic,
    /// Written by a newer (or unknown) format version.
    #[error(
        "unsupported replay buffer format version {0} (this build reads {VERSION_1} and {VERSION})"
    )]
    Version(u32),
    /// The input ends before the data its header announces.
    #[error("replay buffer data truncated: needed {needed} bytes, have {got}")]
    Truncated { needed: usize, got: usize },
    /// The checksum does not match the content.
    #[error("replay buffer checksum mismatch (file corrupt)")]
    Checksum,
    /// The header or content is inconsistent (sizes, non-finite priorities, ...).
    #[error("replay buffer corrupt: {0}")]
    Corrupt(String),
    /// Reading or writing a checkpoint file failed.
    #[error("replay buffer I/O: {0}")]
    Io(#[from] std::io::Error),
}

/// `beta` of the IS weights, annealed linearly from `beta0` at `progress = 0` to 1 at
/// `progress >= 1` (progress = episodes done / planned episodes, docs/design.md "Algorithm").
pub fn annealed_beta(beta0: f64, progress: f64) -> f64 {
    let p = if progress.is_nan() {
        0.0
    } else {
        progress.clamp(0.0, 1.0)
    };
    beta0 + (1.0 - beta0) * p
}

/// Binary sum tree and min tree over `leaves` (a power of two) leaf values, heap layout
/// (root at 1, children of `i` at `2i`, `2i + 1`).
#[derive(Debug, Clone)]
struct Trees {
    /// Number of leaves, the capacity rounded up to a power of two.
    leaves: usize,
    /// Sums of `p^alpha`; padded/empty leaves are 0 so they are never sampled.
    sum: Vec<f64>,
    /// Minima of `p^alpha`; padded/empty leaves are +inf so they never set the minimum.
    min: Vec<f64>,
}

impl Trees {
    fn new(capacity: usize) -> Self {
        let leaves = capacity.next_power_of_two();
        Trees {
            leaves,
            sum: vec![0.0; 2 * leaves],
            min: vec![f64::INFINITY; 2 * leaves],
        }
    }

    fn set(&mut self, index: usize, value: f64) {
        let mut i = index + self.leaves;
        self.sum[i] = value;
        self.min[i] = value;
        while i > 1 {
            i /= 2;
            self.sum[i] = self.sum[2 * i] + self.sum[2 * i + 1];
            self.min[i] = self.min[2 * i].min(self.min[2 * i + 1]);
        }
    }

    fn get(&self, index: usize) -> f64 {
        self.sum[index + self.leaves]
    }

    fn total(&self) -> f64 {
        self.sum[1]
    }

    fn min(&self) -> f64 {
        self.min[1]
    }

    /// The leaf `i` with `prefix(i) <= value < prefix(i) + leaf(i)`, where values outside
    /// `[0, total)` are clamped to the first/last positive leaf. Only descends into subtrees
    /// with a positive sum, so a zero-priority leaf is never returned; `None` if all are zero.
    fn find(&self, value: f64) -> Option<usize> {
        if self.total() <= 0.0 {
            return None;
        }
        let mut v = if value.is_nan() { 0.0 } else { value.max(0.0) };
        let mut i = 1;
        while i < self.leaves {
            let left = self.sum[2 * i];
            let right = self.sum[2 * i + 1];
            // The current node has a positive sum, so at least one child does.
            if right <= 0.0 || (v < left && left > 0.0) {
                i *= 2;
            } else {
                v = (v - left).max(0.0);
                i = 2 * i + 1;
            }
        }
        Some(i - self.leaves)
    }
}

/// A minibatch drawn from the buffer, laid out row-major for the networks.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Batch {
    /// Buffer slots of the samples, for [`PrioritizedReplay::update_priorities`].
    pub indices: Vec<usize>,
    /// Normalised IS weights `(min_i P(i) / P(j))^beta` (Eq. 35), in (0, 1].
    pub weights: Vec<f32>,
    /// `k x obs_dim` observations.
    pub obs: Vec<f32>,
    /// `k x action_dim` actions, in the actor's normalised [-1, 1] space.
    pub actions: Vec<f32>,
    /// `k x action_dim` expert actions for the same states (the anchor of
    /// [`crate::td3::Td3Config::bc_anchor`]); 0 where none was stored.
    pub expert_actions: Vec<f32>,
    /// `k` factors on each sample's anchor term (empty: 1 each); the sampler leaves it empty,
    /// the trainer fills it (`anchor_phi_los_max_deg`).
    pub anchor_weights: Vec<f32>,
    /// `k` rewards.
    pub rewards: Vec<f32>,
    /// `k x obs_dim` next observations (the real final one for truncated episodes).
    pub next_obs: Vec<f32>,
    /// `k` flags, 1.0 when `s'` is terminal (no bootstrap), 0.0 otherwise.
    pub terminated: Vec<f32>,
}

impl Batch {
    /// Number of samples in the batch.
    pub fn len(&self) -> usize {
        self.rewards.len()
    }

    /// True when the batch holds no sample.
    pub fn is_empty(&self) -> bool {
        self.rewards.is_empty()
    }
}

/// Proportional prioritized replay buffer (ring buffer + sum/min trees).
#[derive(Debug, Clone)]
pub struct PrioritizedReplay {
    /// Maximum number of transitions kept; the oldest is overwritten first.
    capacity: usize,
    /// Length of one observation.
    obs_dim: usize,
    /// Length of one action.
    action_dim: usize,
    /// Priority exponent (Eq. 30; 0 = uniform replay).
    alpha: f64,
    /// `capacity x obs_dim` observations.
    obs: Vec<f32>,
    /// `capacity x action_dim` actions.
    actions: Vec<f32>,
    /// `capacity x action_dim` expert actions for the same states ([`Self::set_expert`]).
    expert_actions: Vec<f32>,
    /// False when loaded from a format-1 file, whose transitions carry no expert action.
    expert_known: bool,
    /// `capacity` rewards.
    rewards: Vec<f32>,
    /// `capacity x obs_dim` next observations.
    next_obs: Vec<f32>,
    /// `capacity` termination flags (truncation is not termination).
    terminated: Vec<bool>,
    /// Next slot to write.
    pos: usize,
    /// Number of filled slots.
    len: usize,
    /// Largest priority `p = |delta| + eps` seen so far; new transitions get it (before alpha).
    max_priority: f64,
    /// Sum and min trees over `p^alpha`.
    trees: Trees,
}

impl PrioritizedReplay {
    /// An empty buffer of `capacity` transitions with priority exponent `alpha`.
    pub fn new(
        capacity: usize,
        obs_dim: usize,
        action_dim: usize,
        alpha: f64,
    ) -> Result<Self, PerError> {
        if capacity == 0 || obs_dim == 0 || action_dim == 0 {
            return Err(PerError::Config(format!(
                "capacity {capacity}, obs_dim {obs_dim}, action_dim {action_dim} must be positive"
            )));
        }
        if !(alpha.is_finite() && alpha >= 0.0) {
            return Err(PerError::Config(format!("alpha {alpha} must be >= 0")));
        }
        Ok(PrioritizedReplay {
            capacity,
            obs_dim,
            action_dim,
            alpha,
            obs: vec![0.0; capacity * obs_dim],
            actions: vec![0.0; capacity * action_dim],
            expert_actions: vec![0.0; capacity * action_dim],
            expert_known: true,
            rewards: vec![0.0; capacity],
            next_obs: vec![0.0; capacity * obs_dim],
            terminated: vec![false; capacity],
            pos: 0,
            len: 0,
            max_priority: INITIAL_MAX_PRIORITY,
            trees: Trees::new(capacity),
        })
    }

    /// Maximum number of transitions.
    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// Number of stored transitions.
    pub fn len(&self) -> usize {
        self.len
    }

    /// True when nothing is stored yet.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Observation length.
    pub fn obs_dim(&self) -> usize {
        self.obs_dim
    }

    /// Action length.
    pub fn action_dim(&self) -> usize {
        self.action_dim
    }

    /// Priority exponent.
    pub fn alpha(&self) -> f64 {
        self.alpha
    }

    /// Largest priority `|delta| + eps` seen (before the alpha exponent).
    pub fn max_priority(&self) -> f64 {
        self.max_priority
    }

    /// The stored `p^alpha` of slot `index` (0 for an empty slot).
    pub fn priority(&self, index: usize) -> f64 {
        if index < self.capacity {
            self.trees.get(index)
        } else {
            0.0
        }
    }

    /// Sum of all stored `p^alpha`.
    pub fn total_priority(&self) -> f64 {
        self.trees.total()
    }

    /// Stores a transition at the current max priority; returns its slot.
    pub fn push(
        &mut self,
        obs: &[f32],
        action: &[f32],
        reward: f32,
        next_obs: &[f32],
        terminated: bool,
    ) -> Result<usize, PerError> {
        self.check_dim("obs", obs.len(), self.obs_dim)?;
        self.check_dim("action", action.len(), self.action_dim)?;
        self.check_dim("next_obs", next_obs.len(), self.obs_dim)?;
        let i = self.pos;
        let (o, a) = (self.obs_dim, self.action_dim);
        self.obs[i * o..(i + 1) * o].copy_from_slice(obs);
        self.actions[i * a..(i + 1) * a].copy_from_slice(action);
        self.expert_actions[i * a..(i + 1) * a].fill(0.0);
        self.rewards[i] = reward;
        self.next_obs[i * o..(i + 1) * o].copy_from_slice(next_obs);
        self.terminated[i] = terminated;
        self.trees.set(i, self.max_priority.powf(self.alpha));
        self.pos = (self.pos + 1) % self.capacity;
        self.len = (self.len + 1).min(self.capacity);
        Ok(i)
    }

    /// False when the buffer was read from a format-1 file holding transitions: those carry no
    /// expert action (they read as 0), so an expert anchor must not train on them.
    pub fn has_expert_actions(&self) -> bool {
        self.expert_known
    }

    /// Records the expert's action for the state of the transition in `slot` (as returned by
    /// [`Self::push`]).
    pub fn set_expert(&mut self, slot: usize, expert: &[f32]) -> Result<(), PerError> {
        self.check_dim("expert action", expert.len(), self.action_dim)?;
        if slot >= self.len {
            return Err(PerError::Dim {
                what: "slot",
                expected: self.len,
                got: slot,
            });
        }
        let a = self.action_dim;
        self.expert_actions[slot * a..(slot + 1) * a].copy_from_slice(expert);
        Ok(())
    }

    fn check_dim(&self, what: &'static str, got: usize, expected: usize) -> Result<(), PerError> {
        if got == expected {
            Ok(())
        } else {
            Err(PerError::Dim {
                what,
                expected,
                got,
            })
        }
    }

    /// Draws `k` transitions by stratified proportional sampling (the total split into `k`
    /// equal segments, one uniform draw in each) with IS weights at exponent `beta`.
    pub fn sample(&self, k: usize, beta: f64, rng: &mut impl Rng) -> Result<Batch, PerError> {
        let mut batch = Batch::default();
        self.sample_into(k, beta, rng, &mut batch)?;
        Ok(batch)
    }

    /// [`Self::sample`] into an existing batch, reusing its allocations.
    pub fn sample_into(
        &self,
        k: usize,
        beta: f64,
        rng: &mut impl Rng,
        batch: &mut Batch,
    ) -> Result<(), PerError> {
        let total = self.trees.total();
        if self.len == 0 || total <= 0.0 || k == 0 {
            return Err(PerError::Empty);
        }
        let (o, a) = (self.obs_dim, self.action_dim);
        batch.indices.clear();
        batch.weights.clear();
        batch.obs.clear();
        batch.actions.clear();
        batch.expert_actions.clear();
        batch.anchor_weights.clear();
        batch.rewards.clear();
        batch.next_obs.clear();
        batch.terminated.clear();
        let min_p = self.trees.min();
        let segment = total / k as f64;
        for j in 0..k {
            let u: f64 = rng.random();
            let value = segment * (j as f64 + u);
            let Some(i) = self.trees.find(value) else {
                return Err(PerError::Empty);
            };
            let p = self.trees.get(i);
            // (min P / P(j))^beta = (min p^alpha / p_j^alpha)^beta: the totals cancel.
            let w = (min_p / p).powf(beta);
            batch.indices.push(i);
            batch.weights.push(w as f32);
            batch.obs.extend_from_slice(&self.obs[i * o..(i + 1) * o]);
            batch
                .actions
                .extend_from_slice(&self.actions[i * a..(i + 1) * a]);
            batch
                .expert_actions
                .extend_from_slice(&self.expert_actions[i * a..(i + 1) * a]);
            batch.rewards.push(self.rewards[i]);
            batch
                .next_obs
                .extend_from_slice(&self.next_obs[i * o..(i + 1) * o]);
            batch
                .terminated
                .push(if self.terminated[i] { 1.0 } else { 0.0 });
        }
        Ok(())
    }

    /// Sets the priorities of `indices` to `(|td| + eps)^alpha` (Eq. 31). With a repeated index
    /// the last write wins; the running max priority includes every value written.
    pub fn update_priorities(&mut self, indices: &[usize], td_abs: &[f32]) -> Result<(), PerError> {
        if indices.len() != td_abs.len() {
            return Err(PerError::Dim {
                what: "td errors",
                expected: indices.len(),
                got: td_abs.len(),
            });
        }
        for &i in indices {
            if i >= self.len {
                return Err(PerError::BadIndex {
                    index: i,
                    len: self.len,
                });
            }
        }
        for (&i, &d) in indices.iter().zip(td_abs) {
            let d = f64::from(d).abs();
            // A NaN TD error would poison the tree; treat it as the largest priority seen.
            let p = if d.is_finite() {
                d + PRIORITY_EPS
            } else {
                self.max_priority
            };
            self.max_priority = self.max_priority.max(p);
            self.trees.set(i, p.powf(self.alpha));
        }
        Ok(())
    }

    /// Serialises the whole buffer (contents, priorities, position, max priority).
    pub fn to_bytes(&self) -> Vec<u8> {
        let (o, a, n) = (self.obs_dim, self.action_dim, self.len);
        let mut out = Vec::with_capacity(HEADER_LEN + n * (8 * o + 8 * a + 4 + 1 + 8) + 8);
        out.extend_from_slice(MAGIC);
        out.extend_from_slice(&VERSION.to_le_bytes());
        for v in [self.capacity, o, a, self.pos, n] {
            out.extend_from_slice(&(v as u64).to_le_bytes());
        }
        out.extend_from_slice(&self.alpha.to_le_bytes());
        out.extend_from_slice(&self.max_priority.to_le_bytes());
        for x in &self.obs[..n * o] {
            out.extend_from_slice(&x.to_le_bytes());
        }
        for x in &self.actions[..n * a] {
            out.extend_from_slice(&x.to_le_bytes());
        }
        for x in &self.expert_actions[..n * a] {
            out.extend_from_slice(&x.to_le_bytes());
        }
        for x in &self.rewards[..n] {
            out.extend_from_slice(&x.to_le_bytes());
        }
        for x in &self.next_obs[..n * o] {
            out.extend_from_slice(&x.to_le_bytes());
        }
        out.extend(self.terminated[..n].iter().map(|&t| u8::from(t)));
        for i in 0..n {
            out.extend_from_slice(&self.trees.get(i).to_le_bytes());
        }
        let sum = fnv1a(&out);
        out.extend_from_slice(&sum.to_le_bytes());
        out
    }

    /// Rebuilds a buffer from [`Self::to_bytes`] output, validating everything.
    pub fn from_bytes(bytes: &[u8]) -> Result<Self, PerError> {
        if bytes.len() < MAGIC.len() || &bytes[..MAGIC.len()] != MAGIC {
            return Err(PerError::BadMagic);
        }
        let mut r = Reader { bytes, at: 8 };
        let version = u32::from_le_bytes(r.array::<4>()?);
        if version != VERSION && version != VERSION_1 {
            return Err(PerError::Version(version));
        }
        // Bytes per action value: the action, and from version 2 its expert action.
        let per_a = if version == VERSION_1 { 4 } else { 8 };
        let mut dims = [0usize; 5];
        for d in &mut dims {
            *d = usize::try_from(u64::from_le_bytes(r.array::<8>()?))
                .map_err(|_| PerError::Corrupt("size does not fit in memory".into()))?;
        }
        let [capacity, o, a, pos, n] = dims;
        let alpha = f64::from_le_bytes(r.array::<8>()?);
        let max_priority = f64::from_le_bytes(r.array::<8>()?);
        if n > capacity || (pos >= capacity && capacity > 0) {
            return Err(PerError::Corrupt(format!(
                "len {n} / pos {pos} inconsistent with capacity {capacity}"
            )));
        }
        if n < capacity && pos != n {
            return Err(PerError::Corrupt(format!(
                "pos {pos} must equal len {n} while the buffer is not full"
            )));
        }
        if !(max_priority.is_finite() && max_priority > 0.0) {
            return Err(PerError::Corrupt(format!("max priority {max_priority}")));
        }
        // Bytes of one stored transition (obs and next obs, action(s), reward, flag,
        // priority), checked: the dimensions come from the file.
        let per_slot = |action_bytes: usize| {
            o.checked_mul(8)
                .zip(a.checked_mul(action_bytes))
                .and_then(|(x, y)| x.checked_add(y))
                .and_then(|x| x.checked_add(4 + 1 + 8))
        };
        let body = per_slot(per_a)
            .and_then(|slot| n.checked_mul(slot))
            .ok_or_else(|| PerError::Corrupt("sizes overflow".into()))?;
        let needed = body
            .checked_add(HEADER_LEN + 8)
            .ok_or_else(|| PerError::Corrupt("sizes overflow".into()))?;
        if bytes.len() < needed {
            return Err(PerError::Truncated {
                needed,
                got: bytes.len(),
            });
        }
        if bytes.len() > needed {
            return Err(PerError::Corrupt(format!(
                "{} trailing bytes",
                bytes.len() - needed
            )));
        }
        let stored = u64::from_le_bytes(
            bytes[needed - 8..]
                .try_into()
                .map_err(|_| PerError::Corrupt("checksum".into()))?,
        );
        if fnv1a(&bytes[..needed - 8]) != stored {
            return Err(PerError::Checksum);
        }
        // The capacity check makes the allocation below bounded by the file's own size
        // only when full; refuse absurd capacities before allocating.
        let slot = per_slot(8).ok_or_else(|| PerError::Corrupt("sizes overflow".into()))?;
        if capacity.saturating_mul(slot) > (1usize << 40) {
            return Err(PerError::Corrupt(format!("capacity {capacity} too large")));
        }
        let mut buf = PrioritizedReplay::new(capacity, o, a, alpha)?;
        r.f32s(&mut buf.obs[..n * o])?;
        r.f32s(&mut buf.actions[..n * a])?;
        if version == VERSION_1 {
            buf.expert_known = n == 0;
        } else {
            r.f32s(&mut buf.expert_actions[..n * a])?;
        }
        r.f32s(&mut buf.rewards[..n])?;
        r.f32s(&mut buf.next_obs[..n * o])?;
        for t in &mut buf.terminated[..n] {
            *t = match r.array::<1>()?[0] {
                0 => false,
                1 => true,
                x => return Err(PerError::Corrupt(format!("terminated flag {x}"))),
            };
        }
        for i in 0..n {
            let p = f64::from_le_bytes(r.array::<8>()?);
            if !(p.is_finite() && p >= 0.0) {
                return Err(PerError::Corrupt(format!("priority {p} at slot {i}")));
            }
            buf.trees.set(i, p);
        }
        buf.pos = pos;
        buf.len = n;
        buf.max_priority = max_priority;
        Ok(buf)
    }

    /// Writes [`Self::to_bytes`] to `path` (through a temporary file, then renamed, so a
    /// crash never leaves a half-written checkpoint under the final name).
    pub fn save(&self, path: impl AsRef<Path>) -> Result<(), PerError> {
        let path = path.as_ref();
        let tmp = path.with_extension("tmp");
        std::fs::write(&tmp, self.to_bytes())?;
        std::fs::rename(&tmp, path)?;
        Ok(())
    }

    /// Reads a buffer written by [`Self::save`].
    pub fn load(path: impl AsRef<Path>) -> Result<Self, PerError> {
        Self::from_bytes(&std::fs::read(path)?)
    }
}

/// Magic (8) + version (4) + five u64 sizes + alpha + max priority.
const HEADER_LEN: usize = 8 + 4 + 5 * 8 + 8 + 8;

struct Reader<'a> {
    bytes: &'a [u8],
    at: usize,
}

impl Reader<'_> {
    fn take(&mut self, n: usize) -> Result<&[u8], PerError> {
        let end = self.at.checked_add(n).filter(|&e| e <= self.bytes.len());
        match end {
            Some(end) => {
                let s = &self.bytes[self.at..end];
                self.at = end;
                Ok(s)
            }
            None => Err(PerError::Truncated {
                needed: self.at.saturating_add(n),
                got: self.bytes.len(),
            }),
        }
    }

    fn array<const N: usize>(&mut self) -> Result<[u8; N], PerError> {
        let s = self.take(N)?;
        let mut a = [0u8; N];
        a.copy_from_slice(s);
        Ok(a)
    }

    fn f32s(&mut self, out: &mut [f32]) -> Result<(), PerError> {
        let s = self.take(4 * out.len())?;
        for (x, c) in out.iter_mut().zip(s.chunks_exact(4)) {
            *x = f32::from_le_bytes([c[0], c[1], c[2], c[3]]);
        }
        Ok(())
    }
}

/// 64-bit FNV-1a: a cheap checksum that catches truncation and bit rot (not tampering).
fn fnv1a(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for &b in bytes {
        h ^= u64::from(b);
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    fn filled(capacity: usize, n: usize) -> PrioritizedReplay {
        let mut b = PrioritizedReplay::new(capacity, 2, 1, 0.5).unwrap();
        for i in 0..n {
            let x = i as f32;
            b.push(&[x, -x], &[0.5], x * 0.1, &[x + 1.0, -x - 1.0], i % 7 == 3)
                .unwrap();
        }
        b
    }

    #[test]
    fn chi_square_frequencies_follow_p_alpha_at_capacity_37() {
        // 37 is not a power of two: the trees pad to 64 leaves that must never be drawn.
        let mut b = filled(37, 37);
        let idx: Vec<usize> = (0..37).collect();
        // |delta| = i/10 gives p = i/10 + 1e-6, stored as p^0.5; slot 0 ~ never drawn.
        let td: Vec<f32> = (0..37).map(|i| i as f32 / 10.0).collect();
        b.update_priorities(&idx, &td).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let mut counts = [0usize; 37];
        let draws = 100_000;
        let k = 100;
        for _ in 0..draws / k {
            let batch = b.sample(k, 0.4, &mut rng).unwrap();
            for &i in &batch.indices {
                counts[i] += 1;
            }
        }
        let total: f64 = (0..37).map(|i| b.priority(i)).sum();
        assert!((total - b.total_priority()).abs() < 1e-9);
        let mut chi2 = 0.0;
        for (i, &count) in counts.iter().enumerate() {
            let expected = draws as f64 * b.priority(i) / total;
            if expected > 5.0 {
                chi2 += (count as f64 - expected).powi(2) / expected;
            } else {
                assert!(count < 30, "slot {i}: {count} draws");
            }
        }
        // 35 degrees of freedom (36 cells used minus 1): the 99.9% quantile is 66.6.
        // Stratified sampling draws less variance than multinomial, so this is conservative.
        assert!(chi2 < 66.6, "chi2 = {chi2}");
    }

    #[test]
    fn sampling_never_returns_empty_slots_of_a_partly_filled_buffer() {
        let b = filled(1000, 10);
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        for _ in 0..200 {
            let batch = b.sample(128, 1.0, &mut rng).unwrap();
            assert!(batch.indices.iter().all(|&i| i < 10));
            assert_eq!(batch.obs.len(), 128 * 2);
            assert_eq!(batch.actions.len(), 128);
        }
    }

    #[test]
    fn repeated_index_update_last_write_wins_and_max_is_tracked() {
        let mut b = filled(5, 5);
        b.update_priorities(&[2, 2, 2], &[3.0, 8.0, 0.5]).unwrap();
        // Last write: p = 0.5 + 1e-6, stored as p^0.5.
        assert!((b.priority(2) - (0.5f64 + 1e-6).sqrt()).abs() < 1e-12);
        // Max includes the overwritten 8.0.
        assert!((b.max_priority() - (8.0 + 1e-6)).abs() < 1e-9);
        // A new transition overwrites slot 0 (ring) at the max priority.
        let slot = b
            .push(&[0.0, 0.0], &[0.0], 0.0, &[0.0, 0.0], false)
            .unwrap();
        assert_eq!(slot, 0);
        assert!((b.priority(0) - (8.0f64 + 1e-6).sqrt()).abs() < 1e-9);
        // Out-of-range index and length mismatch are errors, not panics.
        assert!(matches!(
            b.update_priorities(&[5], &[1.0]),
            Err(PerError::BadIndex { .. })
        ));
        assert!(b.update_priorities(&[1, 2], &[1.0]).is_err());
    }

    #[test]
    fn search_boundaries() {
        // Priorities (p^alpha with alpha = 1): [0, 2, 0, 3, 0] over 8 padded leaves.
        let mut t = Trees::new(5);
        assert_eq!(t.find(0.0), None);
        t.set(1, 2.0);
        t.set(3, 3.0);
        assert_eq!(t.total(), 5.0);
        assert_eq!(t.find(0.0), Some(1)); // value 0 skips the zero leaf 0
        assert_eq!(t.find(-1.0), Some(1));
        assert_eq!(t.find(1.999), Some(1));
        assert_eq!(t.find(2.0), Some(3)); // exactly on a boundary: the next leaf
        assert_eq!(t.find(4.999), Some(3));
        assert_eq!(t.find(5.0), Some(3)); // value == total: the last positive leaf
        assert_eq!(t.find(1e9), Some(3));
        assert_eq!(t.find(f64::NAN), Some(1));
        assert_eq!(t.min(), 2.0);
        t.set(3, 0.0);
        assert_eq!(t.find(4.5), Some(1));
    }

    #[test]
    fn is_weights_match_hand_computation() {
        // alpha = 0.5, three transitions with |delta| = 0, 3, 8:
        //   p^alpha = sqrt(1e-6) = 0.001, sqrt(3.000001) = 1.7320511, sqrt(8.000001) = 2.8284273
        //   min p^alpha = 0.001, so w_j = (0.001 / p_j^alpha)^beta with beta = 0.5:
        //   w_0 = 1, w_1 = (0.001/1.7320511)^0.5 = 0.0240281, w_2 = (0.001/2.8284273)^0.5 = 0.0188030
        let mut b = PrioritizedReplay::new(3, 1, 1, 0.5).unwrap();
        for _ in 0..3 {
            b.push(&[0.0], &[0.0], 0.0, &[0.0], false).unwrap();
        }
        b.update_priorities(&[0, 1, 2], &[0.0, 3.0, 8.0]).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let expected = [1.0f32, 0.024_028_1, 0.018_803_0];
        let mut seen = [false; 3];
        for _ in 0..50 {
            let batch = b.sample(4, 0.5, &mut rng).unwrap();
            for (&i, &w) in batch.indices.iter().zip(&batch.weights) {
                assert!((w - expected[i]).abs() < 1e-6, "slot {i}: {w}");
                seen[i] = true;
            }
        }
        assert!(seen[1] && seen[2]);
        assert_eq!(annealed_beta(0.4, 0.0), 0.4);
        assert!((annealed_beta(0.4, 0.5) - 0.7).abs() < 1e-12);
        assert_eq!(annealed_beta(0.4, 2.0), 1.0);
    }

    #[test]
    fn terminated_and_truncated_are_stored_as_given() {
        let mut b = PrioritizedReplay::new(2, 1, 1, 0.0).unwrap();
        b.push(&[1.0], &[0.1], 1.0, &[2.0], true).unwrap();
        b.push(&[3.0], &[0.2], 0.0, &[4.0], false).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let batch = b.sample(2, 1.0, &mut rng).unwrap();
        for (j, &i) in batch.indices.iter().enumerate() {
            assert_eq!(batch.terminated[j], if i == 0 { 1.0 } else { 0.0 });
            assert_eq!(batch.next_obs[j], if i == 0 { 2.0 } else { 4.0 });
        }
        assert!(b.push(&[1.0, 2.0], &[0.1], 0.0, &[1.0], false).is_err());
    }

    #[test]
    fn serialization_round_trip_and_corruption_rejected() {
        let mut b = filled(37, 50); // wrapped around: pos = 13, len = 37
        b.update_priorities(&[3, 4], &[2.0, 0.25]).unwrap();
        let bytes = b.to_bytes();
        let c = PrioritizedReplay::from_bytes(&bytes).unwrap();
        assert_eq!(c.to_bytes(), bytes);
        assert_eq!(c.len(), 37);
        assert_eq!(c.max_priority(), b.max_priority());
        let mut r1 = ChaCha8Rng::seed_from_u64(5);
        let mut r2 = ChaCha8Rng::seed_from_u64(5);
        assert_eq!(
            b.sample(16, 0.6, &mut r1).unwrap(),
            c.sample(16, 0.6, &mut r2).unwrap()
        );
        // Partly filled buffer too.
        let p = filled(1000, 3);
        assert_eq!(
            PrioritizedReplay::from_bytes(&p.to_bytes())
                .unwrap()
                .to_bytes(),
            p.to_bytes()
        );

        assert!(matches!(
            PrioritizedReplay::from_bytes(b"nonsense"),
            Err(PerError::BadMagic)
        ));
        assert!(matches!(
            PrioritizedReplay::from_bytes(&bytes[..bytes.len() - 100]),
            Err(PerError::Truncated { .. })
        ));
        assert!(matches!(
            PrioritizedReplay::from_bytes(&bytes[..20]),
            Err(PerError::Truncated { .. })
        ));
        let mut flipped = bytes.clone();
        flipped[HEADER_LEN + 17] ^= 0x40;
        assert!(matches!(
            PrioritizedReplay::from_bytes(&flipped),
            Err(PerError::Checksum)
        ));
        let mut version = bytes.clone();
        version[8] = 9;
        assert!(matches!(
            PrioritizedReplay::from_bytes(&version),
            Err(PerError::Version(9))
        ));
        let mut longer = bytes.clone();
        longer.push(0);
        assert!(PrioritizedReplay::from_bytes(&longer).is_err());
        // A header claiming a huge buffer is refused without allocating it.
        let mut huge = bytes.clone();
        huge[12..20].copy_from_slice(&u64::MAX.to_le_bytes());
        assert!(PrioritizedReplay::from_bytes(&huge).is_err());
        // Dimensions whose byte counts overflow are errors, not panics.
        for field in [20usize, 28, 44] {
            let mut big = bytes.clone();
            big[field..field + 8].copy_from_slice(&(u64::MAX / 4).to_le_bytes());
            assert!(
                PrioritizedReplay::from_bytes(&big).is_err(),
                "field at {field}"
            );
        }

        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("replay.bin");
        b.save(&path).unwrap();
        assert_eq!(PrioritizedReplay::load(&path).unwrap().to_bytes(), bytes);
        assert!(matches!(
            PrioritizedReplay::load(dir.path().join("missing")),
            Err(PerError::Io(_))
        ));
    }

    #[test]
    fn expert_actions_are_stored_sampled_and_serialised_and_version_1_still_reads() {
        let mut b = PrioritizedReplay::new(4, 1, 1, 0.0).unwrap();
        for j in 0..3 {
            let slot = b.push(&[j as f32], &[0.1], 0.0, &[0.0], false).unwrap();
            b.set_expert(slot, &[-0.5 * j as f32]).unwrap();
        }
        assert!(b.set_expert(3, &[0.0]).is_err(), "slot not filled yet");
        assert!(b.set_expert(0, &[0.0, 1.0]).is_err(), "wrong width");
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let batch = b.sample(3, 1.0, &mut rng).unwrap();
        for (j, &i) in batch.indices.iter().enumerate() {
            assert_eq!(batch.expert_actions[j], -0.5 * i as f32);
        }
        let bytes = b.to_bytes();
        let c = PrioritizedReplay::from_bytes(&bytes).unwrap();
        assert_eq!(c.to_bytes(), bytes);
        // Overwriting a slot clears its expert action.
        let mut d = c.clone();
        d.push(&[9.0], &[0.0], 0.0, &[0.0], false).unwrap();
        d.push(&[9.0], &[0.0], 0.0, &[0.0], false).unwrap();
        assert_eq!(d.expert_actions[..4], [0.0, -0.5, -1.0, 0.0]);

        // The same buffer in format 1: no expert section; it reads with expert actions 0.
        let n = 3;
        let start = HEADER_LEN + 4 * n;
        let mut v1 = Vec::new();
        v1.extend_from_slice(&bytes[..start]);
        v1.extend_from_slice(&bytes[start + 4 * n..bytes.len() - 8]);
        v1[8..12].copy_from_slice(&VERSION_1.to_le_bytes());
        let sum = fnv1a(&v1);
        v1.extend_from_slice(&sum.to_le_bytes());
        let old = PrioritizedReplay::from_bytes(&v1).unwrap();
        assert_eq!(old.len(), 3);
        assert_eq!(old.obs, b.obs);
        assert_eq!(old.rewards, b.rewards);
        assert!(old.expert_actions.iter().all(|&x| x == 0.0));
        assert!(!old.has_expert_actions());
        assert!(c.has_expert_actions());
    }
}
