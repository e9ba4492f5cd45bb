//! `cavepi teleop`: drive a vehicle (ArduSub, or the twin's `cavepi sitl`) from the keyboard
//! over the same MAVLink link `cavepi run` uses (docs/vehicle.md).
//!
//! The authors' keyboard map (their Gazebo teleoperation): `q w e / a d / z x c` for planar
//! motion, `i / k` up / down, `r / v` power up / down by 10 %. Ours adds `s` or space (sticks
//! neutral), `1` arm (in MANUAL) and `0` disarm (the diver's QR codes), `7 8 9` for MANUAL,
//! STABILIZE and ALT_HOLD, `l` lights on / off, and Esc or Ctrl-C to quit (the shutdown
//! sequence: lights off, sticks neutral, disarm).
//!
//! A terminal reports key presses (and auto-repeats a held key) but not releases, so a motion
//! key acts for `--hold` seconds after its last press: holding it keeps it going, letting go
//! returns the sticks to neutral. With stdin not a terminal, every byte read from stdin is a key
//! and the end of input quits (scripts, tests).
//!
//! A gamepad (the first on `/dev/input`, read through evdev: crate::gamepad) drives too: left stick up / down = z (heave), left
//! stick left / right = r (yaw), right stick up / down = x (surge), each scaled by the power;
//! Start arms, Select / Back disarms, D-pad up / down = power +/- 10 %, North (Y / triangle)
//! toggles the lights, South (A / cross) = neutral. While a stick is off centre it overrides
//! the keyboard's motion.

use crate::gamepad::{Pad, PadAxes};
use anyhow::{Context, Result};
use cavepi_core::messages::ManualControl;
use cavepi_mavlink::{Command, LinkEvent, SubMode, Vehicle, VehicleConfig};
use std::io::{IsTerminal, Read, Write};
use std::sync::mpsc;
use std::time::{Duration, Instant};

/// Flags of `cavepi teleop`.
#[derive(clap::Args)]
pub(crate) struct TeleopArgs {
    /// The vehicle's MAVLink connection, as for `cavepi run` (`udpout:HOST:PORT`,
    /// `serial:/dev/ttyACM0:115200`, ...).
    #[arg(long, default_value = "udpout:127.0.0.1:14550")]
    mavlink: String,
    /// Starting power, % of full stick (r / v change it by 10 % within 10..=100).
    #[arg(long, default_value_t = 30)]
    power_pct: u8,
    /// Seconds a motion key acts after its last press (key auto-repeat keeps it going).
    #[arg(long, default_value_t = 0.6)]
    hold: f64,
}

/// Power step of r / v, %.
pub(crate) const POWER_STEP_PCT: u8 = 10;
/// Lowest and highest power, %.
pub(crate) const POWER_MIN_PCT: u8 = 10;
pub(crate) const POWER_MAX_PCT: u8 = 100;
/// Stick update rate: MANUAL_CONTROL is re-sent at 20 Hz (as the autopilot does).
const TICK: Duration = Duration::from_millis(50);

/// A motion: unit directions, scaled by the power.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Motion {
    /// Surge: +1 forward, -1 backward.
    pub x: i8,
    /// Heave: +1 up, -1 down.
    pub z: i8,
    /// Yaw: +1 clockwise seen from above (to starboard), -1 counter-clockwise.
    pub r: i8,
}

/// What a key asks of the link besides the sticks.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Request {
    /// Nothing (a motion, a power step, neutral, or an unmapped key).
    None,
    /// Arm (true: MANUAL first, then arm) or disarm (false).
    Arm(bool),
    /// Switch the flight mode.
    Mode(SubMode),
    /// Lights on (true) or off.
    Lights(bool),
    /// Shut down and quit.
    Quit,
}

/// The motion of a key of the authors' map, if it is one.
pub(crate) fn motion_of(key: char) -> Option<Motion> {
    let m = |x, z, r| Some(Motion { x, z, r });
    match key {
        'q' => m(1, 0, -1),
        'w' => m(1, 0, 0),
        'e' => m(1, 0, 1),
        'a' => m(0, 0, -1),
        'd' => m(0, 0, 1),
        'z' => m(-1, 0, -1),
        'x' => m(-1, 0, 0),
        'c' => m(-1, 0, 1),
        'i' => m(0, 1, 0),
        'k' => m(0, -1, 0),
        _ => None,
    }
}

/// The sticks of `motion` at `power_pct`: x and r are +/-10 * power, z is 500 +/- 5 * power.
pub(crate) fn sticks(motion: Motion, power_pct: u8) -> ManualControl {
    let p = power_pct.clamp(POWER_MIN_PCT, POWER_MAX_PCT) as i16;
    ManualControl { x: motion.x as i16 * 10 * p, y: 0, z: 500 + motion.z as i16 * 5 * p, r: motion.r as i16 * 10 * p }
}

/// The keyboard state: power, the current motion and when its key was last pressed.
#[derive(Debug, Clone)]
pub(crate) struct Keys {
    pub power_pct: u8,
    /// Seconds a motion lasts after its last key press.
    pub hold_s: f64,
    motion: Option<(Motion, f64)>,
    lights_on: bool,
}

impl Keys {
    pub fn new(power_pct: u8, hold_s: f64) -> Self {
        Self { power_pct: power_pct.clamp(POWER_MIN_PCT, POWER_MAX_PCT), hold_s, motion: None, lights_on: false }
    }

    /// Applies a key pressed at `t_s`.
    pub fn press(&mut self, t_s: f64, key: char) -> Request {
        if let Some(m) = motion_of(key) {
            self.motion = Some((m, t_s));
            return Request::None;
        }
        match key {
            'r' => self.power_pct = self.power_pct.saturating_add(POWER_STEP_PCT).min(POWER_MAX_PCT),
            'v' => self.power_pct = self.power_pct.saturating_sub(POWER_STEP_PCT).max(POWER_MIN_PCT),
            's' | ' ' => self.motion = None,
            '1' => return Request::Arm(true),
            '0' => {
                self.motion = None;
                return Request::Arm(false);
            }
            '7' => return Request::Mode(SubMode::Manual),
            '8' => return Request::Mode(SubMode::Stabilize),
            '9' => return Request::Mode(SubMode::AltHold),
            'l' => {
                self.lights_on = !self.lights_on;
                return Request::Lights(self.lights_on);
            }
            // Esc, Ctrl-C (raw mode delivers it as a byte), Ctrl-D
            '\u{1b}' | '\u{3}' | '\u{4}' => return Request::Quit,
            _ => {}
        }
        Request::None
    }

    /// The motion acting at `t_s` (none once `hold_s` has passed since its key).
    pub fn motion(&self, t_s: f64) -> Option<Motion> {
        self.motion.filter(|&(_, at)| t_s - at <= self.hold_s).map(|(m, _)| m)
    }

    /// The sticks at `t_s`: the acting motion at the current power, or neutral.
    pub fn sticks(&self, t_s: f64) -> ManualControl {
        self.motion(t_s).map_or(ManualControl::NEUTRAL, |m| sticks(m, self.power_pct))
    }
}

/// Dead zone of a gamepad stick, of full deflection.
pub(crate) const STICK_DEAD_ZONE: f32 = 0.1;

/// The sticks a gamepad asks for at `power_pct`, or `None` while every stick is centred
/// (then the keyboard's motion acts). Left y = heave, left x = yaw, right y = surge; no sway.
pub(crate) fn pad_sticks(a: PadAxes, power_pct: u8) -> Option<ManualControl> {
    let dz = |v: f32| if v.is_nan() || v.abs() < STICK_DEAD_ZONE { 0.0 } else { v.clamp(-1.0, 1.0) };
    let (x, z, r) = (dz(a.right_y), dz(a.left_y), dz(a.left_x));
    if x == 0.0 && z == 0.0 && r == 0.0 {
        return None;
    }
    let p = power_pct.clamp(POWER_MIN_PCT, POWER_MAX_PCT) as f32;
    let s = |v: f32, full: f32| (v * full * p / 100.0).round() as i16;
    Some(ManualControl { x: s(x, 1000.0), y: 0, z: 500 + s(z, 500.0), r: s(r, 1000.0) })
}

/// The keys, from a raw terminal or from a pipe.
enum KeySource {
    Terminal,
    Pipe(mpsc::Receiver<Option<u8>>),
}

impl KeySource {
    /// The keys pressed within `timeout`; `None` at the end of the input.
    fn poll(&self, timeout: Duration) -> Result<Option<Vec<char>>> {
        use crossterm::event::{self, Event, KeyCode, KeyEventKind, KeyModifiers};
        let mut keys = Vec::new();
        match self {
            KeySource::Terminal => {
                let end = Instant::now() + timeout;
                while event::poll(end.saturating_duration_since(Instant::now())).context("reading the keyboard")? {
                    if let Event::Key(k) = event::read().context("reading the keyboard")? {
                        if k.kind == KeyEventKind::Release {
                            continue;
                        }
                        match k.code {
                            KeyCode::Char('c' | 'd') if k.modifiers.contains(KeyModifiers::CONTROL) => {
                                keys.push('\u{3}')
                            }
                            KeyCode::Char(c) => keys.push(c.to_ascii_lowercase()),
                            KeyCode::Esc => keys.push('\u{1b}'),
                            _ => {}
                        }
                    }
                    if Instant::now() >= end {
                        break;
                    }
                }
            }
            KeySource::Pipe(rx) => {
                let end = Instant::now() + timeout;
                loop {
                    match rx.recv_timeout(end.saturating_duration_since(Instant::now())) {
                        Ok(Some(b)) => keys.push((b as char).to_ascii_lowercase()),
                        Ok(None) | Err(mpsc::RecvTimeoutError::Disconnected) => {
                            return Ok(if keys.is_empty() { None } else { Some(keys) });
                        }
                        Err(mpsc::RecvTimeoutError::Timeout) => break,
                    }
                }
            }
        }
        Ok(Some(keys))
    }
}

/// Puts the terminal back on drop.
struct RawMode;

impl Drop for RawMode {
    fn drop(&mut self) {
        let _ = crossterm::terminal::disable_raw_mode();
    }
}

pub(crate) fn teleop(a: TeleopArgs) -> Result<()> {
    if a.hold.is_nan() || a.hold <= 0.0 || a.hold > 10.0 {
        anyhow::bail!("--hold {}: must be in (0, 10] s", a.hold);
    }
    if !(POWER_MIN_PCT..=POWER_MAX_PCT).contains(&a.power_pct) {
        anyhow::bail!("--power-pct {}: must be in {POWER_MIN_PCT}..={POWER_MAX_PCT}", a.power_pct);
    }
    eprintln!("connecting to {} ...", a.mavlink);
    let vehicle = Vehicle::connect(&a.mavlink, VehicleConfig::default())
        .with_context(|| format!("--mavlink {}: no vehicle", a.mavlink))?;
    eprintln!("vehicle found on {}", vehicle.url());
    let tty = std::io::stdin().is_terminal();
    let (source, _raw) = if tty {
        crossterm::terminal::enable_raw_mode().context("cannot put the terminal in raw mode")?;
        (KeySource::Terminal, Some(RawMode))
    } else {
        let (tx, rx) = mpsc::channel();
        std::thread::Builder::new().name("keys".into()).spawn(move || {
            let mut stdin = std::io::stdin().lock();
            let mut b = [0u8; 1];
            while let Ok(1) = stdin.read(&mut b) {
                if tx.send(Some(b[0])).is_err() {
                    return;
                }
            }
            let _ = tx.send(None);
        })?;
        (KeySource::Pipe(rx), None)
    };
    eprint!(
        "keys: q w e / a d / z x c move, i / k up / down, r / v power +/-10 %, s stop, 1 arm, 0 disarm, \
         7 MANUAL, 8 STABILIZE, 9 ALT_HOLD, l lights, Esc quit{}",
        if tty { "\r\n" } else { "\n" }
    );
    let res = drive(&vehicle, &source, Keys::new(a.power_pct, a.hold), tty);
    drop(_raw);
    eprintln!();
    eprintln!("shutting down the vehicle: lights off, sticks neutral, disarm");
    let shut = vehicle.shutdown();
    let end = res?;
    shut.context("shutdown")?;
    eprintln!("teleop: ended ({end}); the vehicle is disarmed");
    Ok(())
}

/// The 20 Hz loop: keys -> sticks and requests -> the vehicle; one status line.
fn drive(vehicle: &Vehicle, source: &KeySource, mut keys: Keys, tty: bool) -> Result<&'static str> {
    let t0 = Instant::now();
    let mut pad = Pad::open();
    let mut last_status = Instant::now() - Duration::from_secs(10);
    let mut next = Instant::now();
    loop {
        next += TICK;
        let Some(mut pressed) = source.poll(next.saturating_duration_since(Instant::now()))? else {
            return Ok("end of input");
        };
        pad.poll(&mut pressed);
        let pad_axes = pad.axes();
        let t = t0.elapsed().as_secs_f64();
        for k in pressed {
            match keys.press(t, k) {
                Request::None => {}
                Request::Quit => return Ok("quit"),
                Request::Arm(true) => {
                    vehicle.request(Command::SetMode(SubMode::Manual));
                    vehicle.request(Command::Arm(true));
                }
                Request::Arm(false) => {
                    vehicle.set_manual(ManualControl::NEUTRAL, 0);
                    vehicle.request(Command::Arm(false));
                }
                Request::Mode(m) => {
                    vehicle.request(Command::SetMode(m));
                }
                Request::Lights(on) => {
                    for output in [9u8, 10] {
                        vehicle.request(Command::SetServo { output, pwm_us: if on { 1900 } else { 1100 } });
                    }
                }
            }
        }
        let sticks = pad_sticks(pad_axes, keys.power_pct).unwrap_or_else(|| keys.sticks(t));
        vehicle.set_manual(sticks, 0);
        for e in vehicle.take_events() {
            if let LinkEvent::HeartbeatLost { last_heard_s, .. } = e {
                eprint!("\r\nteleop: no heartbeat from the vehicle since t = {last_heard_s:.1} s\r\n");
            }
        }
        if let Some(why) = vehicle.closed_reason() {
            anyhow::bail!("the MAVLink link closed: {why}");
        }
        if last_status.elapsed() >= Duration::from_millis(if tty { 100 } else { 1000 }) {
            last_status = Instant::now();
            let line = status_line(sticks, keys.power_pct, &vehicle.telemetry());
            if tty {
                eprint!("\r{line}\x1b[K");
            } else {
                eprintln!("{line}");
            }
            let _ = std::io::stderr().flush();
        }
    }
}

/// The one status line: the command sent, the power, and what the vehicle reports.
pub(crate) fn status_line(s: ManualControl, power_pct: u8, tel: &cavepi_mavlink::Telemetry) -> String {
    let hb = tel.heartbeat;
    format!(
        "teleop | x {:+5} y {:+5} z {:4} r {:+5} | power {:3} % | {} {} | depth {} | yaw {}",
        s.x,
        s.y,
        s.z,
        s.r,
        power_pct,
        if hb.is_some_and(|h| h.armed) { "ARMED" } else { "disarmed" },
        hb.and_then(|h| h.mode).map_or("?", |m| m.name()),
        tel.pressure
            .map_or("-".into(), |p| format!("{:.2} m", cavepi_core::units::depth_from_press_abs_hpa(p.press_abs_hpa))),
        tel.attitude.map_or("-".into(), |a| format!("{:+.0} deg", a.yaw_rad.to_degrees())),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_key_of_the_authors_map() {
        let want: [(char, i16, i16, i16); 10] = [
            ('q', 300, 500, -300),
            ('w', 300, 500, 0),
            ('e', 300, 500, 300),
            ('a', 0, 500, -300),
            ('d', 0, 500, 300),
            ('z', -300, 500, -300),
            ('x', -300, 500, 0),
            ('c', -300, 500, 300),
            ('i', 0, 650, 0),
            ('k', 0, 350, 0),
        ];
        for (key, x, z, r) in want {
            let mut k = Keys::new(30, 0.5);
            assert_eq!(k.press(1.0, key), Request::None, "{key}");
            assert_eq!(k.sticks(1.2), ManualControl { x, y: 0, z, r }, "{key}");
        }
        // not a motion: neutral
        assert!(motion_of('s').is_none() && motion_of('r').is_none() && motion_of('j').is_none());
    }

    #[test]
    fn power_steps_and_clamps() {
        let mut k = Keys::new(30, 0.5);
        k.press(0.0, 'r');
        assert_eq!(k.power_pct, 40);
        for _ in 0..10 {
            k.press(0.0, 'r');
        }
        assert_eq!(k.power_pct, POWER_MAX_PCT);
        k.press(0.0, 'w');
        assert_eq!(k.sticks(0.1), ManualControl { x: 1000, y: 0, z: 500, r: 0 });
        k.press(0.0, 'i');
        assert_eq!(k.sticks(0.1).z, 1000);
        for _ in 0..20 {
            k.press(0.0, 'v');
        }
        assert_eq!(k.power_pct, POWER_MIN_PCT);
        assert_eq!(k.sticks(0.1).z, 550);
        // the power applies to the motion that is acting
        k.press(0.0, 'k');
        assert_eq!(k.sticks(0.1).z, 450);
        assert_eq!(Keys::new(0, 0.5).power_pct, POWER_MIN_PCT);
        assert_eq!(Keys::new(250, 0.5).power_pct, POWER_MAX_PCT);
    }

    #[test]
    fn release_is_neutral_after_the_hold_time() {
        let mut k = Keys::new(50, 0.6);
        k.press(10.0, 'a');
        assert_eq!(k.sticks(10.5).r, -500);
        // auto-repeat keeps it going
        k.press(10.5, 'a');
        assert_eq!(k.sticks(11.0).r, -500);
        assert_eq!(k.sticks(11.2), ManualControl::NEUTRAL);
        // s and space stop at once; a new key replaces the old one
        k.press(20.0, 'w');
        k.press(20.1, 's');
        assert_eq!(k.sticks(20.1), ManualControl::NEUTRAL);
        k.press(21.0, 'w');
        k.press(21.1, 'd');
        assert_eq!(k.sticks(21.2), ManualControl { x: 0, y: 0, z: 500, r: 500 });
        k.press(21.3, ' ');
        assert_eq!(k.sticks(21.3), ManualControl::NEUTRAL);
    }

    #[test]
    fn the_other_keys() {
        let mut k = Keys::new(30, 0.6);
        assert_eq!(k.press(0.0, '1'), Request::Arm(true));
        k.press(0.0, 'w');
        assert_eq!(k.press(0.1, '0'), Request::Arm(false));
        assert_eq!(k.sticks(0.1), ManualControl::NEUTRAL, "disarm stops the motion");
        assert_eq!(k.press(0.0, '7'), Request::Mode(SubMode::Manual));
        assert_eq!(k.press(0.0, '8'), Request::Mode(SubMode::Stabilize));
        assert_eq!(k.press(0.0, '9'), Request::Mode(SubMode::AltHold));
        assert_eq!(k.press(0.0, 'l'), Request::Lights(true));
        assert_eq!(k.press(0.0, 'l'), Request::Lights(false));
        for q in ['\u{1b}', '\u{3}', '\u{4}'] {
            assert_eq!(k.press(0.0, q), Request::Quit);
        }
        assert_eq!(k.press(0.0, 'j'), Request::None);
    }

    #[test]
    fn gamepad_sticks_and_buttons() {
        assert_eq!(pad_sticks(PadAxes::default(), 50), None);
        assert_eq!(pad_sticks(PadAxes { left_x: 0.05, left_y: -0.09, right_x: 0.0, right_y: f32::NAN }, 50), None);
        let full = PadAxes { left_x: 1.0, left_y: 1.0, right_x: 0.7, right_y: 1.0 };
        assert_eq!(pad_sticks(full, 100), Some(ManualControl { x: 1000, y: 0, z: 1000, r: 1000 }));
        let half = PadAxes { left_x: -0.5, left_y: -1.0, right_x: 0.0, right_y: -0.5 };
        assert_eq!(pad_sticks(half, 40), Some(ManualControl { x: -200, y: 0, z: 300, r: -200 }));
        // out-of-range axes are clamped, power is clamped
        let over = PadAxes { left_x: 3.0, left_y: 0.0, right_x: 0.0, right_y: 0.0 };
        assert_eq!(pad_sticks(over, 250).unwrap().r, 1000);
    }

    #[test]
    fn the_status_line_shows_the_command() {
        let mut k = Keys::new(30, 0.6);
        k.press(0.0, 'e');
        let line = status_line(k.sticks(0.1), k.power_pct, &Default::default());
        assert!(line.contains("x  +300") && line.contains("r  +300") && line.contains("power  30 %"), "{line}");
        assert!(line.contains("disarmed ?") && line.contains("depth -"), "{line}");
    }
}
