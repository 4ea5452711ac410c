//! `skydrop._skydrop`: the Rust envs of `skydrop train` and `skydrop eval` for Python, not a
//! re-implementation. The Gymnasium classes (`skydrop.gym`) wrap these.
//!
//! - [`Env`]: one episode driver (`skydrop::env::Env`) offline or over a lockstep SITL link,
//!   for one task (guidance, aiming) or a whole mission (guidance, hand-over, aiming,
//!   release, the payload falling in the SITL);
//! - [`VecEnv`]: N offline envs stepped in one call with the GIL released;
//! - [`payload_fall`]: the SITL's ballistic model, to judge a release afterwards (from
//!   `result.json`'s release state) against an autopilot that does not drop a payload;
//! - [`export_actor`]: a Python-trained actor as safetensors + model card that `skydrop eval`
//!   and `skydrop fly` load (checked by loading it back).

use numpy::{
    PyArray1, PyArray2, PyArrayMethods, PyReadonlyArray1, PyReadonlyArray2, PyUntypedArrayMethods,
};
use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyBytes, PyDict};
use skydrop::env::{EnvConfig, EnvError, ImpactModel, LinkEnv, OfflineEnv, Port, StepOut};
use skydrop::expert::{self, Guide, TANGENT_MARGIN_TURN_RADII};
use skydrop::mdp::{self, ObsSpec, Outcome, RewardParams, Task};
use skydrop::output::{render_trajectory_rgb, TrackPoint, TrajectoryPlot};
use skydrop::policy::{ActionCard, ModelCard, ModelPolicy, ObsCard};
use skydrop_sitl::envelope::MAX_LATENCY_MS;
use skydrop_sitl::preset::{Preset, PresetConfig};
use skydrop_sitl::scenario::SimParams;
use std::collections::HashMap;
use std::path::Path;

fn value_err(m: impl std::fmt::Display) -> PyErr {
    PyValueError::new_err(m.to_string())
}

fn env_err(e: EnvError) -> PyErr {
    PyRuntimeError::new_err(e.to_string())
}

fn parse_preset(s: &str) -> PyResult<Preset> {
    s.parse::<Preset>().map_err(value_err)
}

fn parse_task(s: &str) -> PyResult<Task> {
    match s {
        "guidance" => Ok(Task::Guidance),
        "aiming" => Ok(Task::Aiming),
        _ => Err(value_err(format!(
            "unknown task '{s}' (expected guidance or aiming)"
        ))),
    }
}

fn parse_spec(s: &str) -> PyResult<ObsSpec> {
    serde_json::from_value(serde_json::Value::String(s.into())).map_err(|_| {
        value_err(format!(
            "unknown obs_spec '{s}' (expected eq10, eq10+width, eq11, eq11+impact or eq11+impact+fine)"
        ))
    })
}

/// `reward`: a JSON object of RewardParams fields (`kind`, `potential_scale`, `lambda_adv`, `precision`,
/// `gamma`).
fn parse_reward(json: &str) -> PyResult<RewardParams> {
    serde_json::from_str(json).map_err(|e| value_err(format!("reward: {e}")))
}

/// `sim`: a JSON object of `[sim]` fields (SimParams).
fn parse_sim(json: &str) -> PyResult<SimParams> {
    serde_json::from_str(json).map_err(|e| value_err(format!("sim: {e}")))
}

/// The companion's settings of `fly` / `train`, checked: `link_latency_ms`
/// (`--link-latency-ms`, 0..=5000 ms) and `impact_model` (`--impact-model`: `cached`, `live`
/// or `live-mean`).
fn parse_companion(link_latency_ms: f64, impact_model: &str) -> PyResult<(f64, ImpactModel)> {
    if !(0.0..=MAX_LATENCY_MS).contains(&link_latency_ms) {
        return Err(value_err(format!(
            "link_latency_ms {link_latency_ms}: 0..={MAX_LATENCY_MS} ms"
        )));
    }
    let model = serde_json::from_value(serde_json::Value::from(impact_model))
        .map_err(|e| value_err(format!("impact_model: {e}")))?;
    Ok((link_latency_ms, model))
}

/// The env of `skydrop train` (TrainConfig::env_config): preset, task, reward, observation
/// spec, simulator parameters and the companion's settings.
fn env_config(
    preset: Preset,
    task: Task,
    reward: RewardParams,
    spec: Option<ObsSpec>,
    sim: SimParams,
    (link_latency_ms, impact_model): (f64, ImpactModel),
) -> PyResult<EnvConfig> {
    let mut c = EnvConfig::new(preset, task, reward);
    c.sim = sim;
    c.link_latency = skydrop::latency::LinkLatency::Fixed(link_latency_ms);
    c.impact_model = impact_model;
    if let Some(s) = spec {
        if s.task() != task {
            return Err(value_err(format!(
                "obs_spec {} is not a {} observation",
                s.name(),
                task.name()
            )));
        }
        c.obs_spec = s;
    }
    Ok(c)
}

enum Inner {
    Offline(Box<OfflineEnv>),
    Link(Box<LinkEnv>),
}

macro_rules! with_env {
    ($inner:expr, $e:ident => $body:expr) => {
        match $inner {
            Inner::Offline($e) => $body,
            Inner::Link($e) => $body,
        }
    };
}

/// Everything one step tells Python besides the observation.
struct StepInfo {
    reward: f64,
    terminated: bool,
    truncated: bool,
    outcome: Option<Outcome>,
    release_err: Option<f64>,
    real_impact: Option<f64>,
    handed_over: bool,
    success: Option<bool>,
}

/// One skydrop env (see the module doc).
#[pyclass(unsendable, module = "skydrop._skydrop")]
pub struct Env {
    inner: Inner,
    preset: PresetConfig,
    /// A whole mission (guidance, hand-over, aiming, release, impact).
    mission: bool,
    /// The mission's aiming observation.
    aiming_spec: ObsSpec,
    /// The episode's track (for render).
    track: Vec<TrackPoint>,
    release: Option<[f64; 2]>,
    impact: Option<[f64; 2]>,
    last_outcome: Option<String>,
    started: bool,
    /// Vehicle time of the episode's first state (the vehicle clock runs on across resets).
    t0_ms: u64,
}

fn fill_obs<P: Port>(e: &skydrop::env::Env<P>, mission: bool, aiming_dim: usize) -> Vec<f32> {
    if !mission {
        return e.obs().to_vec();
    }
    // [phase, eq10 (zeros in aiming), aiming spec (zeros in guidance)]
    let mut v = vec![0.0f32; 1 + ObsSpec::Eq10.dim() + aiming_dim];
    match e.task() {
        Task::Guidance => v[1..1 + ObsSpec::Eq10.dim()].copy_from_slice(e.obs()),
        Task::Aiming => {
            v[0] = 1.0;
            v[1 + ObsSpec::Eq10.dim()..].copy_from_slice(e.obs());
        }
    }
    v
}

fn step_env<P: Port>(
    e: &mut skydrop::env::Env<P>,
    action: f32,
    mission: bool,
    aiming_spec: ObsSpec,
) -> Result<StepInfo, EnvError> {
    let task = e.task();
    let s: StepOut = e.step(action)?;
    let mut info = StepInfo {
        reward: s.reward,
        terminated: s.terminated,
        truncated: s.truncated,
        outcome: s.outcome,
        release_err: s.release_err,
        real_impact: None,
        handed_over: false,
        success: None,
    };
    if !mission || !s.terminated || s.outcome != Some(Outcome::Success) {
        if s.terminated || s.truncated {
            info.success = Some(s.outcome == Some(Outcome::Success) && !mission);
        }
        return Ok(info);
    }
    match task {
        Task::Guidance => {
            // The hand-over: the same episode goes on in aiming.
            e.hand_over(aiming_spec)?;
            info.terminated = false;
            info.handed_over = true;
        }
        Task::Aiming => {
            // The release: the payload falls in the SITL until it reports the impact.
            let rep = e.release_and_wait()?;
            let real = rep.map(|r| r.err_m);
            let r_fine = e.geom().map_or(0.0, |g| g.r_fine_m);
            let (o, success, _) =
                skydrop::mission::verdict(Outcome::Success, true, e.breached(), real, None, r_fine);
            info.outcome = Some(o);
            info.real_impact = real;
            info.success = Some(success);
        }
    }
    Ok(info)
}

impl Env {
    fn aiming_dim(&self) -> usize {
        self.aiming_spec.dim()
    }

    fn obs_vec(&self) -> Vec<f32> {
        let (m, a) = (self.mission, self.aiming_dim());
        with_env!(&self.inner, e => fill_obs(e, m, a))
    }

    fn push_track(&mut self) {
        let (k, task) = with_env!(&self.inner, e => (*e.kinematics(), e.task()));
        self.track.push(TrackPoint {
            n: k.n,
            e: k.e,
            aiming: task == Task::Aiming,
        });
    }
}

#[pymethods]
impl Env {
    /// `Env(preset, task, reward_json, obs_spec=None, sim_json=None, link=None,
    /// link_latency_ms=0.0, impact_model="cached")`; `task` is `guidance`, `aiming` or
    /// `mission` (then `obs_spec` is the aiming part's).
    #[new]
    #[pyo3(signature = (preset, task, reward_json, obs_spec=None, sim_json=None, link=None,
        link_latency_ms=0.0, impact_model="cached"))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        preset: &str,
        task: &str,
        reward_json: &str,
        obs_spec: Option<&str>,
        sim_json: Option<&str>,
        link: Option<&str>,
        link_latency_ms: f64,
        impact_model: &str,
    ) -> PyResult<Self> {
        let companion = parse_companion(link_latency_ms, impact_model)?;
        let preset = parse_preset(preset)?;
        let mission = task == "mission";
        let first = if mission {
            Task::Guidance
        } else {
            parse_task(task)?
        };
        let reward = parse_reward(reward_json)?;
        let spec = obs_spec.map(parse_spec).transpose()?;
        let sim = sim_json.map(parse_sim).transpose()?.unwrap_or_default();
        let aiming_spec = if mission {
            let s = spec.unwrap_or(ObsSpec::Eq11);
            if s.task() != Task::Aiming {
                return Err(value_err(format!(
                    "a mission's obs_spec names its aiming observation: {} is not one",
                    s.name()
                )));
            }
            s
        } else {
            ObsSpec::Eq11
        };
        let mut cfg = env_config(
            preset,
            first,
            reward,
            if mission { None } else { spec },
            sim,
            companion,
        )?;
        if mission {
            // A mission flies with `fly`'s failsafes, as `eval --task mission` does.
            cfg.failsafes = Some(skydrop::mission::Failsafes {
                threat_margin_m: 0.0,
                area_margin_m: 0.0,
            });
        }
        let inner = match link {
            None => Inner::Offline(Box::new(OfflineEnv::offline(cfg.clone()))),
            Some(conn) => {
                let conn = conn.strip_prefix("link:").unwrap_or(conn);
                Inner::Link(Box::new(LinkEnv::link(conn, cfg.clone()).map_err(env_err)?))
            }
        };
        Ok(Self {
            inner,
            preset: cfg.preset.clone(),
            mission,
            aiming_spec,
            track: Vec::new(),
            release: None,
            impact: None,
            last_outcome: None,
            started: false,
            t0_ms: 0,
        })
    }

    /// Observation dimension.
    #[getter]
    fn obs_dim(&self) -> usize {
        if self.mission {
            1 + ObsSpec::Eq10.dim() + self.aiming_dim()
        } else {
            with_env!(&self.inner, e => e.obs_dim())
        }
    }

    /// Observation value names (a mission: `phase`, then eq10's, then the aiming spec's).
    #[getter]
    fn obs_names(&self) -> Vec<String> {
        if self.mission {
            let mut v = vec!["phase".to_string()];
            v.extend(
                ObsSpec::Eq10
                    .names()
                    .iter()
                    .map(|s| format!("guidance.{s}")),
            );
            v.extend(
                self.aiming_spec
                    .names()
                    .iter()
                    .map(|s| format!("aiming.{s}")),
            );
            v
        } else {
            let spec = with_env!(&self.inner, e => e.cfg.obs_spec);
            spec.names().iter().map(|s| s.to_string()).collect()
        }
    }

    /// The model card's observation spec (a mission: its aiming part's).
    #[getter]
    fn obs_spec(&self) -> String {
        if self.mission {
            self.aiming_spec.name().into()
        } else {
            with_env!(&self.inner, e => e.cfg.obs_spec.name().to_string())
        }
    }

    /// Observation scales (value / scale is the observation).
    #[getter]
    fn obs_scales(&self) -> Vec<f64> {
        with_env!(&self.inner, e => e.cfg.obs_spec.scales(&self.preset))
    }

    /// N_z max: action 1 commands this load factor.
    #[getter]
    fn nz_max(&self) -> f64 {
        self.preset.nz_max
    }

    /// R_fine, m.
    #[getter]
    fn r_fine_m(&self) -> f64 {
        self.preset.r_fine_m
    }

    /// The step limit T of a task.
    #[getter]
    fn max_steps(&self) -> u32 {
        self.preset.max_steps
    }

    /// The task being flown now (`guidance` or `aiming`).
    #[getter]
    fn task(&self) -> String {
        with_env!(&self.inner, e => e.task().name().to_string())
    }

    /// Flies scenario `seed`; returns the first observation (float32).
    fn reset<'py>(&mut self, py: Python<'py>, seed: u32) -> PyResult<Bound<'py, PyArray1<f32>>> {
        if self.mission {
            with_env!(&mut self.inner, e => {
                e.cfg.task = Task::Guidance;
                e.set_obs_spec(ObsSpec::Eq10);
            });
        }
        with_env!(&mut self.inner, e => e.reset(seed).map(|_| ()).map_err(env_err))?;
        self.track.clear();
        self.release = None;
        self.impact = None;
        self.last_outcome = None;
        self.started = true;
        self.t0_ms = with_env!(&self.inner, e => e.kinematics().time_ms);
        self.push_track();
        Ok(PyArray1::from_vec(py, self.obs_vec()))
    }

    /// One decision: the normalised N_z in [-1, 1]; returns (obs, reward, terminated,
    /// truncated, info).
    #[allow(clippy::type_complexity)]
    fn step<'py>(
        &mut self,
        py: Python<'py>,
        action: f32,
    ) -> PyResult<(
        Bound<'py, PyArray1<f32>>,
        f64,
        bool,
        bool,
        Bound<'py, PyDict>,
    )> {
        if !self.started {
            return Err(PyRuntimeError::new_err("step before reset"));
        }
        let (mission, spec) = (self.mission, self.aiming_spec);
        let s =
            with_env!(&mut self.inner, e => step_env(e, action, mission, spec)).map_err(env_err)?;
        self.push_track();
        let info = PyDict::new(py);
        let (k, d, g) =
            with_env!(&self.inner, e => (*e.kinematics(), e.derived().copied(), e.geom().cloned()));
        info.set_item("task", with_env!(&self.inner, e => e.task().name()))?;
        info.set_item("steps", with_env!(&self.inner, e => e.steps()))?;
        info.set_item("outcome", s.outcome.map(|o| o.to_string()))?;
        info.set_item(
            "time_s",
            k.time_ms.saturating_sub(self.t0_ms) as f64 / 1000.0,
        )?;
        info.set_item("n_m", k.n)?;
        info.set_item("e_m", k.e)?;
        info.set_item("h_m", k.h)?;
        info.set_item("groundspeed_m_s", k.groundspeed())?;
        if let Some(d) = d {
            info.set_item("d_los_m", d.d_los)?;
            info.set_item("phi_los_rad", d.phi_los)?;
            info.set_item("predicted_impact_error_m", d.impact_err)?;
            info.set_item("min_threat_edge_m", d.min_edge)?;
        }
        if let Some(r) = s.release_err {
            info.set_item("release_error_m", r)?;
            self.release = Some([k.n, k.e]);
            if let Some(d) = d {
                self.impact = Some(d.impact);
            }
        }
        if let Some(r) = s.real_impact {
            info.set_item("real_impact_error_m", r)?;
        }
        if s.handed_over {
            info.set_item("handed_over", true)?;
        }
        if let Some(ok) = s.success {
            info.set_item("success", ok)?;
        }
        if s.terminated || s.truncated {
            self.last_outcome = s.outcome.map(|o| o.to_string());
            if let Some(g) = g {
                info.set_item("target_n_m", g.target[0])?;
                info.set_item("target_e_m", g.target[1])?;
            }
        }
        Ok((
            PyArray1::from_vec(py, self.obs_vec()),
            s.reward,
            s.terminated,
            s.truncated,
            info,
        ))
    }

    /// The expert's normalised action for the current state (the trainer's teacher); `guide`
    /// `expert` or `tangent`.
    #[pyo3(signature = (guide="expert"))]
    fn expert_action(&self, guide: &str) -> PyResult<f32> {
        let guide = match guide {
            "expert" => Guide::Expert,
            "tangent" => Guide::Tangent,
            _ => {
                return Err(value_err(format!(
                    "unknown guide '{guide}' (expert or tangent)"
                )))
            }
        };
        let nz_max = self.preset.nz_max;
        with_env!(&self.inner, e => {
            match (e.geom(), e.derived()) {
                (Some(g), Some(d)) => Ok(mdp::nz_action(
                    expert::command_with(guide, TANGENT_MARGIN_TURN_RADII, e.task(), e.kinematics(), g, d, nz_max),
                    nz_max,
                )),
                _ => Err(PyRuntimeError::new_err("expert_action before reset")),
            }
        })
    }

    /// The trajectory figure of the episode so far as `height x width x 3` RGB bytes.
    #[pyo3(signature = (width=1400, height=1000))]
    fn render_rgb<'py>(
        &self,
        py: Python<'py>,
        width: u32,
        height: u32,
    ) -> PyResult<Bound<'py, PyBytes>> {
        if !(200..=4000).contains(&width) || !(200..=4000).contains(&height) {
            return Err(value_err("render size: 200..=4000 pixels each way"));
        }
        let g = with_env!(&self.inner, e => e.geom().cloned())
            .ok_or_else(|| PyRuntimeError::new_err("render before reset"))?;
        let p = TrajectoryPlot {
            title: format!(
                "skydrop {} {}",
                self.preset.preset,
                self.last_outcome.as_deref().unwrap_or("in flight")
            ),
            info: vec![format!("{} decisions", self.track.len().saturating_sub(1))],
            threats: g.threats.clone(),
            influence_m: 0.0,
            d_sensor_m: g.d_sensor_m,
            start: self.track.first().map(|t| [t.n, t.e]).unwrap_or([0.0, 0.0]),
            target: g.target,
            r_tgt_m: g.r_tgt_m,
            r_fine_m: g.r_fine_m,
            track: self.track.clone(),
            release: self.release,
            payload_path: Vec::new(),
            impact: self.impact,
        };
        let buf = render_trajectory_rgb(&p, width, height)
            .map_err(|e| PyRuntimeError::new_err(e.to_string()))?;
        Ok(PyBytes::new(py, &buf))
    }
}

/// N offline envs of one configuration, stepped in one call with the GIL released.
#[pyclass(module = "skydrop._skydrop")]
pub struct VecEnv {
    envs: Vec<OfflineEnv>,
    dim: usize,
}

#[pymethods]
impl VecEnv {
    /// `VecEnv(n, preset, task, reward_json, obs_spec=None, sim_json=None,
    /// link_latency_ms=0.0, impact_model="cached")` (guidance or aiming).
    #[new]
    #[pyo3(signature = (n, preset, task, reward_json, obs_spec=None, sim_json=None,
        link_latency_ms=0.0, impact_model="cached"))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        n: usize,
        preset: &str,
        task: &str,
        reward_json: &str,
        obs_spec: Option<&str>,
        sim_json: Option<&str>,
        link_latency_ms: f64,
        impact_model: &str,
    ) -> PyResult<Self> {
        if n == 0 || n > 65536 {
            return Err(value_err("n: 1..=65536 envs"));
        }
        let cfg = env_config(
            parse_preset(preset)?,
            parse_task(task)?,
            parse_reward(reward_json)?,
            obs_spec.map(parse_spec).transpose()?,
            sim_json.map(parse_sim).transpose()?.unwrap_or_default(),
            parse_companion(link_latency_ms, impact_model)?,
        )?;
        let dim = cfg.obs_spec.dim();
        Ok(Self {
            envs: (0..n).map(|_| OfflineEnv::offline(cfg.clone())).collect(),
            dim,
        })
    }

    /// Number of envs.
    #[getter]
    fn num_envs(&self) -> usize {
        self.envs.len()
    }

    /// Observation dimension.
    #[getter]
    fn obs_dim(&self) -> usize {
        self.dim
    }

    /// Resets env `i` to scenario `seed`; returns its observation.
    fn reset_one<'py>(
        &mut self,
        py: Python<'py>,
        i: usize,
        seed: u32,
    ) -> PyResult<Bound<'py, PyArray1<f32>>> {
        let n = self.envs.len();
        let e = self
            .envs
            .get_mut(i)
            .ok_or_else(|| value_err(format!("env {i} of {n}")))?;
        let obs = e.reset(seed).map_err(env_err)?.to_vec();
        Ok(PyArray1::from_vec(py, obs))
    }

    /// Steps every env with its action (`actions[i]`, float32); returns (obs `n x dim`,
    /// rewards, terminated, truncated, outcomes). An env whose episode ended must be reset
    /// before it steps again. With `active`, only the envs marked true step; the others
    /// report their current observation, reward 0, no flags (an autoreset's step).
    #[allow(clippy::type_complexity)]
    #[pyo3(signature = (actions, active=None))]
    fn step<'py>(
        &mut self,
        py: Python<'py>,
        actions: PyReadonlyArray1<'py, f32>,
        active: Option<PyReadonlyArray1<'py, bool>>,
    ) -> PyResult<(
        Bound<'py, PyArray2<f32>>,
        Bound<'py, PyArray1<f64>>,
        Bound<'py, PyArray1<bool>>,
        Bound<'py, PyArray1<bool>>,
        Vec<Option<String>>,
    )> {
        let n = self.envs.len();
        if actions.len() != n {
            return Err(value_err(format!("{} actions for {n} envs", actions.len())));
        }
        let acts: Vec<f32> = actions.as_slice()?.to_vec();
        let live: Vec<bool> = match &active {
            Some(m) if m.len() != n => {
                return Err(value_err(format!("{} active flags for {n} envs", m.len())))
            }
            Some(m) => m.as_slice()?.to_vec(),
            None => vec![true; n],
        };
        let dim = self.dim;
        let envs = &mut self.envs;
        let res = py.detach(move || -> Result<_, EnvError> {
            let mut obs = Vec::with_capacity(n * dim);
            let mut rew = Vec::with_capacity(n);
            let mut term = Vec::with_capacity(n);
            let mut trunc = Vec::with_capacity(n);
            let mut out = Vec::with_capacity(n);
            for ((e, a), live) in envs.iter_mut().zip(acts).zip(live) {
                if !live {
                    obs.extend_from_slice(e.obs());
                    rew.push(0.0);
                    term.push(false);
                    trunc.push(false);
                    out.push(None);
                    continue;
                }
                let s = e.step(a)?;
                obs.extend_from_slice(e.obs());
                rew.push(s.reward);
                term.push(s.terminated);
                trunc.push(s.truncated);
                out.push(s.outcome.map(|o| o.to_string()));
            }
            Ok((obs, rew, term, trunc, out))
        });
        let (obs, rew, term, trunc, out) = res.map_err(env_err)?;
        let obs = PyArray1::from_vec(py, obs).reshape([n, dim])?;
        Ok((
            obs,
            PyArray1::from_vec(py, rew),
            PyArray1::from_vec(py, term),
            PyArray1::from_vec(py, trunc),
            out,
        ))
    }
}

/// Writes an actor trained elsewhere (Python) as `path` (safetensors, tensors
/// `actor.l<i>.weight` `[out, in]` and `.bias` `[out]`, tanh after every layer) and its model
/// card beside it (`path` with `.json`), then loads both back as `skydrop eval` does; returns
/// the card path. `weights[i]` is layer i's `[out, in]` matrix (float32), `biases[i]` its
/// `[out]` vector; the first layer takes the obs spec's values, the last gives 1 (N_z).
/// `activation`: `tanh` after every layer (skydrop's actors) or `relu` hidden layers with a
/// tanh output (Stable-Baselines3's TD3 / SAC actors).
#[pyfunction]
#[pyo3(signature = (path, preset, task, obs_spec, weights, biases, reward=None, training_json=None, activation="tanh"))]
#[allow(clippy::too_many_arguments)]
fn export_actor(
    path: &str,
    preset: &str,
    task: &str,
    obs_spec: &str,
    weights: Vec<PyReadonlyArray2<'_, f32>>,
    biases: Vec<PyReadonlyArray1<'_, f32>>,
    reward: Option<String>,
    training_json: Option<&str>,
    activation: &str,
) -> PyResult<String> {
    if activation != "tanh" && activation != "relu" {
        return Err(value_err(format!(
            "activation `{activation}`: tanh (after every layer) or relu (hidden layers; the output is tanh)"
        )));
    }
    let preset = parse_preset(preset)?;
    let task = parse_task(task)?;
    let spec = parse_spec(obs_spec)?;
    let pc = preset.config();
    if weights.len() != biases.len() || weights.len() < 2 {
        return Err(value_err(format!(
            "{} weight matrices and {} bias vectors: give one of each per layer, at least 2 layers",
            weights.len(),
            biases.len()
        )));
    }
    let mut layers = vec![spec.dim()];
    let mut tensors: HashMap<String, candle_core::Tensor> = HashMap::new();
    let dev = candle_core::Device::Cpu;
    for (i, (w, b)) in weights.iter().zip(&biases).enumerate() {
        let [out, inp] = [w.shape()[0], w.shape()[1]];
        if inp != *layers.last().unwrap_or(&0) {
            return Err(value_err(format!(
                "layer {i} takes {inp} inputs, the previous layer gives {} (obs spec {} has {})",
                layers.last().unwrap_or(&0),
                spec.name(),
                spec.dim()
            )));
        }
        if b.len() != out {
            return Err(value_err(format!(
                "layer {i}: bias of {} for {out} outputs",
                b.len()
            )));
        }
        let wv: Vec<f32> = w.as_array().iter().copied().collect();
        let bv: Vec<f32> = b.as_array().iter().copied().collect();
        if wv.iter().chain(&bv).any(|x| !x.is_finite()) {
            return Err(value_err(format!("layer {i}: non-finite parameters")));
        }
        let t = |v: Vec<f32>, shape: &[usize]| {
            candle_core::Tensor::from_vec(v, shape, &dev)
                .map_err(|e| PyRuntimeError::new_err(e.to_string()))
        };
        tensors.insert(format!("actor.l{i}.weight"), t(wv, &[out, inp])?);
        tensors.insert(format!("actor.l{i}.bias"), t(bv, &[out])?);
        layers.push(out);
    }
    if layers.last() != Some(&1) {
        return Err(value_err(format!(
            "the last layer gives {:?} outputs; skydrop's actors give 1 (N_z)",
            layers.last()
        )));
    }
    let training: serde_json::Value = match training_json {
        Some(j) => serde_json::from_str(j).map_err(|e| value_err(format!("training: {e}")))?,
        None => serde_json::json!({"command": "skydrop.export (Python)"}),
    };
    let card = ModelCard {
        task,
        preset,
        obs: ObsCard {
            spec,
            names: spec.names().iter().map(|s| s.to_string()).collect(),
            scales: spec.scales(&pc),
        },
        action: ActionCard {
            name: "n_z".into(),
            scale: pc.nz_max,
        },
        actor_layers: layers,
        activation: activation.into(),
        reward,
        hp: serde_json::json!({"name": "external"}),
        training,
        evaluation: None,
    };
    let model = Path::new(path);
    if let Some(dir) = model.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir)
            .map_err(|e| PyRuntimeError::new_err(format!("{}: {e}", dir.display())))?;
    }
    candle_core::safetensors::save(&tensors, model)
        .map_err(|e| PyRuntimeError::new_err(format!("{path}: {e}")))?;
    let card_path = ModelCard::path_for(model);
    skydrop::output::write_json_atomic(&card_path, &card)
        .map_err(|e| PyRuntimeError::new_err(e.to_string()))?;
    // What `skydrop eval` / `fly` do with it: the card checked, the weights loaded.
    if let Err(e) = ModelPolicy::load(model, &pc, task) {
        let _ = std::fs::remove_file(model);
        let _ = std::fs::remove_file(&card_path);
        return Err(value_err(format!("the exported model does not load: {e}")));
    }
    Ok(card_path.display().to_string())
}

/// A skydrop model (safetensors + card) as `skydrop eval` loads it: `policy(obs) -> action`.
#[pyclass(module = "skydrop._skydrop")]
pub struct Policy {
    actor: skydrop::td3::Actor,
    card: ModelCard,
}

#[pymethods]
impl Policy {
    /// Loads `path` and its card (`path` with `.json`), checked as `skydrop eval` checks them.
    #[new]
    fn new(path: &str) -> PyResult<Self> {
        let model = Path::new(path);
        let card_path = ModelCard::path_for(model);
        let card = ModelCard::load(&card_path).map_err(value_err)?;
        card.check(&card_path, &card.preset.config(), card.task)
            .map_err(value_err)?;
        let actor =
            skydrop::td3::Actor::load_with_hidden(model, &card.net_shape(), &card.activation)
                .map_err(value_err)?;
        Ok(Self { actor, card })
    }

    /// The normalised action (float32, shape (1,)) for one observation of the card's spec.
    fn __call__<'py>(
        &self,
        py: Python<'py>,
        obs: PyReadonlyArray1<'py, f32>,
    ) -> PyResult<Bound<'py, PyArray1<f32>>> {
        let a = self.actor.forward(obs.as_slice()?).map_err(value_err)?;
        Ok(PyArray1::from_vec(py, a))
    }

    /// The model card as JSON.
    #[getter]
    fn card_json(&self) -> PyResult<String> {
        serde_json::to_string(&self.card).map_err(value_err)
    }

    /// The observation spec the actor takes.
    #[getter]
    fn obs_spec(&self) -> String {
        self.card.obs.spec.name().into()
    }
}

/// The SITL's payload fall (`skydrop_sitl::payload::fall`: point mass, ISA density at the
/// payload's altitude AMSL, RK4 at 0.05 s, cut at flat ground at home's height) of a release
/// at `pos_ned` (m from home, down negative above it) with ground velocity `vel_ned` (m/s) in
/// the uniform wind `wind_ne` (m/s, where the air moves to), with the preset's payload;
/// `home_alt_amsl_m` is home's altitude above mean sea level. Returns the impact
/// `(north_m, east_m, fall_time_s)`.
#[pyfunction]
#[pyo3(signature = (preset, pos_ned, vel_ned, wind_ne=(0.0, 0.0), home_alt_amsl_m=0.0))]
fn payload_fall(
    preset: &str,
    pos_ned: (f64, f64, f64),
    vel_ned: (f64, f64, f64),
    wind_ne: (f64, f64),
    home_alt_amsl_m: f64,
) -> PyResult<(f64, f64, f64)> {
    let cfg = parse_preset(preset)?.config();
    let all = [
        pos_ned.0,
        pos_ned.1,
        pos_ned.2,
        vel_ned.0,
        vel_ned.1,
        vel_ned.2,
        wind_ne.0,
        wind_ne.1,
        home_alt_amsl_m,
    ];
    if all.iter().any(|v| !v.is_finite()) {
        return Err(value_err("payload_fall: every value must be finite"));
    }
    let imp = skydrop_sitl::payload::fall(
        skydrop_sitl::payload::FallState {
            pos: [pos_ned.0, pos_ned.1, pos_ned.2],
            vel: [vel_ned.0, vel_ned.1, vel_ned.2],
        },
        [wind_ne.0, wind_ne.1],
        &cfg.payload,
        home_alt_amsl_m,
        None,
    );
    Ok((imp.n, imp.e, imp.fall_time_s))
}

/// The package's native module.
#[pymodule]
fn _skydrop(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<Env>()?;
    m.add_class::<VecEnv>()?;
    m.add_class::<Policy>()?;
    m.add_function(wrap_pyfunction!(export_actor, m)?)?;
    m.add_function(wrap_pyfunction!(payload_fall, m)?)?;
    Ok(())
}
