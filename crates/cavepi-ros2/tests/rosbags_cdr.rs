//! Every message type the nodes send or read and the dive records hold, encoded as RustDDS puts it on the wire (the
//! `cdr-encoding` serializer, little-endian, after the 4-byte encapsulation header), checked
//! against rosbags' CDR for ROS 2 Humble (`tests/peers/rosbags_cdr.py`, pip `rosbags`): rosbags
//! must decode our bytes to our values, and encode them to our bytes, padding included. The
//! samples have odd-length strings before aligned fields, so a wrong alignment shows.

use byteorder::LittleEndian;
use cavepi_ros2::msg::{
    Float32, Float32MultiArray, FluidPressure, Header, Image, Imu, Int32, MultiArrayDimension, MultiArrayLayout, Point,
    Quaternion, Range, RosType, StringMsg, Time, Vector3,
};
use cavepi_ros2::record::{enu_path, ColorRgba, CompressedImage, Duration, ImageMarker, NavPath, PointStamped};
use serde::Serialize;
use serde_json::{json, Value};
use std::path::Path;
use std::process::Command;

fn case<M: RosType + Serialize>(m: &M) -> Value {
    let bytes = cdr_encoding::to_vec::<M, LittleEndian>(m).unwrap();
    let hex: String = bytes.iter().map(|b| format!("{b:02x}")).collect();
    let value = serde_json::to_value(m).unwrap();
    json!({ "type": format!("{}/msg/{}", M::PACKAGE, M::NAME), "value": value, "cdr": hex })
}

fn header(frame: &str) -> Header {
    Header { stamp: Time { sec: 1_797_930_971, nanosec: 107_573_986 }, frame_id: frame.into() }
}

fn cases() -> Vec<Value> {
    let cov = |k: f64| std::array::from_fn::<f64, 9, _>(|i| k + i as f64 * 0.25);
    vec![
        case(&Float32 { data: 0.1 }),
        case(&Float32 { data: -37.5 }),
        case(&Int32 { data: 1 }),
        case(&Int32 { data: -2 }),
        case(&StringMsg { data: "straight".into() }),
        case(&StringMsg { data: String::new() }),
        case(&StringMsg { data: r#"{"header":{"stamp":{"sec":1,"nanosec":2}},"seq":7,"é":"ü"}"#.into() }),
        case(&Point { x: 76.5, y: -36.0, z: 0.0 }),
        case(&Float32MultiArray {
            layout: MultiArrayLayout {
                dim: vec![
                    MultiArrayDimension { label: "lines".into(), size: 2, stride: 8 },
                    MultiArrayDimension { label: "xyxy".into(), size: 4, stride: 4 },
                ],
                data_offset: 0,
            },
            data: vec![1.0, 2.5, -3.0, 160.0, 0.0, 0.5, 7.25, 120.0],
        }),
        case(&Float32MultiArray::default()),
        case(&Image {
            header: header("down_camera"),
            height: 2,
            width: 3,
            encoding: "bgr8".into(),
            is_bigendian: 0,
            step: 9,
            data: (0..18).map(|i| (i * 13 % 256) as u8).collect(),
        }),
        case(&Range {
            header: header("sonar"),
            radiation_type: Range::ULTRASOUND,
            field_of_view: 0.436,
            min_range: 0.3,
            max_range: 100.0,
            range: 1.234,
        }),
        case(&Imu {
            header: header("base_link_frd"),
            orientation: Quaternion { x: 0.01, y: -0.02, z: 0.3, w: 0.95 },
            orientation_covariance: cov(1.0),
            angular_velocity: Vector3 { x: 0.1, y: -0.2, z: 0.05 },
            angular_velocity_covariance: cov(2.0),
            linear_acceleration: Vector3 { x: 0.0, y: 0.0, z: 9.81 },
            linear_acceleration_covariance: [-1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        }),
        case(&FluidPressure { header: header("pressure"), fluid_pressure: 105_583.496, variance: 0.0 }),
        case(&CompressedImage {
            header: header("down_camera"),
            format: "jpeg".into(),
            data: vec![0xff, 0xd8, 7, 0xff, 0xd9],
        }),
        case(&PointStamped { header: header("ned"), point: Point { x: 1.5, y: -2.25, z: 0.75 } }),
        case(&enu_path(header("map"), &[[1.0, 2.0, 3.0], [-0.5, 4.25, 0.125]])),
        case(&NavPath { header: header("map"), poses: vec![] }),
        case(&ImageMarker {
            header: header("down_camera"),
            ns: "line".into(),
            id: 1,
            kind: ImageMarker::LINE_LIST,
            action: 0,
            position: Point { x: 3.0, y: 4.0, z: 0.0 },
            scale: 2.0,
            outline_color: ColorRgba { r: 1.0, g: 1.0, b: 0.0, a: 1.0 },
            filled: 1,
            fill_color: ColorRgba { r: 0.0, g: 0.5, b: 0.25, a: 0.125 },
            lifetime: Duration { sec: 1, nanosec: 500 },
            points: vec![Point { x: 10.5, y: 20.0, z: 0.0 }, Point { x: 300.0, y: 410.25, z: 0.0 }],
            outline_colors: vec![ColorRgba { r: 0.5, g: 0.25, b: 0.125, a: 1.0 }],
        }),
    ]
}

#[test]
#[ignore = "peer: rosbags (Python); the test script runs it with --release -- --include-ignored"]
fn rosbags_reads_and_writes_every_message_as_we_do() {
    let python = cavepi_testkit::peer_python(env!("CARGO_MANIFEST_DIR"), "rosbags", "rosbags==0.11.9");
    let dir = cavepi_testkit::temp_dir("rosbags-cdr");
    let path = dir.join("cases.json");
    let cases = cases();
    std::fs::write(&path, serde_json::to_string(&cases).unwrap()).unwrap();
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/peers/rosbags_cdr.py");
    let out = Command::new(&python).arg(&script).arg(&path).output().expect("run the rosbags peer");
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    let report: Value = serde_json::from_str(stdout.trim())
        .unwrap_or_else(|e| panic!("the peer printed no report ({e}):\n{stdout}\n{stderr}"));
    let checked = report["cases"].as_array().unwrap();
    assert_eq!(checked.len(), cases.len(), "{report}");
    for c in checked {
        assert_eq!(c["problems"], json!([]), "{}: {}", c["type"], c["problems"]);
    }
    assert!(out.status.success(), "{stdout}\n{stderr}");
    // every type the nodes put on the wire or read is among the cases
    let types: std::collections::BTreeSet<&str> = checked.iter().map(|c| c["type"].as_str().unwrap()).collect();
    for t in [
        "std_msgs/msg/Float32",
        "std_msgs/msg/Int32",
        "std_msgs/msg/String",
        "std_msgs/msg/Float32MultiArray",
        "geometry_msgs/msg/Point",
        "sensor_msgs/msg/Image",
        "sensor_msgs/msg/Range",
        "sensor_msgs/msg/Imu",
        "sensor_msgs/msg/FluidPressure",
        "sensor_msgs/msg/CompressedImage",
        "geometry_msgs/msg/PointStamped",
        "nav_msgs/msg/Path",
        "visualization_msgs/msg/ImageMarker",
    ] {
        assert!(types.contains(t), "{t} not checked");
    }
    let _ = std::fs::remove_dir_all(&dir);
}
