//! The twin's sensors: IMU, Bar30 pressure, Ping2 echosounder and the camera mounts.
//!
//! Each sensor takes the true state and a seeded RNG of its own and returns the message a
//! real driver would deliver, in the real device's units (hPa, mm, %). Mount positions are
//! the authors' digital-twin values (facts section 2) converted from Gazebo's FLU to FRD.

use crate::world::World;
use cavepi_core::frames::{Euler, Mat3, Pinhole, Vec3};
use cavepi_core::messages::{ImuReading, PressureReading, SonarReading};
use cavepi_core::rng::Rng;
use cavepi_core::units::press_abs_hpa_from_depth;
use serde::{Deserialize, Serialize};

/// A camera and where it sits on the vehicle.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CameraParams {
    /// Image width, px (facts: driven at 640 x 480).
    pub width_px: u32,
    /// Image height, px.
    pub height_px: u32,
    /// Horizontal field of view, rad (twin: 1.396 rad = 80 deg).
    pub hfov_rad: f64,
    /// Optical centre in FRD, m.
    pub pos_body_m: [f64; 3],
    /// Gaussian pixel noise, fraction of full scale (twin: 0.01).
    pub noise_sd: f64,
}

impl Default for CameraParams {
    fn default() -> Self {
        // twin mount (-0.046, 0, 0.069) m in FLU -> FRD z = -0.069 (inside the hull, above the origin)
        Self { width_px: 640, height_px: 480, hfov_rad: 1.396, pos_body_m: [-0.046, 0.0, -0.069], noise_sd: 0.01 }
    }
}

impl CameraParams {
    /// The pinhole intrinsics.
    pub fn pinhole(&self) -> Pinhole {
        Pinhole::from_hfov(self.width_px, self.height_px, self.hfov_rad)
    }
}

/// Noise and rates of the non-camera sensors.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SensorParams {
    /// IMU attitude noise, deg (1 sigma, per axis).
    pub imu_attitude_noise_deg: f64,
    /// IMU rate noise, deg/s.
    pub imu_rate_noise_dps: f64,
    /// Bar30 noise, hPa (1 sigma; the part's accuracy is 2 mm = 0.2 hPa).
    pub pressure_noise_hpa: f64,
    /// Bar30 resolution, hPa (0.2 mbar).
    pub pressure_resolution_hpa: f64,
    /// Ping2 update rate, Hz.
    pub sonar_rate_hz: f64,
    /// Ping2 minimum range, m (twin: 0.3 m).
    pub sonar_min_range_m: f64,
    /// Ping2 maximum range, m (100 m).
    pub sonar_max_range_m: f64,
    /// Ping2 range resolution as a fraction of range (0.5 %).
    pub sonar_resolution_frac: f64,
    /// Ping2 transducer in FRD, m (under the hull).
    pub sonar_pos_body_m: [f64; 3],
    /// Probability that a ping comes back with low confidence (a bad echo).
    pub sonar_bad_echo_prob: f64,
    /// The down camera.
    pub down_camera: CameraParams,
    /// The front (QR) camera (the real one is a 160 deg fisheye; the twin's is a pinhole).
    pub front_camera: CameraParams,
}

impl Default for SensorParams {
    fn default() -> Self {
        Self {
            imu_attitude_noise_deg: 0.1,
            imu_rate_noise_dps: 0.2,
            pressure_noise_hpa: 0.1,
            pressure_resolution_hpa: 0.2,
            sonar_rate_hz: 10.0,
            sonar_min_range_m: 0.3,
            sonar_max_range_m: 100.0,
            sonar_resolution_frac: 0.005,
            sonar_pos_body_m: [0.0, 0.0, 0.08],
            sonar_bad_echo_prob: 0.02,
            down_camera: CameraParams::default(),
            front_camera: CameraParams { hfov_rad: 2.0, pos_body_m: [0.186, 0.0, 0.0], ..CameraParams::default() },
        }
    }
}

/// The IMU: true attitude and body rates plus Gaussian noise.
pub fn imu(t_s: f64, att: Euler, rates: [f64; 3], p: &SensorParams, rng: &mut Rng) -> ImuReading {
    let a = p.imu_attitude_noise_deg.to_radians();
    let w = p.imu_rate_noise_dps.to_radians();
    ImuReading {
        t_s,
        attitude: Euler::new(att.roll_rad + rng.gauss(a), att.pitch_rad + rng.gauss(a), att.yaw_rad + rng.gauss(a)),
        rates_body_rps: [rates[0] + rng.gauss(w), rates[1] + rng.gauss(w), rates[2] + rng.gauss(w)],
    }
}

/// The Bar30: absolute pressure at the true depth, with noise, quantised to its resolution.
/// The water is the autopilot's (rho g = 9810 N/m^3, 1021.5 hPa at the surface), so its
/// depth formula recovers the true depth up to noise and quantisation.
pub fn pressure(t_s: f64, depth_m: f64, p: &SensorParams, rng: &mut Rng) -> PressureReading {
    let raw = press_abs_hpa_from_depth(depth_m) + rng.gauss(p.pressure_noise_hpa);
    let q = p.pressure_resolution_hpa;
    let press = if q > 0.0 { (raw / q).round() * q } else { raw };
    PressureReading { t_s, press_abs_hpa: press }
}

/// The Ping2: range along the body's down axis to the first surface (floor, wall or rope).
pub fn sonar(t_s: f64, world: &World, pos_ned: &Vec3, r_nb: &Mat3, p: &SensorParams, rng: &mut Rng) -> SonarReading {
    let o = pos_ned + r_nb * Vec3::from(p.sonar_pos_body_m);
    let d = (r_nb * Vec3::z()).normalize();
    let range = first_hit_range(world, &o, &d);
    let bad = rng.uniform() < p.sonar_bad_echo_prob;
    match range {
        Some(rg) if rg >= p.sonar_min_range_m && rg <= p.sonar_max_range_m => {
            let noisy = rg + rng.gauss(p.sonar_resolution_frac * rg);
            let conf = if bad { 40 + (rng.uniform() * 40.0) as u8 } else { 100 };
            let dist = if bad { noisy * (0.5 + rng.uniform()) } else { noisy };
            SonarReading { t_s, distance_mm: (dist.max(0.0) * 1000.0).round() as u32, confidence_pct: conf }
        }
        // out of range: the real device reports a guess with no confidence
        Some(rg) => SonarReading { t_s, distance_mm: (rg * 1000.0).round() as u32, confidence_pct: 0 },
        None => SonarReading { t_s, distance_mm: 0, confidence_pct: 0 },
    }
}

/// Range to the first surface along a unit ray, m (floor, walls, rope).
pub fn first_hit_range(world: &World, o: &Vec3, d: &Vec3) -> Option<f64> {
    crate::render::first_hit(world, o, d)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::world::World;

    #[test]
    fn pressure_gives_autopilot_depth() {
        let p = SensorParams { pressure_noise_hpa: 0.0, ..SensorParams::default() };
        let mut rng = Rng::new(1, 1);
        let r = pressure(0.0, 0.35, &p, &mut rng);
        let d = cavepi_core::units::depth_from_press_abs_hpa(r.press_abs_hpa);
        assert!((d - 0.35).abs() < 0.0011, "{d}");
        // quantised to 0.2 hPa
        assert!(((r.press_abs_hpa / 0.2) - (r.press_abs_hpa / 0.2).round()).abs() < 1e-9);
    }

    #[test]
    fn sonar_sees_the_floor() {
        let world = World::load("tank-rectangle").unwrap();
        let p = SensorParams { sonar_bad_echo_prob: 0.0, sonar_resolution_frac: 0.0, ..SensorParams::default() };
        let mut rng = Rng::new(1, 2);
        let pos = Vec3::new(1.5, 1.0, 0.35);
        let r = sonar(0.0, &world, &pos, &Mat3::identity(), &p, &mut rng);
        assert_eq!(r.confidence_pct, 100);
        assert_eq!(r.distance_mm, 1070); // 1.5 - 0.35 - 0.08
                                         // too close: no confidence
        let r = sonar(0.0, &world, &Vec3::new(1.5, 1.0, 1.3), &Mat3::identity(), &p, &mut rng);
        assert_eq!(r.confidence_pct, 0);
    }
}
