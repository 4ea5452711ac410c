//! 3-DOF point-mass fixed wing in level flight at constant airspeed (docs/design.md).
//!
//! `n' = V cos(psi) + w_n`, `e' = V sin(psi) + w_e`, `psi' = eta_turn * g * N_z / V` (the
//! coordinated turn, N_z = tan(bank)), and the inner loop tracks the commanded N_z with a
//! first-order lag tau. Wind moves the ground track, never the airspeed. Integrated at the
//! 50 Hz physics rate: the lag exactly (discrete exponential), the heading with the step's
//! mean N_z, the position with the step's mid-point heading.

use crate::atmosphere::G0;
use serde::{Deserialize, Serialize};

/// How the airframe responds to a turn command.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Airframe {
    /// Turn efficiency: achieved turn rate over the ideal g*N_z/V (ArduPlane measures ~0.74).
    pub eta_turn: f64,
    /// Inner-loop lag on N_z, s.
    pub tau_s: f64,
    /// Largest |N_z| the airframe will fly (tan of ROLL_LIMIT_DEG).
    pub nz_limit: f64,
}

/// The aircraft's state in local NED.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct AircraftState {
    /// Metres north of the origin.
    pub n: f64,
    /// Metres east of the origin.
    pub e: f64,
    /// Height above the origin, m (constant in level flight).
    pub h: f64,
    /// Heading (direction of the air velocity), rad from north, clockwise.
    pub psi: f64,
    /// Achieved lateral load factor tan(bank).
    pub nz: f64,
    /// True airspeed, m/s (constant in an episode).
    pub airspeed: f64,
}

impl AircraftState {
    /// Velocity over the ground (N, E), m/s.
    pub fn ground_velocity(&self, wind_ne: [f64; 2]) -> [f64; 2] {
        [
            self.airspeed * self.psi.cos() + wind_ne[0],
            self.airspeed * self.psi.sin() + wind_ne[1],
        ]
    }
    /// Bank angle, rad.
    pub fn roll(&self) -> f64 {
        self.nz.atan()
    }
    /// Ideal-airframe turn rate of this state, rad/s.
    pub fn turn_rate(&self, eta_turn: f64) -> f64 {
        eta_turn * G0 * self.nz / self.airspeed.max(1e-3)
    }
}

/// Precomputed integrator for a fixed substep `dt` and airframe.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Integrator {
    /// The airframe being integrated.
    pub airframe: Airframe,
    /// Substep, s.
    pub dt: f64,
    /// 1 - exp(-dt / tau): the exact discrete lag gain.
    lag_gain: f64,
}

impl Integrator {
    /// Builds an integrator for `airframe` at substep `dt`.
    pub fn new(airframe: Airframe, dt: f64) -> Self {
        let lag_gain = if airframe.tau_s > 0.0 {
            1.0 - (-dt / airframe.tau_s).exp()
        } else {
            1.0
        };
        Self {
            airframe,
            dt,
            lag_gain,
        }
    }

    /// Advances `s` by one substep under the commanded load factor `nz_cmd` in `wind_ne`.
    #[inline]
    pub fn step(&self, s: &mut AircraftState, nz_cmd: f64, wind_ne: [f64; 2]) {
        let lim = self.airframe.nz_limit;
        let cmd = if nz_cmd.is_finite() {
            nz_cmd.clamp(-lim, lim)
        } else {
            0.0
        };
        let nz0 = s.nz;
        let nz1 = nz0 + (cmd - nz0) * self.lag_gain;
        let v = s.airspeed.max(1e-3);
        let dpsi = self.airframe.eta_turn * G0 * 0.5 * (nz0 + nz1) / v * self.dt;
        let mid = s.psi + 0.5 * dpsi;
        let (sm, cm) = mid.sin_cos();
        s.n += (v * cm + wind_ne[0]) * self.dt;
        s.e += (v * sm + wind_ne[1]) * self.dt;
        s.psi = crate::geo::wrap_2pi(s.psi + dpsi);
        s.nz = nz1;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn af(eta: f64) -> Airframe {
        Airframe {
            eta_turn: eta,
            tau_s: 0.5,
            nz_limit: 2.0,
        }
    }

    #[test]
    fn settled_turn_rate_is_eta_g_nz_over_v() {
        for eta in [1.0, 0.74] {
            let it = Integrator::new(af(eta), 0.02);
            let mut s = AircraftState {
                airspeed: 100.0,
                ..Default::default()
            };
            // 5 s = 10 tau: the lag has settled to e^-10.
            for _ in 0..250 {
                it.step(&mut s, 1.0, [0.0; 2]);
            }
            let psi0 = s.psi;
            for _ in 0..50 {
                it.step(&mut s, 1.0, [0.0; 2]);
            }
            let rate = crate::geo::wrap_pi(s.psi - psi0) / 1.0;
            let expect = eta * G0 * 1.0 / 100.0; // 0.0980665 rad/s at eta 1
            assert!((rate / expect - 1.0).abs() < 0.005, "{rate} vs {expect}");
        }
    }

    #[test]
    fn lag_reaches_63_percent_after_tau() {
        let it = Integrator::new(af(1.0), 0.02);
        let mut s = AircraftState {
            airspeed: 50.0,
            ..Default::default()
        };
        for _ in 0..25 {
            it.step(&mut s, 1.0, [0.0; 2]);
        }
        assert!((s.nz - (1.0 - (-1.0f64).exp())).abs() < 1e-9, "{}", s.nz);
    }

    #[test]
    fn wind_moves_the_track_not_the_airspeed() {
        let it = Integrator::new(af(1.0), 0.02);
        let mut s = AircraftState {
            airspeed: 20.0,
            ..Default::default()
        };
        for _ in 0..50 {
            it.step(&mut s, 0.0, [0.0, 5.0]);
        }
        // One second north at 20 m/s in a 5 m/s wind blowing east.
        assert!((s.n - 20.0).abs() < 1e-9 && (s.e - 5.0).abs() < 1e-9);
        assert_eq!(s.airspeed, 20.0);
        let gv = s.ground_velocity([0.0, 5.0]);
        assert!((gv[0] - 20.0).abs() < 1e-12 && (gv[1] - 5.0).abs() < 1e-12);
    }

    #[test]
    fn commands_are_clamped_and_nan_is_wings_level() {
        let it = Integrator::new(
            Airframe {
                eta_turn: 1.0,
                tau_s: 0.0,
                nz_limit: 1.0,
            },
            0.02,
        );
        let mut s = AircraftState {
            airspeed: 20.0,
            ..Default::default()
        };
        it.step(&mut s, 5.0, [0.0; 2]);
        assert_eq!(s.nz, 1.0);
        it.step(&mut s, f64::NAN, [0.0; 2]);
        assert_eq!(s.nz, 0.0);
    }

    #[test]
    fn a_full_circle_closes() {
        // Constant bank, no lag: a circle of radius V^2/(g N_z) closes after 2 pi V/(g N_z).
        let it = Integrator::new(
            Airframe {
                eta_turn: 1.0,
                tau_s: 0.0,
                nz_limit: 2.0,
            },
            0.02,
        );
        let mut s = AircraftState {
            airspeed: 20.0,
            nz: 1.0,
            ..Default::default()
        };
        let period = std::f64::consts::TAU * 20.0 / G0; // 12.81 s
        let steps = (period / 0.02).round() as usize;
        for _ in 0..steps {
            it.step(&mut s, 1.0, [0.0; 2]);
        }
        assert!(s.n.hypot(s.e) < 0.5, "{} {}", s.n, s.e);
    }
}
