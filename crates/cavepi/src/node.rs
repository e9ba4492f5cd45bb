//! `cavepi node perception` and `cavepi node control`: the autonomy split over two computers
//! the authors' way (perception on the Jetson, planning and control on the Pi), linked by
//! ROS 2 topics with the UDP JSON fallback (docs/ros2.md). Argument parsing and wiring; the
//! nodes are `cavepi_ros2`, the runtime `cavepi_vehicle`, shared with `cavepi run`.

use crate::perception::ModelArgs;
use crate::run::{self, parse_camera};
use crate::ConfigArgs;
use anyhow::{bail, Context, Result};
use cavepi_ros2::record::{FrameFormat, MakeObserver, RecordMeta, Recorder, Source};
use cavepi_ros2::{ControlNodeConfig, DownCamera, PerceptionEnd, PerceptionNodeConfig};
use cavepi_vehicle::{start_sonar, RunLog, SharedClock, SharedObserver, WallClock};
use serde_json::json;
use std::cell::RefCell;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{mpsc, Arc, Mutex};

/// Exit status when the perception node's camera ended or was lost.
const EXIT_CAMERA_ENDED: i32 = 4;

#[derive(clap::Subcommand)]
pub(crate) enum NodeCmd {
    /// The perception node: the down camera through the perception, published as
    /// `line_observation` (for the control node), `map`, `detected_lines`, `closest_point` and
    /// `down_camera/image_raw`; UDP datagrams while no `line_observation` reader is found.
    /// Writes node-log.jsonl into --out.
    Perception(PerceptionArgs),
    /// The control node: `line_observation` (or the UDP fallback) into the control loop against
    /// a vehicle over MAVLink (as `cavepi run`), the loop's hops published as `angle`, `state`,
    /// `waypoints`, `phase`, `depth_m`, `pressure`, `sonar` and `imu`. Writes run-log.jsonl into
    /// --out.
    Control(ControlArgs),
}

/// A node's dive record and live view (docs/record.md).
#[derive(clap::Args)]
pub(crate) struct NodeRecordArgs {
    /// Write a dive record into <out>/dive/ (rosbag2 + MCAP): the perception node its frames,
    /// overlays and observations, the control node its ticks (sensors, decisions, commands).
    #[arg(long)]
    mcap: bool,
    /// Serve the record's channels live over the Foxglove WebSocket protocol on HOST:PORT.
    #[arg(long, value_name = "HOST:PORT")]
    foxglove: Option<String>,
}

/// The node's record, made when the node knows its clock; `slot` keeps it to finish.
fn node_recorder<'a>(
    r: &NodeRecordArgs,
    out: &std::path::Path,
    meta: RecordMeta,
    sources: &'static [Source],
    slot: &'a RefCell<Option<Arc<Mutex<Recorder>>>>,
) -> MakeObserver<'a> {
    let record = crate::report::RecordArgs {
        dir: r.mcap.then(|| out.join("dive")),
        frames: FrameFormat::Jpeg,
        foxglove: r.foxglove.clone(),
        foxglove_wait_s: 0.0,
        sources,
        // a node's loop never waits for its record
        lossy: true,
    };
    Box::new(move |epoch_unix_s| {
        let Some(outputs) = record.outputs()? else { return Ok(None) };
        let rec = Arc::new(Mutex::new(Recorder::create_with(outputs, epoch_unix_s, &meta)?));
        *slot.borrow_mut() = Some(rec.clone());
        Ok(Some(rec as SharedObserver))
    })
}

/// Flags both nodes have.
#[derive(clap::Args)]
pub(crate) struct DdsArgs {
    /// The DDS domain (default: $ROS_DOMAIN_ID, else 0).
    #[arg(long)]
    domain_id: Option<u16>,
    /// The node's namespace: its topics are under it (`/auv1`: `/auv1/angle`,
    /// `/auv1/down_camera/image_raw`); both nodes of a vehicle take the same one.
    #[arg(long, default_value = "/")]
    namespace: String,
    /// Stop after this many seconds (default: until Ctrl-C).
    #[arg(long)]
    duration: Option<f64>,
    /// No status lines.
    #[arg(long, short)]
    quiet: bool,
}

impl DdsArgs {
    fn domain_id(&self) -> Result<u16> {
        domain_id(self.domain_id)
    }

    /// `--namespace`, checked before anything starts.
    fn namespace(&self) -> Result<String> {
        cavepi_ros2::topics::check_namespace(&self.namespace).with_context(|| "--namespace")?;
        Ok(self.namespace.clone())
    }
}

/// `--domain-id`, else `$ROS_DOMAIN_ID`, else 0, checked.
pub(crate) fn domain_id(flag: Option<u16>) -> Result<u16> {
    if let Some(d) = flag {
        return check_domain(d);
    }
    match std::env::var("ROS_DOMAIN_ID") {
        Ok(s) if !s.trim().is_empty() => {
            let d = s.trim().parse::<u16>().with_context(|| format!("ROS_DOMAIN_ID={s}: not a number"))?;
            check_domain(d)
        }
        _ => Ok(0),
    }
}

fn check_domain(d: u16) -> Result<u16> {
    // RTPS port numbers overflow above 232 (7400 + 250 d + ...)
    if d > 232 {
        bail!("DDS domain {d}: must be 0..=232");
    }
    Ok(d)
}

/// `HOST:PORT` or `none`.
fn udp_addr(s: &str, flag: &str) -> Result<Option<SocketAddr>> {
    if s == "none" {
        return Ok(None);
    }
    s.parse::<SocketAddr>()
        .map(Some)
        .with_context(|| format!("{flag} {s}: expected IP:PORT (e.g. 127.0.0.1:5005) or none"))
}

#[derive(clap::Args)]
pub(crate) struct PerceptionArgs {
    /// The down camera: `tcp:HOST:PORT` (the twin's frame stream), `ros2:/TOPIC` (a
    /// sensor_msgs/Image topic, e.g. `ros2:/sitl/down_camera/image_raw` from `cavepi sitl
    /// --ros2`), a V4L2 device (`/dev/videoN`, `v4l2:N`), or an image folder, image files or a
    /// video file (as `cavepi run`).
    #[arg(long, default_value = "tcp:127.0.0.1:5600")]
    down_camera: String,
    /// The front camera, the same forms but `ros2:`; its frames are published on
    /// /front_camera/image_raw (nothing here reads QR codes from them yet).
    #[arg(long)]
    front_camera: Option<String>,
    #[command(flatten)]
    model: ModelArgs,
    #[command(flatten)]
    config: ConfigArgs,
    #[command(flatten)]
    dds: DdsArgs,
    /// Playback rate of image folders and videos, frames/s (default: perception_rate_hz).
    #[arg(long)]
    camera_fps: Option<f64>,
    /// Where the UDP fallback's datagrams go while no `line_observation` reader is found
    /// (the control node's --udp-listen), or `none`.
    #[arg(long, default_value = "127.0.0.1:5005")]
    udp_fallback: String,
    /// Do not publish every camera frame on `down_camera/image_raw` (`map` still carries the
    /// perceived ones).
    #[arg(long)]
    no_image_raw: bool,
    /// Output folder for node-log.jsonl.
    #[arg(long, default_value = "runs/node-perception")]
    out: PathBuf,
    #[command(flatten)]
    record: NodeRecordArgs,
}

#[derive(clap::Args)]
pub(crate) struct ControlArgs {
    /// The vehicle's MAVLink connection (as `cavepi run`): `udpout:HOST:PORT`,
    /// `serial:/dev/ttyACM0:115200`, `udpin:`, `tcpout:`, `tcpin:`.
    #[arg(long, default_value = "udpout:127.0.0.1:14550")]
    mavlink: String,
    /// The Ping2: `udp:HOST:PORT`, `serial:/dev/ttyUSB0`, or `none`.
    #[arg(long, default_value = "udp:127.0.0.1:12345")]
    sonar: String,
    #[command(flatten)]
    config: ConfigArgs,
    #[command(flatten)]
    dds: DdsArgs,
    /// Seconds after the vehicle's first telemetry at which the diver's "arm" is given
    /// (default: the configuration's arm_at_s). The diver's codes on /qr_info are acted on
    /// either way.
    #[arg(long)]
    arm_after: Option<f64>,
    /// No timed arm: only a diver's QR code on /qr_info (std_msgs/Int32, 1 arm, 0 disarm) arms.
    #[arg(long, conflicts_with = "arm_after")]
    arm_on_qr: bool,
    /// Where the UDP fallback's datagrams are received (the perception node's --udp-fallback),
    /// or `none`.
    #[arg(long, default_value = "127.0.0.1:5005")]
    udp_listen: String,
    /// Fly on UDP datagrams after this long without a DDS observation, s.
    #[arg(long, default_value_t = cavepi_ros2::fallback::DDS_SILENT_AFTER_S)]
    dds_silent_after: f64,
    /// Output folder for run-log.jsonl.
    #[arg(long, default_value = "runs/node-control")]
    out: PathBuf,
    #[command(flatten)]
    record: NodeRecordArgs,
}

pub(crate) fn node(cmd: NodeCmd) -> Result<()> {
    match cmd {
        NodeCmd::Perception(a) => perception(a),
        NodeCmd::Control(a) => control(a),
    }
}

fn perception(a: PerceptionArgs) -> Result<()> {
    let cfg = a.config.load(&[])?;
    run::check_duration(a.dds.duration)?;
    let fps = run::camera_fps(a.camera_fps, &cfg)?;
    let domain_id = a.dds.domain_id()?;
    let namespace = a.dds.namespace()?;
    let udp_fallback = udp_addr(&a.udp_fallback, "--udp-fallback")?;
    let (detector, perception, segmenter) = run::perception_from(&cfg, &a.model)?;
    let camera = DownCamera::parse(&a.down_camera, "--down-camera", |s| parse_camera(s, "--down-camera"))?;
    let front = a.front_camera.as_deref().map(|s| parse_camera(s, "--front-camera")).transpose()?;
    std::fs::create_dir_all(&a.out).with_context(|| format!("cannot create {}", a.out.display()))?;
    let mut log = RunLog::create(&a.out.join("node-log.jsonl"))?;
    log.put(
        0.0,
        "start",
        json!({ "node": "perception", "down_camera": a.down_camera, "front_camera": a.front_camera, "detector": detector, "config": cfg }),
    );
    let interrupted = run::on_ctrl_c()?;
    let node_cfg = PerceptionNodeConfig {
        domain_id,
        namespace,
        fps,
        publish_image_raw: !a.no_image_raw,
        udp_fallback,
        duration_s: a.dds.duration,
        quiet: a.dds.quiet,
    };
    eprintln!("perception node on DDS domain {domain_id}: {detector} on {}", a.down_camera);
    let meta = RecordMeta {
        host: "node perception".into(),
        config: serde_json::to_value(&cfg)?,
        perception: detector.clone(),
        frames: FrameFormat::Jpeg,
    };
    let slot = RefCell::new(None);
    let sources: &'static [Source] = if front.is_some() {
        &[Source::Camera, Source::FrontCamera, Source::Frames]
    } else {
        &[Source::Camera, Source::Frames]
    };
    let make = node_recorder(&a.record, &a.out, meta, sources, &slot);
    let res =
        cavepi_ros2::run_perception_node(camera, front, perception, segmenter, &node_cfg, &mut log, &interrupted, make);
    crate::report::finish_record("perception node", slot.into_inner());
    log.put(0.0, "end", json!(format!("{res:?}")));
    log.finish()?;
    match res? {
        PerceptionEnd::CameraEnded { why, gave_up } => {
            eprintln!(
                "perception node: the down camera {}: {why} (exit {EXIT_CAMERA_ENDED})",
                if gave_up { "is gone" } else { "ended" }
            );
            std::process::exit(EXIT_CAMERA_ENDED);
        }
        end => {
            eprintln!("perception node: ended ({end:?})");
            Ok(())
        }
    }
}

fn control(a: ControlArgs) -> Result<()> {
    let cfg = a.config.load(&[])?;
    run::check_duration(a.dds.duration)?;
    let arm_after_s = if a.arm_on_qr { f64::INFINITY } else { run::arm_after_s(a.arm_after, &cfg)? };
    let domain_id = a.dds.domain_id()?;
    let namespace = a.dds.namespace()?;
    let udp_listen = udp_addr(&a.udp_listen, "--udp-listen")?;
    if !(a.dds_silent_after > 0.0 && a.dds_silent_after.is_finite()) {
        bail!("--dds-silent-after {}: must be > 0 s", a.dds_silent_after);
    }
    std::fs::create_dir_all(&a.out).with_context(|| format!("cannot create {}", a.out.display()))?;
    let interrupted = run::on_ctrl_c()?;
    let stop = Arc::new(AtomicBool::new(false));
    let clock: SharedClock = Arc::new(WallClock::start());
    let (sonar_tx, sonar_rx) = mpsc::channel();
    let have_sonar = start_sonar(&a.sonar, clock.clone(), sonar_tx, stop.clone())?;
    // the link's lines go to stderr here; the node's log starts with the loop
    let mut pre = RunLog::to_writer(Box::new(std::io::sink()), "connect");
    let vehicle = run::connect(&a.mavlink, &clock, &mut pre)?;
    let (mut autonomy, loop_cfg) = run::autonomy_from(&cfg, a.dds.duration, arm_after_s, have_sonar, a.dds.quiet);
    let node_cfg = ControlNodeConfig { domain_id, namespace, udp_listen, dds_silent_after_s: a.dds_silent_after };
    let start = json!({ "node": "control", "mavlink": a.mavlink, "vehicle": vehicle.url(), "sonar": a.sonar,
        "arm": if a.arm_on_qr { json!("qr_info") } else { json!({ "after_s": arm_after_s }) }, "controller": cfg.autonomy.controller.as_str(), "config": cfg });
    eprintln!("control node on DDS domain {domain_id}");
    let meta = RecordMeta {
        host: "node control".into(),
        config: serde_json::to_value(&cfg)?,
        perception: "the perception node's (line_observation)".into(),
        frames: FrameFormat::Jpeg,
    };
    let slot = RefCell::new(None);
    let make = node_recorder(&a.record, &a.out, meta, &[Source::Ticks], &slot);
    let out = cavepi_ros2::run_control_node(
        &mut autonomy,
        &vehicle,
        &sonar_rx,
        &loop_cfg,
        &node_cfg,
        clock.clone(),
        &a.out.join("run-log.jsonl"),
        start,
        &interrupted,
        make,
    );
    stop.store(true, Ordering::Relaxed);
    // the record is closed before the shutdown, which may end the process
    crate::report::finish_record("control node", slot.into_inner());
    let (res, log) = match out {
        Ok(v) => v,
        Err(e) => {
            // DDS or the log could not start: the vehicle is still shut down
            let log = RunLog::to_writer(Box::new(std::io::sink()), "none");
            let _ = run::shut_down(
                "control node",
                vehicle,
                &clock,
                log,
                Err(anyhow::anyhow!("{e:#}")),
                a.dds.quiet,
                &mut || {},
            );
            return Err(e);
        }
    };
    run::shut_down("control node", vehicle, &clock, log, res, a.dds.quiet, &mut || {})
}
