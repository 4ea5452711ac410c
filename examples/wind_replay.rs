//! Replays flight tlogs through the companion's wind estimator (src/wind.rs) and draws the
//! reported WIND, the estimate and the true wind over each flight (EXPERIMENTS section 10.2).
//!
//!   cargo run --release --example wind_replay -- OUT_PREFIX N,E LABEL=TLOG [LABEL=TLOG ...]
//!
//! N,E is the true mean wind (where the air moves to, m/s). Every GLOBAL_POSITION_INT of the
//! vehicle (system 1) is a fix, with the newest ATTITUDE yaw, VFR_HUD airspeed and (when one
//! came since the previous fix) WIND, as `skydrop fly` feeds the estimator. Writes
//! OUT_PREFIX.csv (label, t_s, wind_n, wind_e, est_n, est_e, airspeed_scale, yaw_lag_s per
//! fix) and OUT_PREFIX.png (north and east components against time).

use mavlink::dialects::ardupilotmega::MavMessage;
use plotters::prelude::*;
use skydrop::output::TlogReader;
use skydrop::wind::WindEstimator;
use std::io::Write;

static FONT_TTF: &[u8] = include_bytes!("../assets/DejaVuSans.ttf");

/// One fix of a replay.
struct Sample {
    t_s: f64,
    wind: [f64; 2],
    est: [f64; 2],
    k: f64,
    lag: f64,
}

fn replay(path: &str) -> Result<Vec<Sample>, String> {
    let reader = TlogReader::open(path).map_err(|e| format!("{path}: {e}"))?;
    let mut est = WindEstimator::new();
    let (mut yaw, mut airspeed, mut wind, mut fresh) = (None, None, [0.0; 2], false);
    let (mut out, mut t0) = (Vec::new(), None);
    for rec in reader {
        let rec = rec.map_err(|e| format!("{path}: {e}"))?;
        let mut rd = mavlink::MavlinkReader::new(&rec.frame[..]);
        let Ok((h, m)) = rd.read_any_message::<MavMessage>() else {
            continue;
        };
        if h.system_id != 1 {
            continue;
        }
        match m {
            MavMessage::ATTITUDE(a) => yaw = Some(a.yaw as f64),
            MavMessage::VFR_HUD(v) => airspeed = Some(v.airspeed as f64),
            MavMessage::WIND(w) => {
                // WIND's direction is where it blows from.
                wind = skydrop_sitl::fc::params::wind_ne_from(w.speed as f64, w.direction as f64);
                fresh = true;
            }
            MavMessage::GLOBAL_POSITION_INT(g) => {
                let t = g.time_boot_ms as u64;
                let t0 = *t0.get_or_insert(t);
                let ground = [g.vx as f64 / 100.0, g.vy as f64 / 100.0];
                let w = fresh.then_some(wind);
                fresh = false;
                if let Some(e) = est.update(t, ground, yaw, airspeed, w) {
                    out.push(Sample {
                        t_s: t.saturating_sub(t0) as f64 / 1000.0,
                        wind,
                        est: e.wind_ne,
                        k: e.airspeed_scale,
                        lag: e.yaw_lag_s,
                    });
                }
            }
            _ => {}
        }
    }
    if out.is_empty() {
        return Err(format!("{path}: no fixes of system 1"));
    }
    Ok(out)
}

fn main() {
    if let Err(e) = run() {
        eprintln!("wind_replay: {e}");
        std::process::exit(2);
    }
}

fn run() -> Result<(), String> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    if args.len() < 3 {
        return Err("usage: wind_replay OUT_PREFIX N,E LABEL=TLOG [LABEL=TLOG ...]".into());
    }
    let truth: Vec<f64> = args[1]
        .split(',')
        .map(|v| v.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .map_err(|e| format!("true wind {}: {e}", args[1]))?;
    let [tn, te] = truth[..] else {
        return Err(format!("true wind {}: give N,E", args[1]));
    };
    let mut runs = Vec::new();
    for a in &args[2..] {
        let (label, path) = a
            .split_once('=')
            .ok_or_else(|| format!("{a}: give LABEL=TLOG"))?;
        runs.push((label.to_string(), replay(path)?));
    }
    let csv = format!("{}.csv", args[0]);
    let mut f = std::fs::File::create(&csv).map_err(|e| format!("{csv}: {e}"))?;
    let mut text = String::from("label,t_s,wind_n,wind_e,est_n,est_e,airspeed_scale,yaw_lag_s\n");
    for (label, s) in &runs {
        for x in s {
            text.push_str(&format!(
                "{label},{:.2},{:.3},{:.3},{:.3},{:.3},{:.4},{:.3}\n",
                x.t_s, x.wind[0], x.wind[1], x.est[0], x.est[1], x.k, x.lag
            ));
        }
    }
    f.write_all(text.as_bytes())
        .map_err(|e| format!("{csv}: {e}"))?;
    let png = format!("{}.png", args[0]);
    plotters::style::register_font("sans-serif", FontStyle::Normal, FONT_TTF)
        .map_err(|_| "the bundled font was rejected".to_string())?;
    draw(&png, [tn, te], &runs).map_err(|e| format!("{png}: {e}"))?;
    println!("wrote {csv} and {png}");
    Ok(())
}

type DrawResult = Result<(), Box<dyn std::error::Error>>;

fn draw(png: &str, truth: [f64; 2], runs: &[(String, Vec<Sample>)]) -> DrawResult {
    let root = BitMapBackend::new(png, (1000, 800)).into_drawing_area();
    root.fill(&WHITE)?;
    let panels = root.split_evenly((2, 1));
    let colours = [
        RGBColor(31, 119, 180),
        RGBColor(214, 39, 40),
        RGBColor(44, 160, 44),
    ];
    let t_max = runs
        .iter()
        .flat_map(|(_, s)| s.iter().map(|x| x.t_s))
        .fold(1.0f64, f64::max);
    for (axis, panel) in panels.iter().enumerate() {
        let name = ["north", "east"][axis];
        let vals = runs
            .iter()
            .flat_map(|(_, s)| s.iter().flat_map(move |x| [x.wind[axis], x.est[axis]]))
            .chain([truth[axis]]);
        let (lo, hi) = vals.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| {
            (a.min(v), b.max(v))
        });
        let pad = ((hi - lo) * 0.1).max(0.5);
        let mut chart = ChartBuilder::on(panel)
            .caption(
                format!("wind {name}, m/s: reported WIND (thin), companion estimate (thick), truth (black)"),
                ("sans-serif", 18),
            )
            .margin(10)
            .x_label_area_size(35)
            .y_label_area_size(50)
            .build_cartesian_2d(0.0..t_max, (lo - pad)..(hi + pad))?;
        chart
            .configure_mesh()
            .x_desc("s since the first fix")
            .label_style(("sans-serif", 14))
            .draw()?;
        chart.draw_series(LineSeries::new(
            [(0.0, truth[axis]), (t_max, truth[axis])],
            BLACK.stroke_width(2),
        ))?;
        for (i, (label, s)) in runs.iter().enumerate() {
            let c = colours[i % colours.len()];
            chart.draw_series(LineSeries::new(
                s.iter().map(|x| (x.t_s, x.wind[axis])),
                c.stroke_width(1),
            ))?;
            chart
                .draw_series(LineSeries::new(
                    s.iter().map(|x| (x.t_s, x.est[axis])),
                    c.stroke_width(3),
                ))?
                .label(label.clone())
                .legend(move |(x, y)| PathElement::new([(x, y), (x + 20, y)], c.stroke_width(3)));
        }
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .label_font(("sans-serif", 14))
            .draw()?;
    }
    root.present()?;
    Ok(())
}
