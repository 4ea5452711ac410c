//! Batch-1 inference: a plain f32 MLP with AVX2/FMA dispatch at run time (a decision costs
//! microseconds), checked against the candle path to 1e-5.

use super::*;

/// Output rows per packed block of [`ActorF32`]: 4 AVX registers of 8 lanes.
pub(crate) const BLK: usize = 32;

/// One layer of [`ActorF32`] in a streaming-friendly layout.
#[derive(Debug, Clone, Default)]
pub(crate) struct DenseF32 {
    /// Output width.
    pub(crate) out: usize,
    /// Input width.
    pub(crate) inp: usize,
    /// Rows `0 .. out / BLK * BLK` as `[out / BLK][inp][BLK]`: one sequential pass over
    /// memory per layer (the guidance actor's 1.9 MB do not fit in L2, so the kernel streams
    /// them from L3 and the hardware prefetcher needs a single stream).
    pub(crate) packed: Vec<f32>,
    /// The remaining `out % BLK` rows, row-major `[rest][inp]`.
    pub(crate) rest: Vec<f32>,
    /// `[out]` biases.
    pub(crate) bias: Vec<f32>,
    /// Activation after the layer (the candle layer's).
    pub(crate) act: Act,
}

impl DenseF32 {
    pub(crate) fn refresh(&mut self, layer: &Layer, scratch: &mut Vec<f32>) -> Result<()> {
        let d = layer.w.dims();
        let (out, inp) = (d[1], d[2]);
        read_f32(&layer.w, scratch)?;
        read_f32(&layer.b, &mut self.bias)?;
        let nblk = out / BLK;
        self.out = out;
        self.inp = inp;
        self.act = layer.act;
        self.packed.clear();
        self.packed.resize(nblk * inp * BLK, 0.0);
        for blk in 0..nblk {
            for r in 0..BLK {
                let row = &scratch[(blk * BLK + r) * inp..(blk * BLK + r + 1) * inp];
                for (i, &v) in row.iter().enumerate() {
                    self.packed[(blk * inp + i) * BLK + r] = v;
                }
            }
        }
        self.rest.clear();
        self.rest
            .extend_from_slice(&scratch[nblk * BLK * inp..out * inp]);
        Ok(())
    }

    /// `y = act(W x + b)`.
    pub(crate) fn forward(&self, x: &[f32], y: &mut [f32]) {
        let nblk = self.out / BLK;
        let (yb, yr) = y.split_at_mut(nblk * BLK);
        #[cfg(target_arch = "x86_64")]
        let done = if std::arch::is_x86_feature_detected!("avx2")
            && std::arch::is_x86_feature_detected!("fma")
        {
            // SAFETY: the CPU has the features the kernel is compiled for; the kernel only
            // reads `packed` within `nblk * inp * BLK` and `x` within `inp` (checked there).
            unsafe { packed_avx2(&self.packed, self.inp, x, yb) };
            true
        } else {
            false
        };
        #[cfg(not(target_arch = "x86_64"))]
        let done = false;
        if !done {
            packed_portable(&self.packed, self.inp, x, yb);
        }
        for (yj, row) in yr.iter_mut().zip(self.rest.chunks_exact(self.inp)) {
            *yj = row.iter().zip(x).map(|(w, x)| w * x).sum();
        }
        for (yj, b) in y.iter_mut().zip(&self.bias) {
            *yj += b;
        }
        apply_act(self.act, y);
    }
}

/// `y[blk * BLK + r] = sum_i packed[blk][i][r] * x[i]`, plain Rust (vectorised by LLVM).
pub(crate) fn packed_portable(packed: &[f32], inp: usize, x: &[f32], y: &mut [f32]) {
    for (yblk, wblk) in y.chunks_exact_mut(BLK).zip(packed.chunks_exact(inp * BLK)) {
        let mut acc = [0.0f32; BLK];
        for (wi, &xi) in wblk.chunks_exact(BLK).zip(x) {
            for (a, &w) in acc.iter_mut().zip(wi) {
                *a += w * xi;
            }
        }
        yblk.copy_from_slice(&acc);
    }
}

/// [`packed_portable`] with AVX2 FMA: 8 accumulators (two interleaved input rows of 4
/// registers) hide the FMA latency; the weights are read once, sequentially.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn packed_avx2(packed: &[f32], inp: usize, x: &[f32], y: &mut [f32]) {
    use std::arch::x86_64::*;
    let nblk = y.len() / BLK;
    if x.len() < inp || packed.len() < nblk * inp * BLK {
        return packed_portable(packed, inp, x, y);
    }
    for blk in 0..nblk {
        let base = packed.as_ptr().add(blk * inp * BLK);
        let mut a = [_mm256_setzero_ps(); 4];
        let mut c = [_mm256_setzero_ps(); 4];
        let mut i = 0;
        while i + 2 <= inp {
            let x0 = _mm256_set1_ps(*x.get_unchecked(i));
            let x1 = _mm256_set1_ps(*x.get_unchecked(i + 1));
            let p0 = base.add(i * BLK);
            let p1 = base.add((i + 1) * BLK);
            for (k, (ak, ck)) in a.iter_mut().zip(c.iter_mut()).enumerate() {
                *ak = _mm256_fmadd_ps(_mm256_loadu_ps(p0.add(8 * k)), x0, *ak);
                *ck = _mm256_fmadd_ps(_mm256_loadu_ps(p1.add(8 * k)), x1, *ck);
            }
            i += 2;
        }
        if i < inp {
            let x0 = _mm256_set1_ps(*x.get_unchecked(i));
            let p0 = base.add(i * BLK);
            for (k, ak) in a.iter_mut().enumerate() {
                *ak = _mm256_fmadd_ps(_mm256_loadu_ps(p0.add(8 * k)), x0, *ak);
            }
        }
        let out = y.as_mut_ptr().add(blk * BLK);
        for (k, (ak, ck)) in a.iter().zip(&c).enumerate() {
            _mm256_storeu_ps(out.add(8 * k), _mm256_add_ps(*ak, *ck));
        }
    }
}

/// The actor as plain f32 arrays for batch-1 decisions (no tensor allocation, AVX2/FMA when
/// the CPU has them). Same layers and activations as the candle actor.
#[derive(Debug, Clone, Default)]
pub struct ActorF32 {
    /// The layers, input first.
    pub(crate) layers: Vec<DenseF32>,
    /// Widest layer, for the scratch buffers.
    pub(crate) max_width: usize,
}

impl ActorF32 {
    pub(crate) fn from_net(net: &Net) -> Result<Self> {
        let mut a = ActorF32::default();
        a.refresh(net)?;
        Ok(a)
    }

    pub(crate) fn refresh(&mut self, net: &Net) -> Result<()> {
        self.layers.resize_with(net.layers.len(), Default::default);
        self.max_width = 0;
        let mut scratch = Vec::new();
        for (dst, l) in self.layers.iter_mut().zip(&net.layers) {
            dst.refresh(l, &mut scratch)?;
            self.max_width = self.max_width.max(dst.out).max(dst.inp);
        }
        Ok(())
    }

    /// Input length.
    pub fn obs_dim(&self) -> usize {
        self.layers.first().map_or(0, |l| l.inp)
    }

    /// Output length.
    pub fn action_dim(&self) -> usize {
        self.layers.last().map_or(0, |l| l.out)
    }

    /// `pi(obs)` in [-1, 1].
    pub fn forward(&self, obs: &[f32]) -> Result<Vec<f32>> {
        expect_len("observation", obs.len(), self.obs_dim())?;
        let mut a = vec![0.0f32; self.max_width];
        let mut b = vec![0.0f32; self.max_width];
        a[..obs.len()].copy_from_slice(obs);
        let mut n = obs.len();
        for layer in &self.layers {
            layer.forward(&a[..n], &mut b[..layer.out]);
            std::mem::swap(&mut a, &mut b);
            n = layer.out;
        }
        a.truncate(n);
        Ok(a)
    }
}
