//! The steppable twin: the vehicle and its world without the autonomy. The lockstep runner
//! ([`crate::runner`]) and `cavepi sitl` both drive it.
//!
//! [`Twin`] holds the world, the Fossen state, the thruster bank, the ArduSub-like
//! [`FlightController`] and the sensors' noise streams. The caller drives it:
//!
//! ```text
//!   apply(ActuatorCommand)      what MANUAL_CONTROL / arm / mode brought (FlightController::handle)
//!   step(dt_s)                  physics in physics_dt_s (5 ms) steps: FC -> PWM -> thrusters -> RK4 -> contact
//!   imu() pressure() sonar()    the latest samples (IMU and Bar30 at the control rate, Ping2 at 10 Hz)
//!   camera_snapshot() / render_down()   a down (or front) camera frame at the current pose
//!   truth()                     ground truth: camera position, depth, signed distance to the line
//! ```
//!
//! Within a step the sensors are sampled at `t = k dt`, then the physics runs from `t` to
//! `t + dt`, with one noise stream per source and seed (IMU 1, pressure 2, sonar 3, camera 4).
//! Time is the step counter times `dt`; nothing reads a clock, so the same seed and the same
//! commands at the same times give the same trajectory bit for bit. Pacing against the wall
//! clock is the caller's (`cavepi sitl`).
//!
//! [`Scorer`] turns [`Truth`] samples and the autonomy's tracking signal into the summary's
//! numbers (tracking error, depth error, progress along the line, laps, the end of an open
//! line, line losses); the runner and `cavepi sitl` both score with it.

use crate::dynamics::{RigidBodyState, Vehicle};
use crate::faults::FaultState;
use crate::flight_controller::FlightController;
use crate::render::{render_moving, CameraPose, Motion, Render, Shading};
use crate::runner::{ConfigError, RunConfig};
use crate::sensors;
use crate::thruster::ThrusterBank;
use crate::world::World;
use cavepi_core::frames::{Euler, Vec3};
use cavepi_core::messages::{ActuatorCommand, ImuReading, PressureReading, SonarReading, TrackingSignal};
use cavepi_core::rng::Rng;
use cavepi_core::units::FlightMode;
use cavepi_eval::stats::Stats;
use serde::{Deserialize, Serialize};
use std::sync::Arc;

/// Which camera a snapshot is of.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum CameraKind {
    /// The down camera (perception's).
    Down,
    /// The front camera.
    Front,
}

/// Where a camera was when a frame was taken; rendering it needs only the world, so it can
/// happen off the thread that steps the twin.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraSnapshot {
    /// Twin time at capture, s.
    pub t_s: f64,
    /// Which camera.
    pub camera: CameraKind,
    /// Body origin, NED m.
    pub body_ned_m: [f64; 3],
    /// Attitude.
    pub attitude: Euler,
    /// Seed of this frame's pixel noise.
    pub noise_seed: u64,
    /// The vehicle's motion at capture (blurs the frame where the world's optics ask for it).
    pub motion: Motion,
}

impl CameraSnapshot {
    /// Renders the frame (rows in parallel, as the runner does).
    pub fn render(&self, world: &World, cfg: &RunConfig) -> Render {
        let (cam, rot) = match self.camera {
            CameraKind::Down => (&cfg.sensors.down_camera, cavepi_core::frames::rot_down_optical_to_body()),
            CameraKind::Front => (&cfg.sensors.front_camera, cavepi_core::frames::rot_front_optical_to_body()),
        };
        let r_nb = self.attitude.rot_body_to_ned();
        let body = Vec3::from(self.body_ned_m);
        let pose = CameraPose { pos_ned_m: body + r_nb * Vec3::from(cam.pos_body_m), rot_opt_to_ned: r_nb * rot };
        let shading = Shading { noise_sd: cam.noise_sd, ..Shading::default() };
        render_moving(world, &cam.pinhole(), &pose, &shading, Some(&self.motion), Some(self.noise_seed))
    }
}

/// Ground truth at one instant.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Truth {
    /// Twin time, s.
    pub t_s: f64,
    /// Down camera optical centre north, m.
    pub cam_n_m: f64,
    /// Down camera optical centre east, m.
    pub cam_e_m: f64,
    /// Body origin depth, m.
    pub depth_m: f64,
    /// Heading, deg.
    pub yaw_deg: f64,
    /// Surge speed, m/s.
    pub surge_mps: f64,
    /// Signed horizontal distance from the down camera to the line, cm (+ to its right).
    pub tracking_error_cm: f64,
    /// Arc length of the nearest line point, m.
    pub line_s_m: f64,
    /// Motors armed (the flight controller's view).
    pub armed: bool,
    /// The flight controller's mode.
    pub mode: FlightMode,
}

/// The twin (see the module docs).
#[derive(Debug, Clone)]
pub struct Twin {
    world: Arc<World>,
    cfg: RunConfig,
    vehicle: Vehicle,
    fc: FlightController,
    thrusters: ThrusterBank,
    st: RigidBodyState,
    k: u64,
    control_every: u64,
    sonar_every: u64,
    /// The steps at which the sonar and the IMU / Bar30 are sampled next.
    next_sonar_k: u64,
    next_sample_k: u64,
    rng_imu: Rng,
    rng_press: Rng,
    rng_sonar: Rng,
    rng_cam: Rng,
    imu: ImuReading,
    pressure: PressureReading,
    sonar: Option<SonarReading>,
    /// The reading before `sonar`, and the step `sonar` was taken at.
    sonar_prev: Option<SonarReading>,
    sonar_k: u64,
    collisions: u32,
    in_contact: bool,
    lights_on: bool,
    faults: FaultState,
    /// The fastest start of a contact so far: (t, speed m/s).
    max_impact: Option<(f64, f64)>,
}

impl Twin {
    /// The vehicle at the world's start (`vehicle.start_m`, `start_yaw_deg`), at rest,
    /// disarmed in MANUAL, with `cfg`'s vehicle, flight controller and sensors and the noise
    /// streams of `seed`.
    pub fn new(world: Arc<World>, cfg: &RunConfig, seed: u64) -> Result<Self, ConfigError> {
        cfg.validate()?;
        cfg.fc.validate().map_err(|e| ConfigError::Invalid { key: "fc".into(), why: e.to_string() })?;
        let vehicle = Vehicle::new(cfg.vehicle.clone())?;
        let start = world.spec.vehicle.start_m;
        let st = RigidBodyState {
            eta: [start[0], start[1], start[2], 0.0, 0.0, world.spec.vehicle.start_yaw_deg.to_radians()],
            nu: [0.0; 6],
        };
        let dt = cfg.physics_dt_s;
        let control_every = ((cfg.control_period_s / dt).round() as u64).max(1);
        let sonar_every = ((1.0 / cfg.sensors.sonar_rate_hz.max(1e-3) / dt).round() as u64).max(1);
        let mut twin = Self {
            world,
            cfg: cfg.clone(),
            vehicle,
            fc: FlightController::new(cfg.fc.clone()),
            thrusters: ThrusterBank::default(),
            st,
            k: 0,
            control_every,
            sonar_every,
            next_sonar_k: 0,
            next_sample_k: 0,
            rng_imu: Rng::new(seed, 1),
            rng_press: Rng::new(seed, 2),
            rng_sonar: Rng::new(seed, 3),
            rng_cam: Rng::new(seed, 4),
            imu: ImuReading { t_s: 0.0, attitude: Euler::default(), rates_body_rps: [0.0; 3] },
            pressure: PressureReading { t_s: 0.0, press_abs_hpa: 0.0 },
            sonar: None,
            sonar_prev: None,
            sonar_k: 0,
            collisions: 0,
            in_contact: false,
            lights_on: false,
            faults: FaultState::new(&cfg.faults),
            max_impact: None,
        };
        twin.sample_sensors();
        Ok(twin)
    }

    /// The world.
    pub fn world(&self) -> &Arc<World> {
        &self.world
    }

    /// The configuration.
    pub fn config(&self) -> &RunConfig {
        &self.cfg
    }

    /// Twin time, s (`k * physics_dt_s`).
    pub fn t_s(&self) -> f64 {
        self.k as f64 * self.cfg.physics_dt_s
    }

    /// The rigid-body state (NED pose, FRD velocities).
    pub fn state(&self) -> &RigidBodyState {
        &self.st
    }

    /// The flight controller.
    pub fn flight_controller(&self) -> &FlightController {
        &self.fc
    }

    /// Whether the motors are armed.
    pub fn armed(&self) -> bool {
        self.fc.armed()
    }

    /// The flight controller's mode.
    pub fn mode(&self) -> FlightMode {
        self.fc.mode()
    }

    /// Lights, as last commanded.
    pub fn lights_on(&self) -> bool {
        self.lights_on
    }

    /// Contacts with the floor or a wall so far (rising edges).
    pub fn collisions(&self) -> u32 {
        self.collisions
    }

    /// Hands a command to the flight controller now (mode, arm, sticks, as
    /// [`FlightController::handle`]); the lights are remembered.
    pub fn apply(&mut self, cmd: &ActuatorCommand) {
        if let Some(on) = cmd.lights_on {
            self.lights_on = on;
        }
        let t = self.t_s();
        self.fc.handle(t, cmd);
    }

    /// Advances by `dt_s`: the physics steps that end by `t_s() + dt_s` (a `dt_s` that is not a
    /// whole number of steps is rounded down; pace by [`Twin::advance_to`] with absolute times
    /// to keep no remainder).
    pub fn step(&mut self, dt_s: f64) {
        let target = self.t_s() + dt_s;
        self.advance_to(target);
    }

    /// Runs physics steps while the next step ends at or before `t_s`.
    pub fn advance_to(&mut self, t_s: f64) {
        let dt = self.cfg.physics_dt_s;
        while (self.k + 1) as f64 * dt <= t_s + 1e-9 {
            self.physics_step();
        }
    }

    fn attitude(&self) -> Euler {
        Euler::new(self.st.eta[3], self.st.eta[4], self.st.eta[5])
    }

    fn rates(&self) -> [f64; 3] {
        [self.st.nu[3], self.st.nu[4], self.st.nu[5]]
    }

    fn sample_sensors(&mut self) {
        let t = self.t_s();
        let att = self.attitude();
        if self.k == self.next_sonar_k {
            self.next_sonar_k += self.sonar_every;
            (self.sonar_prev, self.sonar_k) = (self.sonar, self.k);
            let pos = Vec3::new(self.st.eta[0], self.st.eta[1], self.st.eta[2]);
            let r_nb = att.rot_body_to_ned();
            let reading = sensors::sonar(t, &self.world, &pos, &r_nb, &self.cfg.sensors, &mut self.rng_sonar);
            self.sonar = self.faults.sonar(t, reading);
        }
        if self.k == self.next_sample_k {
            self.next_sample_k += self.control_every;
            let imu = sensors::imu(t, att, self.rates(), &self.cfg.sensors, &mut self.rng_imu);
            self.imu = self.faults.imu(t, imu);
            let pressure = sensors::pressure(t, self.st.eta[2], &self.cfg.sensors, &mut self.rng_press);
            self.pressure = self.faults.pressure(t, pressure);
        }
    }

    /// One physics step from `t` to `t + dt`, then the sensors due at the new time.
    pub fn step_once(&mut self) {
        self.physics_step();
    }

    /// One physics step from `t` to `t + dt`, then the sensors due at the new time.
    fn physics_step(&mut self) {
        let dt = self.cfg.physics_dt_s;
        let t = self.t_s();
        let tp = &self.cfg.vehicle.thrusters;
        let pwm = self.fc.step(t, self.attitude(), self.rates(), self.st.eta[2], dt);
        let pwm = self.faults.pwm(t, pwm);
        self.thrusters.step(tp, pwm, dt);
        let tau = self.thrusters.tau_body(tp);
        let mut current = self.world.spec.water.current_mps;
        let gust = self.faults.gust(t);
        if gust != [0.0; 3] {
            (0..3).for_each(|i| current[i] += gust[i]);
        }
        let buoyancy = self.cfg.contact.buoyancy_scale(self.st.eta[2]);
        self.st = self.vehicle.step_rk4(&self.st, &tau, current, buoyancy, dt);
        let speed_mps = (self.st.nu[0].powi(2) + self.st.nu[1].powi(2) + self.st.nu[2].powi(2)).sqrt();
        let contact = self.cfg.contact.resolve(&self.world, &mut self.st.eta, &mut self.st.nu);
        let touching = contact.floor || contact.wall;
        if touching && !self.in_contact {
            self.collisions += 1;
            if self.max_impact.is_none_or(|(_, v)| speed_mps > v) {
                self.max_impact = Some((t + dt, speed_mps));
            }
        }
        self.in_contact = touching;
        self.k += 1;
        self.sample_sensors();
    }

    /// The latest IMU sample (attitude and body rates with noise, at the control rate).
    pub fn imu(&self) -> ImuReading {
        self.imu
    }

    /// The latest Bar30 sample (absolute pressure, hPa, with noise and 0.2 hPa resolution).
    pub fn pressure(&self) -> PressureReading {
        self.pressure
    }

    /// The latest Ping2 reading (10 Hz; `None` never after construction).
    pub fn sonar(&self) -> Option<SonarReading> {
        self.sonar
    }

    /// The latest Ping2 reading taken before now: at an instant at which a new reading was
    /// just taken, the one before it (a camera frame captured at that instant does not see it
    /// yet; the lockstep runner's estimator and follower read the sonar this way).
    pub fn sonar_before_now(&self) -> Option<SonarReading> {
        if self.sonar_k == self.k {
            self.sonar_prev
        } else {
            self.sonar
        }
    }

    /// The down camera's optical centre now, NED m.
    pub fn down_camera_ned_m(&self) -> Vec3 {
        let r_nb = self.attitude().rot_body_to_ned();
        let pos = Vec3::new(self.st.eta[0], self.st.eta[1], self.st.eta[2]);
        pos + r_nb * Vec3::from(self.cfg.sensors.down_camera.pos_body_m)
    }

    /// The pose of `camera` now, with the next frame's noise seed (from the camera stream).
    pub fn camera_snapshot(&mut self, camera: CameraKind) -> CameraSnapshot {
        CameraSnapshot {
            t_s: self.t_s(),
            camera,
            body_ned_m: [self.st.eta[0], self.st.eta[1], self.st.eta[2]],
            attitude: self.attitude(),
            noise_seed: self.rng_cam.next_u64(),
            motion: Motion {
                vel_ned_mps: (self.attitude().rot_body_to_ned()
                    * Vec3::new(self.st.nu[0], self.st.nu[1], self.st.nu[2]))
                .into(),
                rates_body_rps: [self.st.nu[3], self.st.nu[4], self.st.nu[5]],
            },
        }
    }

    /// The fastest start of a contact so far: (time s, hull speed m/s).
    pub fn max_impact(&self) -> Option<(f64, f64)> {
        self.max_impact
    }

    /// The down-camera frame the vehicle gets now: [`Twin::render_down`] through the camera
    /// faults (`None`: a dropout, no frame).
    pub fn capture_down(&mut self) -> Option<Render> {
        let t = self.t_s();
        let r = self.render_down();
        self.down_camera_faults(t, r)
    }

    /// A down-camera frame captured at `t_s` (rendered from a [`Twin::camera_snapshot`]) as
    /// the camera faults leave it (`None`: a dropout).
    pub fn down_camera_faults(&mut self, t_s: f64, r: Render) -> Option<Render> {
        let rgb = self.world.spec.caveline.color_rgb;
        self.faults.frame(t_s, r, rgb)
    }

    /// A down-camera frame now (what `render::render_down` gives at this pose).
    pub fn render_down(&mut self) -> Render {
        let snap = self.camera_snapshot(CameraKind::Down);
        snap.render(&self.world, &self.cfg)
    }

    /// Ground truth now.
    pub fn truth(&self) -> Truth {
        let c = self.down_camera_ned_m();
        let (dist, s, side) = self.world.caveline.nearest_horizontal(c.x, c.y);
        Truth {
            t_s: self.t_s(),
            cam_n_m: c.x,
            cam_e_m: c.y,
            depth_m: self.st.eta[2],
            yaw_deg: self.st.eta[5].to_degrees(),
            surge_mps: self.st.nu[0],
            tracking_error_cm: side * dist * 100.0,
            line_s_m: s,
            armed: self.fc.armed(),
            mode: self.fc.mode(),
        }
    }
}

/// The summary numbers of a scored run, with [`crate::runner::Summary`]'s definitions.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Score {
    /// |tracking error| over the scored samples, cm.
    pub tracking_error_cm: Stats,
    /// |depth - target| over the scored samples, cm.
    pub depth_error_cm: Stats,
    /// Distance along the line in the direction of travel, m.
    pub progress_m: f64,
    /// Completed laps of a closed line.
    pub laps: u32,
    /// Duration of each lap, s (the first from the start of following, or from the first
    /// scored sample where no tracking was recorded).
    pub lap_time_s: Vec<f64>,
    /// When scoring started, s.
    pub scored_from_s: Option<f64>,
    /// Scored samples.
    pub samples: usize,
    /// Open line: when the camera reached its end, s.
    pub line_end_s: Option<f64>,
    /// When the follow phase started, s (with [`Scorer::record_tracking`]).
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub follow_start_s: Option<f64>,
    /// Line losses (with [`Scorer::record_tracking`]).
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub losses: Option<Losses>,
}

/// The line losses of a scored run.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Losses {
    /// Times the tracking signal became lost while following, before the line's end.
    pub events: u32,
    /// Time spent lost in those losses, s.
    pub lost_s: f64,
    /// Time spent lost after the camera reached the end of an open line, s.
    pub after_line_end_s: f64,
}

/// Accumulates [`Truth`] samples into a [`Score`] (progress: differences of the nearest arc
/// length between scored samples, jumps over 0.5 m not counted; laps: whole line lengths; an
/// open line's end: the camera within 5 cm of an end after covering half the line), and the
/// autonomy's tracking signal into line losses.
#[derive(Debug, Clone)]
pub struct Scorer {
    line_len_m: f64,
    closed: bool,
    last_s: Option<f64>,
    progress_m: f64,
    lap_marks: Vec<f64>,
    track_abs_cm: Vec<f64>,
    depth_abs_cm: Vec<f64>,
    start_s: Option<f64>,
    line_end_s: Option<f64>,
    follow_start_s: Option<f64>,
    /// The last tracking signal recorded (None: no tracking recorded).
    last_tracking: Option<TrackingSignal>,
    /// The current loss started after the line's end.
    lost_after_end: bool,
    lost_since: Option<f64>,
    lost_events: u32,
    lost_time_s: f64,
    lost_after_end_s: f64,
    lost_at: Vec<(f64, f64)>,
    lost_intervals: Vec<(f64, f64)>,
}

impl Scorer {
    /// A scorer for `world`'s line.
    pub fn new(world: &World) -> Self {
        Self {
            line_len_m: world.caveline.length_m(),
            closed: world.caveline.closed,
            last_s: None,
            progress_m: 0.0,
            lap_marks: Vec::new(),
            track_abs_cm: Vec::new(),
            depth_abs_cm: Vec::new(),
            start_s: None,
            line_end_s: None,
            follow_start_s: None,
            last_tracking: None,
            lost_after_end: false,
            lost_since: None,
            lost_events: 0,
            lost_time_s: 0.0,
            lost_after_end_s: 0.0,
            lost_at: Vec::new(),
            lost_intervals: Vec::new(),
        }
    }

    /// One sample; only `scored` samples count (the runner scores its Follow phase).
    pub fn record(&mut self, truth: &Truth, depth_target_m: f64, scored: bool) {
        if !scored {
            return;
        }
        self.start_s.get_or_insert(truth.t_s);
        let s = truth.line_s_m;
        let len = self.line_len_m;
        if let Some(prev) = self.last_s {
            let mut ds = s - prev;
            if self.closed {
                ds = (ds + 0.5 * len).rem_euclid(len) - 0.5 * len;
            }
            // a jump to another part of the line is not progress
            if ds.abs() < 0.5 {
                let before = self.progress_m.abs();
                self.progress_m += ds;
                if self.closed
                    && self.progress_m.abs() >= (self.lap_marks.len() + 1) as f64 * len
                    && before < self.progress_m.abs()
                {
                    self.lap_marks.push(truth.t_s);
                }
            }
        }
        self.last_s = Some(s);
        self.track_abs_cm.push(truth.tracking_error_cm.abs());
        self.depth_abs_cm.push((truth.depth_m - depth_target_m).abs() * 100.0);
        if !self.closed && self.line_end_s.is_none() {
            let at_end = s >= len - 0.05 || s <= 0.05 && self.progress_m < -1.0;
            if at_end && self.progress_m.abs() > 0.5 * len {
                self.line_end_s = Some(truth.t_s);
            }
        }
    }

    /// One control tick of the autonomy: whether it is following, its tracking signal, the
    /// tick's length (s) and where the down camera is (north, east, m). A loss that starts
    /// after an open line's end is the line running out and is counted apart.
    pub fn record_tracking(
        &mut self,
        t_s: f64,
        following: bool,
        tracking: TrackingSignal,
        period_s: f64,
        camera_ne_m: [f64; 2],
    ) {
        if following {
            self.follow_start_s.get_or_insert(t_s);
            if tracking == TrackingSignal::Lost {
                if self.last_tracking != Some(TrackingSignal::Lost) {
                    self.lost_after_end = self.line_end_s.is_some();
                    if !self.lost_after_end {
                        self.lost_events += 1;
                        self.lost_at.push((camera_ne_m[0], camera_ne_m[1]));
                        self.lost_since = Some(t_s);
                    }
                }
                if self.lost_after_end {
                    self.lost_after_end_s += period_s;
                } else {
                    self.lost_time_s += period_s;
                }
            } else if let Some(s0) = self.lost_since.take() {
                self.lost_intervals.push((s0, t_s));
            }
        }
        self.last_tracking = Some(tracking);
    }

    /// Ends the run at `t_s`: a loss still open is closed there.
    pub fn finish(&mut self, t_s: f64) {
        if let Some(s0) = self.lost_since.take() {
            self.lost_intervals.push((s0, t_s));
        }
    }

    /// Open line: when the camera reached its end, s.
    pub fn line_end_s(&self) -> Option<f64> {
        self.line_end_s
    }

    /// Completed laps so far.
    pub fn laps(&self) -> u32 {
        self.lap_marks.len() as u32
    }

    /// Where each counted loss started (camera north, east), m.
    pub fn lost_at(&self) -> &[(f64, f64)] {
        &self.lost_at
    }

    /// The counted losses as (start, end) s.
    pub fn lost_intervals(&self) -> &[(f64, f64)] {
        &self.lost_intervals
    }

    /// Progress along the line so far, m.
    pub fn progress_m(&self) -> f64 {
        self.progress_m.abs()
    }

    /// The numbers so far.
    pub fn score(&self) -> Score {
        let mut lap_time_s = Vec::new();
        let mut prev = self.follow_start_s.or(self.start_s).unwrap_or(0.0);
        for &m in &self.lap_marks {
            lap_time_s.push(m - prev);
            prev = m;
        }
        Score {
            tracking_error_cm: Stats::of(&self.track_abs_cm),
            depth_error_cm: Stats::of(&self.depth_abs_cm),
            progress_m: self.progress_m.abs(),
            laps: self.lap_marks.len() as u32,
            lap_time_s,
            scored_from_s: self.start_s,
            samples: self.track_abs_cm.len(),
            line_end_s: self.line_end_s,
            follow_start_s: self.follow_start_s,
            losses: self.last_tracking.map(|_| Losses {
                events: self.lost_events,
                lost_s: self.lost_time_s,
                after_line_end_s: self.lost_after_end_s,
            }),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use cavepi_core::messages::ManualControl;

    fn twin() -> Twin {
        let world = Arc::new(World::load("tank-rectangle").unwrap());
        Twin::new(world, &RunConfig::default(), 7).unwrap()
    }

    fn cmd(t_s: f64, x: i16, z: i16, arm: Option<bool>, mode: Option<FlightMode>) -> ActuatorCommand {
        ActuatorCommand { t_s, manual: ManualControl { x, y: 0, z, r: 0 }, arm, mode, lights_on: None }
    }

    /// Sticks at 20 Hz for `secs`, as the companion streams them.
    fn fly(tw: &mut Twin, secs: f64, x: i16, z: i16) {
        let n = (secs / 0.05).round() as usize;
        for _ in 0..n {
            tw.apply(&cmd(tw.t_s(), x, z, None, None));
            tw.step(0.05);
        }
    }

    #[test]
    fn alt_hold_with_neutral_sticks_keeps_depth() {
        let mut tw = twin();
        // dive first in STABILIZE, then hold
        tw.apply(&cmd(0.0, 0, 500, Some(true), Some(FlightMode::Stabilize)));
        fly(&mut tw, 6.0, 0, 300);
        assert!(tw.armed());
        tw.apply(&cmd(tw.t_s(), 0, 500, None, Some(FlightMode::AltHold)));
        fly(&mut tw, 2.0, 0, 500);
        let d0 = tw.truth().depth_m;
        fly(&mut tw, 10.0, 0, 500);
        let d1 = tw.truth().depth_m;
        assert!(tw.armed() && tw.mode() == FlightMode::AltHold);
        assert!((d1 - d0).abs() < 0.03, "depth drifted from {d0:.3} to {d1:.3} m");
        // the Bar30 agrees with the truth
        let d_bar = cavepi_core::units::depth_from_press_abs_hpa(tw.pressure().press_abs_hpa);
        assert!((d_bar - d1).abs() < 0.01, "bar30 {d_bar:.3} vs {d1:.3}");
    }

    #[test]
    fn forward_stick_moves_forward() {
        let mut tw = twin();
        let yaw = tw.state().eta[5];
        let p0 = tw.state().eta;
        tw.apply(&cmd(0.0, 0, 500, Some(true), Some(FlightMode::Stabilize)));
        fly(&mut tw, 8.0, 600, 500);
        let p1 = tw.state().eta;
        let along = (p1[0] - p0[0]) * yaw.cos() + (p1[1] - p0[1]) * yaw.sin();
        assert!(along > 0.3, "moved {along:.3} m along the heading");
        assert!(tw.state().nu[0] > 0.02, "surge {}", tw.state().nu[0]);
    }

    #[test]
    fn pilot_input_timeout_disarms() {
        let mut tw = twin();
        tw.apply(&cmd(0.0, 0, 500, Some(true), Some(FlightMode::Manual)));
        tw.step(1.0);
        assert!(tw.armed());
        tw.step(tw.config().fc.pilot_timeout_s + 0.5);
        assert!(!tw.armed());
    }

    #[test]
    fn deterministic_for_a_seed() {
        let run = || {
            let mut tw = twin();
            tw.apply(&cmd(0.0, 0, 500, Some(true), Some(FlightMode::Stabilize)));
            fly(&mut tw, 3.0, 400, 350);
            let img = tw.render_down().image.data;
            (tw.state().eta, tw.sonar(), tw.imu().attitude.yaw_rad, img)
        };
        assert_eq!(run(), run());
        // advancing to absolute times in pieces of any size lands on the same physics steps
        let mut a = twin();
        let mut b = twin();
        a.step(1.0);
        for k in 1..=7 {
            b.advance_to(k as f64 / 7.0);
        }
        assert_eq!(a.t_s(), b.t_s());
        assert_eq!(a.state().eta, b.state().eta);
    }

    #[test]
    fn sensors_and_camera_see_the_world() {
        let mut tw = twin();
        tw.step(0.2);
        let s = tw.sonar().unwrap();
        assert!(s.distance_mm > 300, "{s:?}");
        let r = tw.render_down();
        let c = &tw.config().sensors.down_camera;
        assert_eq!((r.image.width, r.image.height), (c.width_px, c.height_px));
        // the world's start is over the line: the true mask shows it
        assert!(r.rope_mask.data.iter().any(|&v| v > 0), "no rope in view at the start");
        let t = tw.truth();
        assert!(t.tracking_error_cm.abs() < 20.0, "{t:?}");
    }

    #[test]
    fn scorer_counts_progress_and_laps() {
        let world = World::load("tank-rectangle").unwrap();
        let len = world.caveline.length_m();
        let mut sc = Scorer::new(&world);
        let base = Twin::new(Arc::new(world.clone()), &RunConfig::default(), 1).unwrap().truth();
        let n = 400;
        for i in 0..=n + 20 {
            let s = (i as f64 / n as f64 * len) % len;
            let t = Truth { t_s: i as f64, line_s_m: s, tracking_error_cm: 3.0, depth_m: 0.36, ..base };
            sc.record(&t, 0.35, i >= 1);
        }
        let score = sc.score();
        assert_eq!(score.laps, 1);
        assert!((score.progress_m - len * (n + 19) as f64 / n as f64).abs() < 1e-6, "{score:?}");
        assert!((score.tracking_error_cm.mean - 3.0).abs() < 1e-9);
        assert!((score.depth_error_cm.mean - 1.0).abs() < 1e-6);
    }

    #[test]
    fn scorer_finds_an_open_lines_end_and_counts_losses_before_it_only() {
        let world = World::load("lawnmower").unwrap();
        assert!(!world.caveline.closed);
        let len = world.caveline.length_m();
        let mut sc = Scorer::new(&world);
        let base = Twin::new(Arc::new(world.clone()), &RunConfig::default(), 1).unwrap().truth();
        assert_eq!(sc.score().losses, None, "no tracking recorded");
        // 0.05 m per tick along the line; lost from tick 100 to 110, then again after the end
        let n = (len / 0.05) as usize;
        for i in 0..n + 40 {
            let t = i as f64 * 0.05;
            let s = (i as f64 * 0.05).min(len);
            let lost = (100..110).contains(&i) || i > n + 10;
            let tracking = if lost { TrackingSignal::Lost } else { TrackingSignal::Straight };
            sc.record_tracking(t, i >= 5, tracking, 0.05, [0.0, i as f64]);
            let truth = Truth { t_s: t, line_s_m: s, ..base };
            sc.record(&truth, 0.35, i >= 5);
        }
        sc.finish(100.0);
        let score = sc.score();
        let end = score.line_end_s.expect("the end is reached");
        assert!((end - (len - 0.05) / 0.05 * 0.05).abs() < 0.06, "end at {end}");
        assert_eq!(score.follow_start_s, Some(0.25));
        let l = score.losses.unwrap();
        assert_eq!(l.events, 1);
        assert!((l.lost_s - 0.5).abs() < 1e-9, "{l:?}");
        assert!((l.after_line_end_s - 29.0 * 0.05).abs() < 1e-9, "{l:?}");
        assert_eq!(sc.lost_at(), &[(0.0, 100.0)]);
        assert_eq!(sc.lost_intervals().len(), 1);
        assert!((sc.lost_intervals()[0].0 - 5.0).abs() < 1e-9 && (sc.lost_intervals()[0].1 - 5.5).abs() < 1e-9);
    }
}
