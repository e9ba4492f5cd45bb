//! Unit conversions and ArduSub conventions shared by the twin and the drivers.

use serde::{Deserialize, Serialize};

/// Surface pressure the CavePI autopilot assumes, hPa (facts section 2).
pub const CAVEPI_SURFACE_PRESS_HPA: f64 = 1021.5;
/// Water density times g the CavePI autopilot assumes: 1000 kg/m^3 * 9.81 m/s^2.
pub const CAVEPI_RHO_G: f64 = 1000.0 * 9.81;

/// Depth from the Bar30's absolute pressure exactly as the CavePI autopilot computes it:
/// `depth_m = 100 * (press_abs_hPa - 1021.5) / (1000 * 9.81)`.
pub fn depth_from_press_abs_hpa(press_abs_hpa: f64) -> f64 {
    100.0 * (press_abs_hpa - CAVEPI_SURFACE_PRESS_HPA) / CAVEPI_RHO_G
}

/// The inverse of [`depth_from_press_abs_hpa`], for the twin's pressure sensor.
pub fn press_abs_hpa_from_depth(depth_m: f64) -> f64 {
    CAVEPI_SURFACE_PRESS_HPA + depth_m * CAVEPI_RHO_G / 100.0
}

/// ArduSub flight modes the autopilot uses, with their custom mode numbers (facts section 10).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "SCREAMING_SNAKE_CASE")]
pub enum FlightMode {
    /// Custom mode 0: holds roll and pitch level.
    Stabilize,
    /// Custom mode 2: holds depth while the throttle stick is neutral.
    AltHold,
    /// Custom mode 19: pilot inputs straight to the mixer.
    Manual,
}

impl FlightMode {
    /// ArduSub's custom mode number.
    pub fn custom_mode(self) -> u32 {
        match self {
            FlightMode::Stabilize => 0,
            FlightMode::AltHold => 2,
            FlightMode::Manual => 19,
        }
    }

    /// The mode for ArduSub's custom mode number, if it is one we model.
    pub fn from_custom_mode(n: u32) -> Option<Self> {
        match n {
            0 => Some(FlightMode::Stabilize),
            2 => Some(FlightMode::AltHold),
            19 => Some(FlightMode::Manual),
            _ => None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn depth_round_trip() {
        assert_eq!(depth_from_press_abs_hpa(1021.5), 0.0);
        let d = 0.35;
        assert!((depth_from_press_abs_hpa(press_abs_hpa_from_depth(d)) - d).abs() < 1e-12);
        // 1 m of water is 98.1 hPa in the autopilot's convention.
        assert!((press_abs_hpa_from_depth(1.0) - 1119.6).abs() < 1e-9);
    }

    #[test]
    fn modes() {
        for m in [FlightMode::Stabilize, FlightMode::AltHold, FlightMode::Manual] {
            assert_eq!(FlightMode::from_custom_mode(m.custom_mode()), Some(m));
        }
    }
}
