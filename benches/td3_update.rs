//! One PER-TD3 training step with the Table 2/3 guidance networks (obs 11, action 1,
//! 8 hidden layers), batch 128, from a filled 100k-transition PER buffer: sample +
//! update + priority update, the way the trainer runs it.
//!
//! `cargo bench --bench td3_update` runs itself once per thread count (1 and 2) as a child
//! process (`skydrop::td3::set_update_threads(N)`, as `skydrop train --threads N`: with 2 the
//! two critics of the pair run on two threads; candle's own threading stays at 1, as in
//! `train`), and prints medians over repetitions:
//! - amortised: the mean over a multiple of `policy_delay` (10) updates, actor every 10th;
//! - actor every update (`policy_delay = 1`);
//! - the batch-1 actor forward through candle and through the f32 path.
//!
//! `--threads N` runs only that thread count in this process (the caller sets the env).
//! Compare with `benches/td3_update_torch.py` (the same step in PyTorch).

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use skydrop::per::{Batch, PrioritizedReplay};
use skydrop::td3::{NetShape, Td3, Td3Config};
use std::process::Command;
use std::time::Instant;

const OBS: usize = 11;
const ACT: usize = 1;
const REPS: usize = 7;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

fn filled_buffer(cfg: &Td3Config, rng: &mut ChaCha8Rng) -> PrioritizedReplay {
    let mut buf = PrioritizedReplay::new(cfg.buffer_size, OBS, ACT, cfg.per_alpha)
        .unwrap_or_else(|e| panic!("buffer: {e}"));
    let mut obs = [0.0f32; OBS];
    let mut next = [0.0f32; OBS];
    for i in 0..cfg.buffer_size {
        obs.iter_mut()
            .for_each(|x| *x = rng.random_range(-1.0..1.0));
        next.iter_mut()
            .for_each(|x| *x = rng.random_range(-1.0..1.0));
        let a = [rng.random_range(-1.0f32..1.0)];
        let r = rng.random_range(-0.01f32..0.01);
        buf.push(&obs, &a, r, &next, i % 1000 == 999)
            .unwrap_or_else(|e| panic!("push: {e}"));
    }
    buf
}

/// Median over `REPS` of the mean ms per training step over `per_rep` steps.
fn time_steps(td3: &mut Td3, buf: &mut PrioritizedReplay, per_rep: usize, seed: u64) -> f64 {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut batch = Batch::default();
    let k = td3.config().batch_size;
    let mut step = |td3: &mut Td3, buf: &mut PrioritizedReplay, rng: &mut ChaCha8Rng| {
        buf.sample_into(k, 0.4, rng, &mut batch)
            .unwrap_or_else(|e| panic!("sample: {e}"));
        let stats = td3
            .update(&batch, rng)
            .unwrap_or_else(|e| panic!("update: {e}"));
        buf.update_priorities(&batch.indices, &stats.td_abs)
            .unwrap_or_else(|e| panic!("priorities: {e}"));
    };
    for _ in 0..per_rep {
        step(td3, buf, &mut rng); // warm-up: allocator, caches, rayon pool
    }
    let mut reps = Vec::with_capacity(REPS);
    for _ in 0..REPS {
        let t = Instant::now();
        for _ in 0..per_rep {
            step(td3, buf, &mut rng);
        }
        reps.push(t.elapsed().as_secs_f64() * 1e3 / per_rep as f64);
    }
    median(reps)
}

/// Median over `REPS` of the mean µs per call over `n` calls.
fn time_us(n: usize, mut f: impl FnMut()) -> f64 {
    for _ in 0..n {
        f();
    }
    let mut reps = Vec::with_capacity(REPS);
    for _ in 0..REPS {
        let t = Instant::now();
        for _ in 0..n {
            f();
        }
        reps.push(t.elapsed().as_secs_f64() * 1e6 / n as f64);
    }
    median(reps)
}

fn run(threads: usize) {
    skydrop::td3::set_update_threads(threads);
    let cfg = Td3Config::paper();
    let shape = NetShape::new(&cfg, OBS, ACT);
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let mut buf = filled_buffer(&cfg, &mut rng);

    let mut td3 = Td3::new(cfg.clone(), shape.clone(), 1).unwrap_or_else(|e| panic!("{e}"));
    let per_rep = 5 * cfg.policy_delay as usize; // a multiple of N_delayed
    let amortised = time_steps(&mut td3, &mut buf, per_rep, 2);

    let every = Td3Config {
        policy_delay: 1,
        ..cfg.clone()
    };
    let mut td3e = Td3::new(every, shape, 1).unwrap_or_else(|e| panic!("{e}"));
    let actor_every = time_steps(&mut td3e, &mut buf, 20, 3);

    let obs: Vec<f32> = (0..OBS).map(|i| (i as f32 * 0.37).sin()).collect();
    let mut sink = 0.0f32;
    let candle_us = time_us(2000, || {
        sink += td3.act_batch(&obs, 1).map_or(0.0, |a| a[0]);
    });
    let f32_us = time_us(20000, || {
        sink += td3.act(&obs).map_or(0.0, |a| a[0]);
    });
    println!(
        "RESULT threads={threads} amortised_ms={amortised:.2} actor_every_ms={actor_every:.2} \
         act_candle_us={candle_us:.1} act_f32_us={f32_us:.1} (sink {sink:.3})"
    );
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    if let Some(i) = args.iter().position(|a| a == "--threads") {
        let n = args
            .get(i + 1)
            .and_then(|s| s.parse().ok())
            .unwrap_or_else(|| panic!("--threads needs a number"));
        run(n);
        return;
    }
    let exe = std::env::current_exe().unwrap_or_else(|e| panic!("current exe: {e}"));
    println!(
        "td3_update: guidance nets (obs {OBS}, action {ACT}, H = 8), batch 128, \
         PER buffer 100000; medians of {REPS} repetitions"
    );
    println!("| threads | amortised ms/update (actor every 10th) | actor every update ms | actor fwd batch 1 candle µs | f32 path µs |");
    println!("|---|---|---|---|---|");
    for threads in [1usize, 2] {
        let out = Command::new(&exe)
            .args(["--threads", &threads.to_string()])
            // candle's own matmul threading stays off (slower at these sizes, as `train` runs
            // it); the update's threads are skydrop's: the two critics on two threads.
            .env("RAYON_NUM_THREADS", "1")
            .env("CANDLE_NUM_THREADS", "1")
            .output()
            .unwrap_or_else(|e| panic!("spawn: {e}"));
        let text = String::from_utf8_lossy(&out.stdout);
        let Some(line) = text.lines().find(|l| l.starts_with("RESULT")) else {
            eprintln!("{}", String::from_utf8_lossy(&out.stderr));
            panic!("child for {threads} threads failed");
        };
        let field = |k: &str| {
            line.split_whitespace()
                .find_map(|kv| kv.strip_prefix(k))
                .unwrap_or("?")
                .to_string()
        };
        println!(
            "| {threads} | {} | {} | {} | {} |",
            field("amortised_ms="),
            field("actor_every_ms="),
            field("act_candle_us="),
            field("act_f32_us=")
        );
    }
}
