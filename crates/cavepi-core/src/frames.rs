//! Frames and rotations.
//!
//! ```text
//!   World: NED (north, east, down), metres.        Body: FRD (forward, right, down).
//!
//!          N (x)                                         x_b (forward, surge u)
//!          ^                                              ^
//!          |                                              |   thrusters: rear pair at
//!          |                                        ------+------   x = -0.0906 m
//!          +-----> E (y)                            |     |     |
//!         /                                         |     o-----+---> y_b (right, sway v)
//!        v D (z, positive with depth)               |  (z_b down, into the page)
//!
//!   Down camera optical frame (x right in the image, y down in the image, z out of the lens).
//!   The down camera looks straight down with image +u along body +x (the robot's forward
//!   direction is image +x, facts section 4), so the optical axes coincide with FRD:
//!       x_opt = x_b (forward),  y_opt = y_b (starboard),  z_opt = z_b (down).
//!
//!   Image pixels: u right (= forward), v down (= starboard), origin at the top-left pixel's
//!   corner; pixel (i, j) has its centre at (i + 0.5, j + 0.5).
//!
//!   Front camera optical frame: z_opt = x_b (forward), x_opt = y_b (right), y_opt = z_b (down).
//! ```
//!
//! Attitude is Fossen's zyx Euler angles `Theta = (phi, theta, psi)` (roll, pitch, yaw):
//! `R_nb = Rz(psi) Ry(theta) Rx(phi)` maps body-frame vectors into NED
//! (Fossen 2021, eq. 2.18). Yaw 0 points north, +90 deg east.

use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};

/// A 3-vector of `f64`.
pub type Vec3 = Vector3<f64>;
/// A 3x3 matrix of `f64`.
pub type Mat3 = Matrix3<f64>;

/// Roll, pitch, yaw in radians (Fossen's zyx convention).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Euler {
    /// Roll phi about body x, rad.
    pub roll_rad: f64,
    /// Pitch theta about body y, rad.
    pub pitch_rad: f64,
    /// Yaw psi about NED down, rad; 0 = north.
    pub yaw_rad: f64,
}

impl Euler {
    /// Builds from three angles in radians.
    pub fn new(roll_rad: f64, pitch_rad: f64, yaw_rad: f64) -> Self {
        Self { roll_rad, pitch_rad, yaw_rad }
    }

    /// `R_nb`: rotates a body-frame (FRD) vector into NED (Fossen eq. 2.18).
    pub fn rot_body_to_ned(&self) -> Mat3 {
        let (sf, cf) = self.roll_rad.sin_cos();
        let (st, ct) = self.pitch_rad.sin_cos();
        let (sp, cp) = self.yaw_rad.sin_cos();
        Mat3::new(
            cp * ct,
            -sp * cf + cp * st * sf,
            sp * sf + cp * cf * st,
            sp * ct,
            cp * cf + sf * st * sp,
            -cp * sf + st * sp * cf,
            -st,
            ct * sf,
            ct * cf,
        )
    }

    /// `T(Theta)`: maps body rates (p, q, r) to Euler angle rates (Fossen eq. 2.29).
    /// Singular at pitch = +/-90 deg, which this vehicle never reaches (no pitch actuation).
    pub fn rates_body_to_euler(&self) -> Mat3 {
        let (sf, cf) = self.roll_rad.sin_cos();
        let ct = self.pitch_rad.cos();
        let tt = self.pitch_rad.tan();
        Mat3::new(1.0, sf * tt, cf * tt, 0.0, cf, -sf, 0.0, sf / ct, cf / ct)
    }

    /// Recovers the zyx Euler angles from a body-to-NED rotation matrix.
    pub fn from_rot_body_to_ned(r: &Mat3) -> Self {
        let pitch = (-r[(2, 0)]).clamp(-1.0, 1.0).asin();
        let roll = r[(2, 1)].atan2(r[(2, 2)]);
        let yaw = r[(1, 0)].atan2(r[(0, 0)]);
        Self::new(roll, pitch, yaw)
    }
}

/// Wraps an angle in radians into (-pi, pi].
pub fn wrap_pi(a: f64) -> f64 {
    let mut x = a % std::f64::consts::TAU;
    if x <= -std::f64::consts::PI {
        x += std::f64::consts::TAU;
    } else if x > std::f64::consts::PI {
        x -= std::f64::consts::TAU;
    }
    x
}

/// Wraps an angle in degrees into (-180, 180].
pub fn wrap_180(a_deg: f64) -> f64 {
    wrap_pi(a_deg.to_radians()).to_degrees()
}

/// A pinhole camera: intrinsics in pixels for an image of `width_px` x `height_px`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Pinhole {
    /// Image width, px.
    pub width_px: u32,
    /// Image height, px.
    pub height_px: u32,
    /// Focal length along u, px.
    pub fx_px: f64,
    /// Focal length along v, px.
    pub fy_px: f64,
    /// Principal point u, px (pixel-corner origin).
    pub cx_px: f64,
    /// Principal point v, px.
    pub cy_px: f64,
}

impl Pinhole {
    /// Square pixels, principal point at the image centre, focal length from the
    /// horizontal field of view (the twin's camera: 1.396 rad).
    pub fn from_hfov(width_px: u32, height_px: u32, hfov_rad: f64) -> Self {
        let f = 0.5 * width_px as f64 / (0.5 * hfov_rad).tan();
        Self { width_px, height_px, fx_px: f, fy_px: f, cx_px: 0.5 * width_px as f64, cy_px: 0.5 * height_px as f64 }
    }

    /// Vertical field of view, rad.
    pub fn vfov_rad(&self) -> f64 {
        2.0 * (0.5 * self.height_px as f64 / self.fy_px).atan()
    }

    /// Projects a point in the optical frame to pixel coordinates; `None` behind the lens.
    pub fn project(&self, p_opt: &Vec3) -> Option<(f64, f64)> {
        if p_opt.z <= 1e-9 {
            return None;
        }
        Some((self.cx_px + self.fx_px * p_opt.x / p_opt.z, self.cy_px + self.fy_px * p_opt.y / p_opt.z))
    }

    /// The optical-frame ray (z = 1) through pixel coordinates (u, v).
    pub fn ray(&self, u_px: f64, v_px: f64) -> Vec3 {
        Vec3::new((u_px - self.cx_px) / self.fx_px, (v_px - self.cy_px) / self.fy_px, 1.0)
    }
}

/// Rotation from the down camera's optical frame to FRD: the identity (see the drawing).
pub fn rot_down_optical_to_body() -> Mat3 {
    Mat3::identity()
}

/// Rotation from the front camera's optical frame to FRD.
pub fn rot_front_optical_to_body() -> Mat3 {
    // columns: images of x_opt, y_opt, z_opt in FRD
    Mat3::new(0.0, 0.0, 1.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn euler_round_trip() {
        for &(r, p, y) in &[(0.1, -0.2, 2.5), (-1.0, 0.4, -3.0), (0.0, 0.0, 0.0), (0.3, 1.2, 1.0)] {
            let e = Euler::new(r, p, y);
            let back = Euler::from_rot_body_to_ned(&e.rot_body_to_ned());
            assert!((back.roll_rad - r).abs() < 1e-12);
            assert!((back.pitch_rad - p).abs() < 1e-12);
            assert!((wrap_pi(back.yaw_rad - y)).abs() < 1e-12);
        }
    }

    #[test]
    fn rotation_is_orthonormal_and_yaw_east() {
        let e = Euler::new(0.2, -0.1, 0.7);
        let r = e.rot_body_to_ned();
        assert!((r * r.transpose() - Mat3::identity()).norm() < 1e-12);
        assert!((r.determinant() - 1.0).abs() < 1e-12);
        let east = Euler::new(0.0, 0.0, std::f64::consts::FRAC_PI_2).rot_body_to_ned() * Vec3::x();
        assert!((east - Vec3::y()).norm() < 1e-12);
    }

    #[test]
    fn projection_round_trip() {
        let cam = Pinhole::from_hfov(640, 480, 1.396);
        assert!((cam.vfov_rad().to_degrees() - 64.4).abs() < 0.2);
        let p = Vec3::new(0.2, -0.1, 1.3);
        let (u, v) = cam.project(&p).unwrap();
        let ray = cam.ray(u, v) * p.z;
        assert!((ray - p).norm() < 1e-12);
    }

    #[test]
    fn front_camera_looks_forward() {
        let r = rot_front_optical_to_body();
        assert_eq!(r * Vec3::z(), Vec3::x());
        assert_eq!(r * Vec3::x(), Vec3::y());
        assert!((r.determinant() - 1.0).abs() < 1e-12);
    }

    #[test]
    fn wrap() {
        assert!((wrap_180(190.0) + 170.0).abs() < 1e-9);
        assert!((wrap_180(-180.0) - 180.0).abs() < 1e-9);
    }
}
