//! Fused in-place kernels (bias + activation, activation gradients, soft updates), the
//! weighted MSE and the small helpers the update step uses.

use super::*;

/// Clamp of the rational tanh: beyond it tanh(x) rounds to +-1 in f32.
pub(crate) const TANH_CLAMP: f32 = 7.905_311;

/// tanh(x) as Eigen's rational 13/6 approximation (max error a few ulp in f32); unlike
/// libm's `tanhf` it vectorises, which matters at 2113 tanh per actor row.
#[inline(always)]
pub fn fast_tanh(x: f32) -> f32 {
    let x = x.clamp(-TANH_CLAMP, TANH_CLAMP);
    let x2 = x * x;
    let mut p = x2 * -2.760_768_5e-16 + 2.000_188e-13;
    p = x2 * p + -8.604_672e-11;
    p = x2 * p + 5.122_297e-8;
    p = x2 * p + 1.485_722_4e-5;
    p = x2 * p + 6.372_619_3e-4;
    p = x2 * p + 4.893_524_6e-3;
    p *= x;
    let mut q = x2 * 1.198_258_4e-6 + 1.185_347_1e-4;
    q = x2 * q + 2.268_434_7e-3;
    q = x2 * q + 4.893_525e-3;
    p / q
}

#[inline(always)]
pub(crate) fn apply_act(act: Act, v: &mut [f32]) {
    match act {
        Act::Linear => {}
        Act::Relu => v.iter_mut().for_each(|x| *x = x.max(0.0)),
        Act::Tanh => v.iter_mut().for_each(|x| *x = fast_tanh(*x)),
    }
}

/// `z = act(z + b)` in place, `z: [c, rows, out]`, `b: [c, out]`.
pub(crate) struct BiasAct(pub(crate) Act);

impl InplaceOp2 for BiasAct {
    fn name(&self) -> &'static str {
        "bias-act"
    }

    fn cpu_fwd(
        &self,
        s1: &mut CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<()> {
        let z = f32_slice_mut(s1, l1)?;
        let b = f32_slice(s2, l2)?;
        let out = *l1.dims().last().unwrap_or(&1);
        let c = l1.dims().first().copied().unwrap_or(1);
        if out == 0 || b.len() != c * out || z.len() % (c * out) != 0 {
            return Err(candle_core::Error::Msg("bias-act: shape mismatch".into()));
        }
        let rows_per_copy = z.len() / (c * out);
        let act = self.0;
        // Rows `first..` of all copies' rows, in place.
        let kernel = |z: &mut [f32], first: usize| {
            for (i, row) in z.chunks_exact_mut(out).enumerate() {
                let copy = (first + i) / rows_per_copy.max(1);
                let bc = &b[copy * out..(copy + 1) * out];
                row.iter_mut().zip(bc).for_each(|(x, &bb)| *x += bb);
                apply_act(act, row);
            }
        };
        // Row by row, so two halves on the update's two threads give the same bits.
        if z.len() >= SPLIT_ELEMS {
            let h = z.len() / out / 2;
            let (z0, z1) = z.split_at_mut(h * out);
            join2(|| kernel(z0, 0), || kernel(z1, h));
        } else {
            kernel(z, 0);
        }
        Ok(())
    }
}

/// `g *= act'(y)` in place (`y = act(z)` the layer output, same shape as `g: [n, B, out]`),
/// with the bias gradient `sum_B g` (`[n, out]`) taken in the same pass when `sums` is on.
pub(crate) fn mask_and_sum(
    g: &Tensor,
    y: Option<&Tensor>,
    act: Act,
    sums: bool,
) -> Result<Option<Tensor>> {
    if !sums && act == Act::Linear {
        return Ok(None);
    }
    let dims = g.dims();
    let (n, out) = (dims[0], dims[dims.len() - 1]);
    let op = ActGrad {
        act,
        sums: RefCell::new(if sums { vec![0.0; n * out] } else { Vec::new() }),
    };
    match y {
        Some(y) => g.inplace_op2(y, &op)?,
        None if act == Act::Linear => g.inplace_op1(&op)?,
        None => {
            return Err(Td3Error::Config(
                "activation gradient needs the output".into(),
            ))
        }
    }
    if sums {
        Ok(Some(Tensor::from_vec(
            op.sums.into_inner(),
            (n, out),
            &Device::Cpu,
        )?))
    } else {
        Ok(None)
    }
}

/// The kernel of [`mask_and_sum`].
pub(crate) struct ActGrad {
    pub(crate) act: Act,
    /// `[n, out]` column sums of the masked gradient, or empty when not wanted.
    pub(crate) sums: RefCell<Vec<f32>>,
}

impl ActGrad {
    pub(crate) fn run(
        &self,
        g: &mut [f32],
        y: Option<&[f32]>,
        l: &Layout,
    ) -> candle_core::Result<()> {
        let out = *l.dims().last().unwrap_or(&1);
        let n = l.dims().first().copied().unwrap_or(1);
        if out == 0 || !g.len().is_multiple_of(n * out) || y.is_some_and(|y| y.len() != g.len()) {
            return Err(candle_core::Error::Msg("act-grad: shape mismatch".into()));
        }
        match (self.act, y) {
            (Act::Linear, _) => {}
            (Act::Relu, Some(y)) => g
                .iter_mut()
                .zip(y)
                .for_each(|(g, &y)| *g = if y > 0.0 { *g } else { 0.0 }),
            (Act::Tanh, Some(y)) => g.iter_mut().zip(y).for_each(|(g, &y)| *g *= 1.0 - y * y),
            (_, None) => {
                return Err(candle_core::Error::Msg("act-grad: output missing".into()));
            }
        }
        let mut sums = self.sums.borrow_mut();
        if !sums.is_empty() {
            if sums.len() != n * out {
                return Err(candle_core::Error::Msg("act-grad: sums size".into()));
            }
            let per_copy = g.len() / n;
            for (gc, sc) in g.chunks_exact(per_copy).zip(sums.chunks_exact_mut(out)) {
                for row in gc.chunks_exact(out) {
                    sc.iter_mut().zip(row).for_each(|(s, &x)| *s += x);
                }
            }
        }
        Ok(())
    }
}

impl InplaceOp1 for ActGrad {
    fn name(&self) -> &'static str {
        "act-grad"
    }

    fn cpu_fwd(&self, s: &mut CpuStorage, l: &Layout) -> candle_core::Result<()> {
        self.run(f32_slice_mut(s, l)?, None, l)
    }
}

impl InplaceOp2 for ActGrad {
    fn name(&self) -> &'static str {
        "act-grad"
    }

    fn cpu_fwd(
        &self,
        s1: &mut CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<()> {
        self.run(f32_slice_mut(s1, l1)?, Some(f32_slice(s2, l2)?), l1)
    }
}

/// `target = tau * online + (1 - tau) * target` in place (CleanRL's formula).
pub(crate) struct SoftUpdate(pub(crate) f32);

impl InplaceOp2 for SoftUpdate {
    fn name(&self) -> &'static str {
        "soft-update"
    }

    fn cpu_fwd(
        &self,
        s1: &mut CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<()> {
        let t = f32_slice_mut(s1, l1)?;
        let o = f32_slice(s2, l2)?;
        if t.len() != o.len() {
            return Err(candle_core::Error::Msg(
                "soft-update: shape mismatch".into(),
            ));
        }
        let tau = self.0;
        let kernel = |t: &mut [f32], o: &[f32]| {
            t.iter_mut()
                .zip(o)
                .for_each(|(t, &o)| *t = tau * o + (1.0 - tau) * *t);
        };
        if t.len() >= SPLIT_ELEMS {
            let h = t.len() / 2;
            let (t0, t1) = t.split_at_mut(h);
            let (o0, o1) = o.split_at(h);
            join2(|| kernel(t0, o0), || kernel(t1, o1));
        } else {
            kernel(t, o);
        }
        Ok(())
    }
}

/// Copies a contiguous f32 tensor's elements into `out`.
pub(crate) fn read_f32(t: &Tensor, out: &mut Vec<f32>) -> Result<()> {
    let (s, l) = t.storage_and_layout();
    match &*s {
        Storage::Cpu(cpu) => {
            out.clear();
            out.extend_from_slice(f32_slice(cpu, l)?);
            Ok(())
        }
        _ => Err(Td3Error::Config("tensor not on the CPU".into())),
    }
}

/// `Err(Td3Error::Dim)` unless a buffer holds the `expected` number of values.
pub(crate) fn expect_len(what: &'static str, got: usize, expected: usize) -> Result<()> {
    if got == expected {
        Ok(())
    } else {
        Err(Td3Error::Dim {
            what,
            expected,
            got,
        })
    }
}

/// `w * mean_j |pi_j - t_j|^2` over `b` rows of `a` values (summed over a row) and its
/// gradient with respect to `pi`, `[1, b, a]`: the behaviour-cloning term.
pub(crate) fn weighted_mse(
    pi: &[f32],
    t: &[f32],
    b: usize,
    a: usize,
    w: f64,
) -> Result<(f64, Tensor)> {
    weighted_mse_per_sample(pi, t, b, a, w, &[])
}

/// [`weighted_mse`] with sample `j`'s term also scaled by `per_sample[j]` (empty: all 1).
pub(crate) fn weighted_mse_per_sample(
    pi: &[f32],
    t: &[f32],
    b: usize,
    a: usize,
    w: f64,
    per_sample: &[f32],
) -> Result<(f64, Tensor)> {
    let inv_b = 1.0 / b as f64;
    let mut loss = 0.0f64;
    let g: Vec<f32> = pi
        .iter()
        .zip(t)
        .enumerate()
        .map(|(i, (&p, &t))| {
            let wj = w * per_sample.get(i / a.max(1)).map_or(1.0, |&x| f64::from(x));
            let d = f64::from(p) - f64::from(t);
            loss += wj * d * d * inv_b;
            (2.0 * wj * d * inv_b) as f32
        })
        .collect();
    Ok((loss, Tensor::from_vec(g, (1, b, a), &Device::Cpu)?))
}

pub(crate) fn host(t: &Tensor) -> Result<Vec<f32>> {
    let mut v = Vec::new();
    if t.is_contiguous() {
        read_f32(t, &mut v)?;
    } else {
        read_f32(&t.contiguous()?, &mut v)?;
    }
    Ok(v)
}

/// One standard normal draw (the trainer's RNG is passed in for determinism).
pub fn gaussian(rng: &mut impl Rng) -> f64 {
    skydrop_sitl::scenario::normal_pair(rng).0
}
