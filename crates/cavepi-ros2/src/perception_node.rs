//! The perception node (the Jetson's role): a down camera through the vehicle runtime's
//! perception thread (`cavepi_vehicle::start_perception`, the same `Perception` that
//! `cavepi run` and the twin call) and every result out as ROS 2 topics.
//!
//! ```text
//!  camera thread      CameraSource -> Latest ----+--> down_camera/image_raw (each frame)
//!   (or this loop     an Image topic -> Latest --+    not republished)
//!  this loop                                     +--> Latest -> perception thread -> Perceived
//!  this loop          Perceived -> line_observation, detected_lines, closest_point, map
//!                                (+ UDP line_observation datagrams while no reader is discovered)
//! ```

use crate::fallback::{Transport, UdpSender};
use crate::msg::{Float32MultiArray, Header, Image, Point, StringMsg, Time};
use crate::observation::{self, StampedObservation, DOWN_CAMERA_FRAME};
use crate::record::MakeObserver;
use crate::topics::{self, RosNode, Topic};
use anyhow::{bail, Result};
use cavepi_autonomy::Perception;
use cavepi_vehicle::{
    start_camera, start_perception, BoxedSegmentation, CameraSource, Frame, Latest, Perceived, RunLog, SharedClock,
    WallClock,
};
use ros2_client::{Publisher, Subscription};
use serde::Serialize;
use serde_json::json;
use std::collections::VecDeque;
use std::net::SocketAddr;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{mpsc, Arc};
use std::time::Duration;

/// Frames kept to draw `map` once their observation is back.
const KEPT_FRAMES: usize = 16;

/// The perception node's settings.
#[derive(Debug, Clone)]
pub struct PerceptionNodeConfig {
    /// The DDS domain.
    pub domain_id: u16,
    /// The node's namespace (`/`: the root); its topics are under it.
    pub namespace: String,
    /// Playback rate of image files and videos, frames/s.
    pub fps: f64,
    /// Publish every camera frame on `down_camera/image_raw` (not when the frames come from a topic).
    pub publish_image_raw: bool,
    /// Where the UDP fallback's datagrams go (`None`: no fallback).
    pub udp_fallback: Option<SocketAddr>,
    /// End after this long, s.
    pub duration_s: Option<f64>,
    /// No status lines.
    pub quiet: bool,
}

/// Where the down camera's frames come from.
pub enum DownCamera {
    /// A camera, a CPF1 stream or files (`cavepi_vehicle::start_camera`).
    Source(CameraSource),
    /// A `sensor_msgs/Image` topic (rgb8 or bgr8), e.g. `cavepi sitl --ros2`'s
    /// `/sitl/down_camera/image_raw`. A frame's capture time is its stamp.
    Topic(Topic),
}

impl DownCamera {
    /// `ros2:/NAME` as a topic, anything else as `other` parses it.
    pub fn parse(src: &str, flag: &str, other: impl FnOnce(&str) -> Result<CameraSource>) -> Result<DownCamera> {
        match src.strip_prefix("ros2:") {
            Some(t) => Topic::parse(t).map(DownCamera::Topic).map_err(|e| anyhow::anyhow!("{flag} {src}: {e}")),
            None => other(src).map(DownCamera::Source),
        }
    }
}

/// Frames from an image topic into the camera's mailbox, with notes as a camera has them.
struct TopicCamera {
    sub: Subscription<Image>,
    topic: String,
    seq: u64,
    bad: u64,
    /// The node's clock at the last frame, and whether its absence was noted.
    last_s: f64,
    silent: bool,
}

impl TopicCamera {
    fn poll(&mut self, raw: &Latest, clock: &SharedClock, epoch_unix_s: f64) {
        let now = clock.now_s();
        let mut newest = None;
        loop {
            match self.sub.take() {
                Ok(Some((m, _))) => newest = Some(m),
                Ok(None) => break,
                Err(e) => {
                    raw.note(json!(format!("{}: {e}", self.topic)));
                    break;
                }
            }
        }
        let Some(m) = newest else {
            if !self.silent && now - self.last_s > cavepi_vehicle::camera::CAMERA_READ_TIMEOUT.as_secs_f64() {
                self.silent = true;
                raw.note(json!(format!(
                    "no image on {} for {:?}",
                    self.topic,
                    cavepi_vehicle::camera::CAMERA_READ_TIMEOUT
                )));
            }
            return;
        };
        match observation::image_to_rgb(&m) {
            Ok(image) => {
                if self.silent {
                    self.silent = false;
                    raw.note(json!(format!("images on {} again", self.topic)));
                }
                self.last_s = now;
                self.seq += 1;
                let stamp = m.header.stamp.as_secs_f64();
                // the capture on this node's clock (never later than now)
                let t_recv_s = (stamp - epoch_unix_s).min(now);
                let src_t_us = (stamp > 0.0).then(|| (stamp * 1e6).round() as u64);
                raw.put(Frame { seq: self.seq, image, t_recv_s, src_t_us });
            }
            Err(e) => {
                self.bad += 1;
                if self.bad.is_power_of_two() {
                    raw.note(json!(format!("{}: {e} ({} images so far)", self.topic, self.bad)));
                }
            }
        }
    }
}

/// Why the node ended.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum PerceptionEnd {
    /// The duration passed.
    Duration,
    /// Ctrl-C or a termination signal.
    Interrupted,
    /// The camera ended (files played out) or was lost for good (`gave_up`).
    CameraEnded {
        /// Why.
        why: String,
        /// A stream that could not be re-opened.
        gave_up: bool,
    },
}

/// Publishes and counts failures per topic (a slow reader must not stop the node).
struct Out<M: Serialize> {
    p: Publisher<M>,
    name: String,
    sent: u64,
    failed: u64,
}

impl<M: Serialize> Out<M> {
    fn new(node: &mut RosNode, t: topics::Topic) -> Result<Self>
    where
        M: crate::msg::RosType,
    {
        Ok(Self { p: node.publisher(t)?, name: node.full_name(t), sent: 0, failed: 0 })
    }

    fn put(&mut self, m: M, log: &mut RunLog, t_s: f64) {
        match self.p.publish(m) {
            Ok(()) => self.sent += 1,
            Err(e) => {
                self.failed += 1;
                if self.failed == 1 || self.failed.is_power_of_two() {
                    log.put(
                        t_s,
                        "publish_error",
                        json!({ "topic": self.name, "error": e.to_string(), "count": self.failed }),
                    );
                }
            }
        }
    }
}

/// Runs the node until the duration, an interrupt or the camera's end; `Err` when perception
/// failed or DDS could not start.
#[allow(clippy::too_many_arguments)]
pub fn run_perception_node(
    camera: DownCamera,
    front: Option<CameraSource>,
    perception: Perception,
    segmenter: Option<BoxedSegmentation>,
    cfg: &PerceptionNodeConfig,
    log: &mut RunLog,
    interrupted: &AtomicBool,
    make_observer: MakeObserver,
) -> Result<PerceptionEnd> {
    let clock: SharedClock = Arc::new(WallClock::start());
    let epoch_unix_s = Time::now().as_secs_f64();
    let observer = make_observer(epoch_unix_s)?;
    let stamp =
        |t_s: f64| Header { stamp: Time::from_secs_f64(epoch_unix_s + t_s), frame_id: DOWN_CAMERA_FRAME.into() };
    let mut node = RosNode::in_namespace("cavepi_perception", cfg.domain_id, &cfg.namespace)?;
    // frames that came from a topic are not published again
    let publish_image_raw = cfg.publish_image_raw && matches!(camera, DownCamera::Source(_));
    let mut image_raw = match publish_image_raw {
        true => Some(Out::<Image>::new(&mut node, topics::DOWN_IMAGE)?),
        false => None,
    };
    let mut front_raw = match front.is_some() {
        true => Some(Out::<Image>::new(&mut node, topics::FRONT_IMAGE)?),
        false => None,
    };
    let mut map = Out::<Image>::new(&mut node, topics::MAP)?;
    let mut lines = Out::<Float32MultiArray>::new(&mut node, topics::DETECTED_LINES)?;
    let mut closest = Out::<Point>::new(&mut node, topics::CLOSEST_POINT)?;
    let mut observations = Out::<StringMsg>::new(&mut node, topics::LINE_OBSERVATION)?;
    let udp = cfg.udp_fallback.map(UdpSender::new).transpose()?;
    log.put(
        clock.now_s(),
        "node",
        json!({ "node": "perception", "domain_id": cfg.domain_id, "namespace": cfg.namespace, "epoch_unix_s": epoch_unix_s,
            "udp_fallback": cfg.udp_fallback.map(|a| a.to_string()) }),
    );

    let stop = Arc::new(AtomicBool::new(false));
    let _stop_on_exit = StopOnDrop(stop.clone());
    let raw = Arc::new(Latest::default());
    let mut from_topic = None;
    match camera {
        DownCamera::Source(src) => start_camera(src, raw.clone(), clock.clone(), cfg.fps, stop.clone(), "down")?,
        DownCamera::Topic(t) => {
            let sub = node.subscription_absolute::<Image>(t)?;
            let topic = t.ros_name();
            from_topic = Some(TopicCamera { sub, topic, seq: 0, bad: 0, last_s: clock.now_s(), silent: false });
        }
    }
    let front_latest = Arc::new(Latest::default());
    if let Some(f) = front {
        start_camera(f, front_latest.clone(), clock.clone(), cfg.fps, stop.clone(), "front")?;
    }
    let mut front_seq = 0u64;
    let to_perception = Arc::new(Latest::default());
    let (tx, rx) = mpsc::channel();
    let front_observer = observer.clone();
    start_perception(to_perception.clone(), perception, segmenter, clock.clone(), tx, stop.clone(), observer)?;

    let mut kept: VecDeque<Frame> = VecDeque::with_capacity(KEPT_FRAMES);
    let (mut last_seq, mut camera_ended) = (0u64, false);
    let mut transport = Transport::Dds;
    let mut last_status_s = 0.0;
    let mut udp_sent = 0u64;
    loop {
        let t = clock.now_s();
        if interrupted.load(Ordering::Relaxed) {
            return Ok(PerceptionEnd::Interrupted);
        }
        if cfg.duration_s.is_some_and(|d| t >= d) {
            return Ok(PerceptionEnd::Duration);
        }
        for (cam, name) in [(&raw, "down"), (&front_latest, "front")] {
            for n in cam.take_notes() {
                if !cfg.quiet {
                    eprintln!("perception node: {name} camera: {n}");
                }
                log.put(t, "camera_event", json!({ "camera": name, "note": n }));
            }
        }
        if let Some(out) = front_raw.as_mut() {
            if let Some(f) = front_latest.take_newer(front_seq, Duration::ZERO) {
                front_seq = f.seq;
                let header =
                    Header { stamp: Time::from_secs_f64(epoch_unix_s + f.t_recv_s), frame_id: "front_camera".into() };
                out.put(observation::rgb_image(header, &f.image), log, t);
                if let Some(o) = &front_observer {
                    o.lock().unwrap_or_else(|p| p.into_inner()).front_frame(f.t_recv_s, &f.image);
                }
            }
        }
        if let Some(c) = from_topic.as_mut() {
            c.poll(&raw, &clock, epoch_unix_s);
        }
        let wait = Duration::from_millis(if from_topic.is_some() { 2 } else { 10 });
        if let Some(f) = raw.take_newer(last_seq, wait) {
            last_seq = f.seq;
            if let Some(out) = image_raw.as_mut() {
                out.put(observation::rgb_image(stamp(f.t_recv_s), &f.image), log, t);
            }
            if kept.len() == KEPT_FRAMES {
                kept.pop_front();
            }
            kept.push_back(f.clone());
            to_perception.put(f);
        } else if let Some(why) = raw.ended() {
            if !camera_ended {
                camera_ended = true;
                log.put(t, "camera_end", json!(why));
                to_perception.end(why);
            }
        }
        loop {
            let p = match rx.try_recv() {
                Ok(Ok(p)) => p,
                Ok(Err(e)) => bail!("perception failed: {e}"),
                Err(mpsc::TryRecvError::Empty) => break,
                Err(mpsc::TryRecvError::Disconnected) => {
                    let why = raw.ended().unwrap_or_else(|| "the perception thread ended".into());
                    return Ok(PerceptionEnd::CameraEnded { why, gave_up: raw.gave_up() });
                }
            };
            let s = StampedObservation::from_perceived(&p, epoch_unix_s);
            let header = s.header.clone();
            observations.put(StringMsg { data: s.to_json() }, log, t);
            lines.put(observation::detected_lines(&p.obs), log, t);
            if let Some(c) = observation::closest_point(&p.obs) {
                closest.put(c, log, t);
            }
            if let Some(f) = kept.iter().find(|f| f.seq == p.seq) {
                map.put(observation::map_overlay(header, &f.image, &p.obs), log, t);
            }
            if let Some(u) = &udp {
                let readers = node.subscribers(topics::LINE_OBSERVATION);
                let now = if readers == 0 { Transport::Udp } else { Transport::Dds };
                if now != transport {
                    transport = now;
                    log.put(t, "transport", json!({ "to": now.name(), "readers": readers }));
                    if !cfg.quiet {
                        eprintln!("perception node: {} line_observation readers: sending on {}", readers, now.name());
                    }
                }
                if now == Transport::Udp {
                    match u.send("line_observation", serde_json::to_value(&s)?) {
                        Ok(()) => udp_sent += 1,
                        Err(e) => log.put(t, "udp_error", json!(format!("{e:#}"))),
                    }
                }
            }
            log_observation(log, t, &p);
        }
        if !cfg.quiet && t - last_status_s >= 5.0 {
            last_status_s = t;
            eprintln!(
                "perception node t {t:6.1} s | frames {} | observations {} | readers {} | {} (udp {udp_sent})",
                last_seq,
                observations.sent,
                node.subscribers(topics::LINE_OBSERVATION),
                transport.name()
            );
        }
    }
}

fn log_observation(log: &mut RunLog, t: f64, p: &Perceived) {
    log.put(
        t,
        "observation_out",
        json!({ "seq": p.seq, "t_capture_s": p.obs.t_capture_s, "t_s": p.obs.t_s,
            "contours": p.obs.contours.len(), "regions": p.obs.regions.len(), "stages_ms": p.stages_ms }),
    );
}

/// Stops the node's threads when the loop returns, however it returns.
struct StopOnDrop(Arc<AtomicBool>);

impl Drop for StopOnDrop {
    fn drop(&mut self) {
        self.0.store(true, Ordering::Relaxed);
    }
}
