//! The Ping2 reader: a thread that asks for a distance every 0.1 s and sends each answer, or
//! the error, to the control loop.

use crate::clock::SharedClock;
use anyhow::{bail, Context, Result};
use cavepi_core::messages::SonarReading;
use cavepi_ping::PingClient;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::sync::Arc;
use std::time::Duration;

/// The reader's poll period, s.
pub const SONAR_PERIOD_S: f64 = 0.1;

/// What the sonar thread sends.
#[derive(Debug, Clone, PartialEq)]
pub enum SonarMsg {
    /// An answer.
    Reading(SonarReading),
    /// A failed request (timeout, bad frame).
    Error(String),
}

/// Starts the reader for `url` (`udp:HOST:PORT`, `serial:PATH[:BAUD]` or `none`); `false`
/// for `none` (no thread).
pub fn start_sonar(url: &str, clock: SharedClock, tx: mpsc::Sender<SonarMsg>, stop: Arc<AtomicBool>) -> Result<bool> {
    if url == "none" {
        return Ok(false);
    }
    let timeout = Duration::from_millis(500);
    let mut poll: Box<dyn FnMut(f64) -> std::result::Result<SonarReading, cavepi_ping::ClientError> + Send> =
        if let Some(addr) = url.strip_prefix("udp:") {
            let mut c = PingClient::connect_udp(addr, timeout).with_context(|| format!("--sonar {url}"))?;
            Box::new(move |t| c.read_sonar(t))
        } else if let Some(path) = url.strip_prefix("serial:") {
            let path = path.split(':').next().unwrap_or(path);
            let mut c = PingClient::open_serial(path, timeout).with_context(|| format!("--sonar {url}"))?;
            Box::new(move |t| c.read_sonar(t))
        } else {
            bail!("--sonar {url}: expected udp:HOST:PORT, serial:PATH or none");
        };
    std::thread::Builder::new().name("sonar".into()).spawn(move || {
        let mut next_s = clock.now_s();
        while !stop.load(Ordering::Relaxed) {
            let msg = match poll(clock.now_s()) {
                Ok(r) => SonarMsg::Reading(r),
                Err(e) => SonarMsg::Error(e.to_string()),
            };
            if tx.send(msg).is_err() {
                return;
            }
            next_s += SONAR_PERIOD_S;
            clock.sleep_until_s(next_s);
        }
    })?;
    Ok(true)
}
