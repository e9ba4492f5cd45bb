//! Peer test (a): pymavlink as the GCS against our `SubEmulator` on an ephemeral 127.0.0.1 UDP
//! port, with a tiny fake plant here that integrates depth from z and yaw from r.
//! `tests/peers/mavlink_gcs_peer.py` connects with `udpout:`, checks it is a submarine, resolves
//! mode names with pymavlink's own ArduSub mapping, sets ALT_HOLD (COMMAND_LONG DO_SET_MODE) and
//! MANUAL (SET_MODE), arms, switches the lights on, flies MANUAL_CONTROL at 20 Hz, then stops the
//! sticks and waits for the pilot-input failsafe to disarm.
//!
//! Python: `CAVEPI_PYTHON`, else `<workspace>/.venv/bin/python`, else `python3`; without Python
//! or without pymavlink the test fails, saying how to install it.

mod common;

use cavepi_mavlink::{DisarmReason, EmulatorConfig, EmulatorEvent, SubEmulator, SubMode, SubState, UdpSub};
use serde_json::Value;
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

const Z: i16 = 200;
const R: i16 = 500;
const FLY_S: f64 = 1.5;

fn f(v: &Value, key: &str) -> f64 {
    v[key].as_f64().unwrap_or_else(|| panic!("{key} missing in {v}"))
}

#[test]
fn pymavlink_gcs_flies_the_emulator_and_the_failsafe_disarms() {
    let python = cavepi_testkit::peer_python(env!("CARGO_MANIFEST_DIR"), "pymavlink", "pymavlink==2.4.50");
    let sub = UdpSub::bind("127.0.0.1:0", EmulatorConfig::default()).unwrap();
    let port = sub.local_addr().port();
    let stop = Arc::new(AtomicBool::new(false));
    let flag = stop.clone();
    // Depth rate from z (500 neutral, 0 = full down at 0.5 m/s), yaw rate from r (1000 = 1 rad/s).
    let (mut depth_m, mut yaw_rad, mut last_s) = (0.4, 0.0, 0.0);
    let plant = move |now_s: f64, emu: &mut SubEmulator| {
        let dt = (now_s - last_s).max(0.0);
        last_s = now_s;
        let s = emu.sticks(now_s);
        depth_m = (depth_m - (s.z as f64 - 500.0) / 500.0 * 0.5 * dt).max(0.0);
        yaw_rad += s.r as f64 / 1000.0 * dt;
        SubState { yaw_rad, yaw_rate_rps: s.r as f64 / 1000.0, ..SubState::at_depth(depth_m) }
    };
    let serving = std::thread::spawn(move || sub.run(plant, &flag));

    let child = Command::new(&python)
        .arg(common::peer_script("mavlink_gcs_peer.py"))
        .args([
            "--port",
            &port.to_string(),
            "--fly-s",
            &FLY_S.to_string(),
            "--z",
            &Z.to_string(),
            "--r",
            &R.to_string(),
        ])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let out = common::wait_bounded(child, Duration::from_secs(30));
    stop.store(true, Ordering::Relaxed);
    let report = serving.join().unwrap().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "mavlink_gcs_peer.py failed ({}):\n{stdout}\n{stderr}", out.status);
    let v: Value =
        serde_json::from_str(stdout.trim().lines().last().unwrap_or("")).unwrap_or_else(|e| panic!("{e}: {stdout}"));

    // It is a submarine running ArduPilot, system 1, and spoke MAVLink 2 with pymavlink.
    let hb = &v["heartbeat"];
    assert_eq!(hb["is_submarine"], Value::Bool(true), "{v}");
    assert_eq!(hb["autopilot"].as_u64(), Some(3), "{v}");
    assert_eq!((hb["sysid"].as_u64(), hb["compid"].as_u64()), (Some(1), Some(1)));
    assert_eq!(v["wire_protocol"].as_str(), Some("2.0"), "{v}");
    // pymavlink's ArduSub mapping agrees with ours on every mode it knows.
    let mapping = v["mode_mapping"].as_object().unwrap_or_else(|| panic!("{v}"));
    assert!(mapping.len() >= 9, "{mapping:?}");
    for (name, n) in mapping {
        let mode = SubMode::from_name(name).unwrap_or_else(|| panic!("pymavlink mode {name} unknown to us"));
        assert_eq!(mode.custom_mode() as u64, n.as_u64().unwrap(), "{name}");
    }
    assert_eq!(v["mode_after_alt_hold"].as_str(), Some("ALT_HOLD"), "{v}");
    assert_eq!(v["mode_after_manual"].as_str(), Some("MANUAL"), "{v}");
    assert_eq!(v["armed_after_arm"], Value::Bool(true), "{v}");
    // Every command pymavlink sent was acknowledged ACCEPTED (176 DO_SET_MODE twice, 400 arm, 183 x2).
    let acks: Vec<(u64, u64)> = v["acks"]
        .as_array()
        .unwrap()
        .iter()
        .map(|a| (a["command"].as_u64().unwrap(), a["result"].as_u64().unwrap()))
        .collect();
    assert_eq!(acks, vec![(176, 0), (176, 0), (400, 0), (183, 0), (183, 0)], "{v}");
    assert!(f(&v, "attitude_hz") > 8.0 && f(&v, "attitude_hz") < 12.5, "{v}");

    // The fake plant moved: deeper (z < 500 dives) and yawed to starboard (r > 0).
    let dive = f(&v, "depth_end_m") - f(&v, "depth_start_m");
    let expect_dive = (500.0 - Z as f64) / 500.0 * 0.5 * FLY_S;
    assert!(dive > 0.6 * expect_dive && dive < 1.3 * expect_dive, "dive {dive} m, expected about {expect_dive}: {v}");
    let turn = f(&v, "yaw_end_rad") - f(&v, "yaw_start_rad");
    let expect_turn = R as f64 / 1000.0 * FLY_S;
    assert!(turn > 0.6 * expect_turn && turn < 1.3 * expect_turn, "turn {turn} rad, expected about {expect_turn}: {v}");

    // The pilot-input failsafe: 3 s after the last MANUAL_CONTROL, seen at the next heartbeat.
    let after = f(&v, "disarmed_after_s");
    assert!(after > 2.9 && after < 4.3, "disarm seen {after} s after the sticks stopped: {v}");
    let e = &report.emulator;
    assert!(!e.armed() && e.lights_on() && e.servo_pwm_us(10) == Some(1900));
    let pilot = e.pilot_input().unwrap();
    assert_eq!((pilot.manual.x, pilot.manual.z, pilot.manual.r), (0, Z, R));
    let modes: Vec<SubMode> = report
        .events
        .iter()
        .filter_map(|e| if let EmulatorEvent::ModeChanged { mode, .. } = e { Some(*mode) } else { None })
        .collect();
    assert_eq!(modes, vec![SubMode::AltHold, SubMode::Manual]);
    assert!(report
        .events
        .iter()
        .any(|e| matches!(e, EmulatorEvent::Disarmed { reason: DisarmReason::PilotTimeout, .. })));
    let sent = v["manual_sent"].as_u64().unwrap();
    assert!((sent as f64 - 20.0 * FLY_S).abs() <= 3.0, "{sent}");
}
