//! Payload ballistics: a point mass with quadratic drag in ISA air, falling in a uniform wind.
//!
//! RK4 at a fixed 0.05 s step until the payload reaches the ground (flat terrain at the
//! origin's altitude); the last step is cut at the ground by linear interpolation of the
//! step's end points. The same function is the SITL's real fall and the companion's impact
//! predictor. In a uniform wind the fall seen from the air mass does not depend on the wind,
//! so the predictor can cache the still-air range [`FallSummary::range_m`] and fall time of an
//! episode and add `wind * fall_time` (Eq. 4), see [`predict_impact`].

use crate::atmosphere;
use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

/// Integration step of the fall, seconds.
pub const FALL_DT: f64 = 0.05;
/// Longest fall integrated before giving up (a guard against non-physical inputs), seconds.
pub const MAX_FALL_S: f64 = 600.0;

/// Physical properties of the payload.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PayloadParams {
    /// Mass, kg: sets how strongly drag decelerates the payload.
    pub mass_kg: f64,
    /// Drag coefficient times reference area, m^2 (0 = vacuum, for checks against V*sqrt(2h/g)).
    pub cda_m2: f64,
}

impl Default for PayloadParams {
    fn default() -> Self {
        Self {
            mass_kg: 20.0,
            cda_m2: 0.05,
        }
    }
}

/// Position and velocity of the falling payload in local NED (metres, m/s).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct FallState {
    /// Position, NED metres (d = 0 is the ground).
    pub pos: [f64; 3],
    /// Velocity over ground, NED m/s.
    pub vel: [f64; 3],
}

/// Where and when the payload hit the ground.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Impact {
    /// North of the origin, metres.
    pub n: f64,
    /// East of the origin, metres.
    pub e: f64,
    /// Time from release to ground contact, seconds.
    pub fall_time_s: f64,
}

/// Still-air fall of a level release: what the predictor caches per episode.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct FallSummary {
    /// Horizontal distance from release to impact with no wind (a_payload), metres.
    pub range_m: f64,
    /// Fall time, seconds.
    pub fall_time_s: f64,
}

fn accel(
    vel: &Vector3<f64>,
    pos_d: f64,
    wind_ne: [f64; 2],
    k: f64,
    origin_alt_m: f64,
) -> Vector3<f64> {
    let rel = vel - Vector3::new(wind_ne[0], wind_ne[1], 0.0);
    let speed = rel.norm();
    let c = if k > 0.0 {
        k * atmosphere::density(origin_alt_m - pos_d) * speed
    } else {
        0.0
    };
    // Drag against the air-relative velocity, gravity down (NED): [-c r_n, -c r_e, g - c r_d].
    let mut a = rel * -c;
    a[2] += atmosphere::G0;
    a
}

fn rk4(s: &FallState, dt: f64, wind_ne: [f64; 2], k: f64, alt0: f64) -> FallState {
    let f = |p: &Vector3<f64>, v: &Vector3<f64>| (*v, accel(v, p[2], wind_ne, k, alt0));
    let (pos, vel) = (Vector3::from(s.pos), Vector3::from(s.vel));
    let h = dt / 2.0;
    let (k1p, k1v) = f(&pos, &vel);
    let (k2p, k2v) = f(&(pos + k1p * h), &(vel + k1v * h));
    let (k3p, k3v) = f(&(pos + k2p * h), &(vel + k2v * h));
    let (k4p, k4v) = f(&(pos + k3p * dt), &(vel + k3v * dt));
    let pos = pos + (k1p + k2p * 2.0 + k3p * 2.0 + k4p) * (dt / 6.0);
    let vel = vel + (k1v + k2v * 2.0 + k3v * 2.0 + k4v) * (dt / 6.0);
    FallState {
        pos: pos.into(),
        vel: vel.into(),
    }
}

/// Integrates the fall from `release` to the ground. `path`, if given, receives every state
/// (release, each step, and the cut ground point) for plots.
pub fn fall(
    release: FallState,
    wind_ne: [f64; 2],
    params: &PayloadParams,
    origin_alt_m: f64,
    path: Option<&mut Vec<[f64; 3]>>,
) -> Impact {
    fall_in(release, |_| wind_ne, params, origin_alt_m, path)
}

/// How fast the payload of a level still-air release at `airspeed` from `height_m` follows
/// a change of the horizontal wind, step by step of its fall ([`FALL_DT`] apart, from the
/// release): the quadratic drag linearised about the fall, d(drag) / d(horizontal air
/// velocity) per unit mass = k rho (|v| + v_h^2 / (2 |v|)) (1/s; the two horizontal axes
/// averaged: along the motion the drag stiffens with the speed, across it not). Fast at the
/// release, the payload then lags a gust by its terminal velocity over g (about 8 s for the
/// paper preset's payload) where a first-order fit of the whole throw says 9-12 s.
pub fn horizontal_response(
    airspeed: f64,
    height_m: f64,
    params: &PayloadParams,
    origin_alt_m: f64,
) -> Vec<f64> {
    let k = if params.mass_kg > 0.0 {
        0.5 * params.cda_m2.max(0.0) / params.mass_kg
    } else {
        0.0
    };
    let mut s = FallState {
        pos: [0.0, 0.0, -height_m],
        vel: [airspeed, 0.0, 0.0],
    };
    let mut out = Vec::new();
    let mut t = 0.0;
    while s.pos[2] < 0.0 && t < MAX_FALL_S {
        let v = Vector3::from(s.vel);
        let (speed, vh2) = (v.norm(), v[0] * v[0] + v[1] * v[1]);
        let rate = if speed > 0.0 {
            k * atmosphere::density(origin_alt_m - s.pos[2]) * (speed + vh2 / (2.0 * speed))
        } else {
            0.0
        };
        out.push(rate);
        s = rk4(&s, FALL_DT, [0.0, 0.0], k, origin_alt_m);
        t += FALL_DT;
    }
    out
}

/// [`fall`] in a wind that changes during the fall: `wind_at(t)` is the wind (N, E) of the
/// step starting `t` s after the release, held over that 0.05 s step. It is asked for at
/// increasing `t`, once per step; a constant gives exactly [`fall`].
pub fn fall_in(
    release: FallState,
    mut wind_at: impl FnMut(f64) -> [f64; 2],
    params: &PayloadParams,
    origin_alt_m: f64,
    mut path: Option<&mut Vec<[f64; 3]>>,
) -> Impact {
    let k = if params.mass_kg > 0.0 {
        0.5 * params.cda_m2.max(0.0) / params.mass_kg
    } else {
        0.0
    };
    let mut s = release;
    let mut t = 0.0;
    if let Some(p) = path.as_deref_mut() {
        p.push(s.pos);
    }
    if s.pos[2] >= 0.0 {
        return Impact {
            n: s.pos[0],
            e: s.pos[1],
            fall_time_s: 0.0,
        };
    }
    while t < MAX_FALL_S {
        let next = rk4(&s, FALL_DT, wind_at(t), k, origin_alt_m);
        if next.pos[2] >= 0.0 {
            // Cut the step where the linearly interpolated height reaches zero.
            let f = -s.pos[2] / (next.pos[2] - s.pos[2]);
            let n = s.pos[0] + f * (next.pos[0] - s.pos[0]);
            let e = s.pos[1] + f * (next.pos[1] - s.pos[1]);
            if let Some(p) = path.as_deref_mut() {
                p.push([n, e, 0.0]);
            }
            return Impact {
                n,
                e,
                fall_time_s: t + f * FALL_DT,
            };
        }
        s = next;
        t += FALL_DT;
        if let Some(p) = path.as_deref_mut() {
            p.push(s.pos);
        }
    }
    Impact {
        n: s.pos[0],
        e: s.pos[1],
        fall_time_s: t,
    }
}

/// Still-air fall of a level release at `airspeed` from `height_m` above the ground.
pub fn still_air_fall(
    airspeed: f64,
    height_m: f64,
    params: &PayloadParams,
    origin_alt_m: f64,
) -> FallSummary {
    let imp = fall(
        FallState {
            pos: [0.0, 0.0, -height_m],
            vel: [airspeed, 0.0, 0.0],
        },
        [0.0, 0.0],
        params,
        origin_alt_m,
        None,
    );
    FallSummary {
        range_m: imp.n.hypot(imp.e),
        fall_time_s: imp.fall_time_s,
    }
}

/// Predicted impact point (N, E) of a level release from `pos_ne` with ground velocity
/// `vel_ne` in the uniform wind `wind_ne`, given the episode's cached still-air fall.
/// Exact for a uniform wind: in the air mass the payload leaves with the air velocity
/// (vel - wind), falls `summary.range_m` along it, and the air mass drifts `wind * t_fall`.
pub fn predict_impact(
    pos_ne: [f64; 2],
    vel_ne: [f64; 2],
    wind_ne: [f64; 2],
    summary: &FallSummary,
) -> [f64; 2] {
    let air = [vel_ne[0] - wind_ne[0], vel_ne[1] - wind_ne[1]];
    let sp = air[0].hypot(air[1]);
    let (un, ue) = if sp > 1e-9 {
        (air[0] / sp, air[1] / sp)
    } else {
        (0.0, 0.0)
    };
    [
        pos_ne[0] + summary.range_m * un + wind_ne[0] * summary.fall_time_s,
        pos_ne[1] + summary.range_m * ue + wind_ne[1] * summary.fall_time_s,
    ]
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::preset::Preset;

    const ALT0: f64 = 584.0;

    #[test]
    fn vacuum_range_is_v_sqrt_2h_over_g_at_every_preset_corner() {
        let vac = PayloadParams {
            mass_kg: 1.0,
            cda_m2: 0.0,
        };
        for p in [Preset::Paper, Preset::Small] {
            let c = p.config();
            for v in [c.airspeed_m_s[0], c.airspeed_m_s[1]] {
                for h in [c.alt_m[0], c.alt_m[1]] {
                    let s = still_air_fall(v, h, &vac, ALT0);
                    let expect = v * (2.0 * h / atmosphere::G0).sqrt();
                    assert!(
                        (s.range_m / expect - 1.0).abs() < 0.005,
                        "{v} {h}: {} vs {expect}",
                        s.range_m
                    );
                    let t = (2.0 * h / atmosphere::G0).sqrt();
                    assert!((s.fall_time_s / t - 1.0).abs() < 0.005);
                }
            }
        }
    }

    #[test]
    fn a_fall_in_a_changing_wind_lands_between_its_two_winds() {
        let p = Preset::Small.config().payload;
        let rel = FallState {
            pos: [0.0, 0.0, -150.0],
            vel: [20.0, 0.0, 0.0],
        };
        let (calm, windy) = ([0.0, 0.0], [0.0, 6.0]);
        let a = fall(rel, calm, &p, ALT0, None);
        let b = fall(rel, windy, &p, ALT0, None);
        // A constant wind is exactly `fall`.
        assert_eq!(fall_in(rel, |_| windy, &p, ALT0, None), b);
        // Windy for the first half of the fall, calm after: east of the calm impact, west of
        // the windy one, and the same north (the wind is across the throw).
        let half = a.fall_time_s / 2.0;
        let m = fall_in(rel, |t| if t < half { windy } else { calm }, &p, ALT0, None);
        assert!(a.e < m.e && m.e < b.e, "{} {} {}", a.e, m.e, b.e);
        assert!((m.n - a.n).abs() < 0.5, "{} {}", m.n, a.n);
        // The winds are asked for once per step, in order.
        let mut asked = Vec::new();
        fall_in(
            rel,
            |t| {
                asked.push(t);
                calm
            },
            &p,
            ALT0,
            None,
        );
        assert!(asked[0] == 0.0 && asked.windows(2).all(|w| w[1] > w[0]));
        assert!((asked[1] - FALL_DT).abs() < 1e-12);
    }

    #[test]
    fn drag_shortens_the_range_monotonically() {
        let mut last = f64::INFINITY;
        for cda in [0.0, 0.005, 0.01, 0.02, 0.05, 0.1] {
            let p = PayloadParams {
                mass_kg: 20.0,
                cda_m2: cda,
            };
            let r = still_air_fall(100.0, 2000.0, &p, ALT0).range_m;
            assert!(r < last, "cda {cda}: {r} not below {last}");
            last = r;
        }
    }

    #[test]
    fn a_payload_at_the_preset_corners_matches_the_design_table() {
        // docs/design.md: paper about 0.7-1.4 km, small about 67-171 m.
        for (p, lo, hi) in [(Preset::Paper, 650.0, 1450.0), (Preset::Small, 60.0, 180.0)] {
            let c = p.config();
            let mut min = f64::INFINITY;
            let mut max: f64 = 0.0;
            for v in c.airspeed_m_s {
                for h in c.alt_m {
                    let r = still_air_fall(v, h, &c.payload, ALT0).range_m;
                    min = min.min(r);
                    max = max.max(r);
                }
            }
            assert!(min > lo && max < hi, "{p:?}: {min}..{max}");
            // The corners themselves, as the table quotes them, to 10 %.
            let (tlo, thi) = if p == Preset::Paper {
                (700.0, 1400.0)
            } else {
                (67.0, 171.0)
            };
            assert!(
                (min / tlo - 1.0).abs() < 0.1 && (max / thi - 1.0).abs() < 0.1,
                "{p:?}: {min}..{max}"
            );
        }
    }

    #[test]
    fn wind_shifts_the_impact_downwind() {
        let p = PayloadParams::default();
        let rel = FallState {
            pos: [0.0, 0.0, -1000.0],
            vel: [100.0, 0.0, 0.0],
        };
        let calm = fall(rel, [0.0, 0.0], &p, ALT0, None);
        // Wind blowing to the east at 5 m/s: the ground velocity is the same here (a released
        // payload keeps the UAV's ground velocity), the impact moves east.
        let windy = fall(rel, [0.0, 5.0], &p, ALT0, None);
        assert!(windy.e > calm.e + 1.0, "{} vs {}", windy.e, calm.e);
    }

    #[test]
    fn predictor_matches_the_integrated_fall_in_uniform_wind() {
        let p = PayloadParams::default();
        let wind = [3.0, -4.0];
        let air = 100.0;
        let s = still_air_fall(air, 1500.0, &p, ALT0);
        // Aircraft flying at 30 deg with airspeed 100 in the wind: ground velocity = air + wind.
        let psi: f64 = 30f64.to_radians();
        let vel = [air * psi.cos() + wind[0], air * psi.sin() + wind[1]];
        let imp = fall(
            FallState {
                pos: [10.0, 20.0, -1500.0],
                vel: [vel[0], vel[1], 0.0],
            },
            wind,
            &p,
            ALT0,
            None,
        );
        let pred = predict_impact([10.0, 20.0], vel, wind, &s);
        let err = (pred[0] - imp.n).hypot(pred[1] - imp.e);
        assert!(err < 0.05, "predictor off by {err} m");
    }

    #[test]
    fn the_last_step_is_cut_at_the_ground() {
        // Vacuum drop from 1 m: t = sqrt(2/g) = 0.4516 s; exactly quadratic, so RK4 is exact at
        // every step and only the final interpolation errs, by well under one step.
        let vac = PayloadParams {
            mass_kg: 1.0,
            cda_m2: 0.0,
        };
        let s = fall(
            FallState {
                pos: [0.0, 0.0, -1.0],
                vel: [0.0; 3],
            },
            [0.0; 2],
            &vac,
            0.0,
            None,
        );
        assert!((s.fall_time_s - 0.4516).abs() < 0.01, "{}", s.fall_time_s);
        assert!(s.fall_time_s > 0.4 && s.fall_time_s < 0.5);
    }
}
