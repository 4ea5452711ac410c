//! WGS84 geodetic <-> local NED around an origin, and MAVLink's integer units in one place.
//!
//! The local frame is the flat-earth frame ArduPilot itself uses for short ranges
//! (`Location::get_distance_NE`): north scaled by the WGS84 meridional radius of curvature at
//! the origin, east by the prime-vertical radius times cos(origin latitude). The map is linear,
//! so NED -> geodetic -> NED is exact up to floating point; the only round-trip loss is the
//! 1e-7 degree quantisation of MAVLink's `degE7` integers (< 0.8 cm). Altitude is kept apart
//! from the projection: down = origin altitude - altitude AMSL (flat terrain at the origin).

use serde::{Deserialize, Serialize};

/// WGS84 semi-major axis, metres.
pub const WGS84_A: f64 = 6_378_137.0;
/// WGS84 first eccentricity squared.
pub const WGS84_E2: f64 = 6.694_379_990_14e-3;

/// A geodetic position (degrees, metres above mean sea level).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Geodetic {
    /// Latitude, degrees north.
    pub lat_deg: f64,
    /// Longitude, degrees east.
    pub lon_deg: f64,
    /// Altitude above mean sea level, metres.
    pub alt_m: f64,
}

/// A local north-east-down position in metres relative to an [`Origin`].
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Ned {
    /// Metres north of the origin.
    pub n: f64,
    /// Metres east of the origin.
    pub e: f64,
    /// Metres below the origin's altitude.
    pub d: f64,
}

/// The origin of the local frame with its precomputed scale factors.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Origin {
    /// The origin itself (home).
    pub geo: Geodetic,
    /// Metres per radian of latitude at the origin (meridional radius of curvature).
    m_per_rad_lat: f64,
    /// Metres per radian of longitude at the origin (prime-vertical radius * cos lat).
    m_per_rad_lon: f64,
}

impl Origin {
    /// ArduPilot SITL's default home (CMAC), so GCS maps look familiar.
    pub const CMAC: Geodetic = Geodetic {
        lat_deg: -35.363261,
        lon_deg: 149.165230,
        alt_m: 584.0,
    };

    /// Builds the local frame about `geo`.
    pub fn new(geo: Geodetic) -> Self {
        let lat = geo.lat_deg.to_radians();
        let s = lat.sin();
        let w = (1.0 - WGS84_E2 * s * s).sqrt();
        let rn = WGS84_A / w; // prime vertical
        let rm = WGS84_A * (1.0 - WGS84_E2) / (w * w * w); // meridional
        Self {
            geo,
            m_per_rad_lat: rm,
            m_per_rad_lon: rn * lat.cos(),
        }
    }

    /// Geodetic -> local NED.
    pub fn to_ned(&self, p: Geodetic) -> Ned {
        Ned {
            n: (p.lat_deg - self.geo.lat_deg).to_radians() * self.m_per_rad_lat,
            e: wrap_deg180(p.lon_deg - self.geo.lon_deg).to_radians() * self.m_per_rad_lon,
            d: self.geo.alt_m - p.alt_m,
        }
    }

    /// Local NED -> geodetic.
    pub fn to_geodetic(&self, p: Ned) -> Geodetic {
        Geodetic {
            lat_deg: self.geo.lat_deg + (p.n / self.m_per_rad_lat).to_degrees(),
            lon_deg: wrap_deg180(self.geo.lon_deg + (p.e / self.m_per_rad_lon).to_degrees()),
            alt_m: self.geo.alt_m - p.d,
        }
    }
}

impl Default for Origin {
    fn default() -> Self {
        Self::new(Self::CMAC)
    }
}

/// Wraps an angle in degrees to [-180, 180).
pub fn wrap_deg180(a: f64) -> f64 {
    (a + 180.0).rem_euclid(360.0) - 180.0
}

/// Wraps an angle in radians to (-pi, pi].
pub fn wrap_pi(a: f64) -> f64 {
    let w = (a + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI;
    if w <= -std::f64::consts::PI {
        w + std::f64::consts::TAU
    } else {
        w
    }
}

/// Wraps an angle in radians to [0, 2 pi).
pub fn wrap_2pi(a: f64) -> f64 {
    a.rem_euclid(std::f64::consts::TAU)
}

/// MAVLink integer unit conversions (degE7, mm, cm/s, cdeg), rounding to nearest.
pub mod units {
    /// Degrees -> MAVLink degE7 (saturating).
    pub fn deg_to_e7(deg: f64) -> i32 {
        (deg * 1e7).round().clamp(i32::MIN as f64, i32::MAX as f64) as i32
    }
    /// MAVLink degE7 -> degrees.
    pub fn e7_to_deg(e7: i32) -> f64 {
        e7 as f64 * 1e-7
    }
    /// Metres -> millimetres (saturating).
    pub fn m_to_mm(m: f64) -> i32 {
        (m * 1e3).round().clamp(i32::MIN as f64, i32::MAX as f64) as i32
    }
    /// Millimetres -> metres.
    pub fn mm_to_m(mm: i32) -> f64 {
        mm as f64 * 1e-3
    }
    /// m/s -> cm/s (saturating to i16).
    pub fn m_s_to_cm_s(v: f64) -> i16 {
        (v * 100.0).round().clamp(i16::MIN as f64, i16::MAX as f64) as i16
    }
    /// cm/s -> m/s.
    pub fn cm_s_to_m_s(v: i16) -> f64 {
        v as f64 * 0.01
    }
    /// Radians -> centidegrees in [0, 36000) (GLOBAL_POSITION_INT hdg).
    pub fn rad_to_cdeg_heading(rad: f64) -> u16 {
        let c = (super::wrap_2pi(rad).to_degrees() * 100.0).round() as u32;
        (c % 36000) as u16
    }
    /// Centidegrees -> radians.
    pub fn cdeg_to_rad(c: u16) -> f64 {
        (c as f64 / 100.0).to_radians()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_degree_of_latitude_at_cmac() {
        // Meridional radius at -35.363261 deg: sin^2 = 0.334961, w = sqrt(1 - e2 sin^2)
        // = 0.998878, M = a (1 - e2) / w^3 = 6_356_809 m, so one degree is M pi/180 =
        // 110_947.2 m (tables: 110.95 km per degree of latitude at 35.4 deg).
        let o = Origin::default();
        let p = o.to_ned(Geodetic {
            lat_deg: Origin::CMAC.lat_deg + 1.0,
            ..Origin::CMAC
        });
        assert!((p.n - 110_947.2).abs() < 0.5, "{}", p.n);
        assert!(p.e.abs() < 1e-9 && p.d.abs() < 1e-9);
        // One degree of longitude: N cos(lat) pi/180 = 6_385_300 * 0.815499 * 0.0174533 = 90_882.9.
        let q = o.to_ned(Geodetic {
            lon_deg: Origin::CMAC.lon_deg + 1.0,
            ..Origin::CMAC
        });
        assert!((q.e - 90_882.9).abs() < 0.5, "{}", q.e);
    }

    #[test]
    fn round_trip_through_mavlink_ints_is_below_1cm_at_100km() {
        let o = Origin::default();
        for &(n, e, d) in &[
            (100_000.0, 0.0, -5000.0),
            (0.0, 100_000.0, -1000.0),
            (-70_710.7, -70_710.7, -3000.0),
            (70_710.7, -70_710.7, 0.0),
        ] {
            let g = o.to_geodetic(Ned { n, e, d });
            let lat = units::e7_to_deg(units::deg_to_e7(g.lat_deg));
            let lon = units::e7_to_deg(units::deg_to_e7(g.lon_deg));
            let alt = units::mm_to_m(units::m_to_mm(g.alt_m));
            let back = o.to_ned(Geodetic {
                lat_deg: lat,
                lon_deg: lon,
                alt_m: alt,
            });
            let err = ((back.n - n).powi(2) + (back.e - e).powi(2) + (back.d - d).powi(2)).sqrt();
            assert!(err < 0.01, "error {err} m at ({n}, {e})");
        }
    }

    #[test]
    fn altitude_is_up() {
        let o = Origin::default();
        let g = o.to_geodetic(Ned {
            n: 0.0,
            e: 0.0,
            d: -150.0,
        });
        assert!((g.alt_m - 734.0).abs() < 1e-9);
    }

    #[test]
    fn unit_conversions() {
        assert_eq!(units::deg_to_e7(-35.363261), -353_632_610);
        assert_eq!(units::m_to_mm(1.2345), 1235);
        assert_eq!(units::m_s_to_cm_s(-3.456), -346);
        assert_eq!(
            units::rad_to_cdeg_heading(-std::f64::consts::FRAC_PI_2),
            27000
        );
        assert_eq!(units::rad_to_cdeg_heading(std::f64::consts::TAU - 1e-9), 0);
        assert!((units::cdeg_to_rad(9000) - std::f64::consts::FRAC_PI_2).abs() < 1e-12);
    }

    #[test]
    fn wrapping() {
        assert!((wrap_pi(3.0 * std::f64::consts::PI) - std::f64::consts::PI).abs() < 1e-12);
        assert!((wrap_pi(-std::f64::consts::PI) - std::f64::consts::PI).abs() < 1e-12);
        assert!((wrap_deg180(190.0) + 170.0).abs() < 1e-12);
        assert!((wrap_2pi(-0.5) - (std::f64::consts::TAU - 0.5)).abs() < 1e-12);
    }
}
