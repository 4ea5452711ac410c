//! Adam (Kingma & Ba), weight decay 0, over candle tensors, with checkpointable moments.
//!
//! candle-nn's `AdamW` keeps its moments private (an exact resume is impossible) and
//! defaults to weight decay 0.01, which TD3's Adam does not have. This one follows PyTorch's
//! `torch.optim.Adam` update exactly (bias corrections folded into the step size and the
//! denominator, `eps` added after the square root) and updates each parameter in place with
//! one fused pass over `(param, grad, m, v)`: no temporary tensors per step.
//!
//! Parameters are identified by name, so a saved state is matched to the right tensor even
//! if the order of the parameter list changed, and a state for a different network is
//! refused with a clear error.

use candle_core::{CpuStorage, DType, Device, InplaceOp2, Layout, Tensor};
use std::cell::RefCell;
use std::collections::HashMap;

/// Errors from stepping or restoring an optimiser.
#[derive(Debug, thiserror::Error)]
pub enum AdamError {
    /// A tensor operation failed.
    #[error("candle: {0}")]
    Candle(#[from] candle_core::Error),
    /// The parameter or gradient list does not match the optimiser's parameters.
    #[error("optimiser parameter mismatch: {0}")]
    Mismatch(String),
}

/// Adam hyperparameters (PyTorch names and defaults, weight decay fixed at 0).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdamConfig {
    /// Learning rate (eta, Table 1: 0.001).
    pub lr: f64,
    /// Decay of the first moment.
    pub beta1: f64,
    /// Decay of the second moment.
    pub beta2: f64,
    /// Added to the bias-corrected RMS, keeps the step finite for zero gradients.
    pub eps: f64,
}

impl Default for AdamConfig {
    fn default() -> Self {
        AdamConfig {
            lr: 1e-3,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
        }
    }
}

/// The optimiser state for one set of parameters.
#[derive(Debug, Clone)]
pub struct Adam {
    /// Hyperparameters.
    pub config: AdamConfig,
    /// Number of steps taken (the `t` of the bias corrections); saved for an exact resume.
    step: u64,
    /// Parameter names, in the order `step` expects parameters and gradients.
    names: Vec<String>,
    /// First moments, one flat buffer per parameter.
    m: Vec<Vec<f32>>,
    /// Second moments, one flat buffer per parameter.
    v: Vec<Vec<f32>>,
}

impl Adam {
    /// A fresh optimiser for parameters of the given names and element counts.
    pub fn new(config: AdamConfig, params: &[(String, usize)]) -> Self {
        Adam {
            config,
            step: 0,
            names: params.iter().map(|(n, _)| n.clone()).collect(),
            m: params.iter().map(|(_, len)| vec![0.0; *len]).collect(),
            v: params.iter().map(|(_, len)| vec![0.0; *len]).collect(),
        }
    }

    /// Steps taken so far.
    pub fn steps(&self) -> u64 {
        self.step
    }

    /// Parameter names, in step order.
    pub fn names(&self) -> &[String] {
        &self.names
    }

    /// One Adam step: `params[i] -= lr_t * m_i / (sqrt(v_i) / sqrt(bc2) + eps)`, in place.
    /// `params` and `grads` follow [`Self::names`]; each gradient has its parameter's shape.
    /// The parameter tensors must not share storage with any other live tensor.
    pub fn step(&mut self, params: &[&Tensor], grads: &[Tensor]) -> Result<(), AdamError> {
        if params.len() != self.names.len() || grads.len() != self.names.len() {
            return Err(AdamError::Mismatch(format!(
                "{} parameters / {} gradients for an optimiser of {}",
                params.len(),
                grads.len(),
                self.names.len()
            )));
        }
        self.step += 1;
        let t = self.step as f64;
        let c = self.config;
        let bc1 = 1.0 - c.beta1.powf(t);
        let bc2 = 1.0 - c.beta2.powf(t);
        for (i, (p, g)) in params.iter().zip(grads).enumerate() {
            if p.dims() != g.dims() || p.elem_count() != self.m[i].len() {
                return Err(AdamError::Mismatch(format!(
                    "`{}`: parameter {:?}, gradient {:?}, state of {} elements",
                    self.names[i],
                    p.dims(),
                    g.dims(),
                    self.m[i].len()
                )));
            }
            let g = if g.is_contiguous() {
                g.clone()
            } else {
                g.contiguous()?
            };
            let op = AdamOp {
                m: RefCell::new(&mut self.m[i]),
                v: RefCell::new(&mut self.v[i]),
                beta1: c.beta1 as f32,
                beta2: c.beta2 as f32,
                step_size: (c.lr / bc1) as f32,
                inv_sqrt_bc2: (1.0 / bc2.sqrt()) as f32,
                eps: c.eps as f32,
            };
            p.inplace_op2(&g, &op)?;
        }
        Ok(())
    }

    /// The state as named tensors: `m.<name>`, `v.<name>` and `step` (an i64 scalar vector).
    pub fn state_tensors(&self) -> Result<HashMap<String, Tensor>, AdamError> {
        let mut out = HashMap::new();
        for (i, name) in self.names.iter().enumerate() {
            let len = self.m[i].len();
            out.insert(
                format!("m.{name}"),
                Tensor::from_slice(&self.m[i], len, &Device::Cpu)?,
            );
            out.insert(
                format!("v.{name}"),
                Tensor::from_slice(&self.v[i], len, &Device::Cpu)?,
            );
        }
        let step = i64::try_from(self.step).unwrap_or(i64::MAX);
        out.insert("step".into(), Tensor::from_slice(&[step], 1, &Device::Cpu)?);
        Ok(out)
    }

    /// Restores a state written by [`Self::state_tensors`]; every tensor must be present with
    /// this optimiser's sizes, and no other tensor may be present.
    pub fn load_state(&mut self, tensors: &HashMap<String, Tensor>) -> Result<(), AdamError> {
        let expected = 2 * self.names.len() + 1;
        if tensors.len() != expected {
            let mut unknown: Vec<&String> = tensors
                .keys()
                .filter(|k| {
                    k.as_str() != "step"
                        && !self.names.iter().any(|n| {
                            k.strip_prefix("m.").or_else(|| k.strip_prefix("v.")) == Some(n)
                        })
                })
                .collect();
            unknown.sort();
            return Err(AdamError::Mismatch(format!(
                "{} state tensors, expected {expected}; unknown: {unknown:?}",
                tensors.len()
            )));
        }
        let get = |key: &str| {
            tensors
                .get(key)
                .ok_or_else(|| AdamError::Mismatch(format!("missing optimiser tensor `{key}`")))
        };
        let step_t = get("step")?;
        if step_t.dtype() != DType::I64 || step_t.elem_count() != 1 {
            return Err(AdamError::Mismatch(format!(
                "`step` has dtype {:?} and {} elements, expected one i64",
                step_t.dtype(),
                step_t.elem_count()
            )));
        }
        let step = step_t.flatten_all()?.to_vec1::<i64>()?[0];
        let step = u64::try_from(step)
            .map_err(|_| AdamError::Mismatch(format!("negative step count {step}")))?;
        let mut m = Vec::with_capacity(self.names.len());
        let mut v = Vec::with_capacity(self.names.len());
        for (i, name) in self.names.iter().enumerate() {
            for (key, out) in [(format!("m.{name}"), &mut m), (format!("v.{name}"), &mut v)] {
                let t = get(&key)?;
                if t.dtype() != DType::F32 || t.elem_count() != self.m[i].len() {
                    return Err(AdamError::Mismatch(format!(
                        "`{key}`: {:?} of {} elements, expected f32 of {}",
                        t.dtype(),
                        t.elem_count(),
                        self.m[i].len()
                    )));
                }
                out.push(t.flatten_all()?.to_vec1::<f32>()?);
            }
        }
        self.m = m;
        self.v = v;
        self.step = step;
        Ok(())
    }
}

/// The fused in-place Adam update of one parameter tensor.
struct AdamOp<'a> {
    m: RefCell<&'a mut Vec<f32>>,
    v: RefCell<&'a mut Vec<f32>>,
    beta1: f32,
    beta2: f32,
    /// `lr / (1 - beta1^t)`.
    step_size: f32,
    /// `1 / sqrt(1 - beta2^t)`.
    inv_sqrt_bc2: f32,
    eps: f32,
}

/// The contiguous `f32` elements of a storage under a layout.
pub(crate) fn f32_slice<'a>(s: &'a CpuStorage, l: &Layout) -> candle_core::Result<&'a [f32]> {
    match (s, l.contiguous_offsets()) {
        (CpuStorage::F32(v), Some((a, b))) => Ok(&v[a..b]),
        _ => Err(candle_core::Error::Msg(
            "expected a contiguous f32 tensor".into(),
        )),
    }
}

/// The contiguous `f32` elements of a storage under a layout, mutably.
pub(crate) fn f32_slice_mut<'a>(
    s: &'a mut CpuStorage,
    l: &Layout,
) -> candle_core::Result<&'a mut [f32]> {
    match (s, l.contiguous_offsets()) {
        (CpuStorage::F32(v), Some((a, b))) => Ok(&mut v[a..b]),
        _ => Err(candle_core::Error::Msg(
            "expected a contiguous f32 tensor".into(),
        )),
    }
}

impl InplaceOp2 for AdamOp<'_> {
    fn name(&self) -> &'static str {
        "adam-step"
    }

    fn cpu_fwd(
        &self,
        s1: &mut CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<()> {
        let p = f32_slice_mut(s1, l1)?;
        let g = f32_slice(s2, l2)?;
        let mut m = self.m.borrow_mut();
        let mut v = self.v.borrow_mut();
        if p.len() != g.len() || p.len() != m.len() || p.len() != v.len() {
            return Err(candle_core::Error::Msg("adam: length mismatch".into()));
        }
        let (b1, b2) = (self.beta1, self.beta2);
        let (c1, c2) = (1.0 - b1, 1.0 - b2);
        let (inv_sqrt_bc2, eps, step_size) = (self.inv_sqrt_bc2, self.eps, self.step_size);
        let (m, v): (&mut [f32], &mut [f32]) = (&mut m[..], &mut v[..]);
        let kernel = |p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32]| {
            for (((p, &g), m), v) in p.iter_mut().zip(g).zip(m.iter_mut()).zip(v.iter_mut()) {
                *m = b1 * *m + c1 * g;
                *v = b2 * *v + c2 * g * g;
                let denom = v.sqrt() * inv_sqrt_bc2 + eps;
                *p -= step_size * *m / denom;
            }
        };
        // Elementwise, so two halves on the update's two threads give the same bits.
        if p.len() >= crate::td3::SPLIT_ELEMS {
            let h = p.len() / 2;
            let (p0, p1) = p.split_at_mut(h);
            let (g0, g1) = g.split_at(h);
            let (m0, m1) = m.split_at_mut(h);
            let (v0, v1) = v.split_at_mut(h);
            crate::td3::join2(|| kernel(p0, g0, m0, v0), || kernel(p1, g1, m1, v1));
        } else {
            kernel(p, g, m, v);
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_large_tensor_steps_as_its_pieces_do() {
        // 20,001 elements take the split path (two halves, on two threads at 2); the same
        // values as 21 small tensors take the plain one: the same bits after three steps.
        let _lock = crate::td3::TEST_THREADS
            .lock()
            .unwrap_or_else(|e| e.into_inner());
        let n = 20_001usize;
        let p0: Vec<f32> = (0..n)
            .map(|i| ((i * 37 % 101) as f32 - 50.0) / 25.0)
            .collect();
        let grads: Vec<Vec<f32>> = (0..3)
            .map(|s| {
                (0..n)
                    .map(|i| (((i + s) * 53 % 97) as f32 - 48.0) / 30.0)
                    .collect()
            })
            .collect();
        let cfg = AdamConfig::default();
        for threads in [1, 2] {
            crate::td3::set_update_threads(threads);
            let mut big = Adam::new(cfg, &[("w".into(), n)]);
            let p = Tensor::from_slice(&p0, n, &Device::Cpu).unwrap();
            let chunks: Vec<(usize, usize)> = (0..n)
                .step_by(1000)
                .map(|a| (a, (a + 1000).min(n)))
                .collect();
            let names: Vec<(String, usize)> = chunks
                .iter()
                .map(|&(a, b)| (format!("w{a}"), b - a))
                .collect();
            let mut small = Adam::new(cfg, &names);
            let pieces: Vec<Tensor> = chunks
                .iter()
                .map(|&(a, b)| Tensor::from_slice(&p0[a..b], b - a, &Device::Cpu).unwrap())
                .collect();
            for g in &grads {
                big.step(&[&p], &[Tensor::from_slice(g, n, &Device::Cpu).unwrap()])
                    .unwrap();
                let gs: Vec<Tensor> = chunks
                    .iter()
                    .map(|&(a, b)| Tensor::from_slice(&g[a..b], b - a, &Device::Cpu).unwrap())
                    .collect();
                small.step(&pieces.iter().collect::<Vec<_>>(), &gs).unwrap();
            }
            let want: Vec<u32> = pieces
                .iter()
                .flat_map(|t| t.to_vec1::<f32>().unwrap())
                .map(f32::to_bits)
                .collect();
            let got: Vec<u32> = p
                .to_vec1::<f32>()
                .unwrap()
                .into_iter()
                .map(f32::to_bits)
                .collect();
            assert_eq!(got, want, "{threads} threads");
        }
        crate::td3::set_update_threads(1);
    }

    #[test]
    fn adam_two_steps_match_hand_values() {
        // lr 0.1, betas (0.9, 0.999), eps 1e-8, p0 = 1.
        // Step 1, g = 0.5: m = 0.05, v = 0.00025, mhat = 0.5, vhat = 0.25,
        //   p = 1 - 0.1 * 0.5 / (0.5 + 1e-8) = 0.9.
        // Step 2, g = -1: m = 0.045 - 0.1 = -0.055, v = 0.00024975 + 0.001 = 0.00124975,
        //   bc1 = 0.19, bc2 = 0.001999, mhat = -0.2894737, vhat = 0.6251876, sqrt = 0.7906880,
        //   p = 0.9 + 0.1 * 0.2894737 / 0.7906880 = 0.9366104.
        let cfg = AdamConfig {
            lr: 0.1,
            ..AdamConfig::default()
        };
        let mut adam = Adam::new(cfg, &[("w".into(), 2)]);
        let p = Tensor::new(&[1.0f32, 1.0], &Device::Cpu).unwrap();
        let p = p.copy().unwrap();
        adam.step(&[&p], &[Tensor::new(&[0.5f32, 0.0], &Device::Cpu).unwrap()])
            .unwrap();
        let after1 = p.to_vec1::<f32>().unwrap();
        assert!((after1[0] - 0.9).abs() < 1e-6, "{after1:?}");
        assert_eq!(after1[1], 1.0); // zero gradient, zero moments: no move
        adam.step(
            &[&p],
            &[Tensor::new(&[-1.0f32, 0.0], &Device::Cpu).unwrap()],
        )
        .unwrap();
        let after2 = p.to_vec1::<f32>().unwrap();
        assert!((after2[0] - 0.936_610_4).abs() < 2e-6, "{after2:?}");
        assert_eq!(adam.steps(), 2);

        // The state round-trips, and a state of another shape is refused.
        let state = adam.state_tensors().unwrap();
        let mut other = Adam::new(cfg, &[("w".into(), 2)]);
        other.load_state(&state).unwrap();
        assert_eq!(other.steps(), 2);
        assert_eq!(other.m, adam.m);
        assert_eq!(other.v, adam.v);
        let mut wrong = Adam::new(cfg, &[("w".into(), 3)]);
        assert!(wrong.load_state(&state).is_err());
        let mut renamed = Adam::new(cfg, &[("u".into(), 2)]);
        assert!(renamed.load_state(&state).is_err());
        assert!(adam.step(&[&p], &[]).is_err());
    }
}
