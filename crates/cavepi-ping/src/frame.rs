//! ping-protocol framing: encode, decode one frame, and decode a byte stream.
//!
//! ```text
//! offset  0    1    2..3         4..5        6      7      8..8+n   8+n..10+n
//!        'B'  'R'  payload_len  message_id  src_id dst_id payload  checksum
//!                  u16 LE       u16 LE      u8     u8     n bytes  u16 LE
//! ```
//! The checksum is the wrapping u16 sum of every byte before it, start bytes included.
//!
//! [`StreamDecoder`] takes arbitrary chunks (a serial port delivers frames in pieces and glued
//! together). It skips bytes until the next `'B' 'R'`; a frame whose checksum fails, or whose
//! length exceeds the limit, is reported as an error carrying its stream byte offset, and the
//! search restarts at the byte after that frame's `'B'`, so a real frame hidden behind a spurious
//! start is still found.
//!
//! Known limitations (intentional): the checksum is a plain sum, so two swapped bytes pass;
//! that is the protocol's choice, not ours. The decoder reports garbage only as a count.

use thiserror::Error;

/// The two start bytes, `'B' 'R'`.
pub const START: [u8; 2] = *b"BR";
/// Bytes before the payload: start (2), length (2), id (2), source (1), destination (1).
pub const HEADER_LEN: usize = 8;
/// Bytes of the trailing checksum.
pub const CHECKSUM_LEN: usize = 2;
/// [`StreamDecoder`]'s default payload limit, bytes. A Ping1D profile is 26 + 200 bytes; a
/// corrupted length field larger than this is rejected at once instead of stalling the stream.
pub const DEFAULT_MAX_PAYLOAD_LEN: usize = 4096;

/// The wrapping u16 sum of `bytes`: the ping-protocol checksum of a frame's first bytes.
pub fn checksum(bytes: &[u8]) -> u16 {
    bytes.iter().fold(0u16, |acc, &b| acc.wrapping_add(u16::from(b)))
}

/// Errors of framing.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum FrameError {
    /// The checksum at the end of a frame does not match the sum of its bytes.
    #[error("bad checksum in frame (id {message_id}) starting at byte offset {offset}: computed {computed:#06x}, received {received:#06x}")]
    BadChecksum {
        /// Stream byte offset of the frame's `'B'`.
        offset: u64,
        /// The frame's message id (from its possibly corrupt header).
        message_id: u16,
        /// Sum of the frame's bytes.
        computed: u16,
        /// Checksum the frame carried.
        received: u16,
    },
    /// A header announced a payload longer than the decoder accepts.
    #[error("payload length {len} at byte offset {offset} exceeds the limit of {max} bytes")]
    PayloadTooLong {
        /// Stream byte offset of the frame's `'B'` (0 when encoding).
        offset: u64,
        /// Announced (or, when encoding, actual) payload length, bytes.
        len: usize,
        /// The limit, bytes.
        max: usize,
    },
    /// The buffer does not start with `'B' 'R'`.
    #[error("no start bytes 'B' 'R' at byte offset {offset}")]
    BadStart {
        /// Offset of the first byte that should have been a start byte.
        offset: u64,
    },
    /// The buffer ends before the frame does.
    #[error("truncated frame: {needed} bytes needed, {have} present")]
    Truncated {
        /// Bytes the frame needs (as far as known).
        needed: usize,
        /// Bytes present.
        have: usize,
    },
}

/// One ping-protocol frame: header fields and the raw payload.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct Frame {
    /// Message id (e.g. 1212 `distance`).
    pub message_id: u16,
    /// Device id of the sender.
    pub src_device_id: u8,
    /// Device id of the intended recipient.
    pub dst_device_id: u8,
    /// The payload, at most 65535 bytes.
    pub payload: Vec<u8>,
}

impl Frame {
    /// A frame from device 0 to device 0.
    pub fn new(message_id: u16, payload: Vec<u8>) -> Self {
        Self { message_id, src_device_id: 0, dst_device_id: 0, payload }
    }

    /// Total encoded length, bytes.
    pub fn encoded_len(&self) -> usize {
        HEADER_LEN + self.payload.len() + CHECKSUM_LEN
    }

    /// Appends the encoded frame to `out`.
    pub fn encode_into(&self, out: &mut Vec<u8>) -> Result<(), FrameError> {
        let len = u16::try_from(self.payload.len()).map_err(|_| FrameError::PayloadTooLong {
            offset: 0,
            len: self.payload.len(),
            max: usize::from(u16::MAX),
        })?;
        let start = out.len();
        out.extend_from_slice(&START);
        out.extend_from_slice(&len.to_le_bytes());
        out.extend_from_slice(&self.message_id.to_le_bytes());
        out.push(self.src_device_id);
        out.push(self.dst_device_id);
        out.extend_from_slice(&self.payload);
        let sum = checksum(&out[start..]);
        out.extend_from_slice(&sum.to_le_bytes());
        Ok(())
    }

    /// The encoded frame.
    pub fn encode(&self) -> Result<Vec<u8>, FrameError> {
        let mut out = Vec::with_capacity(self.encoded_len());
        self.encode_into(&mut out)?;
        Ok(out)
    }

    /// Decodes the frame at the start of `bytes` (a datagram); returns it and its length.
    /// Trailing bytes are left to the caller. Offsets in errors are relative to `bytes`.
    pub fn decode(bytes: &[u8]) -> Result<(Frame, usize), FrameError> {
        match try_frame_at(bytes, 0, usize::from(u16::MAX)) {
            Attempt::Frame(f, n) => Ok((f, n)),
            Attempt::Error(e) => Err(e),
            Attempt::NeedMore(needed) => Err(FrameError::Truncated { needed, have: bytes.len() }),
            Attempt::NotStart => Err(FrameError::BadStart { offset: 0 }),
        }
    }
}

/// What [`try_frame_at`] found at the start of a buffer.
enum Attempt {
    Frame(Frame, usize),
    Error(FrameError),
    NeedMore(usize),
    NotStart,
}

/// Tries to read one frame at the start of `buf`; `offset` is `buf[0]`'s stream offset.
fn try_frame_at(buf: &[u8], offset: u64, max_payload: usize) -> Attempt {
    if buf.len() < 2 {
        return match buf.first() {
            Some(&b) if b != START[0] => Attempt::NotStart,
            _ => Attempt::NeedMore(2),
        };
    }
    if buf[..2] != START {
        return Attempt::NotStart;
    }
    if buf.len() < HEADER_LEN {
        return Attempt::NeedMore(HEADER_LEN);
    }
    let len = usize::from(u16::from_le_bytes([buf[2], buf[3]]));
    let message_id = u16::from_le_bytes([buf[4], buf[5]]);
    if len > max_payload {
        return Attempt::Error(FrameError::PayloadTooLong { offset, len, max: max_payload });
    }
    let total = HEADER_LEN + len + CHECKSUM_LEN;
    if buf.len() < total {
        return Attempt::NeedMore(total);
    }
    let body = &buf[..HEADER_LEN + len];
    let computed = checksum(body);
    let received = u16::from_le_bytes([buf[total - 2], buf[total - 1]]);
    if computed != received {
        return Attempt::Error(FrameError::BadChecksum { offset, message_id, computed, received });
    }
    let frame = Frame {
        message_id,
        src_device_id: buf[6],
        dst_device_id: buf[7],
        payload: buf[HEADER_LEN..HEADER_LEN + len].to_vec(),
    };
    Attempt::Frame(frame, total)
}

/// Counters of a [`StreamDecoder`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct DecoderStats {
    /// Frames decoded.
    pub frames: u64,
    /// Frames rejected for a bad checksum.
    pub bad_checksums: u64,
    /// Headers rejected for an over-long payload length.
    pub too_long: u64,
    /// Bytes skipped while looking for `'B' 'R'` (including the `'B'` of rejected frames).
    pub skipped_bytes: u64,
}

/// Decodes frames from a byte stream delivered in arbitrary chunks.
///
/// Push bytes with [`push`](Self::push), then call [`next_frame`](Self::next_frame) until it
/// returns `None`. The buffer never holds more than one maximal frame plus the last chunk.
#[derive(Debug, Clone)]
pub struct StreamDecoder {
    buf: Vec<u8>,
    /// Stream offset of `buf[0]`.
    base_offset: u64,
    max_payload_len: usize,
    stats: DecoderStats,
}

impl Default for StreamDecoder {
    fn default() -> Self {
        Self::new()
    }
}

impl StreamDecoder {
    /// A decoder with the [`DEFAULT_MAX_PAYLOAD_LEN`] limit.
    pub fn new() -> Self {
        Self::with_max_payload_len(DEFAULT_MAX_PAYLOAD_LEN)
    }

    /// A decoder that rejects headers announcing more than `max` payload bytes.
    pub fn with_max_payload_len(max: usize) -> Self {
        Self { buf: Vec::new(), base_offset: 0, max_payload_len: max, stats: DecoderStats::default() }
    }

    /// Appends received bytes.
    pub fn push(&mut self, chunk: &[u8]) {
        self.buf.extend_from_slice(chunk);
    }

    /// The next complete frame, an error for a rejected one, or `None` when more bytes are needed.
    pub fn next_frame(&mut self) -> Option<Result<Frame, FrameError>> {
        loop {
            // skip to the next 'B' (a trailing 'B' may start a frame: keep it)
            let skip = self.buf.iter().position(|&b| b == START[0]).unwrap_or(self.buf.len());
            self.consume(skip, true);
            if self.buf.is_empty() {
                return None;
            }
            match try_frame_at(&self.buf, self.base_offset, self.max_payload_len) {
                Attempt::Frame(frame, n) => {
                    self.consume(n, false);
                    self.stats.frames += 1;
                    return Some(Ok(frame));
                }
                Attempt::Error(e) => {
                    match e {
                        FrameError::BadChecksum { .. } => self.stats.bad_checksums += 1,
                        _ => self.stats.too_long += 1,
                    }
                    self.consume(1, true);
                    return Some(Err(e));
                }
                Attempt::NeedMore(_) => return None,
                Attempt::NotStart => self.consume(1, true),
            }
        }
    }

    /// Drops `n` bytes from the front, counting them as skipped when `skipped`.
    fn consume(&mut self, n: usize, skipped: bool) {
        if n == 0 {
            return;
        }
        self.buf.drain(..n);
        self.base_offset += n as u64;
        if skipped {
            self.stats.skipped_bytes += n as u64;
        }
    }

    /// Stream offset of the first byte not yet consumed (bytes pushed so far minus buffered).
    pub fn stream_offset(&self) -> u64 {
        self.base_offset
    }

    /// Bytes held waiting for the rest of a frame.
    pub fn buffered_len(&self) -> usize {
        self.buf.len()
    }

    /// Counters since construction.
    pub fn stats(&self) -> DecoderStats {
        self.stats
    }
}
