//! The update's matmuls on two threads.
//!
//! Every critic matmul is `[2, m, k] x [2, k, n]`: two independent gemms. candle runs them one
//! after the other (its own threading splits each small gemm and was slower than one thread at
//! these sizes). [`pmm`] makes the same `gemm` calls candle makes, with the same strides and no
//! inner threading, and with two update threads runs the second copy on a helper thread while
//! the caller runs the first; a single copy (the actor, critic 1 in the actor's step) is split
//! into two halves of its rows instead. The elementwise kernels (Adam, the soft updates, bias +
//! activation) split their elements into two halves through the same [`join2`]. Each output
//! element is computed by the same code in the same order either way, so an update gives the
//! same bits at 1 and at 2 threads, and the same as candle's own matmul (checked in the tests
//! below and by a whole training run).
//!
//! The helper spins for a few hundred microseconds after each job before it parks: the next
//! matmul comes tens of microseconds later, and a parked thread's wake-up cost about as much
//! as the split saved (measured with a rayon pool: 1.3x on one pair matmul, 1.05x on an update).
//! A job the helper has not started by the time the caller finished its own half is taken
//! back and run by the caller: on a machine whose other core is busy the helper may wait a
//! whole time slice for the CPU. With one core kept busy (`yes > /dev/null`), 400 episodes of
//! small aiming (models/train/small-aiming-g99.toml) took 35.2 s at 2 threads against 10.8 s
//! at 1 before this, 14.8 s against 9.1 s after it (idle machine: 6.4-8.1 s at 2 threads, as
//! before); the same actor bits in all four.

use super::*;
use candle_core::{CustomOp2, Shape};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::OnceLock;

static THREADS: AtomicUsize = AtomicUsize::new(1);

/// Tests that set the update threads hold this, so that one does not undo another's setting.
#[cfg(test)]
pub(crate) static TEST_THREADS: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// Threads of the TD3 update: 1 runs everything on the caller's thread; 2 or more run the two
/// critics of the pair on two threads (more are not used). Results do not depend on it.
pub fn set_update_threads(n: usize) {
    THREADS.store(n.max(1), Ordering::Relaxed);
}

/// The threads [`set_update_threads`] set (default 1).
pub fn update_threads() -> usize {
    THREADS.load(Ordering::Relaxed)
}

/// The helper thread: it spins for a while after each job, so that the next critic matmul
/// (tens of microseconds later) starts at once instead of after a wake-up, then parks.
struct Helper {
    /// The posted job (lifetime erased; [`join2`] waits for it before returning).
    job: std::sync::Mutex<Option<Job>>,
    /// IDLE, POSTED, RUNNING, DONE or FAILED.
    state: std::sync::atomic::AtomicU8,
    /// The helper is parked (or about to be): a poster must unpark it.
    parked: std::sync::atomic::AtomicBool,
    thread: OnceLock<std::thread::Thread>,
    /// One caller at a time (tests run several updates at once; the others go sequential).
    busy: std::sync::Mutex<()>,
}

/// A posted closure, its lifetime erased.
struct Job(*mut (dyn FnMut() + Send));
// SAFETY: the closure is Send; the pointer is only dereferenced by the helper while the
// poster waits in `join2`.
unsafe impl Send for Job {}

const IDLE: u8 = 0;
const POSTED: u8 = 1;
const DONE: u8 = 2;
const FAILED: u8 = 3;
/// Taken by the helper, or by the poster itself when the helper had not started it.
const RUNNING: u8 = 4;
/// How long the helper spins for the next job before it parks.
const SPIN: std::time::Duration = std::time::Duration::from_micros(300);

fn helper() -> Option<&'static Helper> {
    static HELPER: OnceLock<Option<&'static Helper>> = OnceLock::new();
    *HELPER.get_or_init(|| {
        let h: &'static Helper = Box::leak(Box::new(Helper {
            job: std::sync::Mutex::new(None),
            state: std::sync::atomic::AtomicU8::new(IDLE),
            parked: std::sync::atomic::AtomicBool::new(false),
            thread: OnceLock::new(),
            busy: std::sync::Mutex::new(()),
        }));
        let t = std::thread::Builder::new()
            .name("skydrop-critic-2".into())
            .spawn(move || helper_loop(h))
            .ok()?;
        let _ = h.thread.set(t.thread().clone());
        Some(h)
    })
}

fn helper_loop(h: &'static Helper) {
    loop {
        let t0 = std::time::Instant::now();
        let mut n = 0u32;
        while h.state.load(Ordering::Acquire) != POSTED {
            n = n.wrapping_add(1);
            if n.is_multiple_of(256) && t0.elapsed() > SPIN {
                h.parked.store(true, Ordering::SeqCst);
                if h.state.load(Ordering::SeqCst) != POSTED {
                    std::thread::park();
                }
                h.parked.store(false, Ordering::SeqCst);
            } else {
                std::hint::spin_loop();
            }
        }
        if h.state
            .compare_exchange(POSTED, RUNNING, Ordering::AcqRel, Ordering::Acquire)
            .is_err()
        {
            continue; // the poster ran it itself
        }
        h.state.store(run_posted(h), Ordering::Release);
    }
}

/// Runs the posted job (the caller won the POSTED -> RUNNING exchange): DONE, or FAILED if
/// it panicked.
fn run_posted(h: &Helper) -> u8 {
    let job = h.job.lock().ok().and_then(|mut j| j.take());
    let ok = job.is_some_and(|Job(f)| {
        // SAFETY: the poster keeps the closure alive until it sees DONE or FAILED, and only
        // the winner of the exchange to RUNNING dereferences it.
        let f = unsafe { &mut *f };
        std::panic::catch_unwind(std::panic::AssertUnwindSafe(f)).is_ok()
    });
    if ok {
        DONE
    } else {
        FAILED
    }
}

/// Runs `a` and `b`; with two update threads `b` runs on the helper meanwhile.
pub(crate) fn join2<A, B>(a: A, b: B)
where
    A: FnOnce() + Send,
    B: FnOnce() + Send,
{
    let Some(h) = (update_threads() >= 2).then(helper).flatten() else {
        a();
        b();
        return;
    };
    let Ok(_guard) = h.busy.try_lock() else {
        a();
        b();
        return;
    };
    let mut b = Some(b);
    let mut call = move || {
        if let Some(b) = b.take() {
            b()
        }
    };
    let f: &mut (dyn FnMut() + Send + '_) = &mut call;
    // SAFETY: only the lifetime is erased; this function does not return (nor unwind) before
    // the helper reports DONE or FAILED, so `call` outlives every use of the pointer.
    let f: *mut (dyn FnMut() + Send + 'static) = unsafe { std::mem::transmute(f) };
    if let Ok(mut j) = h.job.lock() {
        *j = Some(Job(f));
    }
    h.state.store(POSTED, Ordering::SeqCst);
    if h.parked.load(Ordering::SeqCst) {
        if let Some(t) = h.thread.get() {
            t.unpark();
        }
    }
    let ra = std::panic::catch_unwind(std::panic::AssertUnwindSafe(a));
    // A helper that has not started `b` yet (descheduled on a busy machine, or still waking
    // up) loses it: the poster runs it itself rather than wait for a time slice. Either way
    // `b` is the same computation, so the bits do not depend on who ran it.
    let mut st = if h
        .state
        .compare_exchange(POSTED, RUNNING, Ordering::AcqRel, Ordering::Acquire)
        .is_ok()
    {
        run_posted(h)
    } else {
        h.state.load(Ordering::Acquire)
    };
    while st == RUNNING {
        std::hint::spin_loop();
        st = h.state.load(Ordering::Acquire);
    }
    h.state.store(IDLE, Ordering::Release);
    if let Err(p) = ra {
        std::panic::resume_unwind(p);
    }
    assert!(st == DONE, "the critic helper thread's job panicked");
}

/// Elementwise kernels (Adam, soft updates, bias + activation) split their elements over the
/// two threads from this many (below it the hand-over costs about what the split saves).
pub(crate) const SPLIT_ELEMS: usize = 8192;

/// A single copy's rows are split over the two threads only from this many per half.
const MIN_ROWS: usize = 32;

/// `[c, m, k] x [c, k, n] -> [c, m, n]` for any strides, one gemm per copy (see the module).
struct PairMatmul;

/// One copy's gemm: `dst[m, n] = a[m, k] b[k, n]` with the operands' (row, column) strides.
/// `dst` may be uninitialised: gemm only writes it (no `read_dst`), and `k == 0` zeroes it.
///
/// # Safety
/// `dst` is valid for writes of m * n elements, written row-major, and no one else touches
/// them during the call; every (row, column) the strides reach lies inside `a` and `b`.
#[allow(clippy::too_many_arguments)]
unsafe fn gemm_one(
    dst: *mut f32,
    a: &[f32],
    (a_rs, a_cs): (usize, usize),
    b: &[f32],
    (b_rs, b_cs): (usize, usize),
    m: usize,
    n: usize,
    k: usize,
) {
    if k == 0 {
        // SAFETY: the caller's contract (m * n writable elements).
        unsafe { std::ptr::write_bytes(dst, 0, m * n) };
        return;
    }
    // SAFETY: the caller's contract, as above.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst,
            1,
            n as isize,
            false,
            a.as_ptr(),
            a_cs as isize,
            a_rs as isize,
            b.as_ptr(),
            b_cs as isize,
            b_rs as isize,
            0.0f32,
            1.0f32,
            false,
            false,
            false,
            gemm::Parallelism::None,
        )
    }
}

/// A destination pointer handed to the other thread (each thread writes its own rows).
#[derive(Clone, Copy)]
struct Dst(*mut f32);
// SAFETY: the two threads write disjoint ranges, and `join2` returns only after both finished.
unsafe impl Send for Dst {}
unsafe impl Sync for Dst {}

impl Dst {
    /// The pointer (a method, so that a closure captures the whole `Dst`, which is Send).
    fn ptr(self) -> *mut f32 {
        self.0
    }
}

/// The last element index `dims` / `strides` reach (from the start offset), +1.
fn reach(dims: &[usize], strides: &[usize]) -> usize {
    if dims.contains(&0) {
        return 0;
    }
    1 + dims
        .iter()
        .zip(strides)
        .map(|(d, s)| (d - 1) * s)
        .sum::<usize>()
}

impl CustomOp2 for PairMatmul {
    fn name(&self) -> &'static str {
        "pair-matmul"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (CpuStorage::F32(a), CpuStorage::F32(b)) = (s1, s2) else {
            return Err(candle_core::Error::Msg("pair-matmul: f32 only".into()));
        };
        let (da, db) = (l1.dims(), l2.dims());
        if da.len() != 3 || db.len() != 3 || da[0] != db[0] || da[2] != db[1] {
            return Err(candle_core::Error::Msg(format!(
                "pair-matmul: shapes {da:?} x {db:?}"
            )));
        }
        let (c, m, k, n) = (da[0], da[1], da[2], db[2]);
        let (sa, sb) = (l1.stride(), l2.stride());
        let a = &a[l1.start_offset()..];
        let b = &b[l2.start_offset()..];
        if reach(da, sa) > a.len() || reach(db, sb) > b.len() {
            return Err(candle_core::Error::Msg(
                "pair-matmul: a layout reaches past its storage".into(),
            ));
        }
        // Not zeroed: every element is written by exactly one gemm below (zeroing it first cost
        // 2.3 % of an update's profile, and the update got 5 % faster without it).
        let len = c * m * n;
        let mut dst: Vec<f32> = Vec::with_capacity(len);
        let out = Dst(dst.spare_capacity_mut().as_mut_ptr().cast::<f32>());
        // SAFETY (all the gemm_one calls below): `out` has room for c * m * n elements; each
        // call writes its own m * n (or half-row) block, the blocks are disjoint and cover all
        // of it, and the strides were checked against the storage above.
        if m * n > 0 {
            let copy = |i: usize, d: Dst| {
                let ai = &a[(i * sa[0]).min(a.len())..];
                let bi = &b[(i * sb[0]).min(b.len())..];
                unsafe { gemm_one(d.ptr(), ai, (sa[1], sa[2]), bi, (sb[1], sb[2]), m, n, k) };
            };
            if c == 2 {
                let d1 = Dst(unsafe { out.ptr().add(m * n) });
                join2(|| copy(0, out), || copy(1, d1));
            } else if c == 1 && m >= 2 * MIN_ROWS {
                // One copy (the actor, or critic 1 in the actor's step): two halves of its rows.
                let h = m / 2;
                let d1 = Dst(unsafe { out.ptr().add(h * n) });
                let a1 = &a[(h * sa[1]).min(a.len())..];
                join2(
                    || unsafe {
                        gemm_one(out.ptr(), a, (sa[1], sa[2]), b, (sb[1], sb[2]), h, n, k)
                    },
                    || unsafe {
                        gemm_one(d1.ptr(), a1, (sa[1], sa[2]), b, (sb[1], sb[2]), m - h, n, k)
                    },
                );
            } else {
                for i in 0..c {
                    copy(i, Dst(unsafe { out.ptr().add(i * m * n) }));
                }
            }
        }
        // SAFETY: every one of the `len` elements was written above (len is 0 if m * n is).
        unsafe { dst.set_len(len) };
        Ok((CpuStorage::F32(dst), Shape::from((c, m, n))))
    }
}

/// `a x b` for `[c, m, k]` and `[c, k, n]` tensors: the pair's two gemms on two threads when
/// the update has them; any other shape goes to candle's matmul.
pub(crate) fn pmm(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    if a.rank() == 3 && b.rank() == 3 && a.dims()[0] <= 2 && a.dtype() == DType::F32 {
        Ok(a.apply_op2_no_bwd(b, &PairMatmul)?)
    } else {
        Ok(a.matmul(b)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pair_matmul_is_candles_matmul_to_the_bit_at_one_and_two_threads() {
        let _lock = TEST_THREADS.lock().unwrap_or_else(|e| e.into_inner());
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut t = |d: &[usize]| {
            let v: Vec<f32> = (0..d.iter().product::<usize>())
                .map(|_| rng.random_range(-1.0f32..1.0))
                .collect();
            Tensor::from_vec(v, d, &Device::Cpu).expect("tensor")
        };
        // x W^T (a transposed view), g^T h (a transposed lhs), g W, and the n = 1 output layer.
        let x = t(&[2, 128, 64]);
        let w = t(&[2, 96, 64]);
        let g = t(&[2, 128, 96]);
        let wo = t(&[2, 1, 96]);
        let cases: Vec<(Tensor, Tensor)> = vec![
            (x.clone(), w.t().expect("t")),
            (g.t().expect("t"), x.clone()),
            (g.clone(), w.clone()),
            (g.clone(), wo.t().expect("t")),
            (x.narrow(2, 8, 40).expect("narrow"), t(&[2, 40, 7])),
            // One copy, split by rows: the actor's layers and critic 1 alone (odd rows too).
            (
                x.narrow(0, 0, 1).expect("n"),
                w.narrow(0, 0, 1).expect("n").t().expect("t"),
            ),
            (
                g.narrow(0, 0, 1).expect("n").t().expect("t"),
                x.narrow(0, 0, 1).expect("n"),
            ),
            (t(&[1, 127, 33]), t(&[1, 33, 5])),
            (t(&[1, 3, 33]), t(&[1, 33, 5])),
            // Table 2/3 widths (k = 256) and a deeper reduction (k = 1024, several k blocks).
            (t(&[1, 128, 256]), t(&[1, 256, 256])),
            (t(&[2, 128, 256]), t(&[2, 256, 256])),
            (t(&[1, 256, 1024]), t(&[1, 1024, 64])),
        ];
        for threads in [1, 2] {
            set_update_threads(threads);
            for (a, b) in &cases {
                let want = a.matmul(b).expect("candle");
                let got = pmm(a, b).expect("pair");
                assert_eq!(got.dims(), want.dims());
                let (w, g) = (host(&want).expect("w"), host(&got).expect("g"));
                assert!(
                    w.iter().zip(&g).all(|(p, q)| p.to_bits() == q.to_bits()),
                    "pair matmul differs from candle's at {threads} threads: {:?} x {:?}",
                    a.dims(),
                    b.dims()
                );
            }
        }
        set_update_threads(1);
        // Shapes that are not a pair are refused, not misread.
        let bad = t(&[2, 3, 4]).apply_op2_no_bwd(&t(&[2, 5, 6]), &PairMatmul);
        assert!(bad.is_err());
    }
}
