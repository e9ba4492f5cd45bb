//! Guidance, control and allocation (steps 4, 6 and 7 of the follower's design): the path
//! estimate, propagated by dead reckoning, to a pure-pursuit goal, a surge force and a yaw
//! moment, and those through the rear thrusters to the sticks.

use super::thrust::{pwm_offset_us, thrust_n};
use super::vec2::{add, dot, rot, scale, sub};
use super::GroundFollower;
use cavepi_core::frames::wrap_pi;
use serde::{Deserialize, Serialize};

/// One follower command.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct FollowerCommand {
    /// Surge, MANUAL_CONTROL units (`min_x..=cruise_x`).
    pub x: i16,
    /// Yaw, MANUAL_CONTROL units, positive to starboard (`|r| <= max_r`).
    pub r: i16,
    /// Signed distance to the line under the vehicle, m; positive when it lies to starboard.
    pub cross_track_m: f64,
    /// The line's direction relative to the current heading, rad; positive to starboard.
    pub heading_error_rad: f64,
    /// The pursuit goal in the current level body frame (x forward, y starboard), m.
    pub lookahead_point_m: [f64; 2],
    /// Pursuit curvature `2 g_y / l^2`, 1/m; positive to starboard.
    pub curvature_inv_m: f64,
    /// Heading wanted relative to the current heading (of the water-relative velocity), rad.
    pub heading_wanted_rad: f64,
    /// Surge speed wanted through the water, m/s.
    pub speed_wanted_mps: f64,
    /// The current observer's estimate (north, east), m/s.
    pub current_ned_mps: [f64; 2],
}

impl GroundFollower {
    /// The command at time `t_s` (s), current yaw `yaw_now_rad` (rad) and yaw rate
    /// `yaw_rate_rps` (rad/s, IMU); `None` without an estimate captured within `timeout_s`.
    /// Call it at the command rate (e.g. 20 Hz) and send its sticks: the dead reckoning
    /// integrates the speed model between calls.
    pub fn command(&mut self, t_s: f64, yaw_now_rad: f64, yaw_rate_rps: f64) -> Option<FollowerCommand> {
        self.command_with(t_s, yaw_now_rad, yaw_rate_rps, true)
    }

    /// [`GroundFollower::command`], or with `go = false` station keeping over the line: no
    /// speed along it, `hold_gain_per_s` times the cross-track error across it, against the
    /// estimated current (for the start-up phases, while the depth settles).
    pub fn command_with(&mut self, t_s: f64, yaw_now_rad: f64, yaw_rate_rps: f64, go: bool) -> Option<FollowerCommand> {
        let c = self.cfg;
        let dt = self.last_t_s.map_or(0.0, |t0| (t_s - t0).clamp(0.0, 0.5));
        self.last_t_s = Some(t_s);
        self.going = go;
        // dead reckoning: the speed model driven by the last command's force, plus the current
        let yaw_mid = self.last_yaw_rad.map_or(yaw_now_rad, |y| y + 0.5 * wrap_pi(yaw_now_rad - y));
        self.last_yaw_rad = Some(yaw_now_rad);
        let v_ned = add(scale([yaw_mid.cos(), yaw_mid.sin()], self.u_hat_mps), self.current_mps);
        self.odo_m = add(self.odo_m, scale(v_ned, dt));
        let u = self.u_hat_mps;
        let drag = c.surge_drag_lin_n_s_per_m * u + c.surge_drag_quad_n_s2_per_m2 * u * u.abs();
        self.u_hat_mps += (self.force_n - drag) / c.surge_mass_kg.max(1e-3) * dt;
        // the reference is the camera's nadir, off the yaw centre (the body origin)
        let cam_m = add(self.odo_m, rot([c.camera_x_m, 0.0], yaw_now_rad));
        self.history.push_back((t_s, cam_m));
        while self.history.front().is_some_and(|h| h.0 < t_s - 3.0) {
            self.history.pop_front();
        }
        self.force_n = 0.0;
        let est = self.est.filter(|e| (t_s - e.t_capture_s) <= c.timeout_s)?;
        let e = est.propagated(yaw_now_rad, sub(cam_m, self.odo_at(est.t_capture_s)));
        let (a, l) = (e.line, c.lookahead_m);
        // Path parameter sigma: <= 0 on the line up to the corner C, >= 0 on the branch.
        let (active, goal, corner_m) = match e.branch.and_then(|b| a.cross(&b).map(|k| (b, k))) {
            None => (a, add(scale(a.normal(), a.offset_m), scale(a.dir(), l)), None),
            Some((b, k)) => {
                let s1 = (-dot(a.dir(), k)).min(0.0);
                let s2 = (-dot(b.dir(), k)).max(0.0);
                let (p1, p2) = (add(k, scale(a.dir(), s1)), add(k, scale(b.dir(), s2)));
                let on_branch = dot(p2, p2) <= dot(p1, p1);
                let l_eff = if on_branch { l } else { l.min((-s1).max(c.min_lookahead_m)) };
                let sg = if on_branch { s2 } else { s1 } + l_eff;
                let goal = if sg <= 0.0 { add(k, scale(a.dir(), sg)) } else { add(k, scale(b.dir(), sg)) };
                (if on_branch { b } else { a }, goal, (!on_branch).then_some(-s1))
            }
        };
        let d2 = dot(goal, goal).max(1e-9);
        let kappa = if goal[0] >= 0.0 { 2.0 * goal[1] / d2 } else { 2.0 * goal[1].signum() / d2.sqrt() };
        let (cross_track_m, heading_error_rad) = (active.offset_m, active.heading_rad);
        // the ground velocity wanted: towards the goal, slower before a corner
        let corner_frac = corner_m.map_or(1.0, |d| (d / c.slow_distance_m.max(1e-6)).clamp(c.corner_speed_frac, 1.0));
        let g_hat = scale(goal, 1.0 / d2.sqrt());
        let mut v_ground = if go {
            scale(g_hat, c.cruise_speed_mps * corner_frac)
        } else {
            let v = (c.hold_gain_per_s * cross_track_m).clamp(-c.cruise_speed_mps, c.cruise_speed_mps);
            scale(active.normal(), v)
        };
        if c.cross_track_ki_per_s2 != 0.0 {
            let bound = (c.integral_limit_mps / c.cross_track_ki_per_s2).abs();
            if corner_m.is_none() {
                self.integral_m_s = (self.integral_m_s + cross_track_m * dt).clamp(-bound, bound);
            }
            v_ground = add(v_ground, scale(active.normal(), c.cross_track_ki_per_s2 * self.integral_m_s));
        }
        // through the water: minus the current (the vehicle cannot sway, so it points along it)
        let w = sub(v_ground, rot(self.current_mps, -yaw_now_rad));
        let w_norm = dot(w, w).sqrt();
        let beta = if w_norm > 0.01 * c.cruise_speed_mps.max(1e-3) && (go || w_norm > 0.2 * c.cruise_speed_mps) {
            w[1].atan2(w[0])
        } else {
            goal[1].atan2(goal[0])
        };
        // turn (nearly) in place before going: the ground part is scaled down by the heading
        // error, the current's part is not (it is what holds the vehicle where it is)
        let go_frac = (-(beta / c.turn_in_place_rad.max(1e-3)).powi(2)).exp();
        let c_b = rot(self.current_mps, -yaw_now_rad);
        let speed = (go_frac * v_ground[0] - c_b[0]).max(0.0);
        // surge force (quadratic drag and the speed model's lag) and yaw moment (rate loop)
        let force = c.surge_drag_lin_n_s_per_m * speed
            + c.surge_drag_quad_n_s2_per_m2 * speed * speed
            + c.surge_mass_kg * (speed - self.u_hat_mps) / 2.0;
        let w_d = (c.yaw_rate_per_rad * beta).clamp(-c.max_yaw_rate_rps, c.max_yaw_rate_rps);
        let moment = c.yaw_inertia_kg_m2 * c.yaw_rate_gain_per_s * (w_d - yaw_rate_rps)
            + c.yaw_damping_n_m_s * w_d
            + c.yaw_drag_quad_n_m_s2 * w_d * w_d.abs();
        // allocation on the two rear thrusters, through the inverse T200 curve
        let b = c.thruster_lever_m.max(1e-3);
        let (p_l, p_r) = (pwm_offset_us(0.5 * force + 0.5 * moment / b), pwm_offset_us(0.5 * force - 0.5 * moment / b));
        let k = 0.5 / c.us_per_stick.max(1e-6);
        let x = ((p_l + p_r) * k).clamp(-c.max_x, c.max_x).round();
        let r = ((p_l - p_r) * k).clamp(-c.max_r, c.max_r).round();
        self.force_n = thrust_n((x + r) * c.us_per_stick) + thrust_n((x - r) * c.us_per_stick);
        Some(FollowerCommand {
            x: x as i16,
            r: r as i16,
            cross_track_m,
            heading_error_rad,
            lookahead_point_m: goal,
            curvature_inv_m: kappa,
            heading_wanted_rad: beta,
            speed_wanted_mps: speed,
            current_ned_mps: self.current_mps,
        })
    }
}
