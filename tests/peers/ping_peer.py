#!/usr/bin/env python3
"""brping peer for cavepi-ping: Blue Robotics' Python client reads our Ping1D emulator.

Connects brping's Ping1D over UDP to HOST:PORT, runs initialize() (protocol_version via
general_request, then general_info via a legacy empty-payload request), reads get_distance()
COUNT times, then one distance_simple and get_general_info() once, and prints one JSON object
on stdout:

    {"initialized": bool, "distances": [dict | null, ...],
     "distance_simple": {"message_id": int, "fields": [int, ...]} | null,
     "general_info": dict | null}

distance_simple (1211) is read with legacyRequest and reported as brping decoded it, field
values in order: brping 0.2.5's merged message table maps id 1211 to S500's `altitude`
(altitude_mm u32, quality u8, the same layout), so Ping1D.get_distance_simple() returns the
stale `_distance` / `_confidence` of the previous `distance` instead of the new reply.

brping's own prints ("Opening ...") go to stderr. Exit 0 when initialize() succeeded, 1 when
not, 3 when brping is not importable (install: .venv/bin/pip install bluerobotics-ping==0.2.5).
Driven by crates/cavepi-ping/tests/brping_peer.rs.
"""
import argparse
import contextlib
import json
import sys


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, required=True)
    ap.add_argument("--count", type=int, default=5)
    args = ap.parse_args()
    try:
        from brping import Ping1D, definitions
    except ImportError as e:
        print(json.dumps({"error": f"brping not importable: {e}"}))
        return 3

    out = {"initialized": False, "distances": [], "distance_simple": None, "general_info": None}
    with contextlib.redirect_stdout(sys.stderr):
        p = Ping1D()
        p.connect_udp(args.host, args.port)
        out["initialized"] = bool(p.initialize())
        if out["initialized"]:
            out["distances"] = [p.get_distance() for _ in range(args.count)]
            m = p.legacyRequest(definitions.PING1D_DISTANCE_SIMPLE)
            if m is not None:
                fields = [getattr(m, name) for name in m.payload_field_names]
                out["distance_simple"] = {"message_id": m.message_id, "fields": fields}
            out["general_info"] = p.get_general_info()
    print(json.dumps(out))
    return 0 if out["initialized"] else 1


if __name__ == "__main__":
    sys.exit(main())
