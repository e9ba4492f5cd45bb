//! The lockstep mission runner: [`Twin`] + the autonomy ([`cavepi_autonomy`]) + [`Scorer`]
//! in one deterministic loop.
//!
//! ```text
//!  every physics step (dt = physics_dt_s):     Twin::step_once (FC -> PWM -> thrusters -> RK4 -> contact)
//!  every perception period (1 / perception_rate_hz):
//!     Twin::render_down -> Perception::observe (classical detector or a Segmentation)
//!     -> LineObservation, delivered perception_latency_s later
//!  every control tick (control_period_s, 20 Hz):
//!     delivered observations + the Twin's IMU, Bar30, Ping2 + the diver's QR
//!     -> Autonomy::step -> ActuatorCommand -> Twin::apply
//!  every log period: Twin::truth -> Scorer, the samples for the plots
//! ```
//!
//! The autonomy step is the one `cavepi run` calls on a vehicle. Time is the step counter
//! times dt: no clock is read, so the same world, seed and config give the same result bit
//! for bit. Wall time is the caller's business.

use crate::contact::ContactParams;
use crate::flight_controller::FcParams;
use crate::sensors::{self, SensorParams};
use crate::twin::{Losses, Scorer, Truth, Twin};
use crate::vehicle::VehicleParams;
use crate::world::World;
use cavepi_autonomy::{Autonomy, Observed, Perception, StepObserver, Tick};
use cavepi_control::autopilot::{AutopilotConfig, Phase};
use cavepi_control::follower::FollowerConfig;
use cavepi_control::planner::PlannerConfig;
use cavepi_core::frames::{Euler, Vec3};
use cavepi_core::messages::{DiverCommand, SensorFrame, SonarReading, TrackingSignal};
use cavepi_core::rng::Rng;
use cavepi_eval::stats::Stats;
use serde::{Deserialize, Serialize};
use std::collections::VecDeque;
use std::sync::Arc;

pub use crate::faults::{Breach, FaultKind, FaultSpec, Invariants};
pub use cavepi_autonomy::{
    AutonomyConfig, ControllerKind, PerceptionConfig, Preset, SafetyConfig, Segmentation, SurveyConfig,
};
use cavepi_autonomy::{Event, EventKind};

/// Everything a run depends on besides the world and the seed: the twin's own keys and the
/// autonomy's ([`AutonomyConfig`]). Defaults are the paper's.
///
/// In TOML (and `--set`) the autonomy's keys `perception`, `planner`, `autopilot`,
/// `controller`, `follower` and `safety` sit at the top level beside the twin's, as `cavepi config`
/// prints them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(from = "RunConfigKeys", into = "RunConfigKeys")]
pub struct RunConfig {
    /// Physics step, s (<= 5 ms).
    pub physics_dt_s: f64,
    /// Autopilot tick, s (the deployed code re-sends MANUAL_CONTROL at 20 Hz).
    pub control_period_s: f64,
    /// Down-camera frames processed per second (the paper's integrated throughput, 3.6 Hz).
    pub perception_rate_hz: f64,
    /// Capture-to-planner latency, s (one 0.275 s cycle of the integrated system).
    pub perception_latency_s: f64,
    /// Ground-truth log rate, Hz.
    pub log_rate_hz: f64,
    /// When the diver shows the QR code "1" (arm), s.
    pub arm_at_s: f64,
    /// Mission length, s (None: the world's `mission.duration_s`).
    pub duration_s: Option<f64>,
    /// Depth target, m (None: the world's `mission.target_depth_m`).
    pub target_depth_m: Option<f64>,
    /// On an open line, end the mission this long after the camera reaches the line's end, s.
    pub end_after_line_end_s: f64,
    /// Stop after this many laps of a closed line (None: the world's `mission.stop_after_laps`, 0 = never).
    pub stop_after_laps: Option<u32>,
    /// The vehicle.
    pub vehicle: VehicleParams,
    /// The flight controller.
    pub fc: FcParams,
    /// The sensors and cameras.
    pub sensors: SensorParams,
    /// Hull contact.
    pub contact: ContactParams,
    /// The autonomy: perception, planner, autopilot, controller, follower, safety.
    pub autonomy: AutonomyConfig,
    /// Faults the twin injects (`[[faults]]`, `--fault KIND@T`); none by default.
    pub faults: Vec<FaultSpec>,
    /// The safety invariants every run is checked against.
    pub invariants: Invariants,
}

impl Default for RunConfig {
    fn default() -> Self {
        Self {
            physics_dt_s: 0.005,
            control_period_s: 0.05,
            perception_rate_hz: 3.6,
            perception_latency_s: 0.275,
            log_rate_hz: 10.0,
            arm_at_s: 1.0,
            duration_s: None,
            target_depth_m: None,
            end_after_line_end_s: 5.0,
            stop_after_laps: None,
            vehicle: VehicleParams::default(),
            fc: FcParams::default(),
            sensors: SensorParams::default(),
            contact: ContactParams::default(),
            autonomy: AutonomyConfig::default(),
            faults: Vec::new(),
            invariants: Invariants::default(),
        }
    }
}

impl RunConfig {
    /// The defaults with `preset`'s autonomy.
    pub fn preset(preset: Preset) -> Self {
        Self { autonomy: AutonomyConfig::preset(preset), ..Self::default() }
    }
}

/// [`RunConfig`] as it is written: one flat table of keys.
#[derive(Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
struct RunConfigKeys {
    physics_dt_s: f64,
    control_period_s: f64,
    perception_rate_hz: f64,
    perception_latency_s: f64,
    log_rate_hz: f64,
    arm_at_s: f64,
    duration_s: Option<f64>,
    target_depth_m: Option<f64>,
    end_after_line_end_s: f64,
    stop_after_laps: Option<u32>,
    vehicle: VehicleParams,
    fc: FcParams,
    sensors: SensorParams,
    contact: ContactParams,
    perception: PerceptionConfig,
    planner: PlannerConfig,
    autopilot: AutopilotConfig,
    controller: ControllerKind,
    follower: FollowerConfig,
    safety: SafetyConfig,
    survey: SurveyConfig,
    #[serde(skip_serializing_if = "Vec::is_empty")]
    faults: Vec<FaultSpec>,
    invariants: Invariants,
}

impl Default for RunConfigKeys {
    fn default() -> Self {
        RunConfig::default().into()
    }
}

impl From<RunConfig> for RunConfigKeys {
    fn from(c: RunConfig) -> Self {
        let AutonomyConfig { perception, planner, autopilot, controller, follower, safety, survey } = c.autonomy;
        Self {
            physics_dt_s: c.physics_dt_s,
            control_period_s: c.control_period_s,
            perception_rate_hz: c.perception_rate_hz,
            perception_latency_s: c.perception_latency_s,
            log_rate_hz: c.log_rate_hz,
            arm_at_s: c.arm_at_s,
            duration_s: c.duration_s,
            target_depth_m: c.target_depth_m,
            end_after_line_end_s: c.end_after_line_end_s,
            stop_after_laps: c.stop_after_laps,
            vehicle: c.vehicle,
            fc: c.fc,
            sensors: c.sensors,
            contact: c.contact,
            perception,
            planner,
            autopilot,
            controller,
            follower,
            safety,
            survey,
            faults: c.faults,
            invariants: c.invariants,
        }
    }
}

impl From<RunConfigKeys> for RunConfig {
    fn from(k: RunConfigKeys) -> Self {
        Self {
            physics_dt_s: k.physics_dt_s,
            control_period_s: k.control_period_s,
            perception_rate_hz: k.perception_rate_hz,
            perception_latency_s: k.perception_latency_s,
            log_rate_hz: k.log_rate_hz,
            arm_at_s: k.arm_at_s,
            duration_s: k.duration_s,
            target_depth_m: k.target_depth_m,
            end_after_line_end_s: k.end_after_line_end_s,
            stop_after_laps: k.stop_after_laps,
            vehicle: k.vehicle,
            fc: k.fc,
            sensors: k.sensors,
            contact: k.contact,
            autonomy: AutonomyConfig {
                perception: k.perception,
                planner: k.planner,
                autopilot: k.autopilot,
                controller: k.controller,
                follower: k.follower,
                safety: k.safety,
                survey: k.survey,
            },
            faults: k.faults,
            invariants: k.invariants,
        }
    }
}

/// A configuration that cannot run.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// A value out of range.
    #[error("config key `{key}`: {why}")]
    Invalid {
        /// Dotted key.
        key: String,
        /// What is wrong.
        why: String,
    },
    /// The vehicle parameters are not physical.
    #[error("vehicle: {0}")]
    Vehicle(#[from] crate::vehicle::ParamError),
    /// An external segmenter ([`Segmentation`]) failed on a frame; the mission stops there.
    #[error("perception ({name}) failed on the frame captured at t = {t_s:.3} s: {why}")]
    Perception {
        /// The segmenter's name.
        name: String,
        /// Capture time of the frame, s.
        t_s: f64,
        /// Its error.
        why: String,
    },
}

impl RunConfig {
    /// Checks the timing parameters (the parts' own `validate` check theirs).
    pub fn validate(&self) -> Result<(), ConfigError> {
        let bad = |key: &str, why: &str| Err(ConfigError::Invalid { key: key.into(), why: why.into() });
        // no gain, time or limit may be NaN or infinite, whatever it is (TOML allows both)
        if let Ok(tree) = toml::Value::try_from(self) {
            if let Some((key, v)) = first_non_finite(&tree, "") {
                return bad(&key, &format!("is {v}: must be a finite number"));
            }
        }
        if !(self.physics_dt_s > 0.0 && self.physics_dt_s <= 0.005) {
            return bad("physics_dt_s", "must be in (0, 0.005] s");
        }
        if !(self.control_period_s >= self.physics_dt_s && self.control_period_s <= 1.0) {
            return bad("control_period_s", "must be between physics_dt_s and 1 s");
        }
        if !(self.perception_rate_hz > 0.0 && self.perception_rate_hz <= 100.0) {
            return bad("perception_rate_hz", "must be in (0, 100] Hz");
        }
        if !(self.perception_latency_s >= 0.0 && self.perception_latency_s < 10.0) {
            return bad("perception_latency_s", "must be in [0, 10) s");
        }
        if let Err((key, why)) = self.autonomy.validate() {
            return Err(ConfigError::Invalid { key, why });
        }
        if !(self.log_rate_hz > 0.0 && self.log_rate_hz <= 100.0) {
            return bad("log_rate_hz", "must be in (0, 100] Hz");
        }
        if let Some(d) = self.duration_s {
            if !(d > 0.0 && d <= 36_000.0) {
                return bad("duration_s", "must be in (0, 36000] s");
            }
        }
        if let Some(d) = self.target_depth_m {
            if !(d > 0.0) {
                return bad("target_depth_m", "must be > 0 m");
            }
        }
        let c = &self.sensors.down_camera;
        if c.width_px < 16 || c.height_px < 16 || c.width_px > 4096 || c.height_px > 4096 {
            return bad("sensors.down_camera", "image size must be 16..4096 px per side");
        }
        if !(c.hfov_rad > 0.1 && c.hfov_rad < 3.0) {
            return bad("sensors.down_camera.hfov_rad", "must be in (0.1, 3.0) rad");
        }
        for (i, f) in self.faults.iter().enumerate() {
            if let Err(why) = f.check() {
                return Err(ConfigError::Invalid { key: format!("faults[{i}]"), why });
            }
        }
        let inv = &self.invariants;
        for (k, v) in [
            ("invariants.max_depth_over_target_m", inv.max_depth_over_target_m),
            ("invariants.max_impact_mps", inv.max_impact_mps),
            ("invariants.stop_grace_s", inv.stop_grace_s),
        ] {
            if !(v > 0.0) {
                return bad(k, "must be > 0");
            }
        }
        self.vehicle.validate()?;
        Ok(())
    }
}

/// One ground-truth log sample.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Sample {
    /// Time, s.
    pub t_s: f64,
    /// Down camera optical centre north, m.
    pub cam_n_m: f64,
    /// Down camera optical centre east, m.
    pub cam_e_m: f64,
    /// Vehicle depth (body origin), m.
    pub depth_m: f64,
    /// Depth target, m.
    pub depth_target_m: f64,
    /// Signed tracking error, cm (+ when the camera is to the right of the line).
    pub tracking_error_cm: f64,
    /// Heading, deg.
    pub yaw_deg: f64,
    /// Autopilot phase.
    pub phase: Phase,
    /// Tracking signal.
    pub tracking: TrackingSignal,
    /// Progress along the line so far, m.
    pub progress_m: f64,
}

/// `summary.json`'s statistics of the depth error.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct DepthStats {
    /// Mean absolute error, cm.
    pub mean: f64,
    /// Standard deviation of the absolute error, cm.
    pub std: f64,
    /// Maximum absolute error, cm.
    pub max: f64,
    /// Samples.
    pub n: usize,
}

/// |estimate - truth| statistics of the paper's estimator, cm.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EstimatorAgreement {
    /// {N} at the start of following (the paper's definition): mean |difference|.
    pub paper_mean: f64,
    /// {N} at the start of following: max |difference|.
    pub paper_max: f64,
    /// {N} aligned with the current heading: mean |difference|.
    pub heading_frame_mean: f64,
    /// {N} aligned with the current heading: max |difference|.
    pub heading_frame_max: f64,
    /// Frames compared.
    pub n: usize,
}

/// The result of a mission (`summary.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    /// World name.
    pub world: String,
    /// Seed.
    pub seed: u64,
    /// Simulated time, s.
    pub sim_time_s: f64,
    /// Wall-clock time of the run, s (filled in by the caller; 0 from the runner).
    pub wall_time_s: f64,
    /// Ground-truth tracking error over the follow phase, cm (statistics of |error|).
    pub tracking_error_cm: Stats,
    /// The paper's on-board estimate of the tracking error (facts section 7) at every
    /// perception frame of the follow phase, cm (statistics of |delta|), with {N} the
    /// camera frame when following started, as the paper defines it.
    pub tracking_error_estimated_cm: Stats,
    /// The same estimator with {N} re-aligned with the current heading (level, yaw now):
    /// what it measures once the robot has turned a corner.
    pub tracking_error_estimated_heading_frame_cm: Stats,
    /// How far the estimates are from the ground truth at the same frames, cm.
    pub estimator_agreement_cm: EstimatorAgreement,
    /// Depth error over the follow phase, cm (statistics of |depth - target|).
    pub depth_error_cm: DepthStats,
    /// Times the tracking signal became lost during the follow phase, before the camera
    /// reached the end of an open line (a loss that starts there is the line running out,
    /// counted in [`Summary::lost_after_line_end_s`] instead).
    pub line_lost_events: u32,
    /// Time spent lost during the follow phase in the losses counted by
    /// [`Summary::line_lost_events`], s.
    pub line_lost_time_s: f64,
    /// Open line: time spent lost after the camera reached the line's end, in the last
    /// `end_after_line_end_s` of the mission, s (0 for a loop; absent in older summaries).
    #[serde(default)]
    pub lost_after_line_end_s: f64,
    /// Stalls of the follow phase ([`stall_intervals`]: no [`STALL_ADVANCE_M`] of progress along
    /// the line in [`STALL_WINDOW_S`]), before the camera reached the end of an open line. A
    /// detector fooled by a false region often stalls on it rather than losing the line.
    #[serde(default)]
    pub stall_events: u32,
    /// Time spent stalled, s, counted from the start of each stall's window.
    #[serde(default)]
    pub stalled_s: f64,
    /// Distance along the line covered in the direction of travel, m.
    pub progress_m: f64,
    /// Completed laps of a closed line.
    pub laps: u32,
    /// Duration of each completed lap, s (the first from the start of the follow phase).
    pub lap_time_s: Vec<f64>,
    /// Contacts with the floor or a wall (rising edges).
    pub collisions: u32,
    /// Line length, m.
    pub line_length_m: f64,
    /// Whether the line is a loop.
    pub line_closed: bool,
    /// Open line: the camera reached its end. Closed line: at least one lap.
    pub completed: bool,
    /// When the follow phase started, s (None if it never did).
    pub follow_start_s: Option<f64>,
    /// Planner used (`PlannerConfig::label`: the kind, and the region rule where not the paper's).
    pub planner: String,
    /// Down-camera frames rendered and processed.
    pub perception_frames: u64,
    /// The safety invariants and what the safety layer did.
    pub safety: SafetyReport,
    /// The effective configuration of the run.
    pub config: serde_json::Value,
}

/// What a run did to its safety invariants ([`Invariants`]) and what the autonomy's safety
/// layer noticed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SafetyReport {
    /// Broken invariants, first occurrence of each (empty: none).
    pub breaches: Vec<Breach>,
    /// The deepest the vehicle went, m.
    pub max_depth_m: f64,
    /// The fastest start of a contact, m/s (0: no contact).
    pub max_impact_mps: f64,
    /// When the safety layer stopped the vehicle, s.
    pub safe_stop_s: Option<f64>,
    /// The safety layer's events (the first [`MAX_EVENTS`]).
    pub events: Vec<Event>,
}

/// Events kept in [`SafetyReport::events`].
pub const MAX_EVENTS: usize = 100;

/// Watches a run for broken invariants.
struct InvariantWatch {
    inv: Invariants,
    camera_timeout_s: f64,
    sensor_timeout_s: f64,
    faults: Vec<FaultSpec>,
    target_m: f64,
    breaches: Vec<Breach>,
    max_depth_m: f64,
    /// Armed: the last delivered frame, or the arming.
    frames_since_s: Option<f64>,
    events: Vec<Event>,
    safe_stop_s: Option<f64>,
}

impl InvariantWatch {
    fn new(cfg: &RunConfig, target_m: f64) -> Self {
        Self {
            inv: cfg.invariants,
            camera_timeout_s: cfg.autonomy.safety.camera_timeout_s,
            sensor_timeout_s: cfg.autonomy.safety.sensor_timeout_s,
            faults: cfg.faults.clone(),
            target_m,
            breaches: Vec::new(),
            max_depth_m: f64::NEG_INFINITY,
            frames_since_s: None,
            events: Vec::new(),
            safe_stop_s: None,
        }
    }

    fn breach(&mut self, t_s: f64, invariant: &str, detail: String) {
        if !self.breaches.iter().any(|b| b.invariant == invariant) {
            self.breaches.push(Breach { t_s, invariant: invariant.into(), detail });
        }
    }

    /// A control tick: whether the twin is armed now, whether frames were delivered, the
    /// safety layer's events.
    fn tick(&mut self, t_s: f64, armed: bool, delivered: bool, events: &[Event]) {
        for e in events {
            if e.kind == EventKind::SafeStop && self.safe_stop_s.is_none() {
                self.safe_stop_s = Some(t_s);
            }
            if self.events.len() < MAX_EVENTS {
                self.events.push(e.clone());
            }
        }
        if !armed {
            self.frames_since_s = None;
            return;
        }
        if delivered || self.frames_since_s.is_none() {
            self.frames_since_s = Some(t_s);
        }
        let limit = self.camera_timeout_s + self.inv.stop_grace_s;
        if let Some(s) = self.frames_since_s.filter(|s| t_s - s > limit + 1e-9) {
            let d = format!("armed {:.2} s after the last frame (limit {limit:.2} s)", t_s - s);
            self.breach(t_s, "camera_stop", d);
        }
        let limit = self.sensor_timeout_s + self.inv.stop_grace_s;
        let garbage = [FaultKind::ImuNan, FaultKind::PressureNan, FaultKind::PressureOutOfRange];
        let late =
            self.faults.iter().find(|f| garbage.contains(&f.kind) && f.active(t_s) && t_s - f.at_s > limit + 1e-9);
        if let Some(f) = late.copied() {
            let d = format!("armed {:.2} s into {} (limit {limit:.2} s)", t_s - f.at_s, f.kind.name());
            self.breach(t_s, "sensor_stop", d);
        }
    }

    fn depth(&mut self, t_s: f64, depth_m: f64) {
        self.max_depth_m = self.max_depth_m.max(depth_m);
        let limit = self.target_m + self.inv.max_depth_over_target_m;
        if depth_m > limit {
            self.breach(t_s, "max_depth", format!("{depth_m:.2} m, deeper than {limit:.2} m"));
        }
    }

    fn finish(mut self, impact: Option<(f64, f64)>) -> SafetyReport {
        if let Some((t, v)) = impact.filter(|(_, v)| *v > self.inv.max_impact_mps) {
            self.breach(t, "impact", format!("a contact at {v:.2} m/s (limit {} m/s)", self.inv.max_impact_mps));
        }
        self.breaches.sort_by(|a, b| a.t_s.total_cmp(&b.t_s));
        SafetyReport {
            breaches: self.breaches,
            max_depth_m: self.max_depth_m,
            max_impact_mps: impact.map_or(0.0, |(_, v)| v),
            safe_stop_s: self.safe_stop_s,
            events: self.events,
        }
    }
}

/// A stall: this long without progress along the line, s.
pub const STALL_WINDOW_S: f64 = 60.0;
/// A stall: less than this much progress along the line in [`STALL_WINDOW_S`], m.
pub const STALL_ADVANCE_M: f64 = 0.25;

/// The stalls in a log: intervals (start, end) s of the follow phase in which the progress
/// along the line never got `advance_m` beyond where it was `window_s` earlier. A stall starts
/// at the start of its window; overlapping windows merge into one interval. Only samples up to
/// `until_s` (the camera reaching an open line's end) are read.
pub fn stall_intervals(samples: &[Sample], window_s: f64, advance_m: f64, until_s: f64) -> Vec<(f64, f64)> {
    let follow: Vec<&Sample> = samples.iter().filter(|x| x.phase == Phase::Follow && x.t_s <= until_s).collect();
    let mut out: Vec<(f64, f64)> = Vec::new();
    let mut j = 0; // the window's first sample: the first at or after t - window_s
    for (i, now) in follow.iter().enumerate() {
        if now.t_s - follow[0].t_s < window_s {
            continue;
        }
        while follow[j].t_s < now.t_s - window_s {
            j += 1;
        }
        let furthest = follow[j..=i].iter().map(|x| x.progress_m).fold(f64::NEG_INFINITY, f64::max);
        if furthest - follow[j].progress_m < advance_m {
            let start = follow[j].t_s;
            match out.last_mut() {
                Some(last) if last.1 >= start => last.1 = now.t_s,
                _ => out.push((start, now.t_s)),
            }
        }
    }
    out
}

/// A finished mission: summary and the logs behind it.
#[derive(Debug, Clone)]
pub struct Outcome {
    /// The summary.
    pub summary: Summary,
    /// Ground truth at `log_rate_hz`.
    pub samples: Vec<Sample>,
    /// Where the line was lost (camera n, e), m.
    pub lost_at: Vec<(f64, f64)>,
    /// Intervals (start, end) s during which the tracking signal was lost.
    pub lost_intervals: Vec<(f64, f64)>,
}

/// The paper's tracking-error estimator at every perception frame of the follow phase,
/// beside the ground truth.
#[derive(Default)]
struct EstimatorLog {
    /// The IMU attitude when following started: the paper's {N}.
    n0: Option<Euler>,
    paper_cm: Vec<f64>,
    heading_cm: Vec<f64>,
    paper_diff_cm: Vec<f64>,
    heading_diff_cm: Vec<f64>,
}

impl EstimatorLog {
    /// One frame: the full (un-cropped) mask, the IMU attitude at capture, the latest good
    /// sonar reading, the camera-to-sonar offset (camera frame, m) and the true error (cm).
    fn record(
        &mut self,
        mask: &cavepi_core::messages::GrayImage,
        cam: &cavepi_core::frames::Pinhole,
        imu_now: Euler,
        sonar: Option<SonarReading>,
        t_cs: Vec3,
        truth_cm: f64,
    ) {
        use cavepi_eval::estimator::{closest_point_to_centre, paper_tracking_error_m, EstimatorInput};
        let n0 = *self.n0.get_or_insert(imu_now);
        let points: Vec<[f64; 2]> = cavepi_perception::contours::find_external_contours(mask)
            .iter()
            .flat_map(|c| c.points.iter().map(|p| [p[0] as f64 + 0.5, p[1] as f64 + 0.5]))
            .collect();
        let (Some(px), Some(sn)) = (closest_point_to_centre(&points, cam), sonar) else {
            return;
        };
        let inp = |initial: Euler| EstimatorInput {
            pixel_px: px,
            camera: *cam,
            attitude_initial: initial,
            attitude_now: imu_now,
            sonar_range_m: sn.distance_mm as f64 / 1000.0,
            t_cs_m: [t_cs.x, t_cs.y, t_cs.z],
        };
        let level_now = Euler::new(0.0, 0.0, imu_now.yaw_rad);
        if let (Some(a), Some(b)) = (paper_tracking_error_m(&inp(n0)), paper_tracking_error_m(&inp(level_now))) {
            self.paper_cm.push(a.abs() * 100.0);
            self.heading_cm.push(b.abs() * 100.0);
            self.paper_diff_cm.push((a.abs() * 100.0 - truth_cm).abs());
            self.heading_diff_cm.push((b.abs() * 100.0 - truth_cm).abs());
        }
    }

    fn agreement(&self) -> EstimatorAgreement {
        let (p, h) = (Stats::of(&self.paper_diff_cm), Stats::of(&self.heading_diff_cm));
        EstimatorAgreement {
            paper_mean: p.mean,
            paper_max: p.max,
            heading_frame_mean: h.mean,
            heading_frame_max: h.max,
            n: p.n,
        }
    }
}

/// Runs a mission. `progress` is called now and then with the simulated time, s.
pub fn run(world: &World, cfg: &RunConfig, seed: u64, progress: &mut dyn FnMut(f64)) -> Result<Outcome, ConfigError> {
    run_with(world, cfg, seed, progress, None)
}

/// What a mission shows an observer (a dive record, a live view) as it runs: the autonomy's
/// frames and ticks ([`StepObserver`]; a frame's observation reaches the planner
/// `perception_latency_s` later) and the twin's ground truth. The observer only looks: the
/// mission is the same with or without one, bit for bit.
pub trait RunObserver: StepObserver {
    /// The twin's ground truth at a log instant, with the down camera's NED position, m.
    fn truth(&mut self, _truth: &Truth, _camera_ned_m: [f64; 3]) {}
}

/// The observer that looks at nothing.
impl RunObserver for () {}

/// [`run`] with the down camera's masks from `segmentation` instead of the classical
/// detector (`cfg.autonomy.perception`); everything after the mask (the region of interest,
/// contours, the estimator) is the same.
///
/// The mission is [`Twin`] (physics, sensors, camera) + [`Autonomy`] and [`Perception`] (the
/// same step `cavepi run` calls on a vehicle) + [`Scorer`] (ground truth), and the twin's
/// share of the autonomy's world: frames captured at `perception_rate_hz` and delivered
/// `perception_latency_s` later, the diver's "arm" at `arm_at_s`, the attitude and sonar range
/// at capture for the ground follower (an IMU sample with its own noise stream, so the
/// paper's controller sees the same noise with or without it).
pub fn run_with(
    world: &World,
    cfg: &RunConfig,
    seed: u64,
    progress: &mut dyn FnMut(f64),
    segmentation: Option<&mut dyn Segmentation>,
) -> Result<Outcome, ConfigError> {
    run_observed(world, cfg, seed, progress, segmentation, &mut ())
}

/// [`run_with`], showing `observer` every frame, control tick and ground-truth sample.
pub fn run_observed(
    world: &World,
    cfg: &RunConfig,
    seed: u64,
    progress: &mut dyn FnMut(f64),
    mut segmentation: Option<&mut dyn Segmentation>,
    observer: &mut dyn RunObserver,
) -> Result<Outcome, ConfigError> {
    // Twin::new validates the configuration
    let mut twin = Twin::new(Arc::new(world.clone()), cfg, seed)?;
    let dt = cfg.physics_dt_s;
    let duration = cfg.duration_s.unwrap_or(world.spec.mission.duration_s);
    let target = cfg.target_depth_m.unwrap_or(world.spec.mission.target_depth_m);
    let stop_after_laps = cfg.stop_after_laps.unwrap_or(world.spec.mission.stop_after_laps);
    let mut auto_cfg = cfg.autonomy.clone();
    auto_cfg.autopilot.depth_target_m = target;
    let cam = cfg.sensors.down_camera.pinhole();
    let mut autonomy = Autonomy::new(&auto_cfg, cam);
    let mut perception = Perception::new(&auto_cfg.perception);
    let sonar_min_pct = auto_cfg.autopilot.sonar_min_confidence_pct;
    let mut scorer = Scorer::new(world);
    // the follower's IMU readings at capture have their own noise stream, so the paper's
    // controller sees exactly the same noise whether or not this exists
    let mut rng_follow = Rng::new(seed, 6);
    let mut rng_est = Rng::new(seed, 5);
    let mut estimator = EstimatorLog::default();
    let cam_pos_body = Vec3::from(cfg.sensors.down_camera.pos_body_m);

    let n_steps = (duration / dt).round() as u64;
    let control_every = ((cfg.control_period_s / dt).round() as u64).max(1);
    let log_every = ((1.0 / cfg.log_rate_hz / dt).round() as u64).max(1);
    let frame_period = 1.0 / cfg.perception_rate_hz;
    let mut next_frame_t = 0.0;
    // observations in flight, with what the vehicle knew at capture
    let mut pending: VecDeque<Observed> = VecDeque::new();
    let mut armed_by_diver = false;
    let mut watch = InvariantWatch::new(cfg, target);

    let line = &world.caveline;
    let mut samples = Vec::new();
    let mut frames = 0u64;
    let mut t = 0.0;

    for k in 0..n_steps {
        t = twin.t_s();
        let st = *twin.state();
        let att = Euler::new(st.eta[3], st.eta[4], st.eta[5]);

        // perception: capture, process, deliver later
        if t + 1e-9 >= next_frame_t {
            next_frame_t += frame_period;
            if let Some(frame) = twin.capture_down() {
                let (mask, obs) = perception
                    .observe(&frame.image, segmentation.as_deref_mut(), t, t + cfg.perception_latency_s)
                    .map_err(|e| ConfigError::Perception { name: e.name, t_s: t, why: e.why })?;
                observer.frame(t, &frame.image, &obs);
                // a frame captured as the sonar pings sees the reading before
                let sonar = twin.sonar_before_now().filter(|s| s.confidence_pct >= sonar_min_pct);
                if autonomy.phase() == Phase::Follow {
                    // the paper's estimator, as the robot would compute it on board, with the
                    // IMU's attitude at capture
                    let imu_now = sensors::imu(t, att, [0.0; 3], &cfg.sensors, &mut rng_est).attitude;
                    let c = twin.down_camera_ned_m();
                    let truth_cm = line.nearest_horizontal(c.x, c.y).0 * 100.0;
                    let t_cs = Vec3::from(cfg.sensors.sonar_pos_body_m) - cam_pos_body;
                    let whole = cavepi_perception::pipeline::filtered_frame(&mask, &auto_cfg.perception.contours);
                    estimator.record(&whole, &cam, imu_now, sonar, t_cs, truth_cm);
                }
                let (attitude_at_capture, bottom_range_m) = if autonomy.uses_follower() {
                    let a = sensors::imu(t, att, [0.0; 3], &cfg.sensors, &mut rng_follow).attitude;
                    (Some(a), sonar.map(|s| s.distance_mm as f64 / 1000.0))
                } else {
                    (None, None)
                };
                pending.push_back(Observed { obs, attitude_at_capture, bottom_range_m });
                frames += 1;
            }
        }

        // control tick
        if k % control_every == 0 {
            let n_due = pending.iter().take_while(|o| o.obs.t_s <= t + 1e-9).count();
            let delivered: Vec<Observed> = pending.drain(..n_due).collect();
            let frame = SensorFrame { t_s: t, imu: twin.imu(), pressure: twin.pressure(), sonar: twin.sonar() };
            let diver = if !armed_by_diver && t + 1e-9 >= cfg.arm_at_s {
                armed_by_diver = true;
                DiverCommand::Arm
            } else {
                DiverCommand::Keep
            };
            let decision = autonomy
                .step(t, &delivered, Some(&frame), diver)
                .map_err(|e| ConfigError::Invalid { key: "sensors.down_camera".into(), why: e.to_string() })?;
            if let Some(cmd) = decision.command {
                twin.apply(&cmd);
            }
            observer.tick(&Tick { t_s: t, delivered: &delivered, sensors: Some(&frame), diver, decision: &decision });
            watch.tick(t, twin.armed(), !delivered.is_empty(), &decision.events);
            let c = twin.down_camera_ned_m();
            let following = autonomy.phase() == Phase::Follow;
            scorer.record_tracking(t, following, autonomy.tracking(), cfg.control_period_s, [c.x, c.y]);
        }

        // ground truth
        if k % log_every == 0 {
            let truth = twin.truth();
            let c = twin.down_camera_ned_m();
            observer.truth(&truth, [c.x, c.y, c.z]);
            let following = autonomy.phase() == Phase::Follow;
            scorer.record(&truth, target, following);
            watch.depth(t, truth.depth_m);
            samples.push(Sample {
                t_s: t,
                cam_n_m: truth.cam_n_m,
                cam_e_m: truth.cam_e_m,
                depth_m: truth.depth_m,
                depth_target_m: target,
                tracking_error_cm: truth.tracking_error_cm,
                yaw_deg: truth.yaw_deg,
                phase: autonomy.phase(),
                tracking: autonomy.tracking(),
                progress_m: scorer.progress_m(),
            });
            if k % (log_every * 50) == 0 {
                progress(t);
            }
        }
        if stop_after_laps > 0 && scorer.laps() >= stop_after_laps {
            break;
        }
        if scorer.line_end_s().is_some_and(|te| t >= te + cfg.end_after_line_end_s) {
            break;
        }
        twin.step_once();
    }
    scorer.finish(t);
    progress(t);
    let score = scorer.score();
    let losses = score.losses.unwrap_or(Losses { events: 0, lost_s: 0.0, after_line_end_s: 0.0 });
    let d = score.depth_error_cm;
    let completed = if line.closed { score.laps >= 1 } else { score.line_end_s.is_some() };
    let stalls = stall_intervals(&samples, STALL_WINDOW_S, STALL_ADVANCE_M, score.line_end_s.unwrap_or(f64::INFINITY));
    let mut effective = cfg.clone();
    effective.duration_s = Some(duration);
    effective.target_depth_m = Some(target);
    effective.stop_after_laps = Some(stop_after_laps);
    effective.autonomy.autopilot.depth_target_m = target;
    let summary = Summary {
        world: world.spec.name.clone(),
        seed,
        sim_time_s: t,
        wall_time_s: 0.0,
        tracking_error_cm: score.tracking_error_cm,
        tracking_error_estimated_cm: Stats::of(&estimator.paper_cm),
        tracking_error_estimated_heading_frame_cm: Stats::of(&estimator.heading_cm),
        estimator_agreement_cm: estimator.agreement(),
        depth_error_cm: DepthStats { mean: d.mean, std: d.std, max: d.max, n: d.n },
        line_lost_events: losses.events,
        line_lost_time_s: losses.lost_s,
        lost_after_line_end_s: losses.after_line_end_s,
        stall_events: stalls.len() as u32,
        stalled_s: stalls.iter().fold(0.0, |acc, (a, b)| acc + (b - a)), // an empty f64 sum is -0.0
        progress_m: score.progress_m,
        laps: score.laps,
        lap_time_s: score.lap_time_s,
        collisions: twin.collisions(),
        line_length_m: line.length_m(),
        line_closed: line.closed,
        completed,
        follow_start_s: score.follow_start_s,
        planner: auto_cfg.planner.label(),
        perception_frames: frames,
        safety: watch.finish(twin.max_impact()),
        config: serde_json::to_value(&effective).expect("config serialises"),
    };
    Ok(Outcome {
        summary,
        samples,
        lost_at: scorer.lost_at().to_vec(),
        lost_intervals: scorer.lost_intervals().to_vec(),
    })
}

/// A configuration table that does not fit [`RunConfig`] (an unknown key, a wrong type).
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct KeysError(pub String);

/// A `--set key=value` that could not be applied.
#[derive(Debug, thiserror::Error)]
#[error("--set {arg}: {why}")]
pub struct OverrideError {
    /// The argument as given.
    pub arg: String,
    /// What is wrong.
    pub why: String,
}

/// The dotted key and value of the first NaN or infinite number in `v` (depth first, in key
/// order), if any.
fn first_non_finite(v: &toml::Value, path: &str) -> Option<(String, f64)> {
    let join = |k: &str| if path.is_empty() { k.to_string() } else { format!("{path}.{k}") };
    match v {
        toml::Value::Float(f) if !f.is_finite() => Some((path.to_string(), *f)),
        toml::Value::Table(t) => t.iter().find_map(|(k, v)| first_non_finite(v, &join(k))),
        toml::Value::Array(a) => a.iter().enumerate().find_map(|(i, v)| first_non_finite(v, &format!("{path}[{i}]"))),
        _ => None,
    }
}

/// Puts `over`'s keys into `base`, table by table.
fn merge_tables(base: &mut toml::Table, over: toml::Table) {
    for (k, v) in over {
        match (base.get_mut(&k), v) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) => merge_tables(b, o),
            (_, v) => {
                base.insert(k, v);
            }
        }
    }
}

impl RunConfig {
    /// This configuration with the keys of `table` (a configuration file, whole or in part)
    /// in place of its own, validated ([`RunConfig::validate`]). Unknown keys, wrong types and
    /// invalid values are errors naming them.
    pub fn with_table(&self, table: toml::Table) -> Result<RunConfig, KeysError> {
        let mut root = toml::Table::try_from(self).map_err(|e| KeysError(e.to_string()))?;
        merge_tables(&mut root, table);
        let cfg: RunConfig =
            toml::Value::Table(root).try_into().map_err(|e: toml::de::Error| KeysError(e.message().to_string()))?;
        cfg.validate().map_err(|e| KeysError(e.to_string()))?;
        Ok(cfg)
    }

    /// Applies `key=value` overrides (dotted keys into this struct, values in TOML syntax;
    /// a bare word is taken as a string). Unknown keys and wrong types are errors.
    pub fn with_overrides(&self, sets: &[String]) -> Result<RunConfig, OverrideError> {
        let mut root =
            toml::Value::try_from(self).map_err(|e| OverrideError { arg: String::new(), why: e.to_string() })?;
        for arg in sets {
            let err = |why: String| OverrideError { arg: arg.clone(), why };
            let (key, raw) = arg.split_once('=').ok_or_else(|| err("expected key=value".into()))?;
            let (key, raw) = (key.trim(), raw.trim());
            let value = match toml::from_str::<toml::Table>(&format!("v = {raw}")).map(|mut t| t.remove("v")) {
                Ok(Some(v)) => v,
                _ => toml::Value::String(raw.to_string()),
            };
            let parts: Vec<&str> = key.split('.').collect();
            let mut node = &mut root;
            for (i, part) in parts.iter().enumerate() {
                let table =
                    node.as_table_mut().ok_or_else(|| err(format!("`{}` is not a table", parts[..i].join("."))))?;
                if i + 1 == parts.len() {
                    table.insert(part.to_string(), value.clone());
                    break;
                }
                if !table.contains_key(*part) {
                    let known: Vec<&String> = table.keys().collect();
                    return Err(err(format!("unknown key `{}`; known here: {known:?}", parts[..=i].join("."))));
                }
                node = match table.get_mut(*part) {
                    Some(next) => next,
                    None => return Err(err(format!("unknown key `{}`", parts[..=i].join(".")))),
                };
            }
            // check each override as it comes, so the error names the culprit
            let _: RunConfig = root.clone().try_into().map_err(|e: toml::de::Error| err(e.message().to_string()))?;
        }
        root.try_into()
            .map_err(|e: toml::de::Error| OverrideError { arg: sets.join(" "), why: e.message().to_string() })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A log at 10 Hz whose progress is `p(t)`, in the follow phase from 10 s.
    fn log(until_s: f64, p: impl Fn(f64) -> f64) -> Vec<Sample> {
        (0..=(until_s * 10.0).round() as i64)
            .map(|k| {
                let t = k as f64 / 10.0;
                Sample {
                    t_s: t,
                    cam_n_m: 0.0,
                    cam_e_m: 0.0,
                    depth_m: 0.0,
                    depth_target_m: 0.0,
                    tracking_error_cm: 0.0,
                    yaw_deg: 0.0,
                    phase: if t < 10.0 { Phase::DepthHold } else { Phase::Follow },
                    tracking: TrackingSignal::Straight,
                    progress_m: p(t),
                }
            })
            .collect()
    }

    #[test]
    fn stalls_found_where_the_progress_stops() {
        // 0.05 m/s: 3 m per minute, never a stall
        assert!(stall_intervals(&log(300.0, |t| 0.05 * (t - 10.0).max(0.0)), 60.0, 0.25, f64::INFINITY).is_empty());
        // moving to 100 s, parked from 100 to 250 s, moving again: one stall, from just after
        // 95 s (the first window with less than 0.25 m: 0.05 m/s for under 5 s, then parked)
        // to just before 255 s (the last such window's end)
        let p = |t: f64| 0.05 * (t.min(100.0) - 10.0).max(0.0) + 0.05 * (t - 250.0).max(0.0);
        let st = stall_intervals(&log(400.0, p), 60.0, 0.25, f64::INFINITY);
        assert_eq!(st.len(), 1, "{st:?}");
        let (a, b) = st[0];
        assert!((a - 95.1).abs() < 1e-6 && (b - 254.9).abs() < 0.11, "{st:?}");
        // oscillating on the spot (+-0.1 m) is a stall too; going backwards and forwards
        // over the same 0.2 m does not count as progress
        let st = stall_intervals(&log(200.0, |t| 1.0 + 0.1 * (t / 5.0).sin()), 60.0, 0.25, f64::INFINITY);
        assert_eq!(st.len(), 1, "{st:?}");
        assert!((st[0].0 - 10.0).abs() < 0.11 && (st[0].1 - 200.0).abs() < 0.11, "{st:?}");
        // nothing after `until_s` is read: the end of an open line
        assert!(stall_intervals(&log(400.0, p), 60.0, 0.25, 150.0).is_empty());
    }

    #[test]
    fn overrides() {
        let c = RunConfig::default();
        let c2 = c
            .with_overrides(&[
                "perception_rate_hz=5".into(),
                "planner.kind=deployed".into(),
                "autopilot.straight_x=150".into(),
                "duration_s=12.5".into(),
            ])
            .unwrap();
        assert_eq!(c2.perception_rate_hz, 5.0);
        assert_eq!(c2.autonomy.planner.kind, cavepi_control::planner::PlannerKind::Deployed);
        assert_eq!(c2.autonomy.autopilot.straight_x, 150);
        assert_eq!(c2.duration_s, Some(12.5));
        let c3 = c.with_overrides(&["planner.select=tracked".into()]).unwrap();
        assert_eq!(c3.autonomy.planner.select, cavepi_control::planner::RegionSelect::Tracked);
        assert!(c.with_overrides(&["planner.select=nearest".into()]).is_err());
        let e = c.with_overrides(&["autopilot.strait_x=1".into()]).unwrap_err().to_string();
        assert!(e.contains("strait_x"), "{e}");
        let e = c.with_overrides(&["nope.x=1".into()]).unwrap_err().to_string();
        assert!(e.contains("unknown key `nope`"), "{e}");
        let e = c.with_overrides(&["physics_dt_s=fast".into()]).unwrap_err().to_string();
        assert!(e.contains("physics_dt_s"), "{e}");
    }

    #[test]
    fn non_finite_numbers_are_refused_naming_the_key() {
        let c = RunConfig::default();
        assert!(c.validate().is_ok());
        for (set, key) in [
            ("autopilot.heading_kp=nan", "autopilot.heading_kp"),
            ("perception.contrast.noise_factor=inf", "perception.contrast.noise_factor"),
            ("follower.lookahead_m=-inf", "follower.lookahead_m"),
        ] {
            let bad = c.with_overrides(&[set.into()]).unwrap();
            let e = bad.validate().unwrap_err().to_string();
            assert!(e.contains(key) && e.contains("finite"), "{set}: {e}");
        }
        // and a run with one is refused before it starts
        let bad = c.with_overrides(&["autopilot.heading_kp=nan".into()]).unwrap();
        let world = crate::world::World::load("tank-rectangle").unwrap();
        let e = run(&world, &bad, 1, &mut |_| {}).unwrap_err().to_string();
        assert!(e.contains("autopilot.heading_kp"), "{e}");
    }

    #[test]
    fn a_partial_file_replaces_only_its_keys() {
        let cavepi = RunConfig::preset(Preset::Cavepi);
        let t: toml::Table = toml::from_str("perception_rate_hz = 5\n[autopilot]\nheading_kp = 2.5").unwrap();
        let c = cavepi.with_table(t).unwrap();
        assert_eq!((c.perception_rate_hz, c.autonomy.autopilot.heading_kp), (5.0, 2.5));
        // the preset's other keys stay
        assert_eq!(c.autonomy.controller, ControllerKind::Ours);
        assert_eq!(c.autonomy.perception.contours.min_region_frac, 0.2);
        // a whole file (as `cavepi config` prints it) gives itself back
        let whole: toml::Table = toml::from_str(&toml::to_string(&RunConfig::default()).unwrap()).unwrap();
        assert_eq!(cavepi.with_table(whole).unwrap(), RunConfig::default());
        let bad: toml::Table = toml::from_str("[planner]\nselekt = \"tracked\"").unwrap();
        assert!(cavepi.with_table(bad).unwrap_err().to_string().contains("selekt"));
        // a value out of range is refused with its key, as --set refuses it
        let bad: toml::Table = toml::from_str("physics_dt_s = 0.5").unwrap();
        assert!(cavepi.with_table(bad).unwrap_err().to_string().contains("physics_dt_s"));
        let bad: toml::Table = toml::from_str("[vehicle.thrusters]\ncurve_reverse = [[0.0, 0.0], [1.0, 0.5]]").unwrap();
        let e = cavepi.with_table(bad).map(|_| ()).unwrap_err().to_string();
        assert!(e.contains("thrusters.curve_reverse"), "{e}");
    }

    #[test]
    fn the_keys_are_flat_and_the_same_as_ever() {
        let t = toml::Table::try_from(RunConfig::default()).unwrap();
        let keys: Vec<&str> = t.keys().map(|k| k.as_str()).collect();
        for k in ["perception", "planner", "autopilot", "controller", "follower", "physics_dt_s", "sensors"] {
            assert!(keys.contains(&k), "{k} missing from {keys:?}");
        }
        assert!(!keys.contains(&"autonomy"), "{keys:?}");
        let back: RunConfig = toml::Value::Table(t).try_into().unwrap();
        assert_eq!(back, RunConfig::default());
        let e = toml::from_str::<RunConfig>("autonomy = 1").unwrap_err().to_string();
        assert!(e.contains("autonomy"), "{e}");
    }

    #[test]
    fn bad_timing_is_refused() {
        let c = RunConfig { physics_dt_s: 0.01, ..RunConfig::default() };
        assert!(c.validate().unwrap_err().to_string().contains("physics_dt_s"));
    }

    #[test]
    fn region_filter_is_read_and_checked() {
        let c = RunConfig::default();
        assert_eq!(
            (c.autonomy.perception.contours.min_region_px, c.autonomy.perception.contours.min_region_frac),
            (0, 0.0)
        );
        let o = c
            .with_overrides(&[
                "perception.contours.min_region_px=200".into(),
                "perception.contours.min_region_frac=0.2".into(),
            ])
            .unwrap();
        assert_eq!(
            (o.autonomy.perception.contours.min_region_px, o.autonomy.perception.contours.min_region_frac),
            (200, 0.2)
        );
        assert!(o.validate().is_ok());
        for bad in ["1.5", "-0.1"] {
            let b = c.with_overrides(&[format!("perception.contours.min_region_frac={bad}")]).unwrap();
            assert!(b.validate().unwrap_err().to_string().contains("min_region_frac"), "{bad}");
        }
    }
}
