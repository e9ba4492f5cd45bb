//! Faults on the vehicle's wires and `cavepi teleop`, against `cavepi sitl` in another process
//! (docs/vehicle.md): a camera stream that drops and comes back, one that never comes back, a
//! sonar that stops answering, and the keyboard driving the twin. About 15 s of wall time each.

use std::io::{Read, Write};
use std::net::{TcpListener, UdpSocket};
use std::path::Path;
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

mod common;

use common::{Sitl, BIN};

fn start_sitl(out: &Path) -> Sitl {
    common::start_sitl(out, &[], Stdio::null())
}

fn start_run(s: &Sitl, out: &Path, camera: &str, sonar: &str, extra: &[&str]) -> Child {
    Command::new(BIN)
        .args(["run", "--quiet", "--classical", "--mavlink", &s.mavlink, "--sonar", sonar, "--down-camera", camera])
        .arg("--out")
        .arg(out)
        .args(extra)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start cavepi run")
}

/// Waits for the exit, reading stderr on the way (so the child never blocks on the pipe).
fn finish(mut child: Child, limit: Duration, what: &str) -> (ExitStatus, String) {
    let mut err = child.stderr.take().unwrap();
    let reader = std::thread::spawn(move || {
        let mut s = String::new();
        let _ = err.read_to_string(&mut s);
        s
    });
    let t0 = Instant::now();
    let st = loop {
        if let Some(st) = child.try_wait().unwrap() {
            break st;
        }
        if t0.elapsed() > limit {
            let _ = child.kill();
            panic!("{what} did not exit within {limit:?}");
        }
        std::thread::sleep(Duration::from_millis(100));
    };
    (st, reader.join().unwrap())
}

fn log_lines(path: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(path).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect()
}

/// Sends CPF1 frames (grey, 64x48) to one client at 10 Hz for `for_s`, then closes it.
fn serve_one_client(listener: &TcpListener, for_s: f64, stop: &AtomicBool) {
    let (mut s, _) = listener.accept().unwrap();
    let (w, h) = (64u16, 48u16);
    let t0 = Instant::now();
    while t0.elapsed().as_secs_f64() < for_s && !stop.load(Ordering::Relaxed) {
        let mut buf = Vec::new();
        buf.extend_from_slice(b"CPF1");
        buf.extend_from_slice(&w.to_le_bytes());
        buf.extend_from_slice(&h.to_le_bytes());
        buf.extend_from_slice(&(t0.elapsed().as_micros() as u64).to_le_bytes());
        buf.resize(16 + w as usize * h as usize * 3, 90);
        if s.write_all(&buf).is_err() {
            return;
        }
        std::thread::sleep(Duration::from_millis(100));
    }
}

fn camera_events(log: &[serde_json::Value]) -> Vec<(f64, String)> {
    log.iter()
        .filter(|v| v["hop"] == "camera_event")
        .map(|v| (v["t_s"].as_f64().unwrap(), v["data"]["note"]["event"].as_str().unwrap().to_string()))
        .collect()
}

#[test]
#[ignore = "long: real-time sitl and run processes; the test script runs it with --release -- --include-ignored"]
fn a_camera_that_drops_and_comes_back_is_reopened() {
    let dir = cavepi_testkit::temp_dir("vehicle-camera-back");
    let sitl = start_sitl(&dir.join("sitl"));
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = listener.local_addr().unwrap();
    let stop = Arc::new(AtomicBool::new(false));
    let server = {
        let stop = stop.clone();
        std::thread::spawn(move || {
            serve_one_client(&listener, 2.0, &stop);
            drop(listener);
            // down for 1.2 s: the first re-open attempts are refused
            std::thread::sleep(Duration::from_millis(1200));
            let listener = TcpListener::bind(addr).unwrap();
            serve_one_client(&listener, 60.0, &stop);
        })
    };
    let run = start_run(&sitl, &dir.join("run"), &format!("tcp:{addr}"), &sitl.sonar, &["--duration", "8"]);
    let (st, err) = finish(run, Duration::from_secs(30), "cavepi run");
    stop.store(true, Ordering::Relaxed);
    server.join().unwrap();
    assert!(st.success(), "run failed ({st}):\n{err}");
    assert!(!err.contains("panicked"), "{err}");
    assert!(err.contains("\"reopened\""), "{err}");
    let log = log_lines(&dir.join("run/run-log.jsonl"));
    let ev = camera_events(&log);
    let kinds: Vec<&str> = ev.iter().map(|(_, k)| k.as_str()).collect();
    assert_eq!(kinds.first(), Some(&"opened"), "{kinds:?}");
    assert!(kinds.contains(&"dropped") && kinds.contains(&"open_failed"), "{kinds:?}");
    let reopened_s = ev.iter().find(|(_, k)| k == "reopened").unwrap_or_else(|| panic!("{kinds:?}")).0;
    // frames flow again after the re-open
    let after = log.iter().filter(|v| v["hop"] == "frame_in" && v["t_s"].as_f64().unwrap() > reopened_s).count();
    assert!(after > 10, "{after} frames after the re-open");
    assert!(log.last().unwrap()["hop"] == "shutdown_done");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
#[ignore = "long: real-time sitl and run processes; the test script runs it with --release -- --include-ignored"]
fn a_camera_that_never_comes_back_shuts_the_vehicle_down() {
    let dir = cavepi_testkit::temp_dir("vehicle-camera-gone");
    let sitl = start_sitl(&dir.join("sitl"));
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = listener.local_addr().unwrap();
    let server = std::thread::spawn(move || {
        // long enough for run to find the vehicle and arm it
        serve_one_client(&listener, 4.0, &AtomicBool::new(false));
    });
    let run = start_run(&sitl, &dir.join("run"), &format!("tcp:{addr}"), &sitl.sonar, &["--duration", "30"]);
    let (st, err) = finish(run, Duration::from_secs(30), "cavepi run");
    server.join().unwrap();
    assert_eq!(st.code(), Some(4), "expected exit 4 (camera lost), got {st}:\n{err}");
    assert!(err.contains("the down camera is gone") && !err.contains("panicked"), "{err}");
    let log = log_lines(&dir.join("run/run-log.jsonl"));
    let ev = camera_events(&log);
    let failed = ev.iter().filter(|(_, k)| k == "open_failed").count();
    assert_eq!(failed, 5, "the authors re-open 5 times: {ev:?}");
    let last = log.last().unwrap();
    assert_eq!(last["hop"], "shutdown_done");
    assert_eq!(last["data"]["ok"], true, "{last}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
#[ignore = "long: real-time sitl and run processes; the test script runs it with --release -- --include-ignored"]
fn a_sonar_that_stops_answering_keeps_the_last_good_reading() {
    let dir = cavepi_testkit::temp_dir("vehicle-sonar");
    let sitl = start_sitl(&dir.join("sitl"));
    // a UDP relay to the twin's sonar that goes silent after 3 s
    let relay = UdpSocket::bind("127.0.0.1:0").unwrap();
    let relay_addr = relay.local_addr().unwrap();
    let upstream = UdpSocket::bind("127.0.0.1:0").unwrap();
    upstream.connect(sitl.sonar.strip_prefix("udp:").unwrap_or(&sitl.sonar)).unwrap();
    upstream.set_read_timeout(Some(Duration::from_millis(300))).unwrap();
    relay.set_read_timeout(Some(Duration::from_millis(100))).unwrap();
    let stop = Arc::new(AtomicBool::new(false));
    let th = {
        let stop = stop.clone();
        std::thread::spawn(move || {
            let t0 = Instant::now();
            let mut buf = [0u8; 2048];
            while !stop.load(Ordering::Relaxed) {
                let Ok((n, from)) = relay.recv_from(&mut buf) else { continue };
                if t0.elapsed() > Duration::from_secs(3) {
                    continue;
                }
                upstream.send(&buf[..n]).unwrap();
                if let Ok(m) = upstream.recv(&mut buf) {
                    let _ = relay.send_to(&buf[..m], from);
                }
            }
        })
    };
    // the twin's camera is not needed: a grey stream keeps perception busy
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let cam = listener.local_addr().unwrap();
    let cam_stop = Arc::new(AtomicBool::new(false));
    let cam_th = {
        let s = cam_stop.clone();
        std::thread::spawn(move || serve_one_client(&listener, 60.0, &s))
    };
    let run =
        start_run(&sitl, &dir.join("run"), &format!("tcp:{cam}"), &format!("udp:{relay_addr}"), &["--duration", "10"]);
    let (st, err) = finish(run, Duration::from_secs(30), "cavepi run");
    stop.store(true, Ordering::Relaxed);
    cam_stop.store(true, Ordering::Relaxed);
    th.join().unwrap();
    cam_th.join().unwrap();
    assert!(st.success(), "run failed ({st}):\n{err}");
    assert!(err.contains("the sonar has not answered") && !err.contains("panicked"), "{err}");
    let log = log_lines(&dir.join("run/run-log.jsonl"));
    let accepted = log.iter().filter(|v| v["hop"] == "sonar" && v["data"]["accepted"] == true).count();
    assert!(accepted > 5, "{accepted} sonar readings accepted before the silence");
    assert!(log.iter().any(|v| v["hop"] == "sonar_error"), "timeouts are events");
    let silent = log.iter().find(|v| v["hop"] == "sonar_silent").expect("a sonar_silent event");
    assert!(!silent["data"]["kept"].is_null(), "{silent}");
    let t_silent = silent["t_s"].as_f64().unwrap();
    // the autopilot goes on, with the last accepted reading in its sensor frame
    let late: Vec<_> =
        log.iter().filter(|v| v["hop"] == "telemetry" && v["t_s"].as_f64().unwrap() > t_silent).collect();
    assert!(late.len() > 20, "{} telemetry ticks after the silence", late.len());
    assert!(late.iter().all(|v| !v["data"]["sonar"].is_null()), "the last good reading is kept");
    assert!(log.iter().any(|v| v["hop"] == "command" && v["t_s"].as_f64().unwrap() > t_silent + 2.0));
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
#[ignore = "long: real-time sitl and run processes; the test script runs it with --release -- --include-ignored"]
fn teleop_arms_the_twin_and_drives_it_down_and_round() {
    let dir = cavepi_testkit::temp_dir("vehicle-teleop");
    let mut sitl = start_sitl(&dir.join("sitl"));
    let mut tele = Command::new(BIN)
        .args(["teleop", "--mavlink", &sitl.mavlink, "--power-pct", "40"])
        .stdin(Stdio::piped())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start cavepi teleop");
    let mut keys = tele.stdin.take().unwrap();
    let mut press = |k: &[u8], times: usize| {
        for _ in 0..times {
            keys.write_all(k).unwrap();
            keys.flush().unwrap();
            std::thread::sleep(Duration::from_millis(100));
        }
    };
    press(b"1", 1);
    std::thread::sleep(Duration::from_millis(1500));
    press(b"k", 40); // down for 4 s
    press(b"d", 30); // turn to starboard for 3 s
    drop(keys); // the end of input quits
    let (st, err) = finish(tele, Duration::from_secs(20), "cavepi teleop");
    assert!(st.success(), "teleop failed ({st}):\n{err}");
    assert!(err.contains("the vehicle is disarmed") && !err.contains("panicked"), "{err}");
    assert!(err.contains("ARMED MANUAL"), "the status line shows the vehicle armed: {err}");
    assert!(err.contains("z  300"), "the status line shows the command: {err}");
    let _ = Command::new("kill").args(["-INT", &sitl.child.id().to_string()]).status();
    let _ = sitl.child.wait();
    let s: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("sitl/sitl-summary.json")).unwrap()).unwrap();
    assert_eq!(s["armed_ever"], true, "{s}");
    assert_eq!(s["armed_at_end"], false, "{s}");
    assert!(s["max_depth_m"].as_f64().unwrap() > 0.1, "{s}");
    // yaw changed while armed
    let csv = std::fs::read_to_string(dir.join("sitl/sitl-truth.csv")).unwrap();
    let head: Vec<&str> = csv.lines().next().unwrap().split(',').collect();
    let (yaw, armed) =
        (head.iter().position(|&c| c == "yaw_deg").unwrap(), head.iter().position(|&c| c == "armed").unwrap());
    let yaws: Vec<f64> = csv
        .lines()
        .skip(1)
        .map(|l| l.split(',').collect::<Vec<_>>())
        .filter(|f| f[armed] == "true" || f[armed] == "1")
        .map(|f| f[yaw].parse().unwrap())
        .collect();
    assert!(yaws.len() > 20, "{} armed samples", yaws.len());
    let turn = yaws.iter().map(|y| (y - yaws[0] + 540.0).rem_euclid(360.0) - 180.0).fold(0.0f64, f64::max);
    assert!(turn > 10.0, "turned {turn} deg");
    let _ = std::fs::remove_dir_all(&dir);
}
