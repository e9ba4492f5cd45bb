#!/usr/bin/env python3
"""OpenCV peer for cavepi-perception: the reference `postprocess` chain from the mask on.

For every binary PGM (P5) in DIR, runs exactly what /work/shared/peers/reference_pipeline.py
does after the mask:

  cv2.Canny(mask, 50, 150) -> cv2.findContours(RETR_EXTERNAL, CHAIN_APPROX_SIMPLE)
  -> sorted by cv2.boundingRect(c)[0], reverse=True -> np.polyfit(x, y, 1) line for every
  contour of >= 5 points -> cv2.moments centroids for contours with m00 != 0

and also reports, per contour, its points, bounding box, the moments centroid (or null) and
the mean of its points, and (as "mask_contours") the unsorted external contours of the mask
itself. Prints one JSON document on stdout.

Usage:
  opencv_contours.py DIR [--edges-out DIR2] [--specks-out DIR3 --speck-min N] [--threads N]
With --edges-out the Canny edge map of each input is written there as NAME (P5 PGM), so a
caller can compare edge maps pixel by pixel. With --specks-out each mask is written there
with its 8-connected components of fewer than N pixels cleared
(cv2.connectedComponentsWithStats), the speck filter's peer. --threads N calls cv2.setNumThreads(N) first
(default: OpenCV's default, as the reference runs).
Needs: pip install numpy opencv-python-headless
"""
import argparse, glob, json, os, sys, warnings

import cv2
import numpy as np


def read_pgm(path):
    with open(path, "rb") as f:
        data = f.read()
    # Header: "P5", width, height, maxval, each separated by whitespace, one byte after.
    fields, pos = [], 0
    while len(fields) < 4:
        while data[pos:pos + 1].isspace():
            pos += 1
        if data[pos:pos + 1] == b"#":
            while data[pos:pos + 1] not in (b"\n", b""):
                pos += 1
            continue
        start = pos
        while not data[pos:pos + 1].isspace():
            pos += 1
        fields.append(data[start:pos])
    if fields[0] != b"P5" or int(fields[3]) != 255:
        raise ValueError(f"{path}: not an 8-bit P5 PGM")
    w, h = int(fields[1]), int(fields[2])
    pix = np.frombuffer(data[pos + 1:pos + 1 + w * h], dtype=np.uint8)
    return pix.reshape(h, w).copy()


def write_pgm(path, img):
    h, w = img.shape
    with open(path, "wb") as f:
        f.write(b"P5\n%d %d\n255\n" % (w, h))
        f.write(np.ascontiguousarray(img, dtype=np.uint8).tobytes())


def postprocess_from_mask(mask):
    """The reference chain after the mask, plus per-contour details."""
    edges = cv2.Canny(mask, 50, 150)
    contours, _ = cv2.findContours(edges, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    contours = sorted(contours, key=lambda c: cv2.boundingRect(c)[0], reverse=True)
    lines = []
    details = []
    for c in contours:
        pts = c.reshape(-1, 2).astype(np.float64)
        line = None
        if len(c) >= 5:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # RankWarning on vertical contours
                slope, intercept = np.polyfit(pts[:, 0], pts[:, 1], 1)
            x1, x2 = pts[:, 0].min(), pts[:, 0].max()
            line = [float(x1), float(slope * x1 + intercept), float(x2), float(slope * x2 + intercept)]
            lines.append(line)
        m = cv2.moments(c)
        cm = [m["m10"] / m["m00"], m["m01"] / m["m00"]] if m["m00"] != 0 else None
        details.append({
            "points": c.reshape(-1, 2).tolist(),
            "bbox": list(cv2.boundingRect(c)),
            "m00": m["m00"],
            "centroid_moments": cm,
            "centroid_mean": [float(pts[:, 0].mean()), float(pts[:, 1].mean())],
            "line": line,
        })
    centroids = [d["centroid_moments"] for d in details if d["centroid_moments"] is not None]
    return edges, details, lines, centroids


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("dir")
    ap.add_argument("--edges-out")
    ap.add_argument("--specks-out")
    ap.add_argument("--speck-min", type=int, default=0)
    ap.add_argument("--threads", type=int)
    a = ap.parse_args()
    if a.threads is not None:
        cv2.setNumThreads(a.threads)
    images = []
    for p in sorted(glob.glob(os.path.join(a.dir, "*.pgm"))):
        mask = read_pgm(p)
        edges, details, lines, centroids = postprocess_from_mask(mask)
        name = os.path.basename(p)
        if a.edges_out:
            write_pgm(os.path.join(a.edges_out, name), edges)
        if a.specks_out:
            n, labels, stats, _ = cv2.connectedComponentsWithStats((mask > 0).astype(np.uint8), connectivity=8)
            small = np.zeros(n, dtype=bool)
            small[1:] = stats[1:, cv2.CC_STAT_AREA] < a.speck_min
            write_pgm(os.path.join(a.specks_out, name), np.where(small[labels], 0, mask).astype(np.uint8))
        # Also the external contours of the mask itself (no Canny), in OpenCV's order: a
        # direct check of the border follower on filled regions with holes and islands.
        raw, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        mask_contours = [c.reshape(-1, 2).tolist() for c in raw]
        images.append({"name": name, "contours": details, "lines": lines, "centroids": centroids,
                       "mask_contours": mask_contours})
    out = {
        "versions": {"opencv": cv2.__version__, "numpy": np.__version__, "threads": cv2.getNumThreads()},
        "images": images,
    }
    json.dump(out, sys.stdout)
    sys.stdout.write("\n")


if __name__ == "__main__":
    main()
