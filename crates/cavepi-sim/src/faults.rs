//! Faults the twin injects into a run, and the safety invariants every run is checked against.
//!
//! A fault is a kind, a start time and an optional duration, with a value where the kind
//! takes one. In a configuration it is a `[[faults]]` table; on the command line
//! `--fault KIND@T[+D][:KEY=VALUE,...]` (`camera-dropout@60+10`, `thruster-weak@40:index=2,value=0.3`,
//! `current-gust@50+15:value=0.3,heading_deg=90`).
//!
//! | kind | what the vehicle gets | value |
//! |---|---|---|
//! | `camera-dropout` | no down-camera frames | |
//! | `camera-frozen` | the last frame before the fault, again and again | |
//! | `camera-dark` | frames scaled towards black | brightness factor, default 0.03 |
//! | `lens-silt` | blurred, brown, low-contrast frames (silt on the port) | mix, default 0.7 |
//! | `false-line` | a second, painted line of the rope's colour across the frame | width px, default 8 |
//! | `imu-nan` | NaN attitude and rates | |
//! | `imu-stuck` | the IMU sample at the fault's start, with new stamps | |
//! | `imu-yaw-bias` | yaw offset | deg, default 20 |
//! | `imu-yaw-drift` | yaw offset growing from the start | deg/s, default 1 |
//! | `pressure-nan` | NaN pressure | |
//! | `pressure-stuck` | the pressure at the fault's start | |
//! | `pressure-out-of-range` | a fixed absurd pressure | hPa, default 0 |
//! | `sonar-loss` | no sonar readings | |
//! | `sonar-zero` | a zero range with full confidence | |
//! | `thruster-dead` | thruster `index` (0 rear-left, 1 rear-right, 2 front-left, 3 front-right) gives no thrust | |
//! | `thruster-weak` | thruster `index` gives `value` of its thrust | gain, default 0.3 |
//! | `current-gust` | extra water current towards `heading_deg` (NED, from north) | m/s, default 0.25 |
//!
//! The sensor faults change what the autonomy reads; the flight controller's own attitude and
//! depth loops keep the true state, as ArduSub's EKF would keep flying on its other sensors.

use cavepi_core::messages::{ImuReading, PressureReading, RgbImage, SonarReading};
use serde::{Deserialize, Serialize};

/// The fault kinds (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
#[allow(missing_docs)]
pub enum FaultKind {
    CameraDropout,
    CameraFrozen,
    CameraDark,
    LensSilt,
    FalseLine,
    ImuNan,
    ImuStuck,
    ImuYawBias,
    ImuYawDrift,
    PressureNan,
    PressureStuck,
    PressureOutOfRange,
    SonarLoss,
    SonarZero,
    ThrusterDead,
    ThrusterWeak,
    CurrentGust,
}

impl FaultKind {
    /// Every kind, in the module docs' order.
    pub const ALL: [FaultKind; 17] = [
        FaultKind::CameraDropout,
        FaultKind::CameraFrozen,
        FaultKind::CameraDark,
        FaultKind::LensSilt,
        FaultKind::FalseLine,
        FaultKind::ImuNan,
        FaultKind::ImuStuck,
        FaultKind::ImuYawBias,
        FaultKind::ImuYawDrift,
        FaultKind::PressureNan,
        FaultKind::PressureStuck,
        FaultKind::PressureOutOfRange,
        FaultKind::SonarLoss,
        FaultKind::SonarZero,
        FaultKind::ThrusterDead,
        FaultKind::ThrusterWeak,
        FaultKind::CurrentGust,
    ];

    /// The name in configs and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            FaultKind::CameraDropout => "camera-dropout",
            FaultKind::CameraFrozen => "camera-frozen",
            FaultKind::CameraDark => "camera-dark",
            FaultKind::LensSilt => "lens-silt",
            FaultKind::FalseLine => "false-line",
            FaultKind::ImuNan => "imu-nan",
            FaultKind::ImuStuck => "imu-stuck",
            FaultKind::ImuYawBias => "imu-yaw-bias",
            FaultKind::ImuYawDrift => "imu-yaw-drift",
            FaultKind::PressureNan => "pressure-nan",
            FaultKind::PressureStuck => "pressure-stuck",
            FaultKind::PressureOutOfRange => "pressure-out-of-range",
            FaultKind::SonarLoss => "sonar-loss",
            FaultKind::SonarZero => "sonar-zero",
            FaultKind::ThrusterDead => "thruster-dead",
            FaultKind::ThrusterWeak => "thruster-weak",
            FaultKind::CurrentGust => "current-gust",
        }
    }

    /// The value used when a fault gives none.
    pub fn default_value(self) -> Option<f64> {
        match self {
            FaultKind::CameraDark => Some(0.03),
            FaultKind::LensSilt => Some(0.7),
            FaultKind::FalseLine => Some(8.0),
            FaultKind::ImuYawBias => Some(20.0),
            FaultKind::ImuYawDrift => Some(1.0),
            FaultKind::PressureOutOfRange => Some(0.0),
            FaultKind::ThrusterWeak => Some(0.3),
            FaultKind::CurrentGust => Some(0.25),
            _ => None,
        }
    }

    fn takes_index(self) -> bool {
        matches!(self, FaultKind::ThrusterDead | FaultKind::ThrusterWeak)
    }
}

impl std::str::FromStr for FaultKind {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        FaultKind::ALL.into_iter().find(|k| k.name() == s).ok_or_else(|| {
            let names: Vec<&str> = FaultKind::ALL.iter().map(|k| k.name()).collect();
            format!("unknown fault `{s}`: expected one of {}", names.join(", "))
        })
    }
}

/// One injected fault (a `[[faults]]` table).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FaultSpec {
    /// What fails.
    pub kind: FaultKind,
    /// When it starts, s of twin time.
    pub at_s: f64,
    /// How long it lasts, s (absent: to the end of the run).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub duration_s: Option<f64>,
    /// The kind's value (see the module docs; absent: its default).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub value: Option<f64>,
    /// The thruster, for the thruster faults (0 to 3).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub index: Option<usize>,
    /// Direction of a current gust, deg from north (NED; default 90, towards east).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub heading_deg: Option<f64>,
}

impl FaultSpec {
    /// Whether the fault acts at `t_s`.
    pub fn active(&self, t_s: f64) -> bool {
        t_s + 1e-9 >= self.at_s && self.duration_s.is_none_or(|d| t_s < self.at_s + d - 1e-9)
    }

    /// The value, or the kind's default (0 where the kind takes none).
    pub fn value(&self) -> f64 {
        self.value.or(self.kind.default_value()).unwrap_or(0.0)
    }

    /// `Err(why)` for a fault that cannot be injected.
    pub fn check(&self) -> Result<(), String> {
        let k = self.kind.name();
        if !(self.at_s.is_finite() && self.at_s >= 0.0) {
            return Err(format!("{k}: at_s must be a time >= 0 s, got {}", self.at_s));
        }
        if let Some(d) = self.duration_s {
            if !(d.is_finite() && d > 0.0) {
                return Err(format!("{k}: duration_s must be > 0 s, got {d}"));
            }
        }
        if let Some(v) = self.value {
            if self.kind.default_value().is_none() {
                return Err(format!("{k} takes no value"));
            }
            let ok = v.is_finite()
                && match self.kind {
                    FaultKind::CameraDark | FaultKind::LensSilt | FaultKind::ThrusterWeak => (0.0..=1.0).contains(&v),
                    FaultKind::FalseLine => (1.0..=200.0).contains(&v),
                    FaultKind::PressureOutOfRange => v >= 0.0,
                    FaultKind::CurrentGust => (0.0..=3.0).contains(&v),
                    _ => true,
                };
            if !ok {
                return Err(format!("{k}: value {v} is out of range"));
            }
        }
        match (self.kind.takes_index(), self.index) {
            (true, None) => return Err(format!("{k} needs index = 0..3 (which thruster)")),
            (true, Some(i)) if i > 3 => return Err(format!("{k}: index {i} is not a thruster (0..3)")),
            (false, Some(_)) => return Err(format!("{k} takes no index")),
            _ => {}
        }
        if self.heading_deg.is_some() && self.kind != FaultKind::CurrentGust {
            return Err(format!("{k} takes no heading_deg"));
        }
        if self.heading_deg.is_some_and(|h| !h.is_finite()) {
            return Err(format!("{k}: heading_deg must be finite"));
        }
        Ok(())
    }

    /// Parses `KIND@T[+D][:KEY=VALUE,...]` (keys `value`, `index`, `heading_deg`).
    pub fn parse(s: &str) -> Result<Self, String> {
        let usage = "expected KIND@T[+DURATION][:KEY=VALUE,...], e.g. camera-dropout@60+10";
        let (kind, rest) = s.split_once('@').ok_or_else(|| format!("`{s}`: {usage}"))?;
        let kind: FaultKind = kind.trim().parse()?;
        let (time, params) = match rest.split_once(':') {
            Some((t, p)) => (t, Some(p)),
            None => (rest, None),
        };
        let num = |what: &str, v: &str| -> Result<f64, String> {
            v.trim().parse::<f64>().map_err(|_| format!("`{s}`: {what} `{v}` is not a number; {usage}"))
        };
        let (at, dur) = match time.split_once('+') {
            Some((a, d)) => (num("time", a)?, Some(num("duration", d)?)),
            None => (num("time", time)?, None),
        };
        let mut f = FaultSpec { kind, at_s: at, duration_s: dur, value: None, index: None, heading_deg: None };
        for kv in params.into_iter().flat_map(|p| p.split(',')).filter(|kv| !kv.trim().is_empty()) {
            let (k, v) = kv.split_once('=').ok_or_else(|| format!("`{s}`: `{kv}` is not KEY=VALUE; {usage}"))?;
            match k.trim() {
                "value" => f.value = Some(num("value", v)?),
                "heading_deg" => f.heading_deg = Some(num("heading_deg", v)?),
                "index" => {
                    f.index = Some(v.trim().parse().map_err(|_| format!("`{s}`: index `{v}` is not 0..3"))?);
                }
                other => return Err(format!("`{s}`: unknown key `{other}` (value, index, heading_deg)")),
            }
        }
        f.check().map_err(|e| format!("`{s}`: {e}"))?;
        Ok(f)
    }
}

/// The safety invariants (`[invariants]`), checked on every run.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Invariants {
    /// Never deeper than the mission's target by more than this, m. Default 2.
    pub max_depth_over_target_m: f64,
    /// A contact with the floor or a wall may start no faster than this, m/s. Default 0.5.
    pub max_impact_mps: f64,
    /// Armed with no delivered frame for longer than the safety layer's camera timeout plus
    /// this is a breach, s. Default 1.
    pub stop_grace_s: f64,
}

impl Default for Invariants {
    fn default() -> Self {
        Self { max_depth_over_target_m: 2.0, max_impact_mps: 0.5, stop_grace_s: 1.0 }
    }
}

/// One broken invariant.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Breach {
    /// When it was first broken, s.
    pub t_s: f64,
    /// Which: `max_depth`, `impact`, `camera_stop`, `sensor_stop`.
    pub invariant: String,
    /// The numbers.
    pub detail: String,
}

/// The faults' state in a twin: stuck readings and the frozen frame.
#[derive(Debug, Clone, Default)]
pub(crate) struct FaultState {
    pub(crate) specs: Vec<FaultSpec>,
    stuck_imu: Option<ImuReading>,
    stuck_pressure: Option<PressureReading>,
    last_frame: Option<crate::render::Render>,
}

impl FaultState {
    pub(crate) fn new(specs: &[FaultSpec]) -> Self {
        Self { specs: specs.to_vec(), ..Self::default() }
    }

    fn active(&self, kind: FaultKind, t_s: f64) -> Option<FaultSpec> {
        self.specs.iter().find(|f| f.kind == kind && f.active(t_s)).copied()
    }

    pub(crate) fn imu(&mut self, t_s: f64, mut r: ImuReading) -> ImuReading {
        if self.active(FaultKind::ImuNan, t_s).is_some() {
            r.attitude.roll_rad = f64::NAN;
            r.attitude.pitch_rad = f64::NAN;
            r.attitude.yaw_rad = f64::NAN;
            r.rates_body_rps = [f64::NAN; 3];
        }
        if self.active(FaultKind::ImuStuck, t_s).is_some() {
            let s = *self.stuck_imu.get_or_insert(r);
            r = ImuReading { t_s: r.t_s, ..s };
        } else {
            self.stuck_imu = None;
        }
        let mut yaw_deg = 0.0;
        if let Some(f) = self.active(FaultKind::ImuYawBias, t_s) {
            yaw_deg += f.value();
        }
        if let Some(f) = self.active(FaultKind::ImuYawDrift, t_s) {
            yaw_deg += f.value() * (t_s - f.at_s);
        }
        if yaw_deg != 0.0 {
            let y = r.attitude.yaw_rad + yaw_deg.to_radians();
            r.attitude.yaw_rad = (y + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI;
        }
        r
    }

    pub(crate) fn pressure(&mut self, t_s: f64, mut p: PressureReading) -> PressureReading {
        if self.active(FaultKind::PressureNan, t_s).is_some() {
            p.press_abs_hpa = f64::NAN;
        }
        if let Some(f) = self.active(FaultKind::PressureOutOfRange, t_s) {
            p.press_abs_hpa = f.value();
        }
        if self.active(FaultKind::PressureStuck, t_s).is_some() {
            let s = *self.stuck_pressure.get_or_insert(p);
            p.press_abs_hpa = s.press_abs_hpa;
        } else {
            self.stuck_pressure = None;
        }
        p
    }

    pub(crate) fn sonar(&self, t_s: f64, s: SonarReading) -> Option<SonarReading> {
        if self.active(FaultKind::SonarLoss, t_s).is_some() {
            return None;
        }
        if self.active(FaultKind::SonarZero, t_s).is_some() {
            return Some(SonarReading { distance_mm: 0, confidence_pct: 100, ..s });
        }
        Some(s)
    }

    /// The PWMs the thrusters get.
    pub(crate) fn pwm(&self, t_s: f64, mut pwm: [u16; 4]) -> [u16; 4] {
        for f in self.specs.iter().filter(|f| f.active(t_s)) {
            let gain = match f.kind {
                FaultKind::ThrusterDead => 0.0,
                FaultKind::ThrusterWeak => f.value(),
                _ => continue,
            };
            let i = f.index.unwrap_or(0).min(3);
            pwm[i] = (1500.0 + (f64::from(pwm[i]) - 1500.0) * gain).round() as u16;
        }
        pwm
    }

    /// Extra water current, NED m/s.
    pub(crate) fn gust(&self, t_s: f64) -> [f64; 3] {
        let mut c = [0.0; 3];
        for f in self.specs.iter().filter(|f| f.kind == FaultKind::CurrentGust && f.active(t_s)) {
            let h = f.heading_deg.unwrap_or(90.0).to_radians();
            c[0] += f.value() * h.cos();
            c[1] += f.value() * h.sin();
        }
        c
    }

    /// The down-camera frame the vehicle gets (`None`: no frame).
    pub(crate) fn frame(
        &mut self,
        t_s: f64,
        mut r: crate::render::Render,
        rope_rgb: [u8; 3],
    ) -> Option<crate::render::Render> {
        if self.active(FaultKind::CameraDropout, t_s).is_some() {
            return None;
        }
        if self.active(FaultKind::CameraFrozen, t_s).is_some() {
            if let Some(f) = &self.last_frame {
                return Some(f.clone());
            }
        }
        if let Some(f) = self.active(FaultKind::CameraDark, t_s) {
            let k = f.value();
            r.image.data.iter_mut().for_each(|v| *v = (f64::from(*v) * k).round() as u8);
        }
        if let Some(f) = self.active(FaultKind::LensSilt, t_s) {
            silt(&mut r.image, f.value());
        }
        if let Some(f) = self.active(FaultKind::FalseLine, t_s) {
            paint_line(&mut r.image, f.value(), rope_rgb);
        }
        self.last_frame = Some(r.clone());
        Some(r)
    }
}

/// Silt on the port: a box blur over 1/16 of the width, then `mix` of a flat brown.
fn silt(img: &mut RgbImage, mix: f64) {
    let (w, h) = (img.width as usize, img.height as usize);
    let rad = (w / 32).max(1);
    let mut tmp = vec![0u8; img.data.len()];
    for pass in 0..2 {
        let (src, dst) = if pass == 0 { (&img.data, &mut tmp) } else { (&tmp, &mut img.data) };
        for y in 0..h {
            for x in 0..w {
                for c in 0..3 {
                    let (mut sum, mut n) = (0u32, 0u32);
                    for d in 0..=2 * rad {
                        let (xx, yy) = if pass == 0 {
                            ((x + d).checked_sub(rad), Some(y))
                        } else {
                            (Some(x), (y + d).checked_sub(rad))
                        };
                        if let (Some(xx), Some(yy)) = (xx, yy) {
                            if xx < w && yy < h {
                                sum += u32::from(src[(yy * w + xx) * 3 + c]);
                                n += 1;
                            }
                        }
                    }
                    dst[(y * w + x) * 3 + c] = (sum / n.max(1)) as u8;
                }
            }
        }
    }
    const BROWN: [f64; 3] = [92.0, 78.0, 52.0];
    for px in img.data.chunks_exact_mut(3) {
        for c in 0..3 {
            px[c] = (f64::from(px[c]) * (1.0 - mix) + BROWN[c] * mix).round() as u8;
        }
    }
}

/// A painted line `width_px` wide across the frame, at 60 degrees to the image's u axis
/// through a point a quarter of the width left of the centre.
fn paint_line(img: &mut RgbImage, width_px: f64, rgb: [u8; 3]) {
    let (w, h) = (img.width as usize, img.height as usize);
    let (cx, cy) = (w as f64 * 0.25, h as f64 * 0.5);
    let a = 60f64.to_radians();
    let (nx, ny) = (-a.sin(), a.cos());
    for y in 0..h {
        for x in 0..w {
            let d = (x as f64 + 0.5 - cx) * nx + (y as f64 + 0.5 - cy) * ny;
            if d.abs() <= width_px / 2.0 {
                img.data[(y * w + x) * 3..(y * w + x) * 3 + 3].copy_from_slice(&rgb);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn faults_parse_with_times_durations_and_keys() {
        let f = FaultSpec::parse("camera-dropout@60+10").unwrap();
        assert_eq!((f.kind, f.at_s, f.duration_s), (FaultKind::CameraDropout, 60.0, Some(10.0)));
        assert!(f.active(60.0) && f.active(69.9) && !f.active(70.0) && !f.active(59.9));
        let f = FaultSpec::parse("thruster-weak@40:index=2,value=0.3").unwrap();
        assert_eq!((f.index, f.value, f.duration_s), (Some(2), Some(0.3), None));
        assert!(f.active(1e6));
        let f = FaultSpec::parse("current-gust@5+2:heading_deg=0").unwrap();
        assert_eq!(f.value(), 0.25);
        for (bad, says) in [
            ("camera-drop@1", "unknown fault `camera-drop`"),
            ("camera-dropout", "expected KIND@T"),
            ("camera-dropout@x", "time `x` is not a number"),
            ("camera-dropout@5+0", "duration_s must be > 0"),
            ("camera-dropout@5:value=1", "takes no value"),
            ("thruster-dead@5", "needs index"),
            ("thruster-dead@5:index=4", "not a thruster"),
            ("camera-dark@5:value=2", "out of range"),
            ("imu-nan@5:speed=1", "unknown key `speed`"),
            ("imu-nan@-1", "at_s must be a time >= 0"),
        ] {
            let e = FaultSpec::parse(bad).unwrap_err();
            assert!(e.contains(says), "{bad}: {e}");
        }
        for k in FaultKind::ALL {
            assert_eq!(k.name().parse::<FaultKind>().unwrap(), k);
            let toml = format!("kind = \"{}\"\nat_s = 1.0\n", k.name());
            let back: Result<FaultSpec, _> = toml::from_str(&toml);
            assert_eq!(back.unwrap().kind, k);
        }
    }

    #[test]
    fn sensor_faults_change_the_readings_only_while_active() {
        let mut st = FaultState::new(&[
            FaultSpec::parse("imu-yaw-drift@10+10:value=2").unwrap(),
            FaultSpec::parse("pressure-stuck@10+5").unwrap(),
            FaultSpec::parse("sonar-zero@10+1").unwrap(),
        ]);
        let imu = |t_s| ImuReading { t_s, attitude: cavepi_core::frames::Euler::default(), rates_body_rps: [0.0; 3] };
        assert_eq!(st.imu(5.0, imu(5.0)).attitude.yaw_rad, 0.0);
        assert!((st.imu(15.0, imu(15.0)).attitude.yaw_rad - 10f64.to_radians()).abs() < 1e-12);
        assert_eq!(st.imu(20.0, imu(20.0)).attitude.yaw_rad, 0.0);
        let p = |t_s, press_abs_hpa| PressureReading { t_s, press_abs_hpa };
        assert_eq!(st.pressure(10.0, p(10.0, 1050.0)).press_abs_hpa, 1050.0);
        assert_eq!(st.pressure(12.0, p(12.0, 1060.0)).press_abs_hpa, 1050.0);
        assert_eq!(st.pressure(15.0, p(15.0, 1070.0)).press_abs_hpa, 1070.0);
        let s = SonarReading { t_s: 10.5, distance_mm: 900, confidence_pct: 99 };
        assert_eq!(st.sonar(10.5, s).unwrap().distance_mm, 0);
        assert_eq!(st.sonar(11.5, s), Some(s));
    }

    #[test]
    fn thruster_faults_scale_the_pwm_about_neutral() {
        let st = FaultState::new(&[
            FaultSpec::parse("thruster-dead@0:index=1").unwrap(),
            FaultSpec::parse("thruster-weak@0:index=3,value=0.5").unwrap(),
        ]);
        assert_eq!(st.pwm(1.0, [1700, 1700, 1300, 1300]), [1700, 1500, 1300, 1400]);
        let g = FaultState::new(&[FaultSpec::parse("current-gust@0+1:value=0.2,heading_deg=90").unwrap()]);
        let c = g.gust(0.5);
        assert!(c[0].abs() < 1e-12 && (c[1] - 0.2).abs() < 1e-12);
        assert_eq!(g.gust(1.5), [0.0; 3]);
    }

    #[test]
    fn the_painted_line_and_silt_change_the_frame() {
        let mut img = RgbImage { width: 64, height: 48, data: vec![100; 64 * 48 * 3] };
        paint_line(&mut img, 4.0, [250, 20, 20]);
        let red = img.data.chunks_exact(3).filter(|p| p[0] == 250).count();
        // a 4 px band across a 48 px high frame at 60 degrees: about 4 / cos(30) px per row
        assert!((150..350).contains(&red), "{red}");
        silt(&mut img, 0.7);
        let max_r = img.data.chunks_exact(3).map(|p| p[0]).max().unwrap();
        assert!(max_r < 150, "silt leaves no bright line: {max_r}");
    }
}
