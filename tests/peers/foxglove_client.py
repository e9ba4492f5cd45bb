"""A Foxglove WebSocket client (Python `websockets`, subprotocol foxglove.sdk.v1) against a
live cavepi view: reads serverInfo, the channels' advertisements, subscribes to the depth and
the down camera, and decodes the binary message frames with `mcap-ros2-support`'s CDR decoder
built from the schema text each advertisement carries (not from a type store).

Usage: foxglove_client.py ws://HOST:PORT N_IMAGES N_DEPTHS (N_DEPTHS 0: the depth need not be
advertised). Prints one JSON report; exits 1 on a protocol error or when the messages do not
decode.
"""

import asyncio
import json
import struct
import sys

import cv2
import numpy as np
import websockets
from mcap.records import Schema
from mcap_ros2.decoder import DecoderFactory

WANT = {"/depth_m": "std_msgs/msg/Float32", "/down_camera/image_raw/compressed": "sensor_msgs/msg/CompressedImage"}


async def main(url, n_images, n_depths):
    report = {"server_info": None, "advertised": {}, "subprotocol": None, "images": [], "depths": [], "problems": []}
    factory = DecoderFactory()
    decoders = {}  # subscription id -> (topic, decoder)
    async with websockets.connect(url, subprotocols=["foxglove.sdk.v1"], max_size=None, open_timeout=20) as ws:
        report["subprotocol"] = ws.subprotocol
        next_sub = 1
        while len(report["images"]) < n_images or len(report["depths"]) < n_depths:
            msg = await asyncio.wait_for(ws.recv(), timeout=60)
            if isinstance(msg, str):
                m = json.loads(msg)
                if m["op"] == "serverInfo":
                    report["server_info"] = {"name": m.get("name"), "capabilities": m.get("capabilities")}
                elif m["op"] == "advertise":
                    subs = []
                    for ch in m["channels"]:
                        report["advertised"][ch["topic"]] = [ch["schemaName"], ch.get("schemaEncoding"), ch["encoding"]]
                        if ch["topic"] in WANT:
                            schema = Schema(id=ch["id"], name=ch["schemaName"], encoding=ch["schemaEncoding"], data=ch["schema"].encode())
                            decoders[next_sub] = (ch["topic"], factory.decoder_for(ch["encoding"], schema))
                            subs.append({"id": next_sub, "channelId": ch["id"]})
                            next_sub += 1
                    if subs:
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                continue
            if not msg or msg[0] != 1:  # 1: message data
                continue
            sub, log_ns = struct.unpack_from("<IQ", msg, 1)
            topic, decode = decoders[sub]
            value = decode(msg[13:])
            if topic == "/depth_m":
                report["depths"].append([log_ns, float(value.data)])
            else:
                img = cv2.imdecode(np.frombuffer(bytes(value.data), np.uint8), cv2.IMREAD_COLOR)
                if img is None:
                    report["problems"].append(f"image at {log_ns} ns does not decode ({value.format})")
                else:
                    report["images"].append([log_ns, value.format, list(img.shape), float(img.mean())])
    for topic, schema in WANT.items():
        if topic == "/depth_m" and n_depths == 0:
            continue  # a host without the autonomy (the twin as a vehicle) has no depth to send
        if report["advertised"].get(topic, [None])[0] != schema:
            report["problems"].append(f"{topic} advertised as {report['advertised'].get(topic)}")
    return report


if __name__ == "__main__":
    try:
        r = asyncio.run(main(sys.argv[1], int(sys.argv[2]), int(sys.argv[3])))
    except Exception as e:  # the report names the failure
        r = {"problems": [f"{type(e).__name__}: {e}"]}
    print(json.dumps(r))
    sys.exit(1 if r["problems"] else 0)
