//! The odds of a drop (issue 39): the prediction at every release, and no blind drops
//! (`--min-hit-probability`) in the envs and in `fly`.

use skydrop::companion::{fly, FlyConfig};
use skydrop::eval::{evaluate, EvalConfig, EvalTask, PolicySource};
use skydrop::expert::Guide;
use skydrop::latency::LinkLatency;
use skydrop::link::{Conn, Session};
use skydrop::mdp::Task;
use skydrop::output::Outcome;
use skydrop::policy::ExpertPolicy;
use skydrop_sitl::preset::Preset;
use skydrop_sitl::scenario::SimParams;
use std::time::Duration;

fn gusty() -> SimParams {
    SimParams {
        gust_std_m_s: 2.0,
        ..Default::default()
    }
}

fn config(min_hit: f64) -> EvalConfig {
    EvalConfig {
        task: EvalTask::Mission,
        preset: Preset::Small,
        policy: PolicySource::Expert(Guide::Expert),
        episodes: 60,
        seed_base: 9_000_000,
        link: None,
        threads: 1,
        tracks: 0,
        tangent_margin: 1.0,
        sim: gusty(),
        release_lead_ms: 0.0,
        link_latency: LinkLatency::Fixed(0.0),
        impact_model: skydrop::env::ImpactModel::LiveMean,
        personality: Default::default(),
        min_hit_probability: min_hit,
        max_passes: 1,
        drop_alt: Default::default(),
    }
}

fn eval(min_hit: f64) -> skydrop::eval::EvalResult {
    evaluate(&config(min_hit)).expect("evaluated")
}

/// Every release carries its predicted P(hit) and CEP50 (of the release state the telemetry
/// shows after it); with a threshold the releases whose odds, as the companion predicted
/// them before releasing, fall below it are kept (`no_drop`, no impact, the declined odds in
/// the row), and every other mission flies as before to the bit.
#[test]
fn releases_below_the_threshold_are_kept_and_the_rest_are_unchanged() {
    let all = eval(0.0);
    let picky = eval(0.9);
    let mut kept = 0;
    for (a, b) in all.rows.iter().zip(&picky.rows) {
        if a.real_impact_error_m.is_some() {
            let p = a.predicted_p_hit.expect("a release has its odds");
            assert!((0.0..=1.0).contains(&p));
            assert!(a.predicted_cep50_m.is_some_and(|c| c >= 0.0));
        }
        if b.outcome == Outcome::NoDrop {
            kept += 1;
            assert!(a.real_impact_error_m.is_some(), "episode {}", a.episode);
            assert!(
                b.predicted_p_hit.is_some_and(|p| p < 0.9),
                "episode {}",
                b.episode
            );
            assert_eq!(b.real_impact_error_m, None);
            assert!(!b.success);
        } else {
            assert_eq!(a.outcome, b.outcome, "episode {}", a.episode);
            assert_eq!(a.real_impact_error_m, b.real_impact_error_m);
            assert_eq!(a.predicted_p_hit, b.predicted_p_hit);
        }
    }
    assert!(kept > 0, "a 2 m/s gust leaves some drops below 0.9");
    let s = &picky.summary;
    assert_eq!(s.failures.get(&Outcome::NoDrop).copied(), Some(kept));
    assert!(s.success_rate <= all.summary.success_rate);
}

/// `fly` (the expert pair) against skydrop-sitl in lockstep in the 2 m/s gust of scenario
/// `seed`, with `FlyConfig` as `with` makes it from the test defaults.
async fn fly_expert_in_gust(
    seed: u32,
    with: impl FnOnce(FlyConfig) -> FlyConfig,
) -> skydrop::companion::FlightReport {
    let sitl = skydrop::demo::start_sitl(Preset::Small, gusty(), seed)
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
    let pc = Preset::Small.config();
    let c = with(FlyConfig {
        link_timeout: Duration::from_secs(5),
        seed: Some(seed as u64),
        status: false,
        ..FlyConfig::new(pc.clone())
    });
    let mut g = ExpertPolicy::expert(Task::Guidance, pc.nz_max);
    let mut a = ExpertPolicy::expert(Task::Aiming, pc.nz_max);
    let r = fly(s, &c, Some(true), &mut g, &mut a).await.expect("flown");
    sitl.stop().await;
    r
}

/// `fly` in the same gust with an impossible threshold goes round once (`--max-passes 2`)
/// and keeps the payload: `no_drop`, no release, result.json's `release_odds` saying what the
/// odds were and `passes` what they were on each pass.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn fly_keeps_the_payload_when_the_odds_are_too_low() {
    let r = fly_expert_in_gust(9_000_001, |c| FlyConfig {
        min_hit_probability: 1.0,
        max_passes: 2,
        ..c
    })
    .await;
    assert_eq!(r.result.outcome, Outcome::NoDrop, "{:?}", r.result);
    assert!(r.result.release.is_none());
    let odds = r.result.release_odds.expect("why it kept it");
    assert!(odds.p_hit < 1.0 && odds.gust_std_m_s > 0.5, "{odds:?}");
    let passes = &r.result.passes;
    assert_eq!(passes.len(), 2, "{passes:?}");
    for (i, p) in passes.iter().enumerate() {
        assert_eq!((p.pass, p.released), (i as u32 + 1, false));
        assert!(
            p.p_hit < 1.0 && p.cep50_m > 0.0 && p.r95_m > p.cep50_m,
            "{p:?}"
        );
    }
    assert_eq!(passes[1].p_hit, odds.p_hit);
}

/// `eval --max-passes 3`: a release declined on a pass goes round; missions then release on
/// a later pass, and a `no_drop` has used all three.
#[test]
fn declined_passes_go_round_for_another() {
    let mut c = config(0.9);
    c.max_passes = 3;
    let e = evaluate(&c).expect("evaluated");
    let later = e
        .rows
        .iter()
        .filter(|r| r.passes >= 2 && r.real_impact_error_m.is_some())
        .count();
    assert!(later > 0, "some missions release on a later pass");
    for r in &e.rows {
        assert!(
            (1..=3).contains(&r.passes),
            "episode {}: {}",
            r.episode,
            r.passes
        );
        if r.outcome == Outcome::NoDrop {
            assert_eq!(r.passes, 3, "episode {}", r.episode);
        }
    }
}

/// `eval --drop-alt-min-m` at the small preset's floor in a 2 m/s gust: guidance sinks to
/// it (the shortest fall drifts least), every release is made from there, and the impacts
/// scatter less than from the heights the missions started at.
#[test]
fn a_drop_height_floor_releases_from_the_floor_and_tightens_the_impacts() {
    let mut c = config(0.0);
    c.episodes = 40;
    let fixed = evaluate(&c).expect("evaluated");
    c.drop_alt = skydrop::mission::DropAlt {
        min_m: Some(80.0),
        max_m: None,
    };
    let low = evaluate(&c).expect("evaluated");
    let mut released = 0;
    for (a, b) in fixed.rows.iter().zip(&low.rows) {
        if let (Some(h0), Some(h)) = (a.release_alt_m, b.release_alt_m) {
            released += 1;
            assert!(h0 > 85.0, "episode {}: started at {h0}", a.episode);
            assert!(
                (h - 80.0).abs() <= skydrop::mission::height_tolerance_m(80.0),
                "{h}"
            );
        }
    }
    assert!(released >= 30, "{released}");
    let cep = |e: &skydrop::eval::EvalResult| e.summary.real_impact_cep50_m.expect("cep50");
    assert!(cep(&low) < cep(&fixed), "{} vs {}", cep(&low), cep(&fixed));
}

/// `fly` with a drop height range: the vehicle (skydrop-sitl in lockstep, ArduPlane's
/// GUIDED_CHANGE_ALTITUDE) is sent to the chosen height and releases there; result.json's
/// `drop_height` says so.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn fly_sinks_to_the_drop_height_before_aiming() {
    let r = fly_expert_in_gust(9_000_002, |c| FlyConfig {
        drop_alt: skydrop::mission::DropAlt {
            min_m: Some(90.0),
            max_m: Some(90.0),
        },
        ..c
    })
    .await;
    let d = r.result.drop_height.expect("drop_height");
    assert_eq!((d.min_m, d.max_m, d.chosen_m), (90.0, 90.0, Some(90.0)));
    let rel = r.result.release.as_ref().expect("released");
    // alt_m is above home.
    assert!(
        (rel.alt_m - 90.0).abs() <= skydrop::mission::height_tolerance_m(90.0),
        "{}",
        rel.alt_m
    );
}
