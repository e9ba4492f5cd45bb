//! Ground projection and the line fit (steps 1 and 2 of the follower's design): mask pixels
//! to floor points, and the incoming line and the branch ahead fitted to them.

use super::vec2::{add, dot, rot, scale, sub};
use super::FollowerConfig;
use cavepi_core::frames::{wrap_pi, Euler, Pinhole};
use serde::{Deserialize, Serialize};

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
    pub(super) fn matches(&self, o: &GroundLine, c: &FollowerConfig) -> bool {
        wrap_pi(self.heading_rad - o.heading_rad).abs() <= c.gate_heading_rad
            && (self.offset_m - o.offset_m).abs() <= c.gate_offset_m
    }
    /// Where two lines cross; `None` when (nearly) parallel.
    pub(super) fn cross(&self, o: &GroundLine) -> Option<[f64; 2]> {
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
    pub(super) fn propagated(&self, yaw_rad: f64, disp_ned_m: [f64; 2]) -> Self {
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

/// Fits the incoming line and the branch ahead (see the follower's module docs), directed.
pub(super) fn fit_path(pts: &[[f64; 2]], c: &FollowerConfig, prior: Option<&PathEstimate>) -> Option<Fit> {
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ground_projection_matches_hand_geometry() {
        let c = Pinhole::from_hfov(640, 480, 1.396);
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
}
