//! `cavepi run`: the CavePI autonomy against a vehicle on the wire (the twin's `cavepi sitl`,
//! or ArduSub and a Ping2), on wall-clock time (docs/sitl.md).
//!
//! This is argument parsing, wiring and exit codes; the runtime is `cavepi_vehicle` (camera
//! sources with their retries, the sonar reader, the perception thread, the control loop, the
//! run log) and every decision is `cavepi_autonomy::Autonomy::step`, the step the twin's
//! lockstep runner calls.
//!
//! There is no QR reader: the diver's "arm" is given `--arm-after` seconds after the
//! vehicle's telemetry arrives (the twin's `arm_at_s`). Every hop is a line of
//! `run-log.jsonl`, the first with the effective configuration. On Ctrl-C (SIGINT / SIGTERM),
//! the end of `--duration`, an error or the vehicle's heartbeat lost, the vehicle is shut down
//! the authors' way (lights off, sticks neutral, disarm); exit status 0, 1 (error), 3
//! (heartbeat lost) or 4 (the down camera's stream dropped and could not be re-opened).
//!
//! Faults (docs/vehicle.md): a streamed camera (`tcp:` or V4L2) is opened up to 10 times at
//! start and re-opened up to 5 times after each drop (the authors' numbers), every attempt a
//! `camera_event`; a sonar that stops answering gives `sonar_error` events, then
//! `sonar_silent` after 2 s, and the autopilot goes on with the last accepted bottom distance
//! (depth from pressure).

use crate::perception::ModelArgs;
use crate::survey::{finish_vehicle_survey, BackgroundSurvey};
use crate::ConfigArgs;
use anyhow::{bail, Context, Result};
use cavepi_autonomy::{Autonomy, Perception};
use cavepi_core::messages::RgbImage;
use cavepi_eval::video::{expand_inputs, InputFrames};
use cavepi_mavlink::{Vehicle, VehicleConfig};
use cavepi_ros2::record::{FrameFormat, RecordMeta, Recorder, Source};
use cavepi_sim::runner::RunConfig;
use cavepi_vehicle::{
    start_camera, start_perception, start_sonar, CameraSource, End, FramePlayer, Latest, LoopConfig, LoopInputs,
    Observers, RunLog, SharedClock, SharedObserver, WallClock,
};
use serde_json::json;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::sync::Arc;
use std::sync::Mutex;

/// Exit status when the vehicle's heartbeat was lost (after the shutdown sequence).
pub(crate) const EXIT_HEARTBEAT_LOST: i32 = 3;
/// Exit status when the down camera could not be (re-)opened (after the shutdown sequence).
pub(crate) const EXIT_CAMERA_LOST: i32 = 4;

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
    /// Write a dive record into <out>/dive/: a rosbag2 directory (metadata.yaml and an MCAP
    /// file) of the processed frames, overlays, observations, sensors, decisions, commands and
    /// events, stamped with UNIX time (docs/record.md).
    #[arg(long)]
    mcap: bool,
    /// How the record stores camera frames: `jpeg` (small) or `png` (lossless).
    #[arg(long, default_value = "jpeg", requires = "mcap")]
    mcap_frames: FrameFormat,
    /// Serve the record's channels live over the Foxglove WebSocket protocol on HOST:PORT
    /// (e.g. 127.0.0.1:8765); with or without --mcap.
    #[arg(long, value_name = "HOST:PORT")]
    foxglove: Option<String>,
    /// No status line.
    #[arg(long, short)]
    quiet: bool,
}

/// Image files and videos, in order, as a camera.
struct Files(InputFrames);

impl FramePlayer for Files {
    fn next_frame(&mut self) -> Result<Option<RgbImage>> {
        Ok(self.0.next_frame()?)
    }
}

/// A camera flag: a stream (`tcp:`, V4L2) or files.
pub(crate) fn parse_camera(src: &str, flag: &str) -> Result<CameraSource> {
    if let Some(streamed) = CameraSource::parse_streamed(src, flag) {
        return streamed;
    }
    let inputs = expand_inputs(&[PathBuf::from(src)]).with_context(|| format!("{flag} {src}"))?;
    Ok(CameraSource::Player(Box::new(Files(InputFrames::new(inputs)))))
}

/// The down camera's perception as the flags and the configuration ask: a description of the
/// detector, the `Perception` and the network, if one.
pub(crate) fn perception_from(
    cfg: &RunConfig,
    model: &ModelArgs,
) -> Result<(String, Perception, Option<cavepi_vehicle::BoxedSegmentation>)> {
    let mut classical = cfg.autonomy.perception.classical_detector();
    classical.kind = model.classical.unwrap_or(classical.kind);
    let (detector, segmenter) = if model.model.is_some() {
        let det = model.load()?;
        (det.describe(), Some(Box::new(det) as _))
    } else {
        (classical.describe(), None)
    };
    Ok((detector, Perception::with_classical(&cfg.autonomy.perception, classical), segmenter))
}

/// The playback rate of files: `--camera-fps`, else the configuration's perception rate.
pub(crate) fn camera_fps(flag: Option<f64>, cfg: &RunConfig) -> Result<f64> {
    let fps = flag.unwrap_or(cfg.perception_rate_hz);
    if fps.is_nan() || fps <= 0.0 || fps > 120.0 {
        bail!("--camera-fps {fps}: must be in (0, 120]");
    }
    Ok(fps)
}

/// `--duration`, checked.
pub(crate) fn check_duration(d: Option<f64>) -> Result<()> {
    if let Some(d) = d {
        if d.is_nan() || d <= 0.0 {
            bail!("--duration {d}: must be > 0 s");
        }
    }
    Ok(())
}

/// Sets `interrupted` on Ctrl-C (SIGINT / SIGTERM).
pub(crate) fn on_ctrl_c() -> Result<Arc<AtomicBool>> {
    let interrupted = Arc::new(AtomicBool::new(false));
    let i = interrupted.clone();
    ctrlc::set_handler(move || i.store(true, Ordering::Relaxed)).context("cannot install the Ctrl-C handler")?;
    Ok(interrupted)
}

/// Connects to the vehicle, logging it.
pub(crate) fn connect(url: &str, clock: &SharedClock, log: &mut RunLog) -> Result<Vehicle> {
    eprintln!("connecting to {url} ...");
    let vehicle =
        Vehicle::connect(url, VehicleConfig::default()).with_context(|| format!("--mavlink {url}: no vehicle"))?;
    log.put(clock.now_s(), "link", json!({ "connected": vehicle.url() }));
    eprintln!("vehicle found on {}", vehicle.url());
    Ok(vehicle)
}

/// The autonomy of a run configuration (with its target depth), and the loop's settings.
pub(crate) fn autonomy_from(
    cfg: &RunConfig,
    duration_s: Option<f64>,
    arm_after_s: f64,
    have_sonar: bool,
    quiet: bool,
) -> (Autonomy, LoopConfig) {
    let mut autonomy_cfg = cfg.autonomy.clone();
    if let Some(d) = cfg.target_depth_m {
        autonomy_cfg.autopilot.depth_target_m = d;
    }
    let autonomy = Autonomy::new(&autonomy_cfg, cfg.sensors.down_camera.pinhole());
    let loop_cfg = LoopConfig {
        period_s: cfg.control_period_s,
        duration_s,
        arm_after_s,
        sonar_min_confidence_pct: autonomy_cfg.autopilot.sonar_min_confidence_pct,
        have_sonar,
        quiet,
    };
    (autonomy, loop_cfg)
}

/// `--arm-after`, else the configuration's `arm_at_s`, checked.
pub(crate) fn arm_after_s(flag: Option<f64>, cfg: &RunConfig) -> Result<f64> {
    let s = flag.unwrap_or(cfg.arm_at_s);
    if s.is_nan() || s < 0.0 {
        bail!("--arm-after {s}: must be >= 0 s");
    }
    Ok(s)
}

/// After the control loop, whatever ended it: lights off, sticks neutral, disarm, logged; then
/// the exit status (3: heartbeat lost, 4: down camera lost) or the loop's error. `who` names
/// the program in messages (`run`).
pub(crate) fn shut_down(
    who: &str,
    vehicle: Vehicle,
    clock: &SharedClock,
    mut log: RunLog,
    res: Result<End>,
    quiet: bool,
    after_disarm: &mut dyn FnMut(),
) -> Result<()> {
    if !quiet {
        eprintln!();
    }
    let t = clock.now_s();
    log.put(t, "shutdown", json!({ "why": match &res { Ok(e) => format!("{e:?}"), Err(e) => format!("{e:#}") } }));
    eprintln!("shutting down the vehicle: lights off, sticks neutral, disarm");
    let shut = vehicle.shutdown();
    let t = clock.now_s();
    log.put(t, "shutdown_done", json!({ "ok": shut.is_ok(), "error": shut.as_ref().err().map(|e| e.to_string()) }));
    log.finish()?;
    after_disarm();
    let acked = if shut.is_ok() { "acknowledged" } else { "not acknowledged" };
    match res {
        Ok(End::HeartbeatLost) => {
            eprintln!("{who}: the vehicle's heartbeat was lost; shutdown {acked} (exit {EXIT_HEARTBEAT_LOST})");
            std::process::exit(EXIT_HEARTBEAT_LOST);
        }
        Ok(End::CameraLost) => {
            eprintln!("{who}: the down camera is gone; shutdown {acked} (exit {EXIT_CAMERA_LOST})");
            std::process::exit(EXIT_CAMERA_LOST);
        }
        Ok(end) => {
            shut.context("shutdown")?;
            eprintln!("{who}: ended ({end:?}); the vehicle is disarmed");
            Ok(())
        }
        Err(e) => Err(e),
    }
}

pub(crate) fn run(a: RunArgs) -> Result<()> {
    let cfg = a.config.load(&[])?;
    check_duration(a.duration)?;
    let fps = camera_fps(a.camera_fps, &cfg)?;
    let arm_after_s = arm_after_s(a.arm_after, &cfg)?;
    let (detector, perception, segmenter) = perception_from(&cfg, &a.model)?;
    let down = parse_camera(&a.down_camera, "--down-camera")?;
    let front = a.front_camera.as_deref().map(|s| parse_camera(s, "--front-camera")).transpose()?;
    std::fs::create_dir_all(&a.out).with_context(|| format!("cannot create {}", a.out.display()))?;
    let mut log = RunLog::create(&a.out.join("run-log.jsonl"))?;

    let stop = Arc::new(AtomicBool::new(false));
    let interrupted = on_ctrl_c()?;
    let clock: SharedClock = Arc::new(WallClock::start());
    log.put(
        0.0,
        "start",
        json!({ "mavlink": a.mavlink, "sonar": a.sonar, "down_camera": a.down_camera,
        "front_camera": a.front_camera, "detector": detector, "arm_after_s": arm_after_s,
        "controller": cfg.autonomy.controller.as_str(), "config": cfg }),
    );

    // sensors first (they retry), then the vehicle
    let latest = Arc::new(Latest::default());
    start_camera(down, latest.clone(), clock.clone(), fps, stop.clone(), "down")?;
    let front_latest = Arc::new(Latest::default());
    if let Some(f) = front {
        start_camera(f, front_latest.clone(), clock.clone(), fps, stop.clone(), "front")?;
    }
    let (sonar_tx, sonar_rx) = mpsc::channel();
    let have_sonar = start_sonar(&a.sonar, clock.clone(), sonar_tx, stop.clone())?;
    // the record's times are UNIX times: the wall clock's epoch is now, less its reading
    let epoch_unix_s = cavepi_ros2::msg::Time::now().as_secs_f64() - clock.now_s();
    let meta = RecordMeta {
        host: "run".into(),
        config: serde_json::to_value(&cfg)?,
        perception: detector.clone(),
        frames: a.mcap_frames,
    };
    let record = crate::report::RecordArgs {
        dir: a.mcap.then(|| a.out.join("dive")),
        frames: a.mcap_frames,
        foxglove: a.foxglove.clone(),
        foxglove_wait_s: 0.0,
        sources: if a.front_camera.is_some() {
            &[Source::Camera, Source::FrontCamera, Source::Frames, Source::Ticks]
        } else {
            &[Source::Camera, Source::Frames, Source::Ticks]
        },
        // the control loop never waits for its record
        lossy: true,
    };
    let recorder = record.outputs()?.map(|o| Recorder::create_with(o, epoch_unix_s, &meta)).transpose()?;
    let recorder = recorder.map(|r| Arc::new(Mutex::new(r)));
    // the dive's survey beside the loops, never holding them up (docs/survey.md)
    let survey = Arc::new(Mutex::new(BackgroundSurvey::start(&cfg, true)?));
    let mut observers: Vec<SharedObserver> = vec![survey.clone()];
    if let Some(r) = &recorder {
        observers.push(r.clone());
    }
    let observer: Option<SharedObserver> = Some(Arc::new(Mutex::new(Observers(observers))));
    let (obs_tx, obs_rx) = mpsc::channel();
    start_perception(latest.clone(), perception, segmenter, clock.clone(), obs_tx, stop.clone(), observer.clone())?;

    let vehicle = connect(&a.mavlink, &clock, &mut log)?;
    let (mut autonomy, loop_cfg) = autonomy_from(&cfg, a.duration, arm_after_s, have_sonar, a.quiet);
    let inputs = LoopInputs {
        observations: &obs_rx,
        sonar: &sonar_rx,
        down: &latest,
        front: &front_latest,
        interrupted: &interrupted,
        diver: None,
        observer: observer.as_ref(),
    };
    let res = cavepi_vehicle::control_loop(&mut autonomy, &vehicle, clock.as_ref(), &mut log, &inputs, &loop_cfg);
    stop.store(true, Ordering::Relaxed);
    // the record is closed before the shutdown, which may end the process
    crate::report::finish_record("run", recorder);
    // the survey is written once the vehicle is disarmed
    let header = vec![format!("cavepi run: {}, controller {}", a.out.display(), cfg.autonomy.controller.as_str())];
    let mut write_survey = || {
        let mut survey = survey.lock().unwrap_or_else(|p| p.into_inner());
        finish_vehicle_survey("run", &mut survey, &a.out, &header);
    };
    shut_down("run", vehicle, &clock, log, res, a.quiet, &mut write_survey)
}
