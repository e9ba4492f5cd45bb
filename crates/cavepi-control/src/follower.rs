//! A ground-plane line follower (`controller = "ours"` in the twin): pure pursuit on the guide line as seen on the
//! floor, a current observer and model-based thrust allocation, an alternative to the paper's PD on the image angle
//! psi (facts sections 5, 6 and 9; docs/follower.md has the design, the parameters and the measurements).
//!
//! # Design
//!
//! 1. **Ground projection** ([`ground_point`]). Every mask sample (u, v) of a [`LineObservation`] (the whole image,
//!    not the planner's forward part) becomes the floor point where its ray meets the plane. The ray in the optical
//!    frame (= body FRD) is `d_c = ((u - cx)/fx, (v - cy)/fy, 1)`; levelled with the IMU's roll and pitch at capture,
//!    `d_g = Ry(pitch) Rx(roll) d_c`; the floor point is `(h / d_g.z) d_g`. The ground frame G has its origin on the
//!    floor below the camera, x forward along the heading at capture, y starboard. The camera height is `h =
//!    (sonar_range + camera_above_sonar) cos(roll) cos(pitch)` (the sonar and camera lie on the body z axis; a flat
//!    floor), or [`FollowerConfig::fallback_camera_height_m`].
//! 2. **Fit** (points within `fit_radius_m`). A deterministic RANSAC (all pairs of up to 40 evenly spaced points,
//!    truncated-quadratic score, then two total-least-squares refits on the inliers) gives the dominant line; a second
//!    RANSAC on the rest gives a second branch. The two form a corner when they cross at >= `min_corner_angle_rad` and
//!    the crossing C lies within `corner_gap_m` of both inlier sets. The branch whose far end (its inlier farthest from
//!    C) lies farther along the direction of travel (the previous estimate's line under the vehicle, else the heading)
//!    is the branch ahead: the path is "incoming line up to C, then the branch ahead". A lone line is directed to agree
//!    with the previous estimate (else forward, x > 0).
//! 3. **Smoothing and gating** ([`FollowerConfig::smoothing`]). The previous estimate is propagated to the new capture
//!    (step 4) and compared with the new incoming line: within `gate_heading_rad` and `gate_offset_m` it is blended
//!    exponentially (`q <- q + smoothing (q_new - q)` for heading and offset); matching the previous branch ahead, the
//!    vehicle has passed the corner and the new fit replaces the estimate; else the frame is rejected, up to
//!    `max_rejected_frames` in a row, after which the new fit is taken (the line really moved). The branch ahead is
//!    taken from the latest frame.
//! 4. **Latency compensation by dead reckoning**. At every command tick the follower integrates a surge-speed model
//!    (`m du/dt = F - X_u u - X_uu u |u|`, driven by the force its own last command produces through the T200 curve)
//!    along the IMU's yaw, plus the estimated current, and keeps the camera nadir's track (the camera sits
//!    `camera_x_m` from the yaw centre) for the last 3 s. A line (heading `a`, offset `o`) captured at yaw `psi_c`
//!    is seen now, at yaw `psi`, with heading `a - dpsi`, `dpsi = wrap(psi - psi_c)`, and offset `o - n . t`, `n =
//!    (-sin a, cos a)`, `t` = the camera's displacement since the capture in the capture frame.
//! 5. **Current observer** (`observer_gain`). When a frame is blended, the line most nearly along the heading is
//!    compared with its prediction (the previous estimate moved by the dead reckoning): an offset change the
//!    prediction missed is a drift across that line, `v = -(o_new - o_pred) / dt`, and the current's component along
//!    the line's normal moves by `observer_gain v` (a first-order disturbance observer on the drift across the line,
//!    time constant about `dt / gain` = 0.9 s). Frames after a turn (`observer_max_turn_rad`) and lines beyond
//!    `observer_max_heading_rad` are not used; of a corner's two branches only the one nearer the heading (unless
//!    `observer_all_lines_when_holding` and station keeping).
//! 6. **Guidance** ([`GroundFollower::command`]). The vehicle is projected on the path; the goal is `lookahead_m`
//!    further along it. Before a corner the lookahead shrinks to the distance to the corner (not below
//!    `min_lookahead_m`), so the vehicle turns at the corner rather than cutting it. The ground velocity wanted points
//!    at the goal with speed `cruise_speed_mps`, slowed linearly over `slow_distance_m` before a corner to
//!    `corner_speed_frac` of it; the velocity through the water is that minus the current, and its direction is the
//!    heading wanted `beta` (the vehicle cannot sway: it crabs). In the start-up phases ([`GroundFollower::command_with`]
//!    with `go = false`) the ground velocity is `hold_gain_per_s` times the cross-track error, towards the line:
//!    station keeping.
//! 7. **Control and allocation**. Surge speed wanted: `u = max(0, exp(-(beta/turn_in_place_rad)^2) v_x - c_x)` in
//!    the body frame (turn before going, but keep stemming the current). Surge force: quadratic drag plus the speed
//!    model's lag, `F = X_u u + X_uu u^2 + m (u - u_hat) / 2 s`. Yaw: a rate loop on the IMU's yaw rate, `w_d =
//!    clip(yaw_rate_per_rad beta, max_yaw_rate_rps)`, `N = J k (w_d - w) + N_r w_d + N_rr w_d |w_d|`. The two rear
//!    thrusters take `F / 2 +- N / 2b`; each thrust goes through the inverse T200 curve ([`pwm_offset_us`], which
//!    jumps the dead band) to a PWM offset, and the offsets back through ArduSub's mixer (`rear-left = x + r`,
//!    `rear-right = x - r`, `us_per_stick`) to the sticks `x` and `r`.
//!
//! Signs: `r > 0` yaws to starboard; `cross_track_m > 0` and `heading_error_rad > 0` when the line lies / heads to
//! starboard of the vehicle, so positive errors give `r > 0`.
//!
//! # Limitations
//! * Flat, level floor under the whole view; a slope biases distances by its angle.
//! * The reference point is the camera's nadir.
//! * At most one corner in view; a T junction or a distractor crossing the line is taken as the dominant line only, and
//!   a false branch ahead in one frame is not gated.
//! * The vehicle model (drag, inertia, the T200 curve, the mixer's scale) is the twin's: on the vehicle it must be
//!   identified. The observer absorbs a constant error of the speed model across the line, not along it.
//! * The observer learns the current only while the line is in view and nearly along the heading; the start-up at the
//!   surface, before the depth settles, is where a strong current still carries the vehicle off (docs/follower.md).
//! * The camera intrinsics must match the image the mask samples come from.

mod command;
mod config;
mod fit;
#[cfg(test)]
mod tests;
mod thrust;
mod vec2;

pub use command::FollowerCommand;
pub use config::FollowerConfig;
pub use fit::{camera_height_m, ground_point, GroundLine, PathEstimate};
pub use thrust::{pwm_offset_us, thrust_n, T200_FORWARD_N, T200_REVERSE_N};

use crate::autopilot::Phase;
use cavepi_core::frames::{wrap_pi, Euler, Pinhole};
use cavepi_core::messages::{ActuatorCommand, Guidance, ImuReading, LineObservation, TrackingSignal};
use fit::fit_path;
use serde::{Deserialize, Serialize};
use std::collections::VecDeque;
use vec2::{add, dot, rot, scale, sub};

/// What [`GroundFollower::observe`] did with a frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum FrameUpdate {
    /// No line could be fitted (too few points); the estimate ages.
    NoLine,
    /// Blended into the estimate.
    Accepted,
    /// The new line is the previous branch ahead: the corner is passed, estimate replaced.
    Advanced,
    /// Disagreed with the estimate; ignored.
    Rejected,
    /// Taken as a new estimate (first frame, stale estimate, or too many rejections).
    Reset,
}

/// The follower (see the module docs).
#[derive(Debug, Clone)]
pub struct GroundFollower {
    cfg: FollowerConfig,
    est: Option<PathEstimate>,
    rejected: u32,
    integral_m_s: f64,
    last_t_s: Option<f64>,
    last_yaw_rad: Option<f64>,
    /// Dead-reckoned position (north, east) from the speed model and the current estimate, m.
    odo_m: [f64; 2],
    /// `(t, odo)` at the last command ticks, for the displacement since a capture.
    history: VecDeque<(f64, [f64; 2])>,
    /// The speed model's surge speed through the water, m/s.
    u_hat_mps: f64,
    /// Surge force of the last command, N.
    force_n: f64,
    /// Estimated current (north, east), m/s.
    current_mps: [f64; 2],
    /// Whether the last command was to go along the line (else station keeping).
    going: bool,
}

impl GroundFollower {
    /// A follower with no estimate.
    pub fn new(cfg: FollowerConfig) -> Self {
        Self {
            cfg,
            est: None,
            rejected: 0,
            integral_m_s: 0.0,
            last_t_s: None,
            last_yaw_rad: None,
            odo_m: [0.0, 0.0],
            history: VecDeque::new(),
            u_hat_mps: 0.0,
            force_n: 0.0,
            current_mps: [0.0, 0.0],
            going: false,
        }
    }

    /// The configuration.
    pub fn config(&self) -> &FollowerConfig {
        &self.cfg
    }

    /// The current path estimate, in the ground frame of its capture.
    pub fn estimate(&self) -> Option<&PathEstimate> {
        self.est.as_ref()
    }

    /// The cross-track integral, m s.
    pub fn integral_m_s(&self) -> f64 {
        self.integral_m_s
    }

    /// The observer's current estimate (north, east), m/s.
    pub fn current_ned_mps(&self) -> [f64; 2] {
        self.current_mps
    }

    /// The speed model's surge speed through the water, m/s.
    pub fn speed_model_mps(&self) -> f64 {
        self.u_hat_mps
    }

    /// Forgets the estimate, the integral, the odometry and the current.
    pub fn reset(&mut self) {
        *self = Self::new(self.cfg);
    }

    /// The current observer. A line of the new fit (within `observer_max_heading_rad` of the
    /// heading) that matches its prediction from the previous estimate moved by the dead
    /// reckoning: an offset the prediction missed is a drift across that line the model does
    /// not know, `drift = -(o_new - o_pred) / dt`. It updates the current's component along
    /// the line's normal, `c += gain drift n`. Station keeping (no speed through the water to
    /// get wrong), every matching line is used: the two branches of a corner give both
    /// components; moving, only the line most nearly along the heading.
    fn observe_current(&mut self, t_s: f64, yaw_rad: f64, prior: &PathEstimate, new: &PathEstimate) {
        let c = self.cfg;
        let dt = t_s - self.est.map_or(t_s, |e| e.t_capture_s);
        let turned = self.est.map_or(0.0, |e| wrap_pi(yaw_rad - e.yaw_capture_rad).abs());
        if c.observer_gain <= 0.0 || dt <= 0.05 || dt > 1.0 || turned > c.observer_max_turn_rad {
            return;
        }
        let pairs = [Some((new.line, prior.line)), new.branch.zip(prior.branch)];
        let mut used: Vec<(GroundLine, GroundLine)> = pairs
            .into_iter()
            .flatten()
            .filter(|(n, p)| n.matches(p, &c) && along_heading(n) <= c.observer_max_heading_rad)
            .collect();
        if self.going || !c.observer_all_lines_when_holding {
            // moving: only the line most nearly along the heading (across the heading, drift
            // and an error of the speed model look the same)
            used.sort_by(|a, b| along_heading(&a.0).total_cmp(&along_heading(&b.0)));
            used.truncate(1);
        }
        for (n, p) in used {
            let drift_mps = -(n.offset_m - p.offset_m) / dt;
            let n_ned = rot(p.normal(), yaw_rad);
            let cur = add(self.current_mps, scale(n_ned, c.observer_gain * drift_mps));
            let m = dot(cur, cur).sqrt();
            self.current_mps = if m > c.max_current_mps { scale(cur, c.max_current_mps / m) } else { cur };
        }
    }

    /// The dead-reckoned position at `t_s`, interpolated between command ticks (clamped to
    /// the ticks kept, the last 3 s).
    fn odo_at(&self, t_s: f64) -> [f64; 2] {
        let h = &self.history;
        match (h.front(), h.back()) {
            (None, _) | (_, None) => [0.0, 0.0],
            (Some(f), _) if t_s <= f.0 => f.1,
            (_, Some(b)) if t_s >= b.0 => b.1,
            _ => {
                let i = h.partition_point(|e| e.0 < t_s);
                let (a, b) = (h[i - 1], h[i]);
                let w = (t_s - a.0) / (b.0 - a.0).max(1e-12);
                add(a.1, scale(sub(b.1, a.1), w))
            }
        }
    }

    /// Takes one perception frame: `attitude_at_capture` (rad) and `sonar_range_m` (range to
    /// the floor along body z, m) at `obs.t_capture_s`; `camera` must match the image.
    pub fn observe(
        &mut self,
        obs: &LineObservation,
        camera: &Pinhole,
        attitude_at_capture: Euler,
        sonar_range_m: Option<f64>,
    ) -> FrameUpdate {
        let c = self.cfg;
        let h = camera_height_m(&c, sonar_range_m, attitude_at_capture);
        let pts: Vec<[f64; 2]> = obs
            .mask_samples_px
            .iter()
            .filter_map(|s| ground_point(camera, attitude_at_capture, h, s[0] as f64, s[1] as f64))
            .filter(|p| dot(*p, *p) <= c.fit_radius_m * c.fit_radius_m)
            .collect();
        let (t, yaw) = (obs.t_capture_s, attitude_at_capture.yaw_rad);
        if self.est.is_some_and(|e| t < e.t_capture_s) {
            return FrameUpdate::Rejected; // out of order: older than the estimate
        }
        let prior = self
            .est
            .filter(|e| t - e.t_capture_s <= c.timeout_s)
            .map(|e| e.propagated(yaw, sub(self.odo_at(t), self.odo_at(e.t_capture_s))));
        let Some((line, branch)) = fit_path(&pts, &c, prior.as_ref()) else {
            return FrameUpdate::NoLine;
        };
        let new = PathEstimate { t_capture_s: t, yaw_capture_rad: yaw, line, branch };
        let update = match prior {
            None => FrameUpdate::Reset,
            Some(p) if line.matches(&p.line, &c) => FrameUpdate::Accepted,
            Some(p) if p.branch.is_some_and(|b| line.matches(&b, &c)) => FrameUpdate::Advanced,
            Some(_) if self.rejected < c.max_rejected_frames => FrameUpdate::Rejected,
            Some(_) => FrameUpdate::Reset,
        };
        self.rejected = if update == FrameUpdate::Rejected { self.rejected + 1 } else { 0 };
        match (update, prior) {
            (FrameUpdate::Rejected, _) => {}
            (FrameUpdate::Accepted, Some(p)) => {
                self.observe_current(t, yaw, &p, &new);
                let a = c.smoothing.clamp(0.0, 1.0);
                let heading_rad = wrap_pi(p.line.heading_rad + a * wrap_pi(line.heading_rad - p.line.heading_rad));
                let offset_m = p.line.offset_m + a * (line.offset_m - p.line.offset_m);
                self.est = Some(PathEstimate { line: GroundLine { heading_rad, offset_m }, ..new });
            }
            (FrameUpdate::Advanced, _) => (self.est, self.integral_m_s) = (Some(new), 0.0),
            _ => self.est = Some(new),
        }
        update
    }
}

/// How far a line's direction is from the heading (either way along it), rad, 0..pi/2.
fn along_heading(l: &GroundLine) -> f64 {
    let a = wrap_pi(l.heading_rad).abs();
    a.min(std::f64::consts::PI - a)
}

/// How `controller = "ours"` joins the paper's autopilot, the same in the twin's runner and in
/// `cavepi run`: in Follow, a frame the follower fitted a line to counts as "line in view"
/// (the follower fits on the whole image, the planner searches only its forward part).
pub fn merge_guidance(g: &mut Guidance, phase: Phase, update: FrameUpdate) {
    if phase == Phase::Follow && update != FrameUpdate::NoLine && !g.line_seen {
        g.line_seen = true;
        g.direction = TrackingSignal::Straight;
    }
}

/// The follower's sticks in place of the autopilot's horizontal ones (`x`, `r`): station
/// keeping over the line in the start-up phases (the paper's sticks are neutral there and a
/// current carries the vehicle away), following in Follow. Depth, arming, the state machine
/// and the lost search stay the paper's. Call once per control tick, after
/// [`crate::autopilot::Autopilot::step`].
pub fn steer(
    follower: &mut GroundFollower,
    cmd: &mut ActuatorCommand,
    imu: &ImuReading,
    phase: Phase,
    tracking: TrackingSignal,
) {
    if !matches!(phase, Phase::Acquire | Phase::DepthHold | Phase::Follow) {
        return;
    }
    let go = phase == Phase::Follow;
    let k = follower.command_with(cmd.t_s, imu.attitude.yaw_rad, imu.rates_body_rps[2], go);
    if let Some(k) = k.filter(|_| tracking != TrackingSignal::Lost) {
        cmd.manual.x = k.x;
        cmd.manual.r = k.r;
    }
}
