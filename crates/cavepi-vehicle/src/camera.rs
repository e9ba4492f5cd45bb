//! Camera sources and the latest-frame mailbox.
//!
//! A camera thread fills a [`Latest`] from a [`CameraSource`]: a CPF1 TCP stream (the twin's
//! `cavepi sitl`), a V4L2 device, or a [`FramePlayer`] (image files or a video, paced at a
//! frame rate). A streamed source is opened up to [`CAMERA_OPEN_ATTEMPTS`] times at start and
//! re-opened up to [`CAMERA_REOPEN_ATTEMPTS`] times after each drop (the authors' camera
//! node), with `cavepi_v4l2::retry`; every attempt, drop and re-open is a note for the run
//! log. A source that could not be re-opened sets [`Latest::gave_up`].

use crate::camera_stream;
use crate::clock::SharedClock;
use anyhow::{anyhow, bail, Context, Result};
use cavepi_core::messages::RgbImage;
use serde_json::json;
use std::net::TcpStream;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

/// Open attempts of a streamed camera at start (the authors' 10).
pub const CAMERA_OPEN_ATTEMPTS: u32 = 10;
/// Pause between open attempts at start.
pub const CAMERA_OPEN_BACKOFF: Duration = Duration::from_millis(1000);
/// Re-open attempts after a streamed camera drops (the authors' 5), per drop.
pub const CAMERA_REOPEN_ATTEMPTS: u32 = 5;
/// Pause after the n-th failed re-open attempt: n times this (0.5, 1, 1.5, 2 s: 5 s in all, longer
/// than the link's 3 s heartbeat timeout, so a vehicle that goes away whole is a heartbeat loss).
pub const CAMERA_REOPEN_BACKOFF: Duration = Duration::from_millis(500);
/// A stream that sends nothing for this long has dropped.
pub const CAMERA_READ_TIMEOUT: Duration = Duration::from_secs(3);

/// A received frame.
#[derive(Debug, Clone)]
pub struct Frame {
    /// 1, 2, ... per source.
    pub seq: u64,
    /// The pixels.
    pub image: RgbImage,
    /// The run clock at receipt, s.
    pub t_recv_s: f64,
    /// The source's capture time, us (the twin's clock, a V4L2 buffer's timestamp), if any.
    pub src_t_us: Option<u64>,
}

/// The latest frame of a camera and whether the source ended.
#[derive(Default)]
pub struct Latest {
    frame: Mutex<(Option<Frame>, Option<String>)>,
    cv: Condvar,
    /// Open / drop / re-open events for the run log, drained by the control loop.
    notes: Mutex<Vec<serde_json::Value>>,
    /// The source was lost for good (a stream that could not be re-opened), not just played out.
    gave_up: AtomicBool,
}

impl Latest {
    /// Adds a note for the run log.
    pub fn note(&self, v: serde_json::Value) {
        self.notes.lock().unwrap_or_else(|p| p.into_inner()).push(v);
    }

    /// The notes since the last call.
    pub fn take_notes(&self) -> Vec<serde_json::Value> {
        std::mem::take(&mut *self.notes.lock().unwrap_or_else(|p| p.into_inner()))
    }

    /// Replaces the latest frame.
    pub fn put(&self, f: Frame) {
        self.frame.lock().unwrap_or_else(|p| p.into_inner()).0 = Some(f);
        self.cv.notify_all();
    }

    /// The source ended, for `why`.
    pub fn end(&self, why: String) {
        self.frame.lock().unwrap_or_else(|p| p.into_inner()).1 = Some(why);
        self.cv.notify_all();
    }

    /// Waits up to `timeout` for a frame newer than `after`; takes it.
    pub fn take_newer(&self, after: u64, timeout: Duration) -> Option<Frame> {
        let g = self.frame.lock().unwrap_or_else(|p| p.into_inner());
        let (mut g, _) = self
            .cv
            .wait_timeout_while(g, timeout, |s| s.0.as_ref().is_none_or(|f| f.seq <= after) && s.1.is_none())
            .unwrap_or_else(|p| p.into_inner());
        if g.0.as_ref().is_some_and(|f| f.seq > after) {
            g.0.take()
        } else {
            None
        }
    }

    /// Why the source ended, once it has.
    pub fn ended(&self) -> Option<String> {
        self.frame.lock().unwrap_or_else(|p| p.into_inner()).1.clone()
    }

    /// Marks the source lost for good and ended, for `why`.
    pub fn give_up(&self, why: String) {
        self.gave_up.store(true, Ordering::Relaxed);
        self.end(why);
    }

    /// The source was lost for good.
    pub fn gave_up(&self) -> bool {
        self.gave_up.load(Ordering::Relaxed)
    }
}

/// Frames from files: the next one, or `None` after the last.
pub trait FramePlayer: Send {
    /// The next frame.
    fn next_frame(&mut self) -> Result<Option<RgbImage>>;
}

/// Where frames come from.
pub enum CameraSource {
    /// A CPF1 stream, `HOST:PORT`.
    Tcp(String),
    /// A V4L2 capture device (cavepi-v4l2), by path.
    V4l2(PathBuf),
    /// Frames from files, played at the camera's frame rate.
    Player(Box<dyn FramePlayer>),
}

impl CameraSource {
    /// `tcp:HOST:PORT`, `/dev/videoN`, `v4l2:N` or `v4l2:PATH` as a streamed source; `None`
    /// for anything else (files, for the caller to open). `flag` names the option in errors.
    pub fn parse_streamed(src: &str, flag: &str) -> Option<Result<CameraSource>> {
        if let Some(addr) = src.strip_prefix("tcp:") {
            if addr.is_empty() {
                return Some(Err(anyhow!("{flag} {src}: expected tcp:HOST:PORT")));
            }
            return Some(Ok(CameraSource::Tcp(addr.to_string())));
        }
        if src.starts_with("/dev/video") || src.starts_with("v4l2:") {
            let spec = src.strip_prefix("v4l2:").unwrap_or(src);
            return Some(
                cavepi_v4l2::device_path(spec).map(CameraSource::V4l2).map_err(|e| anyhow!("{flag} {src}: {e}")),
            );
        }
        None
    }

    /// The source as the user named it, for messages.
    pub fn describe(&self) -> String {
        match self {
            CameraSource::Tcp(addr) => format!("tcp:{addr}"),
            CameraSource::V4l2(dev) => dev.display().to_string(),
            CameraSource::Player(_) => "files".into(),
        }
    }
}

/// An open streamed camera: a CPF1 connection or a V4L2 device.
enum Stream {
    Tcp(TcpStream),
    V4l2(Box<cavepi_v4l2::Camera>),
}

impl Stream {
    /// Opens a streamed source (not a player).
    fn open(src: &CameraSource) -> Result<Self> {
        match src {
            CameraSource::Tcp(addr) => open_tcp(addr).map(Stream::Tcp),
            // the error text names the device and the ioctl (its source is already in it)
            CameraSource::V4l2(dev) => cavepi_v4l2::Camera::open(dev, &cavepi_v4l2::Config::default())
                .map(|c| Stream::V4l2(Box::new(c)))
                .map_err(|e| anyhow!("{e}")),
            CameraSource::Player(_) => bail!("not a streamed source"),
        }
    }

    /// The next frame and its capture time, us (the twin's clock for CPF1, the buffer's
    /// timestamp, usually CLOCK_MONOTONIC, for V4L2); `Ok(None)` when the stream ended.
    fn read(&mut self) -> Result<Option<(Option<u64>, RgbImage)>> {
        match self {
            Stream::Tcp(s) => Ok(camera_stream::read_frame(s)?.map(|(h, image)| (Some(h.t_us), image))),
            Stream::V4l2(cam) => {
                let f = cam.next_frame(CAMERA_READ_TIMEOUT).map_err(|e| anyhow!("{e}"))?;
                let image = RgbImage { width: f.width, height: f.height, data: f.rgb };
                Ok(Some((Some(f.timestamp.as_micros() as u64), image)))
            }
        }
    }
}

/// Connects to a CPF1 frame stream with a connect and a read timeout.
fn open_tcp(addr: &str) -> Result<TcpStream> {
    use std::net::ToSocketAddrs;
    let mut last = None;
    for sa in addr.to_socket_addrs().with_context(|| format!("tcp:{addr}: cannot resolve"))? {
        match TcpStream::connect_timeout(&sa, Duration::from_secs(1)) {
            Ok(s) => {
                s.set_read_timeout(Some(CAMERA_READ_TIMEOUT))?;
                return Ok(s);
            }
            Err(e) => last = Some(e),
        }
    }
    match last {
        Some(e) => Err(e).with_context(|| format!("cannot connect to tcp:{addr}")),
        None => bail!("tcp:{addr}: no address"),
    }
}

/// Sleeps `d` in short steps, returning early once `stop` is set.
fn sleep_unless(stop: &AtomicBool, d: Duration) {
    let end = Instant::now() + d;
    while !stop.load(Ordering::Relaxed) {
        let left = end.saturating_duration_since(Instant::now());
        if left.is_zero() {
            return;
        }
        std::thread::sleep(left.min(Duration::from_millis(50)));
    }
}

/// Reads a streamed source into `latest` until `stop`, re-opening it after each drop.
fn stream_frames(src: &CameraSource, latest: &Latest, clock: &SharedClock, stop: &AtomicBool) -> Result<()> {
    let mut seq = 0u64;
    let (mut attempts, mut reopen) = (CAMERA_OPEN_ATTEMPTS, false);
    loop {
        let pause = |n: u32| if reopen { CAMERA_REOPEN_BACKOFF * n } else { CAMERA_OPEN_BACKOFF };
        let opened = cavepi_v4l2::retry(
            attempts,
            |n| sleep_unless(stop, pause(n)),
            |_| if stop.load(Ordering::Relaxed) { Err(anyhow!("stopped")) } else { Stream::open(src) },
            |attempt, e| {
                if !stop.load(Ordering::Relaxed) {
                    latest.note(json!({ "event": "open_failed", "attempt": attempt, "of": attempts,
                        "error": format!("{e:#}") }));
                }
            },
        );
        if stop.load(Ordering::Relaxed) {
            return Ok(());
        }
        let mut s = match opened {
            Ok((s, attempt)) => {
                latest.note(json!({ "event": if reopen { "reopened" } else { "opened" }, "attempt": attempt }));
                s
            }
            Err(_) => {
                latest.gave_up.store(true, Ordering::Relaxed);
                bail!("{}: no stream after {attempts} open attempts", src.describe());
            }
        };
        let why = loop {
            if stop.load(Ordering::Relaxed) {
                return Ok(());
            }
            match s.read() {
                Ok(Some((src_t_us, image))) => {
                    seq += 1;
                    latest.put(Frame { seq, image, t_recv_s: clock.now_s(), src_t_us });
                }
                Ok(None) => break "the stream ended".to_string(),
                Err(e) => break format!("{e:#}"),
            }
        };
        latest.note(json!({ "event": "dropped", "why": why }));
        (attempts, reopen) = (CAMERA_REOPEN_ATTEMPTS, true);
    }
}

/// Plays a player's frames into `latest` at `fps` until the last or `stop`.
fn play_frames(
    player: &mut dyn FramePlayer,
    latest: &Latest,
    clock: &SharedClock,
    fps: f64,
    stop: &AtomicBool,
) -> Result<()> {
    let period = 1.0 / fps;
    let (mut seq, mut next_s) = (0u64, clock.now_s());
    while let Some(image) = player.next_frame()? {
        clock.sleep_until_s(next_s);
        next_s += period;
        seq += 1;
        latest.put(Frame { seq, image, t_recv_s: clock.now_s(), src_t_us: None });
        if stop.load(Ordering::Relaxed) {
            return Ok(());
        }
    }
    bail!("the last frame was played")
}

/// Spawns the thread `camera-NAME` that fills `latest` from `src` (a player at `fps`) until
/// `stop`; when it ends, [`Latest::ended`] says why.
pub fn start_camera(
    src: CameraSource,
    latest: Arc<Latest>,
    clock: SharedClock,
    fps: f64,
    stop: Arc<AtomicBool>,
    name: &str,
) -> Result<()> {
    std::thread::Builder::new().name(format!("camera-{name}")).spawn(move || {
        let res = match src {
            CameraSource::Player(mut p) => play_frames(p.as_mut(), &latest, &clock, fps, &stop),
            streamed => stream_frames(&streamed, &latest, &clock, &stop),
        };
        latest.end(match res {
            Ok(()) => "stopped".into(),
            Err(e) => format!("{e:#}"),
        });
    })?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera_stream::CameraServer;
    use crate::clock::{ManualClock, WallClock};

    struct Three(u32);
    impl FramePlayer for Three {
        fn next_frame(&mut self) -> Result<Option<RgbImage>> {
            self.0 += 1;
            Ok((self.0 <= 3).then(|| RgbImage::new(self.0, 1)))
        }
    }

    #[test]
    fn a_player_is_paced_by_the_clock_and_ends_after_its_last_frame() {
        let latest = Arc::new(Latest::default());
        let clock: SharedClock = Arc::new(ManualClock::new());
        let stop = Arc::new(AtomicBool::new(false));
        start_camera(CameraSource::Player(Box::new(Three(0))), latest.clone(), clock.clone(), 4.0, stop, "t").unwrap();
        let mut seen = Vec::new();
        let mut last = 0;
        while let Some(f) = latest.take_newer(last, Duration::from_secs(5)) {
            last = f.seq;
            seen.push((f.seq, f.image.width, f.t_recv_s));
        }
        assert_eq!(latest.ended().as_deref(), Some("the last frame was played"));
        assert!(!latest.gave_up());
        // the mailbox keeps only the latest frame: the last one is always seen, at 0.5 s
        assert_eq!(seen.last(), Some(&(3, 3, 0.5)), "{seen:?}");
    }

    #[test]
    fn sources_parse() {
        assert!(
            matches!(CameraSource::parse_streamed("tcp:127.0.0.1:5600", "--c"), Some(Ok(CameraSource::Tcp(a))) if a == "127.0.0.1:5600")
        );
        let e = CameraSource::parse_streamed("tcp:", "--c").unwrap().err().unwrap().to_string();
        assert!(e.contains("tcp:HOST:PORT"), "{e}");
        assert!(
            matches!(CameraSource::parse_streamed("v4l2:2", "--c"), Some(Ok(CameraSource::V4l2(p))) if p == std::path::Path::new("/dev/video2"))
        );
        assert!(CameraSource::parse_streamed("frames/", "--c").is_none());
    }

    #[test]
    fn a_cpf1_stream_is_read_and_its_opening_noted() {
        let stop = Arc::new(AtomicBool::new(false));
        let server = CameraServer::bind("127.0.0.1:0", stop.clone()).unwrap();
        let addr = server.local_addr().to_string();
        let latest = Arc::new(Latest::default());
        let clock: SharedClock = Arc::new(WallClock::start());
        start_camera(CameraSource::Tcp(addr), latest.clone(), clock, 30.0, stop.clone(), "down").unwrap();
        let t0 = Instant::now();
        let mut got = None;
        while got.is_none() && t0.elapsed() < Duration::from_secs(10) {
            server.broadcast(77, &RgbImage::new(4, 2));
            got = latest.take_newer(0, Duration::from_millis(50));
        }
        let f = got.expect("a frame over CPF1");
        assert_eq!((f.image.width, f.src_t_us), (4, Some(77)));
        assert_eq!(latest.take_notes()[0]["event"], "opened");
        stop.store(true, Ordering::Relaxed);
    }
}
