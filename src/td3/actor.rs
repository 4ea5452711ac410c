//! The actor alone (what the companion loads): safetensors I/O in PyTorch's `nn.Linear`
//! layout, and the parameter-wise average of saved actors.

use super::*;

/// A trained actor: the candle network (batches) and its f32 copy (batch-1 decisions).
#[derive(Debug)]
pub struct Actor {
    /// Layer sizes from the model card.
    pub(crate) shape: NetShape,
    /// The network, `[1, out, in]` weights.
    pub(crate) net: Net,
    /// Batch-1 copy of `net`, refreshed after every change to it.
    pub(crate) fast: ActorF32,
}

impl Actor {
    /// Activation of every actor layer, for the model card.
    pub const ACTIVATION: &'static str = "tanh";

    pub(crate) fn from_net(shape: NetShape, net: Net) -> Result<Self> {
        let fast = ActorF32::from_net(&net)?;
        Ok(Actor { shape, net, fast })
    }

    /// A freshly initialised actor (PyTorch default init from `seed`).
    pub fn new(shape: NetShape, seed: u64) -> Result<Self> {
        shape.validate()?;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let net = Net::actor(&shape, &mut rng)?;
        Self::from_net(shape, net)
    }

    /// Loads `actor.safetensors` written by [`Td3::save_actor`]; the file must match `shape`
    /// exactly (build the shape from the model card first).
    pub fn load(path: impl AsRef<Path>, shape: &NetShape) -> Result<Self> {
        let path = path.as_ref();
        let mut actor = Actor::new(shape.clone(), 0)?;
        actor
            .net
            .load_tensors(path, read_safetensors(path)?, true)?;
        actor.fast.refresh(&actor.net)?;
        Ok(actor)
    }

    /// [`Self::load`] for an actor whose hidden layers use `hidden` (`tanh`, skydrop's own, or
    /// `relu`, e.g. Stable-Baselines3's TD3 / SAC actors); the output layer is tanh either
    /// way (the action is in [-1, 1]).
    pub fn load_with_hidden(
        path: impl AsRef<Path>,
        shape: &NetShape,
        hidden: &str,
    ) -> Result<Self> {
        let act = match hidden {
            "tanh" => Act::Tanh,
            "relu" => Act::Relu,
            other => {
                return Err(Td3Error::Config(format!(
                    "activation `{other}` is not supported (tanh, relu)"
                )))
            }
        };
        let path = path.as_ref();
        let mut actor = Actor::new(shape.clone(), 0)?;
        let last = actor.net.layers.len().saturating_sub(1);
        for (i, l) in actor.net.layers.iter_mut().enumerate() {
            l.act = if i == last { Act::Tanh } else { act };
        }
        actor
            .net
            .load_tensors(path, read_safetensors(path)?, true)?;
        actor.fast.refresh(&actor.net)?;
        Ok(actor)
    }

    /// Writes the actor as safetensors (`actor.l<i>.weight` `[out, in]`, `.bias` `[out]`).
    pub fn save(&self, path: impl AsRef<Path>) -> Result<()> {
        write_safetensors(path.as_ref(), &self.net.tensors(true)?)
    }

    /// The network shape.
    pub fn shape(&self) -> &NetShape {
        &self.shape
    }

    /// `pi(obs)` in [-1, 1], batch 1, through the f32 path.
    pub fn forward(&self, obs: &[f32]) -> Result<Vec<f32>> {
        self.fast.forward(obs)
    }

    /// `pi(obs)` for `n` row-major observations through candle; `n x action_dim` values.
    pub fn forward_batch(&self, obs: &[f32], n: usize) -> Result<Vec<f32>> {
        let d = self.shape.obs_dim;
        expect_len("observations", obs.len(), n * d)?;
        let x = Tensor::from_slice(obs, (1, n, d), &Device::Cpu)?;
        let (y, _) = self.net.forward_seq(&x, 1, false)?;
        host(&y)
    }

    /// The f32 batch-1 path (for benchmarks and comparisons).
    pub fn f32_path(&self) -> &ActorF32 {
        &self.fast
    }
}

/// Stochastic weight averaging (Izmailov et al. 2018) of saved actors: loads every file in
/// `paths` (each checked against `shape`), writes the parameter-wise mean to `out`.
pub fn average_actors(paths: &[PathBuf], shape: &NetShape, out: &Path) -> Result<()> {
    let Some(first) = paths.first() else {
        return Err(Td3Error::Config("nothing to average".into()));
    };
    let mut sum = Actor::load(first, shape)?.net.tensors(true)?;
    for p in &paths[1..] {
        let t = Actor::load(p, shape)?.net.tensors(true)?;
        for (name, acc) in sum.iter_mut() {
            let x = t.get(name).ok_or_else(|| Td3Error::Missing {
                path: p.clone(),
                name: name.clone(),
            })?;
            *acc = (&*acc + x)?;
        }
    }
    let n = paths.len() as f64;
    let mean = sum
        .into_iter()
        .map(|(k, v)| Ok((k, (v / n)?)))
        .collect::<Result<HashMap<_, _>>>()?;
    write_safetensors(out, &mean)
}

pub(crate) fn read_safetensors(path: &Path) -> Result<HashMap<String, Tensor>> {
    let bytes = std::fs::read(path).map_err(|source| Td3Error::Io {
        path: path.into(),
        source,
    })?;
    candle_core::safetensors::load_buffer(&bytes, &Device::Cpu).map_err(|source| Td3Error::Format {
        path: path.into(),
        source,
    })
}

pub(crate) fn write_safetensors(path: &Path, tensors: &HashMap<String, Tensor>) -> Result<()> {
    candle_core::safetensors::save(tensors, path).map_err(|e| match e {
        candle_core::Error::Io(source) => Td3Error::Io {
            path: path.into(),
            source,
        },
        other => Td3Error::Candle(other),
    })
}
