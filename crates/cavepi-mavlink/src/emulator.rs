//! The vehicle's side for the twin: [`SubEmulator`], an ArduSub-like MAVLink endpoint as a pure
//! state machine (what ArduSub SITL is for a real Pixhawk, without its firmware).
//!
//! [`SubEmulator::handle`] takes one received message and returns the replies (COMMAND_ACK);
//! [`SubEmulator::poll`] takes the twin's [`SubState`] and `now_s`, runs the failsafes and
//! returns the streams due: HEARTBEAT at 1 Hz, ATTITUDE and SCALED_PRESSURE2 at 10 Hz and
//! SYS_STATUS at 1 Hz by default (REQUEST_DATA_STREAM and MAV_CMD_SET_MESSAGE_INTERVAL change
//! them). The pilot's MANUAL_CONTROL is stored with its time and given to the twin's flight
//! controller as a [`cavepi_core::messages::ActuatorCommand`] by [`SubEmulator::take_fc_command`].
//!
//! ArduSub behaviour emulated (see docs/mavlink.md for what is left out):
//! * COMMAND_LONG MAV_CMD_COMPONENT_ARM_DISARM (param1 1 or 0, else UNSUPPORTED),
//!   MAV_CMD_DO_SET_MODE (param2 the custom mode; unknown modes, and modes that need a position
//!   estimate the twin does not provide, DENIED), MAV_CMD_DO_SET_SERVO (motor outputs 1..=8 and
//!   outputs outside 1..=16 DENIED, others, the lights on 9 and 10 included, ACCEPTED),
//!   MAV_CMD_SET_MESSAGE_INTERVAL for the streamed messages; any other command UNSUPPORTED.
//! * SET_MODE (acknowledged with command MAV_CMD_DO_SET_MODE: rust-mavlink's MavCmd has no
//!   value 11, the SET_MODE message id ArduPilot puts in that ack).
//! * MANUAL_CONTROL taken only from the GCS system id (255) and only when aimed at us.
//! * FS_PILOT_TIMEOUT: armed with no MANUAL_CONTROL for 3 s -> disarm (the timer restarts at
//!   arming). FS_GCS: armed, a GCS heartbeat from system 255 seen once, none for 5 s -> disarm.

// SET_MODE and REQUEST_DATA_STREAM are deprecated in MAVLink, but ArduSub still handles them and
// pymavlink's `set_mode` and MAVProxy send them.
#![allow(deprecated)]

use crate::link::{next_due, GCS_SYSTEM_ID};
use crate::modes::SubMode;
use cavepi_core::messages::{ActuatorCommand, ManualControl};
use mavlink::dialects::ardupilotmega::{
    MavAutopilot, MavCmd, MavDataStream, MavMessage, MavModeFlag, MavResult, MavState, MavSysStatusSensor, MavType,
    ATTITUDE_DATA, COMMAND_ACK_DATA, COMMAND_LONG_DATA, HEARTBEAT_DATA, SCALED_PRESSURE2_DATA, SYS_STATUS_DATA,
};
use mavlink::MavHeader;

/// MAVLink message ids of the streamed messages (for SET_MESSAGE_INTERVAL).
pub mod msg_ids {
    /// HEARTBEAT.
    pub const HEARTBEAT: u32 = 0;
    /// SYS_STATUS.
    pub const SYS_STATUS: u32 = 1;
    /// ATTITUDE.
    pub const ATTITUDE: u32 = 30;
    /// SCALED_PRESSURE2.
    pub const SCALED_PRESSURE2: u32 = 137;
}

/// Settings of the emulated vehicle. Periods in seconds (`None`: not streamed).
#[derive(Debug, Clone, PartialEq)]
pub struct EmulatorConfig {
    /// Our system id (ArduSub's SYSID_THISMAV default, 1).
    pub system_id: u8,
    /// Our component id (MAV_COMP_ID_AUTOPILOT1, 1).
    pub component_id: u8,
    /// The GCS whose heartbeats and pilot input count (SYSID_MYGCS, 255).
    pub gcs_system_id: u8,
    /// HEARTBEAT period (1 s; fixed in ArduPilot, changeable here).
    pub heartbeat_period_s: f64,
    /// ATTITUDE period (0.1 s).
    pub attitude_period_s: Option<f64>,
    /// SCALED_PRESSURE2 period (0.1 s).
    pub pressure_period_s: Option<f64>,
    /// SYS_STATUS period (1 s).
    pub sys_status_period_s: Option<f64>,
    /// FS_PILOT_TIMEOUT (3 s); `None` disables the pilot-input failsafe.
    pub pilot_timeout_s: Option<f64>,
    /// FS_GCS_TIMEOUT (5 s); `None` disables the GCS failsafe.
    pub gcs_timeout_s: Option<f64>,
    /// The mode at boot (MANUAL).
    pub initial_mode: SubMode,
    /// Whether a depth sensor is present (ALT_HOLD, SURFTRAK need it).
    pub depth_sensor: bool,
}

impl Default for EmulatorConfig {
    fn default() -> Self {
        Self {
            system_id: 1,
            component_id: 1,
            gcs_system_id: GCS_SYSTEM_ID,
            heartbeat_period_s: 1.0,
            attitude_period_s: Some(0.1),
            pressure_period_s: Some(0.1),
            sys_status_period_s: Some(1.0),
            pilot_timeout_s: Some(3.0),
            gcs_timeout_s: Some(5.0),
            initial_mode: SubMode::Manual,
            depth_sensor: true,
        }
    }
}

/// What the twin tells the emulator about the vehicle at one poll.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SubState {
    /// Roll, rad.
    pub roll_rad: f64,
    /// Pitch, rad.
    pub pitch_rad: f64,
    /// Yaw, rad (sent wrapped to -pi..pi, as ArduPilot does).
    pub yaw_rad: f64,
    /// Body roll rate, rad/s.
    pub roll_rate_rps: f64,
    /// Body pitch rate, rad/s.
    pub pitch_rate_rps: f64,
    /// Body yaw rate, rad/s.
    pub yaw_rate_rps: f64,
    /// The Bar30's absolute pressure, hPa (`press_abs_hpa_from_depth` for a noiseless sensor).
    pub press_abs_hpa: f64,
    /// Water temperature, degrees C.
    pub temperature_c: f64,
    /// Battery voltage, V.
    pub battery_voltage_v: f64,
    /// Battery current, A (None: not measured, sent as -1).
    pub battery_current_a: Option<f64>,
    /// Battery remaining, % (None: unknown, sent as -1).
    pub battery_remaining_pct: Option<u8>,
}

impl SubState {
    /// Level, still, at `depth_m` in the CavePI autopilot's pressure convention, 15 C, a full 4S
    /// battery (16.0 V).
    pub fn at_depth(depth_m: f64) -> Self {
        Self {
            roll_rad: 0.0,
            pitch_rad: 0.0,
            yaw_rad: 0.0,
            roll_rate_rps: 0.0,
            pitch_rate_rps: 0.0,
            yaw_rate_rps: 0.0,
            press_abs_hpa: cavepi_core::units::press_abs_hpa_from_depth(depth_m),
            temperature_c: 15.0,
            battery_voltage_v: 16.0,
            battery_current_a: None,
            battery_remaining_pct: Some(100),
        }
    }
}

/// The latest pilot input (MANUAL_CONTROL) and when it arrived.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PilotInput {
    /// x, y, z, r as received (not clamped).
    pub manual: ManualControl,
    /// The button bitmask.
    pub buttons: u16,
    /// Receive time, ms of `now_s` (kept integral so the type is `Eq`); see [`PilotInput::t_s`].
    pub t_ms: i64,
}

impl PilotInput {
    /// Receive time, s.
    pub fn t_s(&self) -> f64 {
        self.t_ms as f64 / 1000.0
    }
}

/// Why the vehicle disarmed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DisarmReason {
    /// MAV_CMD_COMPONENT_ARM_DISARM with param1 = 0.
    Command,
    /// FS_PILOT_TIMEOUT: no MANUAL_CONTROL for `pilot_timeout_s` while armed.
    PilotTimeout,
    /// FS_GCS: no GCS heartbeat for `gcs_timeout_s` while armed.
    GcsTimeout,
}

/// What happened inside the emulator.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum EmulatorEvent {
    /// Armed by command.
    Armed {
        /// When, s.
        t_s: f64,
    },
    /// Disarmed.
    Disarmed {
        /// Why.
        reason: DisarmReason,
        /// When, s.
        t_s: f64,
    },
    /// The mode changed.
    ModeChanged {
        /// The new mode.
        mode: SubMode,
        /// When, s.
        t_s: f64,
    },
    /// A servo output was set by DO_SET_SERVO.
    ServoSet {
        /// Output number (1-based).
        output: u8,
        /// Pulse width, us.
        pwm_us: u16,
        /// When, s.
        t_s: f64,
    },
}

#[derive(Debug, Clone, Copy)]
struct Stream {
    period_s: Option<f64>,
    next_s: f64,
}

impl Stream {
    fn new(period_s: Option<f64>) -> Self {
        Self { period_s, next_s: f64::NEG_INFINITY }
    }

    fn due(&mut self, now_s: f64) -> bool {
        let Some(p) = self.period_s.filter(|p| *p > 0.0) else {
            return false;
        };
        if now_s >= self.next_s {
            self.next_s = next_due(self.next_s, now_s, p);
            true
        } else {
            false
        }
    }

    fn set(&mut self, period_s: Option<f64>) {
        self.period_s = period_s;
        self.next_s = f64::NEG_INFINITY;
    }
}

/// The emulated ArduSub (see the module docs).
#[derive(Debug, Clone)]
pub struct SubEmulator {
    cfg: EmulatorConfig,
    armed: bool,
    mode: SubMode,
    pilot: Option<PilotInput>,
    pilot_timer_s: f64,
    gcs_heartbeat_s: Option<f64>,
    servo_pwm_us: [Option<u16>; 16],
    heartbeat: Stream,
    attitude: Stream,
    pressure: Stream,
    sys_status: Stream,
    events: Vec<EmulatorEvent>,
    fc_pending: Option<ActuatorCommand>,
}

impl SubEmulator {
    /// A disarmed vehicle in `cfg.initial_mode`.
    pub fn new(cfg: EmulatorConfig) -> Self {
        Self {
            armed: false,
            mode: cfg.initial_mode,
            pilot: None,
            pilot_timer_s: f64::NEG_INFINITY,
            gcs_heartbeat_s: None,
            servo_pwm_us: [None; 16],
            heartbeat: Stream::new(Some(cfg.heartbeat_period_s)),
            attitude: Stream::new(cfg.attitude_period_s),
            pressure: Stream::new(cfg.pressure_period_s),
            sys_status: Stream::new(cfg.sys_status_period_s),
            events: Vec::new(),
            fc_pending: None,
            cfg,
        }
    }

    /// The configuration.
    pub fn config(&self) -> &EmulatorConfig {
        &self.cfg
    }

    /// The header our messages go out with.
    pub fn header(&self) -> MavHeader {
        MavHeader { system_id: self.cfg.system_id as u32, component_id: self.cfg.component_id, sequence: 0 }
    }

    /// Whether the motors are armed.
    pub fn armed(&self) -> bool {
        self.armed
    }

    /// The current mode.
    pub fn mode(&self) -> SubMode {
        self.mode
    }

    /// The latest MANUAL_CONTROL, if any arrived.
    pub fn pilot_input(&self) -> Option<PilotInput> {
        self.pilot
    }

    /// The sticks the flight controller should fly now: the latest pilot input while armed and
    /// fresh (within the pilot timeout), else neutral.
    pub fn sticks(&self, now_s: f64) -> ManualControl {
        match (self.armed, self.pilot) {
            (true, Some(p)) if self.cfg.pilot_timeout_s.is_none_or(|t| now_s - p.t_s() <= t) => p.manual,
            _ => ManualControl::NEUTRAL,
        }
    }

    /// The last PWM DO_SET_SERVO put on `output` (1-based), if any.
    pub fn servo_pwm_us(&self, output: u8) -> Option<u16> {
        let i = output.checked_sub(1)? as usize;
        self.servo_pwm_us.get(i).copied().flatten()
    }

    /// Lights on: output 9 above 1500 us (CavePI's lights are on outputs 9 and 10).
    pub fn lights_on(&self) -> bool {
        self.servo_pwm_us(9).is_some_and(|p| p > 1500)
    }

    /// Events since the last call.
    pub fn take_events(&mut self) -> Vec<EmulatorEvent> {
        std::mem::take(&mut self.events)
    }

    /// What changed for the twin's flight controller since the last call, as the
    /// [`ActuatorCommand`] `cavepi_sim::flight_controller::FlightController::handle` takes: the
    /// latest sticks (stamped with their receive time), an arm/disarm and a mode change (only for
    /// the modes the twin models: MANUAL, STABILIZE, ALT_HOLD), the lights. `None` when nothing
    /// arrived, so that the flight controller's own pilot timer keeps running.
    pub fn take_fc_command(&mut self) -> Option<ActuatorCommand> {
        self.fc_pending.take()
    }

    fn fc(&mut self, now_s: f64) -> &mut ActuatorCommand {
        let manual = self.pilot.map_or(ManualControl::NEUTRAL, |p| p.manual);
        self.fc_pending.get_or_insert(ActuatorCommand { t_s: now_s, manual, arm: None, mode: None, lights_on: None })
    }

    fn set_armed(&mut self, now_s: f64, armed: bool, reason: DisarmReason) {
        if armed == self.armed {
            return;
        }
        self.armed = armed;
        if armed {
            self.pilot_timer_s = now_s;
            self.events.push(EmulatorEvent::Armed { t_s: now_s });
        } else {
            self.events.push(EmulatorEvent::Disarmed { reason, t_s: now_s });
        }
        self.fc(now_s).arm = Some(armed);
    }

    fn mode_result(&self, mode: Option<SubMode>) -> MavResult {
        match mode {
            None => MavResult::MAV_RESULT_DENIED,
            Some(SubMode::Auto | SubMode::Guided | SubMode::Circle | SubMode::PosHold) => MavResult::MAV_RESULT_DENIED,
            Some(m) if m.needs_depth() && !self.cfg.depth_sensor => MavResult::MAV_RESULT_DENIED,
            Some(_) => MavResult::MAV_RESULT_ACCEPTED,
        }
    }

    fn set_mode(&mut self, now_s: f64, custom_mode: u32) -> MavResult {
        let mode = SubMode::from_custom_mode(custom_mode);
        let r = self.mode_result(mode);
        if let (MavResult::MAV_RESULT_ACCEPTED, Some(m)) = (r, mode) {
            if m != self.mode {
                self.mode = m;
                self.events.push(EmulatorEvent::ModeChanged { mode: m, t_s: now_s });
                if let Some(fm) = m.flight_mode() {
                    self.fc(now_s).mode = Some(fm);
                }
            }
        }
        r
    }

    fn stream_for(&mut self, msg_id: u32) -> Option<&mut Stream> {
        match msg_id {
            msg_ids::ATTITUDE => Some(&mut self.attitude),
            msg_ids::SCALED_PRESSURE2 => Some(&mut self.pressure),
            msg_ids::SYS_STATUS => Some(&mut self.sys_status),
            _ => None,
        }
    }

    fn command(&mut self, now_s: f64, c: &COMMAND_LONG_DATA) -> MavResult {
        match c.command {
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM => {
                if c.param1 == 1.0 {
                    self.set_armed(now_s, true, DisarmReason::Command);
                    MavResult::MAV_RESULT_ACCEPTED
                } else if c.param1 == 0.0 {
                    self.set_armed(now_s, false, DisarmReason::Command);
                    MavResult::MAV_RESULT_ACCEPTED
                } else {
                    MavResult::MAV_RESULT_UNSUPPORTED
                }
            }
            MavCmd::MAV_CMD_DO_SET_MODE => {
                if c.param2 < 0.0 || c.param2.fract() != 0.0 {
                    return MavResult::MAV_RESULT_DENIED;
                }
                self.set_mode(now_s, c.param2 as u32)
            }
            MavCmd::MAV_CMD_DO_SET_SERVO => {
                let (output, pwm) = (c.param1, c.param2);
                if !(1.0..=16.0).contains(&output) || output.fract() != 0.0 || (1.0..=8.0).contains(&output) {
                    return MavResult::MAV_RESULT_DENIED;
                }
                if !(0.0..=u16::MAX as f32).contains(&pwm) {
                    return MavResult::MAV_RESULT_DENIED;
                }
                let (output, pwm_us) = (output as u8, pwm.round() as u16);
                self.servo_pwm_us[output as usize - 1] = Some(pwm_us);
                self.events.push(EmulatorEvent::ServoSet { output, pwm_us, t_s: now_s });
                if output == 9 {
                    let on = pwm_us > 1500;
                    self.fc(now_s).lights_on = Some(on);
                }
                MavResult::MAV_RESULT_ACCEPTED
            }
            MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL => {
                let interval_us = c.param2;
                let default = match c.param1 as u32 {
                    msg_ids::ATTITUDE => self.cfg.attitude_period_s,
                    msg_ids::SCALED_PRESSURE2 => self.cfg.pressure_period_s,
                    msg_ids::SYS_STATUS => self.cfg.sys_status_period_s,
                    _ => return MavResult::MAV_RESULT_DENIED,
                };
                let period = if interval_us == 0.0 {
                    default
                } else if interval_us < 0.0 {
                    None
                } else {
                    Some(interval_us as f64 / 1e6)
                };
                if let Some(s) = self.stream_for(c.param1 as u32) {
                    s.set(period);
                }
                MavResult::MAV_RESULT_ACCEPTED
            }
            _ => MavResult::MAV_RESULT_UNSUPPORTED,
        }
    }

    fn ack(command: MavCmd, result: MavResult) -> MavMessage {
        MavMessage::COMMAND_ACK(COMMAND_ACK_DATA { command, result })
    }

    /// Takes in one received message; returns the replies.
    pub fn handle(&mut self, now_s: f64, header: &MavHeader, msg: &MavMessage) -> Vec<MavMessage> {
        let from_gcs = header.system_id == self.cfg.gcs_system_id as u32;
        let me = self.cfg.system_id;
        match msg {
            MavMessage::HEARTBEAT(hb) if from_gcs && hb.mavtype == MavType::MAV_TYPE_GCS => {
                self.gcs_heartbeat_s = Some(now_s);
                vec![]
            }
            MavMessage::MANUAL_CONTROL(mc) if from_gcs && mc.target == me => {
                let manual = ManualControl { x: mc.x, y: mc.y, z: mc.z, r: mc.r };
                self.pilot = Some(PilotInput { manual, buttons: mc.buttons, t_ms: (now_s * 1000.0).round() as i64 });
                self.pilot_timer_s = now_s;
                let fc = self.fc(now_s);
                fc.manual = manual;
                fc.t_s = now_s;
                vec![]
            }
            MavMessage::COMMAND_LONG(c)
                if c.target_system == me
                    && (c.target_component == 0 || c.target_component == self.cfg.component_id) =>
            {
                let result = self.command(now_s, c);
                vec![Self::ack(c.command, result)]
            }
            MavMessage::SET_MODE(s) if s.target_system == me => {
                let result = if s.base_mode.contains(MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED) {
                    self.set_mode(now_s, s.custom_mode)
                } else {
                    MavResult::MAV_RESULT_UNSUPPORTED
                };
                vec![Self::ack(MavCmd::MAV_CMD_DO_SET_MODE, result)]
            }
            MavMessage::REQUEST_DATA_STREAM(r) if r.target_system == me => {
                let period = (r.start_stop != 0 && r.req_message_rate > 0).then(|| 1.0 / r.req_message_rate as f64);
                match r.req_stream_id {
                    MavDataStream::MAV_DATA_STREAM_ALL => {
                        self.attitude.set(period);
                        self.pressure.set(period);
                        self.sys_status.set(period);
                    }
                    MavDataStream::MAV_DATA_STREAM_RAW_SENSORS => self.pressure.set(period),
                    MavDataStream::MAV_DATA_STREAM_EXTENDED_STATUS => self.sys_status.set(period),
                    MavDataStream::MAV_DATA_STREAM_EXTRA1 => self.attitude.set(period),
                    _ => {}
                }
                vec![]
            }
            _ => vec![],
        }
    }

    /// Runs the failsafes at `now_s` (also done by [`SubEmulator::poll`]).
    pub fn check_failsafes(&mut self, now_s: f64) {
        if !self.armed {
            return;
        }
        if let Some(t) = self.cfg.pilot_timeout_s {
            if now_s - self.pilot_timer_s > t {
                self.set_armed(now_s, false, DisarmReason::PilotTimeout);
                return;
            }
        }
        if let (Some(t), Some(last)) = (self.cfg.gcs_timeout_s, self.gcs_heartbeat_s) {
            if now_s - last > t {
                self.set_armed(now_s, false, DisarmReason::GcsTimeout);
            }
        }
    }

    /// The failsafes, then the messages due at `now_s` describing `state`.
    pub fn poll(&mut self, now_s: f64, state: &SubState) -> Vec<MavMessage> {
        self.check_failsafes(now_s);
        let time_boot_ms = (now_s.max(0.0) * 1000.0) as u32;
        let mut out = Vec::new();
        if self.heartbeat.due(now_s) {
            let mut base_mode =
                MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | MavModeFlag::MAV_MODE_FLAG_MANUAL_INPUT_ENABLED;
            if self.mode != SubMode::Manual {
                base_mode |= MavModeFlag::MAV_MODE_FLAG_STABILIZE_ENABLED;
            }
            if self.armed {
                base_mode |= MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED;
            }
            out.push(MavMessage::HEARTBEAT(HEARTBEAT_DATA {
                custom_mode: self.mode.custom_mode(),
                mavtype: MavType::MAV_TYPE_SUBMARINE,
                autopilot: MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
                base_mode,
                system_status: if self.armed { MavState::MAV_STATE_ACTIVE } else { MavState::MAV_STATE_STANDBY },
                mavlink_version: 3,
            }));
        }
        if self.attitude.due(now_s) {
            let yaw = (state.yaw_rad + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI;
            out.push(MavMessage::ATTITUDE(ATTITUDE_DATA {
                time_boot_ms,
                roll: state.roll_rad as f32,
                pitch: state.pitch_rad as f32,
                yaw: yaw as f32,
                rollspeed: state.roll_rate_rps as f32,
                pitchspeed: state.pitch_rate_rps as f32,
                yawspeed: state.yaw_rate_rps as f32,
            }));
        }
        if self.pressure.due(now_s) {
            out.push(MavMessage::SCALED_PRESSURE2(SCALED_PRESSURE2_DATA {
                time_boot_ms,
                press_abs: state.press_abs_hpa as f32,
                press_diff: 0.0,
                temperature: (state.temperature_c * 100.0).round().clamp(i16::MIN as f64, i16::MAX as f64) as i16,
            }));
        }
        if self.sys_status.due(now_s) {
            let sensors = MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_3D_GYRO
                | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_3D_ACCEL
                | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_3D_MAG
                | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE;
            out.push(MavMessage::SYS_STATUS(SYS_STATUS_DATA {
                onboard_control_sensors_present: sensors,
                onboard_control_sensors_enabled: sensors,
                // ArduPilot marks the geofence "healthy" (not breached) even without a fence;
                // MAVProxy prints "fence breach" otherwise.
                onboard_control_sensors_health: sensors | MavSysStatusSensor::MAV_SYS_STATUS_GEOFENCE,
                voltage_battery: (state.battery_voltage_v * 1000.0).round().clamp(0.0, 65_534.0) as u16,
                current_battery: state
                    .battery_current_a
                    .map_or(-1, |a| (a * 100.0).round().clamp(-1.0, 32_767.0) as i16),
                battery_remaining: state.battery_remaining_pct.map_or(-1, |p| p.min(100) as i8),
                ..SYS_STATUS_DATA::default()
            }));
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mavlink::dialects::ardupilotmega::{MANUAL_CONTROL_DATA, REQUEST_DATA_STREAM_DATA, SET_MODE_DATA};

    const GCS: MavHeader = MavHeader { system_id: 255, component_id: 190, sequence: 0 };

    fn cmd(command: MavCmd, p1: f32, p2: f32) -> MavMessage {
        MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
            param1: p1,
            param2: p2,
            command,
            target_system: 1,
            target_component: 1,
            ..COMMAND_LONG_DATA::default()
        })
    }

    fn result_of(replies: &[MavMessage]) -> MavResult {
        match replies {
            [MavMessage::COMMAND_ACK(a)] => a.result,
            _ => panic!("{replies:?}"),
        }
    }

    fn mc(x: i16, z: i16, r: i16) -> MavMessage {
        MavMessage::MANUAL_CONTROL(MANUAL_CONTROL_DATA { x, y: 0, z, r, buttons: 0, target: 1 })
    }

    fn gcs_hb() -> MavMessage {
        MavMessage::HEARTBEAT(HEARTBEAT_DATA { mavtype: MavType::MAV_TYPE_GCS, ..HEARTBEAT_DATA::default() })
    }

    fn count_streams(emu: &mut SubEmulator, t0: f64, t1: f64) -> [usize; 4] {
        let st = SubState::at_depth(0.3);
        let mut n = [0; 4];
        let steps = ((t1 - t0) / 0.005).round() as usize;
        for k in 0..steps {
            for m in emu.poll(t0 + k as f64 * 0.005, &st) {
                match m {
                    MavMessage::HEARTBEAT(_) => n[0] += 1,
                    MavMessage::ATTITUDE(_) => n[1] += 1,
                    MavMessage::SCALED_PRESSURE2(_) => n[2] += 1,
                    MavMessage::SYS_STATUS(_) => n[3] += 1,
                    _ => {}
                }
            }
        }
        n
    }

    #[test]
    fn default_stream_rates() {
        let cfg = EmulatorConfig { pilot_timeout_s: None, ..EmulatorConfig::default() };
        let mut emu = SubEmulator::new(cfg);
        assert_eq!(count_streams(&mut emu, 0.0, 10.0), [10, 100, 100, 10]);
    }

    #[test]
    fn rates_follow_requests() {
        let mut emu = SubEmulator::new(EmulatorConfig::default());
        let r = emu.handle(0.0, &GCS, &cmd(MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL, msg_ids::ATTITUDE as f32, 20_000.0));
        assert_eq!(result_of(&r), MavResult::MAV_RESULT_ACCEPTED);
        let r = emu.handle(0.0, &GCS, &cmd(MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL, msg_ids::SYS_STATUS as f32, -1.0));
        assert_eq!(result_of(&r), MavResult::MAV_RESULT_ACCEPTED);
        let r = emu.handle(0.0, &GCS, &cmd(MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL, 33.0, 1e5));
        assert_eq!(result_of(&r), MavResult::MAV_RESULT_DENIED);
        emu.handle(
            0.0,
            &GCS,
            &MavMessage::REQUEST_DATA_STREAM(REQUEST_DATA_STREAM_DATA {
                req_message_rate: 4,
                target_system: 1,
                target_component: 1,
                req_stream_id: MavDataStream::MAV_DATA_STREAM_RAW_SENSORS,
                start_stop: 1,
            }),
        );
        assert_eq!(count_streams(&mut emu, 0.0, 2.0), [2, 100, 8, 0]);
    }

    #[test]
    fn arm_mode_servo_results_as_ardusub() {
        let mut emu = SubEmulator::new(EmulatorConfig::default());
        assert_eq!(emu.mode(), SubMode::Manual);
        let r = emu.handle(0.0, &GCS, &cmd(MavCmd::MAV_CMD_DO_SET_MODE, 1.0, 2.0));
        assert_eq!(result_of(&r), MavResult::MAV_RESULT_ACCEPTED);
        assert_eq!(emu.mode(), SubMode::AltHold);
        assert_eq!(
            result_of(&emu.handle(0.0, &GCS, &cmd(MavCmd::MAV_CMD_DO_SET_MODE, 1.0, 5.0))),
            MavResult::MAV_RESULT_DENIED
        );
        assert_eq!(
            result_of(&emu.handle(0.0, &GCS, &cmd(MavCmd::MAV_CMD_DO_SET_MODE, 1.0, 4.0))),
            MavResult::MAV_RESULT_DENIED
        );
        assert_eq!(emu.mode(), SubMode::AltHold);
        let r = emu.handle(
            0.0,
            &GCS,
            &MavMessage::SET_MODE(SET_MODE_DATA {
                custom_mode: 19,
                target_system: 1,
                base_mode: MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
            }),
        );
        assert_eq!(result_of(&r), MavResult::MAV_RESULT_ACCEPTED);
        assert_eq!(emu.mode(), SubMode::Manual);
        assert_eq!(
            result_of(&emu.handle(0.0, &GCS, &cmd(MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, 2.0, 0.0))),
            MavResult::MAV_RESULT_UNSUPPORTED
        );
        assert_eq!(
            result_of(&emu.handle(0.1, &GCS, &cmd(MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, 1.0, 0.0))),
            MavResult::MAV_RESULT_ACCEPTED
        );
        assert!(emu.armed());
        assert_eq!(
            result_of(&emu.handle(0.2, &GCS, &cmd(MavCmd::MAV_CMD_DO_SET_SERVO, 9.0, 1900.0))),
            MavResult::MAV_RESULT_ACCEPTED
        );
        assert_eq!(
            result_of(&emu.handle(0.2, &GCS, &cmd(MavCmd::MAV_CMD_DO_SET_SERVO, 10.0, 1900.0))),
            MavResult::MAV_RESULT_ACCEPTED
        );
        assert!(emu.lights_on() && emu.servo_pwm_us(10) == Some(1900));
        assert_eq!(
            result_of(&emu.handle(0.2, &GCS, &cmd(MavCmd::MAV_CMD_DO_SET_SERVO, 3.0, 1900.0))),
            MavResult::MAV_RESULT_DENIED
        );
        assert_eq!(
            result_of(&emu.handle(0.2, &GCS, &cmd(MavCmd::MAV_CMD_DO_SET_SERVO, 17.0, 1900.0))),
            MavResult::MAV_RESULT_DENIED
        );
        assert_eq!(
            result_of(&emu.handle(0.2, &GCS, &cmd(MavCmd::MAV_CMD_NAV_TAKEOFF, 0.0, 0.0))),
            MavResult::MAV_RESULT_UNSUPPORTED
        );
        // A command for another system is not ours to answer.
        let mut other = cmd(MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, 0.0, 0.0);
        if let MavMessage::COMMAND_LONG(c) = &mut other {
            c.target_system = 2;
        }
        assert!(emu.handle(0.3, &GCS, &other).is_empty());
        assert!(emu.armed());
        // The twin's flight controller gets one command with everything that changed.
        let fc = emu.take_fc_command().unwrap();
        assert_eq!(
            (fc.arm, fc.mode, fc.lights_on),
            (Some(true), Some(cavepi_core::units::FlightMode::Manual), Some(true))
        );
        assert!(emu.take_fc_command().is_none());
        let ev = emu.take_events();
        assert!(ev.contains(&EmulatorEvent::Armed { t_s: 0.1 }), "{ev:?}");
    }

    #[test]
    fn depth_modes_need_the_depth_sensor() {
        let mut emu = SubEmulator::new(EmulatorConfig { depth_sensor: false, ..EmulatorConfig::default() });
        assert_eq!(
            result_of(&emu.handle(0.0, &GCS, &cmd(MavCmd::MAV_CMD_DO_SET_MODE, 1.0, 2.0))),
            MavResult::MAV_RESULT_DENIED
        );
        assert_eq!(
            result_of(&emu.handle(0.0, &GCS, &cmd(MavCmd::MAV_CMD_DO_SET_MODE, 1.0, 0.0))),
            MavResult::MAV_RESULT_ACCEPTED
        );
        assert_eq!(emu.mode(), SubMode::Stabilize);
    }

    #[test]
    fn pilot_timeout_disarms_after_3s_and_input_resets_it() {
        let mut emu = SubEmulator::new(EmulatorConfig::default());
        let st = SubState::at_depth(0.0);
        emu.handle(10.0, &GCS, &cmd(MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, 1.0, 0.0));
        // Pilot input keeps it armed.
        for k in 0..100 {
            let t = 10.0 + k as f64 * 0.05;
            emu.handle(t, &GCS, &mc(190, 500, -50));
            emu.poll(t, &st);
        }
        assert!(emu.armed());
        let last = 10.0 + 99.0 * 0.05;
        assert_eq!(emu.sticks(last + 1.0).x, 190);
        emu.poll(last + 2.99, &st);
        assert!(emu.armed());
        assert_eq!(emu.sticks(last + 3.01), ManualControl::NEUTRAL);
        emu.poll(last + 3.01, &st);
        assert!(!emu.armed());
        assert!(emu
            .take_events()
            .contains(&EmulatorEvent::Disarmed { reason: DisarmReason::PilotTimeout, t_s: last + 3.01 }));
        // Pilot input from a system that is not the GCS does not count.
        emu.handle(20.0, &GCS, &cmd(MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, 1.0, 0.0));
        let stranger = MavHeader { system_id: 42, ..GCS };
        for k in 0..70 {
            emu.handle(20.0 + k as f64 * 0.05, &stranger, &mc(0, 500, 0));
        }
        emu.poll(23.01, &st);
        assert!(!emu.armed());
    }

    #[test]
    fn gcs_failsafe_only_after_a_gcs_heartbeat() {
        let cfg = EmulatorConfig { pilot_timeout_s: None, ..EmulatorConfig::default() };
        let st = SubState::at_depth(0.0);
        let mut emu = SubEmulator::new(cfg.clone());
        emu.handle(0.0, &GCS, &cmd(MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, 1.0, 0.0));
        emu.poll(100.0, &st);
        assert!(emu.armed(), "no GCS heartbeat seen: no GCS failsafe");
        let mut emu = SubEmulator::new(cfg);
        emu.handle(0.0, &GCS, &gcs_hb());
        emu.handle(0.5, &GCS, &cmd(MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, 1.0, 0.0));
        emu.handle(1.0, &GCS, &gcs_hb());
        emu.poll(5.99, &st);
        assert!(emu.armed());
        emu.poll(6.01, &st);
        assert!(!emu.armed());
        assert_eq!(
            emu.take_events().last(),
            Some(&EmulatorEvent::Disarmed { reason: DisarmReason::GcsTimeout, t_s: 6.01 })
        );
    }

    #[test]
    fn heartbeat_reports_mode_and_armed_and_streams_the_state() {
        let mut emu = SubEmulator::new(EmulatorConfig::default());
        emu.handle(0.0, &GCS, &cmd(MavCmd::MAV_CMD_DO_SET_MODE, 1.0, 2.0));
        emu.handle(0.0, &GCS, &cmd(MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, 1.0, 0.0));
        let mut st = SubState::at_depth(1.0);
        st.yaw_rad = 3.5;
        st.battery_current_a = Some(2.5);
        let out = emu.poll(0.5, &st);
        let hb =
            out.iter().find_map(|m| if let MavMessage::HEARTBEAT(h) = m { Some(h.clone()) } else { None }).unwrap();
        assert_eq!(
            (hb.mavtype, hb.autopilot, hb.custom_mode),
            (MavType::MAV_TYPE_SUBMARINE, MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA, 2)
        );
        assert!(hb
            .base_mode
            .contains(MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED | MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED));
        let att =
            out.iter().find_map(|m| if let MavMessage::ATTITUDE(a) = m { Some(a.clone()) } else { None }).unwrap();
        assert!((att.yaw as f64 - (3.5 - std::f64::consts::TAU)).abs() < 1e-6, "{att:?}");
        assert_eq!(att.time_boot_ms, 500);
        let p = out
            .iter()
            .find_map(|m| if let MavMessage::SCALED_PRESSURE2(p) = m { Some(p.clone()) } else { None })
            .unwrap();
        assert!((p.press_abs - 1119.6).abs() < 1e-3 && p.temperature == 1500);
        let s =
            out.iter().find_map(|m| if let MavMessage::SYS_STATUS(s) = m { Some(s.clone()) } else { None }).unwrap();
        assert_eq!((s.voltage_battery, s.current_battery, s.battery_remaining), (16_000, 250, 100));
    }
}
