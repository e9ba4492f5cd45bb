//! Typed payloads of the ping-protocol messages CavePI uses.
//!
//! Layouts follow Blue Robotics' ping-protocol definitions (`common.json`, `ping1d.json`),
//! little-endian, no padding:
//!
//! | id   | name              | payload                                                        |
//! |------|-------------------|----------------------------------------------------------------|
//! | 1    | ack               | u16 acked_id                                                   |
//! | 2    | nack              | u16 nacked_id, char[] nack_message (not NUL-terminated)        |
//! | 5    | protocol_version  | u8 major, u8 minor, u8 patch, u8 reserved                      |
//! | 6    | general_request   | u16 requested_id                                               |
//! | 1004 | set_ping_interval | u16 ping_interval (ms)                                         |
//! | 1210 | general_info      | u16 fw major, u16 fw minor, u16 voltage_5 (mV), u16 ping_interval (ms), u8 gain_setting, u8 mode_auto |
//! | 1211 | distance_simple   | u32 distance (mm), u8 confidence (%)                           |
//! | 1212 | distance          | u32 distance (mm), u16 confidence (%), u16 transmit_duration (us), u32 ping_number, u32 scan_start (mm), u32 scan_length (mm), u32 gain_setting |
//! | 1300 | profile           | the 24 bytes of `distance`, u16 profile_data_length, u8[] profile_data |
//! | 1400 | continuous_start  | u16 id                                                         |
//! | 1401 | continuous_stop   | u16 id                                                         |
//!
//! A frame whose id is a Ping1D "get" message (1200..=1300, or 4, 5) with an empty payload is a
//! [`Message::LegacyRequest`]: brping's `Ping1D.legacyRequest` (used by `get_distance` and
//! `initialize`) asks for a message that way instead of with `general_request`.
//!
//! Decoding checks every payload length exactly and never panics; unknown ids pass through.

use crate::frame::{Frame, FrameError};
use thiserror::Error;

/// Message ids.
pub mod ids {
    /// common: ack.
    pub const ACK: u16 = 1;
    /// common: nack.
    pub const NACK: u16 = 2;
    /// common: device_information.
    pub const DEVICE_INFORMATION: u16 = 4;
    /// common: protocol_version.
    pub const PROTOCOL_VERSION: u16 = 5;
    /// common: general_request.
    pub const GENERAL_REQUEST: u16 = 6;
    /// Ping1D: set_ping_interval.
    pub const SET_PING_INTERVAL: u16 = 1004;
    /// Ping1D: general_info.
    pub const GENERAL_INFO: u16 = 1210;
    /// Ping1D: distance_simple.
    pub const DISTANCE_SIMPLE: u16 = 1211;
    /// Ping1D: distance.
    pub const DISTANCE: u16 = 1212;
    /// Ping1D: profile.
    pub const PROFILE: u16 = 1300;
    /// Ping1D: continuous_start.
    pub const CONTINUOUS_START: u16 = 1400;
    /// Ping1D: continuous_stop.
    pub const CONTINUOUS_STOP: u16 = 1401;
}

/// Errors of payload decoding.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum MessageError {
    /// The payload length does not fit the message's layout.
    #[error("message id {message_id}: payload of {found} bytes, expected {expected}")]
    PayloadLength {
        /// Message id.
        message_id: u16,
        /// Expected length, bytes (the minimum, for variable-length messages).
        expected: usize,
        /// Length received, bytes.
        found: usize,
    },
    /// A confidence above 100 % cannot become a [`cavepi_core::messages::SonarReading`].
    #[error("confidence {0} % is out of range 0..=100")]
    ConfidenceOutOfRange(u16),
    /// Encoding produced an invalid frame.
    #[error(transparent)]
    Frame(#[from] FrameError),
}

/// `protocol_version` (5).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct ProtocolVersion {
    /// Major version.
    pub major: u8,
    /// Minor version.
    pub minor: u8,
    /// Patch version.
    pub patch: u8,
}

/// `general_info` (1210).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct GeneralInfo {
    /// Firmware major version.
    pub firmware_version_major: u16,
    /// Firmware minor version.
    pub firmware_version_minor: u16,
    /// Device supply voltage, mV.
    pub voltage_5_mv: u16,
    /// Interval between pings in continuous mode, ms.
    pub ping_interval_ms: u16,
    /// Gain index 0..=6 (0.6, 1.8, 5.5, 12.9, 30.2, 66.1, 144).
    pub gain_setting: u8,
    /// 1 when the device chooses range and gain itself.
    pub mode_auto: u8,
}

/// `distance` (1212): a range with the device parameters it was measured with.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Distance {
    /// Distance to the target, mm.
    pub distance_mm: u32,
    /// Confidence, % (0..=100; the wire type is u16).
    pub confidence_pct: u16,
    /// Acoustic pulse length, us.
    pub transmit_duration_us: u16,
    /// Pings since boot.
    pub ping_number: u32,
    /// Start of the scanned window from the transducer, mm.
    pub scan_start_mm: u32,
    /// Length of the scanned window, mm.
    pub scan_length_mm: u32,
    /// Gain index (see [`GeneralInfo::gain_setting`]).
    pub gain_setting: u32,
}

impl Distance {
    const LEN: usize = 24;

    fn write(&self, out: &mut Vec<u8>) {
        out.extend_from_slice(&self.distance_mm.to_le_bytes());
        out.extend_from_slice(&self.confidence_pct.to_le_bytes());
        out.extend_from_slice(&self.transmit_duration_us.to_le_bytes());
        out.extend_from_slice(&self.ping_number.to_le_bytes());
        out.extend_from_slice(&self.scan_start_mm.to_le_bytes());
        out.extend_from_slice(&self.scan_length_mm.to_le_bytes());
        out.extend_from_slice(&self.gain_setting.to_le_bytes());
    }

    fn read(r: &mut Reader<'_>) -> Self {
        Self {
            distance_mm: r.u32(),
            confidence_pct: r.u16(),
            transmit_duration_us: r.u16(),
            ping_number: r.u32(),
            scan_start_mm: r.u32(),
            scan_length_mm: r.u32(),
            gain_setting: r.u32(),
        }
    }

    /// The reading CavePI's autopilot consumes, stamped with the caller's time `t_s` (s).
    pub fn to_sonar_reading(&self, t_s: f64) -> Result<cavepi_core::messages::SonarReading, MessageError> {
        let confidence_pct = u8::try_from(self.confidence_pct)
            .ok()
            .filter(|&c| c <= 100)
            .ok_or(MessageError::ConfidenceOutOfRange(self.confidence_pct))?;
        Ok(cavepi_core::messages::SonarReading { t_s, distance_mm: self.distance_mm, confidence_pct })
    }
}

/// `profile` (1300): a [`Distance`] plus the echo strength along the scan window.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct Profile {
    /// The range fields.
    pub distance: Distance,
    /// Echo strength, one byte a bin from `scan_start` to `scan_start + scan_length`.
    pub profile_data: Vec<u8>,
}

/// A decoded ping-protocol message.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Message {
    /// `ack` (1).
    Ack {
        /// The id acknowledged.
        acked_id: u16,
    },
    /// `nack` (2).
    Nack {
        /// The id refused.
        nacked_id: u16,
        /// Why, ASCII (trailing NULs removed, other bytes lossily decoded).
        message: String,
    },
    /// `protocol_version` (5).
    ProtocolVersion(ProtocolVersion),
    /// `general_request` (6): ask the device to send message `requested_id`.
    GeneralRequest {
        /// The id wanted.
        requested_id: u16,
    },
    /// A pre-`general_request` request: message `requested_id` with an empty payload. Only ids
    /// 4, 5 and 1200..=1300 decode as this; an empty frame of another id is [`Message::Unknown`].
    LegacyRequest {
        /// The id wanted.
        requested_id: u16,
    },
    /// `set_ping_interval` (1004).
    SetPingInterval {
        /// Interval between pings in continuous mode, ms.
        ping_interval_ms: u16,
    },
    /// `general_info` (1210).
    GeneralInfo(GeneralInfo),
    /// `distance_simple` (1211).
    DistanceSimple {
        /// Distance to the target, mm.
        distance_mm: u32,
        /// Confidence, %.
        confidence_pct: u8,
    },
    /// `distance` (1212).
    Distance(Distance),
    /// `profile` (1300).
    Profile(Profile),
    /// `continuous_start` (1400): stream message `id`.
    ContinuousStart {
        /// The id to stream.
        id: u16,
    },
    /// `continuous_stop` (1401).
    ContinuousStop {
        /// The id to stop streaming.
        id: u16,
    },
    /// Any other id, payload untouched.
    Unknown {
        /// Message id.
        message_id: u16,
        /// Raw payload.
        payload: Vec<u8>,
    },
}

/// Whether an empty frame of this id is a legacy request.
fn is_gettable(id: u16) -> bool {
    matches!(id, ids::DEVICE_INFORMATION | ids::PROTOCOL_VERSION | 1200..=1300)
}

/// A bounds-checked little-endian reader; callers check the length first, so reads past the
/// end (which cannot happen) yield zeros rather than panicking.
struct Reader<'a> {
    buf: &'a [u8],
    pos: usize,
}

impl<'a> Reader<'a> {
    fn take<const N: usize>(&mut self) -> [u8; N] {
        let mut out = [0u8; N];
        if let Some(s) = self.buf.get(self.pos..self.pos + N) {
            out.copy_from_slice(s);
        }
        self.pos += N;
        out
    }
    fn u8(&mut self) -> u8 {
        self.take::<1>()[0]
    }
    fn u16(&mut self) -> u16 {
        u16::from_le_bytes(self.take())
    }
    fn u32(&mut self) -> u32 {
        u32::from_le_bytes(self.take())
    }
    fn rest(&self) -> &'a [u8] {
        self.buf.get(self.pos..).unwrap_or(&[])
    }
}

impl Message {
    /// The message id this value is sent with.
    pub fn message_id(&self) -> u16 {
        match self {
            Message::Ack { .. } => ids::ACK,
            Message::Nack { .. } => ids::NACK,
            Message::ProtocolVersion(_) => ids::PROTOCOL_VERSION,
            Message::GeneralRequest { .. } => ids::GENERAL_REQUEST,
            Message::LegacyRequest { requested_id } => *requested_id,
            Message::SetPingInterval { .. } => ids::SET_PING_INTERVAL,
            Message::GeneralInfo(_) => ids::GENERAL_INFO,
            Message::DistanceSimple { .. } => ids::DISTANCE_SIMPLE,
            Message::Distance(_) => ids::DISTANCE,
            Message::Profile(_) => ids::PROFILE,
            Message::ContinuousStart { .. } => ids::CONTINUOUS_START,
            Message::ContinuousStop { .. } => ids::CONTINUOUS_STOP,
            Message::Unknown { message_id, .. } => *message_id,
        }
    }

    /// The payload bytes.
    pub fn payload(&self) -> Vec<u8> {
        let mut p = Vec::new();
        match self {
            Message::Ack { acked_id } => p.extend_from_slice(&acked_id.to_le_bytes()),
            Message::Nack { nacked_id, message } => {
                p.extend_from_slice(&nacked_id.to_le_bytes());
                p.extend_from_slice(message.as_bytes());
            }
            Message::ProtocolVersion(v) => p.extend_from_slice(&[v.major, v.minor, v.patch, 0]),
            Message::GeneralRequest { requested_id } => p.extend_from_slice(&requested_id.to_le_bytes()),
            Message::LegacyRequest { .. } => {}
            Message::SetPingInterval { ping_interval_ms } => p.extend_from_slice(&ping_interval_ms.to_le_bytes()),
            Message::GeneralInfo(g) => {
                for v in [g.firmware_version_major, g.firmware_version_minor, g.voltage_5_mv, g.ping_interval_ms] {
                    p.extend_from_slice(&v.to_le_bytes());
                }
                p.extend_from_slice(&[g.gain_setting, g.mode_auto]);
            }
            Message::DistanceSimple { distance_mm, confidence_pct } => {
                p.extend_from_slice(&distance_mm.to_le_bytes());
                p.push(*confidence_pct);
            }
            Message::Distance(d) => d.write(&mut p),
            Message::Profile(pr) => {
                pr.distance.write(&mut p);
                // a profile too long for its u16 count is caught by the frame's length check
                let n = u16::try_from(pr.profile_data.len()).unwrap_or(u16::MAX);
                p.extend_from_slice(&n.to_le_bytes());
                p.extend_from_slice(&pr.profile_data);
            }
            Message::ContinuousStart { id } | Message::ContinuousStop { id } => p.extend_from_slice(&id.to_le_bytes()),
            Message::Unknown { payload, .. } => p.extend_from_slice(payload),
        }
        p
    }

    /// This message as a frame from `src` to `dst`.
    pub fn to_frame(&self, src_device_id: u8, dst_device_id: u8) -> Frame {
        Frame { message_id: self.message_id(), src_device_id, dst_device_id, payload: self.payload() }
    }

    /// This message encoded as a frame from `src` to `dst`.
    pub fn encode(&self, src_device_id: u8, dst_device_id: u8) -> Result<Vec<u8>, MessageError> {
        Ok(self.to_frame(src_device_id, dst_device_id).encode()?)
    }

    /// Decodes a frame's payload by its id.
    pub fn from_frame(frame: &Frame) -> Result<Message, MessageError> {
        let id = frame.message_id;
        let p = frame.payload.as_slice();
        if p.is_empty() && is_gettable(id) {
            return Ok(Message::LegacyRequest { requested_id: id });
        }
        let exact = |n: usize| {
            if p.len() == n {
                Ok(())
            } else {
                Err(MessageError::PayloadLength { message_id: id, expected: n, found: p.len() })
            }
        };
        let at_least = |n: usize| {
            if p.len() >= n {
                Ok(())
            } else {
                Err(MessageError::PayloadLength { message_id: id, expected: n, found: p.len() })
            }
        };
        let mut r = Reader { buf: p, pos: 0 };
        Ok(match id {
            ids::ACK => {
                exact(2)?;
                Message::Ack { acked_id: r.u16() }
            }
            ids::NACK => {
                at_least(2)?;
                let nacked_id = r.u16();
                let text = r.rest();
                let end = text.iter().rposition(|&b| b != 0).map_or(0, |i| i + 1);
                Message::Nack { nacked_id, message: String::from_utf8_lossy(&text[..end]).into_owned() }
            }
            ids::PROTOCOL_VERSION => {
                exact(4)?;
                Message::ProtocolVersion(ProtocolVersion { major: r.u8(), minor: r.u8(), patch: r.u8() })
            }
            ids::GENERAL_REQUEST => {
                exact(2)?;
                Message::GeneralRequest { requested_id: r.u16() }
            }
            ids::SET_PING_INTERVAL => {
                exact(2)?;
                Message::SetPingInterval { ping_interval_ms: r.u16() }
            }
            ids::GENERAL_INFO => {
                exact(10)?;
                Message::GeneralInfo(GeneralInfo {
                    firmware_version_major: r.u16(),
                    firmware_version_minor: r.u16(),
                    voltage_5_mv: r.u16(),
                    ping_interval_ms: r.u16(),
                    gain_setting: r.u8(),
                    mode_auto: r.u8(),
                })
            }
            ids::DISTANCE_SIMPLE => {
                exact(5)?;
                Message::DistanceSimple { distance_mm: r.u32(), confidence_pct: r.u8() }
            }
            ids::DISTANCE => {
                exact(Distance::LEN)?;
                Message::Distance(Distance::read(&mut r))
            }
            ids::PROFILE => {
                at_least(Distance::LEN + 2)?;
                let distance = Distance::read(&mut r);
                let n = usize::from(r.u16());
                exact(Distance::LEN + 2 + n)?;
                Message::Profile(Profile { distance, profile_data: r.rest().to_vec() })
            }
            ids::CONTINUOUS_START => {
                exact(2)?;
                Message::ContinuousStart { id: r.u16() }
            }
            ids::CONTINUOUS_STOP => {
                exact(2)?;
                Message::ContinuousStop { id: r.u16() }
            }
            _ => Message::Unknown { message_id: id, payload: p.to_vec() },
        })
    }
}
