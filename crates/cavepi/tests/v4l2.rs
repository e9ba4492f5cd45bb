//! `cavepi run` with V4L2 camera sources that cannot work on this machine (there is no camera):
//! a missing `/dev/videoN` and a file that is not a V4L2 device. Each is retried the authors'
//! way (10 open attempts, 1 s apart, every one a `camera_event`), then the vehicle (`cavepi
//! sitl` in another process) is shut down and `run` exits 4 with a clear message, no panic.
//! About 12 s of wall time each.

use std::io::Read;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

mod common;

use common::{Sitl, BIN};

fn start_sitl(out: &Path) -> Sitl {
    common::start_sitl(out, &[], Stdio::null())
}

/// Runs `cavepi run` against a fresh twin with `camera` as the down camera; returns the exit
/// code, stderr, the wall time and the `camera_event` notes of the run log.
fn run_with_camera(
    tag: &str,
    camera: &str,
) -> (Option<i32>, String, Duration, Vec<serde_json::Value>, serde_json::Value) {
    let dir = cavepi_testkit::temp_dir(tag);
    let sitl = start_sitl(&dir.join("sitl"));
    let t0 = Instant::now();
    let mut child = Command::new(BIN)
        .args(["run", "--quiet", "--classical", "--mavlink", &sitl.mavlink, "--sonar", &sitl.sonar])
        .args(["--down-camera", camera, "--duration", "60", "--out"])
        .arg(dir.join("run"))
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start cavepi run");
    let mut err = child.stderr.take().unwrap();
    let reader = std::thread::spawn(move || {
        let mut s = String::new();
        let _ = err.read_to_string(&mut s);
        s
    });
    let st = loop {
        if let Some(st) = child.try_wait().unwrap() {
            break st;
        }
        if t0.elapsed() > Duration::from_secs(40) {
            let _ = child.kill();
            panic!("cavepi run --down-camera {camera} did not exit within 40 s");
        }
        std::thread::sleep(Duration::from_millis(100));
    };
    let took = t0.elapsed();
    let err = reader.join().unwrap();
    let log: Vec<serde_json::Value> = std::fs::read_to_string(dir.join("run/run-log.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let notes = log.iter().filter(|v| v["hop"] == "camera_event").map(|v| v["data"]["note"].clone()).collect();
    let last = log.last().unwrap().clone();
    drop(sitl);
    let _ = std::fs::remove_dir_all(&dir);
    (st.code(), err, took, notes, last)
}

/// The checks both cases share: 10 failed attempts, numbered, each with `want` in its error,
/// 1 s apart, then exit 4 after an acknowledged shutdown.
fn check_ten_attempts_then_exit_4(camera: &str, want: &str, tag: &str) {
    let (code, err, took, notes, last) = run_with_camera(tag, camera);
    assert_eq!(code, Some(4), "expected exit 4 (camera lost):\n{err}");
    assert!(!err.contains("panicked"), "{err}");
    assert!(err.contains("the down camera is gone"), "{err}");
    assert!(err.contains("no stream after 10 open attempts"), "{err}");
    assert_eq!(notes.len(), 10, "{notes:?}");
    for (i, n) in notes.iter().enumerate() {
        assert_eq!(n["event"], "open_failed", "{n}");
        assert_eq!(n["attempt"], i as u64 + 1, "{n}");
        assert_eq!(n["of"], 10, "{n}");
        let e = n["error"].as_str().unwrap();
        assert!(e.contains(want), "attempt {}: {e:?} lacks {want:?}", i + 1);
    }
    // 9 pauses of 1 s between the 10 attempts
    assert!(took >= Duration::from_secs(9), "10 attempts 1 s apart took only {took:?}");
    assert_eq!(last["hop"], "shutdown_done", "{last}");
    assert_eq!(last["data"]["ok"], true, "{last}");
}

#[test]
fn a_missing_v4l2_camera_is_retried_then_the_vehicle_is_shut_down() {
    check_ten_attempts_then_exit_4(
        "/dev/video99",
        "/dev/video99: cannot open: No such file or directory",
        "v4l2-missing",
    );
}

#[test]
fn a_file_that_is_not_a_v4l2_device_is_reported_as_such() {
    check_ten_attempts_then_exit_4("v4l2:/dev/null", "/dev/null: not a V4L2 device (VIDIOC_QUERYCAP", "v4l2-null");
}

#[test]
fn bad_v4l2_specs_are_errors_not_panics() {
    let dir = cavepi_testkit::temp_dir("v4l2-bad");
    for cam in ["v4l2:", "v4l2:99999999999"] {
        let o =
            Command::new(BIN).args(["run", "--classical", "--down-camera", cam, "--out"]).arg(&dir).output().unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(1), "{cam}: {err}");
        assert!(err.contains("--down-camera") && err.contains("not a V4L2 device path or index"), "{cam}: {err}");
        assert!(!err.contains("panicked"), "{cam}: {err}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}
