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

use crate::autopilot::Phase;
use cavepi_core::frames::{wrap_pi, Euler, Pinhole};
use cavepi_core::messages::{ActuatorCommand, Guidance, ImuReading, LineObservation, TrackingSignal};
use serde::{Deserialize, Serialize};
use std::collections::VecDeque;

/// T200 steady thrust against the PWM distance from 1500 us, forward (N per us offset),
/// sampled from the twin's curve (`cavepi_sim::thruster`, near-dead-band exponent 2).
pub const T200_FORWARD_N: [[f64; 2]; 12] = [
    [28.0, 0.0],
    [32.0, 0.0148],
    [38.0, 0.0926],
    [46.0, 0.2999],
    [56.0, 0.7258],
    [70.0, 1.6330],
    [90.0, 3.5586],
    [124.0, 8.5318],
    [160.0, 13.1145],
    [228.0, 21.7708],
    [300.0, 34.5685],
    [400.0, 51.4850],
];

/// The same for reverse thrust (magnitudes), N.
pub const T200_REVERSE_N: [[f64; 2]; 12] = [
    [28.0, 0.0],
    [32.0, 0.0079],
    [38.0, 0.0496],
    [46.0, 0.1607],
    [56.0, 0.3887],
    [70.0, 0.8747],
    [90.0, 1.9061],
    [124.0, 4.5698],
    [160.0, 8.6398],
    [228.0, 17.8967],
    [300.0, 27.0171],
    [400.0, 40.2070],
];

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

/// A directed line on the floor in a ground frame (x forward, y starboard): the points
/// `offset n + s d` with `d = (cos heading, sin heading)`, `n = (-sin heading, cos heading)`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct GroundLine {
    /// Direction of travel along the line from the frame's x axis, rad; positive to starboard.
    pub heading_rad: f64,
    /// Signed distance from the origin to the line, m; positive when it lies to starboard.
    pub offset_m: f64,
}

impl GroundLine {
    fn through(p: [f64; 2], d: [f64; 2]) -> Self {
        let l = Self { heading_rad: d[1].atan2(d[0]), offset_m: 0.0 };
        Self { offset_m: dot(l.normal(), p), ..l }
    }
    /// Unit direction (x, y).
    pub fn dir(&self) -> [f64; 2] {
        [self.heading_rad.cos(), self.heading_rad.sin()]
    }
    /// Unit normal (x, y), to starboard of the direction.
    pub fn normal(&self) -> [f64; 2] {
        [-self.heading_rad.sin(), self.heading_rad.cos()]
    }
    fn dist(&self, p: [f64; 2]) -> f64 {
        dot(self.normal(), p) - self.offset_m
    }
    /// The line seen from a frame rotated by `dpsi` (rad) and moved by `t` (m, old frame).
    fn moved(&self, dpsi: f64, t: [f64; 2]) -> Self {
        Self { heading_rad: wrap_pi(self.heading_rad - dpsi), offset_m: self.offset_m - dot(self.normal(), t) }
    }
    fn matches(&self, o: &GroundLine, c: &FollowerConfig) -> bool {
        wrap_pi(self.heading_rad - o.heading_rad).abs() <= c.gate_heading_rad
            && (self.offset_m - o.offset_m).abs() <= c.gate_offset_m
    }
    /// Where two lines cross; `None` when (nearly) parallel.
    fn cross(&self, o: &GroundLine) -> Option<[f64; 2]> {
        let (a, b) = (self.normal(), o.normal());
        let det = a[0] * b[1] - a[1] * b[0];
        let (p, q) = (self.offset_m, o.offset_m);
        (det.abs() >= 1e-6).then(|| [(p * b[1] - q * a[1]) / det, (a[0] * q - b[0] * p) / det])
    }
}

/// The smoothed path estimate, in the ground frame G of its capture.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PathEstimate {
    /// Capture time of the last accepted frame, s.
    pub t_capture_s: f64,
    /// Yaw at that capture (G's x axis), rad.
    pub yaw_capture_rad: f64,
    /// The line the vehicle is on (directed towards the corner, if any).
    pub line: GroundLine,
    /// The branch ahead after the corner `line x branch`, directed away from it.
    pub branch: Option<GroundLine>,
}

impl PathEstimate {
    /// The estimate seen from yaw `yaw_rad` after the vehicle moved by `disp_ned_m` (north, east, m).
    fn propagated(&self, yaw_rad: f64, disp_ned_m: [f64; 2]) -> Self {
        let dpsi = wrap_pi(yaw_rad - self.yaw_capture_rad);
        let t = rot(disp_ned_m, -self.yaw_capture_rad);
        Self {
            t_capture_s: self.t_capture_s,
            yaw_capture_rad: yaw_rad,
            line: self.line.moved(dpsi, t),
            branch: self.branch.map(|b| b.moved(dpsi, t)),
        }
    }
}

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

/// The camera's height above a flat floor from a sonar range along body z, m; the fallback
/// when the range is missing or not positive.
pub fn camera_height_m(cfg: &FollowerConfig, sonar_range_m: Option<f64>, attitude: Euler) -> f64 {
    match sonar_range_m {
        Some(r) if r.is_finite() && r > 0.0 => {
            (r + cfg.camera_above_sonar_m) * attitude.roll_rad.cos() * attitude.pitch_rad.cos()
        }
        _ => cfg.fallback_camera_height_m,
    }
}

/// The floor point (x forward, y starboard, m) seen at pixel (u, v) from `height_m` above the
/// floor with the given roll and pitch (yaw is ignored); `None` for rays that do not point
/// down (less than about 6 deg below the horizon).
pub fn ground_point(camera: &Pinhole, attitude: Euler, height_m: f64, u_px: f64, v_px: f64) -> Option<[f64; 2]> {
    let level = Euler::new(attitude.roll_rad, attitude.pitch_rad, 0.0).rot_body_to_ned();
    let d = level * camera.ray(u_px, v_px);
    (d.z > 0.1 * d.norm()).then(|| scale([d.x, d.y], height_m / d.z))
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

/// Steady thrust of one T200 at `offset_us` from 1500 us ([`T200_FORWARD_N`], [`T200_REVERSE_N`]), N.
pub fn thrust_n(offset_us: f64) -> f64 {
    let interp = |t: &[[f64; 2]; 12], x: f64| -> f64 {
        if x <= t[0][0] {
            return 0.0;
        }
        for w in t.windows(2) {
            if x <= w[1][0] {
                return w[0][1] + (w[1][1] - w[0][1]) * (x - w[0][0]) / (w[1][0] - w[0][0]);
            }
        }
        t[11][1]
    };
    if offset_us >= 0.0 {
        interp(&T200_FORWARD_N, offset_us)
    } else {
        -interp(&T200_REVERSE_N, -offset_us)
    }
}

/// The inverse of [`thrust_n`]: the PWM offset from 1500 us for a thrust, us (0 for 0 N, the
/// dead-band edge for the smallest thrusts, saturated at the table's end).
pub fn pwm_offset_us(thrust_n: f64) -> f64 {
    let inv = |t: &[[f64; 2]; 12], f: f64| -> f64 {
        for w in t.windows(2) {
            if f <= w[1][1] {
                return w[0][0] + (w[1][0] - w[0][0]) * (f - w[0][1]) / (w[1][1] - w[0][1]).max(1e-12);
            }
        }
        t[11][0]
    };
    if thrust_n == 0.0 || thrust_n.is_nan() {
        0.0
    } else if thrust_n > 0.0 {
        inv(&T200_FORWARD_N, thrust_n)
    } else {
        -inv(&T200_REVERSE_N, -thrust_n)
    }
}

/// The direction of the estimate's line under the vehicle: the branch once the vehicle is
/// nearer to it than to the incoming line.
fn active_dir(p: &PathEstimate) -> [f64; 2] {
    let branch = p.branch.filter(|b| {
        p.line.cross(b).is_some_and(|k| {
            let s1 = (-dot(p.line.dir(), k)).min(0.0);
            let s2 = (-dot(b.dir(), k)).max(0.0);
            let (p1, p2) = (add(k, scale(p.line.dir(), s1)), add(k, scale(b.dir(), s2)));
            dot(p2, p2) <= dot(p1, p1)
        })
    });
    branch.unwrap_or(p.line).dir()
}

/// How far a line's direction is from the heading (either way along it), rad, 0..pi/2.
fn along_heading(l: &GroundLine) -> f64 {
    let a = wrap_pi(l.heading_rad).abs();
    a.min(std::f64::consts::PI - a)
}

/// `a` rotated by `angle_rad` (x towards y).
fn rot(a: [f64; 2], angle_rad: f64) -> [f64; 2] {
    let (s, c) = angle_rad.sin_cos();
    [c * a[0] - s * a[1], s * a[0] + c * a[1]]
}

fn dot(a: [f64; 2], b: [f64; 2]) -> f64 {
    a[0] * b[0] + a[1] * b[1]
}
fn add(a: [f64; 2], b: [f64; 2]) -> [f64; 2] {
    [a[0] + b[0], a[1] + b[1]]
}
fn sub(a: [f64; 2], b: [f64; 2]) -> [f64; 2] {
    [a[0] - b[0], a[1] - b[1]]
}
fn scale(a: [f64; 2], s: f64) -> [f64; 2] {
    [a[0] * s, a[1] * s]
}

/// Total least squares through `pts`: (centroid, principal direction).
fn tls(pts: &[[f64; 2]]) -> Option<GroundLine> {
    (pts.len() >= 2).then_some(())?;
    let n = pts.len() as f64;
    let m = scale(pts.iter().fold([0.0, 0.0], |s, p| add(s, *p)), 1.0 / n);
    let (mut sxx, mut sxy, mut syy) = (0.0, 0.0, 0.0);
    for p in pts {
        let d = sub(*p, m);
        sxx += d[0] * d[0];
        sxy += d[0] * d[1];
        syy += d[1] * d[1];
    }
    let phi = 0.5 * (2.0 * sxy).atan2(sxx - syy);
    Some(GroundLine::through(m, [phi.cos(), phi.sin()]))
}

/// Deterministic RANSAC + TLS refits; returns the line and its inliers' indices.
fn ransac(pts: &[[f64; 2]], c: &FollowerConfig) -> Option<(GroundLine, Vec<usize>)> {
    let n = pts.len();
    (n >= c.min_points.max(2)).then_some(())?;
    let tol = c.inlier_tolerance_m;
    let m = n.min(40);
    let idx: Vec<usize> = (0..m).map(|k| k * n / m).collect();
    let mut best: Option<(f64, GroundLine)> = None;
    for (i, &a) in idx.iter().enumerate() {
        for &b in &idx[i + 1..] {
            let d = sub(pts[b], pts[a]);
            if dot(d, d) < (2.0 * tol).powi(2) {
                continue;
            }
            let line = GroundLine::through(pts[a], d);
            let score: f64 = pts.iter().map(|p| (1.0 - (line.dist(*p) / tol).powi(2)).max(0.0)).sum();
            if best.is_none_or(|(s, _)| score > s) {
                best = Some((score, line));
            }
        }
    }
    let mut line = best?.1;
    let inliers = |l: &GroundLine| -> Vec<usize> { (0..n).filter(|&k| l.dist(pts[k]).abs() < tol).collect() };
    for _ in 0..2 {
        let sel: Vec<[f64; 2]> = inliers(&line).iter().map(|&k| pts[k]).collect();
        line = tls(&sel)?;
    }
    let inl = inliers(&line);
    (inl.len() >= c.min_points).then_some((line, inl))
}

/// The distance from `k` to the nearest of `pts` and the farthest of them, m.
fn gap_and_far_end(k: [f64; 2], pts: impl Iterator<Item = [f64; 2]>) -> (f64, [f64; 2]) {
    let (mut gap, mut far, mut far_d) = (f64::INFINITY, k, -1.0);
    for p in pts {
        let d = dot(sub(p, k), sub(p, k)).sqrt();
        gap = gap.min(d);
        if d > far_d {
            (far, far_d) = (p, d);
        }
    }
    (gap, far)
}

/// The incoming line and the branch ahead, if any.
type Fit = (GroundLine, Option<GroundLine>);

/// Fits the incoming line and the branch ahead (see the module docs), directed.
fn fit_path(pts: &[[f64; 2]], c: &FollowerConfig, prior: Option<&PathEstimate>) -> Option<Fit> {
    let (l1, in1) = ransac(pts, c)?;
    let rest: Vec<[f64; 2]> = pts.iter().copied().filter(|p| l1.dist(*p).abs() >= 2.0 * c.inlier_tolerance_m).collect();
    if let Some((l2, in2)) = ransac(&rest, c) {
        let angle = wrap_pi(l1.heading_rad - l2.heading_rad).abs();
        let angle = angle.min(std::f64::consts::PI - angle);
        if let Some(k) = l1.cross(&l2).filter(|_| angle >= c.min_corner_angle_rad) {
            let (g1, f1) = gap_and_far_end(k, in1.iter().map(|&i| pts[i]));
            let (g2, f2) = gap_and_far_end(k, in2.iter().map(|&i| rest[i]));
            if g1 <= c.corner_gap_m && g2 <= c.corner_gap_m {
                // "ahead" along the direction of travel: the prior's active line, else the heading
                // (a vehicle crabbing into a current does not head along the line)
                let fwd = prior.map_or([1.0, 0.0], active_dir);
                let (inc_far, ahead_far) = if dot(f1, fwd) >= dot(f2, fwd) { (f2, f1) } else { (f1, f2) };
                let incoming = GroundLine::through(k, sub(k, inc_far));
                let ahead = GroundLine::through(k, sub(ahead_far, k));
                return Some((incoming, Some(ahead)));
            }
        }
    }
    // A lone line: directed like the prior line or branch it is closest to, else forward.
    let d = l1.dir();
    let refs = prior.map_or([None, None], |p| [Some(p.line), p.branch]);
    let closest = refs.iter().flatten().map(|l| l.dir()).max_by(|a, b| dot(d, *a).abs().total_cmp(&dot(d, *b).abs()));
    let flip = dot(d, closest.unwrap_or([1.0, 0.0])) < 0.0;
    Some((if flip { GroundLine::through(scale(l1.normal(), l1.offset_m), scale(d, -1.0)) } else { l1 }, None))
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

#[cfg(test)]
mod tests {
    use super::*;
    use cavepi_core::frames::Vec3;
    use cavepi_core::rng::Rng;

    fn cam() -> Pinhole {
        Pinhole::from_hfov(640, 480, 1.396)
    }

    /// Pixels of floor points (ground frame, m) seen from `h` m with `att`, via Pinhole::project.
    fn render(floor: &[[f64; 2]], att: Euler, h: f64) -> Vec<[f32; 2]> {
        let r = Euler::new(att.roll_rad, att.pitch_rad, 0.0).rot_body_to_ned();
        let c = cam();
        floor
            .iter()
            .filter_map(|p| c.project(&(r.transpose() * Vec3::new(p[0], p[1], h))))
            .filter(|(u, v)| *u >= 0.0 && *u < 640.0 && *v >= 0.0 && *v < 480.0)
            .map(|(u, v)| [u as f32, v as f32])
            .collect()
    }

    /// Points of a 1 cm wide line segment from `a` to `b`, every 5 mm.
    fn segment(a: [f64; 2], b: [f64; 2]) -> Vec<[f64; 2]> {
        let d = sub(b, a);
        let len = dot(d, d).sqrt();
        let (u, n) = (scale(d, 1.0 / len), [-d[1] / len, d[0] / len]);
        let mut out = Vec::new();
        for k in 0..=(len / 0.005) as usize {
            for w in [-0.005, 0.0, 0.005] {
                out.push(add(add(a, scale(u, k as f64 * 0.005)), scale(n, w)));
            }
        }
        out
    }

    fn obs(t: f64, px: Vec<[f32; 2]>) -> LineObservation {
        let (contours, regions) = (vec![], vec![]);
        LineObservation {
            t_capture_s: t,
            t_s: t,
            width_px: 640,
            height_px: 480,
            contours,
            regions,
            mask_samples_px: px,
        }
    }

    /// A straight line of heading `a` (rad) and offset `o` (m) seen with `att` from `h` m up.
    fn line_at(a: f64, o: f64, att: Euler, h: f64) -> Vec<[f32; 2]> {
        let l = GroundLine { heading_rad: a, offset_m: o };
        let p0 = scale(l.normal(), o);
        render(&segment(add(p0, scale(l.dir(), -0.8)), add(p0, scale(l.dir(), 0.8))), att, h)
    }

    fn line_px(a: f64, o: f64) -> Vec<[f32; 2]> {
        line_at(a, o, Euler::default(), 1.0)
    }

    /// An L: from behind along x to a corner 0.15 m ahead, then to starboard; level, 1 m up.
    fn corner_px() -> Vec<[f32; 2]> {
        let mut floor = segment([-0.6, 0.0], [0.15, 0.0]);
        floor.extend(segment([0.15, 0.0], [0.15, 0.6]));
        render(&floor, Euler::default(), 1.0)
    }

    fn with_line(a: f64, o: f64, t: f64) -> GroundFollower {
        let mut f = GroundFollower::new(FollowerConfig::default());
        let line = GroundLine { heading_rad: a, offset_m: o };
        f.est = Some(PathEstimate { t_capture_s: t, yaw_capture_rad: 0.0, line, branch: None });
        f
    }

    #[test]
    fn ground_projection_matches_hand_geometry() {
        let c = cam();
        let (fx, cx, cy) = (c.fx_px, c.cx_px, c.cy_px);
        let p = ground_point(&c, Euler::default(), 1.2, cx + 100.0, cy - 50.0).unwrap();
        assert!((p[0] - 1.2 * 100.0 / fx).abs() < 1e-12 && (p[1] + 1.2 * 50.0 / fx).abs() < 1e-12, "{p:?}");
        // Nose up by 0.2 rad: a pixel 80 px forward sees h tan(atan(80/f) + 0.2) ahead.
        let p = ground_point(&c, Euler::new(0.0, 0.2, 1.0), 1.0, cx + 80.0, cy).unwrap();
        assert!((p[0] - ((80.0 / fx).atan() + 0.2).tan()).abs() < 1e-12 && p[1].abs() < 1e-12, "{p:?}");
        // Starboard down by 0.15 rad: the view tilts to port.
        let p = ground_point(&c, Euler::new(0.15, 0.0, 0.0), 1.0, cx, cy + 60.0).unwrap();
        assert!((p[1] - ((60.0 / fx).atan() - 0.15).tan()).abs() < 1e-12 && p[0].abs() < 1e-12, "{p:?}");
        let cfg = FollowerConfig::default();
        let h = camera_height_m(&cfg, Some(0.9), Euler::new(0.1, 0.2, 0.0));
        assert!((h - 1.049 * 0.1f64.cos() * 0.2f64.cos()).abs() < 1e-12);
        assert_eq!(camera_height_m(&cfg, None, Euler::default()), 1.0);
    }

    #[test]
    fn fit_recovers_a_straight_line_also_with_outliers() {
        let (a, o, att) = (0.3, 0.1, Euler::new(0.05, -0.08, 0.4));
        let px = line_at(a, o, att, 0.9);
        let mut rng = Rng::new(7, 0);
        let mut noisy = px.clone();
        for _ in 0..px.len() / 9 {
            noisy.push([(rng.uniform() * 640.0) as f32, (rng.uniform() * 480.0) as f32]);
        }
        for px in [px, noisy] {
            let mut f = GroundFollower::new(FollowerConfig::default());
            let sonar = 0.9 / (0.05f64.cos() * 0.08f64.cos()) - 0.149;
            assert_eq!(f.observe(&obs(1.0, px), &cam(), att, Some(sonar)), FrameUpdate::Reset);
            let e = f.estimate().unwrap();
            assert!((e.line.heading_rad - a).abs() < 0.01 && (e.line.offset_m - o).abs() < 0.005, "{e:?}");
            assert!(e.branch.is_none());
        }
    }

    /// An L seen level from 1 m: along x to a corner `d` m ahead, then to starboard.
    fn corner_at_px(d: f64) -> Vec<[f32; 2]> {
        let mut floor = segment([-0.6, 0.0], [d, 0.0]);
        floor.extend(segment([d, 0.0], [d, 0.6]));
        render(&floor, Euler::default(), 1.0)
    }

    #[test]
    fn lookahead_point_on_a_straight_line() {
        // The foot of the perpendicular plus the lookahead along the line, in closed form.
        for (a, o) in [(0.0, 0.1), (0.0, -0.1), (0.3, 0.05), (-0.2, -0.07)] {
            let mut f = with_line(a, o, 0.0);
            let k = f.command(0.1, 0.0, 0.0).unwrap();
            let l = GroundLine { heading_rad: a, offset_m: o };
            let g = add(scale(l.normal(), o), scale(l.dir(), 0.35));
            assert!((k.lookahead_point_m[0] - g[0]).abs() < 1e-12 && (k.lookahead_point_m[1] - g[1]).abs() < 1e-12);
            assert!((k.curvature_inv_m - 2.0 * g[1] / dot(g, g)).abs() < 1e-12, "{k:?}");
            assert!((k.cross_track_m - o).abs() < 1e-12 && (k.heading_error_rad - a).abs() < 1e-12);
            // no current estimated: the wanted heading points at the goal, and the yaw command
            // turns towards it
            assert!((k.heading_wanted_rad - g[1].atan2(g[0])).abs() < 1e-12, "{k:?}");
            assert_eq!(k.r.signum(), g[1].signum() as i16, "{k:?}");
        }
    }

    #[test]
    fn lookahead_stays_on_the_corner_then_goes_onto_the_branch() {
        // Corner 0.15 m ahead (> min_lookahead 0.08): the goal is the corner itself.
        let mut f = GroundFollower::new(FollowerConfig::default());
        f.observe(&obs(1.0, corner_at_px(0.15)), &cam(), Euler::default(), None);
        let k = f.command(1.0, 0.0, 0.0).unwrap();
        let g = k.lookahead_point_m;
        assert!((g[0] - 0.15).abs() < 0.01 && g[1].abs() < 0.01, "{k:?}");
        // Corner 0.05 m ahead: the goal is min_lookahead - 0.05 = 0.03 m along the branch.
        let mut f = GroundFollower::new(FollowerConfig::default());
        f.observe(&obs(1.0, corner_at_px(0.05)), &cam(), Euler::default(), None);
        let k = f.command(1.0, 0.0, 0.0).unwrap();
        let g = k.lookahead_point_m;
        assert!((g[0] - 0.05).abs() < 0.01 && (g[1] - 0.03).abs() < 0.01, "{k:?}");
        // the goal is 31 deg to starboard: turn there first, hardly any surge (turn in place)
        assert!(k.r > 100 && k.speed_wanted_mps < 0.01 && k.heading_error_rad.abs() < 0.02, "{k:?}");
    }

    #[test]
    fn passing_the_corner_advances_to_the_branch() {
        let mut f = GroundFollower::new(FollowerConfig::default());
        f.observe(&obs(0.0, corner_px()), &cam(), Euler::default(), None);
        // Turned onto the branch (yaw +90 deg): it now runs ahead, 0.15 m to port.
        let yawed = Euler::new(0.0, 0.0, std::f64::consts::FRAC_PI_2);
        assert_eq!(f.observe(&obs(0.3, line_px(0.0, -0.15)), &cam(), yawed, None), FrameUpdate::Advanced);
        let k = f.command(0.3, yawed.yaw_rad, 0.0).unwrap();
        assert!(k.heading_error_rad.abs() < 0.01 && (k.cross_track_m + 0.15).abs() < 0.005 && k.r < 0, "{k:?}");
    }

    #[test]
    fn latency_compensation_by_a_known_yaw_change() {
        // Captured at yaw 0: a line along x, 0.1 m to starboard. The vehicle has since turned
        // by 10 deg about its yaw centre, which moved the camera (0.046 m behind it) to port by
        // 0.046 sin(10 deg): the line now heads -10 deg and lies 0.1 + 0.046 sin(10 deg) away.
        let mut f = GroundFollower::new(FollowerConfig::default());
        assert!(f.command(10.0, 0.0, 0.0).is_none()); // dead reckoning starts; no estimate yet
        let line = GroundLine { heading_rad: 0.0, offset_m: 0.1 };
        f.est = Some(PathEstimate { t_capture_s: 10.0, yaw_capture_rad: 0.0, line, branch: None });
        let dpsi = 10f64.to_radians();
        let k = f.command(10.2, dpsi, 0.0).unwrap();
        assert!((k.heading_error_rad + dpsi).abs() < 1e-12, "{k:?}");
        let want = 0.1 + 0.046 * dpsi.sin();
        assert!((k.cross_track_m - want).abs() < 1e-12, "{} vs {want}", k.cross_track_m);
        // the same line seen without the turn: no change
        let mut g = with_line(0.0, 0.1, 10.0);
        let k0 = g.command(10.2, 0.0, 0.0).unwrap();
        assert!(k0.heading_error_rad.abs() < 1e-12 && (k0.cross_track_m - 0.1).abs() < 1e-12);
    }

    #[test]
    fn thrust_model_inverts() {
        for o in [30.0, 40.0, 55.0, 100.0, 250.0, 399.0, -33.0, -60.0, -300.0] {
            assert!((pwm_offset_us(thrust_n(o)) - o).abs() < 1e-9, "{o}");
        }
        assert_eq!(thrust_n(20.0), 0.0); // dead band
        assert_eq!(pwm_offset_us(0.0), 0.0);
        assert!((pwm_offset_us(1e-6) - 28.0).abs() < 0.01); // the smallest thrust: the band's edge
        assert_eq!(pwm_offset_us(100.0), 400.0); // saturated
    }

    #[test]
    fn integral_grows_and_is_clamped() {
        let cfg = FollowerConfig { cross_track_ki_per_s2: 0.2, integral_limit_mps: 0.02, ..FollowerConfig::default() };
        let mut f = GroundFollower::new(cfg);
        let line = GroundLine { heading_rad: 0.0, offset_m: 0.05 };
        f.est = Some(PathEstimate { t_capture_s: 0.0, yaw_capture_rad: 0.0, line, branch: None });
        f.command(0.0, 0.0, 0.0).unwrap();
        let mut i = Vec::new();
        for k in 1..400 {
            let t = k as f64 * 0.05;
            f.est.as_mut().unwrap().t_capture_s = t;
            f.history.clear(); // hold the vehicle still: the line stays 5 cm to starboard
            f.u_hat_mps = 0.0;
            f.command(t, 0.0, 0.0).unwrap();
            i.push(f.integral_m_s());
        }
        assert!((i[0] - 0.05 * 0.05).abs() < 1e-12 && (i[9] - 10.0 * 0.05 * 0.05).abs() < 1e-12, "{i:?}");
        assert!((i.last().unwrap() - 0.1).abs() < 1e-12, "bound 0.02 / 0.2 = 0.1 m s: {i:?}");
    }

    /// A toy closed loop: a kinematic vehicle (the follower's own speed model, yaw at the
    /// wanted rate) in a constant current across a straight line along north at e = 0,
    /// frames rendered at 3.6 Hz with 0.275 s latency. Returns (current estimate, |e| at the end, max |e| in the last 20 s).
    fn toy_mission(current_ned_mps: [f64; 2], cfg: FollowerConfig) -> ([f64; 2], f64, f64) {
        let mut f = GroundFollower::new(cfg);
        let (mut p, mut psi) = ([0.0f64, 0.03f64], 0.0f64);
        let mut pending: Vec<(f64, LineObservation, Euler)> = Vec::new();
        let (dt, mut next_frame, mut rate, mut worst) = (0.05, 0.0, 0.0, 0.0f64);
        let cam_e = |p: [f64; 2], psi: f64| p[1] + cfg.camera_x_m * psi.sin();
        for k in 0..1600 {
            let t = k as f64 * dt;
            if t + 1e-9 >= next_frame {
                next_frame += 1.0 / 3.6;
                let px = line_at(-psi, -cam_e(p, psi), Euler::default(), 1.0);
                pending.push((t + 0.275, obs(t, px), Euler::new(0.0, 0.0, psi)));
            }
            while pending.first().is_some_and(|o| o.0 <= t + 1e-9) {
                let (_, o, att) = pending.remove(0);
                f.observe(&o, &cam(), att, None);
            }
            let Some(k) = f.command(t, psi, rate) else { continue };
            rate = (cfg.yaw_rate_per_rad * k.heading_wanted_rad).clamp(-cfg.max_yaw_rate_rps, cfg.max_yaw_rate_rps);
            let u = f.speed_model_mps();
            p = add(p, scale(add(scale([psi.cos(), psi.sin()], u), current_ned_mps), dt));
            psi += rate * dt;
            if t > 60.0 {
                worst = worst.max(cam_e(p, psi).abs());
            }
        }
        (f.current_ned_mps(), cam_e(p, psi).abs(), worst)
    }

    #[test]
    fn observer_converges_on_a_constant_cross_current() {
        let c = [0.0, 0.05];
        let (est, e_end, worst) = toy_mission(c, FollowerConfig::default());
        assert!((est[0] - c[0]).abs() < 0.01 && (est[1] - c[1]).abs() < 0.005, "estimate {est:?}");
        assert!(e_end < 0.01 && worst < 0.02, "end {e_end}, worst {worst}");
        // without the observer the follower still holds the line, but only by pointing its
        // pure pursuit off the line: a standing offset
        let off = FollowerConfig { observer_gain: 0.0, ..FollowerConfig::default() };
        let (est0, e0, _) = toy_mission(c, off);
        assert_eq!(est0, [0.0, 0.0]);
        assert!(e0 > 2.0 * e_end.max(0.005), "without {e0}, with {e_end}");
    }

    #[test]
    fn smoothing_blends_and_rejects_a_single_outlier_frame() {
        let mut f = GroundFollower::new(FollowerConfig::default());
        let (c, lvl) = (cam(), Euler::default());
        assert_eq!(f.observe(&obs(0.0, line_px(0.0, 0.0)), &c, lvl, None), FrameUpdate::Reset);
        assert_eq!(f.observe(&obs(0.3, line_px(0.0, 0.05)), &c, lvl, None), FrameUpdate::Accepted);
        assert!((f.estimate().unwrap().line.offset_m - 0.03).abs() < 0.003, "{:?}", f.estimate());
        assert_eq!(f.observe(&obs(0.6, line_px(1.0, 0.2)), &c, lvl, None), FrameUpdate::Rejected);
        assert!(f.estimate().unwrap().line.heading_rad.abs() < 0.01);
        assert_eq!(f.observe(&obs(0.9, line_px(0.0, 0.03)), &c, lvl, None), FrameUpdate::Accepted);
        // A line that really moved is taken on the third disagreeing frame in a row.
        assert_eq!(f.observe(&obs(1.2, line_px(1.0, 0.2)), &c, lvl, None), FrameUpdate::Rejected);
        assert_eq!(f.observe(&obs(1.5, line_px(1.0, 0.2)), &c, lvl, None), FrameUpdate::Rejected);
        assert_eq!(f.observe(&obs(1.8, line_px(1.0, 0.2)), &c, lvl, None), FrameUpdate::Reset);
        assert!((f.estimate().unwrap().line.heading_rad - 1.0).abs() < 0.01);
    }

    #[test]
    fn timeout_gives_none() {
        let mut f = GroundFollower::new(FollowerConfig::default());
        assert!(f.command(0.0, 0.0, 0.0).is_none());
        f.observe(&obs(0.0, line_px(0.0, 0.0)), &cam(), Euler::default(), None);
        assert!(f.command(1.4, 0.0, 0.0).is_some());
        assert!(f.command(1.6, 0.0, 0.0).is_none());
        assert_eq!(f.observe(&obs(2.0, vec![]), &cam(), Euler::default(), None), FrameUpdate::NoLine);
    }

    #[test]
    fn config_defaults_and_unknown_fields() {
        let c: FollowerConfig = serde_json::from_str("{\"lookahead_m\": 0.5}").unwrap();
        assert_eq!(c, FollowerConfig { lookahead_m: 0.5, ..FollowerConfig::default() });
        assert!(serde_json::from_str::<FollowerConfig>("{\"lookahed_m\": 0.5}").is_err());
    }
}
