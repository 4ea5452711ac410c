//! The sensor model: what the vehicle's estimators report in place of the truth. A real
//! autopilot reports estimates: ArduPlane's WIND starts wrong (about (1.3, 0.0) N, E m/s in a
//! 5 m/s wind from 270) and converges as it flies, faster while it manoeuvres (a turn shows
//! the estimator the wind from changing headings); its VFR_HUD airspeed reads a few per cent
//! low; a GPS may wander. [`SensorModel::Truth`] (the default) reports the exact state and
//! draws nothing. [`SensorModel::Realistic`] runs an [`Estimator`] per episode: the wind
//! estimate obeys `dw/dt = (w_true - w) (1 + K_TURN |N_z| / N_z_max) / tau` from a configured
//! start, and each reported quantity carries its own first-order Gauss-Markov noise (the
//! reported wind, 10 s; the airspeed, times a scale, 2 s; the GPS position, 20 s, and velocity,
//! 2 s, per axis N, E). Pure: the caller passes the time step, the truth and the RNG (the flight
//! controller's is stream [`crate::scenario::SENSOR_STREAM`] of the episode seed); a noise whose
//! standard deviation is 0 draws nothing either.

use crate::scenario::{normal_pair, SimParams};
use serde::{Deserialize, Serialize};

/// How much faster the wind estimate converges in a turn at the bank limit: the rate is
/// `(1 + K_TURN |N_z| / N_z_max) / tau`, three times the straight-flight rate at N_z max. An
/// estimator that sees the ground track swing through headings separates wind from airspeed
/// error much sooner than one flying straight (ArduPlane's WIND settles in its first turns).
pub const K_TURN: f64 = 2.0;
/// Correlation time of the reported wind's noise, s.
pub const WIND_NOISE_TAU_S: f64 = 10.0;
/// Correlation time of the reported airspeed's noise, s.
pub const AIRSPEED_NOISE_TAU_S: f64 = 2.0;
/// Correlation time of the GPS position error, s.
pub const GPS_POS_TAU_S: f64 = 20.0;
/// Correlation time of the GPS velocity error, s.
pub const GPS_VEL_TAU_S: f64 = 2.0;

/// What the telemetry reports (SIM_SENSORS, `--sensors`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum SensorModel {
    /// The exact state, wind and airspeed (0; the default): the telemetry as it always was.
    #[default]
    Truth,
    /// An ArduPlane-like estimate (1): a converging wind estimate, a scaled noisy airspeed,
    /// GPS noise (none by default, as ArduPlane SITL's GPS).
    Realistic,
}

impl SensorModel {
    /// The SIM_SENSORS value.
    pub fn param(self) -> f64 {
        match self {
            SensorModel::Truth => 0.0,
            SensorModel::Realistic => 1.0,
        }
    }

    /// From a SIM_SENSORS value (anything but 1 is truth).
    pub fn from_param(v: f64) -> Self {
        if v == 1.0 {
            SensorModel::Realistic
        } else {
            SensorModel::Truth
        }
    }

    /// The flag's value: `truth` or `realistic`.
    pub fn as_str(self) -> &'static str {
        match self {
            SensorModel::Truth => "truth",
            SensorModel::Realistic => "realistic",
        }
    }
}

/// The numbers of a sensor model (the sensor fields of [`SimParams`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SensorConfig {
    /// Truth or realistic.
    pub model: SensorModel,
    /// Where the wind estimate starts, (N, E) m/s.
    pub wind_est_start_ne_m_s: [f64; 2],
    /// Straight-flight time constant of the wind estimate, s.
    pub wind_est_tau_s: f64,
    /// Standard deviation of the reported wind's noise per axis, m/s.
    pub wind_est_noise_m_s: f64,
    /// The estimate settles to the truth plus this times the air velocity.
    pub wind_est_heading_bias: f64,
    /// Reported airspeed over the true one.
    pub airspeed_scale: f64,
    /// Standard deviation of the reported airspeed's noise, m/s.
    pub airspeed_noise_m_s: f64,
    /// Standard deviation of the GPS position error per axis, m.
    pub gps_noise_m: f64,
    /// Standard deviation of the GPS velocity error per axis, m/s.
    pub gps_vel_noise_m_s: f64,
}

/// A standard deviation as used: negative or non-finite is none.
fn std_of(v: f64) -> f64 {
    if v.is_finite() {
        v.max(0.0)
    } else {
        0.0
    }
}

impl SensorConfig {
    /// The sensor fields of `sim`, cleaned (a negative or non-finite noise is none, a time
    /// constant at least 1 ms, a non-finite scale 1).
    pub fn of(sim: &SimParams) -> Self {
        let finite_or = |v: f64, d: f64| if v.is_finite() { v } else { d };
        Self {
            model: sim.sensors,
            wind_est_start_ne_m_s: sim.wind_est_start_ne_m_s.map(|v| finite_or(v, 0.0)),
            wind_est_tau_s: finite_or(sim.wind_est_tau_s, 60.0).max(1e-3),
            wind_est_noise_m_s: std_of(sim.wind_est_noise_m_s),
            wind_est_heading_bias: finite_or(sim.wind_est_heading_bias, 0.0),
            airspeed_scale: finite_or(sim.airspeed_scale, 1.0),
            airspeed_noise_m_s: std_of(sim.airspeed_noise_m_s),
            gps_noise_m: std_of(sim.gps_noise_m),
            gps_vel_noise_m_s: std_of(sim.gps_vel_noise_m_s),
        }
    }
}

impl Default for SensorConfig {
    fn default() -> Self {
        Self::of(&SimParams::default())
    }
}

/// N standard normal draws (Box-Muller pairs from [`normal_pair`]; an odd N drops the last
/// draw of its pair).
fn normals<const N: usize>(rng: &mut impl rand::Rng) -> [f64; N] {
    let mut out = [0.0; N];
    for k in (0..N).step_by(2) {
        let (a, b) = normal_pair(rng);
        out[k] = a;
        if k + 1 < N {
            out[k + 1] = b;
        }
    }
    out
}

/// A first-order Gauss-Markov process per axis: `x' = a x + std sqrt(1 - a^2) n` with
/// `a = exp(-dt / tau)`, stationary with standard deviation `std` and autocorrelation
/// `exp(-lag / tau)`. It starts from its stationary distribution; with `std` 0 it is 0 and
/// draws nothing.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GaussMarkov<const N: usize> {
    /// The current value per axis.
    pub value: [f64; N],
    /// Stationary standard deviation per axis.
    pub std: f64,
    /// Correlation time, s.
    pub tau_s: f64,
}

impl<const N: usize> GaussMarkov<N> {
    /// A process of `std` and `tau_s`, its first value drawn from the stationary
    /// distribution (nothing drawn at `std` 0).
    pub fn new(std: f64, tau_s: f64, rng: &mut impl rand::Rng) -> Self {
        let std = std_of(std);
        let value = if std > 0.0 {
            normals::<N>(rng).map(|n| std * n)
        } else {
            [0.0; N]
        };
        Self {
            value,
            std,
            tau_s: tau_s.max(1e-3),
        }
    }

    /// Advances `dt` seconds (nothing drawn at `std` 0).
    pub fn step(&mut self, dt: f64, rng: &mut impl rand::Rng) {
        if self.std <= 0.0 {
            return;
        }
        let a = (-dt / self.tau_s).exp();
        let b = self.std * (1.0 - a * a).sqrt();
        let n = normals::<N>(rng);
        for (x, n) in self.value.iter_mut().zip(n) {
            *x = a * *x + b * n;
        }
    }

    /// A new standard deviation from now on (the value is kept; at 0 it is cleared).
    pub fn set_std(&mut self, std: f64) {
        self.std = std_of(std);
        if self.std <= 0.0 {
            self.value = [0.0; N];
        }
    }
}

/// What the sensors report at one instant (with [`SensorModel::Truth`], the truth).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Reading {
    /// The reported wind (WIND), air velocity (N, E) m/s.
    pub wind_ne_m_s: [f64; 2],
    /// The reported airspeed (VFR_HUD), m/s.
    pub airspeed_m_s: f64,
    /// GPS position error (N, E), m, added to the reported position.
    pub gps_pos_err_ne_m: [f64; 2],
    /// GPS velocity error (N, E), m/s, added to the reported ground velocity.
    pub gps_vel_err_ne_m_s: [f64; 2],
}

impl Reading {
    /// The truth: the true wind and airspeed, no GPS error.
    pub fn truth(wind_ne_m_s: [f64; 2], airspeed_m_s: f64) -> Self {
        Self {
            wind_ne_m_s,
            airspeed_m_s,
            gps_pos_err_ne_m: [0.0; 2],
            gps_vel_err_ne_m_s: [0.0; 2],
        }
    }
}

/// One episode's estimator state (see the module doc).
#[derive(Debug, Clone, PartialEq)]
pub struct Estimator {
    /// The model and its numbers.
    cfg: SensorConfig,
    /// The wind estimate w (N, E), m/s, before its reporting noise.
    wind_est: [f64; 2],
    /// Noise on the reported wind.
    wind_noise: GaussMarkov<2>,
    /// Noise on the reported airspeed.
    airspeed_noise: GaussMarkov<1>,
    /// GPS position error.
    gps_pos: GaussMarkov<2>,
    /// GPS velocity error.
    gps_vel: GaussMarkov<2>,
}

impl Estimator {
    /// The estimator at an episode's start: the wind estimate at its configured start, each
    /// noise drawn from its stationary distribution (in the order wind, airspeed, GPS
    /// position, GPS velocity; nothing drawn with [`SensorModel::Truth`] or a zero std).
    pub fn new(cfg: SensorConfig, rng: &mut impl rand::Rng) -> Self {
        let on = |std: f64| {
            if cfg.model == SensorModel::Realistic {
                std
            } else {
                0.0
            }
        };
        let wind_noise = GaussMarkov::new(on(cfg.wind_est_noise_m_s), WIND_NOISE_TAU_S, rng);
        let airspeed_noise =
            GaussMarkov::new(on(cfg.airspeed_noise_m_s), AIRSPEED_NOISE_TAU_S, rng);
        let gps_pos = GaussMarkov::new(on(cfg.gps_noise_m), GPS_POS_TAU_S, rng);
        let gps_vel = GaussMarkov::new(on(cfg.gps_vel_noise_m_s), GPS_VEL_TAU_S, rng);
        Self {
            cfg,
            wind_est: cfg.wind_est_start_ne_m_s,
            wind_noise,
            airspeed_noise,
            gps_pos,
            gps_vel,
        }
    }

    /// The model and its numbers.
    pub fn config(&self) -> &SensorConfig {
        &self.cfg
    }

    /// The sensor model.
    pub fn model(&self) -> SensorModel {
        self.cfg.model
    }

    /// New numbers from now on, keeping the model, the start and the state: the wind
    /// estimate's time constant, the noises' standard deviations, the airspeed scale. (A new
    /// model or start takes a new estimator.)
    pub fn reconfigure(&mut self, cfg: SensorConfig) {
        self.cfg = SensorConfig {
            model: self.cfg.model,
            wind_est_start_ne_m_s: self.cfg.wind_est_start_ne_m_s,
            ..cfg
        };
        if self.cfg.model == SensorModel::Realistic {
            self.wind_noise.set_std(cfg.wind_est_noise_m_s);
            self.airspeed_noise.set_std(cfg.airspeed_noise_m_s);
            self.gps_pos.set_std(cfg.gps_noise_m);
            self.gps_vel.set_std(cfg.gps_vel_noise_m_s);
        }
    }

    /// Advances `dt` seconds of flight in the true wind `true_wind_ne` (mean and gust) with
    /// the true air velocity `air_ne` (N, E, m/s) at the achieved load factor `nz` of an
    /// airframe whose limit is `nz_max`: the wind estimate moves towards the truth plus
    /// `wind_est_heading_bias` times `air_ne` exactly as the linear law over a step with these
    /// inputs held (`1 - exp(-dt rate)` of the error), then each noise steps (same order as in
    /// [`Estimator::new`]). With [`SensorModel::Truth`] nothing changes and nothing is drawn.
    #[allow(clippy::too_many_arguments)]
    pub fn step(
        &mut self,
        dt: f64,
        true_wind_ne: [f64; 2],
        air_ne: [f64; 2],
        nz: f64,
        nz_max: f64,
        rng: &mut impl rand::Rng,
    ) {
        if self.cfg.model == SensorModel::Truth {
            return;
        }
        let turn = if nz_max > 0.0 && nz.is_finite() {
            (nz.abs() / nz_max).min(1.0)
        } else {
            0.0
        };
        let rate = (1.0 + K_TURN * turn) / self.cfg.wind_est_tau_s;
        let f = -(-dt * rate).exp_m1();
        let b = self.cfg.wind_est_heading_bias;
        for ((w, t), a) in self.wind_est.iter_mut().zip(true_wind_ne).zip(air_ne) {
            *w += (t + b * a - *w) * f;
        }
        self.wind_noise.step(dt, rng);
        self.airspeed_noise.step(dt, rng);
        self.gps_pos.step(dt, rng);
        self.gps_vel.step(dt, rng);
    }

    /// The wind estimate (N, E) m/s without its reporting noise (with
    /// [`SensorModel::Truth`], the configured start: unused).
    pub fn wind_estimate(&self) -> [f64; 2] {
        self.wind_est
    }

    /// What the sensors report now, given the truth of this instant: with
    /// [`SensorModel::Truth`] exactly the truth; with [`SensorModel::Realistic`] the wind
    /// estimate plus its noise, `airspeed_scale` times the true airspeed plus its noise (at
    /// least 0), and the GPS errors.
    pub fn reading(&self, true_wind_ne: [f64; 2], true_airspeed_m_s: f64) -> Reading {
        if self.cfg.model == SensorModel::Truth {
            return Reading::truth(true_wind_ne, true_airspeed_m_s);
        }
        let (w, n) = (self.wind_est, self.wind_noise.value);
        Reading {
            wind_ne_m_s: [w[0] + n[0], w[1] + n[1]],
            airspeed_m_s: (true_airspeed_m_s * self.cfg.airspeed_scale
                + self.airspeed_noise.value[0])
                .max(0.0),
            gps_pos_err_ne_m: self.gps_pos.value,
            gps_vel_err_ne_m_s: self.gps_vel.value,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    const DT: f64 = 0.02;

    fn rng() -> ChaCha8Rng {
        let mut r = ChaCha8Rng::seed_from_u64(42);
        r.set_stream(crate::scenario::SENSOR_STREAM);
        r
    }

    /// Realistic, noise-free, tau 60 s, starting at (0, 0).
    fn quiet() -> SensorConfig {
        SensorConfig {
            model: SensorModel::Realistic,
            wind_est_start_ne_m_s: [0.0, 0.0],
            wind_est_tau_s: 60.0,
            wind_est_noise_m_s: 0.0,
            wind_est_heading_bias: 0.0,
            airspeed_scale: 0.97,
            airspeed_noise_m_s: 0.0,
            gps_noise_m: 0.0,
            gps_vel_noise_m_s: 0.0,
        }
    }

    /// The wind estimate after `secs` in a constant true wind at load factor `nz` (limit 1).
    fn after(secs: f64, nz: f64, truth: [f64; 2]) -> [f64; 2] {
        let mut r = rng();
        let mut e = Estimator::new(quiet(), &mut r);
        for _ in 0..(secs / DT).round() as usize {
            e.step(DT, truth, [22.0, 0.0], nz, 1.0, &mut r);
        }
        e.wind_estimate()
    }

    #[test]
    fn after_one_tau_of_straight_flight_the_error_is_e_to_the_minus_1() {
        // Truth (0, 5) from a start (0, 0): error(t) = -5 e^(-t/60); after 60 s the estimate
        // is 5 (1 - e^-1) = 3.160603 m/s east.
        let w = after(60.0, 0.0, [0.0, 5.0]);
        assert!(w[0].abs() < 1e-12, "{w:?}");
        assert!((w[1] - 3.160_602_794_142_788).abs() < 1e-9, "{w:?}");
        // A start of (1.3, 0.0) in the same wind: the north error 1.3 e^-1 = 0.478243.
        let mut r = rng();
        let mut e = Estimator::new(
            SensorConfig {
                wind_est_start_ne_m_s: [1.3, 0.0],
                ..quiet()
            },
            &mut r,
        );
        assert_eq!(e.reading([0.0, 5.0], 22.0).wind_ne_m_s, [1.3, 0.0]);
        for _ in 0..3000 {
            e.step(DT, [0.0, 5.0], [22.0, 0.0], 0.0, 1.0, &mut r);
        }
        let w = e.wind_estimate();
        assert!((w[0] - 0.478_243_273_522_875).abs() < 1e-9, "{w:?}");
        assert!((w[1] - 3.160_602_794_142_788).abs() < 1e-9, "{w:?}");
    }

    #[test]
    fn the_estimate_settles_off_along_the_heading_by_the_bias() {
        // ArduPlane's WIND in calm air: 0.033 x 23.6 m/s = 0.7788 m/s along the heading.
        // From (0, 0), tau 60 s, 600 s straight north in calm air: 0.7788 (1 - e^-10).
        let mut r = rng();
        let mut e = Estimator::new(
            SensorConfig {
                wind_est_heading_bias: 0.033,
                ..quiet()
            },
            &mut r,
        );
        for _ in 0..30_000 {
            e.step(DT, [0.0, 0.0], [23.6, 0.0], 0.0, 1.0, &mut r);
        }
        let w = e.wind_estimate();
        let want = 0.7788 * (1.0 - (-10.0f64).exp());
        assert!(
            (w[0] - want).abs() < 1e-9 && w[1].abs() < 1e-12,
            "{w:?} vs {want}"
        );
    }

    #[test]
    fn a_turn_converges_faster() {
        // At N_z max the rate is (1 + K_TURN) / tau = 3 / 60: after 60 s the error is
        // 5 e^-3 = 0.248935, the estimate 4.751065; at half the limit 5 e^-2 = 0.676676.
        let full = after(60.0, 1.0, [0.0, 5.0]);
        assert!((full[1] - 4.751_064_658_160_681).abs() < 1e-9, "{full:?}");
        let half = after(60.0, -0.5, [0.0, 5.0]);
        assert!((half[1] - 4.323_323_583_816_937).abs() < 1e-9, "{half:?}");
        // Beyond the limit it is no faster than at the limit.
        assert_eq!(after(60.0, 1.7, [0.0, 5.0]), full);
    }

    #[test]
    fn truth_reports_the_truth_and_draws_nothing() {
        let cfg = SensorConfig {
            model: SensorModel::Truth,
            gps_noise_m: 3.0,
            gps_vel_noise_m_s: 0.5,
            ..SensorConfig::default()
        };
        let mut r = rng();
        let mut e = Estimator::new(cfg, &mut r);
        for _ in 0..1000 {
            e.step(DT, [1.0, -2.0], [22.0, 0.0], 0.7, 1.0, &mut r);
        }
        assert_eq!(r, rng(), "no draw");
        assert_eq!(
            e.reading([1.0, -2.0], 23.5),
            Reading::truth([1.0, -2.0], 23.5)
        );
        // Realistic with every noise at 0 draws nothing either.
        let mut e = Estimator::new(quiet(), &mut r);
        for _ in 0..1000 {
            e.step(DT, [1.0, -2.0], [22.0, 0.0], 0.7, 1.0, &mut r);
        }
        assert_eq!(r, rng(), "no draw for a zero std");
        assert_eq!(e.reading([0.0; 2], 20.0).airspeed_m_s, 0.97 * 20.0);
        assert_eq!(e.reading([0.0; 2], 20.0).gps_pos_err_ne_m, [0.0; 2]);
    }

    /// Sample std and autocorrelation at lag `lag_steps` of a series.
    fn stats(x: &[f64], lag_steps: usize) -> (f64, f64) {
        let n = x.len() as f64;
        let mean = x.iter().sum::<f64>() / n;
        let var = x.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n;
        let cov = x
            .windows(lag_steps + 1)
            .map(|w| (w[0] - mean) * (w[lag_steps] - mean))
            .sum::<f64>()
            / (x.len() - lag_steps) as f64;
        (var.sqrt(), cov / var)
    }

    #[test]
    fn noises_have_their_std_and_correlation_time() {
        let cfg = SensorConfig {
            wind_est_noise_m_s: 0.2,
            airspeed_noise_m_s: 0.3,
            gps_noise_m: 2.0,
            gps_vel_noise_m_s: 0.1,
            ..quiet()
        };
        let mut r = rng();
        let mut e = Estimator::new(cfg, &mut r);
        let truth = [0.0, 5.0];
        // Start the estimate at the truth: what remains is the noise.
        e.wind_est = truth;
        let steps = 1_000_000; // 20000 s: 1000 wind-noise correlation times
        let (mut wn, mut asp, mut gp, mut gv) = (vec![], vec![], vec![], vec![]);
        for _ in 0..steps {
            e.step(DT, truth, [22.0, 0.0], 0.0, 1.0, &mut r);
            let m = e.reading(truth, 20.0);
            wn.push(m.wind_ne_m_s[1] - truth[1]);
            asp.push(m.airspeed_m_s);
            gp.push(m.gps_pos_err_ne_m[0]);
            gv.push(m.gps_vel_err_ne_m_s[1]);
        }
        let mean_airspeed = asp.iter().sum::<f64>() / steps as f64;
        assert!(
            (mean_airspeed / 20.0 - 0.97).abs() < 0.001,
            "{mean_airspeed}"
        );
        // (series, std, correlation time in steps)
        for (name, x, std, tau_steps) in [
            ("wind", &wn, 0.2, 500),
            ("airspeed", &asp, 0.3, 100),
            ("gps position", &gp, 2.0, 1000),
            ("gps velocity", &gv, 0.1, 100),
        ] {
            let (s, rho) = stats(x, tau_steps);
            assert!((s / std - 1.0).abs() < 0.1, "{name}: std {s} vs {std}");
            // exp(-1) = 0.368 at one correlation time.
            assert!((rho - (-1f64).exp()).abs() < 0.08, "{name}: rho {rho}");
        }
    }

    #[test]
    fn the_same_seed_gives_the_same_readings_and_a_reconfigured_noise_stops() {
        let cfg = SensorConfig {
            wind_est_noise_m_s: 0.2,
            ..quiet()
        };
        let run = || {
            let mut r = rng();
            let mut e = Estimator::new(cfg, &mut r);
            (0..500)
                .map(|_| {
                    e.step(DT, [0.0, 5.0], [22.0, 0.0], 0.3, 1.0, &mut r);
                    e.reading([0.0, 5.0], 20.0)
                })
                .collect::<Vec<_>>()
        };
        assert_eq!(run(), run());
        let mut r = rng();
        let mut e = Estimator::new(cfg, &mut r);
        e.reconfigure(SensorConfig {
            model: SensorModel::Truth,
            wind_est_noise_m_s: 0.0,
            ..cfg
        });
        assert_eq!(e.model(), SensorModel::Realistic, "the model is kept");
        let before = r.clone();
        e.step(DT, [0.0, 5.0], [22.0, 0.0], 0.0, 1.0, &mut r);
        assert_eq!(r, before);
        assert_eq!(e.reading([0.0, 5.0], 20.0).wind_ne_m_s, e.wind_estimate());
    }

    #[test]
    fn model_values_round_trip() {
        for m in [SensorModel::Truth, SensorModel::Realistic] {
            assert_eq!(SensorModel::from_param(m.param()), m);
        }
        assert_eq!(SensorModel::from_param(0.5), SensorModel::Truth);
        assert_eq!(SensorModel::default(), SensorModel::Truth);
        assert_eq!(SensorModel::Realistic.as_str(), "realistic");
    }
}
