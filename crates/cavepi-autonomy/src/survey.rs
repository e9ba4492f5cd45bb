//! A cave survey of the dive from the vehicle's own estimates: the track it flew along the
//! line, as Survex stations and legs.
//!
//! [`Survey`] is a [`StepObserver`]. It follows the down camera's nadir (the point of the
//! floor where the line is seen) from what the vehicle itself knows:
//!
//! * **heading**: the IMU's yaw (ArduSub's ATTITUDE; north-referenced as the autopilot
//!   reports it),
//! * **depth**: the Bar30 depth the autopilot uses (`AutopilotStatus::depth_m`, after the
//!   safety layer's checks),
//! * **distance**, one of two sources ([`DistanceSource`]):
//!   - `visual` (the default): visual odometry on the down camera. Consecutive frames are
//!     phase-correlated ([`PhaseCorrelator`]); the floor point seen at the image centre in
//!     the first frame is seen at the centre plus the shift in the second. Both pixels go to
//!     the floor with the attitude and sonar height at their captures
//!     ([`follower::ground_point`], the follower's own projection), so the camera moved by
//!     `R(yaw_0) g_0 - R(yaw_1) g_1` (NED) between the captures, roll, pitch and yaw changes
//!     included. It sees the motion over the ground, a current's drift included. The shift
//!     is searched only as far as the floor moves at `max_speed_mps` between the frames (a
//!     tiled floor correlates one tile off almost as well). An interval whose correlation is
//!     weaker than `min_response`, or without a sonar range, is bridged by the surge model.
//!   - `surge-model`: dead reckoning through the water. The sticks go through ArduSub's
//!     mixer and the T200 curve to the rear thrusters' force `F` (`follower::thrust_n`), then
//!     `m du/dt = F - X_u u - X_uu u |u|` with the vehicle model of [`FollowerConfig`]; the
//!     displacement over a tick is `u dt` along the mean yaw of the tick. A current is
//!     invisible to it.
//!
//! The speed model runs from the first armed tick; the track starts at
//! the first tick that follows the line (the start-up's descent is not surveyed). Stations are placed along it greedily: a leg
//! ends where the track leaves the straight chord from the leg's first station by more than
//! `leg_tolerance_m` (a direction change) or where the leg reaches `leg_max_m`. Survex's
//! diving style takes each leg as `tape compass fromdepth todepth` (the slope length, the
//! bearing from north, the two depths); [`Survey::to_svx`] writes it with `*calibrate depth 0
//! -1`, since Survex counts depth positive up. Nothing here reads a clock; the time is the
//! ticks' and the frames' capture stamps.

use crate::{StepObserver, Tick};
use cavepi_control::autopilot::Phase;
use cavepi_control::follower::{self, thrust_n, FollowerConfig};
use cavepi_core::frames::{wrap_pi, Euler, Pinhole};
use cavepi_core::messages::{LineObservation, RgbImage};
use cavepi_perception::odometry::{ImageShift, PhaseCorrelator};
use serde::{Deserialize, Serialize};
use std::collections::VecDeque;
use std::fmt::Write as _;

/// Where the survey's distance along the track comes from (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub enum DistanceSource {
    /// Visual odometry on the down camera, scaled by the sonar's height.
    #[default]
    #[serde(rename = "visual")]
    Visual,
    /// The surge-speed model driven by the commanded thrust.
    #[serde(rename = "surge-model")]
    SurgeModel,
}

impl DistanceSource {
    /// The name used in configs.
    pub fn as_str(&self) -> &'static str {
        match self {
            DistanceSource::Visual => "visual",
            DistanceSource::SurgeModel => "surge-model",
        }
    }
}

/// How stations are placed.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SurveyConfig {
    /// The longest leg (slope length), m. Default 3.
    pub leg_max_m: f64,
    /// A leg ends where the track strays this far from its chord, m (a direction change).
    /// Default 0.15.
    pub leg_tolerance_m: f64,
    /// Where the distance comes from: `visual` (default) or `surge-model`.
    pub distance: DistanceSource,
    /// Visual odometry: a frame pair whose correlation peak is lower than this is bridged
    /// by the surge model. Default 0.1.
    pub min_response: f64,
    /// Visual odometry: the shift between two frames is searched only as far as the floor
    /// can move at this speed over the ground in the time between them, at the last known
    /// camera height (a repeating floor, such as tiles, otherwise correlates one period
    /// off), m/s. Default 0.5.
    pub max_speed_mps: f64,
    /// Visual odometry: frames are averaged over blocks of this many pixels a side before
    /// the correlation. Default 1.
    pub downsample: u32,
    /// Visual odometry: the correlation looks at the centre of the (downsampled) frame, at
    /// most this many pixels a side. Default 1024 (the whole frame).
    pub crop_px: u32,
}

impl SurveyConfig {
    /// `Err((dotted key, why))` for a value that cannot place stations.
    pub fn check(&self) -> Result<(), (String, String)> {
        for (key, v) in [
            ("survey.leg_max_m", self.leg_max_m),
            ("survey.leg_tolerance_m", self.leg_tolerance_m),
            ("survey.max_speed_mps", self.max_speed_mps),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err((key.into(), format!("must be a finite number > 0, got {v}")));
            }
        }
        if !(0.0..=1.0).contains(&self.min_response) {
            return Err(("survey.min_response".into(), format!("must be in [0, 1], got {}", self.min_response)));
        }
        if !(1..=16).contains(&self.downsample) {
            return Err(("survey.downsample".into(), format!("must be 1 to 16, got {}", self.downsample)));
        }
        if !(16..=4096).contains(&self.crop_px) {
            return Err(("survey.crop_px".into(), format!("must be 16 to 4096, got {}", self.crop_px)));
        }
        Ok(())
    }
}

impl Default for SurveyConfig {
    fn default() -> Self {
        Self {
            leg_max_m: 3.0,
            leg_tolerance_m: 0.15,
            distance: DistanceSource::Visual,
            min_response: 0.1,
            max_speed_mps: 0.5,
            downsample: 1,
            crop_px: 1024,
        }
    }
}

/// One survey station: the camera's nadir as the vehicle estimated it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Station {
    /// The tick's time, s.
    pub t_s: f64,
    /// North of the first station, m (NED).
    pub n_m: f64,
    /// East of the first station, m (NED).
    pub e_m: f64,
    /// The vehicle's depth, m (positive down).
    pub depth_m: f64,
    /// Horizontal distance along the dead-reckoned track from the first station, m.
    pub along_m: f64,
}

/// A leg between two consecutive stations, as Survex's diving style reads it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Leg {
    /// The leg's slope length, m.
    pub tape_m: f64,
    /// The bearing from north, clockwise, deg (0..360).
    pub compass_deg: f64,
    /// Depth at the first station, m (positive down).
    pub from_depth_m: f64,
    /// Depth at the second station, m (positive down).
    pub to_depth_m: f64,
}

/// A point of the dead-reckoned track.
#[derive(Debug, Clone, Copy, PartialEq)]
struct TrackPoint {
    t_s: f64,
    ned_m: [f64; 3],
    along_m: f64,
}

/// What the vehicle knew at a frame's capture.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Capture {
    t_s: f64,
    attitude: Euler,
    bottom_range_m: Option<f64>,
}

/// How the visual track was made.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct VisualStats {
    /// Frame intervals measured by the camera.
    pub visual: u64,
    /// Intervals bridged by the surge model (a weak correlation, no sonar range, a missing
    /// frame).
    pub bridged: u64,
}

/// The survey being built (see the module docs).
#[derive(Debug, Clone)]
pub struct Survey {
    cfg: SurveyConfig,
    model: FollowerConfig,
    camera: Pinhole,
    /// The last tick: time, yaw.
    last: Option<(f64, f64)>,
    /// The speed model's surge speed through the water, m/s.
    u_mps: f64,
    /// The force of the last tick's sticks, N.
    force_n: f64,
    /// The body origin's position by the surge model (north, east), m.
    body_ne_m: [f64; 2],
    /// The camera's position by the surge model at the last ticks (t, north, east), for
    /// the intervals the camera cannot measure.
    surge_track: VecDeque<(f64, [f64; 2])>,
    /// The surge model's horizontal distance, m.
    surge_along_m: f64,
    /// The surge model's camera position and distance at the start, m.
    surge_start_ne_m: [f64; 2],
    surge_along_start_m: f64,
    /// The last tick's depth, m.
    depth_m: f64,
    /// The track's first tick (the first one following the line).
    started_s: Option<f64>,
    correlator: Option<PhaseCorrelator>,
    /// The camera's height over the floor at the latest delivered capture with a range, m.
    height_m: Option<f64>,
    /// The last frame's capture time.
    last_frame_s: Option<f64>,
    /// Measured shifts waiting for their captures' attitude: (t0, t1, shift).
    shifts: VecDeque<(f64, f64, ImageShift)>,
    /// The attitude and range at recent captures.
    captures: VecDeque<Capture>,
    /// The IMU's attitude and the last accepted sonar range at recent ticks.
    attitudes: VecDeque<(f64, Euler, Option<f64>)>,
    /// The camera's visual position (north, east), m, at `visual_t_s`.
    visual_ne_m: [f64; 2],
    visual_t_s: f64,
    visual_along_m: f64,
    visual_stats: VisualStats,
    /// The track since the last station (the station first).
    leg: Vec<TrackPoint>,
    stations: Vec<Station>,
}

/// Track points closer than this are not kept for the leg test, m.
const TRACK_STEP_M: f64 = 0.05;
/// The surge model's camera track is kept this long, s.
const SURGE_TRACK_S: f64 = 30.0;
/// Captures are kept this long for the shifts that need them, s.
const CAPTURES_S: f64 = 10.0;

impl Survey {
    /// An empty survey; `model` is the vehicle's surge model and camera position and height
    /// above the sonar (the follower's settings, used whichever controller flies); `camera`
    /// the down camera's intrinsics.
    pub fn new(cfg: SurveyConfig, model: FollowerConfig, camera: Pinhole) -> Self {
        Self {
            cfg,
            model,
            camera,
            last: None,
            u_mps: 0.0,
            force_n: 0.0,
            body_ne_m: [0.0, 0.0],
            surge_track: VecDeque::new(),
            surge_along_m: 0.0,
            surge_start_ne_m: [0.0, 0.0],
            surge_along_start_m: 0.0,
            depth_m: 0.0,
            started_s: None,
            correlator: None,
            height_m: None,
            last_frame_s: None,
            shifts: VecDeque::new(),
            captures: VecDeque::new(),
            attitudes: VecDeque::new(),
            visual_ne_m: [0.0, 0.0],
            visual_t_s: 0.0,
            visual_along_m: 0.0,
            visual_stats: VisualStats::default(),
            leg: Vec::new(),
            stations: Vec::new(),
        }
    }

    /// The settings.
    pub fn config(&self) -> &SurveyConfig {
        &self.cfg
    }

    /// How many frame intervals the camera measured and how many the surge model bridged.
    pub fn visual_stats(&self) -> VisualStats {
        self.visual_stats
    }

    /// Takes one control tick at `t_s`: yaw `yaw_rad` (IMU), depth `depth_m`, whether the
    /// vehicle is armed and whether it follows the line, and the surge and yaw sticks `x`,
    /// `r` sent. The speed model runs from the first armed tick, the track from the first
    /// one following the line.
    #[allow(clippy::too_many_arguments)]
    pub fn step(&mut self, t_s: f64, yaw_rad: f64, depth_m: f64, armed: bool, following: bool, x: i16, r: i16) {
        if !armed && self.last.is_none() {
            return;
        }
        self.depth_m = depth_m;
        let m = &self.model;
        if let Some((t0, yaw0)) = self.last {
            let dt = (t_s - t0).clamp(0.0, 0.5);
            let yaw_mid = yaw0 + 0.5 * wrap_pi(yaw_rad - yaw0);
            let d = self.u_mps * dt;
            self.body_ne_m[0] += d * yaw_mid.cos();
            self.body_ne_m[1] += d * yaw_mid.sin();
            self.surge_along_m += d.abs();
            let u = self.u_mps;
            let drag = m.surge_drag_lin_n_s_per_m * u + m.surge_drag_quad_n_s2_per_m2 * u * u.abs();
            self.u_mps += (self.force_n - drag) / m.surge_mass_kg.max(1e-3) * dt;
        }
        self.last = Some((t_s, yaw_rad));
        self.force_n = if armed {
            let (x, r) = (f64::from(x), f64::from(r));
            thrust_n((x + r) * m.us_per_stick) + thrust_n((x - r) * m.us_per_stick)
        } else {
            0.0
        };
        let cam = [self.body_ne_m[0] + m.camera_x_m * yaw_rad.cos(), self.body_ne_m[1] + m.camera_x_m * yaw_rad.sin()];
        self.surge_track.push_back((t_s, cam));
        while self.surge_track.front().is_some_and(|p| p.0 < t_s - SURGE_TRACK_S) {
            self.surge_track.pop_front();
        }
        if self.started_s.is_none() {
            if !following {
                return;
            }
            self.started_s = Some(t_s);
            self.surge_start_ne_m = cam;
            self.surge_along_start_m = self.surge_along_m;
            self.visual_t_s = t_s;
            self.add_point(TrackPoint { t_s, ned_m: [0.0, 0.0, depth_m], along_m: 0.0 });
            return;
        }
        if self.cfg.distance == DistanceSource::SurgeModel {
            let o = self.surge_start_ne_m;
            let p = [cam[0] - o[0], cam[1] - o[1], depth_m];
            self.add_point(TrackPoint { t_s, ned_m: p, along_m: self.surge_along_m - self.surge_along_start_m });
        }
    }

    /// Takes one down-camera frame captured at `t_s` (visual odometry).
    pub fn frame(&mut self, t_s: f64, image: &RgbImage) {
        if self.cfg.distance != DistanceSource::Visual {
            return;
        }
        let (c, ds, crop) = (&self.camera, self.cfg.downsample, self.cfg.crop_px);
        let corr = self.correlator.get_or_insert_with(|| PhaseCorrelator::new(c.width_px, c.height_px, ds, crop));
        if image.width != self.camera.width_px || image.height != self.camera.height_px {
            corr.reset();
            self.last_frame_s = None;
            return;
        }
        // how far the floor can have moved in the image since the last frame (none without
        // a height: the whole window)
        let reach_px = match (self.last_frame_s, self.height_m) {
            (Some(t0), Some(h)) => Some(self.cfg.max_speed_mps * (t_s - t0).max(0.0) * c.fx_px / h + 2.0 * ds as f64),
            _ => None,
        };
        if let (Some(shift), Some(t0)) = (corr.push_within(image, reach_px), self.last_frame_s) {
            self.shifts.push_back((t0, t_s, shift));
        }
        self.last_frame_s = Some(t_s);
    }

    /// Takes what the vehicle knew at the captures delivered in a tick, and resolves the
    /// shifts whose two captures are known.
    fn delivered(&mut self, captures: impl Iterator<Item = Capture>) {
        for c in captures {
            if let Some(r) = c.bottom_range_m.filter(|r| r.is_finite() && *r > 0.0) {
                self.height_m = Some(follower::camera_height_m(&self.model, Some(r), c.attitude));
            }
            self.captures.push_back(c);
        }
        let newest = self.captures.back().map_or(f64::NEG_INFINITY, |c| c.t_s);
        while self.captures.front().is_some_and(|c| c.t_s < newest - CAPTURES_S) {
            self.captures.pop_front();
        }
        let Some(start) = self.started_s else {
            self.shifts.retain(|s| s.1 > newest);
            return;
        };
        while let Some(&(t0, t1, shift)) = self.shifts.front() {
            if t1 > newest {
                break; // its capture is not delivered yet
            }
            self.shifts.pop_front();
            if t1 <= start {
                continue;
            }
            let find = |t: f64| self.captures.iter().find(|c| (c.t_s - t).abs() < 1e-6).copied();
            let measured = match (find(t0), find(t1)) {
                (Some(a), Some(b)) if shift.response >= self.cfg.min_response => self.visual_displacement(a, b, shift),
                _ => None,
            };
            if t0 > self.visual_t_s {
                // a gap (a frame not delivered): the surge model bridges it
                let d = self.surge_displacement(self.visual_t_s, t0);
                self.advance(t0, d, false);
            }
            let d = measured.unwrap_or_else(|| self.surge_displacement(t0.max(self.visual_t_s), t1));
            // an interval that began before the start counts from the start
            let frac = if t0 < self.visual_t_s { (t1 - self.visual_t_s) / (t1 - t0).max(1e-9) } else { 1.0 };
            self.advance(t1, [d[0] * frac, d[1] * frac], measured.is_some());
        }
    }

    /// The camera's displacement (north, east) between captures `a` and `b`, m: the floor
    /// point at the image centre in `a` is at the centre plus the shift in `b`.
    fn visual_displacement(&self, a: Capture, b: Capture, shift: ImageShift) -> Option<[f64; 2]> {
        let c = &self.camera;
        let h = |k: &Capture| {
            k.bottom_range_m
                .filter(|r| r.is_finite() && *r > 0.0)
                .map(|r| follower::camera_height_m(&self.model, Some(r), k.attitude))
        };
        let (ha, hb) = (h(&a)?, h(&b)?);
        let ga = follower::ground_point(c, a.attitude, ha, c.cx_px, c.cy_px)?;
        let gb = follower::ground_point(c, b.attitude, hb, c.cx_px + shift.dx_px, c.cy_px + shift.dy_px)?;
        let (ra, rb) = (rot(ga, a.attitude.yaw_rad), rot(gb, b.attitude.yaw_rad));
        Some([ra[0] - rb[0], ra[1] - rb[1]])
    }

    /// The surge model's camera displacement between `t0` and `t1`, m.
    fn surge_displacement(&self, t0: f64, t1: f64) -> [f64; 2] {
        let at = |t: f64| -> [f64; 2] {
            let h = &self.surge_track;
            let i = h.partition_point(|p| p.0 < t);
            match (i.checked_sub(1).and_then(|j| h.get(j)), h.get(i)) {
                (Some(a), Some(b)) => {
                    let w = ((t - a.0) / (b.0 - a.0).max(1e-12)).clamp(0.0, 1.0);
                    [a.1[0] + w * (b.1[0] - a.1[0]), a.1[1] + w * (b.1[1] - a.1[1])]
                }
                (Some(a), None) => a.1,
                (None, Some(b)) => b.1,
                (None, None) => [0.0, 0.0],
            }
        };
        let (p0, p1) = (at(t0), at(t1));
        [p1[0] - p0[0], p1[1] - p0[1]]
    }

    fn advance(&mut self, t_s: f64, d: [f64; 2], measured: bool) {
        if measured {
            self.visual_stats.visual += 1;
        } else {
            self.visual_stats.bridged += 1;
        }
        self.visual_ne_m = [self.visual_ne_m[0] + d[0], self.visual_ne_m[1] + d[1]];
        self.visual_along_m += (d[0] * d[0] + d[1] * d[1]).sqrt();
        self.visual_t_s = t_s;
        let p = [self.visual_ne_m[0], self.visual_ne_m[1], self.depth_m];
        self.add_point(TrackPoint { t_s, ned_m: p, along_m: self.visual_along_m });
    }

    fn add_point(&mut self, p: TrackPoint) {
        let Some(first) = self.leg.first().copied() else {
            self.push_station(p);
            return;
        };
        let last = *self.leg.last().expect("a leg holds its station");
        if dist3(last.ned_m, p.ned_m) < TRACK_STEP_M {
            return;
        }
        if dist3(first.ned_m, p.ned_m) >= self.cfg.leg_max_m {
            self.push_station(p);
            return;
        }
        let strays =
            self.leg[1..].iter().any(|q| off_chord_m(first.ned_m, p.ned_m, q.ned_m) > self.cfg.leg_tolerance_m);
        if strays {
            // the direction changed: the leg ends at the last point that fitted
            self.push_station(last);
            self.leg.push(p);
        } else {
            self.leg.push(p);
        }
    }

    fn push_station(&mut self, p: TrackPoint) {
        self.stations.push(Station {
            t_s: p.t_s,
            n_m: p.ned_m[0],
            e_m: p.ned_m[1],
            depth_m: p.ned_m[2],
            along_m: p.along_m,
        });
        self.leg.clear();
        self.leg.push(p);
    }

    /// The stations so far, with the end of the track as the last one (when it lies
    /// farther than the track step from the last station). Positions are relative to the
    /// first station's (which is at the body's start plus the camera offset).
    pub fn stations(&self) -> Vec<Station> {
        let mut out = self.stations.clone();
        if let (Some(first), Some(end)) = (self.leg.first(), self.leg.last()) {
            if self.leg.len() > 1 && dist3(first.ned_m, end.ned_m) >= TRACK_STEP_M {
                out.push(Station {
                    t_s: end.t_s,
                    n_m: end.ned_m[0],
                    e_m: end.ned_m[1],
                    depth_m: end.ned_m[2],
                    along_m: end.along_m,
                });
            }
        }
        if let Some(o) = out.first().copied() {
            for s in &mut out {
                s.n_m -= o.n_m;
                s.e_m -= o.e_m;
            }
        }
        out
    }

    /// The legs between consecutive stations (depths and tape to the mm, the tape never
    /// shorter than the depth change).
    pub fn legs(&self) -> Vec<Leg> {
        legs(&self.stations())
    }

    /// The survey as a Survex file: `name` becomes the survey's name (`*begin`), `header`
    /// lines are written as comments at the top.
    pub fn to_svx(&self, name: &str, header: &[String]) -> String {
        to_svx(&self.stations(), name, header)
    }
}

impl StepObserver for Survey {
    fn frame(&mut self, t_s: f64, image: &RgbImage, _obs: &LineObservation) {
        Survey::frame(self, t_s, image);
    }

    fn tick(&mut self, tick: &Tick) {
        if let (Some(sensors), Some(cmd)) = (tick.sensors, tick.decision.command.as_ref()) {
            let phase = tick.decision.status.phase;
            let armed = !matches!(phase, Phase::Disarmed | Phase::Arming);
            let m = cmd.manual;
            let (yaw, depth) = (sensors.imu.attitude.yaw_rad, tick.decision.status.depth_m);
            self.step(tick.t_s, yaw, depth, armed, phase == Phase::Follow, m.x, m.r);
        }
        if let Some(s) = tick.sensors {
            self.attitudes.push_back((tick.t_s, s.imu.attitude, tick.decision.status.bottom_m));
            while self.attitudes.front().is_some_and(|a| a.0 < tick.t_s - CAPTURES_S) {
                self.attitudes.pop_front();
            }
        }
        // a host that gives no attitude or range at capture: the ticks' nearest the capture
        let captures: Vec<Capture> = tick
            .delivered
            .iter()
            .filter_map(|o| {
                let t = o.obs.t_capture_s;
                let near = self.attitudes.iter().min_by(|a, b| (a.0 - t).abs().total_cmp(&(b.0 - t).abs())).copied();
                Some(Capture {
                    t_s: t,
                    attitude: o.attitude_at_capture.or(near.map(|n| n.1))?,
                    bottom_range_m: o.bottom_range_m.or(near.and_then(|n| n.2)),
                })
            })
            .collect();
        self.delivered(captures.into_iter());
    }
}

fn rot(v: [f64; 2], yaw_rad: f64) -> [f64; 2] {
    let (s, c) = yaw_rad.sin_cos();
    [c * v[0] - s * v[1], s * v[0] + c * v[1]]
}

/// The legs between consecutive `stations`.
pub fn legs(stations: &[Station]) -> Vec<Leg> {
    stations
        .windows(2)
        .map(|w| {
            let (a, b) = (w[0], w[1]);
            let (from_depth_m, to_depth_m) = (mm(a.depth_m), mm(b.depth_m));
            let (dn, de) = (b.n_m - a.n_m, b.e_m - a.e_m);
            let dz = to_depth_m - from_depth_m;
            // to the mm, and 1 mm longer than the depth change when it would not be longer
            // (Survex rejects a tape that is not: it compares the parsed decimals)
            let tape_m = mm((dn * dn + de * de + dz * dz).sqrt()).max(mm(dz.abs() + 0.001));
            let compass_deg = de.atan2(dn).to_degrees().rem_euclid(360.0);
            Leg { tape_m, compass_deg, from_depth_m, to_depth_m }
        })
        .collect()
}

/// [`Survey::to_svx`] for a list of stations: the first station is fixed at (0, 0, -depth)
/// (Survex: east, north, up), the legs are `*data diving`.
pub fn to_svx(stations: &[Station], name: &str, header: &[String]) -> String {
    let mut s = String::new();
    for h in header {
        let _ = writeln!(s, "; {h}");
    }
    let name: String = name.chars().map(|c| if c.is_ascii_alphanumeric() || c == '_' { c } else { '_' }).collect();
    let name = if name.is_empty() { "dive".to_string() } else { name };
    let _ = writeln!(s, "*begin {name}");
    let _ = writeln!(s, "*units tape metres");
    let _ = writeln!(s, "*units compass degrees");
    let _ = writeln!(s, "*units depth metres");
    let _ = writeln!(s, "; depth gauge readings are positive down; Survex's depth is positive up");
    let _ = writeln!(s, "*calibrate depth 0 -1");
    if let Some(first) = stations.first() {
        let _ = writeln!(s, "; the first station: where the survey started (its position is local)");
        let _ = writeln!(s, "*fix 0 0.000 0.000 {:.3}", 0.0 - mm(first.depth_m));
    }
    let _ = writeln!(s, "*data diving from to tape compass fromdepth todepth");
    for (i, (leg, st)) in legs(stations).iter().zip(stations.iter().skip(1)).enumerate() {
        let _ = writeln!(
            s,
            "{i} {} {:.3} {:.1} {:.3} {:.3} ; t {:.2} s, along {:.2} m",
            i + 1,
            leg.tape_m,
            leg.compass_deg,
            leg.from_depth_m,
            leg.to_depth_m,
            st.t_s,
            st.along_m
        );
    }
    let _ = writeln!(s, "*end {name}");
    s
}

fn mm(x: f64) -> f64 {
    (x * 1000.0).round() / 1000.0
}

fn dist3(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

/// The distance of `q` from the segment `a`-`b`, m.
fn off_chord_m(a: [f64; 3], b: [f64; 3], q: [f64; 3]) -> f64 {
    let ab = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
    let aq = [q[0] - a[0], q[1] - a[1], q[2] - a[2]];
    let l2 = ab[0] * ab[0] + ab[1] * ab[1] + ab[2] * ab[2];
    let w = if l2 > 0.0 { ((aq[0] * ab[0] + aq[1] * ab[1] + aq[2] * ab[2]) / l2).clamp(0.0, 1.0) } else { 0.0 };
    dist3(q, [a[0] + w * ab[0], a[1] + w * ab[1], a[2] + w * ab[2]])
}

#[cfg(test)]
mod tests {
    use super::*;

    fn model() -> FollowerConfig {
        FollowerConfig { camera_x_m: 0.0, ..FollowerConfig::default() }
    }

    fn surge(leg_max_m: f64, leg_tolerance_m: f64) -> SurveyConfig {
        SurveyConfig { leg_max_m, leg_tolerance_m, distance: DistanceSource::SurgeModel, ..SurveyConfig::default() }
    }

    fn camera() -> Pinhole {
        Pinhole { width_px: 320, height_px: 240, fx_px: 200.0, fy_px: 200.0, cx_px: 160.0, cy_px: 120.0 }
    }

    /// A vehicle driven straight at a constant stick reaches the speed model's steady speed,
    /// and the stations lie every `leg_max_m` along its heading.
    #[test]
    fn straight_run_gives_evenly_spaced_stations_along_the_heading() {
        let mut s = Survey::new(surge(3.0, 0.15), model(), camera());
        let yaw = 30f64.to_radians();
        for k in 0..=1200 {
            s.step(k as f64 * 0.05, yaw, 5.0, true, true, 300, 0);
        }
        let st = s.stations();
        assert!(st.len() >= 4, "{st:?}");
        for w in st.windows(2) {
            let (dn, de) = (w[1].n_m - w[0].n_m, w[1].e_m - w[0].e_m);
            assert!((de.atan2(dn) - yaw).abs() < 1e-9);
        }
        for w in st[..st.len() - 1].windows(2) {
            let d = ((w[1].n_m - w[0].n_m).powi(2) + (w[1].e_m - w[0].e_m).powi(2)).sqrt();
            assert!((3.0..3.0 + TRACK_STEP_M * 2.0).contains(&d), "{d}");
        }
        // the steady speed solves F = X_u u + X_uu u^2
        let m = model();
        let f = 2.0 * thrust_n(300.0 * m.us_per_stick);
        let (a, b) = (m.surge_drag_quad_n_s2_per_m2, m.surge_drag_lin_n_s_per_m);
        let u = (-b + (b * b + 4.0 * a * f).sqrt()) / (2.0 * a);
        let end = st.last().unwrap();
        let travelled = (end.n_m.powi(2) + end.e_m.powi(2)).sqrt();
        assert!((travelled - end.along_m).abs() < 1e-9);
        assert!((travelled / 60.0 - u).abs() < 0.02 * u, "{travelled} m in 60 s, steady {u} m/s");
    }

    /// A right-angle turn puts a station at the corner (within the tolerance).
    #[test]
    fn a_turn_ends_a_leg() {
        let mut s = Survey::new(surge(100.0, 0.1), model(), camera());
        let mut t = 0.0;
        let mut run = |s: &mut Survey, yaw: f64, secs: f64| {
            let n = (secs / 0.05) as usize;
            for _ in 0..n {
                s.step(t, yaw, 3.0, true, true, 400, 0);
                t += 0.05;
            }
        };
        run(&mut s, 0.0, 30.0);
        let corner_n = s.body_ne_m[0];
        run(&mut s, std::f64::consts::FRAC_PI_2, 30.0);
        let st = s.stations();
        assert_eq!(st.len(), 3, "{st:?}");
        assert!((st[1].n_m - corner_n).abs() < 0.3 && st[1].e_m.abs() < 0.3, "{:?} vs {corner_n}", st[1]);
    }

    /// Nothing before arming; the track starts with the line following.
    #[test]
    fn starts_following_the_line() {
        let mut s = Survey::new(surge(3.0, 0.15), model(), camera());
        for k in 0..100 {
            s.step(k as f64 * 0.05, 0.0, 0.0, false, false, 500, 0);
        }
        assert!(s.stations().is_empty());
        // armed: the speed model runs, the track waits for the line
        for k in 100..200 {
            s.step(k as f64 * 0.05, 0.0, 0.0, true, false, 400, 0);
        }
        assert!(s.stations().is_empty());
        assert!(s.u_mps > 0.1, "{}", s.u_mps);
        s.step(10.0, 0.0, 0.0, true, true, 400, 0);
        assert_eq!(s.stations().len(), 1);
        assert_eq!(s.stations()[0].along_m, 0.0);
    }

    /// A floor of random soft dots seen from `h_m` above with the camera's centre over
    /// (north, east) `at_m`, heading `yaw_rad` (image u along the heading, v to starboard).
    fn floor_view(cam: &Pinhole, at_m: [f64; 2], yaw_rad: f64, h_m: f64) -> RgbImage {
        let mut state = 0x2545_f491_4f6c_dd1du64;
        let mut rnd = || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state >> 11) as f64 / (1u64 << 53) as f64
        };
        let dots: Vec<[f64; 3]> =
            (0..6000).map(|_| [rnd() * 8.0 - 2.0, rnd() * 8.0 - 2.0, 0.01 + 0.02 * rnd()]).collect();
        let (sn, cs) = yaw_rad.sin_cos();
        let (w, h) = (cam.width_px as usize, cam.height_px as usize);
        let mut grey = vec![60.0f64; w * h];
        for d in &dots {
            // the dot in the camera's ground frame (x forward, y starboard), then in pixels
            let (dn, de) = (d[0] - at_m[0], d[1] - at_m[1]);
            let (x, y) = (cs * dn + sn * de, -sn * dn + cs * de);
            let (u, v, r) = (cam.cx_px + cam.fx_px * x / h_m, cam.cy_px + cam.fy_px * y / h_m, cam.fx_px * d[2] / h_m);
            let (u0, u1) = ((u - 3.0 * r).max(0.0) as usize, ((u + 3.0 * r).max(0.0) as usize).min(w));
            let (v0, v1) = ((v - 3.0 * r).max(0.0) as usize, ((v + 3.0 * r).max(0.0) as usize).min(h));
            for py in v0..v1 {
                for px in u0..u1 {
                    let q = ((px as f64 + 0.5 - u).powi(2) + (py as f64 + 0.5 - v).powi(2)) / (r * r);
                    grey[py * w + px] += 120.0 * (-q).exp();
                }
            }
        }
        RgbImage {
            width: cam.width_px,
            height: cam.height_px,
            data: grey.iter().flat_map(|g| [g.min(255.0) as u8; 3]).collect(),
        }
    }

    /// Visual odometry over a textured floor, level, from a known height: the track is the
    /// camera's path, and the speed model (which pushes nothing here) plays no part.
    #[test]
    fn visual_odometry_follows_the_camera_over_the_floor() {
        let cam = camera();
        let cfg = SurveyConfig { leg_max_m: 0.5, ..SurveyConfig::default() };
        let mut s = Survey::new(cfg, model(), cam);
        let (yaw, h_m, step_m) = (0.4f64, 1.2, 0.03);
        let bottom = h_m - model().camera_above_sonar_m;
        let frames = 30;
        for k in 0..=frames {
            let t = k as f64 * 0.25;
            let at = [k as f64 * step_m * yaw.cos(), k as f64 * step_m * yaw.sin()];
            s.step(t, yaw, 4.0, true, true, 0, 0);
            s.frame(t, &floor_view(&cam, at, yaw, h_m));
            let att = Euler::new(0.0, 0.0, yaw);
            s.delivered([Capture { t_s: t, attitude: att, bottom_range_m: Some(bottom) }].into_iter());
        }
        assert_eq!(s.visual_stats(), VisualStats { visual: frames, bridged: 0 });
        let end = *s.stations().last().unwrap();
        let want = frames as f64 * step_m;
        let (n, e) = (want * yaw.cos(), want * yaw.sin());
        assert!(((end.n_m - n).powi(2) + (end.e_m - e).powi(2)).sqrt() < 0.02 * want, "{end:?}, want ({n}, {e})");
        assert!((end.depth_m - 4.0).abs() < 1e-12);
        // a weak correlation (a frame of noise: nothing in common with the last) is bridged
        let mut state = 11u32;
        let n = (cam.width_px * cam.height_px * 3) as usize;
        let data = (0..n)
            .map(|_| {
                state = state.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
                (state >> 24) as u8
            })
            .collect();
        let flat = RgbImage { width: cam.width_px, height: cam.height_px, data };
        let t = 8.0;
        s.step(t, yaw, 4.0, true, true, 0, 0);
        s.frame(t, &flat);
        s.delivered(
            [Capture { t_s: t, attitude: Euler::new(0.0, 0.0, yaw), bottom_range_m: Some(bottom) }].into_iter(),
        );
        assert_eq!(s.visual_stats(), VisualStats { visual: frames, bridged: 1 });
    }

    /// The Survex text: calibration, the fixed first station, one data line per leg, a tape
    /// never shorter than the depth change, and names Survex accepts.
    #[test]
    fn svx_text() {
        let st = [
            Station { t_s: 0.0, n_m: 0.0, e_m: 0.0, depth_m: 0.0, along_m: 0.0 },
            Station { t_s: 10.0, n_m: 0.0, e_m: 0.0, depth_m: 2.0004, along_m: 0.0 },
            Station { t_s: 20.0, n_m: -1.0, e_m: 1.0, depth_m: 2.0, along_m: 1.41 },
        ];
        let svx = to_svx(&st, "cave grotto", &["made by a test".into()]);
        assert!(svx.starts_with("; made by a test\n*begin cave_grotto\n"), "{svx}");
        assert!(svx.contains("*calibrate depth 0 -1\n"));
        assert!(svx.contains("*fix 0 0.000 0.000 0.000\n"), "{svx}");
        assert!(svx.contains("*data diving from to tape compass fromdepth todepth\n"));
        // a vertical leg: 1 mm more tape than depth change
        assert!(svx.contains("\n0 1 2.001 0.0 0.000 2.000 ;"), "{svx}");
        assert!(svx.contains("\n1 2 1.414 135.0 2.000 2.000 ;"), "{svx}");
        assert!(svx.ends_with("*end cave_grotto\n"));
        for l in legs(&st) {
            assert!(l.tape_m > (l.to_depth_m - l.from_depth_m).abs());
        }
    }
}
