//! What the perception node sends the control node: the whole [`LineObservation`] with its
//! capture stamp, as JSON in a `std_msgs/String` (readable with `ros2 topic echo`, no custom
//! message package), and the views of it the authors' topics carry (`map`, `detected_lines`,
//! `closest_point`).
//!
//! Clocks: the stamps are the system clock (UNIX time, as ROS 2 stamps are), so the two nodes
//! may run on two computers whose clocks are synchronised (NTP/PTP). Inside each node the
//! runtime's clock is seconds since that node started; [`StampedObservation::into_perceived`]
//! moves the observation onto the control node's clock, so the control loop looks up the
//! attitude at the frame's capture and the autonomy compensates the frame's age.

use crate::msg::{Float32MultiArray, Header, Image, MultiArrayDimension, MultiArrayLayout, Point, Time};
use cavepi_core::messages::{LineObservation, RgbImage, MASK_SAMPLE_STEP_PX};
use cavepi_vehicle::Perceived;
use serde::{Deserialize, Serialize};

/// The `frame_id` of the down camera's messages.
pub const DOWN_CAMERA_FRAME: &str = "down_camera";

/// One perceived frame on the wire (topic `line_observation`, and the UDP fallback's
/// `line_observation` datagrams).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StampedObservation {
    /// `stamp`: the frame's receipt by the perception node (UNIX time); `frame_id`:
    /// [`DOWN_CAMERA_FRAME`].
    pub header: Header,
    /// When perception finished with the frame (UNIX time).
    pub done: Time,
    /// The frame's sequence number at the perception node (1, 2, ...).
    pub seq: u64,
    /// The camera's own capture time, us, if it has one (the twin's clock, a V4L2 timestamp).
    pub src_t_us: Option<u64>,
    /// Milliseconds per perception stage (`mask`, `contours`, `total`).
    pub stages_ms: serde_json::Value,
    /// The observation; its `t_capture_s` and `t_s` are on the perception node's clock.
    pub observation: LineObservation,
}

impl StampedObservation {
    /// A perception result of a node whose clock read 0 at UNIX time `epoch_unix_s`.
    pub fn from_perceived(p: &Perceived, epoch_unix_s: f64) -> Self {
        Self {
            header: Header {
                stamp: Time::from_secs_f64(epoch_unix_s + p.obs.t_capture_s),
                frame_id: DOWN_CAMERA_FRAME.into(),
            },
            done: Time::from_secs_f64(epoch_unix_s + p.obs.t_s),
            seq: p.seq,
            src_t_us: p.src_t_us,
            stages_ms: p.stages_ms.clone(),
            observation: p.obs.clone(),
        }
    }

    /// The JSON text.
    pub fn to_json(&self) -> String {
        serde_json::to_string(self).expect("an observation serialises")
    }

    /// Parses the JSON text, naming what is wrong.
    pub fn from_json(text: &str) -> Result<Self, String> {
        serde_json::from_str(text).map_err(|e| format!("not a line observation: {e}"))
    }

    /// The observation for a control loop whose clock reads `now_s` at UNIX time `now_unix_s`:
    /// captured at the stamp, delivered now. `stages_ms` gains `transport` (done to receipt)
    /// and `capture_to_receipt`, ms.
    pub fn into_perceived(self, now_s: f64, now_unix_s: f64) -> Perceived {
        let capture_unix = self.header.stamp.as_secs_f64();
        let mut obs = self.observation;
        obs.t_capture_s = now_s - (now_unix_s - capture_unix);
        obs.t_s = now_s;
        let mut stages_ms = match self.stages_ms {
            serde_json::Value::Object(m) => m,
            _ => serde_json::Map::new(),
        };
        let ms = |s: f64| serde_json::json!((s * 1e6).round() / 1e3);
        stages_ms.insert("transport".into(), ms(now_unix_s - self.done.as_secs_f64()));
        stages_ms.insert("capture_to_receipt".into(), ms(now_unix_s - capture_unix));
        Perceived { obs, seq: self.seq, src_t_us: self.src_t_us, stages_ms: serde_json::Value::Object(stages_ms) }
    }
}

/// `detected_lines`: x1 y1 x2 y2 of each contour's fitted segment, px, in the contours' order
/// (right to left); a 2-D layout `lines` x `xyxy`.
pub fn detected_lines(obs: &LineObservation) -> Float32MultiArray {
    let data: Vec<f32> = obs
        .contours
        .iter()
        .filter_map(|c| c.segment)
        .flat_map(|s| [s.x1 as f32, s.y1 as f32, s.x2 as f32, s.y2 as f32])
        .collect();
    let n = (data.len() / 4) as u32;
    Float32MultiArray {
        layout: MultiArrayLayout {
            dim: vec![
                MultiArrayDimension { label: "lines".into(), size: n, stride: 4 * n },
                MultiArrayDimension { label: "xyxy".into(), size: 4, stride: 4 },
            ],
            data_offset: 0,
        },
        data,
    }
}

/// `closest_point`: the line pixel nearest the image centre (u, v, 0), px, from the mask's
/// samples (a grid of every [`MASK_SAMPLE_STEP_PX`]-th pixel); `None` without line pixels.
pub fn closest_point(obs: &LineObservation) -> Option<Point> {
    let (cu, cv) = (obs.width_px as f32 / 2.0, obs.height_px as f32 / 2.0);
    let d2 = |p: &[f32; 2]| (p[0] - cu).powi(2) + (p[1] - cv).powi(2);
    obs.mask_samples_px.iter().min_by(|a, b| d2(a).total_cmp(&d2(b))).map(|p| Point {
        x: p[0] as f64,
        y: p[1] as f64,
        z: 0.0,
    })
}

/// An RGB frame as `sensor_msgs/Image` rgb8.
pub fn rgb_image(header: Header, img: &RgbImage) -> Image {
    Image {
        header,
        height: img.height,
        width: img.width,
        encoding: "rgb8".into(),
        is_bigendian: 0,
        step: img.width * 3,
        data: img.data.clone(),
    }
}

/// A `sensor_msgs/Image` as RGB: `rgb8` or `bgr8`, rows of `step` bytes (padding dropped);
/// anything else is an error that names it.
pub fn image_to_rgb(m: &Image) -> Result<RgbImage, String> {
    let swap = match m.encoding.as_str() {
        "rgb8" => false,
        "bgr8" => true,
        e => return Err(format!("encoding {e:?}: only rgb8 and bgr8 are read")),
    };
    let (w, h, step) = (m.width as usize, m.height as usize, m.step as usize);
    if w == 0 || h == 0 || step < w * 3 || m.data.len() < step * (h - 1) + w * 3 {
        return Err(format!("{}x{} step {} with {} bytes", m.width, m.height, m.step, m.data.len()));
    }
    let mut data = Vec::with_capacity(w * h * 3);
    for row in 0..h {
        let r = &m.data[row * step..row * step + w * 3];
        if swap {
            for px in r.chunks_exact(3) {
                data.extend_from_slice(&[px[2], px[1], px[0]]);
            }
        } else {
            data.extend_from_slice(r);
        }
    }
    Ok(RgbImage { width: m.width, height: m.height, data })
}

/// `map`: the frame as bgr8 with the mask's samples painted green (a block per sample) and the
/// fitted segments in yellow. A frame whose size differs from the observation's is drawn
/// without marks.
pub fn map_overlay(header: Header, img: &RgbImage, obs: &LineObservation) -> Image {
    let (w, h) = (img.width as i64, img.height as i64);
    let mut data = Vec::with_capacity(img.data.len());
    for px in img.data.chunks_exact(3) {
        data.extend_from_slice(&[px[2], px[1], px[0]]);
    }
    if (img.width, img.height) == (obs.width_px, obs.height_px) && data.len() == (w * h * 3) as usize {
        let mut put = |u: i64, v: i64, bgr: [u8; 3]| {
            if (0..w).contains(&u) && (0..h).contains(&v) {
                let i = ((v * w + u) * 3) as usize;
                data[i..i + 3].copy_from_slice(&bgr);
            }
        };
        let half = MASK_SAMPLE_STEP_PX as i64 / 2;
        for p in &obs.mask_samples_px {
            let (u0, v0) = (p[0].floor() as i64, p[1].floor() as i64);
            for dv in -half..half {
                for du in -half..half {
                    put(u0 + du, v0 + dv, [0, 200, 0]);
                }
            }
        }
        for s in obs.contours.iter().filter_map(|c| c.segment) {
            let n = (s.x2 - s.x1).abs().max((s.y2 - s.y1).abs()).ceil().clamp(1.0, 8192.0) as i64;
            for k in 0..=n {
                let f = k as f64 / n as f64;
                put(
                    (s.x1 + f * (s.x2 - s.x1)).round() as i64,
                    (s.y1 + f * (s.y2 - s.y1)).round() as i64,
                    [0, 255, 255],
                );
            }
        }
    }
    Image {
        header,
        height: img.height,
        width: img.width,
        encoding: "bgr8".into(),
        is_bigendian: 0,
        step: img.width * 3,
        data,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn images_read_back_in_both_orders_and_with_row_padding() {
        let img = RgbImage { width: 2, height: 2, data: (1..=12).collect() };
        let h = Header::default();
        assert_eq!(image_to_rgb(&rgb_image(h.clone(), &img)).unwrap(), img);
        let bgr = Image {
            encoding: "bgr8".into(),
            step: 8,
            data: vec![3, 2, 1, 6, 5, 4, 0, 0, 9, 8, 7, 12, 11, 10, 0, 0],
            ..rgb_image(h.clone(), &img)
        };
        assert_eq!(image_to_rgb(&bgr).unwrap(), img);
        let mono = Image { encoding: "mono8".into(), ..rgb_image(h.clone(), &img) };
        assert!(image_to_rgb(&mono).unwrap_err().contains("mono8"));
        let short = Image { data: vec![0; 11], ..rgb_image(h, &img) };
        assert!(image_to_rgb(&short).is_err());
    }
    use cavepi_core::messages::{ContourSummary, Segment};

    fn obs() -> LineObservation {
        LineObservation {
            t_capture_s: 2.0,
            t_s: 2.25,
            width_px: 8,
            height_px: 4,
            contours: vec![ContourSummary {
                centroid_px: [4.0, 2.0],
                bbox_px: [0, 2, 8, 1],
                n_points: 6,
                segment: Some(Segment { x1: 0.0, y1: 2.0, x2: 7.0, y2: 2.0 }),
            }],
            regions: vec![],
            mask_samples_px: vec![[0.5, 0.5], [4.5, 2.5], [6.5, 2.5]],
        }
    }

    #[test]
    fn the_stamp_moves_the_observation_onto_the_receivers_clock() {
        let p = Perceived { obs: obs(), seq: 7, src_t_us: Some(9), stages_ms: serde_json::json!({"total": 3.0}) };
        // the perception node started at UNIX 1000 s: captured at 1002, done at 1002.25
        let s = StampedObservation::from_perceived(&p, 1000.0);
        assert_eq!(s.header.stamp, Time { sec: 1002, nanosec: 0 });
        assert_eq!(s.done, Time { sec: 1002, nanosec: 250_000_000 });
        let back = StampedObservation::from_json(&s.to_json()).unwrap();
        assert_eq!(back, s);
        // received at UNIX 1002.5, when the control clock reads 10 s: captured 0.5 s ago
        let q = back.into_perceived(10.0, 1002.5);
        assert_eq!((q.obs.t_capture_s, q.obs.t_s, q.seq, q.src_t_us), (9.5, 10.0, 7, Some(9)));
        assert_eq!(q.stages_ms["total"], 3.0);
        assert_eq!(q.stages_ms["transport"], 250.0);
        assert_eq!(q.stages_ms["capture_to_receipt"], 500.0);
        assert_eq!(q.obs.contours, obs().contours);
        let e = StampedObservation::from_json("{\"header\": 1}").unwrap_err();
        assert!(e.starts_with("not a line observation"), "{e}");
    }

    #[test]
    fn the_authors_views_of_an_observation() {
        let o = obs();
        let l = detected_lines(&o);
        assert_eq!(l.data, vec![0.0, 2.0, 7.0, 2.0]);
        assert_eq!((l.layout.dim[0].size, l.layout.dim[1].size), (1, 4));
        assert_eq!(closest_point(&o), Some(Point { x: 4.5, y: 2.5, z: 0.0 }));
        let empty = LineObservation { mask_samples_px: vec![], contours: vec![], ..o.clone() };
        assert_eq!(closest_point(&empty), None);
        assert!(detected_lines(&empty).data.is_empty());

        let mut img = RgbImage::new(16, 8);
        img.data[0] = 10; // R of pixel (0, 0)
        let big = LineObservation { width_px: 16, height_px: 8, ..o.clone() };
        let m = map_overlay(
            Header::default(),
            &img,
            &LineObservation { mask_samples_px: vec![], contours: vec![], ..big.clone() },
        );
        assert_eq!((m.encoding.as_str(), m.step, m.data[2], m.data[0]), ("bgr8", 48, 10, 0), "RGB becomes BGR");
        let m = map_overlay(Header::default(), &img, &big);
        let px = |u: usize, v: usize| &m.data[(v * 16 + u) * 3..(v * 16 + u) * 3 + 3];
        assert_eq!(px(3, 2), &[0, 255, 255], "the segment in yellow");
        assert_eq!(px(0, 0), &[0, 200, 0], "a mask sample (a 4 px block) in green");
        assert_eq!(px(12, 7), &[0, 0, 0], "untouched");
        // a frame of another size is drawn without marks
        let m = map_overlay(Header::default(), &img, &o);
        assert!(m.data[3..].iter().all(|&b| b == 0));
    }
}
