//! The nodes against Cyclone DDS (pip `cyclonedds`, `tests/peers/dds_peer.py`, its ROS 2 Humble
//! types written out as IDL there), inside a private network namespace so no DDS packet
//! leaves this machine:
//!
//! 1. the perception node on synthetic frames of a red line: the peer reads `line_observation`,
//!    `detected_lines`, `closest_point`, `map` and `down_camera/image_raw` and the values are
//!    checked against the node's own log;
//! 2. the control node flying the MAVLink emulator (`cavepi_mavlink::UdpSub`): the peer
//!    publishes `line_observation` on DDS, then as UDP datagrams only, then on DDS again, and
//!    reads `phase`, `angle`, `state`, `depth_m`, `pressure`, `imu`; the node must arm, use
//!    every path, switch to UDP and back, and log (not fail on) a garbage sample each way.
//!
//! The one `#[test]` re-runs this binary under `unshare -rn` (a user and network namespace with
//! only `lo`, multicast routed to it) with `CAVEPI_ROS2_NETNS=1`; in that child the same test
//! does the work. Python: `CAVEPI_PYTHON`, else `<workspace>/.venv/bin/python`, else `python3`;
//! without `cyclonedds` the test fails saying how to install it. About 35 s.

use cavepi_autonomy::{Autonomy, AutonomyConfig, Perception};
use cavepi_core::frames::Pinhole;
use cavepi_core::messages::RgbImage;
use cavepi_mavlink::{EmulatorConfig, SubState, UdpSub, Vehicle, VehicleConfig};
use cavepi_ros2::observation::StampedObservation;
use cavepi_ros2::{ControlNodeConfig, PerceptionEnd, PerceptionNodeConfig};
use cavepi_vehicle::{CameraSource, FramePlayer, LoopConfig, Perceived, RunLog, SharedClock, WallClock};
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{mpsc, Arc};

const CHILD_ENV: &str = "CAVEPI_ROS2_NETNS";
const TEST_NAME: &str = "cyclonedds_reads_and_feeds_both_nodes";
const W: u32 = 96;
const H: u32 = 72;

/// A grey floor with a red band along u through the centre (the down image's forward axis).
fn frame(k: u32) -> RgbImage {
    let mut img = RgbImage::new(W, H);
    for v in 0..H {
        for u in 0..W {
            let on = v.abs_diff(H / 2 + k % 3) < 4;
            let px: [u8; 3] = if on { [200, 30, 30] } else { [90, 90, 90] };
            let i = ((v * W + u) * 3) as usize;
            img.data[i..i + 3].copy_from_slice(&px);
        }
    }
    img
}

struct Frames(u32);
impl FramePlayer for Frames {
    fn next_frame(&mut self) -> anyhow::Result<Option<RgbImage>> {
        self.0 += 1;
        Ok(Some(frame(self.0)))
    }
}

fn peer_script() -> PathBuf {
    cavepi_testkit::workspace_root(env!("CARGO_MANIFEST_DIR")).join("tests/peers/dds_peer.py")
}

/// Runs the peer; its last stdout line, parsed.
fn peer(python: &Path, args: &[&str]) -> std::process::Child {
    Command::new(python)
        .arg(peer_script())
        .args(args)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start the cyclonedds peer")
}

fn peer_report(child: std::process::Child) -> (Value, String) {
    let out = child.wait_with_output().expect("the peer ran");
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
    let stderr = String::from_utf8_lossy(&out.stderr).to_string();
    assert!(out.status.success(), "peer failed ({}):\n{stdout}\n{stderr}", out.status);
    let last = stdout.lines().last().unwrap_or_else(|| panic!("peer printed nothing:\n{stderr}"));
    (serde_json::from_str(last).unwrap_or_else(|e| panic!("{e}: {last}")), stdout)
}

fn log_lines(path: &Path) -> Vec<Value> {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("{e}: {l}")))
        .collect()
}

fn hops<'a>(log: &'a [Value], hop: &str) -> Vec<&'a Value> {
    log.iter().filter(|l| l["hop"] == hop).collect()
}

fn perception_node(python: &Path, dir: &Path) {
    // domain 1: the control node's part runs at the same time on domain 0
    let child = peer(python, &["perception", "--seconds", "6", "--domain", "1"]);
    let log_path = dir.join("perception-log.jsonl");
    let mut log = RunLog::create(&log_path).unwrap();
    let cfg = PerceptionNodeConfig {
        domain_id: 1,
        namespace: "/".into(),
        fps: 5.0,
        publish_image_raw: true,
        udp_fallback: None,
        duration_s: Some(6.5),
        quiet: true,
    };
    let perception = Perception::new(&AutonomyConfig::default().perception);
    let end = cavepi_ros2::run_perception_node(
        cavepi_ros2::DownCamera::Source(CameraSource::Player(Box::new(Frames(0)))),
        Some(CameraSource::Player(Box::new(Frames(100)))),
        perception,
        None,
        &cfg,
        &mut log,
        &AtomicBool::new(false),
        Box::new(|_| Ok(None)),
    )
    .unwrap();
    log.finish().unwrap();
    assert_eq!(end, PerceptionEnd::Duration);
    let (r, out) = peer_report(child);
    let t = &r["topics"];
    let log = log_lines(&log_path);
    let sent = hops(&log, "observation_out");
    assert!(sent.len() >= 20, "{} observations sent", sent.len());
    for name in [
        "line_observation",
        "detected_lines",
        "closest_point",
        "map",
        "down_camera/image_raw",
        "front_camera/image_raw",
    ] {
        let n = t[name]["count"].as_u64().unwrap();
        assert!(n >= 10, "the peer read {n} samples of {name}:\n{out}");
    }
    // the observation as the peer read it is one the node sent, whole
    let text = t["line_observation"]["last"]["data"].as_str().unwrap_or_else(|| panic!("{out}"));
    let o = StampedObservation::from_json(text).unwrap();
    let mine = sent.iter().find(|l| l["data"]["seq"] == o.seq).expect("a logged seq");
    assert_eq!(mine["data"]["t_capture_s"].as_f64().unwrap(), o.observation.t_capture_s);
    assert_eq!((o.observation.width_px, o.observation.height_px), (W, H));
    assert!(!o.observation.regions.is_empty(), "the red line is seen");
    assert_eq!(o.header.frame_id, "down_camera");
    // images: rgb8 raw, bgr8 overlay, the frame's size
    for (name, enc) in [("down_camera/image_raw", "rgb8"), ("map", "bgr8"), ("front_camera/image_raw", "rgb8")] {
        let im = &t[name]["last"];
        assert_eq!((im["width"].as_u64(), im["height"].as_u64()), (Some(W as u64), Some(H as u64)), "{name}");
        assert_eq!(im["encoding"], enc, "{name}");
        assert_eq!(im["len"].as_u64(), Some((W * H * 3) as u64), "{name}");
        assert!(im["stamp"][0].as_i64().unwrap() > 1_600_000_000, "{name} stamped with UNIX time");
    }
    // lines: a horizontal segment near the centre row
    let l = &t["detected_lines"]["last"];
    assert_eq!(l["dims"][1], serde_json::json!(["xyxy", 4, 4]));
    let d: Vec<f64> = l["data"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
    assert!(!d.is_empty() && d.len().is_multiple_of(4), "{d:?}");
    let cp = &t["closest_point"]["last"];
    assert!((cp["y"].as_f64().unwrap() - H as f64 / 2.0).abs() < 8.0, "{cp}");
}

/// A real observation of the synthetic frame, as the perception node would send it.
fn template(dir: &Path) -> PathBuf {
    let mut p = Perception::new(&AutonomyConfig::default().perception);
    let (_, obs) = p.observe(&frame(0), None, 0.0, 0.0).unwrap();
    let s = StampedObservation::from_perceived(
        &Perceived { obs, seq: 0, src_t_us: None, stages_ms: serde_json::json!({}) },
        1.0,
    );
    let path = dir.join("template.json");
    std::fs::write(&path, s.to_json()).unwrap();
    path
}

fn control_node(python: &Path, dir: &Path) {
    let sub = UdpSub::bind("127.0.0.1:0", EmulatorConfig::default()).unwrap();
    let port = sub.local_addr().port();
    let stop = Arc::new(AtomicBool::new(false));
    let flag = stop.clone();
    let serving = std::thread::spawn(move || sub.run(|_, _| SubState::at_depth(0.35), &flag));
    let vehicle = Vehicle::connect(&format!("udpout:127.0.0.1:{port}"), VehicleConfig::default()).unwrap();
    let udp = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    let udp_addr = udp.local_addr().unwrap();
    drop(udp);

    let tpl = template(dir);
    let child = peer(
        python,
        &[
            "control",
            "--template",
            tpl.to_str().unwrap(),
            "--dds-s",
            "9",
            "--udp-s",
            "4",
            "--dds-again-s",
            "3",
            "--udp-port",
            &udp_addr.port().to_string(),
            "--qr-arm-s",
            "0.5",
            "--ns",
            "auv1/",
        ],
    );
    let cfg = AutonomyConfig::default();
    let mut autonomy = Autonomy::new(&cfg, Pinhole::from_hfov(W, H, 1.396));
    let (_sonar_tx, sonar_rx) = mpsc::channel();
    let loop_cfg = LoopConfig {
        period_s: 0.05,
        duration_s: Some(17.0),
        // armed and disarmed by the peer's qr_info only
        arm_after_s: f64::INFINITY,
        sonar_min_confidence_pct: 0,
        have_sonar: false,
        quiet: true,
    };
    // in a namespace: every topic the peer reads and writes is under /auv1
    let node_cfg = ControlNodeConfig {
        domain_id: 0,
        namespace: "/auv1".into(),
        udp_listen: Some(udp_addr),
        dds_silent_after_s: 1.0,
    };
    let clock: SharedClock = Arc::new(WallClock::start());
    let log_path = dir.join("control-log.jsonl");
    let (res, log) = cavepi_ros2::run_control_node(
        &mut autonomy,
        &vehicle,
        &sonar_rx,
        &loop_cfg,
        &node_cfg,
        clock,
        &log_path,
        serde_json::json!({ "test": TEST_NAME }),
        &AtomicBool::new(false),
        Box::new(|_| Ok(None)),
    )
    .unwrap();
    log.finish().unwrap();
    res.unwrap();
    vehicle.shutdown().unwrap();
    stop.store(true, Ordering::Relaxed);
    let report = serving.join().unwrap().unwrap();
    assert!(!report.emulator.armed(), "disarmed at the end");

    let (r, out) = peer_report(child);
    let t = &r["topics"];
    let log = log_lines(&log_path);
    let frames = hops(&log, "frame_in");
    assert!(frames.len() >= 50, "{} frames reached the loop:\n{out}", frames.len());
    // the peer's QR codes: read, "1" armed the vehicle and "0" disarmed it before the end
    let codes: Vec<i64> = hops(&log, "qr_info").iter().map(|l| l["data"]["data"].as_i64().unwrap()).collect();
    assert!(codes.contains(&1) && codes.last() == Some(&0), "{codes:?}\n{out}");
    let acted: Vec<&str> = hops(&log, "diver_command").iter().map(|l| l["data"]["command"].as_str().unwrap()).collect();
    assert_eq!((acted.first(), acted.last()), (Some(&"arm"), Some(&"disarm")), "{acted:?}");
    let cmds = hops(&log, "command");
    let arm_at = |v: bool| cmds.iter().find(|c| c["data"]["command"]["arm"] == v).map(|c| c["t_s"].as_f64().unwrap());
    let first_qr = hops(&log, "diver_command")[0]["t_s"].as_f64().unwrap();
    assert_eq!(arm_at(true), Some(first_qr), "armed by the code, not before");
    assert!(arm_at(false).is_some_and(|t| t > first_qr), "disarmed by the code");
    // the fallback: to UDP while DDS was silent, back to DDS
    let switches: Vec<&str> = hops(&log, "transport").iter().map(|l| l["data"]["to"].as_str().unwrap()).collect();
    assert_eq!(switches, ["udp", "dds"], "{out}");
    let (t_udp, t_dds) = {
        let ts: Vec<f64> = hops(&log, "transport").iter().map(|l| l["t_s"].as_f64().unwrap()).collect();
        (ts[0], ts[1])
    };
    let in_udp = frames.iter().filter(|f| (t_udp..t_dds).contains(&f["t_s"].as_f64().unwrap())).count();
    assert!(in_udp >= 10, "{in_udp} frames came by UDP");
    // the garbage sample and datagram are logged, and flying went on
    let bad: Vec<&str> = hops(&log, "bad_observation").iter().map(|l| l["data"]["via"].as_str().unwrap()).collect();
    assert_eq!(bad, ["dds", "udp"], "{out}");
    // latency from the stamps: positive and small on one machine
    let lat = hops(&log, "latency");
    assert!(lat.len() >= 50, "{} latency lines", lat.len());
    for l in &lat {
        let f2c = l["data"]["frame_to_command_ms"].as_f64().unwrap();
        assert!((0.0..500.0).contains(&f2c), "{l}");
    }
    // what the peer read
    let phases: Vec<&str> = t["phase"]["values"].as_array().unwrap().iter().map(|v| v.as_str().unwrap()).collect();
    for p in ["acquire", "depth_hold"] {
        assert!(phases.contains(&p), "phase {p} not seen by the peer: {phases:?}\n{out}");
    }
    let states: Vec<&str> = t["state"]["values"].as_array().unwrap().iter().map(|v| v.as_str().unwrap()).collect();
    assert!(states.contains(&"straight"), "{states:?}");
    assert!(t["angle"]["count"].as_u64().unwrap() >= 50);
    let depth = t["depth_m"]["last"]["data"].as_f64().unwrap();
    assert!((depth - 0.35).abs() < 0.02, "depth {depth}");
    let pa = t["pressure"]["last"]["fluid_pressure"].as_f64().unwrap();
    assert!((100_000.0..110_000.0).contains(&pa), "pressure {pa} Pa");
    let imu = &t["imu"]["last"];
    assert_eq!(imu["q"][3].as_f64(), Some(1.0), "level, north: the identity {imu}");
    assert_eq!(imu["lin_cov0"].as_f64(), Some(-1.0));
}

#[test]
#[ignore = "long: a DDS peer for 18 s; the test script runs it with --release -- --include-ignored"]
fn cyclonedds_reads_and_feeds_both_nodes() {
    let python = cavepi_testkit::peer_python(env!("CARGO_MANIFEST_DIR"), "cyclonedds", "cyclonedds==11.0.1");
    if std::env::var_os(CHILD_ENV).is_some() {
        let dir = cavepi_testkit::temp_dir("ros2-peer");
        let p = std::thread::spawn({
            let (python, dir) = (python.clone(), dir.clone());
            move || perception_node(&python, &dir)
        });
        control_node(&python, &dir);
        p.join().unwrap();
        println!("CHILD OK");
        return;
    }
    cavepi_testkit::rerun_in_netns(TEST_NAME, CHILD_ENV, &[("CAVEPI_PYTHON", python.as_os_str())]);
}
