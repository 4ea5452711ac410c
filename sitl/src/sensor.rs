//! Threat sensor of Eq. 1-2: three sectors ahead of the aircraft, the closest threat in each.
//!
//! A threat is seen when its centre is within `d_sensor`. The relative bearing to its centre
//! (positive to the right, NED) picks the sector: left [-90 deg, -30 deg), front [-30, 30],
//! right (30, 90]; anything further round is behind and unseen. Per sector only the closest
//! threat (smallest distance to its edge) is reported; an empty sector reads
//! (d = d_sensor, phi = 0).

use serde::{Deserialize, Serialize};

/// A no-fly zone: a circle in local NED.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Threat {
    /// Centre, metres north of the origin.
    pub n: f64,
    /// Centre, metres east of the origin.
    pub e: f64,
    /// Radius, m.
    pub radius_m: f64,
}

impl Threat {
    /// Distance from `p` (N, E) to the threat's edge, m (negative inside).
    pub fn edge_distance(&self, p: [f64; 2]) -> f64 {
        (p[0] - self.n).hypot(p[1] - self.e) - self.radius_m
    }
}

/// Index of the first threat containing `p` (N, E) strictly: the one test of "inside a
/// no-fly zone" that the vehicle's fence, the scenario generator and the MDP all use.
pub fn inside_threat(threats: &[Threat], p: [f64; 2]) -> Option<usize> {
    threats.iter().position(|t| t.edge_distance(p) < 0.0)
}

/// Distance from `p` (N, E) to the edge of the square area of half side `half_m` about
/// `centre`, m: positive inside, negative outside (the one test of "in the mission area").
pub fn area_edge_distance(centre: [f64; 2], half_m: f64, p: [f64; 2]) -> f64 {
    half_m - (p[0] - centre[0]).abs().max((p[1] - centre[1]).abs())
}

/// Sector index into the readings array, in the observation's order (Eq. 10).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Sector {
    /// [-30 deg, 30 deg].
    Front = 0,
    /// [-90 deg, -30 deg).
    Left = 1,
    /// (30 deg, 90 deg].
    Right = 2,
}

/// One sector's report.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SectorReading {
    /// Distance to the reported threat's centre, m (d_sensor when empty).
    pub centre_dist_m: f64,
    /// Distance to the reported threat's edge, m (d_sensor when empty).
    pub edge_dist_m: f64,
    /// Relative bearing to its centre, rad, positive right (0 when empty).
    pub bearing_rad: f64,
    /// Index of the threat in the list (None when empty).
    pub threat: Option<usize>,
}

impl SectorReading {
    /// The empty-sector reading.
    pub fn empty(d_sensor: f64) -> Self {
        Self {
            centre_dist_m: d_sensor,
            edge_dist_m: d_sensor,
            bearing_rad: 0.0,
            threat: None,
        }
    }
}

/// The sector of a relative bearing (rad, wrapped to (-pi, pi]), or None when behind.
pub fn sector_of(bearing: f64) -> Option<Sector> {
    // Compare in degrees rounded to 1e-9 so that a threat placed exactly on a boundary by
    // trigonometry (e.g. atan2 giving 29.999999999 deg) lands where the rule puts it.
    let b = (bearing.to_degrees() * 1e9).round() / 1e9;
    if (-30.0..=30.0).contains(&b) {
        Some(Sector::Front)
    } else if (-90.0..-30.0).contains(&b) {
        Some(Sector::Left)
    } else if b > 30.0 && b <= 90.0 {
        Some(Sector::Right)
    } else {
        None
    }
}

/// Senses `threats` from `pos_ne` flying along `course` (rad): readings in [`Sector`] order.
pub fn sense(
    pos_ne: [f64; 2],
    course: f64,
    threats: &[Threat],
    d_sensor: f64,
) -> [SectorReading; 3] {
    let mut out = [SectorReading::empty(d_sensor); 3];
    for (i, t) in threats.iter().enumerate() {
        let dn = t.n - pos_ne[0];
        let de = t.e - pos_ne[1];
        let dist = dn.hypot(de);
        if dist > d_sensor {
            continue;
        }
        let bearing = crate::geo::wrap_pi(de.atan2(dn) - course);
        let Some(sec) = sector_of(bearing) else {
            continue;
        };
        let edge = dist - t.radius_m;
        let slot = &mut out[sec as usize];
        if slot.threat.is_none() || edge < slot.edge_dist_m {
            *slot = SectorReading {
                centre_dist_m: dist,
                edge_dist_m: edge,
                bearing_rad: bearing,
                threat: Some(i),
            };
        }
    }
    out
}

/// Number of non-empty sectors (the "seen-threat count" of the advice reward).
pub fn seen_count(r: &[SectorReading; 3]) -> usize {
    r.iter().filter(|s| s.threat.is_some()).count()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn at(bearing_deg: f64, dist: f64, r: f64) -> Threat {
        let b = bearing_deg.to_radians();
        Threat {
            n: dist * b.cos(),
            e: dist * b.sin(),
            radius_m: r,
        }
    }

    #[test]
    fn sector_boundaries() {
        assert_eq!(sector_of(0.0), Some(Sector::Front));
        assert_eq!(sector_of(30f64.to_radians()), Some(Sector::Front));
        assert_eq!(sector_of(-30f64.to_radians()), Some(Sector::Front));
        assert_eq!(sector_of(30.0001f64.to_radians()), Some(Sector::Right));
        assert_eq!(sector_of(-30.0001f64.to_radians()), Some(Sector::Left));
        assert_eq!(sector_of(90f64.to_radians()), Some(Sector::Right));
        assert_eq!(sector_of(-90f64.to_radians()), Some(Sector::Left));
        assert_eq!(sector_of(90.0001f64.to_radians()), None);
        assert_eq!(sector_of(-90.0001f64.to_radians()), None);
        assert_eq!(sector_of(std::f64::consts::PI), None);
    }

    #[test]
    fn threats_on_each_boundary_from_positions() {
        // Flying north: a threat at bearing exactly 30 deg right is front, -30 front,
        // -90 left, +90 right.
        let d = 20_000.0;
        for (b, sec) in [(30.0, 0usize), (-30.0, 0), (-90.0, 1), (90.0, 2)] {
            let r = sense([0.0, 0.0], 0.0, &[at(b, 5000.0, 1000.0)], d);
            assert_eq!(r[sec].threat, Some(0), "bearing {b}");
            assert_eq!(seen_count(&r), 1);
        }
    }

    #[test]
    fn closest_per_sector_and_empty_sectors() {
        let d = 20_000.0;
        let threats = [
            at(5.0, 10_000.0, 2000.0),   // front, edge 8000
            at(-5.0, 9_000.0, 500.0),    // front, edge 8500 (centre closer, edge farther)
            at(60.0, 15_000.0, 3000.0),  // right, edge 12000
            at(180.0, 3_000.0, 1000.0),  // behind: unseen
            at(-60.0, 25_000.0, 5000.0), // left but beyond d_sensor (centre): unseen
        ];
        let r = sense([0.0, 0.0], 0.0, &threats, d);
        assert_eq!(r[Sector::Front as usize].threat, Some(0));
        assert!((r[0].edge_dist_m - 8000.0).abs() < 1e-6);
        assert!((r[0].centre_dist_m - 10_000.0).abs() < 1e-6);
        assert!((r[0].bearing_rad.to_degrees() - 5.0).abs() < 1e-9);
        assert_eq!(r[Sector::Right as usize].threat, Some(2));
        assert_eq!(r[Sector::Left as usize], SectorReading::empty(d));
        assert_eq!(seen_count(&r), 2);
    }

    #[test]
    fn bearing_is_relative_to_course() {
        // Flying east (course 90 deg), a threat due north is 90 deg left.
        let r = sense(
            [0.0, 0.0],
            90f64.to_radians(),
            &[at(0.0, 1000.0, 100.0)],
            1500.0,
        );
        assert_eq!(r[Sector::Left as usize].threat, Some(0));
        assert!((r[1].bearing_rad.to_degrees() + 90.0).abs() < 1e-9);
    }

    #[test]
    fn centre_exactly_at_range_is_seen() {
        let r = sense(
            [0.0, 0.0],
            0.0,
            &[Threat {
                n: 1500.0,
                e: 0.0,
                radius_m: 100.0,
            }],
            1500.0,
        );
        assert_eq!(r[0].threat, Some(0));
    }
}
