//! The Python package's Gymnasium envs are `skydrop train`'s env: for the same seed and
//! actions, `gymnasium.make("skydrop/...")` (through tests/peers/gym_trace.py, in the venv
//! scripts/test.sh builds the package into) gives exactly the observations, rewards and
//! flags of the env `TrainConfig::env_config` builds from the same settings.

use skydrop::env::OfflineEnv;
use skydrop::train::{TrainConfig, TrainFlags};
use std::path::PathBuf;
use std::process::Command;

fn python() -> PathBuf {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let python = std::env::var_os("SKYDROP_PYTHON")
        .map(PathBuf::from)
        .unwrap_or_else(|| root.join(".venv/bin/python"));
    match Command::new(&python).args(["-c", "import skydrop.gym"]).output() {
        Ok(o) if o.status.success() => python,
        Ok(o) => panic!(
            "the skydrop Python package is not importable with {} ({}): run scripts/test.sh, which builds it into the venv",
            python.display(),
            String::from_utf8_lossy(&o.stderr).trim()
        ),
        Err(e) => panic!("no Python interpreter at {} ({e}): run scripts/test.sh", python.display()),
    }
}

/// Runs the trace script; returns its rows.
fn trace(py: &PathBuf, spec: &serde_json::Value) -> Vec<serde_json::Value> {
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/peers/gym_trace.py");
    let o = Command::new(py)
        .arg(script)
        .arg(spec.to_string())
        .output()
        .expect("run gym_trace.py");
    assert!(
        o.status.success(),
        "gym_trace.py failed: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    serde_json::from_slice(&o.stdout).expect("trace JSON")
}

fn bits(v: &[f32]) -> Vec<u64> {
    v.iter().map(|x| x.to_bits() as u64).collect()
}

fn json_bits(v: &serde_json::Value) -> Vec<u64> {
    v.as_array()
        .expect("obs array")
        .iter()
        .map(|x| x.as_u64().expect("u32 bits"))
        .collect()
}

#[test]
fn the_gymnasium_env_is_the_trainers_env_to_the_bit() {
    let py = python();
    // (gym id, the kwargs, the same settings as a train config)
    let cases = [
        (
            "skydrop/SmallGuidance-v0",
            serde_json::json!({"reward": "base"}),
            "task = \"guidance\"\npreset = \"small\"\n[reward]\nkind = \"base\"\n",
            7_000_011u32,
        ),
        (
            "skydrop/SmallAiming-v0",
            serde_json::json!({"reward": "advice", "obs_spec": "eq11+impact",
                "sim": {"wind_ne_m_s": [2.0, -3.0], "gust_std_m_s": 0.5, "latency_ms": 60.0, "eta_turn_range": [0.6, 1.0]}}),
            "task = \"aiming\"\npreset = \"small\"\nobs_spec = \"eq11+impact\"\n[reward]\nkind = \"advice\"\n[sim]\nwind_ne_m_s = [2.0, -3.0]\ngust_std_m_s = 0.5\nlatency_ms = 60.0\neta_turn_range = [0.6, 1.0]\n",
            42,
        ),
        (
            "skydrop/PaperGuidance-v0",
            serde_json::json!({"reward": "sparse", "obs_spec": "eq10+width"}),
            "task = \"guidance\"\npreset = \"paper\"\nobs_spec = \"eq10+width\"\n[reward]\nkind = \"sparse\"\n",
            7_000_003,
        ),
    ];
    for (id, kwargs, toml, seed) in cases {
        let actions: Vec<f32> = (0..400)
            .map(|i| (0.8 * (i as f32 * 0.11).sin()).clamp(-1.0, 1.0))
            .collect();
        let rows = trace(
            &py,
            &serde_json::json!({"id": id, "kwargs": kwargs, "seed": seed, "actions": actions}),
        );
        let cfg = TrainConfig::resolve(toml, "test", &TrainFlags::default()).expect("config");
        let mut env = OfflineEnv::offline(cfg.env_config());
        let obs = env.reset(seed).expect("reset").to_vec();
        assert_eq!(
            json_bits(&rows[0]["obs"]),
            bits(&obs),
            "{id}: first observation"
        );
        let mut n = 0;
        for (i, r) in rows.iter().enumerate().skip(1) {
            let s = env.step(actions[i - 1]).expect("step");
            n += 1;
            assert_eq!(
                json_bits(&r["obs"]),
                bits(env.obs()),
                "{id} step {i}: observation"
            );
            assert_eq!(
                r["reward"].as_u64(),
                Some(s.reward.to_bits()),
                "{id} step {i}: reward"
            );
            assert_eq!(
                r["terminated"].as_bool(),
                Some(s.terminated),
                "{id} step {i}"
            );
            assert_eq!(r["truncated"].as_bool(), Some(s.truncated), "{id} step {i}");
            assert_eq!(
                r["outcome"].as_str().map(str::to_string),
                s.outcome.map(|o| o.to_string()),
                "{id} step {i}"
            );
        }
        assert!(n >= 10, "{id}: {n} steps");
        // The episode ended where the trainer's did.
        let last = rows.last().expect("rows");
        assert!(
            last["terminated"].as_bool() == Some(true)
                || last["truncated"].as_bool() == Some(true)
                || n == actions.len(),
            "{id}"
        );
    }
}
