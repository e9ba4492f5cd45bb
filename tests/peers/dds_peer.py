"""A Cyclone DDS peer for the cavepi ROS 2 nodes, with the ROS 2 Humble types written out as
IDL structs here (no ROS install): topic `x` is `rt/x`, type `pkg/Name` is
`pkg::msg::dds_::Name_`, final extensibility, XCDR1 (what rmw_cyclonedds_cpp uses).

  perception --seconds S [--domain D]         read the perception node's topics; print what arrived
  control --template F --dds-s A --udp-s B --dds-again-s C --udp-port P [--ns auv1/]
                                  publish line_observation (the template re-stamped now) at
                                  5 Hz on DDS for A s, as UDP datagrams only for B s, on DDS
                                  again for C s (one garbage sample each way on the
                                  way); read the control node's topics; print them
  mission --seconds S --qr-arm-s Q [--qr-arm-for-s D]
                                  read the topics of a three-process mission (sitl --ros2 and
                                  both nodes); publish qr_info 1 (arm) at 2 Hz for D s (10)
                                  from Q s, as a diver holds a code up until the vehicle reacts

The last line of stdout is one JSON object: {"topics": {name: {"count": n, "last": {...}}}}.
"""

import argparse
import json
import socket
import sys
import time
from dataclasses import dataclass, field

from cyclonedds.core import Qos, Policy
from cyclonedds.domain import DomainParticipant
from cyclonedds.idl import IdlStruct
from cyclonedds.idl.types import int32, uint32, uint8, float32, float64, sequence, array
import cyclonedds.idl.annotations as annotate
from cyclonedds.pub import DataWriter
from cyclonedds.sub import DataReader
from cyclonedds.topic import Topic
from cyclonedds.util import duration


@dataclass
@annotate.final
class Time(IdlStruct, typename="builtin_interfaces::msg::dds_::Time_"):
    sec: int32
    nanosec: uint32


@dataclass
@annotate.final
class Header(IdlStruct, typename="std_msgs::msg::dds_::Header_"):
    stamp: Time
    frame_id: str


@dataclass
@annotate.final
class String_(IdlStruct, typename="std_msgs::msg::dds_::String_"):
    data: str


@dataclass
@annotate.final
class Int32(IdlStruct, typename="std_msgs::msg::dds_::Int32_"):
    data: int32


@dataclass
@annotate.final
class Float32(IdlStruct, typename="std_msgs::msg::dds_::Float32_"):
    data: float32


@dataclass
@annotate.final
class MultiArrayDimension(IdlStruct, typename="std_msgs::msg::dds_::MultiArrayDimension_"):
    label: str
    size: uint32
    stride: uint32


@dataclass
@annotate.final
class MultiArrayLayout(IdlStruct, typename="std_msgs::msg::dds_::MultiArrayLayout_"):
    dim: sequence[MultiArrayDimension]
    data_offset: uint32


@dataclass
@annotate.final
class Float32MultiArray(IdlStruct, typename="std_msgs::msg::dds_::Float32MultiArray_"):
    layout: MultiArrayLayout
    data: sequence[float32]


@dataclass
@annotate.final
class Point(IdlStruct, typename="geometry_msgs::msg::dds_::Point_"):
    x: float64
    y: float64
    z: float64


@dataclass
@annotate.final
class Quaternion(IdlStruct, typename="geometry_msgs::msg::dds_::Quaternion_"):
    x: float64
    y: float64
    z: float64
    w: float64


@dataclass
@annotate.final
class Vector3(IdlStruct, typename="geometry_msgs::msg::dds_::Vector3_"):
    x: float64
    y: float64
    z: float64


@dataclass
@annotate.final
class Image(IdlStruct, typename="sensor_msgs::msg::dds_::Image_"):
    header: Header
    height: uint32
    width: uint32
    encoding: str
    is_bigendian: uint8
    step: uint32
    data: sequence[uint8]


@dataclass
@annotate.final
class Range(IdlStruct, typename="sensor_msgs::msg::dds_::Range_"):
    header: Header
    radiation_type: uint8
    field_of_view: float32
    min_range: float32
    max_range: float32
    range: float32


@dataclass
@annotate.final
class Imu(IdlStruct, typename="sensor_msgs::msg::dds_::Imu_"):
    header: Header
    orientation: Quaternion
    orientation_covariance: array[float64, 9]
    angular_velocity: Vector3
    angular_velocity_covariance: array[float64, 9]
    linear_acceleration: Vector3
    linear_acceleration_covariance: array[float64, 9]


@dataclass
@annotate.final
class FluidPressure(IdlStruct, typename="sensor_msgs::msg::dds_::FluidPressure_"):
    header: Header
    fluid_pressure: float64
    variance: float64


QOS = Qos(
    Policy.Reliability.Reliable(duration(seconds=1)),
    Policy.Durability.Volatile,
    Policy.History.KeepLast(10),
    Policy.DataRepresentation(use_cdrv0_representation=True),
)


def summary(topic, m):
    """What the test checks of a sample (images: size and a checksum, not the pixels)."""
    if isinstance(m, Image):
        return {"stamp": [m.header.stamp.sec, m.header.stamp.nanosec], "frame_id": m.header.frame_id,
                "width": m.width, "height": m.height, "encoding": m.encoding, "step": m.step,
                "len": len(m.data), "sum": sum(m.data)}
    if isinstance(m, String_):
        return {"data": m.data}
    if isinstance(m, Float32MultiArray):
        return {"dims": [[d.label, d.size, d.stride] for d in m.layout.dim], "data": list(m.data)}
    if isinstance(m, Imu):
        o = m.orientation
        return {"stamp": [m.header.stamp.sec, m.header.stamp.nanosec], "frame_id": m.header.frame_id,
                "q": [o.x, o.y, o.z, o.w], "rates": [m.angular_velocity.x, m.angular_velocity.y, m.angular_velocity.z],
                "lin_cov0": m.linear_acceleration_covariance[0]}
    if isinstance(m, FluidPressure):
        return {"fluid_pressure": m.fluid_pressure}
    if isinstance(m, Range):
        return {"range": m.range, "fov": m.field_of_view}
    if isinstance(m, Point):
        return {"x": m.x, "y": m.y, "z": m.z}
    if isinstance(m, Float32):
        return {"data": m.data}
    return {"repr": repr(m)}


class Readers:
    def __init__(self, dp, topics, ns=""):
        self.readers = {name: DataReader(dp, Topic(dp, "rt/" + ns + name, t), qos=QOS) for name, t in topics}
        self.seen = {name: {"count": 0, "values": [], "last": None} for name, _ in topics}

    def poll(self):
        for name, r in self.readers.items():
            for m in r.take(N=100):
                if type(m).__name__ == "InvalidSample":
                    continue  # a writer went away: no data
                s = self.seen[name]
                s["count"] += 1
                s["last"] = summary(name, m)
                if isinstance(m, String_) and name not in ("line_observation", "sitl/truth"):
                    if m.data not in s["values"]:
                        s["values"].append(m.data)

    def report(self):
        print(json.dumps({"topics": self.seen}), flush=True)


def perception(a):
    dp = DomainParticipant(a.domain)
    rs = Readers(dp, [("line_observation", String_), ("detected_lines", Float32MultiArray),
                      ("closest_point", Point), ("map", Image), ("down_camera/image_raw", Image),
                      ("front_camera/image_raw", Image)])
    end = time.time() + a.seconds
    while time.time() < end:
        rs.poll()
        time.sleep(0.01)
    rs.report()


def control(a):
    template = json.load(open(a.template))
    dp = DomainParticipant(a.domain)
    writer = DataWriter(dp, Topic(dp, "rt/" + a.ns + "line_observation", String_), qos=QOS)
    qr = DataWriter(dp, Topic(dp, "rt/" + a.ns + "qr_info", Int32), qos=QOS)
    rs = Readers(dp, [("phase", String_), ("angle", Float32), ("state", String_), ("waypoints", Point),
                      ("depth_m", Float32), ("pressure", FluidPressure), ("imu", Imu)], a.ns)
    udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    t0 = time.time()
    seq = 0
    sent = {"dds": 0, "udp": 0, "qr": []}
    next_send = t0
    total = a.dds_s + a.udp_s + a.dds_again_s
    while time.time() - t0 < total:
        now = time.time()
        if now >= next_send:
            next_send += 0.2
            seq += 1
            msg = dict(template)
            sec, nsec = int(now), int((now % 1) * 1e9)
            msg["header"] = {"stamp": {"sec": sec, "nanosec": nsec}, "frame_id": "down_camera"}
            msg["done"] = {"sec": sec, "nanosec": nsec}
            msg["seq"] = seq
            el = now - t0
            # the diver: "1" (arm) from --qr-arm-s for 2 s (until discovery surely matched), then
            # "0" (disarm) in the last second
            code = 1 if a.qr_arm_s <= el < a.qr_arm_s + 2 else 0 if el >= total - 1 else None
            if code is not None:
                qr.write(Int32(data=code))
                sent["qr"].append(code)
            if seq == 10:
                writer.write(String_(data="not an observation"))  # the node must log it, not fail
            if seq == 5 * int(a.dds_s) + 5:
                udp.sendto(b"\xff not json", ("127.0.0.1", a.udp_port))
            if a.dds_s <= el < a.dds_s + a.udp_s:
                body = json.dumps({"type": "line_observation", "data": msg}).encode()
                udp.sendto(body, ("127.0.0.1", a.udp_port))
                sent["udp"] += 1
            else:
                writer.write(String_(data=json.dumps(msg)))
                sent["dds"] += 1
        rs.poll()
        time.sleep(0.005)
    rs.poll()
    print(json.dumps({"sent": sent}), flush=True)
    rs.report()


def mission(a):
    """Watches a mission flown by the three processes, and arms the vehicle as a diver would."""
    dp = DomainParticipant(a.domain)
    qr = DataWriter(dp, Topic(dp, "rt/qr_info", Int32), qos=QOS)
    rs = Readers(dp, [("angle", Float32), ("state", String_), ("phase", String_), ("map", Image),
                      ("sitl/down_camera/image_raw", Image), ("line_observation", String_),
                      ("sitl/truth", String_)])
    t0 = time.time()
    sent, next_qr = [], t0 + a.qr_arm_s
    while time.time() - t0 < a.seconds:
        now = time.time()
        if a.qr_arm_s <= now - t0 < a.qr_arm_s + a.qr_arm_for_s and now >= next_qr:
            next_qr += 0.5
            qr.write(Int32(data=1))
            sent.append(1)
        rs.poll()
        time.sleep(0.01)
    rs.poll()
    print(json.dumps({"sent": {"qr": sent}}), flush=True)
    rs.report()


def main():
    p = argparse.ArgumentParser()
    sub = p.add_subparsers(dest="mode", required=True)
    pp = sub.add_parser("perception")
    pp.add_argument("--seconds", type=float, required=True)
    pc = sub.add_parser("control")
    pc.add_argument("--template", required=True)
    pc.add_argument("--dds-s", type=float, required=True)
    pc.add_argument("--udp-s", type=float, required=True)
    pc.add_argument("--dds-again-s", type=float, required=True)
    pc.add_argument("--udp-port", type=int, required=True)
    pc.add_argument("--qr-arm-s", type=float, required=True)
    pc.add_argument("--ns", default="", help="the nodes' namespace as a topic prefix, e.g. auv1/")
    pm = sub.add_parser("mission")
    pm.add_argument("--seconds", type=float, required=True)
    pm.add_argument("--qr-arm-s", type=float, required=True)
    pm.add_argument("--qr-arm-for-s", type=float, default=10.0)
    for q in (pp, pc, pm):
        q.add_argument("--domain", type=int, default=0)
    a = p.parse_args()
    {"perception": perception, "control": control, "mission": mission}[a.mode](a)


if __name__ == "__main__":
    sys.exit(main())
