//! The `skydrop` binary as a user runs it: exit codes, outputs, clear errors.

use std::path::Path;
use std::process::Command;

fn skydrop() -> Command {
    Command::new(env!("CARGO_BIN_EXE_skydrop"))
}

/// Asserts the exit code, showing stderr when it differs.
fn assert_code(o: &std::process::Output, code: i32) {
    assert_eq!(
        o.status.code(),
        Some(code),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
}

#[test]
fn bad_connection_strings_are_usage_errors() {
    for bad in [
        "bogus",
        "udpin:0.0.0.0:99999",
        "tcp:",
        "serial:/dev/ttyUSB0",
    ] {
        let o = skydrop()
            .args(["fly", "--connect", bad])
            .output()
            .expect("runs");
        assert_eq!(
            o.status.code(),
            Some(2),
            "{bad}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
        assert!(String::from_utf8_lossy(&o.stderr).contains("bad connection string"));
    }
}

#[test]
fn unknown_flags_and_bad_values_exit_2_and_help_exits_0() {
    let o = skydrop()
        .args(["demo", "--frobnicate"])
        .output()
        .expect("runs");
    assert_eq!(o.status.code(), Some(2));
    let o = skydrop()
        .args(["demo", "--preset", "huge"])
        .output()
        .expect("runs");
    assert_eq!(o.status.code(), Some(2));
    let o = skydrop()
        .args(["fly", "--connect", "udpin:127.0.0.1:0", "--release", "hook"])
        .output()
        .expect("runs");
    assert_eq!(o.status.code(), Some(2));
    let o = skydrop().args(["fly", "--help"]).output().expect("runs");
    assert_eq!(o.status.code(), Some(0));
    let help = String::from_utf8_lossy(&o.stdout);
    for flag in [
        "--connect",
        "--preset",
        "--policy",
        "--model",
        "--out",
        "--target-seq",
        "--mission",
        "--no-mode-change",
        "--setpoint",
        "--release",
        "--release-lead-ms",
        "--sysid",
        "--compid",
        "--signing-key",
        "--min-hit-probability",
        "--max-passes",
        "--drop-alt-min-m",
        "--drop-alt-max-m",
    ] {
        assert!(help.contains(flag), "fly --help lacks {flag}");
    }
}

#[test]
fn bad_passes_and_drop_heights_exit_2_naming_them() {
    for (args, says) in [
        (&["--max-passes", "0"][..], "pass count"),
        (&["--drop-alt-min-m", "-5"][..], "drop_alt_min_m"),
        (
            &["--drop-alt-min-m", "200", "--drop-alt-max-m", "100"][..],
            "drop_alt_min_m",
        ),
    ] {
        for cmd in ["demo", "eval"] {
            let mut c = skydrop();
            c.arg(cmd);
            if cmd == "eval" {
                c.args([
                    "--task",
                    "mission",
                    "--episodes",
                    "1",
                    "--seed-base",
                    "7000000",
                ]);
            }
            let o = c.args(args).output().expect("runs");
            let err = String::from_utf8_lossy(&o.stderr);
            assert_eq!(o.status.code(), Some(2), "{cmd} {args:?}: {err}");
            assert!(err.contains(says), "{cmd} {args:?}: {err}");
        }
    }
}

#[test]
fn demo_ends_by_itself_with_the_outputs() {
    let dir = tempfile::tempdir().expect("tmp");
    let o = skydrop()
        .args([
            "demo", "--preset", "small", "--seed", "4", "--policy", "expert", "--out",
        ])
        .arg(dir.path())
        .output()
        .expect("runs");
    assert_code(&o, 0);
    let r: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.path().join("result.json")).expect("result.json"),
    )
    .expect("json");
    for k in [
        "outcome",
        "success",
        "impact_error_m",
        "impact_error_source",
        "predicted_impact_error_m",
        "reported_impact_error_m",
        "preset",
        "policy",
        "model",
        "seed",
        "flight_time_s",
        "release",
        "min_threat_edge_m",
        "impact_model",
        "link_latency_ms",
        "release_lead_ms",
    ] {
        assert!(r.get(k).is_some(), "result.json lacks {k}");
    }
    assert_eq!(r["impact_model"], "live-mean", "fly's default predictor");
    // Measured by TIMESYNC (the default): the lockstep SITL has no latency.
    assert_eq!(r["link_latency_ms"]["setting"], "auto");
    assert_eq!(r["link_latency_ms"]["measured_median"], 0.0);
    assert_eq!(r["link_latency_ms"]["compensated"], 0.0);
    assert_eq!(r["outcome"], "success");
    assert_eq!(r["impact_error_source"], "vehicle");
    assert_eq!(r["seed"], 4);
    let png = std::fs::read(dir.path().join("trajectory.png")).expect("png");
    assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
    // The tlog holds the DO_GRIPPER command and the impact report.
    let tlog = std::fs::read(dir.path().join("flight.tlog")).expect("tlog");
    let mut saw_gripper = false;
    let mut saw_impact = false;
    for rec in skydrop::output::TlogReader::new(&tlog[..]) {
        let Ok(rec) = rec else { continue };
        let mut rd = mavlink::MavlinkReader::new(&rec.frame[..]);
        if let Ok((_, m)) = rd.read_any_message::<mavlink::dialects::ardupilotmega::MavMessage>() {
            use mavlink::dialects::ardupilotmega::*;
            match m {
                MavMessage::COMMAND_LONG(c) if c.command == MavCmd::MAV_CMD_DO_GRIPPER => {
                    saw_gripper = true
                }
                MavMessage::NAMED_VALUE_FLOAT(n) if n.name.starts_with(b"IMPACT_ERR") => {
                    saw_impact = true
                }
                _ => {}
            }
        }
    }
    assert!(
        saw_gripper && saw_impact,
        "gripper {saw_gripper} impact {saw_impact}"
    );
}

#[test]
fn a_model_card_of_the_wrong_dimension_is_a_clear_error_exit_3() {
    let dir = tempfile::tempdir().expect("tmp");
    let cfg = skydrop_sitl::preset::PresetConfig::small();
    let spec = skydrop::mdp::ObsSpec::Eq10;
    let shape = skydrop::td3::NetShape {
        obs_dim: 11,
        action_dim: 1,
        actor_input: 8,
        actor_hidden: vec![8],
        critic_input: 8,
        critic_hidden: vec![8],
    };
    let actor = skydrop::td3::Actor::new(shape, 1).expect("actor");
    let m = dir.path().join("small-guidance.safetensors");
    actor.save(&m).expect("save");
    let card = serde_json::json!({
        "task": "guidance", "preset": "small",
        "obs": {"spec": "eq10", "names": spec.names(), "scales": spec.scales(&cfg)},
        "action": {"name": "n_z", "scale": 1.0},
        "actor_layers": [9, 8, 8, 1], "activation": "tanh"
    });
    std::fs::write(dir.path().join("small-guidance.json"), card.to_string()).expect("card");
    let o = skydrop()
        .args(["demo", "--preset", "small", "--policy", "model", "--model"])
        .arg(&m)
        .output()
        .expect("runs");
    assert_code(&o, 3);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("actor_layers") && err.contains("does not match"),
        "{err}"
    );
}

/// `skydrop eval` of the small-preset expert on a few guidance episodes, plus `extra` flags.
fn eval_expert(episodes: &str, extra: &[&str]) -> std::process::Output {
    skydrop()
        .args([
            "eval", "--task", "guidance", "--preset", "small", "--policy", "expert",
        ])
        .args(["--episodes", episodes, "--seed-base", "7000000"])
        .args(extra)
        .output()
        .expect("runs")
}

#[test]
fn eval_simulator_flags_are_checked() {
    let o = eval_expert("2", &["--wind", "1,x"]);
    assert_eq!(o.status.code(), Some(2));
    let o = eval_expert(
        "2",
        &["--eta-turn", "0.74", "--env", "link:udpout:127.0.0.1:9"],
    );
    assert_code(&o, 2);
    let o = eval_expert("4", &["--eta-turn", "0.74", "--wind", "0,-3"]);
    assert_code(&o, 0);
}

#[test]
fn average_writes_the_mean_actor_and_its_card_and_refuses_mixed_models() {
    let d = tempfile::tempdir().expect("tmp");
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("models");
    for (src, dst) in [
        ("small-guidance", "a"),
        ("small-guidance", "b"),
        ("small-aiming", "c"),
    ] {
        for ext in ["safetensors", "json"] {
            std::fs::copy(
                root.join(format!("{src}.{ext}")),
                d.path().join(format!("{dst}.{ext}")),
            )
            .expect("copy");
        }
    }
    let p = |n: &str| d.path().join(n).display().to_string();
    // The mean of a model and itself flies exactly as the model does; --out's folder is made.
    let o = skydrop()
        .args([
            "average",
            "--out",
            &p("new/m.safetensors"),
            &p("a.safetensors"),
            &p("b.safetensors"),
        ])
        .output()
        .expect("runs");
    assert_code(&o, 0);
    let card: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(p("new/m.json")).expect("card"))
            .expect("json");
    assert_eq!(
        card["training"]["averaged"].as_array().map(Vec::len),
        Some(2)
    );
    assert!(card["training"]["average_command"]
        .as_str()
        .is_some_and(|c| c.contains("average")));
    assert!(card.get("evaluation").is_none());
    let eval = |m: &str| -> serde_json::Value {
        let out = p(&format!("{m}.eval.json"));
        let o = skydrop()
            .args([
                "eval",
                "--task",
                "guidance",
                "--preset",
                "small",
                "--episodes",
                "6",
            ])
            .args([
                "--seed-base",
                "7000000",
                "--threads",
                "1",
                "--model",
                &p(m),
                "--json",
                &out,
            ])
            .output()
            .expect("runs");
        assert_code(&o, 0);
        serde_json::from_str(&std::fs::read_to_string(out).expect("eval")).expect("json")
    };
    let (a, m) = (eval("a.safetensors"), eval("new/m.safetensors"));
    assert_eq!(a["success_rate"], m["success_rate"]);
    assert_eq!(a["flight_time_s"], m["flight_time_s"]);
    // A guidance and an aiming actor cannot be averaged; nothing is written.
    let o = skydrop()
        .args([
            "average",
            "--out",
            &p("x.safetensors"),
            &p("a.safetensors"),
            &p("c.safetensors"),
        ])
        .output()
        .expect("runs");
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("differs"));
    assert!(!d.path().join("x.safetensors").exists());
}

#[test]
fn envelope_flags_change_the_flight_and_are_checked() {
    let mission = |extra: &[&str]| {
        let o = skydrop()
            .args([
                "eval", "--task", "mission", "--preset", "small", "--policy", "expert",
            ])
            .args(["--episodes", "20", "--seed-base", "7000000"])
            .args(extra)
            .output()
            .expect("runs");
        assert_code(&o, 0);
        let out = String::from_utf8_lossy(&o.stdout).to_string();
        let line = out
            .lines()
            .find(|l| l.starts_with("real_impact_error_m"))
            .unwrap_or_else(|| panic!("{out}"))
            .to_string();
        line.split_whitespace()
            .nth(2)
            .and_then(|v| v.parse::<f64>().ok())
            .expect("median")
    };
    // 150 ms each way at ~24 m/s: the unaware expert (compensation off) releases about 7 m
    // late.
    let calm = mission(&[]);
    let late = mission(&["--latency-ms", "150", "--link-latency-ms", "0"]);
    assert!(calm < 1.0 && late > 5.0, "{calm} vs {late}");
    // By default the companion measures the latency by TIMESYNC and compensates it: the
    // calm-day aim, with nothing told.
    let measured = mission(&["--latency-ms", "150"]);
    assert!(measured < calm + 0.1, "{measured} vs {calm}");
    // Releasing 2L early (`fly --release-lead-ms`) gives the precision back.
    let led = mission(&[
        "--latency-ms",
        "150",
        "--link-latency-ms",
        "0",
        "--release-lead-ms",
        "300",
    ]);
    assert!(led < 1.5, "{led} vs {late}");
    // Compensating the latency (`--link-latency-ms`: decide and release from the state
    // predicted for when a command acts) gives the calm-day aim back, where a lead alone
    // cannot (it still steers from state 150 ms old).
    let comp = mission(&["--latency-ms", "150", "--link-latency-ms", "150"]);
    assert!(comp < led && comp < calm + 0.1, "{comp} vs {led}, {calm}");
    let gusty = mission(&["--gust-std", "1", "--wind-speed", "2,4"]);
    assert!(gusty > calm, "{gusty} vs {calm}");
    for bad in [
        &["--wind", "1,1", "--wind-speed", "0,5"][..],
        &["--wind-speed", "5,1"],
        &["--latency-ms", "-3"],
        &["--link-latency-ms", "-3"],
        &["--gust-std", "x"],
        &["--gust-std", "1", "--env", "link:udpout:127.0.0.1:9"],
    ] {
        let o = eval_expert("2", bad);
        assert_code(&o, 2);
    }
}

/// `skydrop envelope --preset small ARGS [--grid GRID] --out OUT`.
fn envelope(args: &[&str], grid: Option<&Path>, out: &Path) -> std::process::Output {
    let mut c = skydrop();
    c.args(["envelope", "--preset", "small"]).args(args);
    if let Some(g) = grid {
        c.arg("--grid").arg(g);
    }
    c.arg("--out").arg(out).output().expect("runs")
}

#[test]
fn envelope_writes_its_table_figure_and_csv_and_refuses_bad_grids() {
    let dir = tempfile::tempdir().expect("tmp");
    let grid = dir.path().join("grid.toml");
    std::fs::write(
        &grid,
        "wind_speed_m_s = [0, 6]\nwind_from_deg = [90]\ngust_std_m_s = [0]\nlatency_ms = [0, 150]\neta_turn = [1.0]\n",
    )
    .expect("grid");
    let out = dir.path().join("env");
    let o = envelope(
        &[
            "--episodes",
            "5",
            "--policies",
            "expert,tangent",
            "--link-latency-ms",
            "0",
        ],
        Some(&grid),
        &out,
    );
    assert_code(&o, 0);
    let md = std::fs::read_to_string(out.join("envelope.md")).expect("md");
    assert!(md.contains("| 6 from 90 | 0 | 150 | 1 |"), "{md}");
    assert!(
        md.contains("| wind m/s | gust m/s | latency ms | eta_turn | expert | tangent |"),
        "{md}"
    );
    let csv = std::fs::read_to_string(out.join("envelope.csv")).expect("csv");
    // A header and 4 cells x 2 policies.
    assert_eq!(csv.lines().count(), 9, "{csv}");
    assert!(csv
        .starts_with("cell,wind_speed_m_s,wind_from_deg,gust_std_m_s,latency_ms,eta_turn,policy,"));
    assert!(
        std::fs::metadata(out.join("envelope.png"))
            .expect("png")
            .len()
            > 10_000
    );
    // Cells run eta, latency, gust, then the wind: cell 2 is calm at 150 ms. Latency costs
    // the uncompensated expert precision; the rows say so.
    let rows: Vec<Vec<String>> = csv
        .lines()
        .skip(1)
        .map(|l| l.split(',').map(str::to_string).collect())
        .collect();
    let impact = |cell: &str| -> f64 {
        rows.iter()
            .find(|r| r[0] == cell && r[6] == "expert")
            .and_then(|r| r[12].parse().ok())
            .expect("impact")
    };
    assert!(impact("2") > impact("0") + 3.0, "{csv}");
    // Against the expert, the tangent rows count the missions both delivered and time both
    // on them; the expert's own rows leave those empty.
    let head: Vec<&str> = csv.lines().next().expect("header").split(',').collect();
    let at = |name: &str| head.iter().position(|h| *h == name).expect(name);
    let (n, mine, theirs) = (
        at("paired_missions"),
        at("flight_time_paired_median_s"),
        at("expert_flight_time_paired_median_s"),
    );
    for r in &rows {
        if r[6] == "expert" {
            assert!(
                r[n].is_empty() && r[mine].is_empty() && r[theirs].is_empty(),
                "{csv}"
            );
        } else {
            let k: u64 = r[n].parse().expect("paired_missions");
            assert!(k <= 5, "{csv}");
            assert_eq!(r[mine].is_empty(), k == 0, "{csv}");
            assert_eq!(r[theirs].is_empty(), k == 0, "{csv}");
        }
    }
    assert!(
        md.contains("flight time of the successful missions"),
        "{md}"
    );

    // `--release-lead-ms auto` releases twice each cell's latency early: the precision
    // comes back, and the rows and the table say what flew.
    std::fs::write(
        &grid,
        "wind_speed_m_s = [0]\nwind_from_deg = [0]\ngust_std_m_s = [0]\nlatency_ms = [0, 150]\neta_turn = [1.0]\n",
    )
    .expect("grid");
    // Five expert missions per cell with `FLAG VALUE` (and the link latency uncompensated
    // unless FLAG sets it), into OUT: envelope.csv's text.
    let expert_with = |flag: &str, value: &str, out: &Path| {
        let mut args = vec!["--episodes", "5", "--policies", "expert", flag, value];
        if flag != "--link-latency-ms" {
            args.extend(["--link-latency-ms", "0"]);
        }
        assert_code(&envelope(&args, Some(&grid), out), 0);
        std::fs::read_to_string(out.join("envelope.csv")).expect("csv")
    };
    let expert_auto = |flag: &str, out: &Path| expert_with(flag, "auto", out);
    fn rows_of(csv: &str) -> Vec<Vec<&str>> {
        csv.lines()
            .skip(1)
            .map(|l| l.split(',').collect())
            .collect()
    }
    let led = dir.path().join("led");
    let csv = expert_auto("--release-lead-ms", &led);
    let header: Vec<&str> = csv.lines().next().expect("header").split(',').collect();
    let col = |name: &str| header.iter().position(|h| *h == name).expect(name);
    let (lead, imp) = (col("release_lead_ms"), col("real_impact_median_m"));
    let rows = rows_of(&csv);
    assert_eq!(rows.len(), 2, "{csv}");
    // Twice the 160 ms the SITL flies (150 ms in whole 20 ms steps).
    assert_eq!((rows[0][lead], rows[1][lead]), ("0.0", "320.0"), "{csv}");
    let led_impact: f64 = rows[1][imp].parse().expect("impact");
    assert!(led_impact < 1.5 && led_impact < impact("2") - 3.0, "{csv}");
    let md = std::fs::read_to_string(led.join("envelope.md")).expect("md");
    assert!(md.contains("`--release-lead-ms auto`"), "{md}");
    // `--link-latency-ms auto` measures each cell's latency by TIMESYNC (150 ms flies as 8
    // whole 20 ms steps) and compensates it: the aim is the calm cell's.
    let comp = dir.path().join("comp");
    let csv = expert_auto("--link-latency-ms", &comp);
    let (link, measured) = (col("link_latency_ms"), col("link_latency_measured_ms"));
    let rows = rows_of(&csv);
    assert_eq!((rows[0][link], rows[1][link]), ("0.0", "160.0"), "{csv}");
    assert_eq!(
        (rows[0][measured], rows[1][measured]),
        ("0.0", "160.0"),
        "{csv}"
    );
    assert_eq!((rows[0][lead], rows[1][lead]), ("0.0", "0.0"), "{csv}");
    let calm: f64 = rows[0][imp].parse().expect("impact");
    let compensated: f64 = rows[1][imp].parse().expect("impact");
    assert!(
        compensated < led_impact && compensated < calm + 0.2,
        "{csv}"
    );
    let md = std::fs::read_to_string(comp.join("envelope.md")).expect("md");
    assert!(md.contains("`--link-latency-ms auto`"), "{md}");
    assert!(md.contains("measures the link latency by TIMESYNC"), "{md}");
    // `cell` tells the companion each cell's latency (what `auto` meant before): the same aim.
    let told = dir.path().join("told");
    let csv = expert_with("--link-latency-ms", "cell", &told);
    let rows = rows_of(&csv);
    assert_eq!((rows[0][link], rows[1][link]), ("0.0", "150.0"), "{csv}");
    assert_eq!(rows[1][measured], "", "{csv}");
    let told_impact: f64 = rows[1][imp].parse().expect("impact");
    assert!((told_impact - compensated).abs() < 0.05, "{csv}");
    for bad in ["--release-lead-ms", "--link-latency-ms"] {
        let o = envelope(&[bad, "soon"], None, &led);
        assert_code(&o, 2);
        assert!(String::from_utf8_lossy(&o.stderr).contains("auto"));
    }

    std::fs::write(
        &grid,
        "wind_speed_m_s = [0]\nwind_from_deg = [0]\ngust_std_m_s = [0]\neta_turn = [1]\n",
    )
    .expect("grid");
    let o = envelope(
        &["--episodes", "2", "--policies", "expert"],
        Some(&grid),
        &out,
    );
    assert_code(&o, 2);
    assert!(String::from_utf8_lossy(&o.stderr).contains("latency_ms"));
    let o = envelope(
        &["--model", "/nonexistent/x-guidance.safetensors"],
        None,
        &out,
    );
    assert_code(&o, 3);
}
