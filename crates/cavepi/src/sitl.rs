//! `cavepi sitl`: the digital twin as a vehicle on the wire (docs/sitl.md).
//!
//! ```text
//!   MAVLink (UDP, udpin-style)  ── cavepi_mavlink::UdpSub ── plant: take_fc_command -> Twin::apply,
//!                                                           Twin::advance_to(speed x wall), SubState
//!   Ping2 (UDP, ping-protocol)  ── cavepi_ping::UdpEmulator ── the twin's latest sonar reading
//!   down camera (TCP, CPF1)     ── camera_stream::CameraServer ── Twin::camera_snapshot -> render
//! ```
//!
//! The twin runs at `--speed` x real time: its time is `speed * (wall seconds since start)`,
//! advanced in 5 ms physics steps by the MAVLink loop's plant. Ground truth is logged at 10 Hz
//! of twin time to `sitl-truth.csv`; `sitl-summary.json` is written at Ctrl-C (SIGINT/SIGTERM)
//! or after `--duration` twin seconds.

use crate::{ConfigArgs, FaultArgs};
use anyhow::{bail, Context, Result};
use cavepi_core::units::FlightMode;
use cavepi_mavlink::{EmulatorConfig, EmulatorEvent, SubState, UdpSub};
use cavepi_ros2::msg::{Header, Image, StringMsg, Time};
use cavepi_ros2::record::{FrameFormat, RecordMeta, Recorder, Source};
use cavepi_ros2::topics::{self, RosNode};
use cavepi_ros2::Publisher;
use cavepi_sim::twin::{CameraKind, Score, Scorer, Twin};
use cavepi_sim::world::{World, DEFAULT_WORLD};
use cavepi_vehicle::camera_stream::CameraServer;
use serde::Serialize;
use std::io::Write;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

/// Flags of `cavepi sitl`.
#[derive(clap::Args)]
pub(crate) struct SitlArgs {
    /// Built-in world name (see `cavepi worlds`) or path to a world TOML file.
    #[arg(long, default_value = DEFAULT_WORLD)]
    world: String,
    /// Seed of every noise source.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Twin seconds per wall second.
    #[arg(long, default_value_t = 1.0)]
    speed: f64,
    /// Stop after this many twin seconds (default: run until Ctrl-C).
    #[arg(long)]
    duration: Option<f64>,
    /// MAVLink: the UDP address the emulated ArduSub binds (`udpin:` prefix optional); the
    /// companion connects with `udpout:HOST:PORT` (port 0: an ephemeral port, printed).
    #[arg(long, default_value = "127.0.0.1:14550")]
    mavlink_bind: String,
    /// Ping2 echosounder: the UDP address of the ping-protocol emulator (brping's default port 12345).
    #[arg(long, default_value = "127.0.0.1:12345")]
    sonar_bind: String,
    /// Down camera: the TCP address of the frame stream (docs/sitl.md for the framing).
    #[arg(long, default_value = "127.0.0.1:5600")]
    camera_bind: String,
    /// Front camera: a second TCP stream, off unless given.
    #[arg(long)]
    front_camera_bind: Option<String>,
    /// Also publish the cameras as ROS 2 topics (sensor_msgs/Image rgb8, stamped with the
    /// system clock at render): /sitl/down_camera/image_raw and, with a front camera,
    /// /sitl/front_camera/image_raw; and the ground truth on /sitl/truth (JSON, 10 Hz of twin
    /// time, the fields of sitl-truth.csv). MAVLink and the sonar stay on their wire protocols.
    #[arg(long)]
    ros2: bool,
    /// The DDS domain of --ros2 (default: $ROS_DOMAIN_ID, else 0).
    #[arg(long, requires = "ros2")]
    domain_id: Option<u16>,
    /// Camera frames per twin second (default: the configuration's perception_rate_hz, 3.6).
    #[arg(long)]
    camera_fps: Option<f64>,
    /// Output folder for sitl-truth.csv and sitl-summary.json.
    #[arg(long, default_value = "runs/sitl")]
    out: PathBuf,
    /// Write the twin's dive record into <out>/dive/: a rosbag2 directory (metadata.yaml and an
    /// MCAP file) of the camera frames as rendered (the down camera's after camera faults; the
    /// front camera's with --front-camera-bind) and the ground truth, stamped with twin time
    /// (docs/record.md). The vehicle's side is `run --mcap`.
    #[arg(long)]
    mcap: bool,
    /// How the record stores camera frames: `jpeg` (small) or `png` (lossless).
    #[arg(long, default_value = "jpeg", requires = "mcap")]
    mcap_frames: FrameFormat,
    /// Serve the record's channels (camera frames and ground truth) live over the Foxglove
    /// WebSocket protocol on HOST:PORT (e.g. 127.0.0.1:8765); with or without --mcap.
    #[arg(long, value_name = "HOST:PORT")]
    foxglove: Option<String>,
    #[command(flatten)]
    config: ConfigArgs,
    #[command(flatten)]
    faults: FaultArgs,
    /// No status line.
    #[arg(long, short)]
    quiet: bool,
}

/// `sitl-summary.json`.
#[derive(Debug, Serialize)]
struct SitlSummary {
    world: String,
    seed: u64,
    speed: f64,
    sim_time_s: f64,
    wall_time_s: f64,
    /// Scored while armed in ALT_HOLD for at least `score_after_alt_hold_s` (the autopilot's
    /// Follow phase starts that long after it selects ALT_HOLD).
    score_after_alt_hold_s: f64,
    score: Score,
    line_length_m: f64,
    line_closed: bool,
    depth_target_m: f64,
    max_depth_m: f64,
    armed_ever: bool,
    armed_at_end: bool,
    lights_on_at_end: bool,
    mode_at_end: String,
    collisions: u32,
    /// The emulator's arm / disarm / mode / servo events (wall seconds since start).
    events: Vec<String>,
    disarm_reasons: Vec<String>,
    mavlink_messages_in: u64,
    mavlink_messages_out: u64,
    mavlink_bad_messages: u64,
    camera_frames_sent: u64,
    sonar_frames_in: u64,
    sonar_frames_out: u64,
}

fn lock(t: &Mutex<Twin>) -> MutexGuard<'_, Twin> {
    t.lock().unwrap_or_else(|p| p.into_inner())
}

fn strip_scheme<'a>(addr: &'a str, scheme: &str) -> &'a str {
    addr.strip_prefix(scheme).unwrap_or(addr)
}

fn mode_name(m: FlightMode) -> &'static str {
    match m {
        FlightMode::Manual => "MANUAL",
        FlightMode::Stabilize => "STABILIZE",
        FlightMode::AltHold => "ALT_HOLD",
    }
}

/// Renders and sends `camera`'s frames every `period_s` twin seconds until `stop`, to the TCP
/// stream's clients and, if given, on an image topic.
/// The twin's record, shared by the camera thread and the MAVLink loop.
type SharedRecorder = Arc<Mutex<Recorder>>;

#[allow(clippy::too_many_arguments)]
fn camera_loop(
    twin: Arc<Mutex<Twin>>,
    server: CameraServer,
    camera: CameraKind,
    period_s: f64,
    stop: Arc<AtomicBool>,
    sent: Arc<AtomicU64>,
    topic: Option<Publisher<Image>>,
    record: Option<SharedRecorder>,
) {
    let (world, cfg) = {
        let t = lock(&twin);
        (t.world().clone(), t.config().clone())
    };
    let mut next_t = 0.0;
    while !stop.load(Ordering::Relaxed) {
        let now = lock(&twin).t_s();
        if now + 1e-9 < next_t {
            std::thread::sleep(Duration::from_millis(2));
            continue;
        }
        next_t = next_t.max(now - period_s) + period_s;
        if server.clients() == 0 && topic.is_none() && record.is_none() {
            continue;
        }
        let snap = lock(&twin).camera_snapshot(camera);
        let mut frame = snap.render(&world, &cfg);
        if camera == CameraKind::Down {
            match lock(&twin).down_camera_faults(snap.t_s, frame) {
                Some(f) => frame = f,
                None => continue,
            }
        }
        if let Some(r) = &record {
            // a slow writer drops whole frames (counted): the twin never waits for it
            let mut r = r.lock().unwrap_or_else(|p| p.into_inner());
            match camera {
                CameraKind::Down => r.with(|r| r.camera_frame(snap.t_s, &frame.image)),
                CameraKind::Front => r.with(|r| r.front_frame(snap.t_s, &frame.image)),
            }
        }
        let t_us = (snap.t_s * 1e6).round() as u64;
        let mut delivered = server.broadcast(t_us, &frame.image) > 0;
        if let Some(p) = &topic {
            let frame_id = if camera == CameraKind::Down { "down_camera" } else { "front_camera" };
            let header = Header { stamp: Time::now(), frame_id: frame_id.into() };
            // a reader that is gone or slow is not the twin's failure: the frame is dropped
            delivered |= p.publish(cavepi_ros2::observation::rgb_image(header, &frame.image)).is_ok();
        }
        if delivered {
            sent.fetch_add(1, Ordering::Relaxed);
        }
    }
}

pub(crate) fn sitl(a: SitlArgs) -> Result<()> {
    if a.speed.is_nan() || a.speed <= 0.0 || a.speed > 100.0 {
        bail!("--speed {}: must be in (0, 100]", a.speed);
    }
    if let Some(d) = a.duration {
        if d.is_nan() || d <= 0.0 {
            bail!("--duration {d}: must be > 0 s");
        }
    }
    let world = Arc::new(World::load(&a.world)?);
    let mut cfg = a.config.load(&[])?;
    a.faults.apply(&mut cfg)?;
    let fps = a.camera_fps.unwrap_or(cfg.perception_rate_hz);
    if fps.is_nan() || fps <= 0.0 || fps > 60.0 {
        bail!("--camera-fps {fps}: must be in (0, 60]");
    }
    let target_depth_m = cfg.target_depth_m.unwrap_or(world.spec.mission.target_depth_m);
    let settle_s = cfg.autonomy.autopilot.heading_enable_after_depth_hold_s;
    let twin = Arc::new(Mutex::new(Twin::new(world.clone(), &cfg, a.seed)?));
    std::fs::create_dir_all(&a.out).with_context(|| format!("cannot create {}", a.out.display()))?;
    let csv_path = a.out.join("sitl-truth.csv");
    let mut csv = std::io::BufWriter::new(
        std::fs::File::create(&csv_path).with_context(|| format!("cannot create {}", csv_path.display()))?,
    );
    writeln!(
        csv,
        "t_s,cam_n_m,cam_e_m,depth_m,yaw_deg,surge_mps,tracking_error_cm,line_s_m,armed,mode,lights_on,scored,progress_m"
    )?;

    let stop = Arc::new(AtomicBool::new(false));
    {
        let stop = stop.clone();
        ctrlc::set_handler(move || stop.store(true, Ordering::Relaxed)).context("cannot install the Ctrl-C handler")?;
    }

    // the three endpoints
    let mav_bind = strip_scheme(&a.mavlink_bind, "udpin:");
    let sub = UdpSub::bind(mav_bind, EmulatorConfig::default())
        .with_context(|| format!("--mavlink-bind {}: cannot bind", a.mavlink_bind))?;
    let sonar_bind = strip_scheme(&a.sonar_bind, "udp:");
    let sonar = cavepi_ping::UdpEmulator::bind(sonar_bind, cavepi_ping::EmulatorConfig::default())
        .with_context(|| format!("--sonar-bind {}: cannot bind", a.sonar_bind))?;
    let sonar_addr = sonar.local_addr()?;
    let cam_bind = strip_scheme(&a.camera_bind, "tcp:");
    let cam = CameraServer::bind(cam_bind, stop.clone())
        .with_context(|| format!("--camera-bind {}: cannot bind", a.camera_bind))?;
    let cam_addr = cam.local_addr();
    let front = match &a.front_camera_bind {
        Some(b) => Some(
            CameraServer::bind(strip_scheme(b, "tcp:"), stop.clone())
                .with_context(|| format!("--front-camera-bind {b}: cannot bind"))?,
        ),
        None => None,
    };
    let front_addr = front.as_ref().map(|f| f.local_addr());

    let sonar_thread = {
        let (twin, stop) = (twin.clone(), stop.clone());
        std::thread::Builder::new().name("sitl-sonar".into()).spawn(move || {
            let source = move || lock(&twin).sonar().map_or((0, 0), |s| (s.distance_mm, s.confidence_pct));
            sonar.run(source, &stop)
        })?
    };
    // the node lives until the end of the run; its publishers go to the camera threads
    let mut ros_node = match a.ros2 {
        true => Some(RosNode::new("cavepi_sitl", crate::node::domain_id(a.domain_id)?)?),
        false => None,
    };
    let record_args = crate::report::RecordArgs {
        dir: a.mcap.then(|| a.out.join("dive")),
        frames: a.mcap_frames,
        foxglove: a.foxglove.clone(),
        foxglove_wait_s: 0.0,
        sources: if a.front_camera_bind.is_some() {
            &[Source::Camera, Source::FrontCamera, Source::Truth]
        } else {
            &[Source::Camera, Source::Truth]
        },
        // the twin runs in real time: it never waits for its record
        lossy: true,
    };
    let meta = RecordMeta {
        host: "sitl".into(),
        config: serde_json::to_value(&cfg)?,
        perception: "none: the twin's own frames, as rendered".into(),
        frames: a.mcap_frames,
    };
    let recorder: Option<SharedRecorder> =
        record_args.outputs()?.map(|o| Recorder::create_with(o, 0.0, &meta)).transpose()?.map(|mut r| {
            r.with(|r| {
                r.set_caveline(&crate::report::caveline_ned_m(&world));
                r.set_faults(crate::report::injected_faults(&cfg));
                Ok(())
            });
            Arc::new(Mutex::new(r))
        });
    let frames_sent = Arc::new(AtomicU64::new(0));
    let mut cam_threads = Vec::new();
    let mut ros_txt = String::new();
    for (server, kind) in std::iter::once((cam, CameraKind::Down)).chain(front.map(|f| (f, CameraKind::Front))) {
        let (twin, stop, sent) = (twin.clone(), stop.clone(), frames_sent.clone());
        let record = recorder.clone();
        let topic = match ros_node.as_mut() {
            Some(node) => {
                let t = if kind == CameraKind::Down { topics::SITL_DOWN_IMAGE } else { topics::SITL_FRONT_IMAGE };
                ros_txt += &format!(
                    " ros2_{}=ros2:{}",
                    if kind == CameraKind::Down { "camera" } else { "front_camera" },
                    t.ros_name()
                );
                Some(node.publisher::<Image>(t)?)
            }
            None => None,
        };
        cam_threads.push(
            std::thread::Builder::new()
                .name("sitl-camera".into())
                .spawn(move || camera_loop(twin, server, kind, 1.0 / fps, stop, sent, topic, record))?,
        );
    }

    let front_txt = front_addr.map(|f| format!(" front_camera=tcp:{f}")).unwrap_or_default();
    println!(
        "SITL READY mavlink=udpout:{} sonar=udp:{sonar_addr} camera=tcp:{cam_addr}{front_txt}{ros_txt} world={} speed={}",
        sub.local_addr(),
        world.spec.name,
        a.speed
    );
    std::io::stdout().flush()?;

    // the MAVLink loop drives the twin
    let log_period_s = 1.0 / cfg.log_rate_hz;
    let mut next_log_s = 0.0;
    let mut scorer = Scorer::new(&world);
    let mut alt_hold_since: Option<f64> = None;
    let (mut max_depth_m, mut armed_ever) = (f64::NEG_INFINITY, false);
    let mut csv_err: Option<std::io::Error> = None;
    let mut last_status = Instant::now();
    let wall0 = Instant::now();
    let tty = std::io::IsTerminal::is_terminal(&std::io::stderr());
    let speed = a.speed;
    let duration = a.duration;
    let quiet = a.quiet;
    // the ground truth as a topic, at the CSV's rate: the Truth record as JSON
    let truth_topic: Option<Publisher<StringMsg>> =
        ros_node.as_mut().map(|n| n.publisher(topics::SITL_TRUTH)).transpose()?;
    let plant = |now_s: f64, emu: &mut cavepi_mavlink::SubEmulator| -> SubState {
        let mut tw = lock(&twin);
        if let Some(cmd) = emu.take_fc_command() {
            tw.apply(&cmd);
        }
        let target = speed * now_s;
        let target = duration.map_or(target, |d| target.min(d));
        // physics up to the target, stopping at each ground-truth sample on the way
        loop {
            tw.advance_to(target.min(next_log_s));
            if tw.t_s() + 1e-9 < next_log_s {
                break;
            }
            {
                let truth = tw.truth();
                let alt = truth.armed && truth.mode == FlightMode::AltHold;
                let since = if alt { *alt_hold_since.get_or_insert(truth.t_s) } else { f64::INFINITY };
                if !alt {
                    alt_hold_since = None;
                }
                let scored = truth.t_s >= since + settle_s - 1e-9;
                scorer.record(&truth, target_depth_m, scored);
                armed_ever |= truth.armed;
                if truth.armed {
                    max_depth_m = max_depth_m.max(truth.depth_m);
                }
                let p = scorer.score().progress_m;
                let r = writeln!(
                    csv,
                    "{:.3},{:.4},{:.4},{:.4},{:.2},{:.4},{:.2},{:.4},{},{},{},{},{:.4}",
                    truth.t_s,
                    truth.cam_n_m,
                    truth.cam_e_m,
                    truth.depth_m,
                    truth.yaw_deg,
                    truth.surge_mps,
                    truth.tracking_error_cm,
                    truth.line_s_m,
                    truth.armed as u8,
                    mode_name(truth.mode),
                    tw.lights_on() as u8,
                    scored as u8,
                    p
                );
                if let Err(e) = r {
                    csv_err.get_or_insert(e);
                }
                if let (Some(p), Ok(data)) = (&truth_topic, serde_json::to_string(&truth)) {
                    let _ = p.publish(StringMsg { data });
                }
                if let Some(r) = &recorder {
                    let c = tw.down_camera_ned_m();
                    let mut r = r.lock().unwrap_or_else(|p| p.into_inner());
                    r.with(|r| r.truth(truth.t_s, &truth, [c.x, c.y, c.z], truth.tracking_error_cm));
                }
                next_log_s += log_period_s;
            }
        }
        if duration.is_some_and(|d| tw.t_s() + 1e-9 >= d) {
            stop.store(true, Ordering::Relaxed);
        }
        if !quiet && last_status.elapsed() >= Duration::from_millis(if tty { 500 } else { 5000 }) {
            last_status = Instant::now();
            let t = tw.truth();
            let s = scorer.score();
            let line = format!(
                "sitl t {:7.1} s | {} {:9} | depth {:.3} m | line {:+6.1} cm | progress {:6.2} m, laps {} | peer {}",
                t.t_s,
                if t.armed { "ARMED   " } else { "disarmed" },
                mode_name(t.mode),
                t.depth_m,
                t.tracking_error_cm,
                s.progress_m,
                s.laps,
                if emu.pilot_input().is_some() { "yes" } else { "no" }
            );
            if tty {
                eprint!("\r{line}   ");
            } else {
                eprintln!("{line}");
            }
        }
        let imu = tw.imu();
        let press = tw.pressure();
        SubState {
            roll_rad: imu.attitude.roll_rad,
            pitch_rad: imu.attitude.pitch_rad,
            yaw_rad: imu.attitude.yaw_rad,
            roll_rate_rps: imu.rates_body_rps[0],
            pitch_rate_rps: imu.rates_body_rps[1],
            yaw_rate_rps: imu.rates_body_rps[2],
            press_abs_hpa: press.press_abs_hpa,
            ..SubState::at_depth(0.0)
        }
    };
    let served = sub.run(plant, &stop);
    stop.store(true, Ordering::Relaxed);
    if tty && !a.quiet {
        eprintln!();
    }
    let report = served.context("MAVLink endpoint failed")?;
    let sonar_stats = match sonar_thread.join() {
        Ok(r) => r.context("sonar endpoint failed")?,
        Err(_) => bail!("the sonar thread panicked"),
    };
    for h in cam_threads {
        if h.join().is_err() {
            bail!("a camera thread panicked");
        }
    }
    csv.flush()?;
    crate::report::finish_record("sitl", recorder);
    if let Some(e) = csv_err {
        return Err(e).with_context(|| format!("cannot write {}", csv_path.display()));
    }

    let tw = lock(&twin);
    let score = scorer.score();
    let events: Vec<String> = report.events.iter().map(|e| format!("{e:?}")).collect();
    let disarm_reasons = report
        .events
        .iter()
        .filter_map(|e| match e {
            EmulatorEvent::Disarmed { reason, .. } => Some(format!("{reason:?}")),
            _ => None,
        })
        .collect();
    let summary = SitlSummary {
        world: world.spec.name.clone(),
        seed: a.seed,
        speed: a.speed,
        sim_time_s: tw.t_s(),
        wall_time_s: wall0.elapsed().as_secs_f64(),
        score_after_alt_hold_s: settle_s,
        score: score.clone(),
        line_length_m: world.caveline.length_m(),
        line_closed: world.caveline.closed,
        depth_target_m: target_depth_m,
        max_depth_m: if max_depth_m.is_finite() { max_depth_m } else { 0.0 },
        armed_ever,
        armed_at_end: tw.armed(),
        lights_on_at_end: tw.lights_on(),
        mode_at_end: mode_name(tw.mode()).to_string(),
        collisions: tw.collisions(),
        events,
        disarm_reasons,
        mavlink_messages_in: report.messages_in,
        mavlink_messages_out: report.messages_out,
        mavlink_bad_messages: report.bad_messages,
        camera_frames_sent: frames_sent.load(Ordering::Relaxed),
        sonar_frames_in: sonar_stats.frames_in,
        sonar_frames_out: sonar_stats.frames_out,
    };
    let path = a.out.join("sitl-summary.json");
    std::fs::write(&path, serde_json::to_string_pretty(&summary)? + "\n")
        .with_context(|| format!("cannot write {}", path.display()))?;
    let tr = &score.tracking_error_cm;
    println!(
        "sitl: {:.1} s twin ({:.1} s wall) | tracking error mean {:.2} cm, p95 {:.2} cm (n {}) | depth error mean {:.2} cm | progress {:.2} m, laps {} {:?} | armed at end: {} | collisions {}",
        summary.sim_time_s,
        summary.wall_time_s,
        tr.mean,
        tr.p95,
        tr.n,
        score.depth_error_cm.mean,
        score.progress_m,
        score.laps,
        score.lap_time_s,
        summary.armed_at_end,
        summary.collisions
    );
    println!("wrote {} and {}", csv_path.display(), path.display());
    Ok(())
}
