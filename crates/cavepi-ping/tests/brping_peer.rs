//! Peer test against Blue Robotics' Python client brping (bluerobotics-ping 0.2.5): our
//! emulator on an ephemeral 127.0.0.1 UDP port serves a known sequence, and
//! `tests/peers/ping_peer.py` reads it with `Ping1D.connect_udp`, `initialize()` (which asks
//! for protocol_version with a general_request and for general_info with a legacy empty
//! request), five `get_distance()` (legacy requests of 1212), one legacy request of
//! `distance_simple` (1211) and one `get_general_info()`. The test asserts that brping saw
//! exactly the distances, confidences, ping numbers and device settings served.
//!
//! Found on the way (a brping 0.2.5 bug, not ours): brping merges all devices' message tables
//! into one dict, and S500's `altitude` (also id 1211, layout u32 + u8) overwrites Ping1D's
//! `distance_simple`, so `Ping1D.get_distance_simple()` returns the previous `distance`'s
//! values. The script therefore reports the 1211 reply's field values in order, whatever brping
//! names them.
//!
//! Python: `CAVEPI_PYTHON`, else `<workspace>/.venv/bin/python`, else `python3`
//! (`cavepi_testkit::peer_python`). No Python, Python without brping, or a `CAVEPI_PYTHON`
//! that cannot be run: the test fails, saying how to install it.

use cavepi_ping::{EmulatorConfig, SequenceSource, UdpEmulator};
use serde_json::Value;
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

const SERVED: [(u32, u8); 6] = [(1500, 95), (2750, 40), (100_000, 100), (0, 0), (4_294_967_295, 89), (321, 90)];
const COUNT: usize = 5;
const LIMIT: Duration = Duration::from_secs(60);

fn workspace_root() -> PathBuf {
    cavepi_testkit::workspace_root(env!("CARGO_MANIFEST_DIR"))
}

fn u64_of(v: &Value, key: &str) -> u64 {
    v[key].as_u64().unwrap_or_else(|| panic!("{key} missing in {v}"))
}

#[test]
#[ignore = "peer: brping (Python); the test script runs it with --release -- --include-ignored"]
fn brping_reads_exactly_what_the_emulator_serves() {
    let python = cavepi_testkit::peer_python(env!("CARGO_MANIFEST_DIR"), "brping", "bluerobotics-ping==0.2.5");

    let cfg = EmulatorConfig::default();
    let server = UdpEmulator::bind("127.0.0.1:0", cfg.clone()).unwrap();
    let port = server.local_addr().unwrap().port();
    let stop = Arc::new(AtomicBool::new(false));
    let flag = stop.clone();
    let serving = std::thread::spawn(move || server.run(SequenceSource::new(SERVED.to_vec()), &flag));

    let script = workspace_root().join("tests/peers/ping_peer.py");
    let mut child = Command::new(&python)
        .arg(&script)
        .args(["--host", "127.0.0.1", "--port", &port.to_string(), "--count", &COUNT.to_string()])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let t0 = Instant::now();
    while child.try_wait().unwrap().is_none() {
        if t0.elapsed() > LIMIT {
            let _ = child.kill();
            break;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let out = child.wait_with_output().unwrap();
    stop.store(true, Ordering::Relaxed);
    let stats = serving.join().unwrap().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "ping_peer.py failed ({}):\n{stdout}\n{stderr}", out.status);
    let v: Value = serde_json::from_str(stdout.trim()).unwrap_or_else(|e| panic!("{e}: {stdout}"));

    assert_eq!(v["initialized"], Value::Bool(true), "{v}");
    let distances = v["distances"].as_array().unwrap();
    assert_eq!(distances.len(), COUNT);
    for (i, (d, &(mm, pct))) in distances.iter().zip(SERVED.iter()).enumerate() {
        assert!(d.is_object(), "get_distance() #{i} returned {d}");
        assert_eq!(u64_of(d, "distance"), u64::from(mm), "#{i}: {d}");
        assert_eq!(u64_of(d, "confidence"), u64::from(pct), "#{i}: {d}");
        assert_eq!(u64_of(d, "ping_number"), i as u64 + 1, "#{i}: {d}");
        assert_eq!(u64_of(d, "scan_start"), u64::from(cfg.scan_start_mm));
        assert_eq!(u64_of(d, "scan_length"), u64::from(cfg.scan_length_mm));
        assert_eq!(u64_of(d, "transmit_duration"), u64::from(cfg.transmit_duration_us));
    }
    let simple = &v["distance_simple"];
    assert_eq!(u64_of(simple, "message_id"), 1211, "{simple}");
    let want = serde_json::json!([SERVED[COUNT].0, SERVED[COUNT].1]);
    assert_eq!(simple["fields"], want, "{simple}");
    let info = &v["general_info"];
    assert_eq!(u64_of(info, "firmware_version_major"), u64::from(cfg.firmware_version.0));
    assert_eq!(u64_of(info, "firmware_version_minor"), u64::from(cfg.firmware_version.1));
    assert_eq!(u64_of(info, "voltage_5"), u64::from(cfg.voltage_5_mv));
    assert_eq!(u64_of(info, "ping_interval"), u64::from(cfg.ping_interval_ms));
    // initialize (2) + distances + simple + general_info, each answered once
    let n = 2 + COUNT as u64 + 2;
    assert_eq!((stats.frames_in, stats.frames_out, stats.bad_frames), (n, n, 0));
}
