//! The control loop on a vehicle: every `control_period_s` it drains the perception results
//! and the sonar, reads the link's telemetry, calls [`Autonomy::step`] once and sends the
//! command; every hop is a line of the run log. The clock and the link are injected, so the
//! loop runs in tests on a [`crate::clock::ManualClock`] against a scripted vehicle.

use crate::camera::Latest;
use crate::clock::Clock;
use crate::log::RunLog;
use crate::perception::SharedObserver;
use crate::sonar::SonarMsg;
use anyhow::{anyhow, bail, Result};
use cavepi_autonomy::{Autonomy, Observed, Tick};
use cavepi_core::frames::Euler;
use cavepi_core::messages::{DiverCommand, ImuReading, LineObservation, ManualControl, PressureReading, SensorFrame};
use cavepi_mavlink::{Command, LinkEvent, SubMode, Telemetry};
use cavepi_ping::ConfidenceGate;
use serde_json::json;
use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;

/// Without an answer from the sonar for this long, it is reported silent (the autopilot keeps
/// the last accepted bottom distance and holds depth on pressure alone).
pub const SONAR_SILENT_AFTER_S: f64 = 2.0;

/// How long the attitude history reaches back, s.
const ATTITUDE_HISTORY_S: f64 = 5.0;

/// What the loop needs of the vehicle's link (`cavepi_mavlink::Vehicle` on a real one).
pub trait Link {
    /// The latest telemetry.
    fn telemetry(&self) -> Telemetry;
    /// Link events since the last call.
    fn take_events(&self) -> Vec<LinkEvent>;
    /// Why the link closed, once it has.
    fn closed_reason(&self) -> Option<String>;
    /// The sticks to stream (MANUAL_CONTROL, re-sent by the link).
    fn set_manual(&self, manual: ManualControl);
    /// Queues a command (mode, arm), without waiting.
    fn request(&self, command: Command);
    /// Queues the lights on or off with the vehicle's configured outputs and pulse widths,
    /// without waiting.
    fn request_lights(&self, on: bool);
    /// The link's own clock, s (heartbeat ages are on it).
    fn now_s(&self) -> f64;
}

impl Link for cavepi_mavlink::Vehicle {
    fn telemetry(&self) -> Telemetry {
        cavepi_mavlink::Vehicle::telemetry(self)
    }
    fn take_events(&self) -> Vec<LinkEvent> {
        cavepi_mavlink::Vehicle::take_events(self)
    }
    fn closed_reason(&self) -> Option<String> {
        cavepi_mavlink::Vehicle::closed_reason(self)
    }
    fn set_manual(&self, manual: ManualControl) {
        cavepi_mavlink::Vehicle::set_manual(self, manual, 0)
    }
    fn request(&self, command: Command) {
        cavepi_mavlink::Vehicle::request(self, command);
    }
    fn request_lights(&self, on: bool) {
        cavepi_mavlink::Vehicle::request_lights(self, on);
    }
    fn now_s(&self) -> f64 {
        cavepi_mavlink::Vehicle::now_s(self)
    }
}

/// What the perception thread hands to the loop.
#[derive(Debug, Clone)]
pub struct Perceived {
    /// The observation (`t_capture_s`: receipt of the frame, `t_s`: when it was done).
    pub obs: LineObservation,
    /// The frame's sequence number.
    pub seq: u64,
    /// The source's capture time, us, if it has one.
    pub src_t_us: Option<u64>,
    /// Milliseconds per stage, for the log.
    pub stages_ms: serde_json::Value,
}

/// Why the loop ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum End {
    /// The run's duration passed.
    Duration,
    /// Ctrl-C or a termination signal.
    Interrupted,
    /// The vehicle's heartbeat was lost.
    HeartbeatLost,
    /// The down camera dropped and could not be re-opened.
    CameraLost,
}

/// The loop's settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LoopConfig {
    /// Tick, s.
    pub period_s: f64,
    /// End after this long, s (None: until interrupted).
    pub duration_s: Option<f64>,
    /// The diver's "arm" this long after the first telemetry, s (`f64::INFINITY`: never; the
    /// diver's commands then come only from [`LoopInputs::diver`]).
    pub arm_after_s: f64,
    /// Sonar readings below this confidence are not accepted, %.
    pub sonar_min_confidence_pct: u8,
    /// Whether a sonar is read at all.
    pub have_sonar: bool,
    /// No status line on stderr.
    pub quiet: bool,
}

/// Where the loop's inputs come from.
pub struct LoopInputs<'a> {
    /// Perception results, or the perception's error.
    pub observations: &'a mpsc::Receiver<Result<Perceived, String>>,
    /// Sonar answers.
    pub sonar: &'a mpsc::Receiver<SonarMsg>,
    /// The down camera's mailbox (its notes and whether it ended).
    pub down: &'a Latest,
    /// The front camera's mailbox (its frames are logged).
    pub front: &'a Latest,
    /// Set by the Ctrl-C handler.
    pub interrupted: &'a AtomicBool,
    /// The diver's commands as they are read (a QR code's integer, `DiverCommand::from_qr_int`),
    /// if the host has a source of them; the last one of a tick is acted on.
    pub diver: Option<&'a mpsc::Receiver<DiverCommand>>,
    /// Shown every tick's sensor frame and decision (a dive record), if any.
    pub observer: Option<&'a SharedObserver>,
}

/// The attitudes received, to look up the one at a frame's capture.
#[derive(Debug, Default)]
struct AttitudeHistory(VecDeque<(f64, Euler)>);

impl AttitudeHistory {
    fn push(&mut self, t_s: f64, a: Euler) {
        if self.0.back().is_none_or(|(ta, _)| *ta < t_s) {
            self.0.push_back((t_s, a));
        }
        while self.0.front().is_some_and(|(ta, _)| *ta < t_s - ATTITUDE_HISTORY_S) {
            self.0.pop_front();
        }
    }

    /// The last attitude received at or before `t_s`.
    fn at(&self, t_s: f64) -> Option<Euler> {
        self.0.iter().rev().find(|(ta, _)| *ta <= t_s).map(|&(_, a)| a)
    }
}

/// Runs the loop until the duration, an interrupt, a lost heartbeat or a lost camera (`Ok`),
/// or an error (the perception failed, the link closed). The caller shuts the vehicle down
/// either way.
pub fn control_loop(
    autonomy: &mut Autonomy,
    link: &dyn Link,
    clock: &dyn Clock,
    log: &mut RunLog,
    inputs: &LoopInputs,
    cfg: &LoopConfig,
) -> Result<End> {
    let mut attitudes = AttitudeHistory::default();
    let mut gate = ConfidenceGate::new(cfg.sonar_min_confidence_pct);
    let mut next_tick_s = clock.now_s();
    let mut telemetry_since: Option<f64> = None;
    let mut armed_by_diver = false;
    let mut read = DiverCommand::Keep;
    let mut last_status_s = clock.now_s();
    let tty = std::io::IsTerminal::is_terminal(&std::io::stderr());
    let (mut frames, mut sonar_errors) = (0u64, 0u64);
    let mut last_sonar_err: Option<String> = None;
    // sonar silence: time of the last answer (or of the start), and whether it was reported
    let (mut sonar_heard_s, mut sonar_silent) = (clock.now_s(), false);
    let mut camera_end_logged = false;
    let mut front_seen = 0u64;
    loop {
        clock.sleep_until_s(next_tick_s);
        next_tick_s += cfg.period_s;
        let t = clock.now_s();
        if inputs.interrupted.load(Ordering::Relaxed) {
            return Ok(End::Interrupted);
        }
        if cfg.duration_s.is_some_and(|d| t >= d) {
            return Ok(End::Duration);
        }
        for e in link.take_events() {
            log.put(t, "link_event", json!(format!("{e:?}")));
            if let LinkEvent::HeartbeatLost { last_heard_s, .. } = e {
                eprintln!("\nrun: no heartbeat from the vehicle since t = {last_heard_s:.1} s");
                return Ok(End::HeartbeatLost);
            }
        }
        if let Some(why) = link.closed_reason() {
            bail!("the MAVLink link closed: {why}");
        }
        for (cam, name) in [(inputs.down, "down"), (inputs.front, "front")] {
            for n in cam.take_notes() {
                eprintln!("\nrun: {name} camera: {n}");
                log.put(t, "camera_event", json!({ "camera": name, "note": n }));
            }
        }
        if let Some(why) = inputs.down.ended() {
            if !camera_end_logged {
                camera_end_logged = true;
                log.put(t, "camera_end", json!(why));
                eprintln!("\nrun: down camera: {why}");
            }
            if inputs.down.gave_up() {
                return Ok(End::CameraLost);
            }
        }
        if let Some(f) = inputs.front.take_newer(front_seen, std::time::Duration::ZERO) {
            front_seen = f.seq;
            log.put(t, "front_frame_in", json!({ "seq": f.seq, "src_t_us": f.src_t_us, "t_recv_s": f.t_recv_s }));
            if let Some(o) = inputs.observer {
                o.lock().unwrap_or_else(|p| p.into_inner()).front_frame(f.t_recv_s, &f.image);
            }
        }

        // perception results, with the attitude and bottom range at their capture
        let mut delivered = Vec::new();
        while let Ok(p) = inputs.observations.try_recv() {
            let p = p.map_err(|e| anyhow!("perception failed: {e}"))?;
            frames += 1;
            log.put(
                t,
                "frame_in",
                json!({ "seq": p.seq, "src_t_us": p.src_t_us, "t_recv_s": p.obs.t_capture_s,
                    "width": p.obs.width_px, "height": p.obs.height_px }),
            );
            log.put(
                t,
                "observation",
                json!({ "seq": p.seq, "t_capture_s": p.obs.t_capture_s, "t_s": p.obs.t_s,
                    "contours": p.obs.contours, "regions": p.obs.regions, "stages_ms": p.stages_ms }),
            );
            let attitude_at_capture = attitudes.at(p.obs.t_capture_s);
            let bottom_range_m = gate.last_good().map(|s| s.distance_mm as f64 / 1000.0);
            delivered.push(Observed { obs: p.obs, attitude_at_capture, bottom_range_m });
        }
        // sonar -> gate
        while let Ok(m) = inputs.sonar.try_recv() {
            match m {
                SonarMsg::Reading(r) => {
                    sonar_heard_s = t;
                    if sonar_silent {
                        sonar_silent = false;
                        log.put(t, "sonar_back", json!({ "reading": r }));
                        eprintln!("\nrun: the sonar answers again");
                    }
                    let o = gate.update(r);
                    log.put(t, "sonar", json!({ "reading": r, "accepted": o.accepted }));
                }
                SonarMsg::Error(e) => {
                    sonar_errors += 1;
                    if last_sonar_err.as_deref() != Some(e.as_str()) {
                        log.put(t, "sonar_error", json!(e));
                    }
                    last_sonar_err = Some(e);
                }
            }
        }
        if cfg.have_sonar && !sonar_silent && t - sonar_heard_s > SONAR_SILENT_AFTER_S {
            sonar_silent = true;
            let kept = gate.last_good();
            log.put(t, "sonar_silent", json!({ "since_s": sonar_heard_s, "kept": kept }));
            eprintln!(
                "\nrun: the sonar has not answered for {SONAR_SILENT_AFTER_S} s; depth hold goes on on pressure, \
                 bottom clearance on the last accepted reading"
            );
        }

        // telemetry -> sensor frame
        let tel = link.telemetry();
        let frame = match (tel.attitude, tel.pressure) {
            (Some(att), Some(press)) => {
                let attitude = Euler::new(att.roll_rad, att.pitch_rad, att.yaw_rad);
                attitudes.push(t, attitude);
                let frame = SensorFrame {
                    t_s: t,
                    imu: ImuReading {
                        t_s: att.t_s,
                        attitude,
                        rates_body_rps: [att.roll_rate_rps, att.pitch_rate_rps, att.yaw_rate_rps],
                    },
                    pressure: PressureReading { t_s: press.t_s, press_abs_hpa: press.press_abs_hpa },
                    sonar: gate.last_good(),
                };
                log.put(t, "telemetry", serde_json::to_value(frame)?);
                Some(frame)
            }
            _ => None,
        };
        let timed = match frame {
            Some(_) => {
                let since = *telemetry_since.get_or_insert(t);
                if !armed_by_diver && t >= since + cfg.arm_after_s {
                    armed_by_diver = true;
                    DiverCommand::Arm
                } else {
                    DiverCommand::Keep
                }
            }
            None => DiverCommand::Keep,
        };
        // a code read before the vehicle's telemetry waits for it (the autonomy acts only with
        // a sensor frame)
        if let Some(rx) = inputs.diver {
            while let Ok(c) = rx.try_recv() {
                if c != DiverCommand::Keep {
                    read = c;
                }
            }
        }
        let diver = if read != DiverCommand::Keep && frame.is_some() {
            log.put(t, "diver_command", json!({ "command": read.name() }));
            std::mem::replace(&mut read, DiverCommand::Keep)
        } else {
            timed
        };

        // the autonomy -> the vehicle
        let decision = autonomy.step(t, &delivered, frame.as_ref(), diver)?;
        if let Some(o) = inputs.observer {
            let tick = Tick { t_s: t, delivered: &delivered, sensors: frame.as_ref(), diver, decision: &decision };
            o.lock().unwrap_or_else(|p| p.into_inner()).tick(&tick);
        }
        for g in &decision.guidance {
            if let Some(update) = g.follower {
                log.put(t, "follower_frame", json!(update));
            }
            log.put(t, "guidance", serde_json::to_value(g.guidance)?);
        }
        for e in &decision.events {
            log.put(t, "safety_event", serde_json::to_value(e)?);
            if !cfg.quiet && e.kind == cavepi_autonomy::EventKind::SafeStop {
                eprintln!("run: safe stop at t {t:.1} s: {}", e.detail);
            }
        }
        let Some(cmd) = decision.command else {
            link.set_manual(ManualControl::NEUTRAL);
            continue;
        };
        link.set_manual(cmd.manual);
        if let Some(m) = cmd.mode {
            link.request(Command::SetMode(SubMode::from(m)));
        }
        if let Some(arm) = cmd.arm {
            link.request(Command::Arm(arm));
        }
        if let Some(on) = cmd.lights_on {
            link.request_lights(on);
        }
        let status = decision.status;
        log.put(t, "command", json!({ "command": cmd, "status": status }));

        if !cfg.quiet && t - last_status_s >= if tty { 0.25 } else { 5.0 } {
            last_status_s = t;
            let hb = tel.heartbeat;
            let line = format!(
                "run t {:6.1} s | {:?} {:8} | psi {:>6} | depth {:.3} m | sonar {} | link {} {} hb {:.1} s ago | frames {}{}",
                t,
                status.phase,
                status.tracking.name(),
                status.psi_deg.map_or("-".into(), |p| format!("{p:+.1}")),
                status.depth_m,
                if !cfg.have_sonar {
                    "off".to_string()
                } else {
                    gate.last_good().map_or("-".into(), |s| format!("{:.2} m {}%", s.distance_mm as f64 / 1e3, s.confidence_pct))
                },
                if hb.is_some_and(|h| h.armed) { "ARMED" } else { "disarmed" },
                hb.and_then(|h| h.mode).map_or("?", |m| m.name()),
                hb.map_or(f64::NAN, |h| link.now_s() - h.t_s),
                frames,
                if sonar_errors > 0 { format!(" | sonar errors {sonar_errors}") } else { String::new() },
            );
            if tty {
                eprint!("\r{line}   ");
            } else {
                eprintln!("{line}");
            }
        }
    }
}
