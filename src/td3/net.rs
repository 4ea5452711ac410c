//! The networks of PER-TD3 (Tables 2-5) as plain tensors: linear layers initialised like
//! PyTorch's default, the stacked critic pair, and the hand-written backward pass (tested against
//! candle autograd in the parent's tests).

use super::*;

/// Activation after a linear layer.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub(crate) enum Act {
    Linear,
    Relu,
    #[default]
    Tanh,
}

/// `c` stacked linear layers of the same shape (c = 1 actor, 2 critic pair).
#[derive(Debug)]
pub(crate) struct Layer {
    /// Parameter name prefix, e.g. `actor.l0`, `qf.h3`.
    pub(crate) name: String,
    /// `[c, out, in]` weights (PyTorch layout per copy).
    pub(crate) w: Tensor,
    /// `[c, out]` biases.
    pub(crate) b: Tensor,
    /// Activation applied after `x W^T + b`.
    pub(crate) act: Act,
}

impl Layer {
    pub(crate) fn new(
        name: String,
        copies: usize,
        fan_in: usize,
        out: usize,
        act: Act,
        rng: &mut ChaCha8Rng,
    ) -> Result<Self> {
        // PyTorch nn.Linear default: kaiming_uniform(a = sqrt 5) = U(+-1/sqrt(fan_in)) for the
        // weights, the same bound for the biases.
        let bound = 1.0 / (fan_in as f64).sqrt();
        let mut w = Vec::with_capacity(copies * out * fan_in);
        let mut b = Vec::with_capacity(copies * out);
        for _ in 0..copies {
            for _ in 0..out * fan_in {
                w.push((rng.random_range(-bound..bound)) as f32);
            }
            for _ in 0..out {
                b.push((rng.random_range(-bound..bound)) as f32);
            }
        }
        Ok(Layer {
            name,
            w: Tensor::from_vec(w, (copies, out, fan_in), &Device::Cpu)?,
            b: Tensor::from_vec(b, (copies, out), &Device::Cpu)?,
            act,
        })
    }

    pub(crate) fn out_dim(&self) -> usize {
        self.b.dims()[1]
    }

    /// The first `n` copies of the weights and biases (views, no copy).
    pub(crate) fn narrowed(&self, n: usize) -> Result<(Tensor, Tensor)> {
        if n == self.w.dims()[0] {
            Ok((self.w.clone(), self.b.clone()))
        } else {
            Ok((self.w.narrow(0, 0, n)?, self.b.narrow(0, 0, n)?))
        }
    }

    /// `act(x W^T + b)` for `x: [n, B, in]` -> `[n, B, out]`.
    pub(crate) fn forward(&self, x: &Tensor, n: usize) -> Result<Tensor> {
        let (w, b) = self.narrowed(n)?;
        let z = pmm(x, &w.t()?)?;
        z.inplace_op2(&b, &BiasAct(self.act))?;
        Ok(z)
    }

    pub(crate) fn deep_copy(&self) -> Result<Self> {
        Ok(Layer {
            name: self.name.clone(),
            w: self.w.copy()?,
            b: self.b.copy()?,
            act: self.act,
        })
    }
}

/// What the critic backward pass needs from its forward pass.
pub(crate) struct CriticCache {
    /// State input `[n, B, obs]`.
    pub(crate) s: Tensor,
    /// Action input `[n, B, A]`.
    pub(crate) a: Tensor,
    /// Inputs of layers 2.. (`hs[0]` = concatenated input-layer outputs).
    pub(crate) hs: Vec<Tensor>,
}

/// An ordered list of layers; parameter order is `(l0.weight, l0.bias, l1.weight, ...)`.
#[derive(Debug)]
pub(crate) struct Net {
    pub(crate) layers: Vec<Layer>,
}

impl Net {
    /// The actor: obs -> input (tanh) -> hidden (tanh) -> action (tanh).
    pub(crate) fn actor(shape: &NetShape, rng: &mut ChaCha8Rng) -> Result<Self> {
        let dims = shape.actor_layers();
        let layers = dims
            .windows(2)
            .enumerate()
            .map(|(i, d)| Layer::new(format!("actor.l{i}"), 1, d[0], d[1], Act::Tanh, rng))
            .collect::<Result<Vec<_>>>()?;
        Ok(Net { layers })
    }

    /// The critic pair: `qf.s` (state input), `qf.a` (action input), `qf.h<i>`, `qf.out`.
    pub(crate) fn critic_pair(shape: &NetShape, rng: &mut ChaCha8Rng) -> Result<Self> {
        let ci = shape.critic_input;
        let mut layers = vec![
            Layer::new("qf.s".into(), 2, shape.obs_dim, ci, Act::Relu, rng)?,
            Layer::new("qf.a".into(), 2, shape.action_dim, ci, Act::Relu, rng)?,
        ];
        let mut fan_in = 2 * ci;
        for (i, &h) in shape.critic_hidden.iter().enumerate() {
            layers.push(Layer::new(
                format!("qf.h{i}"),
                2,
                fan_in,
                h,
                Act::Relu,
                rng,
            )?);
            fan_in = h;
        }
        layers.push(Layer::new("qf.out".into(), 2, fan_in, 1, Act::Linear, rng)?);
        Ok(Net { layers })
    }

    pub(crate) fn deep_copy(&self) -> Result<Self> {
        Ok(Net {
            layers: self
                .layers
                .iter()
                .map(Layer::deep_copy)
                .collect::<Result<_>>()?,
        })
    }

    pub(crate) fn params(&self) -> Vec<&Tensor> {
        self.layers.iter().flat_map(|l| [&l.w, &l.b]).collect()
    }

    pub(crate) fn param_names(&self) -> Vec<String> {
        self.layers
            .iter()
            .flat_map(|l| [format!("{}.weight", l.name), format!("{}.bias", l.name)])
            .collect()
    }

    pub(crate) fn adam(&self, cfg: &Td3Config) -> Adam {
        let sizes: Vec<(String, usize)> = self
            .param_names()
            .into_iter()
            .zip(self.params())
            .map(|(n, t)| (n, t.elem_count()))
            .collect();
        Adam::new(
            AdamConfig {
                lr: cfg.learning_rate,
                beta1: cfg.adam_beta1,
                beta2: cfg.adam_beta2,
                eps: cfg.adam_eps,
            },
            &sizes,
        )
    }

    /// `target = tau * online + (1 - tau) * target` (Eq. 15), pairing parameters by name.
    pub(crate) fn soft_update_from(&self, online: &Net, tau: f64) -> Result<()> {
        if self.layers.len() != online.layers.len() {
            return Err(Td3Error::Config("target/online layer count differs".into()));
        }
        for (t, o) in self.layers.iter().zip(&online.layers) {
            if t.name != o.name {
                return Err(Td3Error::Config(format!(
                    "target layer `{}` paired with online `{}`",
                    t.name, o.name
                )));
            }
            let op = SoftUpdate(tau as f32);
            t.w.inplace_op2(&o.w, &op)?;
            t.b.inplace_op2(&o.b, &op)?;
        }
        Ok(())
    }

    /// Forward through all layers with `n` copies; with `keep`, every activation (input first).
    pub(crate) fn forward_seq(
        &self,
        x: &Tensor,
        n: usize,
        keep: bool,
    ) -> Result<(Tensor, Vec<Tensor>)> {
        let mut acts = Vec::new();
        let mut h = x.clone();
        for layer in &self.layers {
            let next = layer.forward(&h, n)?;
            if keep {
                acts.push(h);
            }
            h = next;
        }
        if keep {
            acts.push(h.clone());
        }
        Ok((h, acts))
    }

    /// Actor backward from `dL/d(action)` (`[1, B, A]`, consumed): weight and bias gradients
    /// in parameter order. `acts` from `forward_seq(.., keep = true)`.
    pub(crate) fn actor_backward(&self, acts: &[Tensor], g_out: Tensor) -> Result<Vec<Tensor>> {
        let mut grads = vec![None; 2 * self.layers.len()];
        let mut g = g_out;
        for (k, layer) in self.layers.iter().enumerate().rev() {
            grads[2 * k + 1] = mask_and_sum(&g, Some(&acts[k + 1]), layer.act, true)?;
            grads[2 * k] = Some(pmm(&g.t()?, &acts[k])?);
            if k > 0 {
                g = pmm(&g, &layer.w)?;
            }
        }
        Ok(grads.into_iter().flatten().collect())
    }

    /// Critic forward for the first `n` critics: `s: [n, B, obs]`, `a: [n, B, A]` ->
    /// `q: [n, B, 1]` and, with `keep`, the inputs of layers 2.. (`h0` = concatenation).
    pub(crate) fn critic_forward(
        &self,
        n: usize,
        s: &Tensor,
        a: &Tensor,
        keep: bool,
    ) -> Result<(Tensor, CriticCache)> {
        let l = &self.layers;
        let zs = l[0].forward(s, n)?;
        let za = l[1].forward(a, n)?;
        let mut h = Tensor::cat(&[&zs, &za], 2)?;
        let mut hs = Vec::new();
        for layer in &l[2..] {
            let next = layer.forward(&h, n)?;
            if keep {
                hs.push(h);
            }
            h = next;
        }
        let cache = CriticCache {
            s: s.clone(),
            a: a.clone(),
            hs,
        };
        Ok((h, cache))
    }

    /// Critic backward from `dL/dq` (`[n, B, 1]`). With `weights`, the parameter gradients
    /// (parameter order); with `input`, `dL/da` (`[n, B, A]`).
    pub(crate) fn critic_backward(
        &self,
        n: usize,
        cache: &CriticCache,
        gq: Tensor,
        weights: bool,
        input: bool,
    ) -> Result<(Vec<Tensor>, Option<Tensor>)> {
        let (s, a, hs) = (&cache.s, &cache.a, &cache.hs);
        let l = &self.layers;
        let nl = l.len();
        let mut grads: Vec<Option<Tensor>> = vec![None; 2 * nl];
        let mut g = gq;
        for li in (2..nl).rev() {
            let layer = &l[li];
            // The output of hidden layer li is the input of layer li + 1 (hs[li - 1]); the
            // output layer is linear.
            let y = (li != nl - 1).then(|| &hs[li - 1]);
            let act = if y.is_some() { layer.act } else { Act::Linear };
            grads[2 * li + 1] = mask_and_sum(&g, y, act, weights)?;
            let (w, _) = layer.narrowed(n)?;
            if weights {
                grads[2 * li] = Some(pmm(&g.t()?, &hs[li - 2])?);
            }
            g = pmm(&g, &w)?;
        }
        // g = dL/dh0 with h0 = [relu(s Ws + bs), relu(a Wa + ba)]: one mask for both halves.
        let sums = mask_and_sum(&g, Some(&hs[0]), l[0].act, weights)?;
        let ci = l[0].out_dim();
        let gs = g.narrow(2, 0, ci)?;
        let ga = g.narrow(2, ci, l[1].out_dim())?;
        if weights {
            grads[0] = Some(pmm(&gs.t()?, s)?);
            grads[2] = Some(pmm(&ga.t()?, a)?);
            if let Some(sums) = sums {
                grads[1] = Some(sums.narrow(1, 0, ci)?.contiguous()?);
                grads[3] = Some(sums.narrow(1, ci, l[1].out_dim())?.contiguous()?);
            }
        }
        let input_grad = if input {
            let (wa, _) = l[1].narrowed(n)?;
            Some(pmm(&ga, &wa)?)
        } else {
            None
        };
        Ok((grads.into_iter().flatten().collect(), input_grad))
    }

    /// Named tensors for a file; `squeeze` drops the copy dimension (the actor's file layout).
    pub(crate) fn tensors(&self, squeeze: bool) -> Result<HashMap<String, Tensor>> {
        let mut out = HashMap::new();
        for (name, t) in self.param_names().into_iter().zip(self.params()) {
            let t = if squeeze { t.squeeze(0)? } else { t.clone() };
            out.insert(name, t);
        }
        Ok(out)
    }

    /// Replaces every parameter from `tensors` (each checked against this net's shape).
    pub(crate) fn load_tensors(
        &mut self,
        path: &Path,
        tensors: HashMap<String, Tensor>,
        squeeze: bool,
    ) -> Result<()> {
        self.load_tensors_widening(path, tensors, squeeze, false)
    }

    /// [`Self::load_tensors`]; with `widen`, the first layer's weight may have fewer input
    /// columns than this net's (an observation extended at its end): the missing columns
    /// start at zero, so the loaded net computes what it computed before.
    pub(crate) fn load_tensors_widening(
        &mut self,
        path: &Path,
        mut tensors: HashMap<String, Tensor>,
        squeeze: bool,
        widen: bool,
    ) -> Result<()> {
        let first_weight = format!("{}.weight", self.layers[0].name);
        let mut new = Vec::with_capacity(2 * self.layers.len());
        for (name, t) in self.param_names().into_iter().zip(self.params()) {
            let expected: Vec<usize> = if squeeze {
                t.dims()[1..].to_vec()
            } else {
                t.dims().to_vec()
            };
            let Some(got) = tensors.remove(&name) else {
                return Err(Td3Error::Missing {
                    path: path.into(),
                    name,
                });
            };
            if got.dtype() != DType::F32 {
                return Err(Td3Error::DType {
                    path: path.into(),
                    name,
                    got: got.dtype(),
                });
            }
            let got = match (got.dims(), expected.as_slice()) {
                ([g @ .., gi], [e @ .., ei])
                    if widen && name == first_weight && g == e && gi < ei =>
                {
                    let mut zdims = got.dims().to_vec();
                    *zdims.last_mut().expect("non-empty dims") = ei - gi;
                    let z = Tensor::zeros(zdims, DType::F32, got.device())?;
                    Tensor::cat(&[&got, &z], got.dims().len() - 1)?
                }
                _ => got,
            };
            if got.dims() != expected.as_slice() {
                return Err(Td3Error::Shape {
                    path: path.into(),
                    name,
                    expected,
                    got: got.dims().to_vec(),
                });
            }
            // A private contiguous copy: parameters are updated in place.
            new.push(got.reshape(t.shape())?.copy()?);
        }
        if !tensors.is_empty() {
            let mut names: Vec<String> = tensors.into_keys().collect();
            names.sort();
            return Err(Td3Error::Unexpected {
                path: path.into(),
                names,
            });
        }
        let mut it = new.into_iter();
        for layer in &mut self.layers {
            if let (Some(w), Some(b)) = (it.next(), it.next()) {
                layer.w = w;
                layer.b = b;
            }
        }
        Ok(())
    }
}
