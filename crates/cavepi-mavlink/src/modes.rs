//! ArduSub's flight modes and their custom mode numbers (facts section 10, ArduSub `mode.h`).

use cavepi_core::units::FlightMode;
use std::fmt;
use std::str::FromStr;

/// An ArduSub flight mode, as carried in HEARTBEAT.custom_mode and set with SET_MODE or
/// MAV_CMD_DO_SET_MODE.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum SubMode {
    /// 0: self-levelling roll and pitch, pilot yaw rate and throttle.
    Stabilize,
    /// 1: rate control, no self-levelling.
    Acro,
    /// 2: depth hold while the throttle stick is neutral (needs the depth sensor).
    AltHold,
    /// 3: mission waypoints (needs a position estimate).
    Auto,
    /// 4: position targets from a GCS or companion (needs a position estimate).
    Guided,
    /// 7: circles a point (needs a position estimate).
    Circle,
    /// 9: returns to the surface.
    Surface,
    /// 16: position and depth hold (needs a position estimate).
    PosHold,
    /// 19: pilot inputs straight to the mixer.
    Manual,
    /// 20: automatic motor direction detection.
    MotorDetect,
    /// 21: holds a distance above the seafloor (rangefinder).
    SurfTrak,
}

impl SubMode {
    /// Every mode, in custom-mode order.
    pub const ALL: [SubMode; 11] = [
        SubMode::Stabilize,
        SubMode::Acro,
        SubMode::AltHold,
        SubMode::Auto,
        SubMode::Guided,
        SubMode::Circle,
        SubMode::Surface,
        SubMode::PosHold,
        SubMode::Manual,
        SubMode::MotorDetect,
        SubMode::SurfTrak,
    ];

    /// ArduSub's custom mode number.
    pub fn custom_mode(self) -> u32 {
        match self {
            SubMode::Stabilize => 0,
            SubMode::Acro => 1,
            SubMode::AltHold => 2,
            SubMode::Auto => 3,
            SubMode::Guided => 4,
            SubMode::Circle => 7,
            SubMode::Surface => 9,
            SubMode::PosHold => 16,
            SubMode::Manual => 19,
            SubMode::MotorDetect => 20,
            SubMode::SurfTrak => 21,
        }
    }

    /// The mode with ArduSub custom mode number `n`, if there is one.
    pub fn from_custom_mode(n: u32) -> Option<Self> {
        Self::ALL.into_iter().find(|m| m.custom_mode() == n)
    }

    /// The name ArduSub and pymavlink use (`"ALT_HOLD"`, `"MANUAL"`, ...).
    pub fn name(self) -> &'static str {
        match self {
            SubMode::Stabilize => "STABILIZE",
            SubMode::Acro => "ACRO",
            SubMode::AltHold => "ALT_HOLD",
            SubMode::Auto => "AUTO",
            SubMode::Guided => "GUIDED",
            SubMode::Circle => "CIRCLE",
            SubMode::Surface => "SURFACE",
            SubMode::PosHold => "POSHOLD",
            SubMode::Manual => "MANUAL",
            SubMode::MotorDetect => "MOTOR_DETECT",
            SubMode::SurfTrak => "SURFTRAK",
        }
    }

    /// The mode by name, case-insensitive (`"alt_hold"`, `"ALT_HOLD"`; `-` works for `_`).
    pub fn from_name(name: &str) -> Option<Self> {
        let n = name.trim().to_ascii_uppercase().replace('-', "_");
        Self::ALL.into_iter().find(|m| m.name() == n)
    }

    /// Whether ArduSub needs its depth sensor for this mode (it refuses these modes without one).
    pub fn needs_depth(self) -> bool {
        matches!(
            self,
            SubMode::AltHold | SubMode::Auto | SubMode::Guided | SubMode::Circle | SubMode::PosHold | SubMode::SurfTrak
        )
    }
}

impl fmt::Display for SubMode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// A mode name that is not an ArduSub mode.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown ArduSub mode {0:?} (known: STABILIZE, ACRO, ALT_HOLD, AUTO, GUIDED, CIRCLE, SURFACE, POSHOLD, MANUAL, MOTOR_DETECT, SURFTRAK)")]
pub struct UnknownMode(pub String);

impl FromStr for SubMode {
    type Err = UnknownMode;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Self::from_name(s).ok_or_else(|| UnknownMode(s.to_string()))
    }
}

impl From<FlightMode> for SubMode {
    fn from(m: FlightMode) -> Self {
        match m {
            FlightMode::Stabilize => SubMode::Stabilize,
            FlightMode::AltHold => SubMode::AltHold,
            FlightMode::Manual => SubMode::Manual,
        }
    }
}

impl SubMode {
    /// The twin's [`FlightMode`] for this mode, if the twin's flight controller models it.
    pub fn flight_mode(self) -> Option<FlightMode> {
        FlightMode::from_custom_mode(self.custom_mode())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn custom_mode_numbers_both_ways() {
        let expected = [
            ("STABILIZE", 0),
            ("ACRO", 1),
            ("ALT_HOLD", 2),
            ("AUTO", 3),
            ("GUIDED", 4),
            ("CIRCLE", 7),
            ("SURFACE", 9),
            ("POSHOLD", 16),
            ("MANUAL", 19),
            ("MOTOR_DETECT", 20),
            ("SURFTRAK", 21),
        ];
        for (name, n) in expected {
            let m = SubMode::from_name(name).unwrap();
            assert_eq!(m.custom_mode(), n, "{name}");
            assert_eq!(SubMode::from_custom_mode(n), Some(m));
            assert_eq!(m.name(), name);
            assert_eq!(m.to_string().parse::<SubMode>().unwrap(), m);
        }
        for n in [5, 6, 8, 10, 15, 17, 18, 22, 255] {
            assert_eq!(SubMode::from_custom_mode(n), None, "{n}");
        }
        assert_eq!(SubMode::from_name(" alt-hold "), Some(SubMode::AltHold));
        let e = "LOITER".parse::<SubMode>().unwrap_err();
        assert!(e.to_string().contains("LOITER") && e.to_string().contains("ALT_HOLD"), "{e}");
    }

    #[test]
    fn agrees_with_the_twin_modes() {
        for fm in [FlightMode::Stabilize, FlightMode::AltHold, FlightMode::Manual] {
            let m = SubMode::from(fm);
            assert_eq!(m.custom_mode(), fm.custom_mode());
            assert_eq!(m.flight_mode(), Some(fm));
        }
        assert_eq!(SubMode::Acro.flight_mode(), None);
    }
}
