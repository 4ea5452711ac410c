//! The expert: a non-learning baseline a UAV engineer would write by hand.
//!
//! Guidance: pursuit of the target with potential-field threat avoidance. The desired ground
//! direction is the unit line of sight plus, for every threat whose edge is within the
//! influence distance D = [`INFLUENCE_TURN_RADII`] turn radii, a push
//! `K_REP * ((D - d_edge) / D)^2 * (RADIAL * r + t)` with r the unit vector away from the
//! centre and t the tangent on the side the aircraft is already flying round (a vortex field,
//! which has no local minimum in front of a circle). Aiming: pursuit of the target by the
//! predicted impact point (wind included): steer the course by the bearing of the target seen
//! from the impact point. Both close the loop with a heading controller
//! `psi'_cmd = K_PSI * heading_error`, `N_z = psi'_cmd * V / g`, clamped to N_z max. The
//! release itself is [`crate::mdp::find_release`], shared with the learned policy.
//!
//! The gains are fixed here and not tuned against the learned policy.

use crate::mdp::{Derived, Kinematics, MissionGeom, Task};
use skydrop_sitl::atmosphere::G0;
use skydrop_sitl::geo::wrap_pi;

/// Heading-loop gain, 1/s: turn rate commanded per radian of heading error.
pub const K_PSI: f64 = 0.6;
/// Influence distance of a threat, in turn radii at N_z max (V^2 / (g N_z max)).
pub const INFLUENCE_TURN_RADII: f64 = 4.0;
/// Strength of the threat field relative to the unit line of sight.
pub const K_REP: f64 = 4.0;
/// Weight of the radial (away from the centre) part of the field against the tangent.
pub const RADIAL: f64 = 0.6;

/// The expert's commanded N_z (physical units) for the state.
pub fn command(task: Task, k: &Kinematics, m: &MissionGeom, d: &Derived, nz_max: f64) -> f64 {
    let v = k.groundspeed().max(1.0);
    let course = k.course();
    let desired = match task {
        Task::Guidance => guidance_direction(k, m, d, nz_max),
        Task::Aiming => {
            // Bearing of the target from the predicted impact point.
            course + d.impact_cross.atan2(d.impact_along)
        }
    };
    let err = wrap_pi(desired - course);
    (K_PSI * err * v / G0).clamp(-nz_max, nz_max)
}

fn guidance_direction(k: &Kinematics, m: &MissionGeom, d: &Derived, nz_max: f64) -> f64 {
    let v = k.groundspeed().max(1.0);
    let r_turn = v * v / (G0 * nz_max);
    let infl = INFLUENCE_TURN_RADII * r_turn;
    let los = [m.target[0] - k.n, m.target[1] - k.e];
    let l = d.d_los.max(1e-6);
    let mut dir = [los[0] / l, los[1] / l];
    for t in &m.threats {
        let rv = [k.n - t.n, k.e - t.e];
        let dc = rv[0].hypot(rv[1]).max(1e-6);
        let edge = dc - t.radius_m;
        if edge >= infl {
            continue;
        }
        let r = [rv[0] / dc, rv[1] / dc];
        // Tangent on the side the aircraft is already going round.
        let mut tan = [-r[1], r[0]];
        if tan[0] * k.vn + tan[1] * k.ve < 0.0 {
            tan = [r[1], -r[0]];
        }
        let w = K_REP * ((infl - edge.max(0.0)) / infl).powi(2);
        dir[0] += w * (RADIAL * r[0] + tan[0]);
        dir[1] += w * (RADIAL * r[1] + tan[1]);
    }
    dir[1].atan2(dir[0])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mdp::derive;
    use skydrop_sitl::payload::FallSummary;
    use skydrop_sitl::preset::PresetConfig;
    use skydrop_sitl::sensor::Threat;

    fn geom(threats: Vec<Threat>) -> MissionGeom {
        MissionGeom::new(
            &PresetConfig::small(),
            [3000.0, 0.0],
            threats,
            [0.0, 0.0],
            3000.0,
            FallSummary {
                range_m: 100.0,
                fall_time_s: 5.0,
            },
            [0.0, 0.0],
        )
    }

    #[test]
    fn pursuit_turns_toward_the_target() {
        let m = geom(vec![]);
        // Flying east with the target due north: heading error -90 deg -> left turn, clamped.
        let k = Kinematics {
            vn: 0.0,
            ve: 20.0,
            h: 100.0,
            ..Default::default()
        };
        let d = derive(&k, &m);
        let nz = command(Task::Guidance, &k, &m, &d, 1.0);
        // K_PSI * (-pi/2) * 20 / g = -1.92 -> clamped to -1.
        assert_eq!(nz, -1.0);
        // Small error: 0.6 * 0.1 * 20 / 9.80665 = 0.12237.
        let k = Kinematics {
            vn: 20.0 * 0.1f64.cos(),
            ve: 20.0 * 0.1f64.sin(),
            h: 100.0,
            ..Default::default()
        };
        let d = derive(&k, &m);
        let nz = command(Task::Guidance, &k, &m, &d, 1.0);
        assert!((nz + 0.6 * 0.1 * 20.0 / G0).abs() < 1e-3, "{nz}");
    }

    #[test]
    fn a_threat_on_the_line_deflects_the_course() {
        let m = geom(vec![Threat {
            n: 500.0,
            e: 0.0,
            radius_m: 200.0,
        }]);
        // 60 m from the edge (influence: 4 turn radii = 163 m at 20 m/s), flying straight at
        // it slightly right of the centre line.
        let k = Kinematics {
            n: 240.0,
            e: 1.0,
            vn: 20.0,
            ve: 0.5,
            h: 100.0,
            ..Default::default()
        };
        let d = derive(&k, &m);
        let nz = command(Task::Guidance, &k, &m, &d, 1.0);
        assert!(nz > 0.3, "expected a firm right turn, got {nz}");
    }

    #[test]
    fn aiming_steers_the_impact_point_onto_the_target() {
        let m = geom(vec![]);
        // Target 200 m ahead and 20 m to the right of the course: turn right.
        let k = Kinematics {
            n: 2800.0,
            e: -20.0,
            vn: 20.0,
            ve: 0.0,
            h: 100.0,
            ..Default::default()
        };
        let d = derive(&k, &m);
        assert!(command(Task::Aiming, &k, &m, &d, 1.0) > 0.0);
    }
}

/// Monte Carlo of the expert on the pure models (no flight controller): the check that the
/// baseline flies whole missions before any link is involved.
#[cfg(test)]
mod monte_carlo {
    use super::*;
    use crate::mdp::{derive, find_release, model_airframe, terminal, Outcome};
    use skydrop_sitl::dynamics::{AircraftState, Integrator};
    use skydrop_sitl::payload::{fall, FallState};
    use skydrop_sitl::preset::{Preset, PresetConfig};
    use skydrop_sitl::scenario::{generate, SimParams, StartKind};

    /// Flies one full mission; returns (outcome, real impact error if released).
    pub(crate) fn fly(cfg: &PresetConfig, seed: u64) -> (Outcome, Option<f64>) {
        let sc = generate(cfg, &SimParams::default(), seed, StartKind::Guidance, 584.0);
        let m = MissionGeom::from_scenario(cfg, &sc);
        let it = Integrator::new(sc.airframe, 0.02);
        let mut s = AircraftState {
            n: sc.start.n,
            e: sc.start.e,
            h: sc.alt_m,
            psi: sc.start.psi,
            nz: 0.0,
            airspeed: sc.airspeed_m_s,
        };
        let mut task = Task::Guidance;
        let mut steps = 0;
        let af = model_airframe(cfg);
        loop {
            let gv = s.ground_velocity(sc.wind_ne_m_s);
            let k = Kinematics {
                n: s.n,
                e: s.e,
                vn: gv[0],
                ve: gv[1],
                h: s.h,
                nz: s.nz,
                time_ms: 0,
            };
            let d = derive(&k, &m);
            match terminal(task, &k, &m, &d) {
                Some(Outcome::Success) if task == Task::Guidance => {
                    task = Task::Aiming;
                    steps = 0;
                }
                Some(o) => return (o, None),
                None => {}
            }
            if d.inside_threat.is_some() {
                return (Outcome::Breach, None);
            }
            if steps >= cfg.max_steps {
                return (Outcome::Timeout, None);
            }
            let nz = command(task, &k, &m, &d, cfg.nz_max);
            let rel = if task == Task::Aiming {
                find_release(&k, &m, nz, &af, 25)
            } else {
                None
            };
            let n_sub = rel.map(|r| r.0).unwrap_or(25);
            for _ in 0..n_sub {
                it.step(&mut s, nz, sc.wind_ne_m_s);
            }
            if rel.is_some() {
                let gv = s.ground_velocity(sc.wind_ne_m_s);
                let imp = fall(
                    FallState {
                        pos: [s.n, s.e, -s.h],
                        vel: [gv[0], gv[1], 0.0],
                    },
                    sc.wind_ne_m_s,
                    &cfg.payload,
                    584.0,
                    None,
                );
                return (
                    Outcome::Success,
                    Some((imp.n - sc.target[0]).hypot(imp.e - sc.target[1])),
                );
            }
            steps += 1;
        }
    }

    #[test]
    fn expert_flies_full_missions_on_both_presets() {
        for p in [Preset::Small, Preset::Paper] {
            let cfg = p.config();
            let n = 100;
            let mut ok = 0;
            let mut fails = std::collections::BTreeMap::new();
            for seed in 7_000_000..7_000_000 + n {
                let (o, err) = fly(&cfg, seed);
                if o == Outcome::Success && err.is_some_and(|e| e <= cfg.r_fine_m) {
                    ok += 1;
                } else {
                    *fails.entry(format!("{o:?}/{err:?}")).or_insert(0) += 1;
                }
            }
            eprintln!("{p:?}: {ok}/{n} {fails:?}");
            assert!(
                ok as f64 >= 0.9 * n as f64,
                "{p:?}: expert succeeded {ok}/{n}: {fails:?}"
            );
        }
    }
}
