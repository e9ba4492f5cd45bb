//! A ground-plane line follower: pure pursuit on the guide line as seen on the floor, an alternative to the paper's PD
//! on the image angle psi (facts sections 5, 6 and 9).
//!
//! # Design
//!
//! 1. **Ground projection** ([`ground_point`]). Every mask sample (u, v) of a [`LineObservation`] becomes the floor
//!    point where its ray meets the plane. The ray in the optical frame (= body FRD) is `d_c = ((u - cx)/fx, (v -
//!    cy)/fy, 1)`; levelled with the roll and pitch at capture, `d_g = Ry(pitch) Rx(roll) d_c`; the floor point is `(h
//!    / d_g.z) d_g`. The ground frame G has its origin on the floor below the camera, x forward along the heading at
//!    capture, y starboard. The camera height is `h = (sonar_range + camera_above_sonar) cos(roll) cos(pitch)` (the
//!    sonar and camera lie on the body z axis; a flat floor), or [`FollowerConfig::fallback_camera_height_m`].
//! 2. **Fit** (points within `fit_radius_m`). A deterministic RANSAC (all pairs of up to 40 evenly spaced points,
//!    truncated-quadratic score, then two total-least-squares refits on the inliers) gives the dominant line; a second
//!    RANSAC on the rest gives a second branch. The two form a corner when they cross at >= `min_corner_angle_rad` and
//!    the crossing C lies within `corner_gap_m` of both inlier sets. The branch whose far end (its inlier farthest from
//!    C) lies more ahead (larger x) is the branch ahead: the path is "incoming line up to C, then the branch ahead". A
//!    lone line is directed to agree with the previous estimate (else forward, x > 0).
//! 3. **Smoothing and gating** ([`FollowerConfig::smoothing`]). The previous estimate is propagated to the new capture
//!    (step 4) and compared with the new incoming line: within `gate_heading_rad` and `gate_offset_m` it is blended
//!    exponentially (`q <- q + smoothing (q_new - q)` for heading and offset); matching the previous branch ahead, the
//!    vehicle has passed the corner and the new fit replaces the estimate; else the frame is rejected, up to
//!    `max_rejected_frames` in a row, after which the new fit is taken (the line really moved). The branch ahead is
//!    taken from the latest frame.
//! 4. **Latency compensation**. A line (heading `a`, offset `o`) captured at yaw `psi_c` is seen at yaw `psi` with
//!    heading `a - dpsi`, `dpsi = wrap(psi - psi_c)`, and offset `o - n . t`, `n = (-sin a, cos a)`, where `t = s (cos
//!    dpsi/2, sin dpsi/2)` is the displacement, `s = speed_per_x_mps * x_last * (t - t_c)` (currents are not known).
//! 5. **Pure pursuit** ([`GroundFollower::command`]). The vehicle (origin) is projected on the path; the goal is
//!    `lookahead_m` further along it (onto the branch ahead when the corner comes first). With the goal `(g_x, g_y)` at
//!    distance `l`, the arc through it tangent to the heading has curvature `kappa = 2 g_y / l^2` (`2 sign(g_y) / l`
//!    when the goal is behind). `r = yaw_gain_r_m kappa + cross_track_ki * integral(e dt)`, clipped to `+/- max_r`;
//!    near a straight line `kappa ~ 2 psi_e / L + 2 e / L^2`, a PD law on the cross-track error `e` with the heading
//!    error as its rate. The integral lets the vehicle, which has no sway thruster, crab into a steady cross-current
//!    with `e -> 0`; it is frozen while cornering, beyond `integral_max_heading_error_rad`, or when the command
//!    saturates in its direction, and reset when the path advances past a corner. Surge: `x = cruise_x - (cruise_x -
//!    min_x) min(1, max((psi_e/slow_heading)^2, (kappa/slow_curvature)^2))`.
//!
//! Signs: `r > 0` yaws to starboard; `cross_track_m > 0` and `heading_error_rad > 0` when the line lies / heads to
//! starboard of the vehicle, so positive errors give `r > 0`.
//!
//! # Limitations
//! * Flat, level floor under the whole view; a slope biases distances by its angle.
//! * The reference point is the camera's nadir, not the body origin or the yaw centre.
//! * At most one corner in view; a T junction or a distractor crossing the line is taken as the dominant line only, and
//!   a false branch ahead in one frame is not gated.
//! * The displacement model ignores currents and sway drift; the yaw gain folds in the unknown yaw rate per r unit and
//!   the speed, so it needs tuning in the twin.
//! * The camera intrinsics must match the image the mask samples come from.

use cavepi_core::frames::{wrap_pi, Euler, Pinhole};
use cavepi_core::messages::LineObservation;
use serde::{Deserialize, Serialize};

/// Follower settings; every field has a default (serde `default`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FollowerConfig {
    /// Pure-pursuit lookahead along the line from the vehicle's projection, m. Default 0.35.
    pub lookahead_m: f64,
    /// Surge on a straight line, stick units (the paper's 190, for comparable laps). Default 190.
    pub cruise_x: i16,
    /// Surge in the sharpest turns, stick units. Default 60.
    pub min_x: i16,
    /// |Heading error| at which surge is down to `min_x`, rad (quadratic ramp). Default 0.8.
    pub slow_heading_rad: f64,
    /// |Curvature| at which surge is down to `min_x`, 1/m (quadratic ramp). Default 4.
    pub slow_curvature_inv_m: f64,
    /// Yaw command per unit of pursuit curvature, r units per (1/m) = r m. Default 40.
    pub yaw_gain_r_m: f64,
    /// Yaw command clip |r|, stick units (the paper's 200). Default 200.
    pub max_r: f64,
    /// Integral gain on the cross-track error, r units per (m s). Default 40.
    pub cross_track_ki: f64,
    /// Bound on the integral term |ki I|, r units. Default 80.
    pub integral_limit_r: f64,
    /// Integrate only while |heading error| is below this, rad. Default 0.5.
    pub integral_max_heading_error_rad: f64,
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
    /// Forward speed per surge unit for the displacement model, m/s per x unit (0: rotation
    /// only). Default 2.5e-4 (the paper's 6 m lap in about 2 min at x = 190).
    pub speed_per_x_mps: f64,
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
            cruise_x: 190,
            min_x: 60,
            slow_heading_rad: 0.8,
            slow_curvature_inv_m: 4.0,
            yaw_gain_r_m: 40.0,
            max_r: 200.0,
            cross_track_ki: 40.0,
            integral_limit_r: 80.0,
            integral_max_heading_error_rad: 0.5,
            smoothing: 0.6,
            gate_heading_rad: 0.5,
            gate_offset_m: 0.15,
            max_rejected_frames: 2,
            timeout_s: 1.5,
            speed_per_x_mps: 2.5e-4,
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
    fn propagated(&self, t_s: f64, yaw_rad: f64, speed_mps: f64) -> Self {
        let dpsi = wrap_pi(yaw_rad - self.yaw_capture_rad);
        let s = speed_mps * (t_s - self.t_capture_s).max(0.0);
        let t = [s * (0.5 * dpsi).cos(), s * (0.5 * dpsi).sin()];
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
    last_x: i16,
}

impl GroundFollower {
    /// A follower with no estimate.
    pub fn new(cfg: FollowerConfig) -> Self {
        Self { cfg, est: None, rejected: 0, integral_m_s: 0.0, last_t_s: None, last_x: 0 }
    }

    /// The current path estimate, in the ground frame of its capture.
    pub fn estimate(&self) -> Option<&PathEstimate> {
        self.est.as_ref()
    }

    /// The cross-track integral, m s.
    pub fn integral_m_s(&self) -> f64 {
        self.integral_m_s
    }

    /// Forgets the estimate and the integral.
    pub fn reset(&mut self) {
        *self = Self::new(self.cfg);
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
            .map(|e| e.propagated(t, yaw, c.speed_per_x_mps * self.last_x as f64));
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

    /// The command at time `t_s` (s) and current yaw `yaw_now_rad` (rad); `None` without an
    /// estimate captured within `timeout_s`. Call it at the command rate (e.g. 20 Hz): the
    /// cross-track integral uses the time between calls.
    pub fn command(&mut self, t_s: f64, yaw_now_rad: f64) -> Option<FollowerCommand> {
        let c = self.cfg;
        let dt = self.last_t_s.map_or(0.0, |t0| (t_s - t0).clamp(0.0, 0.5));
        self.last_t_s = Some(t_s);
        let est = self.est.filter(|e| (t_s - e.t_capture_s) <= c.timeout_s)?;
        let e = est.propagated(t_s, yaw_now_rad, c.speed_per_x_mps * self.last_x as f64);
        let (a, l) = (e.line, c.lookahead_m);
        // Path parameter sigma: <= 0 on the line up to the corner C, >= 0 on the branch.
        let (active, goal, cornering) = match e.branch.and_then(|b| a.cross(&b).map(|k| (b, k))) {
            None => (a, add(scale(a.normal(), a.offset_m), scale(a.dir(), l)), false),
            Some((b, k)) => {
                let s1 = (-dot(a.dir(), k)).min(0.0);
                let s2 = (-dot(b.dir(), k)).max(0.0);
                let (p1, p2) = (add(k, scale(a.dir(), s1)), add(k, scale(b.dir(), s2)));
                let on_branch = dot(p2, p2) <= dot(p1, p1);
                let sg = if on_branch { s2 } else { s1 } + l;
                let goal = if sg <= 0.0 { add(k, scale(a.dir(), sg)) } else { add(k, scale(b.dir(), sg)) };
                (if on_branch { b } else { a }, goal, !on_branch && sg > 0.0)
            }
        };
        let d2 = dot(goal, goal).max(1e-9);
        let kappa = if goal[0] >= 0.0 { 2.0 * goal[1] / d2 } else { 2.0 * goal[1].signum() / d2.sqrt() };
        let (cross_track_m, heading_error_rad) = (active.offset_m, active.heading_rad);
        let (xt, he) = (cross_track_m, heading_error_rad);
        let r_p = c.yaw_gain_r_m * kappa;
        let i_bound = if c.cross_track_ki == 0.0 { 0.0 } else { (c.integral_limit_r / c.cross_track_ki).abs() };
        let r_try = r_p + c.cross_track_ki * self.integral_m_s;
        let winding = r_try.abs() >= c.max_r && r_try * xt > 0.0;
        if !cornering && he.abs() < c.integral_max_heading_error_rad && !winding {
            self.integral_m_s = (self.integral_m_s + xt * dt).clamp(-i_bound, i_bound);
        }
        let r = (r_p + c.cross_track_ki * self.integral_m_s).clamp(-c.max_r, c.max_r).round() as i16;
        let u = ((he / c.slow_heading_rad).powi(2)).max((kappa / c.slow_curvature_inv_m).powi(2)).min(1.0);
        let x = (c.cruise_x as f64 - (c.cruise_x as f64 - c.min_x as f64) * u).round() as i16;
        self.last_x = x;
        Some(FollowerCommand {
            x,
            r,
            cross_track_m,
            heading_error_rad,
            lookahead_point_m: goal,
            curvature_inv_m: kappa,
        })
    }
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
                let (inc_far, ahead_far) = if f1[0] >= f2[0] { (f2, f1) } else { (f1, f2) };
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
        let mut f = GroundFollower::new(FollowerConfig { speed_per_x_mps: 0.0, ..FollowerConfig::default() });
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

    #[test]
    fn lookahead_goes_onto_the_branch_ahead_at_a_corner() {
        let mut f = GroundFollower::new(FollowerConfig::default());
        f.observe(&obs(1.0, corner_px()), &cam(), Euler::default(), None);
        let k = f.command(1.0, 0.0).unwrap();
        // Foot (0, 0), 0.15 m to the corner, 0.2 m more along the branch to starboard.
        let g = k.lookahead_point_m;
        assert!((g[0] - 0.15).abs() < 0.01 && (g[1] - 0.2).abs() < 0.01, "{k:?}");
        assert!(k.r > 100 && k.x < 190 && k.heading_error_rad.abs() < 0.02, "{k:?}");
    }

    #[test]
    fn passing_the_corner_advances_to_the_branch() {
        let mut f = GroundFollower::new(FollowerConfig::default());
        f.observe(&obs(0.0, corner_px()), &cam(), Euler::default(), None);
        // Turned onto the branch (yaw +90 deg): it now runs ahead, 0.15 m to port.
        let yawed = Euler::new(0.0, 0.0, std::f64::consts::FRAC_PI_2);
        assert_eq!(f.observe(&obs(0.3, line_px(0.0, -0.15)), &cam(), yawed, None), FrameUpdate::Advanced);
        let k = f.command(0.3, yawed.yaw_rad).unwrap();
        assert!(k.heading_error_rad.abs() < 0.01 && (k.cross_track_m + 0.15).abs() < 0.005 && k.r < 0, "{k:?}");
    }

    #[test]
    fn pure_pursuit_curvature_and_sign() {
        for o in [0.1, -0.1] {
            let mut f = with_line(0.0, o, 0.0);
            let k = f.command(0.1, 0.0).unwrap();
            let kappa = 2.0 * o / (0.35f64.powi(2) + o * o);
            assert!((k.curvature_inv_m - kappa).abs() < 1e-12, "{k:?}");
            assert!((k.lookahead_point_m[0] - 0.35).abs() < 1e-12 && (k.lookahead_point_m[1] - o).abs() < 1e-12);
            assert_eq!(k.r, (40.0 * kappa).round() as i16);
            assert_eq!(k.r.signum(), o.signum() as i16);
            assert!((k.cross_track_m - o).abs() < 1e-12);
        }
    }

    #[test]
    fn latency_compensation_rotates_the_line() {
        let mut f = with_line(0.0, 0.0, 10.0);
        let k = f.command(10.2, 10f64.to_radians()).unwrap();
        assert!((k.heading_error_rad + 10f64.to_radians()).abs() < 1e-12, "{k:?}");
        assert!(k.r < 0);
    }

    #[test]
    fn integral_grows_and_is_clamped() {
        let mut f = with_line(0.0, 0.05, 0.0);
        let mut rs = Vec::new();
        for i in 0..1000 {
            let t = i as f64 * 0.05;
            f.est.as_mut().unwrap().t_capture_s = t;
            rs.push(f.command(t, 0.0).unwrap().r);
        }
        assert!(rs[20] > rs[0] && rs[40] > rs[20], "{rs:?}");
        let kappa: f64 = 0.1 / (0.1225 + 0.0025);
        assert_eq!(*rs.last().unwrap(), (40.0 * kappa + 80.0).round() as i16);
        assert!((f.integral_m_s() - 2.0).abs() < 1e-12);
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
        assert!(f.command(0.0, 0.0).is_none());
        f.observe(&obs(0.0, line_px(0.0, 0.0)), &cam(), Euler::default(), None);
        assert!(f.command(1.4, 0.0).is_some());
        assert!(f.command(1.6, 0.0).is_none());
        assert_eq!(f.observe(&obs(2.0, vec![]), &cam(), Euler::default(), None), FrameUpdate::NoLine);
    }

    #[test]
    fn config_defaults_and_unknown_fields() {
        let c: FollowerConfig = serde_json::from_str("{\"lookahead_m\": 0.5}").unwrap();
        assert_eq!(c, FollowerConfig { lookahead_m: 0.5, ..FollowerConfig::default() });
        assert!(serde_json::from_str::<FollowerConfig>("{\"lookahed_m\": 0.5}").is_err());
    }
}
