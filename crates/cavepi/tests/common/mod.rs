//! What the tests that drive `cavepi run` against `cavepi sitl` share: starting the twin as a
//! vehicle on ephemeral ports and reading the endpoints it printed.
#![allow(dead_code)] // each test binary uses its own part

use std::io::{BufRead, BufReader, Read};
use std::path::Path;
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

/// The `cavepi` binary under test.
pub const BIN: &str = env!("CARGO_BIN_EXE_cavepi");

/// A running `cavepi sitl` and the endpoints it printed; killed when dropped.
pub struct Sitl {
    pub child: Child,
    pub mavlink: String,
    pub sonar: String,
    pub camera: String,
    /// The front camera's stream, with `--front-camera-bind`.
    pub front_camera: Option<String>,
}

/// Starts `cavepi sitl --out out` plus `extra` on ephemeral ports and waits for its
/// `SITL READY` line; its stderr goes to `stderr` (piped to read it, or null).
pub fn start_sitl(out: &Path, extra: &[&str], stderr: Stdio) -> Sitl {
    let mut child = Command::new(BIN)
        .args(["sitl", "--quiet", "--mavlink-bind", "127.0.0.1:0", "--sonar-bind", "127.0.0.1:0"])
        .args(["--camera-bind", "127.0.0.1:0", "--out"])
        .arg(out)
        .args(extra)
        .stdout(Stdio::piped())
        .stderr(stderr)
        .spawn()
        .expect("start cavepi sitl");
    let mut stdout = BufReader::new(child.stdout.take().unwrap());
    let mut line = String::new();
    stdout.read_line(&mut line).unwrap();
    assert!(line.starts_with("SITL READY"), "sitl said: {line:?}");
    let field = |k: &str| {
        line.split_whitespace()
            .find_map(|w| w.strip_prefix(k))
            .unwrap_or_else(|| panic!("no {k} in {line:?}"))
            .to_string()
    };
    let (mavlink, sonar, camera) = (field("mavlink="), field("sonar="), field("camera="));
    let front_camera = line.split_whitespace().find_map(|w| w.strip_prefix("front_camera=")).map(String::from);
    // keep draining stdout so the child never blocks on a full pipe
    std::thread::spawn(move || {
        let mut rest = String::new();
        let _ = stdout.read_to_string(&mut rest);
    });
    Sitl { child, mavlink, sonar, camera, front_camera }
}

impl Drop for Sitl {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Runs `cavepi args` and fails, with its output, unless it succeeds.
pub fn cavepi(args: &[&str]) -> std::process::Output {
    let o = Command::new(BIN).args(args).output().expect("run cavepi");
    assert!(
        o.status.success(),
        "{args:?}\n{}\n{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    o
}

/// Waits for `child` to exit, killing it and failing after `limit`.
pub fn wait_for(child: &mut Child, limit: Duration, what: &str) -> ExitStatus {
    let t0 = Instant::now();
    loop {
        if let Some(st) = child.try_wait().unwrap() {
            return st;
        }
        if t0.elapsed() > limit {
            let _ = child.kill();
            panic!("{what} did not exit within {limit:?}");
        }
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// What `child` wrote to its piped stderr.
pub fn stderr_of(child: &mut Child) -> String {
    let mut s = String::new();
    if let Some(mut e) = child.stderr.take() {
        let _ = e.read_to_string(&mut s);
    }
    s
}

/// A dive record (rosbag2 directory) as two readers we did not write see it
/// (`tests/peers/dive_record.py`: rosbags' AnyReader and the `mcap` package with
/// `mcap-ros2-support`); fails on a reader's error or when they disagree.
pub fn read_dive_record(dir: &Path) -> serde_json::Value {
    let python = cavepi_testkit::peer_python(
        env!("CARGO_MANIFEST_DIR"),
        "rosbags, mcap, mcap_ros2, cv2",
        "rosbags==0.11.9 mcap==1.6.0 mcap-ros2-support==0.6.0 opencv-python-headless",
    );
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/peers/dive_record.py");
    let o = Command::new(&python).arg(&script).arg(dir).output().expect("run the dive-record peer");
    let (stdout, stderr) = (String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
    let r: serde_json::Value =
        serde_json::from_str(stdout.trim()).unwrap_or_else(|e| panic!("no report ({e}):\n{stdout}\n{stderr}"));
    assert_eq!(r["problems"], serde_json::json!([]), "{r}");
    assert!(o.status.success(), "{stdout}\n{stderr}");
    assert_eq!(r["mcap"]["topics"], r["rosbags"]["topics"]);
    assert_eq!(r["mcap"]["profile"], "ros2");
    r
}
