//! `skydrop eval` on full missions with the expert (the SITL's real impact report), the
//! shipped-model default, and usage errors.

use std::process::Command;

fn skydrop() -> Command {
    Command::new(env!("CARGO_BIN_EXE_skydrop"))
}

#[test]
fn mission_eval_with_the_expert_reports_the_real_impact() {
    let d = tempfile::tempdir().expect("tmp");
    let json = d.path().join("m.json");
    let out = d.path().join("ev");
    let o = skydrop()
        .args([
            "eval",
            "--task",
            "mission",
            "--preset",
            "small",
            "--policy",
            "expert",
            "--episodes",
            "8",
            "--seed-base",
            "7000000",
            "--json",
        ])
        .arg(&json)
        .arg("--out")
        .arg(&out)
        .output()
        .expect("runs");
    assert_eq!(
        o.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let table = String::from_utf8_lossy(&o.stdout);
    assert!(
        table.contains("success_rate") && table.contains("real_impact_error_m"),
        "{table}"
    );
    let s: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).expect("json")).expect("json");
    assert_eq!(s["task"], "mission");
    assert_eq!(s["policy"], "expert");
    assert_eq!(s["seed_base"], 7000000);
    assert!(s["model"].is_null());
    let real = &s["real_impact_error_m"];
    assert!(
        real["median"]
            .as_f64()
            .is_some_and(|m| (0.0..50.0).contains(&m)),
        "{real}"
    );
    // CEP50 is the median real impact error; R95 at least as large; the console says both.
    assert_eq!(s["real_impact_cep50_m"], real["median"]);
    assert!(s["real_impact_r95_m"].as_f64().expect("r95") >= real["median"].as_f64().expect("m"));
    assert!(
        table.contains("real_impact_dispersion") && table.contains("R95"),
        "{table}"
    );
    let rate = s["success_rate"].as_f64().expect("rate");
    assert!(rate >= 0.5, "the expert flies most small missions: {rate}");
    let ci = s["success_ci95"].as_array().expect("ci");
    assert!(ci[0].as_f64().expect("lo") <= rate && rate <= ci[1].as_f64().expect("hi"));
    let fails: u64 = s["failures"]
        .as_object()
        .expect("failures")
        .values()
        .map(|v| v.as_u64().expect("n"))
        .sum();
    assert_eq!(fails + (rate * 8.0).round() as u64, 8);
    let csv = std::fs::read_to_string(out.join("episodes.csv")).expect("episodes.csv");
    let rows: Vec<&str> = csv.lines().collect();
    assert_eq!(rows.len(), 9);
    assert!(rows[0].starts_with("episode,seed,outcome,success"));
    for (i, r) in rows[1..].iter().enumerate() {
        assert!(
            r.starts_with(&format!("{i},{},", 7000000 + i)),
            "episode order: {r}"
        );
    }
    assert!(out.join("monte_carlo.png").is_file() && out.join("tracks.json").is_file());

    // Deterministic: the same seeds give the same rows (threads split the episodes).
    let out2 = d.path().join("ev2");
    let o = skydrop()
        .args([
            "eval",
            "--task",
            "mission",
            "--preset",
            "small",
            "--policy",
            "expert",
            "--episodes",
            "8",
            "--seed-base",
            "7000000",
            "--threads",
            "1",
            "--out",
        ])
        .arg(&out2)
        .output()
        .expect("runs");
    assert_eq!(o.status.code(), Some(0));
    assert_eq!(
        std::fs::read_to_string(out2.join("episodes.csv")).expect("csv"),
        csv
    );
}

#[test]
fn guidance_and_aiming_eval_with_the_expert() {
    for task in ["guidance", "aiming"] {
        let o = skydrop()
            .args([
                "eval",
                "--task",
                task,
                "--preset",
                "small",
                "--policy",
                "expert",
                "--episodes",
                "6",
                "--seed-base",
                "7000100",
            ])
            .output()
            .expect("runs");
        assert_eq!(
            o.status.code(),
            Some(0),
            "{task}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
        let t = String::from_utf8_lossy(&o.stdout);
        assert!(!t.contains("real_impact_error_m"), "{t}");
    }
}

#[test]
fn missing_models_and_bad_flags() {
    let d = tempfile::tempdir().expect("tmp");
    // No shipped models there: exit 3, saying so.
    let o = skydrop()
        .env("SKYDROP_MODELS", d.path())
        .args([
            "eval",
            "--task",
            "mission",
            "--preset",
            "small",
            "--episodes",
            "2",
            "--seed-base",
            "7000000",
        ])
        .output()
        .expect("runs");
    assert_eq!(o.status.code(), Some(3));
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        e.contains("small-guidance.safetensors") && e.contains("absent"),
        "{e}"
    );
    let o = skydrop()
        .args(["eval", "--task", "guidance", "--preset", "small", "--model"])
        .arg(d.path().join("nope.safetensors"))
        .args(["--episodes", "2", "--seed-base", "7000000"])
        .output()
        .expect("runs");
    assert_eq!(o.status.code(), Some(3));
    assert!(String::from_utf8_lossy(&o.stderr).contains("nope.safetensors"));
    // Usage errors: exit 2.
    for args in [
        vec![
            "eval",
            "--task",
            "landing",
            "--episodes",
            "2",
            "--seed-base",
            "0",
        ],
        vec![
            "eval",
            "--task",
            "guidance",
            "--seed-base",
            "0",
            "--policy",
            "expert",
        ],
        vec![
            "eval",
            "--task",
            "guidance",
            "--episodes",
            "2",
            "--seed-base",
            "0",
            "--policy",
            "expert",
            "--env",
            "bogus",
        ],
        vec![
            "eval",
            "--task",
            "guidance",
            "--episodes",
            "2",
            "--seed-base",
            "0",
            "--guidance-model",
            "a",
            "--aiming-model",
            "b",
        ],
    ] {
        let o = skydrop().args(&args).output().expect("runs");
        assert_eq!(
            o.status.code(),
            Some(2),
            "{args:?}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
    }
}

fn eval_json(args: &[&str], json: &std::path::Path) -> serde_json::Value {
    let o = skydrop()
        .args(args)
        .arg("--json")
        .arg(json)
        .output()
        .expect("runs");
    assert_eq!(
        o.status.code(),
        Some(0),
        "{args:?}: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    serde_json::from_str(&std::fs::read_to_string(json).expect("json")).expect("json")
}

#[test]
fn the_tangent_guide_flies_and_says_so_and_takes_no_model() {
    let d = tempfile::tempdir().expect("tmp");
    let run = |policy: &str| {
        eval_json(
            &[
                "eval",
                "--task",
                "guidance",
                "--preset",
                "paper",
                "--policy",
                policy,
                "--episodes",
                "12",
                "--seed-base",
                "7000000",
            ],
            &d.path().join(format!("{policy}.json")),
        )
    };
    let (t, e) = (run("tangent"), run("expert"));
    assert_eq!(t["policy"], "tangent");
    assert_eq!(e["policy"], "expert");
    assert_eq!(t["success_rate"], 1.0, "{t}");
    // Straight lines to the tangent points are shorter than the potential field's route.
    let med = |v: &serde_json::Value| v["flight_time_s"]["median"].as_f64().expect("median");
    assert!(
        med(&t) < med(&e),
        "tangent {} vs expert {}",
        med(&t),
        med(&e)
    );
    for (extra, msg) in [
        (
            ["--policy", "tangent", "--model", "x.safetensors"],
            "--policy tangent takes no model",
        ),
        (
            ["--policy", "expert", "--tangent-margin", "2"],
            "--tangent-margin is for --policy tangent",
        ),
        (
            ["--policy", "tangent", "--tangent-margin", "0"],
            "must be > 0",
        ),
    ] {
        let o = skydrop()
            .args([
                "eval",
                "--task",
                "guidance",
                "--episodes",
                "2",
                "--seed-base",
                "0",
            ])
            .args(extra)
            .output()
            .expect("runs");
        assert_eq!(o.status.code(), Some(2), "{extra:?}");
        assert!(
            String::from_utf8_lossy(&o.stderr).contains(msg),
            "{extra:?}"
        );
    }
}

/// `--gust-fall evolving` changes only the payload's fall: the same flights and release
/// states, other impacts; a bad value is a usage error.
#[test]
fn gust_fall_changes_the_fall_and_nothing_before_it() {
    let d = tempfile::tempdir().expect("tmp");
    let run = |fall: &str| {
        let out = d.path().join(fall);
        let o = skydrop()
            .args([
                "eval",
                "--task",
                "mission",
                "--preset",
                "small",
                "--policy",
                "expert",
                "--episodes",
                "4",
                "--seed-base",
                "7000000",
                "--gust-std",
                "1",
                "--gust-fall",
                fall,
                "--out",
            ])
            .arg(&out)
            .output()
            .expect("runs");
        assert_eq!(
            o.status.code(),
            Some(0),
            "{}",
            String::from_utf8_lossy(&o.stderr)
        );
        let text = std::fs::read_to_string(out.join("episodes.csv")).expect("csv");
        let mut lines = text.lines();
        let head: Vec<String> = lines
            .next()
            .expect("header")
            .split(',')
            .map(String::from)
            .collect();
        let rows: Vec<Vec<String>> = lines
            .map(|l| l.split(',').map(String::from).collect())
            .collect();
        (head, rows)
    };
    let (head, held) = run("held");
    let (_, evolving) = run("evolving");
    let col = |name: &str| head.iter().position(|h| h == name).expect(name);
    let mut released = 0;
    for (h, e) in held.iter().zip(&evolving) {
        for name in ["steps", "release_n_m", "release_e_m", "release_wind_e_m_s"] {
            assert_eq!(h[col(name)], e[col(name)], "{name}");
        }
        if !h[col("release_n_m")].is_empty() {
            released += 1;
            assert_ne!(
                h[col("real_impact_n_m")],
                e[col("real_impact_n_m")],
                "the gust goes on during the fall"
            );
        }
    }
    assert!(released >= 2, "{released} of 4 released");
    let o = skydrop()
        .args([
            "eval", "--task", "mission", "--preset", "small", "--policy", "expert",
        ])
        .args([
            "--episodes",
            "1",
            "--seed-base",
            "7000000",
            "--gust-fall",
            "sideways",
        ])
        .output()
        .expect("runs");
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("evolving"));
}

#[test]
fn the_summary_says_what_was_flown_and_in_what_air() {
    let d = tempfile::tempdir().expect("tmp");
    let v = eval_json(
        &[
            "eval",
            "--task",
            "mission",
            "--preset",
            "small",
            "--policy",
            "expert",
            "--episodes",
            "2",
            "--seed-base",
            "7000000",
            "--wind",
            "3,-4",
            "--gust-std",
            "1",
            "--gust-fall",
            "evolving",
            "--latency-ms",
            "100",
            "--link-latency-ms",
            "100",
            "--impact-model",
            "live-mean",
        ],
        &d.path().join("e.json"),
    );
    assert_eq!(v["impact_model"], "live-mean", "{v}");
    assert_eq!(v["link_latency_ms"]["setting"], 100.0, "{v}");
    assert_eq!(v["link_latency_ms"]["compensated"], 100.0, "{v}");
    assert!(v["link_latency_ms"]["measured_median"].is_null(), "{v}");
    assert_eq!(v["release_lead_ms"], 0.0, "{v}");
    let sim = &v["sim"];
    assert_eq!(sim["wind_ne_m_s"], serde_json::json!([3.0, -4.0]), "{v}");
    assert_eq!(sim["gust_std_m_s"], 1.0, "{v}");
    assert_eq!(sim["gust_fall"], "evolving", "{v}");
    assert_eq!(sim["latency_ms"], 100.0, "{v}");
    // The defaults are written too, not omitted.
    let v = eval_json(
        &[
            "eval",
            "--task",
            "guidance",
            "--preset",
            "small",
            "--policy",
            "expert",
            "--episodes",
            "1",
            "--seed-base",
            "7000000",
        ],
        &d.path().join("g.json"),
    );
    // The defaults: the mean-wind predictor, the gust going on through the fall.
    assert_eq!(v["impact_model"], "live-mean", "{v}");
    assert_eq!(v["sim"]["gust_fall"], "evolving", "{v}");
    assert_eq!(v["sim"]["gust_std_m_s"], 0.0, "{v}");
    assert_eq!(v["sim"]["eta_turn"], 1.0, "{v}");
}

#[test]
fn a_wind_estimate_that_starts_wrong_misleads_the_filter_not_the_companions_estimate() {
    // skydrop-sitl's realistic sensors (ArduPlane's): WIND starts at (1.3, 0) and converges
    // within seconds to 0.8 m/s off along the heading, the airspeed reads 1 / 1.068 of the
    // truth. The mean of WIND keeps its start (live-mean); the companion's own estimate (the
    // wind triangle fused with WIND) does not.
    let d = tempfile::tempdir().expect("tmp");
    let run = |model: &str| {
        eval_json(
            &[
                "eval",
                "--task",
                "mission",
                "--preset",
                "small",
                "--policy",
                "expert",
                "--episodes",
                "12",
                "--seed-base",
                "7000000",
                "--wind",
                "0,5",
                "--sensors",
                "realistic",
                "--impact-model",
                model,
            ],
            &d.path().join(format!("{model}.json")),
        )
    };
    let filtered = run("live-mean");
    let estimated = run("estimated");
    let med = |v: &serde_json::Value, k: &str| v[k]["median"].as_f64().expect(k);
    assert!(
        med(&filtered, "wind_error_at_release_m_s") > 3.0,
        "{filtered}"
    );
    assert!(
        med(&estimated, "wind_error_at_release_m_s") < 1.0,
        "{estimated}"
    );
    assert!(med(&filtered, "real_impact_error_m") > 4.0, "{filtered}");
    assert!(med(&estimated, "real_impact_error_m") < 2.0, "{estimated}");
    assert_eq!(estimated["sim"]["sensors"], "realistic", "{estimated}");
    assert!(estimated["wind_error_at_release_m_s"]["p95"].is_number());
}
