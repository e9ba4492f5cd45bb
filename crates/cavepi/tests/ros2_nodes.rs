//! Closed loop over ROS 2: `cavepi sitl --ros2` (the twin as a vehicle on the wire, its down
//! camera as an image topic), `cavepi node perception` on that topic and `cavepi node control`
//! on the twin's MAVLink endpoint and sonar,
//! three processes linked by DDS, in a private network namespace (`unshare -rn`, only `lo`,
//! multicast routed to it) so no packet leaves the machine. A Cyclone DDS participant
//! (`tests/peers/dds_peer.py mission`) watches the topics and arms the vehicle with a diver's
//! `qr_info`; the vehicle must dive, follow the line and be disarmed at the end; every frame
//! reaches the control loop through `line_observation`, with its latency from the stamp.
//!
//! The one `#[test]` re-runs this binary inside the namespace with `CAVEPI_ROS2_NETNS=1`, where
//! the same test does the work. Real time, about 45 s.

use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::Duration;

mod common;

use common::{stderr_of, wait_for, BIN};

const CHILD_ENV: &str = "CAVEPI_ROS2_NETNS";
const TEST_NAME: &str = "two_ros2_nodes_fly_the_twin";

fn interrupt(child: &Child) {
    let st = Command::new("kill").args(["-INT", &child.id().to_string()]).status().expect("kill -INT");
    assert!(st.success());
}

fn node(args: &[&str], out: &Path) -> Child {
    Command::new(BIN)
        .arg("node")
        .args(args)
        .arg("--out")
        .arg(out)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start cavepi node")
}

fn fly(dir: &Path) {
    let python = std::env::var_os("CAVEPI_PYTHON").expect("the outer test names the peer's Python");
    let script = cavepi_testkit::workspace_root(env!("CARGO_MANIFEST_DIR")).join("tests/peers/dds_peer.py");
    let watcher = Command::new(&python)
        .arg(&script)
        .args(["mission", "--seconds", "40", "--qr-arm-s", "1"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start the cyclonedds peer");
    let mut sitl = common::start_sitl(&dir.join("sitl"), &["--duration", "80", "--ros2"], Stdio::piped());
    let camera = "ros2:/sitl/down_camera/image_raw";
    let mut perception =
        node(&["perception", "--quiet", "--classical", "--down-camera", camera, "--mcap"], &dir.join("p"));
    let mut control = node(
        &[
            "control",
            "--quiet",
            "--mavlink",
            &sitl.mavlink,
            "--sonar",
            &sitl.sonar,
            "--duration",
            "36",
            "--arm-on-qr",
            "--mcap",
        ],
        &dir.join("c"),
    );
    let st = wait_for(&mut control, Duration::from_secs(60), "cavepi node control");
    let control_err = stderr_of(&mut control);
    interrupt(&perception);
    let pst = wait_for(&mut perception, Duration::from_secs(10), "cavepi node perception");
    let perception_err = stderr_of(&mut perception);
    std::thread::sleep(Duration::from_millis(300));
    interrupt(&sitl.child);
    let sst = wait_for(&mut sitl.child, Duration::from_secs(10), "cavepi sitl");
    let sitl_err = stderr_of(&mut sitl.child);
    assert!(st.success(), "control failed ({st}):\n{control_err}");
    assert!(control_err.contains("the vehicle is disarmed"), "{control_err}");
    assert!(pst.success(), "perception failed ({pst}):\n{perception_err}");
    assert!(sst.success(), "sitl failed ({sst}):\n{sitl_err}");
    for e in [&control_err, &perception_err, &sitl_err] {
        assert!(!e.contains("panicked"), "{e}");
    }

    let text = std::fs::read_to_string(dir.join("sitl/sitl-summary.json")).unwrap();
    let s: serde_json::Value = serde_json::from_str(&text).unwrap();
    let f = |k: &str| s[k].as_f64().unwrap_or_else(|| panic!("{k} in {text}"));
    assert_eq!(s["armed_ever"], true, "{text}");
    assert_eq!(s["armed_at_end"], false, "{text}");
    assert!((f("max_depth_m") - f("depth_target_m")).abs() < 0.08, "{text}");
    let score = &s["score"];
    assert!(score["progress_m"].as_f64().unwrap() > 0.3, "followed the line: {text}");
    assert!(score["tracking_error_cm"]["mean"].as_f64().unwrap() < 10.0, "{text}");
    assert_eq!(s["collisions"], 0, "{text}");

    // the control loop's frames all came over DDS, stamped
    let log = std::fs::read_to_string(dir.join("c/run-log.jsonl")).unwrap();
    let lines: Vec<serde_json::Value> = log.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    let count = |hop: &str| lines.iter().filter(|l| l["hop"] == hop).count();
    assert!(count("frame_in") > 60, "{} frames", count("frame_in"));
    let via =
        |t: &str| lines.iter().filter(|l| l["hop"] == "observation" && l["data"]["stages_ms"]["via"] == t).count();
    // until the nodes discover each other the perception node also sends datagrams, so the
    // first frames may come by UDP; after that, DDS
    assert!(via("dds") > 60 && via("udp") < 10, "dds {} udp {}", via("dds"), via("udp"));
    let switches: Vec<&serde_json::Value> = lines.iter().filter(|l| l["hop"] == "transport").collect();
    assert!(switches.last().is_none_or(|l| l["data"]["to"] == "dds"), "{switches:?}");
    let lat: Vec<f64> = lines
        .iter()
        .filter(|l| l["hop"] == "latency")
        .map(|l| l["data"]["frame_to_command_ms"].as_f64().unwrap())
        .collect();
    assert!(lat.len() > 60 && lat.iter().all(|&ms| (0.0..1500.0).contains(&ms)), "{lat:?}");
    assert!(log.lines().last().unwrap().contains("shutdown_done"));
    // armed by the peer's code, not by a timer
    let armed_by: Vec<&serde_json::Value> = lines.iter().filter(|l| l["hop"] == "diver_command").collect();
    assert!(armed_by.first().is_some_and(|l| l["data"]["command"] == "arm"), "{armed_by:?}");

    // what the Cyclone DDS participant saw while the mission ran
    let out = watcher.wait_with_output().expect("the peer ran");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "peer failed:\n{stdout}\n{}", String::from_utf8_lossy(&out.stderr));
    let report: serde_json::Value = serde_json::from_str(stdout.lines().last().unwrap()).unwrap();
    let t = &report["topics"];
    for (topic, at_least) in [
        ("angle", 60),
        ("state", 60),
        ("phase", 300),
        ("map", 60),
        ("sitl/down_camera/image_raw", 60),
        ("line_observation", 60),
    ] {
        assert!(t[topic]["count"].as_u64().unwrap() >= at_least, "{topic}: {}", t[topic]);
    }
    let img = &t["sitl/down_camera/image_raw"]["last"];
    assert_eq!((img["encoding"].as_str(), img["frame_id"].as_str()), (Some("rgb8"), Some("down_camera")), "{img}");
    assert_eq!(img["len"].as_u64(), Some(img["step"].as_u64().unwrap() * img["height"].as_u64().unwrap()));
    let truth: serde_json::Value = serde_json::from_str(t["sitl/truth"]["last"]["data"].as_str().unwrap()).unwrap();
    assert!(t["sitl/truth"]["count"].as_u64().unwrap() >= 300, "{}", t["sitl/truth"]["count"]);
    assert!(truth["tracking_error_cm"].is_number() && truth["mode"].is_string(), "{truth}");
    let values = |k: &str| {
        t[k]["values"].as_array().unwrap().iter().map(|v| v.as_str().unwrap().to_string()).collect::<Vec<_>>()
    };
    assert!(values("state").contains(&"straight".to_string()), "{:?}", values("state"));
    assert!(values("phase").contains(&"follow".to_string()), "{:?}", values("phase"));

    let plog = std::fs::read_to_string(dir.join("p/node-log.jsonl")).unwrap();
    assert!(plog.matches("observation_out").count() > 60);
    // the frames came over DDS, stamped at the twin's render: the latency from the stamp
    // includes the image's trip
    let c2r: Vec<f64> = lines
        .iter()
        .filter(|l| l["hop"] == "latency")
        .filter_map(|l| l["data"]["capture_to_receipt_ms"].as_f64())
        .collect();
    assert!(c2r.len() > 60 && c2r.iter().all(|&ms| ms >= 0.0), "{c2r:?}");

    // each node's dive record, read by rosbags and the mcap package: the perception node's
    // frames with their observations, the control node's ticks
    let p = common::read_dive_record(&dir.join("p/dive"));
    let pt = &p["rosbags"]["topics"];
    let frames = pt["/down_camera/image_raw/compressed"].as_u64().unwrap() as usize;
    let published = plog.matches("observation_out").count();
    assert!((published.saturating_sub(2)..=published + 2).contains(&frames), "{frames} frames, {published} published");
    assert_eq!(pt["/line_observation"].as_u64(), Some(frames as u64));
    assert_eq!(p["rosbags"]["frame_shapes"], serde_json::json!([[480, 640, 3]]));
    assert!(pt.get("/command").is_none(), "{pt}");
    let c = common::read_dive_record(&dir.join("c/dive"));
    let ct = &c["rosbags"]["topics"];
    assert_eq!(ct["/command"].as_u64(), Some(count("command") as u64), "{ct}");
    assert_eq!(ct["/autonomy/decision"], ct["/autonomy/inputs"]);
    assert!(ct.get("/down_camera/image_raw/compressed").is_none(), "{ct}");
}

#[test]
#[ignore = "long: three processes for 40 s; the test script runs it with --release -- --include-ignored"]
fn two_ros2_nodes_fly_the_twin() {
    if std::env::var_os(CHILD_ENV).is_some() {
        let dir = cavepi_testkit::temp_dir("ros2-nodes");
        fly(&dir);
        let _ = std::fs::remove_dir_all(&dir);
        println!("CHILD OK");
        return;
    }
    let python = cavepi_testkit::peer_python(env!("CARGO_MANIFEST_DIR"), "cyclonedds", "cyclonedds==11.0.1");
    cavepi_testkit::rerun_in_netns(TEST_NAME, CHILD_ENV, &[("CAVEPI_PYTHON", python.as_os_str())]);
}
