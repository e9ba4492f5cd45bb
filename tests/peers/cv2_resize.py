#!/usr/bin/env python3
"""cv2.resize(INTER_LINEAR) on raw images, for crates/cavepi-onnx/tests/resize_peer.rs.

Usage: cv2_resize.py DIR. DIR holds NAME.raw (uint8, H x W x C) and NAME.json
({"w":, "h":, "c":, "dw":, "dh":}); writes NAME.out.raw (dh x dw x c).
"""
import glob, json, os, sys

import cv2
import numpy as np

for meta in sorted(glob.glob(os.path.join(sys.argv[1], "*.json"))):
    m = json.load(open(meta))
    base = meta[:-5]
    a = np.fromfile(base + ".raw", dtype=np.uint8).reshape(m["h"], m["w"], m["c"]) if m["c"] > 1 else \
        np.fromfile(base + ".raw", dtype=np.uint8).reshape(m["h"], m["w"])
    out = cv2.resize(a, (m["dw"], m["dh"]))  # INTER_LINEAR, the default, as the authors call it
    np.ascontiguousarray(out).tofile(base + ".out.raw")
print(cv2.__version__)
