//! [`Ping1dEmulator`]: a Ping1D as the digital twin presents it to drivers.
//!
//! A pure state machine: [`Ping1dEmulator::handle_frame`] takes one received frame and returns
//! the frames to send back; [`Ping1dEmulator::stream_due`] takes the caller's time and returns
//! the next streamed `distance` when one is due. Readings come from a caller-supplied
//! [`RangeSource`] (the twin's ray cast, a recorded log, a fixed sequence); one reading is drawn
//! per `distance` / `distance_simple` sent, and the ping number counts them.
//!
//! Answers: `general_request` (and brping's legacy empty-payload requests) for
//! `protocol_version` (5), `device_information` (4), `general_info` (1210), `distance_simple`
//! (1211) and `distance` (1212); `set_ping_interval` (1004) and `continuous_start`/`stop`
//! (1400/1401, for 1211 or 1212) are applied and acked. Everything else gets a `nack` naming why.
//!
//! Known limitations (intentional): no `profile` (1300) waveform, no range/gain/speed-of-sound
//! settings; the scan window and gain reported are the configured constants. Every frame is
//! answered whatever its destination id (one device per link, as on CavePI's serial port).

use crate::frame::Frame;
use crate::message::{ids, Distance, GeneralInfo, Message, ProtocolVersion};

/// Where the emulator's readings come from: each call is one ping.
pub trait RangeSource {
    /// The next reading: (distance, mm; confidence, % 0..=100).
    fn next_reading(&mut self) -> (u32, u8);
}

impl<F: FnMut() -> (u32, u8)> RangeSource for F {
    fn next_reading(&mut self) -> (u32, u8) {
        self()
    }
}

/// A fixed sequence of readings, served in order; the last one repeats once it runs out
/// (an empty sequence serves (0 mm, 0 %)).
#[derive(Debug, Clone, Default)]
pub struct SequenceSource {
    readings: Vec<(u32, u8)>,
    next: usize,
}

impl SequenceSource {
    /// Serves `readings` in order.
    pub fn new(readings: Vec<(u32, u8)>) -> Self {
        Self { readings, next: 0 }
    }

    /// How many readings have been served.
    pub fn served(&self) -> usize {
        self.next
    }
}

impl RangeSource for SequenceSource {
    fn next_reading(&mut self) -> (u32, u8) {
        let r = self.readings.get(self.next).or(self.readings.last()).copied().unwrap_or((0, 0));
        self.next += 1;
        r
    }
}

/// What the emulated device reports about itself. Each field names its default.
#[derive(Debug, Clone, PartialEq)]
pub struct EmulatorConfig {
    /// Device id used as the source of every reply; default 0.
    pub device_id: u8,
    /// ping-protocol version; default 1.0.0.
    pub protocol_version: ProtocolVersion,
    /// Firmware version (major, minor); default (3, 29).
    pub firmware_version: (u16, u16),
    /// Supply voltage reported, mV; default 5000.
    pub voltage_5_mv: u16,
    /// Interval between streamed pings, ms; default 100 = the Ping2's 10 Hz, facts section 2.
    pub ping_interval_ms: u16,
    /// Gain index reported; default 0.
    pub gain_setting: u8,
    /// Pulse length reported, us; default 100.
    pub transmit_duration_us: u16,
    /// Scan window start, mm; default 300 = the twin's 0.3 m minimum range.
    pub scan_start_mm: u32,
    /// Scan window length, mm; default 100000 = 100 m.
    pub scan_length_mm: u32,
}

impl Default for EmulatorConfig {
    fn default() -> Self {
        Self {
            device_id: 0,
            protocol_version: ProtocolVersion { major: 1, minor: 0, patch: 0 },
            firmware_version: (3, 29),
            voltage_5_mv: 5000,
            ping_interval_ms: 100,
            gain_setting: 0,
            transmit_duration_us: 100,
            scan_start_mm: 300,
            scan_length_mm: 100_000,
        }
    }
}

/// The emulated Ping1D.
#[derive(Debug, Clone)]
pub struct Ping1dEmulator {
    cfg: EmulatorConfig,
    ping_number: u32,
    /// (message id streamed, destination device id) while continuous mode is on.
    streaming: Option<(u16, u8)>,
    last_stream_ms: Option<u64>,
}

impl Ping1dEmulator {
    /// A device described by `cfg`, not streaming.
    pub fn new(cfg: EmulatorConfig) -> Self {
        Self { cfg, ping_number: 0, streaming: None, last_stream_ms: None }
    }

    /// The current configuration (ping interval updated by `set_ping_interval`).
    pub fn config(&self) -> &EmulatorConfig {
        &self.cfg
    }

    /// Pings sent so far.
    pub fn ping_number(&self) -> u32 {
        self.ping_number
    }

    /// The id being streamed, if continuous mode is on.
    pub fn streaming(&self) -> Option<u16> {
        self.streaming.map(|(id, _)| id)
    }

    /// Answers one received frame; returns the replies in order.
    pub fn handle_frame(&mut self, frame: &Frame, source: &mut dyn RangeSource) -> Vec<Frame> {
        let peer = frame.src_device_id;
        let me = self.cfg.device_id;
        let reply = |m: Message| m.to_frame(me, peer);
        let msg = match Message::from_frame(frame) {
            Ok(m) => m,
            Err(e) => return vec![reply(nack(frame.message_id, &e.to_string()))],
        };
        let out = match msg {
            Message::GeneralRequest { requested_id } | Message::LegacyRequest { requested_id } => {
                self.answer(requested_id, source)
            }
            Message::SetPingInterval { ping_interval_ms } => {
                self.cfg.ping_interval_ms = ping_interval_ms;
                Message::Ack { acked_id: ids::SET_PING_INTERVAL }
            }
            Message::ContinuousStart { id } if id == ids::DISTANCE || id == ids::DISTANCE_SIMPLE => {
                self.streaming = Some((id, peer));
                self.last_stream_ms = None;
                Message::Ack { acked_id: ids::CONTINUOUS_START }
            }
            Message::ContinuousStart { id } => nack(ids::CONTINUOUS_START, &format!("cannot stream id {id}")),
            Message::ContinuousStop { .. } => {
                self.streaming = None;
                Message::Ack { acked_id: ids::CONTINUOUS_STOP }
            }
            other => nack(other.message_id(), "not supported by the emulator"),
        };
        vec![reply(out)]
    }

    /// The next streamed message if continuous mode is on and one is due at `now_ms` (the
    /// caller's monotonic clock, ms): the first at once, then one every `ping_interval_ms`.
    pub fn stream_due(&mut self, now_ms: u64, source: &mut dyn RangeSource) -> Option<Frame> {
        let (id, peer) = self.streaming?;
        if let Some(last) = self.last_stream_ms {
            if now_ms < last.saturating_add(u64::from(self.cfg.ping_interval_ms)) {
                return None;
            }
        }
        self.last_stream_ms = Some(now_ms);
        Some(self.answer(id, source).to_frame(self.cfg.device_id, peer))
    }

    /// The message answering a request for `id`.
    fn answer(&mut self, id: u16, source: &mut dyn RangeSource) -> Message {
        match id {
            ids::PROTOCOL_VERSION => Message::ProtocolVersion(self.cfg.protocol_version),
            ids::DEVICE_INFORMATION => {
                let (maj, min) = self.cfg.firmware_version;
                let p = vec![1, 1, u8::try_from(maj).unwrap_or(u8::MAX), u8::try_from(min).unwrap_or(u8::MAX), 0, 0];
                Message::Unknown { message_id: ids::DEVICE_INFORMATION, payload: p }
            }
            ids::GENERAL_INFO => Message::GeneralInfo(GeneralInfo {
                firmware_version_major: self.cfg.firmware_version.0,
                firmware_version_minor: self.cfg.firmware_version.1,
                voltage_5_mv: self.cfg.voltage_5_mv,
                ping_interval_ms: self.cfg.ping_interval_ms,
                gain_setting: self.cfg.gain_setting,
                mode_auto: 1,
            }),
            ids::DISTANCE_SIMPLE => {
                let (distance_mm, confidence_pct) = self.ping(source);
                Message::DistanceSimple { distance_mm, confidence_pct }
            }
            ids::DISTANCE => {
                let (distance_mm, confidence_pct) = self.ping(source);
                Message::Distance(Distance {
                    distance_mm,
                    confidence_pct: u16::from(confidence_pct),
                    transmit_duration_us: self.cfg.transmit_duration_us,
                    ping_number: self.ping_number,
                    scan_start_mm: self.cfg.scan_start_mm,
                    scan_length_mm: self.cfg.scan_length_mm,
                    gain_setting: u32::from(self.cfg.gain_setting),
                })
            }
            other => nack(other, "not emulated"),
        }
    }

    fn ping(&mut self, source: &mut dyn RangeSource) -> (u32, u8) {
        self.ping_number = self.ping_number.wrapping_add(1);
        let (d, c) = source.next_reading();
        (d, c.min(100))
    }
}

fn nack(nacked_id: u16, why: &str) -> Message {
    Message::Nack { nacked_id, message: why.to_string() }
}
