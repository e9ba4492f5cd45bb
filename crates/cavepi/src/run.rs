//! `cavepi run`: the CavePI autonomy against a vehicle on the wire (the twin's `cavepi sitl`,
//! or ArduSub and a Ping2), on wall-clock time (docs/sitl.md).
//!
//! ```text
//!  camera thread:     tcp:HOST:PORT (CPF1 frames) | /dev/videoN (V4L2) | image folder | video (ffmpeg) -> latest frame
//!  perception thread: latest frame -> Detector (classical or ONNX) -> LineObservation -> channel
//!  sonar thread:      PingClient (udp:HOST:PORT) distance every 0.1 s -> channel
//!  main loop, 20 Hz:  observations -> Planner -> Guidance
//!                     Vehicle telemetry (ATTITUDE, SCALED_PRESSURE2) + ConfidenceGate(sonar) -> SensorFrame
//!                     Autopilot::step -> ActuatorCommand -> Vehicle (MANUAL_CONTROL 20 Hz, mode, arm, lights)
//! ```
//!
//! The perception, planner and autopilot are the same code the in-process twin runs; only the
//! clock (`Instant` since start) and the transport differ. There is no QR reader: the diver's
//! "arm" is given `--arm-after` seconds after the vehicle's telemetry arrives (the twin's
//! `arm_at_s`). Every hop is a line of `run-log.jsonl`. On Ctrl-C (SIGINT / SIGTERM), the end
//! of `--duration`, an error or the vehicle's heartbeat lost, the vehicle is shut down the
//! authors' way (lights off, sticks neutral, disarm); exit status 0, 1 (error), 3
//! (heartbeat lost) or 4 (the down camera's stream dropped and could not be re-opened).
//!
//! Faults (docs/vehicle.md): a streamed camera (`tcp:` or V4L2) is opened up to 10 times at
//! start and re-opened up to 5 times after each drop (the authors' numbers), every attempt a
//! `camera_event`; a sonar that stops answering gives `sonar_error` events, then
//! `sonar_silent` after 2 s, and the autopilot goes on with the last accepted bottom distance
//! (depth from pressure).

use crate::camera_stream;
use crate::perception::{expand_inputs, Detector, Input, ModelArgs, StageMs, VideoFrames};
use crate::ConfigArgs;
use anyhow::{anyhow, bail, Context, Result};
use cavepi_control::autopilot::Autopilot;
use cavepi_control::follower::{self, GroundFollower};
use cavepi_control::planner::Planner;
use cavepi_core::frames::Euler;
use cavepi_core::messages::{
    DiverCommand, Guidance, ImuReading, LineObservation, PressureReading, RgbImage, SensorFrame, SonarReading,
};
use cavepi_mavlink::{Command, LinkEvent, SubMode, Vehicle, VehicleConfig};
use cavepi_ping::{ConfidenceGate, PingClient};
use cavepi_sim::runner::ControllerKind;
use serde_json::json;
use std::io::Write;
use std::net::TcpStream;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

/// Exit status when the vehicle's heartbeat was lost (after the shutdown sequence).
pub(crate) const EXIT_HEARTBEAT_LOST: i32 = 3;
/// Exit status when the down camera could not be (re-)opened (after the shutdown sequence).
pub(crate) const EXIT_CAMERA_LOST: i32 = 4;
/// Open attempts of a streamed camera at start (the authors' 10).
const CAMERA_OPEN_ATTEMPTS: u32 = 10;
/// Pause between open attempts at start.
const CAMERA_OPEN_BACKOFF: Duration = Duration::from_millis(1000);
/// Re-open attempts after a streamed camera drops (the authors' 5), per drop.
const CAMERA_REOPEN_ATTEMPTS: u32 = 5;
/// Pause after the n-th failed re-open attempt: n times this (0.5, 1, 1.5, 2 s: 5 s in all, longer
/// than the link's 3 s heartbeat timeout, so a vehicle that goes away whole is a heartbeat loss).
const CAMERA_REOPEN_BACKOFF: Duration = Duration::from_millis(500);
/// A stream that sends nothing for this long has dropped.
const CAMERA_READ_TIMEOUT: Duration = Duration::from_secs(3);
/// Without an answer from the sonar for this long, it is reported silent (the autopilot keeps
/// the last accepted bottom distance and holds depth on pressure alone).
const SONAR_SILENT_AFTER_S: f64 = 2.0;

/// Flags of `cavepi run`.
#[derive(clap::Args)]
pub(crate) struct RunArgs {
    /// The vehicle's MAVLink connection: `udpout:HOST:PORT` (the twin's `cavepi sitl`, ArduSub
    /// SITL), `serial:/dev/ttyACM0:115200` (the Pixhawk), `udpin:`, `tcpout:`, `tcpin:`.
    #[arg(long, default_value = "udpout:127.0.0.1:14550")]
    mavlink: String,
    /// The Ping2: `udp:HOST:PORT` (the twin, a BlueOS bridge), `serial:/dev/ttyUSB0` (configured
    /// beforehand with stty, docs/sitl.md), or `none`.
    #[arg(long, default_value = "udp:127.0.0.1:12345")]
    sonar: String,
    /// The down camera: `tcp:HOST:PORT` (the twin's frame stream) or a V4L2 device
    /// (`/dev/videoN`, `v4l2:N`, `v4l2:PATH`; 640x480 at 30 fps), both opened up to 10 times at
    /// start and re-opened up to 5 times after a drop, then exit 4; or an image folder, image
    /// files or a video file.
    #[arg(long, default_value = "tcp:127.0.0.1:5600")]
    down_camera: String,
    /// The front camera, same forms; its frames are received and logged (no QR reader yet).
    #[arg(long)]
    front_camera: Option<String>,
    #[command(flatten)]
    model: ModelArgs,
    #[command(flatten)]
    config: ConfigArgs,
    /// Stop after this many seconds (default: until Ctrl-C).
    #[arg(long)]
    duration: Option<f64>,
    /// Seconds after the vehicle's first telemetry at which the diver's "arm" (QR 1) is given
    /// (default: the configuration's arm_at_s, 1 s).
    #[arg(long)]
    arm_after: Option<f64>,
    /// Playback rate of image folders and videos, frames/s (default: perception_rate_hz).
    #[arg(long)]
    camera_fps: Option<f64>,
    /// Output folder for run-log.jsonl.
    #[arg(long, default_value = "runs/run")]
    out: PathBuf,
    /// No status line.
    #[arg(long, short)]
    quiet: bool,
}

/// A received frame.
struct Frame {
    seq: u64,
    image: RgbImage,
    /// Our clock at receipt, s.
    t_recv_s: f64,
    /// The source's capture time, us (the twin's clock), if it has one.
    src_t_us: Option<u64>,
}

/// The latest frame of a camera and whether the source ended.
#[derive(Default)]
struct Latest {
    frame: Mutex<(Option<Frame>, Option<String>)>,
    cv: Condvar,
    /// Open / drop / re-open events for the run log, drained by the main loop.
    notes: Mutex<Vec<serde_json::Value>>,
    /// The source was lost for good (a stream that could not be re-opened), not just played out.
    gave_up: AtomicBool,
}

impl Latest {
    fn note(&self, v: serde_json::Value) {
        self.notes.lock().unwrap_or_else(|p| p.into_inner()).push(v);
    }
    fn take_notes(&self) -> Vec<serde_json::Value> {
        std::mem::take(&mut *self.notes.lock().unwrap_or_else(|p| p.into_inner()))
    }
    fn put(&self, f: Frame) {
        self.frame.lock().unwrap_or_else(|p| p.into_inner()).0 = Some(f);
        self.cv.notify_all();
    }
    fn end(&self, why: String) {
        self.frame.lock().unwrap_or_else(|p| p.into_inner()).1 = Some(why);
        self.cv.notify_all();
    }
    /// Waits up to `timeout` for a frame newer than `after`; takes it.
    fn take_newer(&self, after: u64, timeout: Duration) -> Option<Frame> {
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
    fn ended(&self) -> Option<String> {
        self.frame.lock().unwrap_or_else(|p| p.into_inner()).1.clone()
    }
}

/// Where frames come from.
enum CameraSource {
    Tcp(String),
    /// A V4L2 capture device (cavepi-v4l2), by path.
    V4l2(PathBuf),
    Files(Vec<Input>),
}

impl CameraSource {
    /// The source as the user named it, for messages.
    fn describe(&self) -> String {
        match self {
            CameraSource::Tcp(addr) => format!("tcp:{addr}"),
            CameraSource::V4l2(dev) => dev.display().to_string(),
            CameraSource::Files(_) => "files".into(),
        }
    }
}

/// An open streamed camera: a CPF1 connection or a V4L2 device.
enum Stream {
    Tcp(TcpStream),
    V4l2(Box<cavepi_v4l2::Camera>),
}

impl Stream {
    /// Opens a streamed source (not `Files`).
    fn open(src: &CameraSource) -> Result<Self> {
        match src {
            CameraSource::Tcp(addr) => open_tcp(addr).map(Stream::Tcp),
            // the error text names the device and the ioctl (its source is already in it)
            CameraSource::V4l2(dev) => cavepi_v4l2::Camera::open(dev, &cavepi_v4l2::Config::default())
                .map(|c| Stream::V4l2(Box::new(c)))
                .map_err(|e| anyhow!("{e}")),
            CameraSource::Files(_) => bail!("not a streamed source"),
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

fn parse_camera(src: &str, flag: &str) -> Result<CameraSource> {
    if let Some(addr) = src.strip_prefix("tcp:") {
        if addr.is_empty() {
            bail!("{flag} {src}: expected tcp:HOST:PORT");
        }
        return Ok(CameraSource::Tcp(addr.to_string()));
    }
    if src.starts_with("/dev/video") || src.starts_with("v4l2:") {
        let spec = src.strip_prefix("v4l2:").unwrap_or(src);
        let dev = cavepi_v4l2::device_path(spec).map_err(|e| anyhow!("{flag} {src}: {e}"))?;
        return Ok(CameraSource::V4l2(dev));
    }
    let inputs = expand_inputs(&[PathBuf::from(src)]).with_context(|| format!("{flag} {src}"))?;
    Ok(CameraSource::Files(inputs))
}

/// Spawns the thread that fills `latest` from `src`.
fn start_camera(
    src: CameraSource,
    latest: Arc<Latest>,
    t0: Instant,
    fps: f64,
    stop: Arc<AtomicBool>,
    name: &str,
) -> Result<()> {
    let name = name.to_string();
    std::thread::Builder::new().name(format!("camera-{name}")).spawn(move || {
        let res = (|| -> Result<()> {
            let mut seq = 0u64;
            match src {
                streamed @ (CameraSource::Tcp(_) | CameraSource::V4l2(_)) => {
                    // the authors' camera node: 10 attempts at start, 5 after each drop
                    let (mut attempts, mut backoff, mut reopen) = (CAMERA_OPEN_ATTEMPTS, CAMERA_OPEN_BACKOFF, false);
                    loop {
                        let mut stream = None;
                        for attempt in 1..=attempts {
                            if stop.load(Ordering::Relaxed) {
                                return Ok(());
                            }
                            match Stream::open(&streamed) {
                                Ok(s) => {
                                    let event = if reopen { "reopened" } else { "opened" };
                                    latest.note(json!({ "event": event, "attempt": attempt }));
                                    stream = Some(s);
                                    break;
                                }
                                Err(e) => {
                                    latest.note(json!({ "event": "open_failed", "attempt": attempt, "of": attempts,
                                        "error": format!("{e:#}") }));
                                    if attempt < attempts {
                                        sleep_unless(&stop, if reopen { backoff * attempt } else { backoff });
                                    }
                                }
                            }
                        }
                        let Some(mut s) = stream else {
                            latest.gave_up.store(true, Ordering::Relaxed);
                            bail!("{}: no stream after {attempts} open attempts", streamed.describe());
                        };
                        let why = loop {
                            if stop.load(Ordering::Relaxed) {
                                return Ok(());
                            }
                            match s.read() {
                                Ok(Some((src_t_us, image))) => {
                                    seq += 1;
                                    let t_recv_s = t0.elapsed().as_secs_f64();
                                    latest.put(Frame { seq, image, t_recv_s, src_t_us });
                                }
                                Ok(None) => break "the stream ended".to_string(),
                                Err(e) => break format!("{e:#}"),
                            }
                        };
                        latest.note(json!({ "event": "dropped", "why": why }));
                        (attempts, backoff, reopen) = (CAMERA_REOPEN_ATTEMPTS, CAMERA_REOPEN_BACKOFF, true);
                    }
                }
                CameraSource::Files(inputs) => {
                    let period = Duration::from_secs_f64(1.0 / fps);
                    let mut next = Instant::now();
                    let mut emit = |image: RgbImage| {
                        std::thread::sleep(next.saturating_duration_since(Instant::now()));
                        next += period;
                        seq += 1;
                        latest.put(Frame { seq, image, t_recv_s: t0.elapsed().as_secs_f64(), src_t_us: None });
                        !stop.load(Ordering::Relaxed)
                    };
                    for inp in inputs {
                        match inp {
                            Input::Image(p) => {
                                if !emit(cavepi_eval::images::load_rgb(&p)?) {
                                    return Ok(());
                                }
                            }
                            Input::Video(p) => {
                                let mut v = VideoFrames::open(&p)?;
                                while let Some(img) = v.next_frame()? {
                                    if !emit(img) {
                                        return Ok(());
                                    }
                                }
                            }
                        }
                    }
                    bail!("the last frame was played");
                }
            }
        })();
        latest.end(match res {
            Ok(()) => "stopped".into(),
            Err(e) => format!("{e:#}"),
        });
    })?;
    Ok(())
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

/// What the perception thread hands to the main loop.
struct Perceived {
    obs: LineObservation,
    seq: u64,
    src_t_us: Option<u64>,
    stages: StageMs,
}

enum SonarMsg {
    Reading(SonarReading),
    Error(String),
}

fn start_sonar(url: &str, t0: Instant, tx: mpsc::Sender<SonarMsg>, stop: Arc<AtomicBool>) -> Result<bool> {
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
        let period = Duration::from_millis(100);
        let mut next = Instant::now();
        while !stop.load(Ordering::Relaxed) {
            let t = t0.elapsed().as_secs_f64();
            let msg = match poll(t) {
                Ok(r) => SonarMsg::Reading(r),
                Err(e) => SonarMsg::Error(e.to_string()),
            };
            if tx.send(msg).is_err() {
                return;
            }
            next += period;
            std::thread::sleep(next.saturating_duration_since(Instant::now()));
        }
    })?;
    Ok(true)
}

/// Why the loop ended.
#[derive(Debug, PartialEq)]
enum End {
    Duration,
    Interrupted,
    HeartbeatLost,
    /// The down camera dropped and could not be re-opened.
    CameraLost,
}

struct Log {
    w: std::io::BufWriter<std::fs::File>,
    path: PathBuf,
    err: Option<std::io::Error>,
}

impl Log {
    fn put(&mut self, t_s: f64, hop: &str, data: serde_json::Value) {
        let line = json!({ "t_s": (t_s * 1e4).round() / 1e4, "hop": hop, "data": data });
        if let Err(e) = writeln!(self.w, "{line}") {
            self.err.get_or_insert(e);
        }
    }
    fn finish(mut self) -> Result<()> {
        let r = self.w.flush();
        if let Some(e) = self.err.take() {
            return Err(e).with_context(|| format!("cannot write {}", self.path.display()));
        }
        r.with_context(|| format!("cannot write {}", self.path.display()))
    }
}

pub(crate) fn run(a: RunArgs) -> Result<()> {
    let cfg = a.config.load(&[])?;
    if let Some(d) = a.duration {
        if d.is_nan() || d <= 0.0 {
            bail!("--duration {d}: must be > 0 s");
        }
    }
    let fps = a.camera_fps.unwrap_or(cfg.perception_rate_hz);
    if fps.is_nan() || fps <= 0.0 || fps > 120.0 {
        bail!("--camera-fps {fps}: must be in (0, 120]");
    }
    let arm_after_s = a.arm_after.unwrap_or(cfg.arm_at_s);
    if arm_after_s.is_nan() || arm_after_s < 0.0 {
        bail!("--arm-after {arm_after_s}: must be >= 0 s");
    }
    let det: Detector = if a.model.model.is_none() {
        let mut c = cfg.perception.classical_detector();
        c.kind = a.model.classical.unwrap_or(c.kind);
        Detector::Classical(c)
    } else {
        a.model.load()?
    };
    let down = parse_camera(&a.down_camera, "--down-camera")?;
    let front = a.front_camera.as_deref().map(|s| parse_camera(s, "--front-camera")).transpose()?;
    std::fs::create_dir_all(&a.out).with_context(|| format!("cannot create {}", a.out.display()))?;
    let path = a.out.join("run-log.jsonl");
    let file = std::fs::File::create(&path).with_context(|| format!("cannot create {}", path.display()))?;
    let mut log = Log { w: std::io::BufWriter::new(file), path, err: None };

    let stop = Arc::new(AtomicBool::new(false));
    let interrupted = Arc::new(AtomicBool::new(false));
    {
        let i = interrupted.clone();
        ctrlc::set_handler(move || i.store(true, Ordering::Relaxed)).context("cannot install the Ctrl-C handler")?;
    }
    let t0 = Instant::now();
    log.put(
        0.0,
        "start",
        json!({ "mavlink": a.mavlink, "sonar": a.sonar, "down_camera": a.down_camera,
        "front_camera": a.front_camera, "detector": det.describe(), "arm_after_s": arm_after_s,
        "controller": cfg.controller.as_str() }),
    );

    // sensors first (they retry), then the vehicle
    let latest = Arc::new(Latest::default());
    start_camera(down, latest.clone(), t0, fps, stop.clone(), "down")?;
    let front_latest = Arc::new(Latest::default());
    if let Some(f) = front {
        start_camera(f, front_latest.clone(), t0, fps, stop.clone(), "front")?;
    }
    let (sonar_tx, sonar_rx) = mpsc::channel();
    let have_sonar = start_sonar(&a.sonar, t0, sonar_tx, stop.clone())?;

    let (obs_tx, obs_rx) = mpsc::channel::<Result<Perceived, String>>();
    {
        let (latest, stop) = (latest.clone(), stop.clone());
        let contours = cfg.perception.contours;
        let frac = cfg.perception.forward_roi_frac;
        std::thread::Builder::new().name("perception".into()).spawn(move || {
            let mut last = 0u64;
            while !stop.load(Ordering::Relaxed) {
                let Some(f) = latest.take_newer(last, Duration::from_millis(100)) else {
                    if latest.ended().is_some() {
                        return;
                    }
                    continue;
                };
                last = f.seq;
                let mut stages = StageMs::default();
                let res = det.observe(&f.image, &contours, frac, f.t_recv_s, &mut stages).map(|(_, mut obs)| {
                    obs.t_s = t0.elapsed().as_secs_f64();
                    Perceived { obs, seq: f.seq, src_t_us: f.src_t_us, stages }
                });
                if obs_tx.send(res.map_err(|e| format!("{e:#}"))).is_err() {
                    return;
                }
            }
        })?;
    }

    eprintln!("connecting to {} ...", a.mavlink);
    let vehicle = Vehicle::connect(&a.mavlink, VehicleConfig::default())
        .with_context(|| format!("--mavlink {}: no vehicle", a.mavlink))?;
    log.put(t0.elapsed().as_secs_f64(), "link", json!({ "connected": vehicle.url() }));
    eprintln!("vehicle found on {}", vehicle.url());

    let res = control_loop(
        &a,
        &cfg,
        &vehicle,
        &mut log,
        t0,
        &obs_rx,
        &sonar_rx,
        have_sonar,
        &latest,
        &front_latest,
        &interrupted,
        arm_after_s,
    );
    stop.store(true, Ordering::Relaxed);
    if !a.quiet {
        eprintln!();
    }
    // always: lights off, sticks neutral, disarm
    let t = t0.elapsed().as_secs_f64();
    log.put(t, "shutdown", json!({ "why": match &res { Ok(e) => format!("{e:?}"), Err(e) => format!("{e:#}") } }));
    eprintln!("shutting down the vehicle: lights off, sticks neutral, disarm");
    let shut = vehicle.shutdown();
    let t = t0.elapsed().as_secs_f64();
    log.put(t, "shutdown_done", json!({ "ok": shut.is_ok(), "error": shut.as_ref().err().map(|e| e.to_string()) }));
    log.finish()?;
    match res {
        Ok(End::HeartbeatLost) => {
            eprintln!(
                "run: the vehicle's heartbeat was lost; shutdown {} (exit {EXIT_HEARTBEAT_LOST})",
                if shut.is_ok() { "acknowledged" } else { "not acknowledged" }
            );
            std::process::exit(EXIT_HEARTBEAT_LOST);
        }
        Ok(End::CameraLost) => {
            eprintln!(
                "run: the down camera is gone; shutdown {} (exit {EXIT_CAMERA_LOST})",
                if shut.is_ok() { "acknowledged" } else { "not acknowledged" }
            );
            std::process::exit(EXIT_CAMERA_LOST);
        }
        Ok(end) => {
            shut.context("shutdown")?;
            eprintln!("run: ended ({end:?}); the vehicle is disarmed");
            Ok(())
        }
        Err(e) => Err(e),
    }
}

#[allow(clippy::too_many_arguments)]
fn control_loop(
    a: &RunArgs,
    cfg: &cavepi_sim::runner::RunConfig,
    vehicle: &Vehicle,
    log: &mut Log,
    t0: Instant,
    obs_rx: &mpsc::Receiver<Result<Perceived, String>>,
    sonar_rx: &mpsc::Receiver<SonarMsg>,
    have_sonar: bool,
    latest: &Latest,
    front_latest: &Latest,
    interrupted: &AtomicBool,
    arm_after_s: f64,
) -> Result<End> {
    let mut ap_cfg = cfg.autopilot;
    if let Some(d) = cfg.target_depth_m {
        ap_cfg.depth_target_m = d;
    }
    let mut autopilot = Autopilot::new(ap_cfg);
    let mut planner = Planner::new(cfg.planner);
    // controller = "ours" (docs/follower.md): the follower fits the line on the floor with the
    // attitude at capture (from the ATTITUDE history) and replaces the horizontal sticks
    let ours = cfg.controller == ControllerKind::Ours;
    let mut ground = GroundFollower::new(cfg.follower);
    let cam = cfg.sensors.down_camera.pinhole();
    let mut att_hist: std::collections::VecDeque<(f64, Euler)> = std::collections::VecDeque::new();
    let mut gate = ConfidenceGate::new(cfg.autopilot.sonar_min_confidence_pct);
    let period = Duration::from_secs_f64(cfg.control_period_s);
    let mut next_tick = Instant::now();
    let mut telemetry_since: Option<f64> = None;
    let mut armed_by_diver = false;
    let mut last_status = Instant::now();
    let tty = std::io::IsTerminal::is_terminal(&std::io::stderr());
    let (mut frames, mut sonar_errors) = (0u64, 0u64);
    let mut last_sonar_err: Option<String> = None;
    // sonar silence: time of the last answer (or of the start), and whether it was reported
    let (mut sonar_heard_s, mut sonar_silent) = (t0.elapsed().as_secs_f64(), false);
    let mut camera_end_logged = false;
    let mut front_seen = 0u64;
    loop {
        std::thread::sleep(next_tick.saturating_duration_since(Instant::now()));
        next_tick += period;
        let t = t0.elapsed().as_secs_f64();
        if interrupted.load(Ordering::Relaxed) {
            return Ok(End::Interrupted);
        }
        if a.duration.is_some_and(|d| t >= d) {
            return Ok(End::Duration);
        }
        for e in vehicle.take_events() {
            log.put(t, "link_event", json!(format!("{e:?}")));
            if let LinkEvent::HeartbeatLost { last_heard_s, .. } = e {
                eprintln!("\nrun: no heartbeat from the vehicle since t = {last_heard_s:.1} s");
                return Ok(End::HeartbeatLost);
            }
        }
        if let Some(why) = vehicle.closed_reason() {
            bail!("the MAVLink link closed: {why}");
        }
        for (cam, name) in [(latest, "down"), (front_latest, "front")] {
            for n in cam.take_notes() {
                eprintln!("\nrun: {name} camera: {n}");
                log.put(t, "camera_event", json!({ "camera": name, "note": n }));
            }
        }
        if let Some(why) = latest.ended() {
            if !camera_end_logged {
                camera_end_logged = true;
                log.put(t, "camera_end", json!(why));
                eprintln!("\nrun: down camera: {why}");
            }
            if latest.gave_up.load(Ordering::Relaxed) {
                return Ok(End::CameraLost);
            }
        }
        if let Some(f) = front_latest.take_newer(front_seen, Duration::ZERO) {
            front_seen = f.seq;
            log.put(t, "front_frame_in", json!({ "seq": f.seq, "src_t_us": f.src_t_us, "t_recv_s": f.t_recv_s }));
        }

        // perception -> planner
        let mut guidance: Option<Guidance> = None;
        while let Ok(p) = obs_rx.try_recv() {
            let p = p.map_err(|e| anyhow!("perception failed: {e}"))?;
            frames += 1;
            log.put(
                t,
                "frame_in",
                json!({ "seq": p.seq, "src_t_us": p.src_t_us, "t_recv_s": p.obs.t_capture_s,
                    "width": p.obs.width_px, "height": p.obs.height_px }),
            );
            log.put(
                t,
                "observation",
                json!({ "seq": p.seq, "t_capture_s": p.obs.t_capture_s, "t_s": p.obs.t_s,
                    "contours": p.obs.contours, "regions": p.obs.regions, "stages_ms": p.stages }),
            );
            let mut g = planner.step(&p.obs);
            if ours {
                if (p.obs.width_px, p.obs.height_px) != (cam.width_px, cam.height_px) {
                    bail!(
                        "controller \"ours\" projects the mask with the down camera's intrinsics ({}x{}, \
                         sensors.down_camera), but the camera sends {}x{} frames: set them with --set or --config",
                        cam.width_px,
                        cam.height_px,
                        p.obs.width_px,
                        p.obs.height_px
                    );
                }
                // the attitude at capture: the last ATTITUDE received before the frame
                if let Some(&(_, att_c)) = att_hist.iter().rev().find(|(ta, _)| *ta <= p.obs.t_capture_s) {
                    let range_m = gate.last_good().map(|s| s.distance_mm as f64 / 1000.0);
                    let update = ground.observe(&p.obs, &cam, att_c, range_m);
                    follower::merge_guidance(&mut g, autopilot.phase(), update);
                    log.put(t, "follower_frame", json!(update));
                }
            }
            log.put(t, "guidance", serde_json::to_value(g)?);
            guidance = Some(g);
        }
        // sonar -> gate
        while let Ok(m) = sonar_rx.try_recv() {
            match m {
                SonarMsg::Reading(r) => {
                    sonar_heard_s = t;
                    if sonar_silent {
                        sonar_silent = false;
                        log.put(t, "sonar_back", json!({ "reading": r }));
                        eprintln!("\nrun: the sonar answers again");
                    }
                    let o = gate.update(r);
                    log.put(t, "sonar", json!({ "reading": r, "accepted": o.accepted }));
                }
                SonarMsg::Error(e) => {
                    sonar_errors += 1;
                    if last_sonar_err.as_deref() != Some(e.as_str()) {
                        log.put(t, "sonar_error", json!(e));
                    }
                    last_sonar_err = Some(e);
                }
            }
        }

        if have_sonar && !sonar_silent && t - sonar_heard_s > SONAR_SILENT_AFTER_S {
            sonar_silent = true;
            let kept = gate.last_good();
            log.put(t, "sonar_silent", json!({ "since_s": sonar_heard_s, "kept": kept }));
            eprintln!(
                "\nrun: the sonar has not answered for {SONAR_SILENT_AFTER_S} s; depth hold goes on on pressure, \
                 bottom clearance on the last accepted reading"
            );
        }

        // telemetry -> sensor frame
        let tel = vehicle.telemetry();
        let (Some(att), Some(press)) = (tel.attitude, tel.pressure) else {
            vehicle.set_manual(cavepi_core::messages::ManualControl::NEUTRAL, 0);
            continue;
        };
        let since = *telemetry_since.get_or_insert(t);
        let attitude = Euler::new(att.roll_rad, att.pitch_rad, att.yaw_rad);
        if att_hist.back().is_none_or(|(ta, _)| *ta < t) {
            att_hist.push_back((t, attitude));
        }
        while att_hist.front().is_some_and(|(ta, _)| *ta < t - 5.0) {
            att_hist.pop_front();
        }
        let frame = SensorFrame {
            t_s: t,
            imu: ImuReading {
                t_s: att.t_s,
                attitude,
                rates_body_rps: [att.roll_rate_rps, att.pitch_rate_rps, att.yaw_rate_rps],
            },
            pressure: PressureReading { t_s: press.t_s, press_abs_hpa: press.press_abs_hpa },
            sonar: gate.last_good(),
        };
        log.put(t, "telemetry", serde_json::to_value(frame)?);
        let diver = if !armed_by_diver && t >= since + arm_after_s {
            armed_by_diver = true;
            DiverCommand::Arm
        } else {
            DiverCommand::Keep
        };

        // autopilot -> vehicle
        let mut cmd = autopilot.step(t, &frame, guidance.as_ref(), diver);
        if ours {
            follower::steer(&mut ground, &mut cmd, &frame.imu, autopilot.phase(), autopilot.tracking());
        }
        vehicle.set_manual(cmd.manual, 0);
        if let Some(m) = cmd.mode {
            vehicle.request(Command::SetMode(SubMode::from(m)));
        }
        if let Some(arm) = cmd.arm {
            vehicle.request(Command::Arm(arm));
        }
        if let Some(on) = cmd.lights_on {
            // the same two outputs and pulse widths as Vehicle::set_lights, without blocking
            for output in [9u8, 10] {
                vehicle.request(Command::SetServo { output, pwm_us: if on { 1900 } else { 1100 } });
            }
        }
        let status = autopilot.status();
        log.put(t, "command", json!({ "command": cmd, "status": status }));

        if !a.quiet && last_status.elapsed() >= Duration::from_millis(if tty { 250 } else { 5000 }) {
            last_status = Instant::now();
            let hb = tel.heartbeat;
            let line = format!(
                "run t {:6.1} s | {:?} {:8} | psi {:>6} | depth {:.3} m | sonar {} | link {} {} hb {:.1} s ago | frames {}{}",
                t,
                status.phase,
                status.tracking.name(),
                status.psi_deg.map_or("-".into(), |p| format!("{p:+.1}")),
                status.depth_m,
                if !have_sonar {
                    "off".to_string()
                } else {
                    gate.last_good().map_or("-".into(), |s| format!("{:.2} m {}%", s.distance_mm as f64 / 1e3, s.confidence_pct))
                },
                if hb.is_some_and(|h| h.armed) { "ARMED" } else { "disarmed" },
                hb.and_then(|h| h.mode).map_or("?", |m| m.name()),
                hb.map_or(f64::NAN, |h| vehicle.now_s() - h.t_s),
                frames,
                if sonar_errors > 0 { format!(" | sonar errors {sonar_errors}") } else { String::new() },
            );
            if tty {
                eprint!("\r{line}   ");
            } else {
                eprintln!("{line}");
            }
        }
    }
}
