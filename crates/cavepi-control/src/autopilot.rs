//! The autopilot: the deployed CavePI state machine (facts section 6) as a pure step
//! function from (time, sensors, new guidance, diver command) to an [`ActuatorCommand`].
//!
//! ```text
//!   Disarmed --QR "1"--> Arming --next tick--> Acquire --line in view 5 s--> DepthHold
//!   (sticks neutral)     MANUAL + arm +        STABILIZE      ALT_HOLD once, depth PID on z,
//!                        lights on                            tracking Wait (x = 0, r = 0)
//!        ^                                                         |
//!        |                                     heading_enable_after_depth_hold_s
//!        |                                     (paper 10 s, deployed 5 s)
//!        |                                                         v
//!        +------- QR "0" from any phase: lights off, disarm, MANUAL -- Follow
//! ```
//!
//! With `acquire_hold_depth` (ours; the `cavepi` preset) Acquire asks for ALT_HOLD instead of
//! STABILIZE, so the flight controller holds the depth at which the diver let go while the
//! line is acquired; DepthHold then asks for no mode change.
//!
//! In Follow the tracking signal comes from the planner, with the command table
//!
//! | tracking | x | r |
//! |---|---|---|
//! | straight | 190 | `-PID(psi)` clipped to +/-200 |
//! | turn | -30 | `-PID2(psi)` (PID with `turn_kp_factor` x kp) clipped to +/-200 |
//! | lost | 0 | 200 (rotate to search) |
//! | wait | 0 | 0 |
//!
//! * After a turn, straight is taken only after `straight_confirmations` (3) consecutive
//!   straight guidances.
//! * Losing the line keeps the previous tracking signal (and the last yaw command) for
//!   `lost_grace_s` (5 s) after the last guidance that saw it, then declares Lost.
//! * The heading PIDs are updated only when a new guidance that saw the line arrives, with
//!   `dt` = the time since their previous update; between guidances the yaw command is held.
//!   They are reset on entering Follow and on declaring Lost, so re-acquiring has no
//!   derivative kick.
//! * Depth (DepthHold and Follow, every tick): `depth_m` from the Bar30 as the authors compute
//!   it ([`depth_from_press_abs_hpa`]), `e = depth - target`, `z = 500 + PID(e)` clipped to
//!   `[200, 800]`. ArduSub's `z > 500` ascends; too deep means `depth > target`, `e > 0`,
//!   `z > 500`: up. Bottom clearance: when the sonar's bottom distance `b` is under
//!   `bottom_clearance_m` (0.3 m) the error becomes `depth - target - b + 0.3`, i.e. it grows by
//!   `0.3 - b > 0`, which raises `z`: the vehicle is pushed up, away from the floor.
//! * Sonar readings with confidence below `sonar_min_confidence_pct` (90 %) are ignored and
//!   the previous bottom distance kept.
//! * Paper recovery: once Lost for `lost_flash_after_s` (default 40 s, an estimate of one
//!   full 360 deg search at r = 200; the paper gives no number) the lights toggle every
//!   `light_flash_period_s` (1 s) while the rotation continues, to signal the divers; they are
//!   switched back on when the line is re-acquired. Deployed: plain rotation (`None`).
//!
//! `y` is always 0. All `dt` come from the `t_s` arguments; nothing reads a clock. The
//! caller ticks [`Autopilot::step`] every `command_period_s` (0.05 s, 20 Hz) and re-sends
//! the returned sticks; `arm`, `mode` and `lights_on` are one-shot requests.
//!
//! Known limitations (intentional):
//! * The arrow markers of the paper's exit-seeking recovery and the cookie markers are not
//!   modelled yet; the search is the rotation only.
//! * Losing the line during DepthHold does not restart the acquisition timer: the vehicle
//!   enters Follow on schedule, where the lost grace and the search take over.
//! * Mode and arm requests are not acknowledged: the flight controller's replies are not an
//!   input, so a refused request is not retried.
//! * No abort on battery, leak or link loss; those belong to the caller.

use crate::pid::Pid;
use cavepi_core::messages::{ActuatorCommand, DiverCommand, Guidance, ManualControl, SensorFrame, TrackingSignal};
use cavepi_core::units::{depth_from_press_abs_hpa, FlightMode};
use serde::{Deserialize, Serialize};

mod config;
pub use config::AutopilotConfig;

/// Slack on time thresholds, s, so that ticks computed as `k * 0.05` meet them exactly.
const TIME_EPS_S: f64 = 1e-9;
/// ArduSub's neutral throttle.
const Z_NEUTRAL: i16 = 500;

/// Where the state machine is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Phase {
    /// Waiting for a diver's QR "1"; sticks neutral.
    Disarmed,
    /// Arm, MANUAL and lights were requested this tick; STABILIZE follows on the next.
    Arming,
    /// Armed in STABILIZE, sticks neutral, waiting for the line to stay in view.
    Acquire,
    /// ALT_HOLD, depth PID on z, tracking Wait.
    DepthHold,
    /// Following the line (or searching for it).
    Follow,
}

/// A snapshot for logging.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct AutopilotStatus {
    /// Time of the last tick, s.
    pub t_s: f64,
    /// State machine phase.
    pub phase: Phase,
    /// Current tracking signal.
    pub tracking: TrackingSignal,
    /// Depth from the Bar30, m (positive down).
    pub depth_m: f64,
    /// Depth target, m.
    pub depth_target_m: f64,
    /// Heading error of the last guidance that saw the line, deg.
    pub psi_deg: Option<f64>,
    /// Last accepted sonar bottom distance, m.
    pub bottom_m: Option<f64>,
    /// Whether the lights were last requested on.
    pub lights_on: bool,
    /// The last throttle command, stick units.
    pub z: i16,
    /// The last yaw command, stick units.
    pub r: i16,
}

/// The autopilot (see the module docs).
#[derive(Debug, Clone)]
pub struct Autopilot {
    cfg: AutopilotConfig,
    phase: Phase,
    heading: Pid,
    heading_turn: Pid,
    depth: Pid,
    depth_target_m: f64,
    tracking: TrackingSignal,
    /// Straight guidances seen in a row while tracking is Turn.
    straight_count: u32,
    /// Whether the latest guidance saw the line, its direction and (if seen) psi.
    latest_seen: bool,
    latest_direction: TrackingSignal,
    latest_psi_deg: Option<f64>,
    in_view_since_s: Option<f64>,
    last_seen_s: Option<f64>,
    heading_last_s: Option<f64>,
    /// Last heading PID outputs (straight, turn), r units before the sign flip.
    yaw_pid_out: (f64, f64),
    depth_hold_since_s: Option<f64>,
    depth_last_s: Option<f64>,
    depth_m: f64,
    bottom_m: Option<f64>,
    next_flash_s: Option<f64>,
    lights_on: bool,
    last_t_s: f64,
    last_manual: ManualControl,
}

impl Autopilot {
    /// A disarmed autopilot.
    pub fn new(cfg: AutopilotConfig) -> Self {
        Self {
            cfg,
            phase: Phase::Disarmed,
            heading: Pid::new(cfg.heading_pid()),
            heading_turn: Pid::new(cfg.heading_turn_pid()),
            depth: Pid::new(cfg.depth_pid()),
            depth_target_m: cfg.depth_target_m,
            tracking: TrackingSignal::Wait,
            straight_count: 0,
            latest_seen: false,
            latest_direction: TrackingSignal::Lost,
            latest_psi_deg: None,
            in_view_since_s: None,
            last_seen_s: None,
            heading_last_s: None,
            yaw_pid_out: (0.0, 0.0),
            depth_hold_since_s: None,
            depth_last_s: None,
            depth_m: 0.0,
            bottom_m: None,
            next_flash_s: None,
            lights_on: false,
            last_t_s: 0.0,
            last_manual: ManualControl::NEUTRAL,
        }
    }

    /// The configuration.
    pub fn config(&self) -> &AutopilotConfig {
        &self.cfg
    }

    /// The current phase.
    pub fn phase(&self) -> Phase {
        self.phase
    }

    /// The current tracking signal (Wait until Follow).
    pub fn tracking(&self) -> TrackingSignal {
        self.tracking
    }

    /// The period at which the caller should tick [`Autopilot::step`], s.
    pub fn command_period_s(&self) -> f64 {
        self.cfg.command_period_s
    }

    /// The depth target, m.
    pub fn depth_target_m(&self) -> f64 {
        self.depth_target_m
    }

    /// Overrides the depth target, m (e.g. 0.525 in open water); takes effect next tick.
    pub fn set_depth_target_m(&mut self, depth_target_m: f64) {
        self.depth_target_m = depth_target_m;
    }

    /// A snapshot for logging.
    pub fn status(&self) -> AutopilotStatus {
        AutopilotStatus {
            t_s: self.last_t_s,
            phase: self.phase,
            tracking: self.tracking,
            depth_m: self.depth_m,
            depth_target_m: self.depth_target_m,
            psi_deg: self.latest_psi_deg,
            bottom_m: self.bottom_m,
            lights_on: self.lights_on,
            z: self.last_manual.z,
            r: self.last_manual.r,
        }
    }

    /// One tick at time `t_s`. `guidance` is `Some` only on ticks when a new planner output
    /// arrived; `diver` is the latest QR command (`Keep` when none).
    pub fn step(
        &mut self,
        t_s: f64,
        sensors: &SensorFrame,
        guidance: Option<&Guidance>,
        diver: DiverCommand,
    ) -> ActuatorCommand {
        self.read_sensors(sensors);
        let mut cmd = ActuatorCommand { t_s, manual: ManualControl::NEUTRAL, arm: None, mode: None, lights_on: None };

        if diver == DiverCommand::Disarm {
            self.disarm();
            cmd.arm = Some(false);
            cmd.mode = Some(FlightMode::Manual);
            cmd.lights_on = Some(false);
            return self.finish(t_s, cmd);
        }

        if self.phase == Phase::Disarmed {
            if diver == DiverCommand::Arm {
                self.phase = Phase::Arming;
                self.lights_on = true;
                cmd.arm = Some(true);
                cmd.mode = Some(FlightMode::Manual);
                cmd.lights_on = Some(true);
            }
            // Guidance is ignored while disarmed.
            return self.finish(t_s, cmd);
        }

        if let Some(g) = guidance {
            self.note_guidance(t_s, g);
        }

        if self.phase == Phase::Arming {
            self.phase = Phase::Acquire;
            cmd.mode = Some(if self.cfg.acquire_hold_depth { FlightMode::AltHold } else { FlightMode::Stabilize });
        }

        if self.phase == Phase::Acquire {
            let in_view_for = self.in_view_since_s.map(|s| t_s - s);
            if in_view_for.is_some_and(|d| d >= self.cfg.depth_hold_after_in_view_s - TIME_EPS_S) {
                self.phase = Phase::DepthHold;
                self.depth_hold_since_s = Some(t_s);
                self.depth.reset();
                self.depth_last_s = None;
                if !self.cfg.acquire_hold_depth {
                    cmd.mode = Some(FlightMode::AltHold);
                }
            } else {
                return self.finish(t_s, cmd);
            }
        }

        // DepthHold or Follow: the depth loop runs every tick.
        cmd.manual.z = self.depth_command(t_s);

        if self.phase == Phase::DepthHold {
            let held_for = self.depth_hold_since_s.map_or(0.0, |s| t_s - s);
            if held_for >= self.cfg.heading_enable_after_depth_hold_s - TIME_EPS_S {
                self.enter_follow(t_s);
            } else {
                self.tracking = TrackingSignal::Wait;
                return self.finish(t_s, cmd);
            }
        } else if let Some(g) = guidance {
            if g.line_seen {
                cmd.lights_on = self.follow_on_seen(t_s, g.direction, g.psi_deg);
            }
        }

        self.check_lost(t_s);
        self.flash_lights(t_s, &mut cmd);
        let (x, r) = self.planar_command();
        cmd.manual.x = x;
        cmd.manual.r = r;
        self.finish(t_s, cmd)
    }

    fn finish(&mut self, t_s: f64, cmd: ActuatorCommand) -> ActuatorCommand {
        self.last_t_s = t_s;
        self.last_manual = cmd.manual;
        cmd
    }

    fn read_sensors(&mut self, sensors: &SensorFrame) {
        let d = depth_from_press_abs_hpa(sensors.pressure.press_abs_hpa);
        if d.is_finite() {
            self.depth_m = d;
        }
        if let Some(s) = sensors.sonar {
            if s.confidence_pct >= self.cfg.sonar_min_confidence_pct {
                self.bottom_m = Some(f64::from(s.distance_mm) / 1000.0);
            }
        }
    }

    fn disarm(&mut self) {
        // Keep what was measured (depth, bottom) and the depth target override; forget the rest.
        let (depth_m, bottom_m, target) = (self.depth_m, self.bottom_m, self.depth_target_m);
        *self = Self::new(self.cfg);
        self.depth_m = depth_m;
        self.bottom_m = bottom_m;
        self.depth_target_m = target;
    }

    fn note_guidance(&mut self, t_s: f64, g: &Guidance) {
        self.latest_seen = g.line_seen;
        self.latest_direction = g.direction;
        if g.line_seen {
            self.last_seen_s = Some(t_s);
            self.in_view_since_s.get_or_insert(t_s);
            self.latest_psi_deg = Some(g.psi_deg);
        } else {
            self.in_view_since_s = None;
        }
    }

    fn enter_follow(&mut self, t_s: f64) {
        self.phase = Phase::Follow;
        self.reset_heading();
        // The previous signal is Wait: it is kept through the grace if the line is not in
        // view right now, else the latest guidance applies at once.
        self.tracking = TrackingSignal::Wait;
        if self.latest_seen {
            if let Some(psi) = self.latest_psi_deg {
                // Tracking was Wait, not Lost, so no lights request can come of this.
                let _ = self.follow_on_seen(t_s, self.latest_direction, psi);
            }
        }
    }

    fn reset_heading(&mut self) {
        self.heading.reset();
        self.heading_turn.reset();
        self.heading_last_s = None;
        self.yaw_pid_out = (0.0, 0.0);
    }

    /// A guidance that saw the line, in Follow: the tracking rules and the heading PIDs.
    /// Returns a lights request when re-acquiring with the lights off.
    fn follow_on_seen(&mut self, t_s: f64, direction: TrackingSignal, psi_deg: f64) -> Option<bool> {
        let was_lost = self.tracking == TrackingSignal::Lost;
        match direction {
            TrackingSignal::Turn => {
                self.tracking = TrackingSignal::Turn;
                self.straight_count = 0;
            }
            TrackingSignal::Straight => {
                if self.tracking == TrackingSignal::Turn {
                    self.straight_count += 1;
                    if self.straight_count >= self.cfg.straight_confirmations {
                        self.tracking = TrackingSignal::Straight;
                        self.straight_count = 0;
                    }
                } else {
                    self.tracking = TrackingSignal::Straight;
                }
            }
            // A planner never labels a seen line so; keep the current signal.
            TrackingSignal::Lost | TrackingSignal::Wait => {}
        }
        let mut lights = None;
        if was_lost && self.tracking != TrackingSignal::Lost {
            self.next_flash_s = None;
            if !self.lights_on {
                self.lights_on = true;
                lights = Some(true);
            }
        }
        let dt = self.heading_last_s.map_or(0.0, |s| t_s - s);
        self.yaw_pid_out = (self.heading.update(psi_deg, dt), self.heading_turn.update(psi_deg, dt));
        self.heading_last_s = Some(t_s);
        lights
    }

    fn check_lost(&mut self, t_s: f64) {
        if self.tracking == TrackingSignal::Lost {
            return;
        }
        let expired = self.last_seen_s.is_none_or(|s| t_s - s > self.cfg.lost_grace_s);
        if expired {
            self.tracking = TrackingSignal::Lost;
            self.straight_count = 0;
            self.reset_heading();
            self.next_flash_s = self.cfg.lost_flash_after_s.map(|d| t_s + d);
        }
    }

    fn flash_lights(&mut self, t_s: f64, cmd: &mut ActuatorCommand) {
        if self.tracking != TrackingSignal::Lost {
            return;
        }
        if let Some(next) = self.next_flash_s {
            if t_s >= next - TIME_EPS_S {
                self.lights_on = !self.lights_on;
                cmd.lights_on = Some(self.lights_on);
                let period = self.cfg.light_flash_period_s.max(self.cfg.command_period_s);
                let mut n = next + period;
                if n <= t_s {
                    n = t_s + period;
                }
                self.next_flash_s = Some(n);
            }
        }
    }

    fn planar_command(&self) -> (i16, i16) {
        let lim = f64::from(self.cfg.yaw_limit_r).abs();
        let yaw = |u: f64| (-u).clamp(-lim, lim).round() as i16;
        match self.tracking {
            TrackingSignal::Straight => (self.cfg.straight_x, yaw(self.yaw_pid_out.0)),
            TrackingSignal::Turn => (self.cfg.turn_x, yaw(self.yaw_pid_out.1)),
            TrackingSignal::Lost => (0, self.cfg.lost_r),
            TrackingSignal::Wait => (0, 0),
        }
    }

    /// `z = 500 + PID(e)`, `e = depth - target (+ clearance - bottom when too close)`.
    fn depth_command(&mut self, t_s: f64) -> i16 {
        let mut e = self.depth_m - self.depth_target_m;
        if let Some(b) = self.bottom_m {
            if b < self.cfg.bottom_clearance_m {
                e += self.cfg.bottom_clearance_m - b;
            }
        }
        let dt = self.depth_last_s.map_or(0.0, |s| t_s - s);
        self.depth_last_s = Some(t_s);
        let u = self.depth.update(e, dt);
        let z = f64::from(Z_NEUTRAL) + u;
        let lo = f64::from(self.cfg.throttle_min_z);
        let hi = f64::from(self.cfg.throttle_max_z);
        z.clamp(lo.min(hi), hi.max(lo)).round() as i16
    }
}
