#!/usr/bin/env python3
"""Reference numbers for core/src/depth/rectify.rs from OpenCV.

For two synthetic raw stereo calibrations (K1 D1 K2 D2 R T) this calls
cv2.stereoRectify (flags=CALIB_ZERO_DISPARITY, alpha 0, 1 and -1) and
cv2.initUndistortRectifyMap (CV_32FC1) for both cameras, and writes the
inputs, R1 R2 P1 P2 Q and the maps sampled on a grid (every 16th pixel in x
and y plus the last column and row, so the four corners are in) to
core/tests/fixtures/rectify/reference.json.

Usage: python make_reference.py [output.json]
"""
import json
import os
import sys

import cv2
import numpy as np

SIZE = (640, 480)  # width, height
STEP = 16


def rodrigues(v):
    return cv2.Rodrigues(np.array(v, dtype=np.float64))[0]


CASES = [
    {
        # Strong barrel distortion, all five coefficients, a small rotation
        # between the cameras, a mostly horizontal baseline.
        "name": "distorted_rotated",
        "K1": [[700.0, 0.0, 318.0], [0.0, 705.0, 242.0], [0.0, 0.0, 1.0]],
        "D1": [-0.28, 0.09, 0.001, -0.0005, -0.01],
        "K2": [[710.0, 0.0, 325.0], [0.0, 712.0, 238.0], [0.0, 0.0, 1.0]],
        "D2": [-0.25, 0.07, -0.0008, 0.0006, 0.0],
        "R": rodrigues([0.01, -0.02, 0.005]),
        "T": [-0.12, 0.001, 0.002],
    },
    {
        # Mild distortion given as four coefficients (k3 = 0), a vertical
        # and forward offset in T on top of the baseline.
        "name": "vertical_offset",
        "K1": [[520.0, 0.0, 322.5], [0.0, 518.0, 236.0], [0.0, 0.0, 1.0]],
        "D1": [-0.05, 0.01, 0.0003, 0.0002],
        "K2": [[515.0, 0.0, 316.0], [0.0, 516.0, 244.5], [0.0, 0.0, 1.0]],
        "D2": [0.02, -0.015, -0.0004, 0.0001],
        "R": rodrigues([-0.004, 0.012, -0.01]),
        "T": [-0.065, 0.008, -0.003],
    },
]

ALPHAS = [0.0, 1.0, -1.0]


def main():
    here = os.path.dirname(os.path.abspath(__file__))
    out = sys.argv[1] if len(sys.argv) > 1 else os.path.join(
        here, "..", "..", "core", "tests", "fixtures", "rectify", "reference.json")
    w, h = SIZE
    xs = list(range(0, w, STEP)) + [w - 1]
    ys = list(range(0, h, STEP)) + [h - 1]
    cases = []
    for c in CASES:
        k1, k2 = np.array(c["K1"]), np.array(c["K2"])
        d1, d2 = np.array(c["D1"]), np.array(c["D2"])
        r, t = np.array(c["R"]), np.array(c["T"]).reshape(3, 1)
        results = []
        for alpha in ALPHAS:
            r1, r2, p1, p2, q, _, _ = cv2.stereoRectify(
                k1, d1, k2, d2, SIZE, r, t,
                flags=cv2.CALIB_ZERO_DISPARITY, alpha=alpha, newImageSize=SIZE)
            maps = {}
            for cam, (k, d, rr, p) in (("left", (k1, d1, r1, p1)),
                                       ("right", (k2, d2, r2, p2))):
                mx, my = cv2.initUndistortRectifyMap(k, d, rr, p, SIZE, cv2.CV_32FC1)
                maps[cam] = {
                    "map_x": [[round(float(mx[y, x]), 4) for x in xs] for y in ys],
                    "map_y": [[round(float(my[y, x]), 4) for x in xs] for y in ys],
                }
            results.append({
                "alpha": alpha,
                "R1": r1.tolist(), "R2": r2.tolist(),
                "P1": p1.tolist(), "P2": p2.tolist(), "Q": q.tolist(),
                "maps": maps,
            })
        cases.append({
            "name": c["name"],
            "K1": k1.tolist(), "D1": d1.tolist(),
            "K2": k2.tolist(), "D2": d2.tolist(),
            "R": r.tolist(), "T": t.ravel().tolist(),
            "results": results,
        })
    doc = {
        "opencv_version": cv2.__version__,
        "numpy_version": np.__version__,
        "flags": "CALIB_ZERO_DISPARITY",
        "width": w, "height": h,
        "xs": xs, "ys": ys,
        "cases": cases,
    }
    os.makedirs(os.path.dirname(out), exist_ok=True)
    with open(out, "w") as f:
        json.dump(doc, f, separators=(",", ":"))
    print(f"wrote {out} ({os.path.getsize(out)} bytes), OpenCV {cv2.__version__}")


if __name__ == "__main__":
    main()
