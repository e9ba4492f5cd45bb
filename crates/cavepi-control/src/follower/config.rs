//! The follower's settings.

use serde::{Deserialize, Serialize};

/// Follower settings; every field has a default (serde `default`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FollowerConfig {
    /// Pure-pursuit lookahead along the line from the vehicle's projection, m. Default 0.35.
    pub lookahead_m: f64,
    /// Shortest lookahead, m: before a corner the goal stays on the corner until it is this
    /// close, so that the vehicle turns at the corner instead of cutting it. Default 0.08.
    pub min_lookahead_m: f64,
    /// Ground speed along a straight line, m/s (the paper's x = 190 gives 0.054 m/s in the
    /// twin; 0.08 makes up for the slower corners: about the paper's lap time). Default 0.08.
    pub cruise_speed_mps: f64,
    /// Station keeping (start-up phases): speed towards the line per m of cross-track error, 1/s. Default 0.3.
    pub hold_gain_per_s: f64,
    /// Slow down over this distance before a corner, m (linearly to 0 at the corner). Default 0.25.
    pub slow_distance_m: f64,
    /// Slowest speed at a corner, as a fraction of `cruise_speed_mps`. Default 0.5.
    pub corner_speed_frac: f64,
    /// The surge speed is scaled by `exp(-(beta / b0)^2)` for a heading error beta, so that
    /// the vehicle turns (nearly) in place before it goes: b0, rad. Default 0.2.
    pub turn_in_place_rad: f64,
    /// Desired yaw rate per rad of heading error, 1/s. Default 0.8.
    pub yaw_rate_per_rad: f64,
    /// Largest desired yaw rate, rad/s. Default 0.45.
    pub max_yaw_rate_rps: f64,
    /// Yaw-rate loop gain (on the IMU's rate), 1/s. Default 10.
    pub yaw_rate_gain_per_s: f64,
    /// Lateral speed per m of cross-track integral (0: off; the observer does the job), 1/s^2. Default 0.
    pub cross_track_ki_per_s2: f64,
    /// Bound on the integral's lateral speed, m/s. Default 0.05.
    pub integral_limit_mps: f64,
    /// Current observer: weight of one frame's innovation, 0..1 (0: off). Default 0.3.
    pub observer_gain: f64,
    /// Bound on the estimated current, m/s. Default 0.5.
    pub max_current_mps: f64,
    /// Station keeping, let the observer use every matching line (both branches of a corner),
    /// not only the one most nearly along the heading. Default false: it learns a strong current
    /// faster in the start-up phases but picks up a false one near a corner without current.
    pub observer_all_lines_when_holding: bool,
    /// The observer skips frames after a turn of more than this since the previous one, rad. Default 0.05.
    pub observer_max_turn_rad: f64,
    /// The observer uses only lines within this angle of the heading, rad (a vehicle crabbing
    /// into a strong current heads far off the line; 1.6 > pi/2: any). Default 1.6.
    pub observer_max_heading_rad: f64,
    /// Surge mass with added mass, kg (twin: 8.6 + 2.1). Default 10.7.
    pub surge_mass_kg: f64,
    /// Linear surge damping, N s/m (twin: 1.59). Default 1.59.
    pub surge_drag_lin_n_s_per_m: f64,
    /// Quadratic surge drag `rho Cd A / 2`, N s^2/m^2 (twin: 500 x 1.2 x 0.053). Default 31.8.
    pub surge_drag_quad_n_s2_per_m2: f64,
    /// Yaw inertia with added inertia, kg m^2 (twin: 0.1014 + 0.0473). Default 0.149.
    pub yaw_inertia_kg_m2: f64,
    /// Linear yaw damping, N m s/rad (twin: 0.261). Default 0.261.
    pub yaw_damping_n_m_s: f64,
    /// Quadratic yaw drag, N m s^2/rad^2 (fitted in the twin: 0.30 rad/s at r = 400, x = 0). Default 5.4.
    pub yaw_drag_quad_n_m_s2: f64,
    /// Lateral lever of each rear thruster, m (twin: 0.1435). Default 0.1435.
    pub thruster_lever_m: f64,
    /// PWM microseconds per stick unit (400 us x JS_GAIN 0.5 / 1000). Default 0.2.
    pub us_per_stick: f64,
    /// Surge stick clip |x|. Default 600.
    pub max_x: f64,
    /// Yaw stick clip |r|. Default 600.
    pub max_r: f64,
    /// Weight of a new frame in the exponential smoothing, 0..1 (1 = none). Default 0.6.
    pub smoothing: f64,
    /// Largest heading change of the line between frames accepted as the same line, rad. Default 0.5.
    pub gate_heading_rad: f64,
    /// Largest offset change of the line between frames accepted as the same line, m. Default 0.15.
    pub gate_offset_m: f64,
    /// Consecutive disagreeing frames rejected before the new fit is taken. Default 2.
    pub max_rejected_frames: u32,
    /// No command when the estimate's capture is older than this, s. Default 1.5.
    pub timeout_s: f64,
    /// The down camera's position along body x from the yaw centre (the body origin), m
    /// (twin: -0.046). Default -0.046.
    pub camera_x_m: f64,
    /// Height of the camera above the sonar along body z, m (twin: 0.069 + 0.08). Default 0.149.
    pub camera_above_sonar_m: f64,
    /// Camera height above the floor when the sonar gives none, m. Default 1.0 (the tank:
    /// 1.5 m deep, followed at 0.35 m).
    pub fallback_camera_height_m: f64,
    /// Only floor points within this distance of the camera's nadir are fitted, m. Default 0.6.
    pub fit_radius_m: f64,
    /// RANSAC inlier distance from the line, m. Default 0.03.
    pub inlier_tolerance_m: f64,
    /// Fewest inliers for a line or a branch. Default 12.
    pub min_points: usize,
    /// Smallest angle between two branches for a corner, rad. Default 0.4.
    pub min_corner_angle_rad: f64,
    /// Largest distance from the branches' crossing to each branch's nearest inlier, m. Default 0.1.
    pub corner_gap_m: f64,
}

impl Default for FollowerConfig {
    fn default() -> Self {
        Self {
            lookahead_m: 0.35,
            min_lookahead_m: 0.08,
            cruise_speed_mps: 0.08,
            hold_gain_per_s: 0.3,
            slow_distance_m: 0.25,
            corner_speed_frac: 0.5,
            turn_in_place_rad: 0.2,
            yaw_rate_per_rad: 0.8,
            max_yaw_rate_rps: 0.45,
            yaw_rate_gain_per_s: 10.0,
            cross_track_ki_per_s2: 0.0,
            integral_limit_mps: 0.05,
            observer_gain: 0.3,
            max_current_mps: 0.5,
            observer_max_heading_rad: 1.6,
            observer_all_lines_when_holding: false,
            observer_max_turn_rad: 0.05,
            surge_mass_kg: 10.7,
            surge_drag_lin_n_s_per_m: 1.59,
            surge_drag_quad_n_s2_per_m2: 31.8,
            yaw_inertia_kg_m2: 0.149,
            yaw_damping_n_m_s: 0.261,
            yaw_drag_quad_n_m_s2: 5.4,
            thruster_lever_m: 0.1435,
            us_per_stick: 0.2,
            max_x: 600.0,
            max_r: 600.0,
            smoothing: 0.6,
            gate_heading_rad: 0.5,
            gate_offset_m: 0.15,
            max_rejected_frames: 2,
            timeout_s: 1.5,
            camera_x_m: -0.046,
            camera_above_sonar_m: 0.149,
            fallback_camera_height_m: 1.0,
            fit_radius_m: 0.6,
            inlier_tolerance_m: 0.03,
            min_points: 12,
            min_corner_angle_rad: 0.4,
            corner_gap_m: 0.1,
        }
    }
}

impl FollowerConfig {
    /// Checks every value a user can set: `Err((field, why))` for the first one out of range
    /// (a value the follower would divide by, clamp with or take a root of must be in range
    /// before the follower runs, so that bad input is an error and never a panic or a NaN).
    pub fn check(&self) -> Result<(), (String, String)> {
        let bad = |field: &str, why: &str| Err((field.to_string(), why.to_string()));
        let positive = [
            ("lookahead_m", self.lookahead_m),
            ("cruise_speed_mps", self.cruise_speed_mps),
            ("turn_in_place_rad", self.turn_in_place_rad),
            ("max_yaw_rate_rps", self.max_yaw_rate_rps),
            ("surge_mass_kg", self.surge_mass_kg),
            ("yaw_inertia_kg_m2", self.yaw_inertia_kg_m2),
            ("thruster_lever_m", self.thruster_lever_m),
            ("us_per_stick", self.us_per_stick),
            ("max_x", self.max_x),
            ("max_r", self.max_r),
            ("timeout_s", self.timeout_s),
            ("fallback_camera_height_m", self.fallback_camera_height_m),
            ("fit_radius_m", self.fit_radius_m),
            ("inlier_tolerance_m", self.inlier_tolerance_m),
        ];
        for (field, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return bad(field, "must be a finite number above 0");
            }
        }
        let non_negative = [
            ("min_lookahead_m", self.min_lookahead_m),
            ("hold_gain_per_s", self.hold_gain_per_s),
            ("slow_distance_m", self.slow_distance_m),
            ("yaw_rate_per_rad", self.yaw_rate_per_rad),
            ("yaw_rate_gain_per_s", self.yaw_rate_gain_per_s),
            ("cross_track_ki_per_s2", self.cross_track_ki_per_s2),
            ("integral_limit_mps", self.integral_limit_mps),
            ("max_current_mps", self.max_current_mps),
            ("observer_max_turn_rad", self.observer_max_turn_rad),
            ("observer_max_heading_rad", self.observer_max_heading_rad),
            ("surge_drag_lin_n_s_per_m", self.surge_drag_lin_n_s_per_m),
            ("surge_drag_quad_n_s2_per_m2", self.surge_drag_quad_n_s2_per_m2),
            ("yaw_damping_n_m_s", self.yaw_damping_n_m_s),
            ("yaw_drag_quad_n_m_s2", self.yaw_drag_quad_n_m_s2),
            ("gate_heading_rad", self.gate_heading_rad),
            ("gate_offset_m", self.gate_offset_m),
            ("min_corner_angle_rad", self.min_corner_angle_rad),
            ("corner_gap_m", self.corner_gap_m),
        ];
        for (field, v) in non_negative {
            if !(v.is_finite() && v >= 0.0) {
                return bad(field, "must be a finite number, 0 or above");
            }
        }
        for (field, v) in [("camera_x_m", self.camera_x_m), ("camera_above_sonar_m", self.camera_above_sonar_m)] {
            if !v.is_finite() {
                return bad(field, "must be a finite number");
            }
        }
        if self.min_lookahead_m > self.lookahead_m {
            return bad("min_lookahead_m", "must not be above lookahead_m");
        }
        for (field, v) in [("corner_speed_frac", self.corner_speed_frac), ("observer_gain", self.observer_gain)] {
            if !(0.0..=1.0).contains(&v) {
                return bad(field, "must be in [0, 1]");
            }
        }
        if !(self.smoothing > 0.0 && self.smoothing <= 1.0) {
            return bad("smoothing", "must be in (0, 1] (1: no smoothing)");
        }
        if self.min_points < 2 {
            return bad("min_points", "must be 2 or more (a line needs two points)");
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn config_defaults_and_unknown_fields() {
        let c: FollowerConfig = serde_json::from_str("{\"lookahead_m\": 0.5}").unwrap();
        assert_eq!(c, FollowerConfig { lookahead_m: 0.5, ..FollowerConfig::default() });
        assert!(serde_json::from_str::<FollowerConfig>("{\"lookahed_m\": 0.5}").is_err());
    }

    #[test]
    fn check_names_the_field() {
        assert_eq!(FollowerConfig::default().check(), Ok(()));
        let field = |c: FollowerConfig| c.check().unwrap_err().0;
        let d = FollowerConfig::default();
        assert_eq!(field(FollowerConfig { cruise_speed_mps: -0.1, ..d }), "cruise_speed_mps");
        assert_eq!(field(FollowerConfig { max_yaw_rate_rps: f64::NAN, ..d }), "max_yaw_rate_rps");
        assert_eq!(field(FollowerConfig { max_x: -1.0, ..d }), "max_x");
        assert_eq!(field(FollowerConfig { max_r: 0.0, ..d }), "max_r");
        assert_eq!(field(FollowerConfig { corner_speed_frac: 2.0, ..d }), "corner_speed_frac");
        assert_eq!(field(FollowerConfig { integral_limit_mps: -1.0, ..d }), "integral_limit_mps");
        assert_eq!(field(FollowerConfig { min_lookahead_m: 0.5, ..d }), "min_lookahead_m");
        assert_eq!(field(FollowerConfig { smoothing: 0.0, ..d }), "smoothing");
        assert_eq!(field(FollowerConfig { camera_x_m: f64::INFINITY, ..d }), "camera_x_m");
        assert_eq!(field(FollowerConfig { min_points: 1, ..d }), "min_points");
    }
}
