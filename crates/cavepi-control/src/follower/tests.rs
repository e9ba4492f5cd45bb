//! The follower end to end: frames rendered from floor geometry through `observe` and `command`.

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
    LineObservation { t_capture_s: t, t_s: t, width_px: 640, height_px: 480, contours, regions, mask_samples_px: px }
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
