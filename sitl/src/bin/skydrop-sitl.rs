//! `skydrop-sitl`: the fixed-wing SITL as a program (docs/design.md "Commands and files").
//!
//! Exit codes: 0 after Ctrl-C, 1 when an endpoint cannot be bound, 2 for usage errors (bad
//! flags or values, unreadable or invalid scenario/config files).

use anyhow::Context;
use clap::Parser;
use serde::Deserialize;
use skydrop_sitl::envelope::EnvelopeArgs;
use skydrop_sitl::fc::{default_loiter_radius, FcConfig, Personality};
use skydrop_sitl::geo::{Geodetic, Origin};
use skydrop_sitl::preset::Preset;
use skydrop_sitl::scenario::{ScenarioFile, SimParams, StartKind};
use skydrop_sitl::server::{parse_signing_key, Server, ServerConfig};
use std::net::{SocketAddr, ToSocketAddrs};
use std::path::PathBuf;
use std::time::Duration;

/// A fixed-wing SITL that speaks MAVLink 2 like ArduPlane (ardupilotmega dialect).
///
/// Starts airborne, armed, in LOITER at the scenario's start, serving the drop target as
/// mission item 1 and the threats as circular exclusion fences. Connect a GCS or the skydrop
/// companion over TCP (default 0.0.0.0:5760) or UDP (default out to 127.0.0.1:14550).
/// TIMESYNC is answered as ArduPilot does (through the simulated link latency). Telemetry is
/// exact unless `--sensors realistic`: then WIND reports a wind estimate that starts at
/// `--wind-est-start` and converges (time constant `--wind-est-tau`, faster in turns) and
/// VFR_HUD an airspeed 3% low with noise, as ArduPlane's do. `--wind-shift N,E` moves the
/// mean wind there from `--wind-shift-at` over `--wind-shift-over` seconds of the episode.
/// Stop with Ctrl-C.
#[derive(Debug, Parser)]
#[command(name = "skydrop-sitl", version)]
struct Cli {
    /// Scenario preset: `paper` (80-120 m/s, 100 km area) or `small` (ArduPlane-class).
    #[arg(long, default_value = "paper", value_parser = parse_preset)]
    preset: Preset,
    /// Fly this hand-written scenario (TOML, NED metres around home) instead of a generated one.
    #[arg(long, value_name = "FILE.toml")]
    scenario: Option<PathBuf>,
    /// Seed of the generated scenario (MAV_CMD_USER_1 resets to other seeds).
    #[arg(long, default_value_t = 0, value_name = "N")]
    seed: u32,
    /// Real-time speed-up: vehicle seconds per wall second (fractions allowed; SIM_SPEEDUP).
    #[arg(long, value_name = "X", conflicts_with = "lockstep", value_parser = parse_speedup)]
    speedup: Option<f64>,
    /// Lockstep: physics advances only per SET_ATTITUDE_TARGET (one 0.5 s decision) or
    /// MAV_CMD_USER_2, each answered by one telemetry burst; HEARTBEAT at 1 Hz wall time.
    #[arg(long)]
    lockstep: bool,
    /// TCP listen address (repeatable; any replaces the default 0.0.0.0:5760).
    #[arg(long, value_name = "ADDR:PORT", value_parser = parse_addr)]
    tcp: Vec<SocketAddr>,
    /// Stream to this UDP address and obey what comes back on the same socket (repeatable;
    /// any replaces the default udp:127.0.0.1:14550).
    #[arg(long, value_name = "udp:HOST:PORT", value_parser = parse_out)]
    out: Vec<SocketAddr>,
    /// Listen for UDP on this address and answer (and stream to) every sender.
    #[arg(long, value_name = "ADDR:PORT", value_parser = parse_addr)]
    udpin: Vec<SocketAddr>,
    /// Home (origin of the local frame, ground level): latitude, longitude (deg), altitude
    /// AMSL (m). Default ArduPilot SITL's CMAC: -35.363261,149.165230,584.
    #[arg(long, value_name = "LAT,LON,ALT", value_parser = parse_home, allow_hyphen_values = true)]
    home: Option<Geodetic>,
    /// The flight envelope (over `--config`'s `[sim]`).
    #[command(flatten)]
    envelope: EnvelopeArgs,
    /// MAVLink 2 signing key, 64 hex digits: outgoing frames signed, unsigned ones ignored.
    #[arg(long, value_name = "HEX", value_parser = parse_signing_key)]
    signing_key: Option<[u8; 32]>,
    /// Start in an aiming episode (on the R_tgt circle) instead of at home.
    #[arg(long)]
    aiming: bool,
    /// Simulator parameters file (TOML with a `[sim]` table of SimParams fields).
    #[arg(long, value_name = "FILE.toml")]
    config: Option<PathBuf>,
    /// The autopilot it presents itself as: `ardupilot` (ArduPlane: GUIDED, WIND) or `px4`
    /// (PX4 fixed-wing: OFFBOARD with its setpoint-stream rules, WIND_COV, bytewise integer
    /// parameters, the payload deliverer's gripper acks).
    #[arg(long, value_enum, default_value = "ardupilot")]
    personality: PersonalityArg,
    /// Write the scenario it would fly (`--seed`'s, or `--scenario`'s) to this TOML file, in
    /// the `--scenario` / `skydrop fly --mission` format, and exit.
    #[arg(long, value_name = "FILE.toml")]
    write_scenario: Option<PathBuf>,
}

/// `--personality`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum PersonalityArg {
    /// ArduPlane.
    Ardupilot,
    /// PX4 fixed-wing.
    Px4,
}

/// `--config` file contents.
#[derive(Debug, Default, Deserialize)]
#[serde(default, deny_unknown_fields)]
struct ConfigFile {
    /// Simulator parameters (eta_turn, tau, wind, gusts, latency and its jitter,
    /// randomisation ranges, the sensor model, a wind shift).
    sim: SimParams,
}

fn parse_preset(s: &str) -> Result<Preset, String> {
    s.parse()
}

fn parse_speedup(s: &str) -> Result<f64, String> {
    let v: f64 = s.parse().map_err(|_| format!("'{s}' is not a number"))?;
    if v.is_finite() && v > 0.0 && v <= 10_000.0 {
        Ok(v)
    } else {
        Err("speed-up must be in (0, 10000]".into())
    }
}

fn parse_addr(s: &str) -> Result<SocketAddr, String> {
    s.to_socket_addrs()
        .map_err(|e| format!("'{s}': {e} (expected ADDR:PORT)"))?
        .next()
        .ok_or_else(|| format!("'{s}' resolves to no address"))
}

fn parse_out(s: &str) -> Result<SocketAddr, String> {
    let rest = s
        .strip_prefix("udp:")
        .or_else(|| s.strip_prefix("udpout:"))
        .ok_or_else(|| format!("'{s}': expected udp:HOST:PORT"))?;
    parse_addr(rest)
}

fn floats<const N: usize>(s: &str, what: &str) -> Result<[f64; N], String> {
    let v: Vec<f64> = s
        .split(',')
        .map(|x| x.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .map_err(|_| format!("'{s}': expected {what}"))?;
    if v.len() != N || v.iter().any(|x| !x.is_finite()) {
        return Err(format!("'{s}': expected {what}"));
    }
    let mut a = [0.0; N];
    a.copy_from_slice(&v);
    Ok(a)
}

fn parse_home(s: &str) -> Result<Geodetic, String> {
    let [lat, lon, alt] = floats::<3>(s, "LAT,LON,ALT")?;
    if !(-90.0..=90.0).contains(&lat) || !(-180.0..=180.0).contains(&lon) {
        return Err(format!(
            "'{s}': latitude must be in [-90, 90], longitude in [-180, 180]"
        ));
    }
    Ok(Geodetic {
        lat_deg: lat,
        lon_deg: lon,
        alt_m: alt,
    })
}

/// A usage error found after parsing (files): message and exit code 2.
fn usage_exit(msg: impl std::fmt::Display) -> ! {
    eprintln!("error: {msg}");
    std::process::exit(2);
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .init();

    let mut fc = FcConfig::new(cli.preset);
    if let Some(p) = &cli.config {
        let text = std::fs::read_to_string(p).unwrap_or_else(|e| {
            usage_exit(format!("cannot read config file {}: {e}", p.display()))
        });
        let f: ConfigFile = toml::from_str(&text).unwrap_or_else(|e| {
            usage_exit(format!(
                "config file {}: {}",
                p.display(),
                e.to_string().trim()
            ))
        });
        fc.sim = f.sim;
    }
    cli.envelope.apply(&mut fc.sim);
    fc.home = cli.home.unwrap_or(Origin::CMAC);
    fc.lockstep = cli.lockstep;
    fc.speedup = cli.speedup.unwrap_or(1.0);
    fc.personality = match cli.personality {
        PersonalityArg::Ardupilot => Personality::ArduPlane,
        PersonalityArg::Px4 => Personality::Px4,
    };

    let scenario = match &cli.scenario {
        Some(path) => {
            let f = ScenarioFile::load(path).unwrap_or_else(|e| usage_exit(e));
            if f.preset != cli.preset {
                tracing::info!("scenario file is for preset {}; using its preset", f.preset);
                fc.preset = f.preset.config();
            }
            let mut s = f.to_scenario(&fc.preset, &fc.sim, fc.home.alt_m);
            if let Some(w) = cli.envelope.wind {
                s.wind_ne_m_s = w;
            }
            s
        }
        None => fc.generate(
            cli.seed as u64,
            if cli.aiming {
                StartKind::Aiming
            } else {
                StartKind::Guidance
            },
        ),
    };

    if let Some(path) = &cli.write_scenario {
        let f = skydrop_sitl::scenario::ScenarioFile::of_scenario(&scenario);
        let text = format!(
            "# skydrop scenario: preset {}, seed {} (skydrop-sitl --write-scenario)\n{}",
            scenario.preset,
            scenario.seed,
            toml::to_string(&f).unwrap_or_default()
        );
        if let Err(e) = std::fs::write(path, text) {
            usage_exit(format!("cannot write {}: {e}", path.display()));
        }
        eprintln!("wrote {}", path.display());
        return Ok(());
    }
    let mut cfg = ServerConfig::new(fc, scenario);
    if !cli.tcp.is_empty() {
        cfg.tcp = cli.tcp.clone();
    }
    if !cli.out.is_empty() {
        cfg.out = cli.out.clone();
    }
    cfg.udpin = cli.udpin.clone();
    cfg.signing_key = cli.signing_key;
    cfg.heartbeat_period = Duration::from_secs(1);

    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .context("tokio runtime")?;
    rt.block_on(async move {
        let s = &cfg.scenario;
        let summary = format!(
            "preset {} seed {} ({:?} start): V {:.1} m/s, h {:.0} m, target {:.0} m N {:.0} m E ({:.0} m away), {} threats, a_payload {:.0} m, wind ({:.1}, {:.1}) m/s{}, sensors {}, WP_LOITER_RAD {:.0} m",
            s.preset,
            s.seed,
            s.kind,
            s.airspeed_m_s,
            s.alt_m,
            s.target[0],
            s.target[1],
            (s.target[0] - s.start.n).hypot(s.target[1] - s.start.e),
            s.threats.len(),
            s.a_payload(),
            s.wind_ne_m_s[0],
            s.wind_ne_m_s[1],
            cfg.fc.sim.wind_shift().map_or(String::new(), |w| format!(
                " shifting to ({:.1}, {:.1}) m/s from {:.0} s over {:.0} s",
                w.to_ne_m_s[0], w.to_ne_m_s[1], w.at_s, w.over_s
            )),
            cfg.fc.sim.sensors.as_str(),
            default_loiter_radius(&cfg.fc.preset),
        );
        let mode = if cfg.fc.lockstep { "lockstep".to_string() } else { format!("real time x{}", cfg.fc.speedup) };
        let mode = match cfg.fc.personality {
            Personality::ArduPlane => mode,
            Personality::Px4 => format!("{mode}, as PX4"),
        };
        let signed = cfg.signing_key.is_some();
        let outs = cfg.out.clone();
        let server = match Server::bind(cfg).await {
            Ok(s) => s,
            Err(e) => {
                eprintln!("error: {e}");
                std::process::exit(1);
            }
        };
        let a = server.addrs();
        for t in &a.tcp {
            tracing::info!("listening on tcp:{t}");
        }
        for (o, l) in outs.iter().zip(&a.out_local) {
            tracing::info!("streaming to udp:{o} (from {l})");
        }
        for u in &a.udpin {
            tracing::info!("listening on udpin:{u}");
        }
        tracing::info!("{mode}{}; {summary}", if signed { ", signing on" } else { "" });
        let shutdown = async {
            let _ = tokio::signal::ctrl_c().await;
            tracing::info!("stopping");
        };
        server.run(shutdown).await
    })?;
    Ok(())
}
