"""The byte-level reference for the ROS 2 messages cavepi sends: rosbags' CDR (Stores.ROS2_HUMBLE).

Reads a JSON list of cases {"type": "pkg/msg/Name", "value": {...}, "cdr": "hex"} (the value
as the Rust struct serialises to JSON, the bytes as cavepi's encoder writes them, without the
4-byte encapsulation header). For each: rosbags decodes the bytes (little-endian CDR header
prepended) and the fields must equal the value; rosbags encodes what it decoded and the bytes
must equal cavepi's, padding included. Prints a JSON report; exits 1 on any mismatch.
"""

import dataclasses
import json
import math
import sys

import numpy as np
from rosbags.typesys import Stores, get_typestore

CDR_LE = bytes([0, 1, 0, 0])


def plain(o, ts):
    """A rosbags message as JSON-like values (its message fields, not its constants)."""
    if isinstance(o, np.ndarray):
        return [plain(x, ts) for x in o.tolist()]
    if isinstance(o, (list, tuple)):
        return [plain(x, ts) for x in o]
    if dataclasses.is_dataclass(o):
        _consts, fields = ts.fielddefs[o.__msgtype__]
        return {name: plain(getattr(o, name), ts) for name, _ in fields}
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, (np.integer,)):
        return int(o)
    return o


def diff(path, want, got, out):
    """Differences between cavepi's value and rosbags' reading of its bytes."""
    if isinstance(want, dict):
        if not isinstance(got, dict) or set(want) != set(got):
            out.append(f"{path}: fields {sorted(want) if isinstance(want, dict) else want} vs {sorted(got) if isinstance(got, dict) else got}")
            return
        for k in want:
            diff(f"{path}.{k}", want[k], got[k], out)
    elif isinstance(want, list):
        if not isinstance(got, list) or len(want) != len(got):
            out.append(f"{path}: {len(want)} items vs {got!r:.80}")
            return
        for i, (w, g) in enumerate(zip(want, got)):
            diff(f"{path}[{i}]", w, g, out)
    elif isinstance(want, float) or isinstance(got, float):
        if not math.isclose(float(want), float(got), rel_tol=1e-6, abs_tol=0.0):
            out.append(f"{path}: {want} vs {got}")
    elif want != got:
        out.append(f"{path}: {want!r} vs {got!r}")


def main():
    cases = json.load(open(sys.argv[1]))
    ts = get_typestore(Stores.ROS2_HUMBLE)
    report, bad = [], 0
    for c in cases:
        ours = bytes.fromhex(c["cdr"])
        r = {"type": c["type"], "len": len(ours)}
        try:
            msg = ts.deserialize_cdr(CDR_LE + ours, c["type"])
            problems = []
            diff("", c["value"], plain(msg, ts), problems)
            theirs = bytes(ts.serialize_cdr(msg, c["type"]))
            if theirs[:4] != CDR_LE:
                problems.append(f"header {theirs[:4].hex()}")
            if theirs[4:] != ours:
                problems.append(f"bytes: rosbags {theirs[4:].hex()} cavepi {ours.hex()}")
        except Exception as e:  # a decode failure is a mismatch, reported with the rest
            problems = [f"{type(e).__name__}: {e}"]
        r["problems"] = problems
        bad += bool(problems)
        report.append(r)
    print(json.dumps({"cases": report, "mismatches": bad}))
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
