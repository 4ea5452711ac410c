//! The flight-envelope flags every command shares (`skydrop-sitl`, `skydrop eval`,
//! `skydrop demo`): wind, per-episode wind speed, turn efficiency, bank lag, gusts and link latency
//! and its jitter, the sensor model and its wind estimate, a wind shift, parsed and checked once
//! and applied to [`SimParams`] (the `[sim]` table of the configs).

use crate::scenario::{GustFall, SimParams};
use crate::sensors::SensorModel;

/// `--wind`, `--wind-speed`, `--eta-turn`, `--tau-s`, `--gust-std`, `--gust-fall`,
/// `--latency-ms`, `--latency-jitter-ms`, `--sensors`, `--wind-est-start`, `--wind-est-tau`,
/// `--wind-shift`, `--wind-shift-at`, `--wind-shift-over`. Each is `None` when not given, and
/// then leaves [`SimParams`] as the caller made it.
#[derive(Debug, Clone, Default, PartialEq, clap::Args)]
pub struct EnvelopeArgs {
    /// Mean wind as the air's velocity N,E in m/s (where it blows to; SIM_WIND_N/E).
    #[arg(long, value_name = "N,E", value_parser = parse_wind, allow_hyphen_values = true,
          conflicts_with = "wind_speed")]
    pub wind: Option<[f64; 2]>,
    /// Per-episode wind: speed drawn from U[MIN, MAX] m/s, direction uniform
    /// (SIM_WSPD_MIN/MAX; the scenario seed draws it).
    #[arg(long, value_name = "MIN,MAX", value_parser = parse_speed_range)]
    pub wind_speed: Option<[f64; 2]>,
    /// Turn efficiency: achieved turn rate / (g N_z / V) (SIM_ETA_TURN; 1 = the ideal
    /// coordinated turn, ArduPlane measures 0.74).
    #[arg(long, value_name = "X", value_parser = parse_eta)]
    pub eta_turn: Option<f64>,
    /// Bank (N_z) response lag, s: the first-order time constant of the inner loop
    /// (SIM_TAU; the preset's tau by default: 0.7 s small, 0.5 s paper; ArduPlane's measures
    /// about 0.5 s after a 0.12 s dead time).
    #[arg(long, value_name = "S", value_parser = parse_tau)]
    pub tau_s: Option<f64>,
    /// Gust standard deviation per axis, m/s (SIM_GUST_STD; Gauss-Markov with correlation
    /// time SIM_GUST_TAU, 5 s).
    #[arg(long, value_name = "S", value_parser = parse_gust)]
    pub gust_std: Option<f64>,
    /// The air a released payload falls through (SIM_GUST_FALL): `evolving` (the default),
    /// the gust going on as the aircraft meets it (over a fall longer than the gust's
    /// correlation time its drift averages down, as in real air), or `held`, the release
    /// instant's wind and gust for the whole fall (the default until 2026-12-22).
    #[arg(long, value_enum, value_name = "held|evolving")]
    pub gust_fall: Option<GustFall>,
    /// Link latency, ms of vehicle time (SIM_LATENCY_MS): setpoints and releases act this
    /// late, telemetry describes the state this long ago (whole 20 ms steps).
    #[arg(long, value_name = "L", value_parser = parse_latency)]
    pub latency_ms: Option<f64>,
    /// Link latency jitter, ms (SIM_LAT_JITTER): each setpoint, release and TIMESYNC waits
    /// --latency-ms plus its own draw from U[0, J] (order kept), and each telemetry emission
    /// describes a state that much older; drawn from the scenario seed (0 = a fixed delay).
    #[arg(long, value_name = "J", value_parser = parse_jitter)]
    pub latency_jitter_ms: Option<f64>,
    /// What the telemetry reports (SIM_SENSORS): `truth`, the exact state, wind and airspeed,
    /// or `realistic`, ArduPlane-like estimates: WIND a wind estimate that starts at
    /// --wind-est-start and converges to the true wind with time constant --wind-est-tau
    /// (three times faster in a turn at the bank limit), VFR_HUD airspeed 3% low with noise
    /// (physics and the payload always fly the truth). Default: truth, or the config's.
    #[arg(long, value_enum, value_name = "truth|realistic")]
    pub sensors: Option<SensorModel>,
    /// Where the realistic wind estimate starts each episode, N,E in m/s of air velocity
    /// (SIM_WEST_N0/E0; default 0,0; ArduPlane's started near 1.3,0 in a 5 m/s wind from 270).
    #[arg(long, value_name = "N,E", value_parser = parse_wind, allow_hyphen_values = true)]
    pub wind_est_start: Option<[f64; 2]>,
    /// The realistic wind estimate's time constant in straight flight, s (SIM_WEST_TAU;
    /// default 60).
    #[arg(long, value_name = "S", value_parser = parse_wind_est_tau)]
    pub wind_est_tau: Option<f64>,
    /// Weather that changes: the mean wind moves linearly from --wind to this air velocity
    /// N,E in m/s, from episode time --wind-shift-at over --wind-shift-over seconds
    /// (SIM_WSHIFT_EN/N/E; the aircraft, the payload's fall and WIND all follow it).
    #[arg(long, value_name = "N,E", value_parser = parse_wind, allow_hyphen_values = true)]
    pub wind_shift: Option<[f64; 2]>,
    /// When the wind shift begins, s after the episode's start (SIM_WSHIFT_AT; default 60).
    #[arg(long, value_name = "S", value_parser = parse_shift_time)]
    pub wind_shift_at: Option<f64>,
    /// How long the wind shift takes, s (SIM_WSHIFT_T; default 30; 0 = a step).
    #[arg(long, value_name = "S", value_parser = parse_shift_time)]
    pub wind_shift_over: Option<f64>,
}

impl EnvelopeArgs {
    /// True when any flag was given.
    pub fn any(&self) -> bool {
        *self != Self::default()
    }

    /// Sets the given flags' fields of `sim` (a fixed value replaces its range).
    pub fn apply(&self, sim: &mut SimParams) {
        if let Some(w) = self.wind {
            sim.wind_ne_m_s = w;
            sim.wind_speed_range = None;
        }
        if let Some(r) = self.wind_speed {
            sim.wind_speed_range = Some(r);
        }
        if let Some(e) = self.eta_turn {
            sim.eta_turn = e;
            sim.eta_turn_range = None;
        }
        if let Some(t) = self.tau_s {
            sim.tau_s = Some(t);
            sim.tau_range = None;
        }
        if let Some(g) = self.gust_std {
            sim.gust_std_m_s = g;
            sim.gust_std_range = None;
        }
        if let Some(f) = self.gust_fall {
            sim.gust_fall = f;
        }
        if let Some(l) = self.latency_ms {
            sim.latency_ms = l;
            sim.latency_range_ms = None;
        }
        if let Some(j) = self.latency_jitter_ms {
            sim.latency_jitter_ms = j;
        }
        if let Some(m) = self.sensors {
            sim.sensors = m;
        }
        if let Some(w) = self.wind_est_start {
            sim.wind_est_start_ne_m_s = w;
        }
        if let Some(t) = self.wind_est_tau {
            sim.wind_est_tau_s = t;
        }
        if let Some(w) = self.wind_shift {
            sim.wind_shift_ne_m_s = Some(w);
        }
        if let Some(t) = self.wind_shift_at {
            sim.wind_shift_at_s = t;
        }
        if let Some(t) = self.wind_shift_over {
            sim.wind_shift_over_s = t;
        }
    }

    /// The flags as `skydrop` arguments (to pass them on to another command).
    pub fn to_args(&self) -> Vec<String> {
        let mut v = Vec::new();
        if let Some(w) = self.wind {
            v.push(format!("--wind={},{}", w[0], w[1]));
        }
        if let Some(r) = self.wind_speed {
            v.push(format!("--wind-speed={},{}", r[0], r[1]));
        }
        if let Some(e) = self.eta_turn {
            v.push(format!("--eta-turn={e}"));
        }
        if let Some(t) = self.tau_s {
            v.push(format!("--tau-s={t}"));
        }
        if let Some(g) = self.gust_std {
            v.push(format!("--gust-std={g}"));
        }
        if let Some(f) = self.gust_fall {
            v.push(format!("--gust-fall={}", f.as_str()));
        }
        if let Some(l) = self.latency_ms {
            v.push(format!("--latency-ms={l}"));
        }
        if let Some(j) = self.latency_jitter_ms {
            v.push(format!("--latency-jitter-ms={j}"));
        }
        if let Some(m) = self.sensors {
            v.push(format!("--sensors={}", m.as_str()));
        }
        if let Some(w) = self.wind_est_start {
            v.push(format!("--wind-est-start={},{}", w[0], w[1]));
        }
        if let Some(t) = self.wind_est_tau {
            v.push(format!("--wind-est-tau={t}"));
        }
        if let Some(w) = self.wind_shift {
            v.push(format!("--wind-shift={},{}", w[0], w[1]));
        }
        if let Some(t) = self.wind_shift_at {
            v.push(format!("--wind-shift-at={t}"));
        }
        if let Some(t) = self.wind_shift_over {
            v.push(format!("--wind-shift-over={t}"));
        }
        v
    }
}

fn pair(s: &str, what: &str) -> Result<[f64; 2], String> {
    let v: Vec<&str> = s.split(',').collect();
    match v.as_slice() {
        [a, b] => match (a.trim().parse::<f64>(), b.trim().parse::<f64>()) {
            (Ok(a), Ok(b)) if a.is_finite() && b.is_finite() => Ok([a, b]),
            _ => Err(format!("`{s}`: expected {what}")),
        },
        _ => Err(format!("`{s}`: expected {what}")),
    }
}

fn number(s: &str, what: &str, lo: f64, hi: f64) -> Result<f64, String> {
    match s.trim().parse::<f64>() {
        Ok(v) if v.is_finite() && (lo..=hi).contains(&v) => Ok(v),
        _ => Err(format!("`{s}`: expected {what} in [{lo}, {hi}]")),
    }
}

/// A bank lag in seconds, (0, 10].
pub fn parse_tau(s: &str) -> Result<f64, String> {
    match number(s, "a lag in seconds", 0.0, 10.0) {
        Ok(t) if t > 0.0 => Ok(t),
        Ok(_) => Err(format!("`{s}`: expected a lag in seconds in (0, 10]")),
        Err(e) => Err(e),
    }
}

/// `N,E` in m/s, at most 100 m/s.
pub fn parse_wind(s: &str) -> Result<[f64; 2], String> {
    let w = pair(s, "N,E in m/s, e.g. 0,5")?;
    if w[0].hypot(w[1]) > 100.0 {
        return Err(format!("`{s}`: wind above 100 m/s"));
    }
    Ok(w)
}

/// `MIN,MAX` in m/s, 0 <= MIN <= MAX <= 100.
pub fn parse_speed_range(s: &str) -> Result<[f64; 2], String> {
    let r = pair(s, "MIN,MAX in m/s, e.g. 0,15")?;
    if !(0.0 <= r[0] && r[0] <= r[1] && r[1] <= 100.0) {
        return Err(format!("`{s}`: need 0 <= MIN <= MAX <= 100 m/s"));
    }
    Ok(r)
}

fn parse_eta(s: &str) -> Result<f64, String> {
    number(s, "a turn efficiency", 0.05, 2.0)
}

fn parse_gust(s: &str) -> Result<f64, String> {
    number(s, "a gust std in m/s", 0.0, 50.0)
}

/// The largest latency anything takes, ms: SIM_LATENCY_MS, `--latency-ms`, a companion's
/// `--link-latency-ms` / `link_latency_ms`; and the largest jitter (SIM_LAT_JITTER,
/// `--latency-jitter-ms`).
pub const MAX_LATENCY_MS: f64 = 5000.0;

fn parse_latency(s: &str) -> Result<f64, String> {
    number(s, "a latency in ms", 0.0, MAX_LATENCY_MS)
}

fn parse_jitter(s: &str) -> Result<f64, String> {
    number(s, "a latency jitter in ms", 0.0, MAX_LATENCY_MS)
}

/// A wind-estimate time constant in seconds, [0.1, 3600] (SIM_WEST_TAU's range).
pub fn parse_wind_est_tau(s: &str) -> Result<f64, String> {
    number(s, "a time constant in seconds", 0.1, 3600.0)
}

/// A wind-shift time in seconds, [0, 86400] (SIM_WSHIFT_AT and SIM_WSHIFT_T's range).
pub fn parse_shift_time(s: &str) -> Result<f64, String> {
    number(s, "a time in seconds", 0.0, 86400.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flags_set_their_fields_and_replace_ranges() {
        let a = EnvelopeArgs {
            wind_speed: Some([0.0, 15.0]),
            eta_turn: Some(0.74),
            tau_s: Some(0.51),
            gust_std: Some(2.0),
            gust_fall: Some(GustFall::Evolving),
            latency_ms: Some(150.0),
            ..Default::default()
        };
        let mut sim = SimParams {
            eta_turn_range: Some([0.6, 1.0]),
            tau_range: Some([0.4, 0.9]),
            latency_range_ms: Some([0.0, 100.0]),
            ..Default::default()
        };
        a.apply(&mut sim);
        assert_eq!(sim.wind_speed_range, Some([0.0, 15.0]));
        assert_eq!((sim.eta_turn, sim.eta_turn_range), (0.74, None));
        assert_eq!((sim.tau_s, sim.tau_range), (Some(0.51), None));
        assert_eq!(sim.gust_std_m_s, 2.0);
        assert_eq!(sim.gust_fall, GustFall::Evolving);
        assert_eq!((sim.latency_ms, sim.latency_range_ms), (150.0, None));
        assert!(a.any() && !EnvelopeArgs::default().any());
        assert_eq!(
            a.to_args(),
            [
                "--wind-speed=0,15",
                "--eta-turn=0.74",
                "--tau-s=0.51",
                "--gust-std=2",
                "--gust-fall=evolving",
                "--latency-ms=150"
            ]
        );
    }

    #[test]
    fn bad_values_are_refused_with_the_expected_form() {
        assert!(parse_wind("3").unwrap_err().contains("N,E"));
        assert!(parse_wind("80,80").unwrap_err().contains("100"));
        assert!(parse_speed_range("10,5").is_err());
        assert!(parse_speed_range("-1,5").is_err());
        assert!(parse_eta("0").is_err());
        assert!(parse_gust("nan").is_err());
        assert!(parse_latency("-5").is_err());
        assert!(parse_tau("0").unwrap_err().contains("seconds"));
        assert!(parse_tau("inf").is_err());
        assert_eq!(parse_tau("0.51"), Ok(0.51));
        assert_eq!(parse_latency("150"), Ok(150.0));
    }

    #[test]
    fn sensor_and_wind_shift_flags_set_their_fields_and_round_trip() {
        use clap::Parser;
        #[derive(Debug, clap::Parser)]
        struct Cli {
            #[command(flatten)]
            envelope: EnvelopeArgs,
        }
        let args = [
            "--sensors",
            "realistic",
            "--wind-est-start",
            "1.3,-0.5",
            "--wind-est-tau",
            "45",
            "--wind-shift",
            "-3,4",
            "--wind-shift-at",
            "20",
            "--wind-shift-over",
            "0",
        ];
        let a = Cli::try_parse_from(std::iter::once("x").chain(args))
            .expect("parses")
            .envelope;
        assert!(a.any());
        let mut sim = SimParams::default();
        a.apply(&mut sim);
        assert_eq!(sim.sensors, SensorModel::Realistic);
        assert_eq!(sim.wind_est_start_ne_m_s, [1.3, -0.5]);
        assert_eq!(sim.wind_est_tau_s, 45.0);
        assert_eq!(sim.wind_shift_ne_m_s, Some([-3.0, 4.0]));
        assert_eq!((sim.wind_shift_at_s, sim.wind_shift_over_s), (20.0, 0.0));
        let back = a.to_args();
        assert_eq!(
            back,
            [
                "--sensors=realistic",
                "--wind-est-start=1.3,-0.5",
                "--wind-est-tau=45",
                "--wind-shift=-3,4",
                "--wind-shift-at=20",
                "--wind-shift-over=0"
            ]
        );
        let again = Cli::try_parse_from(std::iter::once("x".to_string()).chain(back))
            .expect("round trip parses")
            .envelope;
        assert_eq!(again, a);
        // Not given: the caller's SimParams stay as they were (truth unless set).
        let mut sim = SimParams {
            sensors: SensorModel::Realistic,
            ..Default::default()
        };
        EnvelopeArgs::default().apply(&mut sim);
        assert_eq!(sim.sensors, SensorModel::Realistic);
        assert_eq!(sim.wind_shift_ne_m_s, None);
        // Bad values.
        for bad in [
            ["--sensors", "exact"],
            ["--wind-est-tau", "0"],
            ["--wind-est-tau", "4000"],
            ["--wind-shift", "3"],
            ["--wind-shift-at", "-1"],
            ["--wind-shift-over", "nan"],
        ] {
            assert!(
                Cli::try_parse_from(std::iter::once("x").chain(bad)).is_err(),
                "{bad:?}"
            );
        }
    }

    #[test]
    fn the_jitter_flag_sets_its_field_and_passes_on() {
        let a = EnvelopeArgs {
            latency_ms: Some(100.0),
            latency_jitter_ms: Some(60.0),
            ..Default::default()
        };
        let mut sim = SimParams::default();
        a.apply(&mut sim);
        assert_eq!((sim.latency_ms, sim.latency_jitter_ms), (100.0, 60.0));
        assert_eq!(a.to_args(), ["--latency-ms=100", "--latency-jitter-ms=60"]);
        assert_eq!(parse_jitter("60"), Ok(60.0));
        for bad in ["-1", "nan", "inf", "5001"] {
            assert!(parse_jitter(bad).unwrap_err().contains("jitter"), "{bad}");
        }
    }
}
