//! The control node (the Pi's role): `line_observation` samples (or the UDP fallback's
//! datagrams) into the vehicle runtime's control loop (`cavepi_vehicle::control_loop`, the loop
//! `cavepi run` runs, with its `Autonomy::step`), and the loop's hops out as topics.
//!
//! ```text
//!  ros-in thread   line_observation (DDS) | UDP :5005 while DDS is silent
//!                  -> StampedObservation::into_perceived (onto this node's clock) -> channel
//!                  qr_info (DDS) -> DiverCommand::from_qr_int -> the loop's diver channel
//!  control loop    channel + sonar + MAVLink telemetry -> Autonomy::step -> Link ; RunLog
//!  RunLog tap      telemetry -> imu, pressure ; sonar -> sonar ; guidance -> angle, state,
//!                  waypoints ; command -> phase, depth_m ; + a `latency` line per frame
//! ```
//!
//! Each frame's `observation` line has `stages_ms.via` (`dds` or `udp`). `latency` (ms) per frame: `capture_to_receipt` (the stamp to this node), and
//! `frame_to_command` (the stamp to the control tick that sent the command made with it).

use crate::fallback::{ReceiveSwitch, Transport, UdpReceiver};
use crate::logtap::{self, SharedFile, TapWriter};
use crate::msg::{Float32, FluidPressure, Header, Imu, Int32, Point, Quaternion, Range, RosType, StringMsg, Time};
use crate::observation::StampedObservation;
use crate::record::{self, MakeObserver};
use crate::topics::{self, RosNode, Topic};
use anyhow::{Context, Result};
use cavepi_autonomy::Autonomy;
use cavepi_control::autopilot::AutopilotStatus;
use cavepi_core::frames::Euler;
use cavepi_core::messages::{DiverCommand, Guidance, SensorFrame, SonarReading};
use cavepi_vehicle::{
    control_loop, End, Latest, Link, LoopConfig, LoopInputs, Perceived, RunLog, SharedClock, SonarMsg,
};
use ros2_client::{Publisher, Subscription};
use serde::{Deserialize, Serialize};
use serde_json::{json, Value};
use std::net::SocketAddr;
use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{mpsc, Arc};
use std::time::Duration;

/// The control node's settings.
#[derive(Debug, Clone)]
pub struct ControlNodeConfig {
    /// The DDS domain.
    pub domain_id: u16,
    /// The node's namespace (`/`: the root); its topics are under it.
    pub namespace: String,
    /// Where the UDP fallback listens (`None`: DDS only).
    pub udp_listen: Option<SocketAddr>,
    /// Fly on UDP after DDS has been silent this long, s.
    pub dds_silent_after_s: f64,
}

/// Publish failures, counted and logged (a slow reader must not stop the loop).
struct Errors {
    /// Where the node's own lines go (`latency`, `publish_error`).
    log: RunLog,
    failed: u64,
}

fn put<M: Serialize>(p: &Publisher<M>, errs: &mut Errors, t_s: f64, topic: Topic, m: M) {
    if let Err(e) = p.publish(m) {
        errs.failed += 1;
        if errs.failed.is_power_of_two() {
            let data = json!({ "topic": topic.ros_name(), "error": e.to_string(), "count": errs.failed });
            errs.log.put(t_s, "publish_error", data);
        }
    }
}

/// The topics the loop's hops are published on.
struct Telemetry {
    angle: Publisher<Float32>,
    state: Publisher<StringMsg>,
    waypoints: Publisher<Point>,
    phase: Publisher<StringMsg>,
    depth: Publisher<Float32>,
    pressure: Publisher<FluidPressure>,
    sonar: Publisher<Range>,
    imu: Publisher<Imu>,
    epoch_unix_s: f64,
    /// Frames delivered in the current tick: (seq, capture on this clock, capture_to_receipt ms).
    pending: Vec<(u64, f64, Option<f64>)>,
    errs: Errors,
}

#[derive(Deserialize)]
struct Line {
    t_s: f64,
    hop: String,
    data: Value,
}

#[derive(Deserialize)]
struct CommandHop {
    status: AutopilotStatus,
}

#[derive(Deserialize)]
struct SonarHop {
    reading: SonarReading,
    accepted: bool,
}

/// Body FRD attitude relative to NED (roll, pitch, yaw applied z-y-x) as a quaternion.
pub fn quaternion(a: Euler) -> Quaternion {
    let (sr, cr) = (a.roll_rad / 2.0).sin_cos();
    let (sp, cp) = (a.pitch_rad / 2.0).sin_cos();
    let (sy, cy) = (a.yaw_rad / 2.0).sin_cos();
    Quaternion {
        w: cr * cp * cy + sr * sp * sy,
        x: sr * cp * cy - cr * sp * sy,
        y: cr * sp * cy + sr * cp * sy,
        z: cr * cp * sy - sr * sp * cy,
    }
}

impl Telemetry {
    fn new(node: &mut RosNode, epoch_unix_s: f64, log: RunLog) -> Result<Self> {
        Ok(Self {
            angle: node.publisher(topics::ANGLE)?,
            state: node.publisher(topics::STATE)?,
            waypoints: node.publisher(topics::WAYPOINTS)?,
            phase: node.publisher(topics::PHASE)?,
            depth: node.publisher(topics::DEPTH_M)?,
            pressure: node.publisher(topics::PRESSURE)?,
            sonar: node.publisher(topics::SONAR)?,
            imu: node.publisher(topics::IMU)?,
            epoch_unix_s,
            pending: Vec::new(),
            errs: Errors { log, failed: 0 },
        })
    }

    fn header(&self, t_s: f64, frame: &str) -> Header {
        Header { stamp: Time::from_secs_f64(self.epoch_unix_s + t_s), frame_id: frame.into() }
    }

    /// One run-log line of the control loop.
    fn on_line(&mut self, raw: &[u8]) {
        let Ok(l) = serde_json::from_slice::<Line>(raw) else { return };
        let t = l.t_s;
        match l.hop.as_str() {
            "observation" => {
                let seq = l.data["seq"].as_u64().unwrap_or(0);
                let cap = l.data["t_capture_s"].as_f64().unwrap_or(t);
                let c2r = l.data["stages_ms"]["capture_to_receipt"].as_f64();
                self.pending.push((seq, cap, c2r));
            }
            "guidance" => {
                let Ok(g) = serde_json::from_value::<Guidance>(l.data) else { return };
                put(&self.angle, &mut self.errs, t, topics::ANGLE, Float32 { data: g.psi_deg as f32 });
                let state = StringMsg { data: g.direction.name().into() };
                put(&self.state, &mut self.errs, t, topics::STATE, state);
                if let Some([u, v]) = g.waypoint_px {
                    put(&self.waypoints, &mut self.errs, t, topics::WAYPOINTS, Point { x: u, y: v, z: 0.0 });
                }
            }
            "telemetry" => {
                let Ok(f) = serde_json::from_value::<SensorFrame>(l.data) else { return };
                let imu = record::imu_msg(self.header(t, "base_link_frd"), &f);
                put(&self.imu, &mut self.errs, t, topics::IMU, imu);
                let m = record::pressure_msg(self.header(t, "pressure"), &f);
                put(&self.pressure, &mut self.errs, t, topics::PRESSURE, m);
            }
            "sonar" => {
                let Ok(s) = serde_json::from_value::<SonarHop>(l.data) else { return };
                if s.accepted {
                    let m = record::range_msg(self.header(t, "sonar"), s.reading.distance_mm);
                    put(&self.sonar, &mut self.errs, t, topics::SONAR, m);
                }
            }
            "command" => {
                let Ok(c) = serde_json::from_value::<CommandHop>(l.data) else { return };
                let phase = serde_json::to_value(c.status.phase).ok().and_then(|v| v.as_str().map(String::from));
                if let Some(phase) = phase {
                    put(&self.phase, &mut self.errs, t, topics::PHASE, StringMsg { data: phase });
                }
                put(&self.depth, &mut self.errs, t, topics::DEPTH_M, Float32 { data: c.status.depth_m as f32 });
                for (seq, cap, c2r) in std::mem::take(&mut self.pending) {
                    let data = json!({ "seq": seq, "capture_to_receipt_ms": c2r,
                        "frame_to_command_ms": ((t - cap) * 1e6).round() / 1e3 });
                    self.errs.log.put(t, "latency", data);
                }
            }
            _ => {}
        }
    }
}

/// The input thread: DDS samples, and UDP datagrams while DDS is silent, to the loop.
struct Input {
    sub: Subscription<StringMsg>,
    qr: Subscription<Int32>,
    diver: mpsc::Sender<DiverCommand>,
    udp: Option<UdpReceiver>,
    switch: ReceiveSwitch,
    clock: SharedClock,
    tx: mpsc::Sender<Result<Perceived, String>>,
    log: RunLog,
    /// The capture stamp of the last frame delivered (a frame that came both ways, or late, is
    /// dropped).
    last_capture_unix_s: f64,
    /// When the last frame was delivered (this clock), and whether its absence was reported.
    delivered_s: Option<f64>,
    silent: bool,
    quiet: bool,
}

/// Without a frame for this long (after the first), the observations are reported silent.
pub const OBSERVATIONS_SILENT_AFTER_S: f64 = 2.0;

impl Input {
    /// Hands a frame to the loop (`stages_ms.via`: how it came); false once the loop is gone.
    fn deliver(&mut self, s: StampedObservation, via: Transport) -> bool {
        let cap = s.header.stamp.as_secs_f64();
        if cap <= self.last_capture_unix_s {
            return true;
        }
        self.last_capture_unix_s = cap;
        let now = self.clock.now_s();
        if self.silent {
            self.silent = false;
            self.log.put(now, "observations_back", json!({ "via": via.name() }));
            if !self.quiet {
                eprintln!("\ncontrol node: observations again, on {}", via.name());
            }
        }
        self.delivered_s = Some(now);
        let mut p = s.into_perceived(self.clock.now_s(), Time::now().as_secs_f64());
        p.stages_ms["via"] = json!(via.name());
        self.tx.send(Ok(p)).is_ok()
    }

    fn switched(&mut self, to: Transport) {
        let t = self.clock.now_s();
        self.log.put(t, "transport", json!({ "to": to.name() }));
        if !self.quiet {
            eprintln!("\ncontrol node: observations now on {}", to.name());
        }
    }

    /// The diver's codes to the loop (every sample logged).
    fn read_qr(&mut self) {
        loop {
            match self.qr.take() {
                Ok(Some((m, _))) => {
                    let c = DiverCommand::from_qr_int(m.data.into());
                    self.log.put(self.clock.now_s(), "qr_info", json!({ "data": m.data, "command": c.name() }));
                    let _ = self.diver.send(c);
                }
                Ok(None) => break,
                Err(e) => {
                    self.log.put(self.clock.now_s(), "dds_error", json!(e.to_string()));
                    break;
                }
            }
        }
    }

    fn run(mut self, stop: &AtomicBool) -> RunLog {
        let mut bad = 0u64;
        while !stop.load(Ordering::Relaxed) {
            self.read_qr();
            let now = self.clock.now_s();
            if let Some(d) = self.delivered_s.filter(|d| !self.silent && now - d > OBSERVATIONS_SILENT_AFTER_S) {
                self.silent = true;
                self.log.put(now, "observations_silent", json!({ "since_s": d }));
                if !self.quiet {
                    eprintln!(
                        "\ncontrol node: no observation for {OBSERVATIONS_SILENT_AFTER_S} s, on DDS or UDP; \
                         the autopilot goes on as with a camera that shows nothing new"
                    );
                }
            }
            let mut idle = true;
            loop {
                let s = match self.sub.take() {
                    Ok(Some((m, _))) => m,
                    Ok(None) => break,
                    Err(e) => {
                        self.log.put(self.clock.now_s(), "dds_error", json!(e.to_string()));
                        break;
                    }
                };
                idle = false;
                if let Some(to) = self.switch.dds_sample(self.clock.now_s()) {
                    self.switched(to);
                }
                match StampedObservation::from_json(&s.data) {
                    Ok(o) => {
                        if !self.deliver(o, Transport::Dds) {
                            return self.log;
                        }
                    }
                    Err(e) => {
                        bad += 1;
                        if bad.is_power_of_two() {
                            let data = json!({ "via": "dds", "error": e, "count": bad });
                            self.log.put(self.clock.now_s(), "bad_observation", data);
                        }
                    }
                }
            }
            let got = match self.udp.as_mut() {
                Some(u) => u.recv(if idle { Duration::from_millis(5) } else { Duration::ZERO }),
                None => {
                    if idle {
                        std::thread::sleep(Duration::from_millis(5));
                    }
                    None
                }
            };
            let Some(got) = got else { continue };
            let t = self.clock.now_s();
            let parsed = got.and_then(|(kind, data)| {
                if kind != "line_observation" {
                    return Err(format!("type {kind:?}: only line_observation is read"));
                }
                serde_json::from_value::<StampedObservation>(data).map_err(|e| format!("not a line observation: {e}"))
            });
            match parsed {
                Ok(o) => {
                    let (take, switched) = self.switch.udp_datagram(t);
                    if let Some(to) = switched {
                        self.switched(to);
                    }
                    if take && !self.deliver(o, Transport::Udp) {
                        return self.log;
                    }
                }
                Err(e) => {
                    bad += 1;
                    if bad.is_power_of_two() {
                        self.log.put(t, "bad_observation", json!({ "via": "udp", "error": e, "count": bad }));
                    }
                }
            }
        }
        self.log
    }
}

/// Runs the control loop on the node's inputs until it ends (see `cavepi_vehicle::control_loop`);
/// the loop's result and the run log, for the caller's shutdown lines. `start` is the log's
/// first line (`hop` "start").
#[allow(clippy::too_many_arguments)]
pub fn run_control_node(
    autonomy: &mut Autonomy,
    link: &dyn Link,
    sonar: &mpsc::Receiver<SonarMsg>,
    loop_cfg: &LoopConfig,
    cfg: &ControlNodeConfig,
    clock: SharedClock,
    log_path: &Path,
    start: Value,
    interrupted: &AtomicBool,
    make_observer: MakeObserver,
) -> Result<(Result<End>, RunLog)> {
    let epoch_unix_s = Time::now().as_secs_f64() - clock.now_s();
    let observer = make_observer(epoch_unix_s)?;
    let file: SharedFile = logtap::create(log_path)?;
    let name = log_path.display().to_string();
    let side_log = || RunLog::to_writer(Box::new(TapWriter::new(file.clone(), None)), &name);
    let mut node = RosNode::in_namespace("cavepi_control", cfg.domain_id, &cfg.namespace)?;
    let sub = node.subscription::<StringMsg>(topics::LINE_OBSERVATION)?;
    let qr = node.subscription::<Int32>(topics::QR_INFO)?;
    let udp = cfg.udp_listen.map(UdpReceiver::bind).transpose()?;
    let mut telemetry = Telemetry::new(&mut node, epoch_unix_s, side_log())?;
    let tap = Box::new(move |line: &[u8]| telemetry.on_line(line));
    let mut log = RunLog::to_writer(Box::new(TapWriter::new(file.clone(), Some(tap))), &name);
    log.put(0.0, "start", start);
    log.put(
        clock.now_s(),
        "node",
        json!({ "node": "control", "domain_id": cfg.domain_id, "namespace": cfg.namespace, "epoch_unix_s": epoch_unix_s,
            "udp_listen": cfg.udp_listen.map(|a| a.to_string()), "dds_silent_after_s": cfg.dds_silent_after_s,
            "qr_info": node.full_name(topics::QR_INFO), "observations": node.full_name(topics::LINE_OBSERVATION), "type": format!("{}/{}", StringMsg::PACKAGE, StringMsg::NAME) }),
    );

    let (tx, rx) = mpsc::channel();
    let (diver_tx, diver_rx) = mpsc::channel();
    let stop = Arc::new(AtomicBool::new(false));
    let input = Input {
        sub,
        qr,
        diver: diver_tx,
        udp,
        switch: ReceiveSwitch::new(clock.now_s(), cfg.dds_silent_after_s),
        clock: clock.clone(),
        tx,
        log: side_log(),
        last_capture_unix_s: f64::NEG_INFINITY,
        delivered_s: None,
        silent: false,
        quiet: loop_cfg.quiet,
    };
    let flag = stop.clone();
    let reader = std::thread::Builder::new()
        .name("ros-in".into())
        .spawn(move || input.run(&flag))
        .context("cannot start the input thread")?;
    let (down, front) = (Latest::default(), Latest::default());
    let inputs = LoopInputs {
        observations: &rx,
        sonar,
        down: &down,
        front: &front,
        interrupted,
        diver: Some(&diver_rx),
        observer: observer.as_ref(),
    };
    let res = control_loop(autonomy, link, clock.as_ref(), &mut log, &inputs, loop_cfg);
    stop.store(true, Ordering::Relaxed);
    if let Ok(l) = reader.join() {
        l.finish()?;
    }
    Ok((res, log))
}
