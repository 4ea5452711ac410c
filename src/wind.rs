//! The companion's own wind estimate: the wind triangle fused with the autopilot's WIND.
//!
//! A real autopilot's WIND is an estimate that starts wrong and converges in flight (ArduPlane
//! starts near (1, 0) m/s whatever the wind, and once converged is still about 0.8 m/s off
//! along the heading: its air speed is a few % low), so a filter of WIND alone keeps its
//! error. The air vector is measured every fix: ground velocity = k * airspeed * (cos yaw,
//! sin yaw) + wind, with `k` the pitot's scale (ArduPlane's VFR_HUD airspeed is an equivalent
//! air speed and reads about 7 % under the true one at its field's height). A real heading
//! also lags the velocity in a turn (ArduPlane's ATTITUDE yaw by about 0.2 s: the air vector
//! at a fix is the one of L s later), which the triangle reads as a wind across the track
//! unless it is modelled: yaw(t + L) = yaw + r L for the turn rate r, so
//! ground = wind + k * airspeed * (cos, sin)(yaw) + k L * airspeed * r * (-sin, cos)(yaw),
//! linear in x = (wind N, wind E, k, k L).
//!
//! A Kalman filter over x: the wind a random walk whose memory is about [`WIND_MEMORY_S`]
//! while it holds (gusts average out over it) and shortens to [`SHIFT_MEMORY_S`] while the
//! last seconds' wind samples stand off the estimate by more than their spread explains (a
//! shift is followed within a minute), k and k L constants of the airframe with a slow drift
//! ([`CONST_MEMORY_S`]); each fix's triangle is
//! two measurements of 1 m/s per second of data it covers (so the fix rate does not matter),
//! and the reported WIND a measurement of the wind whose assumed error shrinks from 8 m/s at
//! its first sample to 3 m/s ([`wind_weight`]): it carries the estimate only while the
//! triangle cannot (no airspeed, no turn yet), because a converged autopilot estimate is
//! biased, not noisy, and does not average down. Weak priors: k = 1 worth [`K_PRIOR_S`]
//! seconds of data, L = 0 worth [`LAG_PRIOR_S`] (in straight flight k and the along-heading
//! wind are one unknown; a turn separates them, and the constants then hold through the
//! straight legs while the wind moves on). Its uncertainty: the filter's covariance times the
//! forgotten residual variance, stretched by the gusts' correlation time. Pure: the drivers
//! pass the fixes in. Measured on ArduPlane SITL's recorded flights and offline in EXPERIMENTS
//! section 10.

use nalgebra::{Matrix2x4, Matrix4, Vector2, Vector4};

/// The wind's memory while it holds steady, s of vehicle time: the wind random walk's rate is
/// set so that the filter's steady state averages the triangle over about this long (gusts
/// of correlation time tau average to sigma sqrt(2 tau / memory)).
pub const WIND_MEMORY_S: f64 = 300.0;
/// The wind's memory while it is shifting, s: when the mean of the last
/// [`SHIFT_WINDOW_S`] of wind samples (the triangle with the constants found) stands off the
/// estimate by more than 1.5 times its own expected spread, the memory shortens towards
/// this, fully at three times the spread.
pub const SHIFT_MEMORY_S: f64 = 20.0;
/// The short mean a shift is seen in, s.
pub const SHIFT_WINDOW_S: f64 = 20.0;
/// The pitot scale's and the heading lag's memory, s of vehicle time (their slow drift).
pub const CONST_MEMORY_S: f64 = 3600.0;
/// Forgetting time constant of the residual variance, s of vehicle time.
pub const RESIDUAL_WINDOW_S: f64 = 300.0;
/// The prior k = 1 counts as this many seconds of data.
pub const K_PRIOR_S: f64 = 0.2;
/// The prior L = 0 counts as this many seconds of data at a turn rate of 0.1 rad/s.
pub const LAG_PRIOR_S: f64 = 5.0;
/// The triangle's noise, m/s per axis per second of data (gusts and airspeed noise), the unit
/// of the weights.
pub const TRIANGLE_SIGMA_M_S: f64 = 1.0;
/// The reported WIND's assumed error at its first sample above the floor, m/s: an
/// autopilot's estimate starts off (ArduPlane's near (1, 0) in a 5 m/s wind from the west).
pub const WIND_SIGMA0_M_S: f64 = 5.0;
/// The time constant the reported WIND's error is assumed to shrink with, s of vehicle time
/// since the first WIND (ArduPlane's estimate converges within minutes).
pub const WIND_CONVERGE_S: f64 = 60.0;
/// The reported WIND's error once converged, m/s: large, because it is a bias that more
/// samples do not shrink (ArduPlane's is 0.8 m/s along the heading in calm air).
pub const WIND_SIGMA_FLOOR_M_S: f64 = 3.0;
/// Correlation time the residuals are taken to have (the gusts'), s: the effective number of
/// independent samples is the memory over it.
pub const RESIDUAL_TAU_S: f64 = 5.0;
/// The wind's variance before any measurement, (m/s)^2: no prior on it.
const WIND_P0: f64 = 1e6;
/// A gap between fixes longer than this (s) counts as this long (a link outage is not data).
const MAX_DT_S: f64 = 2.0;
/// The turn rate is the heading change since the previous fix over its interval, when that
/// interval is at most this long (s); otherwise 0.
const MAX_RATE_DT_S: f64 = 1.0;

/// The reported WIND's weight per second against one second of triangle, `age_s` after the
/// first WIND: (sigma_triangle / sigma_WIND(age))^2, sigma_WIND = 5 e^(-age/60) + 3 m/s.
pub fn wind_weight(age_s: f64) -> f64 {
    let sigma = WIND_SIGMA0_M_S * (-age_s.max(0.0) / WIND_CONVERGE_S).exp() + WIND_SIGMA_FLOOR_M_S;
    (TRIANGLE_SIGMA_M_S / sigma).powi(2)
}

/// The random walk's rate (variance per second) of a state whose information per second is
/// `info_per_s` so that the filter's steady state remembers about `memory_s`: a random walk
/// q measured at rate 1/R settles at P = sqrt(q R), a gain per second of sqrt(q / R) = 1 /
/// memory.
fn walk_rate(info_per_s: f64, memory_s: f64) -> f64 {
    1.0 / (info_per_s * memory_s * memory_s)
}

/// The estimate at a fix.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WindEstimate {
    /// Mean wind, where the air moves to (N, E), m/s.
    pub wind_ne: [f64; 2],
    /// 1-sigma uncertainty of each component, m/s.
    pub std_m_s: f64,
    /// The pitot scale k (true air speed / reported), 1 without evidence.
    pub airspeed_scale: f64,
    /// How long the heading lags the velocity, s (0 without evidence).
    pub yaw_lag_s: f64,
}

/// The Kalman filter; see the module doc.
#[derive(Debug, Clone, PartialEq)]
pub struct WindEstimator {
    /// State (wind N, wind E, k, k L).
    x: Vector4<f64>,
    /// Its covariance, in units of the triangle's variance.
    p: Matrix4<f64>,
    /// Forgotten sum of squared triangle innovations and of their weights.
    res2: f64,
    /// Forgotten total weight of the residuals.
    wsum: f64,
    /// Vehicle time of the last fix folded in, ms.
    last_ms: Option<u64>,
    /// The heading at the last fix that had one, and its time, for the turn rate.
    last_yaw: Option<(u64, f64)>,
    /// The reported airspeed the priors and the constants' drift are scaled by (the first
    /// seen), m/s; 0 before it.
    v_ref: f64,
    /// Vehicle time of the first WIND, ms: its assumed error shrinks from then on.
    first_wind_ms: Option<u64>,
    /// Whether anything measured the wind yet.
    measured: bool,
    /// The short mean of the wind samples ([`SHIFT_WINDOW_S`]): forgotten weight and sum.
    short_w: f64,
    short_sum: [f64; 2],
}

impl Default for WindEstimator {
    fn default() -> Self {
        Self::new()
    }
}

impl WindEstimator {
    /// An estimator with nothing folded in.
    pub fn new() -> Self {
        Self {
            x: Vector4::new(0.0, 0.0, 1.0, 0.0),
            p: Matrix4::from_diagonal(&Vector4::new(WIND_P0, WIND_P0, 0.0, 0.0)),
            res2: 0.0,
            wsum: 0.0,
            last_ms: None,
            last_yaw: None,
            v_ref: 0.0,
            first_wind_ms: None,
            measured: false,
            short_w: 0.0,
            short_sum: [0.0; 2],
        }
    }

    /// Folds in the fix at vehicle `time_ms`: ground velocity (N, E) m/s, heading `yaw` rad and
    /// reported `airspeed` m/s when known, the autopilot's WIND (N, E, where the air moves to)
    /// when it sent one. A fix not newer than the last, or non-finite input, is skipped (the
    /// estimate stays). Returns the estimate.
    pub fn update(
        &mut self,
        time_ms: u64,
        ground_ne: [f64; 2],
        yaw: Option<f64>,
        airspeed: Option<f64>,
        wind_msg: Option<[f64; 2]>,
    ) -> Option<WindEstimate> {
        let dt = match self.last_ms {
            None => 0.5,
            Some(t) if time_ms > t => ((time_ms - t) as f64 / 1000.0).min(MAX_DT_S),
            Some(_) => return self.estimate(),
        };
        let finite = |v: &[f64]| v.iter().all(|x| x.is_finite());
        if !finite(&ground_ne) {
            return self.estimate();
        }
        self.last_ms = Some(time_ms);
        let keep = (-dt / RESIDUAL_WINDOW_S).exp();
        self.res2 *= keep;
        self.wsum *= keep;
        let yaw = yaw.filter(|y| y.is_finite());
        // The turn rate from the previous heading (wrapped), 0 after a gap.
        let rate = match (yaw, self.last_yaw) {
            (Some(y), Some((t, y0))) if time_ms > t => {
                let h = (time_ms - t) as f64 / 1000.0;
                if h <= MAX_RATE_DT_S {
                    skydrop_sitl::geo::wrap_pi(y - y0) / h
                } else {
                    0.0
                }
            }
            _ => 0.0,
        };
        if let Some(y) = yaw {
            self.last_yaw = Some((time_ms, y));
        }
        let air = match (yaw, airspeed) {
            (Some(y), Some(v)) if v.is_finite() && v > 1.0 => Some((v, y.cos(), y.sin())),
            _ => None,
        };
        if let Some((v, _, _)) = air {
            if self.v_ref == 0.0 {
                // The priors on the constants, in seconds of data at this airspeed.
                self.v_ref = v;
                let v2 = v * v;
                self.p[(2, 2)] = 1.0 / (K_PRIOR_S * v2);
                self.p[(3, 3)] = 1.0 / (LAG_PRIOR_S * v2 * 0.01);
            }
        }
        // Predict: the wind wanders (faster while it shifts), the constants drift slowly.
        let keep_short = (-dt / SHIFT_WINDOW_S).exp();
        self.short_w *= keep_short;
        self.short_sum = self.short_sum.map(|v| v * keep_short);
        let qw = walk_rate(1.0, self.wind_memory_s());
        let v2 = self.v_ref.max(1.0).powi(2);
        let qk = walk_rate(v2, CONST_MEMORY_S);
        let ql = walk_rate(v2 * 0.01, CONST_MEMORY_S);
        if self.v_ref > 0.0 {
            self.p += Matrix4::from_diagonal(&Vector4::new(qw, qw, qk, ql)) * dt;
        } else {
            self.p[(0, 0)] += qw * dt;
            self.p[(1, 1)] += qw * dt;
        }
        if let Some((v, c, s)) = air {
            // Rows [1, 0, v c, -v r s] and [0, 1, v s, v r c]; z = ground velocity; R = 1 / dt.
            let h = Matrix2x4::new(
                1.0,
                0.0,
                v * c,
                -v * rate * s,
                0.0,
                1.0,
                v * s,
                v * rate * c,
            );
            let z = Vector2::new(ground_ne[0], ground_ne[1]);
            let innov = z - h * self.x;
            if self.measured {
                self.res2 += dt * innov.norm_squared();
                self.wsum += 2.0 * dt;
                // This fix's wind sample with the constants found, for the shift's short mean.
                let (k, kl) = (self.x[2], self.x[3]);
                let u = [
                    ground_ne[0] - k * v * c + kl * v * rate * s,
                    ground_ne[1] - k * v * s - kl * v * rate * c,
                ];
                self.short_w += dt;
                self.short_sum[0] += dt * u[0];
                self.short_sum[1] += dt * u[1];
            }
            self.correct(&h, innov, 1.0 / dt);
        }
        if let Some(w) = wind_msg.filter(|w| finite(w)) {
            let first = *self.first_wind_ms.get_or_insert(time_ms);
            let age_s = time_ms.saturating_sub(first) as f64 / 1000.0;
            let h = Matrix2x4::new(1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0);
            let innov = Vector2::new(w[0], w[1]) - h * self.x;
            self.correct(&h, innov, 1.0 / (dt * wind_weight(age_s)));
        }
        self.estimate()
    }

    /// The wind's memory now: [`WIND_MEMORY_S`], shortening towards [`SHIFT_MEMORY_S`] as the
    /// short mean of the wind samples stands off the estimate by 1.5 to 3 times the spread that
    /// mean has from the residuals alone (sigma sqrt(2 tau / window), tau the gusts'
    /// correlation time).
    fn wind_memory_s(&self) -> f64 {
        if self.short_w < 0.5 * SHIFT_WINDOW_S || !self.measured {
            return WIND_MEMORY_S;
        }
        let m = [
            self.short_sum[0] / self.short_w,
            self.short_sum[1] / self.short_w,
        ];
        let off = (m[0] - self.x[0]).hypot(m[1] - self.x[1]);
        let sigma = if self.wsum > 1.0 {
            (self.res2 / self.wsum).sqrt()
        } else {
            0.5
        };
        let spread = sigma * (2.0 * RESIDUAL_TAU_S / self.short_w).min(1.0).sqrt();
        let f = ((off / spread.max(1e-3) - 1.5) / 1.5).clamp(0.0, 1.0);
        let inv2 = (1.0 - f) / WIND_MEMORY_S.powi(2) + f / SHIFT_MEMORY_S.powi(2);
        1.0 / inv2.sqrt()
    }

    /// The Kalman correction by two measurements `h` with innovation `innov` and variance `r`
    /// each (a singular innovation covariance changes nothing).
    fn correct(&mut self, h: &Matrix2x4<f64>, innov: Vector2<f64>, r: f64) {
        let ph = self.p * h.transpose();
        let s = h * ph + nalgebra::Matrix2::identity() * r;
        let Some(s_inv) = s.try_inverse() else {
            return;
        };
        let k = ph * s_inv;
        let x = self.x + k * innov;
        // Joseph form: stays symmetric and positive.
        let i_kh = Matrix4::identity() - k * h;
        let p = i_kh * self.p * i_kh.transpose() + k * k.transpose() * r;
        if x.iter().all(|v| v.is_finite()) && p.iter().all(|v| v.is_finite()) {
            self.x = x;
            self.p = p;
            self.measured = true;
        }
    }

    /// The last estimate; None before any measurement of the wind.
    pub fn estimate(&self) -> Option<WindEstimate> {
        if !self.measured {
            return None;
        }
        // Residual variance per unit weight (a gust-free start: 0.5 m/s until there are
        // residuals), the filter's variance stretched by the residuals' correlation.
        let var = if self.wsum > 1.0 {
            self.res2 / self.wsum
        } else {
            0.25
        };
        let cov = 0.5 * (self.p[(0, 0)] + self.p[(1, 1)]) * var * RESIDUAL_TAU_S;
        let k = self.x[2];
        Some(WindEstimate {
            wind_ne: [self.x[0], self.x[1]],
            std_m_s: cov.max(0.0).sqrt(),
            airspeed_scale: k,
            yaw_lag_s: if k.abs() > 1e-6 { self.x[3] / k } else { 0.0 },
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Flies `secs` at 10 Hz from t0: heading from `yaw_of(t)`, true air speed 22 m/s, the
    /// pitot reading `22 / k`, wind `w`, WIND reported as `wind_msg(t)`.
    fn fly(
        e: &mut WindEstimator,
        t0: f64,
        secs: f64,
        k: f64,
        w: [f64; 2],
        yaw_of: impl Fn(f64) -> f64,
        wind_msg: impl Fn(f64) -> Option<[f64; 2]>,
    ) -> WindEstimate {
        fly_lagged(e, t0, secs, k, 0.0, w, yaw_of, wind_msg)
    }

    /// As [`fly`], the reported heading lagging the air vector by `lag` s (the velocity at t
    /// is the air along `yaw_of(t + lag)` plus the wind).
    #[allow(clippy::too_many_arguments)]
    fn fly_lagged(
        e: &mut WindEstimator,
        t0: f64,
        secs: f64,
        k: f64,
        lag: f64,
        w: [f64; 2],
        yaw_of: impl Fn(f64) -> f64,
        wind_msg: impl Fn(f64) -> Option<[f64; 2]>,
    ) -> WindEstimate {
        let mut out = None;
        let n = (secs * 10.0) as u64;
        for i in 0..=n {
            let t = t0 + i as f64 / 10.0;
            let y = yaw_of(t);
            let ya = yaw_of(t + lag);
            let g = [22.0 * ya.cos() + w[0], 22.0 * ya.sin() + w[1]];
            out = e.update((t * 1000.0) as u64, g, Some(y), Some(22.0 / k), wind_msg(t));
        }
        out.expect("an estimate")
    }

    #[test]
    fn exact_telemetry_gives_the_wind_at_once_in_straight_flight() {
        // k = 1, straight east at 22 m/s in a (3, -4) wind: ground (3, 18); with the k prior
        // at 1 the triangle is exact from the first fix.
        let mut e = WindEstimator::new();
        let est = fly(
            &mut e,
            0.0,
            10.0,
            1.0,
            [3.0, -4.0],
            |_| std::f64::consts::FRAC_PI_2,
            |_| None,
        );
        // Exact to the filter's (negligible) prior on the wind.
        assert!((est.wind_ne[0] - 3.0).abs() < 1e-4, "{est:?}");
        assert!((est.wind_ne[1] + 4.0).abs() < 1e-4, "{est:?}");
        assert!((est.airspeed_scale - 1.0).abs() < 1e-5);
        assert!(est.std_m_s < 0.01, "{est:?}");
    }

    #[test]
    fn a_wind_that_starts_wrong_does_not_hold_the_estimate() {
        // WIND converges from zero to the true (0, 5) with a 60 s time constant (an autopilot's
        // estimate after take-off): after 2 min of gentle turning the estimate is within
        // 0.15 m/s (WIND's late samples, still 0.7-1 m/s off, weigh a tenth of the triangle),
        // where a flight-long mean of WIND is still about 2 m/s off.
        let mut e = WindEstimator::new();
        let est = fly(
            &mut e,
            0.0,
            120.0,
            1.0,
            [0.0, 5.0],
            |t| 0.05 * t,
            |t| Some([0.0, 5.0 * (1.0 - (-t / 60.0).exp())]),
        );
        assert!((est.wind_ne[1] - 5.0).abs() < 0.15, "{est:?}");
        assert!(est.wind_ne[0].abs() < 0.15, "{est:?}");
        let mut mean = crate::mdp::MeanWind::new(600.0);
        for i in 0..=1200u64 {
            let t = i as f64 / 10.0;
            mean.update([0.0, 5.0 * (1.0 - (-t / 60.0).exp())], i * 100);
        }
        assert!(mean.mean().expect("mean")[1] < 3.0);
    }

    #[test]
    fn a_turn_finds_a_pitot_that_reads_7_percent_low() {
        // k = 1.07 (22 m/s read as 20.56): flying circles at 3 deg/s separates k from the
        // wind. The k prior (0.2 s of data) against 10 min of circling leaves k short of 1.07
        // by about 0.07 * 0.2 / 600 (the constants' memory is an hour), and the wind within
        // k's error times the air speed.
        let mut e = WindEstimator::new();
        let est = fly(
            &mut e,
            0.0,
            600.0,
            1.07,
            [-2.0, 4.0],
            |t| 0.0524 * t,
            |_| None,
        );
        let want = 1.07 - 0.07 * 0.2 / 600.0;
        assert!(
            (est.airspeed_scale - want).abs() < 0.001,
            "{est:?} vs {want}"
        );
        assert!((est.wind_ne[0] + 2.0).abs() < 0.05 && (est.wind_ne[1] - 4.0).abs() < 0.05);
    }

    #[test]
    fn a_heading_that_lags_in_turns_is_found_and_not_read_as_wind() {
        // ArduPlane's ATTITUDE yaw lags the velocity by about 0.2 s. Legs of 20 s joined by
        // 10 s turns at 9 deg/s: in a turn the lag turns the air vector by 0.2 * 0.157 = 1.8
        // deg, 0.69 m/s across the track at 22 m/s. Modelled, the lag is found and the wind
        // is exact to the linearisation; a pitot reading 7 % low is found alongside.
        let yaw = |t: f64| {
            let (cycle, phase) = ((t / 30.0).floor(), t.rem_euclid(30.0));
            let turned = cycle * 1.571
                + if phase > 20.0 {
                    0.157 * (phase - 20.0)
                } else {
                    0.0
                };
            0.3 + turned
        };
        let mut e = WindEstimator::new();
        let est = fly_lagged(&mut e, 0.0, 300.0, 1.07, 0.2, [1.0, 5.0], yaw, |_| None);
        assert!((est.yaw_lag_s - 0.2).abs() < 0.01, "{est:?}");
        assert!((est.airspeed_scale - 1.07).abs() < 0.002, "{est:?}");
        let err = (est.wind_ne[0] - 1.0).hypot(est.wind_ne[1] - 5.0);
        assert!(err < 0.05, "{est:?}");
        // Without a lag the lag found is nil.
        let mut e0 = WindEstimator::new();
        let est0 = fly_lagged(&mut e0, 0.0, 300.0, 1.07, 0.0, [1.0, 5.0], yaw, |_| None);
        assert!(est0.yaw_lag_s.abs() < 1e-3, "{est0:?}");
    }

    #[test]
    fn a_converged_but_biased_wind_does_not_pull_the_estimate() {
        // ArduPlane in calm air: WIND settles 0.8 m/s along the heading (its airspeed is low),
        // the pitot 7 % low. Circling legs separate k; WIND's weight (3 m/s floor) leaves
        // the estimate within 0.1 m/s of calm, where trusting WIND would read 0.8.
        let yaw = |t: f64| 0.05 * t;
        let mut e = WindEstimator::new();
        let est = fly(&mut e, 0.0, 300.0, 1.07, [0.0, 0.0], yaw, |t| {
            Some([0.8 * yaw(t).cos(), 0.8 * yaw(t).sin()])
        });
        assert!(est.wind_ne[0].hypot(est.wind_ne[1]) < 0.1, "{est:?}");
    }

    #[test]
    fn a_wind_shift_is_followed_with_the_winds_memory() {
        // Circling at 0.1 rad/s (a 63 s circle, as a loiter), the wind turns from (0, 5) to
        // (4, 0), a 6.4 m/s change: the shift is seen, the memory shortens and the error falls
        // to 31 % in 60 s and 15 % in 120 s (a steady 300 s memory would leave 82 % and 67 %);
        // once the offset is within what the spread explains the memory is long again and the
        // last 7 % fade with it. The pitot scale and the lag stay near their truths (1, 0).
        // (Circling three times slower, a step drags the lag towards 0.9 s for minutes: in a
        // slow turn a lag and a wind change look alike.)
        let mut e = WindEstimator::new();
        let turn = |t: f64| 0.1 * t;
        fly(&mut e, 0.0, 120.0, 1.0, [0.0, 5.0], turn, |_| None);
        for (t0, secs, within) in [
            (120.1, 60.0, 0.35),
            (180.2, 60.0, 0.17),
            (240.3, 120.0, 0.08),
        ] {
            let est = fly(&mut e, t0, secs, 1.0, [4.0, 0.0], turn, |_| None);
            let err = (est.wind_ne[0] - 4.0).hypot(est.wind_ne[1]);
            assert!(err < within * 6.4, "after {} s: {est:?}", t0 + secs - 120.0);
            assert!((est.airspeed_scale - 1.0).abs() < 0.01, "{est:?}");
            assert!(est.yaw_lag_s.abs() < 0.15, "{est:?}");
        }
    }

    #[test]
    fn without_an_airspeed_it_is_a_forgetting_mean_of_wind() {
        let mut e = WindEstimator::new();
        let mut est = None;
        for i in 0..100u64 {
            est = e.update(i * 100, [20.0, 0.0], None, None, Some([1.0, 2.0]));
        }
        let est = est.expect("estimate");
        assert!((est.wind_ne[0] - 1.0).abs() < 1e-4 && (est.wind_ne[1] - 2.0).abs() < 1e-4);
        // Nothing at all: no estimate.
        let mut none = WindEstimator::new();
        assert_eq!(none.update(0, [20.0, 0.0], None, None, None), None);
        // Garbage is skipped, an old fix too.
        let before = e.estimate();
        assert_eq!(
            e.update(20_000, [f64::NAN, 0.0], Some(0.0), Some(22.0), None),
            before
        );
        assert_eq!(
            e.update(5, [20.0, 0.0], Some(0.0), Some(22.0), None),
            before
        );
    }
}
