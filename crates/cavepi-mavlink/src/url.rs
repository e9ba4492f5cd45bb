//! Connection strings (`serial:/dev/ttyACM0:115200`, `udpin:0.0.0.0:14550`, `udpout:host:port`,
//! `tcpout:host:port`, `tcpin:addr:port`), parsed here with errors that name the part that is
//! wrong, then opened through rust-mavlink's blocking transports.

use crate::Connection;
use mavlink::dialects::ardupilotmega::MavMessage;
use mavlink::{Connectable, SerialConfig, TcpConfig, TcpMode, UdpConfig, UdpMode};
use std::fmt;
use std::str::FromStr;
use std::time::Duration;

/// The Pixhawk's USB serial baud rate on CavePI (facts section 3); the default for `serial:`.
pub const DEFAULT_SERIAL_BAUD: u32 = 115_200;

/// A parsed connection string.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum LinkUrl {
    /// `serial:PATH[:BAUD]`: a serial port (USB CDC to the Pixhawk), 8N1, no flow control.
    Serial {
        /// Device path, e.g. `/dev/ttyACM0`.
        path: String,
        /// Baud rate (USB CDC ignores it; a UART does not).
        baud: u32,
    },
    /// `udpin:ADDR:PORT`: bind ADDR:PORT, answer whoever sent the last datagram.
    UdpIn {
        /// `host:port` to bind.
        addr: String,
    },
    /// `udpout:HOST:PORT`: send to HOST:PORT from an ephemeral port.
    UdpOut {
        /// `host:port` to send to.
        addr: String,
    },
    /// `tcpin:ADDR:PORT`: listen and accept one connection (opening blocks until a peer connects).
    TcpIn {
        /// `host:port` to listen on.
        addr: String,
    },
    /// `tcpout:HOST:PORT`: connect to a TCP server (ArduPilot SITL's `tcp:5760`).
    TcpOut {
        /// `host:port` to connect to.
        addr: String,
    },
}

/// Why a connection string was rejected or could not be opened.
#[derive(Debug, thiserror::Error)]
pub enum UrlError {
    /// No `scheme:` prefix, or one this crate does not know.
    #[error("connection string {url:?}: unknown scheme {scheme:?} (use serial:PATH:BAUD, udpin:ADDR:PORT, udpout:HOST:PORT, tcpin:ADDR:PORT or tcpout:HOST:PORT)")]
    UnknownScheme {
        /// The whole string.
        url: String,
        /// What stood before the first `:`.
        scheme: String,
    },
    /// A network scheme without `host:port`, or with a port that is not 1..=65535.
    #[error("connection string {url:?}: {reason}")]
    BadAddress {
        /// The whole string.
        url: String,
        /// What is wrong with it.
        reason: String,
    },
    /// `serial:` with an empty path or a baud rate that is not a positive integer.
    #[error("connection string {url:?}: {reason}")]
    BadSerial {
        /// The whole string.
        url: String,
        /// What is wrong with it.
        reason: String,
    },
    /// The string parsed but the port, socket or device could not be opened.
    #[error("cannot open {url}: {source}")]
    Open {
        /// The connection string.
        url: String,
        /// The operating system's error.
        #[source]
        source: std::io::Error,
    },
}

fn host_port(url: &str, rest: &str, port0_ok: bool) -> Result<String, UrlError> {
    let bad = |reason: String| UrlError::BadAddress { url: url.to_string(), reason };
    let (host, port) =
        rest.rsplit_once(':').ok_or_else(|| bad(format!("expected HOST:PORT after the scheme, got {rest:?}")))?;
    if host.is_empty() {
        return Err(bad("empty host (use 0.0.0.0 to bind every interface)".into()));
    }
    let p: u16 = port.parse().map_err(|_| bad(format!("port {port:?} is not a number 0..=65535")))?;
    if p == 0 && !port0_ok {
        return Err(bad("port 0 is only valid for binding (udpin/tcpin)".into()));
    }
    Ok(format!("{host}:{p}"))
}

impl FromStr for LinkUrl {
    type Err = UrlError;

    fn from_str(url: &str) -> Result<Self, UrlError> {
        let url = url.trim();
        let (scheme, rest) = url.split_once(':').unwrap_or((url, ""));
        match scheme {
            "serial" => {
                let bad = |reason: String| UrlError::BadSerial { url: url.to_string(), reason };
                // The last `:NUMBER` is the baud rate; a path may itself hold ':' (rare).
                let (path, baud) = match rest.rsplit_once(':') {
                    Some((p, b)) if !b.is_empty() && b.bytes().all(|c| c.is_ascii_digit()) => {
                        (p, b.parse::<u32>().map_err(|_| bad(format!("baud rate {b:?} is too large")))?)
                    }
                    Some((_, b)) if !b.is_empty() && !b.contains('/') => {
                        return Err(bad(format!("baud rate {b:?} is not a positive integer")))
                    }
                    _ => (rest, DEFAULT_SERIAL_BAUD),
                };
                if path.is_empty() {
                    return Err(bad("empty device path (e.g. serial:/dev/ttyACM0:115200)".into()));
                }
                if baud == 0 {
                    return Err(bad("baud rate 0".into()));
                }
                Ok(LinkUrl::Serial { path: path.to_string(), baud })
            }
            "udpin" => Ok(LinkUrl::UdpIn { addr: host_port(url, rest, true)? }),
            "udpout" => Ok(LinkUrl::UdpOut { addr: host_port(url, rest, false)? }),
            "tcpin" => Ok(LinkUrl::TcpIn { addr: host_port(url, rest, true)? }),
            "tcpout" => Ok(LinkUrl::TcpOut { addr: host_port(url, rest, false)? }),
            _ => Err(UrlError::UnknownScheme { url: url.to_string(), scheme: scheme.to_string() }),
        }
    }
}

impl fmt::Display for LinkUrl {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            LinkUrl::Serial { path, baud } => write!(f, "serial:{path}:{baud}"),
            LinkUrl::UdpIn { addr } => write!(f, "udpin:{addr}"),
            LinkUrl::UdpOut { addr } => write!(f, "udpout:{addr}"),
            LinkUrl::TcpIn { addr } => write!(f, "tcpin:{addr}"),
            LinkUrl::TcpOut { addr } => write!(f, "tcpout:{addr}"),
        }
    }
}

impl LinkUrl {
    /// Opens the transport. UDP sockets and serial ports get `read_timeout` so a reader thread
    /// can notice a stop request; rust-mavlink fixes TCP's at 100 ms.
    pub fn open(&self, read_timeout: Duration) -> Result<Connection, UrlError> {
        let res = match self {
            LinkUrl::Serial { path, baud } => {
                SerialConfig::new(path.clone(), *baud).timeout(read_timeout).connect::<MavMessage>()
            }
            LinkUrl::UdpIn { addr } => {
                UdpConfig::new(addr.clone(), UdpMode::Udpin).read_timeout(read_timeout).connect::<MavMessage>()
            }
            LinkUrl::UdpOut { addr } => {
                UdpConfig::new(addr.clone(), UdpMode::Udpout).read_timeout(read_timeout).connect::<MavMessage>()
            }
            LinkUrl::TcpIn { addr } => TcpConfig::new(addr.clone(), TcpMode::TcpIn).connect::<MavMessage>(),
            LinkUrl::TcpOut { addr } => TcpConfig::new(addr.clone(), TcpMode::TcpOut).connect::<MavMessage>(),
        };
        res.map_err(|source| UrlError::Open { url: self.to_string(), source })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn p(s: &str) -> Result<LinkUrl, UrlError> {
        s.parse()
    }

    #[test]
    fn parses_the_usual_strings() {
        assert_eq!(
            p("serial:/dev/ttyACM0:115200").unwrap(),
            LinkUrl::Serial { path: "/dev/ttyACM0".into(), baud: 115_200 }
        );
        assert_eq!(p("serial:/dev/ttyACM0").unwrap(), LinkUrl::Serial { path: "/dev/ttyACM0".into(), baud: 115_200 });
        assert_eq!(p("udpin:0.0.0.0:14550").unwrap(), LinkUrl::UdpIn { addr: "0.0.0.0:14550".into() });
        assert_eq!(p("udpout:127.0.0.1:14550").unwrap(), LinkUrl::UdpOut { addr: "127.0.0.1:14550".into() });
        assert_eq!(p("tcpout:localhost:5760").unwrap(), LinkUrl::TcpOut { addr: "localhost:5760".into() });
        assert_eq!(p("tcpin:0.0.0.0:5760").unwrap(), LinkUrl::TcpIn { addr: "0.0.0.0:5760".into() });
        for s in ["serial:/dev/ttyACM0:57600", "udpin:0.0.0.0:14550", "tcpout:host:1"] {
            assert_eq!(p(s).unwrap().to_string(), s);
        }
    }

    #[test]
    fn errors_name_the_problem() {
        let e = p("udp:127.0.0.1:14550").unwrap_err().to_string();
        assert!(e.contains("unknown scheme \"udp\"") && e.contains("udpout:"), "{e}");
        let e = p("udpout:127.0.0.1").unwrap_err().to_string();
        assert!(e.contains("HOST:PORT"), "{e}");
        let e = p("udpout:127.0.0.1:99999").unwrap_err().to_string();
        assert!(e.contains("port \"99999\""), "{e}");
        let e = p("udpout:127.0.0.1:0").unwrap_err().to_string();
        assert!(e.contains("port 0"), "{e}");
        let e = p("tcpout::5760").unwrap_err().to_string();
        assert!(e.contains("empty host"), "{e}");
        let e = p("serial:/dev/ttyACM0:fast").unwrap_err().to_string();
        assert!(e.contains("baud rate \"fast\""), "{e}");
        let e = p("serial:").unwrap_err().to_string();
        assert!(e.contains("empty device path"), "{e}");
        let e = p("/dev/ttyACM0").unwrap_err().to_string();
        assert!(e.contains("unknown scheme"), "{e}");
    }

    #[test]
    fn open_errors_name_the_url() {
        let e = p("serial:/dev/cavepi-no-such-tty:115200").unwrap().open(Duration::from_millis(10)).err().unwrap();
        let s = e.to_string();
        assert!(s.contains("cannot open serial:/dev/cavepi-no-such-tty:115200"), "{s}");
        let e = p("udpin:203.0.113.1:14550").unwrap().open(Duration::from_millis(10)).err().unwrap();
        assert!(e.to_string().contains("cannot open udpin:203.0.113.1:14550"), "{e}");
    }
}
