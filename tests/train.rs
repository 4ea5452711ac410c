//! `skydrop train` / `eval` / `plot` as a user runs them: the real loop on tiny networks,
//! checkpoints, exact resume (also after `kill -9`), clear errors for bad configs and
//! corrupt checkpoints, and the evaluation of the trained actor.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::{Duration, Instant};

fn skydrop() -> Command {
    Command::new(env!("CARGO_BIN_EXE_skydrop"))
}

/// Tiny networks and warm-up so that a run of a few hundred steps learns for real.
const TINY: &str = include_str!("fixtures/tiny_train.toml");

fn write_cfg(dir: &Path, text: &str) -> PathBuf {
    let p = dir.join("cfg.toml");
    std::fs::write(&p, text).expect("write cfg");
    p
}

fn ok(o: &Output) {
    assert_eq!(
        o.status.code(),
        Some(0),
        "stdout:\n{}\nstderr:\n{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
}

fn train(args: &[&str]) -> Output {
    skydrop().arg("train").args(args).output().expect("runs")
}

fn p(x: &Path) -> &str {
    x.to_str().expect("utf-8 path")
}

/// metrics.csv rows without the timing columns (SPS, wall_s), which differ between runs.
fn rows(run: &Path) -> Vec<Vec<String>> {
    let t = std::fs::read_to_string(run.join("metrics.csv")).expect("metrics.csv");
    let mut lines = t.lines();
    assert_eq!(
        lines.next(),
        Some("global_step,episode,charts/episodic_return,charts/episodic_length,charts/success_rate_100,charts/SPS,losses/qf1_loss,losses/qf2_loss,losses/actor_loss,losses/qf1_values,wall_s")
    );
    lines
        .map(|l| {
            let c: Vec<String> = l.split(',').map(String::from).collect();
            assert_eq!(c.len(), 11, "{l}");
            c.iter()
                .enumerate()
                .filter(|(i, _)| *i != 5 && *i != 10)
                .map(|(_, s)| s.clone())
                .collect()
        })
        .collect()
}

fn check_continuity(r: &[Vec<String>]) {
    let mut last_step = 0u64;
    for (i, row) in r.iter().enumerate() {
        assert_eq!(
            row[1].parse::<u64>().expect("episode"),
            i as u64 + 1,
            "episodes must be 1, 2, ... without duplicates"
        );
        let step: u64 = row[0].parse().expect("global_step");
        let len: u64 = row[3].parse().expect("length");
        assert_eq!(step, last_step + len, "global_step continues: row {row:?}");
        last_step = step;
    }
}

#[test]
fn smoke_train_checkpoint_resume_exactly_then_eval_and_plot() {
    let d = tempfile::tempdir().expect("tmp");
    let cfg = write_cfg(d.path(), TINY);
    let (a, b) = (d.path().join("a"), d.path().join("b"));
    // Uninterrupted 8 episodes, and 4 + resume to 8: the same run.
    ok(&train(&[
        "--config",
        p(&cfg),
        "--episodes",
        "8",
        "--out",
        p(&a),
    ]));
    ok(&train(&[
        "--config",
        p(&cfg),
        "--episodes",
        "4",
        "--out",
        p(&b),
    ]));
    assert_eq!(rows(&b).len(), 4);
    ok(&train(&["--resume", p(&b), "--episodes", "8"]));
    let (ra, rb) = (rows(&a), rows(&b));
    assert_eq!(ra.len(), 8);
    check_continuity(&rb);
    assert_eq!(
        ra, rb,
        "a resumed run continues exactly as the uninterrupted one"
    );
    let steps: u64 = ra[7][0].parse().expect("steps");
    assert!(steps >= 100, "the run really stepped: {steps}");
    assert!(
        !ra[7][5].is_empty() && !ra[7][7].is_empty(),
        "learning started: {:?}",
        ra[7]
    );
    // Resuming to a total already reached appends nothing and exits 0.
    ok(&train(&["--resume", p(&b), "--episodes", "8"]));
    assert_eq!(rows(&b), rb);
    // Files of a finished run.
    let cfg_text = std::fs::read_to_string(b.join("config.toml")).expect("config.toml");
    assert!(
        cfg_text.contains("episodes = 8") && cfg_text.contains("batch_size = 16"),
        "{cfg_text}"
    );
    let card: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(b.join("actor.json")).expect("card"))
            .expect("json");
    for k in [
        "task",
        "preset",
        "obs",
        "action",
        "actor_layers",
        "activation",
        "reward",
        "hp",
        "training",
    ] {
        assert!(card.get(k).is_some(), "card lacks {k}");
    }
    assert_eq!(card["actor_layers"], serde_json::json!([7, 8, 16, 1]));
    assert_eq!(card["action"]["name"], "n_z");
    for k in [
        "command",
        "seed",
        "env_steps",
        "updates",
        "wall_time_s",
        "machine",
    ] {
        assert!(card["training"].get(k).is_some(), "card.training lacks {k}");
    }
    assert_eq!(card["training"]["env_steps"].as_u64(), Some(steps));

    // Evaluate the trained actor.
    let (json, out) = (d.path().join("eval.json"), d.path().join("ev"));
    let o = skydrop()
        .args([
            "eval",
            "--task",
            "aiming",
            "--preset",
            "small",
            "--model",
            p(&b.join("actor.safetensors")),
            "--episodes",
            "6",
            "--seed-base",
            "7000000",
            "--json",
            p(&json),
            "--out",
            p(&out),
        ])
        .output()
        .expect("runs");
    ok(&o);
    let s: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).expect("json")).expect("json");
    for k in [
        "task",
        "preset",
        "policy",
        "model",
        "model_sha256",
        "episodes",
        "seed_base",
        "success_rate",
        "success_ci95",
        "failures",
        "flight_time_s",
        "predicted_impact_error_m",
    ] {
        assert!(s.get(k).is_some(), "eval json lacks {k}");
    }
    assert_eq!(s["episodes"], 6);
    assert_eq!(s["policy"], "model");
    let fails: u64 = s["failures"]
        .as_object()
        .expect("failures")
        .values()
        .map(|v| v.as_u64().expect("count"))
        .sum();
    let succ = (s["success_rate"].as_f64().expect("rate") * 6.0).round() as u64;
    assert_eq!(fails + succ, 6);
    assert_eq!(
        std::fs::read_to_string(out.join("episodes.csv"))
            .expect("csv")
            .lines()
            .count(),
        7
    );
    assert!(out.join("monte_carlo.png").is_file());

    // plot: a run directory and an eval directory.
    std::fs::remove_file(out.join("monte_carlo.png")).expect("rm");
    ok(&skydrop().args(["plot", p(&b)]).output().expect("runs"));
    assert!(b.join("training_curves.png").is_file());
    ok(&skydrop().args(["plot", p(&out)]).output().expect("runs"));
    assert!(out.join("monte_carlo.png").is_file());
    let o = skydrop()
        .args(["plot", p(d.path())])
        .output()
        .expect("runs");
    assert_eq!(o.status.code(), Some(2));
}

#[test]
fn guidance_fast_short_run_and_init_transfer() {
    let d = tempfile::tempdir().expect("tmp");
    let cfg = write_cfg(
        d.path(),
        &TINY.replace("task = \"aiming\"", "task = \"guidance\""),
    );
    let a = d.path().join("a");
    let t = Instant::now();
    ok(&train(&[
        "--config",
        p(&cfg),
        "--episodes",
        "2",
        "--total-steps",
        "300",
        "--out",
        p(&a),
    ]));
    assert!(t.elapsed() < Duration::from_secs(30));
    let r = rows(&a);
    assert!(!r.is_empty() && r.len() <= 2);
    check_continuity(&r);
    // --init from the run directory: the same shape starts from its networks.
    let b = d.path().join("b");
    let o = train(&[
        "--config",
        p(&cfg),
        "--episodes",
        "1",
        "--total-steps",
        "50",
        "--out",
        p(&b),
        "--init",
        p(&a),
    ]);
    ok(&o);
    assert!(String::from_utf8_lossy(&o.stderr).contains("init: networks from"));
    // --init of another shape is a clear error.
    let cfg2 = write_cfg(
        d.path(),
        &TINY
            .replace("task = \"aiming\"", "task = \"guidance\"")
            .replace("actor_hidden_width = 16", "actor_hidden_width = 12"),
    );
    let o = train(&[
        "--config",
        p(&cfg2),
        "--episodes",
        "1",
        "--out",
        p(&d.path().join("c")),
        "--init",
        p(&a),
    ]);
    assert_eq!(
        o.status.code(),
        Some(3),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(String::from_utf8_lossy(&o.stderr).contains("--init"));
}

#[test]
fn four_episode_hp_fast_small_guidance_is_quick() {
    let d = tempfile::tempdir().expect("tmp");
    let t = Instant::now();
    let o = train(&[
        "--task",
        "guidance",
        "--preset",
        "small",
        "--reward",
        "advice",
        "--env",
        "offline",
        "--hp",
        "fast",
        "--seed",
        "3",
        "--episodes",
        "4",
        "--out",
        p(&d.path().join("r")),
    ]);
    ok(&o);
    assert!(t.elapsed() < Duration::from_secs(60));
    assert_eq!(rows(&d.path().join("r")).len(), 4);
}

#[test]
fn kill_9_then_resume_loses_only_the_steps_since_the_checkpoint() {
    let d = tempfile::tempdir().expect("tmp");
    let cfg = write_cfg(
        d.path(),
        &TINY.replace("checkpoint_every = 2", "checkpoint_every = 5"),
    );
    let run = d.path().join("k");
    let mut child = skydrop()
        .args([
            "train",
            "--config",
            p(&cfg),
            "--episodes",
            "1000000",
            "--out",
            p(&run),
        ])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .expect("spawns");
    let t = Instant::now();
    let has_ckpt = |r: &Path| {
        std::fs::read_dir(r.join("checkpoints"))
            .map(|d| {
                d.flatten()
                    .any(|e| e.file_name().to_string_lossy().starts_with("ep"))
            })
            .unwrap_or(false)
    };
    while !has_ckpt(&run) {
        assert!(
            t.elapsed() < Duration::from_secs(60),
            "no checkpoint appeared"
        );
        std::thread::sleep(Duration::from_millis(5));
    }
    std::thread::sleep(Duration::from_millis(30));
    child.kill().expect("kill -9");
    let _ = child.wait();
    let before = rows(&run);
    // The checkpoint it resumes from: the newest complete one.
    let ck: u64 = std::fs::read_dir(run.join("checkpoints"))
        .expect("ckpts")
        .flatten()
        .filter_map(|e| {
            e.file_name()
                .to_str()
                .and_then(|s| s.strip_prefix("ep"))
                .and_then(|s| s.parse().ok())
        })
        .max()
        .expect("a checkpoint");
    assert!(before.len() as u64 >= ck);
    let total = ck + 4;
    ok(&train(&[
        "--resume",
        p(&run),
        "--episodes",
        &total.to_string(),
    ]));
    let after = rows(&run);
    check_continuity(&after);
    assert_eq!(after.len() as u64, total);
    assert_eq!(
        &after[..ck as usize],
        &before[..ck as usize],
        "rows up to the checkpoint are kept"
    );
    // And the continuation is what an uninterrupted run does.
    let reference = d.path().join("ref");
    ok(&train(&[
        "--config",
        p(&cfg),
        "--episodes",
        &total.to_string(),
        "--out",
        p(&reference),
    ]));
    assert_eq!(rows(&reference), after);
}

#[test]
fn bad_config_fields_and_flags_exit_2_naming_them() {
    let d = tempfile::tempdir().expect("tmp");
    for (text, name) in [
        ("episodez = 3\n", "episodez"),
        ("[td3]\nbatchsize = 4\n", "batchsize"),
        ("[sim]\neta_turn_rang = [0.7, 1.0]\n", "eta_turn_rang"),
        ("seed = \"x\"\n", "seed"),
    ] {
        let cfg = write_cfg(d.path(), text);
        let o = train(&["--config", p(&cfg), "--out", p(&d.path().join("x"))]);
        assert_eq!(o.status.code(), Some(2), "{text}");
        let e = String::from_utf8_lossy(&o.stderr);
        assert!(e.contains(name), "{text}: {e}");
    }
    let o = train(&["--task", "guidance", "--frobnicate"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("--frobnicate"));
    let o = train(&["--task", "landing"]);
    assert_eq!(o.status.code(), Some(2));
    let o = train(&["--task", "guidance"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("--preset"));
    let o = train(&[
        "--task", "guidance", "--preset", "small", "--reward", "base", "--env", "serial", "--hp",
        "fast", "--seed", "1",
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("env"));
}

#[test]
fn corrupt_or_mismatched_checkpoints_are_clear_errors() {
    let d = tempfile::tempdir().expect("tmp");
    let cfg = write_cfg(d.path(), TINY);
    let run = d.path().join("r");
    ok(&train(&[
        "--config",
        p(&cfg),
        "--episodes",
        "2",
        "--out",
        p(&run),
    ]));
    let ck = run.join("checkpoints").join("ep00000002");
    assert!(ck.is_dir());
    let before = rows(&run);

    // A truncated replay buffer.
    let rb = ck.join("replay.bin");
    let bytes = std::fs::read(&rb).expect("replay");
    std::fs::write(&rb, &bytes[..bytes.len() / 2]).expect("truncate");
    let o = train(&["--resume", p(&run), "--episodes", "4"]);
    assert_eq!(o.status.code(), Some(3));
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains("checkpoint") && e.contains("replay.bin"), "{e}");
    assert_eq!(rows(&run), before, "nothing appended, no fresh start");
    std::fs::write(&rb, &bytes).expect("restore");

    // Garbage networks.
    let critic = ck.join("critic.safetensors");
    let good = std::fs::read(&critic).expect("critic");
    std::fs::write(&critic, b"not safetensors").expect("corrupt");
    let o = train(&["--resume", p(&run), "--episodes", "4"]);
    assert_eq!(o.status.code(), Some(3));
    assert!(String::from_utf8_lossy(&o.stderr).contains("critic.safetensors"));
    std::fs::write(&critic, good).expect("restore");

    // A config of another network shape than the checkpoint.
    let c = run.join("config.toml");
    let text = std::fs::read_to_string(&c).expect("config");
    std::fs::write(
        &c,
        text.replace("actor_hidden_width = 16", "actor_hidden_width = 32"),
    )
    .expect("edit");
    let o = train(&["--resume", p(&run), "--episodes", "4"]);
    assert_eq!(o.status.code(), Some(3));
    assert!(String::from_utf8_lossy(&o.stderr).contains("shape"));
    std::fs::write(&c, text).expect("restore");

    // No checkpoint at all.
    std::fs::remove_dir_all(run.join("checkpoints")).expect("rm");
    let o = train(&["--resume", p(&run), "--episodes", "4"]);
    assert_eq!(o.status.code(), Some(3));
    assert!(String::from_utf8_lossy(&o.stderr).contains("no checkpoint"));
    // A run directory that already holds a run is not overwritten.
    let o = train(&["--config", p(&cfg), "--episodes", "2", "--out", p(&run)]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("--resume"));
}

#[test]
fn behaviour_cloning_start_and_wall_clock_cap() {
    let d = tempfile::tempdir().expect("tmp");
    let bc = TINY
        .replace("task = \"aiming\"", "task = \"guidance\"")
        .replace(
            "warmup = \"random\"",
            "warmup = \"expert\"\nbc_updates = 150\nkeep_actors = true",
        )
        .replace(
            "learning_starts = 40",
            "learning_starts = 400\nactor_starts = 20",
        );
    let cfg = write_cfg(d.path(), &bc);
    let a = d.path().join("a");
    let o = train(&[
        "--config",
        p(&cfg),
        "--episodes",
        "4",
        "--total-steps",
        "700",
        "--out",
        p(&a),
    ]);
    ok(&o);
    let err = String::from_utf8_lossy(&o.stderr);
    let line = err
        .lines()
        .find(|l| l.contains("behaviour cloning: 150 steps"))
        .unwrap_or_else(|| panic!("no behaviour-cloning line:\n{err}"));
    // "... loss A -> B": cloning the expert's (noisy) actions lowers the loss.
    let nums: Vec<f64> = line
        .rsplit("loss ")
        .next()
        .expect("loss")
        .split(" -> ")
        .map(|s| s.trim().parse().expect("number"))
        .collect();
    assert!(nums[1] < nums[0], "{line}");
    let card: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(a.join("actor.json")).expect("card"))
            .expect("json");
    assert!(
        card["training"]["actor_updates"]
            .as_u64()
            .expect("actor_updates")
            >= 150
    );
    assert_eq!(card["hp"]["actor_starts"], 20);
    assert!(card["training"].get("hit_wall_cap").is_none());
    // keep_actors: every checkpoint's actor and card under actors/.
    let kept: Vec<String> = std::fs::read_dir(a.join("actors"))
        .expect("actors/")
        .map(|e| e.expect("entry").file_name().to_string_lossy().into_owned())
        .collect();
    assert!(
        kept.contains(&"ep00000002.safetensors".to_string()),
        "{kept:?}"
    );
    assert!(kept.contains(&"ep00000002.json".to_string()), "{kept:?}");

    // Behaviour cloning of a random warm-up is refused, naming the fields.
    let cfg2 = write_cfg(
        d.path(),
        &bc.replace("warmup = \"expert\"", "warmup = \"random\""),
    );
    let o = train(&["--config", p(&cfg2), "--out", p(&d.path().join("b"))]);
    assert_eq!(o.status.code(), Some(2));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("bc_updates") && err.contains("warmup"),
        "{err}"
    );

    // A wall-clock cap stops the run after the episode that reached it, and says so.
    let c = d.path().join("c");
    let o = train(&[
        "--config",
        p(&write_cfg(d.path(), TINY)),
        "--episodes",
        "500",
        "--max-wall-s",
        "0.000001",
        "--out",
        p(&c),
    ]);
    ok(&o);
    assert!(String::from_utf8_lossy(&o.stderr).contains("wall-clock cap reached"));
    assert_eq!(rows(&c).len(), 1);
    let card: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(c.join("actor.json")).expect("card"))
            .expect("json");
    assert_eq!(card["training"]["hit_wall_cap"], true);
    let o = train(&[
        "--config",
        p(&cfg),
        "--max-wall-s=-1",
        "--out",
        p(&d.path().join("e")),
    ]);
    assert_eq!(o.status.code(), Some(2));
}

#[test]
fn expert_anchor_records_the_experts_actions_and_the_weight() {
    let d = tempfile::tempdir().expect("tmp");
    let text = TINY
        .replace("task = \"aiming\"", "task = \"guidance\"")
        .replace(
            "per_beta0 = 1.0",
            "per_beta0 = 1.0\nbc_anchor = 0.4\npolicy_delay = 1",
        );
    let cfg = write_cfg(d.path(), &text);
    let a = d.path().join("a");
    let o = train(&[
        "--config",
        p(&cfg),
        "--episodes",
        "3",
        "--total-steps",
        "1500",
        "--out",
        p(&a),
    ]);
    ok(&o);
    let card: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(a.join("actor.json")).expect("card"))
            .expect("json");
    assert_eq!(card["hp"]["bc_anchor"], 0.4);
    assert!(
        card["training"]["actor_updates"].as_u64().expect("updates") > 0,
        "{card}"
    );
    // The checkpoint's replay buffer holds the expert's action of every stored state: with a
    // random warm-up they differ from the actions taken, and they are not all zero.
    let ck = std::fs::read_dir(a.join("checkpoints"))
        .expect("checkpoints")
        .map(|e| e.expect("entry").path())
        .max()
        .expect("a checkpoint");
    let replay = skydrop::per::PrioritizedReplay::load(ck.join("replay.bin")).expect("replay");
    let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(1);
    let b = replay.sample(64, 1.0, &mut rng).expect("sample");
    assert_eq!(b.expert_actions.len(), 64);
    assert!(b.expert_actions.iter().any(|&x| x != 0.0));
    assert!(b.expert_actions.iter().all(|x| (-1.0..=1.0).contains(x)));
    assert_ne!(b.expert_actions, b.actions);
}
