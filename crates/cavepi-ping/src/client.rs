//! [`PingClient`]: the vehicle's side, a blocking Ping1D driver over UDP or any byte stream.
//!
//! Each call that waits for the device gives up after the client's timeout and returns
//! [`ClientError::Timeout`], a value the autopilot can log and ride through (the
//! [`crate::ConfidenceGate`] keeps the last good reading meanwhile). Frames with a bad checksum
//! and messages that do not decode are skipped and counted, never fatal.
//!
//! ```no_run
//! use std::time::Duration;
//! use cavepi_ping::{ConfidenceGate, PingClient};
//! let mut sonar = PingClient::connect_udp("127.0.0.1:12345", Duration::from_millis(300)).unwrap();
//! let mut gate = ConfidenceGate::default();
//! match sonar.read_sonar(12.5) {
//!     Ok(r) => println!("using {:?}", gate.update(r).current),
//!     Err(e) => println!("sonar: {e}; keeping {:?}", gate.last_good()),
//! }
//! ```
//!
//! Known limitations (intentional):
//! * Serial ports are opened as files ([`PingClient::open_serial`]); baud rate and raw mode are
//!   not configured here (no termios). Run `stty -F /dev/ttyUSB0 115200 raw -echo min 0 time 1`
//!   first; a tty left blocking makes reads, and so the timeout, wait for data.
//! * A reply that arrives after its request timed out can answer the next request for the same
//!   id; `Distance::ping_number` tells them apart.
//! * `start_continuous` / `stop_continuous` do not wait for an ack (firmwares differ).

use crate::frame::StreamDecoder;
use crate::message::{ids, Distance, Message, MessageError};
use cavepi_core::messages::SonarReading;
use std::fs::{File, OpenOptions};
use std::io::{self, ErrorKind, Read, Write};
use std::net::{SocketAddr, ToSocketAddrs, UdpSocket};
use std::path::Path;
use std::time::{Duration, Instant};
use thiserror::Error;

/// Errors of the driver.
#[derive(Debug, Error)]
pub enum ClientError {
    /// The transport failed.
    #[error("ping transport: {0}")]
    Io(#[from] io::Error),
    /// Nothing wanted arrived in time.
    #[error("no reply (waiting for message {waiting_for:?}) within {waited_ms} ms")]
    Timeout {
        /// The id waited for (`None`: any message).
        waiting_for: Option<u16>,
        /// How long the client waited, ms.
        waited_ms: u64,
    },
    /// The device refused the request.
    #[error("device refused message {nacked_id}: {message}")]
    Nack {
        /// The id refused.
        nacked_id: u16,
        /// The device's reason.
        message: String,
    },
    /// A message of the id waited for came in another form (an empty payload: a request).
    #[error("message {message_id} arrived without its payload")]
    Unexpected {
        /// The id.
        message_id: u16,
    },
    /// Encoding a request or converting a reply failed.
    #[error(transparent)]
    Message(#[from] MessageError),
}

impl ClientError {
    /// Whether this is a timeout (the device stayed silent).
    pub fn is_timeout(&self) -> bool {
        matches!(self, ClientError::Timeout { .. })
    }
}

/// A byte link to the device.
pub trait Transport {
    /// Sends `bytes` (one frame).
    fn send(&mut self, bytes: &[u8]) -> io::Result<()>;
    /// Reads what arrives within about `wait`; `Ok(0)` when nothing did.
    fn recv(&mut self, buf: &mut [u8], wait: Duration) -> io::Result<usize>;
}

fn is_idle(e: &io::Error) -> bool {
    matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut | ErrorKind::Interrupted)
}

/// A connected UDP socket (brping's `connect_udp`).
#[derive(Debug)]
pub struct UdpTransport {
    socket: UdpSocket,
}

impl UdpTransport {
    /// Binds an ephemeral local port of the same address family and connects it to `addr`.
    pub fn connect(addr: impl ToSocketAddrs) -> io::Result<Self> {
        let peer = addr
            .to_socket_addrs()?
            .next()
            .ok_or_else(|| io::Error::new(ErrorKind::InvalidInput, "no address to connect to"))?;
        let local: SocketAddr = if peer.is_ipv4() { "0.0.0.0:0" } else { "[::]:0" }
            .parse()
            .map_err(|_| io::Error::new(ErrorKind::InvalidInput, "bad local address"))?;
        let socket = UdpSocket::bind(local)?;
        socket.connect(peer)?;
        Ok(Self { socket })
    }

    /// The local address.
    pub fn local_addr(&self) -> io::Result<SocketAddr> {
        self.socket.local_addr()
    }
}

impl Transport for UdpTransport {
    fn send(&mut self, bytes: &[u8]) -> io::Result<()> {
        self.socket.send(bytes).map(|_| ())
    }

    fn recv(&mut self, buf: &mut [u8], wait: Duration) -> io::Result<usize> {
        self.socket.set_read_timeout(Some(wait.max(Duration::from_millis(1))))?;
        match self.socket.recv(buf) {
            Ok(n) => Ok(n),
            Err(e) if is_idle(&e) => Ok(0),
            Err(e) => Err(e),
        }
    }
}

/// Any `Read + Write` byte stream: a serial port opened as a file, a socket, a pipe pair.
/// `wait` is not applied to the stream: give it its own read timeout (see the module docs).
#[derive(Debug)]
pub struct StreamTransport<S> {
    inner: S,
}

impl<S: Read + Write> StreamTransport<S> {
    /// Wraps `inner`.
    pub fn new(inner: S) -> Self {
        Self { inner }
    }

    /// The wrapped stream.
    pub fn into_inner(self) -> S {
        self.inner
    }
}

impl<S: Read + Write> Transport for StreamTransport<S> {
    fn send(&mut self, bytes: &[u8]) -> io::Result<()> {
        self.inner.write_all(bytes)?;
        self.inner.flush()
    }

    fn recv(&mut self, buf: &mut [u8], wait: Duration) -> io::Result<usize> {
        match self.inner.read(buf) {
            // end of file, or a tty's VTIME expiring: nothing now; do not spin
            Ok(0) => {
                std::thread::sleep(wait.min(Duration::from_millis(2)));
                Ok(0)
            }
            Ok(n) => Ok(n),
            Err(e) if is_idle(&e) => Ok(0),
            Err(e) => Err(e),
        }
    }
}

/// A blocking Ping1D driver.
#[derive(Debug)]
pub struct PingClient<T> {
    transport: T,
    decoder: StreamDecoder,
    timeout: Duration,
    /// Our device id, the source of requests (brping uses 0).
    host_id: u8,
    /// The sonar's device id, the destination of requests.
    device_id: u8,
    skipped_messages: u64,
    buf: Vec<u8>,
}

impl PingClient<UdpTransport> {
    /// A client of a Ping device at UDP `addr` (e.g. the twin's emulator, or a BlueOS bridge).
    pub fn connect_udp(addr: impl ToSocketAddrs, timeout: Duration) -> Result<Self, ClientError> {
        Ok(Self::new(UdpTransport::connect(addr)?, timeout))
    }
}

impl PingClient<StreamTransport<File>> {
    /// A client of a serial Ping device opened as a file (`/dev/ttyUSB0`, configured beforehand
    /// to [`crate::SERIAL_BAUD`] raw; see the module docs).
    pub fn open_serial(path: impl AsRef<Path>, timeout: Duration) -> Result<Self, ClientError> {
        let file = OpenOptions::new().read(true).write(true).open(path)?;
        Ok(Self::new(StreamTransport::new(file), timeout))
    }
}

impl<T: Transport> PingClient<T> {
    /// A client over `transport` whose waits give up after `timeout`.
    pub fn new(transport: T, timeout: Duration) -> Self {
        Self {
            transport,
            decoder: StreamDecoder::new(),
            timeout,
            host_id: 0,
            device_id: 0,
            skipped_messages: 0,
            buf: vec![0u8; 4096],
        }
    }

    /// How long each wait lasts.
    pub fn timeout(&self) -> Duration {
        self.timeout
    }

    /// Changes how long each wait lasts.
    pub fn set_timeout(&mut self, timeout: Duration) {
        self.timeout = timeout;
    }

    /// Counters of the frame decoder (bad checksums, skipped garbage).
    pub fn decoder_stats(&self) -> crate::DecoderStats {
        self.decoder.stats()
    }

    /// Messages received that were not the one waited for, or did not decode.
    pub fn skipped_messages(&self) -> u64 {
        self.skipped_messages
    }

    /// The transport, giving up the client.
    pub fn into_transport(self) -> T {
        self.transport
    }

    /// Sends one message to the device.
    pub fn send(&mut self, msg: &Message) -> Result<(), ClientError> {
        let bytes = msg.encode(self.host_id, self.device_id)?;
        self.transport.send(&bytes)?;
        Ok(())
    }

    /// The next message of any id, within the timeout.
    pub fn next_message(&mut self) -> Result<Message, ClientError> {
        self.wait(None, None)
    }

    /// Waits for message `id`; a nack of `id` is returned as [`ClientError::Nack`].
    pub fn wait_for(&mut self, id: u16) -> Result<Message, ClientError> {
        self.wait(Some(id), None)
    }

    /// Sends `general_request(id)` and waits for the reply.
    pub fn request(&mut self, id: u16) -> Result<Message, ClientError> {
        self.send(&Message::GeneralRequest { requested_id: id })?;
        self.wait(Some(id), Some(ids::GENERAL_REQUEST))
    }

    /// Requests one `distance` (1212).
    pub fn distance(&mut self) -> Result<Distance, ClientError> {
        match self.request(ids::DISTANCE)? {
            Message::Distance(d) => Ok(d),
            _ => unreachable_reply(ids::DISTANCE),
        }
    }

    /// Requests one `distance_simple` (1211): (distance, mm; confidence, %).
    pub fn distance_simple(&mut self) -> Result<(u32, u8), ClientError> {
        match self.request(ids::DISTANCE_SIMPLE)? {
            Message::DistanceSimple { distance_mm, confidence_pct } => Ok((distance_mm, confidence_pct)),
            _ => unreachable_reply(ids::DISTANCE_SIMPLE),
        }
    }

    /// Requests one `distance` and returns it as the autopilot's reading, stamped `t_s` (the
    /// caller's clock, s; this crate reads none for data).
    pub fn read_sonar(&mut self, t_s: f64) -> Result<SonarReading, ClientError> {
        Ok(self.distance()?.to_sonar_reading(t_s)?)
    }

    /// Waits for the next streamed `distance` (after [`start_continuous`](Self::start_continuous)).
    pub fn next_distance(&mut self) -> Result<Distance, ClientError> {
        match self.wait(Some(ids::DISTANCE), None)? {
            Message::Distance(d) => Ok(d),
            _ => unreachable_reply(ids::DISTANCE),
        }
    }

    /// Sets the interval between streamed pings, ms, and waits for the ack.
    pub fn set_ping_interval(&mut self, ping_interval_ms: u16) -> Result<(), ClientError> {
        self.send(&Message::SetPingInterval { ping_interval_ms })?;
        self.wait_ack(ids::SET_PING_INTERVAL)
    }

    /// Asks the device to stream message `id` (1212 for [`next_distance`](Self::next_distance)).
    pub fn start_continuous(&mut self, id: u16) -> Result<(), ClientError> {
        self.send(&Message::ContinuousStart { id })
    }

    /// Asks the device to stop streaming message `id`.
    pub fn stop_continuous(&mut self, id: u16) -> Result<(), ClientError> {
        self.send(&Message::ContinuousStop { id })
    }

    fn wait_ack(&mut self, acked: u16) -> Result<(), ClientError> {
        let deadline = Instant::now() + self.timeout;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            let saved = std::mem::replace(&mut self.timeout, left);
            let got = self.wait(Some(ids::ACK), Some(acked));
            self.timeout = saved;
            match got? {
                Message::Ack { acked_id } if acked_id == acked => return Ok(()),
                _ => self.skipped_messages += 1,
            }
        }
    }

    /// Waits for a message with id `want` (any when `None`); a nack of `want` or of `also`
    /// becomes an error.
    fn wait(&mut self, want: Option<u16>, also: Option<u16>) -> Result<Message, ClientError> {
        let start = Instant::now();
        let deadline = start + self.timeout;
        loop {
            while let Some(res) = self.decoder.next_frame() {
                let Ok(frame) = res else { continue };
                let Ok(msg) = Message::from_frame(&frame) else {
                    self.skipped_messages += 1;
                    continue;
                };
                if let Message::Nack { nacked_id, message } = &msg {
                    if Some(*nacked_id) == want || Some(*nacked_id) == also {
                        return Err(ClientError::Nack { nacked_id: *nacked_id, message: message.clone() });
                    }
                }
                if !matches!(want, Some(id) if msg.message_id() != id) {
                    return Ok(msg);
                }
                self.skipped_messages += 1;
            }
            let now = Instant::now();
            if now >= deadline {
                let waited_ms = u64::try_from(now.duration_since(start).as_millis()).unwrap_or(u64::MAX);
                return Err(ClientError::Timeout { waiting_for: want, waited_ms });
            }
            let n = self.transport.recv(&mut self.buf, deadline - now)?;
            self.decoder.push(&self.buf[..n]);
        }
    }
}

/// A reply of the right id but the wrong variant: an empty payload decodes as a request.
fn unreachable_reply<R>(message_id: u16) -> Result<R, ClientError> {
    Err(ClientError::Unexpected { message_id })
}
