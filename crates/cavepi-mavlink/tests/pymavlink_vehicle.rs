//! Peer tests (b) and (c): pymavlink plays the Pixhawk (`tests/peers/mavlink_vehicle_peer.py`:
//! submarine heartbeats, ATTITUDE, SCALED_PRESSURE2, SYS_STATUS, COMMAND_ACK for every
//! COMMAND_LONG) against our `Vehicle` link, and reports what it received as JSON.
//!
//! (b) asserts our heartbeat (system 255, MAV_TYPE_GCS) and MANUAL_CONTROL (the setpoint's
//! values, aimed at system 1) at their rates, the mode, arm and lights commands, and the
//! shutdown sequence: lights off on 9 and 10, neutral sticks, disarm. (c) stops the peer's
//! heartbeats: our link raises HeartbeatLost after the configured time; and commands that get
//! no ack are retried with `confirmation` counting up.
//!
//! Both processes run in real time on a machine that may be busy, so the peer's receive times
//! are not used as a clock. The rates are checked as counts in the order the peer received our
//! messages (one socket, one sending thread: the order is the order they were sent in): 20
//! MANUAL_CONTROL per heartbeat period, 6 per retry of a 0.3 s command timeout; and as upper
//! bounds from how long the link was up on our clock, which the schedules cannot exceed. The
//! exact timing of the same schedules is proved with an injected clock in
//! `tests/injected_clock.rs`.
//!
//! Python: `CAVEPI_PYTHON`, else `<workspace>/.venv/bin/python`, else `python3`; without Python
//! or without pymavlink the test fails, saying how to install it.

mod common;

use cavepi_core::messages::ManualControl;
use cavepi_mavlink::vehicle::SERIAL_MAX_IO_ERRORS;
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

/// How many of `msgs` the peer received strictly between its receive times `a` and `b`: a count
/// in the order of arrival, not a duration.
fn received_between(msgs: &[Value], a: f64, b: f64) -> usize {
    msgs.iter().filter(|m| t(m) > a && t(m) < b).count()
}

/// The most messages a schedule with `period_s` can send in `window_s`: one per period from a
/// first one at the start (the link never bursts to catch up), so an upper bound that holds
/// however busy the machine is.
fn most_in(window_s: f64, period_s: f64) -> usize {
    (window_s / period_s).floor() as usize + 1
}

#[test]
#[ignore = "peer: pymavlink as the vehicle; the test script runs it with --release -- --include-ignored"]
fn pymavlink_vehicle_sees_our_heartbeat_sticks_commands_and_shutdown() {
    let python = python();
    let (child, port, stdout) = start_peer(&python, &["--duration-s", "8"]);
    let linked = Instant::now();
    let v = Vehicle::connect(&format!("udpout:127.0.0.1:{port}"), VehicleConfig::default()).unwrap();
    // Telemetry from pymavlink: 1070.55 hPa is 0.5 m in the CavePI convention.
    let t0 = Instant::now();
    while v.telemetry().pressure.is_none() || v.telemetry().attitude.is_none() || v.telemetry().battery.is_none() {
        assert!(t0.elapsed() < Duration::from_secs(5), "no telemetry: {:?}", v.telemetry());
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
    let armed_seen = v.wait_event(Duration::from_secs(5), |e| matches!(e, LinkEvent::ArmedChanged { armed: true, .. }));
    assert!(armed_seen.is_some(), "the peer's heartbeat never showed armed");
    // Long enough for at least two whole heartbeat periods of flying.
    std::thread::sleep(Duration::from_millis(3500).saturating_sub(t_fly.elapsed()));
    v.shutdown().unwrap();
    let linked_s = linked.elapsed().as_secs_f64();
    let rec = finish_peer(child, stdout);
    assert_eq!(rec["wire_protocol"].as_str(), Some("2.0"), "pymavlink switched to MAVLink 2 on our frames");

    // Our heartbeat: system 255, component 191, a GCS; 1 Hz: at least 3 in the 3.5 s and more
    // of flying, and no more than the time the link was up allows (our clock).
    let hbs = rec["heartbeats"].as_array().unwrap();
    assert!(hbs.len() >= 3, "{hbs:?}");
    assert!(hbs.len() <= most_in(linked_s, 1.0), "{} heartbeats in {linked_s:.2} s of link", hbs.len());
    for h in hbs {
        assert_eq!((u(h, "sysid"), u(h, "compid"), u(h, "type"), u(h, "autopilot")), (255, 191, 6, 8), "{h}");
    }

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

    // MANUAL_CONTROL: aimed at system 1, the setpoint while flying, neutral from the shutdown on.
    let mcs = rec["manual_control"].as_array().unwrap();
    for m in mcs {
        assert_eq!((u(m, "sysid"), u(m, "target"), u(m, "buttons"), u(m, "y")), (255, 1, 0, 0), "{m}");
        for k in ["x", "r"] {
            assert!((-1000..=1000).contains(&u(m, k)), "{m}");
        }
        assert!((0..=1000).contains(&u(m, "z")), "{m}");
    }
    // 20 Hz: 20 per heartbeat period, counted between the heartbeats that arrived after the
    // stream started (a ratio of two of our own schedules, whatever the peer's timing).
    assert!(mcs.len() <= most_in(linked_s, 0.05), "{} MANUAL_CONTROL in {linked_s:.2} s of link", mcs.len());
    let hb_t: Vec<f64> = hbs.iter().map(t).filter(|x| *x > t(&mcs[0])).collect();
    assert!(hb_t.len() >= 3, "heartbeats {hb_t:?} after the first MANUAL_CONTROL at {}", t(&mcs[0]));
    let periods = hb_t.len() - 1;
    let per_period = hb_t.windows(2).map(|w| received_between(mcs, w[0], w[1])).sum::<usize>() as f64 / periods as f64;
    assert!(
        (15.0..=25.0).contains(&per_period),
        "{per_period} MANUAL_CONTROL per heartbeat period ({periods} periods)"
    );

    // The setpoint: one unbroken run of messages that spans whole heartbeat periods, all of it
    // before the first lights-off command; everything after that is neutral.
    let fly_idx: Vec<usize> = (0..mcs.len()).filter(|i| u(&mcs[*i], "x") == 190).collect();
    assert!(!fly_idx.is_empty(), "no MANUAL_CONTROL with the setpoint");
    let (first, last) = (fly_idx[0], *fly_idx.last().unwrap());
    assert_eq!(last - first + 1, fly_idx.len(), "the setpoint stream was interrupted");
    let flying = &mcs[first..=last];
    let hb_in_flight = received_between(hbs, t(&flying[0]), t(flying.last().unwrap()));
    assert!(hb_in_flight >= 2, "only {hb_in_flight} heartbeats while the setpoint was streamed");
    assert!(
        flying.len() as f64 >= 15.0 * (hb_in_flight - 1) as f64,
        "{} MANUAL_CONTROL with the setpoint across {hb_in_flight} heartbeats",
        flying.len()
    );
    for m in flying {
        assert_eq!((u(m, "z"), u(m, "r")), (450, -120), "{m}");
        assert!(t(m) < t_lights_off, "setpoint still sent after the shutdown began: {m}");
    }
    let after_off: Vec<&Value> = mcs.iter().filter(|m| t(m) > t_lights_off).collect();
    assert!(!after_off.is_empty(), "no MANUAL_CONTROL after the shutdown began");
    for m in after_off {
        assert_eq!((u(m, "x"), u(m, "y"), u(m, "z"), u(m, "r")), (0, 0, 500, 0), "not neutral during shutdown: {m}");
    }
    assert!(mcs.iter().any(|m| t(m) > t_disarm), "sticks were not streamed up to the disarm");
}

#[test]
#[ignore = "peer: pymavlink as the vehicle; the test script runs it with --release -- --include-ignored"]
fn heartbeat_loss_is_raised_within_the_timeout() {
    let python = python();
    let (child, port, stdout) = start_peer(&python, &["--duration-s", "4", "--hb-stop-s", "1.0"]);
    let timeout_s = 1.0;
    let link = LinkConfig { heartbeat_timeout_s: timeout_s, ..LinkConfig::default() };
    let v = Vehicle::connect(&format!("udpout:127.0.0.1:{port}"), VehicleConfig { link, ..VehicleConfig::default() })
        .unwrap();
    let ev = v.wait_event(Duration::from_secs(5), |e| matches!(e, LinkEvent::HeartbeatLost { .. }));
    let Some(LinkEvent::HeartbeatLost { last_heard_s, t_s }) = ev else { panic!("no HeartbeatLost") };
    // Not before the timeout (exact: both times are the link's own), and with the configured
    // timeout rather than the 3 s default: well before a second timeout has passed. How soon
    // after the timeout it is noticed is proved with an injected clock (tests/injected_clock.rs).
    let silence = t_s - last_heard_s;
    assert!(silence > timeout_s, "lost after only {silence} s of silence");
    assert!(silence < 2.0 * timeout_s, "lost only after {silence} s of silence");
    assert!(v.telemetry().heartbeat_lost);
    // Telemetry other than the heartbeat still flows; the link does not panic or stop.
    let before = v.telemetry().messages_in;
    let t0 = Instant::now();
    while v.telemetry().messages_in <= before {
        assert!(t0.elapsed() < Duration::from_secs(2), "no telemetry after the heartbeat was lost");
        std::thread::sleep(Duration::from_millis(5));
    }
    assert!(v.telemetry().heartbeat_lost);
    drop(v);
    let rec = finish_peer(child, stdout);
    assert!(!rec["heartbeats"].as_array().unwrap().is_empty());
}

#[test]
#[ignore = "peer: pymavlink as the vehicle; the test script runs it with --release -- --include-ignored"]
fn unanswered_commands_are_retried_with_a_bound() {
    let python = python();
    let (child, port, stdout) = start_peer(&python, &["--duration-s", "3", "--ignore-commands", "2"]);
    let link = LinkConfig { command_timeout_s: 0.3, command_tries: 3, ..LinkConfig::default() };
    let v = Vehicle::connect(&format!("udpout:127.0.0.1:{port}"), VehicleConfig { link, ..VehicleConfig::default() })
        .unwrap();
    let t0 = Instant::now();
    v.arm().unwrap(); // answered at the third try
    let took = t0.elapsed().as_secs_f64();
    // Two whole command timeouts passed before the third try (exact: a lower bound).
    assert!(took >= 0.6 - 1e-3, "{took}");
    drop(v);
    let rec = finish_peer(child, stdout);
    let cmds = rec["commands"].as_array().unwrap();
    let conf: Vec<i64> = cmds.iter().map(|c| u(c, "confirmation")).collect();
    assert_eq!(conf, vec![0, 1, 2]);
    // Each retry waited one command timeout, 0.3 s: 6 periods of our 20 Hz MANUAL_CONTROL,
    // counted between the tries in the order the peer received them.
    let mcs = rec["manual_control"].as_array().unwrap();
    for w in cmds.windows(2) {
        let n = received_between(mcs, t(&w[0]), t(&w[1]));
        assert!((3..=9).contains(&n), "{n} MANUAL_CONTROL between tries {} and {}", w[0], w[1]);
    }
}

/// Connects over `url`, sets MANUAL, arms and streams sticks for 0.5 s; the caller shuts down.
/// Also returns how long the sticks were streamed, on our clock, up to now.
fn short_flight(url: &str) -> (Vehicle, f64) {
    let v = Vehicle::connect(url, VehicleConfig::default()).unwrap_or_else(|e| panic!("{url}: {e}"));
    v.set_mode(SubMode::Manual).unwrap();
    v.arm().unwrap();
    let t_fly = Instant::now();
    v.set_manual(ManualControl { x: 100, y: 0, z: 500, r: 0 }, 0);
    let t0 = Instant::now();
    while v.telemetry().pressure.is_none() {
        assert!(t0.elapsed() < Duration::from_secs(5), "no SCALED_PRESSURE2 over {url}");
        std::thread::sleep(Duration::from_millis(5));
    }
    std::thread::sleep(Duration::from_millis(500));
    (v, t_fly.elapsed().as_secs_f64())
}

/// The commands in order, each acknowledged at its first try, and the sticks streamed at 20 Hz
/// for the `fly_s` they were set: no more than the schedule allows, and most of those.
fn check_short_flight(rec: &Value, fly_s: f64) {
    let cmds: Vec<(i64, i64)> =
        rec["commands"].as_array().unwrap().iter().map(|c| (u(c, "command"), u(c, "confirmation"))).collect();
    assert_eq!(cmds, vec![(176, 0), (400, 0), (183, 0), (183, 0), (400, 0)], "{rec}");
    let mcs = rec["manual_control"].as_array().unwrap();
    let flying = mcs.iter().filter(|m| u(m, "x") == 100).count();
    // One more for the poll that may come between measuring `fly_s` and the shutdown.
    let most = most_in(fly_s, 0.05) + 1;
    assert!(flying <= most && flying * 2 >= most, "{flying} MANUAL_CONTROL with the setpoint in {fly_s:.2} s");
    assert!(!rec["heartbeats"].as_array().unwrap().is_empty());
}

#[test]
#[ignore = "peer: pymavlink as the vehicle; the test script runs it with --release -- --include-ignored"]
fn tcp_link_to_a_pymavlink_tcpin_vehicle() {
    let python = python();
    let (child, port, stdout) = start_peer(&python, &["--link", "tcp", "--duration-s", "5"]);
    let (v, fly_s) = short_flight(&format!("tcpout:127.0.0.1:{port}"));
    v.shutdown().unwrap();
    check_short_flight(&finish_peer(child, stdout), fly_s);
}

#[test]
#[ignore = "peer: pymavlink as the vehicle; the test script runs it with --release -- --include-ignored"]
fn serial_link_over_a_pseudo_terminal() {
    let python = python();
    let (child, first, stdout) = start_peer_raw(&python, &["--link", "pty", "--duration-s", "5"]);
    let path = first["path"].as_str().unwrap().to_string();
    let (v, fly_s) = short_flight(&format!("serial:{path}:115200"));
    // Every shutdown command is acknowledged at its first try (checked below), and the threads
    // stop: the whole shutdown takes less than one unanswered command would.
    let cfg = LinkConfig::default();
    let one_unanswered_s = cfg.command_tries as f64 * cfg.command_timeout_s;
    let t0 = Instant::now();
    v.shutdown().unwrap();
    let took = t0.elapsed().as_secs_f64();
    assert!(took < one_unanswered_s, "serial shutdown took {took} s");
    check_short_flight(&finish_peer(child, stdout), fly_s);
}

#[test]
#[ignore = "peer: pymavlink as the vehicle; the test script runs it with --release -- --include-ignored"]
fn serial_device_that_goes_away_closes_the_link() {
    let python = python();
    let (child, first, stdout) = start_peer_raw(&python, &["--link", "pty", "--duration-s", "1"]);
    let path = first["path"].as_str().unwrap().to_string();
    let v = Vehicle::connect(&format!("serial:{path}:115200"), VehicleConfig::default()).unwrap();
    let _ = finish_peer(child, stdout); // the pty is gone with the peer

    // The reader stops at the first fatal error (a broken pipe from the pty) or after
    // SERIAL_MAX_IO_ERRORS I/O errors in a row: counted, not timed. The time limit only keeps a
    // link that never closes from hanging the test.
    let t0 = Instant::now();
    while v.closed_reason().is_none() {
        let errors = v.io_stats().read_errors;
        assert!(errors <= 2 * SERIAL_MAX_IO_ERRORS as u64, "link not closed after {errors} read errors");
        assert!(t0.elapsed() < Duration::from_secs(30), "link not closed; {:?}", v.io_stats());
        std::thread::sleep(Duration::from_millis(10));
    }
    let e = v.arm().unwrap_err().to_string();
    assert!(e.contains("closed"), "{e}");
}
