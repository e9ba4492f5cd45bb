//! cavepi-ping: the Blue Robotics Ping2 (Ping1D) echosounder, both sides of the wire.
//!
//! * [`frame`]: ping-protocol framing: `'B' 'R'`, u16 payload length, u16 message id, u8 source,
//!   u8 destination, payload, u16 checksum (sum of all preceding bytes), little-endian; a
//!   one-shot decoder for datagrams and a [`StreamDecoder`] for byte streams that
//!   resynchronises after garbage and names the byte offset of every bad frame.
//! * [`message`]: typed payloads of the messages CavePI uses ([`Message`]), with an
//!   unknown-id passthrough. Field order and types follow Blue Robotics' ping-protocol
//!   definitions (`ping1d.json`, `common.json`) and agree with brping 0.2.5's `definitions.py`.
//! * [`emulator`]: [`Ping1dEmulator`], the twin's side (as ArduSub SITL is for MAVLink): a pure
//!   state machine that answers requests and streams `distance` from a caller's [`RangeSource`].
//! * [`serve`]: blocking shells that put the emulator on a UDP socket ([`serve_udp`],
//!   [`UdpEmulator`]) or on any `Read + Write` stream ([`serve_stream`]).
//! * [`client`]: [`PingClient`], the vehicle's side, over UDP or any `Read + Write` (a serial
//!   port opened as a file), with timeouts reported as [`ClientError::Timeout`].
//! * [`gate`]: [`ConfidenceGate`], the autopilot's rule: readings below 90 % confidence are
//!   ignored and the previous good one is kept.
//!
//! The codec, messages, emulator and gate never read a clock, spawn a thread or touch a socket;
//! only [`serve`] and [`client`] do I/O and use `std::time::Instant` for their deadlines.
//!
//! # Why not Blue Robotics' `bluerobotics-ping` crate
//! The design asked for Blue Robotics' own Rust crate if its byte-level codec is usable without
//! tokio. It was tried (0.3.6): its `decoder::Decoder::parse_byte` does run without a tokio
//! runtime, but it is not practical here:
//! * its generated payload deserialisers index slices and `expect("Wrong slice length")`, so a
//!   frame with a valid checksum and a short payload panics the process (we must not panic on
//!   garbage);
//! * its decoder drops every byte of a frame whose checksum fails instead of rescanning from the
//!   byte after its `'B'`, so a spurious `B R` in noise with a large length field swallows the
//!   real frames behind it; it reports no byte offsets and has no length limit;
//! * it depends unconditionally on tokio ("full"), tokio-serial, futures and clap (about 75 s of
//!   extra build on our 2-core machines), and builds fail with `default-features = false`.
//!
//! The framing is small (`frame.rs` is under 300 lines with its docs), so this crate carries its own codec and is
//! checked instead against Blue Robotics' Python client brping (`tests/brping_peer.rs`).
//!
//! # Known limitations (intentional)
//! * Only the Ping1D messages CavePI needs are typed; others pass through as
//!   [`Message::Unknown`]. The emulator answers `profile` (1300) with a NACK.
//! * Serial: [`PingClient::open_serial`] opens the tty as a file and does not set the baud rate
//!   or raw mode (no termios here). Configure the port first, e.g.
//!   `stty -F /dev/ttyUSB0 115200 raw -echo min 0 time 1`; with `min 0 time 1` a read returns
//!   after 0.1 s without data and the client's timeouts work; with a blocking tty they cannot.
//! * The UDP emulator decodes each datagram on its own (brping and [`PingClient`] send one frame
//!   per datagram) and streams to the last peer that sent `continuous_start`.
#![deny(missing_docs)]

pub mod client;
pub mod emulator;
pub mod frame;
pub mod gate;
pub mod message;
pub mod serve;

pub use client::{ClientError, PingClient, StreamTransport, Transport, UdpTransport};
pub use emulator::{EmulatorConfig, Ping1dEmulator, RangeSource, SequenceSource};
pub use frame::{checksum, DecoderStats, Frame, FrameError, StreamDecoder};
pub use gate::{ConfidenceGate, GateOutcome, DEFAULT_MIN_CONFIDENCE_PCT};
pub use message::{ids, Distance, GeneralInfo, Message, MessageError, Profile, ProtocolVersion};
pub use serve::{serve_stream, serve_udp, ServeStats, UdpEmulator};

/// brping's default UDP port for a Ping device (`Ping1D.connect_udp(host, port=12345)`).
pub const DEFAULT_UDP_PORT: u16 = 12345;

/// The Ping2's serial baud rate on CavePI (`/dev/ttyUSB0`, facts section 3).
pub const SERIAL_BAUD: u32 = 115_200;
