//! [`AutopilotConfig`]: every number of the autopilot, with its unit and its source
//! (facts section 6), and the paper / deployed presets.

use super::Z_NEUTRAL;
use crate::pid::PidConfig;
use serde::{Deserialize, Serialize};

/// Autopilot settings; the serde default is [`AutopilotConfig::paper`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AutopilotConfig {
    /// Heading PID proportional gain, r units per deg of psi. Default 3.4.
    pub heading_kp: f64,
    /// Heading PID integral gain, r units per (deg s). Default 0.
    pub heading_ki: f64,
    /// Heading PID derivative gain, r units per (deg / s). Default 0.9.
    pub heading_kd: f64,
    /// Factor on `heading_kp` for turns. Default 2.
    pub turn_kp_factor: f64,
    /// Yaw command clip `|r|`, stick units. Default 200.
    pub yaw_limit_r: i16,
    /// Surge when going straight, stick units. Default 190.
    pub straight_x: i16,
    /// Surge while turning, stick units. Default -30.
    pub turn_x: i16,
    /// Yaw while lost (search rotation), stick units; positive is to starboard. Default 200.
    pub lost_r: i16,
    /// Depth PID proportional gain, z units per m. Default 600.
    pub depth_kp: f64,
    /// Depth PID integral gain, z units per (m s). Default 0.
    pub depth_ki: f64,
    /// Depth PID derivative gain, z units per (m / s). Default 50.
    pub depth_kd: f64,
    /// Lowest throttle, stick units (500 neutral). Default 200.
    pub throttle_min_z: i16,
    /// Highest throttle, stick units. Default 800.
    pub throttle_max_z: i16,
    /// Target depth, m (0.35 in the tank, 0.525 in open water). Default 0.35.
    pub depth_target_m: f64,
    /// Keep at least this much water under the hull, m. Default 0.3.
    pub bottom_clearance_m: f64,
    /// Sonar readings below this confidence are ignored, percent. Default 90.
    pub sonar_min_confidence_pct: u8,
    /// Line in view continuously this long before depth hold starts, s. Default 5.
    pub depth_hold_after_in_view_s: f64,
    /// Hold the depth at which the vehicle was armed while acquiring the line (ALT_HOLD with
    /// neutral throttle) instead of the paper's STABILIZE, in which a buoyant vehicle drifts up
    /// and a thin line shrinks out of view. Default false (the paper).
    pub acquire_hold_depth: bool,
    /// Depth hold alone this long before following starts, s. Paper 10 (following 15 s after
    /// the first sighting); deployed code 5 (10 s after it).
    pub heading_enable_after_depth_hold_s: f64,
    /// Keep the previous tracking signal this long after the line was last seen, s. Default 5.
    pub lost_grace_s: f64,
    /// Consecutive straight guidances needed after a turn. Default 3.
    pub straight_confirmations: u32,
    /// The period at which the caller should tick the autopilot, s. Default 0.05 (20 Hz).
    pub command_period_s: f64,
    /// Integrate only the last n PID samples (the code: `Some(10)`); paper `None`.
    pub pid_integral_window: Option<usize>,
    /// Flash the lights after being lost this long, s; `None` never (deployed). Paper 40 s, an
    /// estimate of one full search rotation.
    pub lost_flash_after_s: Option<f64>,
    /// Time between light toggles while flashing, s. Default 1.
    pub light_flash_period_s: f64,
}

impl Default for AutopilotConfig {
    fn default() -> Self {
        Self::paper()
    }
}

impl AutopilotConfig {
    /// The paper's behaviour: heading control off for 10 s after depth hold starts, whole
    /// history integral, lights flashing after 40 s lost.
    pub fn paper() -> Self {
        Self {
            heading_kp: 3.4,
            heading_ki: 0.0,
            heading_kd: 0.9,
            turn_kp_factor: 2.0,
            yaw_limit_r: 200,
            straight_x: 190,
            turn_x: -30,
            lost_r: 200,
            depth_kp: 600.0,
            depth_ki: 0.0,
            depth_kd: 50.0,
            throttle_min_z: 200,
            throttle_max_z: 800,
            depth_target_m: 0.35,
            bottom_clearance_m: 0.3,
            sonar_min_confidence_pct: 90,
            depth_hold_after_in_view_s: 5.0,
            acquire_hold_depth: false,
            heading_enable_after_depth_hold_s: 10.0,
            lost_grace_s: 5.0,
            straight_confirmations: 3,
            command_period_s: 0.05,
            pid_integral_window: None,
            lost_flash_after_s: Some(40.0),
            light_flash_period_s: 1.0,
        }
    }

    /// The authors' deployed code: following 10 s after the first sighting, the last 10
    /// samples integrated, plain rotation when lost.
    pub fn deployed() -> Self {
        Self {
            heading_enable_after_depth_hold_s: 5.0,
            pid_integral_window: Some(10),
            lost_flash_after_s: None,
            ..Self::paper()
        }
    }

    /// Checks every value a user can set: `Err((field, why))` for the first one out of range.
    pub fn check(&self) -> Result<(), (String, String)> {
        let bad = |field: &str, why: &str| Err((field.to_string(), why.to_string()));
        let gains = [
            ("heading_kp", self.heading_kp),
            ("heading_ki", self.heading_ki),
            ("heading_kd", self.heading_kd),
            ("turn_kp_factor", self.turn_kp_factor),
            ("depth_kp", self.depth_kp),
            ("depth_ki", self.depth_ki),
            ("depth_kd", self.depth_kd),
            ("depth_target_m", self.depth_target_m),
            ("bottom_clearance_m", self.bottom_clearance_m),
            ("depth_hold_after_in_view_s", self.depth_hold_after_in_view_s),
            ("heading_enable_after_depth_hold_s", self.heading_enable_after_depth_hold_s),
            ("lost_grace_s", self.lost_grace_s),
        ];
        for (field, v) in gains {
            if !(v.is_finite() && v >= 0.0) {
                return bad(field, "must be a finite number, 0 or above");
            }
        }
        for (field, v) in
            [("command_period_s", self.command_period_s), ("light_flash_period_s", self.light_flash_period_s)]
        {
            if !(v.is_finite() && v > 0.0) {
                return bad(field, "must be a finite number above 0");
            }
        }
        if let Some(v) = self.lost_flash_after_s {
            if !(v.is_finite() && v >= 0.0) {
                return bad("lost_flash_after_s", "must be a finite number, 0 or above");
            }
        }
        let sticks = [
            ("yaw_limit_r", self.yaw_limit_r, 0),
            ("straight_x", self.straight_x, -1000),
            ("turn_x", self.turn_x, -1000),
            ("lost_r", self.lost_r, -1000),
        ];
        for (field, v, lo) in sticks {
            if !(lo..=1000).contains(&v) {
                return bad(
                    field,
                    if lo == 0 { "must be in [0, 1000] stick units" } else { "must be in [-1000, 1000] stick units" },
                );
            }
        }
        for (field, v) in [("throttle_min_z", self.throttle_min_z), ("throttle_max_z", self.throttle_max_z)] {
            if !(0..=1000).contains(&v) {
                return bad(field, "must be in [0, 1000] stick units (500 is neutral)");
            }
        }
        if !(self.throttle_min_z <= Z_NEUTRAL && Z_NEUTRAL <= self.throttle_max_z) {
            return bad("throttle_min_z", "throttle_min_z <= 500 <= throttle_max_z must hold (500 is neutral)");
        }
        if self.sonar_min_confidence_pct > 100 {
            return bad("sonar_min_confidence_pct", "must be in [0, 100]");
        }
        if self.pid_integral_window == Some(0) {
            return bad("pid_integral_window", "must be 1 or more samples (leave it out for the whole history)");
        }
        Ok(())
    }

    /// The heading PID for straight tracking (output clipped to the yaw limit).
    pub fn heading_pid(&self) -> PidConfig {
        let lim = f64::from(self.yaw_limit_r).abs();
        PidConfig::new(self.heading_kp, self.heading_ki, self.heading_kd)
            .with_output_limit(lim)
            .with_integral_limit(lim)
            .with_integral_window(self.pid_integral_window)
    }

    /// The heading PID for turns: `turn_kp_factor` times the proportional gain.
    pub fn heading_turn_pid(&self) -> PidConfig {
        PidConfig { kp: self.heading_kp * self.turn_kp_factor, ..self.heading_pid() }
    }

    /// The depth PID; its output is added to the neutral throttle 500.
    pub fn depth_pid(&self) -> PidConfig {
        let lo = f64::from(self.throttle_min_z) - f64::from(Z_NEUTRAL);
        let hi = f64::from(self.throttle_max_z) - f64::from(Z_NEUTRAL);
        PidConfig::new(self.depth_kp, self.depth_ki, self.depth_kd)
            .with_output_range(lo, hi)
            .with_integral_limit(lo.abs().max(hi.abs()))
            .with_integral_window(self.pid_integral_window)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn check_names_the_field() {
        assert_eq!(AutopilotConfig::paper().check(), Ok(()));
        assert_eq!(AutopilotConfig::deployed().check(), Ok(()));
        let field = |c: AutopilotConfig| c.check().unwrap_err().0;
        let p = AutopilotConfig::paper();
        assert_eq!(field(AutopilotConfig { heading_kp: f64::NAN, ..p }), "heading_kp");
        assert_eq!(field(AutopilotConfig { depth_target_m: -1.0, ..p }), "depth_target_m");
        assert_eq!(field(AutopilotConfig { command_period_s: 0.0, ..p }), "command_period_s");
        assert_eq!(field(AutopilotConfig { yaw_limit_r: -5, ..p }), "yaw_limit_r");
        assert_eq!(field(AutopilotConfig { straight_x: 1200, ..p }), "straight_x");
        assert_eq!(field(AutopilotConfig { throttle_min_z: 900, ..p }), "throttle_min_z");
        assert_eq!(field(AutopilotConfig { throttle_max_z: 400, ..p }), "throttle_min_z");
        assert_eq!(field(AutopilotConfig { sonar_min_confidence_pct: 101, ..p }), "sonar_min_confidence_pct");
        assert_eq!(field(AutopilotConfig { pid_integral_window: Some(0), ..p }), "pid_integral_window");
        assert_eq!(field(AutopilotConfig { lost_flash_after_s: Some(-1.0), ..p }), "lost_flash_after_s");
    }
}
