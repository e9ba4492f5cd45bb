//! The threaded driver around [`LinkCore`]: [`Vehicle`], what `cavepi run` uses.
//!
//! [`Vehicle::connect`] opens the connection string, starts two threads and waits for the
//! vehicle's first heartbeat:
//! * the reader blocks in rust-mavlink's `recv` (UDP and serial with a 20 ms read timeout, TCP
//!   with rust-mavlink's 100 ms) and hands each message to the core with the time it arrived;
//! * the ticker calls [`LinkCore::poll`] every 10 ms and sends what it returns.
//!
//! Time is `Instant` elapsed since `connect`, in seconds, the only clock in this crate's link.
//! The blocking calls ([`Vehicle::arm`], [`Vehicle::set_mode`], [`Vehicle::set_lights`]) queue a
//! command and wait for its outcome (at most `command_tries * command_timeout_s` plus a margin);
//! [`Vehicle::request`] and [`Vehicle::outcome`] are the non-blocking way. Events are buffered
//! until [`Vehicle::take_events`] or [`Vehicle::wait_event`].
//!
//! Dropping a [`Vehicle`] stops its threads without the shutdown sequence (ArduSub's own
//! failsafes then disarm it within 3 s); call [`Vehicle::shutdown`] for lights off, sticks
//! neutral, disarm.

use crate::link::{Command, CommandId, CommandOutcome, LinkConfig, LinkCore, LinkEvent, Telemetry};
use crate::modes::SubMode;
use crate::url::{LinkUrl, UrlError};
use crate::Connection;
use cavepi_core::messages::ManualControl;
use mavlink::error::MessageReadError;
use mavlink::{MavConnection, MavlinkVersion};
use std::io::ErrorKind;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// The ticker's period, ms.
pub const TICK_MS: u64 = 10;
/// The read timeout given to UDP sockets and serial ports, ms.
pub const READ_TIMEOUT_MS: u64 = 20;
/// A serial link is closed after this many I/O errors in a row (about 1 s of EIO).
pub const SERIAL_MAX_IO_ERRORS: u32 = 100;

/// Settings of [`Vehicle::connect`]: the link's own and the driver's.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct VehicleConfig {
    /// The state machine's settings (ids, rates, timeouts, lights).
    pub link: LinkConfig,
    /// How long `connect` waits for the vehicle's first heartbeat, s (None: 10 s).
    pub connect_timeout_s: Option<f64>,
    /// MAVLink 2 signing: a file holding exactly the 32-byte secret key. Outgoing messages are
    /// signed and unsigned incoming ones dropped. ArduPilot does not check signatures on USB
    /// links, so this is for UDP / TCP (telemetry radios, tethers).
    pub signing_key_file: Option<PathBuf>,
}

/// Why a link operation failed.
#[derive(Debug, thiserror::Error)]
pub enum LinkError {
    /// The connection string was invalid or could not be opened.
    #[error(transparent)]
    Url(#[from] UrlError),
    /// No heartbeat from a submarine running ArduPilot within the connect timeout.
    #[error("no ArduSub heartbeat on {url} within {waited_s:.1} s (is the vehicle powered, the address right, a GCS holding the port?)")]
    NoHeartbeat {
        /// The connection string.
        url: String,
        /// How long we waited, s.
        waited_s: f64,
    },
    /// A command ended without MAV_RESULT_ACCEPTED.
    #[error("{command:?} failed: {outcome:?}")]
    Command {
        /// The command.
        command: Command,
        /// How it ended.
        outcome: CommandOutcome,
    },
    /// A mode name that ArduSub does not have.
    #[error(transparent)]
    UnknownMode(#[from] crate::modes::UnknownMode),
    /// The signing key file could not be used.
    #[error("signing key {path}: {reason}")]
    SigningKey {
        /// The key file.
        path: PathBuf,
        /// What is wrong with it.
        reason: String,
    },
    /// The reader stopped (the peer closed a TCP connection, the serial device went away).
    #[error("link to {url} closed: {reason}")]
    Closed {
        /// The connection string.
        url: String,
        /// The last read error.
        reason: String,
    },
}

/// Reads a 32-byte MAVLink 2 signing key from `path`.
pub fn load_signing_key(path: &Path) -> Result<[u8; 32], LinkError> {
    let bytes = std::fs::read(path).map_err(|e| LinkError::SigningKey { path: path.into(), reason: e.to_string() })?;
    bytes.as_slice().try_into().map_err(|_| LinkError::SigningKey {
        path: path.into(),
        reason: format!("{} bytes, a MAVLink 2 signing key has exactly 32", bytes.len()),
    })
}

/// Counters of the driver's I/O.
#[derive(Debug, Default)]
struct Counters {
    sent: AtomicU64,
    send_errors: AtomicU64,
    read_errors: AtomicU64,
}

struct Shared {
    core: Mutex<LinkCore>,
    stop: AtomicBool,
    closed: Mutex<Option<String>>,
    t0: Instant,
    counters: Counters,
}

impl Shared {
    fn now_s(&self) -> f64 {
        self.t0.elapsed().as_secs_f64()
    }

    fn core(&self) -> MutexGuard<'_, LinkCore> {
        self.core.lock().unwrap_or_else(|e| e.into_inner())
    }
}

/// The I/O counters of a [`Vehicle`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct IoStats {
    /// Messages sent.
    pub sent: u64,
    /// Sends that failed (UDP with no peer yet, a full serial buffer, ...).
    pub send_errors: u64,
    /// Reads that returned an error other than a timeout (bad CRC, unknown message, ...).
    pub read_errors: u64,
}

/// A live link to an ArduSub vehicle (see the module docs).
pub struct Vehicle {
    shared: Arc<Shared>,
    url: String,
    threads: Vec<JoinHandle<()>>,
}

impl std::fmt::Debug for Vehicle {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Vehicle").field("url", &self.url).finish_non_exhaustive()
    }
}

fn is_timeout(e: &MessageReadError) -> bool {
    matches!(e, MessageReadError::Io(io) if matches!(io.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut | ErrorKind::Interrupted))
}

fn is_fatal(e: &MessageReadError) -> bool {
    matches!(e, MessageReadError::Io(io) if matches!(io.kind(), ErrorKind::UnexpectedEof | ErrorKind::BrokenPipe | ErrorKind::NotConnected))
}

impl Vehicle {
    /// Opens `url` (see [`LinkUrl`]), starts the reader and ticker, and waits for the vehicle's
    /// first heartbeat.
    pub fn connect(url: &str, cfg: VehicleConfig) -> Result<Vehicle, LinkError> {
        let v = Self::open(url, cfg.clone())?;
        let wait_s = cfg.connect_timeout_s.unwrap_or(10.0);
        let t0 = Instant::now();
        while v.shared.core().vehicle().is_none() {
            if let Some(reason) = v.closed_reason() {
                return Err(LinkError::Closed { url: v.url.clone(), reason });
            }
            if t0.elapsed().as_secs_f64() > wait_s {
                return Err(LinkError::NoHeartbeat { url: v.url.clone(), waited_s: wait_s });
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        Ok(v)
    }

    /// Like [`Vehicle::connect`] but returns at once, without waiting for a heartbeat.
    pub fn open(url: &str, cfg: VehicleConfig) -> Result<Vehicle, LinkError> {
        let parsed: LinkUrl = url.parse()?;
        let mut conn: Connection = parsed.open(Duration::from_millis(READ_TIMEOUT_MS))?;
        conn.set_protocol_version(MavlinkVersion::V2);
        // pymavlink, MAVProxy and older companions start in MAVLink 1.
        conn.set_allow_recv_any_version(true);
        if let Some(path) = &cfg.signing_key_file {
            let key = load_signing_key(path)?;
            conn.setup_signing(Some(mavlink::SigningConfig::new(key, 0, true, false)));
        }
        let conn = Arc::new(conn);
        let shared = Arc::new(Shared {
            core: Mutex::new(LinkCore::new(cfg.link.clone())),
            stop: AtomicBool::new(false),
            closed: Mutex::new(None),
            t0: Instant::now(),
            counters: Counters::default(),
        });
        // rust-mavlink's serial `recv` retries every error inside itself (a read timeout, or EIO
        // from an unplugged USB device, in a busy loop); `try_recv` reads once, so the serial
        // reader returns every 20 ms and sees the stop flag. UDP and TCP use `recv`, which
        // returns on the socket's read timeout (`try_recv` would make their sockets non-blocking).
        let serial = matches!(parsed, LinkUrl::Serial { .. });
        let reader = {
            let (shared, conn) = (shared.clone(), conn.clone());
            std::thread::Builder::new().name("mavlink-reader".into()).spawn(move || {
                let mut io_errors_in_a_row = 0u32;
                while !shared.stop.load(Ordering::Relaxed) {
                    let res = if serial { conn.try_recv() } else { conn.recv() };
                    match res {
                        Ok((header, msg)) => {
                            io_errors_in_a_row = 0;
                            let now = shared.now_s();
                            shared.core().handle(now, &header, &msg);
                        }
                        Err(e) if is_timeout(&e) => {}
                        Err(e) if is_fatal(&e) || (serial && io_errors_in_a_row >= SERIAL_MAX_IO_ERRORS) => {
                            *shared.closed.lock().unwrap_or_else(|p| p.into_inner()) = Some(e.to_string());
                            break;
                        }
                        Err(e) => {
                            shared.counters.read_errors.fetch_add(1, Ordering::Relaxed);
                            if let MessageReadError::Io(_) = e {
                                // e.g. ECONNREFUSED on a UDP socket whose peer is not up yet, EIO
                                // from a serial device that went away.
                                io_errors_in_a_row += 1;
                                std::thread::sleep(Duration::from_millis(10));
                            }
                        }
                    }
                }
            })
        };
        let ticker = {
            let (shared, conn) = (shared.clone(), conn);
            std::thread::Builder::new().name("mavlink-ticker".into()).spawn(move || {
                while !shared.stop.load(Ordering::Relaxed) {
                    let (header, out) = {
                        let mut core = shared.core();
                        let now = shared.now_s();
                        (core.header(), core.poll(now))
                    };
                    for m in &out {
                        match conn.send(&header, m) {
                            Ok(_) => shared.counters.sent.fetch_add(1, Ordering::Relaxed),
                            Err(_) => shared.counters.send_errors.fetch_add(1, Ordering::Relaxed),
                        };
                    }
                    std::thread::sleep(Duration::from_millis(TICK_MS));
                }
            })
        };
        let threads = [reader, ticker]
            .into_iter()
            .collect::<Result<Vec<_>, _>>()
            .map_err(|e| LinkError::Closed { url: url.to_string(), reason: format!("cannot spawn a thread: {e}") })?;
        Ok(Vehicle { shared, url: parsed.to_string(), threads })
    }

    /// The connection string, normalised.
    pub fn url(&self) -> &str {
        &self.url
    }

    /// Seconds since the link was opened (the time base of telemetry and events).
    pub fn now_s(&self) -> f64 {
        self.shared.now_s()
    }

    /// Why the reader stopped, if it did.
    pub fn closed_reason(&self) -> Option<String> {
        self.shared.closed.lock().unwrap_or_else(|p| p.into_inner()).clone()
    }

    /// The latest telemetry.
    pub fn telemetry(&self) -> Telemetry {
        *self.shared.core().telemetry()
    }

    /// I/O counters.
    pub fn io_stats(&self) -> IoStats {
        let c = &self.shared.counters;
        IoStats {
            sent: c.sent.load(Ordering::Relaxed),
            send_errors: c.send_errors.load(Ordering::Relaxed),
            read_errors: c.read_errors.load(Ordering::Relaxed),
        }
    }

    /// Sets the MANUAL_CONTROL setpoint re-sent at 20 Hz.
    pub fn set_manual(&self, manual: ManualControl, buttons: u16) {
        self.shared.core().set_manual(manual, buttons);
    }

    /// Queues a command without waiting.
    pub fn request(&self, command: Command) -> CommandId {
        self.shared.core().request(command)
    }

    /// Queues the lights on or off (DO_SET_SERVO on the configured `light_outputs` with
    /// `lights_on_pwm_us` / `lights_off_pwm_us`) without waiting; [`Vehicle::set_lights`]
    /// waits for the acknowledgements.
    pub fn request_lights(&self, on: bool) -> [CommandId; 2] {
        self.shared.core().request_lights(on)
    }

    /// How a queued command ended, or None while pending.
    pub fn outcome(&self, id: CommandId) -> Option<CommandOutcome> {
        self.shared.core().outcome(id)
    }

    fn wait_ids(&self, ids: &[(CommandId, Command)]) -> Result<(), LinkError> {
        let cfg = self.shared.core().config().clone();
        let per = cfg.command_tries.max(1) as f64 * cfg.command_timeout_s + 0.5;
        let deadline = Instant::now() + Duration::from_secs_f64(per * ids.len() as f64 + 1.0);
        let mut first_err = None;
        for &(id, command) in ids {
            loop {
                if let Some(outcome) = self.outcome(id) {
                    if outcome != CommandOutcome::Accepted && first_err.is_none() {
                        first_err = Some(LinkError::Command { command, outcome });
                    }
                    break;
                }
                if let Some(reason) = self.closed_reason() {
                    return Err(LinkError::Closed { url: self.url.clone(), reason });
                }
                if Instant::now() > deadline {
                    return Err(LinkError::Command {
                        command,
                        outcome: CommandOutcome::NoAck { tries: cfg.command_tries },
                    });
                }
                std::thread::sleep(Duration::from_millis(2));
            }
        }
        first_err.map_or(Ok(()), Err)
    }

    /// Sends a command and waits for its outcome; anything but ACCEPTED is an error.
    pub fn command(&self, command: Command) -> Result<(), LinkError> {
        let id = self.request(command);
        self.wait_ids(&[(id, command)])
    }

    /// Arms (MAV_CMD_COMPONENT_ARM_DISARM, param1 = 1) and waits for the ack.
    pub fn arm(&self) -> Result<(), LinkError> {
        self.command(Command::Arm(true))
    }

    /// Disarms and waits for the ack.
    pub fn disarm(&self) -> Result<(), LinkError> {
        self.command(Command::Arm(false))
    }

    /// Changes the mode (MAV_CMD_DO_SET_MODE) and waits for the ack.
    pub fn set_mode(&self, mode: SubMode) -> Result<(), LinkError> {
        self.command(Command::SetMode(mode))
    }

    /// Changes the mode by ArduSub name (`"ALT_HOLD"`, `"manual"`), see [`SubMode::from_name`].
    pub fn set_mode_by_name(&self, name: &str) -> Result<(), LinkError> {
        let mode: SubMode = name.parse()?;
        self.set_mode(mode)
    }

    /// Lights on (1900 us) or off (1100 us) on both light outputs; waits for both acks.
    pub fn set_lights(&self, on: bool) -> Result<(), LinkError> {
        let (ids, cmds) = {
            let mut core = self.shared.core();
            let ids = core.request_lights(on);
            let pwm_us = if on { core.config().lights_on_pwm_us } else { core.config().lights_off_pwm_us };
            let [a, b] = core.config().light_outputs;
            (ids, [Command::SetServo { output: a, pwm_us }, Command::SetServo { output: b, pwm_us }])
        };
        self.wait_ids(&[(ids[0], cmds[0]), (ids[1], cmds[1])])
    }

    /// Events since the last call.
    pub fn take_events(&self) -> Vec<LinkEvent> {
        self.shared.core().take_events()
    }

    /// Waits up to `timeout` for an event that `pred` accepts; the events looked at before it
    /// are dropped, the ones after it stay buffered.
    pub fn wait_event(&self, timeout: Duration, mut pred: impl FnMut(&LinkEvent) -> bool) -> Option<LinkEvent> {
        let deadline = Instant::now() + timeout;
        loop {
            {
                let mut core = self.shared.core();
                let events = core.take_events();
                if let Some(i) = events.iter().position(&mut pred) {
                    let found = events[i].clone();
                    // Put back what came after.
                    let rest = events[i + 1..].to_vec();
                    drop(core);
                    self.shared.core().requeue_events(rest);
                    return Some(found);
                }
            }
            if Instant::now() > deadline {
                return None;
            }
            std::thread::sleep(Duration::from_millis(2));
        }
    }

    /// The authors' shutdown: lights off, sticks neutral, disarm (see
    /// [`LinkCore::begin_shutdown`]), each acknowledged or tried `command_tries` times; then a
    /// few more neutral MANUAL_CONTROL periods and the threads stop. Returns the first command
    /// that failed, after trying them all.
    pub fn shutdown(mut self) -> Result<(), LinkError> {
        let (ids, cmds) = {
            let mut core = self.shared.core();
            let now = self.shared.now_s();
            let ids = core.begin_shutdown(now);
            let cfg = core.config().clone();
            let [a, b] = cfg.light_outputs;
            let off = cfg.lights_off_pwm_us;
            (
                ids,
                [
                    Command::SetServo { output: a, pwm_us: off },
                    Command::SetServo { output: b, pwm_us: off },
                    Command::Arm(false),
                ],
            )
        };
        let pairs: Vec<(CommandId, Command)> = ids.into_iter().zip(cmds).collect();
        let res = self.wait_ids(&pairs);
        let period = self.shared.core().config().manual_period_s;
        std::thread::sleep(Duration::from_secs_f64((2.0 * period).clamp(0.0, 1.0)));
        self.stop();
        res
    }

    fn stop(&mut self) {
        self.shared.stop.store(true, Ordering::Relaxed);
        // Both threads return within one read timeout (20 ms; TCP 100 ms) or one tick.
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}

impl Drop for Vehicle {
    fn drop(&mut self) {
        self.stop();
    }
}
