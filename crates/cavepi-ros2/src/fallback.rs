//! The authors' UDP fallback: JSON datagrams `{"type": T, "data": {...}}` to port 5005, used
//! while DDS is silent.
//!
//! The perception node sends `line_observation` datagrams (`data`: a
//! [`crate::observation::StampedObservation`]) while no reader of the `line_observation` topic
//! is discovered; the control node listens on the port and flies on the datagrams while no DDS
//! observation has arrived for [`DDS_SILENT_AFTER_S`], back on DDS with its first sample.
//! Both switches are events in the nodes' run logs.
//!
//! Known limitations (intentional): the sender only knows whether a reader was discovered, not
//! whether its samples arrive; a datagram is at most 64 KiB, so a frame whose observation does
//! not fit is not sent over UDP (an error event). The authors' own planner datagrams
//! (`state`, `waypoints`, `angle`, `qr_info`) are not sent: here the planner runs in the
//! control node.

use anyhow::{bail, Context, Result};
use serde_json::{json, Value};
use std::net::{SocketAddr, UdpSocket};
use std::time::Duration;

/// The authors' port.
pub const DEFAULT_PORT: u16 = 5005;
/// The control node flies on UDP once DDS has said nothing for this long, s.
pub const DDS_SILENT_AFTER_S: f64 = 1.0;
/// The largest datagram sent, bytes.
pub const MAX_DATAGRAM: usize = 65_507;

/// One datagram's body.
pub fn datagram(kind: &str, data: Value) -> String {
    json!({ "type": kind, "data": data }).to_string()
}

/// Parses a datagram: its type and data, or why it is not one.
pub fn parse_datagram(bytes: &[u8]) -> Result<(String, Value), String> {
    let v: Value = serde_json::from_slice(bytes).map_err(|e| format!("not JSON ({} bytes): {e}", bytes.len()))?;
    let kind = v.get("type").and_then(Value::as_str).ok_or("no string \"type\"")?.to_string();
    let data = v.get("data").cloned().ok_or("no \"data\"")?;
    Ok((kind, data))
}

/// Sends datagrams to one address from an ephemeral 127.0.0.1 (or any-address, for another
/// host) port.
pub struct UdpSender {
    sock: UdpSocket,
    to: SocketAddr,
}

impl UdpSender {
    /// A sender to `to`.
    pub fn new(to: SocketAddr) -> Result<Self> {
        let local = if to.ip().is_loopback() { "127.0.0.1:0" } else { "0.0.0.0:0" };
        let sock = UdpSocket::bind(local).with_context(|| format!("cannot open a UDP socket for {to}"))?;
        Ok(Self { sock, to })
    }

    /// Sends one datagram.
    pub fn send(&self, kind: &str, data: Value) -> Result<()> {
        let body = datagram(kind, data);
        if body.len() > MAX_DATAGRAM {
            bail!("a {kind} datagram of {} bytes does not fit in UDP ({MAX_DATAGRAM})", body.len());
        }
        self.sock.send_to(body.as_bytes(), self.to).with_context(|| format!("udp to {}", self.to))?;
        Ok(())
    }
}

/// Receives datagrams on a bound port.
pub struct UdpReceiver {
    sock: UdpSocket,
    buf: Vec<u8>,
}

impl UdpReceiver {
    /// Binds `addr` (the control node: `127.0.0.1:5005` unless told otherwise).
    pub fn bind(addr: SocketAddr) -> Result<Self> {
        let sock = UdpSocket::bind(addr).with_context(|| format!("cannot listen on udp {addr}"))?;
        Ok(Self { sock, buf: vec![0; 65_536] })
    }

    /// The bound address.
    pub fn local_addr(&self) -> Result<SocketAddr> {
        Ok(self.sock.local_addr()?)
    }

    /// The next datagram within `timeout`: `None` when none came, `Some(Err)` for garbage.
    pub fn recv(&mut self, timeout: Duration) -> Option<Result<(String, Value), String>> {
        self.sock.set_read_timeout(Some(timeout.max(Duration::from_micros(100)))).ok()?;
        match self.sock.recv_from(&mut self.buf) {
            Ok((n, _)) => Some(parse_datagram(&self.buf[..n])),
            Err(_) => None,
        }
    }
}

/// Which transport a node uses now.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Transport {
    /// ROS 2 topics.
    Dds,
    /// The UDP fallback.
    Udp,
}

impl Transport {
    /// `dds` or `udp`.
    pub fn name(self) -> &'static str {
        match self {
            Transport::Dds => "dds",
            Transport::Udp => "udp",
        }
    }
}

/// The receiver's choice: DDS while it speaks, UDP after [`DDS_SILENT_AFTER_S`] of silence.
#[derive(Debug, Clone)]
pub struct ReceiveSwitch {
    silent_after_s: f64,
    /// The last DDS sample (or the start).
    dds_heard_s: f64,
    now: Transport,
}

impl ReceiveSwitch {
    /// On DDS, at `t_s`.
    pub fn new(t_s: f64, silent_after_s: f64) -> Self {
        Self { silent_after_s, dds_heard_s: t_s, now: Transport::Dds }
    }

    /// The transport in use.
    pub fn transport(&self) -> Transport {
        self.now
    }

    /// A DDS sample at `t_s`: always used; `Some(Dds)` when this switches back.
    pub fn dds_sample(&mut self, t_s: f64) -> Option<Transport> {
        self.dds_heard_s = t_s;
        (self.now == Transport::Udp).then(|| {
            self.now = Transport::Dds;
            Transport::Dds
        })
    }

    /// A UDP datagram at `t_s`: whether to use it, and `Some(Udp)` when this switches over.
    pub fn udp_datagram(&mut self, t_s: f64) -> (bool, Option<Transport>) {
        if self.now == Transport::Udp {
            return (true, None);
        }
        if t_s - self.dds_heard_s > self.silent_after_s {
            self.now = Transport::Udp;
            return (true, Some(Transport::Udp));
        }
        (false, None)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn datagrams_are_the_authors_shape_and_garbage_is_named() {
        let d = datagram("angle", json!({ "angle": 12.5 }));
        assert_eq!(parse_datagram(d.as_bytes()).unwrap(), ("angle".to_string(), json!({ "angle": 12.5 })));
        assert!(parse_datagram(b"\xff\x00").unwrap_err().starts_with("not JSON (2 bytes)"));
        assert_eq!(parse_datagram(b"{\"data\": {}}").unwrap_err(), "no string \"type\"");
        assert_eq!(parse_datagram(b"{\"type\": \"state\"}").unwrap_err(), "no \"data\"");
    }

    #[test]
    fn udp_round_trip_on_loopback() {
        let mut rx = UdpReceiver::bind("127.0.0.1:0".parse().unwrap()).unwrap();
        let tx = UdpSender::new(rx.local_addr().unwrap()).unwrap();
        assert!(rx.recv(Duration::from_millis(20)).is_none());
        tx.send("state", json!({ "direction": "turn" })).unwrap();
        let (k, d) = rx.recv(Duration::from_secs(2)).unwrap().unwrap();
        assert_eq!((k.as_str(), d), ("state", json!({ "direction": "turn" })));
        let big = "x".repeat(MAX_DATAGRAM);
        assert!(tx.send("big", json!(big)).unwrap_err().to_string().contains("does not fit"));
    }

    #[test]
    fn the_receiver_falls_back_after_silence_and_returns_with_dds() {
        let mut s = ReceiveSwitch::new(0.0, 1.0);
        assert_eq!(s.dds_sample(0.5), None);
        assert_eq!(s.udp_datagram(1.2), (false, None), "DDS spoke 0.7 s ago: the datagram is ignored");
        assert_eq!(s.udp_datagram(1.6), (true, Some(Transport::Udp)));
        assert_eq!(s.udp_datagram(1.7), (true, None));
        assert_eq!(s.transport(), Transport::Udp);
        assert_eq!(s.dds_sample(2.0), Some(Transport::Dds));
        assert_eq!(s.udp_datagram(2.1), (false, None));
        assert_eq!(s.transport().name(), "dds");
    }
}
