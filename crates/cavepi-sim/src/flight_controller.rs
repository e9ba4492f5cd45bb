//! An ArduSub-like flight controller for the twin: arming, modes, pilot failsafe,
//! MANUAL_CONTROL scaling, roll stabilisation, depth hold and the CavePI motor mixer.
//!
//! # What it emulates (facts sections 6, 8 and 10)
//!
//! * Stick scaling: x, y, r in +/-1000 give `1500 +/- v * 0.4 * JS_GAIN` us; z in 0..1000
//!   gives `1500 + (z - 500) * 0.8 * JS_GAIN * JS_THR_GAIN` us. Internally each channel
//!   is a normalised command `c` in [-1, 1] worth `400 c` us, so pilot surge is
//!   `x / 1000 * gain` and pilot heave `(z - 500) / 500 * gain * thr_gain`.
//! * Mixer (facts section 8): rear-left = surge + yaw, rear-right = surge - yaw,
//!   front-left = heave + roll, front-right = heave - roll; PWM = 1500 + 400 c, clamped to
//!   1100..1900. With the thruster axes of [`crate::thruster`] a positive roll command
//!   rolls starboard-down and a positive yaw command turns to starboard.
//! * Arming is accepted in MANUAL, STABILIZE and ALT_HOLD (the three modes modelled).
//!   Disarmed, every output is 1500 us and the controllers are reset.
//! * Pilot failsafe: no MANUAL_CONTROL for `FS_PILOT_TIMEOUT` (3 s) disarms.
//! * MANUAL: sticks straight to the mixer.
//! * STABILIZE: roll held level by ArduSub's structure, an angle P loop producing a rate
//!   target and a rate PID producing the roll command (gains from ArduSub's
//!   `AC_AttitudeControl_Sub` defaults, quoted from memory: FLAGGED). Pitch is not
//!   actuated on this vehicle (both vertical thrusters sit at x = 0), so it is left to the
//!   hydrostatic restoring moment. Yaw: the r stick goes to the mixer as in MANUAL.
//!   ArduSub's yaw-rate/heading hold is intentionally not modelled, because CavePI's
//!   heading PID sends r as a direct yaw effort.
//! * ALT_HOLD: STABILIZE plus depth. With z inside the dead zone (`500 +/- THR_DZ`) it holds
//!   the depth target (captured on entering the mode) with a cascade like ArduSub's
//!   position controller: depth error -> climb-rate target (P, limited to the pilot speeds)
//!   -> heave command (PI on the climb-rate error; the integrator absorbs the +1.1 N net
//!   buoyancy). Outside the dead zone z commands a climb rate, as ArduSub's
//!   `get_pilot_desired_climb_rate`, up to `PILOT_SPEED_UP` / `PILOT_SPEED_DN`, and the
//!   target depth moves with it (kept within a leash of the measured depth and below the
//!   surface). A non-finite depth (failed sensor) falls back to MANUAL, as ArduSub does.
//!
//! # Known limitations (intentional)
//! No GCS-heartbeat failsafe (the runner can model it), no EKF (attitude, rates and depth
//! are taken as given; the climb rate is a filtered finite difference of depth), no
//! output normalisation when the mixer saturates (plain clamping), no sway thrusters.
//! All state is explicit; `dt` is passed in; no clocks.

use crate::vehicle::{check_non_negative, check_positive, ParamError};
use cavepi_core::frames::Euler;
use cavepi_core::messages::{ActuatorCommand, ManualControl};
use cavepi_core::units::FlightMode;
use serde::{Deserialize, Serialize};

/// Flight controller parameters, named after their ArduSub counterparts where there is
/// one. Normalised commands are on the mixer's scale: 1.0 = 400 us.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FcParams {
    /// JS_GAIN_DEFAULT: joystick gain, dimensionless. Default 0.5.
    pub js_gain: f64,
    /// JS_THR_GAIN: extra throttle gain, dimensionless. Default 1.0.
    pub js_thr_gain: f64,
    /// Lowest output PWM, us. Default 1100.
    pub pwm_min_us: u16,
    /// Highest output PWM, us. Default 1900.
    pub pwm_max_us: u16,
    /// FS_PILOT_TIMEOUT: no pilot input for this long disarms, s. Default 3.
    pub pilot_timeout_s: f64,
    /// THR_DZ: throttle dead zone half-width around z = 500, stick units. ArduSub's default is
    /// 100; the twin's default is 0 so that CavePI's own depth PID (z = 500 + PID) acts on
    /// errors below 17 cm (see docs/benchmarks.md, calibration). Set 100 to compare.
    pub throttle_deadzone: f64,
    /// PILOT_SPEED_UP: largest commanded climb rate, m/s. Default 0.5 (50 cm/s).
    pub pilot_speed_up_mps: f64,
    /// PILOT_SPEED_DN: largest commanded descent rate, m/s. Default 0.5 (50 cm/s).
    pub pilot_speed_dn_mps: f64,
    /// ATC_ANG_RLL_P: roll angle error to roll-rate target, 1/s. Default 6.0.
    pub roll_angle_p_1ps: f64,
    /// Largest roll-rate target, rad/s. Default 1.0.
    pub roll_rate_max_rps: f64,
    /// ATC_RAT_RLL_P: roll command per rad/s of rate error. Default 0.135.
    pub roll_rate_p: f64,
    /// ATC_RAT_RLL_I: roll command per rad of integrated rate error. Default 0.09.
    pub roll_rate_i: f64,
    /// ATC_RAT_RLL_D: roll command per rad/s^2 of rate-error derivative. Default 0.0036.
    pub roll_rate_d: f64,
    /// ATC_RAT_RLL_IMAX: roll integrator limit, normalised. Default 0.444.
    pub roll_rate_imax: f64,
    /// Depth error to climb-rate target, 1/s (cf. PSC_POSZ_P). Default 2.0. Tuned here.
    pub depth_p_1ps: f64,
    /// Heave command per m/s of climb-rate error. Default 2.0. Tuned here.
    pub climb_rate_p: f64,
    /// Heave command per m of integrated climb-rate error. Default 3.0. Tuned here.
    pub climb_rate_i: f64,
    /// Heave integrator limit, normalised. Default 0.5.
    pub climb_rate_imax: f64,
    /// Heave feed-forward, normalised (negative pushes down). Default 0: the
    /// integrator learns the net buoyancy instead.
    pub heave_ff: f64,
    /// Time constant of the climb-rate filter on the depth difference, s. Default 0.05.
    pub climb_rate_filter_s: f64,
    /// Largest distance the depth target may lead the measured depth, m. Default 0.5.
    pub depth_leash_m: f64,
}

impl Default for FcParams {
    fn default() -> Self {
        Self {
            js_gain: 0.5,
            js_thr_gain: 1.0,
            pwm_min_us: 1100,
            pwm_max_us: 1900,
            pilot_timeout_s: 3.0,
            throttle_deadzone: 0.0,
            pilot_speed_up_mps: 0.5,
            pilot_speed_dn_mps: 0.5,
            roll_angle_p_1ps: 6.0,
            roll_rate_max_rps: 1.0,
            roll_rate_p: 0.135,
            roll_rate_i: 0.09,
            roll_rate_d: 0.0036,
            roll_rate_imax: 0.444,
            depth_p_1ps: 2.0,
            climb_rate_p: 2.0,
            climb_rate_i: 3.0,
            climb_rate_imax: 0.5,
            heave_ff: 0.0,
            climb_rate_filter_s: 0.05,
            depth_leash_m: 0.5,
        }
    }
}

impl FcParams {
    /// Rejects non-physical values, naming the field.
    pub fn validate(&self) -> Result<(), ParamError> {
        for (n, v) in [
            ("js_gain", self.js_gain),
            ("js_thr_gain", self.js_thr_gain),
            ("pilot_timeout_s", self.pilot_timeout_s),
            ("roll_rate_max_rps", self.roll_rate_max_rps),
        ] {
            check_positive(n, v)?;
        }
        for (n, v) in [
            ("throttle_deadzone", self.throttle_deadzone),
            ("pilot_speed_up_mps", self.pilot_speed_up_mps),
            ("pilot_speed_dn_mps", self.pilot_speed_dn_mps),
            ("roll_angle_p_1ps", self.roll_angle_p_1ps),
            ("roll_rate_p", self.roll_rate_p),
            ("roll_rate_i", self.roll_rate_i),
            ("roll_rate_d", self.roll_rate_d),
            ("roll_rate_imax", self.roll_rate_imax),
            ("depth_p_1ps", self.depth_p_1ps),
            ("climb_rate_p", self.climb_rate_p),
            ("climb_rate_i", self.climb_rate_i),
            ("climb_rate_imax", self.climb_rate_imax),
            ("climb_rate_filter_s", self.climb_rate_filter_s),
            ("depth_leash_m", self.depth_leash_m),
        ] {
            check_non_negative(n, v)?;
        }
        if !self.heave_ff.is_finite() {
            return Err(ParamError::NotFinite { field: "heave_ff".into() });
        }
        if self.throttle_deadzone >= 500.0 {
            return Err(ParamError::Invalid { field: "throttle_deadzone".into(), reason: "must be < 500".into() });
        }
        if !(self.pwm_min_us < 1500 && 1500 < self.pwm_max_us) {
            return Err(ParamError::Invalid {
                field: "pwm_min_us".into(),
                reason: "need pwm_min_us < 1500 < pwm_max_us".into(),
            });
        }
        Ok(())
    }
}

/// The flight controller's state.
#[derive(Debug, Clone)]
pub struct FlightController {
    params: FcParams,
    armed: bool,
    mode: FlightMode,
    manual: ManualControl,
    last_pilot_t_s: f64,
    roll_i: f64,
    prev_rate_err: Option<f64>,
    heave_i: f64,
    depth_target_m: Option<f64>,
    prev_depth_m: Option<f64>,
    climb_rate_mps: f64,
}

impl FlightController {
    /// A disarmed controller in MANUAL. Does not validate: call [`FcParams::validate`]
    /// (or use [`FlightController::try_new`]) on parameters from a file.
    pub fn new(params: FcParams) -> Self {
        Self {
            params,
            armed: false,
            mode: FlightMode::Manual,
            manual: ManualControl::NEUTRAL,
            last_pilot_t_s: f64::NEG_INFINITY,
            roll_i: 0.0,
            prev_rate_err: None,
            heave_i: 0.0,
            depth_target_m: None,
            prev_depth_m: None,
            climb_rate_mps: 0.0,
        }
    }

    /// Validates the parameters, then [`FlightController::new`].
    pub fn try_new(params: FcParams) -> Result<Self, ParamError> {
        params.validate()?;
        Ok(Self::new(params))
    }

    /// The parameters.
    pub fn params(&self) -> &FcParams {
        &self.params
    }

    /// Whether the motors are armed.
    pub fn armed(&self) -> bool {
        self.armed
    }

    /// The current flight mode.
    pub fn mode(&self) -> FlightMode {
        self.mode
    }

    /// The depth ALT_HOLD is holding, m (None outside ALT_HOLD or before the first step).
    pub fn depth_target_m(&self) -> Option<f64> {
        self.depth_target_m
    }

    /// The latest stored pilot input.
    pub fn manual(&self) -> ManualControl {
        self.manual
    }

    fn reset_controllers(&mut self) {
        self.roll_i = 0.0;
        self.prev_rate_err = None;
        self.heave_i = 0.0;
        self.depth_target_m = None;
    }

    /// Applies one autopilot command received at `t_s`: mode change, then arm/disarm,
    /// then stores MANUAL_CONTROL and its receipt time (every command carries sticks).
    pub fn handle(&mut self, t_s: f64, cmd: &ActuatorCommand) {
        if let Some(m) = cmd.mode {
            if m != self.mode {
                self.mode = m;
                self.reset_controllers();
            }
        }
        if let Some(arm) = cmd.arm {
            // ArduSub arms in MANUAL, STABILIZE and ALT_HOLD: every mode modelled here.
            if arm != self.armed {
                self.armed = arm;
                self.reset_controllers();
            }
        }
        self.manual = cmd.manual;
        self.last_pilot_t_s = t_s;
    }

    fn pwm(&self, c: f64) -> u16 {
        let us = (1500.0 + 400.0 * c).round();
        us.clamp(self.params.pwm_min_us as f64, self.params.pwm_max_us as f64) as u16
    }

    /// Roll PID (angle P -> rate PID), normalised roll command.
    fn roll_command(&mut self, roll_rad: f64, p_rps: f64, dt_s: f64) -> f64 {
        let p = &self.params;
        let rate_target = (-p.roll_angle_p_1ps * roll_rad).clamp(-p.roll_rate_max_rps, p.roll_rate_max_rps);
        let err = rate_target - p_rps;
        let d = match self.prev_rate_err {
            Some(prev) if dt_s > 0.0 => (err - prev) / dt_s,
            _ => 0.0,
        };
        self.prev_rate_err = Some(err);
        self.roll_i = (self.roll_i + p.roll_rate_i * err * dt_s).clamp(-p.roll_rate_imax, p.roll_rate_imax);
        (p.roll_rate_p * err + self.roll_i + p.roll_rate_d * d).clamp(-1.0, 1.0)
    }

    /// The pilot's climb-rate demand from z, m/s up (ArduSub `get_pilot_desired_climb_rate`).
    fn pilot_climb_rate_mps(&self) -> f64 {
        let p = &self.params;
        let z = self.manual.z as f64;
        let (lo, hi) = (500.0 - p.throttle_deadzone, 500.0 + p.throttle_deadzone);
        if z > hi {
            p.pilot_speed_up_mps * ((z - hi) / (1000.0 - hi)).min(1.0)
        } else if z < lo {
            -p.pilot_speed_dn_mps * ((lo - z) / lo).min(1.0)
        } else {
            0.0
        }
    }

    /// Depth hold, normalised heave command (positive = up).
    fn heave_command(&mut self, depth_m: f64, dt_s: f64) -> f64 {
        let pilot = self.pilot_climb_rate_mps();
        let p = self.params.clone();
        let target = self.depth_target_m.get_or_insert(depth_m);
        if pilot != 0.0 {
            *target -= pilot * dt_s;
        }
        *target = target.clamp((depth_m - p.depth_leash_m).max(0.0), depth_m + p.depth_leash_m);
        let climb_target = if pilot != 0.0 {
            pilot
        } else {
            (p.depth_p_1ps * (depth_m - *target)).clamp(-p.pilot_speed_dn_mps, p.pilot_speed_up_mps)
        };
        let err = climb_target - self.climb_rate_mps;
        self.heave_i = (self.heave_i + p.climb_rate_i * err * dt_s).clamp(-p.climb_rate_imax, p.climb_rate_imax);
        (p.heave_ff + p.climb_rate_p * err + self.heave_i).clamp(-1.0, 1.0)
    }

    /// One control cycle at `t_s`: the four thruster PWMs (rear-left, rear-right,
    /// front-left, front-right), us. `attitude` and `rates_body_rps` as the IMU gives them,
    /// `depth_m` positive down.
    pub fn step(&mut self, t_s: f64, attitude: Euler, rates_body_rps: [f64; 3], depth_m: f64, dt_s: f64) -> [u16; 4] {
        // Climb-rate estimate: first-order filtered finite difference of depth.
        if depth_m.is_finite() {
            if let Some(prev) = self.prev_depth_m {
                if dt_s > 0.0 {
                    let raw = -(depth_m - prev) / dt_s;
                    let tau = self.params.climb_rate_filter_s;
                    let a = if tau > 0.0 { 1.0 - (-dt_s / tau).exp() } else { 1.0 };
                    self.climb_rate_mps += a * (raw - self.climb_rate_mps);
                }
            }
            self.prev_depth_m = Some(depth_m);
        } else if self.mode == FlightMode::AltHold {
            // Depth sensor failure: depth modes fall back to MANUAL (facts section 10).
            self.mode = FlightMode::Manual;
            self.reset_controllers();
        }
        if self.armed && t_s - self.last_pilot_t_s > self.params.pilot_timeout_s {
            self.armed = false;
            self.reset_controllers();
        }
        if !self.armed {
            return [1500; 4];
        }
        let p = &self.params;
        let m = self.manual;
        let surge = m.x as f64 / 1000.0 * p.js_gain;
        let yaw = m.r as f64 / 1000.0 * p.js_gain;
        let pilot_heave = (m.z as f64 - 500.0) / 500.0 * p.js_gain * p.js_thr_gain;
        let (heave, roll) = match self.mode {
            FlightMode::Manual => (pilot_heave, 0.0),
            FlightMode::Stabilize => (pilot_heave, self.roll_command(attitude.roll_rad, rates_body_rps[0], dt_s)),
            FlightMode::AltHold => {
                let roll = self.roll_command(attitude.roll_rad, rates_body_rps[0], dt_s);
                (self.heave_command(depth_m, dt_s), roll)
            }
        };
        [self.pwm(surge + yaw), self.pwm(surge - yaw), self.pwm(heave + roll), self.pwm(heave - roll)]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dynamics::{RigidBodyState, Vehicle};
    use crate::thruster::{steady_thrust_n, ThrusterBank};
    use crate::vehicle::VehicleParams;

    fn cmd(t_s: f64, x: i16, z: i16, r: i16) -> ActuatorCommand {
        ActuatorCommand { t_s, manual: ManualControl { x, y: 0, z, r }, arm: None, mode: None, lights_on: None }
    }

    fn armed_fc(mode: FlightMode) -> FlightController {
        let mut fc = FlightController::new(FcParams::default());
        fc.handle(0.0, &ActuatorCommand { arm: Some(true), mode: Some(mode), ..cmd(0.0, 0, 500, 0) });
        assert!(fc.armed());
        assert_eq!(fc.mode(), mode);
        fc
    }

    fn level() -> Euler {
        Euler::default()
    }

    #[test]
    fn manual_stick_scaling() {
        let mut fc = armed_fc(FlightMode::Manual);
        fc.handle(0.1, &cmd(0.1, 190, 500, 0));
        assert_eq!(fc.step(0.1, level(), [0.0; 3], 1.0, 0.005), [1538, 1538, 1500, 1500]);
        fc.handle(0.2, &cmd(0.2, 0, 800, 0));
        assert_eq!(fc.step(0.2, level(), [0.0; 3], 1.0, 0.005), [1500, 1500, 1620, 1620]);
        fc.handle(0.3, &cmd(0.3, 1000, 0, 0));
        assert_eq!(fc.step(0.3, level(), [0.0; 3], 1.0, 0.005), [1700, 1700, 1300, 1300]);
        // Positive r: port rear up, starboard rear down (turns to starboard).
        fc.handle(0.4, &cmd(0.4, 190, 500, 200));
        assert_eq!(fc.step(0.4, level(), [0.0; 3], 1.0, 0.005), [1578, 1498, 1500, 1500]);
    }

    #[test]
    fn clamps_to_pwm_limits() {
        let params = FcParams { js_gain: 1.0, ..Default::default() };
        let mut fc = FlightController::new(params);
        fc.handle(0.0, &ActuatorCommand { arm: Some(true), ..cmd(0.0, 1000, 500, 1000) });
        assert_eq!(fc.step(0.0, level(), [0.0; 3], 1.0, 0.005), [1900, 1500, 1500, 1500]);
        fc.handle(0.0, &cmd(0.0, -1000, 500, 1000));
        assert_eq!(fc.step(0.0, level(), [0.0; 3], 1.0, 0.005), [1500, 1100, 1500, 1500]);
    }

    #[test]
    fn positive_yaw_stick_gives_positive_yaw_moment() {
        let mut fc = armed_fc(FlightMode::Manual);
        fc.handle(0.0, &cmd(0.0, 0, 500, 300));
        let pwm = fc.step(0.0, level(), [0.0; 3], 1.0, 0.005);
        let tp = crate::thruster::ThrusterParams::default();
        let mut bank = ThrusterBank::default();
        bank.step(&tp, pwm, 10.0);
        let tau = bank.tau_body(&tp);
        // rear-left (port) pushes forward, rear-right backward: N = 0.1435 (F0 - F1) > 0
        let want = 0.1435 * (steady_thrust_n(&tp, pwm[0] as f64) - steady_thrust_n(&tp, pwm[1] as f64));
        assert!(want > 0.1 && (tau[5] - want).abs() < 1e-3 * want, "N = {} vs {want}", tau[5]);
    }

    #[test]
    fn disarmed_outputs_neutral_and_pilot_timeout_disarms() {
        let mut fc = FlightController::new(FcParams::default());
        fc.handle(0.0, &cmd(0.0, 500, 900, 500));
        assert_eq!(fc.step(0.0, level(), [0.0; 3], 1.0, 0.005), [1500; 4]);
        fc.handle(1.0, &ActuatorCommand { arm: Some(true), ..cmd(1.0, 500, 900, 0) });
        assert_ne!(fc.step(1.0, level(), [0.0; 3], 1.0, 0.005), [1500; 4]);
        // No more pilot input: still armed at 3.9 s, disarmed after 4.0 s.
        assert!(fc.step(3.9, level(), [0.0; 3], 1.0, 0.005) != [1500; 4] && fc.armed());
        assert_eq!(fc.step(4.01, level(), [0.0; 3], 1.0, 0.005), [1500; 4]);
        assert!(!fc.armed());
        // A disarm request also neutralises the outputs.
        fc.handle(5.0, &ActuatorCommand { arm: Some(true), ..cmd(5.0, 500, 500, 0) });
        fc.handle(5.1, &ActuatorCommand { arm: Some(false), ..cmd(5.1, 500, 500, 0) });
        assert_eq!(fc.step(5.1, level(), [0.0; 3], 1.0, 0.005), [1500; 4]);
    }

    #[test]
    fn depth_sensor_failure_falls_back_to_manual() {
        let mut fc = armed_fc(FlightMode::AltHold);
        fc.step(0.0, level(), [0.0; 3], f64::NAN, 0.005);
        assert_eq!(fc.mode(), FlightMode::Manual);
    }

    /// Closed loop: flight controller at 200 Hz, sticks re-sent at 20 Hz, thrusters with
    /// lag, Fossen dynamics. Calls `f(t, state, fc)` every step.
    fn closed_loop(
        fc: &mut FlightController,
        vp: VehicleParams,
        s0: RigidBodyState,
        sticks: impl Fn(f64) -> (i16, i16, i16),
        disturbance: [f64; 6],
        t_end_s: f64,
        mut f: impl FnMut(f64, &RigidBodyState),
    ) -> RigidBodyState {
        let v = Vehicle::new(vp).unwrap();
        let tp = v.params().thrusters.clone();
        let dt = 0.005;
        let mut s = s0;
        let mut bank = ThrusterBank::default();
        for k in 0..(t_end_s / dt).round() as usize {
            let t = k as f64 * dt;
            if k % 10 == 0 {
                let (x, z, r) = sticks(t);
                fc.handle(t, &cmd(t, x, z, r));
            }
            let pwm = fc.step(t, s.euler(), [s.nu[3], s.nu[4], s.nu[5]], s.eta[2], dt);
            bank.step(&tp, pwm, dt);
            let thr = bank.tau_body(&tp);
            let tau: [f64; 6] = std::array::from_fn(|i| thr[i] + disturbance[i]);
            s = v.step_rk4(&s, &tau, [0.0; 3], 1.0, dt);
            f(t + dt, &s);
        }
        s
    }

    fn rolled(deg: f64) -> RigidBodyState {
        RigidBodyState { eta: [0.0, 0.0, 2.0, deg.to_radians(), 0.0, 0.0], ..Default::default() }
    }

    #[test]
    fn stabilize_levels_against_a_roll_disturbance() {
        // A constant 0.2 N m roll moment (e.g. an off-centre payload) leans the passive
        // vehicle by about 30 deg; STABILIZE must bring it back near level.
        let dist = [0.0, 0.0, 0.0, 0.2, 0.0, 0.0];
        let mut manual = armed_fc(FlightMode::Manual);
        let sm =
            closed_loop(&mut manual, VehicleParams::default(), rolled(0.0), |_| (0, 500, 0), dist, 20.0, |_, _| {});
        assert!(sm.eta[3].to_degrees() > 20.0, "passive lean {}", sm.eta[3].to_degrees());
        let mut stab = armed_fc(FlightMode::Stabilize);
        let mut worst_late: f64 = 0.0;
        let ss = closed_loop(
            &mut stab,
            VehicleParams::default(),
            rolled(0.0),
            |_| (0, 500, 0),
            dist,
            20.0,
            |t, s| {
                if t > 10.0 {
                    worst_late = worst_late.max(s.eta[3].abs());
                }
            },
        );
        assert!(worst_late.to_degrees() < 3.0, "stabilized roll {} deg", worst_late.to_degrees());
        assert!(ss.eta[3].abs().to_degrees() < 3.0);
    }

    #[test]
    fn stabilize_levels_a_rolled_vehicle_faster_than_passive() {
        let settle = |mode: FlightMode| -> f64 {
            let mut fc = armed_fc(mode);
            let mut last_out = 0.0;
            closed_loop(
                &mut fc,
                VehicleParams::default(),
                rolled(30.0),
                |_| (0, 500, 0),
                [0.0; 6],
                10.0,
                |t, s| {
                    if s.eta[3].abs() > 3f64.to_radians() {
                        last_out = t;
                    }
                },
            );
            last_out
        };
        let (t_stab, t_manual) = (settle(FlightMode::Stabilize), settle(FlightMode::Manual));
        // Measured: 1.26 s vs 2.21 s. The dead band (+/-28 us) leaves small errors to the
        // hydrostatic moment, so the gain over passive is modest.
        assert!(t_stab < 1.5, "STABILIZE settles within 3 deg after {t_stab} s");
        assert!(t_stab < 0.7 * t_manual, "STABILIZE {t_stab} s vs passive {t_manual} s");
    }

    #[test]
    fn alt_hold_holds_depth_against_net_buoyancy() {
        let vp = VehicleParams::default();
        assert!(vp.buoyancy_n() - vp.weight_n() > 1.0);
        let mut fc = armed_fc(FlightMode::AltHold);
        let d0 = 1.0;
        let s0 = RigidBodyState { eta: [0.0, 0.0, d0, 0.0, 0.0, 0.0], ..Default::default() };
        let mut worst: f64 = 0.0;
        closed_loop(
            &mut fc,
            vp,
            s0,
            |_| (0, 500, 0),
            [0.0; 6],
            60.0,
            |_, s| {
                worst = worst.max((s.eta[2] - d0).abs());
            },
        );
        assert!(worst < 0.025, "depth error up to {worst} m");
        assert_eq!(fc.depth_target_m(), Some(d0));
    }

    #[test]
    fn alt_hold_holds_depth_while_cruising() {
        // x = 190 and some yaw, as CavePI sends them while following the line.
        let mut fc = armed_fc(FlightMode::AltHold);
        let d0 = 0.35;
        let s0 = RigidBodyState { eta: [0.0, 0.0, d0, 0.0, 0.0, 0.0], ..Default::default() };
        let mut worst: f64 = 0.0;
        let s = closed_loop(
            &mut fc,
            VehicleParams::default(),
            s0,
            |t| (190, 500, if (t as i64) % 10 < 5 { 150 } else { -150 }),
            [0.0; 6],
            60.0,
            |_, s| {
                worst = worst.max((s.eta[2] - d0).abs());
            },
        );
        // It does cruise (about 0.26 m/s at 1538 us with these thrust and drag models).
        assert!(s.nu[0] > 0.1, "u = {}", s.nu[0]);
        assert!(worst < 0.025, "depth error up to {worst} m");
    }

    #[test]
    fn alt_hold_climbs_outside_the_dead_zone_then_holds_the_new_depth() {
        // ArduSub's own dead zone, THR_DZ = 100 (the twin's default is 0)
        let mut fc = FlightController::new(FcParams { throttle_deadzone: 100.0, ..FcParams::default() });
        fc.handle(0.0, &ActuatorCommand { arm: Some(true), mode: Some(FlightMode::AltHold), ..cmd(0.0, 0, 500, 0) });
        let s0 = RigidBodyState { eta: [0.0, 0.0, 3.0, 0.0, 0.0, 0.0], ..Default::default() };
        // z = 800 for 4 s: 0.5 m/s * (800 - 600) / 400 = 0.25 m/s up, then centred.
        let mut depth_at_4 = 0.0;
        let s = closed_loop(
            &mut fc,
            VehicleParams::default(),
            s0,
            |t| (0, if t < 4.0 { 800 } else { 500 }, 0),
            [0.0; 6],
            20.0,
            |t, s| {
                if (t - 4.0).abs() < 1e-9 {
                    depth_at_4 = s.eta[2];
                }
            },
        );
        assert!(depth_at_4 < 2.2 && depth_at_4 > 1.9, "climbed to {depth_at_4} m after 4 s");
        let target = fc.depth_target_m().unwrap();
        assert!((s.eta[2] - target).abs() < 0.02, "holds {target} m, at {} m", s.eta[2]);
        // z = 200 descends.
        let s2 = closed_loop(&mut fc, VehicleParams::default(), s, |_| (0, 200, 0), [0.0; 6], 2.0, |_, _| {});
        assert!(s2.eta[2] > s.eta[2] + 0.3, "descended from {} to {}", s.eta[2], s2.eta[2]);
    }

    #[test]
    fn bad_params_rejected() {
        assert!(FlightController::try_new(FcParams { js_gain: 0.0, ..Default::default() }).is_err());
        assert!(FlightController::try_new(FcParams { throttle_deadzone: 600.0, ..Default::default() }).is_err());
        assert!(FlightController::try_new(FcParams { pwm_max_us: 1400, ..Default::default() }).is_err());
    }
}
