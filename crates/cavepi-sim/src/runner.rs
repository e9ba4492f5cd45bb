//! The lockstep mission runner: the twin and the autonomy in one deterministic loop.
//!
//! ```text
//!  every physics step (dt = physics_dt_s):
//!     flight controller -> PWM -> thrusters (lag) -> tau -> RK4 -> contact
//!  every perception period (1 / perception_rate_hz):
//!     render down camera -> classical segmenter -> contours
//!     -> LineObservation, delivered perception_latency_s later
//!  every control tick (control_period_s, 20 Hz):
//!     delivered observations -> planner -> Guidance
//!     IMU, Bar30, Ping2 -> SensorFrame -> autopilot -> ActuatorCommand -> flight controller
//!  every log period: ground truth for the summary and the plots
//! ```
//!
//! Time is the step counter times dt: no clock is read, so the same world, seed and config
//! give the same result bit for bit. Wall time is the caller's business.

use crate::contact::ContactParams;
use crate::dynamics::{RigidBodyState, Vehicle};
use crate::flight_controller::{FcParams, FlightController};
use crate::render::{render_moving, CameraPose, Motion, Shading};
use crate::sensors::{self, SensorParams};
use crate::thruster::ThrusterBank;
use crate::vehicle::VehicleParams;
use crate::world::World;
use cavepi_control::autopilot::{Autopilot, AutopilotConfig, Phase};
use cavepi_control::follower::{FollowerConfig, GroundFollower};
use cavepi_control::planner::{Planner, PlannerConfig};
use cavepi_core::frames::{Euler, Vec3};
use cavepi_core::messages::{
    DiverCommand, GrayImage, Guidance, LineObservation, RgbImage, SensorFrame, SonarReading, TrackingSignal,
};
use cavepi_core::rng::Rng;
use cavepi_eval::stats::Stats;
use cavepi_perception::pipeline::ContourConfig;
use cavepi_perception::rope::RopeMaskConfig;
use cavepi_perception::{ClassicalDetector, ClassicalKind, LineContrastConfig};
use serde::{Deserialize, Serialize};
use std::collections::VecDeque;

/// The classical perception's parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PerceptionConfig {
    /// Which classical detector makes the mask: `red` (the red-rope threshold of `rope`, the
    /// default) or `contrast` (a line of any colour, with `contrast`'s parameters).
    pub classical: ClassicalKind,
    /// The contrast detector's parameters.
    pub contrast: LineContrastConfig,
    /// The red threshold's parameters (`classical = "red"`).
    pub rope: RopeMaskConfig,
    /// Edges, contours and line fits.
    pub contours: ContourConfig,
    /// Fraction of the down image, from its forward edge, searched for the line (0.4: the
    /// forward 40 %, all ahead of the camera; 1.0: the whole image, the literal Algorithm 1).
    /// See `cavepi_perception::pipeline::forward_roi`.
    pub forward_roi_frac: f64,
}

impl Default for PerceptionConfig {
    fn default() -> Self {
        Self {
            classical: ClassicalKind::default(),
            contrast: LineContrastConfig::default(),
            rope: RopeMaskConfig::default(),
            contours: ContourConfig::default(),
            forward_roi_frac: 0.4,
        }
    }
}

impl PerceptionConfig {
    /// The classical detector this configuration names, with its parameters.
    pub fn classical_detector(&self) -> ClassicalDetector {
        ClassicalDetector::new(self.classical, self.rope, self.contrast)
    }
}

/// Which horizontal guidance flies the Follow phase.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ControllerKind {
    /// The paper's: the planner's psi into the autopilot's PD heading loop, x = 190 / -30.
    #[default]
    Paper,
    /// `cavepi_control::follower::GroundFollower`: ground-plane pure pursuit with latency
    /// compensation, a current observer and model-based thrust allocation (docs/follower.md).
    /// Depth, arming, the state machine and the lost search stay the paper's.
    Ours,
}

impl ControllerKind {
    /// The name used in configs and on the command line.
    pub fn as_str(&self) -> &'static str {
        match self {
            ControllerKind::Paper => "paper",
            ControllerKind::Ours => "ours",
        }
    }
}

impl std::str::FromStr for ControllerKind {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "paper" => Ok(ControllerKind::Paper),
            "ours" => Ok(ControllerKind::Ours),
            _ => Err(format!("unknown controller `{s}`: expected `paper` or `ours`")),
        }
    }
}

/// Everything a run depends on besides the world and the seed. Defaults are the paper's.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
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
    /// Classical perception.
    pub perception: PerceptionConfig,
    /// The planner (paper or deployed).
    pub planner: PlannerConfig,
    /// The autopilot.
    pub autopilot: AutopilotConfig,
    /// Horizontal guidance in the Follow phase: `paper` (default) or `ours`.
    pub controller: ControllerKind,
    /// The ground-plane follower's settings (used when `controller = "ours"`).
    pub follower: FollowerConfig,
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
            perception: PerceptionConfig::default(),
            planner: PlannerConfig::default(),
            autopilot: AutopilotConfig::default(),
            controller: ControllerKind::Paper,
            follower: FollowerConfig::default(),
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

/// A down-camera segmenter that replaces the classical rope mask (for example a network run
/// by `cavepi-onnx`): a frame-sized 0/255 mask per rendered frame. It must be deterministic
/// for the twin to be (the same frame gives the same mask).
pub trait Segmentation {
    /// A short name for logs and errors.
    fn name(&self) -> String;
    /// The 0/255 mask of `image`, `image`'s size.
    fn segment(&mut self, image: &RgbImage) -> Result<GrayImage, String>;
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
        if !(0.0..=1.0).contains(&self.perception.contours.min_region_frac) {
            return bad("perception.contours.min_region_frac", "must be in [0, 1]");
        }
        if let Err(why) = self.perception.contrast.check() {
            return Err(ConfigError::Invalid { key: "perception.contrast".into(), why });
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
    /// The effective configuration of the run.
    pub config: serde_json::Value,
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

/// [`run`] with the down camera's masks from `segmentation` instead of the classical rope
/// mask (`cfg.perception.rope`); everything after the mask (the region of interest, contours,
/// the estimator) is the same.
pub fn run_with(
    world: &World,
    cfg: &RunConfig,
    seed: u64,
    progress: &mut dyn FnMut(f64),
    mut segmentation: Option<&mut dyn Segmentation>,
) -> Result<Outcome, ConfigError> {
    cfg.validate()?;
    let vehicle = Vehicle::new(cfg.vehicle.clone())?;
    let tp = &cfg.vehicle.thrusters;
    let dt = cfg.physics_dt_s;
    let duration = cfg.duration_s.unwrap_or(world.spec.mission.duration_s);
    let target = cfg.target_depth_m.unwrap_or(world.spec.mission.target_depth_m);
    let stop_after_laps = cfg.stop_after_laps.unwrap_or(world.spec.mission.stop_after_laps);
    let mut ap_cfg = cfg.autopilot;
    ap_cfg.depth_target_m = target;
    let mut autopilot = Autopilot::new(ap_cfg);
    let mut planner = Planner::new(cfg.planner);
    let classical = cfg.perception.classical_detector();
    let ours = cfg.controller == ControllerKind::Ours;
    let mut follower = GroundFollower::new(cfg.follower);
    // the follower's IMU readings at capture have their own noise stream, so the paper's
    // controller sees exactly the same noise whether or not this exists
    let mut rng_follow = Rng::new(seed, 6);
    let mut fc = FlightController::new(cfg.fc.clone());
    let mut thrusters = ThrusterBank::default();
    let start = world.spec.vehicle.start_m;
    let mut st = RigidBodyState {
        eta: [start[0], start[1], start[2], 0.0, 0.0, world.spec.vehicle.start_yaw_deg.to_radians()],
        nu: [0.0; 6],
    };
    let current = world.spec.water.current_mps;
    let mut rng_imu = Rng::new(seed, 1);
    let mut rng_press = Rng::new(seed, 2);
    let mut rng_sonar = Rng::new(seed, 3);
    let mut rng_cam = Rng::new(seed, 4);
    let mut rng_est = Rng::new(seed, 5);
    let mut estimator = EstimatorLog::default();
    let cam = cfg.sensors.down_camera.pinhole();
    let cam_pos_body = Vec3::from(cfg.sensors.down_camera.pos_body_m);
    let shading = Shading { noise_sd: cfg.sensors.down_camera.noise_sd, ..Shading::default() };

    let n_steps = (duration / dt).round() as u64;
    let control_every = ((cfg.control_period_s / dt).round() as u64).max(1);
    let log_every = ((1.0 / cfg.log_rate_hz / dt).round() as u64).max(1);
    let sonar_every = ((1.0 / cfg.sensors.sonar_rate_hz.max(1e-3) / dt).round() as u64).max(1);
    let frame_period = 1.0 / cfg.perception_rate_hz;
    let mut next_frame_t = 0.0;
    // observations in flight, with the IMU attitude and the sonar range (m) at capture
    let mut pending: VecDeque<(LineObservation, Euler, Option<f64>)> = VecDeque::new();
    let mut sonar: Option<SonarReading> = None;
    let mut armed_by_diver = false;

    let line = &world.caveline;
    let line_len = line.length_m();
    let mut samples = Vec::new();
    let mut lost_at = Vec::new();
    let mut lost_intervals = Vec::new();
    let mut lost_since: Option<f64> = None;
    let (mut track_abs, mut depth_abs) = (Vec::new(), Vec::new());
    let (mut lost_events, mut lost_time) = (0u32, 0.0);
    // lost after the camera reached the end of an open line: the line ran out
    let (mut lost_after_end, mut lost_after_end_s) = (false, 0.0);
    let mut follow_start: Option<f64> = None;
    let mut last_s: Option<f64> = None;
    let mut progress_m = 0.0f64;
    let mut lap_marks = Vec::new();
    let mut collisions = 0u32;
    let mut in_contact = false;
    let mut frames = 0u64;
    let mut line_end_at: Option<f64> = None;
    let mut t = 0.0;
    let mut last_tracking = autopilot.tracking();

    for k in 0..n_steps {
        t = k as f64 * dt;
        let att = Euler::new(st.eta[3], st.eta[4], st.eta[5]);
        let r_nb = att.rot_body_to_ned();
        let pos = Vec3::new(st.eta[0], st.eta[1], st.eta[2]);

        // perception: capture, process, deliver later
        if t + 1e-9 >= next_frame_t {
            next_frame_t += frame_period;
            let pose = CameraPose {
                pos_ned_m: pos + r_nb * cam_pos_body,
                rot_opt_to_ned: r_nb * cavepi_core::frames::rot_down_optical_to_body(),
            };
            // the vehicle's motion during the exposure (blurs only with `[optics] blur_subframes` > 1)
            let v_body = Vec3::new(st.nu[0], st.nu[1], st.nu[2]);
            let motion = Motion { vel_ned_mps: (r_nb * v_body).into(), rates_body_rps: [st.nu[3], st.nu[4], st.nu[5]] };
            let frame = render_moving(world, &cam, &pose, &shading, Some(&motion), Some(rng_cam.next_u64()));
            let mask = match segmentation.as_deref_mut() {
                None => classical.mask(&frame.image),
                Some(s) => {
                    let m = s.segment(&frame.image).map_err(|why| ConfigError::Perception {
                        name: s.name(),
                        t_s: t,
                        why,
                    })?;
                    if (m.width, m.height) != (frame.image.width, frame.image.height)
                        || m.data.len() != m.width as usize * m.height as usize
                    {
                        let why = format!(
                            "returned a {}x{} mask for a {}x{} frame",
                            m.width, m.height, frame.image.width, frame.image.height
                        );
                        return Err(ConfigError::Perception { name: s.name(), t_s: t, why });
                    }
                    m
                }
            };
            let contours_cfg = &cfg.perception.contours;
            let obs = cavepi_perception::pipeline::observe(
                &mask,
                contours_cfg,
                cfg.perception.forward_roi_frac,
                t,
                t + cfg.perception_latency_s,
            );
            if autopilot.phase() == Phase::Follow {
                // the paper's estimator, as the robot would compute it on board, with the
                // IMU's attitude at capture
                let imu_now = sensors::imu(t, att, [0.0; 3], &cfg.sensors, &mut rng_est).attitude;
                let good_sonar = sonar.filter(|s| s.confidence_pct >= cfg.autopilot.sonar_min_confidence_pct);
                let c = pos + r_nb * cam_pos_body;
                let truth_cm = line.nearest_horizontal(c.x, c.y).0 * 100.0;
                let t_cs = Vec3::from(cfg.sensors.sonar_pos_body_m) - cam_pos_body;
                let whole = cavepi_perception::pipeline::filtered_frame(&mask, contours_cfg);
                estimator.record(&whole, &cam, imu_now, good_sonar, t_cs, truth_cm);
            }
            let (att_capture, range_capture_m) = if ours {
                let a = sensors::imu(t, att, [0.0; 3], &cfg.sensors, &mut rng_follow).attitude;
                let s = sonar.filter(|s| s.confidence_pct >= cfg.autopilot.sonar_min_confidence_pct);
                (a, s.map(|s| s.distance_mm as f64 / 1000.0))
            } else {
                (Euler::default(), None)
            };
            pending.push_back((obs, att_capture, range_capture_m));
            frames += 1;
        }
        if k % sonar_every == 0 {
            sonar = Some(sensors::sonar(t, world, &pos, &r_nb, &cfg.sensors, &mut rng_sonar));
        }

        // control tick
        if k % control_every == 0 {
            let mut guidance: Option<Guidance> = None;
            while pending.front().is_some_and(|o| o.0.t_s <= t + 1e-9) {
                let (obs, att_capture, range_capture_m) = pending.pop_front().unwrap();
                let mut g = planner.step(&obs);
                if ours {
                    let update = follower.observe(&obs, &cam, att_capture, range_capture_m);
                    cavepi_control::follower::merge_guidance(&mut g, autopilot.phase(), update);
                }
                guidance = Some(g);
            }
            let rates = [st.nu[3], st.nu[4], st.nu[5]];
            let frame = SensorFrame {
                t_s: t,
                imu: sensors::imu(t, att, rates, &cfg.sensors, &mut rng_imu),
                pressure: sensors::pressure(t, st.eta[2], &cfg.sensors, &mut rng_press),
                sonar,
            };
            let diver = if !armed_by_diver && t + 1e-9 >= cfg.arm_at_s {
                armed_by_diver = true;
                DiverCommand::Arm
            } else {
                DiverCommand::Keep
            };
            let mut cmd = autopilot.step(t, &frame, guidance.as_ref(), diver);
            if ours {
                cavepi_control::follower::steer(
                    &mut follower,
                    &mut cmd,
                    &frame.imu,
                    autopilot.phase(),
                    autopilot.tracking(),
                );
            }
            fc.handle(t, &cmd);

            // bookkeeping of the follow phase
            let tracking = autopilot.tracking();
            if autopilot.phase() == Phase::Follow {
                if follow_start.is_none() {
                    follow_start = Some(t);
                }
                if tracking == TrackingSignal::Lost {
                    if last_tracking != TrackingSignal::Lost {
                        lost_after_end = line_end_at.is_some();
                        if !lost_after_end {
                            lost_events += 1;
                            let c = pos + r_nb * cam_pos_body;
                            lost_at.push((c.x, c.y));
                            lost_since = Some(t);
                        }
                    }
                    if lost_after_end {
                        lost_after_end_s += cfg.control_period_s;
                    } else {
                        lost_time += cfg.control_period_s;
                    }
                } else if let Some(s0) = lost_since.take() {
                    lost_intervals.push((s0, t));
                }
            }
            last_tracking = tracking;
        }

        // ground truth
        if k % log_every == 0 {
            let c = pos + r_nb * cam_pos_body;
            let (dist, s, side) = line.nearest_horizontal(c.x, c.y);
            let following = autopilot.phase() == Phase::Follow;
            if following {
                if let Some(prev) = last_s {
                    let mut ds = s - prev;
                    if line.closed {
                        ds = (ds + 0.5 * line_len).rem_euclid(line_len) - 0.5 * line_len;
                    }
                    // a jump to another part of the line is not progress
                    if ds.abs() < 0.5 {
                        let before = progress_m.abs();
                        progress_m += ds;
                        if line.closed
                            && progress_m.abs() >= (lap_marks.len() + 1) as f64 * line_len
                            && before < progress_m.abs()
                        {
                            lap_marks.push(t);
                        }
                    }
                }
                last_s = Some(s);
                track_abs.push(dist * 100.0);
                depth_abs.push((st.eta[2] - target).abs() * 100.0);
                if !line.closed && line_end_at.is_none() {
                    let at_end = s >= line_len - 0.05 || s <= 0.05 && progress_m < -1.0;
                    if at_end && progress_m.abs() > 0.5 * line_len {
                        line_end_at = Some(t);
                    }
                }
            }
            samples.push(Sample {
                t_s: t,
                cam_n_m: c.x,
                cam_e_m: c.y,
                depth_m: st.eta[2],
                depth_target_m: target,
                tracking_error_cm: side * dist * 100.0,
                yaw_deg: st.eta[5].to_degrees(),
                phase: autopilot.phase(),
                tracking: autopilot.tracking(),
                progress_m: progress_m.abs(),
            });
            if k % (log_every * 50) == 0 {
                progress(t);
            }
        }
        if stop_after_laps > 0 && lap_marks.len() as u32 >= stop_after_laps {
            break;
        }
        if line_end_at.is_some_and(|te| t >= te + cfg.end_after_line_end_s) {
            break;
        }

        // physics
        let depth_true = st.eta[2];
        let pwm = fc.step(t, att, [st.nu[3], st.nu[4], st.nu[5]], depth_true, dt);
        thrusters.step(tp, pwm, dt);
        let tau = thrusters.tau_body(tp);
        st = vehicle.step_rk4(&st, &tau, current, cfg.contact.buoyancy_scale(st.eta[2]), dt);
        let contact = cfg.contact.resolve(world, &mut st.eta, &mut st.nu);
        let touching = contact.floor || contact.wall;
        if touching && !in_contact {
            collisions += 1;
        }
        in_contact = touching;
    }
    if let Some(s0) = lost_since {
        lost_intervals.push((s0, t));
    }
    progress(t);
    let sim_time_s = t;
    let mut lap_time_s = Vec::new();
    let mut prev = follow_start.unwrap_or(0.0);
    for &m in &lap_marks {
        lap_time_s.push(m - prev);
        prev = m;
    }
    let d = Stats::of(&depth_abs);
    let laps = lap_marks.len() as u32;
    let completed = if line.closed { laps >= 1 } else { line_end_at.is_some() };
    let stalls = stall_intervals(&samples, STALL_WINDOW_S, STALL_ADVANCE_M, line_end_at.unwrap_or(f64::INFINITY));
    let mut effective = cfg.clone();
    effective.duration_s = Some(duration);
    effective.target_depth_m = Some(target);
    effective.stop_after_laps = Some(stop_after_laps);
    effective.autopilot.depth_target_m = target;
    let summary = Summary {
        world: world.spec.name.clone(),
        seed,
        sim_time_s,
        wall_time_s: 0.0,
        tracking_error_cm: Stats::of(&track_abs),
        tracking_error_estimated_cm: Stats::of(&estimator.paper_cm),
        tracking_error_estimated_heading_frame_cm: Stats::of(&estimator.heading_cm),
        estimator_agreement_cm: estimator.agreement(),
        depth_error_cm: DepthStats { mean: d.mean, std: d.std, max: d.max, n: d.n },
        line_lost_events: lost_events,
        line_lost_time_s: lost_time,
        lost_after_line_end_s: lost_after_end_s,
        stall_events: stalls.len() as u32,
        stalled_s: stalls.iter().fold(0.0, |acc, (a, b)| acc + (b - a)), // an empty f64 sum is -0.0
        progress_m: progress_m.abs(),
        laps,
        lap_time_s,
        collisions,
        line_length_m: line_len,
        line_closed: line.closed,
        completed,
        follow_start_s: follow_start,
        planner: cfg.planner.label(),
        perception_frames: frames,
        config: serde_json::to_value(&effective).expect("config serialises"),
    };
    Ok(Outcome { summary, samples, lost_at, lost_intervals })
}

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

impl RunConfig {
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
        assert_eq!(c2.planner.kind, cavepi_control::planner::PlannerKind::Deployed);
        assert_eq!(c2.autopilot.straight_x, 150);
        assert_eq!(c2.duration_s, Some(12.5));
        let c3 = c.with_overrides(&["planner.select=tracked".into()]).unwrap();
        assert_eq!(c3.planner.select, cavepi_control::planner::RegionSelect::Tracked);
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
    fn bad_timing_is_refused() {
        let c = RunConfig { physics_dt_s: 0.01, ..RunConfig::default() };
        assert!(c.validate().unwrap_err().to_string().contains("physics_dt_s"));
    }

    #[test]
    fn region_filter_is_read_and_checked() {
        let c = RunConfig::default();
        assert_eq!((c.perception.contours.min_region_px, c.perception.contours.min_region_frac), (0, 0.0));
        let o = c
            .with_overrides(&[
                "perception.contours.min_region_px=200".into(),
                "perception.contours.min_region_frac=0.2".into(),
            ])
            .unwrap();
        assert_eq!((o.perception.contours.min_region_px, o.perception.contours.min_region_frac), (200, 0.2));
        assert!(o.validate().is_ok());
        for bad in ["1.5", "-0.1"] {
            let b = c.with_overrides(&[format!("perception.contours.min_region_frac={bad}")]).unwrap();
            assert!(b.validate().unwrap_err().to_string().contains("min_region_frac"), "{bad}");
        }
    }
}
