"""A camera loop against s2m2d: frames in, depth out, latency per frame.

Sources, in this order of choice:

* ``--camera N`` (and ``--right-camera M``): OpenCV ``VideoCapture``
  devices. With one device, ``--side-by-side`` says that each frame holds
  the left and the right image next to each other (most USB stereo
  cameras); without it two devices are needed. OpenCV delivers BGR, which
  the daemon takes as it is (``PixelFormat.BGR8``).
* ``--images LEFT RIGHT``: two image files, sent again and again (read with
  OpenCV when it is installed, else binary PPM/PGM).
* Otherwise a synthetic texture moving sideways, with a disparity of
  ``--synthetic-disparity`` pixels (default 8): the median disparity printed
  should be close to it.

For each frame it loans a request, writes the images into it in place,
submits it and prints the round trip seen here and the daemon's own
timings from the response header::

    python camera_loop.py --frames 20
    python camera_loop.py --camera 0 --side-by-side --engine classical
    python camera_loop.py --images left.png right.png --preview

Needs a running daemon (``s2m2d``; ``--prefix`` and ``--service`` must
match its ``ipc_prefix`` and ``service_name``). Ctrl-C stops it.
"""

from __future__ import annotations

import argparse
import sys
import time
from typing import Callable, Iterator, Optional, Tuple

import numpy as np

import s2m2

Pair = Tuple[np.ndarray, np.ndarray]


def read_pnm(path: str) -> np.ndarray:
    """A binary PPM (P6) or PGM (P5) file with 8-bit samples."""
    with open(path, "rb") as f:
        data = f.read()
    fields = []
    pos = 0
    while len(fields) < 4:
        while data[pos : pos + 1].isspace():
            pos += 1
        if data[pos : pos + 1] == b"#":
            pos = data.index(b"\n", pos) + 1
            continue
        end = pos
        while not data[end : end + 1].isspace():
            end += 1
        fields.append(data[pos:end])
        pos = end
    magic, width, height, maxval = fields[0], int(fields[1]), int(fields[2]), int(fields[3])
    if magic not in (b"P5", b"P6") or maxval != 255:
        raise ValueError(f"{path}: only binary 8-bit PPM (P6) or PGM (P5) without OpenCV")
    channels = 3 if magic == b"P6" else 1
    pixels = np.frombuffer(data, np.uint8, width * height * channels, pos + 1)
    shape = (height, width, 3) if channels == 3 else (height, width)
    return pixels.reshape(shape)


def image_source(left: str, right: str) -> Tuple[Callable[[], Pair], s2m2.PixelFormat]:
    try:
        import cv2  # type: ignore[import-not-found]
    except ImportError:
        pair = (read_pnm(left), read_pnm(right))
        fmt = s2m2.PixelFormat.RGB8 if pair[0].ndim == 3 else s2m2.PixelFormat.GRAY8
    else:
        images = [cv2.imread(p, cv2.IMREAD_COLOR) for p in (left, right)]
        for path, img in zip((left, right), images):
            if img is None:
                raise SystemExit(f"cannot read {path}")
        pair = (images[0], images[1])
        fmt = s2m2.PixelFormat.BGR8
    if pair[0].shape != pair[1].shape:
        raise SystemExit(f"the images differ in size: {pair[0].shape} and {pair[1].shape}")
    return (lambda: pair), fmt


def camera_source(
    index: int, right_index: Optional[int], side_by_side: bool
) -> Tuple[Callable[[], Pair], s2m2.PixelFormat]:
    try:
        import cv2  # type: ignore[import-not-found]
    except ImportError:
        raise SystemExit("--camera needs OpenCV: pip install opencv-python-headless") from None
    caps = [cv2.VideoCapture(index)]
    if not side_by_side:
        if right_index is None:
            raise SystemExit("two cameras need --right-camera, one stereo camera --side-by-side")
        caps.append(cv2.VideoCapture(right_index))
    for cap in caps:
        if not cap.isOpened():
            raise SystemExit(f"cannot open camera {index if cap is caps[0] else right_index}")

    def grab() -> Pair:
        frames = []
        for cap in caps:
            ok, frame = cap.read()
            if not ok:
                raise SystemExit("the camera delivered no frame")
            frames.append(frame)
        if side_by_side:
            w = frames[0].shape[1] // 2
            return frames[0][:, :w], frames[0][:, w : 2 * w]
        return frames[0], frames[1]

    return grab, s2m2.PixelFormat.BGR8


def synthetic_source(width: int, height: int, disparity: int) -> Callable[[], Pair]:
    """A fixed random texture, smoothed a little, sliding 3 pixels per frame."""
    rng = np.random.default_rng(7)
    texture = rng.integers(0, 256, (height, width * 4), dtype=np.uint8)
    texture = ((texture.astype(np.uint16) + np.roll(texture, 1, axis=1)) // 2).astype(np.uint8)
    frame = 0

    def grab() -> Pair:
        nonlocal frame
        start = (3 * frame) % (texture.shape[1] - width - disparity)
        frame += 1
        left = texture[:, start : start + width]
        # right(x) = left(x + d): every pixel has disparity d.
        right = texture[:, start + disparity : start + disparity + width]
        return left, right

    return grab


def frames(grab: Callable[[], Pair], count: int) -> Iterator[Pair]:
    n = 0
    while count == 0 or n < count:
        yield grab()
        n += 1


def ms(ns: int) -> str:
    return f"{ns / 1e6:7.1f}"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--service", default=s2m2.DEFAULT_SERVICE_BASE)
    parser.add_argument("--prefix", default=s2m2.DEFAULT_IPC_PREFIX)
    parser.add_argument("--camera", type=int, help="OpenCV device index")
    parser.add_argument("--right-camera", type=int, help="the right camera's device index")
    parser.add_argument("--side-by-side", action="store_true",
                        help="one camera whose frames hold left | right")
    parser.add_argument("--images", nargs=2, metavar=("LEFT", "RIGHT"))
    parser.add_argument("--size", default="320x240", help="synthetic frames, WxH")
    parser.add_argument("--synthetic-disparity", type=int, default=8)
    parser.add_argument("--frames", type=int, default=50, help="0 = until Ctrl-C")
    parser.add_argument("--engine", default="default", help="default, s2m2 or classical")
    parser.add_argument("--max-disparity", type=int, default=0,
                        help="the classical engine's range (0 = a quarter of the width)")
    parser.add_argument("--preview", action="store_true", help="print the preview too")
    parser.add_argument("--timeout", type=float, default=s2m2.DEFAULT_TIMEOUT)
    args = parser.parse_args()

    if args.camera is not None:
        grab, fmt = camera_source(args.camera, args.right_camera, args.side_by_side)
    elif args.images:
        grab, fmt = image_source(*args.images)
    else:
        w, h = (int(v) for v in args.size.lower().split("x"))
        grab, fmt = synthetic_source(w, h, args.synthetic_disparity), s2m2.PixelFormat.GRAY8

    try:
        client = s2m2.Client(args.service, args.prefix)
    except s2m2.S2m2Error as e:
        print(f"camera_loop: {e}", file=sys.stderr)
        return 1
    print(f"client {client.name}: {fmt.wire_name} frames to {args.service!r} (prefix {args.prefix!r})")
    print("frame  status   engine     round-trip  daemon  queue  compute   (ms)  median disparity")
    with client:
        try:
            for n, (left, right) in enumerate(frames(grab, args.frames)):
                height, width = left.shape[:2]
                req = client.loan(width, height, fmt)
                req.left[...] = left  # straight into shared memory
                req.right[...] = right
                pending = req.submit(
                    engine=args.engine,
                    max_disparity=args.max_disparity,
                    preview=args.preview,
                    capture_timestamp_ns=time.clock_gettime_ns(time.CLOCK_MONOTONIC),
                    timeout=args.timeout,
                )
                try:
                    for result in pending:
                        with result:
                            t = result.timings
                            median = float(np.nanmedian(result.disparity)) * result.scale
                            print(
                                f"{n:5d}  {result.status.wire_name:8s} {str(result.engine):10s} "
                                f"{result.round_trip * 1e3:9.1f}  {ms(t.total_ns)} "
                                f"{ms(t.queue_wait_ns)} {ms(t.compute_ns)}        {median:8.2f}"
                            )
                except s2m2.Rejected as e:
                    # Dropped, overloaded, expired, …: the next frame goes on.
                    print(f"{n:5d}  {e}")
                finally:
                    pending.close()
        except KeyboardInterrupt:
            pass
        except s2m2.S2m2Error as e:
            print(f"camera_loop: {e}", file=sys.stderr)
            return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
