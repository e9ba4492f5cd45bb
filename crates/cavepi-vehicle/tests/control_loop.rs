//! The vehicle's control loop on a hand-driven clock against a scripted vehicle: what it
//! sends, when, and why it stops.

use cavepi_autonomy::{Autonomy, AutonomyConfig, Perception, Preset};
use cavepi_core::frames::Pinhole;
use cavepi_core::messages::{DiverCommand, ManualControl, RgbImage, SonarReading};
use cavepi_core::units::FlightMode;
use cavepi_mavlink::link::{AttitudeSample, PressureSample, VehicleHeartbeat};
use cavepi_mavlink::{Command, LinkEvent, SubMode, Telemetry};
use cavepi_vehicle::{
    control_loop, Clock, End, Latest, Link, LoopConfig, LoopInputs, ManualClock, Perceived, RunLog, SonarMsg,
};
use std::cell::RefCell;
use std::io::Write;
use std::sync::atomic::AtomicBool;
use std::sync::{mpsc, Arc, Mutex};

/// What the scripted vehicle was sent, with the clock's time.
#[derive(Debug, Clone, PartialEq)]
enum Sent {
    Manual(f64, ManualControl),
    Request(f64, Command),
    Lights(f64, bool),
}

/// A vehicle that sends telemetry (level, 0.35 m deep) from `telemetry_from_s` and loses its
/// heartbeat at `heartbeat_lost_s`.
struct Scripted {
    clock: Arc<ManualClock>,
    telemetry_from_s: f64,
    heartbeat_lost_s: Option<f64>,
    sent: RefCell<Vec<Sent>>,
    /// Perception results to hand to the loop once the clock reaches their time, as the
    /// perception thread would.
    inject: RefCell<Vec<(f64, Perceived)>>,
    inject_to: Option<mpsc::Sender<Result<Perceived, String>>>,
    /// The diver's commands to hand to the loop at their time, as a QR reader would.
    qr: RefCell<Vec<(f64, DiverCommand)>>,
    qr_to: Option<mpsc::Sender<DiverCommand>>,
}

impl Scripted {
    fn new(clock: Arc<ManualClock>, telemetry_from_s: f64) -> Self {
        Self {
            clock,
            telemetry_from_s,
            heartbeat_lost_s: None,
            sent: RefCell::new(Vec::new()),
            inject: RefCell::new(Vec::new()),
            inject_to: None,
            qr: RefCell::new(Vec::new()),
            qr_to: None,
        }
    }
    fn t(&self) -> f64 {
        self.clock.now_s()
    }
}

impl Link for Scripted {
    fn telemetry(&self) -> Telemetry {
        let t_s = self.t();
        if let Some(tx) = &self.inject_to {
            let mut due = self.inject.borrow_mut();
            while due.first().is_some_and(|(at, _)| *at <= t_s) {
                tx.send(Ok(due.remove(0).1)).unwrap();
            }
        }
        if let Some(tx) = &self.qr_to {
            let mut due = self.qr.borrow_mut();
            while due.first().is_some_and(|(at, _)| *at <= t_s) {
                tx.send(due.remove(0).1).unwrap();
            }
        }
        if t_s < self.telemetry_from_s {
            return Telemetry::default();
        }
        Telemetry {
            heartbeat: Some(VehicleHeartbeat {
                t_s,
                system_id: 1,
                component_id: 1,
                armed: true,
                custom_mode: 0,
                mode: None,
                system_status: 4,
            }),
            attitude: Some(AttitudeSample {
                t_s,
                time_boot_ms: 0,
                roll_rad: 0.0,
                pitch_rad: 0.0,
                yaw_rad: 0.3,
                roll_rate_rps: 0.0,
                pitch_rate_rps: 0.0,
                yaw_rate_rps: 0.0,
            }),
            pressure: Some(PressureSample {
                t_s,
                time_boot_ms: 0,
                press_abs_hpa: cavepi_core::units::press_abs_hpa_from_depth(0.35),
                temperature_c: 20.0,
                depth_m: 0.35,
            }),
            ..Telemetry::default()
        }
    }
    fn take_events(&self) -> Vec<LinkEvent> {
        match self.heartbeat_lost_s {
            Some(at) if self.t() >= at => vec![LinkEvent::HeartbeatLost { last_heard_s: at - 3.0, t_s: at }],
            _ => Vec::new(),
        }
    }
    fn closed_reason(&self) -> Option<String> {
        None
    }
    fn set_manual(&self, manual: ManualControl) {
        self.sent.borrow_mut().push(Sent::Manual(self.t(), manual));
    }
    fn request(&self, command: Command) {
        self.sent.borrow_mut().push(Sent::Request(self.t(), command));
    }
    fn request_lights(&self, on: bool) {
        self.sent.borrow_mut().push(Sent::Lights(self.t(), on));
    }
    fn now_s(&self) -> f64 {
        self.t()
    }
}

/// A writer the test can read back.
#[derive(Clone, Default)]
struct Shared(Arc<Mutex<Vec<u8>>>);
impl Write for Shared {
    fn write(&mut self, b: &[u8]) -> std::io::Result<usize> {
        self.0.lock().unwrap().extend_from_slice(b);
        Ok(b.len())
    }
    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}
impl Shared {
    fn lines(&self) -> Vec<serde_json::Value> {
        String::from_utf8(self.0.lock().unwrap().clone())
            .unwrap()
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect()
    }
}

type Results = Result<Perceived, String>;

struct Rig {
    clock: Arc<ManualClock>,
    obs: (mpsc::Sender<Results>, mpsc::Receiver<Results>),
    sonar: (mpsc::Sender<SonarMsg>, mpsc::Receiver<SonarMsg>),
    down: Latest,
    front: Latest,
    interrupted: AtomicBool,
    diver: (mpsc::Sender<DiverCommand>, mpsc::Receiver<DiverCommand>),
    log: Shared,
}

impl Rig {
    fn new() -> Self {
        Self {
            clock: Arc::new(ManualClock::new()),
            obs: mpsc::channel(),
            sonar: mpsc::channel(),
            down: Latest::default(),
            front: Latest::default(),
            interrupted: AtomicBool::new(false),
            diver: mpsc::channel(),
            log: Shared::default(),
        }
    }

    fn run(&self, preset: Preset, link: &Scripted, cfg: LoopConfig) -> anyhow::Result<End> {
        let mut autonomy = Autonomy::new(&AutonomyConfig::preset(preset), Pinhole::from_hfov(160, 120, 1.396));
        let mut log = RunLog::to_writer(Box::new(self.log.clone()), "test log");
        let inputs = LoopInputs {
            observations: &self.obs.1,
            sonar: &self.sonar.1,
            down: &self.down,
            front: &self.front,
            interrupted: &self.interrupted,
            diver: Some(&self.diver.1),
            observer: None,
        };
        let end = control_loop(&mut autonomy, link, self.clock.as_ref(), &mut log, &inputs, &cfg);
        log.finish().unwrap();
        end
    }
}

fn cfg(duration_s: f64) -> LoopConfig {
    LoopConfig {
        period_s: 0.05,
        duration_s: Some(duration_s),
        arm_after_s: 1.0,
        sonar_min_confidence_pct: 90,
        have_sonar: false,
        quiet: true,
    }
}

#[test]
fn neutral_until_telemetry_then_the_divers_arm_after_arm_after_s() {
    let rig = Rig::new();
    let link = Scripted::new(rig.clock.clone(), 0.5);
    assert_eq!(rig.run(Preset::Paper, &link, cfg(3.0)).unwrap(), End::Duration);
    let sent = link.sent.borrow();
    // 20 Hz ticks from 0 to 3 s (the tick times are sums of 0.05 s: the last may fall a hair
    // before 3 s), one MANUAL_CONTROL each
    let manual: Vec<(f64, ManualControl)> =
        sent.iter().filter_map(|s| if let Sent::Manual(t, m) = s { Some((*t, *m)) } else { None }).collect();
    assert!((60..=61).contains(&manual.len()), "{} ticks", manual.len());
    assert!(manual.iter().all(|(_, m)| *m == ManualControl::NEUTRAL), "nothing moves before the line is followed");
    for (k, (t, _)) in manual.iter().enumerate() {
        assert!((t - k as f64 * 0.05).abs() < 1e-9, "tick {k} at {t}");
        assert!(*t < 3.0);
    }
    // the diver's "1" 1 s after the first telemetry: arm, MANUAL and the lights, then STABILIZE
    let requests: Vec<Sent> = sent.iter().filter(|s| !matches!(s, Sent::Manual(..))).cloned().collect();
    // the first tick 1 s or more after the first telemetry (tick times are sums of 0.05 s)
    let since = manual.iter().map(|(t, _)| *t).find(|t| *t >= 0.5).unwrap();
    let t_arm = manual.iter().map(|(t, _)| *t).find(|t| *t >= since + 1.0).unwrap();
    assert!((t_arm - 1.5).abs() < 0.06, "{t_arm}");
    let t_next = manual.iter().map(|(t, _)| *t).find(|t| *t > t_arm).unwrap();
    assert!(requests.contains(&Sent::Request(t_arm, Command::Arm(true))), "{requests:?}");
    assert!(
        requests.contains(&Sent::Request(t_arm, Command::SetMode(SubMode::from(FlightMode::Manual)))),
        "{requests:?}"
    );
    assert!(requests.contains(&Sent::Lights(t_arm, true)), "{requests:?}");
    assert!(requests.contains(&Sent::Request(t_next, Command::SetMode(SubMode::from(FlightMode::Stabilize)))));
    assert!(requests.iter().all(|s| match s {
        Sent::Request(t, _) | Sent::Lights(t, _) => *t >= t_arm - 1e-9,
        _ => true,
    }));
    // the log: a telemetry line per tick once it arrives, a command line each
    let log = rig.log.lines();
    let count = |hop: &str| log.iter().filter(|v| v["hop"] == hop).count();
    let after = manual.iter().filter(|(t, _)| *t >= since).count();
    assert_eq!((count("telemetry"), count("command")), (after, after));
}

#[test]
fn with_no_timed_arm_the_diver_arms_and_disarms_by_qr_code() {
    let rig = Rig::new();
    let mut link = Scripted::new(rig.clock.clone(), 0.0);
    link.qr_to = Some(rig.diver.0.clone());
    // a code the table does not know (keep), then "1", then "0"
    for (t, v) in [(0.5, 7), (1.0, 1), (2.0, 0)] {
        link.qr.borrow_mut().push((t, DiverCommand::from_qr_int(v)));
    }
    let never = LoopConfig { arm_after_s: f64::INFINITY, ..cfg(3.0) };
    assert_eq!(rig.run(Preset::Paper, &link, never).unwrap(), End::Duration);
    let sent = link.sent.borrow();
    let arms: Vec<(f64, bool)> = sent
        .iter()
        .filter_map(|s| if let Sent::Request(t, Command::Arm(a)) = s { Some((*t, *a)) } else { None })
        .collect();
    assert_eq!(arms.len(), 2, "{arms:?}");
    assert!((arms[0].0 - 1.0).abs() < 0.06 && arms[0].1, "{arms:?}");
    assert!((arms[1].0 - 2.0).abs() < 0.06 && !arms[1].1, "{arms:?}");
    assert!(sent.contains(&Sent::Lights(arms[0].0, true)) && sent.contains(&Sent::Lights(arms[1].0, false)));
    let log = rig.log.lines();
    let read: Vec<&str> =
        log.iter().filter(|v| v["hop"] == "diver_command").map(|v| v["data"]["command"].as_str().unwrap()).collect();
    assert_eq!(read, ["arm", "disarm"]);

    // and without a code, never armed
    let rig = Rig::new();
    let link = Scripted::new(rig.clock.clone(), 0.0);
    rig.run(Preset::Paper, &link, never).unwrap();
    assert!(!link.sent.borrow().iter().any(|s| matches!(s, Sent::Request(_, Command::Arm(_)))));
}

#[test]
fn a_lost_heartbeat_an_interrupt_and_a_lost_camera_end_the_loop() {
    let rig = Rig::new();
    let mut link = Scripted::new(rig.clock.clone(), 0.0);
    link.heartbeat_lost_s = Some(2.0);
    assert_eq!(rig.run(Preset::Paper, &link, cfg(10.0)).unwrap(), End::HeartbeatLost);
    assert!((rig.clock.now_s() - 2.0).abs() < 1e-9);

    let rig = Rig::new();
    let link = Scripted::new(rig.clock.clone(), 0.0);
    rig.interrupted.store(true, std::sync::atomic::Ordering::Relaxed);
    assert_eq!(rig.run(Preset::Paper, &link, cfg(10.0)).unwrap(), End::Interrupted);

    let rig = Rig::new();
    let link = Scripted::new(rig.clock.clone(), 0.0);
    rig.down.give_up("tcp:127.0.0.1:5600: no stream after 5 open attempts".into());
    assert_eq!(rig.run(Preset::Paper, &link, cfg(10.0)).unwrap(), End::CameraLost);
    assert!(rig.log.lines().iter().any(|v| v["hop"] == "camera_end"));
}

#[test]
fn a_silent_sonar_is_reported_once_and_its_return_too() {
    let rig = Rig::new();
    let link = Scripted::new(rig.clock.clone(), 0.0);
    rig.sonar.0.send(SonarMsg::Reading(SonarReading { t_s: 0.0, distance_mm: 900, confidence_pct: 100 })).unwrap();
    let c = LoopConfig { have_sonar: true, ..cfg(4.0) };
    assert_eq!(rig.run(Preset::Paper, &link, c).unwrap(), End::Duration);
    let log = rig.log.lines();
    let silent: Vec<&serde_json::Value> = log.iter().filter(|v| v["hop"] == "sonar_silent").collect();
    assert_eq!(silent.len(), 1, "{silent:?}");
    let t = silent[0]["t_s"].as_f64().unwrap();
    assert!((2.0..2.1).contains(&t), "silent at {t}");
    assert_eq!(silent[0]["data"]["kept"]["distance_mm"], 900);
    // the accepted reading still reaches the autopilot after the silence
    let late = log.iter().rfind(|v| v["hop"] == "telemetry" && v["t_s"].as_f64().unwrap() > 3.0).unwrap();
    assert_eq!(late["data"]["sonar"]["distance_mm"], 900);
}

/// A red line along the heading, as the down camera sees it.
fn line_frame() -> RgbImage {
    let (w, h) = (160u32, 120u32);
    let mut img = RgbImage::new(w, h);
    for v in 0..h {
        for u in 0..w {
            let on = (v as i32 - h as i32 / 2).abs() < 5;
            let i = ((v * w + u) * 3) as usize;
            img.data[i..i + 3].copy_from_slice(if on { &[200, 30, 30] } else { &[90, 90, 90] });
        }
    }
    img
}

#[test]
fn observations_reach_the_planner_and_with_the_cavepi_preset_the_follower() {
    for (preset, follower_lines) in [(Preset::Paper, false), (Preset::Cavepi, true)] {
        let rig = Rig::new();
        let mut link = Scripted::new(rig.clock.clone(), 0.2);
        let perception = Perception::new(&AutonomyConfig::preset(preset).perception);
        // a frame at 0.01 s, before any attitude was received (telemetry from 0.2 s), then two more
        let mask = cavepi_perception::rope::rope_mask(&line_frame(), &Default::default());
        for (seq, t) in [(1, 0.01), (2, 0.31), (3, 0.61)] {
            let obs = perception.observe_mask(&mask, t, t + 0.01);
            link.inject
                .borrow_mut()
                .push((t + 0.01, Perceived { obs, seq, src_t_us: None, stages_ms: serde_json::json!({}) }));
        }
        link.inject_to = Some(rig.obs.0.clone());
        assert_eq!(rig.run(preset, &link, cfg(1.0)).unwrap(), End::Duration);
        let log = rig.log.lines();
        let guidance: Vec<&serde_json::Value> = log.iter().filter(|v| v["hop"] == "guidance").collect();
        assert_eq!(guidance.len(), 3, "{preset}");
        assert!(guidance.iter().all(|g| g["data"]["line_seen"] == true), "{guidance:?}");
        assert_eq!(log.iter().filter(|v| v["hop"] == "frame_in").count(), 3);
        // the follower fits the line with the attitude at capture: none was received before
        // the first frame, so the follower skips it and takes the other two
        let f = log.iter().filter(|v| v["hop"] == "follower_frame").count();
        assert_eq!(f, if follower_lines { 2 } else { 0 }, "{preset}");
    }
}

#[test]
fn a_perception_error_stops_the_loop_with_it() {
    let rig = Rig::new();
    let link = Scripted::new(rig.clock.clone(), 0.0);
    rig.obs.0.send(Err("the network ran out of memory".into())).unwrap();
    let e = rig.run(Preset::Paper, &link, cfg(5.0)).unwrap_err();
    assert!(e.to_string().contains("perception failed: the network ran out of memory"), "{e}");
}

#[test]
fn no_down_camera_frame_for_3_s_after_arming_is_a_safe_stop() {
    let rig = Rig::new();
    let link = Scripted::new(rig.clock.clone(), 0.0);
    assert_eq!(rig.run(Preset::Paper, &link, cfg(8.0)).unwrap(), End::Duration);
    let sent = link.sent.borrow();
    let arms: Vec<(f64, bool)> = sent
        .iter()
        .filter_map(|s| if let Sent::Request(t, Command::Arm(a)) = s { Some((*t, *a)) } else { None })
        .collect();
    // armed by the diver at 1 s, disarmed by the safety layer 3 s later, once
    assert_eq!(arms.len(), 2, "{arms:?}");
    assert!(arms[0].1 && !arms[1].1);
    assert!((arms[1].0 - arms[0].0 - 3.0).abs() < 0.06, "{arms:?}");
    assert!(sent.contains(&Sent::Lights(arms[1].0, false)));
    // neutral sticks after the stop
    assert!(sent.iter().all(|s| !matches!(s, Sent::Manual(t, m) if *t > arms[1].0 && *m != ManualControl::NEUTRAL)));
    let log = rig.log.lines();
    let kinds: Vec<&str> =
        log.iter().filter(|v| v["hop"] == "safety_event").map(|v| v["data"]["kind"].as_str().unwrap()).collect();
    assert_eq!(kinds, ["camera_timeout", "safe_stop"]);
}
