//! The messages of the one-way data flow, each with the time it refers to.
//!
//! `SensorFrame` (twin or drivers) -> `LineObservation` (perception) -> `Guidance`
//! (planner) -> `ActuatorCommand` (autopilot) -> flight controller. Every hop is a plain
//! serde value so a mission log is a sequence of them and can be replayed.

use crate::frames::Euler;
use crate::units::FlightMode;
use serde::{Deserialize, Serialize};

/// An 8-bit RGB image, row-major, 3 bytes a pixel.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RgbImage {
    /// Width, px.
    pub width: u32,
    /// Height, px.
    pub height: u32,
    /// `width * height * 3` bytes, R G B.
    pub data: Vec<u8>,
}

impl RgbImage {
    /// A black image.
    pub fn new(width: u32, height: u32) -> Self {
        Self { width, height, data: vec![0; width as usize * height as usize * 3] }
    }
}

/// An 8-bit single-channel image (masks, edge maps), row-major.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GrayImage {
    /// Width, px.
    pub width: u32,
    /// Height, px.
    pub height: u32,
    /// `width * height` bytes.
    pub data: Vec<u8>,
}

impl GrayImage {
    /// An all-zero image.
    pub fn new(width: u32, height: u32) -> Self {
        Self { width, height, data: vec![0; width as usize * height as usize] }
    }

    /// The pixel at column `x`, row `y`.
    pub fn get(&self, x: u32, y: u32) -> u8 {
        self.data[y as usize * self.width as usize + x as usize]
    }
}

/// The IMU's attitude estimate and body rates.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ImuReading {
    /// Sample time, s.
    pub t_s: f64,
    /// Attitude (MAVLink ATTITUDE: roll, pitch, yaw in rad).
    pub attitude: Euler,
    /// Body rates p, q, r (FRD), rad/s.
    pub rates_body_rps: [f64; 3],
}

/// The Bar30 pressure sensor (MAVLink SCALED_PRESSURE2).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PressureReading {
    /// Sample time, s.
    pub t_s: f64,
    /// Absolute pressure, hPa (0.2 mbar = 0.2 hPa resolution).
    pub press_abs_hpa: f64,
}

/// The Ping2 echosounder (ping-protocol message `distance_simple`, id 1211).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SonarReading {
    /// Sample time, s.
    pub t_s: f64,
    /// Distance to the bottom along the beam, mm.
    pub distance_mm: u32,
    /// Confidence, percent (0-100).
    pub confidence_pct: u8,
}

/// What a diver's QR code asked for (facts section 4: 1 arm, 0 disarm, else keep).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum DiverCommand {
    /// QR "1": arm and switch the lights on.
    Arm,
    /// QR "0": disarm and switch the lights off.
    Disarm,
    /// Any other code, or none (-1): keep the current state.
    Keep,
}

impl DiverCommand {
    /// Maps the integer a QR code carries.
    pub fn from_qr_int(v: i64) -> Self {
        match v {
            1 => DiverCommand::Arm,
            0 => DiverCommand::Disarm,
            _ => DiverCommand::Keep,
        }
    }

    /// `arm`, `disarm` or `keep`, for logs.
    pub fn name(self) -> &'static str {
        match self {
            DiverCommand::Arm => "arm",
            DiverCommand::Disarm => "disarm",
            DiverCommand::Keep => "keep",
        }
    }
}

/// The non-image sensor inputs of one autopilot tick.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SensorFrame {
    /// Time of the tick, s.
    pub t_s: f64,
    /// Latest IMU sample.
    pub imu: ImuReading,
    /// Latest pressure sample.
    pub pressure: PressureReading,
    /// Latest sonar sample, if the sonar has reported.
    pub sonar: Option<SonarReading>,
}

/// A straight segment fitted to one contour, image pixels (x1 <= x2).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Segment {
    /// Start u, px.
    pub x1: f64,
    /// Start v, px.
    pub y1: f64,
    /// End u, px.
    pub x2: f64,
    /// End v, px.
    pub y2: f64,
}

impl Segment {
    /// The segment's midpoint (u, v), px.
    pub fn midpoint(&self) -> [f64; 2] {
        [0.5 * (self.x1 + self.x2), 0.5 * (self.y1 + self.y2)]
    }
}

/// One contour of the segmentation, summarised for the planner.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ContourSummary {
    /// Centroid (u, v), px: the polygon's area centroid (cv2.moments), or the mean of its
    /// points when the polygon encloses no area (a one-pixel-wide edge traced out and back).
    pub centroid_px: [f64; 2],
    /// Bounding box x, y, width, height, px (cv2.boundingRect).
    pub bbox_px: [i32; 4],
    /// Number of points after simple-chain approximation.
    pub n_points: usize,
    /// The line fitted to the contour's points, if it has at least 5.
    pub segment: Option<Segment>,
}

/// What perception saw in one down-camera frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LineObservation {
    /// When the frame was captured, s.
    pub t_capture_s: f64,
    /// When the result became available to the planner (capture + compute latency), s.
    pub t_s: f64,
    /// Image width, px.
    pub width_px: u32,
    /// Image height, px.
    pub height_px: u32,
    /// Contours of the mask's Canny edges, sorted by bounding-box x, right to left, each
    /// with its fitted segment: the deployed code's input.
    pub contours: Vec<ContourSummary>,
    /// External contours of the segmentation mask itself (its connected regions), in the
    /// same order, with area centroids: Algorithm 1's "contours of the segmentation map".
    #[serde(default)]
    pub regions: Vec<ContourSummary>,
    /// Pixel centres (u, v) of the segmentation mask's line pixels on a grid of every
    /// [`MASK_SAMPLE_STEP_PX`]-th column and row, over the whole image (no region of
    /// interest): a light point cloud of the line for ground-plane geometry.
    #[serde(default)]
    pub mask_samples_px: Vec<[f32; 2]>,
}

/// Grid step of [`LineObservation::mask_samples_px`], px.
pub const MASK_SAMPLE_STEP_PX: u32 = 4;

impl GrayImage {
    /// Centres of the nonzero pixels on a grid of every `step`-th column and row.
    pub fn samples(&self, step: u32) -> Vec<[f32; 2]> {
        let step = step.max(1) as usize;
        let w = self.width as usize;
        let mut out = Vec::new();
        for v in (0..self.height as usize).step_by(step) {
            for u in (0..w).step_by(step) {
                if self.data[v * w + u] != 0 {
                    out.push([u as f32 + 0.5, v as f32 + 0.5]);
                }
            }
        }
        out
    }
}

/// The planner's tracking label (the deployed autopilot's `tracking` signal).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum TrackingSignal {
    /// 0: no line; rotate to search.
    Lost,
    /// 1: go straight.
    Straight,
    /// 2: turning.
    Turn,
    /// 3: hold position (start-up depth hold).
    Wait,
}

impl TrackingSignal {
    /// The integer the deployed code uses.
    pub fn code(self) -> u8 {
        match self {
            TrackingSignal::Lost => 0,
            TrackingSignal::Straight => 1,
            TrackingSignal::Turn => 2,
            TrackingSignal::Wait => 3,
        }
    }

    /// `lost`, `straight`, `turn` or `wait` (as serde writes it).
    pub fn name(self) -> &'static str {
        match self {
            TrackingSignal::Lost => "lost",
            TrackingSignal::Straight => "straight",
            TrackingSignal::Turn => "turn",
            TrackingSignal::Wait => "wait",
        }
    }
}

/// The planner's output for one observation.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Guidance {
    /// Time the observation became available, s.
    pub t_s: f64,
    /// Whether the line was seen in this frame.
    pub line_seen: bool,
    /// Straight or turn when seen, lost when not.
    pub direction: TrackingSignal,
    /// Next waypoint in image pixels (u, v), if any.
    pub waypoint_px: Option<[f64; 2]>,
    /// Heading error psi, deg; positive when the line lies to port (so r = -PID(psi)
    /// turns towards it).
    pub psi_deg: f64,
}

/// ArduSub MANUAL_CONTROL inputs (facts section 6).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct ManualControl {
    /// Surge, -1000..1000.
    pub x: i16,
    /// Sway, -1000..1000 (CavePI always sends 0).
    pub y: i16,
    /// Throttle, 0..1000, 500 neutral.
    pub z: i16,
    /// Yaw, -1000..1000, positive turns clockwise seen from above (to starboard).
    pub r: i16,
}

impl ManualControl {
    /// Sticks centred: x = y = r = 0, z = 500.
    pub const NEUTRAL: ManualControl = ManualControl { x: 0, y: 0, z: 500, r: 0 };
}

impl Default for ManualControl {
    fn default() -> Self {
        Self::NEUTRAL
    }
}

/// What the autopilot tells the flight controller at one tick.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ActuatorCommand {
    /// Time of the tick, s.
    pub t_s: f64,
    /// Stick inputs, re-sent every tick.
    pub manual: ManualControl,
    /// Arm (true) or disarm (false) request, once.
    pub arm: Option<bool>,
    /// Mode change request, once.
    pub mode: Option<FlightMode>,
    /// Lights on/off request (DO_SET_SERVO 9 and 10 at 1900 / 1100 us), once.
    pub lights_on: Option<bool>,
}
