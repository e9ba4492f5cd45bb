//! ROS 2 Humble messages as serde structs whose field order and types match the `.msg`
//! definitions, so the CDR that RustDDS writes is the CDR `rclcpp`/`rclpy` write (the 4-byte
//! encapsulation header is added by the middleware, not here).
//!
//! CDR (XCDR1, little-endian on our side): each primitive aligned to its size from the start of
//! the payload; a string is a u32 length counting the NUL, the bytes and the NUL; a sequence is
//! a u32 count then the elements; a fixed array (`float64[9]`) is the elements only.
//!
//! Frames and units follow the names: [`Imu`] carries the body FRD attitude relative to NED
//! (ArduSub's convention, not REP 103's ENU / FLU), rad and rad/s; [`Range`] m; [`FluidPressure`]
//! Pa.

use serde::{Deserialize, Serialize};

/// The ROS 2 type of a message: package and name (`std_msgs`, `Float32`). On the DDS wire the
/// type is `<package>::msg::dds_::<Name>_`.
pub trait RosType {
    /// The package.
    const PACKAGE: &'static str;
    /// The message name.
    const NAME: &'static str;
}

macro_rules! ros_type {
    ($t:ty, $pkg:literal, $name:literal) => {
        impl RosType for $t {
            const PACKAGE: &'static str = $pkg;
            const NAME: &'static str = $name;
        }
    };
}

/// `builtin_interfaces/Time`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct Time {
    /// Seconds since the UNIX epoch.
    pub sec: i32,
    /// Nanoseconds within the second, 0..1e9.
    pub nanosec: u32,
}

impl Time {
    /// Seconds since the UNIX epoch, as a float.
    pub fn as_secs_f64(&self) -> f64 {
        self.sec as f64 + self.nanosec as f64 * 1e-9
    }

    /// The time `unix_s` seconds after the epoch (rounded down to the nanosecond).
    pub fn from_secs_f64(unix_s: f64) -> Self {
        let sec = unix_s.floor();
        let nanosec = (((unix_s - sec) * 1e9) as u32).min(999_999_999);
        Self { sec: sec as i32, nanosec }
    }

    /// The system clock now.
    pub fn now() -> Self {
        let d = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap_or_default();
        Self { sec: d.as_secs() as i32, nanosec: d.subsec_nanos() }
    }
}

/// `std_msgs/Header`.
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct Header {
    /// When the data was taken.
    pub stamp: Time,
    /// The frame the data is in.
    pub frame_id: String,
}

/// `std_msgs/Float32`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Float32 {
    /// The value.
    pub data: f32,
}

/// `std_msgs/Int32`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct Int32 {
    /// The value.
    pub data: i32,
}

/// `std_msgs/String`.
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct StringMsg {
    /// The text (UTF-8).
    pub data: String,
}

/// `std_msgs/MultiArrayDimension`.
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct MultiArrayDimension {
    /// The dimension's name.
    pub label: String,
    /// Its length.
    pub size: u32,
    /// Elements spanned by one step of the enclosing dimension.
    pub stride: u32,
}

/// `std_msgs/MultiArrayLayout`.
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct MultiArrayLayout {
    /// Outermost dimension first.
    pub dim: Vec<MultiArrayDimension>,
    /// Padding elements at the front of `data`.
    pub data_offset: u32,
}

/// `std_msgs/Float32MultiArray`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Float32MultiArray {
    /// The layout of `data`.
    pub layout: MultiArrayLayout,
    /// The values, row-major.
    pub data: Vec<f32>,
}

/// `geometry_msgs/Point`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Point {
    /// x.
    pub x: f64,
    /// y.
    pub y: f64,
    /// z.
    pub z: f64,
}

/// `geometry_msgs/Quaternion`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Quaternion {
    /// x.
    pub x: f64,
    /// y.
    pub y: f64,
    /// z.
    pub z: f64,
    /// w.
    pub w: f64,
}

/// `geometry_msgs/Vector3`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Vector3 {
    /// x.
    pub x: f64,
    /// y.
    pub y: f64,
    /// z.
    pub z: f64,
}

/// `sensor_msgs/Image`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Image {
    /// Capture time and camera frame.
    pub header: Header,
    /// Rows, px.
    pub height: u32,
    /// Columns, px.
    pub width: u32,
    /// Pixel encoding (`rgb8`, `bgr8`, `mono8`).
    pub encoding: String,
    /// 1 when multi-byte pixels are big-endian.
    pub is_bigendian: u8,
    /// Bytes per row.
    pub step: u32,
    /// `step * height` bytes.
    #[serde(with = "bytes")]
    pub data: Vec<u8>,
}

/// `sensor_msgs/Range` (Humble: no `variance`).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Range {
    /// When the ranger answered.
    pub header: Header,
    /// [`Range::ULTRASOUND`] or [`Range::INFRARED`].
    pub radiation_type: u8,
    /// Arc of the beam, rad.
    pub field_of_view: f32,
    /// Shortest range reported, m.
    pub min_range: f32,
    /// Longest range reported, m.
    pub max_range: f32,
    /// The range, m.
    pub range: f32,
}

impl Range {
    /// Sound (a sonar).
    pub const ULTRASOUND: u8 = 0;
    /// Light.
    pub const INFRARED: u8 = 1;
}

/// `sensor_msgs/Imu`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Imu {
    /// When the attitude was measured.
    pub header: Header,
    /// The attitude.
    pub orientation: Quaternion,
    /// Row-major 3x3 (roll, pitch, yaw), rad^2; `[0] = -1` when unknown.
    pub orientation_covariance: [f64; 9],
    /// Body rates, rad/s.
    pub angular_velocity: Vector3,
    /// Row-major 3x3, (rad/s)^2.
    pub angular_velocity_covariance: [f64; 9],
    /// Acceleration, m/s^2.
    pub linear_acceleration: Vector3,
    /// Row-major 3x3; `[0] = -1` when not measured.
    pub linear_acceleration_covariance: [f64; 9],
}

/// `sensor_msgs/FluidPressure`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct FluidPressure {
    /// When the pressure was measured.
    pub header: Header,
    /// Absolute pressure, Pa.
    pub fluid_pressure: f64,
    /// Pa^2; 0 when unknown.
    pub variance: f64,
}

ros_type!(Time, "builtin_interfaces", "Time");
ros_type!(Header, "std_msgs", "Header");
ros_type!(Float32, "std_msgs", "Float32");
ros_type!(Int32, "std_msgs", "Int32");
ros_type!(StringMsg, "std_msgs", "String");
ros_type!(Float32MultiArray, "std_msgs", "Float32MultiArray");
ros_type!(Point, "geometry_msgs", "Point");
ros_type!(Image, "sensor_msgs", "Image");
ros_type!(Range, "sensor_msgs", "Range");
ros_type!(Imu, "sensor_msgs", "Imu");
ros_type!(FluidPressure, "sensor_msgs", "FluidPressure");

/// `uint8[]` as one length and the raw bytes (serde's default writes a byte at a time).
pub(crate) mod bytes {
    use serde::{Deserializer, Serializer};

    pub fn serialize<S: Serializer>(v: &[u8], s: S) -> Result<S::Ok, S::Error> {
        s.serialize_bytes(v)
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<u8>, D::Error> {
        struct V;
        impl<'de> serde::de::Visitor<'de> for V {
            type Value = Vec<u8>;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("a byte sequence")
            }
            fn visit_bytes<E: serde::de::Error>(self, v: &[u8]) -> Result<Vec<u8>, E> {
                Ok(v.to_vec())
            }
            fn visit_byte_buf<E: serde::de::Error>(self, v: Vec<u8>) -> Result<Vec<u8>, E> {
                Ok(v)
            }
            fn visit_seq<A: serde::de::SeqAccess<'de>>(self, mut a: A) -> Result<Vec<u8>, A::Error> {
                let mut out = Vec::with_capacity(a.size_hint().unwrap_or(0));
                while let Some(b) = a.next_element()? {
                    out.push(b);
                }
                Ok(out)
            }
        }
        d.deserialize_byte_buf(V)
    }
}

#[cfg(test)]
mod tests {
    //! Each message against bytes written out by hand from the `.msg` definition and the CDR
    //! rules in the module docs (payload only, little-endian).
    use super::*;
    use byteorder::LittleEndian;

    fn hex(s: &str) -> Vec<u8> {
        let s: String = s.split_whitespace().collect();
        (0..s.len()).step_by(2).map(|i| u8::from_str_radix(&s[i..i + 2], 16).unwrap()).collect()
    }

    /// `v` encodes to `bytes`, and `bytes` decodes to `v` using all of them.
    fn check<T>(v: &T, bytes: &[u8])
    where
        T: Serialize + for<'de> Deserialize<'de> + PartialEq + std::fmt::Debug,
    {
        let got = cdr_encoding::to_vec::<T, LittleEndian>(v).unwrap();
        assert_eq!(got, bytes, "{v:?}:\n got {got:02x?}\nwant {bytes:02x?}");
        let (back, used) = cdr_encoding::from_bytes::<T, LittleEndian>(bytes).unwrap();
        assert_eq!(&back, v);
        assert_eq!(used, bytes.len());
    }

    fn header(sec: i32, nanosec: u32, frame: &str) -> Header {
        Header { stamp: Time { sec, nanosec }, frame_id: frame.into() }
    }

    #[test]
    fn scalars_and_strings() {
        check(&Float32 { data: 1.5 }, &hex("0000c03f"));
        check(&Int32 { data: -2 }, &hex("feffffff"));
        // length 3 counts the NUL
        check(&StringMsg { data: "hi".into() }, &hex("03000000 686900"));
        check(&StringMsg { data: String::new() }, &hex("01000000 00"));
        check(&Time { sec: 1_700_000_000, nanosec: 5 }, &hex("00f15365 05000000"));
        check(&header(1, 2, "ab"), &hex("01000000 02000000 03000000 616200"));
        check(&Point { x: 1.0, y: -2.0, z: 0.5 }, &hex("000000000000f03f 00000000000000c0 000000000000e03f"));
    }

    #[test]
    fn float32_multi_array() {
        let m = Float32MultiArray {
            layout: MultiArrayLayout {
                dim: vec![MultiArrayDimension { label: "x".into(), size: 2, stride: 2 }],
                data_offset: 0,
            },
            data: vec![1.0, 2.0],
        };
        // dim count | label "x\0" + 2 pad | size | stride | data_offset | data count | data
        check(&m, &hex("01000000 02000000 7800 0000 02000000 02000000 00000000 02000000 0000803f 00000040"));
    }

    #[test]
    fn image() {
        let m = Image {
            header: header(3, 4, "c"),
            height: 1,
            width: 2,
            encoding: "rgb8".into(),
            is_bigendian: 0,
            step: 6,
            data: vec![1, 2, 3, 4, 5, 6],
        };
        // stamp | frame_id "c\0" + 2 pad | height | width | "rgb8\0" | is_bigendian + 2 pad | step | data
        check(
            &m,
            &hex("03000000 04000000 02000000 6300 0000 01000000 02000000 05000000 7267623800 00 0000 \
                 06000000 06000000 010203040506"),
        );
    }

    #[test]
    fn range() {
        let m = Range {
            header: header(0, 0, ""),
            radiation_type: Range::ULTRASOUND,
            field_of_view: 0.5,
            min_range: 0.5,
            max_range: 50.0,
            range: 1.25,
        };
        // stamp | "" (length 1, NUL) | radiation_type + 2 pad | fov | min | max | range
        check(&m, &hex("00000000 00000000 01000000 00 00 0000 0000003f 0000003f 00004842 0000a03f"));
    }

    #[test]
    fn fluid_pressure_and_imu_align_their_doubles_to_eight() {
        let m = FluidPressure { header: header(0, 0, ""), fluid_pressure: 1.0, variance: 0.0 };
        // stamp | "" | 3 pad to offset 16 | fluid_pressure | variance
        check(&m, &hex("00000000 00000000 01000000 00 000000 000000000000f03f 0000000000000000"));

        let mut imu = Imu { header: header(0, 0, ""), ..Default::default() };
        imu.orientation.w = 1.0;
        imu.orientation_covariance[0] = -1.0;
        imu.angular_velocity.z = 2.0;
        imu.linear_acceleration_covariance[0] = -1.0;
        let mut want = hex("00000000 00000000 01000000 00 000000");
        let f = |v: f64| v.to_le_bytes().to_vec();
        for v in [0.0, 0.0, 0.0, 1.0] {
            want.extend(f(v)); // orientation x y z w
        }
        want.extend(f(-1.0));
        want.extend([0u8; 64]); // orientation_covariance, no length
        want.extend([f(0.0), f(0.0), f(2.0)].concat()); // angular_velocity
        want.extend([0u8; 72]);
        want.extend([0u8; 24]); // linear_acceleration
        want.extend(f(-1.0));
        want.extend([0u8; 64]);
        assert_eq!(want.len(), 16 + 32 + 72 + 24 + 72 + 24 + 72);
        check(&imu, &want);
    }

    #[test]
    fn a_truncated_payload_is_an_error() {
        let bytes = hex("03000000 686900");
        assert!(cdr_encoding::from_bytes::<StringMsg, LittleEndian>(&bytes[..5]).is_err());
    }

    #[test]
    fn time_converts_both_ways() {
        let t = Time::from_secs_f64(1_700_000_000.25);
        assert_eq!(t, Time { sec: 1_700_000_000, nanosec: 250_000_000 });
        assert_eq!(t.as_secs_f64(), 1_700_000_000.25);
    }
}
