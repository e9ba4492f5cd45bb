//! The paper's tracking-error estimator (facts section 7), as pure functions.
//!
//! The paper measures the tracking error `delta` (m) on the robot itself, from one down
//! camera pixel, the IMU attitude and the downward sonar range:
//!
//! ```text
//!   P    = (u, v, 1)                        pixel of the contour point closest to the image centre
//!   C_P  = lambda K^-1 P                    the point in the current camera frame {C}
//!   R_CS = (R_GN)^-1 R_GC                   {C} -> axes of {N}, the camera frame at the start
//!   S_P  = R_CS C_P + t_CS = lambda (a, b, c)
//!   S_d  = R_CS(3,3) d                      the sonar range d projected on the down axis of {N}
//!   lambda = S_d / c
//!   N_P  = S_P - t_CS,   delta = y coordinate of N_P
//! ```
//!
//! # Frames
//!
//! * {C}: the down camera's optical frame now; it coincides with the body FRD frame
//!   (`cavepi_core::frames`), so `R_GC = attitude_now.rot_body_to_ned()`.
//! * {N}: the camera frame at the start of the run (`R_GN = attitude_initial.rot_body_to_ned()`):
//!   front axis along the line, down axis normal to the line's plane. `N_P` is expressed in
//!   the axes of {N} but measured from the camera's *current* optical centre, so `delta` is a
//!   distance from the camera now (this is what `N_P = S_P - t_CS` gives).
//! * {S}: the axes of {N} placed at the sonar.
//!
//! # The reading implemented
//!
//! `S_P = R_CS C_P + t_CS = lambda (a, b, c)` cannot hold literally for a non-zero `t_CS`
//! (the translation does not scale with `lambda`). This module reads it as:
//!
//! * `(a, b, c) = R_CS K^-1 P`: the pixel's ray in the axes of {N}, scaled so that its
//!   component along the camera's own optical axis is 1 (so `lambda` is the point's depth
//!   in {C}, metres);
//! * `lambda` is fixed by requiring that the point seen *from the sonar* lies at the
//!   sonar's projected range: the down component of `S_P` equals `S_d`. With `t_cs_m` the
//!   position of the sonar relative to the camera, in {C} (metres), the point relative to the
//!   sonar is `S_P = lambda (a, b, c) - R_CS t_cs_m` (the paper's `+ t_CS` is the camera seen
//!   from the sonar, `-R_CS t_cs_m`), hence
//!   `lambda = (S_d + (R_CS t_cs_m)_z) / c`: the camera's height over the floor
//!   along the down axis of {N} (sonar height plus the sonar's drop below the camera),
//!   divided by the ray's down component;
//! * `N_P = S_P + R_CS t_cs_m = lambda (a, b, c)`, `delta = N_P.y`.
//!
//! With `t_cs_m = 0` this is the paper's `lambda = S_d / c` to the letter; the reading that
//! drops the translation altogether (`lambda = S_d / c` with the twin's `t_CS`) is kept as
//! [`paper_tracking_error_literal_m`] for comparison: it scales `delta` by
//! `S_d / (S_d + (R_CS t_cs_m)_z)`, about 0.87 at the lab's 1 m sonar range.
//!
//! # Where it is exact and where it is not
//!
//! * Exact (to rounding) whenever the floor carrying the line is a plane normal to the down
//!   axis of {N} and the sonar beam (body +z from the sonar) hits that same plane, for any
//!   current roll and pitch: `S_d` is then the sonar's exact height over the floor, and
//!   adding the sonar's drop below the camera gives the camera's exact height. This includes
//!   a level camera over a flat floor, and a pitched or rolled one when the start was level.
//! * Not exact when the sonar hits a different surface from the line: a slope (the sonar,
//!   0.046 m ahead of the camera and on a beam tilted by roll/pitch, hits the floor at a
//!   different height from the line point), a line lying on a rock or root above the floor
//!   the sonar sees (the estimate is scaled by the ratio of the two heights), or a start
//!   attitude that was not level with the floor ({N}'s down axis is then not normal to it).
//! * Heading: {N} is the *initial* camera frame, whose front axis was along the line. Once
//!   the robot has turned a corner, the y axis of {N} is no longer across the line: after a
//!   90 deg turn `delta` is the along-track coordinate of the point, and for the contour
//!   point closest to the image centre of a line that runs along the robot's heading it is
//!   about zero whatever the true cross-track error. This is a limitation of the paper's
//!   estimator, kept here on purpose.
//!
//! Pixels use `cavepi_core::frames`' convention: continuous coordinates with the origin at the
//! top-left pixel's corner, so the contour point at integer pixel index `(i, j)` is passed as
//! `(i + 0.5, j + 0.5)`.

use cavepi_core::frames::{Euler, Mat3, Pinhole, Vec3};

/// Everything the paper's estimator reads for one sample.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EstimatorInput {
    /// The contour point's pixel coordinates `(u, v)`, px, continuous with the origin at the
    /// top-left pixel's corner (pixel index `(i, j)` has its centre at `(i + 0.5, j + 0.5)`).
    pub pixel_px: [f64; 2],
    /// The down camera's intrinsics (`K`), px.
    pub camera: Pinhole,
    /// The IMU attitude at the start of the run, rad; defines {N}.
    pub attitude_initial: Euler,
    /// The IMU attitude now, rad; defines {C}.
    pub attitude_now: Euler,
    /// The downward sonar's range along body +z from the sonar, m.
    pub sonar_range_m: f64,
    /// Translation from the camera to the sonar (the sonar's position minus the camera's),
    /// expressed in the camera frame {C} = FRD, m. The twin: camera at (-0.046, 0, -0.069),
    /// sonar at (0, 0, 0.08), so (0.046, 0, 0.149).
    pub t_cs_m: [f64; 3],
}

/// The twin's camera-to-sonar translation in the camera (FRD) frame, m.
pub const TWIN_T_CS_M: [f64; 3] = [0.046, 0.0, 0.149];

/// The quantities shared by both readings, or `None` for invalid input.
struct Parts {
    /// `(a, b, c) = R_CS K^-1 P`, the ray in the axes of {N} (unitless, z-in-{C} = 1).
    abc: Vec3,
    /// `S_d = R_CS(3,3) d`, m.
    s_d: f64,
    /// `(R_CS t_cs)_z`, the sonar's drop below the camera along {N}'s down axis, m.
    t_down: f64,
}

fn parts(inp: &EstimatorInput) -> Option<Parts> {
    let cam = &inp.camera;
    let scalars = [
        inp.pixel_px[0],
        inp.pixel_px[1],
        cam.fx_px,
        cam.fy_px,
        cam.cx_px,
        cam.cy_px,
        inp.attitude_initial.roll_rad,
        inp.attitude_initial.pitch_rad,
        inp.attitude_initial.yaw_rad,
        inp.attitude_now.roll_rad,
        inp.attitude_now.pitch_rad,
        inp.attitude_now.yaw_rad,
        inp.sonar_range_m,
        inp.t_cs_m[0],
        inp.t_cs_m[1],
        inp.t_cs_m[2],
    ];
    if scalars.iter().any(|x| !x.is_finite()) || inp.sonar_range_m <= 0.0 {
        return None;
    }
    let r_gn: Mat3 = inp.attitude_initial.rot_body_to_ned();
    let r_gc: Mat3 = inp.attitude_now.rot_body_to_ned();
    // R_GN is a rotation, so its inverse is its transpose.
    let r_cs = r_gn.transpose() * r_gc;
    let k_inv_p = cam.ray(inp.pixel_px[0], inp.pixel_px[1]);
    let abc = r_cs * k_inv_p;
    if !abc.iter().all(|x| x.is_finite()) || abc.z <= 0.0 {
        return None;
    }
    let s_d = r_cs[(2, 2)] * inp.sonar_range_m;
    let t_down = (r_cs * Vec3::new(inp.t_cs_m[0], inp.t_cs_m[1], inp.t_cs_m[2])).z;
    Some(Parts { abc, s_d, t_down })
}

fn delta_from(abc: &Vec3, lambda: f64) -> Option<f64> {
    // lambda is the point's depth in {C}; a non-positive one puts the point behind the lens.
    if lambda.is_nan() || lambda <= 0.0 {
        return None;
    }
    let n_p = abc * lambda;
    n_p.y.is_finite().then_some(n_p.y)
}

/// The paper's tracking error `delta`, m: the y coordinate, in the axes of the initial camera
/// frame {N}, of the contour point relative to the camera's current optical centre (positive
/// when the point lies to starboard of {N}'s front axis).
///
/// Implements the reading in the module docs: `(a, b, c) = R_CS K^-1 P`,
/// `lambda = (R_CS(3,3) d + (R_CS t_CS)_z) / c`, `N_P = lambda (a, b, c)`. It is exact for a
/// line on a floor plane normal to {N}'s down axis that the sonar also sees, at any current
/// roll and pitch; see the module docs for where it is not.
///
/// `None` for any non-finite input, a sonar range `<= 0` m, `c <= 0` (the ray does not
/// point down in {N}), or `lambda <= 0` m (the projected geometry puts the floor above the
/// camera).
pub fn paper_tracking_error_m(inp: &EstimatorInput) -> Option<f64> {
    let p = parts(inp)?;
    delta_from(&p.abc, (p.s_d + p.t_down) / p.abc.z)
}

/// The paper's equations with the translation dropped when solving for `lambda`, m:
/// `lambda = R_CS(3,3) d / c` exactly as printed, `N_P = lambda (a, b, c)`, `delta = N_P.y`.
///
/// Equal to [`paper_tracking_error_m`] when the sonar sits level with the camera along {N}'s
/// down axis; otherwise it treats the sonar's height as the camera's and scales `delta` by
/// `S_d / (S_d + (R_CS t_CS)_z)` (with the twin's 0.149 m drop and a 1 m range, 0.87).
/// Kept only for comparison. Same `None` cases as [`paper_tracking_error_m`].
pub fn paper_tracking_error_literal_m(inp: &EstimatorInput) -> Option<f64> {
    let p = parts(inp)?;
    delta_from(&p.abc, p.s_d / p.abc.z)
}

/// The contour point closest (Euclidean distance, px) to the image centre, the principal
/// point `(cx, cy)` of `camera`, px; ties go to the first such point. Points are continuous
/// pixel coordinates (px, origin at the top-left pixel's corner: pass pixel index `(i, j)` as
/// `(i + 0.5, j + 0.5)`). `None` for an empty slice or when no point is finite.
pub fn closest_point_to_centre(points_px: &[[f64; 2]], camera: &Pinhole) -> Option<[f64; 2]> {
    let mut best: Option<([f64; 2], f64)> = None;
    for p in points_px {
        let d2 = (p[0] - camera.cx_px).powi(2) + (p[1] - camera.cy_px).powi(2);
        if !d2.is_finite() {
            continue;
        }
        if best.is_none_or(|(_, b)| d2 < b) {
            best = Some((*p, d2));
        }
    }
    best.map(|(p, _)| p)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cam() -> Pinhole {
        Pinhole::from_hfov(640, 480, 1.396)
    }

    /// A scene built from geometry alone: the floor is the horizontal (NED) plane `h` metres
    /// below the camera's current optical centre; `p_ned` is the line point relative to the
    /// camera in NED, `t_cs` the sonar's offset from the camera in the body frame.
    /// Returns the estimator's input (pixel by projection, range by ray-plane intersection).
    fn scene(h: f64, initial: Euler, now: Euler, p_ned: Vec3, t_cs: [f64; 3]) -> EstimatorInput {
        let r_gc = now.rot_body_to_ned();
        // the point in the current camera frame, then its pixel
        let p_c = r_gc.transpose() * p_ned;
        let (u, v) = cam().project(&p_c).expect("point in front of the lens");
        // the sonar: at camera + R_GC t_cs (NED), beam along body +z
        let t = Vec3::new(t_cs[0], t_cs[1], t_cs[2]);
        let sonar_down = (r_gc * t).z;
        let beam_down = (r_gc * Vec3::z()).z;
        assert!(beam_down > 0.0);
        let range = (h - sonar_down) / beam_down;
        assert!(range > 0.0);
        EstimatorInput {
            pixel_px: [u, v],
            camera: cam(),
            attitude_initial: initial,
            attitude_now: now,
            sonar_range_m: range,
            t_cs_m: t_cs,
        }
    }

    /// The line point at `(x0, y0)` in the horizontal axes of a level initial frame of yaw
    /// `psi0`, on the floor `h` below the camera, in NED.
    fn point_in_n(psi0: f64, x0: f64, y0: f64, h: f64) -> Vec3 {
        Euler::new(0.0, 0.0, psi0).rot_body_to_ned() * Vec3::new(x0, y0, h)
    }

    const OFFSETS: [(f64, f64); 6] = [(0.0, 0.0), (0.0, 0.15), (0.0, -0.3), (0.1, 0.2), (-0.2, -0.05), (0.05, 0.4)];

    #[test]
    fn level_initial_equals_now_exact() {
        for &psi0 in &[0.0, 0.7, -2.0] {
            let att = Euler::new(0.0, 0.0, psi0);
            for &h in &[0.5, 1.15, 2.0] {
                for &(x0, y0) in &OFFSETS {
                    let p = point_in_n(psi0, x0, y0, h);
                    let a = scene(h, att, att, p, [0.0; 3]);
                    let d = paper_tracking_error_m(&a).unwrap();
                    assert!((d - y0).abs() < 1e-9, "t=0 h={h} y0={y0}: {d}");
                    assert_eq!(paper_tracking_error_literal_m(&a), Some(d));
                    let b = scene(h, att, att, p, TWIN_T_CS_M);
                    let d = paper_tracking_error_m(&b).unwrap();
                    assert!((d - y0).abs() < 1e-6, "twin t h={h} y0={y0}: {d}");
                }
            }
        }
    }

    #[test]
    fn literal_reading_is_biased_by_the_sonar_drop() {
        // Level, twin offsets: the literal lambda = S_d / c uses the sonar's height as the
        // camera's, scaling delta by d / (d + 0.149).
        let att = Euler::default();
        let h = 1.15;
        let a = scene(h, att, att, point_in_n(0.0, 0.0, 0.2, h), TWIN_T_CS_M);
        let d = a.sonar_range_m;
        assert!((d - (h - 0.149)).abs() < 1e-12);
        let lit = paper_tracking_error_literal_m(&a).unwrap();
        assert!((lit - 0.2 * d / h).abs() < 1e-9, "{lit}");
        assert!((lit - 0.2).abs() > 0.02);
    }

    #[test]
    fn pitched_and_rolled_10_deg_exact_on_flat_floor() {
        let ten = 10f64.to_radians();
        let psi0 = 0.4;
        let initial = Euler::new(0.0, 0.0, psi0);
        for now in [Euler::new(0.0, ten, psi0), Euler::new(ten, 0.0, psi0), Euler::new(-ten, -ten, psi0)] {
            for &h in &[0.6, 1.15] {
                for &(x0, y0) in &OFFSETS {
                    let p = point_in_n(psi0, x0, y0, h);
                    let a = scene(h, initial, now, p, [0.0; 3]);
                    let d = paper_tracking_error_m(&a).unwrap();
                    assert!((d - y0).abs() < 1e-9, "{now:?} t=0 y0={y0}: {d}");
                    let b = scene(h, initial, now, p, TWIN_T_CS_M);
                    let d = paper_tracking_error_m(&b).unwrap();
                    assert!((d - y0).abs() < 1e-9, "{now:?} twin y0={y0}: {d}");
                }
            }
        }
    }

    #[test]
    fn yaw_90_measures_the_along_track_coordinate() {
        // The line turned a corner: the robot now heads 90 deg to starboard of {N}'s front axis
        // and follows the new leg. A point at body (xb, yb) now is at (-yb, xb) in {N}, so delta
        // is xb, the along-track coordinate, not the cross-track error yb.
        let initial = Euler::new(0.0, 0.0, 0.3);
        let now = Euler::new(0.0, 0.0, 0.3 + std::f64::consts::FRAC_PI_2);
        let h = 1.15;
        let r_gc = now.rot_body_to_ned();
        for &(xb, yb) in &[(0.3, 0.2), (-0.1, -0.25), (0.0, 0.15)] {
            let a = scene(h, initial, now, r_gc * Vec3::new(xb, yb, h), TWIN_T_CS_M);
            let d = paper_tracking_error_m(&a).unwrap();
            assert!((d - xb).abs() < 1e-9, "xb={xb} yb={yb}: {d}");
        }
        // A line along the new heading at cross-track yb: the contour point closest to the
        // image centre is at xb = 0, so delta is 0 whatever yb is.
        let yb = 0.2;
        let pts: Vec<[f64; 2]> = (-5..=5)
            .map(|k| {
                let p_c = Vec3::new(0.05 * k as f64, yb, h);
                let (u, v) = cam().project(&p_c).unwrap();
                [u, v]
            })
            .collect();
        let p = closest_point_to_centre(&pts, &cam()).unwrap();
        let mut a = scene(h, initial, now, r_gc * Vec3::new(0.0, yb, h), TWIN_T_CS_M);
        a.pixel_px = p;
        let d = paper_tracking_error_m(&a).unwrap();
        assert!(d.abs() < 1e-9, "{d}");
    }

    #[test]
    fn line_above_the_floor_the_sonar_sees_is_scaled() {
        // Level; the line lies on a ledge r above the floor the sonar sees: delta = y0 h/(h-r).
        let att = Euler::default();
        let (h, r, y0) = (1.15, 0.2, 0.25);
        let mut a = scene(h, att, att, Vec3::new(0.0, y0, h - r), TWIN_T_CS_M);
        a.sonar_range_m = h - TWIN_T_CS_M[2];
        let d = paper_tracking_error_m(&a).unwrap();
        assert!((d - y0 * h / (h - r)).abs() < 1e-9, "{d}");
    }

    #[test]
    fn slope_along_track_error() {
        // Level camera, floor rising forward at angle alpha: z_floor(x) = h - x tan(alpha).
        // The sonar, tx = 0.046 ahead, sees height h - tx tan(alpha); a line point at x0 lies at
        // h - x0 tan(alpha); so delta = y0 (h - tx tan a) / (h - x0 tan a), exact at x0 = tx.
        let att = Euler::default();
        let (h, y0, ta) = (1.15, 0.2, 20f64.to_radians().tan());
        let [tx, _, tz] = TWIN_T_CS_M;
        for &x0 in &[0.0, tx, 0.2] {
            let mut a = scene(h, att, att, Vec3::new(x0, y0, h - x0 * ta), TWIN_T_CS_M);
            a.sonar_range_m = h - tx * ta - tz;
            let d = paper_tracking_error_m(&a).unwrap();
            let want = y0 * (h - tx * ta) / (h - x0 * ta);
            assert!((d - want).abs() < 1e-9, "x0={x0}: {d} vs {want}");
        }
    }

    #[test]
    fn none_cases() {
        let att = Euler::default();
        let good = scene(1.0, att, att, Vec3::new(0.0, 0.1, 1.0), TWIN_T_CS_M);
        assert!(paper_tracking_error_m(&good).is_some());
        let mut a = good;
        a.sonar_range_m = 0.0;
        assert_eq!(paper_tracking_error_m(&a), None);
        a.sonar_range_m = -1.0;
        assert_eq!(paper_tracking_error_m(&a), None);
        a.sonar_range_m = f64::NAN;
        assert_eq!(paper_tracking_error_m(&a), None);
        let mut a = good;
        a.pixel_px[0] = f64::INFINITY;
        assert_eq!(paper_tracking_error_m(&a), None);
        let mut a = good;
        a.attitude_now.pitch_rad = f64::NAN;
        assert_eq!(paper_tracking_error_m(&a), None);
        let mut a = good;
        a.t_cs_m[2] = f64::NAN;
        assert_eq!(paper_tracking_error_m(&a), None);
        let mut a = good;
        a.camera.fx_px = 0.0;
        assert_eq!(paper_tracking_error_m(&a), None);
        // c <= 0: upside down relative to {N} (rolled 180 deg), the ray points up in {N}
        let mut a = good;
        a.attitude_now.roll_rad = std::f64::consts::PI;
        assert_eq!(paper_tracking_error_m(&a), None);
        assert_eq!(paper_tracking_error_literal_m(&a), None);
        // c <= 0: pitched 60 deg, a pixel far to the front of the image
        let mut a = good;
        a.attitude_now.pitch_rad = 60f64.to_radians();
        a.pixel_px = [640.0, 240.0];
        assert_eq!(paper_tracking_error_m(&a), None);
        // lambda <= 0: a sonar 5 m above the camera with a 0.85 m range puts the floor above it
        let mut a = good;
        a.t_cs_m = [0.0, 0.0, -5.0];
        assert_eq!(paper_tracking_error_m(&a), None);
    }

    #[test]
    fn closest_point() {
        let c = cam(); // centre (320, 240)
        assert_eq!(closest_point_to_centre(&[], &c), None);
        let pts = [[10.5, 10.5], [330.5, 250.5], [310.0, 230.0], [320.5, 300.5], [f64::NAN, 240.0]];
        // (330.5, 250.5) and (310, 230) are 10.5*sqrt2 and 10*sqrt2 away
        assert_eq!(closest_point_to_centre(&pts, &c), Some([310.0, 230.0]));
        // ties: the first
        let ties = [[330.0, 240.0], [310.0, 240.0], [320.0, 250.0]];
        assert_eq!(closest_point_to_centre(&ties, &c), Some([330.0, 240.0]));
        assert_eq!(closest_point_to_centre(&[[f64::NAN, 0.0]], &c), None);
        assert_eq!(closest_point_to_centre(&[[1.0, 2.0]], &c), Some([1.0, 2.0]));
    }
}
