//! The shipped models in models/: their cards describe the files beside them, `demo` flies
//! them by default, and a fresh Monte Carlo evaluation on a slice of the card's evaluation
//! seeds agrees with the card's figures.

use std::path::Path;
use std::process::Command;

fn skydrop() -> Command {
    Command::new(env!("CARGO_BIN_EXE_skydrop"))
}

fn card(name: &str) -> serde_json::Value {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join(format!("models/{name}.json"));
    serde_json::from_str(&std::fs::read_to_string(&p).expect("card")).expect("card json")
}

/// Runs `cmd` (in the repository unless `cwd`), asserts exit 0, returns its stderr.
fn run_ok(cmd: &mut Command, cwd: Option<&Path>) -> String {
    let o = cmd
        .current_dir(cwd.unwrap_or(Path::new(env!("CARGO_MANIFEST_DIR"))))
        .output()
        .expect("runs");
    let err = String::from_utf8_lossy(&o.stderr).into_owned();
    assert_eq!(o.status.code(), Some(0), "{err}");
    err
}

fn read_json(p: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(p).expect("json file")).expect("json")
}

fn eval_json(args: &[&str]) -> serde_json::Value {
    let d = tempfile::tempdir().expect("tmp");
    let json = d.path().join("e.json");
    run_ok(
        skydrop().arg("eval").args(args).arg("--json").arg(&json),
        None,
    );
    read_json(&json)
}

/// `skydrop demo ARGS --out TMP` in `cwd` (default: the repository): its stderr and
/// result.json.
fn demo(args: &[&str], cwd: Option<&Path>) -> (String, serde_json::Value) {
    let d = tempfile::tempdir().expect("tmp");
    let out = d.path().join("out");
    let err = run_ok(skydrop().arg("demo").args(args).arg("--out").arg(&out), cwd);
    (err, read_json(&out.join("result.json")))
}

#[test]
fn cards_describe_the_shipped_files() {
    for (preset, task) in [
        ("small", "guidance"),
        ("small", "aiming"),
        ("paper", "guidance"),
        ("paper", "aiming"),
    ] {
        let name = format!("{preset}-{task}");
        let c = card(&name);
        assert_eq!(c["task"], task);
        assert_eq!(c["preset"], preset);
        let model =
            Path::new(env!("CARGO_MANIFEST_DIR")).join(format!("models/{name}.safetensors"));
        let ev = &c["evaluation"];
        assert_eq!(
            ev["model_sha256"].as_str(),
            Some(
                skydrop::output::sha256_file(&model)
                    .expect("model")
                    .as_str()
            ),
            "{name}"
        );
        assert_eq!(ev["episodes"], 1000);
        assert_eq!(ev["seed_base"], 7_000_000);
        for k in [
            "command",
            "seed",
            "commit",
            "env_steps",
            "updates",
            "wall_time_s",
            "machine",
        ] {
            assert!(!c["training"][k].is_null(), "{name}: training.{k} missing");
        }
        // Its training configuration is in the repository.
        let cfg = c["training"]["config"].as_str().expect("training.config");
        assert!(
            Path::new(env!("CARGO_MANIFEST_DIR")).join(cfg).is_file(),
            "{cfg}"
        );
        assert!(
            ev["success_rate"].as_f64().expect("rate") >= 0.99,
            "{name}: {ev}"
        );
    }
}

/// The demo report `r` flew the preset's shipped pair, as models, to a success.
fn assert_flew_the_pair(r: &serde_json::Value, preset: &str) {
    assert_eq!(r["policy"], "model");
    let model = r["model"].as_str().expect("model");
    assert!(
        model.contains(&format!("{preset}-guidance.safetensors"))
            && model.contains(&format!("{preset}-aiming.safetensors")),
        "{model}"
    );
    assert_eq!(r["success"], true);
}

#[test]
fn demo_flies_the_shipped_small_models_by_default() {
    let (_, r) = demo(&["--preset", "small", "--seed", "3"], None);
    assert_flew_the_pair(&r, "small");
    assert_eq!(r["impact_error_source"], "vehicle");
    assert!(r["impact_error_m"].as_f64().expect("error") <= 10.0);
}

#[test]
fn a_fresh_evaluation_agrees_with_the_cards() {
    // The first 200 of the card's 1000 evaluation seeds: the same episodes, so the shipped
    // figures cannot be far off (the card holds 1000; a slice of 200 differs by sampling).
    let g = eval_json(&[
        "--task",
        "guidance",
        "--preset",
        "small",
        "--model",
        "models/small-guidance.safetensors",
        "--episodes",
        "200",
        "--seed-base",
        "7000000",
    ]);
    assert!(g["success_rate"].as_f64().expect("rate") >= 0.98, "{g}");
    let m = eval_json(&[
        "--task",
        "mission",
        "--preset",
        "small",
        "--episodes",
        "100",
        "--seed-base",
        "7000000",
    ]);
    assert_eq!(m["policy"], "model");
    assert!(m["success_rate"].as_f64().expect("rate") >= 0.97, "{m}");
    // Median real impact error within R_fine / 2 (small: 10 m).
    assert!(
        m["real_impact_error_m"]["median"].as_f64().expect("median") <= 5.0,
        "{m}"
    );
    let a = eval_json(&[
        "--task",
        "aiming",
        "--preset",
        "small",
        "--model",
        "models/small-aiming.safetensors",
        "--episodes",
        "200",
        "--seed-base",
        "7000000",
        "--eta-turn",
        "0.74",
    ]);
    assert!(a["success_rate"].as_f64().expect("rate") >= 0.97, "{a}");
}

#[test]
fn demo_flies_the_shipped_paper_models_by_default() {
    let (_, r) = demo(&["--seed", "0"], None);
    assert_eq!(r["preset"], "paper");
    assert_flew_the_pair(&r, "paper");
    // R_fine (paper) = 30 m.
    assert!(r["impact_error_m"].as_f64().expect("error") <= 30.0, "{r}");
}

#[test]
fn an_incomplete_model_pair_flies_the_expert_and_says_why() {
    // A models folder (SKYDROP_MODELS) with paper-aiming but no paper-guidance.
    let dir = tempfile::tempdir().expect("tmp");
    let models = dir.path().join("models");
    std::fs::create_dir(&models).expect("mkdir");
    for f in ["paper-aiming.safetensors", "paper-aiming.json"] {
        std::fs::copy(
            Path::new(env!("CARGO_MANIFEST_DIR")).join("models").join(f),
            models.join(f),
        )
        .expect("copy");
    }
    let out = dir.path().join("out");
    let err = run_ok(
        skydrop()
            .args(["demo", "--seed", "0", "--out"])
            .arg(&out)
            .env("SKYDROP_MODELS", &models),
        None,
    );
    let r = read_json(&out.join("result.json"));
    assert!(err.contains("paper-guidance.safetensors absent"), "{err}");
    assert!(!err.contains("paper-aiming.safetensors absent"), "{err}");
    assert_eq!(r["policy"], "expert");
    assert_eq!(r["preset"], "paper");
}

#[test]
fn the_shipped_models_fly_from_any_working_directory_and_from_an_installed_binary() {
    let elsewhere = tempfile::tempdir().expect("tmp");
    // The built binary, run from a directory with no models/: it finds the checkout's models
    // beside it (target/release/skydrop -> models/).
    let (err, r) = demo(
        &["--preset", "small", "--seed", "3"],
        Some(elsewhere.path()),
    );
    assert_flew_the_pair(&r, "small");
    assert!(!err.contains("absent"), "{err}");
    // A copy of the binary installed alone (no models/ anywhere near it), run from yet another
    // directory with a fresh cache: it flies the models built into it.
    let prefix = tempfile::tempdir().expect("tmp");
    let bin = prefix.path().join("bin");
    std::fs::create_dir(&bin).expect("mkdir");
    let exe = bin.join("skydrop");
    std::fs::copy(env!("CARGO_BIN_EXE_skydrop"), &exe).expect("install");
    let cache = tempfile::tempdir().expect("tmp");
    let out = elsewhere.path().join("out-installed");
    let o = Command::new(&exe)
        .args(["demo", "--preset", "small", "--seed", "3", "--out"])
        .arg(&out)
        .current_dir(elsewhere.path())
        .env("XDG_CACHE_HOME", cache.path())
        .env_remove("SKYDROP_MODELS")
        .output()
        .expect("runs");
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(0), "{err}");
    let r2 = read_json(&out.join("result.json"));
    assert_flew_the_pair(&r2, "small");
    assert!(
        r2["model"]
            .as_str()
            .expect("model")
            .starts_with(&*cache.path().to_string_lossy()),
        "{r2}"
    );
    // The same flight either way.
    assert_eq!(r["impact_error_m"], r2["impact_error_m"]);
    assert_eq!(r["flight_time_s"], r2["flight_time_s"]);
}
