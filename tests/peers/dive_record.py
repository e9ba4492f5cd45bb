"""Reads a cavepi dive record (a rosbag2 directory: metadata.yaml + one MCAP file) with two
readers cavepi did not write, and prints what each found as one JSON report.

- rosbags' AnyReader (the rosbag2 directory, its metadata.yaml, the ROS 2 Humble type store):
  every message deserialised, counted per topic; the camera frames decoded with OpenCV; the
  IMU quaternions' norms; the true tracking error and depth series; header stamps against log times.
- the `mcap` package with `mcap-ros2-support` (the MCAP file alone, decoding every message with
  the schema text stored in the file, not with a type store).

Usage: dive_record.py RECORD_DIR. Exits 1 when a reader fails or the two disagree.
"""

import json
import math
import sys
from pathlib import Path

import cv2
import numpy as np
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore


def stamp_ns(h):
    return h.stamp.sec * 1_000_000_000 + h.stamp.nanosec


def read_rosbags(d: Path, problems):
    out = {"topics": {}, "types": {}}
    truth_err = []
    truth_depth = []
    formats = set()
    quat_err = 0.0
    frames = []
    stamps_after_log = 0
    markers = 0
    first_log = last_log = None
    camera_at = {}
    paths = {}
    faults = []
    with AnyReader([d], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as r:
        out["types"] = {c.topic: c.msgtype for c in r.connections}
        for conn, t_ns, raw in r.messages():
            m = r.deserialize(raw, conn.msgtype)
            out["topics"][conn.topic] = out["topics"].get(conn.topic, 0) + 1
            first_log = t_ns if first_log is None else first_log
            last_log = t_ns
            if hasattr(m, "header") and stamp_ns(m.header) > t_ns:
                stamps_after_log += 1
            if conn.topic == "/down_camera/image_raw/compressed":
                formats.add(m.format)
                if m.format not in ("jpeg", "png"):
                    problems.append(f"camera format {m.format!r} at {t_ns} ns")
                img = cv2.imdecode(np.frombuffer(bytes(m.data), np.uint8), cv2.IMREAD_COLOR)
                if img is None:
                    problems.append(f"frame at {t_ns} ns does not decode")
                else:
                    frames.append([int(x) for x in img.shape] + [float(img.mean())])
            elif conn.topic == "/imu":
                q = m.orientation
                quat_err = max(quat_err, abs(math.sqrt(q.x**2 + q.y**2 + q.z**2 + q.w**2) - 1.0))
            elif conn.topic == "/truth/tracking_error_cm":
                truth_err.append(float(m.data))
            elif conn.topic == "/truth":
                truth_depth.append(json.loads(m.data)["depth_m"])
            elif conn.topic == "/truth/faults":
                faults.append(json.loads(m.data))
            elif conn.topic == "/truth/camera_ned_m":
                camera_at[stamp_ns(m.header)] = [m.point.x, m.point.y, m.point.z]
            elif conn.topic in ("/truth/camera_path", "/map/caveline"):
                p = m.poses[-1].pose.position
                paths[conn.topic] = {"frame_id": m.header.frame_id, "poses": len(m.poses), "last": [p.x, p.y, p.z],
                                     "pose_frames": sorted({q.header.frame_id for q in m.poses}),
                                     "camera_ned_m_then": camera_at.get(stamp_ns(m.header))}
            elif conn.topic == "/map/markers":
                markers += 1
                if m.type not in (2, 4) or m.header.frame_id != "down_camera":
                    problems.append(f"marker type {m.type} frame {m.header.frame_id!r}")
    out["frames"] = len(frames)
    out["frame_formats"] = sorted(formats)
    out["frame_shapes"] = sorted({tuple(f[:3]) for f in frames})
    out["frame_mean_min"] = min((f[3] for f in frames), default=None)
    out["frame_mean_max"] = max((f[3] for f in frames), default=None)
    out["quaternion_norm_max_error"] = quat_err
    out["truth_tracking_error_cm"] = truth_err
    out["truth_depth_m"] = truth_depth
    out["stamps_after_log_time"] = stamps_after_log
    out["markers"] = markers
    out["last_paths"] = paths
    out["faults"] = faults
    out["first_log_ns"] = first_log
    out["last_log_ns"] = last_log
    return out


def read_mcap(path: Path, problems):
    out = {"topics": {}, "schemas": {}, "decoded": 0}
    sonar = []
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        header = reader.get_header()
        out["profile"] = header.profile
        out["library"] = header.library
        summary = reader.get_summary()
        out["statistics_message_count"] = summary.statistics.message_count if summary and summary.statistics else None
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            out["topics"][channel.topic] = out["topics"].get(channel.topic, 0) + 1
            out["schemas"][channel.topic] = [schema.name, schema.encoding, channel.message_encoding]
            out["decoded"] += 1
            if channel.topic == "/sonar":
                sonar.append(float(decoded.range))
    out["sonar_m"] = [min(sonar), max(sonar)] if sonar else None
    return out


def main():
    d = Path(sys.argv[1])
    problems = []
    report = {}
    try:
        report["rosbags"] = read_rosbags(d, problems)
    except Exception as e:  # the report says which reader failed and why
        problems.append(f"rosbags: {type(e).__name__}: {e}")
    try:
        report["mcap"] = read_mcap(d / "dive_0.mcap", problems)
    except Exception as e:
        problems.append(f"mcap: {type(e).__name__}: {e}")
    if "rosbags" in report and "mcap" in report:
        if report["rosbags"]["topics"] != report["mcap"]["topics"]:
            problems.append("the two readers count different messages per topic")
    report["problems"] = problems
    print(json.dumps(report))
    sys.exit(1 if problems else 0)


if __name__ == "__main__":
    main()
