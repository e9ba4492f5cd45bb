//! The companion's side of the link, as a pure state machine: [`LinkCore`].
//!
//! It reads no clock and touches no socket. The caller feeds it every received message with
//! [`LinkCore::handle`] and calls [`LinkCore::poll`] often (every 10 ms in [`crate::Vehicle`]);
//! `poll` returns the messages due at `now_s`:
//!
//! * our HEARTBEAT (MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID) every `heartbeat_period_s` (1 s), from
//!   the start, so ArduSub learns of us (and its GCS failsafe is fed);
//! * MANUAL_CONTROL with the latest setpoint every `manual_period_s` (50 ms, 20 Hz), once a
//!   vehicle heartbeat has told us whom to address;
//! * the queued commands, one at a time, as COMMAND_LONG: each waits `command_timeout_s` for
//!   its COMMAND_ACK and is re-sent (with `confirmation` counting up) up to `command_tries`
//!   times in all, then reported as [`CommandOutcome::NoAck`].
//!
//! Events ([`LinkEvent`]) accumulate until [`LinkCore::take_events`]: the vehicle found, its
//! heartbeat lost (none for `heartbeat_timeout_s`) and regained, armed / mode changes, command
//! outcomes.

use crate::modes::SubMode;
use cavepi_core::messages::ManualControl;
use cavepi_core::units::depth_from_press_abs_hpa;
use mavlink::dialects::ardupilotmega::{
    MavAutopilot, MavCmd, MavMessage, MavModeFlag, MavResult, MavState, MavType, COMMAND_LONG_DATA, HEARTBEAT_DATA,
    MANUAL_CONTROL_DATA,
};
use mavlink::MavHeader;
use std::collections::{BTreeMap, VecDeque};

/// ArduSub's default GCS system id (SYSID_MYGCS): its GCS failsafe watches heartbeats from it.
pub const GCS_SYSTEM_ID: u8 = 255;

/// MAV_COMP_ID_ONBOARD_COMPUTER: the component id we send with (see [`LinkConfig::component_id`]).
pub const COMP_ID_ONBOARD_COMPUTER: u8 = 191;

/// Settings of the link. Times in seconds.
#[derive(Debug, Clone, PartialEq)]
pub struct LinkConfig {
    /// Our system id: 255, ArduSub's SYSID_MYGCS, so that our heartbeats feed its GCS failsafe
    /// and it accepts our MANUAL_CONTROL (ArduSub takes pilot input only from SYSID_MYGCS).
    pub system_id: u8,
    /// Our component id: MAV_COMP_ID_ONBOARD_COMPUTER (191), not MISSIONPLANNER (190). We are
    /// the companion computer in the hull; a QGroundControl on the tether also uses 255 and
    /// announces itself as 190, so the two stay distinguishable in logs and in routing. ArduSub
    /// keys its GCS failsafe and pilot input on the system id only.
    pub component_id: u8,
    /// Our HEARTBEAT period (1 s).
    pub heartbeat_period_s: f64,
    /// MANUAL_CONTROL period (0.05 s: the deployed code's 20 Hz).
    pub manual_period_s: f64,
    /// The vehicle's heartbeat is lost after this long without one (3 s).
    pub heartbeat_timeout_s: f64,
    /// How long each try of a command waits for its COMMAND_ACK (1 s).
    pub command_timeout_s: f64,
    /// Tries per command, the first included (3).
    pub command_tries: u32,
    /// The servo outputs that drive the lights (9 and 10 on CavePI).
    pub light_outputs: [u8; 2],
    /// PWM for lights fully on, us (1900).
    pub lights_on_pwm_us: u16,
    /// PWM for lights off, us (1100).
    pub lights_off_pwm_us: u16,
}

impl Default for LinkConfig {
    fn default() -> Self {
        Self {
            system_id: GCS_SYSTEM_ID,
            component_id: COMP_ID_ONBOARD_COMPUTER,
            heartbeat_period_s: 1.0,
            manual_period_s: 0.05,
            heartbeat_timeout_s: 3.0,
            command_timeout_s: 1.0,
            command_tries: 3,
            light_outputs: [9, 10],
            lights_on_pwm_us: 1900,
            lights_off_pwm_us: 1100,
        }
    }
}

/// A command for the vehicle, sent as COMMAND_LONG and acknowledged by COMMAND_ACK.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Command {
    /// MAV_CMD_COMPONENT_ARM_DISARM, param1 = 1 (arm) or 0 (disarm).
    Arm(bool),
    /// MAV_CMD_DO_SET_MODE, param1 = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, param2 = custom mode.
    SetMode(SubMode),
    /// MAV_CMD_DO_SET_SERVO, param1 = output (1-based), param2 = PWM us.
    SetServo {
        /// Servo output number (1-based, as ArduPilot's SERVOn).
        output: u8,
        /// Pulse width, us.
        pwm_us: u16,
    },
}

impl Command {
    /// The MAV_CMD this command is sent as (and acknowledged with).
    pub fn mav_cmd(&self) -> MavCmd {
        match self {
            Command::Arm(_) => MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            Command::SetMode(_) => MavCmd::MAV_CMD_DO_SET_MODE,
            Command::SetServo { .. } => MavCmd::MAV_CMD_DO_SET_SERVO,
        }
    }

    fn params(&self) -> [f32; 7] {
        match *self {
            Command::Arm(arm) => [if arm { 1.0 } else { 0.0 }, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
            Command::SetMode(m) => [
                MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED.bits() as f32,
                m.custom_mode() as f32,
                0.0,
                0.0,
                0.0,
                0.0,
                0.0,
            ],
            Command::SetServo { output, pwm_us } => [output as f32, pwm_us as f32, 0.0, 0.0, 0.0, 0.0, 0.0],
        }
    }
}

/// A handle on one queued command.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct CommandId(pub u64);

/// How a command ended.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum CommandOutcome {
    /// COMMAND_ACK with MAV_RESULT_ACCEPTED.
    Accepted,
    /// COMMAND_ACK with another result (DENIED, UNSUPPORTED, FAILED, ...).
    Rejected(MavResult),
    /// No COMMAND_ACK after this many tries.
    NoAck {
        /// Tries made.
        tries: u32,
    },
    /// Dropped from the queue by [`LinkCore::begin_shutdown`] before it was sent.
    Cancelled,
}

/// Something the autopilot may want to react to.
#[derive(Debug, Clone, PartialEq)]
pub enum LinkEvent {
    /// The first heartbeat of a submarine running ArduPilot arrived; commands go to it.
    VehicleFound {
        /// Its system id.
        system_id: u8,
        /// Its component id.
        component_id: u8,
        /// Receive time, s.
        t_s: f64,
    },
    /// No vehicle heartbeat for `heartbeat_timeout_s`.
    HeartbeatLost {
        /// When the last one arrived, s.
        last_heard_s: f64,
        /// When the loss was noticed, s.
        t_s: f64,
    },
    /// A heartbeat arrived after [`LinkEvent::HeartbeatLost`].
    HeartbeatRegained {
        /// Receive time, s.
        t_s: f64,
        /// How long it had been silent, s.
        silent_s: f64,
    },
    /// The armed flag in the vehicle's heartbeat changed (also reported for the first heartbeat).
    ArmedChanged {
        /// The new state.
        armed: bool,
        /// Receive time, s.
        t_s: f64,
    },
    /// The custom mode in the vehicle's heartbeat changed (also reported for the first heartbeat).
    ModeChanged {
        /// The raw custom mode.
        custom_mode: u32,
        /// The mode, if it is one ArduSub has.
        mode: Option<SubMode>,
        /// Receive time, s.
        t_s: f64,
    },
    /// A command ended.
    CommandDone {
        /// The handle [`LinkCore::request`] returned.
        id: CommandId,
        /// The command.
        command: Command,
        /// How it ended.
        outcome: CommandOutcome,
        /// When, s.
        t_s: f64,
    },
}

/// The vehicle's last heartbeat.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VehicleHeartbeat {
    /// Receive time, s.
    pub t_s: f64,
    /// Sender system id.
    pub system_id: u8,
    /// Sender component id.
    pub component_id: u8,
    /// base_mode has MAV_MODE_FLAG_SAFETY_ARMED.
    pub armed: bool,
    /// custom_mode.
    pub custom_mode: u32,
    /// custom_mode as an ArduSub mode, if it is one.
    pub mode: Option<SubMode>,
    /// system_status (MAV_STATE: 3 standby, 4 active, ...).
    pub system_status: u8,
}

/// ATTITUDE, radians and radians per second.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AttitudeSample {
    /// Receive time, s.
    pub t_s: f64,
    /// The autopilot's time since boot, ms.
    pub time_boot_ms: u32,
    /// Roll, rad.
    pub roll_rad: f64,
    /// Pitch, rad.
    pub pitch_rad: f64,
    /// Yaw, rad (ArduPilot: -pi..pi, 0 north, positive clockwise from above).
    pub yaw_rad: f64,
    /// Roll rate, rad/s.
    pub roll_rate_rps: f64,
    /// Pitch rate, rad/s.
    pub pitch_rate_rps: f64,
    /// Yaw rate, rad/s.
    pub yaw_rate_rps: f64,
}

/// SCALED_PRESSURE2 (the Bar30 on CavePI) and the depth the CavePI autopilot derives from it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PressureSample {
    /// Receive time, s.
    pub t_s: f64,
    /// The autopilot's time since boot, ms.
    pub time_boot_ms: u32,
    /// Absolute pressure, hPa.
    pub press_abs_hpa: f64,
    /// Temperature, degrees C.
    pub temperature_c: f64,
    /// `cavepi_core::units::depth_from_press_abs_hpa(press_abs_hpa)`, m.
    pub depth_m: f64,
}

/// The battery fields of SYS_STATUS.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BatterySample {
    /// Receive time, s.
    pub t_s: f64,
    /// Voltage, V.
    pub voltage_v: f64,
    /// Current, A (None when the autopilot reports -1: not measured).
    pub current_a: Option<f64>,
    /// Remaining charge, % (None when reported as -1).
    pub remaining_pct: Option<u8>,
}

/// The latest of each telemetry message from the vehicle, with receive times.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Telemetry {
    /// The last HEARTBEAT.
    pub heartbeat: Option<VehicleHeartbeat>,
    /// The last ATTITUDE.
    pub attitude: Option<AttitudeSample>,
    /// The last SCALED_PRESSURE2.
    pub pressure: Option<PressureSample>,
    /// The last SYS_STATUS.
    pub battery: Option<BatterySample>,
    /// Whether the heartbeat is currently lost.
    pub heartbeat_lost: bool,
    /// Messages accepted from the vehicle.
    pub messages_in: u64,
}

#[derive(Debug, Clone, Copy)]
struct InFlight {
    id: CommandId,
    command: Command,
    tries: u32,
    sent_s: f64,
}

/// The link's state machine (see the module docs).
#[derive(Debug, Clone)]
pub struct LinkCore {
    cfg: LinkConfig,
    next_heartbeat_s: f64,
    next_manual_s: f64,
    manual: ManualControl,
    buttons: u16,
    vehicle: Option<(u8, u8)>,
    telemetry: Telemetry,
    queue: VecDeque<(CommandId, Command)>,
    in_flight: Option<InFlight>,
    next_id: u64,
    outcomes: BTreeMap<CommandId, CommandOutcome>,
    events: Vec<LinkEvent>,
}

impl LinkCore {
    /// A link that has heard nothing yet, sticks neutral.
    pub fn new(cfg: LinkConfig) -> Self {
        Self {
            cfg,
            next_heartbeat_s: f64::NEG_INFINITY,
            next_manual_s: f64::NEG_INFINITY,
            manual: ManualControl::NEUTRAL,
            buttons: 0,
            vehicle: None,
            telemetry: Telemetry::default(),
            queue: VecDeque::new(),
            in_flight: None,
            next_id: 0,
            outcomes: BTreeMap::new(),
            events: Vec::new(),
        }
    }

    /// The configuration.
    pub fn config(&self) -> &LinkConfig {
        &self.cfg
    }

    /// The header our messages go out with (the connection fills in the sequence number).
    pub fn header(&self) -> MavHeader {
        MavHeader { system_id: self.cfg.system_id as u32, component_id: self.cfg.component_id, sequence: 0 }
    }

    /// The vehicle's (system id, component id), once its heartbeat has been heard.
    pub fn vehicle(&self) -> Option<(u8, u8)> {
        self.vehicle
    }

    /// The latest telemetry.
    pub fn telemetry(&self) -> &Telemetry {
        &self.telemetry
    }

    /// The setpoint MANUAL_CONTROL repeats from the next period on: x, y, z, r as CavePI uses
    /// them (x, y, r in -1000..1000, z in 0..1000 with 500 neutral) and the button bitmask.
    pub fn set_manual(&mut self, manual: ManualControl, buttons: u16) {
        self.manual = manual;
        self.buttons = buttons;
    }

    /// The current setpoint and buttons.
    pub fn manual(&self) -> (ManualControl, u16) {
        (self.manual, self.buttons)
    }

    /// Queues a command; it is sent once the vehicle is known and the commands before it ended.
    pub fn request(&mut self, command: Command) -> CommandId {
        let id = CommandId(self.next_id);
        self.next_id += 1;
        self.queue.push_back((id, command));
        id
    }

    /// Queues the two DO_SET_SERVO commands for the light outputs (on: 1900 us, off: 1100 us).
    pub fn request_lights(&mut self, on: bool) -> [CommandId; 2] {
        let pwm_us = if on { self.cfg.lights_on_pwm_us } else { self.cfg.lights_off_pwm_us };
        let [a, b] = self.cfg.light_outputs;
        [self.request(Command::SetServo { output: a, pwm_us }), self.request(Command::SetServo { output: b, pwm_us })]
    }

    /// How a command ended, or None while it is queued or in flight.
    pub fn outcome(&self, id: CommandId) -> Option<CommandOutcome> {
        self.outcomes.get(&id).copied()
    }

    /// No command queued or in flight.
    pub fn idle(&self) -> bool {
        self.queue.is_empty() && self.in_flight.is_none()
    }

    /// The shutdown the authors' code does: drops queued commands (reported as
    /// [`CommandOutcome::Cancelled`]), then queues lights off, sets the sticks neutral and queues
    /// the disarm. Returns the new commands' ids (light, light, disarm). The command in flight,
    /// if any, runs to its end first.
    pub fn begin_shutdown(&mut self, now_s: f64) -> Vec<CommandId> {
        for (id, command) in std::mem::take(&mut self.queue) {
            self.finish(id, command, CommandOutcome::Cancelled, now_s);
        }
        let mut ids = self.request_lights(false).to_vec();
        self.set_manual(ManualControl::NEUTRAL, 0);
        ids.push(self.request(Command::Arm(false)));
        ids
    }

    /// Events since the last call.
    pub fn take_events(&mut self) -> Vec<LinkEvent> {
        std::mem::take(&mut self.events)
    }

    /// Puts events taken with [`LinkCore::take_events`] back in front of newer ones.
    pub fn requeue_events(&mut self, mut events: Vec<LinkEvent>) {
        events.append(&mut self.events);
        self.events = events;
    }

    fn finish(&mut self, id: CommandId, command: Command, outcome: CommandOutcome, t_s: f64) {
        self.outcomes.insert(id, outcome);
        self.events.push(LinkEvent::CommandDone { id, command, outcome, t_s });
    }

    /// Takes in one received message. Only a submarine running ArduPilot is taken as the vehicle
    /// (the first one heard); telemetry and acks from other systems are ignored.
    pub fn handle(&mut self, now_s: f64, header: &MavHeader, msg: &MavMessage) {
        let sys = header.system_id as u8;
        if let MavMessage::HEARTBEAT(hb) = msg {
            if hb.mavtype != MavType::MAV_TYPE_SUBMARINE || hb.autopilot != MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA {
                return;
            }
            match self.vehicle {
                None => {
                    self.vehicle = Some((sys, header.component_id));
                    self.events.push(LinkEvent::VehicleFound {
                        system_id: sys,
                        component_id: header.component_id,
                        t_s: now_s,
                    });
                }
                Some((s, _)) if s != sys => return,
                Some(_) => {}
            }
            let armed = hb.base_mode.contains(MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED);
            let mode = SubMode::from_custom_mode(hb.custom_mode);
            let prev = self.telemetry.heartbeat;
            if prev.is_none_or(|p| p.armed != armed) {
                self.events.push(LinkEvent::ArmedChanged { armed, t_s: now_s });
            }
            if prev.is_none_or(|p| p.custom_mode != hb.custom_mode) {
                self.events.push(LinkEvent::ModeChanged { custom_mode: hb.custom_mode, mode, t_s: now_s });
            }
            if self.telemetry.heartbeat_lost {
                self.telemetry.heartbeat_lost = false;
                let silent_s = prev.map_or(0.0, |p| now_s - p.t_s);
                self.events.push(LinkEvent::HeartbeatRegained { t_s: now_s, silent_s });
            }
            self.telemetry.heartbeat = Some(VehicleHeartbeat {
                t_s: now_s,
                system_id: sys,
                component_id: header.component_id,
                armed,
                custom_mode: hb.custom_mode,
                mode,
                system_status: hb.system_status as u8,
            });
            self.telemetry.messages_in += 1;
            return;
        }
        if self.vehicle.map(|v| v.0) != Some(sys) {
            return;
        }
        self.telemetry.messages_in += 1;
        match msg {
            MavMessage::ATTITUDE(a) => {
                self.telemetry.attitude = Some(AttitudeSample {
                    t_s: now_s,
                    time_boot_ms: a.time_boot_ms,
                    roll_rad: a.roll as f64,
                    pitch_rad: a.pitch as f64,
                    yaw_rad: a.yaw as f64,
                    roll_rate_rps: a.rollspeed as f64,
                    pitch_rate_rps: a.pitchspeed as f64,
                    yaw_rate_rps: a.yawspeed as f64,
                })
            }
            MavMessage::SCALED_PRESSURE2(p) => {
                let press_abs_hpa = p.press_abs as f64;
                self.telemetry.pressure = Some(PressureSample {
                    t_s: now_s,
                    time_boot_ms: p.time_boot_ms,
                    press_abs_hpa,
                    temperature_c: p.temperature as f64 / 100.0,
                    depth_m: depth_from_press_abs_hpa(press_abs_hpa),
                })
            }
            MavMessage::SYS_STATUS(s) => {
                self.telemetry.battery = Some(BatterySample {
                    t_s: now_s,
                    voltage_v: s.voltage_battery as f64 / 1000.0,
                    current_a: (s.current_battery >= 0).then(|| s.current_battery as f64 / 100.0),
                    remaining_pct: (s.battery_remaining >= 0).then_some(s.battery_remaining as u8),
                })
            }
            MavMessage::COMMAND_ACK(ack) => {
                if let Some(f) = self.in_flight {
                    if ack.command == f.command.mav_cmd() {
                        if ack.result == MavResult::MAV_RESULT_IN_PROGRESS {
                            return;
                        }
                        self.in_flight = None;
                        let outcome = if ack.result == MavResult::MAV_RESULT_ACCEPTED {
                            CommandOutcome::Accepted
                        } else {
                            CommandOutcome::Rejected(ack.result)
                        };
                        self.finish(f.id, f.command, outcome, now_s);
                    }
                }
            }
            _ => {}
        }
    }

    fn command_long(&self, command: Command, confirmation: u8) -> Option<MavMessage> {
        let (sys, comp) = self.vehicle?;
        let p = command.params();
        Some(MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
            param1: p[0],
            param2: p[1],
            param3: p[2],
            param4: p[3],
            param5: p[4],
            param6: p[5],
            param7: p[6],
            command: command.mav_cmd(),
            target_system: sys,
            target_component: comp,
            confirmation,
        }))
    }

    /// The messages due at `now_s` (heartbeat, MANUAL_CONTROL, a command try), and the
    /// heartbeat-loss and command-timeout checks.
    pub fn poll(&mut self, now_s: f64) -> Vec<MavMessage> {
        let mut out = Vec::new();
        if now_s >= self.next_heartbeat_s {
            out.push(MavMessage::HEARTBEAT(HEARTBEAT_DATA {
                custom_mode: 0,
                mavtype: MavType::MAV_TYPE_GCS,
                autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
                base_mode: MavModeFlag::empty(),
                system_status: MavState::MAV_STATE_ACTIVE,
                mavlink_version: 3,
            }));
            self.next_heartbeat_s = next_due(self.next_heartbeat_s, now_s, self.cfg.heartbeat_period_s);
        }
        // Heartbeat loss.
        if let Some(hb) = self.telemetry.heartbeat {
            if !self.telemetry.heartbeat_lost && now_s - hb.t_s > self.cfg.heartbeat_timeout_s {
                self.telemetry.heartbeat_lost = true;
                self.events.push(LinkEvent::HeartbeatLost { last_heard_s: hb.t_s, t_s: now_s });
            }
        }
        let Some((sys, _)) = self.vehicle else {
            return out;
        };
        if now_s >= self.next_manual_s {
            let m = self.manual;
            out.push(MavMessage::MANUAL_CONTROL(MANUAL_CONTROL_DATA {
                x: m.x,
                y: m.y,
                z: m.z,
                r: m.r,
                buttons: self.buttons,
                target: sys,
            }));
            self.next_manual_s = next_due(self.next_manual_s, now_s, self.cfg.manual_period_s);
        }
        // Commands: retry or give up the one in flight, then start the next.
        if let Some(mut f) = self.in_flight {
            if now_s - f.sent_s >= self.cfg.command_timeout_s {
                if f.tries >= self.cfg.command_tries.max(1) {
                    self.in_flight = None;
                    self.finish(f.id, f.command, CommandOutcome::NoAck { tries: f.tries }, now_s);
                } else {
                    out.extend(self.command_long(f.command, f.tries.min(255) as u8));
                    f.tries += 1;
                    f.sent_s = now_s;
                    self.in_flight = Some(f);
                }
            }
        }
        if self.in_flight.is_none() {
            if let Some((id, command)) = self.queue.pop_front() {
                out.extend(self.command_long(command, 0));
                self.in_flight = Some(InFlight { id, command, tries: 1, sent_s: now_s });
            }
        }
        out
    }
}

/// The next due time of a periodic message: one period after the last due time, or after
/// `now_s` when the caller fell more than a period behind (no bursts to catch up).
pub(crate) fn next_due(last_due_s: f64, now_s: f64, period_s: f64) -> f64 {
    let next = last_due_s + period_s;
    if next.is_finite() && next > now_s {
        next
    } else {
        now_s + period_s
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mavlink::dialects::ardupilotmega::{ATTITUDE_DATA, COMMAND_ACK_DATA, SCALED_PRESSURE2_DATA, SYS_STATUS_DATA};

    fn sub_hb(armed: bool, custom_mode: u32) -> MavMessage {
        let mut base_mode = MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED;
        if armed {
            base_mode |= MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED;
        }
        MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode,
            mavtype: MavType::MAV_TYPE_SUBMARINE,
            autopilot: MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
            base_mode,
            system_status: MavState::MAV_STATE_STANDBY,
            mavlink_version: 3,
        })
    }

    const SUB: MavHeader = MavHeader { system_id: 1, component_id: 1, sequence: 0 };

    fn ack(cmd: MavCmd, result: MavResult) -> MavMessage {
        MavMessage::COMMAND_ACK(COMMAND_ACK_DATA { command: cmd, result })
    }

    /// Runs the core from t0 to t1 at `dt`, returning (time, message) pairs sent.
    fn run(core: &mut LinkCore, t0: f64, t1: f64, dt: f64) -> Vec<(f64, MavMessage)> {
        let mut out = Vec::new();
        let n = ((t1 - t0) / dt).round() as usize;
        for k in 0..n {
            let t = t0 + k as f64 * dt;
            out.extend(core.poll(t).into_iter().map(|m| (t, m)));
        }
        out
    }

    fn count(sent: &[(f64, MavMessage)], f: impl Fn(&MavMessage) -> bool) -> usize {
        sent.iter().filter(|(_, m)| f(m)).count()
    }

    #[test]
    fn heartbeat_at_1hz_from_the_start_and_manual_at_20hz_once_the_vehicle_is_known() {
        let mut core = LinkCore::new(LinkConfig::default());
        let sent = run(&mut core, 0.0, 2.0, 0.01);
        assert_eq!(count(&sent, |m| matches!(m, MavMessage::HEARTBEAT(_))), 2);
        assert_eq!(count(&sent, |m| matches!(m, MavMessage::MANUAL_CONTROL(_))), 0);
        core.handle(2.0, &SUB, &sub_hb(false, 19));
        core.set_manual(ManualControl { x: 190, y: 0, z: 450, r: -120 }, 0);
        let sent = run(&mut core, 2.0, 12.0, 0.01);
        let hb: Vec<f64> = sent.iter().filter(|(_, m)| matches!(m, MavMessage::HEARTBEAT(_))).map(|p| p.0).collect();
        assert_eq!(hb.len(), 10, "{hb:?}");
        for w in hb.windows(2) {
            assert!((w[1] - w[0] - 1.0).abs() < 0.011, "{hb:?}");
        }
        let n = count(&sent, |m| matches!(m, MavMessage::MANUAL_CONTROL(_)));
        assert!((199..=201).contains(&n), "{n}");
        let Some((_, MavMessage::MANUAL_CONTROL(mc))) =
            sent.iter().find(|(_, m)| matches!(m, MavMessage::MANUAL_CONTROL(_)))
        else {
            unreachable!()
        };
        assert_eq!((mc.x, mc.y, mc.z, mc.r, mc.target), (190, 0, 450, -120, 1));
        // A slow caller gets no burst: one message per poll at most.
        let sent = run(&mut core, 20.0, 21.0, 0.5);
        assert_eq!(count(&sent, |m| matches!(m, MavMessage::MANUAL_CONTROL(_))), 2);
    }

    #[test]
    fn our_heartbeat_is_a_gcs_from_255() {
        let mut core = LinkCore::new(LinkConfig::default());
        let out = core.poll(0.0);
        let MavMessage::HEARTBEAT(hb) = &out[0] else { panic!("{out:?}") };
        assert_eq!(hb.mavtype, MavType::MAV_TYPE_GCS);
        assert_eq!(hb.autopilot, MavAutopilot::MAV_AUTOPILOT_INVALID);
        assert_eq!(core.header().system_id, 255);
        assert_eq!(core.header().component_id, 191);
    }

    #[test]
    fn commands_retry_with_a_bound_then_fail() {
        let mut core = LinkCore::new(LinkConfig::default());
        let id = core.request(Command::Arm(true));
        // Not sent before the vehicle is known.
        assert!(run(&mut core, 0.0, 5.0, 0.01).iter().all(|(_, m)| !matches!(m, MavMessage::COMMAND_LONG(_))));
        core.handle(5.0, &SUB, &sub_hb(false, 19));
        let mut sent = Vec::new();
        for k in 0..600 {
            let t = 5.0 + k as f64 * 0.01;
            if k % 50 == 0 {
                core.handle(t, &SUB, &sub_hb(false, 19));
            }
            sent.extend(core.poll(t).into_iter().map(|m| (t, m)));
        }
        let tries: Vec<(f64, u8)> = sent
            .iter()
            .filter_map(|(t, m)| match m {
                MavMessage::COMMAND_LONG(c) => Some((*t, c.confirmation)),
                _ => None,
            })
            .collect();
        assert_eq!(tries.len(), 3, "{tries:?}");
        assert_eq!(tries.iter().map(|p| p.1).collect::<Vec<_>>(), vec![0, 1, 2]);
        assert!((tries[1].0 - tries[0].0 - 1.0).abs() < 0.011 && (tries[2].0 - tries[1].0 - 1.0).abs() < 0.011);
        assert_eq!(core.outcome(id), Some(CommandOutcome::NoAck { tries: 3 }));
        assert!(core.idle());
        let ev = core.take_events();
        assert!(ev.iter().any(|e| matches!(e, LinkEvent::CommandDone { outcome: CommandOutcome::NoAck { tries: 3 }, t_s, .. } if (*t_s - 8.0).abs() < 0.011)), "{ev:?}");
    }

    #[test]
    fn acks_end_commands_in_order_and_rejections_are_reported() {
        let mut core = LinkCore::new(LinkConfig::default());
        core.handle(0.0, &SUB, &sub_hb(false, 19));
        let mode = core.request(Command::SetMode(SubMode::AltHold));
        let arm = core.request(Command::Arm(true));
        let out = core.poll(0.0);
        let cmds: Vec<&COMMAND_LONG_DATA> = out
            .iter()
            .filter_map(|m| match m {
                MavMessage::COMMAND_LONG(c) => Some(c),
                _ => None,
            })
            .collect();
        assert_eq!(cmds.len(), 1);
        assert_eq!((cmds[0].command, cmds[0].param1, cmds[0].param2), (MavCmd::MAV_CMD_DO_SET_MODE, 1.0, 2.0));
        assert_eq!((cmds[0].target_system, cmds[0].target_component), (1, 1));
        // An ack for another command does not end it.
        core.handle(0.1, &SUB, &ack(MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, MavResult::MAV_RESULT_ACCEPTED));
        assert_eq!(core.outcome(mode), None);
        core.handle(0.2, &SUB, &ack(MavCmd::MAV_CMD_DO_SET_MODE, MavResult::MAV_RESULT_ACCEPTED));
        assert_eq!(core.outcome(mode), Some(CommandOutcome::Accepted));
        let out = core.poll(0.25);
        assert!(out.iter().any(|m| matches!(m, MavMessage::COMMAND_LONG(c) if c.command == MavCmd::MAV_CMD_COMPONENT_ARM_DISARM && c.param1 == 1.0)));
        // An ack from another system is ignored.
        let other = MavHeader { system_id: 7, ..SUB };
        core.handle(0.3, &other, &ack(MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, MavResult::MAV_RESULT_ACCEPTED));
        assert_eq!(core.outcome(arm), None);
        core.handle(0.3, &SUB, &ack(MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, MavResult::MAV_RESULT_DENIED));
        assert_eq!(core.outcome(arm), Some(CommandOutcome::Rejected(MavResult::MAV_RESULT_DENIED)));
    }

    #[test]
    fn heartbeat_loss_and_regain_are_events() {
        let cfg = LinkConfig { heartbeat_timeout_s: 3.0, ..LinkConfig::default() };
        let mut core = LinkCore::new(cfg);
        core.handle(0.0, &SUB, &sub_hb(false, 19));
        let ev = core.take_events();
        assert!(matches!(ev[0], LinkEvent::VehicleFound { system_id: 1, component_id: 1, .. }), "{ev:?}");
        assert!(ev.iter().any(|e| matches!(e, LinkEvent::ArmedChanged { armed: false, .. })));
        assert!(ev
            .iter()
            .any(|e| matches!(e, LinkEvent::ModeChanged { custom_mode: 19, mode: Some(SubMode::Manual), .. })));
        core.handle(1.0, &SUB, &sub_hb(false, 19));
        run(&mut core, 1.0, 3.99, 0.01);
        assert!(core.take_events().is_empty());
        run(&mut core, 3.99, 4.1, 0.01);
        let ev = core.take_events();
        assert_eq!(ev.len(), 1, "{ev:?}");
        let LinkEvent::HeartbeatLost { last_heard_s, t_s } = ev[0] else { panic!("{ev:?}") };
        assert_eq!(last_heard_s, 1.0);
        assert!(t_s > 4.0 && t_s < 4.02, "{t_s}");
        assert!(core.telemetry().heartbeat_lost);
        run(&mut core, 4.1, 6.0, 0.01);
        assert!(core.take_events().is_empty(), "lost is reported once");
        core.handle(6.0, &SUB, &sub_hb(true, 2));
        let ev = core.take_events();
        assert!(
            ev.iter().any(|e| matches!(e, LinkEvent::HeartbeatRegained { silent_s, .. } if *silent_s == 5.0)),
            "{ev:?}"
        );
        assert!(ev.iter().any(|e| matches!(e, LinkEvent::ArmedChanged { armed: true, .. })));
        assert!(ev.iter().any(|e| matches!(e, LinkEvent::ModeChanged { mode: Some(SubMode::AltHold), .. })));
    }

    #[test]
    fn telemetry_is_decoded_with_units() {
        let mut core = LinkCore::new(LinkConfig::default());
        core.handle(0.0, &SUB, &sub_hb(true, 2));
        core.handle(
            0.5,
            &SUB,
            &MavMessage::ATTITUDE(ATTITUDE_DATA {
                time_boot_ms: 500,
                roll: 0.1,
                pitch: -0.2,
                yaw: 1.5,
                rollspeed: 0.01,
                pitchspeed: 0.02,
                yawspeed: -0.3,
            }),
        );
        core.handle(
            0.6,
            &SUB,
            &MavMessage::SCALED_PRESSURE2(SCALED_PRESSURE2_DATA {
                time_boot_ms: 600,
                press_abs: 1119.6,
                press_diff: 0.0,
                temperature: 1523,
            }),
        );
        core.handle(
            0.7,
            &SUB,
            &MavMessage::SYS_STATUS(SYS_STATUS_DATA {
                voltage_battery: 15_800,
                current_battery: -1,
                battery_remaining: 87,
                ..SYS_STATUS_DATA::default()
            }),
        );
        // A second system's attitude is ignored.
        core.handle(0.8, &MavHeader { system_id: 9, ..SUB }, &MavMessage::ATTITUDE(ATTITUDE_DATA::default()));
        let t = core.telemetry();
        let hb = t.heartbeat.unwrap();
        assert!(hb.armed && hb.mode == Some(SubMode::AltHold));
        let a = t.attitude.unwrap();
        assert_eq!((a.t_s, a.time_boot_ms), (0.5, 500));
        assert!((a.yaw_rad - 1.5).abs() < 1e-6 && (a.yaw_rate_rps + 0.3).abs() < 1e-6);
        let p = t.pressure.unwrap();
        assert!((p.depth_m - 1.0).abs() < 1e-4, "{p:?}");
        assert!((p.temperature_c - 15.23).abs() < 1e-9);
        let b = t.battery.unwrap();
        assert_eq!((b.voltage_v, b.current_a, b.remaining_pct), (15.8, None, Some(87)));
        assert_eq!(t.messages_in, 4);
    }

    #[test]
    fn non_submarine_heartbeats_are_not_the_vehicle() {
        let mut core = LinkCore::new(LinkConfig::default());
        let mut qgc = HEARTBEAT_DATA { mavtype: MavType::MAV_TYPE_GCS, ..HEARTBEAT_DATA::default() };
        core.handle(
            0.0,
            &MavHeader { system_id: 255, component_id: 190, sequence: 0 },
            &MavMessage::HEARTBEAT(qgc.clone()),
        );
        qgc.mavtype = MavType::MAV_TYPE_QUADROTOR;
        qgc.autopilot = MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA;
        core.handle(0.0, &MavHeader { system_id: 3, component_id: 1, sequence: 0 }, &MavMessage::HEARTBEAT(qgc));
        assert_eq!(core.vehicle(), None);
        core.handle(0.0, &SUB, &sub_hb(false, 0));
        assert_eq!(core.vehicle(), Some((1, 1)));
    }

    #[test]
    fn shutdown_is_lights_off_neutral_then_disarm() {
        let mut core = LinkCore::new(LinkConfig::default());
        core.handle(0.0, &SUB, &sub_hb(true, 2));
        let first = core.request(Command::SetMode(SubMode::Stabilize));
        let queued = core.request(Command::SetMode(SubMode::Manual));
        core.set_manual(ManualControl { x: 190, y: 0, z: 600, r: 50 }, 0);
        core.poll(0.0); // `first` in flight
        let ids = core.begin_shutdown(0.1);
        assert_eq!(core.outcome(queued), Some(CommandOutcome::Cancelled));
        assert_eq!(core.manual().0, ManualControl::NEUTRAL);
        core.handle(0.2, &SUB, &ack(MavCmd::MAV_CMD_DO_SET_MODE, MavResult::MAV_RESULT_ACCEPTED));
        assert_eq!(core.outcome(first), Some(CommandOutcome::Accepted));
        let mut cmds = Vec::new();
        for (k, t) in [0.3, 0.4, 0.5].into_iter().enumerate() {
            for m in core.poll(t) {
                if let MavMessage::COMMAND_LONG(c) = m {
                    cmds.push((c.command, c.param1, c.param2));
                    let a = ack(c.command, MavResult::MAV_RESULT_ACCEPTED);
                    core.handle(t + 0.01, &SUB, &a);
                }
            }
            assert_eq!(cmds.len(), k + 1);
        }
        assert_eq!(
            cmds,
            vec![
                (MavCmd::MAV_CMD_DO_SET_SERVO, 9.0, 1100.0),
                (MavCmd::MAV_CMD_DO_SET_SERVO, 10.0, 1100.0),
                (MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, 0.0, 0.0)
            ]
        );
        assert!(ids.iter().all(|id| core.outcome(*id) == Some(CommandOutcome::Accepted)));
    }
}
