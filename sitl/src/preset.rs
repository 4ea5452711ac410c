//! The two scenario presets of docs/design.md (`paper` and `small`) and every number they fix.
//!
//! Every number is a serde field whose default is the design value, so a TOML file can
//! override any of them and the resolved value is what gets saved.

use crate::payload::PayloadParams;
use serde::{Deserialize, Serialize};
use std::fmt;
use std::str::FromStr;

/// Which preset: the paper's large airframe or an ArduPlane-class one.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Preset {
    /// The paper's numbers (80-120 m/s, 1-5 km altitude, 100 km square).
    #[default]
    Paper,
    /// ArduPlane-class (18-28 m/s, 80-300 m, 6 km square), flyable by a real autopilot.
    Small,
}

impl Preset {
    /// The preset's configuration with docs/design.md's defaults.
    pub fn config(self) -> PresetConfig {
        match self {
            Preset::Paper => PresetConfig::paper(),
            Preset::Small => PresetConfig::small(),
        }
    }
    /// Lower-case name as used on the command line and in file names.
    pub fn name(self) -> &'static str {
        match self {
            Preset::Paper => "paper",
            Preset::Small => "small",
        }
    }
}

impl fmt::Display for Preset {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Preset {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "paper" => Ok(Preset::Paper),
            "small" => Ok(Preset::Small),
            _ => Err(format!("unknown preset '{s}' (expected paper or small)")),
        }
    }
}

/// All numbers of one preset (docs/design.md's table).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PresetConfig {
    /// Which preset these numbers started from.
    pub preset: Preset,
    /// Airspeed range per episode [lo, hi], m/s (constant within an episode).
    pub airspeed_m_s: [f64; 2],
    /// Height above the origin per episode [lo, hi], m (constant within an episode).
    pub alt_m: [f64; 2],
    /// Largest lateral load factor the policy may command (tan of the bank limit).
    pub nz_max: f64,
    /// First-order lag of the inner loop tracking commanded N_z, s.
    pub tau_s: f64,
    /// Payload mass and drag.
    pub payload: PayloadParams,
    /// Side of the square mission area, m (centred between start and target).
    pub area_m: f64,
    /// Start distance from the target [lo, hi], m.
    pub start_dist_m: [f64; 2],
    /// Number of threats [lo, hi] inclusive.
    pub threat_count: [u32; 2],
    /// Threat radius range [lo, hi], m.
    pub threat_radius_m: [f64; 2],
    /// Least distance from a threat's edge to the start, m.
    pub threat_clear_start_m: f64,
    /// Least distance from a threat's edge to the target, m.
    pub threat_clear_target_m: f64,
    /// Least distance between two threats' edges, m.
    pub threat_clear_each_m: f64,
    /// Sensor range d_sensor (to a threat's centre), m.
    pub d_sensor_m: f64,
    /// Release tolerance R_fine on the predicted impact error, m.
    pub r_fine_m: f64,
    /// Episode length limit T, decision steps.
    pub max_steps: u32,
    /// R_tgt = this * a_payload (the adjustment area, paper section 1).
    pub r_tgt_factor: f64,
    /// e_max = this * a_payload (aiming failure distance, Eq. 6).
    pub e_max_factor: f64,
    /// Largest |phi_los| at the start of an aiming episode, degrees.
    pub aim_phi_los_max_deg: f64,
}

/// How the vehicle changes height in GUIDED (ArduPlane's TECS): a first-order approach to
/// the target height with time constant `tau_s`, its vertical speed held
/// to `climb_max_m_s` up (TECS_CLMB_MAX) and `sink_max_m_s` down (TECS_SINK_MAX); the
/// airspeed and the turn dynamics are those of level flight.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Vertical {
    /// Largest climb rate, m/s.
    pub climb_max_m_s: f64,
    /// Largest sink rate, m/s.
    pub sink_max_m_s: f64,
    /// Time constant of the approach to the target height, s.
    pub tau_s: f64,
}

impl PresetConfig {
    /// The preset's height changes: `small` as ArduPlane SITL flies GUIDED_CHANGE_ALTITUDE
    /// (docs/results/arduplane/alt-change-probe.txt: TECS_CLMB_MAX / TECS_SINK_MAX 5 m/s,
    /// 4.7-4.9 m/s held, the last metres closing with a 2.2-2.4 s time constant), `paper` a
    /// transport's guess (10 m/s both ways, 4.5 s).
    pub fn vertical(&self) -> Vertical {
        match self.preset {
            Preset::Small => Vertical {
                climb_max_m_s: 5.0,
                sink_max_m_s: 5.0,
                tau_s: 2.2,
            },
            Preset::Paper => Vertical {
                climb_max_m_s: 10.0,
                sink_max_m_s: 10.0,
                tau_s: 4.5,
            },
        }
    }

    /// docs/design.md's `paper` column.
    pub fn paper() -> Self {
        Self {
            preset: Preset::Paper,
            airspeed_m_s: [80.0, 120.0],
            alt_m: [1000.0, 5000.0],
            nz_max: 2.0,
            tau_s: 0.5,
            payload: PayloadParams {
                mass_kg: 20.0,
                cda_m2: 0.05,
            },
            area_m: 100_000.0,
            start_dist_m: [60_000.0, 90_000.0],
            threat_count: [4, 10],
            threat_radius_m: [2000.0, 5000.0],
            threat_clear_start_m: 5000.0,
            threat_clear_target_m: 5000.0,
            threat_clear_each_m: 2000.0,
            d_sensor_m: 20_000.0,
            r_fine_m: 30.0,
            max_steps: 5000,
            r_tgt_factor: 2.0,
            e_max_factor: 2.5,
            aim_phi_los_max_deg: 60.0,
        }
    }

    /// docs/design.md's `small` column.
    pub fn small() -> Self {
        Self {
            preset: Preset::Small,
            airspeed_m_s: [18.0, 28.0],
            alt_m: [80.0, 300.0],
            nz_max: 1.0,
            tau_s: 0.7,
            payload: PayloadParams {
                mass_kg: 2.0,
                cda_m2: 0.01,
            },
            area_m: 6000.0,
            start_dist_m: [3000.0, 4000.0],
            threat_count: [2, 6],
            threat_radius_m: [100.0, 300.0],
            threat_clear_start_m: 400.0,
            threat_clear_target_m: 600.0,
            threat_clear_each_m: 200.0,
            d_sensor_m: 1500.0,
            r_fine_m: 10.0,
            max_steps: 1000,
            r_tgt_factor: 2.0,
            e_max_factor: 2.5,
            aim_phi_los_max_deg: 60.0,
        }
    }

    /// Bank limit in degrees, atan(N_z max): the SITL's ROLL_LIMIT_DEG default.
    pub fn roll_limit_deg(&self) -> f64 {
        self.nz_max.atan().to_degrees()
    }
}

impl Default for PresetConfig {
    fn default() -> Self {
        Self::paper()
    }
}

/// Timing shared by every component, fixed by the paper (3.1).
pub mod timing {
    /// Physics substep, s (50 Hz).
    pub const PHYSICS_DT: f64 = 0.02;
    /// Physics substep, ms.
    pub const PHYSICS_DT_MS: u32 = 20;
    /// Decision period, s.
    pub const DECISION_PERIOD: f64 = 0.5;
    /// Physics substeps per decision.
    pub const SUBSTEPS_PER_DECISION: u32 = 25;
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn roll_limits() {
        assert!((PresetConfig::paper().roll_limit_deg() - 63.434_948_8).abs() < 1e-6);
        assert!((PresetConfig::small().roll_limit_deg() - 45.0).abs() < 1e-9);
    }

    #[test]
    fn parse_names() {
        assert_eq!("small".parse::<Preset>(), Ok(Preset::Small));
        assert!("large".parse::<Preset>().is_err());
    }
}
