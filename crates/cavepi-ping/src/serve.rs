//! Blocking shells that put a [`Ping1dEmulator`] on a socket or a byte stream.
//!
//! They run on a thread the caller spawns and return when `stop` becomes true (checked at least
//! every [`POLL_MS`] ms). Time for streaming comes from `std::time::Instant` here, never from the
//! emulator itself.
//!
//! ```no_run
//! use std::sync::{atomic::AtomicBool, Arc};
//! use cavepi_ping::{EmulatorConfig, SequenceSource, UdpEmulator};
//! let stop = Arc::new(AtomicBool::new(false));
//! let server = UdpEmulator::bind("127.0.0.1:0", EmulatorConfig::default()).unwrap();
//! let addr = server.local_addr().unwrap();
//! let flag = stop.clone();
//! let handle = std::thread::spawn(move || server.run(SequenceSource::new(vec![(1500, 95)]), &flag));
//! // ... connect a client to `addr`, then:
//! stop.store(true, std::sync::atomic::Ordering::Relaxed);
//! handle.join().unwrap().unwrap();
//! ```
//!
//! Known limitations (intentional): UDP datagrams are decoded one by one (a frame split over
//! two datagrams is dropped); the stream is sent to the last peer that sent `continuous_start`;
//! [`serve_stream`] ends at end-of-file and relies on the stream's own read timeout.

use crate::emulator::{EmulatorConfig, Ping1dEmulator, RangeSource};
use crate::frame::{Frame, StreamDecoder};
use std::io::{self, ErrorKind, Read, Write};
use std::net::{SocketAddr, ToSocketAddrs, UdpSocket};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// Longest wait between checks of the stop flag and of the stream timer, ms.
pub const POLL_MS: u64 = 5;

/// What a serve loop did before it returned.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct ServeStats {
    /// Frames received and answered.
    pub frames_in: u64,
    /// Frames sent (replies and streamed).
    pub frames_out: u64,
    /// Frames rejected by the decoder (bad checksum, over-long).
    pub bad_frames: u64,
}

/// An emulated Ping1D on a bound UDP socket.
#[derive(Debug)]
pub struct UdpEmulator {
    socket: UdpSocket,
    emulator: Ping1dEmulator,
}

impl UdpEmulator {
    /// Binds `addr` (use port 0 for an ephemeral port, [`crate::DEFAULT_UDP_PORT`] for brping's).
    pub fn bind(addr: impl ToSocketAddrs, cfg: EmulatorConfig) -> io::Result<Self> {
        let socket = UdpSocket::bind(addr)?;
        socket.set_read_timeout(Some(Duration::from_millis(POLL_MS)))?;
        Ok(Self { socket, emulator: Ping1dEmulator::new(cfg) })
    }

    /// The bound address.
    pub fn local_addr(&self) -> io::Result<SocketAddr> {
        self.socket.local_addr()
    }

    /// Serves until `stop` is set; replies go to each datagram's sender.
    pub fn run(mut self, mut source: impl RangeSource, stop: &AtomicBool) -> io::Result<ServeStats> {
        let mut stats = ServeStats::default();
        let mut stream_peer: Option<SocketAddr> = None;
        let t0 = Instant::now();
        let mut buf = vec![0u8; 65_536];
        while !stop.load(Ordering::Relaxed) {
            match self.socket.recv_from(&mut buf) {
                Ok((n, peer)) => {
                    let mut dec = StreamDecoder::new();
                    dec.push(&buf[..n]);
                    while let Some(res) = dec.next_frame() {
                        let Ok(frame) = res else {
                            stats.bad_frames += 1;
                            continue;
                        };
                        stats.frames_in += 1;
                        for reply in self.emulator.handle_frame(&frame, &mut source) {
                            send_udp(&self.socket, &reply, peer, &mut stats)?;
                        }
                        if self.emulator.streaming().is_some() {
                            stream_peer = Some(peer);
                        }
                    }
                }
                // ConnectionRefused: an ICMP "port unreachable" from a peer that went away
                Err(e) if is_idle(&e) || e.kind() == ErrorKind::ConnectionRefused => {}
                Err(e) => return Err(e),
            }
            if let Some(peer) = stream_peer {
                let now_ms = u64::try_from(t0.elapsed().as_millis()).unwrap_or(u64::MAX);
                if let Some(f) = self.emulator.stream_due(now_ms, &mut source) {
                    send_udp(&self.socket, &f, peer, &mut stats)?;
                }
            }
        }
        Ok(stats)
    }
}

fn send_udp(socket: &UdpSocket, frame: &Frame, peer: SocketAddr, stats: &mut ServeStats) -> io::Result<()> {
    let bytes = frame.encode().map_err(|e| io::Error::new(ErrorKind::InvalidData, e))?;
    match socket.send_to(&bytes, peer) {
        Ok(_) => {
            stats.frames_out += 1;
            Ok(())
        }
        Err(e) if e.kind() == ErrorKind::ConnectionRefused => Ok(()),
        Err(e) => Err(e),
    }
}

fn is_idle(e: &io::Error) -> bool {
    matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut | ErrorKind::Interrupted)
}

/// Binds `bind_addr` with the default [`EmulatorConfig`] and serves until `stop` is set.
pub fn serve_udp(bind_addr: impl ToSocketAddrs, source: impl RangeSource, stop: &AtomicBool) -> io::Result<ServeStats> {
    UdpEmulator::bind(bind_addr, EmulatorConfig::default())?.run(source, stop)
}

/// Serves an emulator on a byte stream (a pty, a socket pair) until `stop` is set or the
/// stream ends. Give the stream a short read timeout (e.g. `set_read_timeout`) so that `stop`
/// and streaming are checked; a read that blocks forever blocks this loop too.
pub fn serve_stream<S: Read + Write>(
    mut stream: S,
    cfg: EmulatorConfig,
    mut source: impl RangeSource,
    stop: &AtomicBool,
) -> io::Result<ServeStats> {
    let mut emulator = Ping1dEmulator::new(cfg);
    let mut dec = StreamDecoder::new();
    let mut stats = ServeStats::default();
    let t0 = Instant::now();
    let mut buf = [0u8; 1024];
    let mut out = Vec::new();
    while !stop.load(Ordering::Relaxed) {
        match stream.read(&mut buf) {
            Ok(0) => break,
            Ok(n) => dec.push(&buf[..n]),
            Err(e) if is_idle(&e) => {}
            Err(e) => return Err(e),
        }
        out.clear();
        while let Some(res) = dec.next_frame() {
            let Ok(frame) = res else {
                stats.bad_frames += 1;
                continue;
            };
            stats.frames_in += 1;
            for reply in emulator.handle_frame(&frame, &mut source) {
                reply.encode_into(&mut out).map_err(|e| io::Error::new(ErrorKind::InvalidData, e))?;
                stats.frames_out += 1;
            }
        }
        let now_ms = u64::try_from(t0.elapsed().as_millis()).unwrap_or(u64::MAX);
        if let Some(f) = emulator.stream_due(now_ms, &mut source) {
            f.encode_into(&mut out).map_err(|e| io::Error::new(ErrorKind::InvalidData, e))?;
            stats.frames_out += 1;
        }
        if !out.is_empty() {
            stream.write_all(&out)?;
            stream.flush()?;
        }
    }
    Ok(stats)
}
