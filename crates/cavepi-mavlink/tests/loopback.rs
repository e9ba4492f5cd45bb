//! Our `Vehicle` link against our `SubEmulator` on 127.0.0.1 UDP (ephemeral ports): the whole
//! command / telemetry / failsafe / shutdown path in Rust, plus the fault cases (heartbeat loss,
//! connection strings that cannot be opened, mismatched signing).
//!
//! Everything runs in real time on a machine that may be busy: the waits here are limits for
//! something that must happen, not measurements. Where a time is asserted it is a bound that
//! follows from the link's behaviour (a timeout waited at least in full, a configured value
//! honoured rather than a default); the exact timing of rates, retries and heartbeat loss is
//! proved with an injected clock in `tests/injected_clock.rs`.

use cavepi_core::messages::ManualControl;
use cavepi_mavlink::{
    Command, CommandOutcome, DisarmReason, EmulatorConfig, EmulatorEvent, LinkConfig, LinkError, LinkEvent,
    ServeReport, SubEmulator, SubMode, SubState, UdpSub, Vehicle, VehicleConfig,
};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// A tiny plant: depth rate from z (500 neutral, 1000 full up at 0.5 m/s), yaw rate from r
/// (1000 -> 1 rad/s), integrated from the sticks the emulator would fly.
fn fake_plant() -> impl FnMut(f64, &mut SubEmulator) -> SubState {
    let (mut depth_m, mut yaw_rad, mut last_s) = (0.5, 0.0, 0.0);
    move |now_s, emu| {
        let dt = (now_s - last_s).max(0.0);
        last_s = now_s;
        let s = emu.sticks(now_s);
        let yaw_rate = s.r as f64 / 1000.0;
        depth_m = (depth_m - (s.z as f64 - 500.0) / 500.0 * 0.5 * dt).max(0.0);
        yaw_rad += yaw_rate * dt;
        SubState { yaw_rad, yaw_rate_rps: yaw_rate, ..SubState::at_depth(depth_m) }
    }
}

struct Server {
    port: u16,
    stop: Arc<AtomicBool>,
    handle: JoinHandle<std::io::Result<ServeReport>>,
}

fn start(sub: UdpSub) -> Server {
    let port = sub.local_addr().port();
    let stop = Arc::new(AtomicBool::new(false));
    let flag = stop.clone();
    let handle = std::thread::spawn(move || sub.run(fake_plant(), &flag));
    Server { port, stop, handle }
}

impl Server {
    fn finish(self) -> ServeReport {
        self.stop.store(true, Ordering::Relaxed);
        self.handle.join().unwrap().unwrap()
    }
}

fn wait_until(timeout_s: f64, mut f: impl FnMut() -> bool) -> bool {
    let t0 = Instant::now();
    while t0.elapsed().as_secs_f64() < timeout_s {
        if f() {
            return true;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    false
}

fn cfg() -> VehicleConfig {
    VehicleConfig { connect_timeout_s: Some(3.0), ..VehicleConfig::default() }
}

#[test]
fn vehicle_flies_the_emulator_and_shuts_down() {
    let server = start(UdpSub::bind("127.0.0.1:0", EmulatorConfig::default()).unwrap());
    let v = Vehicle::connect(&format!("udpout:127.0.0.1:{}", server.port), cfg()).unwrap();
    let hb = v.telemetry().heartbeat.unwrap();
    assert_eq!((hb.system_id, hb.mode, hb.armed), (1, Some(SubMode::Manual), false));

    v.set_mode_by_name("alt_hold").unwrap();
    v.arm().unwrap();
    v.set_lights(true).unwrap();
    assert!(matches!(
        v.set_mode(SubMode::Guided),
        Err(LinkError::Command { outcome: CommandOutcome::Rejected(_), .. })
    ));
    assert!(matches!(
        v.command(Command::SetServo { output: 1, pwm_us: 1900 }),
        Err(LinkError::Command { outcome: CommandOutcome::Rejected(_), .. })
    ));
    assert!(wait_until(5.0, || v.telemetry().heartbeat.is_some_and(|h| h.armed && h.mode == Some(SubMode::AltHold))));

    let d0 = v.telemetry().pressure.unwrap().depth_m;
    v.set_manual(ManualControl { x: 0, y: 0, z: 250, r: 500 }, 0); // down and yaw to starboard
    assert!(wait_until(5.0, || {
        let t = v.telemetry();
        t.pressure.unwrap().depth_m > d0 + 0.1 && t.attitude.unwrap().yaw_rad > 0.2
    }));
    let t = v.telemetry();
    assert!(t.battery.is_some_and(|b| b.voltage_v == 16.0), "{t:?}");
    let ev = v.take_events();
    assert!(ev.iter().any(|e| matches!(e, LinkEvent::ArmedChanged { armed: true, .. })), "{ev:?}");

    v.shutdown().unwrap();
    let report = server.finish();
    let emu = &report.emulator;
    assert!(!emu.armed());
    assert_eq!((emu.servo_pwm_us(9), emu.servo_pwm_us(10)), (Some(1100), Some(1100)));
    assert_eq!(emu.pilot_input().unwrap().manual, ManualControl::NEUTRAL);
    assert!(report.events.iter().any(|e| matches!(e, EmulatorEvent::ModeChanged { mode: SubMode::AltHold, .. })));
    assert!(report.events.iter().any(|e| matches!(e, EmulatorEvent::Disarmed { reason: DisarmReason::Command, .. })));
}

#[test]
fn vehicle_listens_with_udpin_for_an_emulator_that_sends_first() {
    // The BlueOS / QGroundControl arrangement: the vehicle sends to a fixed port where we listen.
    let port = std::net::UdpSocket::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let v = Vehicle::open(&format!("udpin:127.0.0.1:{port}"), cfg()).unwrap();
    let server = start(UdpSub::bind_sending_to("127.0.0.1:0", ("127.0.0.1", port), EmulatorConfig::default()).unwrap());
    assert!(wait_until(5.0, || v.telemetry().heartbeat.is_some()));
    v.arm().unwrap();
    v.shutdown().unwrap();
    let report = server.finish();
    assert!(report.events.iter().any(|e| matches!(e, EmulatorEvent::Armed { .. })));
    assert!(!report.emulator.armed());
}

#[test]
fn heartbeat_loss_and_regain_are_events_without_panic() {
    let sub = UdpSub::bind("127.0.0.1:0", EmulatorConfig::default()).unwrap();
    let addr = sub.local_addr();
    let server = start(sub);
    let link = LinkConfig { heartbeat_timeout_s: 1.0, ..LinkConfig::default() };
    let v = Vehicle::connect(&format!("udpout:{addr}"), VehicleConfig { link: link.clone(), ..cfg() }).unwrap();
    let _ = server.finish();
    let stopped = v.now_s();
    let lost = v.wait_event(Duration::from_secs(5), |e| matches!(e, LinkEvent::HeartbeatLost { .. }));
    let Some(LinkEvent::HeartbeatLost { t_s, last_heard_s }) = lost else { panic!("no HeartbeatLost: {lost:?}") };
    // The last heartbeat was one the emulator sent before it stopped; the loss is not raised
    // before the timeout (exact: both are the link's own times), and it is the configured 1 s,
    // not the 3 s default: raised before a second timeout has passed.
    let silence = t_s - last_heard_s;
    assert!(last_heard_s <= stopped, "last heard at {last_heard_s}, stopped {stopped}");
    assert!(silence > link.heartbeat_timeout_s, "lost after only {silence} s of silence");
    assert!(silence < 2.0 * link.heartbeat_timeout_s, "lost only after {silence} s of silence");
    assert!(v.telemetry().heartbeat_lost);
    // Commands end with a bound meanwhile (tries are not waited for forever).
    let id = v.request(Command::Arm(true));
    // The vehicle comes back on the same port.
    let server = start(UdpSub::bind(addr, EmulatorConfig::default()).unwrap());
    let back = v.wait_event(Duration::from_secs(5), |e| matches!(e, LinkEvent::HeartbeatRegained { .. }));
    assert!(back.is_some(), "no HeartbeatRegained");
    // Acknowledged by the vehicle that came back, or given up after its tries; the limit only
    // keeps a command that never ends from hanging the test.
    let all_tries_s = link.command_tries as f64 * link.command_timeout_s;
    assert!(wait_until(2.0 * all_tries_s, || v.outcome(id).is_some()), "the command never ended");
    let outcome = v.outcome(id).unwrap();
    assert!(
        matches!(outcome, CommandOutcome::Accepted) || outcome == CommandOutcome::NoAck { tries: link.command_tries },
        "{outcome:?}"
    );
    drop(v);
    server.finish();
}

#[test]
fn connection_strings_that_cannot_be_opened_are_clear_errors() {
    let e = Vehicle::connect("serial:/dev/cavepi-no-such-port:115200", cfg()).unwrap_err().to_string();
    assert!(e.contains("cannot open serial:/dev/cavepi-no-such-port:115200"), "{e}");
    let e = Vehicle::connect("udp:127.0.0.1:14550", cfg()).unwrap_err().to_string();
    assert!(e.contains("unknown scheme"), "{e}");
    // Nobody there: no heartbeat within the timeout.
    let free = std::net::UdpSocket::bind("127.0.0.1:0").unwrap().local_addr().unwrap();
    let t0 = Instant::now();
    let e = Vehicle::connect(&format!("udpout:{free}"), VehicleConfig { connect_timeout_s: Some(0.5), ..cfg() })
        .unwrap_err();
    let took = t0.elapsed().as_secs_f64();
    assert!(matches!(e, LinkError::NoHeartbeat { waited_s, .. } if waited_s == 0.5), "{e}");
    assert!(e.to_string().contains("no ArduSub heartbeat"), "{e}");
    // It waited the configured 0.5 s in full (exact: a lower bound), and gave up rather than
    // waiting its 10 s default: well before half of that.
    assert!(took >= 0.5, "gave up after {took} s");
    assert!(took < 5.0, "gave up only after {took} s");
    let e = Vehicle::connect("tcpout:127.0.0.1:1", cfg()).unwrap_err().to_string();
    assert!(e.contains("cannot open tcpout:127.0.0.1:1"), "{e}");
}

#[test]
fn signing_keys_must_match() {
    let dir = cavepi_testkit::temp_dir("mavlink-signing");
    let key = [7u8; 32];
    let key_file = dir.join("key.bin");
    std::fs::write(&key_file, key).unwrap();
    let bad_file = dir.join("short.bin");
    std::fs::write(&bad_file, [1u8; 31]).unwrap();
    let e = Vehicle::connect("udpout:127.0.0.1:9", VehicleConfig { signing_key_file: Some(bad_file), ..cfg() })
        .unwrap_err();
    assert!(e.to_string().contains("31 bytes"), "{e}");

    let mut sub = UdpSub::bind("127.0.0.1:0", EmulatorConfig::default()).unwrap();
    sub.set_signing_key(Some(key));
    let server = start(sub);
    let url = format!("udpout:127.0.0.1:{}", server.port);
    // Unsigned: we still read the vehicle's signed messages (an unsigned receiver does not
    // check signatures), but the signed vehicle drops our commands.
    let link = LinkConfig { command_timeout_s: 0.3, command_tries: 2, ..LinkConfig::default() };
    let unsigned = Vehicle::connect(&url, VehicleConfig { link, ..cfg() }).unwrap();
    let e = unsigned.arm().unwrap_err();
    assert!(matches!(e, LinkError::Command { outcome: CommandOutcome::NoAck { tries: 2 }, .. }), "{e}");
    drop(unsigned);
    let v = Vehicle::connect(&url, VehicleConfig { signing_key_file: Some(key_file), ..cfg() }).unwrap();
    v.arm().unwrap();
    v.shutdown().unwrap();
    let report = server.finish();
    assert!(report.events.iter().any(|e| matches!(e, EmulatorEvent::Armed { .. })));
    assert!(!report.emulator.armed());
}
