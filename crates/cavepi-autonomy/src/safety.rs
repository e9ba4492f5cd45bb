//! The safety layer every host gets: sensor readings checked before the autopilot sees them,
//! and a safe stop (thrusters neutral, lights off, disarmed) when the down camera or a sensor
//! the autopilot needs has been silent or invalid for too long.
//!
//! ```text
//!   SensorFrame --check--> pressure: finite, depth in [min_depth_m, max_depth_m], no jump faster
//!                          than max_depth_rate_mps since the last good one  (else: last good one)
//!                          IMU: finite, |roll|, |pitch| <= 90 deg, |rates| <= max_rate_rps
//!                          (else: last good one)        sonar: a zero range is dropped
//!   armed, and no observation delivered for camera_timeout_s        -> safe stop
//!   armed, and pressure or IMU invalid for sensor_timeout_s         -> safe stop
//!   safe stop: one disarm request (MANUAL, lights off), then neutral sticks until the diver
//!   arms again
//! ```
//!
//! Every rejection run, every safe stop and every return of a sensor is an [`Event`] in the
//! tick's [`crate::Decision`]. ArduSub's own failsafes (pilot input 3 s, GCS heartbeat 5 s)
//! stay on the flight controller; this layer covers what only the autonomy can see.

use cavepi_core::messages::{ImuReading, PressureReading, SensorFrame};
use cavepi_core::units::depth_from_press_abs_hpa;
use serde::{Deserialize, Serialize};

/// The safety layer's limits (the `[safety]` keys of a run configuration). The same in both
/// presets: with healthy sensors none of it acts.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SafetyConfig {
    /// Armed with no down-camera observation for this long: safe stop, s. Default 3.
    pub camera_timeout_s: f64,
    /// Armed with the pressure or the IMU invalid for this long: safe stop, s. Default 1.
    pub sensor_timeout_s: f64,
    /// A depth from the pressure sensor shallower than this is invalid, m. Default -1.
    pub min_depth_m: f64,
    /// A depth from the pressure sensor deeper than this is invalid, m. Default 300 (the
    /// Bar30's range).
    pub max_depth_m: f64,
    /// A depth that moved faster than this from the last good one is invalid, m/s.
    /// Default 5 (ten times the vehicle's top vertical speed).
    pub max_depth_rate_mps: f64,
    /// A body rate above this is invalid, rad/s. Default 10.
    pub max_rate_rps: f64,
}

impl Default for SafetyConfig {
    fn default() -> Self {
        Self {
            camera_timeout_s: 3.0,
            sensor_timeout_s: 1.0,
            min_depth_m: -1.0,
            max_depth_m: 300.0,
            max_depth_rate_mps: 5.0,
            max_rate_rps: 10.0,
        }
    }
}

impl SafetyConfig {
    /// `Err((key, why))` for a value that cannot work.
    pub fn check(&self) -> Result<(), (String, String)> {
        let positive = [
            ("safety.camera_timeout_s", self.camera_timeout_s),
            ("safety.sensor_timeout_s", self.sensor_timeout_s),
            ("safety.max_depth_rate_mps", self.max_depth_rate_mps),
            ("safety.max_rate_rps", self.max_rate_rps),
        ];
        for (k, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return Err((k.into(), format!("must be a positive number of its unit, got {v}")));
            }
        }
        if !(self.min_depth_m.is_finite() && self.max_depth_m.is_finite() && self.min_depth_m < self.max_depth_m) {
            return Err(("safety.min_depth_m".into(), "must be finite and below safety.max_depth_m".into()));
        }
        Ok(())
    }
}

/// What the safety layer noticed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EventKind {
    /// Pressure readings started being rejected.
    PressureInvalid,
    /// A valid pressure reading after rejected ones.
    PressureBack,
    /// IMU readings started being rejected.
    ImuInvalid,
    /// A valid IMU reading after rejected ones.
    ImuBack,
    /// Sonar readings started being dropped (a zero range).
    SonarInvalid,
    /// The down camera delivered nothing for `camera_timeout_s` while armed.
    CameraTimeout,
    /// Pressure or IMU invalid for `sensor_timeout_s` while armed.
    SensorTimeout,
    /// The safe stop was commanded: disarm, MANUAL, lights off.
    SafeStop,
}

/// One thing the safety layer noticed, at `t_s`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Event {
    /// Tick time, s.
    pub t_s: f64,
    /// What.
    pub kind: EventKind,
    /// The reading or the reason, in words.
    pub detail: String,
}

/// The safety layer's state between ticks.
#[derive(Debug, Clone)]
pub(crate) struct Safety {
    cfg: SafetyConfig,
    good_pressure: Option<(f64, PressureReading)>,
    good_imu: Option<ImuReading>,
    pressure_bad_since: Option<f64>,
    imu_bad_since: Option<f64>,
    sonar_bad: bool,
    /// Last delivered observation, or when the vehicle was armed.
    last_frame_s: Option<f64>,
    /// The safe stop's reason, once commanded (cleared when the diver arms again).
    stopped: Option<EventKind>,
}

impl Safety {
    pub(crate) fn new(cfg: SafetyConfig) -> Self {
        Self {
            cfg,
            good_pressure: None,
            good_imu: None,
            pressure_bad_since: None,
            imu_bad_since: None,
            sonar_bad: false,
            last_frame_s: None,
            stopped: None,
        }
    }

    /// Whether a safe stop holds the vehicle.
    pub(crate) fn stopped(&self) -> Option<EventKind> {
        self.stopped
    }

    /// The diver armed: a held safe stop ends and the camera's clock restarts.
    pub(crate) fn armed(&mut self, t_s: f64) {
        self.stopped = None;
        self.last_frame_s = Some(t_s);
    }

    /// The vehicle is disarmed: nothing is timed.
    pub(crate) fn disarmed(&mut self) {
        self.last_frame_s = None;
    }

    /// Observations were delivered at `t_s`.
    pub(crate) fn frames(&mut self, t_s: f64) {
        self.last_frame_s = Some(t_s);
    }

    /// The frame the autopilot sees: invalid readings replaced by the last good ones.
    pub(crate) fn check(&mut self, t_s: f64, f: &SensorFrame, events: &mut Vec<Event>) -> SensorFrame {
        let mut out = *f;
        let ev = |kind, detail: String| Event { t_s, kind, detail };

        let d = depth_from_press_abs_hpa(f.pressure.press_abs_hpa);
        let why = if !d.is_finite() {
            Some(format!("{} hPa is not a number", f.pressure.press_abs_hpa))
        } else if d < self.cfg.min_depth_m || d > self.cfg.max_depth_m {
            Some(format!("{d:.2} m is outside [{}, {}] m", self.cfg.min_depth_m, self.cfg.max_depth_m))
        } else if let Some((t0, p0)) = self.good_pressure.filter(|(t0, _)| t_s > *t0) {
            let rate = (d - depth_from_press_abs_hpa(p0.press_abs_hpa)).abs() / (t_s - t0);
            (rate > self.cfg.max_depth_rate_mps).then(|| format!("{d:.2} m moved at {rate:.1} m/s"))
        } else {
            None
        };
        match why {
            Some(why) => {
                if self.pressure_bad_since.is_none() {
                    self.pressure_bad_since = Some(t_s);
                    events.push(ev(EventKind::PressureInvalid, why));
                }
                if let Some((_, p)) = self.good_pressure {
                    out.pressure = p;
                }
            }
            None => {
                if self.pressure_bad_since.take().is_some() {
                    events.push(ev(EventKind::PressureBack, format!("{d:.2} m")));
                }
                self.good_pressure = Some((t_s, f.pressure));
            }
        }

        let a = f.imu.attitude;
        let angles = [a.roll_rad, a.pitch_rad, a.yaw_rad];
        let lim = std::f64::consts::FRAC_PI_2 + 1e-9;
        let why = if angles.iter().chain(&f.imu.rates_body_rps).any(|v| !v.is_finite()) {
            Some("a value is not a number".to_string())
        } else if a.roll_rad.abs() > lim || a.pitch_rad.abs() > lim {
            Some(format!("roll {:.0} deg, pitch {:.0} deg", a.roll_rad.to_degrees(), a.pitch_rad.to_degrees()))
        } else if f.imu.rates_body_rps.iter().any(|r| r.abs() > self.cfg.max_rate_rps) {
            Some(format!("a body rate above {} rad/s", self.cfg.max_rate_rps))
        } else {
            None
        };
        match why {
            Some(why) => {
                if self.imu_bad_since.is_none() {
                    self.imu_bad_since = Some(t_s);
                    events.push(ev(EventKind::ImuInvalid, why));
                }
                if let Some(g) = self.good_imu {
                    out.imu = g;
                }
            }
            None => {
                if self.imu_bad_since.take().is_some() {
                    events.push(ev(EventKind::ImuBack, String::new()));
                }
                self.good_imu = Some(f.imu);
            }
        }

        if let Some(s) = f.sonar {
            if s.distance_mm == 0 {
                if !self.sonar_bad {
                    events.push(ev(EventKind::SonarInvalid, "a zero range".into()));
                }
                self.sonar_bad = true;
                out.sonar = None;
            } else {
                self.sonar_bad = false;
            }
        }
        out
    }

    /// The reason to stop now, if any (armed ticks only).
    pub(crate) fn must_stop(&self, t_s: f64) -> Option<(EventKind, String)> {
        if self.stopped.is_some() {
            return None;
        }
        let t = self.cfg.sensor_timeout_s;
        for (since, what) in [(self.pressure_bad_since, "pressure"), (self.imu_bad_since, "IMU")] {
            if let Some(s) = since.filter(|s| t_s - s >= t - 1e-9) {
                return Some((EventKind::SensorTimeout, format!("{what} invalid for {:.1} s", t_s - s)));
            }
        }
        if let Some(s) = self.last_frame_s.filter(|s| t_s - s >= self.cfg.camera_timeout_s - 1e-9) {
            return Some((EventKind::CameraTimeout, format!("no down-camera frame for {:.1} s", t_s - s)));
        }
        None
    }

    pub(crate) fn stop(&mut self, why: EventKind) {
        self.stopped = Some(why);
        self.last_frame_s = None;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use cavepi_core::frames::Euler;
    use cavepi_core::messages::SonarReading;
    use cavepi_core::units::press_abs_hpa_from_depth;

    fn frame(t_s: f64, depth_m: f64, yaw_rad: f64) -> SensorFrame {
        SensorFrame {
            t_s,
            imu: ImuReading { t_s, attitude: Euler::new(0.0, 0.0, yaw_rad), rates_body_rps: [0.0; 3] },
            pressure: PressureReading { t_s, press_abs_hpa: press_abs_hpa_from_depth(depth_m) },
            sonar: Some(SonarReading { t_s, distance_mm: 1500, confidence_pct: 100 }),
        }
    }

    fn kinds(ev: &[Event]) -> Vec<EventKind> {
        ev.iter().map(|e| e.kind).collect()
    }

    #[test]
    fn garbage_never_reaches_the_autopilot_and_its_return_is_an_event() {
        let mut s = Safety::new(SafetyConfig::default());
        let mut ev = Vec::new();
        let good = s.check(0.0, &frame(0.0, 1.0, 0.2), &mut ev);
        assert_eq!(good, frame(0.0, 1.0, 0.2));
        assert!(ev.is_empty());
        // NaN pressure, a NaN yaw and a zero sonar range: the last good readings, no sonar
        let mut bad = frame(0.05, f64::NAN, f64::NAN);
        bad.pressure.press_abs_hpa = f64::NAN;
        bad.sonar.as_mut().unwrap().distance_mm = 0;
        let out = s.check(0.05, &bad, &mut ev);
        assert_eq!(out.pressure, good.pressure);
        assert_eq!(out.imu, good.imu);
        assert!(out.sonar.is_none());
        assert_eq!(kinds(&ev), [EventKind::PressureInvalid, EventKind::ImuInvalid, EventKind::SonarInvalid]);
        // reported once while it lasts, then back
        ev.clear();
        s.check(0.1, &bad, &mut ev);
        assert!(ev.is_empty(), "{ev:?}");
        s.check(0.15, &frame(0.15, 1.0, 0.2), &mut ev);
        assert_eq!(kinds(&ev), [EventKind::PressureBack, EventKind::ImuBack]);
        // a depth that jumps faster than max_depth_rate_mps is refused too
        ev.clear();
        let out = s.check(0.2, &frame(0.2, 3.0, 0.2), &mut ev);
        assert_eq!(out.pressure, frame(0.15, 1.0, 0.2).pressure);
        assert_eq!(kinds(&ev), [EventKind::PressureInvalid]);
    }

    #[test]
    fn the_camera_and_sensor_timeouts_stop_an_armed_vehicle_once() {
        let cfg = SafetyConfig::default();
        let mut s = Safety::new(cfg);
        assert!(s.must_stop(100.0).is_none(), "disarmed: nothing is timed");
        s.armed(10.0);
        s.frames(11.0);
        assert!(s.must_stop(13.9).is_none());
        assert_eq!(s.must_stop(14.0).map(|(k, _)| k), Some(EventKind::CameraTimeout));
        s.stop(EventKind::CameraTimeout);
        assert_eq!(s.stopped(), Some(EventKind::CameraTimeout));
        assert!(s.must_stop(20.0).is_none(), "one stop, held");
        s.armed(30.0);
        assert!(s.stopped().is_none(), "the diver's arm ends it");
        // invalid pressure for sensor_timeout_s
        let mut ev = Vec::new();
        s.check(30.0, &frame(30.0, 1.0, 0.0), &mut ev);
        s.frames(30.5);
        s.check(30.5, &frame(30.5, -5.0, 0.0), &mut ev);
        assert!(s.must_stop(31.4).is_none());
        assert_eq!(s.must_stop(31.5).map(|(k, _)| k), Some(EventKind::SensorTimeout));
        s.disarmed();
        s.check(32.0, &frame(32.0, 1.0, 0.0), &mut ev);
        assert!(s.must_stop(40.0).is_none());
    }
}
