//! The emulator on a UDP socket, as ArduSub SITL offers itself: [`UdpSub`] and [`serve_udp`].
//!
//! The socket is rust-mavlink's `udpin`: it answers and streams to the last peer it heard from,
//! so pymavlink's or MAVProxy's `udpout:HOST:PORT` (or `--master=udpout:HOST:PORT`) connects to
//! it, and nothing is sent before the first datagram arrives. The loop runs until `stop` is set
//! (checked at least every [`POLL_MS`] ms); each turn it reads at most one message, asks the
//! caller's plant for the vehicle state at `now_s` (seconds since `run` started, from
//! `Instant`) and sends what [`SubEmulator::poll`] returns.

use crate::emulator::{EmulatorConfig, EmulatorEvent, SubEmulator, SubState};
use crate::Connection;
use mavlink::error::MessageReadError;
use mavlink::{Connectable, MavConnection, MavlinkVersion, UdpConfig, UdpMode};
use std::io;
use std::net::{SocketAddr, ToSocketAddrs, UdpSocket};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// The read timeout of the serve loop, ms: the longest a turn waits for a message.
pub const POLL_MS: u64 = 2;

/// What a serve loop did.
#[derive(Debug, Clone)]
pub struct ServeReport {
    /// Messages received and decoded.
    pub messages_in: u64,
    /// Messages sent.
    pub messages_out: u64,
    /// Reads that failed to decode (bad CRC, unknown id, unsigned with signing on).
    pub bad_messages: u64,
    /// The emulator's events, in order.
    pub events: Vec<EmulatorEvent>,
    /// The emulator as it was when the loop stopped.
    pub emulator: SubEmulator,
}

/// An emulated ArduSub on a bound UDP socket.
pub struct UdpSub {
    conn: Connection,
    local: SocketAddr,
    emulator: SubEmulator,
}

impl std::fmt::Debug for UdpSub {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("UdpSub").field("local", &self.local).finish_non_exhaustive()
    }
}

impl UdpSub {
    /// Binds `addr` (port 0 for an ephemeral port; ArduSub SITL's usual is 14550 on the GCS side,
    /// so `udpin:0.0.0.0:14550`-style tools should be pointed at this port with `udpout`).
    pub fn bind(addr: impl ToSocketAddrs, cfg: EmulatorConfig) -> io::Result<Self> {
        let socket = UdpSocket::bind(addr)?;
        let local = socket.local_addr()?;
        let mut conn = UdpConfig::from_socket(socket, UdpMode::Udpin)?
            .read_timeout(Duration::from_millis(POLL_MS))
            .connect::<mavlink::dialects::ardupilotmega::MavMessage>()?;
        conn.set_protocol_version(MavlinkVersion::V2);
        conn.set_allow_recv_any_version(true);
        Ok(Self { conn, local, emulator: SubEmulator::new(cfg) })
    }

    /// Binds `bind` and sends to the fixed `peer` (and receives only from it), as BlueOS and
    /// ArduSub SITL's `--out udp:HOST:14550` do: QGroundControl listening on its default UDP port
    /// 14550 sees the vehicle without any setting.
    pub fn bind_sending_to(
        bind: impl ToSocketAddrs,
        peer: impl ToSocketAddrs,
        cfg: EmulatorConfig,
    ) -> io::Result<Self> {
        let socket = UdpSocket::bind(bind)?;
        socket.connect(peer)?;
        let local = socket.local_addr()?;
        let mut conn = UdpConfig::from_socket(socket, UdpMode::Udpout)?
            .read_timeout(Duration::from_millis(POLL_MS))
            .connect::<mavlink::dialects::ardupilotmega::MavMessage>()?;
        conn.set_protocol_version(MavlinkVersion::V2);
        conn.set_allow_recv_any_version(true);
        Ok(Self { conn, local, emulator: SubEmulator::new(cfg) })
    }

    /// The bound address.
    pub fn local_addr(&self) -> SocketAddr {
        self.local
    }

    /// MAVLink 2 signing with `key` (sign everything, accept only signed), or off with `None`.
    pub fn set_signing_key(&mut self, key: Option<[u8; 32]>) {
        self.conn.setup_signing(key.map(|k| mavlink::SigningConfig::new(k, 0, true, false)));
    }

    /// The emulator.
    pub fn emulator(&self) -> &SubEmulator {
        &self.emulator
    }

    /// Serves until `stop` is set. `plant(now_s, &mut emulator)` returns the vehicle's state at
    /// `now_s`; it may read [`SubEmulator::sticks`] or take [`SubEmulator::take_fc_command`] to
    /// drive the twin (it should not take the emulator's events: the report collects them).
    pub fn run(
        mut self,
        mut plant: impl FnMut(f64, &mut SubEmulator) -> SubState,
        stop: &AtomicBool,
    ) -> io::Result<ServeReport> {
        let t0 = Instant::now();
        let mut report = ServeReport {
            messages_in: 0,
            messages_out: 0,
            bad_messages: 0,
            events: Vec::new(),
            emulator: self.emulator.clone(),
        };
        let header = self.emulator.header();
        while !stop.load(Ordering::Relaxed) {
            match self.conn.recv() {
                Ok((h, msg)) => {
                    report.messages_in += 1;
                    let now = t0.elapsed().as_secs_f64();
                    for reply in self.emulator.handle(now, &h, &msg) {
                        if self.conn.send(&header, &reply).is_ok() {
                            report.messages_out += 1;
                        }
                    }
                }
                Err(MessageReadError::Io(e))
                    if matches!(
                        e.kind(),
                        io::ErrorKind::WouldBlock | io::ErrorKind::TimedOut | io::ErrorKind::Interrupted
                    ) => {}
                Err(MessageReadError::Io(e)) if e.kind() == io::ErrorKind::ConnectionRefused => {
                    // The last peer went away (ICMP port unreachable); keep serving.
                }
                Err(MessageReadError::Io(e)) => return Err(e),
                Err(MessageReadError::Parse(_)) => report.bad_messages += 1,
            }
            let now = t0.elapsed().as_secs_f64();
            let state = plant(now, &mut self.emulator);
            for m in self.emulator.poll(now, &state) {
                if self.conn.send(&header, &m).is_ok() {
                    report.messages_out += 1;
                }
            }
            report.events.extend(self.emulator.take_events());
        }
        report.emulator = self.emulator;
        Ok(report)
    }
}

/// Binds `bind` and serves `plant` until `stop` is set (see [`UdpSub::run`]).
pub fn serve_udp(
    bind: impl ToSocketAddrs,
    cfg: EmulatorConfig,
    plant: impl FnMut(f64, &mut SubEmulator) -> SubState,
    stop: &AtomicBool,
) -> io::Result<ServeReport> {
    UdpSub::bind(bind, cfg)?.run(plant, stop)
}
