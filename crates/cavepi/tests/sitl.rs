//! `cavepi sitl` and `cavepi run` in two processes on ephemeral ports: the twin as a vehicle on
//! the wire and the autonomy against it (docs/sitl.md). Real time, about 45 s of wall time for
//! the mission test and 20 s for the fault test (they run in parallel). The mission is judged
//! against `cavepi sim` flying it in the same test and by counts and orderings, not by how fast
//! this machine is.

use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

mod common;

use common::{stderr_of, wait_for, Sitl, BIN};

fn start_sitl(out: &Path, extra: &[&str]) -> Sitl {
    common::start_sitl(out, extra, Stdio::piped())
}

fn start_run(s: &Sitl, out: &Path, extra: &[&str]) -> Child {
    Command::new(BIN)
        .args(["run", "--quiet", "--mavlink", &s.mavlink, "--sonar", &s.sonar, "--down-camera", &s.camera])
        .arg("--out")
        .arg(out)
        .args(extra)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start cavepi run")
}

fn interrupt(child: &Child) {
    let st = Command::new("kill").args(["-INT", &child.id().to_string()]).status().expect("kill -INT");
    assert!(st.success());
}

/// The mean and the 95th percentile (nearest rank) of |x|.
fn mean_p95(x: impl Iterator<Item = f64>) -> (f64, f64) {
    let mut a: Vec<f64> = x.map(f64::abs).collect();
    assert!(!a.is_empty(), "no samples");
    a.sort_by(f64::total_cmp);
    let mean = a.iter().sum::<f64>() / a.len() as f64;
    (mean, a[((0.95 * a.len() as f64).ceil() as usize).clamp(1, a.len()) - 1])
}

/// One 10 Hz sample of a twin's log: time, camera position, signed tracking error.
struct Sample {
    t_s: f64,
    n_m: f64,
    e_m: f64,
    err_cm: f64,
}

/// The samples of a CSV log (`sitl-truth.csv` or `sim`'s `samples.csv`, by column name) that
/// `keep` selects.
fn follow_samples(csv: &str, keep: impl Fn(&std::collections::HashMap<&str, &str>) -> bool) -> Vec<Sample> {
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    lines
        .map(|l| header.iter().copied().zip(l.split(',')).collect::<std::collections::HashMap<_, _>>())
        .filter(|r| keep(r))
        .map(|r| {
            let x = |k: &str| r[k].parse::<f64>().unwrap_or_else(|e| panic!("{k} = {:?}: {e}", r.get(k)));
            Sample { t_s: x("t_s"), n_m: x("cam_n_m"), e_m: x("cam_e_m"), err_cm: x("tracking_error_cm") }
        })
        .collect()
}

#[test]
#[ignore = "long: real-time sitl and run processes, the record read by rosbags (Python); the test script runs it with --release -- --include-ignored"]
fn two_processes_fly_the_default_mission() {
    let dir = cavepi_testkit::temp_dir("sitl-mission");
    // The yardstick: the in-process twin flying the same world, seed and configuration,
    // a little longer than the SITL mission's follow phase lasts. It is deterministic and needs
    // no wall clock, so it runs beside the real-time pair (a few seconds of one core).
    let sim_out = dir.join("sim");
    let mut sim = Command::new(BIN)
        .args(["sim", "--world", "tank-rectangle", "--seed", "1", "--duration", "46"])
        .args(["--no-plots", "-q", "--out"])
        .arg(&sim_out)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start cavepi sim");
    let mut sitl = start_sitl(&dir.join("sitl"), &["--duration", "80", "--mcap"]);
    let mut run = start_run(&sitl, &dir.join("run"), &["--classical", "--duration", "42", "--mcap"]);
    let st = wait_for(&mut run, Duration::from_secs(70), "cavepi run");
    let run_err = stderr_of(&mut run);
    assert!(st.success(), "run failed ({st}):\n{run_err}");
    assert!(run_err.contains("the vehicle is disarmed"), "{run_err}");
    // the sitl's Ctrl-C path writes the summary
    std::thread::sleep(Duration::from_millis(500));
    interrupt(&sitl.child);
    let st = wait_for(&mut sitl.child, Duration::from_secs(10), "cavepi sitl");
    let sitl_err = stderr_of(&mut sitl.child);
    assert!(st.success(), "sitl failed ({st}):\n{sitl_err}");
    assert!(!run_err.contains("panicked") && !sitl_err.contains("panicked"));

    let text = std::fs::read_to_string(dir.join("sitl/sitl-summary.json")).unwrap();
    let s: serde_json::Value = serde_json::from_str(&text).unwrap();
    let f = |k: &str| s[k].as_f64().unwrap_or_else(|| panic!("{k} in {text}"));
    assert_eq!(s["armed_ever"], true, "{text}");
    assert_eq!(s["armed_at_end"], false, "{text}");
    assert_eq!(s["lights_on_at_end"], false, "{text}");
    assert!(s["disarm_reasons"].as_array().unwrap().iter().any(|r| r == "Command"), "{text}");
    // dived to the target depth and held it while following
    assert!((f("max_depth_m") - f("depth_target_m")).abs() < 0.08, "{text}");
    let score = &s["score"];
    assert!(score["depth_error_cm"]["mean"].as_f64().unwrap() < 5.0, "{text}");
    assert_eq!(s["collisions"], 0, "{text}");

    // followed the line
    assert!(score["samples"].as_u64().unwrap() > 100, "{text}");
    assert!(score["progress_m"].as_f64().unwrap() > 0.6, "{text}");
    // the truth log is there
    let csv = std::fs::read_to_string(dir.join("sitl/sitl-truth.csv")).unwrap();
    assert!(csv.starts_with("t_s,cam_n_m"), "{}", &csv[..80.min(csv.len())]);
    assert!(csv.lines().count() > 400);

    // followed it as the in-process twin does, sample for sample from the start of the follow
    // phase (10 Hz in both logs). Over the wire the perception latency is the render, the
    // transfer, the processing and the wait for the next tick (tens of ms), which a loaded
    // machine stretches; the twin delays every observation by the configured 0.275 s. Over
    // this window the twin itself barely depends on that latency: from 0.05 s to 0.8 s its
    // path stays within 3.5 cm of the one at 0.275 s, its mean error over the first 250
    // samples within 1.4-1.9 cm and its p95 within 10-13.6 cm (the first corner, reached near
    // the end, dominates both). So the margins below hold however busy the machine is, and a
    // SITL run outside them has a defect on the path over the wire.
    let st = wait_for(&mut sim, Duration::from_secs(240), "cavepi sim");
    assert!(st.success(), "sim failed ({st}):\n{}", stderr_of(&mut sim));
    let twin_csv = std::fs::read_to_string(sim_out.join("samples.csv")).unwrap();
    let scored = follow_samples(&csv, |r| r["scored"] == "1");
    let twin = follow_samples(&twin_csv, |r| r["phase"] == "Follow");
    // the summary scores exactly the truth log's scored rows (written to 0.01 cm)
    let n = scored.len();
    assert_eq!(score["samples"].as_u64().unwrap() as usize, n, "{text}");
    let (mean, p95) = mean_p95(scored.iter().map(|r| r.err_cm));
    assert!((score["tracking_error_cm"]["mean"].as_f64().unwrap() - mean).abs() < 0.006, "{mean} cm: {text}");
    assert!(twin.len() >= n, "the twin followed for {} samples, the SITL run for {n}", twin.len());
    let (twin_mean, twin_p95) = mean_p95(twin[..n].iter().map(|r| r.err_cm));
    let gap_cm: Vec<f64> =
        scored.iter().zip(&twin).map(|(a, b)| (a.n_m - b.n_m).hypot(a.e_m - b.e_m) * 100.0).collect();
    let (max_gap, k) = gap_cm.iter().zip(0..).fold((0.0, 0), |m, (&g, k)| if g > m.0 { (g, k) } else { m });
    eprintln!(
        "sitl against sim over {n} samples of following: tracking error mean {mean:.2} / {twin_mean:.2} cm, \
         p95 {p95:.2} / {twin_p95:.2} cm; following from {:.1} / {:.1} s; camera {max_gap:.1} cm from the \
         twin's at most",
        scored[0].t_s, twin[0].t_s
    );
    // the follow phase began when the twin's did: the autopilot's timers (1 s to the diver's
    // arm, 5 s with the line in view, 10 s of depth hold) ran on `run`'s clock, which starts
    // within a second or two of the twin's
    assert!(
        (scored[0].t_s - twin[0].t_s).abs() < 5.0,
        "following from {} s, the twin from {} s",
        scored[0].t_s,
        twin[0].t_s
    );
    // the vehicle was where the twin was: within 10 cm at every sample (it stays within 2 cm;
    // a heading gain of the wrong sign, or a third of the right one, leaves it 42 or 23 cm
    // behind by the first corner while its tracking error looks better than the twin's)
    assert!(
        max_gap < 10.0,
        "{max_gap:.1} cm from the twin's camera {:.1} s into following",
        scored[k].t_s - scored[0].t_s
    );
    // and as close to the line: a mean error half as large again as the twin's (plus 1 cm) is
    // a vehicle that oscillates or drifts off; a p95 30 % above it (plus 2 cm), large swings
    assert!(mean < 1.5 * twin_mean + 1.0, "mean tracking error {mean} cm, the twin {twin_mean} cm");
    assert!(p95 < 1.3 * twin_p95 + 2.0, "p95 tracking error {p95} cm, the twin {twin_p95} cm");

    // the twin's record, read by rosbags and the mcap package: every frame it sent (and
    // those it rendered while no client was connected), the truth of sitl-truth.csv
    let r = common::read_dive_record(&dir.join("sitl/dive"));
    let rb = &r["rosbags"];
    let sent = s["camera_frames_sent"].as_u64().unwrap();
    let recorded = rb["topics"]["/down_camera/image_raw/compressed"].as_u64().unwrap();
    assert!(recorded >= sent && recorded <= sent + 40, "{recorded} frames recorded, {sent} sent");
    assert_eq!(rb["frame_shapes"], serde_json::json!([[480, 640, 3]]));
    let rows: Vec<Vec<f64>> =
        csv.lines().skip(1).map(|l| l.split(',').take(7).map(|c| c.parse().unwrap()).collect()).collect();
    let err = rb["truth_tracking_error_cm"].as_array().unwrap();
    assert_eq!(err.len(), rows.len(), "truth messages against sitl-truth.csv rows");
    for (e, row) in err.iter().zip(&rows) {
        assert!((e.as_f64().unwrap() - row[6]).abs() <= 0.0051 + row[6].abs() * 1e-6, "{e} against {row:?}");
    }
    let depth = rb["truth_depth_m"].as_array().unwrap();
    assert!(depth
        .iter()
        .zip(&rows)
        .all(|(d, row)| (d.as_f64().unwrap() - row[3]).abs() <= 0.000051 + row[3].abs() * 1e-6));
    assert_eq!(r["mcap"]["topics"], rb["topics"]);
    let topics: Vec<&String> = rb["topics"].as_object().unwrap().keys().collect();
    assert_eq!(
        topics,
        [
            "/down_camera/image_raw/compressed",
            "/map/caveline",
            "/truth",
            "/truth/camera_ned_m",
            "/truth/camera_path",
            "/truth/tracking_error_cm"
        ],
        "the twin records its frames and its truth only"
    );

    // the vehicle's own survey of the dive, written once it was disarmed: its length is
    // about the line it followed
    let sv: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("run/survey.json")).unwrap()).unwrap();
    let stations = sv["stations"].as_u64().unwrap() as usize;
    assert!(stations >= 2, "{sv}");
    let rows = std::fs::read_to_string(dir.join("run/survey.csv")).unwrap().lines().count();
    assert_eq!(rows, stations + 1, "{sv}");
    let (length, progress) = (sv["length_m"].as_f64().unwrap(), score["progress_m"].as_f64().unwrap());
    assert!(
        length > 0.5 * progress && length < 2.0 * progress + 0.3,
        "{length} m surveyed, {progress} m of progress: {sv}"
    );
    assert!(std::fs::read_to_string(dir.join("run/survey.svx")).unwrap().contains("*data diving"));
    let mut run_out = String::new();
    std::io::Read::read_to_string(&mut run.stdout.take().unwrap(), &mut run_out).unwrap();
    assert!(run_out.contains("survey (survey.svx)"), "{run_out}");

    // every hop is in the run log, and the shutdown was acknowledged
    let log = std::fs::read_to_string(dir.join("run/run-log.jsonl")).unwrap();
    let hops: std::collections::BTreeMap<String, usize> = log
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
        .fold(Default::default(), |mut m, v| {
            *m.entry(v["hop"].as_str().unwrap().to_string()).or_default() += 1;
            m
        });
    for hop in ["frame_in", "observation", "guidance", "telemetry", "command", "sonar", "shutdown_done"] {
        assert!(hops.get(hop).is_some_and(|&n| n > 0), "no {hop} in the run log: {hops:?}");
    }
    assert!(hops["frame_in"] > 100, "{hops:?}");
    // every frame the twin sent was perceived: TCP loses none and the chain takes a few ms of
    // the 0.28 s between frames, so only the frames in flight when `run` stopped may be missing
    assert!(
        hops["frame_in"] as u64 <= sent && hops["frame_in"] as u64 * 10 >= sent * 9,
        "{} frames perceived, {sent} sent",
        hops["frame_in"]
    );
    // the autopilot went through its phases in order and reached Follow
    let phases = log
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
        .filter(|v| v["hop"] == "command")
        .map(|v| v["data"]["status"]["phase"].as_str().unwrap().to_string())
        .fold(Vec::<String>::new(), |mut p, x| {
            if p.last() != Some(&x) {
                p.push(x);
            }
            p
        });
    assert_eq!(phases, ["disarmed", "arming", "acquire", "depth_hold", "follow"], "the autopilot's phases");
    let last = log.lines().last().unwrap();
    assert!(last.contains("shutdown_done") && last.contains("\"ok\":true"), "{last}");

    // the dive record holds what the run log holds: every perceived frame (the perception
    // thread may finish one more after the loop's last tick), every tick's telemetry and
    // command, stamped with UNIX time
    let r = common::read_dive_record(&dir.join("run/dive"));
    let rb = &r["rosbags"];
    let count = |t: &str| rb["topics"][t].as_u64().unwrap_or_else(|| panic!("no {t} in {}", rb["topics"])) as usize;
    let frames = count("/down_camera/image_raw/compressed");
    assert!((hops["frame_in"]..=hops["frame_in"] + 2).contains(&frames), "{frames} frames, {hops:?}");
    assert_eq!(rb["frame_shapes"], serde_json::json!([[480, 640, 3]]));
    assert_eq!(count("/imu"), hops["telemetry"]);
    assert_eq!(count("/command"), hops["command"]);
    assert_eq!(count("/angle"), hops["guidance"]);
    let now_ns = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_nanos() as f64;
    let first = rb["first_log_ns"].as_f64().unwrap();
    assert!(first > now_ns - 300e9 && first < now_ns, "first log time {first} ns, now {now_ns} ns");
    assert_eq!(rb["stamps_after_log_time"], 0);
    let _ = std::fs::remove_dir_all(&dir);
}

/// `sitl --foxglove`: a real WebSocket client (tests/peers/foxglove_client.py) receives the
/// twin's frames as it renders them, with no vehicle connected; the twin advertises its frames
/// and its truth, nothing of the autonomy's.
#[test]
#[ignore = "peer: a Foxglove client (Python); the test script runs it with --release -- --include-ignored"]
fn a_foxglove_client_sees_the_twins_camera_live() {
    let python = cavepi_testkit::peer_python(
        env!("CARGO_MANIFEST_DIR"),
        "websockets, mcap_ros2, cv2",
        "websockets==17.4 mcap==1.6.0 mcap-ros2-support==0.6.0 opencv-python-headless",
    );
    let dir = cavepi_testkit::temp_dir("sitl-live");
    let mut sitl = start_sitl(&dir, &["--duration", "60", "--foxglove", "127.0.0.1:0"]);
    let mut err = std::io::BufReader::new(sitl.child.stderr.take().unwrap());
    let mut seen = String::new();
    let url = loop {
        let mut line = String::new();
        assert!(std::io::BufRead::read_line(&mut err, &mut line).unwrap() > 0, "sitl said: {seen}");
        seen.push_str(&line);
        if let Some(rest) = line.strip_prefix("live view: ") {
            break rest.split_whitespace().next().unwrap().to_string();
        }
    };
    std::thread::spawn(move || std::io::copy(&mut err, &mut std::io::sink()));
    let script = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/peers/foxglove_client.py");
    let o = Command::new(&python).arg(&script).args([&url, "3", "0"]).output().unwrap();
    let stdout = String::from_utf8_lossy(&o.stdout);
    let r: serde_json::Value = serde_json::from_str(stdout.trim())
        .unwrap_or_else(|e| panic!("no report ({e}): {stdout}\n{}", String::from_utf8_lossy(&o.stderr)));
    assert_eq!(r["problems"], serde_json::json!([]), "{r}");
    assert_eq!(r["subprotocol"], "foxglove.sdk.v1");
    let images = r["images"].as_array().unwrap();
    assert!(images.len() >= 3, "{r}");
    for im in images {
        assert_eq!(im[2], serde_json::json!([480, 640, 3]), "{im}");
        assert!(im[3].as_f64().unwrap() > 10.0, "a blank frame: {im}");
    }
    let topics: Vec<&String> = r["advertised"].as_object().unwrap().keys().collect();
    assert_eq!(
        topics,
        [
            "/down_camera/image_raw/compressed",
            "/map/caveline",
            "/truth",
            "/truth/camera_ned_m",
            "/truth/camera_path",
            "/truth/faults",
            "/truth/tracking_error_cm"
        ],
        "{r}"
    );
    interrupt(&sitl.child);
    let st = wait_for(&mut sitl.child, Duration::from_secs(10), "cavepi sitl");
    assert!(st.success());
    let _ = std::fs::remove_dir_all(&dir);
}

/// With a front camera on both sides, both records hold its frames: the twin's every frame it
/// rendered, the vehicle's every frame its log says it received. At one frame per second:
/// the twin skips a frame it cannot render in time, and at 3.6 Hz a busy machine makes the two
/// cameras fall behind by different amounts (at a load average of 13 the front one managed
/// 1.8 frames a second, the down one 2.8); a period of 1 s is about twice that slowest render.
#[test]
#[ignore = "long: real-time sitl and run processes, the record read by rosbags (Python); the test script runs it with --release -- --include-ignored"]
fn both_records_hold_the_front_camera() {
    let dir = cavepi_testkit::temp_dir("sitl-front");
    let mut sitl = start_sitl(
        &dir.join("sitl"),
        &["--duration", "40", "--mcap", "--front-camera-bind", "127.0.0.1:0", "--camera-fps", "1"],
    );
    let front = sitl.front_camera.clone().expect("sitl printed no front_camera");
    let mut run = start_run(
        &sitl,
        &dir.join("run"),
        &["--classical", "--duration", "16", "--mcap", "--front-camera", front.as_str()],
    );
    let st = wait_for(&mut run, Duration::from_secs(40), "cavepi run");
    let run_err = stderr_of(&mut run);
    assert!(st.success(), "run failed ({st}):\n{run_err}");
    interrupt(&sitl.child);
    let st = wait_for(&mut sitl.child, Duration::from_secs(10), "cavepi sitl");
    assert!(st.success(), "{}", stderr_of(&mut sitl.child));

    let log = std::fs::read_to_string(dir.join("run/run-log.jsonl")).unwrap();
    let received = log.lines().filter(|l| l.contains("\"front_frame_in\"")).count() as u64;
    assert!(received > 10, "{received} front frames received");
    let vehicle = common::read_dive_record(&dir.join("run/dive"));
    let topics = &vehicle["rosbags"]["topics"];
    assert_eq!(topics["/front_camera/image_raw/compressed"], received, "{topics}");
    assert_eq!(vehicle["rosbags"]["types"]["/front_camera/image_raw/compressed"], "sensor_msgs/msg/CompressedImage");
    let twin = common::read_dive_record(&dir.join("sitl/dive"));
    let rendered = twin["rosbags"]["topics"]["/front_camera/image_raw/compressed"].as_u64().unwrap();
    assert!(rendered >= received, "the twin recorded {rendered} front frames, the vehicle received {received}");
    // both cameras at the same rate, the configured one: no more frames than one per second of
    // the twin's time (its truth, 10 messages a second, counted down to whole seconds) and the
    // one at t = 0
    let down = twin["rosbags"]["topics"]["/down_camera/image_raw/compressed"].as_u64().unwrap();
    assert!(down.abs_diff(rendered) <= 2, "{}", twin["rosbags"]["topics"]);
    let twin_s = twin["rosbags"]["topics"]["/truth"].as_u64().unwrap() / 10;
    assert!(down.max(rendered) <= twin_s + 2, "{} in {twin_s} s", twin["rosbags"]["topics"]);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
#[ignore = "long: real-time sitl and run processes, the record read by rosbags (Python); the test script runs it with --release -- --include-ignored"]
fn killing_sitl_makes_run_shut_down_on_heartbeat_loss() {
    let dir = cavepi_testkit::temp_dir("sitl-fault");
    let mut sitl = start_sitl(&dir.join("sitl"), &[]);
    let mut run = start_run(&sitl, &dir.join("run"), &["--classical"]);
    // wait until the vehicle is armed (the run log says so), then pull the plug
    let log_path = dir.join("run/run-log.jsonl");
    let t0 = Instant::now();
    while !std::fs::read_to_string(&log_path).is_ok_and(|l| l.contains("armed: true")) {
        assert!(t0.elapsed() < Duration::from_secs(20), "never armed");
        assert!(run.try_wait().unwrap().is_none(), "run exited early: {}", stderr_of(&mut run));
        std::thread::sleep(Duration::from_millis(200));
    }
    sitl.child.kill().unwrap();
    sitl.child.wait().unwrap();
    let st = wait_for(&mut run, Duration::from_secs(30), "cavepi run after the vehicle went away");
    let err = stderr_of(&mut run);
    assert_eq!(st.code(), Some(3), "expected exit 3 (heartbeat lost), got {st}:\n{err}");
    assert!(err.contains("heartbeat was lost"), "{err}");
    assert!(!err.contains("panicked"), "{err}");
    let log = std::fs::read_to_string(&log_path).unwrap();
    assert!(log.contains("HeartbeatLost"), "no HeartbeatLost in the log");
    assert!(log.lines().last().unwrap().contains("shutdown_done"));
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn bad_inputs_are_errors_not_panics() {
    let cases: &[(&[&str], &str)] = &[
        (&["run", "--down-camera", "v4l2:", "--classical"], "not a V4L2 device path or index"),
        (&["run", "--down-camera", "/no/such/folder", "--classical"], "/no/such/folder"),
        (&["run", "--sonar", "ping:1", "--classical", "--down-camera", "tcp:127.0.0.1:9"], "expected udp:HOST:PORT"),
        (&["sitl", "--speed", "0"], "--speed"),
        (&["sitl", "--mavlink-bind", "nonsense"], "--mavlink-bind"),
    ];
    let dir = cavepi_testkit::temp_dir("sitl-bad");
    for (args, want) in cases {
        let o = Command::new(BIN).args(*args).arg("--out").arg(&dir).output().unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(1), "{args:?}: {err}");
        assert!(err.contains(want), "{args:?}: {err}");
        assert!(!err.contains("panicked"), "{args:?}: {err}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}
