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
//!
//! A second guidance law, the tangent guide ([`Guide::Tangent`]), flies straight lines to the
//! tangent points of the threats inflated by a margin: a shorter route than the field's. It is
//! a teacher for training (`teacher = "tangent"`) and can be flown with `--policy tangent`;
//! the baseline of every comparison stays the potential-field expert.

use crate::mdp::{Derived, Kinematics, MissionGeom, Task};
use serde::{Deserialize, Serialize};
use skydrop_sitl::atmosphere::G0;
use skydrop_sitl::geo::wrap_pi;
use skydrop_sitl::scenario::dist_to_segment;
use std::f64::consts::FRAC_PI_2;

/// Heading-loop gain, 1/s: turn rate commanded per radian of heading error.
pub const K_PSI: f64 = 0.6;
/// Influence distance of a threat, in turn radii at N_z max (V^2 / (g N_z max)).
pub const INFLUENCE_TURN_RADII: f64 = 4.0;
/// Strength of the threat field relative to the unit line of sight.
pub const K_REP: f64 = 4.0;
/// Weight of the radial (away from the centre) part of the field against the tangent.
pub const RADIAL: f64 = 0.6;

/// Default margin of the tangent guide round every threat, in turn radii at N_z max
/// (`--tangent-margin`, `tangent_margin` in a training config).
pub const TANGENT_MARGIN_TURN_RADII: f64 = 1.0;

/// Which hand-written guidance law (aiming is the same for both).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Guide {
    /// The potential-field expert: the baseline every table compares with.
    #[default]
    Expert,
    /// The tangent guide ([`tangent_direction`]): a second hand-written law, a shorter route,
    /// used as a teacher (`teacher = "tangent"` in a training config).
    Tangent,
}

impl Guide {
    /// Lower-case name, as in configs and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Guide::Expert => "expert",
            Guide::Tangent => "tangent",
        }
    }
}

/// The expert's commanded N_z (physical units) for the state.
pub fn command(task: Task, k: &Kinematics, m: &MissionGeom, d: &Derived, nz_max: f64) -> f64 {
    command_with(
        Guide::Expert,
        TANGENT_MARGIN_TURN_RADII,
        task,
        k,
        m,
        d,
        nz_max,
    )
}

/// The commanded N_z (physical units) of a hand-written law for the state;
/// `tangent_margin` (turn radii) is the tangent guide's margin, unused by the expert.
pub fn command_with(
    guide: Guide,
    tangent_margin: f64,
    task: Task,
    k: &Kinematics,
    m: &MissionGeom,
    d: &Derived,
    nz_max: f64,
) -> f64 {
    let v = k.groundspeed().max(1.0);
    let course = k.course();
    let desired = match task {
        Task::Guidance => match guide {
            Guide::Expert => guidance_direction(k, m, d, nz_max),
            Guide::Tangent => tangent_direction(k, m, nz_max, tangent_margin),
        },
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

/// Tangent guidance, the desired ground direction: the line of sight unless a threat whose
/// edge is within d_sensor, inflated by `margin` turn radii, blocks the segment to it; then
/// the tangent from the aircraft to the nearest blocking inflated circle, on the aircraft's
/// side of the line from that circle's centre to the target (the target seen right of the
/// centre: go right of the threat; exactly on the line: the side nearer the course). Flying
/// that tangent keeps the aircraft on its side of the line, so the choice holds without
/// memory and does not change while the aircraft turns. The tangent point becomes the aim and
/// the segment to it is checked against the other threats (up to four; greedy: a threat
/// already used is not checked again in that step). Inside an inflated circle: the circle's
/// tangent turned outward, by 90 degrees at one margin deep.
pub fn tangent_direction(k: &Kinematics, m: &MissionGeom, nz_max: f64, margin: f64) -> f64 {
    let v = k.groundspeed().max(1.0);
    let r_turn = v * v / (G0 * nz_max);
    let mg = margin * r_turn;
    let course = k.course();
    let p = [k.n, k.e];
    let mut aim = m.target;
    let mut dir = (aim[1] - p[1]).atan2(aim[0] - p[0]);
    let mut used: Vec<usize> = Vec::new();
    for _ in 0..4 {
        // Nearest seen threat whose inflated circle the segment p -> aim enters: (distance of
        // the inflated edge, index, centre relative to p, its distance, inflated radius).
        let mut best: Option<(f64, usize, [f64; 2], f64, f64)> = None;
        for (i, t) in m.threats.iter().enumerate() {
            let c = [t.n - p[0], t.e - p[1]];
            let rho = c[0].hypot(c[1]);
            if rho - t.radius_m > m.d_sensor_m || used.contains(&i) {
                continue;
            }
            let ri = t.radius_m + mg;
            if dist_to_segment([t.n, t.e], p, aim) < ri && best.is_none_or(|(r, ..)| rho - ri < r) {
                best = Some((rho - ri, i, c, rho, ri));
            }
        }
        let Some((_, i, c, rho, ri)) = best else {
            break;
        };
        used.push(i);
        let rho = rho.max(1e-6);
        let beta = c[1].atan2(c[0]);
        let (a, b) = if rho > ri {
            let half = (ri / rho).asin();
            (beta + half, beta - half)
        } else {
            // Inside the margin: the circle's tangent, turned outward by the depth.
            let out = ((ri - rho) / mg.max(1.0)).min(1.0) * FRAC_PI_2;
            (beta + FRAC_PI_2 + out, beta - FRAC_PI_2 - out)
        };
        // The aircraft's side of the line from the centre to the aim (the aim seen right of the
        // centre: go right); on the line, the side nearer the course.
        let aim_off = wrap_pi((aim[1] - p[1]).atan2(aim[0] - p[0]) - beta);
        let right = if aim_off.abs() > 1e-9 {
            aim_off > 0.0
        } else {
            wrap_pi(a - course).abs() <= wrap_pi(b - course).abs()
        };
        dir = if right { a } else { b };
        // The tangent point becomes the next aim (checked against the other threats).
        let reach = (rho * rho - ri * ri).max(0.0).sqrt();
        aim = [p[0] + reach * dir.cos(), p[1] + reach * dir.sin()];
        if rho <= ri {
            break;
        }
    }
    dir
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

    /// Flying north at 20 m/s, 0.5 m/s east (course +0.025 rad) or west.
    fn north(n: f64, ve: f64) -> Kinematics {
        Kinematics {
            n,
            vn: 20.0,
            ve,
            h: 100.0,
            ..Default::default()
        }
    }

    /// One threat, radius 200 m, centred 1000 m north on the line to the target (3000, 0).
    fn threat_ahead() -> MissionGeom {
        geom(vec![Threat {
            n: 1000.0,
            e: 0.0,
            radius_m: 200.0,
        }])
    }

    #[test]
    fn tangent_guide_flies_the_line_of_sight_when_nothing_blocks_it() {
        // Target (3000, 0) due north. One threat 600 m beside the line (inflated radius
        // 200 + 40.79 m does not reach it), one on the line but 1800 m from the edge
        // (d_sensor 1500 m): neither counts.
        for t in [(1000.0, 600.0), (2200.0, 0.0)] {
            let m = geom(vec![Threat {
                n: t.0,
                e: t.1,
                radius_m: 200.0,
            }]);
            let dir = tangent_direction(&north(0.0, 0.5), &m, 1.0, 1.0);
            assert!(dir.abs() < 1e-12, "{t:?}: {dir}");
        }
    }

    #[test]
    fn tangent_guide_takes_the_tangent_and_breaks_a_tie_by_the_course() {
        // Threat centre 1000 m ahead on the line, radius 200 m; margin 1 turn radius at N_z 1
        // and 20.006 m/s: 400.25 / 9.80665 = 40.814 m, so the inflated radius is 240.814 m
        // and the tangents are asin(0.240814) = 0.243205 rad either side of north.
        let m = threat_ahead();
        let right = tangent_direction(&north(0.0, 0.5), &m, 1.0, 1.0);
        let left = tangent_direction(&north(0.0, -0.5), &m, 1.0, 1.0);
        assert!((right - 0.243205).abs() < 1e-5, "{right}");
        assert!((left + 0.243205).abs() < 1e-5, "{left}");
        // Inside the margin, 220 m from the centre (20.814 m deep of 40.814): the tangent
        // (+-pi/2 from the centre's bearing 0) turned outward by 0.50997 * pi/2 = 0.80106 rad.
        let inside = tangent_direction(&north(780.0, 0.5), &m, 1.0, 1.0);
        assert!((inside - (FRAC_PI_2 + 0.80106)).abs() < 1e-4, "{inside}");
        // The command closes the loop on it like the expert's: 0.6 * 0.243 * 20 / g.
        let k = north(0.0, 0.5);
        let d = derive(&k, &m);
        let nz = command_with(Guide::Tangent, 1.0, Task::Guidance, &k, &m, &d, 1.0);
        let err = 0.243205 - 0.5f64.atan2(20.0);
        assert!(
            (nz - K_PSI * err * k.groundspeed() / G0).abs() < 1e-4,
            "{nz}"
        );
    }

    #[test]
    fn tangent_guide_passes_on_the_aircrafts_side_of_the_centre_target_line() {
        // 10 m east of the line from the centre (1000, 0) to the target (3000, 0), heading
        // slightly west: the target is seen right of the centre (bearings -0.00333 and -0.01),
        // so the guide passes right whatever the course; inflated radius 240.814 m at
        // 1000.05 m: atan2(-10, 1000) + asin(240.814 / 1000.05) = -0.01 + 0.243193.
        let m = threat_ahead();
        let k = Kinematics {
            e: 10.0,
            ..north(0.0, -0.5)
        };
        let dir = tangent_direction(&k, &m, 1.0, 1.0);
        let want = (-10.0f64).atan2(1000.0) + (240.81414 / 1000.0f64.hypot(10.0)).asin();
        assert!((dir - want).abs() < 1e-5, "{dir} vs {want}");
        // And 10 m west, heading slightly east: left.
        let k = Kinematics {
            e: -10.0,
            ..north(0.0, 0.5)
        };
        let dir = tangent_direction(&k, &m, 1.0, 1.0);
        assert!((dir + want).abs() < 1e-5, "{dir}");
    }

    #[test]
    fn tangent_guide_checks_the_segment_to_the_tangent_point_against_other_threats() {
        // The first threat's right tangent point (970.6 m along 0.2432 rad: N 942, E 234) is
        // behind a second threat at (600, 160), radius 60 (inflated 100.81 m), which lies on
        // that segment (10.8 m from it) and not on the line of sight (160 m east): the guide
        // aims at the second threat's tangent instead, on the course's side. Its tangents are
        // the centre's bearing atan2(160, 600) = 0.26060 +- asin(100.814 / 620.97) = 0.16307;
        // the aim (bearing 0.2432) is left of that centre, so 0.09753. (Greedy: the first
        // threat is not checked again for this step; the next step starts from the line of
        // sight again.)
        let m = geom(vec![
            Threat {
                n: 1000.0,
                e: 0.0,
                radius_m: 200.0,
            },
            Threat {
                n: 600.0,
                e: 160.0,
                radius_m: 60.0,
            },
        ]);
        let dir = tangent_direction(&north(0.0, 0.5), &m, 1.0, 1.0);
        assert!((dir - (0.26060 - 0.16307)).abs() < 1e-4, "{dir}");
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
