//! Dive records: what a run saw, decided and did, as a rosbag2 directory (`metadata.yaml` and
//! one MCAP file, profile `ros2`, CDR messages with their `ros2msg` schemas), the layout
//! `ros2 bag record -s mcap` writes. `ros2 bag`, rosbags' `AnyReader`, the `mcap` Python
//! package with `mcap-ros2-support`, and Foxglove open it (docs/record.md).
//!
//! A [`DiveRecord`] takes the autonomy's own values ([`SensorFrame`], [`Decision`](cavepi_autonomy::Decision),
//! [`LineObservation`], camera frames) at the time the host saw them and writes them on a
//! thread of its own at the lowest priority: the caller's loop pays for copies and the CDR of
//! the small messages; the JPEG or PNG encoding, the JSON texts and the file happen beside it.
//! A frame's messages and a tick's messages go as one job, kept or (in a lossy record, when the
//! writer falls behind) dropped together. Messages are written in the order they are given,
//! so the same run gives the same file, byte for byte. A [`LiveView`] serves the same
//! messages over the Foxglove WebSocket protocol; [`read_dive`] reads a record back for a
//! replay.
//!
//! Time: `log_time` and every header stamp are `epoch_unix_s + t_s` (the host's clock, s):
//! the twin records with epoch 0 (its clock is the mission's), a vehicle with the UNIX time at
//! which its clock read 0.

use crate::control_node::quaternion;
use crate::msg::{Float32, FluidPressure, Header, Imu, Point, Range, RosType, StringMsg, Time, Vector3};
use anyhow::{anyhow, Context, Result};
use cavepi_autonomy::{Event, StepObserver, Tick};
use cavepi_core::frames::Euler;
use cavepi_core::messages::{DiverCommand, LineObservation, RgbImage, SensorFrame};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::sync::mpsc::{sync_channel, Receiver, SyncSender, TrySendError};
use std::sync::Arc;
use std::thread::JoinHandle;

/// The MCAP file's name inside the record's directory.
pub const MCAP_FILE: &str = "dive_0.mcap";

/// Ping2 beam width, rad (25 deg, Blue Robotics' datasheet).
pub const PING2_FOV_RAD: f32 = 0.436;
/// Ping2's shortest range, m (datasheet).
pub const PING2_MIN_M: f32 = 0.3;
/// Ping2's longest range, m (datasheet).
pub const PING2_MAX_M: f32 = 100.0;

/// JPEG quality of the recorded camera frames and overlays (0-100).
pub const JPEG_QUALITY: u8 = 80;

/// What part of a run writes a topic: a host advertises the topics of the parts it has.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Source {
    /// Each down-camera frame (the perception's, or the twin's as it renders them).
    Camera,
    /// Each front-camera frame, where the host has a front camera.
    FrontCamera,
    /// What the perception made of each frame.
    Frames,
    /// Each control tick (the autonomy).
    Ticks,
    /// The twin's ground truth.
    Truth,
}

/// One topic of the record.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Topic {
    /// The topic name.
    pub name: &'static str,
    /// `pkg/msg/Name`.
    pub msg_type: &'static str,
    /// What is on it.
    pub about: &'static str,
    /// What writes it.
    pub source: Source,
}

/// The record's topics.
pub const TOPICS: &[Topic] = &[
    Topic { name: "/down_camera/image_raw/compressed", msg_type: "sensor_msgs/msg/CompressedImage", about: "every processed down-camera frame, JPEG (or PNG)", source: Source::Camera },
    Topic { name: "/front_camera/image_raw/compressed", msg_type: "sensor_msgs/msg/CompressedImage", about: "every front-camera frame received (the camera the diver shows QR codes to), JPEG (or PNG)", source: Source::FrontCamera },
    Topic { name: "/map/markers", msg_type: "visualization_msgs/msg/ImageMarker", about: "the overlay of each frame: the mask's samples (POINTS, green, id 0) and the fitted segments (LINE_LIST, yellow, id 1), px", source: Source::Frames },
    Topic { name: "/line_observation", msg_type: "std_msgs/msg/String", about: "the whole line observation of the frame, JSON", source: Source::Frames },
    Topic { name: "/angle", msg_type: "std_msgs/msg/Float32", about: "the planner's heading error psi, deg, per delivered observation", source: Source::Ticks },
    Topic { name: "/state", msg_type: "std_msgs/msg/String", about: "straight / turn / lost, per delivered observation", source: Source::Ticks },
    Topic { name: "/waypoints", msg_type: "geometry_msgs/msg/Point", about: "the planner's waypoint, px (x = u, y = v)", source: Source::Ticks },
    Topic { name: "/imu", msg_type: "sensor_msgs/msg/Imu", about: "attitude (body FRD to NED) and rates, every control tick", source: Source::Ticks },
    Topic { name: "/pressure", msg_type: "sensor_msgs/msg/FluidPressure", about: "absolute pressure, Pa, every control tick", source: Source::Ticks },
    Topic { name: "/sonar", msg_type: "sensor_msgs/msg/Range", about: "each new Ping2 reading, m", source: Source::Ticks },
    Topic { name: "/depth_m", msg_type: "std_msgs/msg/Float32", about: "the autopilot's depth, m, every control tick", source: Source::Ticks },
    Topic { name: "/phase", msg_type: "std_msgs/msg/String", about: "the autopilot's phase, every control tick", source: Source::Ticks },
    Topic { name: "/command", msg_type: "std_msgs/msg/String", about: "the command sent to the flight controller, JSON, every control tick", source: Source::Ticks },
    Topic { name: "/autonomy/inputs", msg_type: "std_msgs/msg/String", about: "what each control tick gave the autonomy besides the observations (delivered frames, sensor frame, diver), JSON", source: Source::Ticks },
    Topic { name: "/autonomy/decision", msg_type: "std_msgs/msg/String", about: "what each control tick decided (guidance steps, command, autopilot status, events), JSON", source: Source::Ticks },
    Topic { name: "/events", msg_type: "std_msgs/msg/String", about: "what the safety layer reported (rejected readings, safe stops), JSON", source: Source::Ticks },
    Topic { name: "/truth", msg_type: "std_msgs/msg/String", about: "the twin's ground truth, JSON (twin only)", source: Source::Truth },
    Topic { name: "/truth/camera_ned_m", msg_type: "geometry_msgs/msg/PointStamped", about: "the down camera's true position, NED, m (twin only)", source: Source::Truth },
    Topic { name: "/truth/camera_path", msg_type: "nav_msgs/msg/Path", about: "the down camera's true track so far, a pose every 0.1 m, ENU (frame `map`, REP 103), m, once a second (twin only)", source: Source::Truth },
    Topic { name: "/map/caveline", msg_type: "nav_msgs/msg/Path", about: "the guide line as laid in the world, ENU (frame `map`), m, every 5 s (twin only)", source: Source::Truth },
    Topic { name: "/truth/faults", msg_type: "std_msgs/msg/String", about: "each injected fault as it starts and ends, JSON (twin only)", source: Source::Truth },
    Topic { name: "/truth/tracking_error_cm", msg_type: "std_msgs/msg/Float32", about: "the true signed distance from the camera to the line, cm (twin only)", source: Source::Truth },
];

/// `sensor_msgs/CompressedImage`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct CompressedImage {
    /// Capture time and camera frame.
    pub header: Header,
    /// `jpeg` or `png`.
    pub format: String,
    /// The encoded image.
    #[serde(with = "crate::msg::bytes")]
    pub data: Vec<u8>,
}

/// `geometry_msgs/PointStamped`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct PointStamped {
    /// Time and frame of the point.
    pub header: Header,
    /// The point.
    pub point: Point,
}

/// `geometry_msgs/Pose`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Pose {
    /// Position, m.
    pub position: Point,
    /// Orientation.
    pub orientation: crate::msg::Quaternion,
}

/// `geometry_msgs/PoseStamped`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct PoseStamped {
    /// Time and frame of the pose.
    pub header: Header,
    /// The pose.
    pub pose: Pose,
}

/// `nav_msgs/Path`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct NavPath {
    /// Time and frame of the path.
    pub header: Header,
    /// Its poses, in order.
    pub poses: Vec<PoseStamped>,
}

/// Points NED (n, e, d), m, as a path in the ENU frame `map` (x east, y north, z up; REP 103),
/// each pose unrotated, stamped with the path's header.
pub fn enu_path(header: Header, points_ned_m: &[[f64; 3]]) -> NavPath {
    let poses = points_ned_m
        .iter()
        .map(|&[n, e, d]| PoseStamped {
            header: header.clone(),
            pose: Pose {
                position: Point { x: e, y: n, z: -d },
                orientation: crate::msg::Quaternion { x: 0.0, y: 0.0, z: 0.0, w: 1.0 },
            },
        })
        .collect();
    NavPath { header, poses }
}

/// `std_msgs/ColorRGBA`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct ColorRgba {
    /// Red, 0-1.
    pub r: f32,
    /// Green, 0-1.
    pub g: f32,
    /// Blue, 0-1.
    pub b: f32,
    /// Opacity, 0-1.
    pub a: f32,
}

/// `builtin_interfaces/Duration`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct Duration {
    /// Seconds.
    pub sec: i32,
    /// Nanoseconds, 0..1e9.
    pub nanosec: u32,
}

/// `visualization_msgs/ImageMarker`: a shape drawn over a camera image (Foxglove's image
/// panel and rqt's image view show it over the frame with the same stamp).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct ImageMarker {
    /// The image's stamp and frame.
    pub header: Header,
    /// Namespace of `id`.
    pub ns: String,
    /// A marker replaces the last one with its namespace and id.
    pub id: i32,
    /// [`ImageMarker::LINE_LIST`], [`ImageMarker::POINTS`], ...
    #[serde(rename = "type")]
    pub kind: i32,
    /// 0: add or replace.
    pub action: i32,
    /// Centre of a circle, px.
    pub position: Point,
    /// Line width or point size, px.
    pub scale: f32,
    /// Colour of the lines or points.
    pub outline_color: ColorRgba,
    /// 1: fill a circle or polygon.
    pub filled: u8,
    /// Fill colour.
    pub fill_color: ColorRgba,
    /// How long it is shown (0: until replaced).
    pub lifetime: Duration,
    /// Points, px (x = u, y = v).
    pub points: Vec<Point>,
    /// Per-point colours (empty: `outline_color`).
    pub outline_colors: Vec<ColorRgba>,
}

impl ImageMarker {
    /// Pairs of points, each a segment.
    pub const LINE_LIST: i32 = 2;
    /// Points.
    pub const POINTS: i32 = 4;
}

/// The overlay of a frame's observation: the mask's samples (POINTS, green, id 0) and the
/// fitted segments (LINE_LIST, yellow, id 1), the two views `map` draws into the image.
pub fn overlay_markers(header: Header, obs: &LineObservation) -> [ImageMarker; 2] {
    [overlay_marker(header.clone(), obs, 0), overlay_marker(header, obs, 1)]
}

/// Marker `id` of [`overlay_markers`] (0: the mask's samples, else the segments).
pub fn overlay_marker(header: Header, obs: &LineObservation, id: i32) -> ImageMarker {
    let p = |x: f64, y: f64| Point { x, y, z: 0.0 };
    let (kind, scale, (r, g, b), points) = if id == 0 {
        let samples = obs.mask_samples_px.iter().map(|q| p(q[0] as f64, q[1] as f64)).collect();
        (ImageMarker::POINTS, 4.0, (0.0, 0.8, 0.0), samples)
    } else {
        let segments =
            obs.contours.iter().filter_map(|c| c.segment).flat_map(|s| [p(s.x1, s.y1), p(s.x2, s.y2)]).collect();
        (ImageMarker::LINE_LIST, 2.0, (1.0, 1.0, 0.0), segments)
    };
    ImageMarker {
        header,
        ns: "line".into(),
        id,
        kind,
        scale,
        outline_color: ColorRgba { r, g, b, a: 1.0 },
        points,
        ..Default::default()
    }
}

impl RosType for ImageMarker {
    const PACKAGE: &'static str = "visualization_msgs";
    const NAME: &'static str = "ImageMarker";
}
impl RosType for CompressedImage {
    const PACKAGE: &'static str = "sensor_msgs";
    const NAME: &'static str = "CompressedImage";
}
impl RosType for PointStamped {
    const PACKAGE: &'static str = "geometry_msgs";
    const NAME: &'static str = "PointStamped";
}
impl RosType for PoseStamped {
    const PACKAGE: &'static str = "geometry_msgs";
    const NAME: &'static str = "PoseStamped";
}
impl RosType for NavPath {
    const PACKAGE: &'static str = "nav_msgs";
    const NAME: &'static str = "Path";
}

/// A message type's `ros2msg` schema: its definition and, after it, each type it uses
/// (`MSG: pkg/Name` blocks), as `ros2 bag` writes them.
pub trait Schema: RosType + Serialize {
    /// The definition of the type itself.
    const DEFINITION: &'static str;
    /// The types it uses, nested ones included: (`pkg/Name`, definition).
    const USES: &'static [(&'static str, &'static str)];

    /// The full schema text.
    fn schema() -> String {
        let mut s = Self::DEFINITION.to_string();
        for (name, def) in Self::USES {
            s.push_str(&"=".repeat(80));
            s.push_str("\nMSG: ");
            s.push_str(name);
            s.push('\n');
            s.push_str(def);
        }
        s
    }

    /// `pkg/msg/Name`.
    fn type_name() -> String {
        format!("{}/msg/{}", Self::PACKAGE, Self::NAME)
    }
}

const TIME: (&str, &str) = ("builtin_interfaces/Time", "int32 sec\nuint32 nanosec\n");
const HEADER: (&str, &str) = ("std_msgs/Header", "builtin_interfaces/Time stamp\nstring frame_id\n");
const POINT: (&str, &str) = ("geometry_msgs/Point", "float64 x\nfloat64 y\nfloat64 z\n");
const QUATERNION: (&str, &str) = ("geometry_msgs/Quaternion", "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n");
const VECTOR3: (&str, &str) = ("geometry_msgs/Vector3", "float64 x\nfloat64 y\nfloat64 z\n");

impl Schema for StringMsg {
    const DEFINITION: &'static str = "string data\n";
    const USES: &'static [(&'static str, &'static str)] = &[];
}
impl Schema for Float32 {
    const DEFINITION: &'static str = "float32 data\n";
    const USES: &'static [(&'static str, &'static str)] = &[];
}
impl Schema for Point {
    const DEFINITION: &'static str = POINT.1;
    const USES: &'static [(&'static str, &'static str)] = &[];
}
impl Schema for PointStamped {
    const DEFINITION: &'static str = "std_msgs/Header header\ngeometry_msgs/Point point\n";
    const USES: &'static [(&'static str, &'static str)] = &[HEADER, TIME, POINT];
}
const POSE_STAMPED: (&str, &str) = ("geometry_msgs/PoseStamped", "std_msgs/Header header\ngeometry_msgs/Pose pose\n");
const POSE: (&str, &str) =
    ("geometry_msgs/Pose", "geometry_msgs/Point position\ngeometry_msgs/Quaternion orientation\n");
impl Schema for PoseStamped {
    const DEFINITION: &'static str = POSE_STAMPED.1;
    const USES: &'static [(&'static str, &'static str)] = &[HEADER, TIME, POSE, POINT, QUATERNION];
}
impl Schema for NavPath {
    const DEFINITION: &'static str = "std_msgs/Header header\ngeometry_msgs/PoseStamped[] poses\n";
    const USES: &'static [(&'static str, &'static str)] = &[HEADER, TIME, POSE_STAMPED, POSE, POINT, QUATERNION];
}
impl Schema for CompressedImage {
    const DEFINITION: &'static str = "std_msgs/Header header\nstring format\nuint8[] data\n";
    const USES: &'static [(&'static str, &'static str)] = &[HEADER, TIME];
}
impl Schema for ImageMarker {
    const DEFINITION: &'static str =
        "int32 CIRCLE=0\nint32 LINE_STRIP=1\nint32 LINE_LIST=2\nint32 POLYGON=3\nint32 POINTS=4\n\
        int32 ADD=0\nint32 REMOVE=1\n\
        std_msgs/Header header\nstring ns\nint32 id\nint32 type\nint32 action\ngeometry_msgs/Point position\n\
        float32 scale\nstd_msgs/ColorRGBA outline_color\nuint8 filled\nstd_msgs/ColorRGBA fill_color\n\
        builtin_interfaces/Duration lifetime\ngeometry_msgs/Point[] points\nstd_msgs/ColorRGBA[] outline_colors\n";
    const USES: &'static [(&'static str, &'static str)] = &[
        HEADER,
        TIME,
        POINT,
        ("std_msgs/ColorRGBA", "float32 r\nfloat32 g\nfloat32 b\nfloat32 a\n"),
        ("builtin_interfaces/Duration", "int32 sec\nuint32 nanosec\n"),
    ];
}
impl Schema for Imu {
    const DEFINITION: &'static str = "std_msgs/Header header\n\
        geometry_msgs/Quaternion orientation\nfloat64[9] orientation_covariance\n\
        geometry_msgs/Vector3 angular_velocity\nfloat64[9] angular_velocity_covariance\n\
        geometry_msgs/Vector3 linear_acceleration\nfloat64[9] linear_acceleration_covariance\n";
    const USES: &'static [(&'static str, &'static str)] = &[HEADER, TIME, QUATERNION, VECTOR3];
}
impl Schema for FluidPressure {
    const DEFINITION: &'static str = "std_msgs/Header header\nfloat64 fluid_pressure\nfloat64 variance\n";
    const USES: &'static [(&'static str, &'static str)] = &[HEADER, TIME];
}
impl Schema for Range {
    const DEFINITION: &'static str = "uint8 ULTRASOUND=0\nuint8 INFRARED=1\nstd_msgs/Header header\n\
        uint8 radiation_type\nfloat32 field_of_view\nfloat32 min_range\nfloat32 max_range\nfloat32 range\n";
    const USES: &'static [(&'static str, &'static str)] = &[HEADER, TIME];
}

/// The `ros2msg` schema of a type the record uses, by `pkg/msg/Name`.
pub fn schema_of(msg_type: &str) -> Option<String> {
    fn is<M: Schema>(msg_type: &str) -> Option<String> {
        (M::type_name() == msg_type).then(M::schema)
    }
    is::<StringMsg>(msg_type)
        .or_else(|| is::<Float32>(msg_type))
        .or_else(|| is::<Point>(msg_type))
        .or_else(|| is::<PointStamped>(msg_type))
        .or_else(|| is::<PoseStamped>(msg_type))
        .or_else(|| is::<NavPath>(msg_type))
        .or_else(|| is::<CompressedImage>(msg_type))
        .or_else(|| is::<ImageMarker>(msg_type))
        .or_else(|| is::<Imu>(msg_type))
        .or_else(|| is::<FluidPressure>(msg_type))
        .or_else(|| is::<Range>(msg_type))
}

/// A message as CDR with the little-endian encapsulation header (`00 01 00 00`), as a rosbag2
/// stores it.
pub fn cdr<M: Serialize>(msg: &M) -> Result<Vec<u8>> {
    let mut out = vec![0u8, 1, 0, 0];
    out.extend(cdr_encoding::to_vec::<M, byteorder::LittleEndian>(msg).map_err(|e| anyhow!("CDR: {e}"))?);
    Ok(out)
}

/// The IMU sample of a sensor frame as `sensor_msgs/Imu` (no acceleration: its covariance's
/// first element is -1).
pub fn imu_msg(header: Header, f: &SensorFrame) -> Imu {
    let [p, q, r] = f.imu.rates_body_rps;
    let mut imu = Imu {
        header,
        orientation: quaternion(f.imu.attitude),
        angular_velocity: Vector3 { x: p, y: q, z: r },
        ..Default::default()
    };
    imu.linear_acceleration_covariance[0] = -1.0;
    imu
}

/// The pressure sample of a sensor frame as `sensor_msgs/FluidPressure`, Pa.
pub fn pressure_msg(header: Header, f: &SensorFrame) -> FluidPressure {
    FluidPressure { header, fluid_pressure: f.pressure.press_abs_hpa * 100.0, variance: 0.0 }
}

/// A Ping2 distance as `sensor_msgs/Range`, m.
pub fn range_msg(header: Header, distance_mm: u32) -> Range {
    Range {
        header,
        radiation_type: Range::ULTRASOUND,
        field_of_view: PING2_FOV_RAD,
        min_range: PING2_MIN_M,
        max_range: PING2_MAX_M,
        range: distance_mm as f32 / 1000.0,
    }
}

/// An observation as a tick received it (`/autonomy/inputs`): which frame, when it was
/// delivered, and what the vehicle knew at its capture.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct DeliveredEntry {
    /// The frame's capture (the `/down_camera` message's stamp), s.
    pub t_capture_s: f64,
    /// Its delivery to the planner, s.
    pub t_s: f64,
    /// The attitude at capture, if the host had one.
    pub attitude_at_capture: Option<Euler>,
    /// The bottom range at capture, m, if the host had one.
    pub bottom_range_m: Option<f64>,
}

/// Everything one control tick gave the autonomy except the observations themselves
/// (`/autonomy/inputs`, JSON): with the frames, what a replay needs to step it again.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TickInputs {
    /// The tick, s.
    pub t_s: f64,
    /// The observations delivered, in order.
    pub delivered: Vec<DeliveredEntry>,
    /// The sensor frame, if any.
    pub sensors: Option<SensorFrame>,
    /// The diver's command.
    pub diver: DiverCommand,
}

/// How camera frames are stored.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FrameFormat {
    /// JPEG, quality [`JPEG_QUALITY`]: small; a replay's perception sees the JPEG's losses.
    #[default]
    Jpeg,
    /// PNG: lossless, about 10x larger; a replay sees exactly the frames the run saw.
    Png,
}

impl FrameFormat {
    /// `jpeg` or `png` (`sensor_msgs/CompressedImage.format`).
    pub fn as_str(self) -> &'static str {
        match self {
            FrameFormat::Jpeg => "jpeg",
            FrameFormat::Png => "png",
        }
    }
}

impl std::str::FromStr for FrameFormat {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "jpeg" => Ok(FrameFormat::Jpeg),
            "png" => Ok(FrameFormat::Png),
            other => Err(format!("{other:?}: expected `jpeg` or `png`")),
        }
    }
}

/// What the record says about the run that wrote it (the MCAP metadata record
/// [`METADATA_NAME`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RecordMeta {
    /// `sim` or `run`.
    pub host: String,
    /// The run's effective configuration (`cavepi config`'s keys, as JSON).
    pub config: serde_json::Value,
    /// The perception's description.
    pub perception: String,
    /// How the frames are stored.
    pub frames: FrameFormat,
}

/// The name of the record's metadata record.
pub const METADATA_NAME: &str = "cavepi";

/// One topic of the record: its MCAP channel and how many messages it has.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TopicCount {
    /// The topic.
    pub topic: String,
    /// `pkg/msg/Name`.
    pub msg_type: String,
    /// Messages written.
    pub messages: u64,
}

/// What a finished record holds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RecordStats {
    /// The record's directory.
    pub dir: PathBuf,
    /// Bytes of the MCAP file.
    pub bytes: u64,
    /// Every topic, in the order it was first written.
    pub topics: Vec<TopicCount>,
    /// First and last log time, ns.
    pub start_ns: u64,
    /// Last log time, ns.
    pub end_ns: u64,
    /// Frames and ticks dropped because the writer fell behind (a lossy record only).
    pub dropped: u64,
}

enum Job {
    Channel {
        topic: String,
        msg_type: String,
        schema: String,
    },
    Message {
        channel: usize,
        log_ns: u64,
        data: Vec<u8>,
    },
    Image {
        channel: usize,
        log_ns: u64,
        header: Header,
        image: RgbImage,
    },
    Later {
        channel: usize,
        log_ns: u64,
        encode: Box<dyn FnOnce() -> Result<Vec<u8>> + Send>,
    },
    /// The messages of one frame or one tick, kept or dropped together.
    Batch(Vec<Job>),
}

/// The live view: the record's channels served over the Foxglove WebSocket protocol
/// (subprotocol `foxglove.sdk.v1`, the `foxglove` crate's server), the same CDR messages with
/// the same `ros2msg` schemas as the MCAP file, each as it is written. The topics of the
/// host's [`Source`]s are advertised from the start, so a client can subscribe before the
/// first message (and a host can wait for that, [`LiveView::wait_for_subscriber`]).
pub struct LiveView {
    ctx: Arc<foxglove::Context>,
    server: foxglove::WebSocketServerHandle,
    url: String,
    advertised: BTreeMap<&'static str, Arc<foxglove::RawChannel>>,
}

impl LiveView {
    /// Serves on `addr` (`HOST:PORT`; port 0 picks a free one), advertising every topic of
    /// `sources`. Nothing is sent before a client subscribes.
    pub fn start(addr: &str, sources: &[Source]) -> Result<Self> {
        let (host, port) = addr
            .rsplit_once(':')
            .and_then(|(h, p)| Some((h.trim_start_matches('[').trim_end_matches(']'), p.parse::<u16>().ok()?)))
            .filter(|(h, _)| !h.is_empty())
            .ok_or_else(|| anyhow!("--foxglove {addr:?}: expected HOST:PORT, e.g. 127.0.0.1:8765"))?;
        let ctx = foxglove::Context::new();
        let server = foxglove::WebSocketServer::new()
            .name("cavepi")
            .bind(host, port)
            .context(&ctx)
            .start_blocking()
            .map_err(|e| anyhow!("--foxglove {addr}: cannot serve: {e}"))?;
        let url = format!("ws://{host}:{}", server.port());
        let mut live = Self { ctx, server, url, advertised: BTreeMap::new() };
        for t in TOPICS.iter().filter(|t| sources.contains(&t.source)) {
            let schema = schema_of(t.msg_type).ok_or_else(|| anyhow!("{}: no schema for {}", t.name, t.msg_type))?;
            let ch = live.build(t.name, t.msg_type, &schema)?;
            live.advertised.insert(t.name, ch);
        }
        Ok(live)
    }

    /// `ws://HOST:PORT`, the address a client opens.
    pub fn url(&self) -> &str {
        &self.url
    }

    /// Waits up to `timeout` for a client to subscribe to one of the advertised topics;
    /// whether one did.
    pub fn wait_for_subscriber(&self, timeout: std::time::Duration) -> bool {
        let t0 = std::time::Instant::now();
        while !self.advertised.values().any(|c| c.has_sinks()) {
            if t0.elapsed() >= timeout {
                return false;
            }
            std::thread::sleep(std::time::Duration::from_millis(20));
        }
        true
    }

    /// The channel of `topic`: the advertised one, or a new one for a topic outside the
    /// host's sources.
    fn channel(&self, topic: &str, msg_type: &str, schema: &str) -> Result<Arc<foxglove::RawChannel>> {
        match self.advertised.get(topic) {
            Some(ch) if ch.schema().is_some_and(|s| s.name == msg_type) => Ok(ch.clone()),
            _ => self.build(topic, msg_type, schema),
        }
    }

    fn build(&self, topic: &str, msg_type: &str, schema: &str) -> Result<Arc<foxglove::RawChannel>> {
        foxglove::ChannelBuilder::new(topic)
            .context(&self.ctx)
            .message_encoding("cdr")
            .schema(foxglove::Schema::new(msg_type, "ros2msg", schema.as_bytes().to_vec()))
            .build_raw()
            .map_err(|e| anyhow!("live view channel {topic}: {e}"))
    }
}

/// Where a record's messages go: a rosbag2 directory, a live view, or both.
#[derive(Default)]
pub struct Outputs {
    /// The rosbag2 directory (metadata.yaml and the MCAP file).
    pub dir: Option<PathBuf>,
    /// The live view.
    pub live: Option<LiveView>,
    /// When the writer falls [`QUEUE_LEN`] frames and ticks behind, drop (and count) whole
    /// frames and ticks instead of waiting: a vehicle's loop must never wait for its record. Off, the host
    /// waits, and the record holds every message (the twin: the same file every time).
    pub lossy: bool,
}

/// How a node makes its record once it knows its clock: called with the UNIX time at which
/// the node's clock reads 0; `None`: no record.
pub type MakeObserver<'a> = Box<dyn FnOnce(f64) -> Result<Option<cavepi_vehicle::SharedObserver>> + 'a>;

/// Frames and ticks the writer may fall behind by (at 20 Hz ticks and 3.6 Hz frames, about
/// 10 s and 40 frames).
pub const QUEUE_LEN: usize = 256;

/// A fault the twin injects, as its record shows it.
#[derive(Debug, Clone, PartialEq)]
pub struct InjectedFault {
    /// The fault as configured (its `[[faults]]` table), JSON.
    pub spec: serde_json::Value,
    /// When it starts, s of twin time.
    pub from_s: f64,
    /// When it ends (`None`: at the end of the run).
    pub to_s: Option<f64>,
}

/// The front camera's frame id.
pub const FRONT_CAMERA_FRAME: &str = "front_camera";

/// The camera's true track keeps a point every this far, m.
const TRACK_STEP_M: f64 = 0.1;
/// The track is sent this often, s.
const TRACK_EVERY_S: f64 = 1.0;
/// The guide line is sent this often (for a live view that connects late), s.
const CAVELINE_EVERY_S: f64 = 5.0;

/// A dive record being written (see the module docs).
pub struct DiveRecord {
    tx: Option<SyncSender<Job>>,
    worker: Option<JoinHandle<Result<Option<RecordStats>>>>,
    channels: BTreeMap<&'static str, usize>,
    epoch_unix_s: f64,
    last_sonar_t_s: Option<f64>,
    /// The camera's true track (NED, m), a point every `TRACK_STEP_M`, and when it was last sent.
    truth_track: Vec<[f64; 3]>,
    track_sent_s: Option<f64>,
    /// The guide line (NED, m), sent every `CAVELINE_EVERY_S` with the truth.
    caveline_ned_m: Vec<[f64; 3]>,
    caveline_sent_s: Option<f64>,
    /// The twin's injected faults and whether each acted at the last truth sample.
    faults: Vec<(InjectedFault, bool)>,
    lossy: bool,
    dropped: u64,
    batch: Option<Vec<Job>>,
}

impl DiveRecord {
    /// Creates the directory `dir` (and its parents) and starts the record in it, beginning
    /// with `meta`; a record already there is replaced. Time `t_s` is written as
    /// `epoch_unix_s + t_s`.
    pub fn create(dir: &Path, epoch_unix_s: f64, meta: &RecordMeta) -> Result<Self> {
        Self::create_with(Outputs { dir: Some(dir.to_path_buf()), live: None, lossy: false }, epoch_unix_s, meta)
    }

    /// [`DiveRecord::create`] into `outputs`: the directory, the live view, or both.
    pub fn create_with(outputs: Outputs, epoch_unix_s: f64, meta: &RecordMeta) -> Result<Self> {
        if !epoch_unix_s.is_finite() || epoch_unix_s < 0.0 {
            anyhow::bail!("record epoch {epoch_unix_s} s: must be a finite time after 1970");
        }
        anyhow::ensure!(outputs.dir.is_some() || outputs.live.is_some(), "a record needs a directory or a live view");
        let file = match &outputs.dir {
            Some(dir) => {
                std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
                let path = dir.join(MCAP_FILE);
                let file = File::create(&path).with_context(|| format!("cannot create {}", path.display()))?;
                let mut writer = mcap::WriteOptions::new()
                    .profile("ros2")
                    .library(concat!("cavepi ", env!("CARGO_PKG_VERSION")))
                    .create(BufWriter::new(file))
                    .with_context(|| format!("cannot start {}", path.display()))?;
                let metadata = BTreeMap::from([
                    ("host".to_string(), meta.host.clone()),
                    ("config".to_string(), serde_json::to_string(&meta.config)?),
                    ("perception".to_string(), meta.perception.clone()),
                    ("frames".to_string(), meta.frames.as_str().to_string()),
                ]);
                writer
                    .write_metadata(&mcap::records::Metadata { name: METADATA_NAME.into(), metadata })
                    .with_context(|| format!("cannot write {}", path.display()))?;
                Some((writer, dir.clone()))
            }
            None => None,
        };
        let frames = meta.frames;
        // a bounded queue: a host faster than the writer waits (or drops, `lossy`) instead of
        // growing without bound
        let (tx, rx) = sync_channel(QUEUE_LEN);
        let live = outputs.live;
        let worker = std::thread::Builder::new()
            .name("dive-record".into())
            .spawn(move || {
                lowest_priority();
                write_all(file, live, rx, frames)
            })
            .context("cannot start the record's thread")?;
        Ok(Self {
            tx: Some(tx),
            worker: Some(worker),
            channels: BTreeMap::new(),
            epoch_unix_s,
            last_sonar_t_s: None,
            truth_track: Vec::new(),
            track_sent_s: None,
            caveline_ned_m: Vec::new(),
            caveline_sent_s: None,
            faults: Vec::new(),
            lossy: outputs.lossy,
            dropped: 0,
            batch: None,
        })
    }

    fn stamp(&self, t_s: f64) -> (Time, u64) {
        // to the nearest ns; the log time is the stamp itself, so a message's header and log
        // time agree to the ns
        let ns = ((self.epoch_unix_s + t_s.max(0.0)) * 1e9).round() as u64;
        (Time { sec: (ns / 1_000_000_000) as i32, nanosec: (ns % 1_000_000_000) as u32 }, ns)
    }

    fn header(&self, t_s: f64, frame: &str) -> (Header, u64) {
        let (stamp, ns) = self.stamp(t_s);
        (Header { stamp, frame_id: frame.into() }, ns)
    }

    /// Runs `f` with its messages collected into one job, sent (or dropped) whole.
    fn batch(&mut self, f: impl FnOnce(&mut Self) -> Result<()>) -> Result<()> {
        self.batch = Some(Vec::new());
        let r = f(self);
        let jobs = self.batch.take().unwrap_or_default();
        r?;
        if jobs.is_empty() {
            return Ok(());
        }
        self.send(Job::Batch(jobs))
    }

    fn send(&mut self, job: Job) -> Result<()> {
        // a channel goes at once: the messages after it refer to it
        if let (Some(b), false) = (self.batch.as_mut(), matches!(job, Job::Channel { .. })) {
            b.push(job);
            return Ok(());
        }
        let tx = self.tx.as_ref().ok_or_else(|| anyhow!("the record is finished"))?;
        if self.lossy && !matches!(job, Job::Channel { .. }) {
            match tx.try_send(job) {
                Ok(()) => return Ok(()),
                Err(TrySendError::Full(_)) => {
                    self.dropped += 1;
                    return Ok(());
                }
                Err(TrySendError::Disconnected(_)) => {
                    self.tx = None;
                    return Err(anyhow!("the record's writer stopped (see the error at the end)"));
                }
            }
        }
        if tx.send(job).is_err() {
            // the writer stopped on an error: finish() reports it
            self.tx = None;
            return Err(anyhow!("the record's writer stopped (see the error at the end)"));
        }
        Ok(())
    }

    fn channel<M: Schema>(&mut self, topic: &'static str) -> Result<usize> {
        if let Some(&c) = self.channels.get(topic) {
            return Ok(c);
        }
        let c = self.channels.len();
        self.channels.insert(topic, c);
        self.send(Job::Channel { topic: topic.into(), msg_type: M::type_name(), schema: M::schema() })?;
        Ok(c)
    }

    /// Writes the message `make` makes on `topic` at `t_s`, making and encoding it on the
    /// writer's thread (for messages whose text or size costs more than a copy of their data).
    pub fn put_later<M: Schema + 'static>(
        &mut self,
        topic: &'static str,
        t_s: f64,
        make: impl FnOnce() -> Result<M> + Send + 'static,
    ) -> Result<()> {
        let channel = self.channel::<M>(topic)?;
        let (_, log_ns) = self.stamp(t_s);
        self.send(Job::Later { channel, log_ns, encode: Box::new(move || cdr(&make()?)) })
    }

    /// Writes `msg` on `topic` at `t_s`.
    pub fn put<M: Schema>(&mut self, topic: &'static str, t_s: f64, msg: &M) -> Result<()> {
        let channel = self.channel::<M>(topic)?;
        let (_, log_ns) = self.stamp(t_s);
        let data = cdr(msg)?;
        self.send(Job::Message { channel, log_ns, data })
    }

    /// A down-camera frame captured at `t_s`, with what perception made of it: the frame
    /// (JPEG), the overlay of the observation (image markers) and the observation (JSON).
    pub fn frame(&mut self, t_s: f64, image: &RgbImage, obs: &LineObservation) -> Result<()> {
        self.batch(|r| r.frame_messages(t_s, image, obs))
    }

    /// A down-camera frame captured at `t_s` alone (JPEG): the twin's as it renders them.
    pub fn camera_frame(&mut self, t_s: f64, image: &RgbImage) -> Result<()> {
        self.batch(|r| r.image_message(t_s, image).map(|_| ()))
    }

    /// A front-camera frame received at `t_s` (JPEG).
    pub fn front_frame(&mut self, t_s: f64, image: &RgbImage) -> Result<()> {
        let (header, log_ns) = self.header(t_s, FRONT_CAMERA_FRAME);
        let cam = self.channel::<CompressedImage>("/front_camera/image_raw/compressed")?;
        self.send(Job::Image { channel: cam, log_ns, header, image: image.clone() })
    }

    fn image_message(&mut self, t_s: f64, image: &RgbImage) -> Result<Header> {
        let (header, log_ns) = self.header(t_s, crate::observation::DOWN_CAMERA_FRAME);
        let cam = self.channel::<CompressedImage>("/down_camera/image_raw/compressed")?;
        self.send(Job::Image { channel: cam, log_ns, header: header.clone(), image: image.clone() })?;
        Ok(header)
    }

    fn frame_messages(&mut self, t_s: f64, image: &RgbImage, obs: &LineObservation) -> Result<()> {
        let header = self.image_message(t_s, image)?;
        let obs = std::sync::Arc::new(obs.clone());
        for id in 0..2 {
            let (h, o) = (header.clone(), obs.clone());
            self.put_later("/map/markers", t_s, move || Ok(overlay_marker(h, &o, id)))?;
        }
        self.put_later("/line_observation", t_s, move || {
            Ok(StringMsg { data: serde_json::to_string(&*obs).context("observation JSON")? })
        })
    }

    /// One control tick: what the autonomy was given and what it decided.
    pub fn tick(&mut self, tick: &Tick) -> Result<()> {
        self.batch(|r| r.tick_messages(tick))
    }

    fn tick_messages(&mut self, tick: &Tick) -> Result<()> {
        let (t_s, sensors, d) = (tick.t_s, tick.sensors, tick.decision);
        let delivered: Vec<DeliveredEntry> = tick
            .delivered
            .iter()
            .map(|o| DeliveredEntry {
                t_capture_s: o.obs.t_capture_s,
                t_s: o.obs.t_s,
                attitude_at_capture: o.attitude_at_capture,
                bottom_range_m: o.bottom_range_m,
            })
            .collect();
        let inputs = TickInputs { t_s, delivered, sensors: sensors.copied(), diver: tick.diver };
        self.put_later("/autonomy/inputs", t_s, move || Ok(StringMsg { data: serde_json::to_string(&inputs)? }))?;
        let decision = d.clone();
        self.put_later("/autonomy/decision", t_s, move || Ok(StringMsg { data: serde_json::to_string(&decision)? }))?;
        for g in &d.guidance {
            let g = g.guidance;
            self.put("/angle", t_s, &Float32 { data: g.psi_deg as f32 })?;
            self.put("/state", t_s, &StringMsg { data: g.direction.name().into() })?;
            if let Some([u, v]) = g.waypoint_px {
                self.put("/waypoints", t_s, &Point { x: u, y: v, z: 0.0 })?;
            }
        }
        if let Some(f) = sensors {
            let (h, _) = self.header(f.imu.t_s.max(0.0).min(t_s), "base_link_frd");
            self.put("/imu", t_s, &imu_msg(h, f))?;
            let (h, _) = self.header(f.pressure.t_s.max(0.0).min(t_s), "pressure");
            self.put("/pressure", t_s, &pressure_msg(h, f))?;
            if let Some(s) = f.sonar {
                if self.last_sonar_t_s != Some(s.t_s) {
                    self.last_sonar_t_s = Some(s.t_s);
                    let (h, _) = self.header(s.t_s.max(0.0).min(t_s), "sonar");
                    self.put("/sonar", t_s, &range_msg(h, s.distance_mm))?;
                }
            }
        }
        self.put("/depth_m", t_s, &Float32 { data: d.status.depth_m as f32 })?;
        let phase = serde_json::to_value(d.status.phase)?.as_str().unwrap_or("unknown").to_string();
        self.put("/phase", t_s, &StringMsg { data: phase })?;
        if let Some(c) = &d.command {
            self.put("/command", t_s, &StringMsg { data: serde_json::to_string(c)? })?;
        }
        for e in &d.events {
            self.event(t_s, e)?;
        }
        Ok(())
    }

    /// An event of the autonomy.
    pub fn event(&mut self, t_s: f64, e: &Event) -> Result<()> {
        self.put("/events", t_s, &StringMsg { data: serde_json::to_string(e)? })
    }

    /// The faults the twin injects: `/truth/faults` says when each starts and ends.
    pub fn set_faults(&mut self, faults: Vec<InjectedFault>) {
        self.faults = faults.into_iter().map(|f| (f, false)).collect();
    }

    /// The guide line as laid (NED, m): the twin's, sent with its truth (`/map/caveline`).
    pub fn set_caveline(&mut self, points_ned_m: &[[f64; 3]]) {
        self.caveline_ned_m = points_ned_m.to_vec();
    }

    /// The twin's ground truth at `t_s`: the whole of it as JSON, the camera's NED position and
    /// the signed tracking error; once a second the camera's track so far, every 5 s the
    /// guide line.
    pub fn truth(
        &mut self,
        t_s: f64,
        truth: &impl Serialize,
        camera_ned_m: [f64; 3],
        tracking_error_cm: f64,
    ) -> Result<()> {
        self.put("/truth", t_s, &StringMsg { data: serde_json::to_string(truth)? })?;
        let (header, _) = self.header(t_s, "ned");
        let [x, y, z] = camera_ned_m;
        self.put("/truth/camera_ned_m", t_s, &PointStamped { header, point: Point { x, y, z } })?;
        for k in 0..self.faults.len() {
            let (f, was) = &self.faults[k];
            let now = t_s + 1e-9 >= f.from_s && f.to_s.is_none_or(|to| t_s < to - 1e-9);
            if now != *was {
                let state = if now { "starts" } else { "ends" };
                let data = serde_json::to_string(&serde_json::json!({ "t_s": t_s, "state": state, "fault": f.spec }))?;
                self.faults[k].1 = now;
                self.put("/truth/faults", t_s, &StringMsg { data })?;
            }
        }
        let far = |a: &[f64; 3]| (a[0] - x).hypot(a[1] - y).hypot(a[2] - z) >= TRACK_STEP_M;
        if self.truth_track.last().is_none_or(far) {
            self.truth_track.push(camera_ned_m);
        }
        if self.track_sent_s.is_none_or(|t0| t_s >= t0 + TRACK_EVERY_S - 1e-9) {
            self.track_sent_s = Some(t_s);
            let (header, _) = self.header(t_s, "map");
            let mut track = self.truth_track.clone();
            if track.last() != Some(&camera_ned_m) {
                track.push(camera_ned_m);
            }
            self.put_later("/truth/camera_path", t_s, move || Ok(enu_path(header, &track)))?;
        }
        if !self.caveline_ned_m.is_empty() && self.caveline_sent_s.is_none_or(|t0| t_s >= t0 + CAVELINE_EVERY_S - 1e-9)
        {
            self.caveline_sent_s = Some(t_s);
            let (header, _) = self.header(t_s, "map");
            let line = self.caveline_ned_m.clone();
            self.put_later("/map/caveline", t_s, move || Ok(enu_path(header, &line)))?;
        }
        self.put("/truth/tracking_error_cm", t_s, &Float32 { data: tracking_error_cm as f32 })
    }

    /// Closes the MCAP file and writes `metadata.yaml` (what the directory holds; `None`
    /// without one), and stops the live view; the first error of the writer, if any.
    pub fn finish(mut self) -> Result<Option<RecordStats>> {
        self.tx = None;
        let worker = self.worker.take().expect("a record finishes once");
        let stats = worker.join().map_err(|_| anyhow!("the record's writer panicked"))??;
        Ok(stats.map(|s| RecordStats { dropped: self.dropped, ..s }))
    }
}

/// A [`DiveRecord`] as a host's observer: the first write error stops the recording (not the
/// host's run) and is reported by [`Recorder::finish`].
pub struct Recorder {
    rec: Option<DiveRecord>,
    err: Option<anyhow::Error>,
}

impl Recorder {
    /// Starts a record in `dir` ([`DiveRecord::create`]).
    pub fn create(dir: &Path, epoch_unix_s: f64, meta: &RecordMeta) -> Result<Self> {
        Ok(Self { rec: Some(DiveRecord::create(dir, epoch_unix_s, meta)?), err: None })
    }

    /// Starts a record into `outputs` ([`DiveRecord::create_with`]).
    pub fn create_with(outputs: Outputs, epoch_unix_s: f64, meta: &RecordMeta) -> Result<Self> {
        Ok(Self { rec: Some(DiveRecord::create_with(outputs, epoch_unix_s, meta)?), err: None })
    }

    /// Writes with `f` unless an earlier write failed.
    pub fn with(&mut self, f: impl FnOnce(&mut DiveRecord) -> Result<()>) {
        let Some(rec) = self.rec.as_mut() else { return };
        if let Err(e) = f(rec) {
            self.err = Some(e);
            self.rec = None;
        }
    }

    /// Closes the record; what it holds, or the first error. A second call returns `None`.
    pub fn finish(&mut self) -> Result<Option<RecordStats>> {
        if let Some(e) = self.err.take() {
            return Err(e.context("the dive record stopped"));
        }
        match self.rec.take() {
            Some(r) => r.finish(),
            None => Ok(None),
        }
    }
}

impl StepObserver for Recorder {
    fn frame(&mut self, t_s: f64, image: &RgbImage, obs: &LineObservation) {
        self.with(|r| r.frame(t_s, image, obs));
    }

    fn tick(&mut self, tick: &Tick) {
        self.with(|r| r.tick(tick));
    }

    fn front_frame(&mut self, t_s: f64, image: &RgbImage) {
        self.with(|r| r.front_frame(t_s, image));
    }
}

impl Drop for DiveRecord {
    fn drop(&mut self) {
        self.tx = None;
        if let Some(w) = self.worker.take() {
            let _ = w.join();
        }
    }
}

/// Nice 19 for the calling thread (on Linux a thread's nice value is its own): the writer
/// takes the time the host's loop leaves idle and waits when the loop needs the cores. A
/// failure leaves the priority as it was.
fn lowest_priority() {
    #[cfg(target_os = "linux")]
    // SAFETY: setpriority reads no memory of ours; who = 0 is the calling thread
    unsafe {
        libc::setpriority(libc::PRIO_PROCESS, 0, 19);
    }
}

fn png(image: &RgbImage) -> Result<Vec<u8>> {
    let mut out = Vec::new();
    let mut enc = png::Encoder::new(&mut out, image.width, image.height);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    enc.set_compression(png::Compression::Fast);
    enc.set_filter(png::FilterType::Sub);
    let mut w = enc.write_header().context("PNG")?;
    w.write_image_data(&image.data).context("PNG")?;
    w.finish().context("PNG")?;
    Ok(out)
}

/// `image` as JPEG at [`JPEG_QUALITY`], 4:2:0, as the record stores frames.
pub fn jpeg(image: &RgbImage) -> Result<Vec<u8>> {
    let (w, h) = (u16::try_from(image.width), u16::try_from(image.height));
    let (Ok(w), Ok(h)) = (w, h) else { anyhow::bail!("JPEG: {}x{} is too large", image.width, image.height) };
    let mut out = Vec::new();
    let mut enc = jpeg_encoder::Encoder::new(&mut out, JPEG_QUALITY);
    // 4:2:0, as cameras and ros2's image_transport write it
    enc.set_sampling_factor(jpeg_encoder::SamplingFactor::F_2_2);
    enc.encode(&image.data, w, h, jpeg_encoder::ColorType::Rgb).context("JPEG")?;
    Ok(out)
}

/// The MCAP writer and the directory it writes into.
type McapOut = (mcap::Writer<BufWriter<File>>, PathBuf);

/// One message to the file and the live view.
struct Sinks {
    file: Option<McapOut>,
    ids: Vec<u16>,
    live: Vec<Arc<foxglove::RawChannel>>,
    topics: Vec<TopicCount>,
    bounds: Option<(u64, u64)>,
    seq: u32,
}

impl Sinks {
    fn write(&mut self, c: usize, ns: u64, data: &[u8]) -> Result<()> {
        self.seq = self.seq.wrapping_add(1);
        self.bounds = Some(self.bounds.map_or((ns, ns), |(a, b)| (a.min(ns), b.max(ns))));
        self.topics[c].messages += 1;
        if let Some((w, _)) = self.file.as_mut() {
            let h = mcap::records::MessageHeader {
                channel_id: self.ids[c],
                sequence: self.seq,
                log_time: ns,
                publish_time: ns,
            };
            w.write_to_known_channel(&h, data)?;
        }
        if let Some(ch) = self.live.get(c) {
            ch.log_with_meta(data, foxglove::PartialMetadata { log_time: Some(ns) });
        }
        Ok(())
    }
}

fn write_all(
    file: Option<McapOut>,
    live: Option<LiveView>,
    rx: Receiver<Job>,
    frames: FrameFormat,
) -> Result<Option<RecordStats>> {
    let mut out = Sinks { file, ids: Vec::new(), live: Vec::new(), topics: Vec::new(), bounds: None, seq: 0 };
    fn handle(out: &mut Sinks, live: &Option<LiveView>, job: Job, frames: FrameFormat) -> Result<()> {
        match job {
            Job::Channel { topic, msg_type, schema } => {
                if let Some((w, _)) = out.file.as_mut() {
                    let s = w.add_schema(&msg_type, "ros2msg", schema.as_bytes())?;
                    out.ids.push(w.add_channel(s, &topic, "cdr", &BTreeMap::new())?);
                }
                if let Some(l) = live {
                    out.live.push(l.channel(&topic, &msg_type, &schema)?);
                }
                out.topics.push(TopicCount { topic, msg_type, messages: 0 });
            }
            Job::Message { channel, log_ns, data } => out.write(channel, log_ns, &data)?,
            Job::Later { channel, log_ns, encode } => out.write(channel, log_ns, &encode()?)?,
            Job::Image { channel, log_ns, header, image } => {
                let data = match frames {
                    FrameFormat::Jpeg => jpeg(&image)?,
                    FrameFormat::Png => png(&image)?,
                };
                let m = CompressedImage { header, format: frames.as_str().into(), data };
                out.write(channel, log_ns, &cdr(&m)?)?;
            }
            Job::Batch(jobs) => {
                for j in jobs {
                    handle(out, live, j, frames)?;
                }
            }
        }
        Ok(())
    }
    for job in rx {
        handle(&mut out, &live, job, frames)?;
    }
    if let Some(l) = live {
        out.live.clear();
        l.server.stop().wait_blocking();
    }
    let Some((mut w, dir)) = out.file else { return Ok(None) };
    w.finish()?;
    drop(w);
    let (start_ns, end_ns) = out.bounds.unwrap_or((0, 0));
    let path = dir.join(MCAP_FILE);
    let bytes = std::fs::metadata(&path).with_context(|| format!("{}", path.display()))?.len();
    let stats = RecordStats { dir: dir.clone(), bytes, topics: out.topics, start_ns, end_ns, dropped: 0 };
    let yaml = dir.join("metadata.yaml");
    std::fs::write(&yaml, metadata_yaml(&stats)).with_context(|| format!("cannot write {}", yaml.display()))?;
    Ok(Some(stats))
}

/// rosbag2's `metadata.yaml` (version 5) for the record.
pub fn metadata_yaml(s: &RecordStats) -> String {
    let total: u64 = s.topics.iter().map(|t| t.messages).sum();
    let duration = s.end_ns - s.start_ns;
    let mut y = String::new();
    y.push_str("rosbag2_bagfile_information:\n  version: 5\n  storage_identifier: mcap\n");
    y.push_str(&format!("  duration:\n    nanoseconds: {duration}\n"));
    y.push_str(&format!("  starting_time:\n    nanoseconds_since_epoch: {}\n", s.start_ns));
    y.push_str(&format!("  message_count: {total}\n  topics_with_message_count:\n"));
    for t in &s.topics {
        y.push_str(&format!(
            "    - topic_metadata:\n        name: {}\n        type: {}\n        serialization_format: cdr\n        offered_qos_profiles: \"\"\n      message_count: {}\n",
            t.topic, t.msg_type, t.messages
        ));
    }
    y.push_str("  compression_format: \"\"\n  compression_mode: \"\"\n");
    y.push_str(&format!("  relative_file_paths:\n    - {MCAP_FILE}\n"));
    y.push_str(&format!(
        "  files:\n    - path: {MCAP_FILE}\n      starting_time:\n        nanoseconds_since_epoch: {}\n      duration:\n        nanoseconds: {duration}\n      message_count: {total}\n",
        s.start_ns
    ));
    y
}

/// A camera frame read back from a record.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordedFrame {
    /// The message's log time, ns.
    pub log_ns: u64,
    /// `jpeg` or `png`.
    pub format: String,
    /// The encoded image.
    pub data: Vec<u8>,
}

impl RecordedFrame {
    /// The frame as RGB.
    pub fn decode(&self) -> Result<RgbImage> {
        let img = image::load_from_memory(&self.data)
            .with_context(|| format!("the {} frame logged at {} ns does not decode", self.format, self.log_ns))?
            .into_rgb8();
        Ok(RgbImage { width: img.width(), height: img.height(), data: img.into_raw() })
    }
}

/// What a replay needs from a record: the run's metadata, its frames with the observations
/// perception made of them (one each, in order), and every tick's inputs and decision.
#[derive(Debug, Clone)]
pub struct Dive {
    /// The run's metadata.
    pub meta: RecordMeta,
    /// The frames, in capture order.
    pub frames: Vec<RecordedFrame>,
    /// The observation of each frame, as the run logged it.
    pub observations: Vec<LineObservation>,
    /// Each tick's inputs and its decision (as the run logged it, JSON).
    pub ticks: Vec<(TickInputs, serde_json::Value)>,
    /// The twin's true down-camera position (NED, m) at its stamps (s; a twin's record is
    /// stamped with twin time); empty in a vehicle's record.
    pub truth_camera_ned_m: Vec<(f64, [f64; 3])>,
}

/// A stored message's CDR after its little-endian encapsulation header.
fn cdr_body<'a>(topic: &str, data: &'a [u8]) -> Result<&'a [u8]> {
    anyhow::ensure!(data.len() >= 4 && data[..2] == [0, 1], "{topic}: not little-endian CDR");
    Ok(&data[4..])
}

/// Reads a record (its directory or its MCAP file), naming what is missing or malformed.
pub fn read_dive(path: &Path) -> Result<Dive> {
    let file = if path.is_dir() { path.join(MCAP_FILE) } else { path.to_path_buf() };
    let buf = std::fs::read(&file).with_context(|| format!("cannot read {}", file.display()))?;
    let what = || file.display().to_string();
    let summary = mcap::read::Summary::read(&buf)
        .with_context(|| format!("{}: not an MCAP file, or a truncated one", what()))?
        .ok_or_else(|| anyhow!("{}: no summary section (a record that was not finished)", what()))?;
    let index = summary
        .metadata_indexes
        .iter()
        .find(|m| m.name == METADATA_NAME)
        .ok_or_else(|| anyhow!("{}: no `{METADATA_NAME}` metadata: not a cavepi dive record", what()))?;
    let md = mcap::read::metadata(&buf, index).with_context(|| format!("{}: metadata", what()))?;
    let field = |k: &str| md.metadata.get(k).ok_or_else(|| anyhow!("{}: metadata has no `{k}`", what()));
    let meta = RecordMeta {
        host: field("host")?.clone(),
        config: serde_json::from_str(field("config")?).with_context(|| format!("{}: metadata `config`", what()))?,
        perception: field("perception")?.clone(),
        frames: field("frames")?.parse().map_err(|e: String| anyhow!("{}: metadata `frames`: {e}", what()))?,
    };
    let mut dive =
        Dive { meta, frames: Vec::new(), observations: Vec::new(), ticks: Vec::new(), truth_camera_ned_m: Vec::new() };
    let mut pending_inputs: Option<TickInputs> = None;
    for m in mcap::MessageStream::new(&buf).with_context(|| format!("{}: messages", what()))? {
        let m = m.with_context(|| format!("{}: a message", what()))?;
        let topic = m.channel.topic.as_str();
        let text = |data: &[u8]| -> Result<String> {
            let (s, _) = cdr_encoding::from_bytes::<StringMsg, byteorder::LittleEndian>(cdr_body(topic, data)?)
                .map_err(|e| anyhow!("{topic} at {} ns: {e}", m.log_time))?;
            Ok(s.data)
        };
        match topic {
            "/down_camera/image_raw/compressed" => {
                let body = cdr_body(topic, &m.data)?;
                let (img, _) = cdr_encoding::from_bytes::<CompressedImage, byteorder::LittleEndian>(body)
                    .map_err(|e| anyhow!("{topic} at {} ns: {e}", m.log_time))?;
                dive.frames.push(RecordedFrame { log_ns: m.log_time, format: img.format, data: img.data });
            }
            "/line_observation" => {
                let obs =
                    serde_json::from_str(&text(&m.data)?).with_context(|| format!("{topic} at {} ns", m.log_time))?;
                dive.observations.push(obs);
            }
            "/autonomy/inputs" => {
                let i =
                    serde_json::from_str(&text(&m.data)?).with_context(|| format!("{topic} at {} ns", m.log_time))?;
                anyhow::ensure!(
                    pending_inputs.is_none(),
                    "{}: two tick inputs without a decision at {} ns",
                    what(),
                    m.log_time
                );
                pending_inputs = Some(i);
            }
            "/autonomy/decision" => {
                let d =
                    serde_json::from_str(&text(&m.data)?).with_context(|| format!("{topic} at {} ns", m.log_time))?;
                let i = pending_inputs
                    .take()
                    .ok_or_else(|| anyhow!("{}: a decision without its inputs at {} ns", what(), m.log_time))?;
                dive.ticks.push((i, d));
            }
            "/truth/camera_ned_m" => {
                let (p, _) =
                    cdr_encoding::from_bytes::<PointStamped, byteorder::LittleEndian>(cdr_body(topic, &m.data)?)
                        .map_err(|e| anyhow!("{topic} at {} ns: {e}", m.log_time))?;
                let t_s = f64::from(p.header.stamp.sec) + 1e-9 * f64::from(p.header.stamp.nanosec);
                dive.truth_camera_ned_m.push((t_s, [p.point.x, p.point.y, p.point.z]));
            }
            _ => {}
        }
    }
    anyhow::ensure!(
        dive.frames.len() == dive.observations.len(),
        "{}: {} frames but {} observations",
        what(),
        dive.frames.len(),
        dive.observations.len()
    );
    Ok(dive)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn schemas_name_every_type_they_use() {
        // every `pkg/Name field` line of a schema has a MSG block (or is a primitive)
        fn check<M: Schema>() {
            let s = M::schema();
            let blocks: Vec<&str> = s.lines().filter_map(|l| l.strip_prefix("MSG: ")).collect();
            for line in s.lines().filter(|l| !l.starts_with("MSG: ") && !l.starts_with('=')) {
                let ty = line.split_whitespace().next().unwrap_or("");
                let ty = ty.split('[').next().unwrap();
                if ty.contains('/') {
                    assert!(blocks.contains(&ty), "{}: {ty} has no MSG block", M::type_name());
                }
            }
        }
        check::<StringMsg>();
        check::<Float32>();
        check::<Point>();
        check::<PointStamped>();
        check::<PoseStamped>();
        check::<NavPath>();
        check::<CompressedImage>();
        check::<Imu>();
        check::<FluidPressure>();
        check::<Range>();
        check::<ImageMarker>();
    }

    fn flood(lossy: bool) -> (RecordStats, Dive) {
        let dir = std::env::temp_dir().join(format!("cavepi-record-flood-{lossy}-{}", std::process::id()));
        let meta = RecordMeta {
            host: "sim".into(),
            config: serde_json::json!({}),
            perception: "test".into(),
            frames: FrameFormat::Png,
        };
        let mut rec =
            DiveRecord::create_with(Outputs { dir: Some(dir.clone()), live: None, lossy }, 0.0, &meta).unwrap();
        let image = RgbImage { width: 64, height: 48, data: (0..64 * 48 * 3).map(|i| (i * 7 % 251) as u8).collect() };
        for k in 0..20_000 {
            let t = k as f64 * 0.01;
            let obs = LineObservation {
                t_capture_s: t,
                t_s: t + 0.25,
                width_px: 64,
                height_px: 48,
                contours: vec![],
                regions: vec![],
                mask_samples_px: vec![[1.0, 2.0]; 50],
            };
            rec.frame(t, &image, &obs).unwrap();
        }
        let stats = rec.finish().unwrap().unwrap();
        let dive = read_dive(&dir).unwrap();
        let _ = std::fs::remove_dir_all(&dir);
        (stats, dive)
    }

    #[test]
    fn a_lossy_record_drops_whole_frames_when_its_writer_falls_behind_and_a_lossless_one_waits() {
        // the writer (nice 19, PNG) is far slower than a loop that only copies frames
        let (stats, dive) = flood(true);
        assert!(stats.dropped > 0, "nothing dropped: {stats:?}");
        let kept = dive.frames.len() as u64;
        assert_eq!(kept + stats.dropped, 20_000);
        // a frame is kept with its observation and its two markers, or dropped with them
        assert_eq!(dive.observations.len() as u64, kept);
        let count = |t: &str| stats.topics.iter().find(|c| c.topic == t).map_or(0, |c| c.messages);
        assert_eq!(count("/map/markers"), 2 * kept);
        for (f, o) in dive.frames.iter().zip(&dive.observations) {
            assert_eq!(f.log_ns, (o.t_capture_s * 1e9).round() as u64);
        }
        let (stats, dive) = flood(false);
        assert_eq!(stats.dropped, 0);
        assert_eq!(dive.frames.len(), 20_000);
    }

    #[test]
    fn cdr_has_the_little_endian_encapsulation() {
        let b = cdr(&Float32 { data: 1.5 }).unwrap();
        assert_eq!(b, [0, 1, 0, 0, 0, 0, 0xc0, 0x3f]);
        let b = cdr(&StringMsg { data: "ab".into() }).unwrap();
        assert_eq!(b, [0, 1, 0, 0, 3, 0, 0, 0, b'a', b'b', 0]);
    }

    #[test]
    fn every_topic_has_its_schema_and_the_live_view_advertises_them_before_any_message() {
        for t in TOPICS {
            let schema = schema_of(t.msg_type).unwrap_or_else(|| panic!("{}: no schema for {}", t.name, t.msg_type));
            assert!(schema.ends_with('\n'), "{schema}");
        }
        assert_eq!(schema_of(Imu::type_name().as_str()), Some(Imu::schema()));
        assert_eq!(schema_of("sensor_msgs/msg/Image"), None);
        let live = LiveView::start("127.0.0.1:0", &[Source::Ticks]).unwrap();
        let names: Vec<&str> = live.advertised.keys().copied().collect();
        assert!(names.contains(&"/imu") && names.contains(&"/depth_m"), "{names:?}");
        assert!(!names.iter().any(|n| n.starts_with("/truth") || n.starts_with("/down_camera")), "{names:?}");
        assert!(!live.wait_for_subscriber(std::time::Duration::from_millis(50)));
        live.server.stop().wait_blocking();
    }

    #[test]
    fn every_topic_is_listed_with_its_type() {
        let names: Vec<&str> = TOPICS.iter().map(|t| t.name).collect();
        for (topic, ty) in [
            ("/imu", Imu::type_name()),
            ("/sonar", Range::type_name()),
            ("/pressure", FluidPressure::type_name()),
            ("/down_camera/image_raw/compressed", CompressedImage::type_name()),
            ("/truth/camera_ned_m", PointStamped::type_name()),
        ] {
            let t =
                TOPICS.iter().find(|t| t.name == topic).unwrap_or_else(|| panic!("{topic} not in TOPICS: {names:?}"));
            assert_eq!(t.msg_type, ty);
        }
    }
}
