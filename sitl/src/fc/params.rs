//! The flight controller's parameter table: ArduPlane names where ArduPlane has the concept,
//! `SIM_*` for the simulator (as ArduPilot SITL names its own), served over PARAM_* messages.
//!
//! Values are stored as `f32` because that is what PARAM_VALUE carries; the controller reads
//! them back into typed fields after every change (see `FlightController::apply_params`), so
//! the physics hot path never looks names up. Setting a read-only parameter, or one to NaN or
//! infinity, leaves it unchanged (ArduPilot ignores non-finite values; the echo shows the value
//! actually held). Values outside a parameter's range are clamped into it, except for a
//! strict parameter (SIM_LAT_JITTER, SIM_SENSORS, SIM_WEST_TAU, SIM_ARSPD_SCALE,
//! SIM_WSHIFT_EN), which refuses them the same way.
//!
//! The sensor model (SIM_SENSORS 0 truth, 1 realistic; see [`crate::sensors`]): switching it
//! restarts the estimator at once, from SIM_WEST_N0/E0 (which otherwise act at the next
//! episode); SIM_WEST_TAU, SIM_WEST_NOISE, SIM_ARSPD_*, SIM_GPS_* act at once on the running
//! estimator. The wind shift (SIM_WSHIFT_EN 1: from episode time SIM_WSHIFT_AT the mean wind
//! moves linearly from SIM_WIND_N/E to SIM_WSHIFT_N/E over SIM_WSHIFT_T seconds) acts at once;
//! a separate enable because PARAM_SET cannot carry "none" (a NaN is ignored).

use mavlink::dialects::ardupilotmega::MavParamType;

/// One parameter.
#[derive(Debug, Clone, PartialEq)]
pub struct Param {
    /// Name as sent in PARAM_VALUE (at most 16 characters).
    pub name: &'static str,
    /// Current value.
    pub value: f32,
    /// MAVLink type announced to the GCS (integers use C-cast float encoding, as ArduPilot).
    pub ty: MavParamType,
    /// False for values the simulator reports but does not let a GCS change.
    pub writable: bool,
    /// Smallest accepted value (writes are clamped).
    pub min: f32,
    /// Largest accepted value (writes are clamped).
    pub max: f32,
    /// Refuse values outside [min, max] (echo the value held) instead of clamping them: for
    /// parameters where an out-of-range value is a mistake, not an extreme.
    pub strict: bool,
    /// One line for README-sitl.md and `--help`-like listings.
    pub doc: &'static str,
}

/// The table, in PARAM_REQUEST_LIST order (index = position).
#[derive(Debug, Clone, PartialEq)]
pub struct Params {
    /// Every parameter; indices are stable for the life of the process.
    list: Vec<Param>,
}

/// Result of a PARAM_SET.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum SetOutcome {
    /// Stored (possibly clamped); the index of the parameter.
    Changed(usize),
    /// Known but read-only or a non-finite value: echo the unchanged value.
    Unchanged(usize),
    /// No such parameter: ArduPilot sends nothing back.
    Unknown,
}

use MavParamType::{
    MAV_PARAM_TYPE_INT16 as I16, MAV_PARAM_TYPE_INT32 as I32, MAV_PARAM_TYPE_INT8 as I8,
    MAV_PARAM_TYPE_REAL32 as F32,
};

/// Initial values the controller derives from its configuration.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ParamDefaults {
    /// atan(N_z max) of the preset, degrees.
    pub roll_limit_deg: f64,
    /// Loiter radius, m (positive = clockwise, as ArduPlane).
    pub loiter_rad_m: f64,
    /// Waypoint acceptance radius, m.
    pub wp_radius_m: f64,
    /// Episode airspeed, m/s.
    pub airspeed_m_s: f64,
    /// Mean wind (N, E), m/s, air velocity.
    pub wind_ne: [f64; 2],
    /// Wind speed randomisation range (0, 0 = off).
    pub wind_speed_range: [f64; 2],
    /// Gust standard deviation, m/s.
    pub gust_std: f64,
    /// Gust correlation time, s.
    pub gust_tau: f64,
    /// Gust standard deviation randomisation range (0, 0 = off).
    pub gust_range: [f64; 2],
    /// SIM_GUST_FALL: 0 = a payload falls in the release instant's wind, 1 = the gust goes
    /// on during the fall.
    pub gust_fall: f64,
    /// Link latency, ms.
    pub latency_ms: f64,
    /// Latency randomisation range, ms (0, 0 = off).
    pub latency_range: [f64; 2],
    /// Latency jitter, ms (0 = a fixed delay).
    pub latency_jitter_ms: f64,
    /// SIM_SENSORS: 0 truth, 1 realistic.
    pub sensors: f64,
    /// Start of the realistic wind estimate (N, E), m/s.
    pub wind_est_start: [f64; 2],
    /// Straight-flight time constant of the wind estimate, s.
    pub wind_est_tau: f64,
    /// Reported wind noise std per axis, m/s.
    pub wind_est_noise: f64,
    /// Bias the wind estimate settles to, fraction of the airspeed along the heading.
    pub wind_est_heading_bias: f64,
    /// Reported over true airspeed.
    pub airspeed_scale: f64,
    /// Reported airspeed noise std, m/s.
    pub airspeed_noise: f64,
    /// GPS position error std per axis, m.
    pub gps_noise: f64,
    /// GPS velocity error std per axis, m/s.
    pub gps_vel_noise: f64,
    /// The mean wind the shift moves to (N, E), m/s, if any.
    pub wind_shift: Option<[f64; 2]>,
    /// Episode time the shift begins, s.
    pub wind_shift_at: f64,
    /// Duration of the shift, s.
    pub wind_shift_over: f64,
    /// Turn efficiency.
    pub eta_turn: f64,
    /// eta_turn randomisation range (0, 0 = off).
    pub eta_range: [f64; 2],
    /// Inner-loop lag, s.
    pub tau: f64,
    /// tau randomisation range (0, 0 = off).
    pub tau_range: [f64; 2],
    /// Real-time speed-up.
    pub speedup: f64,
    /// Episode seed.
    pub seed: u64,
    /// Lockstep server.
    pub lockstep: bool,
    /// 0 paper, 1 small.
    pub preset: u8,
    /// System id.
    pub sysid: u8,
}

impl Params {
    /// Builds the table with `d`'s values.
    pub fn new(d: &ParamDefaults) -> Self {
        let p = |name, value: f64, ty, writable, min: f32, max: f32, doc| Param {
            name,
            value: value as f32,
            ty,
            writable,
            min,
            max,
            strict: false,
            doc,
        };
        let strict = |p: Param| Param { strict: true, ..p };
        let (wind_spd, wind_dir) = wind_speed_dir(d.wind_ne);
        let list = vec![
            p(
                "SYSID_THISMAV",
                d.sysid as f64,
                I16,
                false,
                1.0,
                255.0,
                "MAVLink system id of the vehicle (read-only here)",
            ),
            p(
                "ROLL_LIMIT_DEG",
                d.roll_limit_deg,
                F32,
                true,
                1.0,
                89.0,
                "bank limit for GUIDED setpoints and every mode, deg (default atan(N_z max))",
            ),
            p(
                "GUID_TIMEOUT",
                3.0,
                F32,
                true,
                0.0,
                600.0,
                "GUIDED attitude setpoint dropped this long after the last one, s (0 = never)",
            ),
            p(
                "WP_LOITER_RAD",
                d.loiter_rad_m,
                I16,
                true,
                -32767.0,
                32767.0,
                "loiter radius, m; negative = counter-clockwise",
            ),
            p(
                "WP_RADIUS",
                d.wp_radius_m,
                I16,
                true,
                1.0,
                32767.0,
                "AUTO waypoint acceptance radius, m",
            ),
            p(
                "AIRSPEED_CRUISE",
                d.airspeed_m_s,
                F32,
                false,
                0.0,
                1000.0,
                "the episode's constant airspeed, m/s (read-only)",
            ),
            p(
                "FENCE_ENABLE",
                1.0,
                I8,
                true,
                0.0,
                1.0,
                "1 = report exclusion-zone breaches",
            ),
            p(
                "FENCE_ACTION",
                0.0,
                I8,
                false,
                0.0,
                0.0,
                "0 = report only: the vehicle keeps flying (read-only)",
            ),
            p(
                "SIM_WIND_N",
                d.wind_ne[0],
                F32,
                true,
                -100.0,
                100.0,
                "mean wind, north component of the air velocity (where it blows to), m/s",
            ),
            p(
                "SIM_WIND_E",
                d.wind_ne[1],
                F32,
                true,
                -100.0,
                100.0,
                "mean wind, east component of the air velocity, m/s",
            ),
            p(
                "SIM_WIND_SPD",
                wind_spd,
                F32,
                true,
                0.0,
                100.0,
                "mean wind speed, m/s (as ArduPilot SITL; kept consistent with SIM_WIND_N/E)",
            ),
            p(
                "SIM_WIND_DIR",
                wind_dir,
                F32,
                true,
                0.0,
                360.0,
                "direction the mean wind blows FROM, deg (as ArduPilot SITL)",
            ),
            p(
                "SIM_WSPD_MIN",
                d.wind_speed_range[0],
                F32,
                true,
                0.0,
                100.0,
                "per-episode wind speed range low end, m/s (MIN = MAX = 0: off)",
            ),
            p(
                "SIM_WSPD_MAX",
                d.wind_speed_range[1],
                F32,
                true,
                0.0,
                100.0,
                "per-episode wind speed range high end, m/s (direction uniform)",
            ),
            strict(p(
                "SIM_WSHIFT_EN",
                d.wind_shift.is_some() as u8 as f64,
                I8,
                true,
                0.0,
                1.0,
                "1 = the mean wind shifts from SIM_WIND_N/E to SIM_WSHIFT_N/E during the episode",
            )),
            p(
                "SIM_WSHIFT_N",
                d.wind_shift.map_or(0.0, |w| w[0]),
                F32,
                true,
                -100.0,
                100.0,
                "mean wind after the shift, north component of the air velocity, m/s",
            ),
            p(
                "SIM_WSHIFT_E",
                d.wind_shift.map_or(0.0, |w| w[1]),
                F32,
                true,
                -100.0,
                100.0,
                "mean wind after the shift, east component of the air velocity, m/s",
            ),
            p(
                "SIM_WSHIFT_AT",
                d.wind_shift_at,
                F32,
                true,
                0.0,
                86400.0,
                "episode time the wind shift begins, s",
            ),
            p(
                "SIM_WSHIFT_T",
                d.wind_shift_over,
                F32,
                true,
                0.0,
                86400.0,
                "duration of the wind shift (linear), s; 0 = a step",
            ),
            p(
                "SIM_GUST_STD",
                d.gust_std,
                F32,
                true,
                0.0,
                50.0,
                "gust standard deviation per axis (Gauss-Markov), m/s",
            ),
            p(
                "SIM_GUST_TAU",
                d.gust_tau,
                F32,
                true,
                0.1,
                600.0,
                "gust correlation time, s",
            ),
            p(
                "SIM_GUST_FALL",
                d.gust_fall,
                I8,
                true,
                0.0,
                1.0,
                "payload fall: 0 = in the release instant's wind and gust, held; 1 = the gust goes on",
            ),
            p(
                "SIM_GUST_MIN",
                d.gust_range[0],
                F32,
                true,
                0.0,
                50.0,
                "per-episode gust std range low end, m/s (MIN = MAX = 0: off)",
            ),
            p(
                "SIM_GUST_MAX",
                d.gust_range[1],
                F32,
                true,
                0.0,
                50.0,
                "per-episode gust std range high end, m/s",
            ),
            p(
                "SIM_LATENCY_MS",
                d.latency_ms,
                F32,
                true,
                0.0,
                5000.0,
                "link latency, ms: setpoints and releases act this late, telemetry is this old",
            ),
            p(
                "SIM_LAT_MIN",
                d.latency_range[0],
                F32,
                true,
                0.0,
                5000.0,
                "per-episode latency range low end, ms (MIN = MAX = 0: off)",
            ),
            p(
                "SIM_LAT_MAX",
                d.latency_range[1],
                F32,
                true,
                0.0,
                5000.0,
                "per-episode latency range high end, ms",
            ),
            strict(p(
                "SIM_LAT_JITTER",
                d.latency_jitter_ms,
                F32,
                true,
                0.0,
                5000.0,
                "latency jitter, ms: each message waits SIM_LATENCY_MS + U[0, this] (order kept)",
            )),
            p(
                "SIM_ETA_TURN",
                d.eta_turn,
                F32,
                true,
                0.05,
                2.0,
                "turn efficiency: achieved turn rate / (g N_z / V)",
            ),
            p(
                "SIM_ETA_MIN",
                d.eta_range[0],
                F32,
                true,
                0.0,
                2.0,
                "per-episode eta_turn range low end (MIN = MAX = 0: off)",
            ),
            p(
                "SIM_ETA_MAX",
                d.eta_range[1],
                F32,
                true,
                0.0,
                2.0,
                "per-episode eta_turn range high end",
            ),
            p(
                "SIM_TAU",
                d.tau,
                F32,
                true,
                0.0,
                10.0,
                "inner-loop N_z lag, s",
            ),
            p(
                "SIM_TAU_MIN",
                d.tau_range[0],
                F32,
                true,
                0.0,
                10.0,
                "per-episode tau range low end, s (MIN = MAX = 0: off)",
            ),
            p(
                "SIM_TAU_MAX",
                d.tau_range[1],
                F32,
                true,
                0.0,
                10.0,
                "per-episode tau range high end, s",
            ),
            strict(p(
                "SIM_SENSORS",
                d.sensors,
                I8,
                true,
                0.0,
                1.0,
                "telemetry: 0 = the truth, 1 = ArduPlane-like estimates (wind, airspeed, GPS)",
            )),
            p(
                "SIM_WEST_N0",
                d.wind_est_start[0],
                F32,
                true,
                -100.0,
                100.0,
                "realistic: north wind estimate at the episode start, m/s",
            ),
            p(
                "SIM_WEST_E0",
                d.wind_est_start[1],
                F32,
                true,
                -100.0,
                100.0,
                "realistic: east wind estimate at the episode start, m/s",
            ),
            strict(p(
                "SIM_WEST_TAU",
                d.wind_est_tau,
                F32,
                true,
                0.1,
                3600.0,
                "realistic: wind estimate time constant in straight flight, s (3x faster at N_z max)",
            )),
            p(
                "SIM_WEST_NOISE",
                d.wind_est_noise,
                F32,
                true,
                0.0,
                20.0,
                "realistic: reported wind noise std per axis, m/s (Gauss-Markov, 10 s)",
            ),
            p(
                "SIM_WEST_HBIAS",
                d.wind_est_heading_bias,
                F32,
                true,
                -0.5,
                0.5,
                "realistic: the wind estimate settles this fraction of the airspeed off along the heading",
            ),
            strict(p(
                "SIM_ARSPD_SCALE",
                d.airspeed_scale,
                F32,
                true,
                0.5,
                1.5,
                "realistic: reported airspeed / true airspeed",
            )),
            p(
                "SIM_ARSPD_NOISE",
                d.airspeed_noise,
                F32,
                true,
                0.0,
                20.0,
                "realistic: reported airspeed noise std, m/s (Gauss-Markov, 2 s)",
            ),
            p(
                "SIM_GPS_NOISE",
                d.gps_noise,
                F32,
                true,
                0.0,
                100.0,
                "realistic: GPS position error std per axis N, E, m (Gauss-Markov, 20 s)",
            ),
            p(
                "SIM_GPS_VNOISE",
                d.gps_vel_noise,
                F32,
                true,
                0.0,
                20.0,
                "realistic: GPS velocity error std per axis N, E, m/s (Gauss-Markov, 2 s)",
            ),
            p(
                "SIM_SPEEDUP",
                d.speedup,
                F32,
                true,
                0.01,
                10000.0,
                "real-time speed-up: vehicle seconds per wall second (ignored in lockstep)",
            ),
            p(
                "SIM_SEED",
                d.seed as f64,
                I32,
                false,
                0.0,
                4_294_967_295.0,
                "seed of the current episode (read-only; exact below 2^24)",
            ),
            p(
                "SIM_LOCKSTEP",
                if d.lockstep { 1.0 } else { 0.0 },
                I8,
                false,
                0.0,
                1.0,
                "1 when the server runs in lockstep (read-only)",
            ),
            p(
                "SIM_PRESET",
                d.preset as f64,
                I8,
                false,
                0.0,
                1.0,
                "0 paper, 1 small (read-only)",
            ),
            p(
                "SIM_DROP_SERVO",
                9.0,
                I8,
                true,
                0.0,
                16.0,
                "servo channel whose DO_SET_SERVO releases/grabs the payload (0 = none)",
            ),
            p(
                "SIM_DROP_PWM",
                1100.0,
                I16,
                true,
                800.0,
                2200.0,
                "PWM on SIM_DROP_SERVO that releases the payload (+-50 us)",
            ),
            p(
                "SIM_GRAB_PWM",
                1900.0,
                I16,
                true,
                800.0,
                2200.0,
                "PWM on SIM_DROP_SERVO that grabs (reloads) the payload (+-50 us)",
            ),
        ];
        Self { list }
    }

    /// Adds what the PX4 personality has beyond the shared table: COM_OF_LOSS_T (s without
    /// a setpoint before OFFBOARD fails safe; PX4's default 1 s).
    pub fn add_px4(&mut self) {
        self.list.push(Param {
            name: "COM_OF_LOSS_T",
            value: 1.0,
            ty: F32,
            writable: true,
            min: 0.0,
            max: 60.0,
            strict: false,
            doc: "PX4: seconds without an offboard setpoint before the failsafe (AUTO.RTL)",
        });
    }

    /// Number of parameters.
    pub fn len(&self) -> usize {
        self.list.len()
    }

    /// Always false (the table is fixed).
    pub fn is_empty(&self) -> bool {
        self.list.is_empty()
    }

    /// The parameter at `index`.
    pub fn get(&self, index: usize) -> Option<&Param> {
        self.list.get(index)
    }

    /// Every parameter in index order.
    pub fn iter(&self) -> impl Iterator<Item = &Param> {
        self.list.iter()
    }

    /// Index of the parameter called `name`.
    pub fn index_of(&self, name: &str) -> Option<usize> {
        self.list.iter().position(|p| p.name == name)
    }

    /// Value of `name` (panics on a name not in the table: callers use literals).
    pub fn value(&self, name: &str) -> f64 {
        match self.index_of(name) {
            Some(i) => self.list[i].value as f64,
            None => panic!("no parameter {name}"),
        }
    }

    /// Stores `value` into `name` bypassing the writable flag (the controller's own updates).
    pub fn put(&mut self, name: &str, value: f64) {
        if let Some(i) = self.index_of(name) {
            self.list[i].value = value as f32;
        }
    }

    /// A GCS's PARAM_SET.
    pub fn set(&mut self, name: &str, value: f32) -> SetOutcome {
        let Some(i) = self.index_of(name) else {
            return SetOutcome::Unknown;
        };
        let p = &mut self.list[i];
        if !p.writable || !value.is_finite() || (p.strict && !(p.min..=p.max).contains(&value)) {
            return SetOutcome::Unchanged(i);
        }
        let mut v = value.clamp(p.min, p.max);
        if p.ty != F32 {
            v = v.round();
        }
        p.value = v;
        SetOutcome::Changed(i)
    }
}

/// (speed, direction the wind blows FROM in [0, 360) deg) of an air velocity (N, E).
pub fn wind_speed_dir(wind_ne: [f64; 2]) -> (f64, f64) {
    let spd = wind_ne[0].hypot(wind_ne[1]);
    if spd < 1e-9 {
        return (0.0, 0.0);
    }
    let from = (-wind_ne[1]).atan2(-wind_ne[0]).to_degrees();
    (spd, from.rem_euclid(360.0))
}

/// Air velocity (N, E) of a wind of `spd` m/s blowing FROM `dir_deg`.
pub fn wind_ne_from(spd: f64, dir_deg: f64) -> [f64; 2] {
    let to = (dir_deg + 180.0).to_radians();
    [spd * to.cos(), spd * to.sin()]
}

#[cfg(test)]
mod tests {
    use super::*;

    fn defaults() -> ParamDefaults {
        ParamDefaults {
            roll_limit_deg: 45.0,
            loiter_rad_m: 120.0,
            wp_radius_m: 30.0,
            airspeed_m_s: 22.0,
            wind_ne: [0.0, 5.0],
            wind_speed_range: [0.0, 0.0],
            gust_std: 0.0,
            gust_tau: 5.0,
            gust_range: [0.0, 0.0],
            gust_fall: 1.0,
            latency_ms: 0.0,
            latency_range: [0.0, 0.0],
            latency_jitter_ms: 0.0,
            sensors: 0.0,
            wind_est_start: [1.3, 0.0],
            wind_est_tau: 10.0,
            wind_est_noise: 0.2,
            wind_est_heading_bias: 0.033,
            airspeed_scale: 0.936,
            airspeed_noise: 0.3,
            gps_noise: 0.0,
            gps_vel_noise: 0.0,
            wind_shift: None,
            wind_shift_at: 60.0,
            wind_shift_over: 30.0,
            eta_turn: 1.0,
            eta_range: [0.0, 0.0],
            tau: 0.7,
            tau_range: [0.0, 0.0],
            speedup: 1.0,
            seed: 42,
            lockstep: false,
            preset: 1,
            sysid: 1,
        }
    }

    #[test]
    fn names_fit_mavlink_and_are_unique() {
        let p = Params::new(&defaults());
        for (i, a) in p.iter().enumerate() {
            assert!(a.name.len() <= 16, "{}", a.name);
            assert_eq!(p.index_of(a.name), Some(i), "duplicate {}", a.name);
        }
    }

    #[test]
    fn wind_blowing_east_comes_from_the_west() {
        // Air moving to the east (0, 5): it blows from 270 deg.
        let (s, d) = wind_speed_dir([0.0, 5.0]);
        assert!((s - 5.0).abs() < 1e-12 && (d - 270.0).abs() < 1e-9, "{d}");
        let w = wind_ne_from(5.0, 270.0);
        assert!(w[0].abs() < 1e-9 && (w[1] - 5.0).abs() < 1e-9);
        let p = Params::new(&defaults());
        assert_eq!(p.value("SIM_WIND_DIR"), 270.0);
    }

    #[test]
    fn read_only_nan_and_ranges() {
        let mut p = Params::new(&defaults());
        assert_eq!(
            p.set("SIM_SEED", 7.0),
            SetOutcome::Unchanged(p.index_of("SIM_SEED").unwrap())
        );
        assert_eq!(p.value("SIM_SEED"), 42.0);
        let i = p.index_of("ROLL_LIMIT_DEG").unwrap();
        assert_eq!(p.set("ROLL_LIMIT_DEG", f32::NAN), SetOutcome::Unchanged(i));
        assert_eq!(p.value("ROLL_LIMIT_DEG"), 45.0);
        assert_eq!(p.set("ROLL_LIMIT_DEG", 120.0), SetOutcome::Changed(i));
        assert_eq!(p.value("ROLL_LIMIT_DEG"), 89.0);
        assert_eq!(p.set("NO_SUCH", 1.0), SetOutcome::Unknown);
        // Integer parameters round.
        p.set("WP_LOITER_RAD", 80.6);
        assert_eq!(p.value("WP_LOITER_RAD"), 81.0);
        // A strict parameter refuses what a lax one clamps.
        let j = p.index_of("SIM_LAT_JITTER").unwrap();
        assert_eq!(p.set("SIM_LAT_JITTER", 60.0), SetOutcome::Changed(j));
        assert_eq!(p.set("SIM_LAT_JITTER", -1.0), SetOutcome::Unchanged(j));
        assert_eq!(p.set("SIM_LAT_JITTER", 5000.5), SetOutcome::Unchanged(j));
        assert_eq!(p.value("SIM_LAT_JITTER"), 60.0);
        p.set("SIM_LATENCY_MS", -1.0);
        assert_eq!(p.value("SIM_LATENCY_MS"), 0.0);
    }

    #[test]
    fn sensor_and_wind_shift_parameters_and_their_limits() {
        let mut p = Params::new(&defaults());
        for (name, v) in [
            ("SIM_SENSORS", 0.0),
            ("SIM_WEST_N0", 1.3f32 as f64),
            ("SIM_WEST_E0", 0.0),
            ("SIM_WEST_TAU", 10.0),
            ("SIM_WEST_NOISE", 0.2f32 as f64),
            ("SIM_WEST_HBIAS", 0.033f32 as f64),
            ("SIM_ARSPD_SCALE", 0.936f32 as f64),
            ("SIM_ARSPD_NOISE", 0.3f32 as f64),
            ("SIM_GPS_NOISE", 0.0),
            ("SIM_GPS_VNOISE", 0.0),
            ("SIM_WSHIFT_EN", 0.0),
            ("SIM_WSHIFT_N", 0.0),
            ("SIM_WSHIFT_E", 0.0),
            ("SIM_WSHIFT_AT", 60.0),
            ("SIM_WSHIFT_T", 30.0),
        ] {
            assert_eq!(p.value(name), v, "{name}");
        }
        let i = |p: &Params, n: &str| p.index_of(n).unwrap();
        // Strict: a model or an enable that does not exist, a time constant or scale that
        // makes no sense, are refused, not clamped.
        for (name, bad) in [
            ("SIM_SENSORS", 2.0),
            ("SIM_SENSORS", -1.0),
            ("SIM_WSHIFT_EN", 3.0),
            ("SIM_WEST_TAU", 0.0),
            ("SIM_WEST_TAU", 1e5),
            ("SIM_ARSPD_SCALE", 0.0),
            ("SIM_ARSPD_SCALE", 2.0),
            ("SIM_GPS_NOISE", f32::NAN),
        ] {
            assert_eq!(
                p.set(name, bad),
                SetOutcome::Unchanged(i(&p, name)),
                "{name}"
            );
        }
        assert_eq!(
            p.set("SIM_SENSORS", 1.0),
            SetOutcome::Changed(i(&p, "SIM_SENSORS"))
        );
        assert_eq!(p.value("SIM_SENSORS"), 1.0);
        // Lax: a negative noise is none, a far wind the limit.
        p.set("SIM_WEST_NOISE", -1.0);
        assert_eq!(p.value("SIM_WEST_NOISE"), 0.0);
        p.set("SIM_WSHIFT_N", -250.0);
        assert_eq!(p.value("SIM_WSHIFT_N"), -100.0);
        let shifted = Params::new(&ParamDefaults {
            wind_shift: Some([3.0, -4.0]),
            sensors: 1.0,
            ..defaults()
        });
        assert_eq!(
            (
                shifted.value("SIM_WSHIFT_EN"),
                shifted.value("SIM_WSHIFT_N"),
                shifted.value("SIM_WSHIFT_E"),
                shifted.value("SIM_SENSORS")
            ),
            (1.0, 3.0, -4.0, 1.0)
        );
    }
}
