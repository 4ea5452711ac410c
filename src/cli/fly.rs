//! `skydrop fly` and `skydrop demo`: their flags, the policies they fly, the flight and its
//! outputs (result.json, trajectory.png, flight.tlog).

use super::*;
use crate::latency::LinkLatency;

/// `skydrop demo`.
#[derive(Debug, Clone, clap::Args)]
pub struct DemoArgs {
    /// Policy and outputs.
    #[command(flatten)]
    pub p: PolicyArgs,
    /// Scenario seed (the same seed gives the same scenario in skydrop-sitl, train and eval).
    #[arg(long, default_value_t = 0)]
    pub seed: u32,
    /// The built-in SITL's flight envelope.
    #[command(flatten)]
    pub envelope: skydrop_sitl::envelope::EnvelopeArgs,
    /// Release this many ms before the predicted instant (as `fly`; e.g. 2x --latency-ms).
    #[arg(long, default_value_t = 0)]
    pub release_lead_ms: u32,
    /// The link latency to compensate (as `fly`): `auto` measures it by TIMESYNC, MS fixes
    /// it, 0 turns compensation off.
    #[arg(long, value_name = "auto|MS", default_value = "auto", value_parser = LinkLatency::parse)]
    pub link_latency_ms: LinkLatency,
}

/// `skydrop fly`.
#[derive(Debug, Clone, clap::Args)]
pub struct FlyArgs {
    /// Connection: udpin:ADDR:PORT, udpout:HOST:PORT, tcpin:ADDR:PORT, tcp:HOST:PORT, serial:PATH:BAUD.
    #[arg(long)]
    pub connect: String,
    /// Policy and outputs.
    #[command(flatten)]
    pub p: PolicyArgs,
    /// Mission item to use as the target (default: the first NAV_WAYPOINT with seq >= 1).
    #[arg(long)]
    pub target_seq: Option<u16>,
    /// Upload this scenario's target and threats (TOML, as skydrop-sitl --scenario) first.
    #[arg(long)]
    pub mission: Option<PathBuf>,
    /// Never change the vehicle's mode (the operator selects GUIDED).
    #[arg(long)]
    pub no_mode_change: bool,
    /// The autopilot: `auto` (its HEARTBEAT's `autopilot` field), `ardupilot` or `px4`.
    #[arg(long, value_enum, default_value = "auto")]
    pub autopilot: AutopilotArg,
    /// Turn setpoint form (`auto`: bank on ArduPilot, path on PX4).
    #[arg(long, value_enum, default_value = "auto")]
    pub setpoint: SetpointArg,
    /// Release: `gripper` (MAV_CMD_DO_GRIPPER) or `servo:N:PWM` (MAV_CMD_DO_SET_SERVO).
    #[arg(long, default_value = "gripper", value_parser = parse_release)]
    pub release: ReleaseMethod,
    /// Release this many ms before the predicted instant (link and gripper latency; with
    /// --link-latency-ms, the gripper's alone).
    #[arg(long, default_value_t = 0)]
    pub release_lead_ms: u32,
    /// The link's one-way latency (telemetry this old, setpoints and the release acting this
    /// late, e.g. a telemetry radio's): the policies decide, and the release is timed, from
    /// the state predicted for when a command sent now acts, under the commands still in
    /// flight. `auto` (the default) measures it all flight long by TIMESYNC round trips (a
    /// vehicle that does not answer is flown uncompensated, with a warning); MS fixes it;
    /// 0 = decide on the telemetry as it comes.
    #[arg(long, value_name = "auto|MS", default_value = "auto", value_parser = LinkLatency::parse)]
    pub link_latency_ms: LinkLatency,
    /// Impact predictor: `live-mean` (the default: the fall recomputed on every fix from the
    /// air speed |v - wind| and the height, in the mean wind, the WIND low-pass filtered with
    /// a 600 s time constant: a gust goes on through the fall), `estimated` (the same in the
    /// companion's own mean-wind estimate, the wind triangle from ground velocity, heading and
    /// airspeed, with the pitot's scale and the heading's lag found, fused with WIND, the
    /// wind's memory 300 s, 20 s while it shifts: robust to a WIND that starts wrong,
    /// converges or is biased), `live` (in the newest WIND, the gust of the moment included)
    /// or `cached` (the fall and wind read once at the start, as training uses).
    #[arg(long, value_enum, default_value = "live-mean")]
    pub impact_model: ImpactModelArg,
    /// Before the mission, watch a real-time vehicle this long (s of vehicle time) for the
    /// companion's wind estimate, or until its heading has swept two full turns: an
    /// autopilot loitering in GUIDED shows the pitot's scale apart from the wind (the
    /// triangle cannot tell them apart in straight flight). 0 (the default) starts at once;
    /// ignored in lockstep. Useful with `--impact-model estimated` right after take-off.
    #[arg(long, value_name = "S", default_value_t = 0.0)]
    pub wind_observe_s: f64,
    /// Own MAVLink system id.
    #[arg(long, default_value_t = 255)]
    pub sysid: u8,
    /// Own MAVLink component id (191 = onboard computer).
    #[arg(long, default_value_t = 191)]
    pub compid: u8,
    /// MAVLink 2 signing key (64 hex digits): outgoing frames signed, signatures required.
    #[arg(long, value_parser = parse_key_arg)]
    pub signing_key: Option<[u8; 32]>,
    /// Abort (RTL) when closer than this to a threat's edge, m.
    #[arg(long, default_value_t = 0.0)]
    pub threat_margin: f64,
    /// Abort (RTL) when closer than this to the mission area's edge, m.
    #[arg(long, default_value_t = 0.0)]
    pub area_margin: f64,
    /// Give up with link_lost after this many seconds without the autopilot.
    #[arg(long, default_value_t = 30.0)]
    pub link_timeout: f64,
}

fn parse_release(s: &str) -> Result<ReleaseMethod, String> {
    if s == "gripper" {
        return Ok(ReleaseMethod::Gripper);
    }
    let parts: Vec<&str> = s.split(':').collect();
    if parts.len() == 3 && parts[0] == "servo" {
        let ch = parts[1]
            .parse::<u16>()
            .map_err(|_| format!("servo channel `{}` is not a number", parts[1]))?;
        let pwm = parts[2]
            .parse::<u16>()
            .map_err(|_| format!("PWM `{}` is not a number", parts[2]))?;
        return Ok(ReleaseMethod::Servo(ch, pwm));
    }
    Err(format!("`{s}`: expected gripper or servo:N:PWM"))
}

/// The two task policies of a mission and how to describe them.
pub struct Policies {
    /// Guidance policy.
    pub guidance: Box<dyn TaskPolicy>,
    /// Aiming policy.
    pub aiming: Box<dyn TaskPolicy>,
    /// Model or expert.
    pub kind: PolicyKind,
    /// Model paths, for result.json.
    pub desc: Option<String>,
}

/// Loads the policies the flags ask for; Err is a message for exit code 3.
pub fn load_policies(p: &PolicyArgs, cfg: &PresetConfig) -> Result<Policies, String> {
    let preset: Preset = p.preset.into();
    let (g_path, a_path) = match &p.model {
        Some(m) => {
            let name = m.file_name().and_then(|n| n.to_str()).unwrap_or_default();
            let a = if name.contains("guidance") {
                m.with_file_name(name.replace("guidance", "aiming"))
            } else {
                default_model_path(preset, Task::Aiming)
            };
            (m.clone(), a)
        }
        None => (
            default_model_path(preset, Task::Guidance),
            default_model_path(preset, Task::Aiming),
        ),
    };
    let want_model = match p.policy {
        Some(PolicyArg::Model) => true,
        Some(PolicyArg::Expert | PolicyArg::Tangent) => false,
        None => p.model.is_some() || (g_path.exists() && a_path.exists()),
    };
    if want_model {
        let g = ModelPolicy::load(&g_path, cfg, Task::Guidance).map_err(|e| e.to_string())?;
        let a = ModelPolicy::load(&a_path, cfg, Task::Aiming).map_err(|e| e.to_string())?;
        eprintln!("policy: model {} + {}", g_path.display(), a_path.display());
        Ok(Policies {
            guidance: Box::new(g),
            aiming: Box::new(a),
            kind: PolicyKind::Model,
            desc: Some(format!("{},{}", g_path.display(), a_path.display())),
        })
    } else {
        let (guide, kind) = if p.policy == Some(PolicyArg::Tangent) {
            (Guide::Tangent, PolicyKind::Tangent)
        } else {
            (Guide::Expert, PolicyKind::Expert)
        };
        if p.policy.is_none() {
            let missing: Vec<String> = [&g_path, &a_path]
                .iter()
                .filter(|p| !p.exists())
                .map(|p| p.display().to_string())
                .collect();
            eprintln!(
                "policy: expert (no trained pair for preset {preset}: {} absent)",
                missing.join(" and ")
            );
        } else {
            eprintln!("policy: {}", guide.name());
        }
        Ok(Policies {
            guidance: Box::new(ExpertPolicy {
                task: Task::Guidance,
                nz_max: cfg.nz_max,
                guide,
                tangent_margin: TANGENT_MARGIN_TURN_RADII,
            }),
            aiming: Box::new(ExpertPolicy {
                task: Task::Aiming,
                nz_max: cfg.nz_max,
                guide,
                tangent_margin: TANGENT_MARGIN_TURN_RADII,
            }),
            kind,
            desc: None,
        })
    }
}

/// Writes result.json and trajectory.png into `dir`.
pub fn write_outputs(dir: &Path, r: &FlightReport) -> anyhow::Result<()> {
    use anyhow::Context;
    r.result
        .write_json(&dir.join("result.json"))
        .context("writing result.json")?;
    if let Some(g) = &r.geom {
        let plot = TrajectoryPlot {
            title: format!(
                "skydrop {} — {} ({})",
                r.result.preset,
                r.result.outcome,
                r.result.policy.name()
            ),
            info: vec![
                format!("flight time {:.1} s", r.result.flight_time_s),
                match r.result.impact_error_m {
                    Some(e) => {
                        format!("impact error {e:.1} m ({:?})", r.result.impact_error_source)
                            .to_lowercase()
                    }
                    None => "not released".into(),
                },
            ],
            threats: g.threats.clone(),
            influence_m: 0.0,
            d_sensor_m: g.d_sensor_m,
            start: r.track.first().map(|t| [t.n, t.e]).unwrap_or([0.0, 0.0]),
            target: g.target,
            r_tgt_m: g.r_tgt_m,
            r_fine_m: g.r_fine_m,
            track: r.track.clone(),
            release: r.release_ne,
            payload_path: r.payload_path.iter().map(|p| [p[0], p[1]]).collect(),
            impact: r.impact_ne,
        };
        plot_trajectory(&dir.join("trajectory.png"), &plot).context("writing trajectory.png")?;
    }
    Ok(())
}

/// Prints the final summary.
pub fn summary(r: &FlightResult) {
    let f = |v: Option<f64>| v.map(|x| format!("{x:.1} m")).unwrap_or_else(|| "-".into());
    eprintln!(
        "outcome: {} (success: {})  flight time {:.1} s  predicted impact error {}  reported {}",
        r.outcome,
        r.success,
        r.flight_time_s,
        f(r.predicted_impact_error_m),
        f(r.reported_impact_error_m)
    );
}

fn exit_for(r: &FlightResult) -> i32 {
    if r.success {
        0
    } else if r.outcome == crate::output::Outcome::NoDrop {
        EXIT_NO_DROP
    } else {
        EXIT_FAILED
    }
}

fn fly_config(p: &PolicyArgs, pol: &Policies, cfg: PresetConfig) -> FlyConfig {
    FlyConfig {
        min_hit_probability: p.drop.min_hit_probability,
        max_passes: p.drop.max_passes,
        policy: pol.kind,
        model_desc: pol.desc.clone(),
        ..FlyConfig::new(cfg)
    }
}

fn prepare_out(dir: &Option<PathBuf>) -> Result<Option<TlogWriter>, String> {
    match dir {
        Some(d) => {
            std::fs::create_dir_all(d)
                .map_err(|e| format!("cannot create {}: {e}", d.display()))?;
            TlogWriter::create(d.join("flight.tlog"))
                .map(Some)
                .map_err(|e| format!("cannot create flight.tlog: {e}"))
        }
        None => Ok(None),
    }
}

/// `skydrop fly`.
pub async fn run_fly(a: FlyArgs) -> i32 {
    report(fly(a).await)
}

async fn fly(a: FlyArgs) -> Result<i32, CliError> {
    let conn = Conn::parse(&a.connect).map_err(CliError::usage)?;
    let preset: Preset = a.p.preset.into();
    let cfg = preset.config();
    let mut drop_alt = crate::mission::DropAlt::default();
    let upload = match &a.mission {
        Some(path) => {
            let f = ScenarioFile::load(path).map_err(CliError::usage)?;
            drop_alt.min_m = f.drop_alt_min_m;
            drop_alt.max_m = f.drop_alt_max_m;
            Some((
                Ned {
                    n: f.target.n,
                    e: f.target.e,
                    d: -f.alt_m,
                },
                f.threats.clone(),
            ))
        }
        None => None,
    };
    let mut pol = load_policies(&a.p, &cfg).map_err(CliError::cannot)?;
    let tlog = prepare_out(&a.p.out).map_err(CliError::cannot)?;
    // The flags over the mission file's keys, bound by bound.
    drop_alt.min_m = a.p.drop.drop_alt.min_m.or(drop_alt.min_m);
    drop_alt.max_m = a.p.drop.drop_alt.max_m.or(drop_alt.max_m);
    let drop_alt = drop_alt.checked().map_err(CliError::Usage)?;
    let mut fc = fly_config(&a.p, &pol, cfg);
    fc.drop_alt = drop_alt;
    fc.target_seq = a.target_seq;
    fc.upload = upload;
    fc.no_mode_change = a.no_mode_change;
    fc.setpoint = match a.setpoint {
        SetpointArg::Auto => None,
        SetpointArg::Bank => Some(SetpointForm::Bank),
        SetpointArg::YawRate => Some(SetpointForm::YawRate),
        SetpointArg::Path => Some(SetpointForm::Path),
    };
    fc.autopilot = match a.autopilot {
        AutopilotArg::Auto => None,
        AutopilotArg::Ardupilot => Some(companion::Autopilot::Ardupilot),
        AutopilotArg::Px4 => Some(companion::Autopilot::Px4),
    };
    fc.release = a.release;
    fc.release_lead_ms = a.release_lead_ms;
    fc.link_latency = a.link_latency_ms;
    fc.impact_model = a.impact_model;
    fc.wind_observe_s = if a.wind_observe_s.is_finite() {
        a.wind_observe_s.max(0.0)
    } else {
        0.0
    };
    fc.threat_margin_m = a.threat_margin;
    fc.area_margin_m = a.area_margin;
    fc.link_timeout = Duration::from_secs_f64(a.link_timeout.max(1.0));
    let s = Session::open(&conn, a.sysid, a.compid, a.signing_key, tlog)
        .await
        .map_err(CliError::cannot)?;
    // Ctrl-C ends the flight `aborted`: the vehicle goes to LOITER and result.json is written.
    let rep = companion::fly_until(
        s,
        &fc,
        None,
        pol.guidance.as_mut(),
        pol.aiming.as_mut(),
        async {
            let _ = tokio::signal::ctrl_c().await;
        },
    )
    .await;
    finish(rep, &a.p.out)
}

/// A flight's report: the summary, the outputs, the exit code (0 success, 1 failed).
fn finish(
    rep: Result<FlightReport, companion::FlyError>,
    out: &Option<PathBuf>,
) -> Result<i32, CliError> {
    let r = rep.map_err(CliError::cannot)?;
    summary(&r.result);
    if let Some(d) = out {
        // The flight happened: a failed write is reported but does not change its verdict.
        if let Err(e) = write_outputs(d, &r) {
            eprintln!("error: {e:#}");
        }
    }
    Ok(exit_for(&r.result))
}

/// `skydrop demo`: SITL in-process, lockstep over loopback UDP.
pub async fn run_demo(a: DemoArgs) -> i32 {
    report(demo(a).await)
}

async fn demo(a: DemoArgs) -> Result<i32, CliError> {
    let drop_alt = a.p.drop.drop_alt.drop_alt()?;
    let preset: Preset = a.p.preset.into();
    let cfg = preset.config();
    let mut pol = load_policies(&a.p, &cfg).map_err(CliError::cannot)?;
    let tlog = prepare_out(&a.p.out).map_err(CliError::cannot)?;
    let mut sim = SimParams::default();
    a.envelope.apply(&mut sim);
    let sitl = crate::demo::start_sitl(preset, sim, a.seed)
        .await
        .map_err(|e| CliError::cannot(format!("cannot start the SITL: {e:#}")))?;
    eprintln!(
        "demo: preset {preset}, seed {}, SITL in lockstep at {}",
        a.seed, sitl.conn
    );
    let mut fc = fly_config(&a.p, &pol, cfg);
    fc.drop_alt = drop_alt;
    fc.seed = Some(a.seed as u64);
    fc.release_lead_ms = a.release_lead_ms;
    fc.link_latency = a.link_latency_ms;
    let conn = Conn::parse(&sitl.conn).map_err(CliError::cannot)?;
    let s = Session::open(&conn, 255, 191, None, tlog)
        .await
        .map_err(CliError::cannot)?;
    let rep = companion::fly(
        s,
        &fc,
        Some(true),
        pol.guidance.as_mut(),
        pol.aiming.as_mut(),
    )
    .await;
    sitl.stop().await;
    finish(rep, &a.p.out)
}
