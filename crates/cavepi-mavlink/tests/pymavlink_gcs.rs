//! Peer test (a): pymavlink as the GCS against our `SubEmulator` on an ephemeral 127.0.0.1 UDP
//! port, with a tiny fake plant here that integrates depth from z and yaw from r.
//! `tests/peers/mavlink_gcs_peer.py` connects with `udpout:`, checks it is a submarine, resolves
//! mode names with pymavlink's own ArduSub mapping, sets ALT_HOLD (COMMAND_LONG DO_SET_MODE) and
//! MANUAL (SET_MODE), arms, switches the lights on, flies MANUAL_CONTROL at 20 Hz, then stops the
//! sticks and waits for the pilot-input failsafe to disarm.
//!
//! Both sides run in real time on a machine that may be busy, so no wall-clock window is
//! asserted. pymavlink talks to the emulator through a relay here that forwards every datagram
//! unchanged and notes each message's id in the order it passed: the rates are checked as counts
//! in that order (10 ATTITUDE per heartbeat period, the heartbeats between the last stick input
//! and the disarm), and the failsafe's timing on the emulator's own clock. The same schedules
//! are proved exactly with an injected clock in `tests/injected_clock.rs`.
//!
//! Python: `CAVEPI_PYTHON`, else `<workspace>/.venv/bin/python`, else `python3`; without Python
//! or without pymavlink the test fails, saying how to install it.

mod common;

use cavepi_mavlink::{DisarmReason, EmulatorConfig, EmulatorEvent, SubEmulator, SubMode, SubState, UdpSub};
use serde_json::Value;
use std::net::{SocketAddr, UdpSocket};
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

const Z: i16 = 200;
const R: i16 = 500;
const FLY_S: f64 = 1.5;
const START_DEPTH_M: f64 = 0.4;

const HEARTBEAT: u32 = 0;
const ATTITUDE: u32 = 30;
const MANUAL_CONTROL: u32 = 69;
/// MAV_MODE_FLAG_SAFETY_ARMED in HEARTBEAT.base_mode.
const SAFETY_ARMED: u8 = 128;

fn f(v: &Value, key: &str) -> f64 {
    v[key].as_f64().unwrap_or_else(|| panic!("{key} missing in {v}"))
}

/// One message that passed the relay.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Passed {
    /// Sent by pymavlink (else by the emulator).
    from_gcs: bool,
    msg_id: u32,
    /// For a HEARTBEAT: the armed flag of its base_mode.
    armed: bool,
}

/// The (message id, payload) of each MAVLink 1 or 2 frame in a datagram.
fn frames(buf: &[u8]) -> Vec<(u32, &[u8])> {
    let mut out = Vec::new();
    let mut i = 0;
    while i + 8 <= buf.len() {
        let (id, payload_at, len, tail) = match buf[i] {
            0xFD if i + 12 <= buf.len() => {
                let id = u32::from(buf[i + 7]) | u32::from(buf[i + 8]) << 8 | u32::from(buf[i + 9]) << 16;
                let signed = buf[i + 2] & 1 != 0;
                (id, i + 10, buf[i + 1] as usize, if signed { 2 + 13 } else { 2 })
            }
            0xFE => (u32::from(buf[i + 5]), i + 6, buf[i + 1] as usize, 2),
            _ => break,
        };
        out.push((id, &buf[payload_at..(payload_at + len).min(buf.len())]));
        i = payload_at + len + tail;
    }
    out
}

/// A UDP relay between pymavlink (which sends to `port`) and the emulator: every datagram is
/// forwarded unchanged, and its messages noted in one sequence for both directions, in the
/// order they reached the relay.
struct Relay {
    port: u16,
    stop: Arc<AtomicBool>,
    passed: Arc<Mutex<Vec<Passed>>>,
    threads: Vec<JoinHandle<()>>,
}

impl Relay {
    fn start(emulator: SocketAddr) -> Relay {
        let gcs_side = UdpSocket::bind("127.0.0.1:0").unwrap();
        let sub_side = UdpSocket::bind("127.0.0.1:0").unwrap();
        sub_side.connect(emulator).unwrap();
        for s in [&gcs_side, &sub_side] {
            s.set_read_timeout(Some(Duration::from_millis(20))).unwrap();
        }
        let port = gcs_side.local_addr().unwrap().port();
        let stop = Arc::new(AtomicBool::new(false));
        let passed = Arc::new(Mutex::new(Vec::new()));
        let gcs_addr: Arc<Mutex<Option<SocketAddr>>> = Arc::new(Mutex::new(None));
        let note = |passed: &Mutex<Vec<Passed>>, from_gcs: bool, buf: &[u8]| {
            let mut p = passed.lock().unwrap();
            for (msg_id, payload) in frames(buf) {
                // HEARTBEAT: custom_mode (4 bytes), type, autopilot, base_mode, ...; MAVLink 2
                // drops trailing zero bytes, so a missing base_mode is 0.
                let armed = msg_id == HEARTBEAT && payload.get(6).is_some_and(|b| b & SAFETY_ARMED != 0);
                p.push(Passed { from_gcs, msg_id, armed });
            }
        };
        let up = {
            let (gcs_side, sub_side) = (gcs_side.try_clone().unwrap(), sub_side.try_clone().unwrap());
            let (stop, passed, gcs_addr) = (stop.clone(), passed.clone(), gcs_addr.clone());
            std::thread::spawn(move || {
                let mut buf = [0u8; 2048];
                while !stop.load(Ordering::Relaxed) {
                    if let Ok((n, from)) = gcs_side.recv_from(&mut buf) {
                        *gcs_addr.lock().unwrap() = Some(from);
                        note(&passed, true, &buf[..n]);
                        let _ = sub_side.send(&buf[..n]);
                    }
                }
            })
        };
        let down = {
            let (stop, passed) = (stop.clone(), passed.clone());
            std::thread::spawn(move || {
                let mut buf = [0u8; 2048];
                while !stop.load(Ordering::Relaxed) {
                    if let Ok(n) = sub_side.recv(&mut buf) {
                        note(&passed, false, &buf[..n]);
                        if let Some(to) = *gcs_addr.lock().unwrap() {
                            let _ = gcs_side.send_to(&buf[..n], to);
                        }
                    }
                }
            })
        };
        Relay { port, stop, passed, threads: vec![up, down] }
    }

    fn finish(self) -> Vec<Passed> {
        self.stop.store(true, Ordering::Relaxed);
        for t in self.threads {
            t.join().unwrap();
        }
        Arc::try_unwrap(self.passed).unwrap().into_inner().unwrap()
    }
}

#[test]
#[ignore = "peer: pymavlink as the ground station; the test script runs it with --release -- --include-ignored"]
fn pymavlink_gcs_flies_the_emulator_and_the_failsafe_disarms() {
    let python = cavepi_testkit::peer_python(env!("CARGO_MANIFEST_DIR"), "pymavlink", "pymavlink==2.4.50");
    let sub = UdpSub::bind("127.0.0.1:0", EmulatorConfig::default()).unwrap();
    let relay = Relay::start(sub.local_addr());
    let stop = Arc::new(AtomicBool::new(false));
    let flag = stop.clone();
    // The emulator's clock at every turn of the serve loop (each turn asks the plant once, then
    // polls the emulator at the same time), and when the first stick input was there.
    let turns = Arc::new(Mutex::new(Vec::<f64>::new()));
    let first_stick_s = Arc::new(Mutex::new(None::<f64>));
    let (turns_in, first_in) = (turns.clone(), first_stick_s.clone());
    // Depth rate from z (500 neutral, 0 = full down at 0.5 m/s), yaw rate from r (1000 = 1 rad/s).
    let (mut depth_m, mut yaw_rad, mut last_s) = (START_DEPTH_M, 0.0, 0.0);
    let plant = move |now_s: f64, emu: &mut SubEmulator| {
        turns_in.lock().unwrap().push(now_s);
        if emu.pilot_input().is_some() {
            first_in.lock().unwrap().get_or_insert(now_s);
        }
        let dt = (now_s - last_s).max(0.0);
        last_s = now_s;
        let s = emu.sticks(now_s);
        depth_m = (depth_m - (s.z as f64 - 500.0) / 500.0 * 0.5 * dt).max(0.0);
        yaw_rad += s.r as f64 / 1000.0 * dt;
        SubState { yaw_rad, yaw_rate_rps: s.r as f64 / 1000.0, ..SubState::at_depth(depth_m) }
    };
    let served = Instant::now();
    let serving = std::thread::spawn(move || sub.run(plant, &flag));

    let child = Command::new(&python)
        .arg(common::peer_script("mavlink_gcs_peer.py"))
        .args([
            "--port",
            &relay.port.to_string(),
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
    let served_s = served.elapsed().as_secs_f64();
    let passed = relay.finish();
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

    // The emulator's streams on the wire: 10 ATTITUDE per heartbeat period, counted between
    // consecutive heartbeats in the order they passed the relay, and no more heartbeats than
    // 1 Hz allows in the time it served. pymavlink decoded ATTITUDE during the flight.
    let to_gcs: Vec<&Passed> = passed.iter().filter(|p| !p.from_gcs).collect();
    let hb_at: Vec<usize> = (0..to_gcs.len()).filter(|i| to_gcs[*i].msg_id == HEARTBEAT).collect();
    assert!(hb_at.len() >= 4, "{} heartbeats passed the relay", hb_at.len());
    assert!(hb_at.len() <= (served_s.floor() as usize) + 1, "{} heartbeats in {served_s:.2} s", hb_at.len());
    let periods = hb_at.len() - 1;
    let attitude =
        hb_at.windows(2).map(|w| to_gcs[w[0]..w[1]].iter().filter(|p| p.msg_id == ATTITUDE).count()).sum::<usize>();
    let per_period = attitude as f64 / periods as f64;
    assert!((8.0..=12.0).contains(&per_period), "{per_period} ATTITUDE per heartbeat period ({periods} periods)");
    assert!(f(&v, "attitude_hz") > 0.0, "pymavlink saw no ATTITUDE while flying: {v}");

    // pymavlink sent MANUAL_CONTROL at 20 Hz for FLY_S by its own schedule (never more than that
    // allows), and every one reached the emulator's side of the relay.
    let sent = v["manual_sent"].as_u64().unwrap() as usize;
    let most = (FLY_S / 0.05).ceil() as usize + 1;
    assert!(sent <= most && sent * 2 >= most, "{sent} MANUAL_CONTROL sent");
    let relayed = passed.iter().filter(|p| p.from_gcs && p.msg_id == MANUAL_CONTROL).count();
    assert_eq!(relayed, sent, "MANUAL_CONTROL that passed the relay");

    // The fake plant moved: deeper (z < 500 dives) and yawed to starboard (r > 0). The depth and
    // yaw decoded by pymavlink start where the plant started, and change in the ratio the sticks
    // set (both integrate over the same time, which depends on when pymavlink sampled them):
    // by at least half of FLY_S worth, and by no more than the time the sticks were applied.
    let (depth_rate, yaw_rate) = ((500.0 - Z as f64) / 500.0 * 0.5, R as f64 / 1000.0);
    assert!((f(&v, "depth_start_m") - START_DEPTH_M).abs() < 1e-3, "{v}");
    assert!(f(&v, "yaw_start_rad").abs() < 1e-3, "{v}");
    let dive = f(&v, "depth_end_m") - f(&v, "depth_start_m");
    let turn = f(&v, "yaw_end_rad") - f(&v, "yaw_start_rad");
    assert!(dive > 0.5 * depth_rate * FLY_S && turn > 0.5 * yaw_rate * FLY_S, "dive {dive} m, turn {turn} rad: {v}");
    let ratio = (dive / turn) / (depth_rate / yaw_rate);
    assert!((0.8..=1.25).contains(&ratio), "dive {dive} m for a turn of {turn} rad: {ratio} of the sticks' ratio");

    // The pilot-input failsafe, on the emulator's clock: the disarm came at the first turn of
    // the serve loop more than 3 s after the last MANUAL_CONTROL (known to 1 ms).
    let e = &report.emulator;
    assert!(!e.armed() && e.lights_on() && e.servo_pwm_us(10) == Some(1900));
    let pilot = e.pilot_input().unwrap();
    assert_eq!((pilot.manual.x, pilot.manual.z, pilot.manual.r), (0, Z, R));
    let disarms: Vec<(DisarmReason, f64)> = report
        .events
        .iter()
        .filter_map(|e| if let EmulatorEvent::Disarmed { reason, t_s } = e { Some((*reason, *t_s)) } else { None })
        .collect();
    assert_eq!(disarms.len(), 1, "{:?}", report.events);
    let (reason, t_disarm) = disarms[0];
    assert_eq!(reason, DisarmReason::PilotTimeout);
    let turns = turns.lock().unwrap();
    let k = turns.iter().position(|t| *t == t_disarm).expect("the disarm happened at a turn of the serve loop");
    let timeout_s = EmulatorConfig::default().pilot_timeout_s.unwrap();
    assert!(t_disarm - pilot.t_s() > timeout_s - 0.0005, "disarmed {} s after the sticks", t_disarm - pilot.t_s());
    assert!(turns[k - 1] - pilot.t_s() <= timeout_s + 0.0005, "disarm late: a turn at {} did not disarm", turns[k - 1]);
    let first_stick = first_stick_s.lock().unwrap().unwrap();
    let applied_s = t_disarm - first_stick;
    assert!(
        dive <= depth_rate * applied_s + 1e-3 && turn <= yaw_rate * applied_s + 1e-3,
        "{applied_s} s of sticks: {v}"
    );
    // pymavlink learnt it from the emulator's heartbeat: after its last MANUAL_CONTROL passed,
    // three heartbeat periods (one either way for the two directions' order) of armed heartbeats,
    // then a disarmed one.
    let last_mc = passed.iter().rposition(|p| p.from_gcs && p.msg_id == MANUAL_CONTROL).unwrap();
    let hbs_after: Vec<bool> =
        passed[last_mc..].iter().filter(|p| !p.from_gcs && p.msg_id == HEARTBEAT).map(|p| p.armed).collect();
    let armed_before_disarmed = hbs_after.iter().take_while(|armed| **armed).count();
    assert!(armed_before_disarmed < hbs_after.len(), "no disarmed heartbeat after the sticks stopped: {hbs_after:?}");
    assert!(
        (2..=4).contains(&armed_before_disarmed),
        "{armed_before_disarmed} armed heartbeats after the last stick input"
    );
    assert!(v["disarmed_after_s"].as_f64().is_some_and(|s| s > 0.0), "pymavlink did not see the disarm: {v}");
    let modes: Vec<SubMode> = report
        .events
        .iter()
        .filter_map(|e| if let EmulatorEvent::ModeChanged { mode, .. } = e { Some(*mode) } else { None })
        .collect();
    assert_eq!(modes, vec![SubMode::AltHold, SubMode::Manual]);
}
