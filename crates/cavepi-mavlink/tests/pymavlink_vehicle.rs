//! Peer tests (b) and (c): pymavlink plays the Pixhawk (`tests/peers/mavlink_vehicle_peer.py`:
//! submarine heartbeats, ATTITUDE, SCALED_PRESSURE2, SYS_STATUS, COMMAND_ACK for every
//! COMMAND_LONG) against our `Vehicle` link, and reports what it received as JSON.
//!
//! (b) asserts our heartbeat (1 Hz, system 255, MAV_TYPE_GCS), MANUAL_CONTROL (20 Hz, the
//! setpoint's values, aimed at system 1), the mode, arm and lights commands, and the shutdown
//! sequence: lights off on 9 and 10, neutral sticks, disarm. (c) stops the peer's heartbeats:
//! our link raises HeartbeatLost within the configured time; and commands that get no ack are
//! retried with `confirmation` counting up.
//!
//! Python: `CAVEPI_PYTHON`, else `<workspace>/.venv/bin/python`, else `python3`; without Python
//! or without pymavlink the test fails, saying how to install it.

mod common;

use cavepi_core::messages::ManualControl;
use cavepi_mavlink::{LinkConfig, LinkEvent, SubMode, Vehicle, VehicleConfig};
use serde_json::Value;
use std::io::{BufRead, BufReader, Read};
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

fn python() -> PathBuf {
    cavepi_testkit::peer_python(env!("CARGO_MANIFEST_DIR"), "pymavlink", "pymavlink==2.4.50")
}

/// Starts the peer; returns it, the port it bound and a reader for the rest of its stdout.
fn start_peer(python: &PathBuf, extra: &[&str]) -> (Child, u16, BufReader<std::process::ChildStdout>) {
    let (child, first, stdout) = start_peer_raw(python, extra);
    (child, first["port"].as_u64().unwrap() as u16, stdout)
}

/// Starts the peer; returns it, its first stdout line as JSON and a reader for the rest.
fn start_peer_raw(python: &PathBuf, extra: &[&str]) -> (Child, Value, BufReader<std::process::ChildStdout>) {
    let mut child = Command::new(python)
        .arg(common::peer_script("mavlink_vehicle_peer.py"))
        .args(extra)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut stdout = BufReader::new(child.stdout.take().unwrap());
    let mut line = String::new();
    stdout.read_line(&mut line).unwrap();
    let v: Value = serde_json::from_str(line.trim()).unwrap_or_else(|e| {
        let mut err = String::new();
        let _ = child.stderr.take().unwrap().read_to_string(&mut err);
        panic!("peer did not print its port ({e}): {line:?}\n{err}")
    });
    (child, v, stdout)
}

fn finish_peer(child: Child, mut stdout: BufReader<std::process::ChildStdout>) -> Value {
    let out = common::wait_bounded(child, Duration::from_secs(20));
    let mut rest = String::new();
    stdout.read_to_string(&mut rest).unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "mavlink_vehicle_peer.py failed ({}):\n{rest}\n{stderr}", out.status);
    serde_json::from_str(rest.trim().lines().last().unwrap_or("")).unwrap_or_else(|e| panic!("{e}: {rest}\n{stderr}"))
}

fn u(v: &Value, k: &str) -> i64 {
    v[k].as_i64().unwrap_or_else(|| panic!("{k} missing in {v}"))
}

fn t(v: &Value) -> f64 {
    v["t"].as_f64().unwrap()
}

#[test]
fn pymavlink_vehicle_sees_our_heartbeat_sticks_commands_and_shutdown() {
    let python = python();
    let (child, port, stdout) = start_peer(&python, &["--duration-s", "8"]);
    let v = Vehicle::connect(&format!("udpout:127.0.0.1:{port}"), VehicleConfig::default()).unwrap();
    // Telemetry from pymavlink: 1070.55 hPa is 0.5 m in the CavePI convention.
    let t0 = Instant::now();
    while v.telemetry().pressure.is_none() || v.telemetry().attitude.is_none() || v.telemetry().battery.is_none() {
        assert!(t0.elapsed() < Duration::from_secs(3), "no telemetry: {:?}", v.telemetry());
        std::thread::sleep(Duration::from_millis(5));
    }
    let tel = v.telemetry();
    assert!((tel.pressure.unwrap().depth_m - 0.5).abs() < 1e-4, "{tel:?}");
    assert!((tel.pressure.unwrap().temperature_c - 15.5).abs() < 1e-9);
    assert!((tel.attitude.unwrap().yaw_rad - 1.25).abs() < 1e-6);
    let b = tel.battery.unwrap();
    assert_eq!((b.voltage_v, b.current_a, b.remaining_pct), (15.8, Some(3.2), Some(76)));

    v.set_mode(SubMode::AltHold).unwrap();
    v.arm().unwrap();
    v.set_lights(true).unwrap();
    let sticks = ManualControl { x: 190, y: 0, z: 450, r: -120 };
    v.set_manual(sticks, 0);
    let t_fly = Instant::now();
    let armed_seen = v.wait_event(Duration::from_secs(2), |e| matches!(e, LinkEvent::ArmedChanged { armed: true, .. }));
    assert!(armed_seen.is_some(), "the peer's heartbeat never showed armed");
    std::thread::sleep(Duration::from_millis(2500).saturating_sub(t_fly.elapsed()));
    v.shutdown().unwrap();
    let rec = finish_peer(child, stdout);
    assert_eq!(rec["wire_protocol"].as_str(), Some("2.0"), "pymavlink switched to MAVLink 2 on our frames");

    // Our heartbeat: 1 Hz, system 255, component 191, a GCS.
    let hbs = rec["heartbeats"].as_array().unwrap();
    assert!(hbs.len() >= 3, "{hbs:?}");
    for h in hbs {
        assert_eq!((u(h, "sysid"), u(h, "compid"), u(h, "type"), u(h, "autopilot")), (255, 191, 6, 8), "{h}");
    }
    let span = t(hbs.last().unwrap()) - t(&hbs[0]);
    let hz = (hbs.len() - 1) as f64 / span;
    assert!((0.9..=1.1).contains(&hz), "heartbeat {hz} Hz over {span} s");

    // Commands, in order: mode, arm, lights on x2, then the shutdown: lights off x2, disarm.
    let cmds: Vec<(i64, f64, f64)> = rec["commands"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| {
            assert_eq!(
                (u(c, "sysid"), u(c, "target_system"), u(c, "target_component"), u(c, "confirmation")),
                (255, 1, 1, 0),
                "{c}"
            );
            let p = c["params"].as_array().unwrap();
            (u(c, "command"), p[0].as_f64().unwrap(), p[1].as_f64().unwrap())
        })
        .collect();
    assert_eq!(
        cmds,
        vec![
            (176, 1.0, 2.0),
            (400, 1.0, 0.0),
            (183, 9.0, 1900.0),
            (183, 10.0, 1900.0),
            (183, 9.0, 1100.0),
            (183, 10.0, 1100.0),
            (400, 0.0, 0.0)
        ]
    );
    let t_disarm = t(rec["commands"].as_array().unwrap().last().unwrap());
    let t_lights_off = t(&rec["commands"].as_array().unwrap()[4]);

    // MANUAL_CONTROL: 20 Hz, aimed at system 1, the setpoint while flying, neutral from the
    // shutdown on.
    let mcs = rec["manual_control"].as_array().unwrap();
    for m in mcs {
        assert_eq!((u(m, "sysid"), u(m, "target"), u(m, "buttons"), u(m, "y")), (255, 1, 0, 0), "{m}");
        for k in ["x", "r"] {
            assert!((-1000..=1000).contains(&u(m, k)), "{m}");
        }
        assert!((0..=1000).contains(&u(m, "z")), "{m}");
    }
    let span = t(mcs.last().unwrap()) - t(&mcs[0]);
    let hz = (mcs.len() - 1) as f64 / span;
    assert!((18.0..=21.0).contains(&hz), "MANUAL_CONTROL {hz} Hz over {span} s ({} messages)", mcs.len());
    let flying: Vec<&Value> = mcs.iter().filter(|m| u(m, "x") == 190).collect();
    assert!(flying.len() >= 35, "{} MANUAL_CONTROL with the setpoint", flying.len());
    for m in &flying {
        assert_eq!((u(m, "z"), u(m, "r")), (450, -120), "{m}");
        assert!(t(m) < t_lights_off + 0.06, "setpoint still sent after the shutdown began: {m}");
    }
    let after_off: Vec<&Value> = mcs.iter().filter(|m| t(m) > t_lights_off + 0.06).collect();
    assert!(!after_off.is_empty(), "no MANUAL_CONTROL after the shutdown began");
    for m in after_off {
        assert_eq!((u(m, "x"), u(m, "y"), u(m, "z"), u(m, "r")), (0, 0, 500, 0), "not neutral during shutdown: {m}");
    }
    assert!(mcs.iter().any(|m| t(m) < t_disarm && t(m) > t_disarm - 0.1), "sticks were not streamed up to the disarm");
}

#[test]
fn heartbeat_loss_is_raised_within_the_timeout() {
    let python = python();
    let (child, port, stdout) = start_peer(&python, &["--duration-s", "3.5", "--hb-stop-s", "1.0"]);
    let link = LinkConfig { heartbeat_timeout_s: 1.0, ..LinkConfig::default() };
    let v = Vehicle::connect(&format!("udpout:127.0.0.1:{port}"), VehicleConfig { link, ..VehicleConfig::default() })
        .unwrap();
    let ev = v.wait_event(Duration::from_secs(3), |e| matches!(e, LinkEvent::HeartbeatLost { .. }));
    let Some(LinkEvent::HeartbeatLost { last_heard_s, t_s }) = ev else { panic!("no HeartbeatLost") };
    assert!(t_s - last_heard_s > 1.0 && t_s - last_heard_s < 1.3, "lost after {} s of silence", t_s - last_heard_s);
    // Telemetry other than the heartbeat still flows; the link does not panic or stop.
    let before = v.telemetry().messages_in;
    std::thread::sleep(Duration::from_millis(300));
    assert!(v.telemetry().messages_in > before);
    assert!(v.telemetry().heartbeat_lost);
    drop(v);
    let rec = finish_peer(child, stdout);
    assert!(!rec["heartbeats"].as_array().unwrap().is_empty());
}

#[test]
fn unanswered_commands_are_retried_with_a_bound() {
    let python = python();
    let (child, port, stdout) = start_peer(&python, &["--duration-s", "3", "--ignore-commands", "2"]);
    let link = LinkConfig { command_timeout_s: 0.3, command_tries: 3, ..LinkConfig::default() };
    let v = Vehicle::connect(&format!("udpout:127.0.0.1:{port}"), VehicleConfig { link, ..VehicleConfig::default() })
        .unwrap();
    let t0 = Instant::now();
    v.arm().unwrap(); // answered at the third try
    let took = t0.elapsed().as_secs_f64();
    assert!(took > 0.55 && took < 1.2, "{took}");
    drop(v);
    let rec = finish_peer(child, stdout);
    let conf: Vec<i64> = rec["commands"].as_array().unwrap().iter().map(|c| u(c, "confirmation")).collect();
    assert_eq!(conf, vec![0, 1, 2]);
}

/// Connects over `url`, sets MANUAL, arms and streams sticks for 0.5 s; the caller shuts down.
fn short_flight(url: &str) -> Vehicle {
    let v = Vehicle::connect(url, VehicleConfig::default()).unwrap_or_else(|e| panic!("{url}: {e}"));
    v.set_mode(SubMode::Manual).unwrap();
    v.arm().unwrap();
    v.set_manual(ManualControl { x: 100, y: 0, z: 500, r: 0 }, 0);
    let t0 = Instant::now();
    while v.telemetry().pressure.is_none() {
        assert!(t0.elapsed() < Duration::from_secs(2), "no SCALED_PRESSURE2 over {url}");
        std::thread::sleep(Duration::from_millis(5));
    }
    std::thread::sleep(Duration::from_millis(500));
    v
}

fn check_short_flight(rec: &Value) {
    let cmds: Vec<i64> = rec["commands"].as_array().unwrap().iter().map(|c| u(c, "command")).collect();
    assert_eq!(cmds, vec![176, 400, 183, 183, 400], "{rec}");
    let mcs = rec["manual_control"].as_array().unwrap();
    assert!(mcs.iter().filter(|m| u(m, "x") == 100).count() >= 8, "{} MANUAL_CONTROL", mcs.len());
    assert!(!rec["heartbeats"].as_array().unwrap().is_empty());
}

#[test]
fn tcp_link_to_a_pymavlink_tcpin_vehicle() {
    let python = python();
    let (child, port, stdout) = start_peer(&python, &["--link", "tcp", "--duration-s", "5"]);
    let v = short_flight(&format!("tcpout:127.0.0.1:{port}"));
    v.shutdown().unwrap();
    check_short_flight(&finish_peer(child, stdout));
}

#[test]
fn serial_link_over_a_pseudo_terminal() {
    let python = python();
    let (child, first, stdout) = start_peer_raw(&python, &["--link", "pty", "--duration-s", "5"]);
    let path = first["path"].as_str().unwrap().to_string();
    let v = short_flight(&format!("serial:{path}:115200"));
    let t0 = Instant::now();
    v.shutdown().unwrap();
    assert!(t0.elapsed() < Duration::from_secs(2), "serial shutdown took {:?}", t0.elapsed());
    check_short_flight(&finish_peer(child, stdout));
}

#[test]
fn serial_device_that_goes_away_closes_the_link() {
    let python = python();
    let (child, first, stdout) = start_peer_raw(&python, &["--link", "pty", "--duration-s", "1"]);
    let path = first["path"].as_str().unwrap().to_string();
    let v = Vehicle::connect(&format!("serial:{path}:115200"), VehicleConfig::default()).unwrap();
    let _ = finish_peer(child, stdout); // the pty is gone with the peer
    let t0 = Instant::now();
    while v.closed_reason().is_none() {
        assert!(t0.elapsed() < Duration::from_secs(4), "link not closed; {:?}", v.io_stats());
        std::thread::sleep(Duration::from_millis(10));
    }
    let e = v.arm().unwrap_err().to_string();
    assert!(e.contains("closed"), "{e}");
}
