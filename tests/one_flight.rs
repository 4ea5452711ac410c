//! One mission, one flight: `skydrop demo`, `skydrop fly` against a lockstep SITL and
//! `skydrop eval --task mission` fly bit-identical flights for the same seed (the same release
//! state, predicted and real impact, flight time to the release), and so do the companion's
//! fly loop and the offline env driven through the library, in wind, for models and experts.

use skydrop::companion::{fly, FlyConfig};
use skydrop::env::ImpactModel::{Cached, Live, LiveMean};
use skydrop::eval::{evaluate, EvalConfig, EvalTask, PolicySource};
use skydrop::expert::Guide;
use skydrop::latency::LinkLatency;
use skydrop::link::{Conn, Session};
use skydrop::mdp::Task;
use skydrop::output::PolicyKind;
use skydrop::policy::{ExpertPolicy, ModelPolicy, TaskPolicy};
use skydrop_sitl::preset::Preset;
use skydrop_sitl::scenario::{SimParams, StartKind};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

fn model(preset: Preset, task: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join(format!("models/{}-{task}.safetensors", preset.name()))
}

fn fly_cfg(preset: Preset, seed: u64) -> FlyConfig {
    FlyConfig {
        policy: PolicyKind::Model,
        link_timeout: Duration::from_secs(5),
        seed: Some(seed),
        status: false,
        ..FlyConfig::new(preset.config())
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_fly_loop_and_the_offline_mission_are_the_same_flight() {
    // (preset, learned, wind, seed, latency ms, gust std, --impact-model)
    let cases = [
        (
            Preset::Small,
            true,
            [0.0, 0.0],
            7_000_005u32,
            0,
            0.0,
            Cached,
        ),
        (Preset::Small, true, [3.0, -4.0], 7_000_011, 0, 0.0, Cached),
        (Preset::Small, false, [0.0, 0.0], 7_000_005, 0, 0.0, Cached),
        (Preset::Small, false, [3.0, -4.0], 7_000_011, 0, 0.0, Cached),
        (Preset::Paper, false, [3.0, -4.0], 7_000_011, 0, 0.0, Cached),
        // A 100 ms link, compensated by the companion (--link-latency-ms).
        (
            Preset::Small,
            true,
            [3.0, -4.0],
            7_000_011,
            100,
            0.0,
            Cached,
        ),
        // Gusts, and the impact predictor following the newest WIND (--impact-model live).
        (Preset::Small, true, [3.0, -4.0], 7_000_011, 100, 1.0, Live),
        (Preset::Small, false, [3.0, -4.0], 7_000_005, 0, 1.0, Live),
        // The impact predictor in the mean wind (--impact-model live-mean): the filter sees
        // the same WINDs in both.
        (
            Preset::Small,
            true,
            [3.0, -4.0],
            7_000_011,
            0,
            1.0,
            LiveMean,
        ),
        (
            Preset::Paper,
            false,
            [3.0, -4.0],
            7_000_005,
            100,
            1.0,
            LiveMean,
        ),
    ];
    for (preset, learned, wind, seed, latency, gust, live) in cases {
        let pc = preset.config();
        let sim = SimParams {
            wind_ne_m_s: wind,
            latency_ms: latency as f64,
            gust_std_m_s: gust,
            ..SimParams::default()
        };
        let what = format!(
            "{preset:?} learned {learned} wind {wind:?} seed {seed} latency {latency} gust {gust} \
             impact {live:?}"
        );
        let sitl = skydrop::demo::start_sitl(preset, sim.clone(), seed)
            .await
            .expect("sitl");
        let s = Session::open(
            &Conn::parse(&sitl.conn).expect("conn"),
            255,
            191,
            None,
            None,
        )
        .await
        .expect("open");
        let (mut g, mut a): (Box<dyn TaskPolicy>, Box<dyn TaskPolicy>) = if learned {
            (
                Box::new(
                    ModelPolicy::load(&model(preset, "guidance"), &pc, Task::Guidance).unwrap(),
                ),
                Box::new(ModelPolicy::load(&model(preset, "aiming"), &pc, Task::Aiming).unwrap()),
            )
        } else {
            (
                Box::new(ExpertPolicy::expert(Task::Guidance, pc.nz_max)),
                Box::new(ExpertPolicy::expert(Task::Aiming, pc.nz_max)),
            )
        };
        // The companion is told nothing: it measures the latency by TIMESYNC, in the flight
        // and in the env alike.
        let fc = FlyConfig {
            link_latency: LinkLatency::Auto,
            impact_model: live,
            ..fly_cfg(preset, seed as u64)
        };
        let r = fly(s, &fc, Some(true), g.as_mut(), a.as_mut())
            .await
            .expect("flown");
        sitl.stop().await;
        let e = evaluate(&EvalConfig {
            task: EvalTask::Mission,
            preset,
            policy: if learned {
                PolicySource::Pair(model(preset, "guidance"), model(preset, "aiming"))
            } else {
                PolicySource::Expert(Guide::Expert)
            },
            episodes: 1,
            seed_base: seed as u64,
            link: None,
            threads: 1,
            tracks: 1,
            tangent_margin: 1.0,
            sim,
            release_lead_ms: 0.0,
            link_latency: LinkLatency::Auto,
            impact_model: live,
            personality: Default::default(),
            min_hit_probability: 0.0,
            max_passes: 1,
            drop_alt: Default::default(),
        })
        .expect("evaluated");
        let row = &e.rows[0];
        let track = &e.tracks.episodes[0].track;
        // The eval track ends with the release state; the flight's with the last decision.
        assert_eq!(r.track.len() + 1, track.len(), "{what}");
        for (i, (p, q)) in r.track.iter().zip(track).enumerate() {
            assert!(
                p.n == q[0] && p.e == q[1],
                "{what}: step {i} differs: {p:?} vs {q:?}"
            );
        }
        let res = &r.result;
        assert_eq!(
            res.reported_impact_error_m, row.real_impact_error_m,
            "{what}"
        );
        assert_eq!(
            res.predicted_impact_error_m, row.predicted_impact_error_m,
            "{what}"
        );
        assert_eq!(res.flight_time_s, row.flight_time_s, "{what}");
        assert_eq!(res.min_threat_edge_m, row.min_threat_edge_m, "{what}");
        assert_eq!(res.outcome, row.outcome, "{what}");
        // result.json says what the companion flew with.
        assert_eq!(res.impact_model, live, "{what}");
        // It measured the SITL's latency (whole 20 ms steps) and compensated it, as the env did.
        let lat = res.link_latency_ms;
        assert_eq!(lat.setting, LinkLatency::Auto, "{what}");
        assert_eq!(lat.measured_median, Some(latency as f64), "{what}");
        assert_eq!(lat.compensated, latency as f64, "{what}");
        assert_eq!(
            row.latency_measured_median_ms,
            Some(latency as f64),
            "{what}"
        );
        assert_eq!(row.latency_compensated_ms, latency as f64, "{what}");
    }
}

fn read_json(p: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(p).expect("json")).expect("parse")
}

#[test]
fn demo_fly_and_eval_report_the_same_flight() {
    let seed = 7_000_005u64;
    let d = tempfile::tempdir().expect("tmp");
    let skydrop = || Command::new(env!("CARGO_BIN_EXE_skydrop"));
    // demo
    let o = skydrop()
        .args([
            "demo",
            "--preset",
            "small",
            "--seed",
            &seed.to_string(),
            "--out",
        ])
        .arg(d.path().join("demo"))
        .output()
        .expect("demo");
    assert_eq!(
        o.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let demo = read_json(&d.path().join("demo/result.json"));
    // eval
    let o = skydrop()
        .args([
            "eval",
            "--task",
            "mission",
            "--preset",
            "small",
            "--episodes",
            "1",
        ])
        .args(["--seed-base", &seed.to_string(), "--json"])
        .arg(d.path().join("eval.json"))
        .arg("--out")
        .arg(d.path().join("eval"))
        .output()
        .expect("eval");
    assert_eq!(
        o.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let csv = std::fs::read_to_string(d.path().join("eval/episodes.csv")).expect("csv");
    let mut rows = csv.lines();
    let head: Vec<&str> = rows.next().expect("header").split(',').collect();
    let row: Vec<&str> = rows.next().expect("row").split(',').collect();
    let col = |name: &str| -> f64 {
        let i = head.iter().position(|h| *h == name).expect(name);
        row[i].parse().expect(name)
    };
    // fly, against a lockstep SITL of the same seed (in-process, on a loopback UDP port)
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()
        .expect("runtime");
    let mut fc = skydrop_sitl::FcConfig::new(Preset::Small);
    fc.lockstep = true;
    let sc = fc.generate(seed, StartKind::Guidance);
    let mut c = skydrop_sitl::ServerConfig::new(fc, sc);
    c.tcp = vec![];
    c.out = vec![];
    c.udpin = vec!["127.0.0.1:0".parse().expect("addr")];
    let server = rt.block_on(skydrop_sitl::Server::bind(c)).expect("bind");
    let udp = server.addrs().udpin[0];
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let srv = rt.spawn(server.run(async {
        let _ = stop_rx.await;
    }));
    let o = skydrop()
        .args([
            "fly",
            "--connect",
            &format!("udpout:{udp}"),
            "--preset",
            "small",
            "--out",
        ])
        .arg(d.path().join("fly"))
        .output()
        .expect("fly");
    let _ = stop_tx.send(());
    let _ = rt.block_on(srv);
    assert_eq!(
        o.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let fly = read_json(&d.path().join("fly/result.json"));
    for r in [&demo, &fly] {
        assert_eq!(r["impact_error_source"], "vehicle", "{r}");
        assert_eq!(
            r["reported_impact_error_m"].as_f64(),
            Some(col("real_impact_error_m")),
            "{r}"
        );
        assert_eq!(
            r["predicted_impact_error_m"].as_f64(),
            Some(col("predicted_impact_error_m")),
            "{r}"
        );
        assert_eq!(
            r["flight_time_s"].as_f64(),
            Some(col("flight_time_s")),
            "{r}"
        );
        assert_eq!(
            r["release"]["time_s"].as_f64(),
            Some(col("flight_time_s")),
            "{r}"
        );
        assert_eq!(
            r["min_threat_edge_m"].as_f64(),
            Some(col("min_threat_edge_m")),
            "{r}"
        );
        // The release columns are fly's release state, number for number.
        for (key, column) in [
            ("n_m", "release_n_m"),
            ("e_m", "release_e_m"),
            ("alt_m", "release_alt_m"),
            ("vn_m_s", "release_vn_m_s"),
            ("ve_m_s", "release_ve_m_s"),
            ("nz", "release_nz"),
            ("wind_n_m_s", "release_wind_n_m_s"),
            ("wind_e_m_s", "release_wind_e_m_s"),
        ] {
            assert_eq!(r["release"][key].as_f64(), Some(col(column)), "{key}: {r}");
        }
    }
    // The impact offsets are the reported error's components.
    let (n, e) = (col("real_impact_n_m"), col("real_impact_e_m"));
    assert!(
        (n.hypot(e) - col("real_impact_error_m")).abs() < 0.01,
        "({n}, {e}) against {}",
        col("real_impact_error_m")
    );
    // The payload fell for about the ballistic fall time of the release height (the report
    // comes with the first burst after ground contact).
    let fall = col("fall_time_s");
    let h = col("release_alt_m");
    assert!(
        fall > (2.0 * h / 9.81).sqrt() && fall < 3.0 * (2.0 * h / 9.81).sqrt(),
        "fall {fall} s from {h} m"
    );
    assert_eq!(demo["release"], fly["release"]);
}
