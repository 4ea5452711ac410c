//! The odds of a drop (issue 39): the impact distribution predicted at the release, from the
//! wind the vehicle reported during the flight.
//!
//! The model (per axis, the two axes alike and independent): the reported wind is a true
//! mean μ plus a gust g, a Gauss-Markov process with standard deviation σ and correlation
//! time τ, which goes on through the fall (skydrop-sitl's SIM_GUST_FALL evolving; real air).
//! The payload drifts with the air: over a fall of T seconds the gust moves it by
//! D = ∫ g dt, whose mean given the gust at the release g0 is k1 g0, k1 = τ (1 - e^(-T/τ)),
//! and whose variance is Q = σ² τ² (2T/τ - 3 + 4 e^(-T/τ) - e^(-2T/τ)) (≈ σ² 2τT for
//! T >> τ). The predictor aimed with a wind w (the `--impact-model`'s: the low-pass mean,
//! the newest WIND, the reset's, or the companion's estimate), so the impact lands at the
//! predicted point plus O = D + (μ - w) T. The companion estimates σ and τ from the flight's
//! WIND samples (their spread about their average, the lag-one correlation of successive
//! samples), and μ by their average A, whose error ε has the variance of an average of a
//! Gauss-Markov series ([`WindSamples::mean_estimate`]); with g0 = WIND_now - A + ε:
//! O = k1 (WIND_now - A) + (A - w) T + (D - k1 g0) + (k1 - T) ε, a mean offset and a spread
//! σ_O² = Q + (k1 - T)² Var ε. The miss distance is then Rice distributed about the target,
//! which gives P(hit) = P(miss <= R_fine), CEP50 and R95.
//!
//! Not modelled: GPS and airspeed errors, the release timing, the payload's own response to
//! a changing wind (it is taken to move with the air), a mean wind that shifts. The
//! calibration tables of `eval` show how well the numbers hold.

/// The odds of one release.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct DropOdds {
    /// Probability that the payload lands within R_fine of the target.
    pub p_hit: f64,
    /// Radius about the target holding half the impacts, m.
    pub cep50_m: f64,
    /// Radius about the target holding 95 % of the impacts, m.
    pub r95_m: f64,
    /// Mean impact point minus the target, north, m.
    pub mean_offset_n_m: f64,
    /// Mean impact point minus the target, east, m.
    pub mean_offset_e_m: f64,
    /// Standard deviation of the impact point per axis, m.
    pub sigma_m: f64,
    /// The gust's standard deviation per axis as estimated from the flight's WIND, m/s.
    pub gust_std_m_s: f64,
    /// The gust's correlation time as estimated, s.
    pub gust_tau_s: f64,
}

/// The flight's WIND samples (vehicle ms, where the air moves to N, E m/s), in order.
#[derive(Debug, Clone, Default)]
pub struct WindSamples {
    samples: Vec<(u64, [f64; 2])>,
}

/// Correlation times an estimate is held to, s.
const TAU_RANGE_S: [f64; 2] = [0.5, 120.0];

impl WindSamples {
    /// An empty record.
    pub fn new() -> Self {
        Self::default()
    }

    /// Records the WIND reported at `time_ms` (ignored unless newer than the last, and
    /// finite).
    pub fn push(&mut self, time_ms: u64, wind_ne: [f64; 2]) {
        if !(wind_ne[0].is_finite() && wind_ne[1].is_finite()) {
            return;
        }
        if self.samples.last().is_some_and(|&(t, _)| time_ms <= t) {
            return;
        }
        self.samples.push((time_ms, wind_ne));
    }

    /// Number of samples.
    pub fn len(&self) -> usize {
        self.samples.len()
    }

    /// True without samples.
    pub fn is_empty(&self) -> bool {
        self.samples.is_empty()
    }

    /// The newest sample.
    pub fn last(&self) -> Option<[f64; 2]> {
        self.samples.last().map(|s| s.1)
    }

    /// (σ per axis m/s, τ s) of the gust: the samples' spread about their average, and the
    /// lag-one correlation of successive residuals at their median spacing. (0, τ_min)
    /// with fewer than three samples or no spread.
    pub fn gust(&self) -> (f64, f64) {
        let n = self.samples.len();
        if n < 3 {
            return (0.0, TAU_RANGE_S[0]);
        }
        let mut avg = [0.0; 2];
        for (_, w) in &self.samples {
            avg[0] += w[0] / n as f64;
            avg[1] += w[1] / n as f64;
        }
        let r: Vec<[f64; 2]> = self
            .samples
            .iter()
            .map(|(_, w)| [w[0] - avg[0], w[1] - avg[1]])
            .collect();
        let ss: f64 = r.iter().map(|x| x[0] * x[0] + x[1] * x[1]).sum();
        let var = ss / (2.0 * (n as f64 - 1.0));
        if var <= 1e-12 {
            return (0.0, TAU_RANGE_S[0]);
        }
        let (mut num, mut den) = (0.0, 0.0);
        for i in 1..n {
            num += r[i][0] * r[i - 1][0] + r[i][1] * r[i - 1][1];
            den += r[i - 1][0] * r[i - 1][0] + r[i - 1][1] * r[i - 1][1];
        }
        let mut dts: Vec<f64> = self
            .samples
            .windows(2)
            .map(|w| (w[1].0 - w[0].0) as f64 / 1000.0)
            .collect();
        dts.sort_by(f64::total_cmp);
        let dt = dts[dts.len() / 2];
        let rho = if den > 0.0 { num / den } else { 0.0 };
        let tau = if rho >= 0.999 {
            TAU_RANGE_S[1]
        } else if rho <= 0.01 {
            TAU_RANGE_S[0]
        } else {
            -dt / rho.ln()
        };
        (var.sqrt(), tau.clamp(TAU_RANGE_S[0], TAU_RANGE_S[1]))
    }

    /// The samples' average, and the variance of that average as an estimate of the true
    /// mean under a gust (σ, τ) at the samples' spacing (per axis).
    pub fn mean_estimate(&self, sigma: f64, tau: f64) -> Option<([f64; 2], f64)> {
        let n = self.samples.len();
        if n == 0 {
            return None;
        }
        let mut avg = [0.0; 2];
        for (_, w) in &self.samples {
            avg[0] += w[0] / n as f64;
            avg[1] += w[1] / n as f64;
        }
        // Var(average) = σ² / n² Σ_i Σ_j ρ^|t_i - t_j|, the sum by the Markov recursion
        // S_j = ρ_j (S_(j-1) + 1) over the samples before j.
        let mut total = 0.0;
        let mut back = 0.0;
        for j in 0..n {
            if j > 0 {
                let dt = (self.samples[j].0 - self.samples[j - 1].0) as f64 / 1000.0;
                back = (-dt / tau.max(1e-9)).exp() * (back + 1.0);
            }
            total += 1.0 + 2.0 * back;
        }
        Some((avg, sigma * sigma * total / (n as f64 * n as f64)))
    }
}

/// How the payload follows the air during its fall: the weight h(s) with which the wind at
/// time s of a fall of T seconds moves the impact (a steady wind error of 1 m/s from s on
/// moves it by the integral of h from s).
#[derive(Debug, Clone, Copy)]
pub enum Response<'a> {
    /// A first-order lag of `tau_p` s throughout: h(s) = 1 - e^(-(T - s) / tau_p).
    Lag(f64),
    /// The payload's own rate of following the air, 1/s, every `dt` s from the release
    /// ([`skydrop_sitl::payload::horizontal_response`]): h(s) = k(s) times the integral
    /// from s to T of e^(-(K(t) - K(s))) dt, K the integral of k.
    Rates {
        /// Step of the table, s.
        dt: f64,
        /// The rates, 1/s.
        k: &'a [f64],
    },
}

impl Response<'_> {
    /// h at the fall's grid points `mid` (ascending, spacing `mid[1] - mid[0]`) of a fall of
    /// `t` s.
    fn weights(&self, mid: &[f64], t: f64) -> Vec<f64> {
        match *self {
            Response::Lag(tp) => {
                let tp = tp.max(1e-6);
                mid.iter().map(|s| 1.0 - (-(t - s) / tp).exp()).collect()
            }
            Response::Rates { dt, k } => {
                let n = mid.len();
                let ds = if n > 0 { t / n as f64 } else { 0.0 };
                let rate = |s: f64| {
                    let i = if dt > 0.0 { (s / dt) as usize } else { 0 };
                    k.get(i.min(k.len().saturating_sub(1)))
                        .copied()
                        .unwrap_or(0.0)
                };
                let r: Vec<f64> = mid.iter().map(|&s| rate(s)).collect();
                // Cumulative K at the grid points (midpoint rule), then for each s the decay
                // of a velocity kick to each later point, integrated to the ground.
                let mut big_k = vec![0.0; n];
                for i in 1..n {
                    big_k[i] = big_k[i - 1] + 0.5 * (r[i - 1] + r[i]) * ds;
                }
                (0..n)
                    .map(|i| {
                        let tail: f64 =
                            (i..n).map(|j| (-(big_k[j] - big_k[i])).exp()).sum::<f64>() - 0.5;
                        (r[i] * tail * ds).min(t - mid[i] + 0.5 * ds)
                    })
                    .collect()
            }
        }
    }
}

/// The odds of a release whose predicted impact point misses the target by `pred_offset`
/// (predicted minus target, N, E m), the payload falling `fall_s` seconds, with R_fine
/// `r_fine_m`; `samples` the flight's WIND, `wind_used` the predictor's wind (whichever
/// `--impact-model` chose it).
pub fn odds(
    samples: &WindSamples,
    wind_used: [f64; 2],
    pred_offset: [f64; 2],
    fall_s: f64,
    response: Response<'_>,
    r_fine_m: f64,
) -> DropOdds {
    let s = spread(samples, wind_used, pred_offset, fall_s, response);
    let nu = s.mean[0].hypot(s.mean[1]);
    DropOdds {
        p_hit: rice_cdf(r_fine_m, nu, s.sd),
        cep50_m: rice_quantile(0.5, nu, s.sd),
        r95_m: rice_quantile(0.95, nu, s.sd),
        mean_offset_n_m: s.mean[0],
        mean_offset_e_m: s.mean[1],
        sigma_m: s.sd,
        gust_std_m_s: s.gust_std,
        gust_tau_s: s.gust_tau,
    }
}

/// The impact distribution of [`odds`] before its radii: the mean offset from the target,
/// the spread per axis and the gust estimate behind them.
struct Spread {
    mean: [f64; 2],
    sd: f64,
    gust_std: f64,
    gust_tau: f64,
}

impl Spread {
    /// P(hit) alone (the radii cost a hundred times more).
    fn p_hit(&self, r_fine_m: f64) -> f64 {
        rice_cdf(r_fine_m, self.mean[0].hypot(self.mean[1]), self.sd)
    }
}

fn spread(
    samples: &WindSamples,
    wind_used: [f64; 2],
    pred_offset: [f64; 2],
    fall_s: f64,
    response: Response<'_>,
) -> Spread {
    let (sigma, tau) = samples.gust();
    let t = fall_s.max(0.0);
    let s2 = sigma * sigma;
    // The payload's response to the air: h(s) = 1 - e^(-(T - s)/tau_p) of a wind at time s
    // of the fall; H = its integral (what a steady wind error moves the impact per m/s), kappa
    // its integral against the gust's decay from g0, q the variance of the gust's drift given
    // g0 (a grid of the fall).
    let n = 80usize;
    let ds = t / n as f64;
    let mid: Vec<f64> = (0..n).map(|i| (i as f64 + 0.5) * ds).collect();
    let h = response.weights(&mid, t);
    let big_h: f64 = h.iter().sum::<f64>() * ds;
    let kappa: f64 = mid
        .iter()
        .zip(&h)
        .map(|(s, h)| h * (-s / tau).exp())
        .sum::<f64>()
        * ds;
    let mut q = 0.0;
    if s2 > 0.0 {
        for i in 0..n {
            for j in 0..n {
                let k = (-(mid[i] - mid[j]).abs() / tau).exp() - (-(mid[i] + mid[j]) / tau).exp();
                q += h[i] * h[j] * k;
            }
        }
        q *= s2 * ds * ds;
    }
    // The true mean, estimated by the flight's average WIND A (error eps); the gust now is
    // then g0 = WIND_now - A + eps. O = (mu - w) H + kappa g0 + (the drift's own spread).
    let (avg, var_eps) = samples
        .mean_estimate(sigma, tau)
        .unwrap_or((wind_used, 0.0));
    let now = samples.last().unwrap_or(wind_used);
    let mean = [
        pred_offset[0] + (avg[0] - wind_used[0]) * big_h + kappa * (now[0] - avg[0]),
        pred_offset[1] + (avg[1] - wind_used[1]) * big_h + kappa * (now[1] - avg[1]),
    ];
    let var_cond = (kappa - big_h) * (kappa - big_h) * var_eps;
    Spread {
        mean,
        sd: (q + var_cond).sqrt(),
        gust_std: sigma,
        gust_tau: tau,
    }
}

/// The odds of a release from state `k` (the state the payload leaves from) under the
/// mission geometry `g` (its predictor's wind, fall and R_fine).
pub fn of_release(
    samples: &WindSamples,
    k: &crate::mdp::Kinematics,
    g: &crate::mdp::MissionGeom,
    payload: &skydrop_sitl::payload::PayloadParams,
    ground_amsl_m: f64,
) -> DropOdds {
    let p = skydrop_sitl::payload::predict_impact([k.n, k.e], [k.vn, k.ve], g.wind_ne, &g.fall);
    let off = [p[0] - g.target[0], p[1] - g.target[1]];
    let air = (k.vn - g.wind_ne[0]).hypot(k.ve - g.wind_ne[1]);
    // The payload's own response along the fall from this height (the drop's: a fall
    // from the telemetry's height at the air speed the release leaves with).
    let rates = skydrop_sitl::payload::horizontal_response(air, k.h, payload, ground_amsl_m);
    odds(
        samples,
        g.wind_ne,
        off,
        g.fall.fall_time_s,
        Response::Rates {
            dt: skydrop_sitl::payload::FALL_DT,
            k: &rates,
        },
        g.r_fine_m,
    )
}

/// How many heights [`best_drop_height`] weighs across a range (ends included).
pub const DROP_HEIGHT_GRID: usize = 11;

/// The drop height chosen within `range` (heights above the origin, m, low to high): the one
/// whose release, aimed at the target (the predicted offset zero), has the least spread and
/// so the highest P(hit)
/// under the flight's WIND `samples` (the predictor's wind `wind_used`), at air speed
/// `air_m_s`, the still-air fall from height h being `fall_at(h)`, with R_fine `r_fine_m`.
/// [`DROP_HEIGHT_GRID`] heights across the range and `current_h` (when inside it) are
/// weighed; of equal spreads the height nearest `current_h` wins (no height change for
/// nothing: in calm air nothing spreads, and the vehicle stays). Returns the height and
/// its P(hit) (P(hit) alone: [`odds`]' radii cost a hundred times more).
pub fn best_drop_height(
    samples: &WindSamples,
    wind_used: [f64; 2],
    air_m_s: f64,
    range: [f64; 2],
    current_h: f64,
    mut fall_at: impl FnMut(f64) -> skydrop_sitl::payload::FallSummary,
    r_fine_m: f64,
) -> (f64, f64) {
    let (lo, hi) = (range[0].min(range[1]), range[0].max(range[1]));
    let n = DROP_HEIGHT_GRID;
    let mut hs: Vec<f64> = (0..n)
        .map(|i| lo + (hi - lo) * i as f64 / (n - 1) as f64)
        .collect();
    if (lo..=hi).contains(&current_h) {
        hs.push(current_h);
    }
    let falls: Vec<(f64, f64, f64)> = hs
        .iter()
        .map(|&h| {
            let f = fall_at(h);
            (
                h,
                f.fall_time_s,
                throw_tau(f.range_m, air_m_s, f.fall_time_s),
            )
        })
        .collect();
    // Aimed at the target, P(hit) falls as the spread grows (and saturates at 1 where the
    // spread is well inside R_fine): the least spread is the best height.
    let spreads: Vec<Spread> = falls
        .iter()
        // (The throw's first-order lag: it orders the heights as the payload's own response
        // does, for a fraction of the cost.)
        .map(|&(_, t, tau)| spread(samples, wind_used, [0.0, 0.0], t, Response::Lag(tau)))
        .collect();
    let least = spreads.iter().map(|s| s.sd).fold(f64::INFINITY, f64::min);
    let (h, s) = falls
        .iter()
        .zip(&spreads)
        .filter(|(_, s)| s.sd <= least * (1.0 + 1e-9) + 1e-12)
        .min_by(|a, b| {
            (a.0 .0 - current_h)
                .abs()
                .total_cmp(&(b.0 .0 - current_h).abs())
        })
        .expect("at least the grid");
    (h.0, s.p_hit(r_fine_m))
}

/// The payload's horizontal response time: the tau_p with which a first-order drag
/// u' = -u / tau_p carries air speed `air_m_s` `range_m` in `fall_s` seconds,
/// range = V tau_p (1 - e^(-T/tau_p)) (bisection; 1e6 s for a throw without drag).
pub fn throw_tau(range_m: f64, air_m_s: f64, fall_s: f64) -> f64 {
    let (v, t) = (air_m_s.max(1e-6), fall_s.max(1e-6));
    let f = |tp: f64| v * tp * (1.0 - (-t / tp).exp());
    if range_m >= f(1e6) {
        return 1e6;
    }
    let (mut lo, mut hi) = (1e-6f64, 1e6f64);
    for _ in 0..100 {
        let mid = (lo * hi).sqrt();
        if f(mid) < range_m {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    (lo * hi).sqrt()
}

/// I0(x) e^(-x), the exponentially scaled modified Bessel function of order 0 (Abramowitz
/// and Stegun 9.8.1-9.8.2, error under 2e-7 relative).
pub fn bessel_i0e(x: f64) -> f64 {
    let ax = x.abs();
    if ax < 3.75 {
        let y = (x / 3.75).powi(2);
        let i0 = 1.0
            + y * (3.515_622_9
                + y * (3.089_942_4
                    + y * (1.206_749_2 + y * (0.265_973_2 + y * (0.036_076_8 + y * 0.004_581_3)))));
        i0 * (-ax).exp()
    } else {
        let y = 3.75 / ax;
        (0.398_942_28
            + y * (0.013_285_92
                + y * (0.002_253_19
                    + y * (-0.001_575_65
                        + y * (0.009_162_81
                            + y * (-0.020_577_06
                                + y * (0.026_355_37 + y * (-0.016_476_33 + y * 0.003_923_77))))))))
            / ax.sqrt()
    }
}

/// P(|mu + N(0, sd^2 I)| <= r) in the plane, |mu| = `nu`: the Rice distribution's CDF, by
/// Simpson's rule over [0, r] (a point mass at `nu` when sd is 0).
pub fn rice_cdf(r: f64, nu: f64, sd: f64) -> f64 {
    if r <= 0.0 {
        return 0.0;
    }
    if sd <= 1e-9 {
        return if nu <= r { 1.0 } else { 0.0 };
    }
    let s2 = sd * sd;
    // Beyond nu + 10 sd nothing is left: integrate to there at most.
    let top = r.min(nu + 10.0 * sd);
    let lo = (nu - 10.0 * sd).max(0.0);
    if top <= lo {
        return if r >= nu + 10.0 * sd { 1.0 } else { 0.0 };
    }
    let n = 400;
    let h = (top - lo) / n as f64;
    let f = |x: f64| {
        let z = x * nu / s2;
        x / s2 * (-(x - nu) * (x - nu) / (2.0 * s2)).exp() * bessel_i0e(z)
    };
    let mut acc = f(lo) + f(top);
    for i in 1..n {
        let x = lo + h * i as f64;
        acc += if i % 2 == 1 { 4.0 * f(x) } else { 2.0 * f(x) };
    }
    (acc * h / 3.0).clamp(0.0, 1.0)
}

/// The radius holding fraction `p` of the Rice distribution (bisection on [`rice_cdf`]).
pub fn rice_quantile(p: f64, nu: f64, sd: f64) -> f64 {
    if sd <= 1e-9 {
        return nu;
    }
    let (mut lo, mut hi) = (0.0, nu + 10.0 * sd);
    for _ in 0..60 {
        let mid = 0.5 * (lo + hi);
        if rice_cdf(mid, nu, sd) < p {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    0.5 * (lo + hi)
}

/// Ten bins of predicted P(hit) against the observed hit rate.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Calibration {
    /// Per bin [i/10, (i+1)/10): releases, mean predicted P(hit), observed hits.
    pub bins: Vec<CalibrationBin>,
}

/// One bin of a [`Calibration`].
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct CalibrationBin {
    /// Lower edge of predicted P(hit).
    pub p_lo: f64,
    /// Upper edge.
    pub p_hi: f64,
    /// Releases in the bin.
    pub count: u64,
    /// Mean predicted P(hit) of those releases (0 when empty).
    pub predicted: f64,
    /// Their observed hit rate (0 when empty).
    pub observed: f64,
}

impl Calibration {
    /// The table of `(predicted P(hit), hit)` pairs.
    pub fn of(pairs: impl IntoIterator<Item = (f64, bool)>) -> Self {
        let mut n = [0u64; 10];
        let mut sp = [0.0; 10];
        let mut hits = [0u64; 10];
        for (p, hit) in pairs {
            if !p.is_finite() {
                continue;
            }
            let i = ((p * 10.0).floor() as usize).min(9);
            n[i] += 1;
            sp[i] += p;
            hits[i] += hit as u64;
        }
        Self {
            bins: (0..10)
                .map(|i| CalibrationBin {
                    p_lo: i as f64 / 10.0,
                    p_hi: (i + 1) as f64 / 10.0,
                    count: n[i],
                    predicted: if n[i] > 0 { sp[i] / n[i] as f64 } else { 0.0 },
                    observed: if n[i] > 0 {
                        hits[i] as f64 / n[i] as f64
                    } else {
                        0.0
                    },
                })
                .collect(),
        }
    }

    /// One line per non-empty bin, for the console.
    pub fn lines(&self) -> String {
        let mut s = String::new();
        for b in self.bins.iter().filter(|b| b.count > 0) {
            s.push_str(&format!(
                "  P(hit) {:.1}-{:.1}: {:5} releases, predicted {:.3}, observed {:.3}\n",
                b.p_lo, b.p_hi, b.count, b.predicted, b.observed
            ));
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rice_reduces_to_rayleigh_and_to_a_point() {
        // Rayleigh: P(r <= R) = 1 - exp(-R^2 / (2 sd^2)); CEP50 = sd sqrt(2 ln 2).
        let sd: f64 = 3.0;
        for r in [1.0f64, 3.0, 7.0] {
            let want = 1.0 - (-r * r / (2.0 * sd * sd)).exp();
            assert!((rice_cdf(r, 0.0, sd) - want).abs() < 1e-6, "{r}");
        }
        let cep = rice_quantile(0.5, 0.0, sd);
        assert!((cep - sd * (2.0 * 2f64.ln()).sqrt()).abs() < 1e-4, "{cep}");
        // R95 = sd sqrt(2 ln 20).
        let r95 = rice_quantile(0.95, 0.0, sd);
        assert!((r95 - sd * (2.0 * 20f64.ln()).sqrt()).abs() < 1e-4, "{r95}");
        assert_eq!(rice_cdf(5.0, 4.0, 0.0), 1.0);
        assert_eq!(rice_cdf(3.0, 4.0, 0.0), 0.0);
        // Far off-centre it is nearly normal in the radial direction: P(r <= nu) ~ 1/2.
        let p = rice_cdf(100.0, 100.0, 1.0);
        assert!((p - 0.5).abs() < 0.01, "{p}");
    }

    #[test]
    fn bessel_matches_tabulated_values() {
        // I0(1) = 1.2660658, I0(5) = 27.239872.
        assert!((bessel_i0e(1.0) * 1f64.exp() - 1.266_065_8).abs() < 1e-6);
        assert!((bessel_i0e(5.0) * 5f64.exp() - 27.239_872).abs() < 1e-4);
    }

    fn samples(n: u64, f: impl Fn(u64) -> [f64; 2]) -> WindSamples {
        let mut s = WindSamples::new();
        for i in 0..n {
            s.push(i * 500, f(i));
        }
        s
    }

    #[test]
    fn calm_air_odds_are_the_prediction() {
        let s = samples(100, |_| [0.0, 5.0]);
        let o = odds(&s, [0.0, 5.0], [3.0, 4.0], 8.0, Response::Lag(5.0), 10.0);
        assert_eq!(o.gust_std_m_s, 0.0);
        assert_eq!(o.sigma_m, 0.0);
        assert_eq!(o.p_hit, 1.0);
        assert!((o.cep50_m - 5.0).abs() < 1e-9);
        let far = odds(&s, [0.0, 5.0], [8.0, 8.0], 8.0, Response::Lag(5.0), 10.0);
        assert_eq!(far.p_hit, 0.0);
    }

    #[test]
    fn a_gust_estimate_recovers_spread_and_correlation_time() {
        // An AR(1) sequence with rho = exp(-0.5 / 5): tau 5 s at 0.5 s; sd 2.
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let rho: f64 = (-0.1f64).exp();
        let b = 2.0 * (1.0 - rho * rho).sqrt();
        let mut g = [0.0f64; 2];
        let mut s = WindSamples::new();
        for i in 0..20_000u64 {
            for gi in g.iter_mut() {
                let z: f64 = {
                    let u1: f64 = rng.random::<f64>().max(1e-12);
                    let u2: f64 = rng.random();
                    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
                };
                *gi = rho * *gi + b * z;
            }
            s.push(i * 500, [1.0 + g[0], g[1]]);
        }
        let (sd, tau) = s.gust();
        assert!((sd - 2.0).abs() < 0.1, "{sd}");
        assert!((tau - 5.0).abs() < 0.5, "{tau}");
    }

    #[test]
    fn a_payload_that_moves_with_the_air_drifts_by_the_gusts_integral() {
        // tau_p -> 0: h = 1 over the fall, the drift is the integral of the gust, whose
        // variance given g0 is sigma^2 tau^2 (2x - 3 + 4e^-x - e^-2x); the rest of the spread
        // is the average's error through (kappa - H). tau_p -> infinity: no drag, no drift.
        let s = samples(400, |i| [if i % 7 < 3 { 1.0 } else { -1.0 }, 0.0]);
        let (sd, tau) = s.gust();
        let (_, var_eps) = s.mean_estimate(sd, tau).unwrap();
        let t: f64 = 40.0;
        let o = odds(&s, [0.0, 0.0], [0.0, 0.0], t, Response::Lag(1e-6), 30.0);
        let x = t / tau;
        let q = sd * sd * tau * tau * (2.0 * x - 3.0 + 4.0 * (-x).exp() - (-2.0 * x).exp());
        let k1 = tau * (1.0 - (-x).exp());
        let want = (q + (k1 - t).powi(2) * var_eps).sqrt();
        assert!(
            (o.sigma_m - want).abs() < 0.05 * want,
            "{} vs {want}",
            o.sigma_m
        );
        let free = odds(&s, [0.0, 0.0], [0.0, 0.0], t, Response::Lag(1e6), 30.0);
        assert!(free.sigma_m < 1e-3 * want, "{}", free.sigma_m);
    }

    #[test]
    fn the_drop_height_is_the_lowest_in_a_gust_and_unchanged_in_calm_air() {
        let pc = skydrop_sitl::preset::PresetConfig::paper();
        let fall = |h| skydrop_sitl::payload::still_air_fall(100.0, h, &pc.payload, 0.0);
        // A gusty record (sd ~1 m/s, tau under 1 s) against R_fine 5 m.
        let gusty = samples(400, |i| [if i % 7 < 3 { 1.0 } else { -1.0 }, 0.0]);
        let (h, o) = best_drop_height(
            &gusty,
            [0.0, 0.0],
            100.0,
            [1000.0, 4000.0],
            3000.0,
            fall,
            5.0,
        );
        assert_eq!(h, 1000.0, "the shortest fall drifts least");
        // Its odds are those of a release aimed from there.
        let f = skydrop_sitl::payload::still_air_fall(100.0, 1000.0, &pc.payload, 0.0);
        let tau = throw_tau(f.range_m, 100.0, f.fall_time_s);
        assert_eq!(
            o,
            odds(
                &gusty,
                [0.0, 0.0],
                [0.0; 2],
                f.fall_time_s,
                Response::Lag(tau),
                5.0
            )
            .p_hit
        );
        let high = best_drop_height(
            &gusty,
            [0.0, 0.0],
            100.0,
            [4000.0, 4000.0],
            3000.0,
            fall,
            5.0,
        );
        assert!(high.1 < o && high.0 == 4000.0, "{high:?}");
        // Calm: every height hits; the vehicle stays where it is (inside the range) or goes
        // to the nearest end.
        let calm = samples(100, |_| [0.0, 5.0]);
        let at = |cur: f64| {
            best_drop_height(&calm, [0.0, 5.0], 100.0, [1000.0, 4000.0], cur, fall, 30.0).0
        };
        assert_eq!(at(3000.0), 3000.0);
        assert_eq!(at(5000.0), 4000.0);
        assert_eq!(at(500.0), 1000.0);
    }

    #[test]
    fn a_constant_response_rate_is_the_first_order_lag_and_the_payloads_own_is_quicker_late() {
        let mid: Vec<f64> = (0..80).map(|i| (i as f64 + 0.5) * 0.25).collect();
        let lag = Response::Lag(4.0).weights(&mid, 20.0);
        let k = vec![0.25; 400];
        let rates = Response::Rates { dt: 0.05, k: &k }.weights(&mid, 20.0);
        for (a, b) in lag.iter().zip(&rates) {
            assert!((a - b).abs() < 0.02, "{a} vs {b}");
        }
        // The paper payload from 1 km at 100 m/s: fast at the release (~100 m/s of air), then
        // its terminal velocity over g, about 8 s, where the throw's fit says 9.3 s; the late
        // weights, and so the drift, are larger than the fit's.
        let pc = skydrop_sitl::preset::PresetConfig::paper();
        let r = skydrop_sitl::payload::horizontal_response(100.0, 1000.0, &pc.payload, 0.0);
        let f = skydrop_sitl::payload::still_air_fall(100.0, 1000.0, &pc.payload, 0.0);
        assert!(
            (r.len() as f64 * 0.05 - f.fall_time_s).abs() < 0.06,
            "{}",
            r.len()
        );
        let late = 1.0 / r[r.len() - 1];
        assert!((7.5..8.8).contains(&late), "{late}");
        assert!(r[0] > 1.5 * r[r.len() - 1], "{} {}", r[0], r[r.len() - 1]);
        let tp = throw_tau(f.range_m, 100.0, f.fall_time_s);
        assert!((9.0..9.6).contains(&tp), "{tp}");
        let t = f.fall_time_s;
        let mid: Vec<f64> = (0..80).map(|i| (i as f64 + 0.5) * t / 80.0).collect();
        let own = Response::Rates { dt: 0.05, k: &r }.weights(&mid, t);
        let fit = Response::Lag(tp).weights(&mid, t);
        let (a, b): (f64, f64) = (own.iter().sum(), fit.iter().sum());
        assert!(a > 1.1 * b, "{a} vs {b}");
        assert!(own
            .iter()
            .zip(&mid)
            .all(|(h, s)| *h <= t - s + t / 80.0 && *h >= 0.0));
    }

    #[test]
    fn the_throws_response_time_gives_back_its_range() {
        let tp = throw_tau(97.0, 24.0, 6.0);
        assert!(
            (24.0 * tp * (1.0 - (-6.0 / tp).exp()) - 97.0).abs() < 1e-6,
            "{tp}"
        );
        assert!((tp - 7.0).abs() < 0.5, "{tp}");
        assert_eq!(throw_tau(200.0, 24.0, 6.0), 1e6, "no drag reaches V T");
    }

    #[test]
    fn the_average_of_correlated_samples_errs_by_the_markov_sum() {
        // Uncorrelated (tau far below the spacing): sigma^2 / n; fully correlated: sigma^2.
        let s = samples(100, |_| [0.0, 0.0]);
        let (_, v) = s.mean_estimate(2.0, 1e-6).unwrap();
        assert!((v - 4.0 / 100.0).abs() < 1e-12, "{v}");
        let (_, v) = s.mean_estimate(2.0, 1e9).unwrap();
        assert!((v - 4.0).abs() < 1e-6, "{v}");
        // Two samples 0.5 s apart, tau 5 s: sigma^2 (2 + 2 rho) / 4.
        let two = samples(2, |_| [0.0, 0.0]);
        let (_, v) = two.mean_estimate(1.0, 5.0).unwrap();
        assert!(
            (v - (2.0 + 2.0 * (-0.1f64).exp()) / 4.0).abs() < 1e-12,
            "{v}"
        );
    }

    #[test]
    fn calibration_bins_count_and_average() {
        let c = Calibration::of([(0.05, false), (0.15, true), (0.95, true), (1.0, false)]);
        assert_eq!(c.bins.len(), 10);
        assert_eq!(c.bins[0].count, 1);
        assert_eq!(c.bins[1].observed, 1.0);
        assert_eq!(c.bins[9].count, 2);
        assert!((c.bins[9].predicted - 0.975).abs() < 1e-12);
        assert_eq!(c.bins[9].observed, 0.5);
    }
}
