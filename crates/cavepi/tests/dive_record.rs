//! `cavepi sim --mcap`: the dive record read by two readers we did not write
//! (`tests/peers/dive_record.py`: rosbags' AnyReader over the rosbag2 directory, and the `mcap`
//! package decoding each message with the schema stored in the file), checked against the
//! mission's own outputs; the record leaves the mission unchanged and is the same file for
//! the same seed.

mod common;

use common::BIN;
use serde_json::Value;
use std::path::Path;
use std::process::Command;

fn sim(out: &Path, mcap: bool) {
    let mut c = Command::new(BIN);
    c.args(["sim", "--duration", "30", "--seed", "3", "--no-plots", "--quiet", "--out"]).arg(out);
    if mcap {
        c.arg("--mcap");
    }
    let o = c.output().expect("run cavepi sim");
    assert!(o.status.success(), "{}\n{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
    if mcap {
        assert!(String::from_utf8_lossy(&o.stdout).contains("dive record: "), "{}", String::from_utf8_lossy(&o.stdout));
    }
}

fn summary(out: &Path) -> Value {
    let mut v: Value = serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    v.as_object_mut().unwrap().remove("wall_time_s");
    v
}

/// A column of samples.csv.
fn column(out: &Path, name: &str) -> Vec<f64> {
    let csv = std::fs::read_to_string(out.join("samples.csv")).unwrap();
    let mut lines = csv.lines();
    let col = lines.next().unwrap().split(',').position(|h| h == name).unwrap();
    lines.map(|l| l.split(',').nth(col).unwrap().parse().unwrap()).collect()
}

/// `theirs` (the record, as a peer read it) is `ours` (samples.csv, written with `decimals`).
fn same_series(what: &str, theirs: &Value, ours: &[f64], decimals: i32) {
    let theirs: Vec<f64> = theirs.as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
    assert_eq!(theirs.len(), ours.len(), "{what}");
    let tol = 0.51 * 10f64.powi(-decimals);
    for (i, (x, y)) in theirs.iter().zip(ours).enumerate() {
        assert!((x - y).abs() <= tol + y.abs() * 1e-6, "{what}, sample {i}: record {x}, samples.csv {y}");
    }
}

/// The topics docs/foxglove-layout.json shows and the type each panel needs; the file must be
/// what scripts/foxglove_layout.py makes with the Foxglove SDK's layout types (PyPI
/// `foxglove-sdk`), so every panel and setting in it is one the SDK knows.
fn layout_topics() -> Vec<(String, &'static str)> {
    let python = cavepi_testkit::peer_python(env!("CARGO_MANIFEST_DIR"), "foxglove.layouts", "foxglove-sdk==0.30.3");
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let o = Command::new(&python).arg(root.join("scripts/foxglove_layout.py")).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let shipped = std::fs::read_to_string(root.join("docs/foxglove-layout.json")).unwrap();
    assert!(
        String::from_utf8_lossy(&o.stdout) == shipped,
        "docs/foxglove-layout.json is not scripts/foxglove_layout.py's output: run it with the file as its argument"
    );
    let layout: Value = serde_json::from_str(&shipped).unwrap();
    let mut out = Vec::new();
    fn walk(v: &Value, out: &mut Vec<(String, &'static str)>) {
        match v {
            Value::Object(m) => {
                if let Some(t) = m.get("imageTopic").and_then(Value::as_str) {
                    out.push((t.into(), "sensor_msgs/msg/CompressedImage"));
                }
                for t in m.get("annotations").and_then(Value::as_object).into_iter().flat_map(|a| a.keys()) {
                    out.push((t.clone(), "visualization_msgs/msg/ImageMarker"));
                }
                if m.get("panelType").and_then(Value::as_str) == Some("ThreeDee") {
                    for t in m["config"]["topics"].as_object().unwrap().keys() {
                        out.push((t.clone(), "nav_msgs/msg/Path"));
                    }
                }
                let field = match m.get("panelType").and_then(Value::as_str) {
                    Some("Plot") => Some("std_msgs/msg/Float32"),
                    Some("StateTransitions") => Some("std_msgs/msg/String"),
                    _ => None,
                };
                if let Some(ty) = field {
                    for p in m["config"]["paths"].as_array().unwrap() {
                        let value = p["value"].as_str().unwrap();
                        let (topic, field) = value.split_once('.').unwrap();
                        assert_eq!(field, "data", "{value}");
                        out.push((topic.into(), ty));
                    }
                }
                m.values().for_each(|x| walk(x, out));
            }
            Value::Array(a) => a.iter().for_each(|x| walk(x, out)),
            _ => {}
        }
    }
    walk(&layout, &mut out);
    assert_eq!(out.len(), 8, "{out:?}");
    out
}

/// An injected fault is in the twin's record as it starts and ends, and the safety layer's
/// reaction beside it.
#[test]
#[ignore = "peer: rosbags and mcap (Python) read the record; the test script runs it with --release -- --include-ignored"]
fn the_twins_record_says_when_a_fault_starts_and_ends() {
    let dir = cavepi_testkit::temp_dir("dive-fault");
    let o = Command::new(BIN)
        .args(["sim", "--duration", "20", "--no-plots", "--quiet", "--mcap", "--fault", "imu-nan@12+3", "--out"])
        .arg(&dir)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let r = common::read_dive_record(&dir.join("dive"));
    let faults = r["rosbags"]["faults"].as_array().unwrap();
    assert_eq!(faults.len(), 2, "{faults:?}");
    assert_eq!((&faults[0]["state"], &faults[1]["state"]), (&serde_json::json!("starts"), &serde_json::json!("ends")));
    assert!((faults[0]["t_s"].as_f64().unwrap() - 12.0).abs() < 1e-6, "{faults:?}");
    assert!((faults[1]["t_s"].as_f64().unwrap() - 15.0).abs() < 1e-6, "{faults:?}");
    assert_eq!(faults[0]["fault"]["kind"], "imu-nan", "{faults:?}");
    // the safety layer rejected the readings meanwhile
    assert!(r["rosbags"]["topics"]["/events"].as_u64().unwrap_or(0) > 0, "{}", r["rosbags"]["topics"]);
    assert_eq!(r["rosbags"]["types"]["/truth/faults"], "std_msgs/msg/String");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
#[ignore = "peer: rosbags, mcap and foxglove-sdk (Python); the test script runs it with --release -- --include-ignored"]
fn rosbags_and_mcap_read_the_dive_record_and_it_matches_the_mission() {
    let dir = cavepi_testkit::temp_dir("dive-record");
    let (a, b, plain) = (dir.join("a"), dir.join("b"), dir.join("plain"));
    sim(&a, true);
    sim(&b, true);
    sim(&plain, false);

    // the record only looks: the mission is the same without it, and the file is the same
    // for the same seed
    assert_eq!(summary(&a), summary(&plain), "the record changed the mission");
    assert_eq!(std::fs::read(a.join("samples.csv")).unwrap(), std::fs::read(plain.join("samples.csv")).unwrap());
    let (ma, mb) =
        (std::fs::read(a.join("dive/dive_0.mcap")).unwrap(), std::fs::read(b.join("dive/dive_0.mcap")).unwrap());
    assert!(ma == mb, "two runs of one seed wrote different records ({} and {} bytes)", ma.len(), mb.len());
    assert!(!plain.join("dive").exists(), "a record without --mcap");

    let r = common::read_dive_record(&a.join("dive"));
    let rb = &r["rosbags"];
    let mc = &r["mcap"];
    let count = |t: &str| rb["topics"][t].as_u64().unwrap_or_else(|| panic!("no {t} in {}", rb["topics"]));
    let s = summary(&a);
    // one JPEG per processed frame, 640x480, decoded by OpenCV, not blank
    assert_eq!(count("/down_camera/image_raw/compressed"), s["perception_frames"].as_u64().unwrap());
    assert_eq!(rb["frames"], s["perception_frames"]);
    assert_eq!(rb["frame_shapes"], serde_json::json!([[480, 640, 3]]));
    assert_eq!(rb["frame_formats"], serde_json::json!(["jpeg"]));
    assert!(rb["frame_mean_min"].as_f64().unwrap() > 10.0, "{}", rb["frame_mean_min"]);
    assert_eq!(count("/map/markers"), 2 * count("/down_camera/image_raw/compressed"));
    assert_eq!(count("/line_observation"), count("/down_camera/image_raw/compressed"));
    // a control tick at 20 Hz: 30 s -> 600 ticks
    for t in ["/imu", "/pressure", "/depth_m", "/phase", "/command"] {
        assert_eq!(count(t), 600, "{t}");
    }
    assert!(count("/sonar") > 100 && count("/sonar") < 600, "{}", count("/sonar"));
    assert!(rb["quaternion_norm_max_error"].as_f64().unwrap() < 1e-9);
    assert_eq!(rb["stamps_after_log_time"], 0);
    // the ground truth is the mission's: the tracking error series is samples.csv's
    same_series("tracking_error_cm", &rb["truth_tracking_error_cm"], &column(&a, "tracking_error_cm"), 2);
    let depth = column(&a, "depth_m");
    same_series("depth_m", &rb["truth_depth_m"], &depth, 4);
    assert!(depth.iter().fold(0.0f64, |m, d| m.max(*d)) > 0.3, "the vehicle never dived");
    // the paths Foxglove's 3D panel draws, ENU in `map`: the last track ends where the camera
    // was when it was sent, the line is the world's (tank-rectangle: a closed rectangle, 5 points)
    let track = &rb["last_paths"]["/truth/camera_path"];
    assert_eq!((&track["frame_id"], &track["pose_frames"]), (&serde_json::json!("map"), &serde_json::json!(["map"])));
    let [n, e, d] = [0, 1, 2].map(|k| track["camera_ned_m_then"][k].as_f64().unwrap());
    assert_eq!(track["last"], serde_json::json!([e, n, -d]), "{track}");
    assert!(track["poses"].as_u64().unwrap() >= 5, "{track}");
    assert_eq!(count("/truth/camera_path"), 30, "once a second");
    let line = &rb["last_paths"]["/map/caveline"];
    assert_eq!(line["poses"], 5, "{line}");
    assert_eq!(count("/map/caveline"), 6, "every 5 s");
    // every topic of the shipped Foxglove layout is in the record, with a type its panel draws
    for (topic, want) in layout_topics() {
        assert_eq!(rb["types"][&topic], want, "{topic} of docs/foxglove-layout.json");
    }
    // the mcap package decoded every message from the file's own schemas, ros2 profile
    assert_eq!(mc["profile"], "ros2");
    assert_eq!(mc["topics"], rb["topics"]);
    let total: u64 = rb["topics"].as_object().unwrap().values().map(|v| v.as_u64().unwrap()).sum();
    assert_eq!(mc["decoded"].as_u64(), Some(total));
    assert_eq!(mc["statistics_message_count"].as_u64(), Some(total));
    assert_eq!(mc["schemas"]["/imu"], serde_json::json!(["sensor_msgs/msg/Imu", "ros2msg", "cdr"]));
    let sonar = mc["sonar_m"].as_array().unwrap();
    assert!(sonar[0].as_f64().unwrap() > 0.3 && sonar[1].as_f64().unwrap() < 5.0, "{sonar:?}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_record_that_cannot_be_created_stops_the_run_before_it_starts() {
    let dir = cavepi_testkit::temp_dir("dive-record-bad");
    // a file where the record's directory would go
    std::fs::write(dir.join("dive"), b"in the way").unwrap();
    let o = Command::new(BIN)
        .args(["sim", "--duration", "5", "--no-plots", "--quiet", "--mcap", "--out"])
        .arg(&dir)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success());
    assert!(stderr.contains("dive"), "{stderr}");
    assert!(!dir.join("summary.json").exists());
    for bad in ["8765", "localhost", ":8765", "127.0.0.1:port"] {
        let o = Command::new(BIN)
            .args(["sim", "--duration", "5", "--quiet", "--foxglove", bad, "--out"])
            .arg(&dir)
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && stderr.contains("expected HOST:PORT"), "{bad}: {stderr}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

fn replay(record: &Path, out: &Path, extra: &[&str]) -> Value {
    let o =
        Command::new(BIN).arg("replay").arg(record).args(["--quiet", "--out"]).arg(out).args(extra).output().unwrap();
    assert!(o.status.success(), "{}\n{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
    serde_json::from_str(&std::fs::read_to_string(out.join("replay.json")).unwrap()).unwrap()
}

#[test]
#[ignore = "peer: rosbags and mcap (Python) read the record; the test script runs it with --release -- --include-ignored"]
fn a_replay_with_unchanged_settings_decides_as_the_run_did_and_a_changed_gain_shows_where() {
    let dir = cavepi_testkit::temp_dir("dive-replay");
    for preset in ["paper", "cavepi"] {
        let run = dir.join(preset);
        let o = Command::new(BIN)
            .args(["sim", "--duration", "30", "--seed", "2", "--no-plots", "--quiet", "--mcap", "--mcap-frames", "png"])
            .args(["--preset", preset, "--out"])
            .arg(&run)
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let s = summary(&run);
        let follow_start = s["follow_start_s"].as_f64().expect("the mission followed the line");

        // lossless frames and the logged inputs: every observation and every decision again
        let same = replay(&run.join("dive"), &run.join("same"), &[]);
        assert_eq!(same["frames"], s["perception_frames"], "{preset}");
        assert_eq!(same["ticks"], 600, "{preset}");
        assert_eq!(same["frames_observed_differently"], 0, "{preset}: {same}");
        assert_eq!(same["ticks_differing"], 0, "{preset}: {}", same["first_difference"]);
        // the replay's own record holds what the replay did
        let r = common::read_dive_record(&run.join("same/dive"));
        assert_eq!(r["rosbags"]["topics"]["/down_camera/image_raw/compressed"], s["perception_frames"]);
        assert_eq!(r["rosbags"]["topics"]["/command"], 600);
        assert_eq!(r["rosbags"]["frame_formats"], serde_json::json!(["png"]));

        // a weaker heading gain changes the yaw command, and only once it steers: the paper's
        // PD from the follow phase, our follower from arming (it holds the line from then on)
        let gain = if preset == "paper" { "autopilot.heading_kp=1.0" } else { "follower.yaw_rate_per_rad=0.3" };
        let changed = replay(&run.join("dive"), &run.join("changed"), &["--set", gain]);
        assert_eq!(changed["frames_observed_differently"], 0, "{preset}");
        assert!(changed["ticks_differing"].as_u64().unwrap() > 10, "{preset}: {changed}");
        let by_field = changed["differences_by_field"].as_object().unwrap();
        assert!(by_field.contains_key("command.manual.r"), "{preset}: {by_field:?}");
        let t0 = changed["first_difference"]["t_s"].as_f64().unwrap();
        let steers_from = if preset == "paper" { follow_start } else { s["config"]["arm_at_s"].as_f64().unwrap() };
        assert!(t0 >= steers_from - 1e-9, "{preset}: first difference at {t0} s, steering from {steers_from} s");
        assert!(t0 < steers_from + 2.0, "{preset}: first difference at {t0} s, steering from {steers_from} s");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_file_that_is_not_a_record_is_named() {
    let dir = cavepi_testkit::temp_dir("dive-replay-bad");
    let junk = dir.join("junk.mcap");
    std::fs::write(&junk, b"not an mcap file at all").unwrap();
    for (path, want) in [(junk.clone(), "junk.mcap"), (dir.join("missing"), "missing")] {
        let o = Command::new(BIN).arg("replay").arg(&path).output().unwrap();
        let stderr = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && stderr.contains(want), "{stderr}");
        assert!(!stderr.contains("panicked"), "{stderr}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
#[ignore = "peer: a Foxglove client (Python); the test script runs it with --release -- --include-ignored"]
fn a_foxglove_client_receives_images_and_depth_while_the_mission_runs() {
    use std::io::{BufRead, BufReader};
    use std::process::Stdio;
    let python = cavepi_testkit::peer_python(
        env!("CARGO_MANIFEST_DIR"),
        "websockets, mcap_ros2, cv2",
        "websockets==17.4 mcap==1.6.0 mcap-ros2-support==0.6.0 opencv-python-headless",
    );
    let dir = cavepi_testkit::temp_dir("dive-live");
    let mut sim = Command::new(BIN)
        .args(["sim", "--duration", "60", "--no-plots", "--quiet", "--foxglove", "127.0.0.1:0"])
        .args(["--foxglove-wait", "60", "--mcap", "--out"])
        .arg(&dir)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut err = BufReader::new(sim.stderr.take().unwrap());
    let mut seen = String::new();
    let url = loop {
        let mut line = String::new();
        assert!(err.read_line(&mut line).unwrap() > 0, "sim ended before serving: {seen}");
        seen.push_str(&line);
        if let Some(rest) = line.strip_prefix("live view: ") {
            break rest.split_whitespace().next().unwrap().to_string();
        }
    };
    assert!(url.starts_with("ws://127.0.0.1:"), "{url}");
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/peers/foxglove_client.py");
    let o = Command::new(&python).arg(&script).args([&url, "3", "20"]).output().unwrap();
    let stdout = String::from_utf8_lossy(&o.stdout);
    let r: Value = serde_json::from_str(stdout.trim())
        .unwrap_or_else(|e| panic!("no report ({e}): {stdout}\n{}", String::from_utf8_lossy(&o.stderr)));
    assert_eq!(r["problems"], serde_json::json!([]), "{r}");
    let st = common::wait_for(&mut sim, std::time::Duration::from_secs(300), "cavepi sim");
    assert!(st.success(), "{seen}");

    assert_eq!(r["subprotocol"], "foxglove.sdk.v1");
    assert_eq!(r["server_info"]["name"], "cavepi");
    assert_eq!(r["advertised"]["/imu"], serde_json::json!(["sensor_msgs/msg/Imu", "ros2msg", "cdr"]));
    let images = r["images"].as_array().unwrap();
    assert!(images.len() >= 3, "{r}");
    for im in images {
        assert_eq!(im[1], "jpeg");
        assert_eq!(im[2], serde_json::json!([480, 640, 3]));
        assert!(im[3].as_f64().unwrap() > 10.0, "a blank frame: {im}");
    }
    let depths = r["depths"].as_array().unwrap();
    assert!(depths.len() >= 20, "{r}");
    // the client subscribed before the mission started: it has the first tick
    assert_eq!(depths[0][0], 0, "{depths:?}");
    let mut last_ns = None;
    for d in depths {
        let (ns, depth_m) = (d[0].as_u64().unwrap(), d[1].as_f64().unwrap());
        assert!(last_ns.is_none_or(|l| ns > l), "log times not increasing: {depths:?}");
        assert!((0.0..2.0).contains(&depth_m), "{depth_m}");
        // a control tick every 50 ms of mission time
        assert_eq!(ns % 50_000_000, 0, "{ns}");
        last_ns = Some(ns);
    }
    // the same messages went into the file
    let rec = common::read_dive_record(&dir.join("dive"));
    assert_eq!(rec["rosbags"]["topics"]["/depth_m"], 1200);
    // every topic of the file was advertised before the mission started, with its type
    for (topic, ty) in rec["rosbags"]["types"].as_object().unwrap() {
        assert_eq!(r["advertised"][topic][0], *ty, "{topic}: {r}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}
