"""The s2m2 package against a running daemon.

Run by ``tests/tests/python_client.rs``, which starts the daemon, writes the
spec and compares what this script writes with ``s2m2 infer --local``::

    python test_against_daemon.py SPEC.json

The spec (JSON) names the daemon (``prefix``, ``service``), the folder for
the outputs (``out``) and the cases: each a pair of raw RGB8 images
(``left``, ``right``: ``height·width·3`` bytes, rows packed), its size, the
request options and the engine that must answer. Per case the script

* sends the pair with :meth:`Client.infer` (RGB8, packed rows) and writes
  the three planes as raw native float32 to ``OUT/NAME.rgb.PLANE.f32``;
* sends it again through the producer API: loaned as BGR8 with padded rows,
  filled in place, a preview asked for, the answers iterated (the preview,
  then the final one), and writes the final planes to ``OUT/NAME.bgr.PLANE.f32``;
* with ``"subset": true``, asks for disparity and occlusion only;
* with ``"rig": ID``, asks for every plane and depth (``Outputs.ALL |
  Outputs.DEPTH``) with that rig, and writes the depth plane to
  ``OUT/NAME.rig.depth.f32``.

Then it sends malformed requests (the spec's ``rig`` and ``unknown_rig``
name a configured rig and an id no rig has) and records the exceptions they raise,
and writes everything it saw to ``OUT/results.json``. It exits non-zero
when something it checks itself fails (the Rust side checks the rest).
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path
from typing import Dict, List, Optional, Tuple

import numpy as np

import s2m2
from s2m2 import Outputs, PixelFormat, Reason, Status

PLANES = ("disparity", "confidence", "occlusion")
TIMEOUT = 300.0


def shm_mappings(prefix: str) -> List[Tuple[int, int, str]]:
    """The address ranges of this process mapped from /dev/shm files of ``prefix``."""
    spans = []
    with open("/proc/self/maps", encoding="utf-8") as maps:
        for line in maps:
            parts = line.split(maxsplit=5)
            if len(parts) < 6:
                continue
            path = parts[5].strip()
            if path.startswith("/dev/shm/" + prefix):
                start, end = (int(x, 16) for x in parts[0].split("-"))
                spans.append((start, end, path))
    return spans


def in_shared_memory(array: np.ndarray, prefix: str) -> Optional[str]:
    """The /dev/shm file of ``prefix`` that holds all of ``array``, or ``None``."""
    start = array.__array_interface__["data"][0]
    end = start + array_span(array)
    for lo, hi, path in shm_mappings(prefix):
        if lo <= start and end <= hi:
            return path
    return None


def array_span(array: np.ndarray) -> int:
    """Bytes from the array's first element to just past its last."""
    last = sum((n - 1) * s for n, s in zip(array.shape, array.strides))
    return last + array.itemsize


def header_record(r: s2m2.Result) -> Dict[str, object]:
    return {
        "status": r.status.wire_name,
        "request_id": r.request_id,
        "width": r.width,
        "height": r.height,
        "scale": r.scale,
        "engine": r.engine.wire_name if r.engine is not None else None,
        "backend": str(r.backend),
        "device": r.device,
        "units": r.units,
        "memory_bytes": r.memory_bytes,
        "total_ns": r.timings.total_ns,
        "stages_ns": r.timings.stages_ns,
        "planes": [p for p in PLANES + ("depth",) if getattr(r, p) is not None],
        "rectified": r.rectified,
    }


class Checks:
    """Collects failed checks instead of stopping at the first."""

    def __init__(self) -> None:
        self.failures: List[str] = []
        self.count = 0

    def that(self, condition: bool, what: str) -> None:
        self.count += 1
        if not condition:
            self.failures.append(what)
            print(f"FAILED: {what}", file=sys.stderr)


def write_planes(r: s2m2.Result, out: Path, stem: str) -> None:
    for plane in PLANES:
        array = getattr(r, plane)
        np.ascontiguousarray(array).tofile(out / f"{stem}.{plane}.f32")


def run_case(client: s2m2.Client, case: dict, out: Path, prefix: str, check: Checks) -> dict:
    name, w, h = case["name"], case["width"], case["height"]
    options = dict(case["options"])
    left = np.fromfile(case["left"], dtype=np.uint8).reshape(h, w, 3)
    right = np.fromfile(case["right"], dtype=np.uint8).reshape(h, w, 3)
    record: dict = {}

    # 1. A copy of the pair, RGB8, rows packed.
    with client.infer(left, right, timeout=TIMEOUT, **options) as r:
        record["rgb"] = header_record(r)
        check.that(r.status is Status.OK and r.scale == 1, f"{name}: rgb answer {r!r}")
        check.that(r.engine is not None and r.engine.wire_name == case["engine"],
                   f"{name}: engine {r.engine}, expected {case['engine']}")
        for plane in PLANES:
            array = getattr(r, plane)
            check.that(array is not None and array.shape == (h, w) and array.dtype == np.float32,
                       f"{name}: rgb {plane} plane {None if array is None else array.shape}")
            check.that(array is not None and not array.flags.writeable,
                       f"{name}: the {plane} view is read-only")
            held_in = in_shared_memory(array, prefix) if array is not None else None
            check.that(held_in is not None,
                       f"{name}: the {plane} plane lies in a /dev/shm file of {prefix!r}")
            record.setdefault("rgb_shm", {})[plane] = held_in
        write_planes(r, out, f"{name}.rgb")
        full_disparity = r.disparity.copy()
        full_occlusion = r.occlusion.copy()
    check.that(r.released, f"{name}: the with block released the result")

    # 2. The producer API: BGR8 written in place, rows padded, a preview first.
    stride = -(-(w * 3 + 1) // 64) * 64
    req = client.loan(w, h, PixelFormat.BGR8, row_stride=stride)
    check.that(req.header.row_stride == stride and req.header.right_offset % 64 == 0,
               f"{name}: loaned layout stride {req.header.row_stride} right {req.header.right_offset}")
    check.that(req.left.shape == (h, w, 3) and req.left.strides == (stride, 3, 1),
               f"{name}: left view {req.left.shape} {req.left.strides}")
    record["request_shm"] = in_shared_memory(req.left, prefix)
    check.that(record["request_shm"] is not None,
               f"{name}: the loaned left image lies in a /dev/shm file of {prefix!r}")
    req.left[...] = left[:, :, ::-1]
    req.right[...] = right[:, :, ::-1]
    answers = []
    for r in req.submit(preview=True, timeout=TIMEOUT, **options):
        answers.append(header_record(r))
        if r.is_preview:
            expected = (math.ceil(h / 4), math.ceil(w / 4))
            check.that(r.scale == 4 and r.disparity.shape == expected,
                       f"{name}: preview {r!r}, expected {expected} at scale 4")
        else:
            write_planes(r, out, f"{name}.bgr")
        r.release()
    record["bgr"] = answers
    check.that([a["status"] for a in answers] == ["preview", "ok"],
               f"{name}: answers {[a['status'] for a in answers]}, expected preview then ok")

    # 3. Two planes of three.
    if case.get("subset"):
        with client.infer(left, right, timeout=TIMEOUT, outputs=Outputs.DISPARITY | Outputs.OCCLUSION,
                          **options) as r:
            record["subset"] = header_record(r)
            check.that(r.confidence is None, f"{name}: confidence absent when not asked for")
            check.that(np.array_equal(r.disparity.view(np.uint32), full_disparity.view(np.uint32)),
                       f"{name}: the disparity of a two-plane answer is the full answer's")
            check.that(np.array_equal(r.occlusion.view(np.uint32), full_occlusion.view(np.uint32)),
                       f"{name}: the occlusion of a two-plane answer is the full answer's")

    # 4. The depth plane of a rig.
    if case.get("rig"):
        with client.infer(left, right, timeout=TIMEOUT, outputs=Outputs.ALL | Outputs.DEPTH,
                          rig=case["rig"], **options) as r:
            record["rig"] = header_record(r)
            depth = r.depth
            check.that(depth is not None and depth.shape == (h, w) and depth.dtype == np.float32,
                       f"{name}: depth plane {None if depth is None else depth.shape}")
            check.that(depth is not None and not depth.flags.writeable,
                       f"{name}: the depth view is read-only")
            record["rig_shm"] = in_shared_memory(depth, prefix) if depth is not None else None
            check.that(record["rig_shm"] is not None,
                       f"{name}: the depth plane lies in a /dev/shm file of {prefix!r}")
            check.that(not r.rectified, f"{name}: a rectified rig's pair is matched as it comes")
            check.that(np.array_equal(r.disparity.view(np.uint32), full_disparity.view(np.uint32)),
                       f"{name}: the disparity of an answer with depth is the plain answer's")
            if depth is not None:
                np.ascontiguousarray(depth).tofile(out / f"{name}.rig.depth.f32")
    else:
        with client.infer(left, right, timeout=TIMEOUT, outputs=Outputs.DISPARITY,
                          **options) as r:
            check.that(r.depth is None and not r.rectified,
                       f"{name}: no depth and not rectified without a rig")
    return record


def refusal(name: str, send) -> dict:
    """Runs ``send`` and records the exception it raises."""
    try:
        send()
    except s2m2.Rejected as e:
        return {
            "case": name,
            "exception": type(e).__name__,
            "rejected": True,
            "invalid_request": isinstance(e, s2m2.InvalidRequest),
            "status": e.status.wire_name,
            "reason": e.reason_name,
            "reason_code": e.reason_code,
            "request_id": e.request_id,
            "message": str(e),
        }
    except s2m2.S2m2Error as e:
        return {"case": name, "exception": type(e).__name__, "rejected": False, "message": str(e)}
    return {"case": name, "exception": None}


def malformed(client: s2m2.Client, rig: int, unknown_rig: int) -> List[dict]:
    w, h = 16, 8
    results = []

    def bad_pixel_format() -> None:
        req = client.loan(w, h, PixelFormat.RGB8)
        req.header.pixel_format = 9
        for _ in req.send(timeout=TIMEOUT):
            pass

    def payload_too_short() -> None:
        # The geometry of two packed RGB images, a payload of one.
        req = client.loan_custom(w * h * 3)
        hd = req.header
        hd.width, hd.height, hd.row_stride = w, h, w * 3
        hd.pixel_format = int(PixelFormat.RGB8)
        hd.left_offset, hd.right_offset = 0, 64
        req.send(timeout=TIMEOUT).wait()

    def range_wider_than_the_frame() -> None:
        img = np.zeros((h, w, 3), np.uint8)
        client.infer(img, img, engine="classical", max_disparity=w + 1, timeout=TIMEOUT)

    def depth_without_rig() -> None:
        # Not refused by the client: the daemon decides.
        img = np.zeros((h, w, 3), np.uint8)
        client.infer(img, img, outputs=Outputs.ALL | Outputs.DEPTH, timeout=TIMEOUT)

    def unknown_rig_() -> None:
        img = np.zeros((h, w, 3), np.uint8)
        client.infer(img, img, engine="classical", rig=unknown_rig, timeout=TIMEOUT)

    def rig_size_mismatch() -> None:
        # The rig is calibrated for the classical case's frames, not 16x8.
        img = np.zeros((h, w, 3), np.uint8)
        client.infer(img, img, engine="classical", rig=rig, outputs=Outputs.DEPTH,
                     timeout=TIMEOUT)

    for name, send in (
        ("bad-pixel-format", bad_pixel_format),
        ("payload-too-short", payload_too_short),
        ("range-wider-than-the-frame", range_wider_than_the_frame),
        ("depth-without-rig", depth_without_rig),
        ("unknown-rig", unknown_rig_),
        ("rig-size-mismatch", rig_size_mismatch),
    ):
        results.append(refusal(name, send))
    return results


def main(argv: List[str]) -> int:
    if len(argv) != 2:
        print(__doc__, file=sys.stderr)
        return 2
    spec = json.loads(Path(argv[1]).read_text(encoding="utf-8"))
    out = Path(spec["out"])
    out.mkdir(parents=True, exist_ok=True)
    check = Checks()
    results: dict = {"cases": {}}
    with s2m2.Client(spec["service"], spec["prefix"]) as client:
        results["client"] = client.name
        check.that(client.name.startswith("py"), f"client port name {client.name!r}")
        for case in spec["cases"]:
            results["cases"][case["name"]] = run_case(client, case, out, spec["prefix"], check)
        results["malformed"] = malformed(client, spec["rig"], spec["unknown_rig"])
        expected = {
            "bad-pixel-format": Reason.UNKNOWN_PIXEL_FORMAT,
            "payload-too-short": Reason.PAYLOAD_TOO_SHORT,
            "range-wider-than-the-frame": Reason.BAD_DISPARITY_RANGE,
            "depth-without-rig": Reason.DEPTH_WITHOUT_RIG,
            "unknown-rig": Reason.UNKNOWN_RIG,
            "rig-size-mismatch": Reason.RIG_SIZE_MISMATCH,
        }
        for entry in results["malformed"]:
            reason = expected[entry["case"]]
            check.that(entry.get("exception") == "InvalidRequest"
                       and entry.get("reason") == reason.wire_name,
                       f"malformed {entry['case']}: {entry}, expected InvalidRequest ({reason})")
        # The client serves on after the refusals.
        img = np.full((8, 16), 128, np.uint8)
        with client.infer(img, img, engine="classical", timeout=TIMEOUT) as r:
            check.that(r.status is Status.OK and r.disparity.shape == (8, 16),
                       f"a gray request after the refusals: {r!r}")
    results["checks"] = check.count
    results["failures"] = check.failures
    (out / "results.json").write_text(json.dumps(results, indent=1), encoding="utf-8")
    print(f"{check.count} checks, {len(check.failures)} failed")
    return 1 if check.failures else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
