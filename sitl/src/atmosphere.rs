//! International Standard Atmosphere (ISA) density, troposphere and lower stratosphere.
//!
//! Used by the payload's drag: density at the payload's altitude above mean sea level.

/// Sea-level standard temperature, K.
pub const T0: f64 = 288.15;
/// Sea-level standard pressure, Pa.
pub const P0: f64 = 101_325.0;
/// Tropospheric lapse rate, K/m.
pub const LAPSE: f64 = 0.0065;
/// Specific gas constant of dry air, J/(kg K).
pub const R_AIR: f64 = 287.052_87;
/// Standard gravity, m/s^2.
pub const G0: f64 = 9.806_65;
/// Tropopause altitude, m.
pub const H_TROPOPAUSE: f64 = 11_000.0;

/// Temperature (K) at geopotential altitude `h` metres AMSL (clamped below 20 km).
pub fn temperature(h: f64) -> f64 {
    T0 - LAPSE * h.clamp(-1000.0, H_TROPOPAUSE)
}

/// Pressure (Pa) at altitude `h` metres AMSL.
pub fn pressure(h: f64) -> f64 {
    let exp = G0 / (R_AIR * LAPSE);
    if h <= H_TROPOPAUSE {
        P0 * (temperature(h) / T0).powf(exp)
    } else {
        let t11 = temperature(H_TROPOPAUSE);
        let p11 = P0 * (t11 / T0).powf(exp);
        p11 * (-G0 * (h.min(20_000.0) - H_TROPOPAUSE) / (R_AIR * t11)).exp()
    }
}

/// Air density (kg/m^3) at altitude `h` metres AMSL.
pub fn density(h: f64) -> f64 {
    pressure(h) / (R_AIR * temperature(h))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matches_the_standard_table() {
        // ISA table (U.S. Standard Atmosphere 1976): 1.2250 at 0 m, 0.73643 at 5000 m,
        // 0.36480 at 11000 m (geometric; geopotential differs by < 0.1 % here).
        for (h, rho) in [(0.0, 1.2250), (5000.0, 0.73643), (11_000.0, 0.36480)] {
            let got = density(h);
            assert!(
                (got / rho - 1.0).abs() < 0.005,
                "rho({h}) = {got}, table {rho}"
            );
        }
    }

    #[test]
    fn density_falls_with_altitude() {
        let mut last = density(0.0);
        for h in (100..12_000).step_by(100) {
            let d = density(h as f64);
            assert!(d < last);
            last = d;
        }
    }
}
